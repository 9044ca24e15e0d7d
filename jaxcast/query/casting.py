"""Ray queries: closest hit, any hit, the k nearest crossings and crossing counts.
Each is an accumulator run through the shared driver
(:func:`jaxcast.query.driver.trace`) against any accelerator.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp

from .._shapes import pad_rows
from ..rays import EMPTY_TMAX, EMPTY_TMIN, flat_rays, unchecked_rays, unflatten
from .accumulators import AnyAccumulator, ClosestAccumulator, KNearestAccumulator, coordinate_scale
from .._checks import check_int
from .driver import (DEFAULT_POOL_SIZE, check_query, check_rays,
                     compute_dtype, ray_table, trace)
from .hits import Hits, smooth_hit
from .dispatch import dispatch

__all__ = ["closest_hit", "any_hit", "all_hits", "count_hits", "all_hits_of"]

def _padded_rays(rays, size: int):
    """``rays`` followed by empty rays (``tmin > tmax``: they miss at once) up to ``size``."""
    return unchecked_rays(pad_rows(rays.origins, size, 0), pad_rows(rays.directions, size, 1),
                          pad_rows(jnp.broadcast_to(rays.tmin, (rays.count,)), size, EMPTY_TMIN),
                          pad_rows(jnp.broadcast_to(rays.tmax, (rays.count,)), size, EMPTY_TMAX))


def _hits_of_rows(accel, rays, t_found, row) -> Hits:
    """:class:`Hits` for the triangle-table rows traversal found (``row = -1``: miss),
    with ``t, u, v`` re-evaluated smoothly. ``row`` is ``(N,)`` or ``(N, k)``."""
    dtype = t_found.dtype
    shape = row.shape
    hit = row >= 0
    safe = jnp.where(hit, row, 0).reshape(-1)
    k = row.size // max(rays.count, 1)
    coords = accel.face_coords(safe).astype(dtype)
    origins = jnp.repeat(rays.origins.astype(dtype), k, axis=0)
    directions = jnp.repeat(rays.directions.astype(dtype), k, axis=0)
    t, u, v = smooth_hit(coords, origins, directions, hit.reshape(-1), t_found.reshape(-1))
    geom, prim = accel.hit_geom_prim(safe)
    geom = jnp.where(hit, geom.reshape(shape), -1)
    prim = jnp.where(hit, prim.reshape(shape), -1)
    return Hits(t=t.reshape(shape), prim=prim, u=u.reshape(shape), v=v.reshape(shape), geom=geom,
                row=jnp.where(hit, row, -1).astype(jnp.int32))


@functools.partial(jax.jit, static_argnames=("kernel", "pool_size"))
def _closest_hit(accel, rays, kernel: str, pool_size: int) -> Hits:
    t_found, row = trace(accel, ray_table(accel, rays), ClosestAccumulator(), kernel, pool_size)
    return _hits_of_rows(accel, rays, t_found, row)


@functools.partial(jax.jit, static_argnames=("kernel", "pool_size"))
def _any_hit(accel, rays, kernel: str, pool_size: int) -> jax.Array:
    return trace(accel, ray_table(accel, rays), AnyAccumulator(), kernel, pool_size)


def all_hits_of(accel, rays, max_hits: int, kernel: str, pool_size: int) -> Hits:
    """:func:`all_hits` inside a jitted program: ``accel`` a traversal view, ``rays``
    checked, the static arguments validated."""
    table = ray_table(accel, rays)
    acc = KNearestAccumulator(max_hits, accel.hit_rows, coordinate_scale(accel, table.dtype))
    state = trace(accel, table, acc, kernel, pool_size)
    hits = _hits_of_rows(accel, rays, state["t"], state["row"])
    # The smooth re-evaluation may swap neighbours closer than rounding: sort again.
    order = jnp.argsort(jax.lax.stop_gradient(hits.t), axis=-1, stable=True)
    return Hits(*(jnp.take_along_axis(x, order, axis=-1) for x in hits))


_all_hits = jax.jit(all_hits_of, static_argnames=("max_hits", "kernel", "pool_size"))


def _empty_hits(dtype, shape: tuple) -> Hits:
    return Hits(t=jnp.full(shape, jnp.inf, dtype), prim=jnp.full(shape, -1, jnp.int32),
                u=jnp.zeros(shape, dtype), v=jnp.zeros(shape, dtype),
                geom=jnp.full(shape, -1, jnp.int32), row=jnp.full(shape, -1, jnp.int32))


def closest_hit(accel: Any, rays: Any, kernel: str = "watertight", *,
                pool_size: int = DEFAULT_POOL_SIZE) -> Hits:
    """The nearest hit of each ray in ``[tmin, tmax]``.

    Args:
      accel: an accelerator (:class:`jaxcast.BVH`, :class:`jaxcast.BruteForce`, ...).
      rays: :class:`jaxcast.Rays` with ``N`` rays (``N = 0`` gives empty fields), or
        any batch shape ``(...)``.
      kernel: ``"watertight"`` (default) or ``"moller"``; see :mod:`jaxcast.kernels`.
      pool_size: lanes traced at once (static); see :func:`jaxcast.query.driver.trace`.

    Returns:
      :class:`Hits` with ``(N,)`` fields (the rays' batch shape); a miss has ``t = inf``,
      ``prim = -1``.

    Differentiable: ``t, u, v`` carry gradients to ray origins and directions and, via
    ``refit``, to vertex positions. Which triangle is hit is discrete: the gradient
    ignores the change of hit triangle at silhouettes and shared edges. A ray that is
    NaN inside ``jit`` (where it cannot be validated) misses.
    """
    rays, shape = flat_rays(check_rays(rays))
    pool_size = check_query(accel, kernel, pool_size)
    if rays.count == 0:
        return unflatten(_empty_hits(compute_dtype(accel, rays), (0,)), shape)
    return unflatten(dispatch(_closest_hit, accel, rays, pad=_padded_rays, kernel=kernel,
                              pool_size=pool_size), shape)


def any_hit(accel: Any, rays: Any, kernel: str = "watertight", *,
            pool_size: int = DEFAULT_POOL_SIZE) -> jax.Array:
    """``(N,)`` bool (the rays' batch shape): the ray hits something with ``tmin <= t <= tmax``.

    Each ray stops traversal at its first hit (occlusion, shadow rays). Arguments as in
    :func:`closest_hit`.
    """
    rays, shape = flat_rays(check_rays(rays))
    pool_size = check_query(accel, kernel, pool_size)
    if rays.count == 0:
        return jnp.zeros(shape, bool)
    return unflatten(dispatch(_any_hit, accel, rays, pad=_padded_rays, kernel=kernel,
                              pool_size=pool_size), shape)


def all_hits(accel: Any, rays: Any, max_hits: int = 8, kernel: str = "watertight", *,
             pool_size: int = DEFAULT_POOL_SIZE) -> Hits:
    """The ``max_hits`` nearest surface crossings of each ray in ``[tmin, tmax]``.

    Args:
      accel: an accelerator (:class:`jaxcast.BVH`, :class:`jaxcast.BruteForce`, ...).
      rays: :class:`jaxcast.Rays` with ``N`` rays (or any batch shape ``(...)``).
      max_hits: slots per ray (static; the state and output grow with it).
      kernel: ``"watertight"`` (default) or ``"moller"``.
      pool_size: lanes traced at once (static).

    Returns:
      :class:`Hits` with ``(N, max_hits)`` fields (``(..., max_hits)``), nearest first; unused slots hold
      ``t = inf, prim = -1, u = v = 0``. ``hits.hit.sum(-1)`` counts crossings (see
      :func:`count_hits`); a ray with all slots used may have more beyond the last.

    Each crossing is reported once: where a ray passes through a shared edge or vertex,
    the faces there that face the same way along the ray and agree on ``t`` within a
    tolerance relative to the coordinate scale are one crossing, reported as the face
    with the smallest index (the rule is spelled out in
    :class:`~jaxcast.query.accumulators.KNearestAccumulator`). Faces facing opposite
    ways are never merged, so a ray grazing a silhouette edge or a corner yields an
    entry and an exit at the same ``t``, and two bodies touching face to face keep both
    walls. Limitation: two distinct same-facing sheets closer than the tolerance (about
    ``32 eps`` times the coordinate scale) count once; where the neighbours of an edge
    are nearly parallel to the ray their ``t`` may differ by more than the tolerance and
    the crossing may then appear twice.

    Differentiable like :func:`closest_hit` (per slot). A NaN ray inside ``jit`` has no
    hits.
    """
    rays, shape = flat_rays(check_rays(rays))
    pool_size = check_query(accel, kernel, pool_size)
    max_hits = check_int("max_hits", max_hits)
    if rays.count == 0:
        return unflatten(_empty_hits(compute_dtype(accel, rays), (0, max_hits)), shape)
    return unflatten(dispatch(_all_hits, accel, rays, pad=_padded_rays, max_hits=max_hits,
                              kernel=kernel, pool_size=pool_size), shape)


def count_hits(accel: Any, rays: Any, max_hits: int = 32, kernel: str = "watertight", *,
               pool_size: int = DEFAULT_POOL_SIZE) -> jax.Array:
    """``(N,)`` int32 (the rays' batch shape): distinct surface crossings per ray in ``[tmin, tmax]``, counted
    as in :func:`all_hits` and saturating at ``max_hits`` (a count equal to
    ``max_hits`` means "at least that many")."""
    return jnp.sum(all_hits(accel, rays, max_hits, kernel, pool_size=pool_size).hit, axis=-1,
                   dtype=jnp.int32)
