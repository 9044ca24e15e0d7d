"""Hard numerical cases, each named after the failure it guards against."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

import jaxcast as jc
from conftest import ACCELERATORS, N_RAYS, chunked_rays, float32_ambiguity, two_spheres
from jaxcast.testing import brute_force, inside_points


def _vertex_and_edge_targets(tm: trimesh.Trimesh, n: int, rng) -> np.ndarray:
    verts = tm.vertices[rng.choice(len(tm.vertices), n // 2, replace=False)]
    edges = tm.edges_unique[rng.choice(len(tm.edges_unique), n - n // 2, replace=False)]
    mids = tm.vertices[edges].mean(axis=1)
    return np.concatenate([verts, mids])


@pytest.mark.xla_numerics
@pytest.mark.parametrize("mesh_name", ["icosphere", "fandisk"])
def test_rays_through_vertices_and_edges_do_not_leak_out_of_closed_meshes(mesh_name, fandisk_tm):
    """From inside a closed mesh, every ray must hit it, also when it is aimed exactly
    at a vertex or an edge midpoint, where a non-watertight test can slip between the
    neighbouring triangles (what Embree's default scene does 38-512 times per million
    such rays)."""
    rng = np.random.default_rng(3)
    tm = trimesh.creation.icosphere(subdivisions=3) if mesh_name == "icosphere" else fandisk_tm
    assert tm.is_watertight
    origins = np.zeros((1, 3)) if mesh_name == "icosphere" else inside_points(tm, 4, rng)
    targets = _vertex_and_edge_targets(tm, 256, rng)
    o = np.repeat(origins, len(targets), axis=0)
    d = np.tile(targets, (len(origins), 1)) - o
    mesh = jc.Mesh.from_trimesh(tm)
    bvh = jc.BVH.build(mesh)
    rays = jc.Rays(o.astype(np.float32), d.astype(np.float32))
    hits = jc.closest_hit(bvh, rays, kernel="watertight")
    assert np.all(np.asarray(hits.prim) >= 0), "watertight kernel leaked"
    assert np.all(np.asarray(jc.any_hit(bvh, rays, kernel="watertight")))
    if mesh_name == "icosphere":
        # Convex: the ray leaves exactly at the aimed-at point. (In a non-convex mesh a
        # ray may graze a vertex from inside without crossing and leave farther on.)
        np.testing.assert_allclose(np.asarray(hits.t), 1.0, rtol=1e-5)


def _entering_rays(tm: trimesh.Trimesh, n: int, rng):
    """``n`` rays from outside aimed exactly at vertices and at points of shared edges
    (midpoints and random points along them) of the closed ``tm``, each entering the
    solid there: its direction points into every face around the aimed-at feature.
    Returns float32 ``(origins, directions)`` with ``origin + direction`` the target."""
    edges = tm.edges_unique
    by_edge = {tuple(sorted(e)): f for e, f in zip(tm.face_adjacency_edges, tm.face_adjacency)}
    vertex_faces = [row[row >= 0] for row in tm.vertex_faces]
    out_o, out_d = [], []
    while sum(len(x) for x in out_o) < n:
        kind = rng.random(256)
        lam = np.where(kind < 0.5, 0.5, rng.uniform(0.05, 0.95, 256))
        pick_v = rng.integers(0, len(tm.vertices), 256)
        pick_e = rng.integers(0, len(edges), 256)
        at_vertex = kind < 0.3
        target = np.where(at_vertex[:, None], tm.vertices[pick_v],
                          (1 - lam)[:, None] * tm.vertices[edges[pick_e, 0]]
                          + lam[:, None] * tm.vertices[edges[pick_e, 1]])
        faces = [vertex_faces[v] if a else by_edge[tuple(sorted(edges[e]))]
                 for a, v, e in zip(at_vertex, pick_v, pick_e)]
        normal = np.array([tm.face_normals[f].mean(axis=0) for f in faces])
        w = normal / np.linalg.norm(normal, axis=1, keepdims=True) + 0.4 * rng.normal(size=(256, 3))
        d = -w / np.linalg.norm(w, axis=1, keepdims=True)
        # Entering: into every face around the feature, by a clear angle.
        enter = np.array([np.all(tm.face_normals[f] @ di < -0.1) for f, di in zip(faces, d)])
        origin = target - 2 * tm.scale * d
        out_o.append(origin[enter]), out_d.append((target - origin)[enter])
    o, d = np.concatenate(out_o)[:n], np.concatenate(out_d)[:n]
    return o.astype(np.float32), d.astype(np.float32)


def test_float32_ambiguity_flags_rays_at_vertices_and_edges_and_no_others():
    """The suite's filter of ambiguous rays (conftest.float32_ambiguity) is neither
    everything nor nothing: rays from outside an icosphere through exact vertices and
    edge midpoints are all ambiguous; rays through face centroids, and the same rays
    moved 1e-3 off the features, are clear."""
    tm = trimesh.creation.icosphere(subdivisions=2)
    rng = np.random.default_rng(0)
    o = rng.normal(size=(256, 3))
    o = 3 * o / np.linalg.norm(o, axis=1, keepdims=True)
    features = np.vstack([tm.vertices[:128], tm.vertices[tm.edges_unique[:128]].mean(axis=1)])
    at = float32_ambiguity(tm.vertices, tm.faces, o, features - o)
    assert at.crossings.all()
    assert 0.2 < at.closest.mean() < 0.8  # the nearest crossing is the feature about half the time
    centroids = tm.triangles_center[:256]
    assert not float32_ambiguity(tm.vertices, tm.faces, o, centroids - o).crossings.any()
    off = features + 1e-3 * rng.normal(size=features.shape)
    assert float32_ambiguity(tm.vertices, tm.faces, o, off - o).crossings.mean() < 0.05


# The contract's scene (two closed bumpy spheres crossing each other: the contract's
# compiled programs serve here too) and a box, whose faces lie in the planes grids and
# octrees split at.
WATERTIGHT_MESHES = {
    "two-spheres": lambda: trimesh.Trimesh(*two_spheres(), process=False),
    "box": lambda: trimesh.creation.box(extents=(1.0, 2.0, 0.5)).subdivide(),
}


@pytest.fixture(scope="module")
def watertight_cases():
    rng = np.random.default_rng(12)
    out = {}
    for name, make in WATERTIGHT_MESHES.items():
        tm = make()
        assert tm.is_watertight
        out[name] = (tm, jc.Mesh(tm.vertices.astype(np.float32), tm.faces), *_entering_rays(tm, N_RAYS, rng))
    return out


@pytest.mark.xla_numerics
@pytest.mark.parametrize("mesh_name", list(WATERTIGHT_MESHES))
@pytest.mark.parametrize("accel_name", [name for name, _ in ACCELERATORS])
def test_rays_into_vertices_and_edges_never_leak_on_any_accelerator(accel_name, mesh_name,
                                                                    watertight_cases):
    """Watertightness on every structure: 1024 rays from outside a closed mesh aimed
    exactly at vertices, edge midpoints and random points of shared edges (float32, so
    the ray passes within an ulp of the feature), each entering the solid there. Every
    one must hit, no farther than the aimed-at point (on the convex box: at it), in
    closest_hit and any_hit alike; a structure that drops a triangle near a cell or
    node boundary, or a kernel that lets a ray slip between two faces, misses."""
    tm, mesh, o, d = watertight_cases[mesh_name]
    accel = dict(ACCELERATORS)[accel_name](mesh)
    t, anyh = [], []
    for rays, k in chunked_rays(o, d):
        t.append(np.asarray(jc.closest_hit(accel, rays).t)[:k])
        anyh.append(np.asarray(jc.any_hit(accel, rays))[:k])
    t, anyh = np.concatenate(t), np.concatenate(anyh)
    leaked = np.flatnonzero(~np.isfinite(t))
    assert leaked.size == 0, f"{accel_name} leaked {leaked.size} of {t.size} rays (rays {leaked[:8]})"
    assert np.all(t <= 1 + 1e-5)
    if mesh_name == "box":
        np.testing.assert_allclose(t, 1.0, rtol=1e-5)
    assert anyh.all(), f"{accel_name} any_hit leaked {int((~anyh).sum())} of {anyh.size} rays"


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_axis_aligned_rays_with_signed_zero_components_hit_box_faces_and_edges(sign):
    """Slab tests compute (lo - o) / d; with d = +-0 and o exactly on a box face this
    is 0 * inf = NaN, which must not cull the box. Rays here run exactly in the planes
    of the box faces and through its edges."""
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    mesh = jc.Mesh.from_trimesh(box)
    bvh = jc.BVH.build(mesh)
    coords = np.array([-1.0, -0.5, 0.0, 0.5, 1.0])
    ys, zs = np.meshgrid(coords, coords, indexing="ij")
    o = np.stack([np.full(ys.size, -3.0), ys.ravel(), zs.ravel()], axis=1)
    # Direction +x with signed zeros in y and z.
    d = np.tile([1.0, sign * 0.0, sign * 0.0], (len(o), 1))
    assert np.all(np.signbit(d[:, 1]) == (sign < 0))
    hits = jc.closest_hit(bvh, jc.Rays(o, d))
    ref_t, ref_p, _, _ = brute_force(box.vertices, box.faces, o, d)
    # Every ray, including those in the y = +-1 and z = +-1 face planes, hits x = -1.
    assert np.all(np.isfinite(ref_t))
    np.testing.assert_array_equal(np.isfinite(np.asarray(hits.t)), np.isfinite(ref_t))
    np.testing.assert_allclose(np.asarray(hits.t), 2.0, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(jc.any_hit(bvh, jc.Rays(o, d))), True)
    # The reverse direction from the other side.
    hits = jc.closest_hit(bvh, jc.Rays(o * [-1, 1, 1], -d))
    np.testing.assert_allclose(np.asarray(hits.t), 2.0, rtol=1e-6)


def test_ray_starting_on_a_surface_with_tmin_does_not_hit_itself():
    """A ray leaving a surface point with tmin > 0 must not report the surface it
    starts on (self-intersection), and with tmin = 0 it reports it at t = 0."""
    plane = jc.Mesh([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0],
                     [-1, -1, 2], [1, -1, 2], [1, 1, 2]],
                    [[0, 1, 2], [0, 2, 3], [4, 5, 6]])
    bvh = jc.BVH.build(plane)
    o = np.array([[0.5, 0.25, 0.0], [-0.3, 0.2, 0.0]])
    d = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    hits = jc.closest_hit(bvh, jc.Rays(o, d, tmin=1e-4))
    np.testing.assert_array_equal(np.asarray(hits.prim), [2, -1])
    np.testing.assert_allclose(float(hits.t[0]), 2.0, rtol=1e-6)
    at_zero = jc.closest_hit(bvh, jc.Rays(o, d, tmin=0.0))
    np.testing.assert_array_equal(np.asarray(at_zero.prim) >= 0, True)
    assert np.all(np.asarray(at_zero.t) == 0)


def test_ray_in_the_plane_of_a_triangle_misses_without_nan():
    """A ray inside a triangle's plane crosses no area: determinant 0, reported as a
    miss, with no NaN leaking into t, u or v."""
    mesh = jc.Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    bvh = jc.BVH.build(mesh)
    o = np.array([[-1.0, 0.2, 0.0], [0.2, 0.2, 0.0], [-1.0, 0.0, 0.0]])
    d = np.array([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    for kernel in ("watertight", "moller"):
        hits = jc.closest_hit(bvh, jc.Rays(o, d), kernel=kernel)
        np.testing.assert_array_equal(np.asarray(hits.prim), -1)
        assert np.all(np.isinf(np.asarray(hits.t)))
        assert not np.isnan(np.asarray(hits.u)).any() and not np.isnan(np.asarray(hits.v)).any()


@pytest.mark.xla_numerics
def test_degenerate_triangles_are_never_hit_and_do_not_poison_neighbours():
    """Zero-area triangles (collinear or repeated vertices) have no interior: never a
    hit, and no NaN in the tree that would cull their real neighbours."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 2, 0], [0.5, 0.5, 0.0], [3, 0, 0]], float)
    faces = np.array([[0, 1, 2], [0, 3, 4], [1, 1, 1], [0, 1, 5]])  # 1-3 are degenerate
    bvh = jc.BVH.build(jc.Mesh(v, faces), leaf_size=1)
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.5, 3.5, size=(512, 2))
    o = np.concatenate([xy, np.ones((512, 1))], axis=1)
    d = np.tile([0.0, 0.0, -1.0], (512, 1))
    hits = jc.closest_hit(bvh, jc.Rays(o, d))
    prim = np.asarray(hits.prim)
    assert set(np.unique(prim)) <= {-1, 0}
    inside = (xy[:, 0] > 1e-3) & (xy[:, 1] > 1e-3) & (xy.sum(1) < 1 - 1e-3)
    np.testing.assert_array_equal(prim[inside], 0)
    assert np.all(prim[(xy.sum(1) > 1 + 1e-3) | (xy < -1e-3).any(1)] == -1)
    assert not np.isnan(np.asarray(hits.t)).any()


