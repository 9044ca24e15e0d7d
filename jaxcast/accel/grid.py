"""Uniform voxel grid: cell lists built on the host, 3D DDA traversal in JAX.

The mesh's bounding box is cut into ``nx * ny * nz`` cells. Each cell lists the
triangles that overlap it (``overlap="triangle"``, the default: the triangle/box
separating-axis test of Akenine-Möller 2001) or whose bounding box overlaps it
(``overlap="box"``). A ray walks the cells it pierces front to back with the 3D DDA of
Amanatides and Woo, "A Fast Voxel Traversal Algorithm for Ray Tracing" (1987).

Layout:

=====================  ==================  ==========================================
array                  shape, dtype        meaning
=====================  ==================  ==========================================
``cell_offsets``       (C+1,) int32        CSR offsets, cell ``c = ix + nx*(iy + ny*iz)``
``cell_tris``          (R,) int32          triangle rows, cell after cell
``triangles.coords``   (F, 9) float        triangles in input face order
``triangles.prim``     (F,) int32          input face index of each row (identity)
``lower``              (3,) float          grid box's low corner
``upper``              (3,) float          grid box's high corner
``cell_size``          (3,) float          cell extent per axis
``cells``              (3,) int32          cells per axis ``nx ny nz`` (the resolution)
``occupied``           (K,) int32          summed-volume table of nonempty cells,
                                           ``K = (nx+1)(ny+1)(nz+1)``; entry
                                           ``x + (nx+1)(y + (ny+1) z)`` counts the
                                           nonempty cells below ``x, y, z``
=====================  ==================  ==========================================

Traversal reads the resolution from ``cells`` (an array), so the padded traversal view
(:meth:`Grid.traversal_view`) of any grid of similar size shares one compiled program.

Robustness. Triangles are listed in every cell they overlap after the cell was grown
by ``margin`` on every side (a small fraction of a cell, and at least about 100
float32 ulps of the scene's coordinates), so rounding in the DDA's cell choice, in the
hit point and in the listing test never drops a triangle a ray meets. A ray lying
exactly in a cell plane (a zero direction component) stays in one column of cells;
triangles on that plane are listed on both sides.

Early exit (the voxel-membership rule). A hit found while visiting a cell is kept, but
the walk stops only once the nearest hit so far lies before the point where the ray
enters the next cell. A triangle that spans cells 1 and 2 and is hit inside cell 2 so
cannot end the search in cell 1 while a nearer triangle waits in cell 2; this is the
rule "a hit counts only if it lies in the current cell (closed)", applied to the
walk's stopping test rather than to the triangle test. Keeping the hit also means a
triangle is never lost to rounding at a cell boundary (it need not be met again in
the next cell), so ``test_triangles``' ``limit`` is not needed here.

Point queries (closest point, distance) visit the cells nearest first through an
implicit binary tree of cell ranges: the whole grid is halved across its longest axis
(in cells), each half again, down to single cells. Of a range's two halves, those
that hold a nonempty cell (counted from ``occupied`` in eight reads) and whose box,
grown by the margin, lies within the best squared distance so far are visited nearer
half first, the farther one pushed on a fixed stack of ``3 * 10`` entries per lane
(at most ten halvings per axis at 1024 cells). A popped range whose box lies beyond
the best distance is skipped; a single cell's triangles are tested one per iteration
while the walk goes on. The walk stops when the stack is empty: every range left
unvisited lies farther than the nearest triangle found, and since the nearest point
of every triangle lies in a cell that lists it, the answer is exact. A point outside
the grid box needs nothing else (the boxes' distances include the way to the grid),
and a far point descends straight to the cells facing it, as in a BVH, instead of
growing shells of cells around it (whose lower bounds, seen from afar, barely grow).
"""

from __future__ import annotations

