"""Octree: cubes split in eight where triangles are, built on the host; front-to-back
traversal in JAX with a stack of children ordered by entry distance.

The root is the cube around the mesh's bounding box. A cube holding more than
``leaf_size`` triangles (and shallower than ``max_depth``) is split into its eight
octants; octants no triangle overlaps are not stored. Triangles are referenced only at
leaves, listed like :class:`jaxcast.Grid` lists them (triangle/box overlap of the cell
grown by a small margin; see :mod:`jaxcast.accel.grid`).

Layout (internal nodes numbered breadth-first, root 0; leaves numbered separately):

=====================  ==================  ==========================================
array                  shape, dtype        meaning
=====================  ==================  ==========================================
``node_cube``          (I, 4) float        low corner ``x y z`` and edge length
``node_children``      (I, 8) int32        octant ``bx + 2 by + 4 bz``: ``>= 0``
                                           internal node, ``< 0`` leaf ``-1 - leaf``,
                                           ``NO_NODE`` (int32 max) absent
``leaf_offsets``       (L+1,) int32        CSR offsets into ``leaf_tris``
``leaf_tris``          (R,) int32          triangle rows, leaf after leaf
``root_code``          () int32            ``0`` (node 0), or ``-1`` (the root is leaf 0)
``triangles``          (F, 9), (F,)        triangles in input face order
=====================  ==================  ==========================================

Traversal. At an internal node the ray is tested against the eight octants (grown by
the margin, so a ray lying exactly in a splitting plane is inside the octants on both
sides) with the slab test over the node's 3 x 4 planes; the octants it meets are sorted
by entry distance and pushed so the nearest is visited next, the others in order after
it. A popped entry whose entry distance lies beyond the nearest hit so far is skipped.
As in the grid, hits are kept whichever leaf they were met in, and a leaf is skipped
only once the nearest hit lies before where the ray enters it: the voxel-membership
rule applied at the visit, never losing a triangle to rounding at a boundary.

Point queries (closest point, distance) walk the same way with the squared distance
from the point to each octant's box (grown by the margin) as the key: octants that
hold nothing or lie beyond the best squared distance so far are dropped, the others
pushed nearest on top, and a popped entry beyond the best distance is skipped; the
walk stops when the stack is empty. The nearest point of every triangle lies in a
leaf that lists it, so every skipped triangle is farther than the answer.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from .. import kernels
from .._pytree import pytree_dataclass, replace, static_field
from .._shapes import stack_bucket
from ..geometry import Mesh, TriangleTable, float_dtype
from .._checks import check_int
from .base import BuildInfo, accepts_meshes, check_build_mesh, gather_rows
from .stack import NO_NODE, pop_within, read_slot, restart_counters
from .cells import CellListed, check_overlap, listing_margin, scene_box, triangle_box_overlap

__all__ = ["Octree", "default_max_depth"]

MAX_DEPTH = 20
_POPS_PER_STEP = 3  # stack entries a lane may skip (or pop) in one iteration
# Octant bits in child order: bit 0 x, bit 1 y, bit 2 z.
_OCTANTS = np.array([[(j >> a) & 1 for a in range(3)] for j in range(8)], np.int64)



def default_max_depth(num_triangles: int) -> int:
    """``ceil(log2(3 cbrt(F))) + 1``: one level finer than a grid of pbrt-v1's default
    resolution (``3 cbrt(F)`` cells along the longest axis), since the octree only
    subdivides where triangles are. Clamped to [1, 12]."""
    return int(np.clip(np.ceil(np.log2(3 * np.cbrt(max(num_triangles, 1)))) + 1, 1, 12))


def _build_tree(pts: np.ndarray, root_lo: np.ndarray, root_size: float, margin: float,
                max_depth: int, leaf_size: int, overlap: str):
    """Level-by-level subdivision, vectorized over (node, triangle) pairs of a level.

    Returns ``(cube (I, 4), children (I, 8), leaf_offsets (L+1,), leaf_tris (R,),
    depth_reached, leaf_depths (L,))``.
    """
    n_tris = pts.shape[0]
    tri_lo, tri_hi = pts.min(axis=1), pts.max(axis=1)
    # Current level: node cubes and their (node, triangle) pairs, node-sorted.
    level_lo = root_lo[None].astype(np.float64)
    pair_node = np.zeros(n_tris, np.int64)
    pair_tri = np.arange(n_tris, dtype=np.int64)
    size = float(root_size)
    cubes, children_rows = [], []  # per level, internal nodes
    leaf_tris, leaf_counts, leaf_depths = [], [], []
    n_internal = 0
    n_leaves = 0
    parent_slots = None  # (parent global internal id, octant) of this level's nodes
    depth = 0
    while level_lo.shape[0]:
        k = level_lo.shape[0]
        count = np.bincount(pair_node, minlength=k)
        # Octants no larger than the listing margin, grown by it, would overlap their
        # neighbours (far from the origin the margin outgrows a small mesh): every ray
        # would meet them all, so such nodes stay leaves.
        split = (count > leaf_size) & (depth < max_depth) & (size / 2 > margin)
        # Codes of this level's nodes: internal ids continue the breadth-first count.
        internal_rank = np.cumsum(split) - 1
        leaf_rank = np.cumsum(~split) - 1
        code = np.where(split, n_internal + internal_rank, -1 - (n_leaves + leaf_rank))
        if parent_slots is not None:
            par, octant = parent_slots
            children_rows[-1][par - (n_internal - children_rows[-1].shape[0]), octant] = code
        # Leaves of this level, in leaf order (pairs are node-sorted already).
        is_leaf_pair = ~split[pair_node]
        leaf_tris.append(pair_tri[is_leaf_pair])
        leaf_counts.append(count[~split])
        leaf_depths.append(np.full(int((~split).sum()), depth))
        n_leaves += int((~split).sum())
        if not split.any():
            break
        split_ids = np.flatnonzero(split)
        cubes.append(np.concatenate([level_lo[split_ids], np.full((split_ids.size, 1), size)], axis=1))
        children_rows.append(np.full((split_ids.size, 8), NO_NODE, np.int64))
        n_internal += split_ids.size
        # Pairs of split nodes against each of their eight octants.
        sel = split[pair_node]
        p_node = internal_rank[pair_node[sel]]  # index among this level's split nodes
        p_tri = pair_tri[sel]
        half = size / 2
        oct_lo = level_lo[split_ids][p_node][:, None, :] + _OCTANTS[None] * half  # (Q, 8, 3)
        t_lo, t_hi = tri_lo[p_tri][:, None, :], tri_hi[p_tri][:, None, :]
        keep = np.all((t_lo <= oct_lo + half + margin) & (t_hi >= oct_lo - margin), axis=2)
        q, o = np.nonzero(keep)
        if overlap == "triangle" and q.size:
            center = oct_lo[q, o] + half / 2
            ok = triangle_box_overlap(pts[p_tri[q], 0], pts[p_tri[q], 1], pts[p_tri[q], 2], center,
                                      np.full_like(center, half / 2 + margin))
            q, o = q[ok], o[ok]
        # Child nodes: distinct (split node, octant) pairs, in (node, octant) order.
        key = p_node[q] * 8 + o
        uniq, child = np.unique(key, return_inverse=True)
        order = np.argsort(child, kind="stable")
        pair_node, pair_tri = child[order], p_tri[q][order]
        level_lo = level_lo[split_ids][uniq // 8] + _OCTANTS[uniq % 8] * half
        parent_slots = (n_internal - split_ids.size + uniq // 8, uniq % 8)
        size = half
        depth += 1
    if n_internal == 0:
        # The root is a leaf; keep one unreachable internal node so arrays are never empty.
        cubes.append(np.concatenate([root_lo, [root_size]])[None])
        children_rows.append(np.full((1, 8), NO_NODE, np.int64))
    cube = np.concatenate(cubes)
    children = np.concatenate(children_rows).astype(np.int32)
    counts = np.concatenate(leaf_counts)
    offsets = np.zeros(counts.size + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    return cube, children, offsets, np.concatenate(leaf_tris), depth, np.concatenate(leaf_depths)


@pytree_dataclass
class Octree(CellListed):
    """An octree over a triangle mesh (see this module's docstring for the layout).

    Build with :meth:`Octree.build`; query with :func:`jaxcast.closest_hit`,
    :func:`jaxcast.any_hit`, :func:`jaxcast.closest_point` and the other queries.
    """

    # Besides the fields of CellListed (triangles, margin, faces, anchor):
    node_cube: jax.Array  # (I, 4)
    node_children: jax.Array  # (I, 8) int32
    leaf_offsets: jax.Array  # (L+1,) int32
    leaf_tris: jax.Array  # (R,) int32
    root_box: jax.Array  # (2, 3): the mesh's box
    root_code: jax.Array  # (): data, not static, so octrees of any depth share programs
    stack_size: int = static_field()

    @classmethod
    @accepts_meshes
    def build(cls, mesh: Mesh, max_depth: int | None = None, leaf_size: int = 8, *,
              overlap: str = "triangle") -> "Octree":
        """Build on the host (NumPy, one level at a time, vectorized over pairs).

        Args:
          mesh: a :class:`jaxcast.Mesh` (concrete vertices).
          max_depth: deepest level a leaf may have (the root is level 0; 0 makes one
            leaf of everything). ``None``: :func:`default_max_depth`. At most 20.
          leaf_size: a cube holding more triangles than this is split (while above
            ``max_depth``); at least 1.
          overlap: ``"triangle"`` (SAT) or ``"box"``, as in :meth:`jaxcast.Grid.build`.

        Raises ``ValueError`` naming the argument for bad parameters.
        """
        check_build_mesh(mesh)
        check_overlap(overlap)
        if max_depth is None:
            max_depth = default_max_depth(mesh.num_faces)
        max_depth = check_int("max_depth", max_depth, 0, MAX_DEPTH)
        leaf_size = check_int("leaf_size", leaf_size, 1)
        t0 = time.perf_counter()
        verts = np.asarray(mesh.vertices, np.float64)
        faces = np.asarray(mesh.faces)
        pts = verts[faces]
        lo, hi = scene_box(pts)
        size = float((hi - lo).max())
        finest = np.full(3, size / 2.0**max_depth)
        margin = listing_margin(lo, lo + size, finest)
        cube, children, offsets, tris, depth, leaf_depths = _build_tree(
            pts, lo, size, margin, int(max_depth), int(leaf_size), overlap)
        if tris.size >= 2**31:
            raise ValueError(f"max_depth {max_depth} lists {tris.size} triangle references; at most 2^31 - 1 fit")
        dtype = float_dtype(mesh.vertices)
        coords = np.asarray(mesh.vertices, dtype)[faces].reshape(-1, 9)
        root_code = 0 if depth > 0 else -1  # depth 0: the root is the only leaf
        root_box = np.concatenate([lo - margin, lo + size + margin])
        obj = cls(
            triangles=TriangleTable(coords=jnp.asarray(coords),
                                    prim=jnp.arange(mesh.num_faces, dtype=jnp.int32)),
            node_cube=jnp.asarray(cube, dtype), node_children=jnp.asarray(children),
            leaf_offsets=jnp.asarray(offsets.astype(np.int32)),
            leaf_tris=jnp.asarray(tris.astype(np.int32)),
            root_box=jnp.asarray(root_box, dtype), margin=jnp.asarray(margin, dtype),
            faces=jnp.asarray(faces.astype(np.int32)), anchor=jnp.asarray(mesh.vertices),
            root_code=jnp.asarray(root_code, jnp.int32),
            # Each internal level replaces one entry by at most eight.
            stack_size=7 * max(int(depth), 1) + 1,
            num_vertices=mesh.num_vertices, info=None,
        )
        jax.block_until_ready(obj.leaf_tris)
        seconds = time.perf_counter() - t0
        per_leaf = np.diff(offsets)
        info = BuildInfo(seconds, (
            ("triangles", mesh.num_faces),
            ("max_depth", int(max_depth)),
            ("depth", int(depth)),
            ("internal_nodes", int(children.shape[0]) if root_code == 0 else 0),
            ("leaves", int(per_leaf.size)),
            ("references", int(tris.size)),
            ("references_per_triangle", float(tris.size / mesh.num_faces)),
            ("mean_leaf_size", float(per_leaf.mean())),
            ("max_leaf_size", int(per_leaf.max())),
            ("overlap", overlap),
        ))
        return replace(obj, info=info)

    def __repr__(self) -> str:
        s = self.info.as_dict() if self.info else {}
        return (f"Octree(triangles={self.triangles.size}, depth={s.get('depth')}, "
                f"leaves={s.get('leaves')}, references={self.leaf_tris.shape[0]})")

    def traversal_view(self) -> "Octree":
        """The arrays traversal reads (see :meth:`CellListed.padded_view`), the stack
        sized by :func:`jaxcast._shapes.stack_bucket`, so octrees of similar size and
        depth share one compiled program."""
        return self.padded_view({"node_cube": 0, "node_children": NO_NODE, "leaf_offsets": 0,
                                 "leaf_tris": 0}, stack_size=stack_bucket(self.stack_size))

    # --- traversal -----------------------------------------------------------------
    # Per-lane state, alike for rays and points:
    #   node      internal node, leaf code (< 0) waiting to be loaded, or NO_NODE
    #   stack, stack_t, sp  entries still to visit and their entry keys (a ray's entry
    #             t, a point's squared box distance), nearest on top
    #   row, row_end  the loaded leaf's remaining triangle references
    def traversal_init(self, lanes: kernels.RayLanes) -> dict:
        return self._walk_init(self.traversal_init_counters(lanes), lanes.ox.dtype)

    def _walk_init(self, counters: dict, dtype) -> dict:
        p = counters["node"].shape
        return dict(counters, stack=jnp.zeros(p + (self.stack_size,), jnp.int32),
                    stack_t=jnp.zeros(p + (self.stack_size,), dtype))

    def traversal_active(self, st: dict) -> jax.Array:
        return (st["node"] != NO_NODE) | (st["row"] < st["row_end"]) | (st["sp"] > 0)

    def traversal_restart(self, st: dict, mask: jax.Array, lanes: kernels.RayLanes) -> dict:
        """Lanes in ``mask`` start over with rays ``lanes``; the stacks are left as they
        are (``sp = 0`` empties them), so their buffers are never copied."""
        return restart_counters(st, mask, self.traversal_init_counters(lanes))

    def traversal_init_counters(self, lanes: kernels.RayLanes) -> dict:
        b = self.root_box
        hit, _ = kernels.ray_box(lanes, b[0], b[1], b[2], b[3], b[4], b[5], lanes.tmax)
        return self._counters(hit)

    def _counters(self, reach: jax.Array) -> dict:
        """Fresh counters: lanes ``reach`` start at the root, the others have nothing to
        visit."""
        zero = jnp.zeros(reach.shape, jnp.int32)
        return dict(node=jnp.where(reach, self.root_code, NO_NODE), sp=zero, row=zero,
                    row_end=zero)

    def _octant_entries(self, node: jax.Array, lanes: kernels.RayLanes, limit: jax.Array):
        """``(hit, t_near)``, both ``(P, 8)``: the ray against the octants of internal
        ``node`` (``(P,)``), octant ``j`` in column ``j``.

        Per axis the four planes ``lo - m, mid - m, mid + m, hi + m`` are crossed at
        four ``t``; octant bit 0 spans planes 0 and 2, bit 1 planes 1 and 3. NaN (a ray
        lying exactly in a plane) makes that octant a miss; the octant on the plane's
        other side, grown by the margin, contains the ray strictly.
        """
        cube = gather_rows(self.node_cube, node)
        m = self.margin
        size = cube[..., 3]
        half = size * 0.5
        axes = ((lanes.ox, lanes.inv_x), (lanes.oy, lanes.inv_y), (lanes.oz, lanes.inv_z))
        t_near = lanes.tmin[:, None]
        t_far = None
        for a, (o, inv) in enumerate(axes):
            lo = cube[..., a]
            t0, t1, t2, t3 = ((plane - o) * inv for plane in
                              (lo - m, lo + half - m, lo + half + m, lo + size + m))
            upper = jnp.asarray(_OCTANTS[:, a] == 1)[None]  # (1, 8)
            near = jnp.where(upper, jnp.minimum(t1, t3)[:, None], jnp.minimum(t0, t2)[:, None])
            far = jnp.where(upper, jnp.maximum(t1, t3)[:, None], jnp.maximum(t0, t2)[:, None])
            t_near = jnp.maximum(t_near, near)
            t_far = far if t_far is None else jnp.minimum(t_far, far)
        t_far = t_far * kernels.slab_widening(lanes.ox.dtype)
        return t_near <= jnp.minimum(t_far, limit[:, None]), t_near

    def traversal_step(self, st: dict, lanes: kernels.RayLanes, acc, acc_state, kernel: str):
        """One iteration: test one triangle of the loaded leaf (if any) and, at the same
        time, advance through the tree (expand an internal node into its octants the
        ray meets, nearest first; or load a leaf once the previous one is done)."""
        def test_leaf_triangle(row, row_end, acc_state):
            return self.test_listed_triangle(self.leaf_tris, row, row_end, lanes, acc,
                                             acc_state, kernel)

        def octant_keys(node, limit):
            hits, t_near = self._octant_entries(node, lanes, limit)
            return jnp.where(hits, t_near, jnp.inf)

        return self._walk(st, lanes, acc, acc_state, test_leaf_triangle, octant_keys)

    def _walk(self, st: dict, lanes, acc, acc_state, test_leaf_triangle, octant_keys):
        """The step both traversals share. ``test_leaf_triangle(row, row_end, acc_state)
        -> (row, acc_state)`` tests the loaded leaf's next triangle; ``octant_keys(node,
        limit)`` gives ``(P, 8)`` keys of internal ``node``'s octants (a ray's entry
        ``t``, a point's squared box distance), ``inf`` where missed or beyond ``limit``."""
        node, stack, stack_t, sp = st["node"], st["stack"], st["stack_t"], st["sp"]
        row, acc_state = test_leaf_triangle(st["row"], st["row_end"], acc_state)
        row_end = st["row_end"]
        done = acc.done(acc_state)
        limit = acc.limit(acc_state, lanes)

        is_internal = (node >= 0) & (node != NO_NODE)
        is_leaf = node < 0
        safe = jnp.where(is_internal, node, 0)
        kids = gather_rows(self.node_children, safe)  # (P, 8)
        keys = octant_keys(safe, limit)
        ok = (keys < jnp.inf) & (kids != NO_NODE)
        keys = jnp.where(ok, keys, jnp.inf)
        codes = jnp.where(ok, kids, NO_NODE)
        # Entry order of the octants. XLA's sort is never fused, so its operands are
        # computed once per element, where a rank count written as elementwise ops is
        # fused into its consumers and re-evaluates the octant slab tests many times
        # over. The sort also carries the codes, so the stack writes below read sorted,
        # materialized arrays (see benchmarks/README.md, octree step).
        keys, codes = jax.lax.sort((keys, codes), dimension=1, num_keys=1)
        count = jnp.sum(keys < jnp.inf, axis=-1, dtype=jnp.int32)
        descend = is_internal & (count > 0)
        nearest = codes[:, 0]
        # Octants after the nearest go on the stack, farthest deepest: rank k lands at
        # sp + count - 1 - k; the nearest and misses write out of range (dropped).
        lane_ids = jnp.arange(node.shape[0])[:, None]
        rank = jnp.arange(8, dtype=jnp.int32)[None]
        pos = jnp.where(descend[:, None] & (rank >= 1) & (rank < count[:, None]),
                        (sp + count - 1)[:, None] - rank, self.stack_size)
        stack = stack.at[lane_ids, pos].set(codes, mode="drop")
        stack_t = stack_t.at[lane_ids, pos].set(keys, mode="drop")
        sp = sp + jnp.where(descend, count - 1, 0)

        load = is_leaf & (row >= row_end)
        leaf = jnp.where(load, -1 - node, 0)
        row = jnp.where(load, gather_rows(self.leaf_offsets, leaf), row)
        row_end = jnp.where(load, gather_rows(self.leaf_offsets, leaf + 1), row_end)

        node = jnp.where(descend, nearest, node)
        # Pop after an internal node the ray leaves at once or a loaded leaf; entries
        # the ray enters beyond the nearest hit so far are skipped (several per step).
        want = (is_internal & ~descend) | load | (node == NO_NODE)
        node = jnp.where(want, NO_NODE, node)
        node, sp = pop_within(lambda slot: (read_slot(stack, slot), read_slot(stack_t, slot)),
                              sp, want, node, limit, _POPS_PER_STEP)
        # A lane whose answer is final (any-hit) stops here.
        node = jnp.where(done, NO_NODE, node)
        sp = jnp.where(done, 0, sp)
        row_end = jnp.where(done, row, row_end)
        return dict(node=node, stack=stack, stack_t=stack_t, sp=sp, row=row,
                    row_end=row_end), acc_state

    # --- point traversal (closest point) --------------------------------------------
    # The ray traversal's state and step (see _walk) with squared point distances as
    # the keys (module docstring).
    def point_traversal_init(self, lanes: kernels.PointLanes) -> dict:
        return self._walk_init(self._point_counters(lanes), lanes.px.dtype)

    def point_traversal_active(self, st: dict) -> jax.Array:
        return self.traversal_active(st)

    def point_traversal_restart(self, st: dict, mask: jax.Array, lanes: kernels.PointLanes) -> dict:
        """As :meth:`traversal_restart`: counters only."""
        return restart_counters(st, mask, self._point_counters(lanes))

    def _point_counters(self, lanes: kernels.PointLanes) -> dict:
        b = self.root_box
        return self._counters(kernels.point_box_distance2(lanes, *(b[k] for k in range(6)))
                              <= lanes.max_d2)

    def point_traversal_step(self, st: dict, lanes: kernels.PointLanes, acc, acc_state):
        """One iteration of the point traversal: :meth:`traversal_step` with point
        distances for the octant and triangle tests."""
        def test_leaf_triangle(row, row_end, acc_state):
            return self.measure_listed_triangle(self.leaf_tris, row, row_end, lanes, acc, acc_state)

        def octant_keys(node, limit):
            d2 = self._octant_distances2(node, lanes)
            return jnp.where(d2 <= limit[:, None], d2, jnp.inf)

        return self._walk(st, lanes, acc, acc_state, test_leaf_triangle, octant_keys)

    def _octant_distances2(self, node: jax.Array, lanes: kernels.PointLanes) -> jax.Array:
        """``(P, 8)`` squared distance from each lane's point to the octants of internal
        ``node`` (``(P,)``), each grown by the margin, octant ``j`` in column ``j``."""
        cube = gather_rows(self.node_cube, node)
        half = cube[..., 3:4] * 0.5
        m = self.margin
        upper = jnp.asarray(_OCTANTS, half.dtype)  # (8, 3): 1 where the octant is the upper half
        lo = [cube[..., a:a + 1] + upper[None, :, a] * half - m for a in range(3)]
        hi = [x + half + 2 * m for x in lo]
        column = kernels.PointLanes(px=lanes.px[:, None], py=lanes.py[:, None],
                                    pz=lanes.pz[:, None], max_d2=lanes.max_d2[:, None])
        return kernels.point_box_distance2(column, *lo, *hi)