def test_tmin_tmax_select_layers():
    """Parallel planes at z = 1..4: [tmin, tmax] windows pick the right one, both ends
    inclusive for any_hit."""
    quads = []
    verts = []
    for k, z in enumerate([1.0, 2.0, 3.0, 4.0]):
        verts += [[-1, -1, z], [1, -1, z], [1, 1, z], [-1, 1, z]]
        quads += [[4 * k, 4 * k + 1, 4 * k + 2], [4 * k, 4 * k + 2, 4 * k + 3]]
    bvh = jc.BVH.build(jc.Mesh(np.array(verts), np.array(quads)))
    o = np.tile([0.1, 0.2, 0.0], (5, 1))
    d = np.tile([0.0, 0.0, 1.0], (5, 1))
    tmin = np.array([0.0, 1.5, 2.0, 3.5, 4.5])
    tmax = np.array([np.inf, np.inf, 2.0, 3.9, 9.0])
    hits = jc.closest_hit(bvh, jc.Rays(o, d, tmin=tmin, tmax=tmax))
    np.testing.assert_allclose(np.asarray(hits.t), [1.0, 2.0, 2.0, np.inf, np.inf])
    np.testing.assert_array_equal(np.asarray(jc.any_hit(bvh, jc.Rays(o, d, tmin=tmin, tmax=tmax))),
                                  [True, True, True, False, False])


