"""jc.all_hits / jc.count_hits / jc.contains on jaxcast accelerators directly."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

import jaxcast as jc
from conftest import float32_ambiguity
from jaxcast.query import CONTAINS_DIRECTIONS
from jaxcast.testing import all_hits_reference, hit_distances, random_soup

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


@pytest.mark.xla_numerics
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


@pytest.mark.xla_numerics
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


@pytest.mark.xla_numerics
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


def _stack(point, direction, distances):
    """Squares (two triangles each, 0.4 wide) across the ray from ``point`` along
    ``direction``, one at each distance; the ray meets each inside a triangle (the
    squares' centres are off the ray, away from their diagonals)."""
    u = direction / np.linalg.norm(direction)
    a = np.cross(u, [0.0, 0.0, 1.0] if abs(u[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(u, a)
    vertices, faces = [], []
    for s in distances:
        c = point + s * u + 0.05 * a + 0.03 * b
        base = len(vertices)
        vertices += [c - 0.2 * a - 0.2 * b, c + 0.2 * a - 0.2 * b, c + 0.2 * a + 0.2 * b, c - 0.2 * a + 0.2 * b]
        faces += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
    return np.array(vertices), np.array(faces)


def test_containment_reports_undecided_points():
    """``containment().undecided`` where the three rays' votes tie, and only there.

    A closed sphere and, away from it, two gadgets built on jc.CONTAINS_DIRECTIONS: at P
    the first ray meets nothing (even: outside), the second one square (odd: inside),
    the third 33 squares (fills its max_hits = 32 slots: abstains), a tie; at Q every
    ray meets 32 squares, so all three abstain. Expected votes come from float64 crossing
    counts of the same rays (hit_distances) under the documented rule; points in and
    around the sphere are decided (undecided False, inside the truth)."""
    max_hits = 32  # contains' default
    p_tie, q_all = np.array([5.0, 0.0, 0.0]), np.array([-5.0, 0.0, 0.0])
    gap = np.arange(33) * 0.05 + 1.0
    parts = [trimesh.creation.icosphere(subdivisions=2)]
    for point, direction, distances in [(p_tie, CONTAINS_DIRECTIONS[1], gap[:1]),
                                        (p_tie, CONTAINS_DIRECTIONS[2], gap),
                                        *[(q_all, w, gap[:32]) for w in CONTAINS_DIRECTIONS]]:
        parts.append(trimesh.Trimesh(*_stack(point, direction, distances), process=False))
    tm = trimesh.util.concatenate(parts)
    mesh = jc.Mesh(tm.vertices.astype(np.float32), tm.faces)
    rng = np.random.default_rng(3)
    dirs = rng.normal(size=(N - 8, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    r = np.concatenate([rng.uniform(0, 0.85, (N - 8) // 2), rng.uniform(1.05, 2, (N - 8) // 2)])
    jitter = rng.uniform(-0.02, 0.02, (8, 3))
    points = np.vstack([dirs * r[:, None], p_tie + jitter[:4], q_all + jitter[4:]]).astype(np.float32)
    # The reference: float64 crossings (t > 0) of each point's three rays, the vote rule.
    v64, pts = np.asarray(mesh.vertices, np.float64), points.astype(np.float64)
    votes_in = np.zeros(N, int)
    votes_out = np.zeros(N, int)
    for w in CONTAINS_DIRECTIONS:
        w = np.broadcast_to(w / np.linalg.norm(w), pts.shape)
        count = np.isfinite(hit_distances(v64, tm.faces, pts, w, tmin=np.nextafter(0, 1))).sum(axis=1)
        amb = float32_ambiguity(v64, tm.faces, pts, w)
        assert not amb.crossings.any(), "a containment ray meets an edge: the reference is not sure"
        votes_in += (count % 2 == 1) & (count < max_hits)
        votes_out += (count % 2 == 0) & (count < max_hits)
    undecided_ref = votes_in == votes_out
    np.testing.assert_array_equal(undecided_ref, np.arange(N) >= N - 8)  # the gadgets work
    np.testing.assert_array_equal((votes_in + votes_out)[N - 8:], [2] * 4 + [0] * 4)
    got = jc.containment(jc.BVH.build(mesh), points)
    np.testing.assert_array_equal(np.asarray(got.undecided), undecided_ref)
    np.testing.assert_array_equal(np.asarray(got.inside)[:N - 8], r < 1)
    np.testing.assert_array_equal(np.asarray(got.inside)[N - 8:], False)  # undecided: outside
    np.testing.assert_array_equal(np.asarray(jc.contains(jc.BVH.build(mesh), points)),
                                  np.asarray(got.inside))
    # Through the solid-cell table (open sheets: shadows, saturated counts): the same votes.
    tabled = jc.containment(jc.BVH.build(mesh), points, table=True)
    np.testing.assert_array_equal(np.asarray(tabled.undecided), undecided_ref)
    np.testing.assert_array_equal(np.asarray(tabled.inside), np.asarray(got.inside))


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
