"""trimesh's own ``tests/test_ray.py`` and ``tests/test_ray_upstream.py`` with jaxcast as
every ray engine of trimesh, through ``tests/trimesh_upstream/run.py``.

Slow (skipped by default; ``pytest -m slow``): it downloads trimesh's source
distribution with pip and compiles programs for about a dozen meshes (minutes).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest
import trimesh

RUN = os.path.join(os.path.dirname(os.path.abspath(__file__)), "trimesh_upstream", "run.py")
# trimesh's tests/test_ray.py and tests/test_ray_upstream.py: all of them pass.
UPSTREAM_TESTS = 30


def has_boolean_backend() -> bool:
    try:
        trimesh.creation.box().difference(trimesh.creation.box(extents=(0.5, 0.5, 0.5)))
        return True
    except Exception:
        return False


def summary_counts(output: str) -> dict:
    """Outcome counts of pytest's closing line (``30 passed, 1 deselected in 9.9s``)."""
    lines = [ln for ln in output.splitlines() if re.search(r"\bin [0-9.]+s\b", ln)]
    assert lines, "no pytest summary line in the output"
    return {word: int(n) for n, word in re.findall(r"(\d+) ([a-z]+)", lines[-1])}


@pytest.mark.slow
def test_trimesh_ray_tests_pass_with_jaxcast(tmp_path):
    args = [sys.executable, RUN, "--keep", str(tmp_path / "upstream")]
    deselected = 0
    if not has_boolean_backend():
        # trimesh's own test of a cavity needs a boolean backend (manifold3d or
        # blender) to build its mesh, whatever the ray engine.
        args += ["--", "--deselect", "tests/test_ray.py::test_contains_cavity"]
        deselected = 1
    result = subprocess.run(args, capture_output=True, text=True, timeout=1800)
    assert result.returncode == 0, result.stdout[-6000:] + result.stderr[-3000:]
    counts = summary_counts(result.stdout)
    counts.pop("warnings", None)
    counts.pop("warning", None)
    # Every test ran and passed: none failed, errored, skipped or xfailed.
    want = {"passed": UPSTREAM_TESTS - deselected, **({"deselected": 1} if deselected else {})}
    assert counts == want, result.stdout[-6000:]
