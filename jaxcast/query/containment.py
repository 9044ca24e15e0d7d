"""Inside/outside tests: parity rays from each point, and the side of the nearest
feature where the point is too close to the surface for a ray to tell.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import float_dtype
from ..rays import flat_points, unchecked_rays, unflatten
from .accumulators import coordinate_scale
from .casting import all_hits_of
from .._checks import check_int
from .driver import DEFAULT_POOL_SIZE, check_query
from .proximity import WithNormals, signed_distance_of, with_normals
from .dispatch import dispatch

__all__ = ["contains", "containment", "Containment", "CONTAINS_DIRECTIONS"]

# Directions of the containment rays: fixed (reproducible), far from the axes, the
# diagonals and each other, so a point's three rays rarely meet special geometry at
# once. The first is trimesh's default contains_points direction.
CONTAINS_DIRECTIONS = np.array([
    [0.4395064455, 0.617598629942, 0.652231566745],
    [-0.7212152286, 0.1549738411, 0.6751329877],
    [0.2213548910, -0.8713921517, 0.4379021563],
])

# Points closer to the surface than this many ulps of the coordinate scale are decided
# by the nearest feature's side: a ray's crossing there cannot be told from the
# rounding of its origin (the kernels' ``t`` errors are a few ulps of the coordinates).
NEAR_SURFACE_ULPS = 32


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


def _containment(wrapped: WithNormals, points: jax.Array, max_hits: int, kernel: str,
                 pool_size: int) -> Containment:
    accel, normals = wrapped.accel, wrapped.normals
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
    on_tol = NEAR_SURFACE_ULPS * eps * (coordinate_scale(accel, dtype) + own)
    origins = jnp.tile(points, (r, 1))  # ray j of point i is row j * n + i
    directions = jnp.repeat(dirs, n, axis=0)
    # tmin < 0 so that a point on the surface sees that surface at |t| <= on_tol,
    # whatever the sign its rounding gives t.
    rays = unchecked_rays(origins, directions, tmin=-jnp.tile(on_tol, r))
    hits = all_hits_of(accel, rays, max_hits, kernel, pool_size)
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
    # Within on_tol of the surface the side of the nearest feature decides (the signed
    # distance, exact there), and only points within two ulps of their own coordinates
    # count as on the surface. The point traversal prunes everything beyond on_tol at
    # once, so points away from the surface cost a few steps.
    sd = signed_distance_of(accel, normals, points, on_tol, pool_size)
    near = sd < jnp.inf
    inside = jnp.where(near, sd <= 2 * eps * own, inside)
    undecided = undecided & ~near
    return Containment(inside=inside, undecided=undecided)


_containment_jit = jax.jit(_containment, static_argnames=("max_hits", "kernel", "pool_size"))


def containment(accel: Any, points: Any, *, max_hits: int = 32, kernel: str = "watertight",
                pool_size: int = DEFAULT_POOL_SIZE) -> Containment:
    """:func:`contains` with the points whose vote tied reported as ``undecided``.

    Arguments as in :func:`contains`. Returns :class:`Containment` with ``(N,)`` fields
    (the points' batch shape).
    """
    pool_size = check_query(accel, kernel, pool_size)
    max_hits = check_int("max_hits", max_hits)
    points, shape = flat_points("points", points)
    if points.shape[0] == 0:
        return Containment(jnp.zeros(shape, bool), jnp.zeros(shape, bool))
    if not isinstance(points, jax.core.Tracer):
        points = jnp.asarray(points, jnp.result_type(float_dtype(points), accel.triangles.coords.dtype))
    return unflatten(dispatch(_containment_jit, with_normals(accel), points, max_hits=max_hits,
                              kernel=kernel, pool_size=pool_size), shape)


def contains(accel: Any, points: Any, *, max_hits: int = 32, kernel: str = "watertight",
             pool_size: int = DEFAULT_POOL_SIZE) -> jax.Array:
    """``(N,)`` bool: each of ``points`` ``(N, 3)`` lies inside the closed mesh (any
    batch shape: ``(...)`` for ``(..., 3)``).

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
    (the sign of :func:`jaxcast.signed_distance`), so the two agree there, on every
    accelerator; points within two ulps of their own largest coordinate of the surface
    count as on it and are inside: the solid is closed. A ray that fills all
    ``max_hits`` slots abstains; if all three abstain the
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
