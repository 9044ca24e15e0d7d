"""BVH build time against the number of triangles: host, device and Embree, same run.

    python benchmarks/build_scaling.py [--quick] [--max-level 3] [--rays 256]

The bunny subdivided (trimesh) 0 to ``--max-level`` times (69k to 4.4M triangles at 3,
17.8M at 4). Per size, in a fresh subprocess (so the peak resident memory is that
build's): the host build (``method="host"``), the reference SAH build
(``method="sah"``, up to 1.1M triangles), the device build (``method="device"``;
compile time separately, then the compiled build), Embree's build through Open3D
(add the mesh, cast one ray), the tree's bytes per triangle, and closest-hit Mrays/s of
camera and random rays on the host and reference trees (CPU time of the process, so
that other load on a shared machine counts less). Prints a markdown table and draws
``results/build_scaling.png``. Traversal (512x512 camera rays and as many random rays,
median of 3) up to ``--rays-max-level``; the device build's closest hits on the camera
rays are compared with the host tree's. ``--quick``: the bunny and one subdivision,
128x128 rays.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))  # this checkout's jaxcast, not an installed one
from common import BUNNY, RESULTS, camera_rays, machine, pyplot, random_rays  # noqa: E402


def _mesh(level: int):
    import trimesh

    tm = trimesh.load(BUNNY, process=False)
    v, f = np.asarray(tm.vertices), np.asarray(tm.faces)
    for _ in range(level):
        v, f = trimesh.remesh.subdivide(v, f)
    return v, f


def _mrays(jc, jax, bvh, rays, repeats=3):
    """Closest-hit Mrays/s: the median of ``repeats`` runs after one warm-up, by the
    process's CPU time (other load on a shared machine counts less than in wall time)."""
    jax.block_until_ready(jc.closest_hit(bvh, rays))
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        jax.block_until_ready(jc.closest_hit(bvh, rays))
        times.append(time.process_time() - t0)
    return rays.origins.shape[0] / float(np.median(times)) / 1e6


def _embree(v, f):
    import open3d as o3d

    t0 = time.perf_counter()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    scene.cast_rays(o3d.core.Tensor(np.array([[0, 0, -10, 0, 0, 1]], np.float32)))
    return time.perf_counter() - t0


def one(level: int, what: str, rays_side: int) -> dict:
    """One measurement in this process (run as a subprocess by ``main``)."""
    import jax

    import jaxcast as jc

    v, f = _mesh(level)
    out = {"triangles": int(len(f))}
    if what == "embree":
        out["seconds"] = min(_embree(v, f) for _ in range(2))
    elif what in ("host", "sah"):
        mesh = jc.Mesh(v, f)
        t0 = time.perf_counter()
        bvh = jc.BVH.build(mesh, method=what)
        out["seconds"] = time.perf_counter() - t0
        out["bytes_per_triangle"] = bvh.nbytes / len(f)
        out["peak_gb"] = _peak_gb()  # the build's, before any traversal
        if rays_side:
            o, d = camera_rays(mesh, rays_side, rays_side)
            ro, rd = random_rays(mesh, len(o))
            out["camera"] = _mrays(jc, jax, bvh, jc.Rays(o, d))
            out["random"] = _mrays(jc, jax, bvh, jc.Rays(ro, rd))
    elif what == "device":
        mesh = jc.Mesh(v, f)
        t0 = time.perf_counter()
        jc.BVH.build(mesh, method="device")
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        bvh = jc.BVH.build(mesh, method="device")
        out["seconds"] = time.perf_counter() - t0
        out["compile_seconds"] = first - out["seconds"]
        out["bytes_per_triangle"] = bvh.nbytes / len(f)
        out["peak_gb"] = _peak_gb()
        if rays_side:  # the same faces as the host tree's on camera rays
            rays = jc.Rays(*camera_rays(mesh, rays_side, rays_side))
            a = jc.closest_hit(jc.BVH.build(mesh, method="host"), rays)
            b = jc.closest_hit(bvh, rays)
            same = (np.asarray(a.prim) == np.asarray(b.prim)) | (np.asarray(a.t) == np.asarray(b.t))
            out["same_faces"] = float(same.mean())
    out.setdefault("peak_gb", _peak_gb())
    return out


