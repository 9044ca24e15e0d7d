"""``mesh.ray.intersects_first`` on the Stanford bunny: jaxcast's trimesh engine vs
trimesh's numpy engine (``ray_triangle``) vs its Embree engine (``ray_pyembree``, when
embreex is installed), on the same pinhole-camera rays.

trimesh's numpy engine is slow (~0.06 Mrays/s), so it is timed on the first
``--numpy-rays`` rays only (its cost is linear in the ray count); the others on all.

    python benchmarks/trimesh_engine.py [--quick] [--size 512]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import trimesh

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402,F401  (first: this checkout's jaxcast)
from jaxcast.trimesh import RayMeshIntersector  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def camera_rays(mesh: trimesh.Trimesh, size: int):
    c, r = mesh.bounds.mean(axis=0), float(np.linalg.norm(mesh.extents))
    eye = c + np.array([0.0, 0.0, 1.6 * r])
    s = np.tan(np.deg2rad(20.0))
    u = (np.arange(size) + 0.5) / size * 2 - 1
    x, y = np.meshgrid(u * s, -u * s)
    d = np.stack([x.ravel(), y.ravel(), -np.ones(size * size)], axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.tile(eye, (size * size, 1)), d


def best_of(fn, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="256x256 rays, fewer repeats")
    ap.add_argument("--size", type=int, default=512, help="image side in rays (default 512)")
    ap.add_argument("--numpy-rays", type=int, default=4096,
                    help="rays for trimesh's numpy engine (default 4096)")
    ap.add_argument("--mesh", default=os.path.join(HERE, "data", "stanford-bunny.obj"))
    args = ap.parse_args()
    size = 256 if args.quick else args.size
    repeats = 2 if args.quick else 3
    mesh = trimesh.load(args.mesh, process=False, force="mesh")
    origins, directions = camera_rays(mesh, size)
    n = len(origins)
    print(f"mesh: {os.path.basename(args.mesh)}, {len(mesh.faces)} triangles; rays: {n} ({size}x{size})")

    rows = []
    ours = RayMeshIntersector(mesh)
    t0 = time.perf_counter()
    first_ours = ours.intersects_first(origins, directions)
    first_call = time.perf_counter() - t0
    sec = best_of(lambda: ours.intersects_first(origins, directions), repeats)
    rows.append(("jaxcast (RayMeshIntersector)", n, sec))
    print(f"jaxcast first call (BVH build + compile + trace): {first_call:.2f} s")

    m = min(args.numpy_rays, n)
    sub = np.random.default_rng(0).choice(n, m, replace=False)
    numpy_engine = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
    numpy_engine.intersects_first(origins[:8], directions[:8])  # build its r-tree
    t0 = time.perf_counter()
    first_np = numpy_engine.intersects_first(origins[sub], directions[sub])
    rows.append((f"trimesh ray_triangle (numpy), {m} rays", m, time.perf_counter() - t0))
    agree_np = np.mean(first_np == first_ours[sub])

    agree_em = None
    try:
        embree = trimesh.ray.ray_pyembree.RayMeshIntersector(mesh)
        embree.intersects_first(origins[:8], directions[:8])
        sec = best_of(lambda: embree.intersects_first(origins, directions), repeats)
        rows.append(("trimesh ray_pyembree (embreex)", n, sec))
        agree_em = np.mean(embree.intersects_first(origins, directions) == first_ours)
    except Exception as e:  # embreex missing
        print(f"embreex engine unavailable: {e}")

    ours_rate = rows[0][1] / rows[0][2] / 1e6
    print("\n| engine | rays | seconds | Mrays/s | jaxcast / engine |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, count, sec in rows:
        rate = count / sec / 1e6
        print(f"| {name} | {count} | {sec:.4f} | {rate:.3f} | {ours_rate / rate:.1f}x |")
    print(f"\nsame first face as numpy engine: {agree_np:.4f}" +
          (f"; as embree engine: {agree_em:.4f}" if agree_em is not None else "") +
          f"; hit fraction {np.mean(first_ours >= 0):.3f}")


if __name__ == "__main__":
    main()
