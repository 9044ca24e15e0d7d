"""Accumulators: what a query keeps per lane while traversal offers it hits.

Each implements :class:`Accumulator`. Traversal never knows which
query it serves; the accumulator tells it how far a ray still needs to look
(:meth:`limit`) and when a lane's answer is final (:meth:`done`).
"""

from __future__ import annotations

from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from .. import kernels
from ..geometry import face_normal

__all__ = ["Accumulator", "ClosestAccumulator", "AnyAccumulator", "KNearestAccumulator",
           "NearestPointAccumulator", "DEDUP_ULPS", "coordinate_scale"]

# Two hits on one ray count as one crossing when they face the same way and their
# distances differ by at most DEDUP_ULPS units of roundoff of the ray's coordinate
# scale (see KNearestAccumulator). 32 ulps is far above the few ulps the watertight
# kernel's t differs by between the two faces of an edge, and far below any feature.
DEDUP_ULPS = 32


class Accumulator(Protocol):
    """What a query keeps per lane while traversal offers it hits."""

    def init(self, lanes: kernels.RayLanes) -> Any: ...

    def limit(self, state: Any, lanes: kernels.RayLanes) -> jax.Array:
        """``(P,)`` farthest ``t`` still of interest (prunes boxes and triangles)."""

    def update(self, state: Any, hit: jax.Array, t: jax.Array, row: jax.Array) -> Any:
        """Offer hits at distance ``t`` on triangle-table rows ``row`` where ``hit``."""

    def done(self, state: Any) -> jax.Array:
        """``(P,)`` lanes whose answer is final (any-hit found something)."""


def coordinate_scale(accel, dtype) -> jax.Array:
    """Largest coordinate magnitude of the mesh: rounding in the kernels is relative to it."""
    return accel.coordinate_extent().astype(dtype)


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


class KNearestAccumulator:
    """Keeps the ``k`` nearest distinct crossings per lane, sorted by ``t``.

    State per lane: ``t, row, prim, facing`` of shape ``(P, k)`` (unused slots: ``t =
    inf``, ``row = prim = -1``) plus the ray's direction and its tolerance ``slack``.
    Once ``k`` slots are full, :meth:`limit` is the ``k``-th distance, so traversal prunes
    everything farther.

    Deduplication (the rule ``all_hits`` documents): a ray through a shared edge or
    vertex may be reported by every face there, at distances equal up to rounding. A
    new hit is the same crossing as a kept one when both faces *face the same way* along
    the ray (sign of ``normal . direction``) and ``|t - t_kept| <= DEDUP_ULPS * eps *
    slack``, ``slack = (max|origin| + max|mesh coordinate|) / max|direction|`` (the
    scale the kernel's rounding is relative to, so the rule is scale-free). Of such a
    group the face with the smallest input index is kept, whichever order traversal met
    them in. Faces of opposite facing are never merged: a ray grazing a silhouette edge
    keeps its entry and exit (an even count, as parity needs), and two bodies touching
    face to face keep both walls.
    """

    def __init__(self, k: int, triangles, scale: jax.Array):
        self.k = int(k)
        self.triangles = triangles
        self.scale = scale

    def init(self, lanes):
        shape = lanes.ox.shape + (self.k,)
        dtype = lanes.ox.dtype
        origin = jnp.maximum(jnp.maximum(jnp.abs(lanes.ox), jnp.abs(lanes.oy)), jnp.abs(lanes.oz))
        length = jnp.maximum(jnp.maximum(jnp.abs(lanes.dx), jnp.abs(lanes.dy)), jnp.abs(lanes.dz))
        eps = float(np.finfo(dtype).eps)
        slack = DEDUP_ULPS * eps * (origin + self.scale.astype(dtype)) / length
        return dict(t=jnp.full(shape, jnp.inf, dtype), row=jnp.full(shape, -1, jnp.int32),
                    prim=jnp.full(shape, -1, jnp.int32), facing=jnp.zeros(shape, jnp.int8),
                    dx=lanes.dx, dy=lanes.dy, dz=lanes.dz, slack=slack)

    def limit(self, state, lanes):
        return jnp.minimum(state["t"][..., -1], lanes.tmax)

    def update(self, state, hit, t, row):
        k = self.k
        n = face_normal(*(c.astype(t.dtype) for c in self.triangles.corners(row)))
        facing = jnp.sign(n[..., 0] * state["dx"] + n[..., 1] * state["dy"]
                          + n[..., 2] * state["dz"]).astype(jnp.int8)
        prim = self.triangles.row_prim(row)

        st, srow, sprim, sface = state["t"], state["row"], state["prim"], state["facing"]
        t_ = t[..., None]
        same = ((jnp.abs(st - t_) <= state["slack"][..., None]) & (sface == facing[..., None])
                & (srow >= 0))
        dup = jnp.any(same, axis=-1)
        # A duplicate from a lower-indexed face takes over its group's slot (keeping
        # that slot's t, so the order stays sorted).
        first = jnp.argmax(same, axis=-1)
        slot = jnp.arange(k)
        take = (hit & dup)[..., None] & (slot == first[..., None]) & (prim[..., None] < sprim)
        srow = jnp.where(take, row[..., None], srow)
        sprim = jnp.where(take, prim[..., None], sprim)
        # Otherwise insert in order of (t, prim); the last slot falls off when full.
        before = (st < t_) | ((st == t_) & (sprim < prim[..., None]))
        pos = jnp.sum(before, axis=-1)
        insert = hit & ~dup & (pos < k)
        pos_ = pos[..., None]

        def shifted(old, new):
            prev = jnp.concatenate([old[..., :1], old[..., :-1]], axis=-1)
            out = jnp.where(slot < pos_, old, jnp.where(slot == pos_, new[..., None], prev))
            return jnp.where(insert[..., None], out, old)

        return dict(state, t=shifted(st, t), row=shifted(srow, row), prim=shifted(sprim, prim),
                    facing=shifted(sface, facing))

    def done(self, state):
        return jnp.zeros(state["t"].shape[:-1], bool)


class NearestPointAccumulator(ClosestAccumulator):
    """Keeps the nearest triangle to a point: ``(d2, row)`` per lane (squared distance,
    row -1 while nothing within the lane's ``max_d2`` was found), updated as
    :class:`ClosestAccumulator` keeps the nearest hit. The limit, the best squared
    distance so far, is what prunes boxes."""

    def init(self, lanes):
        return jnp.full(lanes.px.shape, jnp.inf, lanes.px.dtype), jnp.full(lanes.px.shape, -1, jnp.int32)

    def limit(self, state, lanes):
        return jnp.minimum(state[0], lanes.max_d2)
