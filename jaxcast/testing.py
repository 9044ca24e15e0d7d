"""Test helpers: independent float64 references, random rays and soups, test meshes.

Shared by the test suite and the benchmarks (both import this module), and usable to
check an accelerator of your own. Everything here is plain NumPy in float64, written
from the textbook formulas and sharing no code with the package's kernels, builds or
queries, so a bug there cannot hide in its own reference. None of it is fast: the
brute forces test every ray against every triangle.

=============================  =========================================================
helper                         what it gives
=============================  =========================================================
:func:`brute_force`            closest hit of every ray: ``(t, prim, u, v)``
:func:`hit_distances`          ``(R, F)`` distance of every ray to every triangle
:func:`all_hits_reference`     every hit distance per ray, sorted (a list of arrays)
:func:`random_rays`            rays from a shell around a box towards its centre
:func:`random_box_rays`        rays from a sphere around a box towards points inside it
:func:`random_soup`            random overlapping, intersecting triangles
:func:`inside_points`          points strictly inside a closed mesh (float64 parity)
:func:`triangle_box_overlap`   triangle/box overlap by a 2D linear program (not SAT)
:func:`load_trimesh`           the shipped meshes (``fandisk``, ``rocker-arm``, ``spot``)
=============================  =========================================================

The test meshes ship with the package (:data:`DATA_DIR`), so everything here works
from an installed package as from a source checkout.
"""

from __future__ import annotations

import gzip
import io
import os
from typing import Any

import numpy as np

__all__ = ["brute_force", "hit_distances", "all_hits_reference", "random_rays",
           "random_box_rays", "random_soup", "inside_points", "triangle_box_overlap",
           "load_trimesh", "DATA_DIR", "float64_inputs", "closest_point", "closest_point_triangles",
           "winding_number"]


# --- meshes -----------------------------------------------------------------------------
#: Where the package keeps its meshes (``spot``, ``fandisk``, ``rocker-arm``).
DATA_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data")


def load_trimesh(name: str, data_dir: str | os.PathLike | None = None):
    """A mesh ``<data_dir>/<name>.obj.gz`` as an unprocessed ``trimesh.Trimesh`` (vertex
    and face order as in the file). ``data_dir``: default :data:`DATA_DIR`, the meshes
    that ship with the package (``fandisk``, ``rocker-arm``, ``spot``)."""
    import trimesh

    folder = DATA_DIR if data_dir is None else os.fspath(data_dir)
    with gzip.open(os.path.join(folder, f"{name}.obj.gz"), "rb") as f:
        return trimesh.load(io.BytesIO(f.read()), file_type="obj", process=False)


# --- ray/triangle references --------------------------------------------------------------
def _intersect(v0, e1, e2, o, d):
    """Cramer's rule for rays ``(R, 1, 3)`` against triangles ``(F, 3)``: ``(t, u, w,
    det)``, each ``(R, F)``. No culling: both sides."""
    p = np.cross(d, e2[None])
    det = np.einsum("rfk,fk->rf", p, e1)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv = 1.0 / det
        sv = o - v0[None]
        u = np.einsum("rfk,rfk->rf", sv, p) * inv
        q = np.cross(sv, e1[None])
        w = np.einsum("rfk,rfk->rf", np.broadcast_to(d, q.shape), q) * inv
        t = np.einsum("fk,rfk->rf", e2, q) * inv
    return t, u, w, det


