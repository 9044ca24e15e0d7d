"""Ray queries, one implementation for every accelerator.

A query is an accumulator (what to keep of the hits a ray meets) driven through an
accelerator's traversal step (see :mod:`jaxcast.accel.base`):

* :func:`closest_hit`: nearest hit; traversal finds which triangle, then ``t, u, v`` are
  recomputed from that triangle's vertices with a smooth formula so gradients flow.
* :func:`any_hit`: whether anything lies in ``[tmin, tmax]``; a ray stops at its first hit.

Rays run in one ``while_loop`` over a fixed pool of ``pool_size`` lanes that are
refilled from the queue of rays as they finish, so a slow ray holds up only its lane.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import kernels
from .rays import Rays

__all__ = ["Hits", "closest_hit", "any_hit", "DEFAULT_POOL_SIZE"]

DEFAULT_POOL_SIZE = 2048


class Hits(NamedTuple):
    """Closest hits, one entry per ray.

    Attributes:
      t: ``(N,)`` distance along the ray in units of its direction's length; ``inf``
        for a miss.
      prim: ``(N,)`` int32 face index in the input mesh; ``-1`` for a miss.
      u, v: ``(N,)`` barycentrics of the hit, point ``= (1-u-v) v0 + u v1 + v v2``;
        0 for a miss.
    """

    t: jax.Array
    prim: jax.Array
    u: jax.Array
    v: jax.Array

    @property
    def hit(self) -> jax.Array:
        """``(N,)`` bool: the ray hit something."""
        return self.prim >= 0


# --- accumulators ---------------------------------------------------------------------
class ClosestAccumulator:
    """Keeps the nearest hit: ``(t, row)`` per lane, row -1 while nothing was hit."""

    def init(self, lanes):
        return jnp.full(lanes.ox.shape, jnp.inf, lanes.ox.dtype), jnp.full(lanes.ox.shape, -1, jnp.int32)

    def limit(self, state, lanes):
        return jnp.minimum(state[0], lanes.tmax)

    def update(self, state, hit, t, row):
        best_t, best_row = state
        better = hit & (t < best_t)
        return jnp.where(better, t, best_t), jnp.where(better, row, best_row)

    def done(self, state):
        return jnp.zeros(state[0].shape, bool)


class AnyAccumulator:
    """Keeps whether anything was hit; a lane is done at its first hit."""

    def init(self, lanes):
        return jnp.zeros(lanes.ox.shape, bool)

    def limit(self, state, lanes):
        return lanes.tmax

    def update(self, state, hit, t, row):
        return state | hit

    def done(self, state):
        return state


# --- driver -----------------------------------------------------------------------------
def _check(accel: Any, rays: Any, kernel: str, pool_size: int) -> None:
    if not all(hasattr(accel, m) for m in ("traversal_init", "traversal_step", "traversal_active")):
        raise ValueError(
            f"accel must be a jaxcast accelerator (BVH, BruteForce, ...), got {type(accel).__name__}"
        )
    if not isinstance(rays, Rays):
        raise ValueError(
            f"rays must be a jaxcast.Rays, got {type(rays).__name__}; "
            "build one with jc.Rays(origins, directions)"
        )
    kernels.check_kernel(kernel)
    if not isinstance(pool_size, (int, np.integer)) or pool_size < 1:
        raise ValueError(f"pool_size must be a positive integer, got {pool_size!r}")


def _ray_table(accel, rays: Rays) -> jax.Array:
    """``(N, 8)`` rows ``ox oy oz dx dy dz tmin tmax`` in the compute dtype, no gradient."""
    dtype = jnp.result_type(rays.origins.dtype, accel.triangles.coords.dtype)
    cols = [rays.origins, rays.directions, rays.tmin[:, None], rays.tmax[:, None]]
    return jax.lax.stop_gradient(jnp.concatenate([c.astype(dtype) for c in cols], axis=1))


def _lanes_for(table: jax.Array, ids: jax.Array) -> kernels.RayLanes:
    """Lanes for rays ``ids``; ids ``>= N`` get an empty interval (they finish at once)."""
    n = table.shape[0]
    live = ids < n
    row = table.at[jnp.minimum(ids, n - 1).astype(jnp.uint32)].get(mode="promise_in_bounds")
    tmin = jnp.where(live, row[:, 6], 1)
    tmax = jnp.where(live, row[:, 7], 0)
    return kernels.prepare_lanes(row[:, 0:3], row[:, 3:6], tmin, tmax)


def _select(mask: jax.Array, new: Any, old: Any) -> Any:
    def pick(a, b):
        m = mask.reshape(mask.shape + (1,) * (a.ndim - mask.ndim))
        return jnp.where(m, a, b)

    return jax.tree_util.tree_map(pick, new, old)


def _trace(accel, table: jax.Array, acc, kernel: str, pool_size: int):
    """Run accumulator ``acc`` for every ray of ``table`` (see :func:`_ray_table`).

    A fixed pool of lanes is refilled as rays finish ("persistent" traversal, Aila and
    Laine 2009): a lane whose ray is done takes the next ray from the queue, so one
    slow ray does not hold up a whole batch. Refilling costs about one step, so it runs
    only once an eighth of the pool has finished (or the queue is empty). Returns the
    accumulator state with leading axis N.
    """
    accel = jax.lax.stop_gradient(accel)
    n = table.shape[0]
    p = int(min(pool_size, n))
    threshold = max(1, p // 8)
    ids = jnp.arange(p, dtype=jnp.int32)
    lanes = _lanes_for(table, ids)
    state = accel.traversal_init(lanes)
    acc_state = acc.init(lanes)
    out = jax.tree_util.tree_map(lambda x: jnp.zeros((n,) + x.shape[1:], x.dtype), acc_state)

    def refill(carry, finished):
        ids, nxt, lanes, state, acc_state, out = carry
        out = jax.tree_util.tree_map(
            lambda o, x: o.at[jnp.where(finished, ids, n)].set(x, mode="drop"), out, acc_state)
        rank = jnp.cumsum(finished.astype(jnp.int32)) - 1
        ids = jnp.where(finished, jnp.minimum(nxt + rank, n), ids)
        nxt = jnp.minimum(nxt + jnp.sum(finished, dtype=jnp.int32), n)
        new_lanes = _lanes_for(table, ids)
        lanes = _select(finished, new_lanes, lanes)
        state = _select(finished, accel.traversal_init(new_lanes), state)
        acc_state = _select(finished, acc.init(new_lanes), acc_state)
        return ids, nxt, lanes, state, acc_state, out

    def cond(carry):
        return jnp.any(carry[0] < n)

    def body(carry):
        ids, nxt, lanes, state, acc_state, out = carry
        state, acc_state = accel.traversal_step(state, lanes, acc, acc_state, kernel)
        finished = (ids < n) & ~(accel.traversal_active(state) & ~acc.done(acc_state))
        count = jnp.sum(finished, dtype=jnp.int32)
        carry = ids, nxt, lanes, state, acc_state, out
        go = (count >= threshold) | ((nxt >= n) & (count > 0))
        return jax.lax.cond(go, refill, lambda c, f: c, carry, finished)

    carry = (ids, jnp.int32(p), lanes, state, acc_state, out)
    return jax.lax.while_loop(cond, body, carry)[-1]


def _smooth_hit(coords: jax.Array, origins: jax.Array, directions: jax.Array, hit: jax.Array,
                t_found: jax.Array):
    """``t, u, v`` of each ray against its triangle (rows of ``coords``), differentiable.

    Moller-Trumbore's closed form; traversal already decided the hit, so no bounds
    are tested here. Where the triangle is numerically degenerate for the ray
    (determinant 0), ``t`` falls back to traversal's value and ``u = v = 1/3``.
    """
    v0, v1, v2 = coords[:, 0:3], coords[:, 3:6], coords[:, 6:9]
    e1, e2 = v1 - v0, v2 - v0
    p = jnp.cross(directions, e2)
    det = jnp.sum(e1 * p, axis=-1)
    ok = hit & (det != 0)
    inv = 1 / jnp.where(ok, det, 1)
    s = origins - v0
    q = jnp.cross(s, e1)
    u = jnp.sum(s * p, axis=-1) * inv
    v = jnp.sum(directions * q, axis=-1) * inv
    t = jnp.sum(e2 * q, axis=-1) * inv
    third = jnp.asarray(1 / 3, u.dtype)
    t = jnp.where(ok, t, jnp.where(hit, t_found, jnp.inf))
    u = jnp.where(ok, u, jnp.where(hit, third, 0))
    v = jnp.where(ok, v, jnp.where(hit, third, 0))
    return t, u, v


@functools.partial(jax.jit, static_argnames=("kernel", "pool_size"))
def _closest_hit(accel, rays: Rays, kernel: str, pool_size: int) -> Hits:
    table = _ray_table(accel, rays)
    t_found, row = _trace(accel, table, ClosestAccumulator(), kernel, pool_size)
    hit = row >= 0
    safe = jnp.where(hit, row, 0)
    dtype = table.dtype
    coords = accel.triangles.coords.astype(dtype)[safe]
    t, u, v = _smooth_hit(coords, rays.origins.astype(dtype), rays.directions.astype(dtype),
                          hit, t_found)
    prim = jnp.where(hit, accel.triangles.prim[safe], -1)
    return Hits(t=t, prim=prim, u=u, v=v)


@functools.partial(jax.jit, static_argnames=("kernel", "pool_size"))
def _any_hit(accel, rays: Rays, kernel: str, pool_size: int) -> jax.Array:
    return _trace(accel, _ray_table(accel, rays), AnyAccumulator(), kernel, pool_size)


def closest_hit(accel: Any, rays: Rays, kernel: str = "watertight", *,
                pool_size: int = DEFAULT_POOL_SIZE) -> Hits:
    """The nearest hit of each ray in ``[tmin, tmax]``.

    Args:
      accel: an accelerator (:class:`jaxcast.BVH`, :class:`jaxcast.BruteForce`, ...).
      rays: :class:`jaxcast.Rays` with ``N`` rays.
      kernel: ``"watertight"`` (default) or ``"moller"``; see :mod:`jaxcast.kernels`.
      pool_size: lanes traced at once (static); see :func:`_trace`.

    Returns:
      :class:`Hits` with ``(N,)`` fields; a miss has ``t = inf``, ``prim = -1``.

    Differentiable: ``t, u, v`` carry gradients to ray origins and directions and, via
    :meth:`BVH.refit`, to vertex positions. Which triangle is hit is discrete: the
    gradient ignores the change of hit triangle at silhouettes and shared edges. A ray
    that is NaN inside ``jit`` (where it cannot be validated) misses.
    """
    _check(accel, rays, kernel, pool_size)
    return _closest_hit(accel, rays, kernel=kernel, pool_size=int(pool_size))


def any_hit(accel: Any, rays: Rays, kernel: str = "watertight", *,
            pool_size: int = DEFAULT_POOL_SIZE) -> jax.Array:
    """``(N,)`` bool: the ray hits something with ``tmin <= t <= tmax``.

    Each ray stops traversal at its first hit (occlusion, shadow rays). Arguments as in
    :func:`closest_hit`.
    """
    _check(accel, rays, kernel, pool_size)
    return _any_hit(accel, rays, kernel=kernel, pool_size=int(pool_size))
