"""Point queries: the closest point of the mesh, the distance to it, the signed
distance. Each runs a nearest-point accumulator through the shared driver
(:func:`jaxcast.query.driver.trace`) over an accelerator's point traversal.

Traversal (no gradient) finds the nearest triangle of each point; which of its
features is nearest (face, edge, vertex) is then decided once more on that triangle,
and the closest point is re-evaluated from the triangle's vertices by a smooth formula
for that feature (:func:`jaxcast.kernels.closest_point_smooth`), so ``grad`` reaches
the points and, through ``refit``, the vertices.

The sign of :func:`signed_distance` is that of ``(p - q) . N``, ``q`` the closest point
and ``N`` the angle-weighted pseudonormal of the feature ``q`` lies on (Bærentzen and
Aanæs 2005): the face normal in a face's interior, the sum of the two faces' normals
on an edge, the sum of the incident faces' normals weighted by their angles at a
vertex. For a closed, consistently oriented mesh this is exactly inside/outside.
"""

from __future__ import annotations

from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import kernels
from .._pytree import pytree_dataclass
from ..accel.instances import Instances
from ..accel.morton import morton30, sorting_order
from ..geometry import float_dtype, is_concrete
from ..rays import flat_points, unflatten
from .accumulators import NearestPointAccumulator
from .driver import DEFAULT_POOL_SIZE, check_query, trace
from .._shapes import pad_rows, pad_rows_with_last
from .dispatch import dispatch, is_traced, kept_while_alive, traversal_view

__all__ = ["ClosestPoint", "closest_point", "distance", "signed_distance", "feature_normals",
           "signed_distance_of", "signed_distance_and_geom", "with_normals", "WithNormals"]


class ClosestPoint(NamedTuple):
    """The closest point of the mesh to each query point.

    Attributes:
      point: ``(N, 3)`` the closest point; ``inf`` where nothing is within
        ``max_distance``.
      distance: ``(N,)`` Euclidean distance to it; ``inf`` where nothing is within
        ``max_distance``.
      prim: ``(N,)`` int32 face index in the input mesh (for a structure built from a
        list of meshes: within mesh ``geom``; for :class:`~jaxcast.Instances`: within
        instance ``geom``'s mesh); ``-1`` where nothing is within ``max_distance``.
      u, v: ``(N,)`` barycentrics, ``point = (1-u-v) v0 + u v1 + v v2``; 0 where
        nothing was found.
      geom: ``(N,)`` int32 index of the mesh in the list the structure was built from
        (0 for one mesh), or of the instance; ``-1`` where nothing was found.
    """

    point: jax.Array
    distance: jax.Array
    prim: jax.Array
    u: jax.Array
    v: jax.Array
    geom: jax.Array


def _point_lanes(table: jax.Array, ids: jax.Array) -> kernels.PointLanes:
    """Lanes for points ``ids``; ids ``>= N`` get ``max_d2 = -1`` (nothing to find)."""
    n = table.shape[0]
    live = ids < n
    row = table.at[jnp.minimum(ids, n - 1).astype(jnp.uint32)].get(mode="promise_in_bounds")
    return kernels.PointLanes(px=row[:, 0], py=row[:, 1], pz=row[:, 2],
                              max_d2=jnp.where(live, row[:, 3], -1))


def _nearest_rows(accel, points, max_distance, pool_size):
    """Traversal: ``(d2, row)`` of the nearest triangle-table row of each point."""
    dtype = points.dtype
    md = max_distance.astype(dtype)
    max_d2 = jnp.where(md >= 0, md * md, -1)  # a negative limit (traced) finds nothing
    table = jax.lax.stop_gradient(jnp.concatenate([points, max_d2[:, None]], axis=1))
    traversal = accel.point_traversal()
    if table.shape[0] <= pool_size:  # done in one pool: not worth the sort's compile time
        return trace(traversal, table, NearestPointAccumulator(), None, pool_size,
                     lanes_for=_point_lanes)
    # Points are traced in Morton order: neighbouring lanes then hold nearby points,
    # which walk the same nodes and triangles (fewer cache misses in the gathers).
    # Each answer goes back to its point's row.
    xyz = table[:, :3]
    order = sorting_order(morton30(xyz, jnp.all(jnp.isfinite(xyz), axis=1)))
    d2, row = trace(traversal, table[order], NearestPointAccumulator(), None, pool_size,
                    lanes_for=_point_lanes)
    return jnp.zeros_like(d2).at[order].set(d2), jnp.zeros_like(row).at[order].set(row)


