"""Rays sharded over two host CPU devices give the same answers as one device.

The device count must be set before JAX starts, so the check runs in its own process."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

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
    print("SHARDED_OK")
""")


def test_sharded_rays_match_single_device():
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "SHARDED_OK" in out.stdout
