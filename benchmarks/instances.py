"""Instances (a two-level BVH) against the flattened scene and against MuJoCo's ray casts.

    python benchmarks/instances.py [--part a,b,c,counts,verify] [--repeats 5] [--quick]

(a) 100 instances of Spot (5,856 triangles) at random rotations, non-uniform scales and
    reflections, against the same world triangles flattened into one ``jc.BVH``: closest
    hit of a 512x512 camera and of random rays, Mrays/s of both and their agreement
    (same instance and face, and ``t`` within 1e-5 relative).
(b) 10,000 Stanford bunnies on a grid, a 512x512 camera: Mrays/s, build time, and the
    structure's memory against one bunny BVH plus 256 bytes per instance.
(c) 256 environments, each 8 moving objects (``--c-scene models``: Spot, fandisk and
    the rocker arm, 97k triangles together; ``primitives``: spheres, boxes, capsules)
    and a 64x64 depth camera: one environment step (``move`` plus the depth image),
    vmapped over the environments inside ``jit`` (one lane pool over every
    environment's rays; also as one pool per environment in lockstep, how vmap batches
    the search without the query's vmap rule), against rebuilding the flattened BVH
    inside ``jit`` (the device build; timed over ``--rebuild-envs`` and scaled),
    against ``mjx.ray`` on the same meshes (timed over ``--mjx-rays`` rays and scaled)
    and MuJoCo's ``mj_multiRay`` (C, one environment after another).

Prints one line per measurement (median of ``--repeats`` warm calls).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import BUNNY, camera_rays, machine, median_time, random_rays  # noqa: E402


def random_affine(rng, n: int, rigid: bool = False) -> np.ndarray:
    """``(n, 4, 4)``: random rotations; unless ``rigid``, times non-uniform scales in
    [0.6, 1.4] with a reflection for about half of them. Translations are left 0."""
    out = np.zeros((n, 4, 4))
    out[:, 3, 3] = 1
    for i in range(n):
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        q = q * np.sign(np.diag(r))
        if np.linalg.det(q) < 0:
            q[:, 0] *= -1
        if rigid:
            out[i, :3, :3] = q
        else:
            s = rng.uniform(0.6, 1.4, 3) * np.where(rng.random() < 0.5, -1, 1)
            out[i, :3, :3] = q @ np.diag(s)
    return out


def flattened(meshes, mesh_index, transforms, dtype=np.float32):
    verts, faces, first, off = [], [], [0], 0
    for k, t in zip(mesh_index, transforms):
        v = np.asarray(meshes[k].vertices, np.float64) @ t[:3, :3].T + t[:3, 3]
        verts.append(v)
        faces.append(np.asarray(meshes[k].faces) + off)
        off += len(v)
        first.append(first[-1] + meshes[k].num_faces)
    return np.concatenate(verts).astype(dtype), np.concatenate(faces), np.asarray(first)


def grid_positions(n: int, spacing: float) -> np.ndarray:
    side = int(np.ceil(np.sqrt(n)))
    ij = np.stack(np.meshgrid(np.arange(side), np.arange(side), indexing="ij"), -1).reshape(-1, 2)[:n]
    return np.concatenate([ij * spacing, np.zeros((n, 1))], axis=1)


def scene_a(args, jc):
    """(a)'s scene: 100 Spot instances at random affine transforms on a grid, as
    ``(instances, flattened BVH, first row of each instance in it, {name: (o, d)})``
    with the camera and random rays."""
    from jaxcast.geometry import default_scene_path

    mesh = jc.load(default_scene_path())
    rng = np.random.default_rng(0)
    m = 100
    transforms = random_affine(rng, m)
    transforms[:, :3, 3] = grid_positions(m, 1.6) + rng.uniform(-0.2, 0.2, (m, 3))
    inst = jc.Instances.build([mesh], np.zeros(m, int), transforms)
    v, f, first = flattened([mesh], np.zeros(m, int), transforms)
    scene = jc.Mesh(v, f)
    rays = {"camera": camera_rays(scene, args.size, args.size, view=(0.3, -0.6, 0.8)),
            "random": random_rays(scene, args.size * args.size)}
    return inst, jc.BVH.build(scene), first, rays


def part_a(args, jc, jax):
    inst, flat, first, ray_sets = scene_a(args, jc)
    results = {}
    for name, (o, d) in ray_sets.items():
        rays = jc.Rays(o, d)
        hi = jax.block_until_ready(jc.closest_hit(inst, rays))
        hf = jax.block_until_ready(jc.closest_hit(flat, rays))
        t_inst, t_flat = [], []
        for _ in range(args.repeats):  # alternate: the machine is noisy
            t_inst.append(median_time(lambda: jax.block_until_ready(jc.closest_hit(inst, rays)), 1))
            t_flat.append(median_time(lambda: jax.block_until_ready(jc.closest_hit(flat, rays)), 1))
        ti, tf = float(np.median(t_inst)), float(np.median(t_flat))
        gp = np.where(np.asarray(hi.prim) >= 0, first[np.maximum(np.asarray(hi.geom), 0)]
                      + np.asarray(hi.prim), -1)
        pf, ti_, tf_ = np.asarray(hf.prim), np.asarray(hi.t), np.asarray(hf.t)
        with np.errstate(invalid="ignore"):  # inf - inf on misses
            same = (gp == pf) & ((pf < 0) | (np.abs(ti_ - tf_) <= 1e-5 * np.abs(tf_)))
        n = len(o)
        results[name] = (n / ti / 1e6, n / tf / 1e6, tf / ti, same.mean(), (pf >= 0).mean())
        print(f"(a) {name:6s} {n} rays: instances {n / ti / 1e6:.2f} Mrays/s, flattened "
              f"{n / tf / 1e6:.2f} Mrays/s, ratio {tf / ti:.2f}x; agreement {same.mean():.6f} "
              f"(hit {(pf >= 0).mean():.2f}); memory {inst.nbytes / 1e6:.1f} MB vs "
              f"{flat.nbytes / 1e6:.1f} MB", flush=True)
    return results


def traversal_counts(accel, rays, jax):
    """Mean traversal steps per ray of a closest hit, and (for instances) mean instance
    entries per ray: every ray in one lane, stepped until it is done (no pool, so
    that each count is the ray's own)."""
    import jax.numpy as jnp
    from jaxcast.query import driver
    from jaxcast.query.accumulators import ClosestAccumulator

    @jax.jit
    def run(accel, table):
        n = table.shape[0]
        lanes = driver._pool_lanes(table, jnp.arange(n, dtype=jnp.int32), accel,
                                   driver._ray_lanes)
        acc = ClosestAccumulator()

        def active(st, a):
            return accel.traversal_active(st) & ~acc.done(a)

        def body(c):
            st, a, steps, entries = c
            live = active(st, a)
            new, a = accel.traversal_step(st, lanes, acc, a, "watertight")
            if "inst" in st:
                entries = entries + (live & (new["inst"] >= 0) & (st["inst"] < 0))
            return new, a, steps + live, entries

        zero = jnp.zeros(n, jnp.int32)
        init = (accel.traversal_init(lanes), acc.init(lanes), zero, zero)
        _, _, steps, entries = jax.lax.while_loop(lambda c: jnp.any(active(c[0], c[1])),
                                                  body, init)
        return steps.mean(), entries.mean()

    steps, entries = run(accel, driver.ray_table(accel, rays))
    return float(steps), float(entries)


def part_counts(args, jc, jax):
    """(a)'s scene and rays: traversal steps and instance entries per ray."""
    inst, flat, _, ray_sets = scene_a(args, jc)
    for name, (o, d) in ray_sets.items():
        rays = jc.Rays(o, d)
        steps_i, entries = traversal_counts(inst, rays, jax)
        steps_f, _ = traversal_counts(flat, rays, jax)
        print(f"(counts) {name:6s} {len(o)} rays: steps per ray instances {steps_i:.2f}, "
              f"flattened {steps_f:.2f}; instance entries per ray {entries:.3f}", flush=True)


def part_b(args, jc, jax):
    import trimesh

    mesh = jc.Mesh.from_trimesh(trimesh.load(BUNNY, process=False))
    bunny = jc.BVH.build(mesh)
    m = 10_000 if not args.quick else 1000
    lo, hi = mesh.bounds()
    size = float(np.max(hi - lo))
    rng = np.random.default_rng(1)
    transforms = random_affine(rng, m, rigid=True)
    # Upright bunnies turned about the vertical (y) axis on an x-z grid.
    angle = rng.uniform(0, 2 * np.pi, m)
    transforms[:, :3, :3] = 0
    transforms[:, 0, 0] = transforms[:, 2, 2] = np.cos(angle)
    transforms[:, 0, 2], transforms[:, 2, 0] = np.sin(angle), -np.sin(angle)
    transforms[:, 1, 1] = 1
    g = grid_positions(m, 1.3 * size)
    transforms[:, :3, 3] = np.stack([g[:, 0], np.zeros(m), g[:, 1]], 1) - (lo + hi) / 2
    t0 = time.perf_counter()
    inst = jc.Instances.build([mesh], np.zeros(m, int), transforms)
    build_s = time.perf_counter() - t0
    extent = float(g.max()) + size
    eye = np.array([-0.15 * extent, 0.35 * extent, -0.15 * extent])
    cam = jc.Camera.look_at(eye, np.array([0.5 * extent, 0.0, 0.5 * extent]), fov_deg=50.0,
                            width=args.size, height=args.size)
    rays = cam.rays()
    hits = jax.block_until_ready(jc.closest_hit(inst, rays))
    t = median_time(lambda: jax.block_until_ready(jc.closest_hit(inst, rays)), args.repeats)
    n = rays.count
    budget = bunny.nbytes + 256 * m
    print(f"(b) {m} bunnies ({inst.info.as_dict()['instanced_triangles'] / 1e9:.2f} G instanced "
          f"triangles), {n} camera rays: {n / t / 1e6:.2f} Mrays/s, hit "
          f"{np.mean(np.asarray(hits.prim) >= 0):.2f}, {len(set(np.asarray(hits.geom)[np.asarray(hits.geom) >= 0]))} "
          f"instances seen; build {build_s:.2f} s; memory {inst.nbytes / 1e6:.2f} MB "
          f"({(inst.nbytes - bunny.nbytes) / m:.0f} B per instance beyond one bunny BVH of "
          f"{bunny.nbytes / 1e6:.2f} MB; budget {budget / 1e6:.2f} MB)", flush=True)
    return dict(mrays=n / t / 1e6, nbytes=inst.nbytes, budget=budget)


def _env_shapes(kind: str):
    """``"models"``: the package's Spot, fandisk and rocker arm (5.9k, 12.9k, 20k
    triangles) scaled to 0.4 m; ``"primitives"``: a sphere, a box and a capsule (320, 12
    and 128 triangles)."""
    import trimesh

    if kind == "primitives":
        return [trimesh.creation.icosphere(subdivisions=2, radius=0.25),
                trimesh.creation.box(extents=(0.4, 0.3, 0.2)),
                trimesh.creation.capsule(height=0.3, radius=0.12, count=[8, 8])]
    from jaxcast.testing import load_trimesh

    out = []
    for name in ("spot", "fandisk", "rocker-arm"):
        tm = load_trimesh(name)
        lo, hi = tm.bounds
        out.append(trimesh.Trimesh((tm.vertices - (lo + hi) / 2) * (0.4 / np.max(hi - lo)),
                                   tm.faces, process=False))
    return out


def _env_scene(rng, envs: int, objects: int, steps: int, kind: str):
    """Meshes, which mesh each object shows, and rigid transforms ``(steps, E, M, 4, 4)``
    of objects drifting and spinning inside a 2 m box."""
    shapes = _env_shapes(kind)
    mesh_index = np.arange(objects) % len(shapes)
    base = rng.uniform(-0.8, 0.8, (envs, objects, 3))
    vel = rng.normal(0, 0.05, (envs, objects, 3))
    axis = rng.normal(size=(envs, objects, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    out = np.zeros((steps, envs, objects, 4, 4))
    out[..., 3, 3] = 1
    for s in range(steps):
        ang = 0.1 * s
        k = axis
        kx = np.zeros(k.shape + (3,))
        kx[..., 0, 1], kx[..., 0, 2], kx[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
        kx = kx - np.swapaxes(kx, -1, -2)
        rot = np.eye(3) + np.sin(ang) * kx + (1 - np.cos(ang)) * kx @ kx
        out[s, :, :, :3, :3] = rot
        out[s, :, :, :3, 3] = base + s * vel
    return shapes, mesh_index, out


def part_c(args, jc, jax):
    import jax.numpy as jnp

    envs, objects, size = args.envs, 8, 64
    rng = np.random.default_rng(2)
    steps = args.repeats + 1
    shapes, mesh_index, T = _env_scene(rng, envs, objects, steps, args.c_scene)
    print(f"(c) scene {args.c_scene!r}: {objects} objects of {sum(len(shapes[k].faces) for k in mesh_index)} "
          f"triangles together per environment", flush=True)
    meshes = [jc.Mesh(s.vertices.astype(np.float32), s.faces) for s in shapes]
    cam = jc.Camera.look_at(np.array([0.0, -2.6, 1.2]), np.zeros(3), fov_deg=60.0,
                            width=size, height=size)
    rays = cam.rays()
    o = jnp.asarray(rays.origins)
    d = jnp.asarray(rays.directions)
    inst = jc.Instances.build(meshes, mesh_index, T[0, 0])

    @jax.jit
    def step_instances(transforms):
        def one(t):
            return jc.closest_hit(inst.move(t), jc.Rays(o, d)).t
        return jax.vmap(one)(transforms)

    faces = np.concatenate([np.asarray(meshes[k].faces) + sum(meshes[j].num_vertices for j in mesh_index[:i])
                            for i, k in enumerate(mesh_index)])
    local = [jnp.asarray(meshes[k].vertices) for k in mesh_index]

    @jax.jit
    def step_rebuild(transforms):
        def one(t):
            v = jnp.concatenate([p @ t[i, :3, :3].T + t[i, :3, 3] for i, p in enumerate(local)])
            return jc.closest_hit(jc.BVH.build(jc.Mesh(v, faces)), jc.Rays(o, d)).t
        return jax.vmap(one)(transforms)

    # The search as vmap batches it without the queries' vmap rule: one lane pool per
    # environment, all run in lockstep until the slowest environment finishes.
    from jaxcast.query import casting, driver
    from jaxcast.query.accumulators import ClosestAccumulator

    def lockstep_t(accel, rays):
        t, row = driver._trace(accel, driver.ray_table(accel, rays), ClosestAccumulator(),
                               "watertight", driver.DEFAULT_POOL_SIZE, driver._ray_lanes)
        return casting._hits_of_rows(accel, rays, t, row).t

    @jax.jit
    def step_lockstep(transforms):
        return jax.vmap(lambda t: lockstep_t(inst.move(t), jc.Rays(o, d)))(transforms)

    Tj = jnp.asarray(T, jnp.float32)
    depth = {}
    timing = {}
    # The rebuild is timed over the first --rebuild-envs environments (its cost is
    # linear in them) and scaled to all.
    few = min(args.rebuild_envs, envs)
    variants = (("instances", step_instances, envs), ("lockstep", step_lockstep, envs),
                ("rebuild", step_rebuild, few))
    compile_s, times = {}, {name: [] for name, _, _ in variants}
    for name, fn, count in variants:
        t0 = time.perf_counter()
        depth[name] = np.asarray(jax.block_until_ready(fn(Tj[0, :count])))
        compile_s[name] = time.perf_counter() - t0
    for s in range(1, steps):  # alternated: the machine is noisy
        for name, fn, count in variants:
            t0 = time.perf_counter()
            jax.block_until_ready(fn(Tj[s, :count]))
            times[name].append(time.perf_counter() - t0)
    labels = dict(instances="instances (one lane pool)",
                  lockstep="instances, a lane pool per environment in lockstep",
                  rebuild="rebuilt BVH")
    for name, fn, count in variants:
        timing[name] = float(np.median(times[name])) * envs / count
        print(f"(c) {labels[name]}: {timing[name] * 1e3:.1f} ms per step of {envs} environments "
              f"({timing[name] / envs * 1e6:.0f} us per environment, timed over {count}; "
              f"first call {compile_s[name]:.1f} s)", flush=True)
    assert np.array_equal(depth["instances"], depth["lockstep"]), "pooled and lockstep differ"
    a, b = depth["instances"][:few], depth["rebuild"]
    with np.errstate(invalid="ignore"):
        agree = np.mean((np.isinf(a) & np.isinf(b)) | (np.abs(a - b) <= 1e-4 * np.abs(b)))
    print(f"(c) depth agreement instances vs rebuilt BVH: {agree:.6f} (one pool and lockstep "
          f"equal); rebuild / instances {timing['rebuild'] / timing['instances']:.1f}x, "
          f"lockstep / instances {timing['lockstep'] / timing['instances']:.1f}x", flush=True)
    try:
        import mujoco
        from mujoco import mjx
    except ImportError:
        print("(c) mujoco / mujoco-mjx not installed: skipped")
        return timing
    xml = ['<mujoco><asset><material name="grey" rgba=".5 .5 .5 1"/>']
    for k, s in enumerate(shapes):
        xml.append(f'<mesh name="m{k}" vertex="{" ".join(map(str, s.vertices.ravel()))}" '
                   f'face="{" ".join(map(str, s.faces.ravel()))}"/>')
    xml.append("</asset><worldbody>")
    for i, k in enumerate(mesh_index):
        xml.append(f'<body name="b{i}" mocap="true"><geom type="mesh" mesh="m{k}" material="grey"/></body>')
    xml.append("</worldbody></mujoco>")
    model = mujoco.MjModel.from_xml_string("".join(xml))
    data = mujoco.MjData(model)
    # MuJoCo recentres meshes at their centre of mass: the geom frames carry that offset.
    mujoco.mj_forward(model, data)
    offset = np.asarray(data.geom_xpos).copy()
    offset_rot = np.asarray(data.geom_xmat).reshape(-1, 3, 3).copy()

    def geom_pose(t):  # (M, 4, 4) -> geom_xpos (M, 3), geom_xmat (M, 9)
        rot = t[:, :3, :3] @ offset_rot
        pos = np.einsum("mij,mj->mi", t[:, :3, :3], offset) + t[:, :3, 3]
        return pos, rot.reshape(-1, 9)

    origins = np.asarray(rays.origins, np.float64)
    dirs = np.asarray(rays.directions, np.float64)
    unit = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    # mj_multiRay: one origin (the camera's), unit directions; env after env.
    geomid = np.zeros(len(unit), np.int32)
    dist = np.zeros(len(unit))
    times = []
    depth_mj = np.zeros((envs, len(unit)))
    for s in range(1, steps):
        t0 = time.perf_counter()
        for e in range(envs):
            pos, mat = geom_pose(T[s, e])
            data.geom_xpos[:] = pos
            data.geom_xmat[:] = mat
            mujoco.mj_multiRay(model, data, origins[0], unit.ravel(), None, 1, -1, geomid, dist,
                               None, len(unit), np.inf)
            depth_mj[e] = dist
        times.append(time.perf_counter() - t0)
    timing["mj_multiRay"] = float(np.median(times))
    t_ref = np.asarray(jax.block_until_ready(step_instances(Tj[steps - 1])))
    scale = np.linalg.norm(dirs, axis=1)
    ref = np.where(depth_mj < 0, np.inf, depth_mj / scale)
    with np.errstate(invalid="ignore"):
        agree_mj = np.mean((np.isinf(ref) & np.isinf(t_ref))
                           | (np.abs(ref - t_ref) <= 1e-3 * np.abs(t_ref)))
    print(f"(c) mj_multiRay: {timing['mj_multiRay'] * 1e3:.1f} ms per step "
          f"({timing['mj_multiRay'] / timing['instances']:.1f}x instances); depth agreement "
          f"{agree_mj:.4f}", flush=True)

    mx = mjx.put_model(model)
    dx = mjx.make_data(mx)
    mjx_envs = args.mjx_envs

    @jax.jit
    def step_mjx(pos, mat):
        def one(p, r):
            d_ = dx.replace(geom_xpos=p, geom_xmat=r.reshape(-1, 3, 3))
            return jax.vmap(lambda v: mjx.ray(mx, d_, o[0], v)[0])(
                jnp.asarray(unit[:args.mjx_rays], jnp.float32))
        return jax.vmap(one)(pos, mat)

    poses = [[geom_pose(T[s, e]) for e in range(mjx_envs)] for s in range(steps)]
    stacked = [(jnp.asarray(np.stack([p for p, _ in ps]), jnp.float32),
                jnp.asarray(np.stack([m for _, m in ps]), jnp.float32)) for ps in poses]
    t0 = time.perf_counter()
    jax.block_until_ready(step_mjx(*stacked[0]))
    compile_s = time.perf_counter() - t0
    times = []
    for s in range(1, steps):
        t0 = time.perf_counter()
        jax.block_until_ready(step_mjx(*stacked[s]))
        times.append(time.perf_counter() - t0)
    rays_timed = min(args.mjx_rays, len(unit))
    per_env = float(np.median(times)) / mjx_envs * len(unit) / rays_timed
    timing["mjx.ray"] = per_env * envs
    print(f"(c) mjx.ray: {per_env * 1e3:.1f} ms per environment (timed over {mjx_envs} "
          f"environments x {rays_timed} rays, scaled to {len(unit)} rays; "
          f"{per_env * envs * 1e3:.0f} ms for {envs}), {timing['mjx.ray'] / timing['instances']:.0f}x "
          f"instances; first call {compile_s:.1f} s", flush=True)
    return timing


def verify(args, jc, jax):
    """1M random rays into 1,000 instances of 3 meshes (reflections, non-uniform scales)
    against the flattened scene in float64 (a float64 BVH: ``jax_enable_x64``); rays
    that disagree are checked against the float64 brute force for float32 ambiguity
    (``tests/conftest.py``'s ``float32_ambiguity``)."""
    import trimesh

    sys.path.insert(0, os.path.join(HERE_TESTS))
    from conftest import float32_ambiguity
    from jaxcast.testing import random_rays as rays_towards

    shapes = [trimesh.creation.icosphere(subdivisions=2), trimesh.creation.box(),
              trimesh.creation.capsule(height=1.0, radius=0.4, count=[8, 8])]
    meshes = [jc.Mesh(s.vertices.astype(np.float32), s.faces) for s in shapes]
    rng = np.random.default_rng(7)
    m = 1000
    mesh_index = rng.integers(0, 3, m)
    transforms = random_affine(rng, m)
    transforms[:, :3, 3] = rng.uniform(-12, 12, (m, 3))
    inst = jc.Instances.build(meshes, mesh_index, transforms)
    v64, f, first = flattened(meshes, mesh_index, transforms, dtype=np.float64)
    flat64 = jc.BVH.build(jc.Mesh(v64, f))
    n = args.verify_rays
    o, d = rays_towards(rng, v64.min(0), v64.max(0), n, target_spread=0.5)
    o, d = o.astype(np.float32), d.astype(np.float32)
    hi = jc.closest_hit(inst, jc.Rays(o, d))
    hf = jc.closest_hit(flat64, jc.Rays(o.astype(np.float64), d.astype(np.float64)))
    gp = np.where(np.asarray(hi.prim) >= 0, first[np.maximum(np.asarray(hi.geom), 0)]
                  + np.asarray(hi.prim), -1)
    pf, ti, tf = np.asarray(hf.prim), np.asarray(hi.t, np.float64), np.asarray(hf.t)
    with np.errstate(invalid="ignore"):  # inf - inf on misses
        same = (gp == pf) & ((pf < 0) | (np.abs(ti - tf) <= 1e-5 * np.abs(tf)))
    bad = np.flatnonzero(~same)
    amb = float32_ambiguity(v64, f, o[bad], d[bad], coord_scale=float(np.abs(v64).max()))
    # Ambiguous: float32 may decide the nearest face differently, or t (the same face)
    # is off by no more than its float32 rounding bound (grazing rays).
    t_within = (gp[bad] == pf[bad]) & (np.abs(ti[bad] - tf[bad]) <= amb.t_tol)
    unexplained = bad[~(amb.closest | t_within)]
    for r in unexplained[:4]:
        print(f"  ray {r}: instances ({gp[r]}, t={ti[r]:.7g}) flattened ({pf[r]}, t={tf[r]:.7g})")
    print(f"(verify) {n} rays, {m} instances of 3 meshes ({first[-1]} faces): agreement with "
          f"the float64 flattened scene {same.mean():.7f} (hit {(pf >= 0).mean():.2f}); "
          f"{bad.size} differ, {bad.size - unexplained.size} of them float32-ambiguous, "
          f"{unexplained.size} not: agreement outside ambiguous rays "
          f"{1 - unexplained.size / n:.7f}", flush=True)


HERE_TESTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir, "tests")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", default="a,b,c",
                        help="a, b, c (benchmarks), counts ((a)'s traversal steps and instance "
                        "entries per ray) and verify (agreement on --verify-rays)")
    parser.add_argument("--verify-rays", type=int, default=1_000_000)
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--envs", type=int, default=256)
    parser.add_argument("--mjx-envs", type=int, default=4,
                        help="environments mjx.ray is timed over (it is slow; scaled to --envs)")
    parser.add_argument("--mjx-rays", type=int, default=256,
                        help="rays per environment mjx.ray is timed over (scaled to the camera's)")
    parser.add_argument("--rebuild-envs", type=int, default=16,
                        help="environments the rebuilt BVH is timed over (scaled to --envs)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--c-scene", default="models", choices=("models", "primitives"),
                        help="(c): the objects' meshes")
    parser.add_argument("--quick", action="store_true", help="small sizes, 2 repeats")
    args = parser.parse_args()
    if args.quick:
        args.size, args.envs, args.repeats, args.mjx_envs, args.mjx_rays = 128, 16, 2, 1, 64
        args.rebuild_envs = 2

    import jax

    if "verify" in args.part.split(","):
        jax.config.update("jax_enable_x64", True)  # the float64 reference
    import jaxcast as jc

    print(machine())
    if "verify" in args.part.split(","):
        verify(args, jc, jax)
    parts = args.part.split(",")
    if "counts" in parts:
        part_counts(args, jc, jax)
    if "a" in parts:
        part_a(args, jc, jax)
    if "c" in parts:
        part_c(args, jc, jax)
    if "b" in parts:
        part_b(args, jc, jax)


if __name__ == "__main__":
    main()
