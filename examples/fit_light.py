"""Recover a point light's position from a target image by gradient descent.

A box on a ground slab is rendered with a light at a known position (the target);
starting from a wrong guess, Adam (optax, with a step size decaying 10x) moves
the light to minimize the mean squared difference between the rendered and the target
image. ``jax.value_and_grad`` differentiates through ``jc.render``: the gradient flows
through the Lambert term (direction and inverse-square distance to the light); shadow
visibility is boolean and contributes no gradient (see ``jaxcast.renderer.effects``).

    python examples/fit_light.py                      # 48 x 48, 300 steps: 17 s on 2 CPU cores
    python examples/fit_light.py --steps 20 --size 32 --out /some/folder

Writes ``before.png``, ``after.png`` and ``target.png`` to ``--out`` (default:
``examples/output/fit_light``). Needs optax: ``pip install -e ".[examples]"``.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import trimesh
from PIL import Image

import jaxcast as jc
from jaxcast.renderer.shading import to_uint8

#: Default ``--out``: ``examples/output/fit_light`` next to this file (git-ignored).
OUTPUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "output", "fit_light")


def make_scene() -> jc.Scene:
    ground = trimesh.creation.box((5.0, 0.2, 5.0))
    ground.apply_translation((0, -0.1, 0))
    box = trimesh.creation.box((1.0, 1.0, 1.0))
    box.apply_translation((0, 0.5, 0))
    return jc.Scene([ground, box], materials=[jc.Material((0.7, 0.7, 0.7)),
                                              jc.Material((0.9, 0.4, 0.2))])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=48, help="image width = height (default: %(default)s)")
    parser.add_argument("--steps", type=int, default=300, help="Adam steps (default: %(default)s)")
    parser.add_argument("--lr", type=float, default=0.15,
                        help="initial Adam step size, decaying 10x over the run (default: %(default)s)")
    parser.add_argument("--out", default=OUTPUT, help="folder for the PNGs (default: %(default)s)")
    args = parser.parse_args(argv)

    scene = make_scene()
    cam = jc.Camera.look_at((2.5, 3.0, 4.0), (0.0, 0.4, 0.0), fov_deg=45.0,
                            width=args.size, height=args.size)
    intensity = 20.0
    true_position = jnp.asarray([1.5, 3.5, 1.0])
    guess = jnp.asarray([-1.5, 2.0, -1.0])

    def image_with_light(position):
        lit = scene.replace(lights=[jc.PointLight(position, intensity, shadows=True)])
        return jc.render(lit, cam).image

    target = jax.jit(image_with_light)(true_position)

    def loss(position):
        return jnp.mean((image_with_light(position) - target) ** 2)

    value_and_grad = jax.jit(jax.value_and_grad(loss))
    os.makedirs(args.out, exist_ok=True)
    save = lambda name, img: Image.fromarray(to_uint8(np.asarray(img))).resize(  # noqa: E731
        (4 * args.size, 4 * args.size), Image.NEAREST).save(os.path.join(args.out, name))
    save("target.png", target)
    save("before.png", image_with_light(guess))

    # The decay lets the light settle instead of orbiting the optimum.
    schedule = optax.exponential_decay(args.lr, transition_steps=args.steps, decay_rate=0.1)
    optimizer = optax.adam(schedule)
    position = guess
    state = optimizer.init(position)
    t0 = time.perf_counter()
    for step in range(1, args.steps + 1):
        value, g = value_and_grad(position)
        updates, state = optimizer.update(g, state)
        position = optax.apply_updates(position, updates)
        error = float(jnp.linalg.norm(position - true_position))
        print(f"step {step:3d}  loss {float(value):.3e}  light {np.round(np.asarray(position), 3)}"
              f"  |error| {error:.3f}  ({time.perf_counter() - t0:.1f} s)", flush=True)
    save("after.png", image_with_light(position))
    print(f"true light {np.asarray(true_position)}, recovered {np.round(np.asarray(position), 3)}; "
          f"PNGs in {os.path.abspath(args.out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
