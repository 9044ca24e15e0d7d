"""Morton (Z-order) codes of points: 63-bit codes in NumPy for the host BVH build, and
30-bit codes in JAX for the device build and for ordering batches of query points (so
neighbouring lanes hold nearby points)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["HOST_BITS", "morton_codes", "morton30", "sorting_order"]

HOST_BITS = 21  # per axis: 63-bit codes
DEVICE_BITS = 10  # per axis: 30-bit codes


def _spread_table(bits: int) -> np.ndarray:
    """``(2**bits,)`` uint64: each index with two zero bits inserted between its bits."""
    x = np.arange(2**bits, dtype=np.uint64)
    out = np.zeros_like(x)
    for i in range(bits):
        out |= ((x >> np.uint64(i)) & np.uint64(1)) << np.uint64(3 * i)
    return out


_SPREAD = _spread_table(11)  # 21-bit coordinates in two lookups


def _spread_bits(x: np.ndarray) -> np.ndarray:
    """Insert two zero bits between the low 21 bits of ``x`` (uint32 or uint64)."""
    x = x.astype(np.uint32, copy=False) & np.uint32(0x1FFFFF)
    return _SPREAD[x & np.uint32(0x7FF)] | (_SPREAD[x >> np.uint32(11)] << np.uint64(33))


def morton_codes(cent: np.ndarray) -> np.ndarray:
    """``(F,)`` uint64 Morton codes of points ``(F, 3)`` quantized to their bounding box."""
    lo = np.array([cent[:, d].min() for d in range(3)])  # per column: one pass each
    hi = np.array([cent[:, d].max() for d in range(3)])
    extent = np.where(hi > lo, hi - lo, 1.0)
    q = ((cent - lo) * ((2**HOST_BITS - 1) / extent)).astype(np.uint32)
    code = _spread_bits(q[:, 0]) << np.uint64(2)
    code |= _spread_bits(q[:, 1]) << np.uint64(1)
    code |= _spread_bits(q[:, 2])
    return code


def _spread10(x):
    """Insert two zero bits between the low 10 bits of uint32 ``x``."""
    x = x & jnp.uint32(0x3FF)
    x = (x | (x << 16)) & jnp.uint32(0x030000FF)
    x = (x | (x << 8)) & jnp.uint32(0x0300F00F)
    x = (x | (x << 4)) & jnp.uint32(0x030C30C3)
    x = (x | (x << 2)) & jnp.uint32(0x09249249)
    return x


def morton30(points, finite):
    """``(N,)`` uint32 30-bit Morton codes of ``points`` ``(N, 3)`` in the box of the
    ``finite`` ones (``(N,)`` bool); code 0 where not finite."""
    cmin = jnp.where(finite[:, None], points, jnp.inf).min(axis=0)
    cmax = jnp.where(finite[:, None], points, -jnp.inf).max(axis=0)
    extent = cmax - cmin
    scale = jnp.where(extent > 0, float(1 << DEVICE_BITS) / jnp.where(extent > 0, extent, 1), 0.0)
    q = jnp.where(finite[:, None], (points - cmin) * scale, 0.0)
    q = jnp.clip(jnp.nan_to_num(q), 0, (1 << DEVICE_BITS) - 1).astype(jnp.uint32)
    return (_spread10(q[:, 0]) << 2) | (_spread10(q[:, 1]) << 1) | _spread10(q[:, 2])


def sorting_order(code):
    """``(N,)`` int32 permutation that sorts the 30-bit codes ``code`` ``(N,)`` uint32,
    ties in index order: ``jnp.argsort(code, stable=True)``, in a few sorts of one
    uint32 key each (a digit of the code above the position in the order so far,
    least significant digit first). XLA CPU sorts one integer operand several times
    faster than the key and index pair of an argsort."""
    n = code.shape[0]
    index_bits = max(n - 1, 1).bit_length()
    digit_bits = 32 - index_bits
    if digit_bits <= 0:
        return jnp.argsort(code, stable=True).astype(jnp.int32)
    position = jnp.arange(n, dtype=jnp.uint32)
    low = jnp.uint32((1 << index_bits) - 1)
    order = None
    for shift in range(0, 3 * DEVICE_BITS, digit_bits):
        digits = code if order is None else code[order]
        digits = (digits >> shift) & jnp.uint32((1 << digit_bits) - 1)
        step = jnp.sort((digits << index_bits) | position) & low
        order = step if order is None else order[step]
    return order.astype(jnp.int32)