@pytest.mark.xla_numerics
def test_grazing_rays_along_a_closed_mesh_agree_with_float64():
    """Rays nearly tangent to a sphere: hit/miss decided by tiny margins. Where the
    float64 answer is not ambiguous, float32 traversal must agree."""
    tm = trimesh.creation.icosphere(subdivisions=3)
    bvh = jc.BVH.build(jc.Mesh.from_trimesh(tm))
    rng = np.random.default_rng(5)
    n = 1024
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    perp = np.cross(d, rng.normal(size=(n, 3)))
    perp /= np.linalg.norm(perp, axis=1, keepdims=True)
    # Impact parameter close to the (inscribed) radius: grazing.
    b = rng.uniform(0.97, 1.0, size=(n, 1))
    o = perp * b - d * 3
    ref = brute_force(tm.vertices, tm.faces, o, d)
    grow = brute_force(tm.vertices, tm.faces, o, d, edge_tolerance=1e-4)
    shrink = brute_force(tm.vertices, tm.faces, o, d, edge_tolerance=-1e-4)
    clear = np.isfinite(grow[0]) == np.isfinite(shrink[0])
    hits = jc.closest_hit(bvh, jc.Rays(o, d))
    np.testing.assert_array_equal(np.isfinite(np.asarray(hits.t))[clear], np.isfinite(ref[0])[clear])
    both = clear & np.isfinite(ref[0])
    assert both.sum() > 100
    np.testing.assert_allclose(np.asarray(hits.t)[both], ref[0][both], rtol=1e-5)


