"""Ray queries: closest hit, any hit, the k nearest crossings, crossing counts, and
inside/outside tests by parity rays. Each is an accumulator run through the shared
driver (:func:`jaxcast.query.driver.trace`) against any accelerator.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._shapes import pad_rows
from ..geometry import float_dtype
from ..rays import EMPTY_TMAX, EMPTY_TMIN, as_points, unchecked_rays
from .accumulators import (DEDUP_ULPS, AnyAccumulator, ClosestAccumulator,
                           KNearestAccumulator, coordinate_scale)
from .driver import (DEFAULT_POOL_SIZE, check_positive_int, check_query, check_rays,
                     compute_dtype, ray_table, trace)
from .hits import Hits, smooth_hit
from .sharding import dispatch

__all__ = ["closest_hit", "any_hit", "all_hits", "count_hits", "contains", "containment",
           "Containment", "CONTAINS_DIRECTIONS"]

# Directions of the containment rays: fixed (reproducible), far from the axes, the
# diagonals and each other, so a point's three rays rarely meet special geometry at
# once. The first is trimesh's default contains_points direction.
CONTAINS_DIRECTIONS = np.array([
    [0.4395064455, 0.617598629942, 0.652231566745],
    [-0.7212152286, 0.1549738411, 0.6751329877],
    [0.2213548910, -0.8713921517, 0.4379021563],
])


def _padded_rays(rays, size: int):
    """``rays`` followed by empty rays (``tmin > tmax``: they miss at once) up to ``size``."""
    return unchecked_rays(pad_rows(rays.origins, size, 0), pad_rows(rays.directions, size, 1),
                          pad_rows(jnp.broadcast_to(rays.tmin, (rays.count,)), size, EMPTY_TMIN),
                          pad_rows(jnp.broadcast_to(rays.tmax, (rays.count,)), size, EMPTY_TMAX))


def _hits_of_rows(accel, rays, t_found, row, prim_of_row=None) -> Hits:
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
    prim = accel.triangles.prim[safe].reshape(shape) if prim_of_row is None else prim_of_row
    geom, prim = accel.triangles.split_prim(jnp.where(hit, prim, -1))
    return Hits(t=t.reshape(shape), prim=prim, u=u.reshape(shape), v=v.reshape(shape), geom=geom)


@functools.partial(jax.jit, static_argnames=("kernel", "pool_size"))
def _closest_hit(accel, rays, kernel: str, pool_size: int) -> Hits:
    t_found, row = trace(accel, ray_table(accel, rays), ClosestAccumulator(), kernel, pool_size)
    return _hits_of_rows(accel, rays, t_found, row)


@functools.partial(jax.jit, static_argnames=("kernel", "pool_size"))
def _any_hit(accel, rays, kernel: str, pool_size: int) -> jax.Array:
    return trace(accel, ray_table(accel, rays), AnyAccumulator(), kernel, pool_size)


def _all_hits_impl(accel, rays, max_hits: int, kernel: str, pool_size: int) -> Hits:
    table = ray_table(accel, rays)
    acc = KNearestAccumulator(max_hits, accel.triangles, coordinate_scale(accel, table.dtype))
    state = trace(accel, table, acc, kernel, pool_size)
    hits = _hits_of_rows(accel, rays, state["t"], state["row"], prim_of_row=state["prim"])
    # The smooth re-evaluation may swap neighbours closer than rounding: sort again.
    order = jnp.argsort(jax.lax.stop_gradient(hits.t), axis=-1, stable=True)
    return Hits(*(jnp.take_along_axis(x, order, axis=-1) for x in hits))


_all_hits = jax.jit(_all_hits_impl, static_argnames=("max_hits", "kernel", "pool_size"))


def _empty_hits(dtype, shape: tuple) -> Hits:
    return Hits(t=jnp.full(shape, jnp.inf, dtype), prim=jnp.full(shape, -1, jnp.int32),
                u=jnp.zeros(shape, dtype), v=jnp.zeros(shape, dtype),
                geom=jnp.full(shape, -1, jnp.int32))


def closest_hit(accel: Any, rays: Any, kernel: str = "watertight", *,
                pool_size: int = DEFAULT_POOL_SIZE) -> Hits:
    """The nearest hit of each ray in ``[tmin, tmax]``.

    Args:
      accel: an accelerator (:class:`jaxcast.BVH`, :class:`jaxcast.BruteForce`, ...).
      rays: :class:`jaxcast.Rays` with ``N`` rays (``N = 0`` gives empty fields).
      kernel: ``"watertight"`` (default) or ``"moller"``; see :mod:`jaxcast.kernels`.
      pool_size: lanes traced at once (static); see :func:`jaxcast.query.driver.trace`.

    Returns:
      :class:`Hits` with ``(N,)`` fields; a miss has ``t = inf``, ``prim = -1``.

    Differentiable: ``t, u, v`` carry gradients to ray origins and directions and, via
    ``refit``, to vertex positions. Which triangle is hit is discrete: the gradient
    ignores the change of hit triangle at silhouettes and shared edges. A ray that is
    NaN inside ``jit`` (where it cannot be validated) misses.
    """
    pool_size = check_query(accel, kernel, pool_size)
    rays = check_rays(rays)
    if rays.count == 0:
        return _empty_hits(compute_dtype(accel, rays), (0,))
    return dispatch(_closest_hit, accel, rays, pad=_padded_rays, kernel=kernel,
                    pool_size=pool_size)


def any_hit(accel: Any, rays: Any, kernel: str = "watertight", *,
            pool_size: int = DEFAULT_POOL_SIZE) -> jax.Array:
    """``(N,)`` bool: the ray hits something with ``tmin <= t <= tmax``.

    Each ray stops traversal at its first hit (occlusion, shadow rays). Arguments as in
    :func:`closest_hit`.
    """
    pool_size = check_query(accel, kernel, pool_size)
    rays = check_rays(rays)
    if rays.count == 0:
        return jnp.zeros((0,), bool)
    return dispatch(_any_hit, accel, rays, pad=_padded_rays, kernel=kernel,
                    pool_size=pool_size)


def all_hits(accel: Any, rays: Any, max_hits: int = 8, kernel: str = "watertight", *,
             pool_size: int = DEFAULT_POOL_SIZE) -> Hits:
    """The ``max_hits`` nearest surface crossings of each ray in ``[tmin, tmax]``.

    Args:
      accel: an accelerator (:class:`jaxcast.BVH`, :class:`jaxcast.BruteForce`, ...).
      rays: :class:`jaxcast.Rays` with ``N`` rays.
      max_hits: slots per ray (static; the state and output grow with it).
      kernel: ``"watertight"`` (default) or ``"moller"``.
      pool_size: lanes traced at once (static).

    Returns:
      :class:`Hits` with ``(N, max_hits)`` fields, nearest first; unused slots hold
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
    pool_size = check_query(accel, kernel, pool_size)
    rays = check_rays(rays)
    max_hits = check_positive_int("max_hits", max_hits)
    if rays.count == 0:
        return _empty_hits(compute_dtype(accel, rays), (0, max_hits))
    return dispatch(_all_hits, accel, rays, pad=_padded_rays, max_hits=max_hits, kernel=kernel,
                    pool_size=pool_size)


