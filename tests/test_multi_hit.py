"""jc.all_hits / jc.count_hits / jc.contains on jaxcast accelerators directly."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

import jaxcast as jc
from jaxcast.testing import all_hits_reference, random_soup

N = 128  # one ray count throughout, so programs are shared


@pytest.mark.parametrize("scale", [1e-8, 1.0, 1e8])
def test_all_hits_matches_reference_on_a_soup_at_any_scale(scale):
    rng = np.random.default_rng(0)
    vertices, faces = random_soup(rng, 200, scale=scale)
    mesh = jc.Mesh(vertices.astype(np.float32), faces)
    o = rng.uniform(-1.5, 1.5, (N, 3)) * scale
    d = rng.normal(size=(N, 3))
    hits_bvh = jc.all_hits(jc.BVH.build(mesh), jc.Rays(o, d), max_hits=8)
    assert hits_bvh.t.shape == hits_bvh.prim.shape == (N, 8)
    if scale == 1.0:  # one accelerator-independence check is enough (compiles are slow)
        hits_bf = jc.all_hits(jc.BruteForce.build(mesh), jc.Rays(o, d), max_hits=8)
        np.testing.assert_array_equal(hits_bvh.prim, hits_bf.prim)
    ref = all_hits_reference(np.asarray(mesh.vertices, np.float64), faces, o.astype(np.float32),
                             d.astype(np.float32))
    t = np.asarray(hits_bvh.t)
    for i in range(N):
        k = min(8, ref[i].size)
        assert int(hits_bvh.hit[i].sum()) == k
        np.testing.assert_allclose(t[i, :k], ref[i][:k], rtol=1e-4)
        assert np.all(np.isinf(t[i, k:])) and np.all(np.asarray(hits_bvh.prim)[i, k:] == -1)
    np.testing.assert_array_equal(np.sort(t, axis=1), t)
    counts = jc.count_hits(jc.BVH.build(mesh), jc.Rays(o, d), max_hits=8)
    np.testing.assert_array_equal(counts, [min(8, r.size) for r in ref])


@pytest.mark.parametrize("scale", [1e-6, 1e6])
def test_box_corner_rays_cross_twice_at_any_scale(scale):
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    bvh = jc.BVH.build(jc.Mesh(box.vertices * scale, box.faces))
    corners = trimesh.bounds.corners(box.bounds) * scale
    targets = np.vstack([corners, box.vertices[box.edges_unique].mean(axis=1) * scale])
    o = np.repeat(3 * targets, N // len(targets) + 1, axis=0)[:N]
    hits = jc.all_hits(bvh, jc.Rays(o, -o), max_hits=8)
    np.testing.assert_array_equal(hits.hit.sum(axis=1), 2)
    np.testing.assert_allclose(hits.t[:, :2], np.tile([2 / 3, 4 / 3], (N, 1)), rtol=1e-5)


def test_touching_bodies_keep_both_walls():
    """Two boxes sharing the plane x = 0: the exit of one and the entry of the other are
    at the same t but face opposite ways, so both are kept."""
    a = trimesh.creation.box(extents=(1, 1, 1)).apply_translation([-0.5, 0, 0])
    b = trimesh.creation.box(extents=(1, 1, 1)).apply_translation([0.5, 0, 0])
    both = trimesh.util.concatenate([a, b])
    bvh = jc.BVH.build(jc.Mesh.from_trimesh(both))
    rng = np.random.default_rng(1)
    o = np.column_stack([np.full(N, -3.0), rng.uniform(-0.4, 0.4, (N, 2))])
    hits = jc.all_hits(bvh, jc.Rays(o, np.tile([1.0, 0, 0], (N, 1))), max_hits=8)
    np.testing.assert_array_equal(hits.hit.sum(axis=1), 4)
    np.testing.assert_allclose(hits.t[:, :4], np.tile([2.0, 3.0, 3.0, 4.0], (N, 1)), rtol=1e-6)


def test_contains_jittable_and_on_surface():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    bvh = jc.BVH.build(jc.Mesh.from_trimesh(sphere))
    rng = np.random.default_rng(2)
    dirs = rng.normal(size=(N, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    r = np.concatenate([rng.uniform(0, 0.9, N // 2), rng.uniform(1.01, 2, N // 2)])
    p = (dirs * r[:, None]).astype(np.float32)
    np.testing.assert_array_equal(jc.contains(bvh, p), r < 1)
    import jax

    np.testing.assert_array_equal(jax.jit(lambda q: jc.contains(bvh, q))(p), r < 1)
    surface = np.asarray(sphere.vertices[:N], np.float32)
    assert bool(jc.contains(bvh, surface).all())
    assert jc.contains(bvh, np.zeros((0, 3))).shape == (0,)


def test_bad_input_names_the_argument():
    box = trimesh.creation.box()
    bvh = jc.BVH.build(jc.Mesh.from_trimesh(box))
    rays = jc.Rays(np.zeros((2, 3)), np.ones((2, 3)))
    with pytest.raises(ValueError, match="max_hits"):
        jc.all_hits(bvh, rays, max_hits=0)
    with pytest.raises(ValueError, match="rays"):
        jc.all_hits(bvh, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="accel"):
        jc.contains(box, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="points"):
        jc.contains(bvh, np.zeros((2, 2)))
    with pytest.raises(ValueError, match="points"):
        jc.contains(bvh, np.full((2, 3), np.nan))
    assert jc.all_hits(bvh, jc.Rays(np.zeros((0, 3)), np.zeros((0, 3))), max_hits=3).t.shape == (0, 3)