import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .. import kernels
from .._pytree import pytree_dataclass, replace, static_field
from ..geometry import Mesh, TriangleTable, float_dtype
from .._checks import check_int
from .base import BuildInfo, accepts_meshes, check_build_mesh, gather_rows, select_lanes
from .cells import CellListed, check_overlap, list_cells, listing_margin, scene_box
from .stack import NO_NODE, pop_within, read_slot, restart_counters, write_slot

__all__ = ["Grid", "default_resolution"]

MAX_RESOLUTION = 1024
# The default resolution's most cells per axis (256^3 cells of offsets: 64 MiB).
MAX_DEFAULT_RESOLUTION = 256
MAX_CELLS = 2**27  # offsets alone are then 512 MiB
# Point walk: a cell range is two int32, its low and high (inclusive) cells packed at
# _AXIS_BITS per axis; halving 1024 cells takes 10 steps, so a path down to one cell
# pushes at most 3 * _AXIS_BITS ranges.
_AXIS_BITS = (MAX_RESOLUTION - 1).bit_length()
_AXIS_MASK = (1 << _AXIS_BITS) - 1
_RANGE_STACK = 3 * _AXIS_BITS
_POPS_PER_STEP = 2  # stack entries a lane may skip (or pop) in one iteration
# What the point walk keeps of a cell range (current and stacked), see Grid's state.
_RANGE_FIELDS = ("lo", "hi", "count", "d2")


def default_resolution(num_triangles: int, extent: np.ndarray) -> tuple:
    """pbrt-v1's heuristic: about ``3 * cbrt(F)`` cells along the longest axis, cubic-ish
    cells, each axis clamped to [1, :data:`MAX_DEFAULT_RESOLUTION`]."""
    extent = np.asarray(extent, np.float64)
    per_unit = 3.0 * np.cbrt(num_triangles) / extent.max()
    return tuple(int(x) for x in np.clip(np.round(extent * per_unit), 1, MAX_DEFAULT_RESOLUTION))


def _resolution(resolution: Any, num_triangles: int, extent: np.ndarray) -> tuple:
    if resolution is None:
        return default_resolution(num_triangles, extent)
    if isinstance(resolution, (int, np.integer)):
        # An int is the cell count along the longest axis; the others follow with
        # near-cubic cells.
        resolution = check_int("resolution", resolution, 1, MAX_RESOLUTION)
        per_unit = resolution / extent.max()
        return tuple(int(x) for x in np.clip(np.round(extent * per_unit), 1, resolution))
    try:
        res = tuple(resolution)
    except TypeError:
        raise ValueError(f"resolution must be None, an int or (nx, ny, nz), got {resolution!r}") from None
    if len(res) != 3:
        raise ValueError(f"resolution must be None, an int or three ints, got {resolution!r}")
    return tuple(check_int(f"resolution[{axis}]", r, 1, MAX_RESOLUTION) for axis, r in enumerate(res))


def _occupied_table(offsets: np.ndarray, shape: tuple) -> np.ndarray:
    """``((nx+1)(ny+1)(nz+1),)`` int32 summed-volume table of the nonempty cells of a
    grid with CSR ``offsets`` and ``shape`` cells: entry ``x + (nx+1)(y + (ny+1) z)``
    counts the nonempty cells with indices below ``x``, ``y`` and ``z``."""
    nx, ny, nz = shape
    nonempty = (np.diff(offsets) > 0).reshape(nz, ny, nx).astype(np.int64)
    table = np.zeros((nz + 1, ny + 1, nx + 1), np.int64)
    table[1:, 1:, 1:] = nonempty.cumsum(axis=0).cumsum(axis=1).cumsum(axis=2)
    return table.reshape(-1).astype(np.int32)


def _pack(x: jax.Array, y: jax.Array, z: jax.Array) -> jax.Array:
    """One int32 for cell ``(x, y, z)`` (each below 2**_AXIS_BITS)."""
    return x | (y << _AXIS_BITS) | (z << (2 * _AXIS_BITS))