def count_hits(accel: Any, rays: Any, max_hits: int = 32, kernel: str = "watertight", *,
               pool_size: int = DEFAULT_POOL_SIZE) -> jax.Array:
    """``(N,)`` int32: distinct surface crossings per ray in ``[tmin, tmax]``, counted
    as in :func:`all_hits` and saturating at ``max_hits`` (a count equal to
    ``max_hits`` means "at least that many")."""
    return jnp.sum(all_hits(accel, rays, max_hits, kernel, pool_size=pool_size).hit, axis=-1,
                   dtype=jnp.int32)


class Containment(NamedTuple):
    """What :func:`containment` finds for each point.

    Attributes:
      inside: ``(N,)`` bool, as :func:`contains` answers.
      undecided: ``(N,)`` bool: the rays' votes tied (or all three abstained), so
        ``inside`` is a default (outside), not a decision; re-test such points another
        way (the trimesh engine casts more rays).
    """

    inside: jax.Array
    undecided: jax.Array


def _containment(accel, points: jax.Array, max_hits: int, kernel: str, pool_size: int):
    from . import proximity

    normals = None
    if isinstance(accel, proximity._WithNormals):
        accel, normals = accel.accel, accel.normals
    dtype = jnp.result_type(points.dtype, accel.triangles.coords.dtype)
    points = jax.lax.stop_gradient(points).astype(dtype)
    n = points.shape[0]
    r = CONTAINS_DIRECTIONS.shape[0]
    dirs = jnp.asarray(CONTAINS_DIRECTIONS / np.linalg.norm(CONTAINS_DIRECTIONS, axis=1,
                                                            keepdims=True), dtype)
    eps = float(np.finfo(dtype).eps)
    # Rounding in the kernels is relative to the mesh's and this point's coordinates
    # (a per-point scale: one far point must not widen every other point's tolerance).
    own = jnp.max(jnp.abs(points), axis=1)
    on_tol = DEDUP_ULPS * eps * (coordinate_scale(accel, dtype) + own)
    origins = jnp.tile(points, (r, 1))  # ray j of point i is row j * n + i
    directions = jnp.repeat(dirs, n, axis=0)
    # tmin < 0 so that a point on the surface sees that surface at |t| <= on_tol,
    # whatever the sign its rounding gives t.
    rays = unchecked_rays(origins, directions, tmin=-jnp.tile(on_tol, r))
    hits = _all_hits_impl(accel, rays, max_hits, kernel, pool_size)
    t = hits.t.reshape(r, n, max_hits)
    found = hits.hit.reshape(r, n, max_hits)
    tol = on_tol[None, :, None]
    on_surface = jnp.any(found & (jnp.abs(t) <= tol), axis=(0, 2))
    crossings = jnp.sum(found & (t > tol), axis=-1)
    saturated = jnp.sum(found, axis=-1) >= max_hits
    odd = (crossings % 2 == 1) & ~saturated
    even = (crossings % 2 == 0) & ~saturated
    votes_in, votes_out = jnp.sum(odd, axis=0), jnp.sum(even, axis=0)
    inside = on_surface | (votes_in > votes_out)
    undecided = ~on_surface & (votes_in == votes_out)
    if normals is not None:
        # Within on_tol of the surface a ray's crossing there cannot be told from its
        # origin's rounding: the side of the nearest feature decides instead (the
        # signed distance, exact there), and only points within two ulps of their own
        # coordinates count as on the surface. The point traversal prunes everything
        # beyond on_tol at once, so points away from the surface cost a few steps.
        sd = proximity.signed_distance_of(accel, normals, points, on_tol, pool_size)
        near = sd < jnp.inf
        inside = jnp.where(near, sd <= 2 * eps * own, inside)
        undecided = undecided & ~near
    return Containment(inside=inside, undecided=undecided)


