"""How closely :class:`jaxcast.open3d.RaycastingScene` answers as Open3D's own
``RaycastingScene`` (Embree) on a scan and two CAD meshes: the Stanford bunny, the
fandisk and the rocker arm.

Per mesh, camera rays from ``create_rays_pinhole`` (both engines get the same rays:
Open3D's, whose ``t_hit`` is depth along the optical axis) plus random rays through
the mesh's box, and query points in a box 1.4x the mesh's. Prints one Markdown table:

* rays on which float32 may decide the closest face either way are left out: a ray
  whose hit (by either engine) lies within ``1e-4`` (barycentric) of its face's
  edges, recomputed in float64, or whose two engines' faces are hit at ``t`` within
  ``1e-5`` relative of each other (a near tie); of the rest: the share hitting the
  same primitive, hit/miss disagreements and the largest relative ``t_hit``
  difference;
* the largest ``compute_distance`` difference in units of the mesh's diagonal, and the
  same for ``compute_signed_distance`` on the points whose occupancy both engines agree
  on (off the surface; a sign differs exactly where occupancy does);
* occupancy disagreements off the surface (points farther than ``1e-4`` of the
  diagonal from it), and the same count against the float64 winding number.

    python benchmarks/open3d_agreement.py [--rays 20000] [--points 10000] [--quick]
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.common import BUNNY, machine  # noqa: E402


def _meshes():
    import jaxcast as jc
    from jaxcast.testing import load_trimesh

    yield "stanford bunny (scan)", jc.load(BUNNY)
    for name in ("fandisk", "rocker-arm"):
        yield f"{name} (CAD)", jc.Mesh.from_trimesh(load_trimesh(name))


EDGE_MARGIN = 1e-4  # barycentric distance from an edge within which float32 may decide either way
TIE = 1e-5  # relative t difference of two faces within which either may be nearest


def _on_face(v, f, rays, prim):
    """Float64 ``(t, margin)`` of each ray against face ``prim`` (``margin``: the
    smallest barycentric, negative outside the face); ``(inf, -inf)`` where ``prim`` is
    Open3D's INVALID_ID."""
    import jaxcast.open3d as jo3d

    hit = prim != jo3d.INVALID_ID
    face = f[np.where(hit, prim, 0).astype(np.int64)]
    a, b, c = v[face[:, 0]], v[face[:, 1]], v[face[:, 2]]
    o, d = rays[:, :3], rays[:, 3:]
    e1, e2, s = b - a, c - a, o - a
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.einsum("ij,ij->i", s, p) / det
        q = np.cross(s, e1)
        w = np.einsum("ij,ij->i", d, q) / det
        t = np.einsum("ij,ij->i", e2, q) / det
    margin = np.minimum(np.minimum(u, w), 1 - u - w)
    return np.where(hit, t, np.inf), np.where(hit & np.isfinite(margin), margin, -np.inf)


def _clear(v, f, rays, got, want):
    """Rays whose nearest face float32 cannot decide either way (module docstring)."""
    t_ours, m_ours = _on_face(v, f, rays, got["primitive_ids"])
    t_theirs, m_theirs = _on_face(v, f, rays, want["primitive_ids"])
    near_edge = ((np.isfinite(t_ours) & (m_ours < EDGE_MARGIN))
                 | (np.isfinite(t_theirs) & (m_theirs < EDGE_MARGIN)))
    both = np.isfinite(t_ours) & np.isfinite(t_theirs)
    with np.errstate(invalid="ignore"):
        tie = both & (got["primitive_ids"] != want["primitive_ids"]) & (
            np.abs(t_ours - t_theirs) <= TIE * np.abs(t_theirs))
    return ~near_edge & ~tie


