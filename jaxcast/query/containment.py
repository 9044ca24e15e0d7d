"""Inside/outside tests: parity rays from each point, and the side of the nearest
feature where the point is too close to the surface for a ray to tell.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import float_dtype
from ..rays import Rays, as_points, unchecked_rays
from .accumulators import coordinate_scale
from .casting import all_hits_of, count_hits
from .._checks import check_int
from .driver import DEFAULT_POOL_SIZE, check_query
from .proximity import WithNormals, signed_distance_of, with_normals
from .dispatch import dispatch, is_traced, kept_while_alive
from .solid_cells import MAX_STEPS, SEGMENT_HITS, SolidCells, solid_cells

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


def _ray_votes(wrapped: WithNormals, batch, max_hits: int, slots: int, kernel: str,
               pool_size: int):
    """Votes of each point's three rays: ray ``j`` of point ``i`` runs to ``far[i, j]``
    (``inf``: a full ray) and ``base[i, j]`` crossings lie beyond it (the tabulated
    count of where it ends, see :mod:`jaxcast.query.solid_cells`). Returns ``(inside,
    undecided, retry)``, ``retry`` where a ray filled its ``slots < max_hits``."""
    points, far, base = batch
    accel, normals = wrapped.accel, wrapped.normals
    dtype = jnp.result_type(points.dtype, accel.triangles.coords.dtype)
    points = jax.lax.stop_gradient(points).astype(dtype)
    n = points.shape[0]
    r = CONTAINS_DIRECTIONS.shape[0]
    dirs = jnp.asarray(_unit_directions(), dtype)
    eps = float(np.finfo(dtype).eps)
    # Rounding in the kernels is relative to the mesh's and this point's coordinates
    # (a per-point scale: one far point must not widen every other point's tolerance).
    own = jnp.max(jnp.abs(points), axis=1)
    on_tol = NEAR_SURFACE_ULPS * eps * (coordinate_scale(accel, dtype) + own)
    origins = jnp.tile(points, (r, 1))  # ray j of point i is row j * n + i
    directions = jnp.repeat(dirs, n, axis=0)
    # tmin < 0 so that a point on the surface sees that surface at |t| <= on_tol,
    # whatever the sign its rounding gives t.
    rays = unchecked_rays(origins, directions, tmin=-jnp.tile(on_tol, r),
                          tmax=far.T.reshape(-1).astype(dtype))
    hits = all_hits_of(accel, rays, slots, kernel, pool_size)
    t = hits.t.reshape(r, n, slots)
    found = hits.hit.reshape(r, n, slots)
    tol = on_tol[None, :, None]
    on_surface = jnp.any(found & (jnp.abs(t) <= tol), axis=(0, 2))
    crossings = jnp.sum(found & (t > tol), axis=-1) + base.T
    full = jnp.sum(found, axis=-1) >= slots
    saturated = full | (crossings >= max_hits)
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
    retry = ~near & jnp.any(full, axis=0) if slots < max_hits else jnp.zeros((n,), bool)
    return inside, undecided, retry


_ray_votes_jit = jax.jit(_ray_votes, static_argnames=("max_hits", "slots", "kernel", "pool_size"))


def _unit_directions() -> np.ndarray:
    return CONTAINS_DIRECTIONS / np.linalg.norm(CONTAINS_DIRECTIONS, axis=1, keepdims=True)


def _full_rays(wrapped, points, max_hits, kernel, pool_size):
    """Three full rays per point (no table): inside a caller's ``jit``, for sharded
    points, and for points whose rays the table cannot shorten."""
    n, r = points.shape[0], CONTAINS_DIRECTIONS.shape[0]
    far = jnp.full((n, r), jnp.inf, points.dtype)
    base = jnp.zeros((n, r), jnp.int32)
    inside, undecided, _ = dispatch(_ray_votes_jit, wrapped, (points, far, base), max_hits=max_hits,
                                    slots=max_hits, kernel=kernel, pool_size=pool_size)
    return inside, undecided


_CELLS: dict = {}


def _solid_cells_of(accel: Any, kernel: str) -> SolidCells | None:
    """The accelerator's :class:`SolidCells` for ``kernel``, built at the first call and
    kept while the accelerator lives."""
    def make():
        coords = np.asarray(accel.triangles.coords)
        coords = coords[np.asarray(accel.triangles.prim) >= 0]
        dtype = coords.dtype

        def cast(origins, directions, lengths):
            rays = Rays(origins.astype(dtype), directions.astype(dtype), 0.0, lengths.astype(dtype))
            return np.asarray(count_hits(accel, rays, SEGMENT_HITS, kernel))

        return (solid_cells(coords, _unit_directions(), cast),)

    return kept_while_alive(_CELLS, accel, ("solid cells", id(accel), kernel), make)[0]


def _tolerance(accel, points):
    """Per-point ``(on_tol, own)``: the near-surface tolerance and the point's largest
    coordinate (rounding is relative to the mesh's and the point's coordinates)."""
    eps = float(np.finfo(points.dtype).eps)
    own = jnp.max(jnp.abs(points), axis=1)
    return NEAR_SURFACE_ULPS * eps * (coordinate_scale(accel, points.dtype) + own), own


def _segment_crossings(wrapped: WithNormals, batch, slots: int, kernel: str, pool_size: int):
    """``(crossings, full, on_surface)`` of rays ``origins + t directions`` for ``t`` up
    to ``far`` (``batch = (origins, directions, far)``), counted as the containment rays
    count them; ``full`` where the ray filled its ``slots``."""
    origins, directions, far = batch
    accel = wrapped.accel
    on_tol, _ = _tolerance(accel, origins)
    rays = unchecked_rays(origins, directions, tmin=-on_tol, tmax=far)
    hits = all_hits_of(accel, rays, slots, kernel, pool_size)
    tol = on_tol[:, None]
    on_surface = jnp.any(hits.hit & (jnp.abs(hits.t) <= tol), axis=-1)
    crossings = jnp.sum(hits.hit & (hits.t > tol), axis=-1)
    return crossings, jnp.sum(hits.hit, axis=-1) >= slots, on_surface


_segment_crossings_jit = jax.jit(_segment_crossings, static_argnames=("slots", "kernel", "pool_size"))


def _nearest_side(wrapped: WithNormals, points, pool_size: int):
    """``(near, inside)``: the point is within the near-surface tolerance, and then the
    side of its nearest feature (as :func:`contains` decides such points)."""
    eps = float(np.finfo(points.dtype).eps)
    on_tol, own = _tolerance(wrapped.accel, points)
    sd = signed_distance_of(wrapped.accel, wrapped.normals, points, on_tol, pool_size)
    return sd < jnp.inf, sd <= 2 * eps * own


_nearest_side_jit = jax.jit(_nearest_side, static_argnames=("pool_size",))


def _steps_to_known(cells: SolidCells, points: np.ndarray, j: int, limit: int):
    """``(far, base)`` for ray ``j`` of each point: the first step ``m h`` (``m = 1 ..
    MAX_STEPS``) along the direction that lands in a cell of known count below
    ``limit``, or leaves the grid (count 0), and that count; ``far = inf`` and count 0
    (a full ray) where none does."""
    direction = _unit_directions()[j]
    counts = cells.counts[j].reshape(-1)
    far = np.full(points.shape[0], np.inf)
    base = np.zeros(points.shape[0], np.int64)
    todo = np.arange(points.shape[0])
    for m in range(1, MAX_STEPS + 1):
        flat, in_grid = cells.cell_of(points[todo] + m * cells.size * direction)
        count = np.where(in_grid, counts[flat], 0)
        ok = ~in_grid | ((count >= 0) & (count < limit))
        far[todo[ok]], base[todo[ok]] = m * cells.size, count[ok]
        todo = todo[~ok]
        if todo.size == 0:
            break
    return far, base


def _one_segment(cells: SolidCells, points: np.ndarray, limit: int):
    """``(ok, far, base)``: for each point, the segment along the first direction to
    the first cell (``m = 1 .. MAX_STEPS`` cells on) whose counts in every direction
    are known and below ``limit`` (or beyond the grid: all 0). Its crossings plus
    ``base[:, j]`` are then the crossings of ray ``j``: for every direction at once,
    where the segment crosses no shadow (``ok``; always for a mesh without boundary
    edges). ``ok`` is False where no such cell is within reach."""
    direction = _unit_directions()[0]
    r = CONTAINS_DIRECTIONS.shape[0]
    counts = cells.counts.reshape(r, -1)
    n = points.shape[0]
    far = np.full(n, np.inf)
    base = np.zeros((n, r), np.int64)
    ok = np.zeros(n, bool)
    todo = np.arange(n)
    for m in range(1, MAX_STEPS + 1):
        flat, in_grid = cells.cell_of(points[todo] + m * cells.size * direction)
        count = np.where(in_grid, counts[:, flat], 0)
        found = ~in_grid | np.all((count >= 0) & (count < limit), axis=0)
        far[todo[found]], base[todo[found]], ok[todo[found]] = m * cells.size, count[:, found].T, True
        todo = todo[~found]
        if todo.size == 0:
            break
    if cells.shadowed is not None:  # samples every quarter cell along the segment
        shadowed = cells.shadowed.reshape(-1)
        check = np.flatnonzero(ok)
        for k in range(4 * MAX_STEPS + 1):
            t = np.minimum(k * cells.size / 4, far[check])
            flat, in_grid = cells.cell_of(points[check] + t[:, None] * direction)
            ok[check[in_grid & shadowed[flat]]] = False
            check = check[(k * cells.size / 4 < far[check]) & ok[check]]
            if check.size == 0:
                break
    return ok, far, base


def _tabulated(wrapped, cells: SolidCells, points: jax.Array, max_hits: int, kernel: str,
               pool_size: int) -> Containment:
    """Eager containment by the table (module :mod:`jaxcast.query.solid_cells`): each
    of a point's three votes is read from its cell where the cell's count for that
    direction is known (and well below ``max_hits``). A point missing votes casts one
    short segment to a cell known in every direction, which gives all three where it
    crosses no shadow; else the missing votes are cast one direction at a time (short
    segments to known cells, full rays where none is near), only as many as the
    majority needs. Points whose rays fill their slots take three full rays."""
    values = np.asarray(points)
    n, r = values.shape[0], CONTAINS_DIRECTIONS.shape[0]
    limit = max_hits // 2
    inside = np.zeros(n, bool)
    undecided = np.zeros(n, bool)
    # Points beyond the grid are outside the mesh's box: outside. (A box test in the
    # points' own precision first, a cell's margin wide, keeps the rest few.)
    lo, hi = cells.origin, cells.origin + cells.shape * cells.size
    rows = np.flatnonzero(np.all((values >= lo.astype(values.dtype)) & (values <= hi.astype(values.dtype)), axis=1))
    host = np.zeros((n, 3))
    host[rows] = values[rows]
    flat, in_grid = cells.cell_of(host[rows])
    rows, flat = rows[in_grid], flat[in_grid]
    count = cells.counts.reshape(r, -1)[:, flat].astype(np.int64)
    free = (count >= 0) & (count < limit)
    votes_in = np.sum(free & (count % 2 == 1), axis=0)
    votes_out = np.sum(free & (count % 2 == 0), axis=0)
    cast = np.zeros(rows.size, bool)  # cast a ray: check the nearest feature's side too
    on_surface = np.zeros(rows.size, bool)
    retry = np.zeros(rows.size, bool)
    slots = min(SEGMENT_HITS, max_hits)
    dtype = points.dtype

    def crossings_of(sel, direction, far):
        got = dispatch(_segment_crossings_jit, wrapped,
                       (points[rows[sel]], jnp.asarray(direction, dtype), jnp.asarray(far, dtype)),
                       slots=slots, kernel=kernel, pool_size=pool_size)
        crossings, full, hit_surface = (np.array(x) for x in got)
        retry[sel] |= full
        cast[sel] = True
        on_surface[sel] |= hit_surface
        return crossings, full

    missing = np.flatnonzero(~np.all(free, axis=0))
    if missing.size:
        ok, far, base = _one_segment(cells, host[rows[missing]], limit)
        sel = missing[ok]
        if sel.size:
            crossings, full = crossings_of(sel, np.broadcast_to(_unit_directions()[0], (sel.size, 3)), far[ok])
            total = crossings[:, None] + base[ok]
            valid = ~full[:, None] & (total < limit)
            votes_in[sel] = np.sum(valid & (total % 2 == 1), axis=1)
            votes_out[sel] = np.sum(valid & (total % 2 == 0), axis=1)
            retry[sel] |= ~np.all(valid, axis=1)
            free[:, sel] = True
    for _ in range(r):
        # Short of a majority: cast the first missing direction of each such point.
        need = np.flatnonzero((2 * np.maximum(votes_in, votes_out) <= r) & ~retry & ~np.all(free, axis=0))
        if need.size == 0:
            break
        j = np.argmin(free[:, need], axis=0)
        free[j, need] = True
        far, base = np.empty(need.size), np.empty(need.size, np.int64)
        for k in range(r):
            mine = j == k
            if mine.any():
                far[mine], base[mine] = _steps_to_known(cells, host[rows[need[mine]]], k, limit)
        crossings, full = crossings_of(need, _unit_directions()[j], far)
        crossings = crossings + base
        full |= crossings >= limit
        votes_in[need] += ~full & (crossings % 2 == 1)
        votes_out[need] += ~full & (crossings % 2 == 0)
        retry[need] |= full
    inside[rows] = on_surface | (votes_in > votes_out)
    near_rows = rows[cast & ~retry]
    if near_rows.size:
        near, side = (np.asarray(x) for x in dispatch(_nearest_side_jit, wrapped, points[near_rows],
                                                      pool_size=pool_size))
        inside[near_rows] = np.where(near, side, inside[near_rows])
    full_rows = rows[retry]
    if full_rows.size:
        got = _full_rays(wrapped, points[full_rows], max_hits, kernel, pool_size)
        inside[full_rows], undecided[full_rows] = (np.asarray(x) for x in got)
    return Containment(inside=jnp.asarray(inside), undecided=jnp.asarray(undecided))


def _one_device(points: Any) -> bool:
    return not isinstance(points, jax.Array) or len(points.sharding.device_set) == 1


def containment(accel: Any, points: Any, *, max_hits: int = 32, kernel: str = "watertight",
                pool_size: int = DEFAULT_POOL_SIZE, table: bool = True) -> Containment:
    """:func:`contains` with the points whose vote tied reported as ``undecided``.

    Arguments as in :func:`contains`. Returns :class:`Containment` with ``(N,)`` fields.
    """
    pool_size = check_query(accel, kernel, pool_size)
    max_hits = check_int("max_hits", max_hits)
    if not isinstance(table, (bool, np.bool_)):
        raise ValueError(f"table must be True or False, got {table!r}")
    points = as_points("points", points)
    if points.shape[0] == 0:
        return Containment(jnp.zeros((0,), bool), jnp.zeros((0,), bool))
    if not isinstance(points, jax.core.Tracer):
        points = jnp.asarray(points, jnp.result_type(float_dtype(points), accel.triangles.coords.dtype))
    wrapped = with_normals(accel)
    if table and not is_traced(accel) and not isinstance(points, jax.core.Tracer) and _one_device(points):
        # Concrete values even while a caller's jit traces (closed-over constants).
        with jax.ensure_compile_time_eval():
            cells = _solid_cells_of(accel, kernel)
            if cells is not None:
                return _tabulated(wrapped, cells, points, max_hits, kernel, pool_size)
    inside, undecided = _full_rays(wrapped, points, max_hits, kernel, pool_size)
    return Containment(inside=inside, undecided=undecided)


def contains(accel: Any, points: Any, *, max_hits: int = 32, kernel: str = "watertight",
             pool_size: int = DEFAULT_POOL_SIZE, table: bool = True) -> jax.Array:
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
                       pool_size=pool_size, table=table).inside
