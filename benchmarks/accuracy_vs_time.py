"""What accuracy costs in time: kernels, precisions and accelerators on the same rays.

    python benchmarks/accuracy_vs_time.py [--quick] [--leak-rays N] [--spawn-rays N]

Three measurements, all in one run (the machine is shared: compare within a run):

1. **Price list.** For each configuration (kernel ``moller``/``watertight``, float32 or
   float64, accelerator and its main parameter): throughput of ``closest_hit`` on
   incoherent rays (Mrays/s, median of repeats) and, on the same rays, hit/miss
   disagreement with a float64 NumPy brute force (``jaxcast.testing``, run on the
   same float32-rounded inputs) and the relative error of ``t``; plus leaks per million
   on rays from inside the closed meshes aimed exactly at vertices and edge midpoints
   (a leak: the ray escapes without hitting anything; a subset of the rays of 2 for
   most configurations). BruteForce and BSP run on a small closed mesh (an icosphere).
2. **Leaks at scale.** BVH, float32, both kernels, at least 10 million vertex/edge rays
   over ``jaxcast/data/fandisk.obj.gz`` and ``jaxcast/data/rocker-arm.obj.gz`` in full mode,
   timed in the same run (watertight/Möller time ratio), beside Embree (Open3D
   ``RaycastingScene``) on the very same float32 rays.
3. **Self-hits of secondary rays** at scales 1e-3, 1 and 1e6 (fandisk, float32):
   primary rays hit the mesh, then secondary rays (half random directions on both
   sides, half grazing at 1e-1 ... 1e-7 rad and exactly tangent) start at the hit. A
   self-hit: the secondary ray's closest hit (BVH, watertight) is the triangle it
   leaves (at least ``--spawn-rays`` secondary rays per scale). Methods: no offset, fixed epsilon ``tmin = 1e-4``, ``jc.spawn`` without
   ``accel`` and ``jc.spawn(..., accel=bvh)``.

Prints markdown tables and writes the accuracy/time frontier to
``benchmarks/results/accuracy_vs_time.png`` (needs matplotlib, the ``bench`` extra).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))  # this checkout's jaxcast
from common import RESULTS, machine, median_time  # noqa: E402
from jaxcast.testing import brute_force, inside_points, load_trimesh, random_box_rays  # noqa: E402

CHUNK = 1 << 18  # rays per query call in the big runs: one compiled shape


# --- rays -------------------------------------------------------------------------
def vertex_edge_targets(tm) -> np.ndarray:
    """Every vertex and every edge midpoint."""
    return np.concatenate([tm.vertices, tm.vertices[tm.edges_unique].mean(axis=1)])


class LeakRays:
    """Rays from interior points to every vertex/edge target, float32, generated in
    chunks: ray ``k`` goes from point ``k // T`` to target ``k % T``."""

    def __init__(self, tm, n_points: int, rng):
        self.tm = tm
        self.targets = vertex_edge_targets(tm)
        self.points = inside_points(tm, n_points, rng, oversample=3)
        self.count = len(self.points) * len(self.targets)

    def chunk(self, start: int, size: int, dtype=np.float32):
        k = np.arange(start, min(start + size, self.count))
        o = self.points[k // len(self.targets)]
        d = self.targets[k % len(self.targets)] - o
        return o.astype(np.float32).astype(dtype), d.astype(np.float32).astype(dtype)

    def subset(self, n: int, rng):
        k = np.sort(rng.choice(self.count, min(n, self.count), replace=False))
        o = self.points[k // len(self.targets)]
        d = self.targets[k % len(self.targets)] - o
        return o.astype(np.float32), d.astype(np.float32)


def random_rays(tm, n: int, rng, bounds=None):
    """Incoherent rays: from a sphere around the mesh towards points in its box."""
    lo, hi = tm.bounds if bounds is None else bounds
    return random_box_rays(rng, lo, hi, n)


def padded(o, d, size):
    """Pad to ``size`` rays (repeats of ray 0) so every call has one shape."""
    n = len(o)
    if n == size:
        return o, d
    pad = size - n
    return np.concatenate([o, np.repeat(o[:1], pad, 0)]), np.concatenate([d, np.repeat(d[:1], pad, 0)])


# --- configurations ------------------------------------------------------------------
def build(kind: str, param, mesh):
    import jaxcast as jc

    if kind == "BVH":
        return jc.BVH.build(mesh, leaf_size=param)
    if kind == "Grid":
        return jc.Grid.build(mesh, resolution=param)
    if kind == "Octree":
        return jc.Octree.build(mesh, leaf_size=param)
    if kind == "BruteForce":
        return jc.BruteForce.build(mesh)
    if kind == "BSP":
        return jc.BSP.build(mesh, splitter="sampled")
    raise ValueError(kind)


def price_list(args, meshes, small, rng):
    """Section 1: one row per configuration."""
    import jax

    import jaxcast as jc

    configs = [("BVH", 2), ("BVH", 4), ("BVH", 8), ("Grid", None), ("Octree", 8)]
    if not args.quick:
        configs += [("Grid", 16)]
    small_configs = [("BruteForce", None), ("BSP", None), ("BVH", 4)]
    rows = []
    jobs = [(name, tm, configs) for name, tm, _ in meshes[:1]] + [("icosphere", small[1], small_configs)]
    for mesh_name, tm, cfgs in jobs:
        o, d = random_rays(tm, args.random_rays, rng)
        v32 = tm.vertices.astype(np.float32)
        t0 = time.perf_counter()
        ref_t, ref_p, _, _ = brute_force(v32.astype(np.float64), tm.faces, o.astype(np.float64),
                                         d.astype(np.float64))
        ref_s = time.perf_counter() - t0
        ref_hit = np.isfinite(ref_t)
        leak = LeakRays(tm, 8 if mesh_name == "icosphere" else 16, rng)
        lo_, ld_ = leak.subset(args.subset_leak_rays, rng)
        print(f"  {mesh_name}: {len(o)} random rays (float64 reference {ref_s:.1f} s), "
              f"{len(lo_)} vertex/edge rays", flush=True)
        for precision in ("float32", "float64"):
            with jax.enable_x64(precision == "float64"):
                dt = np.float32 if precision == "float32" else np.float64
                mesh = jc.Mesh(v32.astype(dt), tm.faces)
                rays = jc.Rays(o.astype(dt), d.astype(dt))
                lrays = jc.Rays(lo_.astype(dt), ld_.astype(dt))
                for kind, param in cfgs:
                    if kind == "BruteForce" and mesh_name != "icosphere":
                        continue
                    t0 = time.perf_counter()
                    try:
                        accel = build(kind, param, mesh)
                    except Exception as e:  # report, keep going
                        print(f"    {kind}({param}) build failed: {e}")
                        continue
                    build_s = time.perf_counter() - t0
                    for kernel in ("moller", "watertight"):
                      try:
                        run = lambda: jax.block_until_ready(jc.closest_hit(accel, rays, kernel=kernel))  # noqa: E731
                        t0 = time.perf_counter()
                        hits = run()
                        compile_s = time.perf_counter() - t0
                        sec = median_time(run, args.repeats)
                        t = np.asarray(hits.t, np.float64)
                        hit = np.asarray(hits.prim) >= 0
                        both = hit & ref_hit
                        rel = np.abs(t[both] - ref_t[both]) / np.abs(ref_t[both])
                        lh = np.asarray(jc.any_hit(accel, lrays, kernel=kernel))
                        label = f"{kind}" + ("" if param is None else f"({param})")
                        rows.append(dict(
                            mesh=mesh_name, accel=label, kernel=kernel, precision=precision,
                            mrays=len(o) / sec / 1e6, build_s=build_s, compile_s=compile_s,
                            disagree_pm=1e6 * np.mean(hit != ref_hit),
                            rel_t_med=float(np.median(rel)) if rel.size else np.nan,
                            rel_t_max=float(np.max(rel)) if rel.size else np.nan,
                            leaks=int((~lh).sum()), leak_rays=len(lh),
                            leaks_pm=1e6 * np.mean(~lh)))
                        r = rows[-1]
                        print(f"    {mesh_name} {label} {kernel} {precision}: {r['mrays']:.3g} Mrays/s, "
                              f"disagree {r['disagree_pm']:.0f}/M, leaks {r['leaks']}/{r['leak_rays']}",
                              flush=True)
                      except Exception as e:  # report, keep going
                        print(f"    {kind}({param}) {kernel} failed: {type(e).__name__}: {e}")
    return rows


def leak_run(args, meshes):
    """Section 2: BVH float32 watertight vs Moller on all the big set, and Embree."""
    import jax

    import jaxcast as jc

    out = []
    for name, tm, leak in meshes:
        mesh = jc.Mesh(tm.vertices.astype(np.float32), tm.faces)
        bvh = jc.BVH.build(mesh)
        n = min(leak.count, args.leak_rays_per_mesh)
        res = {k: dict(leaks=0, sec=0.0) for k in ("watertight", "moller")}
        embree = dict(leaks=0, sec=0.0)
        scene = None
        try:
            import open3d as o3d

            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(tm.vertices.astype(np.float32)),
                                o3d.core.Tensor(tm.faces.astype(np.uint32)))
        except Exception as e:  # pragma: no cover - optional peer
            print(f"  Open3D unavailable: {e}")
        # Warm up both kernels on one chunk shape.
        o, d = padded(*leak.chunk(0, CHUNK), CHUNK)
        for kernel in res:
            jax.block_until_ready(jc.any_hit(bvh, jc.Rays(o, d), kernel=kernel))
        for start in range(0, n, CHUNK):
            o, d = leak.chunk(start, min(CHUNK, n - start))
            m = len(o)
            o, d = padded(o, d, CHUNK)
            rays = jc.Rays(o, d)
            for kernel in res:  # interleaved, so load changes hit both alike
                t0 = time.perf_counter()
                h = np.asarray(jax.block_until_ready(jc.any_hit(bvh, rays, kernel=kernel)))
                res[kernel]["sec"] += time.perf_counter() - t0
                res[kernel]["leaks"] += int((~h[:m]).sum())
            if scene is not None:
                import open3d as o3d

                t0 = time.perf_counter()
                ans = scene.cast_rays(o3d.core.Tensor(np.concatenate([o[:m], d[:m]], 1)))
                t_hit = ans["t_hit"].numpy()
                embree["sec"] += time.perf_counter() - t0
                embree["leaks"] += int(np.isinf(t_hit).sum())
        out.append(dict(mesh=name, rays=n, faces=len(tm.faces), points=len(leak.points),
                        targets=len(leak.targets), watertight=res["watertight"],
                        moller=res["moller"], embree=embree if scene is not None else None))
        print(f"  {name}: {n} rays, watertight {res['watertight']}, moller {res['moller']}, "
              f"embree {embree if scene is not None else 'n/a'}", flush=True)
    return out


def closest_bvh_ratio(args, meshes, rng):
    """Closest hit (full BVH traversal with pruning) timed for both kernels, interleaved."""
    import jax

    import jaxcast as jc

    name, tm, _ = meshes[0]
    mesh = jc.Mesh(tm.vertices.astype(np.float32), tm.faces)
    bvh = jc.BVH.build(mesh)
    o, d = random_rays(tm, args.random_rays, rng)
    rays = jc.Rays(o, d)
    times = {"moller": [], "watertight": []}
    for k in times:
        jax.block_until_ready(jc.closest_hit(bvh, rays, kernel=k))
    for _ in range(max(3, args.repeats)):
        for k in times:
            t0 = time.perf_counter()
            jax.block_until_ready(jc.closest_hit(bvh, rays, kernel=k))
            times[k].append(time.perf_counter() - t0)
    med = {k: float(np.median(v)) for k, v in times.items()}
    return dict(mesh=name, rays=len(o), moller=med["moller"], watertight=med["watertight"],
                ratio=med["watertight"] / med["moller"])


def self_hits(args, tm, rng):
    """Section 3: self-hit counts per method and scale."""
    import jax.numpy as jnp

    import jaxcast as jc
    from jaxcast.rays import unchecked_rays

    out = []
    n_total = args.spawn_rays
    for scale in (1e-3, 1.0, 1e6):
        v = (tm.vertices * scale).astype(np.float32)
        mesh = jc.Mesh(v, tm.faces)
        bvh = jc.BVH.build(mesh)
        v64 = v.astype(np.float64)
        fn = np.cross(v64[tm.faces[:, 1]] - v64[tm.faces[:, 0]], v64[tm.faces[:, 2]] - v64[tm.faces[:, 0]])
        fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
        counts = {m: 0 for m in ("no offset", "tmin = 1e-4", "spawn, no accel", "spawn(accel=bvh)")}
        n_hit = 0
        while n_hit < n_total:  # until n_total secondary rays (primaries that hit)
            o, d = random_rays(None, CHUNK, rng, bounds=(v64.min(0), v64.max(0)))
            rays = jc.Rays(o, d)
            hits = jc.closest_hit(bvh, rays)
            prim = np.asarray(hits.prim)
            hit = prim >= 0
            keep = np.cumsum(hit) <= n_total - n_hit  # count only the first n_total
            hit &= keep
            nrm = fn[np.maximum(prim, 0)]
            w = rng.normal(size=(CHUNK, 3))
            graze = rng.random(CHUNK) < 0.5
            tang = np.cross(nrm, rng.normal(size=(CHUNK, 3)))
            tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-300)
            k = rng.integers(1, 9, CHUNK)
            ang = np.where(k == 8, 0.0, 10.0 ** (-k.astype(float))) * rng.choice([-1, 1], CHUNK)
            w = np.where(graze[:, None], tang + ang[:, None] * nrm, w).astype(np.float32)
            w[~np.isfinite(w).all(1) | ~np.any(w != 0, axis=1)] = 1
            p = np.asarray(rays.at(hits.t))
            p = np.where(hit[:, None], p, o)
            methods = {
                "no offset": unchecked_rays(jnp.asarray(p), jnp.asarray(w), 0.0),
                "tmin = 1e-4": unchecked_rays(jnp.asarray(p), jnp.asarray(w), 1e-4),
                "spawn, no accel": jc.spawn(rays, hits, w),
                "spawn(accel=bvh)": jc.spawn(rays, hits, w, accel=bvh),
            }
            for m, r in methods.items():
                h2 = np.asarray(jc.closest_hit(bvh, r).prim)
                counts[m] += int(((h2 == prim) & hit).sum())
            n_hit += int(hit.sum())
        out.append(dict(scale=scale, rays=n_hit, **counts))
        print(f"  scale {scale:g}: {n_hit} secondary rays, self-hits {counts}", flush=True)
    return out


