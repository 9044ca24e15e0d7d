"""Primary rays on the Stanford bunny: jaxcast against the peers installed here.

    python benchmarks/primary_rays.py [--size 512] [--repeats 5] [--quick]

Prints Mrays/s (median of repeats) for closest hit with both kernels, any hit, and
random (incoherent) rays, the BVH build time and the first call's compile time, beside
Embree (through embreex and Open3D, when installed) and trimesh's numpy engine, all
measured in the same run. Peers missing from this environment are reported as such.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import BUNNY, camera_rays, machine, median_time, random_rays  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mesh", default=BUNNY)
    parser.add_argument("--size", type=int, default=512, help="image is size x size")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--trimesh-rays", type=int, default=8192,
                        help="rays timed for trimesh's slow numpy engine (a subset)")
    parser.add_argument("--devices", type=int, default=1,
                        help="also shard the rays over this many host CPU devices")
    parser.add_argument("--quick", action="store_true", help="128x128, 3 repeats")
    args = parser.parse_args()
    if args.quick:
        args.size, args.repeats, args.trimesh_rays = 128, 3, 2048
    if args.devices > 1:  # must be set before JAX starts
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   f" --xla_force_host_platform_device_count={args.devices}")

    import jax
    import trimesh

    import jaxcast as jc

    tm = trimesh.load(args.mesh, process=False)
    mesh = jc.Mesh.from_trimesh(tm)
    o, d = camera_rays(mesh, args.size, args.size)
    n = len(o)
    ro, rd = random_rays(mesh, n)
    rows = []  # (engine, query, rays, Mrays/s, note)

    t0 = time.perf_counter()
    bvh = jc.BVH.build(mesh)
    build_s = time.perf_counter() - t0
    rays = jc.Rays(o, d)
    t0 = time.perf_counter()
    hits = jax.block_until_ready(jc.closest_hit(bvh, rays))
    first_s = time.perf_counter() - t0
    hit_frac = float(np.mean(np.asarray(hits.prim) >= 0))
    for kernel in ("watertight", "moller"):
        jax.block_until_ready(jc.closest_hit(bvh, rays, kernel=kernel))
        s = median_time(lambda: jax.block_until_ready(jc.closest_hit(bvh, rays, kernel=kernel)),
                        args.repeats)
        rows.append(("jaxcast BVH", f"closest, {kernel}", "camera", n / s / 1e6, ""))
    jax.block_until_ready(jc.any_hit(bvh, rays))
    s = median_time(lambda: jax.block_until_ready(jc.any_hit(bvh, rays)), args.repeats)
    rows.append(("jaxcast BVH", "any, watertight", "camera", n / s / 1e6, ""))
    rand = jc.Rays(ro, rd)
    jax.block_until_ready(jc.closest_hit(bvh, rand))
    s = median_time(lambda: jax.block_until_ready(jc.closest_hit(bvh, rand)), args.repeats)
    rows.append(("jaxcast BVH", "closest, watertight", "random", n / s / 1e6, ""))
    if args.devices > 1:
        mesh_devices = jax.make_mesh((args.devices,), ("rays",))
        spec = jax.sharding.NamedSharding(mesh_devices, jax.sharding.PartitionSpec("rays"))
        sharded = jax.device_put(rays, spec)
        jax.block_until_ready(jc.closest_hit(bvh, sharded))
        s = median_time(lambda: jax.block_until_ready(jc.closest_hit(bvh, sharded)), args.repeats)
        rows.append((f"jaxcast BVH, {args.devices} devices", "closest, watertight", "camera",
                     n / s / 1e6, "rays sharded, shard_map"))
    jaxcast_mrays = rows[0][3]

    # --- peers ------------------------------------------------------------------------
    try:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        scene = rtcore_scene.EmbreeScene()
        TriangleMesh(scene, np.asarray(tm.vertices, np.float32)[np.asarray(tm.faces)])
        o32, d32 = o.astype(np.float32), d.astype(np.float32)
        scene.run(o32, d32)
        s = median_time(lambda: scene.run(o32, d32, output=1), args.repeats)
        rows.append(("embreex (Embree 4)", "closest", "camera", n / s / 1e6, ""))
    except ImportError:
        rows.append(("embreex (Embree 4)", "closest", "camera", float("nan"), "not installed"))
    try:
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(np.asarray(tm.vertices, np.float32)),
                            o3d.core.Tensor(np.asarray(tm.faces, np.uint32)))
        rays_o3d = o3d.core.Tensor(np.concatenate([o, d], axis=1).astype(np.float32))
        scene.cast_rays(rays_o3d)
        s = median_time(lambda: scene.cast_rays(rays_o3d), args.repeats)
        rows.append(("Embree via Open3D", "closest", "camera", n / s / 1e6, ""))
        scene.test_occlusions(rays_o3d)
        s = median_time(lambda: scene.test_occlusions(rays_o3d), args.repeats)
        rows.append(("Embree via Open3D", "any", "camera", n / s / 1e6, ""))
    except ImportError:
        rows.append(("Embree via Open3D", "closest", "camera", float("nan"), "not installed"))
    k = min(args.trimesh_rays, n)
    sel = np.random.default_rng(0).choice(n, k, replace=False)
    engine = trimesh.ray.ray_triangle.RayMeshIntersector(tm)
    engine.intersects_first(o[sel[:16]], d[sel[:16]])  # build its rtree once
    s = median_time(lambda: engine.intersects_first(o[sel], d[sel]), 1)
    rows.append(("trimesh numpy engine", "closest", "camera", k / s / 1e6, f"{k} of the rays"))

    print(f"# Primary rays: {os.path.basename(args.mesh)}, {mesh.num_faces} triangles, "
          f"{args.size}x{args.size} rays ({100 * hit_frac:.0f}% hit), median of {args.repeats}")
    print(f"Machine: {machine()}")
    print(f"jaxcast BVH build {build_s:.2f} s ({bvh.stats['internal_nodes']} nodes, "
          f"{bvh.nbytes / 1e6:.1f} MB); first closest_hit call (compile + run) {first_s:.2f} s\n")
    sharded_mrays = [r[3] for r in rows if "devices" in r[0]]
    head = "| engine | query | rays | Mrays/s | jaxcast (1 device) / engine |"
    head += f" jaxcast ({args.devices} devices) / engine |" if sharded_mrays else ""
    print(head + " note |")
    print("| --- | --- | --- | ---: | ---: |" + (" ---: |" if sharded_mrays else "") + " --- |")
    for engine_name, query, kind, mrays, note in rows:
        peer = np.isfinite(mrays) and not engine_name.startswith("jaxcast")
        ratios = [jaxcast_mrays] + sharded_mrays[:1]
        cells = [f"{r / mrays:.3g}x" if peer else "" for r in ratios]
        m = f"{mrays:.3f}" if np.isfinite(mrays) else "-"
        print(f"| {engine_name} | {query} | {kind} | {m} | " + " | ".join(cells) + f" | {note} |")


if __name__ == "__main__":
    main()
