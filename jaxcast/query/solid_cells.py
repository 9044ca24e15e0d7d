"""Solid cells: the parity of each containment ray, tabulated once per accelerator on a
regular grid of cells, so :func:`jaxcast.contains` answers most points by a lookup.

For direction ``d`` (each of :data:`jaxcast.query.CONTAINS_DIRECTIONS`), the parity of the
ray from ``p`` along ``d`` changes only where ``p`` crosses the surface, or, for a mesh
with boundary edges (holes, open sheets), where the ray sweeps over such an edge: on
the *shadow* of the boundary, the boundary swept backwards along ``-d``. A cell touched
by neither (conservatively: a separating-axis test of each triangle against the cell
grown by ``MARGIN``; the shadow sampled every half cell and grown by one cell) is
*clear* for ``d``: every point in it has the same parity, and the same crossing count
up to silhouettes.

The parity of a clear cell's centre ``c`` is that of ``c``'s ray: the crossings of a
segment ``c -> c + m h d`` (``h`` the cell size, ``m >= 1`` the first step that lands in
another clear cell, or leaves the grid) plus the parity of the cell it lands in. Where
no surface cell is within one cell of the segment it crosses nothing; otherwise it is
cast (:func:`jaxcast.count_hits`). Summing along these chains (slab by slab) gives
every clear cell's crossing count; a chain that meets an unclear cell within
:data:`MAX_STEPS` steps, or a segment that fills its slots, leaves its cells unknown.
The grid has two spare cells around the mesh's box: a ray that leaves the grid leaves
the box and crosses nothing more.

The table also lists, per surface cell, the triangles that meet it: a triangle within
a tiny distance of a point meets the point's cell, so a point whose cell's triangles
all lie farther (by their planes and boxes, :func:`near_surface`) is not near the
surface, and needs no nearest-feature search.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["SolidCells", "solid_cells", "table_votes", "segment_plan", "near_surface", "GRID_CELLS",
           "MAX_STEPS", "SEGMENT_HITS", "NEAR_SLOTS"]

# Cells along the longest side of the mesh's box: twice the square root of the
# triangle count (surface cells then number about a few per triangle), within these
# bounds. Points in the shell of surface cells still cast (short) rays; the table's
# build time and memory grow with the cube.
GRID_CELLS = (32, 256)
# Steps of one cell a chain (or a point's segment) takes to reach a clear cell.
MAX_STEPS = 8
# Slots of the segments' crossing counts: a segment a few cells long crosses few sheets.
SEGMENT_HITS = 8
# Triangles of a surface cell a point's near-surface test reads: a point in a cell that
# more triangles meet is taken as near the surface (its nearest feature is found).
NEAR_SLOTS = 16
# Spare cells around the mesh's box, and the grid's offset from the box (a fraction of
# a cell, so cell centres do not line up with a CAD mesh's round coordinates).
PAD_CELLS = 2
OFFSET = 0.381966
# Margin around each cell, in cells, within which a triangle marks it: far above the
# rounding of points and coordinates, so a point near a cell's side is in either.
MARGIN = 0.05
# (Triangle, cell) pairs the surface-cell test takes at once, and swept points the
# shadow takes at once: chunks of a few MB, whose memory is reused from chunk to chunk
# (larger temporaries come fresh from the system each time, and zeroing their pages
# took most of the surface cells' time).
PAIR_CHUNK = 1 << 16
SWEEP_CHUNK = 1 << 18


class SolidCells(NamedTuple):
    """Per-cell crossing counts of the containment rays: the grid's geometry on the host,
    the tables on the default device.

    Attributes:
      origin: ``(3,)`` float64 corner of cell ``(0, 0, 0)``.
      size: the cells' side ``h``.
      shape: ``(3,)`` cells per axis.
      counts: ``(X * Y * Z, D)`` int8, by flat cell index (a cell's counts side by
        side: one memory access): crossings of the ray along direction ``k`` from the
        cell's centre (capped at 127); ``-1`` where the cell is not clear for that
        direction or its chain is unknown. On the default device, as ``shadowed``.
      shadowed: ``(ceil(X Y Z / 8),)`` uint8, the bits (little-endian, by flat cell
        index) of the shadows of every direction grown by one more cell (a segment
        whose samples avoid it crosses no shadow); ``None`` for a mesh without
        boundary edges.
      surface_cells: ``(S,)`` int32, the flat indices of the surface cells, ascending.
      surface_start: ``(S + 1,)`` int32: surface cell ``s``'s triangles are
        ``surface_rows[surface_start[s]:surface_start[s + 1]]``.
      surface_rows: ``(P,)`` int32 rows of ``triangles``, by surface cell.
      triangles: ``(F, 9)`` the mesh's triangles (the coordinates' dtype).
    """

    origin: np.ndarray
    size: float
    shape: np.ndarray
    counts: jax.Array
    shadowed: jax.Array | None
    surface_cells: jax.Array
    surface_start: jax.Array
    surface_rows: jax.Array
    triangles: jax.Array

    def cell_of(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(flat index, in grid)`` of the cells of ``points`` ``(N, 3)``."""
        ijk = np.floor((np.asarray(points, np.float64) - self.origin) / self.size).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < self.shape), axis=1)
        flat = (ijk[:, 0] * self.shape[1] + ijk[:, 1]) * self.shape[2] + ijk[:, 2]
        return np.where(inside, flat, 0), inside

    def is_shadowed(self, flat: np.ndarray) -> np.ndarray:
        """Whether the cells of flat indices ``flat`` are shadowed (all False without
        boundary edges)."""
        if self.shadowed is None:
            return np.zeros(np.shape(flat), bool)
        return (np.asarray(self.shadowed)[flat >> 3] >> (flat & 7)) & 1 == 1


