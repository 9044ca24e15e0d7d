"""Occupancy (inside/outside of points): jaxcast's contains against Open3D's
RaycastingScene.compute_occupancy (Embree), in the same run.

Points on a regular grid of ``--grid``^3 over a box 1.4x the mesh's bounding box, on
the Stanford bunny (a scan with holes) and the two CAD meshes of ``jaxcast/data``.
Prints a Markdown table: medians of ``--repeats`` warm calls, the first call (table
build and compiles) separately, one and two threads (``JAXCAST_NUM_THREADS``, set per
call), jaxcast with and without its solid-cell table, and how many answers differ from
Open3D's, with the differing points checked against a float64 winding number.
``--save-answers FILE`` writes jaxcast's answers (``.npz``, one array per mesh);
``--answers FILE`` counts the points where they differ from such a file's (another
checkout's, say), in the column "answers unlike the file's".

    python benchmarks/occupancy.py [--grid 64] [--repeats 5] [--quick] [--answers FILE]
"""

from __future__ import annotations

import argparse
import os
import time


def grid_points(tm, n: int):
    import numpy as np

    lo, hi = tm.bounds
    centre, extent = (lo + hi) / 2, (hi - lo) * 1.4
    axes = [np.linspace(centre[i] - extent[i] / 2, centre[i] + extent[i] / 2, n) for i in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--rays-grid", type=int, default=24,
                        help="grid of the table-free comparison (three full rays per point)")
    parser.add_argument("--meshes", default="bunny,fandisk,rocker-arm")
    parser.add_argument("--quick", action="store_true", help="a 32^3 grid, the bunny only, 3 repeats")
    parser.add_argument("--answers", help="an .npz of answers (from --save-answers) to compare with")
    parser.add_argument("--save-answers", help="write jaxcast's answers to this .npz")
    args = parser.parse_args()
    meshes = args.meshes.split(",")
    if args.quick:
        args.grid, args.repeats, meshes = 32, 3, ["bunny"]
    import jax
    import numpy as np
    import open3d as o3d
    import trimesh

    from common import BUNNY, machine, median_time  # first: this checkout's jaxcast
    import jaxcast as jc
    from jaxcast.testing import load_trimesh, winding_number

    print(f"# {machine()}; {args.grid}^3 points over 1.4x each mesh's box; medians of {args.repeats} warm calls")
    reference = dict(np.load(args.answers)) if args.answers else {}
    saved = {}
    print("| mesh | triangles | engine | threads | first call (s) | warm call (s) | Open3D's time / this one's | answers unlike Open3D's | of those, Open3D wrong (winding number) | answers unlike the file's |")
    print("| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name in meshes:
        tm = trimesh.load(BUNNY, process=False) if name == "bunny" else load_trimesh(name)
        pts = grid_points(tm, args.grid)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(np.asarray(tm.vertices, np.float32)),
                            o3d.core.Tensor(np.asarray(tm.faces, np.uint32)))
        query = o3d.core.Tensor(pts)
        first = time.perf_counter()
        theirs = scene.compute_occupancy(query).numpy().astype(bool)
        first_o3d = time.perf_counter() - first
        bvh = jc.BVH.build(jc.Mesh.from_trimesh(tm))
        rows = []
        timings = {}

        def timed(threads, fn):
            os.environ["JAXCAST_NUM_THREADS"] = str(threads)
            try:
                return median_time(lambda: jax.block_until_ready(fn()), 1)
            finally:
                os.environ.pop("JAXCAST_NUM_THREADS")

        start = time.perf_counter()
        ours = np.asarray(jc.contains(bvh, pts))
        first_ours = time.perf_counter() - start
        saved[name] = ours
        unlike_file = str(int(np.sum(ours != reference[name]))) if name in reference else ""
        # Alternate the engines in one loop: the machine is shared and noisy.
        samples = {key: [] for key in ("o3d", 1, 2)}
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            scene.compute_occupancy(query)
            samples["o3d"].append(time.perf_counter() - t0)
            for threads in (1, 2):
                samples[threads].append(timed(threads, lambda: jc.contains(bvh, pts)))
        for key, values in samples.items():
            timings[key] = float(np.median(values))
        differ = np.flatnonzero(ours != theirs)
        truth = winding_number(tm.vertices, tm.faces, pts[differ].astype(np.float64)) > 0.5
        o3d_wrong = int(np.sum(theirs[differ] != truth))
        f = len(tm.faces)
        rows.append([name, f, "Open3D compute_occupancy", "all", first_o3d, timings["o3d"], 1.0, "", "", ""])
        for threads in (1, 2):
            rows.append([name, f, "jaxcast contains", threads, first_ours if threads == 2 else None,
                         timings[threads], timings["o3d"] / timings[threads], len(differ), o3d_wrong,
                         unlike_file])
        # Without the table (three full rays per point) on a smaller grid: the cost it saves.
        small = grid_points(tm, args.rays_grid)
        jax.block_until_ready(jc.contains(bvh, small, table=False))
        t_rays = median_time(lambda: jax.block_until_ready(jc.contains(bvh, small, table=False)), 1)
        scale = len(pts) / len(small)
        rows.append([name, f, f"jaxcast contains(table=False), {args.rays_grid}^3 points scaled", 2, None,
                     t_rays * scale, timings["o3d"] / (t_rays * scale), "", "", ""])
        for row in rows:
            cells = [row[0], str(row[1]), row[2], str(row[3]),
                     "" if row[4] is None else f"{row[4]:.2f}", f"{row[5]:.4f}", f"{row[6]:.2f}",
                     str(row[7]), str(row[8]), row[9]]
            print("| " + " | ".join(cells) + " |", flush=True)
    if args.save_answers:
        np.savez(args.save_answers, **saved)


if __name__ == "__main__":
    main()
