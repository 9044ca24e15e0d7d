"""What every accelerator provides, and the triangle test they all share.

An accelerator is a pytree of fixed-size arrays built on the host. The queries in
:mod:`jaxcast.query` drive its traversal through three methods, each over a batch of
lanes (one ray per lane):

* ``traversal_init(lanes) -> state``: per-lane traversal state (a pytree of arrays).
* ``traversal_step(state, lanes, acc, acc_state, kernel) -> (state, acc_state)``: one
  loop iteration. Candidate triangles go through :func:`test_triangles`, which runs the
  kernel and hands the hits to the query's accumulator ``acc``.
* ``traversal_active(state) -> (P,) bool``: lanes with work left.
* ``traversal_restart(state, mask, lanes) -> state`` (optional): lanes in ``mask``
  start over with new rays ``lanes`` (the lane pool refills finished lanes). Without
  it the driver selects a fresh ``traversal_init`` state; accelerators that keep big
  per-lane buffers (a stack) define it to reset only their counters.

The accumulator decides what a query keeps (closest hit, any hit, k nearest) and tells
traversal how far a ray still needs to look (``acc.limit``); traversal never needs to
know which query it serves.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import jax
import jax.numpy as jnp

from .. import kernels
from ..geometry import TriangleTable

__all__ = ["Accumulator", "BuildInfo", "test_triangles", "triangle_distance", "gather_rows",
           "select_lanes"]


def select_lanes(mask: jax.Array, new: Any, old: Any) -> Any:
    """Per-lane ``where(mask, new, old)`` over matching pytrees of ``(P, ...)`` arrays."""

    def pick(a, b):
        m = mask.reshape(mask.shape + (1,) * (a.ndim - mask.ndim))
        return jnp.where(m, a, b)

    return jax.tree_util.tree_map(pick, new, old)


class Accumulator(Protocol):
    """What a query keeps per lane while traversal offers it hits."""

    def init(self, lanes: kernels.RayLanes) -> Any: ...

    def limit(self, state: Any, lanes: kernels.RayLanes) -> jax.Array:
        """``(P,)`` farthest ``t`` still of interest (prunes boxes and triangles)."""

    def update(self, state: Any, hit: jax.Array, t: jax.Array, row: jax.Array) -> Any:
        """Offer hits at distance ``t`` on triangle-table rows ``row`` where ``hit``."""

    def done(self, state: Any) -> jax.Array:
        """``(P,)`` lanes whose answer is final (any-hit found something)."""


def gather_rows(table: jax.Array, index: jax.Array) -> jax.Array:
    """``table[index]`` for indices known to be in range (no clamping or wrapping)."""
    return table.at[index.astype(jnp.uint32)].get(mode="promise_in_bounds")


def triangle_distance(table: TriangleTable, lanes: kernels.RayLanes, row: jax.Array,
                      valid: jax.Array, t_limit: jax.Array, kernel: str) -> jax.Array:
    """``t`` of each lane's ray against triangle-table row ``row``; ``inf`` where it
    misses, where ``valid`` is False, or beyond ``t_limit``.

    ``row`` must be in range everywhere (clamp invalid lanes to any real row). One
    ``inf``-coded array (rather than a mask and a distance) leaves the caller a single
    value to store, so XLA computes the kernel once.
    """
    hit, t = kernels.intersect(kernel, lanes, table.coords, row, t_limit)
    return jnp.where(valid & hit, t, jnp.inf)


def test_triangles(table: TriangleTable, lanes: kernels.RayLanes, row: jax.Array,
                   valid: jax.Array, acc: Accumulator, acc_state: Any, kernel: str) -> Any:
    """Test each lane's ray against triangle-table row ``row`` where ``valid``, and offer
    the hits to the accumulator.

    ``row`` must be in range everywhere (clamp invalid lanes to any real row).
    """
    t = triangle_distance(table, lanes, row, valid, acc.limit(acc_state, lanes), kernel)
    return acc.update(acc_state, t < jnp.inf, t, row)


@dataclasses.dataclass(frozen=True)
class BuildInfo:
    """How a build went. Kept as pytree metadata that never affects jit caching
    (all instances compare equal), so rebuilding a mesh reuses compiled programs."""

    seconds: float
    details: tuple = ()

    def __eq__(self, other: object) -> bool:
        return isinstance(other, BuildInfo)

    def __hash__(self) -> int:
        return 0

    def as_dict(self) -> dict:
        return {"build_seconds": self.seconds, **dict(self.details)}


def array_bytes(tree: Any) -> int:
    """Bytes held by the arrays of a pytree."""
    return int(sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(tree)
                   if hasattr(x, "dtype")))