def _surface_cells(tri: np.ndarray, origin: np.ndarray, h: float, shape: np.ndarray):
    """``(marked, cells, rows)``: ``shape`` bool, the cells (grown by ``MARGIN``) that a
    triangle meets (separating axis test: the cell's axes, the triangle's normal, and
    the nine edge x axis crossings), and each (cell, triangle) pair that meets: flat
    cell indices and triangle rows, ``(P,)`` each."""
    margin = MARGIN * h
    lo = np.floor((tri.min(axis=1) - margin - origin) / h).astype(np.int64)
    hi = np.floor((tri.max(axis=1) + margin - origin) / h).astype(np.int64)
    lo, hi = np.clip(lo, 0, shape - 1), np.clip(hi, 0, shape - 1)
    span = hi - lo + 1
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(length > 0, n / np.where(length > 0, length, 1), 0)
    reach = (h / 2 + margin) * np.abs(n).sum(axis=1)
    offset = np.einsum("ij,ij->i", n, tri[:, 0])
    marked = np.zeros(int(np.prod(shape)), bool)
    pair_cells, pair_rows = [], []
    per_tri = np.prod(span, axis=1)
    total = np.cumsum(per_tri)
    start = 0
    while start < len(tri):  # chunks of about PAIR_CHUNK (triangle, cell) pairs
        stop = max(int(np.searchsorted(total, total[start] - per_tri[start] + PAIR_CHUNK, "right")), start + 1)
        rows = np.arange(start, stop)
        start = stop
        rep = np.repeat(rows, per_tri[rows])
        first = np.cumsum(per_tri[rows]) - per_tri[rows]
        local = np.arange(rep.size) - np.repeat(first, per_tri[rows])
        sy, sz = span[rep, 1], span[rep, 2]
        ijk = lo[rep] + np.stack([local // (sy * sz), (local // sz) % sy, local % sz], axis=1)
        centre = origin + (ijk + 0.5) * h
        near = np.abs(np.einsum("ij,ij->i", n[rep], centre) - offset[rep]) <= reach[rep]
        rep, ijk, centre = rep[near], ijk[near], centre[near]
        # The separating axes edge x cell axis (the box's axes and the plane's are
        # tested above): what is left meets the grown cell.
        corners = tri[rep] - centre[:, None, :]  # (P, 3, 3) relative to the cell's centre
        # By component (corner v, axis i): (P,) arrays, no (P, 3, 3) temporaries.
        c = [[np.ascontiguousarray(corners[:, v, i]) for i in range(3)] for v in range(3)]
        meets = np.ones(rep.size, bool)
        for e in range(3):
            edge = [c[(e + 1) % 3][i] - c[e][i] for i in range(3)]
            for k in range(3):
                # The axis edge x unit vector k: edge[j] at i, -edge[i] at j, 0 at k.
                i, j = (k + 1) % 3, (k + 2) % 3
                p0, p1, p2 = (c[v][i] * edge[j] + c[v][j] * -edge[i] for v in range(3))
                r = (h / 2 + margin) * (np.abs(edge[j]) + np.abs(edge[i]))
                meets &= ((np.minimum(np.minimum(p0, p1), p2) <= r)
                          & (np.maximum(np.maximum(p0, p1), p2) >= -r))
        flat = np.ravel_multi_index(ijk[meets].T, tuple(shape))
        marked[flat] = True
        pair_cells.append(flat)
        pair_rows.append(rep[meets])
    return (marked.reshape(tuple(shape)), np.concatenate(pair_cells or [np.zeros(0, np.int64)]),
            np.concatenate(pair_rows or [np.zeros(0, np.int64)]))


def _grown(mask: np.ndarray) -> np.ndarray:
    """``mask`` dilated by one cell in its 26-neighbourhood."""
    out = mask.copy()
    for axis in range(3):
        grown = out.copy()
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis], hi[axis] = slice(None, -1), slice(1, None)
        grown[tuple(lo)] |= out[tuple(hi)]
        grown[tuple(hi)] |= out[tuple(lo)]
        out = grown
    return out


def _boundary_edges(tri: np.ndarray) -> np.ndarray:
    """``(B, 2, 3)`` edges shared by an odd number of triangles (vertices at equal
    positions are one): the rims of holes and open sheets."""
    from ..geometry import welded_ids

    vid = welded_ids(tri.reshape(-1, 9))
    a, b = vid, np.roll(vid, -1, axis=1)
    key = np.stack([np.minimum(a, b), np.maximum(a, b)], axis=-1).reshape(-1, 2)
    _, first, count = np.unique(key, axis=0, return_index=True, return_counts=True)
    odd = first[count % 2 == 1]
    corners = tri.reshape(-1, 3)
    rows = np.repeat(np.arange(len(tri)) * 3, 3)
    nxt = rows + (np.arange(vid.size) + 1) % 3
    this = np.arange(vid.size)
    return np.stack([corners[this[odd]], corners[nxt[odd]]], axis=1)


def _shadow(edges: np.ndarray, direction: np.ndarray, origin, h, shape) -> np.ndarray:
    """``shape`` bool: cells the boundary ``edges`` swept along ``-direction`` meet
    (samples every half cell, dilated by one)."""
    marked = np.zeros(tuple(shape), bool)
    if len(edges) == 0:
        return marked
    reach = np.linalg.norm(shape * h) + h
    sweep = np.arange(0, reach, h / 2)
    steps = np.maximum(np.ceil(np.linalg.norm(edges[:, 1] - edges[:, 0], axis=1) / (h / 2)), 1).astype(int)
    rep = np.repeat(np.arange(len(edges)), steps + 1)
    s = (np.arange(rep.size) - np.repeat(np.cumsum(steps + 1) - (steps + 1), steps + 1)) / steps[rep]
    samples = edges[rep, 0] + s[:, None] * (edges[rep, 1] - edges[rep, 0])
    per = max(1, SWEEP_CHUNK // len(sweep))
    for chunk in range(0, len(samples), per):
        pts = samples[chunk:chunk + per]
        q = (pts[:, None, :] - sweep[None, :, None] * direction).reshape(-1, 3)
        ijk = np.floor((q - origin) / h).astype(np.int64)
        ok = np.all((ijk >= 0) & (ijk < shape), axis=1)
        marked[tuple(ijk[ok].T)] = True
    return _grown(marked)


def _overlap(offset, shape) -> tuple | None:
    """``(src, dst)``: the region (tuples of slices) of cells ``c + offset`` and of the
    cells ``c`` they are read for, where both lie in a grid of ``shape``; ``None`` where
    no cell has its ``c + offset`` in the grid."""
    src, dst = [], []
    for o, n in zip(offset, shape):
        o = int(o)
        if abs(o) >= n:
            return None
        src.append(slice(max(o, 0), n + min(o, 0)))
        dst.append(slice(max(-o, 0), n - max(o, 0)))
    return tuple(src), tuple(dst)


def _shifted_into(out: np.ndarray, mask: np.ndarray, offset, fill: bool) -> tuple:
    """``out[c] = mask[c + offset]`` for every cell ``c`` (``fill`` beyond the grid), in
    place; returns the region (a tuple of slices) of the cells ``c`` whose ``c +
    offset`` lies in the grid (empty where none does)."""
    out.fill(fill)
    region = _overlap(offset, mask.shape)
    if region is None:
        return (slice(0, 0),) * 3
    out[region[1]] = mask[region[0]]
    return region[1]


def _or_shifted(out: np.ndarray, mask: np.ndarray, offset) -> None:
    """``out[c] |= mask[c + offset]`` for every cell ``c`` (nothing beyond the grid), in
    place: no grid-sized temporary."""
    region = _overlap(offset, mask.shape)
    if region is not None:
        out[region[1]] |= mask[region[0]]


def _walk(direction: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """From a cell's centre along unit ``direction`` (in cells): ``landing[m - 1]``, the
    offset of the cell ``m`` cells on; ``passed``, the offsets of every cell the segment
    to ``steps`` cells on passes (sampled finely; the cells' margin covers what falls
    between samples), and ``reached``, the first ``m`` whose segment passes each. The
    same for every cell: all start at centres."""
    samples = 4096
    t = np.linspace(0, steps, samples * steps + 1)
    cells = np.floor(0.5 + t[:, None] * direction[None, :]).astype(np.int64)
    landing = np.floor(0.5 + np.arange(1, steps + 1)[:, None] * direction[None, :]).astype(np.int64)
    # The walk moves one way along each axis, so each cell's samples form one run.
    first = np.flatnonzero(np.r_[True, np.any(cells[1:] != cells[:-1], axis=1)])
    reached = np.maximum(-(-first // samples), 1)
    return landing, cells[first], reached


def _chains(clear: np.ndarray, surface: np.ndarray, direction: np.ndarray):
    """For each clear cell: ``(steps, successor)``, the first step ``m <= MAX_STEPS``
    that lands in a clear cell (``successor`` its flat index) or leaves the grid
    (``-1``); ``steps = -1`` where none (the cell casts a full ray); and ``cast``,
    whether its segment passes a surface cell (else it crosses nothing)."""
    shape = clear.shape
    landing, passed, reached = _walk(direction, MAX_STEPS)
    strides = np.array([shape[1] * shape[2], shape[2], 1])
    steps = np.zeros(shape, np.int8)
    cast = np.zeros(shape, bool)
    leaves = np.zeros(shape, bool)  # the landing cell lies beyond the grid
    # Whether the segment to step m passes a surface cell: the walk to step m passes
    # the cells of the walk to step m - 1 and more, so the union grows by the new ones.
    hits_surface = np.zeros(shape, bool)
    # Grid-sized scratch arrays written in place: a fresh temporary per operation costs
    # its page faults again on a first call.
    into, scratch = np.empty(shape, bool), np.empty(shape, bool)
    for m in range(1, MAX_STEPS + 1):
        beyond = _shifted_into(into, clear, landing[m - 1], True)
        into &= clear
        np.equal(steps, 0, out=scratch)
        into &= scratch
        steps[into] = m
        # Cells whose landing cell lies beyond the grid.
        scratch.fill(True)
        scratch[beyond] = False
        scratch &= into
        leaves |= scratch
        for v in passed[reached == m]:
            _or_shifted(hits_surface, surface, v)
        np.logical_and(into, hits_surface, out=scratch)
        cast |= scratch
    # A cell's successor is its landing cell: its index plus its step's flat offset, in
    # int32 (grids have at most 2**24 cells). Most cells land one step on, so all start
    # there and the others are moved (a gather of the offsets by the steps would
    # convert the steps to 64-bit indices).
    offset = (landing @ strides).astype(np.int32)
    succ = np.arange(clear.size, dtype=np.int32).reshape(shape)
    succ += offset[0]
    for m in range(2, MAX_STEPS + 1):
        np.equal(steps, m, out=scratch)
        succ[scratch] += offset[m - 1] - offset[0]
    np.less_equal(steps, 0, out=scratch)
    scratch |= leaves
    succ[scratch] = -1
    # No clear cell within reach (a ray running along the surface): a full ray.
    stuck = clear & (steps == 0)
    steps[stuck], cast[stuck] = -1, True
    return steps, succ, cast


def _slab(shape: tuple, axis: int, i: int) -> np.ndarray:
    """Flat indices of the cells whose coordinate along ``axis`` is ``i``."""
    strides = (shape[1] * shape[2], shape[2], 1)
    a, b = [k for k in range(3) if k != axis]
    return (i * strides[axis] + np.arange(shape[a])[:, None] * strides[a]
            + np.arange(shape[b])[None, :] * strides[b]).reshape(-1)


def _chain_counts(clear: np.ndarray, steps: np.ndarray, succ: np.ndarray,
                  cast_count: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """``(X*Y*Z,)`` int8 crossings of the ray from each clear cell's centre (``-1``
    where unknown): the segments' counts summed along the chains (saturating at 127).
    ``cast_count`` holds each cell's segment count (0 where not cast, ``-1`` where the
    segment filled its slots).

    A cell's successor lies at least one cell farther along the direction's largest
    component (each step of a unit direction moves more than half a cell along it), so
    the sums are taken one slab of cells across that axis at a time, from the far end:
    every successor's sum is final before its predecessors read it."""
    shape = clear.shape
    value = np.maximum(cast_count.reshape(-1), 0).astype(np.int16)  # sums saturate at 127
    known = (clear & (steps != 0)).reshape(-1) & (cast_count.reshape(-1) >= 0)
    nxt = succ.reshape(-1)
    axis = int(np.argmax(np.abs(direction)))
    for i in (range(shape[axis] - 1, -1, -1) if direction[axis] > 0 else range(shape[axis])):
        slab = _slab(shape, axis, i)
        slab = slab[nxt[slab] >= 0]
        to = nxt[slab]
        value[slab] = np.minimum(value[slab] + value[to], 127)
        known[slab] &= known[to]
    return np.where(known, value, -1).astype(np.int8)


def solid_cells(coords: np.ndarray, directions: np.ndarray, cast, cells: int | None = None) -> SolidCells | None:
    """The :class:`SolidCells` of the triangles ``coords`` ``(F, 9)`` (padding rows
    excluded) for unit ``directions`` ``(D, 3)``, ``cells`` along the longest side of
    their box (default: from :data:`GRID_CELLS`); ``None`` for a mesh with no extent.

    ``cast(origins (M, 3), directions (M, 3), lengths (M,))`` returns ``(M,)`` distinct
    crossings of the segments (saturating at :data:`SEGMENT_HITS`).
    """
    coords = np.asarray(coords)
    tri = coords.astype(np.float64).reshape(-1, 3, 3)
    lo, hi = tri.min(axis=(0, 1)), tri.max(axis=(0, 1))
    extent = float(np.max(hi - lo))
    if not np.isfinite(extent) or extent <= 0:
        return None
    if cells is None:
        cells = int(np.clip(2 * np.sqrt(len(tri)), *GRID_CELLS))
    h = extent / cells
    origin = lo - (PAD_CELLS + OFFSET) * h
    shape = np.floor((hi - origin) / h).astype(np.int64) + PAD_CELLS + 1
    surface, pair_cells, pair_rows = _surface_cells(tri, origin, h, shape)
    edges = _boundary_edges(tri)
    directions = np.asarray(directions, np.float64)
    plans = []
    shadowed = np.zeros(tuple(shape), bool) if len(edges) else None
    for d in directions:
        shadow = _shadow(edges, d, origin, h, shape)
        if shadowed is not None:
            shadowed |= shadow
        clear = ~(surface | shadow)
        plans.append((clear,) + _chains(clear, surface, d))
    # One cast for the segments of every direction (one compiled program).
    rows = [np.flatnonzero(plan[3]) for plan in plans]
    origins = np.concatenate([origin + (np.stack(np.unravel_index(r, tuple(shape)), axis=1) + 0.5) * h
                              for r in rows])
    dirs = np.concatenate([np.broadcast_to(d, (r.size, 3)) for d, r in zip(directions, rows)])
    steps = np.concatenate([plan[1].reshape(-1)[r] for plan, r in zip(plans, rows)])
    lengths = np.where(steps > 0, steps * h, np.inf)
    got = cast(origins, dirs, lengths) if lengths.size else np.zeros(0, np.int64)
    counts = np.empty((len(directions),) + tuple(shape), np.int8)
    start = 0
    for k, (plan, r) in enumerate(zip(plans, rows)):
        clear, steps, succ, _ = plan
        cast_count = np.zeros(clear.size, np.int8)  # at most SEGMENT_HITS, or -1
        part = got[start:start + r.size]
        start += r.size
        cast_count[r] = np.where(part >= SEGMENT_HITS, -1, part)
        counts[k] = _chain_counts(clear, steps, succ, cast_count, directions[k]).reshape(tuple(shape))
    # Queries read the table on the device.
    counts = jax.device_put(np.ascontiguousarray(counts.reshape(len(directions), -1).T))
    if shadowed is not None:
        shadowed = jax.device_put(np.packbits(_grown(shadowed).reshape(-1), bitorder="little"))
    # The triangles of each surface cell, for the near-surface test of its points.
    order = np.argsort(pair_cells, kind="stable")
    cell_ids, start = np.unique(pair_cells[order], return_index=True)
    return SolidCells(origin=origin, size=h, shape=shape, counts=counts, shadowed=shadowed,
                      surface_cells=jax.device_put(cell_ids.astype(np.int32)),
                      surface_start=jax.device_put(np.append(start, order.size).astype(np.int32)),
                      surface_rows=jax.device_put(pair_rows[order].astype(np.int32)),
                      triangles=jax.device_put(np.ascontiguousarray(coords.reshape(-1, 9))))


# Queries on the device: one program over every point, one over the few points the
# table leaves to segments (padded to a size bucket by the caller).

def _cells_of(points, origin, size, shape):
    """``(flat, in_grid)`` of ``points`` ``(..., 3)`` (their dtype), as
    :meth:`SolidCells.cell_of`."""
    grid = jnp.asarray(shape, jnp.int32)
    ijk = jnp.floor((points - origin) / size)
    in_grid = jnp.all((ijk >= 0) & (ijk < grid), axis=-1)
    ijk = jnp.clip(ijk, 0, grid - 1).astype(jnp.int32)
    flat = (ijk[..., 0] * shape[1] + ijk[..., 1]) * shape[2] + ijk[..., 2]
    return jnp.where(in_grid, flat, 0), in_grid


@partial(jax.jit, static_argnames=("shape",))
def table_votes(points, counts, origin, size, limit, shape):
    """``(inside, short)`` ``(N,)`` of ``points`` ``(N, 3)`` from the table: the
    majority of the votes read from their cells' counts ``(cells, D)`` (known and
    below ``limit``), and whether those votes fall short of a majority (the point
    needs rays). Points beyond the grid are outside, short of nothing."""
    flat, in_grid = _cells_of(points, origin, size, shape)
    count = counts[flat].astype(jnp.int32)
    free = (count >= 0) & (count < limit)
    votes_in = jnp.sum(free & (count % 2 == 1), axis=1)
    votes_out = jnp.sum(free & (count % 2 == 0), axis=1)
    inside = in_grid & (2 * votes_in > counts.shape[1])
    return inside, in_grid & (2 * jnp.maximum(votes_in, votes_out) <= counts.shape[1])


@partial(jax.jit, static_argnames=("shape",))
def segment_plan(points, directions, steps, counts, shadowed, origin, size, limit, shape):
    """Short segments from ``points`` ``(M, 3)`` along each of ``directions`` ``(D, 3)``,
    to cells ``steps`` ``(S,)`` (``h, 2h, .., S h``) on. Returns ``own (D, M)``, the
    counts of the points' own cells, and for every direction ``j``:

    - ``one (D, M) bool, one_far (D, M), one_base (D, M, D)``: the first landing cell
      known (below ``limit``) in every direction, or beyond the grid (counts 0), and
      its counts; ``one`` where there is one and the segment's samples (every quarter
      cell) meet no ``shadowed`` cell (packed bits, or ``None``);
    - ``own_far (D, M), own_base (D, M)``: the first landing cell known in direction
      ``j`` (or beyond the grid), and that count; ``inf`` and 0 where none.
    """
    pick = jnp.arange(points.shape[0])
    own = counts[_cells_of(points, origin, size, shape)[0]].T.astype(jnp.int32)

    def first(good, flat, in_grid):
        at = jnp.argmax(good, axis=1)
        found = good[pick, at]
        return (jnp.where(found, steps[at], jnp.inf), flat[pick, at],
                in_grid[pick, at] & found)

    one, one_far, one_base, own_far, own_base = [], [], [], [], []
    for j in range(directions.shape[0]):
        samples = points[:, None, :] + steps[None, :, None] * directions[j]
        flat, in_grid = _cells_of(samples, origin, size, shape)
        c = counts[flat].astype(jnp.int32)
        known = (c >= 0) & (c < limit)
        far, at, land = first(~in_grid | jnp.all(known, axis=-1), flat, in_grid)
        ok = jnp.isfinite(far)
        if shadowed is not None:
            reach = jnp.where(ok, far, 0)
            quarter = jnp.arange(4 * steps.shape[0] + 1, dtype=points.dtype) * (size / 4)
            t = jnp.minimum(quarter[None, :], reach[:, None])
            sflat, sin = _cells_of(points[:, None, :] + t[:, :, None] * directions[j], origin, size, shape)
            hit = sin & ((shadowed[sflat >> 3] >> (sflat & 7).astype(jnp.uint8)) & 1 == 1)
            ok &= ~jnp.any(hit, axis=1)
        one.append(ok)
        one_far.append(far)
        one_base.append(jnp.where(land[:, None], counts[at].astype(jnp.int32), 0))
        far, at, land = first(~in_grid | known[..., j], flat, in_grid)
        own_far.append(far)
        own_base.append(jnp.where(land, counts[at, j].astype(jnp.int32), 0))
    return (own, jnp.stack(one), jnp.stack(one_far), jnp.stack(one_base), jnp.stack(own_far),
            jnp.stack(own_base))


def near_surface(points, reach, surface_cells, surface_start, surface_rows, triangles, origin, size,
                 shape, slots: int = NEAR_SLOTS):
    """(Inside jit.) ``(M,)`` bool: some triangle may lie within ``reach`` ``(M,)`` of
    ``points`` ``(M, 3)``; False only where none does. The arrays are
    :class:`SolidCells`' fields.

    A triangle closer than ``reach`` has its plane and its box closer than ``reach``,
    and meets the point's cell (grown by ``MARGIN``) where ``reach`` is far below the
    margin: the planes and boxes of the triangles meeting the point's cell are tested. A point in a cell
    with more than ``slots`` triangles, near a degenerate triangle, or whose ``reach``
    exceeds a quarter of the margin, counts as near."""
    flat, in_grid = _cells_of(points, origin, size, shape)
    at = jnp.minimum(jnp.searchsorted(surface_cells, flat), surface_cells.shape[0] - 1)
    found = in_grid & (surface_cells[at] == flat)
    first = surface_start[at]
    count = jnp.where(found, surface_start[at + 1] - first, 0)
    slot = jnp.arange(slots, dtype=first.dtype)
    rows = surface_rows[jnp.minimum(first[:, None] + slot, surface_rows.shape[0] - 1)]
    v = triangles[rows].astype(points.dtype).reshape(points.shape[0], slots, 3, 3)
    normal = jnp.cross(v[:, :, 1] - v[:, :, 0], v[:, :, 2] - v[:, :, 0])
    offset = jnp.abs(jnp.sum(normal * (points[:, None, :] - v[:, :, 0]), axis=-1))
    reach = reach[:, None]
    # The triangle's plane and its box (grown by reach) must both hold the point.
    close = ((offset <= reach * jnp.linalg.norm(normal, axis=-1))
             & jnp.all(points[:, None, :] >= jnp.min(v, axis=2) - reach[..., None], axis=-1)
             & jnp.all(points[:, None, :] <= jnp.max(v, axis=2) + reach[..., None], axis=-1))
    wide = reach[:, 0] > (MARGIN / 4) * size
    return wide | (count > slots) | jnp.any(close & (slot[None, :] < count[:, None]), axis=1)
