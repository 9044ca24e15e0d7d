"""Cell listing shared by the grid and the octree: which triangles overlap which
axis-aligned cells (host, NumPy), and what both structures do alike at query time
(refit within the listing margin, memory statistics, the listed-triangle tests).

Triangles are listed in every cell they overlap after the cell was grown by a
``margin`` on every side (a small fraction of a cell, and at least about 100 float32
ulps of the scene's coordinates), so rounding in the walk's cell choice, in the hit
point and in the listing test never drops a triangle a ray meets. For point queries:
every point of a triangle lies in a cell that lists it, so a walk that skips the
cells whose box (grown by the margin) lies farther than the best distance found so
far never skips the nearest triangle.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .. import kernels
from .._pytree import pytree_dataclass, replace, static_field
from .._shapes import pad_rows, table_bucket
from ..geometry import TriangleTable
from .._checks import check_choice
from .base import (Accelerator, BuildInfo, array_bytes, check_refit_vertices, gather_rows,
                   point_triangle_distance2, test_triangles)

__all__ = ["OVERLAP_TESTS", "check_overlap", "scene_box", "listing_margin",
           "triangle_box_overlap", "list_cells", "CellListed"]

OVERLAP_TESTS = ("triangle", "box")
# A flat scene axis is padded to this fraction of the largest extent.
THINNEST_AXIS = 1e-3
# Cells are grown for listing by this fraction of the smallest cell, and at least by this
# fraction of the largest coordinate magnitude (2^-16: about 128 float32 ulps), so a
# triangle on a cell face is listed in both cells whatever the rounding.
LISTING_MARGIN = 1e-3
LISTING_MARGIN_OF_SCALE = 2.0**-16
_PAIR_CHUNK = 1 << 22  # (cell, triangle) candidate pairs tested at once on the host


def check_overlap(overlap: Any) -> str:
    return check_choice("overlap", overlap, OVERLAP_TESTS)


def scene_box(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)`` of triangle points ``(F, 3, 3)``, flat axes padded to a thin slab
    (1e-3 of the largest extent, or 1 for a scene that is a single point), so every
    cell has a positive size."""
    lo, hi = pts.min(axis=(0, 1)), pts.max(axis=(0, 1))
    extent = hi - lo
    thinnest = THINNEST_AXIS * extent.max() if extent.max() > 0 else 1.0
    pad = np.maximum(thinnest - extent, 0) / 2
    return lo - pad, hi + pad


def listing_margin(lo: np.ndarray, hi: np.ndarray, cell: np.ndarray) -> float:
    """How far (scene units) cells are grown for listing: 1e-3 of the smallest cell, and
    at least 2^-16 (about 128 float32 ulps) of the largest coordinate magnitude."""
    scale = float(max(np.abs(lo).max(), np.abs(hi).max(), (hi - lo).max()))
    return float(max(LISTING_MARGIN * cell.min(), LISTING_MARGIN_OF_SCALE * scale))


def triangle_box_overlap(v0, v1, v2, center, half) -> np.ndarray:
    """Separating-axis test of triangles against axis-aligned boxes, pairwise.

    Akenine-Möller, "Fast 3D Triangle-Box Overlap Testing" (JGT 2001): the box's three
    face normals, the triangle's normal and the nine edge-cross-axis products. All
    arguments ``(K, 3)`` float64; returns ``(K,)`` bool. Closed boxes: touching counts.
    Degenerate triangles are tested as the segment or point they are.
    """
    a, b, c = v0 - center, v1 - center, v2 - center
    sep = np.zeros(a.shape[0], bool)
    for k in range(3):  # box face normals
        sep |= (np.minimum(np.minimum(a[:, k], b[:, k]), c[:, k]) > half[:, k])
        sep |= (np.maximum(np.maximum(a[:, k], b[:, k]), c[:, k]) < -half[:, k])
    edges = (b - a, c - b, a - c)
    normal = np.cross(edges[0], edges[1])
    r = (np.abs(normal) * half).sum(axis=1)
    sep |= np.abs((normal * a).sum(axis=1)) > r
    for e in edges:
        for k in range(3):
            # axis = unit_k x e
            axis = np.zeros_like(e)
            i, j = (k + 1) % 3, (k + 2) % 3
            axis[:, i] = -e[:, j]
            axis[:, j] = e[:, i]
            pa, pb, pc = (axis * a).sum(1), (axis * b).sum(1), (axis * c).sum(1)
            rad = (np.abs(axis) * half).sum(axis=1)
            sep |= (np.minimum(np.minimum(pa, pb), pc) > rad) | (np.maximum(np.maximum(pa, pb), pc) < -rad)
    return ~sep


