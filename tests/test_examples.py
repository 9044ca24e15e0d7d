"""The examples run from a fresh clone and write their files (tiny sizes)."""

from __future__ import annotations

import importlib.util
import os
import re

import numpy as np
import pytest
import trimesh
from PIL import Image

EXAMPLES = os.path.join(os.path.dirname(__file__), os.pardir, "examples")


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, os.path.join(EXAMPLES, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_lidar_scan_example(tmp_path, capsys):
    out = tmp_path / "scan"
    assert _load("lidar_scan").main(["--beams", "4", "--azimuths", "32", "--out", str(out)]) == 0
    cloud = trimesh.load(out / "lidar_scan.ply")
    assert 0 < len(cloud.vertices) <= 3 * 4 * 32
    # Every point lies inside the room (10 x 8 x 3 m, floor at z = 0), up to the noise.
    assert np.all(np.abs(cloud.vertices[:, :2]) <= [5.1, 4.1]) and cloud.vertices[:, 2].min() > -0.1
    assert Image.open(out / "lidar_scan.png").size[0] > 0
    assert "returns" in capsys.readouterr().out


def test_depth_from_calibration_example(tmp_path):
    out = tmp_path / "depth"
    assert _load("depth_from_calibration").main(["--width", "32", "--height", "24", "--out", str(out)]) == 0
    depth = np.asarray(Image.open(out / "depth.png"))
    assert depth.shape == (24, 32) and depth.dtype == np.uint16
    assert (depth > 0).mean() > 0.5 and 300 < depth[depth > 0].min() < depth.max() < 6000
    assert np.asarray(Image.open(out / "depth_preview.png")).shape == (24, 32)


@pytest.mark.slow  # 30-40 s of compiles; the gradients it relies on run in the default suite
def test_fit_silhouette_example(tmp_path):
    """The pose fit moves toward the target with edge samples and stalls without them
    (``pytest -m slow``)."""
    import json

    out = tmp_path / "silhouette"
    assert _load("fit_silhouette").main(["--size", "24", "--steps", "30", "--shape-steps", "5",
                                         "--views", "2", "--lr", "0.06", "--out", str(out)]) == 0
    runs = json.loads((out / "summary.json").read_text())["runs"]
    edges, no_edges, shape = runs["pose, edge samples"], runs["pose, edge_samples=0"], runs["shape"]
    assert edges["start_iou"] <= 0.5 and no_edges["start_iou"] == edges["start_iou"]
    # Silhouette gradients move the pose toward the target ...
    assert edges["final_iou"] > edges["start_iou"] + 0.3
    # ... and without edge samples the mask's gradient is zero: the pose stays put.
    assert abs(no_edges["final_iou"] - no_edges["start_iou"]) < 0.02
    assert shape["final_iou"] > shape["start_iou"]
    for name in ("loss.png", "views.png"):
        assert min(Image.open(out / name).size) > 0


def test_fit_light_example(tmp_path, capsys):
    out = tmp_path / "light"
    # 16 x 16 and 40 steps at a larger step size: the light converges in a few seconds.
    assert _load("fit_light").main(["--size", "16", "--steps", "40", "--lr", "0.5", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    steps = re.findall(r"step +\d+ +loss ([0-9.e+-]+)", printed)
    assert len(steps) == 40 and float(steps[-1]) < 0.05 * float(steps[0])
    vector = lambda name: np.array(re.search(name + r" \[([^\]]*)\]", printed).group(1).split(), float)  # noqa: E731
    # The recovered light, against the true one the example prints: within a tenth of
    # the distance left after the first step.
    first_error = float(re.search(r"\|error\| ([0-9.]+)", printed).group(1))
    assert np.linalg.norm(vector("recovered") - vector("true light")) < 0.1 * first_error
    images = {name: np.asarray(Image.open(out / f"{name}.png"), np.float64)
              for name in ("target", "before", "after")}
    assert images["target"].shape[:2] == (64, 64)  # 4x the size
    before = np.abs(images["before"] - images["target"]).mean()
    after = np.abs(images["after"] - images["target"]).mean()
    assert before > 5 and after < 0.2 * before


def test_every_example_writes_under_the_ignored_output_folder():
    """Each example's ``--out`` defaults to its own folder in ``examples/output``,
    which git ignores, so running an example from a clone leaves the tree clean."""
    examples = sorted(f[:-3] for f in os.listdir(EXAMPLES) if f.endswith(".py") and not f.startswith("_"))
    assert "lidar_scan" in examples
    output = os.path.realpath(os.path.join(EXAMPLES, "output"))
    for name in examples:
        default = os.path.realpath(_load(name).OUTPUT)
        assert os.path.dirname(default) == output, name
    with open(os.path.join(EXAMPLES, os.pardir, ".gitignore")) as f:
        assert "examples/output/" in f.read().split()


def test_moving_scene_example(tmp_path, capsys):
    out = tmp_path / "moving"
    assert _load("moving_scene").main(["--envs", "2", "--objects", "3", "--steps", "2",
                                       "--size", "16", "--out", str(out)]) == 0
    img = np.asarray(Image.open(out / "moving_scene.png"))
    assert img.shape == (2 * 16, 2 * 16)  # two environments, first and last step
    first, last = img[:16], img[16:]
    assert (first > 0).any() and (last > 0).any()  # the cameras see objects
    assert not np.array_equal(first, last)  # which moved between the steps
    assert "environments" in capsys.readouterr().out
