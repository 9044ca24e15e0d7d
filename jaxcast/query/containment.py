"""Inside/outside tests: parity rays from each point, and the side of the nearest
feature where the point is too close to the surface for a ray to tell; on eager calls
most points' votes come from a per-accelerator table of the rays' crossing counts
(:mod:`jaxcast.query.solid_cells`).
"""

from __future__ import annotations

from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import float_dtype
from ..rays import Rays, flat_points, unchecked_rays, unflatten
from .accumulators import KNearestAccumulator, coordinate_scale
from .casting import all_hits_of, count_hits
from .._checks import check_int
from .driver import DEFAULT_POOL_SIZE, check_query, ray_table, trace
from ..accel.instances import Instances
from .proximity import WithNormals, signed_distance_and_geom, signed_distance_of, with_normals
from .dispatch import dispatch, is_traced, kept_while_alive, num_threads, side_by_side, traversal_view
from .._shapes import batch_bucket, pad_rows_with_last
from .solid_cells import (MAX_STEPS, SEGMENT_HITS, SolidCells, near_surface, segment_plan, solid_cells,
                          table_votes)

__all__ = ["contains", "containment", "Containment", "CONTAINS_DIRECTIONS", "TABLE_MIN_POINTS"]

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


def _ray_votes(wrapped: WithNormals, points: jax.Array, max_hits: int, kernel: str,
               pool_size: int):
    """``(inside, undecided)`` from the votes of each point's three full rays."""
    accel, normals = wrapped.accel, wrapped.normals
    dtype = jnp.result_type(points.dtype, accel.triangles.coords.dtype)
    points = jax.lax.stop_gradient(points).astype(dtype)
    n = points.shape[0]
    r = CONTAINS_DIRECTIONS.shape[0]
    dirs = jnp.asarray(_unit_directions(), dtype)
    eps = float(np.finfo(dtype).eps)
    # Rounding in the kernels is relative to the mesh's and this point's coordinates
    # (a per-point scale: one far point must not widen every other point's tolerance).
    on_tol, own = _tolerance(accel, points)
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
    return inside, undecided


_ray_votes_jit = jax.jit(_ray_votes, static_argnames=("max_hits", "kernel", "pool_size"))


def _instance_ray_votes(wrapped: WithNormals, points: jax.Array, max_hits: int, kernel: str,
                        pool_size: int):
    """``(inside, undecided)`` in the union of :class:`~jaxcast.Instances`' solids: the
    three rays' crossings are counted per instance (a ray votes inside when some
    instance's count is odd), and within the near-surface tolerance of an instance that
    instance's side is the nearest feature's (its signed distance) while the others'
    still come from the rays."""
    accel, normals = wrapped.accel, wrapped.normals
    dtype = jnp.result_type(points.dtype, accel.triangles.coords.dtype)
    points = jax.lax.stop_gradient(points).astype(dtype)
    n, r = points.shape[0], CONTAINS_DIRECTIONS.shape[0]
    eps = float(np.finfo(dtype).eps)
    on_tol, own = _tolerance(accel, points)
    sd, nearest = signed_distance_and_geom(accel, normals, points, on_tol, pool_size)
    near = sd < jnp.inf
    rays = unchecked_rays(jnp.tile(points, (r, 1)),
                          jnp.repeat(jnp.asarray(_unit_directions(), dtype), n, axis=0),
                          tmin=-jnp.tile(on_tol, r))
    hits = all_hits_of(accel, rays, max_hits, kernel, pool_size)
    t = hits.t.reshape(r, n, max_hits)
    found = hits.hit.reshape(r, n, max_hits)
    geom = hits.geom.reshape(r, n, max_hits)
    tol = on_tol[None, :, None]
    # The near instance is decided by its signed distance, not by its crossings.
    counted = found & (t > tol) & ~(near[None, :, None] & (geom == nearest[None, :, None]))
    on_surface = jnp.any(found & (jnp.abs(t) <= tol) & ~near[None, :, None], axis=(0, 2))
    same = (geom[..., :, None] == geom[..., None, :]) & counted[..., None, :]
    odd_here = counted & (jnp.sum(same, axis=-1) % 2 == 1)  # (r, n, slots)
    saturated = jnp.sum(found, axis=-1) >= max_hits
    odd = jnp.any(odd_here, axis=-1) & ~saturated
    even = ~jnp.any(odd_here, axis=-1) & ~saturated
    votes_in, votes_out = jnp.sum(odd, axis=0), jnp.sum(even, axis=0)
    inside = on_surface | (votes_in > votes_out) | (near & (sd <= 2 * eps * own))
    undecided = ~inside & (votes_in == votes_out)
    return inside, undecided


