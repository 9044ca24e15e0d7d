"""Simple per-pixel shading of closest hits: normals, depth, headlight.

Used by ``jaxcast render``; shapes follow the camera (``H, W``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..query import Hits

__all__ = ["MODES", "face_normals", "shade", "to_uint8"]

MODES = ("shaded", "normals", "depth")


def face_normals(accel) -> jax.Array:
    """``(F, 3)`` unit normals ``(v1-v0) x (v2-v0)`` in input-face order."""
    coords = accel.triangles.coords
    v0, v1, v2 = coords[:, 0:3], coords[:, 3:6], coords[:, 6:9]
    n = jnp.cross(v1 - v0, v2 - v0)
    n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), jnp.finfo(n.dtype).tiny)
    return jnp.zeros_like(n).at[accel.triangles.prim].set(n)


def shade(hits: Hits, directions: jax.Array, normals: jax.Array, mode: str,
          depth_range: tuple[float, float] | None = None,
          background=(0.08, 0.09, 0.11)) -> jax.Array:
    """``(N, 3)`` linear RGB in [0, 1] for hits of rays with ``directions`` ``(N, 3)``.

    ``shaded``: headlight Lambert (two-sided); ``normals``: ``0.5 + 0.5 n`` facing the
    camera; ``depth``: near bright, far dark over ``depth_range`` (default: the hits'
    own range).
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    hit = hits.prim >= 0
    n = normals[jnp.where(hit, hits.prim, 0)]
    d = directions / jnp.linalg.norm(directions, axis=-1, keepdims=True)
    facing = jnp.sum(n * d, axis=-1, keepdims=True)
    n = jnp.where(facing > 0, -n, n)  # two-sided: the normal that faces the viewer
    bg = jnp.asarray(background, d.dtype)
    if mode == "shaded":
        lambert = jnp.abs(facing)
        color = jnp.asarray([0.85, 0.80, 0.72], d.dtype) * (0.15 + 0.85 * lambert)
    elif mode == "normals":
        color = 0.5 + 0.5 * n
    else:
        t = jnp.where(hit, hits.t, jnp.nan)
        if depth_range is None:
            lo, hi = jnp.nanmin(t), jnp.nanmax(t)
        else:
            lo, hi = depth_range
        x = jnp.clip((t - lo) / jnp.maximum(hi - lo, 1e-30), 0, 1)
        color = jnp.repeat((1 - 0.85 * x)[:, None], 3, axis=1)
    return jnp.where(hit[:, None], color, bg)


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    """Linear RGB in [0, 1] to 8-bit sRGB."""
    rgb = np.clip(np.asarray(rgb, np.float64), 0, 1)
    srgb = np.where(rgb <= 0.0031308, 12.92 * rgb, 1.055 * rgb ** (1 / 2.4) - 0.055)
    return (srgb * 255 + 0.5).astype(np.uint8)