def _row(name, mesh, n_rays: int, n_points: int, rng) -> str:
    import open3d as o3d

    import jaxcast.open3d as jo3d
    from jaxcast.testing import closest_point, random_box_rays, winding_number

    v = np.asarray(mesh.vertices, np.float32)
    f = np.asarray(mesh.faces)
    lo, hi = v.min(0).astype(np.float64), v.max(0).astype(np.float64)
    diag = float(np.linalg.norm(hi - lo))
    theirs = o3d.t.geometry.RaycastingScene()
    theirs.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f.astype(np.uint32)))
    ours = jo3d.RaycastingScene()
    ours.add_triangles(v, f)

    center = (lo + hi) / 2
    side = int(np.sqrt(n_rays / 2))
    camera = jo3d.RaycastingScene.create_rays_pinhole(
        45.0, center, center + np.array([0.3, -0.4, 1.0]) * 1.8 * diag, [0.0, 1.0, 0.0], side, side)
    o, d = random_box_rays(rng, lo, hi, n_rays - side * side)
    rays = np.concatenate([camera.reshape(-1, 6), np.concatenate([o, d], axis=1)]).astype(np.float32)
    want = {k: x.numpy() for k, x in theirs.cast_rays(o3d.core.Tensor(rays)).items()}
    got = ours.cast_rays(rays)
    clear = _clear(v.astype(np.float64), f, rays.astype(np.float64), got, want)
    same = np.mean(got["primitive_ids"][clear] == want["primitive_ids"][clear])
    miss = lambda a: a["geometry_ids"] == jo3d.INVALID_ID  # noqa: E731
    hit_miss = int(np.sum(clear & (miss(got) != miss(want))))
    both = clear & ~miss(got) & ~miss(want)
    t_rel = float(np.max(np.abs(got["t_hit"][both] - want["t_hit"][both]) / want["t_hit"][both]))

    points = rng.uniform(center - 0.7 * (hi - lo), center + 0.7 * (hi - lo), (n_points, 3))
    points = points.astype(np.float32)
    tensor = o3d.core.Tensor(points)
    d_ref = closest_point(v.astype(np.float64), f, points.astype(np.float64))[1]
    d_err = float(np.max(np.abs(ours.compute_distance(points) - theirs.compute_distance(tensor).numpy())))
    sd_err_all = np.abs(ours.compute_signed_distance(points) - theirs.compute_signed_distance(tensor).numpy())
    off = d_ref > 1e-4 * diag
    occupancy = ours.compute_occupancy(points)
    occupancy_o3d = theirs.compute_occupancy(tensor).numpy()
    agree = off & (occupancy == occupancy_o3d)
    inside = winding_number(v.astype(np.float64), f, points.astype(np.float64)) > 0.5
    occ_diff = int(np.sum(occupancy[off] != occupancy_o3d[off]))
    occ_ref = int(np.sum(occupancy[off] != inside[off]))
    occ_ref_o3d = int(np.sum(occupancy_o3d[off] != inside[off]))
    return (f"| {name} | {f.shape[0]} | {clear.sum()} of {len(rays)} | {same:.4%} | {hit_miss} | "
            f"{t_rel:.1e} | {d_err / diag:.1e} | {float(np.max(sd_err_all[agree])) / diag:.1e} | "
            f"{occ_diff} of {off.sum()} | {occ_ref} / {occ_ref_o3d} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rays", type=int, default=20_000)
    parser.add_argument("--points", type=int, default=10_000)
    parser.add_argument("--quick", action="store_true", help="2000 rays and points")
    args = parser.parse_args()
    if args.quick:
        args.rays = args.points = 2000
    rng = np.random.default_rng(0)
    print(f"Machine: {machine()}\n")
    print("| mesh | faces | clear rays | same primitive | hit/miss differ | max rel. t_hit diff "
          "| max distance diff / diag | max signed distance diff / diag (where occupancy agrees) "
          "| occupancy differs (off surface) | occupancy vs winding number: jaxcast / Open3D |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, mesh in _meshes():
        print(_row(name, mesh, args.rays, args.points, rng), flush=True)


if __name__ == "__main__":
    main()