def frontier_png(rows, path):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed (pip install 'jaxcast[bench]'): no PNG")
        return
    fig, ax = plt.subplots(figsize=(8, 5.5))
    for r in rows:
        err = r["leaks_pm"] + r["disagree_pm"]
        marker = "o" if r["kernel"] == "watertight" else "x"
        color = "tab:blue" if r["precision"] == "float32" else "tab:orange"
        ax.scatter(r["mrays"], err + 1, marker=marker, color=color)
        ax.annotate(f"{r['mesh'][:4]} {r['accel']}", (r["mrays"], err + 1), fontsize=6,
                    xytext=(3, 2), textcoords="offset points")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("closest-hit throughput (Mrays/s, log)")
    ax.set_ylabel("1 + leaks/M + hit/miss disagreement/M (log)")
    ax.set_title("jaxcast: accuracy vs time (o watertight, x moller; blue f32, orange f64)")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fig.savefig(path, dpi=130)
    print(f"wrote {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small counts: a smoke run")
    parser.add_argument("--leak-rays", type=int, default=10_500_000,
                        help="vertex/edge rays over both meshes (BVH, float32, both kernels)")
    parser.add_argument("--spawn-rays", type=int, default=1_000_000, help="per scale")
    parser.add_argument("--random-rays", type=int, default=8192)
    parser.add_argument("--subset-leak-rays", type=int, default=100_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--skip", default="", help="comma list of sections to skip: price,leaks,spawn")
    args = parser.parse_args()
    if args.quick:
        args.leak_rays, args.spawn_rays, args.random_rays = 2 * CHUNK, CHUNK, 2048
        args.subset_leak_rays, args.repeats = 20_000, 2
    skip = set(filter(None, args.skip.split(",")))

    import trimesh

    print(f"machine: {machine()}")
    rng = np.random.default_rng(0)
    names = ["fandisk", "rocker-arm"]
    tms = [load_trimesh(n) for n in names]
    per_mesh = (args.leak_rays + len(tms) - 1) // len(tms)
    meshes = []
    for name, tm in zip(names, tms):
        assert tm.is_watertight, name
        targets = len(vertex_edge_targets(tm))
        n_points = max(8, -(-per_mesh // targets) + 1)
        meshes.append((name, tm, LeakRays(tm, n_points, rng)))
    args.leak_rays_per_mesh = per_mesh
    small = ("icosphere", trimesh.creation.icosphere(subdivisions=3))
    t_start = time.perf_counter()

    ratio = None
    if "leaks" not in skip:
        print("## leaks at scale (BVH, float32)")
        leaks = leak_run(args, meshes)
        ratio = closest_bvh_ratio(args, meshes, rng)
    if "price" not in skip:
        print("## price list")
        rows = price_list(args, meshes, small, rng)
    if "spawn" not in skip:
        print("## self-hits")
        spawn_rows = self_hits(args, tms[0], rng)

    print(f"\n# Accuracy vs time ({time.perf_counter() - t_start:.0f} s)\n\nmachine: {machine()}\n")
    if "leaks" not in skip:
        print("## Leaks through vertices and edges (rays from inside closed meshes, float32)\n")
        print("| mesh | faces | rays | watertight leaks | watertight s | Möller leaks | Möller s "
              "| Embree (Open3D) leaks | Embree s |")
        print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
        tot = dict(rays=0, w=0, m=0, e=0)
        for r in leaks:
            e = r["embree"]
            emb = f"{e['leaks']} | {e['sec']:.1f}" if e else "n/a | n/a"
            print(f"| {r['mesh']} | {r['faces']} | {r['rays']:,} | {r['watertight']['leaks']} | "
                  f"{r['watertight']['sec']:.1f} | {r['moller']['leaks']} | {r['moller']['sec']:.1f} | "
                  f"{emb} |")
            tot["rays"] += r["rays"]
            tot["w"] += r["watertight"]["leaks"]
            tot["m"] += r["moller"]["leaks"]
            tot["e"] += e["leaks"] if e else 0
        print(f"| **all** | | {tot['rays']:,} | **{tot['w']}** | | {tot['m']} "
              f"({1e6 * tot['m'] / max(tot['rays'], 1):.1f}/M) | | {tot['e']} "
              f"({1e6 * tot['e'] / max(tot['rays'], 1):.1f}/M) | |")
        anyhit = sum(r["watertight"]["sec"] for r in leaks) / max(sum(r["moller"]["sec"] for r in leaks), 1e-9)
        print(f"\nAny-hit BVH time, watertight / Möller: {anyhit:.2f}x. Closest-hit BVH on "
              f"{ratio['rays']} random rays ({ratio['mesh']}), median: watertight "
              f"{ratio['watertight'] * 1e3:.0f} ms, Möller {ratio['moller'] * 1e3:.0f} ms, "
              f"ratio **{ratio['ratio']:.2f}x**.\n")
    if "price" not in skip:
        print("## Price list (closest hit on incoherent rays; errors against float64 brute force)\n")
        print("| mesh | accel | kernel | precision | Mrays/s | build s | hit/miss disagree /M | "
              "rel. t error median | max | vertex/edge leaks /M (rays) |")
        print("| --- | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
        for r in rows:
            print(f"| {r['mesh']} | {r['accel']} | {r['kernel']} | {r['precision']} | "
                  f"{r['mrays']:.3g} | {r['build_s']:.2f} | {r['disagree_pm']:.0f} | "
                  f"{r['rel_t_med']:.1e} | {r['rel_t_max']:.1e} | {r['leaks_pm']:.0f} "
                  f"({r['leak_rays']:,}) |")
        frontier_png(rows, os.path.join(RESULTS, "accuracy_vs_time.png"))
    if "spawn" not in skip:
        print("\n## Self-hits of secondary rays (fandisk, float32, BVH watertight)\n")
        methods = ["no offset", "tmin = 1e-4", "spawn, no accel", "spawn(accel=bvh)"]
        print("| scale | rays | " + " | ".join(methods) + " |")
        print("| ---: | ---: |" + " ---: |" * len(methods))
        for r in spawn_rows:
            print(f"| {r['scale']:g} | {r['rays']:,} | " + " | ".join(str(r[m]) for m in methods) + " |")


if __name__ == "__main__":
    main()
