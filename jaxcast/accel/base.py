"""The contract every accelerator fulfils, and the triangle test they all share.

An accelerator is a pytree of fixed-size arrays built on the host. It subclasses
:class:`Accelerator` and is a :func:`~jaxcast._pytree.pytree_dataclass`; the queries in
:mod:`jaxcast.query` drive its traversal through the ``traversal_*`` methods, each over
a batch of lanes (one ray per lane), and never need to know which structure they run
on. What differs between queries is the accumulator (:class:`Accumulator`): what a
lane keeps, and how far it still needs to look.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from .. import kernels
from .._pytree import pytree_dataclass, replace
from ..geometry import Mesh, TriangleTable, as_one_mesh

__all__ = ["Accelerator", "is_accelerator", "Accumulator", "BuildInfo", "test_triangles",
           "triangle_distance", "gather_rows", "select_lanes", "array_bytes", "check_int",
           "check_choice", "check_build_mesh", "check_refit_vertices", "accepts_meshes",
           "PointTraversal", "point_triangle_distance2", "POINT_ACCELERATORS"]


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


class Accelerator:
    """Base class of every acceleration structure.

    Required (each structure defines them):

    * ``triangles``: a :class:`~jaxcast.geometry.TriangleTable`, the triangles in the
      structure's own row order with their input face indices.
    * ``build(mesh, ...)`` (classmethod): build on the host from a :class:`~jaxcast.Mesh`
      or a list of them (decorated with :func:`accepts_meshes`).
    * ``traversal_init(lanes) -> state``: per-lane traversal state (a pytree of
      ``(P, ...)`` arrays) for the rays of ``lanes``.
    * ``traversal_step(state, lanes, acc, acc_state, kernel) -> (state, acc_state)``:
      one loop iteration. Candidate triangles go through :func:`test_triangles`, which
      runs the kernel and hands the hits to the query's accumulator ``acc``.
    * ``traversal_active(state) -> (P,) bool``: lanes with work left.

    Defaulted here (override where the structure knows better):

    * :meth:`traversal_restart`: lanes in ``mask`` start over with new rays.
    * :meth:`traversal_view`: the arrays the jitted queries receive.
    * :meth:`refit`, :attr:`nbytes`, :attr:`stats`.
    """

    triangles: TriangleTable

    def traversal_init(self, lanes: kernels.RayLanes) -> Any:
        raise NotImplementedError

    def traversal_step(self, state: Any, lanes: kernels.RayLanes, acc: "Accumulator",
                       acc_state: Any, kernel: str) -> tuple[Any, Any]:
        raise NotImplementedError

    def traversal_active(self, state: Any) -> jax.Array:
        raise NotImplementedError

    def traversal_restart(self, state: Any, mask: jax.Array, lanes: kernels.RayLanes) -> Any:
        """Lanes ``mask`` start over with the rays of ``lanes``; the others keep
        ``state``. By default a fresh :meth:`traversal_init` state is selected into
        them; structures that keep big per-lane buffers (a stack) reset only counters."""
        return select_lanes(mask, self.traversal_init(lanes), state)

    def traversal_view(self) -> "Accelerator":
        """What the jitted queries receive. By default the accelerator itself; a
        structure may pad its arrays to size buckets (so meshes of similar size share
        compiled programs) and drop what traversal does not read."""
        return self

    def face_coords(self, rows: jax.Array) -> jax.Array:
        """``rows.shape + (9,)`` coordinates of the input face that triangle-table rows
        ``rows`` belong to, from which hits are re-evaluated: the rows themselves, except
        where a structure splits faces into pieces (the BSP's fragments)."""
        return self.triangles.coords[rows]

    def refit(self, vertices: Any) -> "Accelerator":
        """The same structure over moved vertices ``(V, 3)``; jittable, differentiable."""
        raise NotImplementedError(f"{type(self).__name__} cannot be refit; build it again")

    def point_traversal(self) -> "PointTraversal":
        """The traversal of point queries (closest point), over the same arrays: a
        :class:`PointTraversal`. Structures that support it define
        ``point_traversal_init/step/active/restart`` (same contract as the ray methods,
        over :class:`~jaxcast.kernels.PointLanes`)."""
        if not hasattr(self, "point_traversal_step"):
            raise ValueError(
                f"point queries support {', '.join(POINT_ACCELERATORS)}; "
                f"got {type(self).__name__}: build a jc.BVH for them")
        return PointTraversal(self)

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays traversal reads."""
        return array_bytes(self.traversal_view())

    @property
    def stats(self) -> dict:
        """Build time (s), memory (bytes) and shape of the structure."""
        return {**self.info.as_dict(), "nbytes": self.nbytes}


# --- checks of build and refit arguments, shared by every structure --------------------
def check_int(name: str, value: Any, lo: int, hi: int | None = None) -> int:
    """``value`` as an ``int`` in ``[lo, hi]`` (``hi=None``: no upper bound), else
    ``ValueError`` naming ``name`` and the range. ``bool`` is not an integer here."""
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if not ok or value < lo or (hi is not None and value > hi):
        allowed = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ValueError(f"{name} must be an integer {allowed}, got {value!r}")
    return int(value)


def check_choice(name: str, value: Any, choices: tuple) -> Any:
    """``value`` if it is one of ``choices``, else ``ValueError`` naming ``name``."""
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")
    return value


def check_build_mesh(mesh: Any) -> Mesh:
    """A :class:`~jaxcast.Mesh` with concrete vertices, as host builds need."""
    if not isinstance(mesh, Mesh):
        raise ValueError(f"mesh must be a jaxcast.Mesh, got {type(mesh).__name__}; "
                         "wrap arrays with jc.Mesh(vertices, faces)")
    if isinstance(mesh.vertices, jax.core.Tracer):
        raise ValueError("mesh.vertices must be concrete to build; inside jit, use refit")
    return mesh


def check_refit_vertices(vertices: Any, num_vertices: int) -> Any:
    """``vertices`` of shape ``(num_vertices, 3)``, finite where concrete."""
    if not hasattr(vertices, "shape"):
        vertices = np.asarray(vertices)
    if tuple(vertices.shape) != (num_vertices, 3):
        raise ValueError(f"vertices must have shape ({num_vertices}, 3) like the built mesh, "
                         f"got {tuple(vertices.shape)}")
    if not isinstance(vertices, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(vertices))):
        raise ValueError("vertices must be finite")
    return vertices


def is_accelerator(x: Any) -> bool:
    """``x`` is a jaxcast acceleration structure."""
    return isinstance(x, Accelerator)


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


def accepts_meshes(build):
    """Let an accelerator's ``build(cls, mesh, ...)`` take a list of meshes as well.

    Put it under ``@classmethod``. The list is concatenated by
    :func:`jaxcast.geometry.as_one_mesh` (``ValueError`` naming ``mesh`` and the bad
    index for an entry that is not a :class:`~jaxcast.Mesh`), ``build`` runs unchanged
    over the concatenation, and the face offsets of the meshes are recorded in
    ``triangles.geom_offsets``, from which the queries report ``Hits.geom`` and the face
    index within that mesh. ``refit`` then takes the concatenated vertices ``(V, 3)``
    (``jnp.concatenate`` of the meshes' vertices, in list order).
    """

    @functools.wraps(build)
    def build_from_meshes(cls, mesh, *args, **kwargs):
        one, offsets = as_one_mesh(mesh, "mesh")
        accel = build(cls, one, *args, **kwargs)
        table = replace(accel.triangles, geom_offsets=jnp.asarray(offsets, jnp.int32))
        return replace(accel, triangles=table)

    build_from_meshes.__doc__ = (build.__doc__ or "").rstrip() + (
        "\n\n        ``mesh`` may also be a list of meshes: hits then report ``geom``, the"
        "\n        mesh's index in the list, and ``prim``, the face index within it"
        "\n        (see :func:`jaxcast.accel.base.accepts_meshes`).\n")
    return build_from_meshes


#: Accelerators with a point traversal (closest point, distance, signed distance).
POINT_ACCELERATORS = ("BVH", "BruteForce")


@pytree_dataclass
class PointTraversal:
    """An accelerator's point traversal behind the four ``traversal_*`` methods the
    driver (:func:`jaxcast.query.driver.trace`) calls, so point queries run through the
    same lane pool as rays."""

    accel: Any

    @property
    def triangles(self) -> TriangleTable:
        return self.accel.triangles

    def traversal_init(self, lanes):
        return self.accel.point_traversal_init(lanes)

    def traversal_step(self, state, lanes, acc, acc_state, kernel):
        return self.accel.point_traversal_step(state, lanes, acc, acc_state)

    def traversal_active(self, state):
        return self.accel.point_traversal_active(state)

    def traversal_restart(self, state, mask, lanes):
        return self.accel.point_traversal_restart(state, mask, lanes)


def point_triangle_distance2(table: TriangleTable, lanes: kernels.PointLanes, row: jax.Array,
                             valid: jax.Array, limit: jax.Array) -> jax.Array:
    """Squared distance from each lane's point to triangle-table row ``row``; ``inf``
    where ``valid`` is False or beyond ``limit`` (one ``inf``-coded value, as
    :func:`triangle_distance`). ``row`` must be in range everywhere."""
    d2 = kernels.closest_point_on_triangle(lanes, table.coords, row)[0]
    return jnp.where(valid & (d2 <= limit), d2, jnp.inf)
