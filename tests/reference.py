"""Independent references for the tests: brute force in float64 NumPy.

Written from the textbook formulas, sharing no code with jaxcast, so a bug in the
package's kernels cannot hide in its own reference.
"""

from __future__ import annotations

import gzip
import io
import os

import numpy as np
import trimesh

DATA = os.path.join(os.path.dirname(__file__), "data")


def load_trimesh(name: str) -> trimesh.Trimesh:
    """A test mesh from ``tests/data`` (``fandisk``, ``rocker-arm``), unprocessed."""
    with gzip.open(os.path.join(DATA, f"{name}.obj.gz"), "rb") as f:
        return trimesh.load(io.BytesIO(f.read()), file_type="obj", process=False)


def brute_force(vertices, faces, origins, directions, tmin=0.0, tmax=np.inf,
                chunk=256, edge_tolerance=0.0):
    """Closest hit of every ray against every triangle, float64.

    Plane intersection plus inside test by barycentrics (Cramer's rule), computed in
    float64 from the float inputs. A hit needs ``u, v, 1-u-v >= -edge_tolerance``.

    Returns ``(t, prim, u, v)``; misses have ``t = inf, prim = -1``.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    o = np.asarray(origins, np.float64)
    d = np.asarray(directions, np.float64)
    n = o.shape[0]
    tmin = np.broadcast_to(np.asarray(tmin, np.float64), (n,))
    tmax = np.broadcast_to(np.asarray(tmax, np.float64), (n,))
    v0, v1, v2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    e1, e2 = v1 - v0, v2 - v0
    best_t = np.full(n, np.inf)
    best_p = np.full(n, -1, np.int64)
    best_u = np.zeros(n)
    best_v = np.zeros(n)
    for s in range(0, n, chunk):
        oo, dd = o[s:s + chunk, None, :], d[s:s + chunk, None, :]
        p = np.cross(dd, e2[None])
        det = np.einsum("rfk,fk->rf", p, e1)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            inv = 1.0 / det
            sv = oo - v0[None]
            u = np.einsum("rfk,rfk->rf", sv, p) * inv
            q = np.cross(sv, e1[None])
            w = np.einsum("rfk,rfk->rf", np.broadcast_to(dd, q.shape), q) * inv
            t = np.einsum("fk,rfk->rf", e2, q) * inv
        tol = edge_tolerance
        with np.errstate(invalid="ignore"):
            ok = (det != 0) & (u >= -tol) & (w >= -tol) & (u + w <= 1 + tol)
            ok &= (t >= tmin[s:s + chunk, None]) & (t <= tmax[s:s + chunk, None])
        t = np.where(ok, t, np.inf)
        k = np.argmin(t, axis=1)
        rows = np.arange(k.size)
        tk = t[rows, k]
        hit = np.isfinite(tk)
        best_t[s:s + chunk] = tk
        best_p[s:s + chunk] = np.where(hit, k, -1)
        best_u[s:s + chunk] = np.where(hit, u[rows, k], 0)
        best_v[s:s + chunk] = np.where(hit, w[rows, k], 0)
    return best_t, best_p, best_u, best_v


def random_rays(rng, lo, hi, n, spread=1.0, target_spread=0.3):
    """Rays from a shell around the box ``lo, hi`` towards points near its centre."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    c, r = (lo + hi) / 2, np.linalg.norm(hi - lo)
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origins = c + dirs * r * (0.75 + spread)
    targets = c + rng.normal(size=(n, 3)) * r * target_spread
    return origins, targets - origins


def random_soup(rng, n, scale=1.0):
    """``n`` random triangles in a unit cube: vertices ``(3n, 3)``, faces ``(n, 3)``."""
    centers = rng.uniform(-1, 1, size=(n, 1, 3))
    tris = centers + rng.normal(size=(n, 3, 3)) * 0.15
    return (tris.reshape(-1, 3) * scale), np.arange(3 * n).reshape(n, 3)


def inside_points(tm: trimesh.Trimesh, n: int, rng, oversample: int = 4) -> np.ndarray:
    """Up to ``n`` points strictly inside a closed mesh: ``oversample * n`` surface
    samples pushed inwards by 1% of the diagonal, kept where the float64 parity of the
    crossings along three random directions says inside, unanimously."""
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
                                     tmin=tmin[active], chunk=64)
            hit = np.isfinite(t)
            count[active[hit]] += 1
            tmin[active[hit]] = t[hit] * (1 + 1e-9) + 1e-9 * scale
            active = active[hit]
            if not active.size:
                break
        votes.append(count % 2 == 1)
    return pts[np.all(votes, axis=0)][:n]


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


def closest_point(vertices, faces, points, chunk=64):
    """Closest point on the mesh to every point, float64 brute force.

    Returns ``(point (N, 3), distance (N,), face (N,))``: of faces at equal distance,
    the lowest index."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    pts = np.asarray(points, np.float64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = pts.shape[0]
    best_q = np.zeros((n, 3))
    best_d = np.full(n, np.inf)
    best_f = np.full(n, -1, np.int64)
    for s in range(0, n, chunk):
        p = pts[s:s + chunk, None, :]
        q = closest_point_triangles(p, a[None], b[None], c[None])
        d = np.linalg.norm(q - p, axis=-1)
        k = np.argmin(d, axis=1)
        rows = np.arange(k.size)
        best_q[s:s + chunk] = q[rows, k]
        best_d[s:s + chunk] = d[rows, k]
        best_f[s:s + chunk] = k
    return best_q, best_d, best_f


def winding_number(vertices, faces, points, chunk=256):
    """Generalized winding number of the mesh at each point (van Oosterom and
    Strackee's solid angle), float64: 1 inside a closed, outward-oriented mesh, 0
    outside."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    pts = np.asarray(points, np.float64)
    out = np.zeros(pts.shape[0])
    for s in range(0, pts.shape[0], chunk):
        p = pts[s:s + chunk, None, :]
        a, b, c = v[f[:, 0]][None] - p, v[f[:, 1]][None] - p, v[f[:, 2]][None] - p
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        det = np.einsum("...k,...k->...", a, np.cross(b, c))
        dot = lambda x, y: np.einsum("...k,...k->...", x, y)  # noqa: E731
        den = la * lb * lc + dot(a, b) * lc + dot(b, c) * la + dot(c, a) * lb
        out[s:s + chunk] = np.arctan2(det, den).sum(axis=1) / (2 * np.pi)
    return out
