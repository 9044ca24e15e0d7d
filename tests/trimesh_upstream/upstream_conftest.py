"""Copied as ``conftest.py`` next to trimesh's ray tests by ``run.py``.

With ``JAXCAST_UPSTREAM_ENGINE=jaxcast`` (the default) jaxcast is every ray engine of
trimesh: :func:`jaxcast.trimesh.install` for the engine ``Trimesh.__init__`` picks,
and the two engine classes the tests name directly
(``trimesh.ray.ray_triangle.RayMeshIntersector``,
``trimesh.ray.ray_pyembree.RayMeshIntersector``) are jaxcast's too; where embreex is
not installed, a stand-in ``trimesh.ray.ray_pyembree`` module holds jaxcast's class.
With ``JAXCAST_UPSTREAM_ENGINE=trimesh`` nothing is patched: the same tests on
trimesh's own engines, to tell trimesh's failures from jaxcast's.
"""

import os
import sys
import types

import trimesh
import trimesh.ray

ENGINE = os.environ.get("JAXCAST_UPSTREAM_ENGINE", "jaxcast")

if ENGINE == "jaxcast":
    import jaxcast.trimesh

    jaxcast.trimesh.install()
    trimesh.ray.ray_triangle.RayMeshIntersector = jaxcast.trimesh.RayMeshIntersector
    if trimesh.ray.has_embree:
        trimesh.ray.ray_pyembree.RayMeshIntersector = jaxcast.trimesh.RayMeshIntersector
    else:
        stand_in = types.ModuleType("trimesh.ray.ray_pyembree")
        stand_in.RayMeshIntersector = jaxcast.trimesh.RayMeshIntersector
        sys.modules["trimesh.ray.ray_pyembree"] = stand_in
        trimesh.ray.ray_pyembree = stand_in
        trimesh.ray.has_embree = True
elif ENGINE != "trimesh":
    raise ValueError(f"JAXCAST_UPSTREAM_ENGINE must be jaxcast or trimesh, got {ENGINE!r}")


def pytest_report_header(config):
    return f"ray engine: {ENGINE} (trimesh {trimesh.__version__})"
