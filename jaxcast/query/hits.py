"""Query results for rays, and the smooth re-evaluation that makes them differentiable.

Traversal decides *which* triangle a ray hits, with no gradient through the loop;
:func:`smooth_hit` then recomputes ``t, u, v`` from that triangle's vertices with a
closed formula, so ``grad`` flows to ray origins, directions and vertex positions.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["Hits", "smooth_hit", "hit_faces"]


class Hits(NamedTuple):
    """Closest hits, one entry per ray.

    Attributes:
      t: ``(N,)`` distance along the ray in units of its direction's length; ``inf``
        for a miss.
      prim: ``(N,)`` int32 face index in the input mesh (for a structure built from a
        list of meshes: within mesh ``geom``); ``-1`` for a miss.
      u, v: ``(N,)`` barycentrics of the hit, point ``= (1-u-v) v0 + u v1 + v v2``;
        0 for a miss.
      geom: ``(N,)`` int32 index of the hit mesh in the list the structure was built
        from (0 for a single mesh), or of the hit instance for
        :class:`~jaxcast.Instances`; ``-1`` for a miss.
      row: ``(N,)`` int32 row of the triangle table (``accel.triangles``) of the
        structure that found the hit, in that structure's own order; ``-1`` for a
        miss (for :class:`~jaxcast.Instances`, a code of the instance and the row in
        its mesh's table). :func:`hit_faces` reads the hit face's vertices by it; it
        means nothing to another structure.
    """

    t: jax.Array
    prim: jax.Array
    u: jax.Array
    v: jax.Array
    geom: jax.Array
    row: jax.Array

    @property
    def hit(self) -> jax.Array:
        """``(N,)`` bool: the ray hit something."""
        return self.prim >= 0


def hit_faces(accel, hits: Hits) -> jax.Array:
    """``hits.row.shape + (9,)`` coordinates ``v0 v1 v2`` of each hit's input face, read
    by the row traversal found (:meth:`~jaxcast.accel.base.Accelerator.face_coords`),
    differentiable in the vertices through ``refit``; the first row's where a ray
    missed. ``accel`` must be the structure (or its refit) that produced ``hits``."""
    return accel.face_coords(jnp.where(hits.row >= 0, hits.row, 0))


def smooth_hit(coords: jax.Array, origins: jax.Array, directions: jax.Array, hit: jax.Array,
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