_instance_ray_votes_jit = jax.jit(_instance_ray_votes,
                                  static_argnames=("max_hits", "kernel", "pool_size"))


def _instance_containment(accel, points, dtype, max_hits, kernel, pool_size):
    """:func:`containment` of :class:`~jaxcast.Instances` (no solid-cell table: its
    counts would be parities of the whole scene, wrong where instances overlap)."""
    if not isinstance(points, jax.core.Tracer):
        points = jnp.asarray(points, dtype)
    return dispatch(_instance_ray_votes_jit, with_normals(accel), points, max_hits=max_hits,
                    kernel=kernel, pool_size=pool_size)


def _unit_directions() -> np.ndarray:
    return CONTAINS_DIRECTIONS / np.linalg.norm(CONTAINS_DIRECTIONS, axis=1, keepdims=True)


def _full_rays(wrapped, points, max_hits, kernel, pool_size):
    """Three full rays per point (no table): inside a caller's ``jit``, for sharded
    points, small batches, and the points the table leaves to them."""
    return dispatch(_ray_votes_jit, wrapped, points, max_hits=max_hits, kernel=kernel,
                    pool_size=pool_size)


_CELLS: dict = {}
# Rows of a batch of short segments (of full rays) below which it is not sliced over
# threads.
MIN_SEGMENT_ROWS = 128
# Lanes of the segment program's pool. The table leaves a few thousand segments at
# most, a few hundred to tens of steps each: in a larger pool the lanes of the last
# fill idle while its longest segments finish (benchmarks/README.md, occupancy).
SEGMENT_POOL = 256
MIN_RAY_ROWS = 32
# The plan of a few thousand points runs faster as one program than in slices side by
# side (benchmarks/README.md, occupancy).
MIN_PLAN_ROWS = 2048
MIN_TABLE_ROWS = 4096


def _side_by_side(calls):
    """The results (NumPy) of zero-argument ``calls``, run side by side
    (:func:`~jaxcast.query.dispatch.side_by_side`)."""
    return [jax.tree_util.tree_map(np.asarray, out) for out in side_by_side(calls)]


def _sliced(program, batch, min_rows: int) -> list:
    """Calls of ``program`` on :func:`num_threads` equal slices of host ``batch`` (a
    pytree of ``(K, ...)`` arrays), in row order: :func:`_dealt` with no long rows."""
    return _dealt(program, batch, jax.tree_util.tree_leaves(batch)[0].shape[0], min_rows)[0]


