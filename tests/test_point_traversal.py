"""Point queries through every accelerator's point traversal: the Grid, Octree and BSP
walks, with the BVH and brute force as controls, against float64 NumPy references
(:mod:`jaxcast.testing`) for points inside the mesh's box, outside it, a thousand
diagonals away, on vertices and edges and near the surface.

Every query runs on ``N`` points, so each structure compiles one program per query and
mesh; structures are built once per session (:func:`built`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcast as jc
from conftest import ACCELERATORS
from jaxcast.accel.morton import sorting_order
from jaxcast.testing import closest_point as reference_closest_point
from jaxcast.testing import closest_point_triangles, winding_number

N = 1024  # points per query, as in the rest of the suite
EPS32 = float(np.finfo(np.float32).eps)
# Distances agree with float64 to this many ulps of the coordinate scale (the mesh's
# largest coordinate plus the point's): the triangle test's own rounding.
DISTANCE_ULPS = 8
FAR = 1e3  # "far away": this many diagonals from the mesh's centre
SURFACE_OFFSET = 1e-3  # near-surface points: this fraction of the diagonal off a face

NEW = ("grid", "octree", "bsp")  # the point traversals under test
CONTROLS = ("bvh", "brute")


_BUILDERS = dict(ACCELERATORS)
_BUILT: dict = {}


def built(structure: str, mesh_name: str, mesh: jc.Mesh):
    """The ``structure`` (a name of ``conftest.ACCELERATORS``) over ``mesh``, built once."""
    key = (structure, mesh_name)
    if key not in _BUILT:
        _BUILT[key] = _BUILDERS[structure](mesh)
    return _BUILT[key]


@pytest.fixture(scope="session")
def meshes(fandisk, soup):
    return {"fandisk": fandisk, "soup": soup}


def _arrays(mesh: jc.Mesh):
    """The mesh as the queries see it: float64 copies of its (float32) vertices."""
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces)


#: probe_points' groups of N // 8 points each, in order (the rest are "inside" too).
GROUPS = ("inside", "inside", "around", "far", "on_vertex", "on_edge", "near")


def group(name: str) -> np.ndarray:
    """``(N,)`` bool: the points of :func:`probe_points` in group ``name``."""
    k = N // 8
    mask = np.zeros(N, bool)
    for i, g in enumerate(GROUPS):
        mask[i * k:(i + 1) * k] = g == name
    return mask


def probe_points(mesh: jc.Mesh, rng: np.random.Generator) -> np.ndarray:
    """``(N, 3)`` float32 points in the groups of :data:`GROUPS`: uniform in the mesh's
    box, in a box three times its size, a thousand diagonals away, exactly on vertices,
    on edge midpoints, and near faces (both sides)."""
    v, f = _arrays(mesh)
    lo, hi = v.min(axis=0), v.max(axis=0)
    centre, diag = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    k = N // 8
    inside = rng.uniform(lo, hi, (2 * k, 3))
    around = centre + rng.uniform(-1.5, 1.5, (k, 3)) * (hi - lo)
    direction = rng.normal(size=(k, 3))
    far = centre + FAR * diag * direction / np.linalg.norm(direction, axis=1, keepdims=True)
    corners = v[f[rng.integers(0, len(f), (3 * k,))]]  # (3k, 3, 3)
    on_vertex = corners[:k, 0]
    on_edge = (corners[k:2 * k, 0] + corners[k:2 * k, 1]) / 2
    w = rng.dirichlet(np.ones(3), k)
    tri = corners[2 * k:]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    side = rng.choice([-1.0, 1.0], (k, 1)) * SURFACE_OFFSET * diag
    near = np.einsum("kc,kcd->kd", w, tri) + side * normal
    points = np.concatenate([inside, around, far, on_vertex, on_edge, near])
    return np.concatenate([points, rng.uniform(lo, hi, (N - len(points), 3))]).astype(np.float32)


_REFERENCES: dict = {}


def reference(mesh_name: str, mesh: jc.Mesh):
    """``(points, distance, tolerance, inside)`` for :func:`probe_points` of the mesh,
    computed once: the float64 nearest distance of each float32 point, its rounding
    tolerance, and whether the point is inside (float64 winding number above 1/2)."""
    if mesh_name not in _REFERENCES:
        v, f = _arrays(mesh)
        points = probe_points(mesh, np.random.default_rng(11))
        _, d_ref, _ = reference_closest_point(v, f, points)
        scale = np.abs(v).max() + np.abs(points.astype(np.float64)).max(axis=1)
        inside = winding_number(v, f, points) > 0.5
        _REFERENCES[mesh_name] = points, d_ref, DISTANCE_ULPS * EPS32 * scale, inside
    return _REFERENCES[mesh_name]


# The sweeps (brute force, and the BSP's point traversal) run on the soup only: on
# fandisk they cost the most and test nothing more.
SWEEPS = ("brute", "bsp")
CLOSEST_POINT_CASES = [(s, m) for s in NEW + CONTROLS for m in ("fandisk", "soup")
                       if m == "soup" or s not in SWEEPS]


@pytest.mark.xla_numerics
@pytest.mark.parametrize("structure, mesh_name", CLOSEST_POINT_CASES)
def test_closest_point_equals_the_float64_reference(meshes, structure, mesh_name):
    """Inside, outside, far, on vertices and edges, near faces: the distance is the
    float64 nearest distance to rounding; the reported face is that far (in float64)
    and ``point`` is its barycentric combination ``u, v``."""
    mesh = meshes[mesh_name]
    points, d_ref, tol, _ = reference(mesh_name, mesh)
    result = jc.closest_point(built(structure, mesh_name, mesh), points)
    d = np.asarray(result.distance, np.float64)
    off = np.flatnonzero(~(np.abs(d - d_ref) <= tol))
    assert off.size == 0, f"{off.size} points off the float64 distance (points {off[:8]}: " \
                          f"{d[off[:8]]} vs {d_ref[off[:8]]})"
    v, f = _arrays(mesh)
    prim = np.asarray(result.prim)
    assert np.all((prim >= 0) & (prim < len(f)))
    a, b, c = (v[f[prim, k]] for k in range(3))
    own = np.linalg.norm(closest_point_triangles(points, a, b, c) - points, axis=1)
    assert np.all(np.abs(own - d) <= tol), "the reported face is not at the reported distance"
    u, w = (np.asarray(x, np.float64)[:, None] for x in (result.u, result.v))
    bary = (1 - u - w) * a + u * b + w * c
    assert np.all(np.abs(bary - np.asarray(result.point, np.float64)) <= tol[:, None])
    assert np.all(d[group("on_vertex")] == 0)


@pytest.mark.parametrize("structure", list(NEW))
def test_max_distance_finds_only_what_is_within(meshes, structure):
    """A per-point limit just below the nearest distance finds nothing (``prim = -1``,
    ``inf``), just above it finds the nearest, as without a limit."""
    mesh = meshes["soup"]
    points, d_ref, tol, _ = reference("soup", mesh)
    accel = built(structure, "soup", mesh)
    rng = np.random.default_rng(12)
    short = (rng.uniform(size=N) < 0.5) & (d_ref > 2 * tol)  # something lies that far
    limit = np.where(short, 0.999 * d_ref - 2 * tol, 1.001 * d_ref + 2 * tol)
    cut = jc.closest_point(accel, points, max_distance=limit.astype(np.float32))
    assert np.all(np.asarray(cut.prim)[short] == -1)
    assert np.all(np.isinf(np.asarray(cut.distance)[short]))
    assert np.all(np.isinf(np.asarray(cut.point)[short]))
    full = jc.closest_point(accel, points)
    assert np.all(np.abs(np.asarray(full.distance, np.float64) - d_ref) <= tol)
    for field in ("distance", "prim", "u", "v"):
        np.testing.assert_array_equal(np.asarray(getattr(cut, field))[~short],
                                      np.asarray(getattr(full, field))[~short], err_msg=field)


@pytest.mark.parametrize("structure", list(NEW))
def test_signed_distance_sign_is_inside_outside(meshes, structure):
    """On a closed mesh: negative exactly inside (the float64 winding number), for
    points near faces on both sides and all over the box and around it; its magnitude
    is the distance. The sign is not checked on vertices and edges (where inside and
    outside meet); far points are left to the closest-point test."""
    mesh = meshes["fandisk"]
    points, d_ref, tol, inside = reference("fandisk", mesh)
    keep = ~group("far")
    sd = np.asarray(jc.signed_distance(built(structure, "fandisk", mesh), points[keep]), np.float64)
    assert np.all(np.abs(np.abs(sd) - d_ref[keep]) <= tol[keep])
    off_surface = d_ref[keep] > 1e3 * tol[keep]
    assert 0 < inside[keep][off_surface].sum() < off_surface.sum()
    np.testing.assert_array_equal(sd[off_surface] < 0, inside[keep][off_surface])


@pytest.mark.parametrize("structure", list(NEW))
def test_distance_gradient_matches_finite_differences(soup, structure):
    """``grad`` of the distance with respect to the points (float64) is the central
    difference along a random direction per point, and the unit vector from the
    float64 closest point: the traversal found the nearest triangle, whose smooth
    distance carries the gradient."""
    step = 1e-6
    with jax.enable_x64(True):
        v, f = _arrays(soup)
        accel = _BUILDERS[structure](jc.Mesh(v, f))
        rng = np.random.default_rng(13)
        lo, hi = v.min(axis=0), v.max(axis=0)
        points = rng.uniform(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo), (N, 3))
        q_ref, d_ref, _ = reference_closest_point(v, f, points)
        direction = rng.normal(size=(N, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        distance = jax.jit(lambda p: jc.distance(accel, p))
        grad = np.asarray(jax.jit(jax.grad(lambda p: jnp.sum(jc.distance(accel, p))))(points))
        diff = (np.asarray(distance(points + step * direction))
                - np.asarray(distance(points - step * direction))) / (2 * step)
        np.testing.assert_allclose(np.sum(grad * direction, axis=1), diff, atol=1e-6)
        np.testing.assert_allclose(grad, (points - q_ref) / d_ref[:, None], atol=1e-9)


def test_bvh_guess_grid_holds_valid_rows_near_each_cell(fandisk):
    """The BVH's first guesses (tested before its walk, so any rows give exact answers)
    are rows of its table, and each cell's rows hold a centroid near the cell's centre
    against a NumPy brute force over all centroids: jump flooding keeps one centroid
    per filled cell, so at most a cell's diagonal farther than the nearest, and for most
    cells the nearest itself."""
    from jaxcast.accel.bvh import GUESS_ROWS, _QUEUE_BITS, _point_guess_grid

    coords = np.asarray(built("bvh", "fandisk", fandisk).triangles.coords, np.float64)
    g = 8
    queues, frame = _point_guess_grid(coords.astype(np.float32), g)
    start, count = queues >> _QUEUE_BITS, queues & ((1 << _QUEUE_BITS) - 1)
    assert queues.shape == (g ** 3,)
    assert np.all(count == GUESS_ROWS) and np.all(start >= 0)
    assert np.all(start + count <= len(coords))
    cent = coords.reshape(-1, 3, 3).mean(axis=1)
    lo, per_unit = frame.astype(np.float64)
    axis = np.arange(g) + 0.5
    centres = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3) / per_unit + lo
    d2 = ((centres[:, None, :] - cent[None]) ** 2).sum(-1)  # (g**3, F)
    window = start[:, None] + np.arange(GUESS_ROWS)
    held = np.sqrt(np.take_along_axis(d2, window, axis=1).min(axis=1))
    nearest = np.sqrt(d2.min(axis=1))
    cell_diagonal = np.linalg.norm(1 / per_unit)
    assert np.all(held <= nearest + cell_diagonal * (1 + 1e-6))
    assert np.median(held / nearest) < 1 + 1e-6


@pytest.mark.parametrize("n", [1, 2, 1000, (1 << 17) + 3])
def test_sorting_order_equals_a_stable_argsort(n):
    """Two and three passes of one-key sorts (17 and 18 index bits), ties included."""
    rng = np.random.default_rng(n)
    code = rng.integers(0, 1 << 30, n, dtype=np.uint32)
    code[: n // 3] = code[0]  # a run of equal codes: ties must stay in index order
    code[n // 3: n // 2] = rng.integers(0, 4, n // 2 - n // 3)  # low digits only
    order = np.asarray(jax.jit(sorting_order)(jnp.asarray(code)))
    np.testing.assert_array_equal(order, np.argsort(code, kind="stable"))
