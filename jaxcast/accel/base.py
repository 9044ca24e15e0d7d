"""The contract every accelerator fulfils, and the triangle test they all share.

An accelerator is a pytree of fixed-size arrays built on the host. It subclasses
:class:`Accelerator` and is a :func:`~jaxcast._pytree.pytree_dataclass`; the queries in
:mod:`jaxcast.query` drive its traversal through the ``traversal_*`` methods, each over
a batch of lanes (one ray per lane), and never need to know which structure they run
on. What differs between queries is the accumulator
(:class:`jaxcast.query.accumulators.Accumulator`): what a lane keeps, and how far it
still needs to look.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np

from .. import kernels
from .._pytree import pytree_dataclass, replace
from ..geometry import Mesh, TriangleTable, as_one_mesh, is_concrete, not_a_mesh_hint, welded_ids

if TYPE_CHECKING:  # the protocol lives with the queries, which import this module
    from ..query.accumulators import Accumulator

__all__ = ["Accelerator", "is_accelerator", "BuildInfo", "test_triangles",
           "triangle_distance", "gather_rows", "select_lanes", "array_bytes",
           "check_build_mesh", "check_refit_vertices", "accepts_meshes",
           "PointTraversal", "point_triangle_distance2", "REQUIRED_METHODS"]


def select_lanes(mask: jax.Array, new: Any, old: Any) -> Any:
    """Per-lane ``where(mask, new, old)`` over matching pytrees of ``(P, ...)`` arrays."""

    def pick(a, b):
        m = mask.reshape(mask.shape + (1,) * (a.ndim - mask.ndim))
        return jnp.where(m, a, b)

    return jax.tree_util.tree_map(pick, new, old)


class Accelerator:
    """Base class of every acceleration structure: one contract for ray and point
    traversal.

    Required (each structure defines them; a class that leaves one out fails when it is
    defined, with ``TypeError`` naming what is missing):

    * ``triangles``: a :class:`~jaxcast.geometry.TriangleTable`, the triangles in the
      structure's own row order with their input face indices.
    * ``build(mesh, ...)`` (classmethod): build on the host from a :class:`~jaxcast.Mesh`
      or a list of them (decorated with :func:`accepts_meshes`).
    * Ray traversal, over :class:`~jaxcast.kernels.RayLanes` (one ray per lane):

      - ``traversal_init(lanes) -> state``: per-lane traversal state (a pytree of
        ``(P, ...)`` arrays);
      - ``traversal_step(state, lanes, acc, acc_state, kernel) -> (state, acc_state)``:
        one loop iteration. Candidate triangles go through :func:`test_triangles`,
        which runs the kernel and hands the hits to the query's accumulator ``acc``;
      - ``traversal_active(state) -> (P,) bool``: lanes with work left.

    * Point traversal (closest point, distance, signed distance, and the near-surface
      decision of ``contains``), over :class:`~jaxcast.kernels.PointLanes`:
      ``point_traversal_init``, ``point_traversal_step(state, lanes, acc, acc_state)``
      and ``point_traversal_active``, the same contract with
      :func:`point_triangle_distance2` as the triangle test and squared distances as
      the accumulator's ``t``. Answers are exact: every triangle the traversal skips is
      farther than the one it reports.

    Defaulted here (override where the structure knows better):

    * :meth:`traversal_restart`, :meth:`point_traversal_restart`: lanes in ``mask``
      start over.
    * :meth:`traversal_view`: the arrays the jitted queries receive.
    * :meth:`face_coords`: the input face of a row, where hits are re-evaluated;
      :attr:`point_triangles`: the rows point queries report.
    * How rows are reported (structures whose rows are not one triangle table's, such as
      :class:`~jaxcast.accel.instances.Instances`, override them): :attr:`hit_rows`
      (the table accumulators read hit rows' corners and face order from),
      :meth:`hit_geom_prim`, :meth:`point_face_coords`, :meth:`point_geom_prim`,
      :meth:`coordinate_extent`.
    * :meth:`row_vertex_ids`, :meth:`row_faces`: which rows share vertices (signed
      distance's pseudonormals).
    * :meth:`refit` (structures that cannot refit raise), :attr:`nbytes`,
      :attr:`stats`.
    * :meth:`batched_pool`: how ``vmap`` over a stack of copies of the structure runs
      one lane pool (by default it cannot: each copy then gets its own pool).

    An intermediate base class that leaves methods to its subclasses is declared
    ``class Cells(Accelerator, abstract=True)``.
    """

    triangles: TriangleTable

    def __init_subclass__(cls, abstract: bool = False, **kwargs):
        super().__init_subclass__(**kwargs)
        if abstract:
            return
        missing = [name for name in REQUIRED_METHODS
                   if getattr(cls, name) is getattr(Accelerator, name)]
        if missing:
            raise TypeError(
                f"{cls.__name__} does not define {', '.join(missing)}, required of every "
                "accelerator (see jaxcast.accel.base.Accelerator); an intermediate base "
                f"class is declared `class {cls.__name__}(..., abstract=True)`")

    @classmethod
    def build(cls, mesh: Any, *args, **kwargs) -> "Accelerator":
        raise NotImplementedError

    def traversal_init(self, lanes: kernels.RayLanes) -> Any:
        raise NotImplementedError

    def traversal_step(self, state: Any, lanes: kernels.RayLanes, acc: "Accumulator",
                       acc_state: Any, kernel: str) -> tuple[Any, Any]:
        raise NotImplementedError

    def traversal_active(self, state: Any) -> jax.Array:
        raise NotImplementedError

    def point_traversal_init(self, lanes: kernels.PointLanes) -> Any:
        raise NotImplementedError

    def point_traversal_step(self, state: Any, lanes: kernels.PointLanes, acc: "Accumulator",
                             acc_state: Any) -> tuple[Any, Any]:
        raise NotImplementedError

    def point_traversal_active(self, state: Any) -> jax.Array:
        raise NotImplementedError

    def traversal_restart(self, state: Any, mask: jax.Array, lanes: kernels.RayLanes) -> Any:
        """Lanes ``mask`` start over with the rays of ``lanes``; the others keep
        ``state``. By default a fresh :meth:`traversal_init` state is selected into
        them; structures that keep big per-lane buffers (a stack) reset only counters."""
        return select_lanes(mask, self.traversal_init(lanes), state)

    def point_traversal_restart(self, state: Any, mask: jax.Array,
                                lanes: kernels.PointLanes) -> Any:
        """:meth:`traversal_restart` for the point traversal."""
        return select_lanes(mask, self.point_traversal_init(lanes), state)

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

    @property
    def hit_rows(self) -> Any:
        """What accumulators read of the rows traversal reports: ``corners(rows)`` (the
        three ``rows.shape + (3,)`` corners, in the rays' space) and ``row_prim(rows)``
        (a face index that orders duplicates). :attr:`triangles` by default."""
        return self.triangles

    def hit_geom_prim(self, rows: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``(geom, prim)`` that hits on rows ``rows`` (in range) report: the mesh of the
        list the structure was built from and the face within it."""
        return self.triangles.split_prim(self.triangles.prim[rows])

    def point_face_coords(self, rows: jax.Array) -> jax.Array:
        """``rows.shape + (9,)`` coordinates of rows ``rows`` of :attr:`point_triangles`
        (what point traversal reports), where closest points are re-evaluated."""
        return self.point_triangles.coords[rows]

    def point_geom_prim(self, rows: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``(geom, prim)`` that closest points on rows ``rows`` report."""
        table = self.point_triangles
        return table.split_prim(table.prim[rows])

    def coordinate_extent(self) -> jax.Array:
        """Largest coordinate magnitude of the geometry in the rays' space (rounding in
        the kernels is relative to it); no gradient."""
        return jnp.max(jnp.abs(jax.lax.stop_gradient(self.triangles.coords)))

    @property
    def point_triangles(self) -> TriangleTable:
        """The triangle table whose rows the point traversal reports and the point
        queries re-evaluate: :attr:`triangles`, except where a structure splits faces
        into pieces that point queries must not see (the BSP sweeps its input faces)."""
        return self.triangles

    def row_vertex_ids(self) -> np.ndarray:
        """``(F, 3)`` int32 ids of the vertices of each row of :attr:`point_triangles`,
        equal where rows share a vertex: from the coordinates when they are concrete
        (vertices at the same position are one), else from :meth:`row_faces` (an
        accelerator refit inside ``jit``). ``ValueError`` where neither is known."""
        coords = self.point_triangles.coords
        if is_concrete(coords):
            return welded_ids(np.asarray(coords)).astype(np.int32)
        faces = self.row_faces()
        if faces is not None and is_concrete(faces):
            return np.asarray(faces, np.int32)
        raise ValueError(
            f"{type(self).__name__} has traced coordinates and no concrete faces: which "
            "triangles share vertices is unknown; refit a concrete accelerator inside "
            "jit (closing over it) instead")

    def row_faces(self) -> Any:
        """``(F, 3)`` int32 indices of the vertices of each row of
        :attr:`point_triangles` into the built mesh's vertices, where the structure
        keeps them (to :meth:`refit`); else ``None``."""
        return None

    def refit(self, vertices: Any) -> "Accelerator":
        """The same structure over moved vertices ``(V, 3)``; jittable, differentiable."""
        raise NotImplementedError(f"{type(self).__name__} cannot be refit; build it again")

    def batched_pool(self, copies: int, batched: Any, rows: int) -> "Accelerator | None":
        """One structure that traverses ``copies`` stacked copies of this one in a single
        lane pool, or ``None`` where it cannot (the default).

        Called under ``jax.vmap`` of a ray query (see :func:`jaxcast.query.driver.trace`)
        with this structure's leaves batched: those that ``batched`` (the same pytree of
        bools) marks have a leading axis ``copies``. The queue then holds ``rows`` rays
        per copy, copy after copy; the returned structure defines
        ``lanes_of_rows(lanes, ids)``, which hands its traversal the lanes of queue rows
        ``ids`` together with the copy each belongs to.
        """
        return None

    def point_traversal(self) -> "PointTraversal":
        """The point traversal behind the ray traversal's method names, so the driver
        runs point queries through the same lane pool."""
        return PointTraversal(self)

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays traversal reads."""
        return array_bytes(self.traversal_view())

    @property
    def stats(self) -> dict:
        """Build time (s), memory (bytes) and shape of the structure."""
        return {**self.info.as_dict(), "nbytes": self.nbytes}


#: What every concrete accelerator class defines itself.
REQUIRED_METHODS = ("build", "traversal_init", "traversal_step", "traversal_active",
                    "point_traversal_init", "point_traversal_step", "point_traversal_active")


# --- checks of build and refit arguments, shared by every structure --------------------
def check_build_mesh(mesh: Any) -> Mesh:
    """A :class:`~jaxcast.Mesh` with concrete vertices, as host builds need."""
    if not isinstance(mesh, Mesh):
        raise ValueError(f"mesh must be a jaxcast.Mesh, got {type(mesh).__name__}"
                         f"{not_a_mesh_hint(mesh) or '; wrap arrays with jc.Mesh(vertices, faces)'}")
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
