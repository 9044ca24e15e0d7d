"""Rays and points sharded over two host CPU devices give the same answers as one device.

The device count must be set before JAX starts, so the check runs in its own process."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent("""
    import numpy as np, jax, jax.numpy as jnp, trimesh
    import jaxcast as jc
    assert len(jax.devices()) == 2, jax.devices()
    tm = trimesh.creation.icosphere(subdivisions=3)
    bvh = jc.BVH.build(jc.Mesh.from_trimesh(tm))
    rng = np.random.default_rng(0)
    o = (rng.normal(size=(512, 3)) * 3).astype(np.float32)
    d = (rng.normal(size=(512, 3)) * 0.5 - o).astype(np.float32)
    single = jc.closest_hit(bvh, jc.Rays(o, d))
    single_any = jc.any_hit(bvh, jc.Rays(o, d))
    mesh = jax.make_mesh((2,), ("rays",))
    spec = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("rays"))
    rays = jax.device_put(jc.Rays(o, d), spec)
    sharded = jc.closest_hit(bvh, rays)
    assert sharded.t.sharding.is_equivalent_to(spec, 1), sharded.t.sharding
    assert len(sharded.prim.sharding.device_set) == 2
    np.testing.assert_array_equal(np.asarray(sharded.prim), np.asarray(single.prim))
    np.testing.assert_array_equal(np.asarray(sharded.t), np.asarray(single.t))
    np.testing.assert_array_equal(np.asarray(sharded.u), np.asarray(single.u))
    np.testing.assert_array_equal(np.asarray(jc.any_hit(bvh, rays)), np.asarray(single_any))
    assert (np.asarray(single.prim) >= 0).sum() > 50

    # Rays built from sharded arrays stay sharded, limits included (a copy to one device
    # would silently run the query on one device).
    built = jc.Rays(jax.device_put(o, spec), jax.device_put(d, spec), tmax=jnp.float32(50))
    for x in (built.origins, built.directions, built.tmin, built.tmax):
        assert x.sharding.is_equivalent_to(spec, x.ndim), x.sharding
    np.testing.assert_array_equal(np.asarray(jc.closest_hit(bvh, built).prim), np.asarray(single.prim))

    # 510 rays: the shards (255) cannot be dealt out evenly, so they trace as given.
    odd = jax.device_put(jc.Rays(o[:510], d[:510]), spec)
    np.testing.assert_array_equal(np.asarray(jc.closest_hit(bvh, odd).prim), np.asarray(single.prim[:510]))

    # Gradients through traced sharded rays: one program that XLA partitions (Auto axes).
    auto = jax.make_mesh((2,), ("rays",), axis_types=(jax.sharding.AxisType.Auto,))
    auto_spec = jax.sharding.NamedSharding(auto, jax.sharding.PartitionSpec("rays"))
    def depth(origins):
        t = jc.closest_hit(bvh, jc.Rays(origins, d)).t
        return jnp.where(t < jnp.inf, t, 0).sum()
    grad = np.asarray(jax.grad(depth)(o))
    assert np.isfinite(grad).all() and (np.abs(grad).sum(axis=1) > 0).sum() > 50
    np.testing.assert_allclose(np.asarray(jax.grad(depth)(jax.device_put(o, auto_spec))), grad,
                               rtol=1e-6)

    # Traced rays on make_mesh's default Explicit axes go through shard_map (XLA would
    # not partition the gathers): inside a caller's jit, and under grad (which JAX runs
    # on explicit shardings only inside jax.set_mesh).
    assert mesh.axis_types == (jax.sharding.AxisType.Explicit,)
    traced = jax.jit(lambda r: jc.closest_hit(bvh, r))(rays)
    assert traced.prim.sharding.is_equivalent_to(spec, 1), traced.prim.sharding
    np.testing.assert_array_equal(np.asarray(traced.prim), np.asarray(single.prim))
    np.testing.assert_array_equal(np.asarray(traced.t), np.asarray(single.t))
    # A traced accelerator with concrete sharded rays (closed over) is replicated by a
    # sharding constraint (a tracer cannot be asked for its sharding).
    by_accel = jax.jit(lambda b: jc.closest_hit(b, rays).t)(bvh)
    np.testing.assert_array_equal(np.asarray(by_accel), np.asarray(single.t))
    with jax.set_mesh(mesh):
        explicit_grad = jax.grad(depth)(jax.device_put(o, spec))
    np.testing.assert_allclose(np.asarray(explicit_grad), grad, rtol=1e-6)

    # Sharded points: the broadcast max_distance joins their split (shard_map takes
    # every leaf split the same way), and answers equal one device's.
    pts = (rng.normal(size=(512, 3)) * 1.5).astype(np.float32)
    near = jc.closest_point(bvh, pts)
    spts = jax.device_put(pts, spec)
    for limit in (np.inf, 0.5):
        got = jc.closest_point(bvh, spts, max_distance=limit)
        want = jc.closest_point(bvh, pts, max_distance=limit)
        assert got.distance.sharding.is_equivalent_to(spec, 1), got.distance.sharding
        np.testing.assert_array_equal(np.asarray(got.prim), np.asarray(want.prim))
        np.testing.assert_array_equal(np.asarray(got.distance), np.asarray(want.distance))
    assert (np.asarray(near.prim) >= 0).all()
    np.testing.assert_array_equal(np.asarray(jc.signed_distance(bvh, spts)),
                                  np.asarray(jc.signed_distance(bvh, pts)))
    print("SHARDED_OK")