def _peak_gb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def _run(level, what, rays_side, timeout=1800):
    cmd = [sys.executable, os.path.abspath(__file__), "--one", str(level), what, "--rays", str(rays_side)]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": "timeout"}
    if res.returncode != 0:
        return {"error": (res.stderr.strip().splitlines() or ["exit %d" % res.returncode])[-1]}
    return json.loads(res.stdout.strip().splitlines()[-1])


def _plot(rows):
    plt = pyplot()
    if plt is None:
        return
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for key, label in (("embree", "Embree (Open3D)"), ("host", "jaxcast host"), ("sah", "jaxcast SAH reference"),
                       ("device", "jaxcast device (compiled)")):
        pts = [(r["triangles"], r[key]["seconds"]) for r in rows if "seconds" in r.get(key, {})]
        if pts:
            ax.plot(*zip(*pts), marker="o", label=label)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("triangles")
    ax.set_ylabel("build seconds")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(RESULTS, "build_scaling.png"), dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--max-level", type=int, default=3)
    parser.add_argument("--sah-max-level", type=int, default=2)
    parser.add_argument("--device-max-level", type=int, default=2)
    parser.add_argument("--rays", type=int, default=512, help="rays side for traversal (0: none)")
    parser.add_argument("--rays-max-level", type=int, default=2, help="largest level with traversal")
    parser.add_argument("--one", nargs=2, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one(int(args.one[0]), args.one[1], args.rays)))
        return
    if args.quick:
        args.max_level, args.sah_max_level, args.device_max_level, args.rays = 1, 1, 1, 128
        args.rays_max_level = 1
    print(f"# BVH build scaling\nMachine: {machine()}\n")
    rows = []
    for level in range(args.max_level + 1):
        rays = args.rays if level <= args.rays_max_level else 0
        row = {"embree": _run(level, "embree", 0), "host": _run(level, "host", rays)}
        row["triangles"] = row["host"].get("triangles", row["embree"].get("triangles"))
        if level <= args.sah_max_level:
            row["sah"] = _run(level, "sah", args.rays)
        if level <= args.device_max_level:
            row["device"] = _run(level, "device", args.rays)
        rows.append(row)
        print(json.dumps(row), file=sys.stderr)

    def cell(r, key, field, fmt):
        x = r.get(key, {})
        return fmt.format(x[field]) if field in x else x.get("error", "-")

    def ratio(r, key, field, ref_key, ref_field, fmt="{:.2f}x"):
        x, y = r.get(key, {}), r.get(ref_key, {})
        return fmt.format(x[field] / y[ref_field]) if field in x and ref_field in y else "-"

    print("| triangles | Embree s | host s | host / Embree | host peak GB | host B/tri | SAH ref s "
          "| device s (compiled) | device / Embree | device compile s | device peak GB "
          "| device same faces as host | host camera / random Mrays/s "
          "| SAH ref camera / random Mrays/s | host / SAH ref camera, random |")
    print("| ---: " * 15 + "|")
    for r in rows:
        print(f"| {r['triangles']:,} | {cell(r, 'embree', 'seconds', '{:.2f}')} | "
              f"{cell(r, 'host', 'seconds', '{:.2f}')} | {ratio(r, 'host', 'seconds', 'embree', 'seconds', '{:.1f}x')} | "
              f"{cell(r, 'host', 'peak_gb', '{:.2f}')} | "
              f"{cell(r, 'host', 'bytes_per_triangle', '{:.0f}')} | {cell(r, 'sah', 'seconds', '{:.2f}')} | "
              f"{cell(r, 'device', 'seconds', '{:.2f}')} | {ratio(r, 'device', 'seconds', 'embree', 'seconds', '{:.1f}x')} | "
              f"{cell(r, 'device', 'compile_seconds', '{:.1f}')} | "
              f"{cell(r, 'device', 'peak_gb', '{:.2f}')} | {cell(r, 'device', 'same_faces', '{:.5%}')} | "
              f"{cell(r, 'host', 'camera', '{:.3f}')} / {cell(r, 'host', 'random', '{:.3f}')} | "
              f"{cell(r, 'sah', 'camera', '{:.3f}')} / {cell(r, 'sah', 'random', '{:.3f}')} | "
              f"{ratio(r, 'host', 'camera', 'sah', 'camera')}, {ratio(r, 'host', 'random', 'sah', 'random')} |")
    _plot(rows)


if __name__ == "__main__":
    main()
