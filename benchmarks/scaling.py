"""How BVH throughput scales with the number of rays and of triangles.

    python benchmarks/scaling.py [--quick]

Rays: 1k to 1M camera (coherent) and random (incoherent) rays on the bunny. Triangles:
the bunny decimated (Open3D, when installed) and subdivided (trimesh) from about 4k to
1.1M triangles, 256x256 rays of each kind. Prints markdown tables (with BVH build time
and memory per triangle) and draws PNGs into benchmarks/results/ with matplotlib.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import BUNNY, RESULTS, camera_rays, machine, median_time, pyplot, random_rays  # noqa: E402


def _mrays(jc, jax, bvh, o, d, repeats):
    rays = jc.Rays(o, d)
    jax.block_until_ready(jc.closest_hit(bvh, rays))
    s = median_time(lambda: jax.block_until_ready(jc.closest_hit(bvh, rays)), repeats)
    return len(o) / s / 1e6


def _meshes(tm, quick: bool):
    import trimesh

    out = []
    try:
        import open3d as o3d

        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(tm.vertices),
                                      o3d.utility.Vector3iVector(tm.faces))
        for target in ([4000] if quick else [4000, 16000]):
            s = m.simplify_quadric_decimation(target)
            out.append(trimesh.Trimesh(np.asarray(s.vertices), np.asarray(s.triangles), process=False))
    except ImportError:
        pass
    out.append(tm)
    v, f = tm.vertices, tm.faces
    for _ in range(1 if quick else 2):
        v, f = trimesh.remesh.subdivide(v, f)
        out.append(trimesh.Trimesh(v, f, process=False))
    return out


def _plot(name, xlabel, series, logx=True):
    plt = pyplot()
    if plt is None:
        return
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for label, (x, y) in series.items():
        ax.plot(x, y, marker="o", label=label)
    if logx:
        ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("Mrays/s (closest hit)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(RESULTS, f"{name}.png"), dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()

    import jax
    import trimesh

    import jaxcast as jc

    tm = trimesh.load(BUNNY, process=False)
    mesh = jc.Mesh.from_trimesh(tm)
    bvh = jc.BVH.build(mesh)
    print(f"# BVH scaling (closest hit, watertight)\nMachine: {machine()}\n")

    counts = [1024, 16384, 262144] if args.quick else [1024, 4096, 16384, 65536, 262144, 1048576]
    rows, series = [], {"camera": ([], []), "random": ([], [])}
    for n in counts:
        side = int(round(np.sqrt(n)))
        o, d = camera_rays(mesh, side, side)
        ro, rd = random_rays(mesh, len(o))
        cam, rnd = _mrays(jc, jax, bvh, o, d, args.repeats), _mrays(jc, jax, bvh, ro, rd, args.repeats)
        rows.append((len(o), cam, rnd))
        for key, val in (("camera", cam), ("random", rnd)):
            series[key][0].append(len(o))
            series[key][1].append(val)
    print("## Throughput against the number of rays (bunny, 69,451 triangles)\n")
    print("| rays | camera Mrays/s | random Mrays/s |\n| ---: | ---: | ---: |")
    for n, cam, rnd in rows:
        print(f"| {n:,} | {cam:.3f} | {rnd:.3f} |")
    _plot("scaling_rays", "rays per call", series)

    rows, series = [], {"camera": ([], []), "random": ([], [])}
    for m in _meshes(tm, args.quick):
        jm = jc.Mesh.from_trimesh(m)
        t0 = time.perf_counter()
        b = jc.BVH.build(jm)
        build_s = time.perf_counter() - t0
        o, d = camera_rays(jm, 256, 256)
        ro, rd = random_rays(jm, len(o))
        cam, rnd = _mrays(jc, jax, b, o, d, args.repeats), _mrays(jc, jax, b, ro, rd, args.repeats)
        rows.append((jm.num_faces, build_s, b.nbytes / jm.num_faces, cam, rnd))
        for key, val in (("camera", cam), ("random", rnd)):
            series[key][0].append(jm.num_faces)
            series[key][1].append(val)
    print("\n## Throughput against the number of triangles (bunny decimated / subdivided, 256x256 rays)\n")
    print("| triangles | build s | BVH bytes per triangle | camera Mrays/s | random Mrays/s |")
    print("| ---: | ---: | ---: | ---: | ---: |")
    for f, build_s, per_tri, cam, rnd in rows:
        print(f"| {f:,} | {build_s:.2f} | {per_tri:.0f} | {cam:.3f} | {rnd:.3f} |")
    _plot("scaling_triangles", "triangles", series)


if __name__ == "__main__":
    main()