""")

# Two processes of one CPU device each, joined by jax.distributed: the multi-host path.
PROCESS = textwrap.dedent("""
    import sys
    import numpy as np, jax, trimesh
    jax.distributed.initialize(coordinator_address=sys.argv[1], num_processes=2,
                               process_id=int(sys.argv[2]))
    import jaxcast as jc
    assert len(jax.devices()) == 2 and len(jax.local_devices()) == 1
    bvh = jc.BVH.build(jc.Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=3)))
    rng = np.random.default_rng(0)  # the same rays in both processes
    o = (rng.normal(size=(512, 3)) * 3).astype(np.float32)
    d = (rng.normal(size=(512, 3)) * 0.5 - o).astype(np.float32)
    mine = slice(256 * jax.process_index(), 256 * (jax.process_index() + 1))
    spec = jax.sharding.NamedSharding(jax.make_mesh((2,), ("rays",)), jax.sharding.PartitionSpec("rays"))
    rays = jc.Rays(jax.make_array_from_process_local_data(spec, o[mine]),
                   jax.make_array_from_process_local_data(spec, d[mine]))
    hits = jc.closest_hit(bvh, rays)
    (shard,) = hits.prim.addressable_shards
    local = jc.closest_hit(bvh, jc.Rays(o[mine], d[mine]))
    np.testing.assert_array_equal(np.asarray(shard.data), np.asarray(local.prim))
    assert (np.asarray(local.prim) >= 0).sum() > 20
    print("PROCESS_OK")
""")


@pytest.mark.xla_numerics
def test_sharded_rays_and_points_match_single_device():
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "SHARDED_OK" in out.stdout


@pytest.mark.slow
def test_rays_sharded_over_two_processes_match_each_process_alone():
    with socket.socket() as sock:  # a free port for the coordinator
        sock.bind(("127.0.0.1", 0))
        address = f"127.0.0.1:{sock.getsockname()[1]}"
    env = dict(os.environ)
    env["JAX_PLATFORMS"] = "cpu"
    env.pop("XLA_FLAGS", None)
    procs = [subprocess.Popen([sys.executable, "-c", PROCESS, address, str(i)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for i in range(2)]
    try:
        outs = [p.communicate(timeout=600)[0] for p in procs]
    finally:
        for p in procs:
            p.kill()
    for p, out in zip(procs, outs):
        assert p.returncode == 0 and "PROCESS_OK" in out, out[-3000:]
