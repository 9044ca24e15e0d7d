"""What a new user meets first: error messages that say what to do, the shipped meshes'
public paths, and the opt-in persistent compilation cache."""

from __future__ import annotations

import os

import jax
import numpy as np
import pytest
import trimesh

import jaxcast as jc

BOX = trimesh.creation.box()


def test_non_finite_vertices_name_their_rows():
    vertices = np.array(BOX.vertices, np.float64)
    vertices[[1, 6]] = [np.nan, 0.0, np.inf]
    with pytest.raises(ValueError, match=r"vertices must be finite: 2 vertices .* rows 1, 6$"):
        jc.Mesh(vertices, BOX.faces)
    many = np.full((40, 3), np.nan)
    with pytest.raises(ValueError, match=r"40 vertices .* rows 0, 1, 2, 3, 4, \.\.\.$"):
        jc.Mesh(many, np.array([[0, 1, 2]]))


def test_whole_valued_float_faces_are_cast_and_others_rejected():
    """The documented rule: whole floats are vertex indices (cast to int32); the
    message for anything else says which floats pass and where the bad rows are."""
    as_float = jc.Mesh(BOX.vertices, np.asarray(BOX.faces, np.float64))
    assert as_float.faces.dtype == np.int32
    np.testing.assert_array_equal(as_float.faces, BOX.faces)
    faces = np.asarray(BOX.faces, np.float64)
    faces[3, 1] += 0.5
    with pytest.raises(ValueError, match=r"floats with whole values.*1 rows .* rows 3$"):
        jc.Mesh(BOX.vertices, faces)
    with pytest.raises(ValueError, match=r"integer vertex indices .*got dtype bool"):
        jc.Mesh(BOX.vertices, np.ones((2, 3), bool))


@pytest.mark.parametrize("accel", [jc.BVH, jc.BruteForce, jc.Grid, jc.Octree])
def test_builds_given_trimesh_say_how_to_convert(accel):
    with pytest.raises(ValueError, match=r"got Trimesh; convert it with jc\.Mesh\.from_trimesh"):
        accel.build(BOX)
    with pytest.raises(ValueError, match=r"mesh\[1\] .*got Scene; .*from_trimesh\(scene\.to_mesh\(\)\)"):
        accel.build([jc.Mesh.from_trimesh(BOX), trimesh.Scene([BOX])])
    with pytest.raises(ValueError, match=r"wrap arrays with jc\.Mesh\(vertices, faces\)"):
        accel.build(np.asarray(BOX.triangles))


def test_shipped_meshes_have_public_paths():
    """``jc.data.path`` names the installed files; ``jc.data.load`` reads them as the
    same mesh trimesh reads."""
    import gzip
    import io

    assert jc.data.path("spot") == jc.geometry.default_scene_path()
    for name in jc.data.NAMES:
        assert os.path.isfile(jc.data.path(name))
    with gzip.open(jc.data.path("fandisk")) as f:
        reference = trimesh.load(io.BytesIO(f.read()), file_type="obj", process=False)
    mesh = jc.data.load("fandisk")
    np.testing.assert_array_equal(mesh.faces, reference.faces)
    np.testing.assert_allclose(mesh.vertices, reference.vertices, rtol=1e-6)
    with pytest.raises(ValueError, match=r"name must be one of 'spot', 'fandisk', 'rocker-arm'"):
        jc.data.path("bunny")


def test_enable_compilation_cache_sets_jax_config(tmp_path, monkeypatch):
    """The one-line opt-in sets JAX's cache folder (created) and minimum compile time,
    honours ``JAXCAST_CACHE_DIR`` (``off`` disables it); JAX's settings are restored."""
    before = (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs)
    try:
        folder = tmp_path / "cache"
        assert jc.enable_compilation_cache(folder, min_compile_time_s=2.0) == str(folder)
        assert folder.is_dir() and jax.config.jax_compilation_cache_dir == str(folder)
        assert jax.config.jax_persistent_cache_min_compile_time_secs == 2.0
        monkeypatch.setenv("JAXCAST_CACHE_DIR", str(tmp_path / "env"))
        assert jc.enable_compilation_cache() == str(tmp_path / "env")
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "env")
        monkeypatch.setenv("JAXCAST_CACHE_DIR", "off")
        assert jc.enable_compilation_cache() is None
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "env")
    finally:
        jax.config.update("jax_compilation_cache_dir", before[0])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", before[1])
