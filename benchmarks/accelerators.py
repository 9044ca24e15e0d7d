"""BVH vs uniform grid vs octree: Mrays/s, build time, memory; closest points on every
structure (BVH, grid, octree, brute force, BSP); grid-resolution and octree-depth
sweeps. Prints markdown tables; draws PNGs into benchmarks/results/ when matplotlib is
installed.

    python benchmarks/accelerators.py            # full: bunny + test meshes, 256x256 rays
    python benchmarks/accelerators.py --quick    # fandisk only, 128x128 rays, short sweeps
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
import jaxcast as jc  # noqa: E402

RESULTS = os.path.join(HERE, "results")


def meshes(quick: bool):
    from jaxcast.testing import DATA_DIR

    out = [("fandisk", os.path.join(DATA_DIR, "fandisk.obj.gz"))]
    if not quick:
        out += [("rocker-arm", os.path.join(DATA_DIR, "rocker-arm.obj.gz")),
                ("bunny", os.path.join(HERE, "data", "stanford-bunny.obj"))]
    return [(name, jc.load(path)) for name, path in out]


def camera_rays(mesh, size: int):
    lo, hi = mesh.bounds()
    center, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    cam = jc.Camera.look_at(center + np.array([0.3, 0.4, 1.0]) * radius * 1.2, center,
                            fov_deg=40.0, width=size, height=size)
    return cam.rays()


def measure(accel, rays, repeat: int = 2) -> tuple[float, float]:
    """``(compile + first run s, Mrays/s of the best later run)``."""
    t0 = time.perf_counter()
    jc.closest_hit(accel, rays).t.block_until_ready()
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        jc.closest_hit(accel, rays).t.block_until_ready()
        best = min(best, time.perf_counter() - t0)
    return first, rays.count / best / 1e6


def measure_points(accel, points, repeat: int = 3) -> tuple[float, float]:
    """``(compile + first run s, Mpoints/s of the median later run)`` of closest point."""
    t0 = time.perf_counter()
    jc.closest_point(accel, points).distance.block_until_ready()
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jc.closest_point(accel, points).distance.block_until_ready()
        times.append(time.perf_counter() - t0)
    return first, points.shape[0] / float(np.median(times)) / 1e6


def points_table(quick: bool) -> str:
    """Closest point on every structure: points uniform in a box 1.4x the mesh's."""
    rows = []
    n = 16384 if quick else 65536
    for name, mesh in meshes(quick):
        lo, hi = mesh.bounds()
        c, h = (lo + hi) / 2, 0.7 * (hi - lo)
        points = np.random.default_rng(0).uniform(c - h, c + h, (n, 3)).astype(np.float32)
        faces = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]
        builders = [("BVH", lambda: jc.BVH.build(mesh)), ("grid", lambda: jc.Grid.build(mesh)),
                    ("octree", lambda: jc.Octree.build(mesh)),
                    ("brute force", lambda: jc.BruteForce.build(mesh)),
                    ("BSP", lambda: jc.BSP.build(faces))]
        for label, build in builders:
            if label in ("brute force", "BSP") and mesh.num_faces > 20_000:
                continue  # sweeps of every face: minutes on the bunny
            first, mpts = measure_points(build(), points)
            rows.append((name, mesh.num_faces, label, n, f"{mpts:.4f}", f"{first:.1f}"))
            print(rows[-1], file=sys.stderr, flush=True)
    return table(["mesh", "tris", "structure", "points", "Mpoints/s", "first call s"], rows)


def table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def plot(name, xs, series, xlabel, logx=True):
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    os.makedirs(RESULTS, exist_ok=True)
    fig, axes = plt.subplots(1, len(series), figsize=(4 * len(series), 3.2))
    for ax, (label, ys) in zip(np.atleast_1d(axes), series.items()):
        ax.plot(xs, ys, "o-")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(label)
        if logx:
            ax.set_xscale("log", base=2)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.path.join(RESULTS, f"{name}.png"), dpi=110)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    size = 128 if args.quick else 256
    print(f"# accelerators ({'quick' if args.quick else 'full'}): {size}x{size} camera rays, "
          f"closest hit, {os.cpu_count()} CPU cores\n")
    rows = []
    for name, mesh in meshes(args.quick):
        rays = camera_rays(mesh, size)
        for label, build in (("BVH", lambda m: jc.BVH.build(m)), ("grid", lambda m: jc.Grid.build(m)),
                             ("grid box-listed", lambda m: jc.Grid.build(m, overlap="box")),
                             ("octree", lambda m: jc.Octree.build(m))):
            accel = build(mesh)
            first, mrays = measure(accel, rays)
            s = accel.stats
            shape = s.get("resolution") or s.get("depth")
            rows.append((name, mesh.num_faces, label, shape, f"{mrays:.3f}", f"{s['build_seconds']:.2f}",
                         f"{accel.nbytes / 2**20:.1f}", s.get("references", "-"), f"{first:.1f}"))
            print(rows[-1], file=sys.stderr, flush=True)
    print()
    print(table(["mesh", "tris", "structure", "shape", "Mrays/s", "build s", "MiB", "refs",
                 "first call s"], rows))
    print("\n## closest point, every structure\n")
    print(points_table(args.quick))

    sweep_mesh = meshes(True)[0][1]
    rays = camera_rays(sweep_mesh, size)
    def sweep(values, build, describe):
        """Build and time one structure per value; returns table rows and the series
        to plot (Mrays/s, build seconds, MiB)."""
        rows, series = [], {"Mrays/s": [], "build s": [], "MiB": []}
        for v in values:
            accel = build(v)
            _, mrays = measure(accel, rays, repeat=1)
            s = accel.stats
            rows.append(describe(v, s, mrays, accel.nbytes / 2**20))
            for key, x in zip(series, (mrays, s["build_seconds"], accel.nbytes / 2**20)):
                series[key].append(x)
            print(rows[-1], file=sys.stderr, flush=True)
        return rows, series

    res = [8, 16, 32, 64, 128] if args.quick else [8, 16, 32, 64, 128, 256]
    grid_rows, series = sweep(
        res, lambda n: jc.Grid.build(sweep_mesh, resolution=n),
        lambda n, s, mrays, mib: (n, s["resolution"], f"{mrays:.3f}", f"{s['build_seconds']:.2f}",
                                  f"{mib:.1f}", f"{s['references_per_triangle']:.2f}"))
    print("\n## grid resolution sweep (fandisk)\n")
    print(table(["N (longest axis)", "cells", "Mrays/s", "build s", "MiB", "refs/tri"], grid_rows))
    plot("grid_resolution", res, series, "resolution N")

    depths = [2, 4, 6, 8] if args.quick else [2, 4, 6, 8, 10]
    oct_rows, series = sweep(
        depths, lambda d: jc.Octree.build(sweep_mesh, max_depth=d),
        lambda d, s, mrays, mib: (d, s["leaves"], f"{mrays:.3f}", f"{s['build_seconds']:.2f}",
                                  f"{mib:.1f}", f"{s['mean_leaf_size']:.1f}"))
    print("\n## octree depth sweep (fandisk, leaf_size 8)\n")
    print(table(["max_depth", "leaves", "Mrays/s", "build s", "MiB", "mean leaf"], oct_rows))
    plot("octree_depth", depths, series, "max_depth", logx=False)

if __name__ == "__main__":
    main()