@pytest.mark.parametrize("scale,offset", [(1e-3, 0.0), (1.0, 1e4), (1e3, 0.0)])
def test_scaled_and_offset_meshes_keep_their_hits(scale, offset):
    """Tiny, huge and far-from-origin scenes in float32 keep their hits: the kernels
    work relative to the ray origin, so what matters is the float32 input itself."""
    tm = trimesh.creation.icosphere(subdivisions=2)
    rng = np.random.default_rng(9)
    o = rng.normal(size=(1024, 3)) * 3
    d = rng.normal(size=(1024, 3)) * 0.3 - o
    base = jc.closest_hit(jc.BVH.build(jc.Mesh.from_trimesh(tm)), jc.Rays(o, d))
    moved = jc.Mesh(tm.vertices * scale + offset, tm.faces)
    # The reference sees the float32 inputs jaxcast sees (at 1e4, rounding the mesh
    # itself moves vertices by 1e-3 relative to its size), evaluated in float64.
    f32 = lambda x: np.asarray(x, np.float32).astype(np.float64)  # noqa: E731
    args = (f32(moved.vertices), tm.faces, f32(o * scale + offset), f32(d * scale))
    ref = brute_force(*args)
    # Rays whose answer survives growing and shrinking every triangle a little.
    grow, shrink = brute_force(*args, edge_tolerance=1e-3), brute_force(*args, edge_tolerance=-1e-3)
    sure = (ref[1] >= 0) & (grow[1] == ref[1]) & (shrink[1] == ref[1])
    assert sure.sum() > 200
    hits = jc.closest_hit(jc.BVH.build(moved), jc.Rays(args[2], args[3]))
    np.testing.assert_array_equal(np.asarray(hits.prim)[sure], ref[1][sure])
    np.testing.assert_allclose(np.asarray(hits.t)[sure], ref[0][sure], rtol=1e-5)
    if offset == 0:  # pure scaling: the same triangles as the unscaled scene
        np.testing.assert_array_equal(np.asarray(base.prim)[sure], ref[1][sure])


