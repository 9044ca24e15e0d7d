"""Colour maps for the command line's ``--mode normals`` and ``--mode depth``, and
8-bit sRGB encoding of linear images."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["MODES", "normal_colors", "depth_colors", "to_uint8"]

MODES = ("shaded", "normals", "depth")


def normal_colors(normal: jax.Array, hit: jax.Array, background) -> jax.Array:
    """``(N, 3)`` RGB showing unit normals ``(N, 3)`` as ``0.5 + 0.5 n``; ``background``
    where ``hit`` is False."""
    return jnp.where(hit[:, None], 0.5 + 0.5 * normal, jnp.asarray(background, normal.dtype))


def depth_colors(depth: jax.Array, hit: jax.Array, background,
                 depth_range: tuple[float, float] | None = None) -> jax.Array:
    """``(N, 3)`` grey levels for ``depth`` ``(N,)``: near bright, far dark over
    ``depth_range`` (default: the hits' own range); ``background`` where ``hit`` is
    False."""
    t = jnp.where(hit, depth, jnp.nan)
    lo, hi = (jnp.nanmin(t), jnp.nanmax(t)) if depth_range is None else depth_range
    x = jnp.clip((t - lo) / jnp.maximum(hi - lo, 1e-30), 0, 1)
    grey = jnp.repeat((1 - 0.85 * x)[:, None], 3, axis=1)
    return jnp.where(hit[:, None], grey, jnp.asarray(background, grey.dtype))


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    """Linear RGB in [0, 1] to 8-bit sRGB."""
    rgb = np.clip(np.asarray(rgb, np.float64), 0, 1)
    srgb = np.where(rgb <= 0.0031308, 12.92 * rgb, 1.055 * rgb ** (1 / 2.4) - 0.055)
    return (srgb * 255 + 0.5).astype(np.uint8)
