"""The fixed-size per-lane traversal stack the trees share (BVH, octree, BSP, and the
grid's point walk).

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

__all__ = ["NO_NODE", "write_slot", "read_slot", "put_along_last", "pop_within", "restart_counters"]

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


def pop_within(read, sp: jax.Array, want: jax.Array, current, limit: jax.Array, pops: int):
    """Pop, in lanes ``want``, up to ``pops`` entries off the top of a stack, skipping
    those whose key lies beyond ``limit``; the first within it becomes the lane's entry.

    ``read(slot) -> (entry, key)`` reads one stack slot per lane (``slot`` may be -1
    where ``sp = 0``: those lanes take nothing): ``entry`` a pytree of ``(P,)`` arrays
    like ``current``, ``key`` its ``(P,)`` distance. Returns ``(current, sp)``: lanes
    that found no entry keep ``current`` (the caller's "nothing to visit").
    """
    for _ in range(pops):
        take = want & (sp > 0)
        entry, key = read(sp - 1)
        sp = sp - take.astype(jnp.int32)
        use = take & (key <= limit)
        current = jax.tree_util.tree_map(lambda new, old: jnp.where(use, new, old), entry, current)
        want = want & ~use
    return current, sp


def restart_counters(st: dict, mask: jax.Array, fresh: dict) -> dict:
    """``st`` with the entries of ``fresh`` (the per-lane counters: current node, ``sp``,
    ...) selected into lanes ``mask``. The stack buffers are left as they are (``sp = 0``
    empties them), so restarting lanes never copies them."""
    return dict(st, **{k: jnp.where(mask, v, st[k]) for k, v in fresh.items()})