def _unpack(packed: jax.Array) -> tuple:
    """``(x, y, z)`` of :func:`_pack`."""
    return packed & _AXIS_MASK, (packed >> _AXIS_BITS) & _AXIS_MASK, packed >> (2 * _AXIS_BITS)


# --- the grid ---------------------------------------------------------------------------
@pytree_dataclass
class Grid(CellListed):
    """A uniform voxel grid over a triangle mesh.

    Build with :meth:`Grid.build`; query with :func:`jaxcast.closest_hit`,
    :func:`jaxcast.any_hit`, :func:`jaxcast.closest_point` and the other queries. The
    layout and both walks (rays, points) are described in this module's docstring.
    """

    # Besides the fields of CellListed (triangles, margin, faces, anchor):
    cell_offsets: jax.Array  # (C+1,) int32
    cell_tris: jax.Array  # (R,) int32
    lower: jax.Array  # (3,)
    upper: jax.Array  # (3,)
    cell_size: jax.Array  # (3,)
    cells: jax.Array  # (3,) int32: the resolution (data: grids of any shape share programs)
    occupied: jax.Array  # ((nx+1)(ny+1)(nz+1),) int32 summed-volume table of nonempty cells
    cells_per_step: int = static_field()

    @classmethod
    @accepts_meshes
    def build(cls, mesh: Mesh, resolution: Any = None, *, overlap: str = "triangle",
              cells_per_step: int = 2) -> "Grid":
        """Build on the host (NumPy, vectorized over (cell, triangle) pairs).

        Args:
          mesh: a :class:`jaxcast.Mesh` (concrete vertices).
          resolution: cells per axis. ``None``: :func:`default_resolution` (about
            ``3 * cbrt(F)`` along the longest axis, as pbrt-v1). An int ``n``: ``n``
            cells along the longest axis, near-cubic cells. ``(nx, ny, nz)``: exactly
            that. Each in [1, 1024], at most 2^27 cells.
          overlap: ``"triangle"`` lists a triangle in the cells it overlaps (SAT),
            ``"box"`` in the cells its bounding box overlaps (more references, faster
            build).
          cells_per_step: cells the walk may advance per loop iteration while the
            cells it enters are empty (1 to 8).

        Raises ``ValueError`` naming the argument for bad parameters.
        """
        check_build_mesh(mesh)
        check_overlap(overlap)
        cells_per_step = check_int("cells_per_step", cells_per_step, 1, 8)
        t0 = time.perf_counter()
        verts = np.asarray(mesh.vertices, np.float64)
        faces = np.asarray(mesh.faces)
        pts = verts[faces]
        lo, hi = scene_box(pts)
        shape = _resolution(resolution, mesh.num_faces, hi - lo)
        num_cells = int(np.prod(shape, dtype=np.int64))
        if num_cells > MAX_CELLS:
            raise ValueError(f"resolution {shape} gives {num_cells} cells; at most {MAX_CELLS} are supported")
        cell = (hi - lo) / np.asarray(shape)
        margin = listing_margin(lo, hi, cell)
        cell_id, tri = list_cells(pts, lo, cell, shape, margin, overlap)
        if tri.size >= 2**31:
            raise ValueError(f"resolution {shape} lists {tri.size} triangle references; at most 2^31 - 1 fit")
        offsets = np.zeros(num_cells + 1, np.int64)
        np.cumsum(np.bincount(cell_id, minlength=num_cells), out=offsets[1:])
        dtype = float_dtype(mesh.vertices)
        coords = np.asarray(mesh.vertices, dtype)[faces].reshape(-1, 9)
        obj = cls(
            triangles=TriangleTable(coords=jnp.asarray(coords),
                                    prim=jnp.arange(mesh.num_faces, dtype=jnp.int32)),
            cell_offsets=jnp.asarray(offsets.astype(np.int32)),
            occupied=jnp.asarray(_occupied_table(offsets, shape)),
            cell_tris=jnp.asarray(tri.astype(np.int32)),
            lower=jnp.asarray(lo, dtype), upper=jnp.asarray(hi, dtype),
            cell_size=jnp.asarray(cell, dtype), cells=jnp.asarray(shape, jnp.int32),
            margin=jnp.asarray(margin, dtype),
            faces=jnp.asarray(faces.astype(np.int32)), anchor=jnp.asarray(mesh.vertices),
            num_vertices=mesh.num_vertices,
            cells_per_step=int(cells_per_step), info=None,
        )
        jax.block_until_ready(obj.cell_tris)
        seconds = time.perf_counter() - t0
        per_cell = np.diff(offsets)
        info = BuildInfo(seconds, (
            ("triangles", mesh.num_faces),
            ("resolution", shape),
            ("cells", num_cells),
            ("nonempty_cells", int(np.count_nonzero(per_cell))),
            ("references", int(tri.size)),
            ("references_per_triangle", float(tri.size / mesh.num_faces)),
            ("max_per_cell", int(per_cell.max())),
            ("overlap", overlap),
        ))
        return replace(obj, info=info)

    @property
    def resolution(self) -> tuple | None:
        """``(nx, ny, nz)``, the cells per axis, read from :attr:`cells` (``None`` while
        ``cells`` is traced)."""
        if isinstance(self.cells, jax.core.Tracer):
            return None
        return tuple(int(n) for n in np.asarray(self.cells))

    def __repr__(self) -> str:
        return (f"Grid(triangles={self.triangles.size}, resolution={self.resolution}, "
                f"references={self.cell_tris.shape[0]})")

    def traversal_view(self) -> "Grid":
        """The arrays traversal reads (see :meth:`CellListed.padded_view`), so grids of
        similar size share one compiled program."""
        return self.padded_view({"cell_offsets": 0, "cell_tris": 0, "occupied": 0})

    # --- traversal -----------------------------------------------------------------
    def _axes(self, lanes: kernels.RayLanes):
        """Per axis: ``(origin, direction, 1/direction, lower, cell size, cells)``."""
        return ((lanes.ox, lanes.dx, lanes.inv_x, self.lower[0], self.cell_size[0], self.cells[0]),
                (lanes.oy, lanes.dy, lanes.inv_y, self.lower[1], self.cell_size[1], self.cells[1]),
                (lanes.oz, lanes.dz, lanes.inv_z, self.lower[2], self.cell_size[2], self.cells[2]))

    @staticmethod
    def _next_crossing(i, o, d, inv, lower, size):
        """``t`` where the ray leaves cell ``i`` along this axis; ``inf`` if it never does
        (zero direction component: avoids ``0 * inf``)."""
        plane = lower + (i + (d > 0).astype(i.dtype)).astype(o.dtype) * size
        return jnp.where(d == 0, jnp.inf, (plane - o) * inv)

    def traversal_init(self, lanes: kernels.RayLanes) -> dict:
        """Clip the ray to the grid box (grown by the margin) and find its first cell.

        A ray that misses the box (or whose ``[tmin, tmax]`` misses it, or that is NaN)
        starts with nothing to do. Rays starting inside start at ``tmin``.
        """
        m = self.margin
        lo, hi = self.lower - m, self.upper + m
        inside, t_enter = kernels.ray_box(lanes, lo[0], lo[1], lo[2], hi[0], hi[1], hi[2], lanes.tmax)
        t_enter = jnp.where(inside, t_enter, 0)
        cell, t_next = [], []
        for o, d, inv, lower, size, n in self._axes(lanes):
            p = o + t_enter * d
            i = jnp.clip(jnp.floor((p - lower) / size), 0, n - 1)
            i = jnp.where(inside, i, 0).astype(jnp.int32)
            cell.append(i)
            t_next.append(self._next_crossing(i, o, d, inv, lower, size))
        zero = jnp.zeros(lanes.ox.shape, jnp.int32)
        return dict(ix=cell[0], iy=cell[1], iz=cell[2], tx=t_next[0], ty=t_next[1], tz=t_next[2],
                    t_cell=t_enter, live=inside, row=zero, row_end=zero)

    def traversal_active(self, st: dict) -> jax.Array:
        return st["live"] | (st["row"] < st["row_end"])

    def traversal_restart(self, st: dict, mask: jax.Array, lanes: kernels.RayLanes) -> dict:
        """Lanes in ``mask`` start over with rays ``lanes`` (all state is per-lane scalars)."""
        return select_lanes(mask, self.traversal_init(lanes), st)

    def traversal_step(self, st: dict, lanes: kernels.RayLanes, acc, acc_state, kernel: str):
        """One iteration: test one triangle of the loaded cell and, once its list is
        done, load the next cell along the ray (up to ``cells_per_step`` while they are
        empty).

        State: the "cursor" cell ``(ix, iy, iz)`` not yet loaded, entered at
        ``t_cell``; ``tx, ty, tz`` where the ray leaves it along each axis; ``live``
        while the cursor still needs visiting; ``row, row_end`` the loaded cell's
        remaining triangle references.
        """
        row, row_end = st["row"], st["row_end"]
        row, acc_state = self.test_listed_triangle(self.cell_tris, row, row_end, lanes, acc,
                                                   acc_state, kernel)
        done = acc.done(acc_state)
        limit = acc.limit(acc_state, lanes)

        nx, ny, nz = self.cells[0], self.cells[1], self.cells[2]
        ix, iy, iz, tx, ty, tz = st["ix"], st["iy"], st["iz"], st["tx"], st["ty"], st["tz"]
        t_cell = st["t_cell"]
        # Every hit so far nearer than where the cursor cell starts is final.
        live = st["live"] & ~done & (t_cell <= limit)
        (ox, dx, invx, lox, csx, _), (oy, dy, invy, loy, csy, _), (oz, dz, invz, loz, csz, _) = self._axes(lanes)
        for _ in range(self.cells_per_step):
            load = live & (row >= row_end)
            # Lanes not loading may hold a cursor outside the grid: clamp the index.
            cell = (jnp.clip(ix, 0, nx - 1)
                    + nx * (jnp.clip(iy, 0, ny - 1) + ny * jnp.clip(iz, 0, nz - 1)))
            start = gather_rows(self.cell_offsets, cell)
            end = gather_rows(self.cell_offsets, cell + 1)
            row = jnp.where(load, start, row)
            row_end = jnp.where(load, end, row_end)
            # Step to the neighbour across the nearest cell face (x before y before z on
            # ties: through an edge or corner the walk takes one face at a time).
            t_exit = jnp.minimum(jnp.minimum(tx, ty), tz)
            step_x = load & (tx <= jnp.minimum(ty, tz))
            step_y = load & ~step_x & (ty <= tz)
            step_z = load & ~step_x & ~step_y
            ix = ix + jnp.where(step_x, jnp.where(dx > 0, 1, -1), 0)
            iy = iy + jnp.where(step_y, jnp.where(dy > 0, 1, -1), 0)
            iz = iz + jnp.where(step_z, jnp.where(dz > 0, 1, -1), 0)
            tx = jnp.where(step_x, self._next_crossing(ix, ox, dx, invx, lox, csx), tx)
            ty = jnp.where(step_y, self._next_crossing(iy, oy, dy, invy, loy, csy), ty)
            tz = jnp.where(step_z, self._next_crossing(iz, oz, dz, invz, loz, csz), tz)
            t_cell = jnp.where(load, t_exit, t_cell)
            outside = (ix < 0) | (ix >= nx) | (iy < 0) | (iy >= ny) | (iz < 0) | (iz >= nz)
            # t_exit is inf only for a zero direction (inside jit): one cell, then stop.
            live = live & ~(load & (outside | ~(t_exit < jnp.inf) | (t_exit > limit)))
        row_end = jnp.where(done, row, row_end)
        return dict(ix=ix, iy=iy, iz=iz, tx=tx, ty=ty, tz=tz, t_cell=t_cell, live=live,
                    row=row, row_end=row_end), acc_state

    # --- point traversal (closest point) --------------------------------------------
    # Per-lane state (the walk is described in the module docstring): the range being
    # visited and a stack of ranges still to visit (nearest on top), each range as
    # _RANGE_FIELDS:
    #   lo, hi    its low and high (inclusive) cells, packed; range_lo is NO_NODE when
    #             the lane has nothing left to visit
    #   count     its nonempty cells, so a halving reads the count of one half only
    #   d2        the squared distance from the point to its box
    # and row, row_end: the loaded cell's remaining triangle references.
    def point_traversal_init(self, lanes: kernels.PointLanes) -> dict:
        p = lanes.px.shape
        stacks = {f"stack_{name}": jnp.zeros(p + (_RANGE_STACK,), dtype)
                  for name, dtype in zip(_RANGE_FIELDS, (jnp.int32,) * 3 + (lanes.px.dtype,))}
        return dict(self._point_counters(lanes), **stacks)

    def _point_counters(self, lanes: kernels.PointLanes) -> dict:
        """The whole grid as the first range, in lanes whose point is within reach."""
        zero = jnp.zeros(lanes.px.shape, jnp.int32)
        lo = (zero, zero, zero)
        hi = tuple(zero + (self.cells[a] - 1) for a in range(3))
        d2 = self._range_distance2(lanes, lo, hi)
        return dict(range_lo=jnp.where(d2 <= lanes.max_d2, _pack(*lo), NO_NODE),
                    range_hi=_pack(*hi), range_count=self._nonempty_cells(lo, hi), range_d2=d2,
                    sp=zero, row=zero, row_end=zero)

    def point_traversal_active(self, st: dict) -> jax.Array:
        return (st["range_lo"] != NO_NODE) | (st["row"] < st["row_end"]) | (st["sp"] > 0)

    def point_traversal_restart(self, st: dict, mask: jax.Array, lanes: kernels.PointLanes) -> dict:
        """Lanes in ``mask`` start over; the stacks are left as they are (``sp = 0``)."""
        return restart_counters(st, mask, self._point_counters(lanes))

    def _range_distance2(self, lanes: kernels.PointLanes, lo: tuple, hi: tuple) -> jax.Array:
        """``(P,)`` squared distance from each lane's point to the box of cells ``lo`` to
        ``hi`` (inclusive; per axis a ``(P,)`` int32 index), grown by the margin."""
        dtype = lanes.px.dtype
        m = self.margin.astype(dtype)
        box_lo = [self.lower[a] + lo[a].astype(dtype) * self.cell_size[a] - m for a in range(3)]
        box_hi = [self.lower[a] + (hi[a] + 1).astype(dtype) * self.cell_size[a] + m
                  for a in range(3)]
        return kernels.point_box_distance2(lanes, *box_lo, *box_hi)

    def _nonempty_cells(self, lo: tuple, hi: tuple) -> jax.Array:
        """``(P,)`` count of nonempty cells from ``lo`` to ``hi`` (inclusive): eight
        reads of the summed-volume table, by inclusion-exclusion."""
        stride_y = self.cells[0] + 1
        stride_z = stride_y * (self.cells[1] + 1)
        count = jnp.zeros(lo[0].shape, jnp.int32)
        for corner in range(8):
            upper = [(corner >> a) & 1 for a in range(3)]
            x, y, z = (hi[a] + 1 if upper[a] else lo[a] for a in range(3))
            entry = gather_rows(self.occupied, x + stride_y * y + stride_z * z)
            # The all-upper corner counts +1; each corner moved to a low side flips it.
            count = count + entry if sum(upper) % 2 == 1 else count - entry
        return count

    def _halves(self, lanes: kernels.PointLanes, lo: tuple, hi: tuple, count: jax.Array):
        """The two halves of the cell ranges ``lo..hi`` (``count`` nonempty cells), cut
        across their longest axis (x before y before z on ties), each as
        :data:`_RANGE_FIELDS` (the cells packed)."""
        ext = [hi[a] - lo[a] for a in range(3)]
        along_x = ext[0] >= jnp.maximum(ext[1], ext[2])
        along_y = ~along_x & (ext[1] >= ext[2])
        along = (along_x, along_y, ~along_x & ~along_y)
        mid = [lo[a] + (ext[a] + 1) // 2 for a in range(3)]  # first cell of the upper half
        first_hi = tuple(jnp.where(along[a], mid[a] - 1, hi[a]) for a in range(3))
        second_lo = tuple(jnp.where(along[a], mid[a], lo[a]) for a in range(3))
        first_count = self._nonempty_cells(lo, first_hi)
        return [(_pack(*h_lo), _pack(*h_hi), h_count, self._range_distance2(lanes, h_lo, h_hi))
                for h_lo, h_hi, h_count in ((lo, first_hi, first_count),
                                            (second_lo, hi, count - first_count))]

    def point_traversal_step(self, st: dict, lanes: kernels.PointLanes, acc, acc_state):
        """One iteration: test one triangle of the loaded cell and, at the same time, go
        one level down the range tree (nearer half next, the farther pushed), or load a
        single cell once the previous one is done and pop the next range."""
        row, acc_state = self.measure_listed_triangle(self.cell_tris, st["row"], st["row_end"],
                                                      lanes, acc, acc_state)
        row_end, sp = st["row_end"], st["sp"]
        done = acc.done(acc_state)
        limit = acc.limit(acc_state, lanes)
        cur = tuple(st[f"range_{name}"] for name in _RANGE_FIELDS)
        valid = cur[0] != NO_NODE
        lo, hi = _unpack(jnp.where(valid, cur[0], 0)), _unpack(cur[1])
        single = valid & (lo[0] == hi[0]) & (lo[1] == hi[1]) & (lo[2] == hi[2])
        split = valid & ~single

        first, second = self._halves(lanes, lo, hi, cur[2])
        a_ok = split & (first[2] > 0) & (first[3] <= limit)
        b_ok = split & (second[2] > 0) & (second[3] <= limit)
        a_first = a_ok & (~b_ok | (first[3] <= second[3]))
        push = a_ok & b_ok
        stacks = [write_slot(st[f"stack_{name}"], push, sp, jnp.where(a_first, b, a))
                  for name, a, b in zip(_RANGE_FIELDS, first, second)]
        sp = sp + push.astype(jnp.int32)
        descend = a_ok | b_ok
        cur = tuple(jnp.where(descend, jnp.where(a_first, a, b), c)
                    for a, b, c in zip(first, second, cur))

        # A single cell is loaded once the previous cell's triangles are done, unless
        # the best distance has meanwhile come nearer than its box.
        beyond = single & (cur[3] > limit)
        load = single & ~beyond & (row >= row_end)
        cell = lo[0] + self.cells[0] * (lo[1] + self.cells[1] * lo[2])
        row = jnp.where(load, gather_rows(self.cell_offsets, cell), row)
        row_end = jnp.where(load, gather_rows(self.cell_offsets, cell + 1), row_end)

        want = (split & ~descend) | beyond | load | ~valid
        cur = (jnp.where(want, NO_NODE, cur[0]),) + cur[1:]

        def read(slot):
            entry = tuple(read_slot(stack, slot) for stack in stacks)
            return entry, entry[3]

        cur, sp = pop_within(read, sp, want, cur, limit, _POPS_PER_STEP)
        # A lane whose answer is final stops here.
        cur = (jnp.where(done, NO_NODE, cur[0]),) + cur[1:]
        sp = jnp.where(done, 0, sp)
        row_end = jnp.where(done, row, row_end)
        return dict(**{f"range_{name}": x for name, x in zip(_RANGE_FIELDS, cur)},
                    **{f"stack_{name}": x for name, x in zip(_RANGE_FIELDS, stacks)},
                    sp=sp, row=row, row_end=row_end), acc_state