@pytest.mark.xla_numerics
def test_one_ray_alone_equals_the_same_ray_in_a_batch(fandisk_bvh, fandisk_rays):
    """Batching, lane refill and padding must not change a ray's answer."""
    o, d = fandisk_rays
    batch = jc.closest_hit(fandisk_bvh, jc.Rays(o, d))
    for i in (0, 17, 1023):
        alone = jc.closest_hit(fandisk_bvh, jc.Rays(o[i:i + 1], d[i:i + 1]))
        assert int(alone.prim[0]) == int(batch.prim[i])
        assert float(alone.t[0]) == float(batch.t[i])
    small_pool = jc.closest_hit(fandisk_bvh, jc.Rays(o, d), pool_size=100)
    np.testing.assert_array_equal(np.asarray(small_pool.prim), np.asarray(batch.prim))
    np.testing.assert_array_equal(np.asarray(small_pool.t), np.asarray(batch.t))


# --- the hard-case suite, property-based where it fits ---------------------------------
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


_PROPERTY = settings(max_examples=15, deadline=None, derandomize=True,
                     suppress_health_check=[HealthCheck.function_scoped_fixture,
                                            HealthCheck.too_slow])


@pytest.fixture(scope="module")
def icosphere():
    tm = trimesh.creation.icosphere(subdivisions=3)
    return tm, jc.BVH.build(jc.Mesh.from_trimesh(tm))