def _dealt(program, batch, long_from: int, min_rows: int) -> tuple[list, list]:
    """``(calls, rows)``: calls of ``program`` on :func:`num_threads` parts of host
    ``batch`` (one part below ``2 min_rows`` rows), each padded to one size bucket and
    cut back, and the rows of ``batch`` each part holds. Each part holds an equal share
    of the rows from ``long_from`` on (full rays: they take longest), first, then of
    the rows before it: in one lane pool the short ones fill the lanes the long ones
    leave, and no thread waits on another's long rays."""
    n = jax.tree_util.tree_leaves(batch)[0].shape[0]
    if n == 0:
        return [], []
    parts = max(1, min(num_threads(), n // max(min_rows, 1)))
    rows = [np.concatenate([longs, shorts]) for longs, shorts in
            zip(np.array_split(np.arange(long_from, n), parts), np.array_split(np.arange(long_from), parts))]
    size = batch_bucket(max(r.size for r in rows))
    calls = []
    for r in rows:
        part = jax.tree_util.tree_map(lambda x, r=r: pad_rows_with_last(x[r], size), batch)
        calls.append(lambda part=part, k=r.size: jax.tree_util.tree_map(lambda x: np.asarray(x)[:k], program(part)))
    return calls, rows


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
    # Counts only: traversal's own t, no smooth re-evaluation of the hits.
    table = ray_table(accel, rays)
    acc = KNearestAccumulator(slots, accel.triangles, coordinate_scale(accel, table.dtype))
    state = trace(accel, table, acc, kernel, pool_size)
    t, hit = state["t"], state["row"] >= 0
    tol = on_tol[:, None]
    on_surface = jnp.any(hit & (jnp.abs(t) <= tol), axis=-1)
    crossings = jnp.sum(hit & (t > tol), axis=-1)
    return crossings, jnp.sum(hit, axis=-1) >= slots, on_surface


_segment_crossings_jit = jax.jit(_segment_crossings, static_argnames=("slots", "kernel", "pool_size"))


@partial(jax.jit, static_argnames=("shape",))
def _plan_rows(accel, points, directions, steps, counts, shadowed, surface, origin, size, limit, shape):
    """:func:`~jaxcast.query.solid_cells.segment_plan` of ``points`` ``(M, 3)`` and
    whether each may lie within twice the near-surface tolerance of a triangle (by
    the triangles of its cell, :func:`~jaxcast.query.solid_cells.near_surface`;
    ``surface`` the table's ``(surface_cells, surface_start, surface_rows,
    triangles)``), in one program, every output row-first (``(M, ...)``) so that
    slices of the points give slices of the rows."""
    on_tol, _ = _tolerance(accel, points)
    maybe = near_surface(points, 2 * on_tol, *surface, origin, size, shape)
    own, one, one_far, one_base, own_far, own_base = segment_plan(
        points, directions, steps, counts, shadowed, origin, size, limit, shape)
    return (own.T, one.T, one_far.T, jnp.swapaxes(one_base, 0, 1), own_far.T, own_base.T, maybe)


@partial(jax.jit, static_argnames=("pool_size",))
def _nearest_side(wrapped: WithNormals, points, pool_size: int):
    """``(near, inside)`` of ``points`` ``(M, 3)``: the point is within the near-surface
    tolerance, and then the side of its nearest feature (as :func:`contains` decides
    such points)."""
    eps = float(np.finfo(points.dtype).eps)
    on_tol, own = _tolerance(wrapped.accel, points)
    sd = signed_distance_of(wrapped.accel, wrapped.normals, points, on_tol, pool_size)
    return sd < jnp.inf, sd <= 2 * eps * own


def _tabulated(wrapped, cells: SolidCells, values: np.ndarray, max_hits: int, kernel: str,
               pool_size: int) -> Containment:
    """Eager containment by the table (module :mod:`jaxcast.query.solid_cells`) of host
    points ``values`` (in the compute dtype): each of a point's three votes is read
    from its cell where the cell's count for that direction is known (and below
    ``max_hits // 2``), in one program over all points (sliced over the threads,
    :func:`num_threads`, as every later stage). Only points whose known votes fall
    short of a majority go on: one program plans their segments and tests which
    may lie within twice the near-surface tolerance of a triangle. Those take the
    side of their nearest feature, which decides them whatever their rays say: when
    they are many, before the segments, and they cast none; when few, beside the
    segments. Each other point casts one short segment to a cell known in every
    direction, which gives all three votes where it crosses no shadow; else its
    missing votes are cast one direction at a time (short segments to known cells,
    full rays where none is near), only as many as the majority needs. Points whose
    rays fill their slots take three full rays.

    Which segments a point may need is known before any is cast (a point with a
    shadow-free segment gets all its votes from it), so every segment and full ray
    is cast at once; the rounds then take the results in order, and a segment a
    point did not need is unused."""
    n, r = values.shape[0], CONTAINS_DIRECTIONS.shape[0]
    dirs = _unit_directions()
    limit = max_hits // 2
    dtype = values.dtype
    shape = tuple(int(x) for x in cells.shape)
    origin, size = cells.origin.astype(dtype), dtype.type(cells.size)
    votes = _side_by_side(_sliced(
        lambda part: table_votes(part, cells.counts, origin, size, limit, shape), values, MIN_TABLE_ROWS))
    inside = np.concatenate([v[0] for v in votes])
    rows = np.flatnonzero(np.concatenate([v[1] for v in votes]))
    undecided = np.zeros(n, bool)
    if rows.size == 0:
        return Containment(inside=jnp.asarray(inside), undecided=jnp.asarray(undecided))
    # From here on only the points short of a majority (``m`` of them).
    m = rows.size
    host = values[rows]
    steps = (np.arange(1, MAX_STEPS + 1) * cells.size).astype(dtype)
    view = traversal_view(wrapped)
    surface = (cells.surface_cells, cells.surface_start, cells.surface_rows, cells.triangles)
    directions_d = jnp.asarray(dirs, dtype)
    plan = _side_by_side(_sliced(
        lambda part: _plan_rows(view.accel, part, directions_d, steps, cells.counts, cells.shadowed,
                                surface, origin, size, limit, shape=shape), host, MIN_PLAN_ROWS))
    count, one, one_far, one_base, own_far, own_base, maybe = (
        np.concatenate(x) for x in zip(*plan))
    # Direction first: ``(D, M)`` (and ``(D, M, D)``).
    count, one, one_far, own_far, own_base = count.T, one.T, one_far.T, own_far.T, own_base.T
    one_base = np.swapaxes(one_base, 0, 1)
    free = (count >= 0) & (count < limit)
    odd = count % 2 == 1
    votes_in = np.sum(free & odd, axis=0)
    votes_out = np.sum(free & ~odd, axis=0)
    # The nearest feature's side of the points that may lie within twice the
    # near-surface tolerance of a triangle: it decides those within the tolerance,
    # whatever their rays say. Many: first, so that those cast nothing; few: beside
    # the segments.
    near_rows = np.flatnonzero(maybe)
    side_calls = _sliced(lambda part: _nearest_side(view, part, pool_size=pool_size), host[near_rows],
                         MIN_RAY_ROWS)
    near, side = np.zeros(m, bool), np.zeros(m, bool)

    def take_sides(outs):
        if outs:
            near[near_rows], side[near_rows] = (np.concatenate(x) for x in zip(*outs))

    if near_rows.size >= MIN_SEGMENT_ROWS:
        take_sides(_side_by_side(side_calls))
        side_calls = []
    # The first direction whose segment crosses no shadow.
    ok = one.any(axis=0)
    first = np.argmax(one, axis=0)
    sel = np.flatnonzero(ok & ~near)
    far = one_far[first[sel], sel]
    base = one_base[first[sel], sel].astype(np.int64)
    # Without such a segment: casts its missing directions.
    pending = np.flatnonzero(~ok & ~near)
    seg_far = np.where(free[:, pending], np.inf, own_far[:, pending].astype(np.float64))
    seg_base = np.where(free[:, pending], 0, own_base[:, pending]).astype(np.int64)
    # Every direction such a point may cast: short segments, and full rays where no
    # known cell is near (after the segments, sliced apart: they are slower).
    spec_k, spec_p = np.nonzero(~free[:, pending])
    order = np.argsort(~np.isfinite(seg_far[spec_k, spec_p]), kind="stable")
    spec_k, spec_p = spec_k[order], spec_p[order]
    short = sel.size + int(np.sum(np.isfinite(seg_far[spec_k, spec_p])))
    slots = min(SEGMENT_HITS, max_hits)
    origins = np.concatenate([host[sel], host[pending[spec_p]]])
    directions = np.concatenate([dirs[first[sel]], dirs[spec_k]]).astype(dtype)
    lengths = np.concatenate([far, seg_far[spec_k, spec_p]]).astype(dtype)
    batch = (origins, directions, lengths)
    program = partial(_segment_crossings_jit, view, slots=slots, kernel=kernel,
                      pool_size=min(pool_size, SEGMENT_POOL))
    calls, dealt = _dealt(program, batch, short, MIN_SEGMENT_ROWS)
    outs = _side_by_side(calls + side_calls)
    take_sides(outs[len(calls):])
    outs = outs[:len(calls)]
    got = None
    if outs:
        order = np.concatenate(dealt)
        got = tuple(np.empty((order.size,) + x[0].shape[1:], x[0].dtype) for x in zip(*outs))
        for g, parts in zip(got, zip(*outs)):
            g[order] = np.concatenate(parts)
    crossings, full, hit_surface = np.zeros(0, np.int64), np.zeros(0, bool), np.zeros(0, bool)
    on_surface = np.zeros(m, bool)
    retry = np.zeros(m, bool)
    if got is not None:
        crossings, full, hit_surface = (np.asarray(x) for x in got)
    if sel.size:
        c, f = crossings[:sel.size], full[:sel.size]
        retry[sel] |= f
        on_surface[sel] |= hit_surface[:sel.size]
        total = c[:, None] + base
        valid = ~f[:, None] & (total < limit)
        votes_in[sel] = np.sum(valid & (total % 2 == 1), axis=1)
        votes_out[sel] = np.sum(valid & (total % 2 == 0), axis=1)
        retry[sel] |= ~np.all(valid, axis=1)
        free[:, sel] = True
    if pending.size:
        # The segments of pending point ``p`` along direction ``k``: row ``slot[k, p]``.
        slot = np.full((r, pending.size), -1, np.int64)
        slot[spec_k, spec_p] = sel.size + np.arange(spec_k.size)

        def open_all(points):
            return ((2 * np.maximum(votes_in[points], votes_out[points]) <= r) & ~retry[points]
                    & ~np.all(free[:, points], axis=0))

        for _ in range(r):
            # Short of a majority: one missing direction of each such point, a short
            # segment before a full ray.
            open_ = open_all(pending)
            if not open_.any():
                break
            at = np.flatnonzero(open_)
            need = pending[at]
            j = np.argmin(np.where(free[:, need], np.inf, np.nan_to_num(seg_far[:, at], posinf=1e300)), axis=0)
            row = slot[j, at]
            free[j, need] = True
            f = full[row]
            retry[need] |= f
            on_surface[need] |= hit_surface[row]
            c = crossings[row] + seg_base[j, at]
            f = f | (c >= limit)
            votes_in[need] += ~f & (c % 2 == 1)
            votes_out[need] += ~f & (c % 2 == 0)
            retry[need] |= f
    decided = np.where(near, side, on_surface | (votes_in > votes_out))
    inside[rows] = decided
    full_rows = rows[retry]
    if full_rows.size:
        got = _full_rays(wrapped, jnp.asarray(values[full_rows]), max_hits, kernel, pool_size)
        inside[full_rows], undecided[full_rows] = (np.asarray(x) for x in got)
    return Containment(inside=jnp.asarray(inside), undecided=jnp.asarray(undecided))


def _one_device(points: Any) -> bool:
    return not isinstance(points, jax.Array) or len(points.sharding.device_set) == 1


# Batches at least this large use the table by default (``table=None``), so that small
# batches (single points, tests) do not pay for building it.
TABLE_MIN_POINTS = 1 << 14


def containment(accel: Any, points: Any, *, max_hits: int = 32, kernel: str = "watertight",
                pool_size: int = DEFAULT_POOL_SIZE, table: bool | None = None) -> Containment:
    """:func:`contains` with the points whose vote tied reported as ``undecided``.

    Arguments as in :func:`contains`. Returns :class:`Containment` with ``(N,)`` fields
    (the points' batch shape).
    """
    pool_size = check_query(accel, kernel, pool_size)
    max_hits = check_int("max_hits", max_hits)
    if table is not None and not isinstance(table, (bool, np.bool_)):
        raise ValueError(f"table must be None, True or False, got {table!r}")
    points, shape = flat_points("points", points)
    n = points.shape[0]
    if n == 0:
        return Containment(jnp.zeros(shape, bool), jnp.zeros(shape, bool))
    dtype = jnp.result_type(float_dtype(points), accel.triangles.coords.dtype)
    if isinstance(accel, Instances):
        inside, undecided = _instance_containment(accel, points, dtype, max_hits, kernel, pool_size)
        return unflatten(Containment(inside=inside, undecided=undecided), shape)
    wrapped = with_normals(accel)
    use_table = (n >= TABLE_MIN_POINTS) if table is None else bool(table)
    if (use_table and not is_traced(accel) and not isinstance(points, jax.core.Tracer)
            and _one_device(points)):
        # Concrete values even while a caller's jit traces (closed-over constants).
        with jax.ensure_compile_time_eval():
            cells = _solid_cells_of(accel, kernel)
            if cells is not None:
                return unflatten(_tabulated(wrapped, cells, np.asarray(points).astype(dtype, copy=False),
                                            max_hits, kernel, pool_size), shape)
    if not isinstance(points, jax.core.Tracer):
        points = jnp.asarray(points, dtype)
    inside, undecided = _full_rays(wrapped, points, max_hits, kernel, pool_size)
    return unflatten(Containment(inside=inside, undecided=undecided), shape)


def contains(accel: Any, points: Any, *, max_hits: int = 32, kernel: str = "watertight",
             pool_size: int = DEFAULT_POOL_SIZE, table: bool | None = None) -> jax.Array:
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

    The solid-cell table (:mod:`jaxcast.query.solid_cells`, ``docs/occupancy.md``):
    on an eager call (concrete accelerator and points on one device) the three rays'
    crossing counts are tabulated once per accelerator and kernel on a grid of cells
    over the mesh's box (built at the first such call and kept while the accelerator
    lives). A point in a cell whose counts are known takes its votes from the table
    without a ray; a point beyond the grid (outside the mesh's box) is outside; points
    in cells the surface (or, for an open mesh, a hole's shadow) touches cast short
    segments to known cells, or the full rays, as above. The answers are those of the
    rays (up to rounding, and except that for an open mesh a point outside the box is
    outside whatever its rays meet through a hole).

    Args:
      accel: an accelerator (:class:`jaxcast.BVH`, ...).
      points: ``(N, 3)``.
      max_hits: slots per full ray (static); a ray with at least that many crossings
        abstains. The table answers only from counts below ``max_hits // 2``.
      kernel: ``"watertight"`` (default) or ``"moller"``.
      pool_size: lanes traced at once (static).
      table: ``None`` (default): use the table for batches of at least
        :data:`TABLE_MIN_POINTS` points; ``True`` / ``False``: always / never. Inside
        ``jit`` with traced points or a traced (refit) accelerator, and for points
        sharded over several devices, there is no table: every point casts its three
        full rays.

    For :class:`~jaxcast.Instances` the solid is the union of the instances' solids
    (overlapping instances included; a reflected instance's inside is inside): each
    ray's crossings are counted per instance and the ray votes inside when some
    instance's count is odd; near the surface the nearest instance's side is its signed
    distance's, the other instances' still their rays'. A point within the tolerance
    of two instances' surfaces at once is decided by the nearer. No table is used
    (``table`` is ignored): every point casts its three full rays.

    ``points`` outside ``jit`` must be finite ``(N, 3)`` (``ValueError`` naming
    ``points`` otherwise; ``table`` other than ``None``, ``True``, ``False`` raises a
    ``ValueError`` naming it); inside ``jit`` a NaN point is outside. Not
    differentiable (the answer is discrete).
    """
    return containment(accel, points, max_hits=max_hits, kernel=kernel,
                       pool_size=pool_size, table=table).inside