_containment_jit = jax.jit(_containment, static_argnames=("max_hits", "kernel", "pool_size"))


def containment(accel: Any, points: Any, *, max_hits: int = 32, kernel: str = "watertight",
                pool_size: int = DEFAULT_POOL_SIZE) -> Containment:
    """:func:`contains` with the points whose vote tied reported as ``undecided``.

    Arguments as in :func:`contains`. Returns :class:`Containment` with ``(N,)`` fields.
    """
    pool_size = check_query(accel, kernel, pool_size)
    max_hits = check_positive_int("max_hits", max_hits)
    points = as_points("points", points)
    if points.shape[0] == 0:
        return Containment(jnp.zeros((0,), bool), jnp.zeros((0,), bool))
    if not isinstance(points, jax.core.Tracer):
        points = jnp.asarray(points, jnp.result_type(float_dtype(points), accel.triangles.coords.dtype))
    from . import proximity

    if proximity.supports_points(accel):
        accel = proximity.with_normals(accel)
    return dispatch(_containment_jit, accel, points, max_hits=max_hits, kernel=kernel,
                    pool_size=pool_size)


def contains(accel: Any, points: Any, *, max_hits: int = 32, kernel: str = "watertight",
             pool_size: int = DEFAULT_POOL_SIZE) -> jax.Array:
    """``(N,)`` bool: each of ``points`` ``(N, 3)`` lies inside the closed mesh.

    Method: from each point, three rays in fixed, well-separated directions
    (:data:`CONTAINS_DIRECTIONS`) count their distinct crossings with
    :func:`all_hits` (an edge or vertex crossed counts once; a grazed silhouette edge
    counts twice). Each ray votes inside on an odd count; the majority decides. One
    ray through special geometry, or meeting a defect such as a small hole, is outvoted.
    A cavity (an inner shell, e.g. from a boolean difference) is outside: its walls
    add two crossings.

    Points within ``32 eps`` times the coordinate scale (largest ``|coordinate|`` of
    the mesh plus that of the point) of the surface, where a ray cannot tell a crossing
    from its origin's rounding, are decided by the side of the nearest feature instead
    (the sign of :func:`jaxcast.signed_distance`, on accelerators with a point
    traversal: BVH, brute force), so the two agree there; points within two ulps of
    their own largest coordinate of the surface count as on it and are inside: the
    solid is closed. On the other accelerators such points are inside. A ray that fills all ``max_hits`` slots abstains; if all three abstain the
    point is reported outside — raise ``max_hits`` for meshes with more than ~30 layers
    (the trimesh engine does so automatically). Meshes that are not closed give
    unspecified answers near their holes. :func:`containment` also reports which points
    were undecided.

    ``points`` outside ``jit`` must be finite ``(N, 3)`` (``ValueError`` naming
    ``points`` otherwise); inside ``jit`` a NaN point is outside. Not differentiable
    (the answer is discrete).
    """
    return containment(accel, points, max_hits=max_hits, kernel=kernel,
                       pool_size=pool_size).inside