@pytest.mark.xla_numerics
@_PROPERTY
@given(seed=st.integers(0, 2**31 - 1), at_vertex=st.booleans())
def test_rays_through_vertices_and_edges_count_each_crossing_once(icosphere, seed, at_vertex):
    """Duplicate hits (trimesh's engine reports one crossing several times where a ray
    passes a shared vertex or edge): a line through a convex closed mesh crosses it
    exactly twice, whatever vertex or edge it is aimed through."""
    tm, bvh = icosphere
    rng = np.random.default_rng(seed)
    n = 64
    if at_vertex:
        targets = tm.vertices[rng.integers(0, len(tm.vertices), n)]
    else:
        targets = tm.vertices[tm.edges_unique[rng.integers(0, len(tm.edges_unique), n)]].mean(1)
    o = rng.normal(size=(n, 3))
    o = 3 * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = (targets - o).astype(np.float32)
    hits = jc.all_hits(bvh, jc.Rays(o.astype(np.float32), d), max_hits=4)
    count = np.asarray(hits.hit).sum(1)
    # A ray that only grazes the sphere at the aimed vertex or edge (tangent: the aim
    # point is the silhouette) may enter and leave there (two) or miss; it never counts 1
    # or 3. Every other ray crosses exactly twice.
    assert set(np.unique(count)) <= {0, 2}
    center_dist = np.linalg.norm(np.cross(o, d), axis=1) / np.linalg.norm(d, axis=1)
    assert np.all(count[center_dist < 0.9] == 2)


@pytest.mark.xla_numerics
@pytest.mark.parametrize("length", [2.0, 200.0])
def test_needle_and_sliver_triangles_close_a_surface_without_leaks(length):
    """Needles and slivers make Moller-Trumbore's u, v ill-conditioned; the watertight
    test still never lets a ray through their shared edges or vertices: a thin
    cylinder (radius 0.01) made of 2000 slivers of aspect ratio ``length / 6e-5`` (3e4
    and 3e6), rays from its axis at every vertex and edge midpoint. At 3e6 the paper's
    t (barycentric interpolation of the vertices' depths, +-100 around a hit at 0.12)
    cancelled to a negative value and rejected a hit the edge test had found, 1 ray in
    8002; t now comes from the plane."""
    k = 1000
    a = np.linspace(0, 2 * np.pi, k, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a)], 1) * 0.01
    v = np.concatenate([np.c_[ring, np.zeros(k)], np.c_[ring, np.full(k, length)],
                        [[0, 0, 0], [0, 0, length]]])
    i = np.arange(k)
    j = (i + 1) % k
    faces = np.concatenate([np.c_[i, j, k + j], np.c_[i, k + j, k + i],  # side slivers
                            np.c_[np.full(k, 2 * k), j, i], np.c_[np.full(k, 2 * k + 1), k + i, k + j]])
    tm = trimesh.Trimesh(v, faces, process=False)
    assert tm.is_watertight
    bvh = jc.BVH.build(jc.Mesh(v, faces))
    rng = np.random.default_rng(1)
    targets = np.concatenate([v, v[tm.edges_unique].mean(1)])
    o = np.c_[np.zeros((len(targets), 2)), rng.uniform(1, length - 1, len(targets))]
    rays = jc.Rays(o.astype(np.float32), (targets - o).astype(np.float32))
    assert np.all(np.asarray(jc.any_hit(bvh, rays, kernel="watertight")))
    # And single needles: hits inside them agree with float64 where the answer is clear.
    needle = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1e-4, 0]])
    nb = jc.BVH.build(jc.Mesh(needle, [[0, 1, 2]]))
    xy = np.c_[rng.uniform(0, 1, 4096), rng.uniform(-1e-4, 2e-4, 4096)]
    d = np.tile(np.float32([0.01, -0.003, -1]), (4096, 1))
    o = (np.c_[xy, np.zeros(4096)] - d).astype(np.float32)  # lands on xy at z = 0
    ref = brute_force(needle, [[0, 1, 2]], o, d)
    grow = brute_force(needle, [[0, 1, 2]], o, d, edge_tolerance=1e-3)
    shrink = brute_force(needle, [[0, 1, 2]], o, d, edge_tolerance=-1e-3)
    clear = np.isfinite(grow[0]) == np.isfinite(shrink[0])
    for kernel in ("watertight", "moller"):
        h = jc.closest_hit(nb, jc.Rays(o, d), kernel=kernel)
        np.testing.assert_array_equal((np.asarray(h.prim) >= 0)[clear], np.isfinite(ref[0])[clear])
        assert np.isfinite(ref[0][clear]).sum() > 100


