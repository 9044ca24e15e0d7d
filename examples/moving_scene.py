"""Many environments, each with moving objects and its own depth camera.

The objects are instances of three shared meshes (Spot, a box, a sphere) in one
:class:`jaxcast.Instances`, built once. Every step moves all objects of all
environments (``inst.move`` inside ``jit``: only the top level over the instances'
boxes is rebuilt) and renders each environment's depth image, ``vmap``-ed over the
environments; the whole step is one compiled program.

    python examples/moving_scene.py                       # 64 environments, 12 objects
    python examples/moving_scene.py --envs 2 --objects 3 --steps 2 --size 16

Writes ``moving_scene.png`` (the depth images of the first four environments, at the
first and the last step) to ``--out`` (default: ``examples/output/moving_scene``).
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import trimesh
from PIL import Image

import jaxcast as jc

#: Default ``--out``: ``examples/output/moving_scene`` next to this file (git-ignored).
OUTPUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "output", "moving_scene")


def make_meshes() -> list[jc.Mesh]:
    spot = jc.data.load("spot")
    lo, hi = spot.bounds()
    spot = jc.Mesh((np.asarray(spot.vertices) - (lo + hi) / 2) * (0.6 / np.max(hi - lo)), spot.faces)
    box = trimesh.creation.box((0.5, 0.3, 0.3))
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.2)
    return [spot, jc.Mesh(box.vertices, box.faces), jc.Mesh(sphere.vertices, sphere.faces)]


def rotation(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """``(..., 3, 3)`` rotations about unit ``axis (..., 3)`` by ``angle (...)`` (Rodrigues)."""
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = jnp.zeros_like(x)
    k = jnp.stack([jnp.stack([zero, -z, y], -1), jnp.stack([z, zero, -x], -1),
                   jnp.stack([-y, x, zero], -1)], -2)
    s, c = jnp.sin(angle)[..., None, None], jnp.cos(angle)[..., None, None]
    return jnp.eye(3) + s * k + (1 - c) * k @ k


def transforms_at(time_: jax.Array, start, velocity, axis, spin) -> jax.Array:
    """``(E, M, 4, 4)`` object-to-world maps: objects drifting and spinning, bouncing
    back into the 3 m box around the origin (a triangle wave per coordinate)."""
    p = start + velocity * time_
    p = 1.5 - jnp.abs(jnp.mod(p + 1.5, 6.0) - 3.0)  # reflect into [-1.5, 1.5]
    r = rotation(axis, spin * time_)
    top = jnp.concatenate([r, p[..., None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0]), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def camera_rays(envs: int, size: int):
    """Per-environment depth cameras around the scene: ``(E, N, 3)`` origins and directions."""
    origins, directions = [], []
    for e in range(envs):
        a = 2 * np.pi * e / max(envs, 1)
        eye = np.array([4.5 * np.cos(a), 4.5 * np.sin(a), 2.0])
        rays = jc.Camera.look_at(eye, np.zeros(3), fov_deg=55.0, width=size, height=size).rays()
        origins.append(np.asarray(rays.origins))
        directions.append(np.asarray(rays.directions))
    return jnp.asarray(np.stack(origins)), jnp.asarray(np.stack(directions))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--objects", type=int, default=12, help="objects per environment")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--size", type=int, default=64, help="depth images are size x size")
    parser.add_argument("--out", default=OUTPUT, help="folder for moving_scene.png (default: %(default)s)")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    e, m = args.envs, args.objects
    meshes = make_meshes()
    mesh_index = np.arange(e * m) % len(meshes)
    start = jnp.asarray(rng.uniform(-1.5, 1.5, (e, m, 3)), jnp.float32)
    velocity = jnp.asarray(rng.normal(0, 0.3, (e, m, 3)), jnp.float32)
    axis = rng.normal(size=(e, m, 3))
    axis = jnp.asarray(axis / np.linalg.norm(axis, axis=-1, keepdims=True), jnp.float32)
    spin = jnp.asarray(rng.uniform(-1, 1, (e, m)), jnp.float32)
    motion = (start, velocity, axis, spin)
    # One environment's objects are instances 0..m-1 of these meshes; every environment
    # moves the same Instances to its own transforms.
    inst = jc.Instances.build(meshes, mesh_index[:m],
                              np.asarray(transforms_at(jnp.float32(0), *motion))[0])
    origins, directions = camera_rays(e, args.size)

    @jax.jit
    def step(t):
        def one(transforms, o, d):
            return jc.closest_hit(inst.move(transforms), jc.Rays(o, d)).t
        return jax.vmap(one)(transforms_at(t, *motion), origins, directions)

    t0 = time.perf_counter()
    frames = []
    for k in range(args.steps):
        depth = step(jnp.float32(0.25 * k))
        if k in (0, args.steps - 1):
            frames.append(np.asarray(depth))
    jax.block_until_ready(depth)
    seconds = time.perf_counter() - t0
    print(f"{args.steps} steps of {e} environments x {m} objects, {args.size}x{args.size} depth "
          f"each: {seconds:.2f} s (first step compiles)")
    shown = min(e, 4)
    rows = []
    for depth in frames:
        img = depth[:shown].reshape(shown, args.size, args.size)
        hit = np.isfinite(img)
        near, far = (img[hit].min(), img[hit].max()) if hit.any() else (0.0, 1.0)
        grey = np.where(hit, 255 * (1 - 0.8 * (img - near) / max(far - near, 1e-6)), 0)
        rows.append(np.concatenate(list(grey), axis=1))
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "moving_scene.png")
    Image.fromarray(np.concatenate(rows, axis=0).astype(np.uint8)).save(path)
    print(f"wrote {path}: environments 0-{shown - 1} (columns) at the first and last step (rows)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
