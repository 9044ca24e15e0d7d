"""trimesh's own ``tests/test_ray.py`` and ``tests/test_ray_upstream.py`` with jaxcast as
every ray engine of trimesh, through ``tests/trimesh_upstream/run.py``.

Slow (skipped by default; ``pytest -m slow``): it downloads trimesh's source
distribution with pip and compiles programs for about a dozen meshes (minutes).
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import trimesh

RUN = os.path.join(os.path.dirname(os.path.abspath(__file__)), "trimesh_upstream", "run.py")


def has_boolean_backend() -> bool:
    try:
        trimesh.creation.box().difference(trimesh.creation.box(extents=(0.5, 0.5, 0.5)))
        return True
    except Exception:
        return False


@pytest.mark.slow
def test_trimesh_ray_tests_pass_with_jaxcast(tmp_path):
    args = [sys.executable, RUN, "--keep", str(tmp_path / "upstream")]
    if not has_boolean_backend():
        # trimesh's own test of a cavity needs a boolean backend (manifold3d or
        # blender) to build its mesh, whatever the ray engine.
        args += ["--", "--deselect", "tests/test_ray.py::test_contains_cavity"]
    result = subprocess.run(args, capture_output=True, text=True, timeout=1800)
    assert result.returncode == 0, result.stdout[-6000:] + result.stderr[-3000:]
    assert " passed" in result.stdout and "failed" not in result.stdout