def float64_inputs(vertices, faces, origins, directions, tmin, tmax):
    """``(vertices (V, 3), faces (F, 3), origins (N, 3), directions (N, 3), tmin (N,),
    tmax (N,))`` as float64 arrays (``tmin``, ``tmax`` broadcast from scalars)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces).reshape(-1, 3)
    o = np.asarray(origins, np.float64).reshape(-1, 3)
    d = np.asarray(directions, np.float64).reshape(-1, 3)
    n = o.shape[0]
    tmin = np.broadcast_to(np.asarray(tmin, np.float64), (n,))
    tmax = np.broadcast_to(np.asarray(tmax, np.float64), (n,))
    return v, f, o, d, tmin, tmax


def _prepare(vertices, faces, origins, directions, tmin, tmax):
    v, f, o, d, tmin, tmax = float64_inputs(vertices, faces, origins, directions, tmin, tmax)
    v0, v1, v2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return v0, v1 - v0, v2 - v0, o, d, tmin, tmax


# Ray (or point) against triangle pairs per NumPy temporary of the references: arrays of
# this many float64 elements stay in the CPU's caches, which runs several times faster
# than chunks that do not (benchmarks/README.md, "Test references").
CHUNK_PAIRS = 1 << 16


def _rows_per_chunk(chunk: int | None, triangles: int) -> int:
    """``chunk``, or by default the rows whose pairs with ``triangles`` fill
    :data:`CHUNK_PAIRS`."""
    return chunk if chunk is not None else max(1, CHUNK_PAIRS // max(triangles, 1))


def _chunks(v0, e1, e2, o, d, tmin, tmax, chunk, edge_tolerance):
    """Per chunk of rays: ``(start, t, u, w)`` with ``t = inf`` where a ray misses."""
    tol = edge_tolerance
    for s in range(0, o.shape[0], chunk):
        t, u, w, det = _intersect(v0, e1, e2, o[s:s + chunk, None, :], d[s:s + chunk, None, :])
        with np.errstate(invalid="ignore"):
            ok = (det != 0) & (u >= -tol) & (w >= -tol) & (u + w <= 1 + tol)
            ok &= (t >= tmin[s:s + chunk, None]) & (t <= tmax[s:s + chunk, None])
        yield s, np.where(ok, t, np.inf), u, w


def brute_force(vertices, faces, origins, directions, tmin=0.0, tmax=np.inf,
                chunk=None, edge_tolerance=0.0):
    """Closest hit of every ray against every triangle, float64 (``chunk`` rays at a
    time; default: from :data:`CHUNK_PAIRS`).

    Plane intersection plus inside test by barycentrics (Cramer's rule), computed in
    float64 from the inputs. A hit needs ``u, v, 1-u-v >= -edge_tolerance`` (a positive
    tolerance grows every triangle, a negative one shrinks it) and ``tmin <= t <= tmax``
    (scalars or ``(N,)``). Of equal distances the lowest face index wins.

    Returns ``(t, prim, u, v)`` ``(N,)`` each; misses have ``t = inf, prim = -1``,
    ``u = v = 0``.
    """
    v0, e1, e2, o, d, tmin, tmax = _prepare(vertices, faces, origins, directions, tmin, tmax)
    chunk = _rows_per_chunk(chunk, v0.shape[0])
    n = o.shape[0]
    best_t = np.full(n, np.inf)
    best_p = np.full(n, -1, np.int64)
    best_u = np.zeros(n)
    best_v = np.zeros(n)
    for s, t, u, w in _chunks(v0, e1, e2, o, d, tmin, tmax, chunk, edge_tolerance):
        k = np.argmin(t, axis=1)
        rows = np.arange(k.size)
        tk = t[rows, k]
        hit = np.isfinite(tk)
        best_t[s:s + chunk] = tk
        best_p[s:s + chunk] = np.where(hit, k, -1)
        best_u[s:s + chunk] = np.where(hit, u[rows, k], 0)
        best_v[s:s + chunk] = np.where(hit, w[rows, k], 0)
    return best_t, best_p, best_u, best_v


def hit_distances(vertices, faces, origins, directions, tmin=0.0, tmax=np.inf, chunk=None,
                  edge_tolerance=0.0) -> np.ndarray:
    """``(N, F)`` float64 distance of every ray to every triangle, ``inf`` where it
    misses; the hit rule is :func:`brute_force`'s (``tmin <= t <= tmax``; pass
    ``tmin=np.nextafter(0, 1)`` for ``t > 0``)."""
    v0, e1, e2, o, d, tmin, tmax = _prepare(vertices, faces, origins, directions, tmin, tmax)
    chunk = _rows_per_chunk(chunk, v0.shape[0])
    out = np.full((o.shape[0], v0.shape[0]), np.inf)
    for s, t, _, _ in _chunks(v0, e1, e2, o, d, tmin, tmax, chunk, edge_tolerance):
        out[s:s + chunk] = t
    return out


def all_hits_reference(vertices, faces, origins, directions, tmin=0.0, tmax=np.inf) -> list:
    """Every hit distance of each ray, sorted ascending: a list of ``N`` arrays. Each
    triangle the ray meets counts (a crossing through a shared edge is listed once per
    triangle that contains it)."""
    t = hit_distances(vertices, faces, origins, directions, tmin, tmax)
    return [np.sort(row[np.isfinite(row)]) for row in t]


# --- random input ----------------------------------------------------------------------------
def random_rays(rng, lo, hi, n, spread=1.0, target_spread=0.3):
    """``(origins, directions)`` float64 ``(n, 3)``: rays from a shell around the box
    ``lo, hi`` (radius ``(0.75 + spread)`` diagonals from its centre) towards normally
    distributed points around the centre (``target_spread`` diagonals)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    c, r = (lo + hi) / 2, np.linalg.norm(hi - lo)
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origins = c + dirs * r * (0.75 + spread)
    targets = c + rng.normal(size=(n, 3)) * r * target_spread
    return origins, targets - origins