def list_cells(pts: np.ndarray, lower: np.ndarray, cell: np.ndarray, shape, margin: float,
               overlap: str):
    """Every (cell, triangle) pair where the triangle overlaps the cell grown by ``margin``.

    ``pts``: ``(F, 3, 3)`` float64; cells of size ``cell`` from ``lower``, ``shape``
    cells per axis. Returns ``(cell_id (R,) int64, tri (R,) int64)`` sorted by cell id,
    triangles ascending within a cell. Vectorized over pairs, in chunks of about 4M
    candidate pairs so thin triangles across big grids stay within memory.
    """
    n = np.asarray(shape, np.int64)
    lo_i = np.clip(np.floor((pts.min(axis=1) - margin - lower) / cell), 0, n - 1).astype(np.int64)
    hi_i = np.clip(np.floor((pts.max(axis=1) + margin - lower) / cell), 0, n - 1).astype(np.int64)
    size = hi_i - lo_i + 1  # (F, 3)
    count = size.prod(axis=1)
    ends = np.cumsum(count)
    cells_out, tris_out = [], []
    start = 0
    while start < count.size:
        # Triangles [start, stop): about _PAIR_CHUNK candidate pairs, at least one triangle.
        base = ends[start - 1] if start else 0
        stop = max(int(np.searchsorted(ends, base + _PAIR_CHUNK, side="right")), start + 1)
        tri = np.repeat(np.arange(start, stop), count[start:stop])
        local = np.arange(tri.size) - np.repeat(ends[start:stop] - count[start:stop] - base, count[start:stop])
        sx, sy = size[tri, 0], size[tri, 1]
        ijk = lo_i[tri] + np.stack([local % sx, (local // sx) % sy, local // (sx * sy)], axis=1)
        if overlap == "triangle":
            center = lower + (ijk + 0.5) * cell
            half = np.broadcast_to(cell / 2 + margin, center.shape)
            keep = triangle_box_overlap(pts[tri, 0], pts[tri, 1], pts[tri, 2], center, half)
            tri, ijk = tri[keep], ijk[keep]
        cells_out.append(ijk[:, 0] + n[0] * (ijk[:, 1] + n[1] * ijk[:, 2]))
        tris_out.append(tri)
        start = stop
    cell_id = np.concatenate(cells_out)
    tri = np.concatenate(tris_out)
    order = np.argsort(cell_id, kind="stable")
    return cell_id[order], tri[order]


def _check_within_margin(vertices: Any, num_vertices: int, anchor: Any, margin: Any, what: str):
    """Shape check and, for concrete vertices, the refit bound (see ``Grid.refit``)."""
    vertices = check_refit_vertices(vertices, num_vertices)
    if isinstance(vertices, jax.core.Tracer) or isinstance(anchor, jax.core.Tracer):
        return vertices
    v = np.asarray(vertices, np.float64)
    moved = float(np.abs(v - np.asarray(anchor, np.float64)).max()) if v.size else 0.0
    allowed = 0.5 * float(margin)
    if moved > allowed:
        raise ValueError(
            f"vertices moved up to {moved:.3g} from the built mesh, more than this {what}'s "
            f"refit tolerance {allowed:.3g}: cell lists depend on positions, rebuild with "
            f"{what}.build(jc.Mesh(vertices, faces))"
        )
    return vertices


def _listed_row(listed: jax.Array, row: jax.Array, row_end: jax.Array):
    """``(pending, tri_row)``: lanes whose loaded cell has triangles left, and the
    triangle-table row ``listed[row]`` (clamped in range where nothing is pending)."""
    return row < row_end, gather_rows(listed, jnp.minimum(row, listed.shape[0] - 1))


@pytree_dataclass
class CellListed(Accelerator, abstract=True):
    """What a structure of listed cells (grid, octree) has alike: its triangles in input
    face order, the listing ``margin``, and for refit the ``faces`` and the built
    ``anchor`` vertices. It refits only within the margin, and counts the arrays
    traversal reads (all but the refit data).
    """

    triangles: TriangleTable
    margin: jax.Array
    faces: jax.Array
    anchor: jax.Array
    num_vertices: int = static_field()
    info: BuildInfo = static_field()

    def row_faces(self) -> jax.Array:
        return self.faces

    def refit(self, vertices: Any):
        """The same cell lists over moved vertices ``(V, 3)``; jittable, differentiable.

        Cell lists depend on where triangles are, so a refit is only correct while no
        vertex moves farther than half the listing margin (``stats["margin"] / 2``, a
        small fraction of a cell) from where it was at build time: enough for
        gradients with respect to vertex positions (hit attributes then carry
        gradients to ``vertices``), not for animation. Concrete vertices that move
        farther raise ``ValueError`` (rebuild instead); traced vertices cannot be
        checked, and moving them farther may miss hits.
        """
        vertices = _check_within_margin(vertices, self.num_vertices, self.anchor, self.margin,
                                        type(self).__name__)
        return replace(self, triangles=self.triangles.refit(vertices, self.faces))

    def padded_view(self, tables: dict, **changes: Any) -> "CellListed":
        """The arrays traversal reads, without refit data: the triangle table and the
        tables named in ``tables`` (``{name: fill}``) padded with ``fill`` to
        :func:`jaxcast._shapes.table_bucket` rows, and the fields in ``changes``
        replaced. Padding entries are never referenced. Differentiable (padding is a
        concatenation)."""
        for name, fill in tables.items():
            x = getattr(self, name)
            changes[name] = pad_rows(x, table_bucket(x.shape[0]), fill)
        return replace(self, triangles=self.triangles.padded(table_bucket(self.triangles.size)),
                       faces=None, anchor=None, num_vertices=0, **changes)

    def test_listed_triangle(self, listed: jax.Array, row: jax.Array, row_end: jax.Array,
                             lanes, acc, acc_state, kernel: str):
        """Test, in every lane whose loaded cell has triangles left (``row < row_end``),
        the triangle at ``listed[row]``; returns the advanced ``row`` and the updated
        accumulator state. ``listed`` is the ``(R,)`` cell-list array."""
        pending, tri_row = _listed_row(listed, row, row_end)
        acc_state = test_triangles(self.triangles, lanes, tri_row, pending, acc, acc_state, kernel)
        return row + pending.astype(jnp.int32), acc_state

    def measure_listed_triangle(self, listed: jax.Array, row: jax.Array, row_end: jax.Array,
                                lanes: kernels.PointLanes, acc, acc_state):
        """:meth:`test_listed_triangle` for point lanes: the squared distance from each
        lane's point to the triangle at ``listed[row]`` is offered to the accumulator
        where it is within its limit (the best so far)."""
        pending, tri_row = _listed_row(listed, row, row_end)
        d2 = point_triangle_distance2(self.triangles, lanes, tri_row, pending,
                                      acc.limit(acc_state, lanes))
        return row + pending.astype(jnp.int32), acc.update(acc_state, d2 < jnp.inf, d2, tri_row)

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays traversal reads (cell lists, triangles, boxes)."""
        return array_bytes(self) - array_bytes((self.faces, self.anchor, self.margin))

    @property
    def stats(self) -> dict:
        """Build time (s), memory (bytes), listing margin and the structure's shape."""
        return {**self.info.as_dict(), "nbytes": self.nbytes, "margin": float(self.margin),
                "nbytes_with_refit_data": array_bytes(self)}
