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
from .base import BuildInfo, accepts_meshes, check_build_mesh, check_int, gather_rows, select_lanes
from .cells import CellListed, check_overlap, list_cells, listing_margin, scene_box

__all__ = ["Grid", "default_resolution"]

MAX_RESOLUTION = 1024
MAX_CELLS = 2**27  # offsets alone are then 512 MiB


def default_resolution(num_triangles: int, extent: np.ndarray) -> tuple:
    """pbrt-v1's heuristic: about ``3 * cbrt(F)`` cells along the longest axis, cubic-ish
    cells, each axis clamped to [1, 256]."""
    extent = np.asarray(extent, np.float64)
    per_unit = 3.0 * np.cbrt(num_triangles) / extent.max()
    return tuple(int(x) for x in np.clip(np.round(extent * per_unit), 1, 256))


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


# --- the grid ---------------------------------------------------------------------------
@pytree_dataclass
class Grid(CellListed):
    """A uniform voxel grid over a triangle mesh.

    Build with :meth:`Grid.build`; query with :func:`jaxcast.closest_hit`,
    :func:`jaxcast.any_hit`. The layout is described in this module's docstring.
    """

    # Besides the fields of CellListed (triangles, margin, faces, anchor):
    cell_offsets: jax.Array  # (C+1,) int32
    cell_tris: jax.Array  # (R,) int32
    lower: jax.Array  # (3,)
    upper: jax.Array  # (3,)
    cell_size: jax.Array  # (3,)
    cells: jax.Array  # (3,) int32: the resolution (data: grids of any shape share programs)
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
        return self.padded_view({"cell_offsets": 0, "cell_tris": 0})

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
