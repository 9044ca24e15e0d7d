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
