"""``jaxcast render``: the built-in scene and a user mesh to PNG, and bad arguments."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from PIL import Image

import jaxcast as jc
from jaxcast.cli import main
from trimesh.ray.ray_triangle import RayMeshIntersector as NumpyEngine


def test_render_builtin_scene_to_png(tmp_path, capsys):
    out = tmp_path / "spot.png"
    assert main(["render", "--width", "24", "--height", "16", "--mode", "normals",
                 "-o", str(out)]) == 0
    image = np.asarray(Image.open(out))
    assert image.shape == (16, 24, 3)
    # Spot fills part of the frame: some pixels are background, some see normals.
    background = image[0, 0]
    covered = np.any(image != background, axis=-1)
    assert 0.05 < covered.mean() < 0.95
    assert len(np.unique(image[covered].reshape(-1, 3), axis=0)) > 5
    assert "spot" in capsys.readouterr().out


def test_render_user_mesh_depth_is_linear(tmp_path, monkeypatch):
    """``--mode depth`` writes grey ``255 (1 - 0.85 x)``, ``x`` the distance scaled to
    the hits' range (no sRGB curve), black where nothing is hit: checked against the
    distances of trimesh's own ray engine on the command's camera rays. The progress
    bar (tqdm) counts every pixel once."""
    import jaxcast.cli
    from jaxcast.cli import _frame

    counted = []

    class Recorded(jaxcast.cli.tqdm):
        def update(self, n=1):
            counted.append(n)
            return super().update(n)

    monkeypatch.setattr(jaxcast.cli, "tqdm", Recorded)
    box = trimesh.creation.box()
    mesh = tmp_path / "box.obj"
    box.export(mesh)
    out = tmp_path / "box.png"
    assert main(["render", str(mesh), "--width", "16", "--height", "16", "--mode", "depth",
                 "--view", "1", "1", "1", "-o", str(out)]) == 0
    assert sum(counted) == 16 * 16
    image = np.asarray(Image.open(out)).astype(int)
    assert np.all(image == image[..., :1])  # grey
    rays = _frame(jc.Mesh.from_trimesh(box), 16, 16, 40.0, (1.0, 1.0, 1.0)).rays()
    origins, directions = np.asarray(rays.origins, np.float64), np.asarray(rays.directions, np.float64)
    locations, index_ray, _ = NumpyEngine(box).intersects_location(origins, directions, multiple_hits=False)
    t = np.full(len(origins), np.inf)
    t[index_ray] = np.linalg.norm(locations - origins[index_ray], axis=1)
    hit = np.isfinite(t)
    assert 0.2 < hit.mean() < 0.9
    x = (t[hit] - t[hit].min()) / (t[hit].max() - t[hit].min())
    grey = image[..., 0].reshape(-1)
    np.testing.assert_allclose(grey[hit], 255 * (1 - 0.85 * x), atol=1.5)
    assert np.all(grey[~hit] == 0)


def test_every_option_has_help_with_its_default():
    """``--help`` of every command documents each option and states its default, and
    render's help says where the image goes."""
    import argparse

    from jaxcast.cli import build_parser

    parser = build_parser()
    commands = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)][0]
    assert commands.choices
    for name, sub in commands.choices.items():
        for action in sub._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            assert action.help, (name, action.dest)
            if action.option_strings:
                assert "default" in action.help, (name, action.dest)
        assert "default" in sub.format_help()
    render_help = commands.choices["render"].format_help()
    assert "render.png" in render_help and "--output" in render_help
    assert "depth" in render_help and "linear" in render_help


@pytest.mark.parametrize("argv", [
    ["render", "--width", "0"],
    ["render", "--fov", "180"],
    ["render", "-o", "image.jpg"],
    ["render", "missing-mesh.obj"],
])
def test_bad_arguments_exit_with_a_message(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    assert "error" in capsys.readouterr().err


def test_cli_renders_effects_and_prints_stats(tmp_path, capsys):
    """``--light``, ``--ao``, ``--mirror``, ``--stats`` and ``--no-shadows`` on a small
    mesh and image: every effect runs and is counted; without shadows none is traced."""
    mesh = tmp_path / "box.obj"
    trimesh.creation.box().export(mesh)
    out = tmp_path / "r.png"
    assert main(["render", str(mesh), "--width", "12", "--height", "8", "-o", str(out),
                 "--light", "1", "2", "-3", "--ao", "2", "--mirror", "--stats"]) == 0
    text = capsys.readouterr().out
    assert np.asarray(Image.open(out)).shape == (8, 12, 3)
    counts = {s.split()[0]: s.split()[1] for s in text.splitlines() if s.split()}
    for effect in ("primary", "shadow", "ao", "reflection"):
        assert effect in counts, text
    assert counts["primary"] == "96" and counts["shadow"] != "0" and counts["reflection"] != "0", text
    assert main(["render", str(mesh), "--width", "12", "--height", "8", "-o", str(out),
                 "--no-shadows", "--stats"]) == 0
    line = [s for s in capsys.readouterr().out.splitlines() if s.startswith("shadow")][0]
    assert line.split()[1] == "0"
