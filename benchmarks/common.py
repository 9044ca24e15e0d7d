"""Helpers shared by the benchmarks: meshes, camera rays, timing, machine description.

Importing it puts this checkout first on ``sys.path``, so a benchmark measures the
jaxcast beside it, not an installed one (import it before jaxcast).
"""

from __future__ import annotations

import os
import platform
import statistics
import sys
import time
from typing import Callable

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
if os.path.dirname(HERE) not in sys.path[:1]:
    sys.path.insert(0, os.path.dirname(HERE))
BUNNY = os.path.join(HERE, "data", "stanford-bunny.obj")
RESULTS = os.path.join(HERE, "results")


def machine() -> str:
    import jax

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return (f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, "
            f"JAX {jax.__version__} ({jax.default_backend()})")


def camera_rays(mesh, width: int, height: int, fov_deg: float = 40.0,
                view=(0.0, 0.0, 1.0)):
    """Pinhole rays framing the mesh's bounding sphere, as NumPy float32 arrays."""
    import jaxcast as jc

    lo, hi = mesh.bounds()
    center = (lo + hi) / 2
    radius = float(np.max(np.linalg.norm(np.asarray(mesh.vertices) - center, axis=1)))
    view = np.asarray(view, float) / np.linalg.norm(view)
    eye = center + view * radius / np.sin(np.deg2rad(fov_deg) / 2)
    cam = jc.Camera.look_at(eye, center, fov_deg=fov_deg, width=width, height=height)
    rays = cam.rays()
    return np.asarray(rays.origins), np.asarray(rays.directions)


def random_rays(mesh, n: int, seed: int = 0):
    """Incoherent rays: random points on a sphere around the mesh towards random points
    inside its box (:func:`jaxcast.testing.random_box_rays`), float32."""
    from jaxcast.testing import random_box_rays

    return random_box_rays(np.random.default_rng(seed), *mesh.bounds(), n)


def median_time(fn: Callable[[], object], repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend, with the results folder
    created; None when matplotlib is not installed (the benchmark then prints only)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    os.makedirs(RESULTS, exist_ok=True)
    return plt


def moved(vertices, motion: tuple, theta, xp=np):
    """Vertex positions ``(V, 3)`` moved by ``theta`` along a mesh motion: ``("translate",
    direction)``, ``("scale", centre)`` (by ``1 + theta``) or ``("rotate", axis,
    centre)`` (by ``theta`` radians); any other motion (the camera's) leaves them.
    ``xp``: ``numpy`` (float64) or ``jax.numpy`` (the vertices' dtype, differentiable)."""
    v = xp.asarray(vertices, np.float64) if xp is np else vertices
    kind = motion[0]
    if kind == "translate":
        return v + theta * xp.asarray(motion[1], v.dtype)
    if kind == "scale":
        c = xp.asarray(motion[1], v.dtype)
        return c + (1 + theta) * (v - c)
    if kind == "rotate":
        k = xp.asarray(np.asarray(motion[1], float) / np.linalg.norm(motion[1]), v.dtype)
        c = xp.asarray(motion[2], v.dtype)
        p = v - c
        cos, sin = xp.cos(theta), xp.sin(theta)
        return c + p * cos + xp.cross(k, p) * sin + k * (p @ k)[:, None] * (1 - cos)
    return v

