"""What each rendering effect costs: the built-in Spot on a ground plane, with effects
added one at a time (none, + lights, + shadows, + AO 8, + mirrors); and, with
``--against-closest-hit``, the render's rays per second against ``jc.closest_hit`` on
the same scene's camera rays.

    python benchmarks/effects.py            # 256 x 256, 5 timed frames per row
    python benchmarks/effects.py --quick    # 64 x 64, 2 timed frames per row
    python benchmarks/effects.py --against-closest-hit   # the bunny on a mirror floor, 512 x 512

``--against-closest-hit``: the Stanford bunny on a mirror floor (mirror 0.6), one light
with shadows, AO 4 samples. Renders and ``closest_hit`` calls alternate (medians of
the timed frames); it prints both rates, their ratio (every primary, shadow, AO and
reflection ray counted) and the wall time per effect of a ``profile=True`` render.

Prints a markdown table: time per frame (median of the timed frames, after one untimed
frame that compiles), the compile (first) frame, and rays traced per effect as
``stats.rays`` reports them. Frames are rendered eagerly (``jc.render`` outside
``jit``), the way mirror compaction sizes its batch from the number of mirror pixels.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import BUNNY, machine  # noqa: E402  (first: this checkout's jaxcast)

import jaxcast as jc  # noqa: E402
from jaxcast.geometry import default_scene_path  # noqa: E402


def ground_under(mesh: jc.Mesh, scale: float = 3.0) -> jc.Mesh:
    lo, hi = mesh.bounds()
    c, half, y = (lo + hi) / 2, scale * float(np.max(hi - lo)), float(lo[1])
    v = np.array([[c[0] - half, y, c[2] - half], [c[0] + half, y, c[2] - half],
                  [c[0] + half, y, c[2] + half], [c[0] - half, y, c[2] + half]])
    return jc.Mesh(v, np.array([[0, 2, 1], [0, 3, 2]]))


def _framing(mesh: jc.Mesh, size: int):
    """A camera looking down at ``mesh`` from the side, and a light above it: ``(camera,
    light position, intensity)``."""
    lo, hi = mesh.bounds()
    center = (lo + hi) / 2
    radius = float(np.linalg.norm(hi - lo)) / 2
    cam = jc.Camera.look_at(center + np.array([-1.0, 0.7, -1.2]) * 1.6 * radius, center,
                            fov_deg=45.0, width=size, height=size)
    light_at = center + np.array([1.0, 3.0, -1.0]) * radius
    return cam, light_at, 0.8 * float(np.sum((light_at - center) ** 2))


def against_closest_hit(size: int, frames: int) -> int:
    bunny = jc.load(BUNNY)
    cam, light_at, intensity = _framing(bunny, size)
    scene = jc.Scene([bunny, ground_under(bunny)],
                     materials=[jc.Material((0.85, 0.8, 0.72)), jc.Material((0.6, 0.6, 0.6), mirror=0.6)],
                     lights=[jc.PointLight(light_at, intensity)], ambient_occlusion=4)
    rays = cam.rays()
    jax.block_until_ready(jc.closest_hit(scene.bvh, rays))
    out = jc.render(scene, cam)
    jax.block_until_ready(out.image)
    render_s, closest_s = [], []
    for _ in range(frames):
        t0 = time.perf_counter()
        jax.block_until_ready(jc.closest_hit(scene.bvh, rays))
        closest_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        out = jc.render(scene, cam)
        jax.block_until_ready(out.image)
        render_s.append(time.perf_counter() - t0)
    profiled = jc.render(scene, cam, profile=True).stats.seconds
    traced = sum(out.stats.rays.values())
    closest_rate = rays.count / statistics.median(closest_s)
    render_rate = traced / statistics.median(render_s)
    print(f"Bunny ({bunny.num_faces} triangles) on a mirror floor, one shadowing light, AO 4, "
          f"{size} x {size} pixels; {machine()}\n")
    print(f"closest_hit: {1e3 * statistics.median(closest_s):.0f} ms for {rays.count} camera rays, "
          f"{closest_rate / 1e6:.2f} Mrays/s")
    print(f"render: {1e3 * statistics.median(render_s):.0f} ms for {traced} rays "
          f"({out.stats.rays}), {render_rate / 1e6:.2f} Mrays/s")
    print(f"render / closest_hit: {render_rate / closest_rate:.2f}")
    print("profile (ms): " + ", ".join(f"{e} {1e3 * s:.0f}" for e, s in profiled.items()))
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="64 x 64, 2 timed frames")
    parser.add_argument("--size", type=int, default=None, help="image width = height")
    parser.add_argument("--frames", type=int, default=None, help="timed frames per row")
    parser.add_argument("--against-closest-hit", action="store_true",
                        help="the bunny on a mirror floor: render rays/s against closest_hit's")
    args = parser.parse_args(argv)
    if args.against_closest_hit:
        return against_closest_hit(args.size or 512, args.frames or 5)
    size = args.size or (64 if args.quick else 256)
    frames = args.frames or (2 if args.quick else 5)

    spot = jc.load(default_scene_path())
    cam, light_at, intensity = _framing(spot, size)
    grey = jc.Material((0.6, 0.6, 0.6))
    base = jc.Scene([spot, ground_under(spot)], materials=[jc.Material((0.85, 0.8, 0.72)), grey])
    rows = [
        ("none", base),
        ("+ lights", base.replace(lights=[jc.PointLight(light_at, intensity, shadows=False)])),
        ("+ shadows", base.replace(lights=[jc.PointLight(light_at, intensity)])),
        ("+ AO 8", base.replace(lights=[jc.PointLight(light_at, intensity)], ambient_occlusion=8)),
        ("+ mirrors", base.replace(lights=[jc.PointLight(light_at, intensity)], ambient_occlusion=8,
                                   materials=[jc.Material((0.85, 0.8, 0.72)),
                                              jc.Material((0.6, 0.6, 0.6), mirror=0.6)])),
    ]
    print(f"Spot ({spot.num_faces} triangles) on a ground plane, {size} x {size} pixels; "
          f"{machine()}\n")
    print("| effects | ms / frame | first frame (s) | primary | shadow | AO | reflection |"
          " total rays |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, scene in rows:
        t0 = time.perf_counter()
        out = jc.render(scene, cam)
        jax.block_until_ready(out.image)
        first = time.perf_counter() - t0
        times = []
        for _ in range(frames):
            t0 = time.perf_counter()
            out = jc.render(scene, cam)
            jax.block_until_ready(out.image)
            times.append(time.perf_counter() - t0)
        r = out.stats.rays
        total = sum(r.values())
        print(f"| {name} | {1e3 * statistics.median(times):.1f} | {first:.1f} | {r['primary']} | "
              f"{r['shadow']} | {r['ao']} | {r['reflection']} | {total} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
