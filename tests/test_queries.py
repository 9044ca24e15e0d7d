"""closest_hit / any_hit against independent references: float64 brute force, the
package's own BruteForce and trimesh's ray engine."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

import jaxcast as jc
from jaxcast.testing import brute_force

REL_T = 1e-5


def _ambiguous(mesh, origins, directions, margin=1e-4):
    """Rays whose float64 answer changes when triangles grow or shrink by ``margin``
    in barycentric terms: float32 may legitimately decide them either way."""
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    grow = brute_force(v, f, origins, directions, edge_tolerance=margin)
    shrink = brute_force(v, f, origins, directions, edge_tolerance=-margin)
    return (grow[1] != shrink[1]) | (np.isfinite(grow[0]) != np.isfinite(shrink[0]))


def _assert_agree(hits, ref, ambiguous, max_ambiguous_fraction=0.02):
    t_ref, p_ref = ref[0], ref[1]
    t, prim = np.asarray(hits.t), np.asarray(hits.prim)
    assert ambiguous.mean() <= max_ambiguous_fraction
    clear = ~ambiguous
    assert clear.sum() > 0.9 * clear.size
    np.testing.assert_array_equal(prim[clear] >= 0, p_ref[clear] >= 0)
    both = clear & (p_ref >= 0)
    assert both.sum() > 50, "test rays should hit the mesh"
    np.testing.assert_allclose(t[both], t_ref[both], rtol=REL_T)
    # Where t is unique, so is the triangle.
    np.testing.assert_array_equal(prim[both], p_ref[both])


@pytest.fixture(scope="module")
def fandisk_reference(fandisk, fandisk_rays):
    o, d = fandisk_rays
    ref = brute_force(fandisk.vertices, fandisk.faces, o, d)
    return ref, _ambiguous(fandisk, o, d)


@pytest.mark.parametrize("kernel", ["watertight", "moller"])
def test_bvh_closest_hit_matches_float64_brute_force(fandisk, fandisk_bvh, fandisk_rays, fandisk_reference, kernel):
    ref, ambiguous = fandisk_reference
    hits = jc.closest_hit(fandisk_bvh, jc.Rays(*fandisk_rays), kernel=kernel)
    _assert_agree(hits, ref, ambiguous)
    # u, v reproduce the hit point.
    o, d = fandisk_rays
    hit = np.asarray(hits.prim) >= 0
    tri = np.asarray(fandisk.vertices, np.float64)[np.asarray(fandisk.faces)[np.asarray(hits.prim)[hit]]]
    u, v = np.asarray(hits.u)[hit, None], np.asarray(hits.v)[hit, None]
    point = (1 - u - v) * tri[:, 0] + u * tri[:, 1] + v * tri[:, 2]
    expected = o[hit] + np.asarray(hits.t)[hit, None] * d[hit]
    scale = np.linalg.norm(fandisk.bounds()[1] - fandisk.bounds()[0])
    np.testing.assert_allclose(point, expected, atol=1e-5 * scale)


@pytest.mark.xla_numerics
def test_bvh_equals_package_brute_force(fandisk_bvh, fandisk_brute, fandisk_rays):
    rays = jc.Rays(*(x[:256] for x in fandisk_rays))  # brute force is slow at fandisk's size
    a = jc.closest_hit(fandisk_bvh, rays)
    b = jc.closest_hit(fandisk_brute, rays)
    assert 50 < (np.asarray(a.prim) >= 0).sum() < 256
    # Same kernel, same float32 arithmetic: identical answers, bit for bit in t.
    np.testing.assert_array_equal(np.asarray(a.prim), np.asarray(b.prim))
    np.testing.assert_array_equal(np.asarray(a.t), np.asarray(b.t))
    np.testing.assert_array_equal(np.asarray(jc.any_hit(fandisk_bvh, rays)),
                                  np.asarray(jc.any_hit(fandisk_brute, rays)))


def test_any_hit_agrees_with_closest_hit_and_tmax(fandisk_bvh, fandisk_rays):
    o, d = fandisk_rays
    hits = jc.closest_hit(fandisk_bvh, jc.Rays(o, d))
    t = np.asarray(hits.t)
    np.testing.assert_array_equal(np.asarray(jc.any_hit(fandisk_bvh, jc.Rays(o, d))), np.isfinite(t))
    # Just before the closest hit nothing is hit; just after, something is.
    finite = np.isfinite(t)
    before = np.where(finite, t * (1 - 1e-4), 1.0)
    after = np.where(finite, t * (1 + 1e-4), 1.0)
    occluded_before = np.asarray(jc.any_hit(fandisk_bvh, jc.Rays(o, d, tmax=before)))
    occluded_after = np.asarray(jc.any_hit(fandisk_bvh, jc.Rays(o, d, tmax=after)))
    assert not occluded_before[finite].any()
    assert occluded_after[finite].all()


def test_soup_matches_float64_brute_force(soup, soup_rays):
    bvh = jc.BVH.build(soup, leaf_size=2)
    ref = brute_force(soup.vertices, soup.faces, *soup_rays)
    hits = jc.closest_hit(bvh, jc.Rays(*soup_rays))
    _assert_agree(hits, ref, _ambiguous(soup, *soup_rays))
    np.testing.assert_array_equal(np.asarray(jc.any_hit(bvh, jc.Rays(*soup_rays))),
                                  np.asarray(hits.prim) >= 0)


@pytest.mark.parametrize("leaf_size", [1, 8, 16])
def test_leaf_sizes_give_the_same_hits(soup, soup_rays, leaf_size):
    ref = jc.closest_hit(jc.BruteForce.build(soup), jc.Rays(*soup_rays))
    hits = jc.closest_hit(jc.BVH.build(soup, leaf_size=leaf_size), jc.Rays(*soup_rays))
    np.testing.assert_array_equal(np.asarray(hits.prim), np.asarray(ref.prim))


def test_matches_trimesh_ray_engine(fandisk_tm, fandisk_bvh, fandisk_rays, fandisk_reference):
    o, d = fandisk_rays
    _, ambiguous = fandisk_reference
    some = slice(0, 256)  # trimesh's NumPy engine takes 9 s for all of them
    engine = trimesh.ray.ray_triangle.RayMeshIntersector(fandisk_tm)
    first = engine.intersects_first(o[some], d[some])
    hits = jc.closest_hit(fandisk_bvh, jc.Rays(o, d))
    prim = np.asarray(hits.prim)[some]
    clear = ~ambiguous[some]
    assert (first[clear] >= 0).sum() > 50
    np.testing.assert_array_equal(prim[clear] >= 0, first[clear] >= 0)
    hit = clear & (first >= 0)
    np.testing.assert_array_equal(prim[hit], first[hit])


def test_single_triangle_mesh_and_tiny_batches():
    mesh = jc.Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    bvh = jc.BVH.build(mesh)
    rays = jc.Rays([[0.25, 0.25, 1.0]], [[0, 0, -1.0]])
    hits = jc.closest_hit(bvh, rays)
    assert int(hits.prim[0]) == 0
    np.testing.assert_allclose(float(hits.t[0]), 1.0, rtol=1e-6)
    np.testing.assert_allclose([float(hits.u[0]), float(hits.v[0])], [0.25, 0.25], rtol=1e-6)


def test_refit_follows_moved_vertices(fandisk, fandisk_bvh, fandisk_rays):
    shift = np.array([0.3, -0.2, 0.1]) * np.ptp(np.asarray(fandisk.vertices), axis=0)
    moved = np.asarray(fandisk.vertices) + shift
    o, d = fandisk_rays
    refit = jc.closest_hit(fandisk_bvh.refit(moved), jc.Rays(o, d))
    rebuilt = jc.closest_hit(jc.BVH.build(jc.Mesh(moved, fandisk.faces)), jc.Rays(o, d))
    np.testing.assert_array_equal(np.asarray(refit.prim), np.asarray(rebuilt.prim))
    np.testing.assert_allclose(np.asarray(refit.t), np.asarray(rebuilt.t), rtol=1e-6)