def _evaluate(accel, points, row):
    """Closest point, distance, barycentrics and feature on the found rows, smooth in
    ``points`` and the triangles' coordinates."""
    hit = row >= 0
    safe = jnp.where(hit, row, 0)
    tri = accel.point_face_coords(safe).astype(points.dtype)
    still = jax.lax.stop_gradient(points)
    lanes = kernels.PointLanes(px=still[:, 0], py=still[:, 1], pz=still[:, 2],
                               max_d2=jnp.zeros_like(still[:, 0]))
    found = kernels.closest_point_on_rows(lanes, jax.lax.stop_gradient(tri))
    feature = found[3]
    r, u, v = kernels.closest_point_smooth(points, tri, feature)
    d2 = jnp.sum(r * r, axis=-1)
    pos = d2 > 0
    dist = jnp.where(pos, jnp.sqrt(jnp.where(pos, d2, 1)), 0)  # no NaN gradient at 0
    return dict(hit=hit, safe=safe, r=r, u=u, v=v, d=dist, feature=feature,
                r_found=jnp.stack(found[4:7], axis=-1))


def _closest_point_impl(accel, batch, pool_size: int) -> ClosestPoint:
    points, max_distance = batch
    _, row = _nearest_rows(accel, points, max_distance, pool_size)
    e = _evaluate(accel, points, row)
    hit = e["hit"]
    inf = jnp.asarray(jnp.inf, points.dtype)
    geom, prim = accel.point_geom_prim(e["safe"])
    return ClosestPoint(
        point=jnp.where(hit[:, None], points + e["r"], inf),
        distance=jnp.where(hit, e["d"], inf),
        prim=jnp.where(hit, prim, -1),
        u=jnp.where(hit, e["u"], 0), v=jnp.where(hit, e["v"], 0),
        geom=jnp.where(hit, geom, -1))


_closest_point = jax.jit(_closest_point_impl, static_argnames=("pool_size",))


@pytree_dataclass
class WithNormals:
    """A traversal view and its per-row feature pseudonormals, dispatched as one."""

    accel: Any
    normals: jax.Array

    def traversal_view(self):
        return self


def _signed_distance_impl(wrapped, batch, pool_size: int) -> jax.Array:
    points, max_distance = batch
    return signed_distance_of(wrapped.accel, wrapped.normals, points, max_distance, pool_size)


def signed_distance_of(accel, normals, points, max_distance, pool_size: int) -> jax.Array:
    """:func:`signed_distance` inside a jitted program: ``accel`` a traversal view,
    ``normals`` its :func:`feature_normals`, ``points (N, 3)`` and ``max_distance (N,)``
    in the compute dtype."""
    return signed_distance_and_geom(accel, normals, points, max_distance, pool_size)[0]


def signed_distance_and_geom(accel, normals, points, max_distance, pool_size: int):
    """``(signed distance, geom)`` as :func:`signed_distance_of`, with the ``geom`` of
    the nearest face (``-1`` where nothing is within ``max_distance``)."""
    _, row = _nearest_rows(accel, points, max_distance, pool_size)
    e = _evaluate(accel, points, row)
    table = jax.lax.stop_gradient(normals).astype(points.dtype)
    instances = isinstance(accel, Instances)
    if instances:  # the normals are per row of the shared meshes, in object space
        inst, row = accel.decode(e["safe"])
    else:
        row = e["safe"]
    # Only the nearest feature's pseudonormal: 3 of the row's 21 values.
    pick = table.reshape(-1, 3)[row * kernels.FEATURE_COUNT + e["feature"]]
    if instances:
        pick = accel.world_normals(inst, pick)
    # The sign from traversal's own q - p (relative to the point, exact to rounding).
    side = -jnp.sum(jax.lax.stop_gradient(e["r_found"]) * pick, axis=-1)
    sign = jnp.where(side < 0, -1, 1).astype(points.dtype)
    geom = accel.point_geom_prim(e["safe"])[0]
    return jnp.where(e["hit"], sign * e["d"], jnp.inf), jnp.where(e["hit"], geom, -1)


_signed_distance = jax.jit(_signed_distance_impl, static_argnames=("pool_size",))


def _edge_ids(vid: np.ndarray) -> np.ndarray:
    """``(F, 3)`` ids of edges ``k -> k+1`` of each row, shared by the rows that share
    the two vertices."""
    a = vid
    b = np.roll(vid, -1, axis=1)
    key = np.stack([np.minimum(a, b), np.maximum(a, b)], axis=-1).reshape(-1, 2)
    _, inverse = np.unique(key, axis=0, return_inverse=True)
    return inverse.reshape(-1, 3).astype(np.int32)