def _clear_hits_vs_float64(vertices, faces, o, d, tol=1e-3):
    ref = brute_force(vertices, faces, o, d)
    grow = brute_force(vertices, faces, o, d, edge_tolerance=tol)
    shrink = brute_force(vertices, faces, o, d, edge_tolerance=-tol)
    return ref, (ref[1] >= 0) & (grow[1] == ref[1]) & (shrink[1] == ref[1])


def _rotation(q):
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@pytest.fixture(scope="module")
def rigid_probe():
    """A closed mesh (icosphere, 1280 faces) and rays whose answer is clear (survives
    growing and shrinking every triangle by 1e-3), with their float64 answers."""
    tm = trimesh.creation.icosphere(subdivisions=3)
    rng = np.random.default_rng(21)
    u = rng.normal(size=(256, 3))
    o = 3 * u / np.linalg.norm(u, axis=1, keepdims=True)
    d = rng.normal(size=(256, 3)) * 0.8 - o
    ref, sure = _clear_hits_vs_float64(tm.vertices, tm.faces, o, d)
    sure |= ref[1] < 0
    return tm, o[sure], d[sure], ref[0][sure], ref[1][sure]


@_PROPERTY
@given(q=st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: np.linalg.norm(q) > 0.1),
       shift=st.tuples(*[st.floats(-100, 100)] * 3))
def test_random_rigid_transforms_give_the_same_hits(rigid_probe, q, shift):
    """Rotating and moving mesh and rays together (in float64, then rounded to float32)
    changes no clear answer: which triangle, and t within float32 rounding."""
    tm, o, d, t_ref, p_ref = rigid_probe
    rot = _rotation(q)
    move = lambda x: x @ rot.T + np.asarray(shift)  # noqa: E731
    mesh = jc.Mesh(move(tm.vertices).astype(np.float32), tm.faces)
    rays = jc.Rays(move(o).astype(np.float32), (d @ rot.T).astype(np.float32))
    hits = jc.closest_hit(jc.BruteForce.build(mesh), rays)  # one layout: one compile
    np.testing.assert_array_equal(np.asarray(hits.prim), p_ref)
    hit = p_ref >= 0
    np.testing.assert_allclose(np.asarray(hits.t)[hit], t_ref[hit], rtol=1e-4)


@pytest.mark.xla_numerics
@pytest.mark.parametrize("pool_size", [1, 37, 2048])
def test_results_do_not_depend_on_batch_order_or_pool_size(fandisk_bvh, fandisk_rays, pool_size):
    """Lane refill and chunking must not change a ray's answer, bit for bit: shuffled
    batches and pool sizes from 1 lane to all rays give the same hits."""
    o, d = fandisk_rays
    base = jc.closest_hit(fandisk_bvh, jc.Rays(o, d))
    perm = np.random.default_rng(pool_size).permutation(len(o))
    shuffled = jc.closest_hit(fandisk_bvh, jc.Rays(o[perm], d[perm]), pool_size=pool_size)
    inv = np.argsort(perm)
    for a, b in zip(base, shuffled):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[inv])
    anyh = jc.any_hit(fandisk_bvh, jc.Rays(o[perm], d[perm]), pool_size=pool_size)
    np.testing.assert_array_equal(np.asarray(anyh)[inv], np.asarray(base.prim) >= 0)


@pytest.mark.parametrize("lanes", [1, 31, 32, 33, 1025, 70_001])
def test_lane_refill_prefix_count_is_exact_cumsum(lanes):
    """The refill's block-matrix prefix count must equal cumsum for every pool size,
    including sizes that are not multiples of its 32-lane blocks and pools deep enough
    to recurse twice."""
    from jaxcast.query.driver import _running_count

    mask = np.random.default_rng(lanes).random(lanes) < 0.4
    np.testing.assert_array_equal(np.asarray(_running_count(mask)), np.cumsum(mask))


