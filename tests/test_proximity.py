"""Point queries (closest point, distance, signed distance, and contains near the
surface) against float64 NumPy references: brute-force closest points and winding
numbers from jaxcast.testing."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import jaxcast as jc
from jaxcast.testing import closest_point as ref_closest, closest_point_triangles, load_trimesh, winding_number

N = 1024  # one point count, so compiled programs are shared


def _diag(tm) -> float:
    return float(np.linalg.norm(tm.bounds[1] - tm.bounds[0]))


def _mixed_points(tm, rng, n=N):
    """Points in a box 1.4x the mesh, within 1% of the diagonal of the surface, and
    exactly on vertices, edge midpoints and face centroids (float32)."""
    lo, hi = tm.bounds
    c, diag = (lo + hi) / 2, _diag(tm)
    k = n // 4
    box = c + rng.uniform(-0.7, 0.7, (k, 3)) * (hi - lo)
    s, _ = trimesh.sample.sample_surface(tm, k, seed=int(rng.integers(1 << 30)))
    near = s + rng.normal(size=s.shape) * 0.01 * diag / np.sqrt(3)
    f = tm.faces[rng.integers(0, len(tm.faces), k)]
    v = tm.vertices
    on = np.concatenate([v[f[: k // 3, 0]], (v[f[k // 3: 2 * k // 3, 0]] + v[f[k // 3: 2 * k // 3, 1]]) / 2,
                         v[f[2 * k // 3:]].mean(axis=1)])
    pts = np.concatenate([box, near, on])
    pts = np.concatenate([pts, c + rng.uniform(-0.7, 0.7, (n - len(pts), 3)) * (hi - lo)])
    return pts.astype(np.float32)


def _check_against_reference(tm, result, points, tol):
    diag = _diag(tm)
    _, d_ref, _ = ref_closest(tm.vertices, tm.faces, points)
    d = np.asarray(result.distance, np.float64)
    assert np.all(np.isfinite(d))
    assert np.max(np.abs(d - d_ref)) <= tol * diag
    # The reported face's own float64 distance is the reported distance.
    f = tm.faces[np.asarray(result.prim)]
    v = np.asarray(tm.vertices, np.float64)
    q = closest_point_triangles(points, v[f[:, 0]], v[f[:, 1]], v[f[:, 2]])
    assert np.max(np.abs(np.linalg.norm(q - points, axis=1) - d)) <= tol * diag
    # point = (1-u-v) v0 + u v1 + v v2, and it is the closest point.
    u, w = np.asarray(result.u, np.float64), np.asarray(result.v, np.float64)
    bary = (1 - u - w)[:, None] * v[f[:, 0]] + u[:, None] * v[f[:, 1]] + w[:, None] * v[f[:, 2]]
    assert np.max(np.abs(bary - np.asarray(result.point))) <= tol * diag
    assert np.max(np.abs(np.asarray(result.point, np.float64) - q)) <= 10 * tol * diag


@pytest.mark.xla_numerics
@pytest.mark.parametrize("which", ["bvh", pytest.param("brute", marks=pytest.mark.slow)])
def test_closest_point_matches_float64_reference(fandisk_tm, fandisk_bvh, fandisk_brute, which):
    accel = fandisk_bvh if which == "bvh" else fandisk_brute
    points = _mixed_points(fandisk_tm, np.random.default_rng(0))
    result = jc.closest_point(accel, points)
    _check_against_reference(fandisk_tm, result, points, 1e-6)
    np.testing.assert_allclose(jc.distance(accel, points), result.distance)


@pytest.mark.xla_numerics
def test_batches_larger_than_the_pool_keep_each_answer_on_its_point(fandisk_tm, fandisk_bvh):
    """Batches of more points than lanes are traced in Morton order and their answers
    scattered back: every field equals the one-pool answer bit for bit, and the
    float64 reference holds."""
    points = _mixed_points(fandisk_tm, np.random.default_rng(3))
    pooled = jc.closest_point(fandisk_bvh, points)
    sorted_ = jc.closest_point(fandisk_bvh, points, pool_size=64)
    for name in pooled._fields:
        np.testing.assert_array_equal(np.asarray(getattr(sorted_, name)),
                                      np.asarray(getattr(pooled, name)), err_msg=name)
    _check_against_reference(fandisk_tm, sorted_, points, 1e-6)


@pytest.mark.xla_numerics
def test_points_a_thousand_sizes_away(fandisk_tm, fandisk_bvh):
    rng = np.random.default_rng(1)
    lo, hi = fandisk_tm.bounds
    dirs = rng.normal(size=(N, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    points = ((lo + hi) / 2 + dirs * 1e3 * _diag(fandisk_tm)).astype(np.float32)
    d = np.asarray(jc.distance(fandisk_bvh, points), np.float64)
    _, d_ref, _ = ref_closest(fandisk_tm.vertices, fandisk_tm.faces, points)
    # A float32 distance of 1e3 diagonals resolves 6e-8 of itself: within 4 ulps.
    np.testing.assert_allclose(d, d_ref, rtol=4 * np.finfo(np.float32).eps)


def test_offset_mesh_with_frame(fandisk_tm):
    offset = np.array([1e6, -2e6, 1e6])
    world = fandisk_tm.vertices + offset
    frame = jc.Frame.around(world)
    bvh = jc.BVH.build(jc.Mesh(frame.to_local(world), fandisk_tm.faces))
    rng = np.random.default_rng(2)
    points_world = _mixed_points(fandisk_tm, rng).astype(np.float64) + offset
    local = frame.to_local(points_world)
    result = jc.closest_point(bvh, local)
    _, d_ref, _ = ref_closest(world, fandisk_tm.faces, points_world)
    assert np.max(np.abs(np.asarray(result.distance, np.float64) - d_ref)) <= 1e-5 * _diag(fandisk_tm)
    q_world = frame.to_world(result.point)
    assert np.max(np.abs(np.linalg.norm(q_world - points_world, axis=1) - d_ref)) <= 1e-5 * _diag(fandisk_tm)


@pytest.mark.xla_numerics
def test_degenerate_triangles_give_their_true_nearest_point():
    """Zero-area and near-zero-area triangles. Whether a point's projection falls inside
    a sliver must not be decided by rounding: barycentrics from the Gram system of two
    edges put points up to 1.25 units from these slivers onto their plane."""
    v = np.array([
        [0, 0, 0], [1, 0, 0], [0, 1, 0],          # a normal triangle
        [2, 0, 0], [3, 0, 0], [4, 0, 0],          # colinear
        [0, 2, 0], [0, 2, 0], [1, 3, 0],          # a repeated vertex
        [5, 5, 5], [5, 5, 5], [5, 5, 5],          # a point
        [0, 0, 3], [1e-4, 0, 3], [2, 1e-8, 3],    # a sliver
        [0, 4, 4], [1, 4 + 1e-6, 4], [2, 4, 4],   # a needle: an angle of nearly 180 degrees
        [4, 0, 2], [7, 1e-5, 2 + 1e-5], [5.5, 0, 2],  # a needle out of the axis planes
    ], np.float32)
    faces = np.arange(21).reshape(7, 3)
    tm = trimesh.Trimesh(v, faces, process=False)
    mesh = jc.Mesh(v, faces)
    rng = np.random.default_rng(3)
    points = rng.uniform(-1, 6, (N, 3)).astype(np.float32)
    points[:21] = v  # on every vertex
    for accel in (jc.BVH.build(mesh), jc.BruteForce.build(mesh)):
        result = jc.closest_point(accel, points)
        for field in result:
            assert np.all(np.isfinite(np.asarray(field)))
        _check_against_reference(tm, result, points, 1e-6)
        assert np.all(np.asarray(result.distance)[:21] == 0)


def test_max_distance_empty_batch_and_jit_nan(fandisk_tm, fandisk_bvh):
    points = _mixed_points(fandisk_tm, np.random.default_rng(0))
    full = jc.closest_point(fandisk_bvh, points)
    limit = float(np.median(full.distance))
    cut = jc.closest_point(fandisk_bvh, points, max_distance=limit)
    far = np.asarray(full.distance) > limit
    assert np.all(np.asarray(cut.prim)[far] == -1) and np.all(np.isinf(np.asarray(cut.distance)[far]))
    np.testing.assert_array_equal(np.asarray(cut.distance)[~far], np.asarray(full.distance)[~far])
    empty = jc.closest_point(fandisk_bvh, np.zeros((0, 3)))
    assert empty.point.shape == (0, 3) and empty.prim.shape == (0,)
    assert jc.signed_distance(fandisk_bvh, np.zeros((0, 3))).shape == (0,)
    bad = points.copy()
    bad[5] = np.nan
    out = jax.jit(lambda p: jc.closest_point(fandisk_bvh, p))(bad)
    assert int(out.prim[5]) == -1 and np.isinf(float(out.distance[5]))
    np.testing.assert_array_equal(np.delete(np.asarray(out.prim), 5), np.delete(np.asarray(full.prim), 5))


def test_bad_input_names_the_argument(fandisk_bvh, fandisk):
    with pytest.raises(ValueError, match="points"):
        jc.closest_point(fandisk_bvh, np.full((2, 3), np.nan))
    with pytest.raises(ValueError, match="points"):
        jc.signed_distance(fandisk_bvh, np.zeros((2, 2)))
    with pytest.raises(ValueError, match="max_distance"):
        jc.closest_point(fandisk_bvh, np.zeros((2, 3)), max_distance=-1.0)
    with pytest.raises(ValueError, match="max_distance"):
        jc.distance(fandisk_bvh, np.zeros((2, 3)), max_distance=np.zeros(3))
    with pytest.raises(ValueError, match="accel"):
        jc.closest_point(np.zeros(3), np.zeros((2, 3)))


def _pseudonormal_points(tm, rng, delta):
    """Points at ``delta`` off every kind of feature of a closed mesh, along its
    pseudonormal: vertices (angle-weighted), edge midpoints (sum of the two faces),
    face centroids; outside (+) and inside (-)."""
    v, f = np.asarray(tm.vertices, np.float64), tm.faces
    n = tm.face_normals
    vid = rng.choice(len(v), N // 8, replace=False)
    vn = np.zeros_like(v)
    angles = tm.face_angles
    for k in range(3):
        np.add.at(vn, f[:, k], n * angles[:, k:k + 1])
    vn /= np.linalg.norm(vn, axis=1, keepdims=True)
    edges = tm.face_adjacency_edges
    pick = rng.choice(len(edges), N // 8, replace=False)
    en = n[tm.face_adjacency[pick, 0]] + n[tm.face_adjacency[pick, 1]]
    en /= np.linalg.norm(en, axis=1, keepdims=True)
    fid = rng.choice(len(f), N // 4 - 2 * (N // 8), replace=False)
    base = np.concatenate([v[vid], v[edges[pick]].mean(axis=1), v[f[fid]].mean(axis=1)])
    normal = np.concatenate([vn[vid], en, n[fid]])
    scale = delta * _diag(tm)
    pts = np.concatenate([base + scale * normal, base - scale * normal])
    return np.concatenate([pts, base + scale * 0]).astype(np.float32)[:N]


@pytest.mark.xla_numerics
@pytest.mark.parametrize("name", ["fandisk", pytest.param("rocker-arm", marks=pytest.mark.slow)])
def test_sign_right_at_vertices_and_edges(name):
    tm = load_trimesh(name)
    bvh = jc.BVH.build(jc.Mesh.from_trimesh(tm))
    # 2e-6 of the diagonal: a few float32 steps of the coordinates, above the 1e-6 the
    # sign is guaranteed for (the points' own rounding is in the float64 truth).
    points = _pseudonormal_points(tm, np.random.default_rng(4), 2e-6)
    inside = winding_number(tm.vertices, tm.faces, points[: N // 2]) > 0.5
    sd = np.asarray(jc.signed_distance(bvh, points))
    np.testing.assert_array_equal(sd[: N // 2] < 0, inside)
    np.testing.assert_array_equal(np.asarray(jc.contains(bvh, points))[: N // 2], inside)
    # On the surface (the vertices, edge midpoints, centroids themselves): inside.
    assert np.all(np.asarray(jc.contains(bvh, points))[N // 2:])


@pytest.mark.xla_numerics
def test_contains_outside_points_closer_than_the_ray_tolerance_of_a_scan():
    """A point 2.4e-6 of the diagonal outside the rocker arm (a closed scan) came out
    inside: within 32 eps of the coordinate scale of the surface, contains took it for
    a point on the surface. The side of the nearest feature now decides there."""
    tm = load_trimesh("rocker-arm")
    bvh = jc.BVH.build(jc.Mesh.from_trimesh(tm))
    lo, hi = tm.bounds
    box = np.random.default_rng(0).uniform(lo, hi, (50000, 3)).astype(np.float32)
    rng = np.random.default_rng(5)
    s, face = trimesh.sample.sample_surface(tm, N // 2 - 1, seed=6)
    off = rng.uniform(1.05e-6, 2e-5, (len(s), 1)) * _diag(tm) * rng.choice([-1, 1], (len(s), 1))
    points = np.concatenate([box[45690:45691], s + off * tm.face_normals[face], box[:N // 2]]).astype(np.float32)
    truth = winding_number(tm.vertices, tm.faces, points) > 0.5
    assert not truth[0]
    np.testing.assert_array_equal(np.asarray(jc.contains(bvh, points)), truth)
    np.testing.assert_array_equal(np.asarray(jc.signed_distance(bvh, points)) < 0, truth)


@pytest.mark.xla_numerics
def test_signed_distance_magnitude_and_open_meshes(fandisk_tm, fandisk_bvh):
    points = _mixed_points(fandisk_tm, np.random.default_rng(7))
    sd = np.asarray(jc.signed_distance(fandisk_bvh, points))
    np.testing.assert_array_equal(np.abs(sd), np.asarray(jc.distance(fandisk_bvh, points)))
    # An open mesh (one square): the side of its faces.
    square = jc.BVH.build(jc.Mesh(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32),
                                  np.array([[0, 1, 2], [0, 2, 3]])))
    p = np.array([[0.5, 0.5, 1], [0.5, 0.5, -1], [2, 2, 0.5], [2, 2, -0.5]], np.float32)
    np.testing.assert_allclose(jc.signed_distance(square, p), [1, -1, np.sqrt(2.25), -np.sqrt(2.25)], rtol=1e-6)


@pytest.mark.xla_numerics
def test_vmap_over_batches_of_points(fandisk_tm, fandisk_bvh):
    """Sharded points are checked on two devices in test_sharding.py."""
    points = _mixed_points(fandisk_tm, np.random.default_rng(8)).reshape(2, N // 2, 3)
    batched = jax.vmap(lambda p: jc.distance(fandisk_bvh, p))(jnp.asarray(points))
    np.testing.assert_array_equal(batched.reshape(-1), jc.distance(fandisk_bvh, points.reshape(-1, 3)))


def _directional_difference(f, x, direction, eps=1e-6):
    x = np.asarray(x, np.float64)
    return (float(f(x + eps * direction)) - float(f(x - eps * direction))) / (2 * eps)


@pytest.mark.parametrize("wrt", ["points", "vertices"])
def test_gradients_match_finite_differences(wrt):
    with jax.enable_x64(True):
        tm = trimesh.creation.icosphere(subdivisions=1)
        rng = np.random.default_rng(9)
        vertices = np.asarray(tm.vertices * (1 + 0.1 * rng.uniform(size=(len(tm.vertices), 1))), np.float64)
        bvh = jc.BVH.build(jc.Mesh(vertices, tm.faces))
        # Off face interiors, edges and vertices, inside and out.
        f = tm.faces[rng.choice(len(tm.faces), 6, replace=False)]
        v = vertices
        base = np.concatenate([v[f].mean(axis=1), v[f[:, :2]].mean(axis=1), v[f[:, 0]]])
        points = base * rng.choice([0.7, 1.3], (len(base), 1))
        weights = rng.normal(size=(4, len(points)))

        def loss(x):
            verts, pts = (x, points) if wrt == "vertices" else (vertices, x)
            accel = bvh.refit(verts) if wrt == "vertices" else bvh
            r = jc.closest_point(accel, pts)
            sd = jc.signed_distance(accel, pts)
            return jnp.sum(weights[0] * r.distance + weights[1] * r.point[:, 0]
                           + weights[2] * r.point[:, 2] + weights[3] * sd)

        loss = jax.jit(loss)  # one compile for the differences, one for the gradient
        x = vertices if wrt == "vertices" else points
        g = np.asarray(jax.jit(jax.grad(loss))(jnp.asarray(x)))
        for _ in range(3):  # random directions: a full Jacobian would cost 2 calls per entry
            direction = rng.normal(size=x.shape)
            np.testing.assert_allclose(np.sum(g * direction),
                                       _directional_difference(loss, x, direction), rtol=1e-6)
        if wrt == "points":  # d distance / d point: the unit vector from the closest point
            r = jc.closest_point(bvh, points)
            unit = (points - np.asarray(r.point)) / np.asarray(r.distance)[:, None]
            gd = jax.jit(jax.grad(lambda p: jnp.sum(jc.distance(bvh, p))))(jnp.asarray(points))
            np.testing.assert_allclose(gd, unit, atol=1e-9)


@pytest.mark.parametrize("shape", ["icosphere", pytest.param("box", marks=pytest.mark.slow),
                                   pytest.param("annulus", marks=pytest.mark.slow)])
def test_trimesh_functions_agree_with_trimesh_proximity(shape):
    import trimesh.proximity as tp
    from jaxcast.trimesh import closest_point, signed_distance

    rng = np.random.default_rng(10)
    make = dict(icosphere=trimesh.creation.icosphere, box=trimesh.creation.box,
                annulus=lambda: trimesh.creation.annulus(r_min=0.5, r_max=1.0, height=0.4))
    for tm in (make[shape](),):
        lo, hi = tm.bounds
        p = rng.uniform(lo - 0.3 * (hi - lo), hi + 0.3 * (hi - lo), (200, 3))
        c0, d0, t0 = tp.closest_point(tm, p)
        c1, d1, t1 = closest_point(tm, p)
        np.testing.assert_allclose(d1, d0, atol=1e-12)
        np.testing.assert_allclose(c1, c0, atol=1e-12)
        # Ties (nearest to a shared edge or vertex) may name another face at that distance.
        tri = tm.vertices[tm.faces[t1]]
        own = closest_point_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2])
        np.testing.assert_allclose(np.linalg.norm(own - p, axis=1), d0, atol=1e-12)
        np.testing.assert_allclose(signed_distance(tm, p), tp.signed_distance(tm, p), atol=1e-12)