def random_box_rays(rng, lo, hi, n, dtype=np.float32):
    """Incoherent rays ``(origins, directions)`` of ``dtype``: from random points on the
    sphere of radius one diagonal around the box ``lo, hi`` towards uniformly random
    points inside the box (the benchmarks' random rays)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    c, r = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    origins = c + u * r
    targets = rng.uniform(lo, hi, size=(n, 3))
    return origins.astype(dtype), (targets - origins).astype(dtype)


def random_soup(rng, n, scale=1.0):
    """``n`` random triangles around points of the cube ``[-1, 1]^3`` (vertex offsets
    of 0.15 normal), overlapping and intersecting: vertices ``(3n, 3)``, faces
    ``(n, 3)``, both scaled by ``scale``."""
    centers = rng.uniform(-1, 1, size=(n, 1, 3))
    tris = centers + rng.normal(size=(n, 3, 3)) * 0.15
    return (tris.reshape(-1, 3) * scale), np.arange(3 * n).reshape(n, 3)


def inside_points(tm: Any, n: int, rng, oversample: int = 4) -> np.ndarray:
    """Up to ``n`` points strictly inside the closed ``trimesh.Trimesh`` ``tm``:
    ``oversample * n`` surface samples pushed inwards by 1% of the diagonal, kept where
    the float64 parity of the crossings along three random directions says inside,
    unanimously."""
    import trimesh

    pts, face = trimesh.sample.sample_surface(tm, oversample * n, seed=int(rng.integers(1 << 30)))
    scale = np.linalg.norm(tm.extents)
    pts = pts - tm.face_normals[face] * 0.01 * scale
    votes = []
    for _ in range(3):
        d = rng.normal(size=3)
        dirs = np.broadcast_to(d / np.linalg.norm(d), pts.shape)
        count = np.zeros(len(pts), int)
        tmin = np.zeros(len(pts))
        active = np.arange(len(pts))
        for _ in range(40):  # follow each ray from crossing to crossing
            t, _, _, _ = brute_force(tm.vertices, tm.faces, pts[active], dirs[active],
                                     tmin=tmin[active])
            hit = np.isfinite(t)
            count[active[hit]] += 1
            tmin[active[hit]] = t[hit] * (1 + 1e-9) + 1e-9 * scale
            active = active[hit]
            if not active.size:
                break
        votes.append(count % 2 == 1)
    return pts[np.all(votes, axis=0)][:n]


# --- structure -------------------------------------------------------------------------------
def triangle_box_overlap(tris, lo, hi, tol=0.0) -> np.ndarray:
    """Does each triangle ``(K, 3, 3)`` meet the closed box ``[lo, hi]`` (``(K, 3)``
    each)? float64, pairwise.

    A 2D linear program rather than a separating-axis test: a point ``v0 + u e1 + w e2``
    with ``u, w >= 0, u + w <= 1`` inside the box exists iff some vertex of the
    feasible polygon does, and every vertex is where two of the nine constraint lines
    cross; so the 36 crossings are tested against all constraints, the box grown by
    ``tol`` (scene units) on every side.
    Non-degenerate triangles only (a zero-area triangle gives no feasible polygon
    vertices here).
    """
    tris = np.asarray(tris, np.float64)
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    v0, e1, e2 = tris[:, 0], tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    k = tris.shape[0]
    # Constraints a . (u, w) <= b: (K, 9, 2) and (K, 9).
    a = np.zeros((k, 9, 2))
    b = np.zeros((k, 9))
    a[:, 0] = [-1, 0]
    a[:, 1] = [0, -1]
    a[:, 2] = [1, 1]
    b[:, 2] = 1
    for axis in range(3):
        g = np.stack([e1[:, axis], e2[:, axis]], axis=1)
        a[:, 3 + axis] = g  # v0 + g . x <= hi
        b[:, 3 + axis] = hi[:, axis] - v0[:, axis]
        a[:, 6 + axis] = -g  # v0 + g . x >= lo
        b[:, 6 + axis] = v0[:, axis] - lo[:, axis]
    slack = np.array([0.0] * 3 + [float(tol)] * 6)  # the box grown by tol
    i, j = np.triu_indices(9, 1)
    ai, aj = a[:, i], a[:, j]  # (K, 36, 2)
    det = ai[..., 0] * aj[..., 1] - ai[..., 1] * aj[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (b[:, i] * aj[..., 1] - b[:, j] * ai[..., 1]) / det
        y = (ai[..., 0] * b[:, j] - aj[..., 0] * b[:, i]) / det
        pts = np.stack([x, y], axis=-1)  # (K, 36, 2)
        lhs = np.einsum("kcd,kpd->kpc", a, pts)  # (K, 36, 9)
        scale = np.abs(a).sum(-1)[:, None, :] * (np.abs(pts).sum(-1, keepdims=True) + 1)
        ok = np.all(lhs <= b[:, None, :] + slack + 1e-12 * scale, axis=-1)
    ok &= np.abs(det) > 0
    return ok.any(axis=1)


# --- point queries: float64 references --------------------------------------------
def _closest_on_segments(p, a, b):
    """Closest points on segments ``a-b`` to ``p`` (broadcast ``(..., 3)``), float64."""
    e = b - a
    ee = np.einsum("...k,...k->...", e, e)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(ee > 0, np.einsum("...k,...k->...", p - a, e) / np.where(ee > 0, ee, 1), 0)
    t = np.clip(t, 0, 1)
    return a + t[..., None] * e


def closest_point_triangles(p, a, b, c):
    """Closest point on triangles ``a, b, c`` to ``p``, all ``(..., 3)`` broadcast,
    float64: Ericson's Voronoi-region algorithm (Real-Time Collision Detection 5.1.5)
    for triangles of nonzero area, the nearest of the three edges for degenerate ones."""
    p, a, b, c = (np.asarray(x, np.float64) for x in (p, a, b, c))
    p, a, b, c = np.broadcast_arrays(p, a, b, c)
    dot = lambda x, y: np.einsum("...k,...k->...", x, y)  # noqa: E731
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = dot(ab, ap), dot(ac, ap)
    bp = p - b
    d3, d4 = dot(ab, bp), dot(ac, bp)
    cp = p - c
    d5, d6 = dot(ab, cp), dot(ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    q = np.empty_like(p)
    done = np.zeros(p.shape[:-1], bool)

    def put(mask, value):
        nonlocal done
        m = mask & ~done
        q[m] = np.broadcast_to(value, q.shape)[m]
        done |= m

    with np.errstate(invalid="ignore", divide="ignore"):
        area = np.linalg.norm(np.cross(ab, ac), axis=-1)
        scale = np.maximum(np.maximum(dot(ab, ab), dot(ac, ac)), dot(c - b, c - b))
        degenerate = area <= 1e-12 * scale
        if degenerate.any():
            cands = [_closest_on_segments(p, a, b), _closest_on_segments(p, b, c),
                     _closest_on_segments(p, c, a)]
            dists = np.stack([np.linalg.norm(x - p, axis=-1) for x in cands])
            pick = np.argmin(dists, axis=0)
            seg = np.choose(pick[..., None], cands)
            put(degenerate, seg)
        put((d1 <= 0) & (d2 <= 0), a)
        put((d3 >= 0) & (d4 <= d3), b)
        put((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + (d1 / (d1 - d3))[..., None] * ab)
        put((d6 >= 0) & (d5 <= d6), c)
        put((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + (d2 / (d2 - d6))[..., None] * ac)
        put((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),
            b + ((d4 - d3) / ((d4 - d3) + (d5 - d6)))[..., None] * (c - b))
        denom = 1 / (va + vb + vc)
        put(np.ones_like(done), a + (vb * denom)[..., None] * ab + (vc * denom)[..., None] * ac)
    return q


def _candidate_pairs(a, b, c, pts):
    """``(point, face)`` index pairs that hold every face nearest to each point: all
    pairs, or, with SciPy, the faces whose bounding sphere reaches within the distance
    to the nearest vertex (an upper bound of the answer). Exact: only faces that cannot
    be nearest are left out."""
    n, m = pts.shape[0], a.shape[0]
    try:
        from scipy.spatial import cKDTree
    except ImportError:
        cKDTree = None
    if cKDTree is None or m < 256:
        return np.repeat(np.arange(n), m), np.tile(np.arange(m), n)
    corners = np.concatenate([a, b, c])
    upper = cKDTree(corners).query(pts)[0]
    center = (a + b + c) / 3
    radius = np.sqrt(max(((x - center) ** 2).sum(axis=1).max() for x in (a, b, c)))
    slack = 1e-9 * (1 + np.abs(corners).max() + np.abs(pts).max(initial=0))
    lists = cKDTree(center).query_ball_point(pts, upper + radius + slack, return_sorted=True)
    sizes = np.fromiter((len(x) for x in lists), np.int64, n)
    faces = np.fromiter((i for x in lists for i in x), np.int64, int(sizes.sum()))
    return np.repeat(np.arange(n), sizes), faces


def closest_point(vertices, faces, points, chunk=1 << 16):
    """Closest point on the mesh to every point, float64, exact (brute force over the
    faces that can be nearest, see :func:`_candidate_pairs`).

    Returns ``(point (N, 3), distance (N,), face (N,))``: of faces at equal distance,
    the lowest index."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = pts.shape[0]
    pi, fi = _candidate_pairs(a, b, c, pts)
    q = np.empty((pi.size, 3))
    for s in range(0, pi.size, chunk):
        part = slice(s, s + chunk)
        q[part] = closest_point_triangles(pts[pi[part]], a[fi[part]], b[fi[part]], c[fi[part]])
    d = np.linalg.norm(q - pts[pi], axis=-1)
    # Per point, the nearest pair; of equal distances the lowest face (pairs are sorted
    # by point, then face).
    order = np.lexsort((fi, d, pi))
    first = order[np.searchsorted(pi[order], np.arange(n))]
    return q[first], d[first], fi[first]