def test_survey_coordinates_near_1e6_keep_their_hits_in_float32():
    """Hits lost at huge coordinates (a trimesh/Embree complaint with survey data): a
    10 m sphere at (1e6, -2e6, 5e5), rays from 40 m away, all float32. Against the same
    float32 inputs in float64 every clear hit is kept; against the exact (unrounded)
    geometry the float32 *inputs* are 0.06 m off and about 2% of the rays change answer,
    which only relative coordinates (:class:`jaxcast.Frame`) avoid."""
    tm = trimesh.creation.icosphere(subdivisions=2)
    anchor = np.array([1e6, -2e6, 5e5])
    v = tm.vertices * 10 + anchor
    rng = np.random.default_rng(6)
    u = rng.normal(size=(1024, 3))
    o = anchor + 40 * u / np.linalg.norm(u, axis=1, keepdims=True)
    d = anchor + rng.normal(size=(1024, 3)) * 6 - o
    f32 = lambda x: np.asarray(x, np.float32).astype(np.float64)  # noqa: E731
    ref, sure = _clear_hits_vs_float64(f32(v), tm.faces, f32(o), f32(d))
    assert sure.sum() > 500
    hits = jc.closest_hit(jc.BVH.build(jc.Mesh(f32(v).astype(np.float32), tm.faces)),
                          jc.Rays(f32(o).astype(np.float32), f32(d).astype(np.float32)))
    np.testing.assert_array_equal(np.asarray(hits.prim)[sure], ref[1][sure])
    np.testing.assert_allclose(np.asarray(hits.t)[sure], ref[0][sure], rtol=1e-5)
    # Relative coordinates: subtract an anchor in float64 on the host, then round.
    exact, sure_exact = _clear_hits_vs_float64(v, tm.faces, o, d)
    frame = jc.Frame.around(v)
    rel = jc.closest_hit(jc.BVH.build(jc.Mesh(frame.to_local(v), tm.faces)),
                         jc.Rays(frame.to_local(o), d.astype(np.float32)))
    np.testing.assert_array_equal(np.asarray(rel.prim)[sure_exact], exact[1][sure_exact])
    np.testing.assert_allclose(np.asarray(rel.t)[sure_exact], exact[0][sure_exact], rtol=1e-5)
    lost = np.asarray(hits.prim)[sure_exact] != exact[1][sure_exact]
    assert lost.sum() > 0  # what rounding the world coordinates costs (documented)


def test_tiny_mesh_seen_from_far_keeps_its_hits_in_float32():
    """A 1 mm box from 10 m (tiny meshes: lost or duplicated hits in other engines):
    every ray aimed inside a face hits it at the right distance, and each ray through
    the box counts exactly two crossings."""
    box = trimesh.creation.box(extents=(1e-3, 1e-3, 1e-3))
    bvh = jc.BVH.build(jc.Mesh(box.vertices.astype(np.float32), box.faces))
    rng = np.random.default_rng(8)
    u = rng.normal(size=(1024, 3))
    o = 10 * u / np.linalg.norm(u, axis=1, keepdims=True)
    target = rng.uniform(-4e-4, 4e-4, size=(1024, 3))  # well inside the box
    d = target - o
    f32 = lambda x: np.asarray(x, np.float32).astype(np.float64)  # noqa: E731
    ref = brute_force(box.vertices, box.faces, f32(o), f32(d))
    assert np.all(np.isfinite(ref[0]))
    rays = jc.Rays(f32(o).astype(np.float32), f32(d).astype(np.float32))
    hits = jc.closest_hit(bvh, rays)
    np.testing.assert_array_equal(np.asarray(hits.prim) >= 0, True)
    np.testing.assert_allclose(np.asarray(hits.t), ref[0], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(jc.all_hits(bvh, rays, max_hits=4).hit).sum(1), 2)
