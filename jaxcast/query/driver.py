"""The lane-pool driver every query runs through, and the argument checks they share.

A query is an accumulator (what to keep of what a lane meets, see
:mod:`jaxcast.query.accumulators`) driven through an accelerator's traversal step (see
:class:`jaxcast.accel.base.Accelerator`). :func:`trace` runs it for a whole batch in one
``while_loop`` over a fixed pool of ``pool_size`` lanes that are refilled from the
queue as they finish (every :data:`STEPS_PER_REFILL` steps), so a slow ray holds up
only its lane.

Under ``jax.vmap``, a closest-hit or any-hit query of an accelerator that defines
:meth:`~jaxcast.accel.base.Accelerator.batched_pool` (:class:`jaxcast.Instances`) is
one lane pool over the rays of every batch element, not one pool per element run in
lockstep (which would loop until the slowest element finishes, each iteration a
batched gather): the batch axis joins the ray queue, each ray traversing its own
element's copy of the structure (see :func:`trace`).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .. import kernels
from .._checks import check_int
from ..accel.base import Accelerator, is_accelerator, select_lanes
from ..rays import EMPTY_TMAX, EMPTY_TMIN, Rays
from .accumulators import AnyAccumulator, ClosestAccumulator

__all__ = ["DEFAULT_POOL_SIZE", "STEPS_PER_REFILL", "trace", "ray_table", "check_query"]

DEFAULT_POOL_SIZE = 2048
# Traversal steps between lane refills: a refill costs about a third of a step, and a
# lane that finishes between refills idles for the remaining steps (measurements in
# benchmarks/README.md).
STEPS_PER_REFILL = 4


def check_query(accel: Any, kernel: str | None, pool_size: Any) -> int:
    """The checks every query makes at the API boundary; returns ``pool_size``."""
    if not is_accelerator(accel):
        raise ValueError(
            f"accel must be a jaxcast accelerator (BVH, BruteForce, Grid, Octree, BSP), "
            f"got {type(accel).__name__}; build one with jc.BVH.build(mesh)")
    if kernel is not None:
        kernels.check_kernel(kernel)
    return check_int("pool_size", pool_size)


def check_rays(rays: Any) -> Rays:
    """``rays`` if it is a :class:`jaxcast.Rays`, else ``ValueError`` saying how to make
    one of what was passed (origins and directions, Open3D's ``(N, 6)`` rows, a tuple).
    Queries check it before their other arguments, so ``query(accel, origins,
    directions)`` is told to wrap its arrays rather than that ``directions`` is no kernel."""
    if isinstance(rays, Rays):
        return rays
    got = type(rays).__name__
    shape = getattr(rays, "shape", None)
    if shape is not None and len(shape) >= 1 and shape[-1] == 3:
        raise ValueError(
            f"rays must be a jaxcast.Rays, got {got} of shape {tuple(shape)}; queries take "
            "rays, not origins and directions: wrap them as jc.Rays(origins, directions)")
    if shape is not None and len(shape) >= 1 and shape[-1] == 6:
        raise ValueError(
            f"rays must be a jaxcast.Rays, got {got} of shape {tuple(shape)}; split "
            "Open3D-style rows [ox oy oz dx dy dz] with jc.Rays.from_open3d(rays) "
            "(that is jc.Rays(rays[..., :3], rays[..., 3:]))")
    if isinstance(rays, tuple) and len(rays) in (2, 4):
        raise ValueError(f"rays must be a jaxcast.Rays, got a tuple of {len(rays)}; "
                         "build one with jc.Rays(*rays)")
    raise ValueError(f"rays must be a jaxcast.Rays, got {got}; "
                     "build one with jc.Rays(origins, directions)")


def compute_dtype(accel: Any, x: Any) -> np.dtype:
    """The dtype a query of ``x`` (rays or points) against ``accel`` computes in."""
    return jnp.result_type(x.dtype, accel.triangles.coords.dtype)


def ray_table(accel: Any, rays: Rays) -> jax.Array:
    """``(N, 8)`` rows ``ox oy oz dx dy dz tmin tmax`` in the compute dtype, no gradient."""
    dtype = compute_dtype(accel, rays)
    cols = [rays.origins, rays.directions, rays.tmin[:, None], rays.tmax[:, None]]
    return jax.lax.stop_gradient(jnp.concatenate([c.astype(dtype) for c in cols], axis=1))


def _ray_lanes(table: jax.Array, ids: jax.Array) -> kernels.RayLanes:
    """Lanes for rays ``ids``; ids ``>= N`` get an empty interval (they finish at once)."""
    n = table.shape[0]
    live = ids < n
    row = table.at[jnp.minimum(ids, n - 1).astype(jnp.uint32)].get(mode="promise_in_bounds")
    tmin = jnp.where(live, row[:, 6], EMPTY_TMIN)
    tmax = jnp.where(live, row[:, 7], EMPTY_TMAX)
    return kernels.prepare_lanes(row[:, 0:3], row[:, 3:6], tmin, tmax)


def _running_count(mask: jax.Array) -> jax.Array:
    """``(P,)`` int32 inclusive prefix count of a ``(P,)`` bool mask (``cumsum``).

    As triangular matrix products over blocks of 32 lanes, then recursively over the
    blocks' totals; exact in float32 for pools below 2**24 lanes. XLA's CPU backend
    lowers ``cumsum`` to reduce-windows that cost about 5% of a traversal iteration.
    """
    return _prefix_sum(mask.astype(jnp.float32)).astype(jnp.int32)


def _prefix_sum(x: jax.Array, block: int = 32) -> jax.Array:
    # HIGHEST: accelerators may otherwise run float32 products in TF32 or bfloat16,
    # which are exact only for small integers.
    dot = functools.partial(jnp.matmul, precision=jax.lax.Precision.HIGHEST)
    p = x.shape[0]
    if p <= block:
        return dot(x, jnp.triu(jnp.ones((p, p), x.dtype)))
    m = -(-p // block)
    within = dot(jnp.pad(x, (0, m * block - p)).reshape(m, block), jnp.triu(jnp.ones((block, block), x.dtype)))
    totals = within[:, -1]
    before = _prefix_sum(totals, block) - totals
    return (within + before[:, None]).reshape(-1)[:p]


def _pool_lanes(table: jax.Array, ids: jax.Array, accel: Any, lanes_for):
    """The lanes for rows ``ids``, as the accelerator's traversal takes them: a pooled
    structure (see :func:`trace`) also tells each lane which copy its ray belongs to."""
    lanes = lanes_for(table, ids)
    with_ids = getattr(accel, "lanes_of_rows", None)
    return lanes if with_ids is None else with_ids(lanes, ids)


# Accumulators without arrays of their own: a query of these may pool a batch.
_POOLABLE = (ClosestAccumulator, AnyAccumulator)


def trace(accel: Any, table: jax.Array, acc: Any, kernel: str, pool_size: int,
          lanes_for=_ray_lanes) -> Any:
    """Run accumulator ``acc`` for every row of ``table`` (one ray per row, see
    :func:`ray_table`).

    A fixed pool of lanes is refilled as rays finish ("persistent" traversal, Aila and
    Laine 2009): a lane whose ray is done takes the next ray from the queue, so one
    slow ray does not hold up a whole batch.

    Args:
      accel: the accelerator (its traversal arrays; no gradient flows through them).
      table: ``(N, C)`` per-query rows, ``N >= 1``.
      acc: the accumulator.
      kernel: the triangle test (static), handed to the traversal step.
      pool_size: lanes traced at once (static).
      lanes_for: ``(table, ids) -> lanes`` for the rows ``ids`` (``(P,)``; an id ``>= N``
        must give a lane with nothing to do).

    Returns:
      The accumulator state of every row, leading axis ``N``.

    Under ``jax.vmap`` (a ray query of an accelerator that overrides
    :meth:`~jaxcast.accel.base.Accelerator.batched_pool`, with a closest-hit or
    any-hit accumulator), the batch runs as one pool: ``table`` ``(B, N, C)`` becomes
    one queue of ``B * N`` rows, the accelerator one structure over the ``B`` copies
    (``batched_pool``), and each row's answer is the one a single query of its copy
    gives (the same triangle and ``t``; a ray's traversal does not depend on the other
    lanes). The gradient never flows through this search (its inputs are
    ``stop_gradient``-ed), so ``custom_vmap``'s lack of reverse mode does not arise.
    """
    accel = jax.lax.stop_gradient(accel)
    table = jax.lax.stop_gradient(table)
    if (lanes_for is _ray_lanes and type(acc) in _POOLABLE
            and type(accel).batched_pool is not Accelerator.batched_pool):
        return _pooling_trace(acc, kernel, pool_size)(accel, table)
    return _trace(accel, table, acc, kernel, pool_size, lanes_for)


def _pooling_trace(acc: Any, kernel: str, pool_size: int):
    """``(accel, table) -> state``: :func:`_trace`, whose ``vmap`` runs one pool over
    the batch (see :func:`trace`)."""

    @jax.custom_batching.custom_vmap
    def run(accel, table):
        return _trace(accel, table, acc, kernel, pool_size, _ray_lanes)

    @run.def_vmap
    def run_batched(copies, in_batched, accel, table):
        accel_batched, table_batched = in_batched
        if not table_batched:
            table = jnp.broadcast_to(table, (copies,) + table.shape)
        rows = table.shape[1]
        queue = table.reshape((copies * rows,) + table.shape[2:])
        if any(jax.tree_util.tree_leaves(accel_batched)):
            pooled = accel.batched_pool(copies, accel_batched, rows)
        else:  # one structure: only the rays are batched
            pooled = accel
        if pooled is None:  # the structure cannot pool this batch: one pool per copy
            axes = jax.tree_util.tree_map(lambda b: 0 if b else None, accel_batched)
            out = jax.vmap(run.fun, in_axes=(axes, 0))(accel, table)
        else:
            # Through ``run`` again, so that an enclosing vmap pools its batch too.
            out = jax.tree_util.tree_map(
                lambda x: x.reshape((copies, rows) + x.shape[1:]), run(pooled, queue))
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return run


def _trace(accel: Any, table: jax.Array, acc: Any, kernel: str, pool_size: int,
           lanes_for) -> Any:
    """:func:`trace` as one pool over ``table``."""
    n = table.shape[0]
    p = int(min(pool_size, n))
    ids = jnp.arange(p, dtype=jnp.int32)
    lanes = _pool_lanes(table, ids, accel, lanes_for)
    state = accel.traversal_init(lanes)
    acc_state = acc.init(lanes)
    out = jax.tree_util.tree_map(lambda x: jnp.zeros((n,) + x.shape[1:], x.dtype), acc_state)

    def cond(carry):
        return jnp.any(carry[0] < n)

    def body(carry):
        ids, nxt, state, acc_state, out = carry
        # Lanes that finished last iteration write their answers and take the next
        # rays in the queue. Deciding this from the carried state (not from this
        # iteration's fresh results) keeps the expensive tests single-use, so XLA does
        # not fuse copies of them into the refill. Refilling every iteration is cheaper
        # than deciding when to: a lax.cond around it cost more than the refill.
        finished = (ids < n) & ~(accel.traversal_active(state) & ~acc.done(acc_state))
        out = jax.tree_util.tree_map(
            lambda o, x: o.at[jnp.where(finished, ids, n)].set(x, mode="drop"), out, acc_state)
        count = _running_count(finished)  # its last entry is the number finished
        ids = jnp.where(finished, jnp.minimum(nxt + count - 1, n), ids)
        nxt = jnp.minimum(nxt + count[-1], n)
        # The lanes' ray constants are recomputed from the ray table at each refill:
        # cheaper than carrying (and copying) them through the loop.
        lanes = _pool_lanes(table, ids, accel, lanes_for)
        state = accel.traversal_restart(state, finished, lanes)
        acc_state = select_lanes(finished, acc.init(lanes), acc_state)
        # The steps run in an inner loop, so each step's results still reach the next
        # step through a loop carry (see the BVH's traversal_step), with the lanes'
        # constants computed once for all of them.
        def step(_, c):
            return accel.traversal_step(c[0], lanes, acc, c[1], kernel)

        state, acc_state = jax.lax.fori_loop(0, STEPS_PER_REFILL, step, (state, acc_state))
        return ids, nxt, state, acc_state, out

    carry = (ids, jnp.int32(p), state, acc_state, out)
    return jax.lax.while_loop(cond, body, carry)[-1]