def _normals_from(coords: jax.Array, vid: np.ndarray, eid: np.ndarray) -> jax.Array:
    """``(F, 21)``: per row the face normal, the pseudonormals of its edges 0, 1, 2 and
    of its vertices 0, 1, 2 (feature order of :func:`kernels.closest_point_on_triangle`).
    One program (eagerly, each of its operations would compile one of its own for
    every new table size)."""
    return _normals_program(coords, vid, eid, vertices=int(vid.max()) + 1, edges=int(eid.max()) + 1)


@partial(jax.jit, static_argnames=("vertices", "edges"))
def _normals_program(coords: jax.Array, vid: jax.Array, eid: jax.Array, vertices: int,
                     edges: int) -> jax.Array:
    tri = coords.reshape(-1, 3, 3)
    n = jnp.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = jnp.linalg.norm(n, axis=-1, keepdims=True)
    unit = jnp.where(length > 0, n / jnp.where(length > 0, length, 1), 0)
    angles = []
    for k in range(3):
        x = tri[:, (k + 1) % 3] - tri[:, k]
        y = tri[:, (k + 2) % 3] - tri[:, k]
        angles.append(jnp.arctan2(jnp.linalg.norm(jnp.cross(x, y), axis=-1), jnp.sum(x * y, axis=-1)))
    angle = jnp.stack(angles, axis=1)  # (F, 3)
    vsum = jax.ops.segment_sum((angle[..., None] * unit[:, None, :]).reshape(-1, 3),
                               vid.reshape(-1), num_segments=vertices)
    esum = jax.ops.segment_sum(jnp.repeat(unit, 3, axis=0), eid.reshape(-1), num_segments=edges)
    at_edges = esum[eid]  # (F, 3, 3)
    at_vertices = vsum[vid]
    return jnp.concatenate([n, at_edges.reshape(-1, 9), at_vertices.reshape(-1, 9)], axis=1)


_NORMALS: dict[int, Any] = {}


def with_normals(accel: Any) -> WithNormals:
    """``accel``'s traversal view with its feature pseudonormals, for :func:`dispatch`."""
    return WithNormals(traversal_view(accel), feature_normals(accel))


def feature_normals(accel: Any) -> jax.Array:
    """``(F, 21)`` pseudonormals of every triangle-table row's features (face, edges
    0-2, vertices 0-2), as :func:`signed_distance` uses them; kept while a concrete
    accelerator lives."""
    def make():
        vid = accel.row_vertex_ids()
        return _normals_from(jax.lax.stop_gradient(accel.point_triangles.coords), vid, _edge_ids(vid))

    if is_traced(accel.point_triangles.coords):
        return make()
    return kept_while_alive(_NORMALS, accel, ("normals", id(accel)), make)



def _padded_points(batch, size: int):
    """``(points, max_distance)`` padded to ``size`` rows with the last point and a
    ``max_distance`` of 0 (traversal then prunes at once)."""
    points, max_distance = batch
    return pad_rows_with_last(points, size), pad_rows(max_distance, size, 0)


def _check_point_query(accel, points, max_distance, pool_size):
    """The checked arguments of a point query: ``pool_size``, the points flattened to
    ``(N, 3)``, ``max_distance`` ``(N,)``, the compute dtype and the points' batch shape."""
    pool_size = check_query(accel, None, pool_size)
    points, shape = flat_points("points", points)
    n = points.shape[0]
    if not isinstance(max_distance, jax.Array) or (is_concrete(max_distance) and np.size(max_distance) == 1):
        max_distance = np.asarray(max_distance)
    if len(shape) != 1 and tuple(max_distance.shape) == shape:
        max_distance = max_distance.reshape(-1)
    if max_distance.ndim == 0:
        max_distance = max_distance.reshape(1)
    if max_distance.ndim != 1 or max_distance.shape[0] not in (1, n):
        raise ValueError(f"max_distance must be a scalar or have shape {shape}, "
                         f"got {tuple(max_distance.shape)}")
    if is_concrete(max_distance):
        values = np.asarray(max_distance)
        if not np.issubdtype(values.dtype, np.number) or np.any(np.isnan(values)) or np.any(values < 0):
            raise ValueError("max_distance must be >= 0 (inf for no limit), got "
                             f"{values.ravel()[:4].tolist()}")
    dtype = jnp.result_type(float_dtype(points), accel.triangles.coords.dtype)
    if not isinstance(points, jax.core.Tracer):
        points = jnp.asarray(points, dtype)
    else:
        points = points.astype(dtype)
    max_distance = jnp.broadcast_to(jnp.asarray(max_distance, dtype), (n,))
    return pool_size, points, max_distance, dtype, shape


