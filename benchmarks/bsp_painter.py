"""BSP trees: tree size, depth and build time per splitter, then the lecture's moving
camera: per-frame cost of the BSP painter's order vs sorting triangles by depth vs the
closest-hit (z-buffer-like) image, as the camera circles a mesh.

    python benchmarks/bsp_painter.py            # spot (5,856 triangles), 64 x 64, 12 frames
    python benchmarks/bsp_painter.py --quick    # a 1,500-triangle piece of spot, 32 x 32, 4 frames

Prints markdown tables, for the mesh and for a random soup of intersecting triangles
(where no per-triangle sort can be right). "wrong px" counts pixels whose triangle differs from the
closest-hit image (edges included, so a correct order still shows a few).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402,F401  (first: this checkout's jaxcast)
import jaxcast as jc  # noqa: E402
from jaxcast.geometry import default_scene_path
from jaxcast.renderer.painter import rasterize_in_order, render_painter


def dense_soup(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, size=(n, 1, 3)) + rng.normal(size=(n, 3, 3)) * 0.25


def timed(fn, *args, repeat: int = 1):
    """Seconds per call (after the result is ready) and the last result."""
    t0 = time.perf_counter()
    for _ in range(repeat):
        out = jax.block_until_ready(fn(*args))
    return (time.perf_counter() - t0) / repeat, out


def tree_table(scenes: dict, splitters) -> tuple[list[str], dict]:
    rows = ["| scene | splitter | inputs | fragments | fragments / input | nodes | depth | build s |",
            "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    trees = {}
    for name, tris in scenes.items():
        for splitter in splitters:
            t0 = time.perf_counter()
            tree = jc.BSP.build(tris, splitter=splitter)
            seconds = time.perf_counter() - t0
            s = tree.stats
            trees[name, splitter] = tree
            rows.append(f"| {name} | {splitter} | {s['inputs']} | {s['fragments']} | "
                        f"{s['fragments'] / s['inputs']:.2f} | {s['nodes']} | {s['depth']} | {seconds:.3f} |")
    return rows, trees


def orbit(tris: np.ndarray, frames: int, size: int):
    lo, hi = tris.reshape(-1, 3).min(0), tris.reshape(-1, 3).max(0)
    center, radius = (lo + hi) / 2, np.linalg.norm(hi - lo)
    for k in range(frames):
        a = 2 * np.pi * k / frames
        eye = center + radius * np.array([np.cos(a), 0.35, np.sin(a)])
        yield jc.Camera.look_at(eye, center, up=(0, 1, 0), fov_deg=40.0, width=size, height=size)


def frame_table(name: str, tris: np.ndarray, tree: jc.BSP, frames: int, size: int) -> list[str]:
    mesh = jc.Mesh(tris.reshape(-1, 3), np.arange(tris.shape[0] * 3).reshape(-1, 3))
    bvh = jc.BVH.build(mesh)
    tri_j = jnp.asarray(tris, jnp.float32)
    labels = jnp.arange(tris.shape[0], dtype=jnp.int32)
    centroids = tri_j.mean(axis=1)

    @jax.jit
    def depth_sort(eye):  # farthest centroid first: the per-frame sort BSP avoids
        return jnp.argsort(-jnp.sum((centroids - eye) ** 2, axis=1)).astype(jnp.int32)

    @jax.jit
    def sorted_render(camera):
        return rasterize_in_order(tri_j, labels, depth_sort(camera.eye), camera)

    def closest_image(camera):
        return jc.closest_hit(bvh, camera.rays()).prim.reshape(size, size)

    cams = list(orbit(tris, frames + 1, size))
    methods = {
        "BSP painter's order": lambda c: jc.painter_order(tree, c.eye),
        "sort triangles by depth": lambda c: depth_sort(c.eye),
        f"closest-hit image (BVH, {size}x{size} rays)": closest_image,
        f"painter render, BSP order ({size}x{size})": lambda c: render_painter(tree, c),
        f"painter render, depth-sorted ({size}x{size})": sorted_render,
    }
    compile_s, per_frame, images = {}, {}, {}
    for label, fn in methods.items():
        compile_s[label], _ = timed(fn, cams[0])  # first call: compile + run
        total, outs = 0.0, []
        for cam in cams[1:]:
            s, out = timed(fn, cam)
            total += s
            outs.append(np.asarray(out))
        per_frame[label] = total / frames
        images[label] = outs
    truth = images[f"closest-hit image (BVH, {size}x{size} rays)"]
    rows = [f"\n**{name}**: {tris.shape[0]} triangles, BSP (`{tree.info.as_dict()['splitter']}`) "
            f"{tree.num_fragments} fragments, {tree.num_nodes} nodes, depth {tree.depth}; "
            f"{frames} frames on a circle\n",
            "| per frame | ms | first call s | wrong px / frame |", "| --- | ---: | ---: | ---: |"]
    for label in methods:
        wrong = ""
        if label.startswith("painter render"):
            wrong = f"{np.mean([(a != b).sum() for a, b in zip(images[label], truth)]):.1f}"
        rows.append(f"| {label} | {1e3 * per_frame[label]:.2f} | {compile_s[label]:.2f} | {wrong} |")
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small mesh, few frames")
    ap.add_argument("--mesh", default=default_scene_path(), help="mesh file (default: built-in spot)")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--size", type=int, default=None, help="image side in pixels")
    args = ap.parse_args(argv)
    frames = args.frames or (4 if args.quick else 12)
    size = args.size or (32 if args.quick else 64)
    mesh = jc.load(args.mesh)
    tris = np.asarray(mesh.vertices, np.float64)[np.asarray(mesh.faces)]
    if args.quick:
        tris = tris[:1500]
    mesh_name = os.path.basename(args.mesh).split(".")[0] + (" (first 1500)" if args.quick else "")
    soup_n = 60 if args.quick else 300
    soup_name = f"random soup ({soup_n})"
    scenes = {soup_name: dense_soup(soup_n), mesh_name: tris}
    print(f"# BSP painter benchmark ({platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, jax {jax.__version__}, {jax.devices()[0].platform})\n")
    rows, trees = tree_table(scenes, ("first", "random", "sampled"))
    print("\n".join(rows))
    sys.stdout.flush()
    for name in (mesh_name, soup_name):  # the soup's triangles intersect: sorting fails there
        print("\n".join(frame_table(name, scenes[name], trees[name, "sampled"], frames, size)))
        sys.stdout.flush()


if __name__ == "__main__":
    main()
