"""``jaxcast render``: the built-in scene and a user mesh to PNG, and bad arguments."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from PIL import Image

from jaxcast.cli import main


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


def test_render_user_mesh_depth(tmp_path):
    mesh = tmp_path / "box.obj"
    trimesh.creation.box().export(mesh)
    out = tmp_path / "box.png"
    assert main(["render", str(mesh), "--width", "16", "--height", "16", "--mode", "depth",
                 "--view", "1", "1", "1", "-o", str(out)]) == 0
    image = np.asarray(Image.open(out)).astype(int)
    # Looking at a corner: the centre pixel (the nearest corner) is the brightest hit.
    assert image[8, 8].sum() >= image[np.any(image != image[0, 0], axis=-1)].sum(axis=-1).max() - 30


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
