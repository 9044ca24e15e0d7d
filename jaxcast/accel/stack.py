"""The fixed-size per-lane traversal stack the trees share (BVH, octree, BSP).

A stack is a ``(P, S)`` array with a ``(P,)`` int32 pointer ``sp`` (entries ``0 ..
sp-1`` are live; ``sp = 0`` empties it, so restarting a lane never rewrites the
buffer). ``S`` is known at build time from the tree's depth, so it cannot overflow.
Lanes that do not write pass slot ``S`` (out of range), which the scatter drops.

XLA updates a stack in place only while the scatter is the old array's sole reader:
a step that both reads and writes must read the *new* stack (write first) or read
before any write and not use the old stack again.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["NO_NODE", "write_slot", "read_slot", "put_along_last"]

NO_NODE = np.int32(np.iinfo(np.int32).max)  # "no node": the lane has nothing left to visit


def put_along_last(a: jax.Array, index: jax.Array, value: jax.Array) -> jax.Array:
    """``a[p, index[p]] = value[p]`` for ``a`` of shape ``(P, S)``; indices ``>= S`` drop."""
    lanes = jnp.arange(a.shape[0])
    return a.at[lanes, index].set(value, mode="drop")


def write_slot(stack: jax.Array, write: jax.Array, slot: jax.Array, value: jax.Array) -> jax.Array:
    """``stack[p, slot[p]] = value[p]`` where ``write``; other lanes leave it as is."""
    return put_along_last(stack, jnp.where(write, slot, stack.shape[-1]), value)


def read_slot(stack: jax.Array, slot: jax.Array) -> jax.Array:
    """``stack[p, max(slot[p], 0)]`` (``slot`` must be below ``S``)."""
    lanes = jnp.arange(stack.shape[0], dtype=jnp.uint32)
    return stack.at[lanes, jnp.maximum(slot, 0).astype(jnp.uint32)].get(mode="promise_in_bounds")