def winding_number(vertices, faces, points, chunk=None):
    """Generalized winding number of the mesh at each point (van Oosterom and
    Strackee's solid angle), float64: 1 inside a closed, outward-oriented mesh, 0
    outside. ``chunk`` points at a time (default: from :data:`CHUNK_PAIRS`)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    pts = np.asarray(points, np.float64)
    corners = [[v[f[:, k], axis] for axis in range(3)] for k in range(3)]  # 3 x 3 x (F,)
    chunk = _rows_per_chunk(chunk, f.shape[0])
    out = np.zeros(pts.shape[0])
    for s in range(0, pts.shape[0], chunk):
        p = pts[s:s + chunk, :, None]  # (n, 3, 1)
        (ax, ay, az), (bx, by, bz), (cx, cy, cz) = ([x[None] - p[:, axis] for axis, x in enumerate(k)]
                                                    for k in corners)
        la = np.sqrt(ax * ax + ay * ay + az * az)
        lb = np.sqrt(bx * bx + by * by + bz * bz)
        lc = np.sqrt(cx * cx + cy * cy + cz * cz)
        det = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
        den = (la * lb * lc + (ax * bx + ay * by + az * bz) * lc
               + (bx * cx + by * cy + bz * cz) * la + (cx * ax + cy * ay + cz * az) * lb)
        out[s:s + chunk] = np.arctan2(det, den).sum(axis=1) / (2 * np.pi)
    return out
