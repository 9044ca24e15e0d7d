"""Point queries on the bunny: jaxcast's closest point and signed distance against
Open3D's RaycastingScene (Embree) and trimesh.proximity, in the same run.

Two point sets of ``--points`` each: uniform in a box 1.4x the mesh's, and within 1%
of the diagonal of the surface (surface samples moved by a normal offset of that
scale: the SDF-learning case). Prints a Markdown table; the ratio on a peer's row is
jaxcast's best throughput (one device or ``--devices``, whichever is faster) over the
peer's, and accuracy columns compare each engine's distances with jaxcast's on the
same points (the float64 check is in the tests).

    python benchmarks/proximity.py [--points 200000] [--devices 2]
"""

from __future__ import annotations

import argparse
import os
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=200_000)
    parser.add_argument("--trimesh-points", type=int, default=2_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--devices", type=int, default=1,
                        help="also shard the points over this many host CPU devices")
    args = parser.parse_args()
    if args.devices > 1:  # must be set before JAX starts
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   f" --xla_force_host_platform_device_count={args.devices}")
    import jax
    import numpy as np
    import open3d as o3d
    import trimesh

    from common import BUNNY, machine, median_time  # first: this checkout's jaxcast
    import jaxcast as jc

    tm = trimesh.load(BUNNY, process=False)
    mesh = jc.Mesh.from_trimesh(tm)
    t0 = time.perf_counter()
    bvh = jc.BVH.build(mesh)
    build = time.perf_counter() - t0
    lo, hi = tm.bounds
    diag = float(np.linalg.norm(hi - lo))
    rng = np.random.default_rng(0)
    n = args.points
    box = ((lo + hi) / 2 + rng.uniform(-0.7, 0.7, (n, 3)) * (hi - lo)).astype(np.float32)
    s, face = trimesh.sample.sample_surface(tm, n, seed=1)
    near = (s + tm.face_normals[face] * rng.uniform(-0.01, 0.01, (n, 1)) * diag).astype(np.float32)

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(tm.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(tm.faces, np.uint32)))
    print(f"# {machine()}; bunny {len(tm.faces)} triangles; BVH build {build:.2f} s; "
          f"{n} points per set; medians of {args.repeats}")
    print("| points | engine | query | Mpoints/s | jaxcast's throughput / this engine's | max abs(distance - jaxcast's) / diagonal | sign disagreements |")
    print("| --- | --- | --- | ---: | ---: | ---: | ---: |")
    sharding = None
    if args.devices > 1:
        dmesh = jax.make_mesh((args.devices,), ("points",))
        sharding = jax.sharding.NamedSharding(dmesh, jax.sharding.PartitionSpec("points"))
    for label, pts in (("box 1.4x", box), ("within 1% of the surface", near)):
        rows = []
        first = time.perf_counter()
        ours = jc.closest_point(bvh, pts)
        jax.block_until_ready(ours)
        first = time.perf_counter() - first
        sd = jc.signed_distance(bvh, pts)
        jax.block_until_ready(sd)
        d_ours, sd_ours = np.asarray(ours.distance), np.asarray(sd)
        t_cp = median_time(lambda: jax.block_until_ready(jc.closest_point(bvh, pts)), args.repeats)
        t_sd = median_time(lambda: jax.block_until_ready(jc.signed_distance(bvh, pts)), args.repeats)
        rows.append(["jaxcast BVH", "closest_point", n / t_cp / 1e6, None, 0.0, ""])
        rows.append(["jaxcast BVH", "signed_distance", n / t_sd / 1e6, None, 0.0, ""])
        best_cp, best_sd = t_cp, t_sd  # the faster of one device and all of them
        if sharding is not None:
            sp = jax.device_put(pts, sharding)
            jax.block_until_ready(jc.closest_point(bvh, sp))
            jax.block_until_ready(jc.signed_distance(bvh, sp))
            t2 = median_time(lambda: jax.block_until_ready(jc.closest_point(bvh, sp)), args.repeats)
            t3 = median_time(lambda: jax.block_until_ready(jc.signed_distance(bvh, sp)), args.repeats)
            rows.append([f"jaxcast BVH, {args.devices} devices", "closest_point", n / t2 / 1e6, None, 0.0, ""])
            rows.append([f"jaxcast BVH, {args.devices} devices", "signed_distance", n / t3 / 1e6, None, 0.0, ""])
            best_cp, best_sd = min(t_cp, t2), min(t_sd, t3)
        q = o3d.core.Tensor(pts)
        cp = scene.compute_closest_points(q)
        o3_pts = cp["points"].numpy()
        o3_d = np.linalg.norm(o3_pts - pts, axis=1)
        o3_sd = scene.compute_signed_distance(q).numpy()
        t_o3 = median_time(lambda: scene.compute_closest_points(q), args.repeats)
        t_o3s = median_time(lambda: scene.compute_signed_distance(q), args.repeats)
        rows.append(["Open3D (Embree)", "compute_closest_points", n / t_o3 / 1e6, best_cp / t_o3,
                     float(np.max(np.abs(o3_d - d_ours)) / diag), ""])
        rows.append(["Open3D (Embree)", "compute_signed_distance", n / t_o3s / 1e6, best_sd / t_o3s,
                     float(np.max(np.abs(np.abs(o3_sd) - d_ours)) / diag),
                     int(np.sum((o3_sd < 0) != (sd_ours < 0)))])
        m = args.trimesh_points
        t_tm = median_time(lambda: trimesh.proximity.closest_point(tm, pts[:m]), 1)
        _, tm_d, _ = trimesh.proximity.closest_point(tm, pts[:m])
        rows.append([f"trimesh.proximity ({m} of the points)", "closest_point", m / t_tm / 1e6,
                     best_cp / n / (t_tm / m), float(np.max(np.abs(tm_d - d_ours[:m])) / diag), ""])
        for engine, query, rate, ratio, err, signs in rows:
            ratio_s = "" if ratio is None else f"{1 / ratio:,.2f}x"
            print(f"| {label} | {engine} | {query} | {rate:.3g} | {ratio_s} | {err:.1e} | {signs} |")
        print(f"# {label}: first closest_point call (compile included) {first:.2f} s")


if __name__ == "__main__":
    main()
