"""jaxcast against its peers on the Stanford bunny: the same rays and points, one run.

    python benchmarks/peers.py [--quick] [--repeats 5] [--points 200000] [--size 512]

Queries (each engine answers those it has):

- closest hit of a ``size`` x ``size`` pinhole camera's rays (Mrays/s);
- closest point and signed distance (Mpoints/s) of two point sets of ``--points``:
  uniform in a box 1.4x the mesh's bounding box, and within 1% of the diagonal of the
  surface (surface samples moved along random directions by up to 1% of the diagonal);
- occupancy (inside or not) of a 64^3 grid of points over the 1.4x box.

Engines: jaxcast's BVH, Open3D's RaycastingScene (Embree), fcpw, Warp (CPU), libigl,
MuJoCo C (``mj_multiRay``: every camera ray leaves the one eye), MJX (``mjx.ray``,
vmapped over a tiny batch of the camera's rays: its rate is far below the others) and
DiffeRT. A peer that is not installed is skipped with a printed note. Each row is the
median of ``--repeats`` warm calls and reports the threads the engine used (process CPU
time over wall time during those calls), and how far its answers are from jaxcast's.
Writes ``results/peers.json`` and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from typing import Callable

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import BUNNY, RESULTS, camera_rays, machine  # noqa: E402

MJX_RAYS = 16  # mjx.ray is vmapped over this many camera rays (it runs ~0.0004 Mrays/s)
MUJOCO_RAYS = 16384  # mj_multiRay gets this many of the camera's rays


def timed(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """``(median wall seconds, threads)`` of ``repeats`` warm calls of ``fn`` (one call
    first, untimed); threads is process CPU time over wall time across the calls."""
    fn()
    walls = []
    cpu0, wall0 = time.process_time(), time.perf_counter()
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        walls.append(time.perf_counter() - t0)
    threads = (time.process_time() - cpu0) / max(time.perf_counter() - wall0, 1e-9)
    return statistics.median(walls), threads


class Bench:
    """The shared inputs, jaxcast's answers (the reference for every deviation) and the
    rows measured so far."""

    def __init__(self, args):
        import trimesh

        self.args = args
        self.tm = trimesh.load(BUNNY, process=False)
        self.vertices = np.asarray(self.tm.vertices, np.float32)
        self.faces = np.asarray(self.tm.faces, np.int32)
        lo, hi = self.tm.bounds
        self.diag = float(np.linalg.norm(hi - lo))
        rng = np.random.default_rng(0)
        n = args.points
        centre, size = (lo + hi) / 2, hi - lo
        box = (centre + rng.uniform(-0.7, 0.7, (n, 3)) * size).astype(np.float32)
        surface, _ = trimesh.sample.sample_surface(self.tm, n, seed=1)
        way = rng.normal(size=(n, 3))
        way /= np.linalg.norm(way, axis=1, keepdims=True)
        near = (surface + way * rng.uniform(0, 0.01, (n, 1)) * self.diag).astype(np.float32)
        self.point_sets = {"box 1.4x": box, "within 1% of the surface": near}
        g = (np.arange(args.grid) + 0.5) / args.grid - 0.5
        grid = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
        self.grid = (centre + grid * 1.4 * size).astype(np.float32)
        self.rays = None  # (origins, directions, eye) once jaxcast's mesh exists
        self.reference: dict = {}
        self.rows: list[dict] = []

    def add(self, engine: str, query: str, inputs: str, count: int, fn, repeats=None,
            deviation: str = "", unit: str = "M/s"):
        seconds, threads = timed(fn, repeats or self.args.repeats)
        row = dict(engine=engine, query=query, inputs=inputs, count=count, seconds=seconds,
                   rate=count / seconds / 1e6, threads=threads, deviation=deviation)
        self.rows.append(row)
        print(f"  {engine:24s} {query:18s} {inputs:26s} {row['rate']:8.3g} M/s  "
              f"threads {threads:.1f}  {deviation}", flush=True)

    def point_deviation(self, label: str, distance=None, signed=None, count=None) -> str:
        """Max |distance - jaxcast's| over the diagonal, and sign disagreements, of the
        first ``count`` points of the set (all by default)."""
        ref_d = self.reference[("distance", label)][:count]
        ref_s = self.reference[("signed", label)][:count]
        if signed is not None:
            signed = np.asarray(signed, np.float64)
            err = np.max(np.abs(np.abs(signed) - ref_d)) / self.diag
            signs = int(np.sum((signed < 0) != (ref_s < 0)))
            return f"max |d| error {err:.1e} diag, {signs} signs differ"
        err = np.max(np.abs(np.asarray(distance, np.float64) - ref_d)) / self.diag
        return f"max error {err:.1e} diag"

    def hit_deviation(self, t, subset=slice(None)) -> str:
        """Rays whose hit or miss differs from jaxcast's, and the max t error of those
        both hit, over the diagonal."""
        ref = self.reference["t"][subset]
        t = np.asarray(t, np.float64)
        hit, ref_hit = np.isfinite(t), np.isfinite(ref)
        both = hit & ref_hit
        err = np.max(np.abs(t[both] - ref[both])) / self.diag if both.any() else 0.0
        return f"{int(np.sum(hit != ref_hit))} hit/miss differ, max t error {err:.1e} diag"

    def occupancy_deviation(self, inside) -> str:
        return f"{int(np.sum(np.asarray(inside, bool) != self.reference['inside']))} differ"


def run_jaxcast(b: Bench):
    import jax

    import jaxcast as jc

    mesh = jc.Mesh(b.vertices, b.faces)
    bvh = jc.BVH.build(mesh)
    o, d = camera_rays(mesh, b.args.size, b.args.size)
    b.rays = (o, d, o[0])
    rays = jc.Rays(o, d)
    hits = jax.block_until_ready(jc.closest_hit(bvh, rays))
    b.reference["t"] = np.where(np.asarray(hits.prim) >= 0, np.asarray(hits.t, np.float64), np.inf)
    b.add("jaxcast BVH", "closest hit", "camera", len(o),
          lambda: jax.block_until_ready(jc.closest_hit(bvh, rays)))
    for label, pts in b.point_sets.items():
        b.reference[("distance", label)] = np.asarray(jc.closest_point(bvh, pts).distance, np.float64)
        b.reference[("signed", label)] = np.asarray(jc.signed_distance(bvh, pts), np.float64)
        b.add("jaxcast BVH", "closest point", label, len(pts),
              lambda: jax.block_until_ready(jc.closest_point(bvh, pts)))
        b.add("jaxcast BVH", "signed distance", label, len(pts),
              lambda: jax.block_until_ready(jc.signed_distance(bvh, pts)))
    b.reference["inside"] = np.asarray(jc.contains(bvh, b.grid))
    b.add("jaxcast BVH", "occupancy", f"{b.args.grid}^3 grid", len(b.grid),
          lambda: jax.block_until_ready(jc.contains(bvh, b.grid)))


def run_open3d(b: Bench):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(b.vertices), o3d.core.Tensor(b.faces.astype(np.uint32)))
    o, d, _ = b.rays
    rays = o3d.core.Tensor(np.concatenate([o, d], axis=1).astype(np.float32))
    t = scene.cast_rays(rays)["t_hit"].numpy()
    b.add("Open3D (Embree)", "closest hit", "camera", len(o), lambda: scene.cast_rays(rays),
          deviation=b.hit_deviation(t))
    for label, pts in b.point_sets.items():
        q = o3d.core.Tensor(pts)
        found = scene.compute_closest_points(q)["points"].numpy()
        b.add("Open3D (Embree)", "closest point", label, len(pts),
              lambda: scene.compute_closest_points(q),
              deviation=b.point_deviation(label, distance=np.linalg.norm(found - pts, axis=1)))
        sd = scene.compute_signed_distance(q).numpy()
        b.add("Open3D (Embree)", "signed distance", label, len(pts),
              lambda: scene.compute_signed_distance(q), deviation=b.point_deviation(label, signed=sd))
    q = o3d.core.Tensor(b.grid)
    inside = scene.compute_occupancy(q).numpy() > 0.5
    b.add("Open3D (Embree)", "occupancy", f"{b.args.grid}^3 grid", len(b.grid),
          lambda: scene.compute_occupancy(q), deviation=b.occupancy_deviation(inside))


def run_fcpw(b: Bench):
    import fcpw

    scene = fcpw.scene_3D()
    scene.set_object_count(1)
    scene.set_object_vertices(np.asfortranarray(b.vertices), 0)
    scene.set_object_triangles(np.asfortranarray(b.faces), 0)
    scene.build(fcpw.aggregate_type.bvh_surface_area, True)
    o, d, _ = b.rays
    of, df = np.asfortranarray(o), np.asfortranarray(d)
    bounds = np.full(len(o), np.inf, np.float32)

    def cast():
        hits = fcpw.interaction_3D_list()
        scene.intersect(of, df, bounds, hits)
        return hits

    t = np.array([h.d for h in cast()], np.float64)
    t[t > 1e30] = np.inf  # a miss reports the largest float
    b.add("fcpw", "closest hit", "camera", len(o), cast, deviation=b.hit_deviation(t))
    for label, pts in b.point_sets.items():
        pf = np.asfortranarray(pts)
        radii = np.full(len(pts), np.inf, np.float32)

        def nearest(normals: bool):
            found = fcpw.interaction_3D_list()
            scene.find_closest_points(pf, radii, found, normals)
            return found

        found = nearest(False)
        b.add("fcpw", "closest point", label, len(pts), lambda: nearest(False),
              deviation=b.point_deviation(label, distance=[h.d for h in found]))
        # The signed distance is the closest point with its normal recorded; the sign,
        # one dot product per point, is taken outside the timing.
        found = nearest(True)
        p = np.array([h.p for h in found], np.float64)
        n = np.array([h.n for h in found], np.float64)
        sign = np.where(np.sum((pts - p) * n, axis=1) < 0, -1.0, 1.0)
        b.add("fcpw", "signed distance", label, len(pts), lambda: nearest(True),
              deviation=b.point_deviation(label, signed=sign * np.array([h.d for h in found])))
    print("  fcpw: no batched occupancy query (scene.contains takes one point); skipped")


def run_warp(b: Bench):
    import warp as wp

    wp.config.quiet = True
    wp.init()
    device = "cpu"
    mesh = wp.Mesh(points=wp.array(b.vertices, dtype=wp.vec3, device=device),
                   indices=wp.array(b.faces.ravel(), dtype=wp.int32, device=device))
    big = 1.0e6 * b.diag

    @wp.kernel
    def cast(mesh_id: wp.uint64, o: wp.array(dtype=wp.vec3), d: wp.array(dtype=wp.vec3),
             t: wp.array(dtype=float)):
        i = wp.tid()
        q = wp.mesh_query_ray(mesh_id, o[i], d[i], big)
        t[i] = wp.where(q.result, q.t, wp.inf)

    @wp.kernel
    def nearest(mesh_id: wp.uint64, p: wp.array(dtype=wp.vec3), dist: wp.array(dtype=float)):
        i = wp.tid()
        q = wp.mesh_query_point_no_sign(mesh_id, p[i], big)
        dist[i] = wp.length(wp.mesh_eval_position(mesh_id, q.face, q.u, q.v) - p[i])

    @wp.kernel
    def signed(mesh_id: wp.uint64, p: wp.array(dtype=wp.vec3), dist: wp.array(dtype=float)):
        i = wp.tid()
        q = wp.mesh_query_point(mesh_id, p[i], big)
        dist[i] = q.sign * wp.length(wp.mesh_eval_position(mesh_id, q.face, q.u, q.v) - p[i])

    @wp.kernel
    def winding(mesh_id: wp.uint64, p: wp.array(dtype=wp.vec3), inside: wp.array(dtype=int)):
        i = wp.tid()
        q = wp.mesh_query_point_sign_winding_number(mesh_id, p[i], big)
        inside[i] = wp.where(q.sign < 0.0, 1, 0)

    def launcher(kernel, x, dtype, extra=()):
        out = wp.zeros(len(x[0]), dtype=dtype, device=device)

        def go():
            wp.launch(kernel, dim=len(x[0]), inputs=[mesh.id, *x, out], device=device)
            wp.synchronize_device(device)
            return out

        return go

    o, d, _ = b.rays
    go = launcher(cast, (wp.array(o, dtype=wp.vec3, device=device),
                         wp.array(d, dtype=wp.vec3, device=device)), float)
    b.add("Warp (CPU)", "closest hit", "camera", len(o), go, deviation=b.hit_deviation(go().numpy()))
    for label, pts in b.point_sets.items():
        p = wp.array(pts, dtype=wp.vec3, device=device)
        go = launcher(nearest, (p,), float)
        b.add("Warp (CPU)", "closest point", label, len(pts), go,
              deviation=b.point_deviation(label, distance=go().numpy()))
        go = launcher(signed, (p,), float)
        b.add("Warp (CPU)", "signed distance", label, len(pts), go,
              deviation=b.point_deviation(label, signed=go().numpy()))
    go = launcher(winding, (wp.array(b.grid, dtype=wp.vec3, device=device),), int)
    b.add("Warp (CPU)", "occupancy", f"{b.args.grid}^3 grid", len(b.grid), go,
          deviation=b.occupancy_deviation(go().numpy() > 0) + " (winding number)")


def run_libigl(b: Bench):
    import igl

    v, f = b.vertices.astype(np.float64), b.faces.astype(np.int64)
    # libigl builds its tree in every call: --slow-points may give it fewer points.
    m = b.args.slow_points or None
    pseudo = igl.SignedDistanceType.SIGNED_DISTANCE_TYPE_PSEUDONORMAL
    for label, pts in b.point_sets.items():
        p = pts[:m].astype(np.float64)
        inputs = label if m is None else f"{label} ({len(p)} of the points)"
        d2 = igl.point_mesh_squared_distance(p, v, f)[0]
        b.add("libigl", "closest point", inputs, len(p), lambda: igl.point_mesh_squared_distance(p, v, f),
              deviation=b.point_deviation(label, distance=np.sqrt(d2), count=len(p)))
        sd = igl.signed_distance(p, v, f, pseudo)[0]
        b.add("libigl", "signed distance", inputs, len(p), lambda: igl.signed_distance(p, v, f, pseudo),
              deviation=b.point_deviation(label, signed=sd, count=len(p)))
    g = b.grid.astype(np.float64)
    w = igl.fast_winding_number(v, f, g)
    b.add("libigl", "occupancy", f"{b.args.grid}^3 grid", len(b.grid),
          lambda: igl.fast_winding_number(v, f, g),
          deviation=b.occupancy_deviation(w > 0.5) + " (fast winding number)")
    print("  libigl: no batched ray query in its Python bindings; closest hit skipped")


def _mujoco_model(b: Bench):
    """MuJoCo, a model of the bunny as one mesh geom (from the same arrays, on a free
    body: MJX scans over degrees of freedom), and its data."""
    import mujoco

    # A material: mjx.ray reads the geom's material colour.
    xml = """<mujoco><asset><mesh name="bunny" inertia="shell"/>
      <material name="white" rgba="1 1 1 1"/></asset>
      <worldbody><body><freejoint/><geom type="mesh" mesh="bunny" material="white"/></body>
      </worldbody></mujoco>"""
    spec = mujoco.MjSpec.from_string(xml)
    spec.meshes[0].uservert = b.vertices.ravel().astype(np.float64)
    spec.meshes[0].userface = b.faces.ravel().astype(np.int32)
    model = spec.compile()
    return mujoco, model, mujoco.MjData(model)


def run_mujoco(b: Bench):
    mujoco, model, data = _mujoco_model(b)
    mujoco.mj_forward(model, data)
    o, d, eye = b.rays
    n = min(MUJOCO_RAYS, len(o))
    pick = np.linspace(0, len(o) - 1, n).astype(np.int64)
    vec = d[pick].astype(np.float64).ravel()
    pnt = eye.astype(np.float64)
    geomid = np.zeros(n, np.int32)
    dist = np.zeros(n, np.float64)

    def cast():
        mujoco.mj_multiRay(model, data, pnt, vec, None, 1, -1, geomid, dist, None, n, mujoco.mjMAXVAL)
        return dist

    t = np.where(cast() >= 0, dist, np.inf) / np.linalg.norm(d[pick], axis=1)
    b.add("MuJoCo C", "closest hit", f"camera ({n} of its rays)", n, cast,
          deviation=b.hit_deviation(t, pick))


def run_mjx(b: Bench):
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    mujoco, model, data = _mujoco_model(b)
    mx = mjx.put_model(model)
    dx = mjx.put_data(model, data)
    dx = mjx.forward(mx, dx)
    o, d, eye = b.rays
    n = MJX_RAYS
    pick = np.linspace(0, len(o) - 1, n).astype(np.int64)
    vec = jnp.asarray(d[pick])
    pnt = jnp.asarray(eye)
    cast = jax.jit(jax.vmap(lambda v: mjx.ray(mx, dx, pnt, v)[0]))
    dist = np.asarray(jax.block_until_ready(cast(vec)), np.float64)
    t = np.where(dist >= 0, dist, np.inf) / np.linalg.norm(d[pick], axis=1)
    b.add("MJX", "closest hit", f"camera ({n} of its rays)", n,
          lambda: jax.block_until_ready(cast(vec)), repeats=3, deviation=b.hit_deviation(t, pick))


def run_differt(b: Bench):
    import differt  # noqa: F401

    print("  DiffeRT is installed but no comparable query is wired up here; skipped")


PEERS = (("Open3D", "open3d", run_open3d), ("fcpw", "fcpw", run_fcpw), ("Warp", "warp", run_warp),
         ("libigl", "igl", run_libigl), ("MuJoCo", "mujoco", run_mujoco),
         ("MJX", "mujoco.mjx", run_mjx), ("DiffeRT", "differt", run_differt))


def table(rows: list[dict]) -> str:
    """Markdown: one row per (query, inputs, engine), jaxcast's rate over the engine's."""
    ours = {(r["query"], r["inputs"]): r["rate"] for r in rows if r["engine"].startswith("jaxcast")}
    lines = ["| query | inputs | engine | M/s | threads | jaxcast / engine | answers against jaxcast's |",
             "| --- | --- | --- | ---: | ---: | ---: | --- |"]
    for r in sorted(rows, key=lambda r: (r["query"], r["inputs"])):
        base = ours.get((r["query"], r["inputs"].split(" (")[0]))
        ratio = "" if r["engine"].startswith("jaxcast") or base is None else f"{base / r['rate']:.2g}x"
        lines.append(f"| {r['query']} | {r['inputs']} | {r['engine']} | {r['rate']:.3g} | "
                     f"{r['threads']:.1f} | {ratio} | {r['deviation']} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=200_000, help="points per set")
    parser.add_argument("--size", type=int, default=512, help="camera is size x size")
    parser.add_argument("--grid", type=int, default=64, help="occupancy grid is grid^3")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--slow-points", type=int, default=0,
                        help="points of each set given to libigl (0: all), whose calls build its tree")
    parser.add_argument("--only", default="", help="comma-separated peers to run (default all)")
    parser.add_argument("--quick", action="store_true", help="20k points, 128^2 rays, 32^3 grid, 3 repeats")
    parser.add_argument("--output", default=os.path.join(RESULTS, "peers.json"))
    args = parser.parse_args()
    if args.quick:
        args.points, args.size, args.grid, args.repeats, args.slow_points = 20_000, 128, 32, 3, 5000
    b = Bench(args)
    print(f"# {machine()}; bunny {len(b.faces)} triangles; {args.size}^2 rays, "
          f"{args.points} points per set, {args.grid}^3 occupancy; medians of {args.repeats}")
    print("jaxcast")
    run_jaxcast(b)
    only = {s.strip().lower() for s in args.only.split(",") if s.strip()}
    for name, module, run in PEERS:
        if only and name.lower() not in only:
            continue
        print(name)
        try:
            __import__(module)
        except ImportError as e:
            print(f"  {name} is not installed ({e}); skipped")
            continue
        run(b)
    print(table(b.rows))
    os.makedirs(os.path.dirname(args.output), exist_ok=True)
    with open(args.output, "w") as f:
        json.dump(dict(machine=machine(), args=vars(args), rows=b.rows), f, indent=1)
    print(f"# wrote {args.output}")


if __name__ == "__main__":
    main()