def closest_point(accel: Any, points: Any, max_distance: Any = jnp.inf, *,
                  pool_size: int = DEFAULT_POOL_SIZE) -> ClosestPoint:
    """The closest point of the mesh to each of ``points``.

    Args:
      accel: an accelerator (:class:`jaxcast.BVH`, :class:`jaxcast.BruteForce`, ...).
      points: ``(N, 3)`` query points (``N = 0`` gives empty fields), or any batch shape
        ``(..., 3)``.
      max_distance: look no farther (scalar or ``(N,)``, the points' batch shape,
        ``>= 0``); points with
        nothing within it get ``prim = -1``, ``distance = point = inf``.
      pool_size: lanes traversed at once (static); see :func:`jaxcast.query.driver.trace`.

    Returns:
      :class:`ClosestPoint` with ``(N,)`` fields (``point`` is ``(N, 3)``; ``(...)``
      and ``(..., 3)`` for a batch shape ``(...)``). Of faces at
      equal distance (a point nearest to a shared edge or vertex) one is reported.

    Differentiable: ``point``, ``distance``, ``u``, ``v`` carry gradients to ``points``
    and, via ``refit``, to vertex positions (off the surface, the gradient of the
    distance with respect to the point is the unit vector from the closest point).
    Which triangle and feature is nearest is discrete. Outside ``jit``, non-finite or
    misshapen ``points`` and a negative or NaN ``max_distance`` raise ``ValueError``
    naming the argument; inside ``jit`` a NaN point finds nothing (``prim = -1``,
    ``distance = inf``), and so does a negative ``max_distance``.
    """
    pool_size, points, max_distance, dtype, shape = _check_point_query(accel, points, max_distance,
                                                                       pool_size)
    n = points.shape[0]
    if n == 0:
        return unflatten(ClosestPoint(
            jnp.zeros((0, 3), dtype), jnp.zeros((0,), dtype), jnp.zeros((0,), jnp.int32),
            jnp.zeros((0,), dtype), jnp.zeros((0,), dtype), jnp.zeros((0,), jnp.int32)), shape)
    return unflatten(dispatch(_closest_point, accel, (points, max_distance),
                              pad=_padded_points, pool_size=pool_size), shape)


def distance(accel: Any, points: Any, max_distance: Any = jnp.inf, *,
             pool_size: int = DEFAULT_POOL_SIZE) -> jax.Array:
    """``(N,)`` distance from each of ``points`` to the mesh (``inf`` beyond
    ``max_distance``); arguments as in :func:`closest_point`."""
    return closest_point(accel, points, max_distance, pool_size=pool_size).distance


def signed_distance(accel: Any, points: Any, max_distance: Any = jnp.inf, *,
                    pool_size: int = DEFAULT_POOL_SIZE) -> jax.Array:
    """``(N,)`` signed distance from each of ``points`` to the mesh: negative inside,
    positive outside (Open3D's convention; trimesh's is the opposite, see
    :func:`jaxcast.trimesh.signed_distance`). ``inf`` beyond ``max_distance``.

    The sign is the side of the nearest feature by its angle-weighted pseudonormal
    (module docstring): exact inside/outside for a closed, consistently oriented mesh
    (vertices at equal positions count as one). For open meshes and soups it is the
    side of the nearest feature: in front of or behind its faces, the front being where
    their normals (right-handed ``v0, v1, v2``) point; near a hole or an edge where
    orientations disagree it is that local side, not an inside/outside answer. 0 on the
    surface. Differentiable in ``points`` and, via ``refit``, in vertices like
    :func:`distance` (the sign is piecewise constant). Arguments as in
    :func:`closest_point`.

    For :class:`~jaxcast.Instances`: the distance to the nearest instance, signed by
    that instance's own mesh (its object-space pseudonormals taken to world space by
    the inverse transpose of the instance's linear part; a reflected instance's inside
    is negative). Exact for faces under any affine map and for edges and vertices
    under rotations, uniform scales and reflections; under non-uniform scales and
    shears a point nearest a sharp edge or vertex may get the other sign. Where
    instances overlap the sign is the nearest instance's, not the union's (use
    :func:`jaxcast.contains` for the union). Gradients reach the points and, through
    :meth:`~jaxcast.Instances.move`, the transforms.
    """
    pool_size, points, max_distance, dtype, shape = _check_point_query(accel, points, max_distance,
                                                                       pool_size)
    if points.shape[0] == 0:
        return jnp.zeros(shape, dtype)
    return unflatten(dispatch(_signed_distance, with_normals(accel), (points, max_distance),
                              pad=_padded_points, pool_size=pool_size), shape)
