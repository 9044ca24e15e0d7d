"""Bounding volume hierarchy: binned SAH build on the host, stack traversal in JAX.

Layout (one binary node per row, children's boxes stored in the parent, as in Aila and
Laine 2009, so testing both children is one 48-byte gather):

=====================  ==================  ==========================================
array                  shape, dtype        meaning
=====================  ==================  ==========================================
``node_bounds``        (I, 12) float       child 0 ``lo xyz hi xyz``, child 1 likewise
``node_children``      (I, 2) int32        child code: ``>= 0`` internal node index;
                                           ``< 0`` leaf: ``-1 - (start*16 + count-1)``
``triangles.coords``   (F, 9) float        triangles in leaf order (leaves contiguous)
``triangles.prim``     (F,) int32          input face index of each row
``faces``              (F, 3) int32        vertex indices in leaf order (for refit)
``leaf_rows``          (I, 2, L) int32     triangle rows of leaf children, -1 padded
``levels``             tuple of (k,) int32 internal nodes per depth, deepest first
=====================  ==================  ==========================================

``I`` internal nodes are numbered depth-first (root 0, first child next). Boxes are one
ulp larger than their triangles (see :func:`jaxcast.kernels.widen_boxes`). The deepest
internal node sits at depth ``stack_size - 1``, which bounds the traversal stack. A
mesh may have up to :data:`MAX_FACES` (2**26 - 1) faces: the leaf queue packs a row and
a count into one int32.
"""

from __future__ import annotations

import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .. import kernels
from .._shapes import SMALLEST_TABLE, bucket, pad_rows, stack_bucket
from .._pytree import pytree_dataclass, replace, static_field
from ..geometry import Mesh, TriangleTable, float_dtype, is_concrete
from . import bvh_host
from .bvh_device import build_device, tree_bounds
from .._checks import check_choice, check_int
from .base import (Accelerator, BuildInfo, accepts_meshes, array_bytes, check_refit_vertices,
                   gather_rows, point_triangle_distance2, triangle_distance)
from .stack import NO_NODE, read_slot, write_slot

__all__ = ["BVH"]

BUILD_METHODS = ("auto", "host", "sah", "device")
MAX_LEAF_SIZE = 16  # a power of two: leaf codes are split with shifts
MAX_BINS = 256
# The SAH reference build gives nodes of at most SMALL_NODE_TRIANGLES_PER_BIN *
# SMALL_NODE_BINS triangles that many bins: more bins than triangles find no better split.
SMALL_NODE_BINS = 8
SMALL_NODE_TRIANGLES_PER_BIN = 4
_LEAF_SHIFT = MAX_LEAF_SIZE.bit_length() - 1
# The leaf queue packs a row and a count (0 to MAX_LEAF_SIZE) into one int32.
_QUEUE_BITS = _LEAF_SHIFT + 1
_QUEUE_COUNT = np.int32((1 << _QUEUE_BITS) - 1)
MAX_FACES = 2**31 // (1 << _QUEUE_BITS) - 1


def _leaf_code(start: np.ndarray, count: np.ndarray) -> np.ndarray:
    return (-1 - (start.astype(np.int64) * MAX_LEAF_SIZE + (count - 1))).astype(np.int32)


def _sah_split(bmin, bmax, cent, counts_node, starts_node, bins):
    """Best binned-SAH split of every node at once.

    Args: per-element box ``bmin, bmax`` and centroid ``cent`` ``(E, 3)`` for the E
    elements of the k nodes, node-contiguous; node ``counts_node``/``starts_node`` (k,).

    Returns ``(cost, axis, bin_edge, elem_bin)``: per node the SAH cost of the best
    split (inf if none), its axis and the last bin going left; per element its bin on
    each axis ``(E, 3)``.
    """
    k = counts_node.shape[0]
    # Bin boxes and areas only rank candidate splits: float32 halves the memory traffic.
    bmin, bmax = bmin.astype(np.float32), bmax.astype(np.float32)
    seg = np.repeat(np.arange(k), counts_node)
    cmin = np.minimum.reduceat(cent, starts_node, axis=0)
    cmax = np.maximum.reduceat(cent, starts_node, axis=0)
    extent = cmax - cmin
    scale = np.where(extent > 0, bins / np.where(extent > 0, extent, 1), 0.0)
    elem_bin = ((cent - cmin[seg]) * scale[seg]).astype(np.int64)
    np.clip(elem_bin, 0, bins - 1, out=elem_bin)

    # Per (node, axis, bin): count and box of the triangles in it.
    key = (seg[:, None] * 3 + np.arange(3)) * bins + elem_bin  # (E, 3)
    nkeys = k * 3 * bins
    flat = key.ravel()
    cnt = np.bincount(flat, minlength=nkeys).reshape(k, 3, bins)
    lo = np.full((nkeys, 3), np.inf, np.float32)
    hi = np.full((nkeys, 3), -np.inf, np.float32)
    # Segmented min/max by sorting keys (much faster than ufunc.at).
    by_key = np.argsort(flat, kind="stable")
    sorted_keys = flat[by_key]
    first = np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]])
    elem = by_key // 3
    lo[sorted_keys[first]] = np.minimum.reduceat(bmin[elem], first, axis=0)
    hi[sorted_keys[first]] = np.maximum.reduceat(bmax[elem], first, axis=0)
    lo = lo.reshape(k, 3, bins, 3)
    hi = hi.reshape(k, 3, bins, 3)

    def area(l, h):
        d = np.maximum(h - l, 0.0)
        return d[..., 0] * d[..., 1] + d[..., 1] * d[..., 2] + d[..., 2] * d[..., 0]

    left_n = np.cumsum(cnt, axis=2)[..., :-1]
    left_a = area(np.minimum.accumulate(lo, axis=2), np.maximum.accumulate(hi, axis=2))[..., :-1]
    right_n = np.cumsum(cnt[..., ::-1], axis=2)[..., ::-1][..., 1:]
    right_a = area(
        np.minimum.accumulate(lo[:, :, ::-1], axis=2)[:, :, ::-1],
        np.maximum.accumulate(hi[:, :, ::-1], axis=2)[:, :, ::-1],
    )[..., 1:]
    cost = left_n * left_a + right_n * right_a  # (k, 3, bins-1)
    cost = np.where((left_n > 0) & (right_n > 0), cost, np.inf)
    flat_best = cost.reshape(k, -1).argmin(axis=1)
    best_cost = cost.reshape(k, -1)[np.arange(k), flat_best]
    return best_cost, flat_best // (bins - 1), flat_best % (bins - 1), elem_bin


def _sah_split_by_size(bmin, bmax, cent, counts_node, starts_node, bins):
    """:func:`_sah_split` with fewer bins for small nodes.

    Deep levels hold many nodes of a few triangles each; giving each of them ``bins``
    bins on three axes costs far more than the triangles themselves, and more bins
    than triangles cannot find better splits.
    """
    small_bins = min(bins, SMALL_NODE_BINS)
    small = counts_node <= SMALL_NODE_TRIANGLES_PER_BIN * small_bins
    if small.all() or not small.any():
        return _sah_split(bmin, bmax, cent, counts_node, starts_node,
                          small_bins if small.all() else bins)
    k = counts_node.shape[0]
    cost = np.empty(k)
    axis = np.empty(k, np.int64)
    edge = np.empty(k, np.int64)
    ebin = np.empty(bmin.shape, np.int64)
    seg = np.repeat(np.arange(k), counts_node)
    for group, nb in ((small, small_bins), (~small, bins)):
        nodes = np.flatnonzero(group)
        elems = np.flatnonzero(group[seg])
        counts = counts_node[nodes]
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        c, a, e, b = _sah_split(bmin[elems], bmax[elems], cent[elems], counts, starts, nb)
        cost[nodes], axis[nodes], edge[nodes] = c, a, e
        ebin[elems] = b
    return cost, axis, edge, ebin


def _build_topology(lo: np.ndarray, hi: np.ndarray, leaf_size: int, bins: int,
                    trav_cost: float = 0.5):
    """Binned SAH build, one tree level at a time, vectorized over all nodes of a level.

    ``trav_cost`` is the cost of a traversal step relative to a triangle test in the
    SAH (pbrt uses 1/8 to 1/2).

    Returns ``(order, nodes)``: the triangle order (leaves contiguous, depth-first), and
    per node (breadth-first ids): ``start, count, left, right, depth`` (``left = -1``
    for leaves).
    """
    n = lo.shape[0]
    cent = 0.5 * (lo + hi)
    order = np.arange(n)
    # Per level: node ids, starts, counts, depth; children are filled in as nodes split.
    f_ids, f_start, f_count = np.array([0]), np.array([0]), np.array([n])
    all_start, all_count, all_depth = [f_start], [f_count], [np.zeros(1, np.int64)]
    all_left = []  # (split node ids, left ids, right ids) per level
    n_nodes, depth = 1, 0
    while f_ids.size:
        # Elements of the frontier nodes, node-contiguous.
        offs = np.concatenate([[0], np.cumsum(f_count)[:-1]])
        pos = np.arange(f_count.sum()) - np.repeat(offs - f_start, f_count)
        tri = order[pos]
        e_lo, e_hi, e_c = lo[tri], hi[tri], cent[tri]
        node_lo = np.minimum.reduceat(e_lo, offs, axis=0)
        node_hi = np.maximum.reduceat(e_hi, offs, axis=0)
        d = np.maximum(node_hi - node_lo, 0)
        node_area = d[:, 0] * d[:, 1] + d[:, 1] * d[:, 2] + d[:, 2] * d[:, 0]
        cost, axis, edge, ebin = _sah_split_by_size(e_lo, e_hi, e_c, f_count, offs, bins)
        with np.errstate(invalid="ignore", divide="ignore"):
            split_cost = trav_cost + np.where(node_area > 0, cost / node_area, f_count)
        leaf = (f_count <= leaf_size) & ((f_count <= split_cost) | ~np.isfinite(cost))
        leaf |= f_count <= 1
        # Nodes too big for a leaf with no usable split (coincident centroids): halve them.
        median = ~leaf & ~np.isfinite(cost)
        seg = np.repeat(np.arange(f_ids.size), f_count)
        rank = np.arange(pos.size) - offs[seg]
        go_left = np.where(
            median[seg], rank < f_count[seg] // 2,
            ebin[np.arange(pos.size), axis[seg]] <= edge[seg],
        )
        split = np.flatnonzero(~leaf)
        # Stable partition of each splitting node's range: left part, then right part.
        sub = np.flatnonzero((~leaf)[seg])
        perm = np.lexsort((~go_left[sub], seg[sub]))
        order[pos[sub]] = tri[sub][perm]
        n_left = np.bincount(seg[sub], weights=go_left[sub], minlength=f_ids.size).astype(np.int64)
        k = split.size
        left_ids = n_nodes + 2 * np.arange(k)
        all_left.append((f_ids[split], left_ids, left_ids + 1))
        n_nodes += 2 * k
        depth += 1
        s, nl = f_start[split], n_left[split]
        f_ids = np.stack([left_ids, left_ids + 1], axis=1).ravel()
        f_start = np.stack([s, s + nl], axis=1).ravel()
        f_count = np.stack([nl, f_count[split] - nl], axis=1).ravel()
        all_start.append(f_start)
        all_count.append(f_count)
        all_depth.append(np.full(f_ids.size, depth, np.int64))
    left = np.full(n_nodes, -1, np.int64)
    right = np.full(n_nodes, -1, np.int64)
    for parent, l_ids, r_ids in all_left:
        left[parent], right[parent] = l_ids, r_ids
    nodes = dict(start=np.concatenate(all_start), count=np.concatenate(all_count),
                 left=left, right=right, depth=np.concatenate(all_depth))
    return order, nodes


def _triangle_boxes(coords: np.ndarray):
    """``(F, 3)`` lo and hi of ``(F, 9)`` triangle rows (elementwise: a reduction over
    a length-3 middle axis is several times slower in NumPy)."""
    a, b, c = coords[:, 0:3], coords[:, 3:6], coords[:, 6:9]
    return np.minimum(np.minimum(a, b), c), np.maximum(np.maximum(a, b), c)


def _flatten(nodes: dict, leaf_size: int):
    """Depth-first numbering of internal nodes and their child codes.

    Returns ``(children (I, 2) int32, leaf_rows (I, 2, L) int32, depth (I,) int64,
    kid (I, 2) int64)``: ``kid`` holds the ids in ``nodes`` of each depth-first internal
    node's children (``None`` for the root made up over a single leaf).
    """
    start, count, left, right = nodes["start"], nodes["count"], nodes["left"], nodes["right"]
    internal = left >= 0
    if not internal[0]:
        # The whole mesh fits in one leaf: give it an internal root whose second child
        # is an empty box that no ray can hit.
        children = np.array([[_leaf_code(start[:1], count[:1])[0],
                              _leaf_code(np.zeros(1), np.ones(1))[0]]], dtype=np.int32)
        rows = np.full((1, 2, leaf_size), -1, dtype=np.int32)
        rows[0, 0, : count[0]] = np.arange(count[0])
        return children, rows, np.zeros(1, dtype=np.int64), None
    # Every node covers a contiguous range of the leaf order, its left child the front
    # part. So in depth-first order the internal nodes starting at a row come after all
    # that start before it, and those sharing a start are a chain of left children, one
    # per depth: the number is a count by start plus the depth below the chain's top.
    ids = np.flatnonzero(internal)
    st, dp = start[ids], nodes["depth"][ids]
    per_start = np.bincount(st, minlength=int(count[0]))
    before = np.cumsum(per_start) - per_start
    top = np.full(per_start.size, np.iinfo(np.int64).max, np.int64)
    np.minimum.at(top, st, dp)
    dfs = before[st] + (dp - top[st])
    pre = np.empty_like(ids)
    pre[dfs] = ids  # node ids in depth-first order
    number = np.full(left.shape, -1, np.int64)
    number[ids] = dfs
    kid = np.stack([left[pre], right[pre]], axis=1)  # (I, 2)
    k_start, k_count = start[kid].astype(np.int32), count[kid].astype(np.int32)
    is_int = internal[kid]
    children = np.where(is_int, number[kid].astype(np.int32),
                        np.int32(-1) - (k_start * np.int32(MAX_LEAF_SIZE) + (np.maximum(k_count, 1) - 1)))
    k_count[is_int] = 0
    rows = np.empty((leaf_size,) + k_start.shape, np.int32)  # slot-major: contiguous passes
    for j in range(leaf_size):
        rows[j] = np.where(j < k_count, k_start + np.int32(j), np.int32(-1))
    return children, np.ascontiguousarray(np.moveaxis(rows, 0, -1)), nodes["depth"][pre], kid


def _depth_levels(depth: np.ndarray) -> tuple:
    """Internal nodes per depth, deepest first (node order kept within a depth)."""
    # A stable sort of 8-bit keys is a radix sort in NumPy.
    key = (depth.max() - depth).astype(np.uint8 if depth.max() < 256 else np.int64)
    by_depth = np.argsort(key, kind="stable").astype(np.int32)
    return tuple(np.split(by_depth, np.flatnonzero(np.diff(key[by_depth])) + 1))


def _host_bounds(tri_lo: np.ndarray, tri_hi: np.ndarray, nodes: dict, children: np.ndarray,
                 kid: np.ndarray, levels: tuple) -> np.ndarray:
    """``(I, 12)`` child boxes of the depth-first internal nodes, from triangle boxes
    ``(F, 3)`` in leaf order; ``kid``: the children's ids in ``nodes`` (see
    :func:`_flatten`).

    The same boxes as :func:`_refit_bounds`, computed once per node instead of once per
    level: leaf boxes by one segmented reduction over the leaves' ranges, internal boxes
    bottom-up from their children.
    """
    n_int = children.shape[0]
    flat = children.ravel()
    leaf = np.flatnonzero(flat < 0)
    starts = nodes["start"][kid.ravel()[leaf]]
    # The leaves partition the rows: their starts in order without a sort.
    slot_at = np.empty(tri_lo.shape[0], np.int64)
    slot_at[starts] = leaf
    first = np.zeros(tri_lo.shape[0], bool)
    first[starts] = True
    cuts = np.flatnonzero(first)
    at = slot_at[cuts]
    # Leaves hold few rows: their boxes row by row (a reduceat pays per leaf).
    size = np.diff(np.r_[cuts, tri_lo.shape[0]])
    leaf_lo, leaf_hi = np.take(tri_lo, cuts, axis=0), np.take(tri_hi, cuts, axis=0)
    for j in range(1, int(size.max())):
        more = np.flatnonzero(size > j)
        leaf_lo[more] = np.minimum(leaf_lo[more], np.take(tri_lo, cuts[more] + j, axis=0))
        leaf_hi[more] = np.maximum(leaf_hi[more], np.take(tri_hi, cuts[more] + j, axis=0))
    # Widening commutes with unions (it is monotonic), so only leaf boxes are widened.
    leaf_lo, leaf_hi = kernels.widen_boxes(leaf_lo, leaf_hi, np)
    box_lo = np.empty((n_int * 2, 3), tri_lo.dtype)  # per child slot
    box_hi = np.empty((n_int * 2, 3), tri_lo.dtype)
    box_lo[at], box_hi[at] = leaf_lo, leaf_hi
    del leaf_lo, leaf_hi
    pair_lo, pair_hi = box_lo.reshape(n_int, 6), box_hi.reshape(n_int, 6)
    for ids in levels:  # deepest first: children are final before their parents
        slots = np.stack([2 * ids, 2 * ids + 1], axis=1).ravel()
        sub = flat[slots]
        inner = sub >= 0
        slots, sub = slots[inner], sub[inner]
        p = np.take(pair_lo, sub, axis=0)  # (n, 6): the child's two boxes
        box_lo[slots] = np.minimum(p[:, :3], p[:, 3:])
        p = np.take(pair_hi, sub, axis=0)
        box_hi[slots] = np.maximum(p[:, :3], p[:, 3:])
    return np.concatenate([box_lo, box_hi], axis=1).reshape(-1, 12)


def _refit_bounds(coords, children, leaf_rows, levels, xp=jnp):
    """``(I, 12)`` child boxes from triangle coordinates, bottom-up.

    One implementation for the build (``xp=numpy``: no per-shape compiles on the host)
    and for :meth:`BVH.refit` (``xp=jax.numpy``: jittable and differentiable).
    """
    pts = coords.reshape(-1, 3, 3)
    tri_lo, tri_hi = pts.min(axis=1), pts.max(axis=1)  # (F, 3)
    valid = leaf_rows >= 0
    safe = xp.where(valid, leaf_rows, 0)
    leaf_lo = xp.where(valid[..., None], tri_lo[safe], xp.inf).min(axis=2)  # (I, 2, 3)
    leaf_hi = xp.where(valid[..., None], tri_hi[safe], -xp.inf).max(axis=2)
    lo, hi = leaf_lo, leaf_hi
    for ids in levels:  # deepest first: children are final before their parents
        kids = children[ids]  # (k, 2)
        is_int = (kids >= 0)[..., None]
        k_safe = xp.where(kids >= 0, kids, 0)
        sub_lo = xp.where(is_int, lo[k_safe].min(axis=2), leaf_lo[ids])  # (k, 2, 3)
        sub_hi = xp.where(is_int, hi[k_safe].max(axis=2), leaf_hi[ids])
        if xp is np:
            lo, hi = lo.copy(), hi.copy()
            lo[ids], hi[ids] = sub_lo, sub_hi
        else:
            lo, hi = lo.at[ids].set(sub_lo), hi.at[ids].set(sub_hi)
    lo, hi = kernels.widen_boxes(lo, hi, xp)
    return xp.concatenate([lo, hi], axis=-1).reshape(-1, 12)


def _refit_arrays(triangles, faces, children, leaf_rows, levels, vertices):
    """``(F, 9)`` triangle coordinates and ``(I, 12)`` boxes of a tree over moved vertices."""
    coords = triangles.refit(vertices, faces).coords
    # Boxes only steer traversal, which carries no gradient.
    fixed = jax.lax.stop_gradient(coords)
    if levels:
        return coords, _refit_bounds(fixed, children, leaf_rows, levels)
    # A device-built tree: its depth is data, not a static list of levels.
    return coords, tree_bounds(fixed, children, leaf_rows)


_refit_arrays_jit = jax.jit(_refit_arrays)


@pytree_dataclass
class BVH(Accelerator):
    """A binary SAH bounding volume hierarchy over a triangle mesh.

    Build with :meth:`BVH.build`; query with :func:`jaxcast.closest_hit`,
    :func:`jaxcast.any_hit`. The layout is described in this module's docstring.
    """

    triangles: TriangleTable
    node_bounds: jax.Array
    node_children: jax.Array
    faces: jax.Array
    leaf_rows: jax.Array
    levels: tuple
    num_vertices: int = static_field()
    stack_size: int = static_field()
    leaf_size: int = static_field()
    info: BuildInfo = static_field()
    point_guess: Any = None  # (queues, frame) in a traversal view: see _point_guess_grid

    @classmethod
    @accepts_meshes
    def build(cls, mesh: Mesh, leaf_size: int = 4, bins: int = 16, *,
              method: str = "auto") -> "BVH":
        """Build a BVH over a mesh.

        Args:
          mesh: a :class:`jaxcast.Mesh`.
          leaf_size: most triangles per leaf, 1 to 16.
          bins: SAH bins per axis, 2 to 256 (host builds).
          method: which builder runs:

            * ``"auto"`` (default): ``"device"`` when ``mesh.vertices`` is traced (inside
              ``jit``, ``vmap``, ``grad``), else ``"host"``.
            * ``"host"``: binned SAH over Morton clusters in NumPy
              (:mod:`jaxcast.accel.bvh_host`); the fast host build.
            * ``"sah"``: binned SAH over every triangle in NumPy; slower to build, the
              reference the host build's tree quality is measured against.
            * ``"device"``: a linear BVH (Morton codes, one sort, Karras's hierarchy) built
              with JAX operations only (:mod:`jaxcast.accel.bvh_device`), so it runs inside
              ``jit`` and ``vmap`` and on accelerators; faces must be concrete (they fix the
              array sizes). Hits carry gradients to the vertices as through :meth:`refit`.
              Triangles with a non-finite vertex are left out of the node boxes and are
              never hit; the rest of the mesh is traced as usual. Built once on concrete
              vertices, it compiles once per mesh size.

        Returns:
          the :class:`BVH`; every query, :meth:`refit` and ``vmap`` work alike whichever
          builder made it.
        """
        if not isinstance(mesh, Mesh):
            raise ValueError(f"mesh must be a jaxcast.Mesh, got {type(mesh).__name__}")
        method = check_choice("method", method, BUILD_METHODS)
        traced = isinstance(mesh.vertices, jax.core.Tracer)
        if method == "auto":
            method = "device" if traced else "host"
        if traced and method != "device":
            raise ValueError(f"mesh.vertices is traced: method={method!r} builds on the host "
                             "and needs concrete vertices; use method='device' (or 'auto')")
        leaf_size = check_int("leaf_size", leaf_size, 1, MAX_LEAF_SIZE)
        bins = check_int("bins", bins, 2, MAX_BINS)
        if mesh.num_faces > MAX_FACES:
            raise ValueError(f"mesh has {mesh.num_faces} faces; at most {MAX_FACES} are supported")
        if method == "device":
            return build_device(cls, mesh, int(leaf_size))
        return cls._build_on_host(mesh, int(leaf_size), int(bins), method)

    @classmethod
    def _build_on_host(cls, mesh: Mesh, leaf_size: int, bins: int, method: str) -> "BVH":
        """The host builds (``method`` ``"host"`` or ``"sah"``) of :meth:`build`, with
        arguments checked."""
        t0 = time.perf_counter()
        dtype = float_dtype(mesh.vertices)
        faces = np.asarray(mesh.faces).astype(np.int32, copy=False)
        # Triangle rows and boxes once, in the tree's dtype: the host build ranks splits
        # in float32, and the node boxes are these boxes' unions.
        coords = np.take(np.asarray(mesh.vertices, dtype), faces.ravel(), axis=0).reshape(-1, 9)
        tri_lo, tri_hi = _triangle_boxes(coords)
        if method == "sah":
            lo64, hi64 = _triangle_boxes(np.take(np.asarray(mesh.vertices, np.float64),
                                                 faces.ravel(), axis=0).reshape(-1, 9))
            order, nodes = _build_topology(lo64, hi64, leaf_size, bins)
            del lo64, hi64
            sorted_boxes = None
        else:
            order, nodes, sorted_boxes = bvh_host.build_topology(tri_lo, tri_hi, leaf_size,
                                                                 bins)
        children, leaf_rows, depth, kid = _flatten(nodes, leaf_size)
        levels = _depth_levels(depth)
        coords = np.take(coords, order, axis=0)
        if kid is None:
            bounds = _refit_bounds(coords, children, leaf_rows, levels, xp=np)
        else:
            if sorted_boxes is None:
                sorted_boxes = np.take(tri_lo, order, axis=0), np.take(tri_hi, order, axis=0)
            bounds = _host_bounds(*sorted_boxes, nodes, children, kid, levels)
        del tri_lo, tri_hi, sorted_boxes
        bvh = cls._assemble(coords, bounds, np.take(faces, order, axis=0), order.astype(np.int32),
                            children, leaf_rows, levels, mesh.num_vertices, int(depth.max()) + 1,
                            leaf_size, None)
        jax.block_until_ready(bvh.node_bounds)
        seconds = time.perf_counter() - t0
        n_leaves = int(np.count_nonzero(children < 0))  # the leaves hold every triangle once
        info = BuildInfo(seconds, (
            ("triangles", mesh.num_faces),
            ("internal_nodes", int(children.shape[0])),
            ("leaves", n_leaves),
            ("mean_leaf_size", mesh.num_faces / n_leaves if n_leaves else 0.0),
            ("depth", int(depth.max()) + 1),
        ))
        return replace(bvh, info=info)

    @classmethod
    def _assemble(cls, coords, bounds, faces_sorted, prim, children, leaf_rows, levels,
                  num_vertices, stack_size, leaf_size, info):
        # device_put, not jnp.asarray: the latter compiles a copy per array shape.
        coords, bounds, children, leaf_rows, prim, faces_sorted, levels = jax.device_put(
            (coords, bounds, children, leaf_rows, prim, faces_sorted, tuple(levels)))
        return cls(
            triangles=TriangleTable(coords=coords, prim=prim),
            node_bounds=bounds, node_children=children, faces=faces_sorted,
            leaf_rows=leaf_rows, levels=levels, num_vertices=num_vertices,
            stack_size=stack_size, leaf_size=leaf_size, info=info,
        )

    def row_faces(self) -> jax.Array:
        return self.faces

    def refit(self, vertices: Any) -> "BVH":
        """The same tree over moved vertices: ``(V, 3)``, same count as the built mesh.

        Jittable and differentiable (hit attributes then carry gradients to
        ``vertices``). The topology stays, so a tree refit to very different positions
        is correct but slower to traverse than a rebuild.
        """
        vertices = check_refit_vertices(vertices, self.num_vertices)
        # One compiled program: run op by op, the per-level passes would each compile.
        # Only the moved arrays pass through it; the topology stays concrete.
        coords, bounds = _refit_arrays_jit(self.triangles, self.faces, self.node_children,
                                           self.leaf_rows, self.levels, vertices)
        return replace(self, triangles=replace(self.triangles, coords=coords), node_bounds=bounds)

    def traversal_view(self) -> "BVH":
        """The arrays traversal reads, padded to power-of-two sizes, without refit data.

        Queries compile once per array shape: padding the triangle table and the node
        arrays to powers of two, at least :data:`jaxcast._shapes.SMALLEST_TABLE` rows
        (and the stack by :func:`jaxcast._shapes.stack_bucket`), lets meshes of similar
        size share one compiled program instead of compiling each. Padding rows are
        never referenced. Differentiable (padding is a concatenation). Over concrete
        coordinates the view also holds the point traversal's first guesses
        (:func:`_point_guess_grid`).
        """
        def rows(x):
            return bucket(x.shape[0], SMALLEST_TABLE)

        coords = self.triangles.coords
        guess = None
        if is_concrete(coords) and coords.ndim == 2:  # not a stack of trees
            guess = _point_guess_grid(np.asarray(coords), guess_cells(rows(coords)))
            guess = None if guess is None else jax.device_put(guess)
        return replace(self, triangles=self.triangles.padded(rows(self.triangles.coords)),
                       point_guess=guess,
                       node_bounds=pad_rows(self.node_bounds, rows(self.node_bounds), jnp.nan),
                       node_children=pad_rows(self.node_children, rows(self.node_children), 0),
                       faces=None, leaf_rows=None,
                       levels=(), num_vertices=0, stack_size=stack_bucket(self.stack_size))

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays traversal reads (node boxes, children, triangles)."""
        return array_bytes((self.node_bounds, self.node_children, self.triangles))

    @property
    def stats(self) -> dict:
        """Build time (s), memory (bytes) and tree shape."""
        return {**self.info.as_dict(), "nbytes": self.nbytes,
                "nbytes_with_refit_data": array_bytes(self)}

    def __repr__(self) -> str:
        return (f"BVH(triangles={self.triangles.size}, internal_nodes={self.node_children.shape[0]}, "
                f"leaf_size={self.leaf_size}, depth={self.stack_size})")

    # --- traversal -----------------------------------------------------------------
    # Per-lane state:
    #   node      internal node index, leaf code (< 0) waiting for the triangle queue, or
    #             NO_NODE when the lane has nothing left to visit
    #   near0, near1  entry distances of node's two children (inf: missed), computed
    #             in the previous iteration; valid when ``tested``. Two arrays, not one
    #             (P, 2): XLA emits a stacked pair as an interleaved, slower fusion
    #   stack, sp far children still to visit
    #   queue     the leaf triangles still to test: ``next_row << _QUEUE_BITS | count``
    #             (one array instead of two, so one fusion less updates it)
    #   tri_t, tri_row  last iteration's triangle test, applied at the start of this one
    # Results of the expensive tests (boxes, triangle) are handed to the next iteration
    # through the loop carry. Stored there, each is computed once; used within the same
    # iteration, XLA would fuse a copy of the test into every consumer.
    def traversal_init(self, lanes: kernels.RayLanes) -> dict:
        return self._walk_init(lanes.ox.shape, lanes.ox.dtype)

    def _walk_init(self, p: tuple, dtype) -> dict:
        zero = jnp.zeros(p, jnp.int32)
        return dict(
            node=zero,  # the root
            near0=jnp.full(p, jnp.inf, dtype),
            near1=jnp.full(p, jnp.inf, dtype),
            tested=jnp.zeros(p, bool),
            stack=jnp.zeros(p + (self.stack_size,), jnp.int32),
            sp=zero,
            queue=zero,
            tri_t=jnp.full(p, jnp.inf, dtype),
            tri_row=zero,
        )

    def traversal_active(self, st: dict) -> jax.Array:
        return (st["node"] != NO_NODE) | ((st["queue"] & _QUEUE_COUNT) != 0) | (st["tri_t"] < jnp.inf)

    def traversal_restart(self, st: dict, mask: jax.Array, lanes: kernels.RayLanes) -> dict:
        # The stack needs no reset (sp = 0 empties it), so its buffer is never copied.
        zero = jnp.zeros_like(st["sp"])
        return dict(
            st,
            node=jnp.where(mask, 0, st["node"]),
            tested=st["tested"] & ~mask,
            sp=jnp.where(mask, zero, st["sp"]),
            queue=jnp.where(mask, zero, st["queue"]),
            tri_t=jnp.where(mask, jnp.inf, st["tri_t"]),
        )

    def traversal_step(self, st: dict, lanes: kernels.RayLanes, acc, acc_state, kernel: str):
        """One iteration: apply the last triangle test, test the next triangle of the
        current leaf, take one step through the tree and test the new node's children.

        A lane walks internal nodes while it works through the previous leaf's
        triangles, so it rarely idles. Pruning uses the nearest hit so far, which is
        only ever farther than the final one, so it stays correct.
        """
        def triangle(row, valid, limit):
            return triangle_distance(self.triangles, lanes, row, valid, limit, kernel)

        def child(box, limit):
            hit, t_near = kernels.ray_box(lanes, *box, limit)
            return jnp.where(hit, t_near, jnp.inf)

        return self._walk(st, acc, acc_state, lanes, triangle, child)

    def _walk(self, st: dict, acc, acc_state, lanes, triangle, child):
        """The step both traversals share. ``triangle(row, valid, limit)`` and
        ``child(box, limit)`` (``box`` the six bounds ``lo xyz hi xyz``) return the
        distance of a triangle or a child box, ``inf`` where it is missed or beyond
        ``limit``: the ray's ``t``, or the point's squared distance."""
        node, stack, sp = st["node"], st["stack"], st["sp"]
        queue = st["queue"]
        acc_state = acc.update(acc_state, st["tri_t"] < jnp.inf, st["tri_t"], st["tri_row"])
        done = acc.done(acc_state)
        limit = acc.limit(acc_state, lanes)

        # Next triangle of the leaf being tested; its result is applied next iteration.
        pending = (queue & _QUEUE_COUNT) != 0
        tri_row = jnp.minimum(queue >> _QUEUE_BITS, self.triangles.size - 1)
        tri_t = triangle(tri_row, pending, limit)
        # Next row, one triangle fewer: + (1 << _QUEUE_BITS) - 1.
        queue = jnp.where(pending, queue + _QUEUE_COUNT, queue)
        queue_free = (queue & _QUEUE_COUNT) == 0

        # Step through the tree with the child distances found last iteration.
        is_internal = (node >= 0) & (node != NO_NODE)
        decide = is_internal & st["tested"]
        near0, near1 = st["near0"], st["near1"]
        # A missed child is stored as inf. Not re-pruned with the latest hit: that
        # would pull the triangle test and accumulator into every consumer's fusion.
        hit0 = near0 < jnp.inf
        hit1 = near1 < jnp.inf
        kids = gather_rows(self.node_children, jnp.where(is_internal, node, 0))
        first_is_1 = hit1 & (~hit0 | (near1 < near0))
        first = jnp.where(first_is_1, kids[..., 1], kids[..., 0])
        second = jnp.where(first_is_1, kids[..., 0], kids[..., 1])
        push = decide & hit0 & hit1
        cur = jnp.where(decide & (hit0 | hit1), first, node)
        # A leaf enters the triangle queue as soon as the queue is free.
        load = (cur < 0) & queue_free
        code = -1 - cur  # >= 0 where load: shifts and masks, not floor division
        start = code >> _LEAF_SHIFT
        queue = jnp.where(load, (start << _QUEUE_BITS) | ((code & (MAX_LEAF_SIZE - 1)) + 1), queue)
        pop = (decide & ~(hit0 | hit1)) | load
        # Loading the near child (a leaf) while pushing the far one: take the far one
        # directly instead of pushing and popping it.
        swap = push & pop
        push, pop = push & ~swap, pop & ~swap
        # Push the far child; lanes that do not push write out of range (dropped). A
        # lane pushes or pops, never both, so the top to pop can be read after the
        # push: the scatter is then the old stack's only reader and updates it in
        # place, where reading first made XLA copy the stack twice per step.
        stack = write_slot(stack, push, sp, second)
        popped = jnp.where(sp > 0, read_slot(stack, sp - 1), NO_NODE)
        node = jnp.where(swap, second, jnp.where(pop, popped, cur))
        sp = sp - (pop & (sp > 0)).astype(jnp.int32) + push.astype(jnp.int32)

        # A lane whose answer is final (any-hit) stops here.
        node = jnp.where(done, NO_NODE, node)
        queue = jnp.where(done, 0, queue)
        tri_t = jnp.where(done, jnp.inf, tri_t)

        # Test the children of the new node; used next iteration.
        is_internal = (node >= 0) & (node != NO_NODE)
        b = gather_rows(self.node_bounds, jnp.where(is_internal, node, 0))
        near0 = child([b[..., k] for k in range(6)], limit)
        near1 = child([b[..., k] for k in range(6, 12)], limit)
        return dict(node=node, near0=near0, near1=near1, tested=is_internal, stack=stack, sp=sp,
                    queue=queue, tri_t=tri_t, tri_row=tri_row), acc_state

    # --- point traversal (closest point) --------------------------------------------
    # The ray traversal's state and step (see _walk), with the point-box squared
    # distance for the slab test and the point-triangle squared distance for the ray
    # kernel: nearest child first, the far one pushed, both pruned against the best
    # squared distance so far (the accumulator's limit). near0/near1 then hold the
    # children's squared distances, tri_t the last triangle's. A lane starts with its
    # first guess in the triangle queue (see _point_guess_grid): its distance arrives
    # while the walk is still near the root, so the walk prunes with it from there on.
    def point_traversal_init(self, lanes: kernels.PointLanes) -> dict:
        st = self._walk_init(lanes.px.shape, lanes.px.dtype)
        if self.point_guess is not None:
            st["queue"] = self._guess_queue(lanes)
            st["guessing"] = jnp.ones(lanes.px.shape, bool)  # the queue holds guesses
        return st

    def point_traversal_active(self, st: dict) -> jax.Array:
        return self.traversal_active(st)

    def point_traversal_restart(self, st: dict, mask: jax.Array, lanes: kernels.PointLanes) -> dict:
        st = self.traversal_restart(st, mask, lanes)
        if self.point_guess is not None:
            st["queue"] = jnp.where(mask, self._guess_queue(lanes), st["queue"])
            st["guessing"] = st["guessing"] | mask
        return st

    def _guess_queue(self, lanes: kernels.PointLanes) -> jax.Array:
        """``(P,)`` triangle queues holding each lane's first guesses: the rows stored
        for the guess-grid cell of its point (the nearest cell for points outside the
        grid; some cell for a NaN point, which no triangle test accepts)."""
        queues, frame = self.point_guess
        g = round(queues.shape[0] ** (1 / 3))
        frame = frame.astype(lanes.px.dtype)
        cell = jnp.zeros(lanes.px.shape, jnp.int32)
        for k, x in enumerate((lanes.px, lanes.py, lanes.pz)):
            c = jnp.clip(jnp.nan_to_num((x - frame[0, k]) * frame[1, k]), 0, g - 1)
            cell = cell * g + c.astype(jnp.int32)
        return queues.at[cell.astype(jnp.uint32)].get(mode="promise_in_bounds")

    def point_traversal_step(self, st: dict, lanes: kernels.PointLanes, acc, acc_state):
        """One iteration of the point traversal: :meth:`traversal_step` with point
        distances for the box and triangle tests.

        A guess's distance is offered a little larger than it is (see
        :func:`_after_ties`): it prunes as well, but a triangle the walk finds at the
        same distance, the guess itself included, takes its place, so the answer is
        the walk's own, whatever the guesses were.
        """
        guessing = st.get("guessing")

        def triangle(row, valid, limit):
            d2 = point_triangle_distance2(self.triangles, lanes, row, valid, limit)
            return d2 if guessing is None else jnp.where(guessing, _after_ties(d2), d2)

        def child(box, limit):
            d = kernels.point_box_distance2(lanes, *box)
            return jnp.where(d <= limit, d, jnp.inf)

        out, acc_state = self._walk(st, acc, acc_state, lanes, triangle, child)
        if guessing is not None:
            # The last guess is tested once one is left; a leaf may load right after.
            out["guessing"] = guessing & ((st["queue"] & _QUEUE_COUNT) > 1)
        return out, acc_state


def _after_ties(d2: jax.Array) -> jax.Array:
    """``d2`` raised above every value that rounds equal to it (a few ulps, and at
    least the smallest normal number: XLA flushes subnormals to zero)."""
    info = jnp.finfo(d2.dtype)
    return d2 * (1 + 4 * float(info.eps)) + float(info.tiny)


#: Most cells per axis of the point traversal's guess grid (:func:`_point_guess_grid`).
MAX_GUESS_CELLS = 32
#: Rows of the triangle table around each guess that a lane starts with in its queue.
GUESS_ROWS = 8


def guess_cells(rows: int) -> int:
    """Cells per axis of the guess grid for a triangle table padded to ``rows``: the
    largest power of two up to :data:`MAX_GUESS_CELLS` whose cube is at most a quarter
    of ``rows`` (at least 2), so tables of one size share one grid shape."""
    g = 2
    while g < MAX_GUESS_CELLS and (2 * g) ** 3 * 4 <= rows:
        g *= 2
    return g


def _point_guess_grid(coords: np.ndarray, g: int):
    """The point traversal's first guesses: a ``g**3`` grid over the box of the centroids
    of the triangles ``coords`` ``(F, 9)``, holding per cell a few rows near it.

    A point's nearest triangle is what prunes its walk, and the walk meets its first
    triangle only after descending the whole depth of the tree; tested first, triangles
    near the point prune from the first levels on. Any rows give exact answers (they
    are only tested before the others); near ones save work. Each cell holds a row
    whose centroid is near its centre (by jump flooding, Rong and Tan 2006: the nearest
    of one centroid per filled cell) and the rows around it in the table,
    :data:`GUESS_ROWS` in all (neighbours in leaf order are near in space): the walk's
    descent tests them one per step, when its triangle test would otherwise idle.

    Returns ``(queues, frame)``: ``(g**3,)`` int32 triangle queues (first row and
    count, packed as the traversal's queue), cell ``(i, j, k)`` at ``(i * g + j) * g +
    k``; ``(2, 3)`` the grid's lower corner and cells per unit length on each axis.
    None when no triangle has finite coordinates.
    """
    pts = coords.reshape(-1, 3, 3).astype(np.float64)
    cent = pts.mean(axis=1)
    finite = np.flatnonzero(np.all(np.isfinite(cent), axis=1))
    if finite.size == 0:
        return None
    cent = cent[finite]
    lo, hi = cent.min(axis=0), cent.max(axis=0)
    extent = hi - lo
    scale = np.where(extent > 0, g / np.where(extent > 0, extent, 1), 0.0)
    ijk = np.clip(((cent - lo) * scale).astype(np.int64), 0, g - 1)
    cell = (ijk[:, 0] * g + ijk[:, 1]) * g + ijk[:, 2]
    centre = lo + (ijk + 0.5) / np.where(scale > 0, scale, 1)
    off = np.sum((cent - centre) ** 2, axis=1)
    by = np.lexsort((off, cell))
    first = by[np.r_[True, cell[by][1:] != cell[by][:-1]]]
    # Jump flooding: each cell looks at the cells a step away in each of 26 directions
    # and keeps the centroid nearest its centre among theirs and its own, with steps
    # halving from half the grid to one cell (which reaches every cell). Each filled
    # cell offers one centroid, so a cell may keep one a little farther than the
    # nearest of all; any is a valid guess.
    unit = ((cent - lo) * scale - 0.5).astype(np.float32)  # centroids in cell units
    best = np.full((g, g, g), -1, np.int64)  # index into cent, -1: none yet
    best.reshape(-1)[cell[first]] = first
    centre = np.arange(g, dtype=np.float32)
    # Distances in length units: cells are boxes of the mesh's proportions.
    wx, wy, wz = (np.where(scale > 0, 1 / np.where(scale > 0, scale, 1), 1) ** 2).astype(np.float32)
    for step in (g >> k for k in range(1, g.bit_length())):
        filled = best >= 0
        near = np.full((3, g, g, g), np.inf, np.float32)  # kept centroids
        near[:, filled] = unit[best[filled]].T
        p_best = np.pad(best, step, constant_values=-1)
        p_near = np.pad(near, ((0, 0),) + ((step, step),) * 3, constant_values=np.inf)
        cur, cur_d = best, np.full((g, g, g), np.inf, np.float32)
        for dx in (0, step, 2 * step):
            ex = wx * (p_near[0, dx:dx + g] - centre[:, None, None]) ** 2
            for dy in (0, step, 2 * step):
                ey = wy * (p_near[1, dx:dx + g, dy:dy + g] - centre[None, :, None]) ** 2
                for dz in (0, step, 2 * step):
                    d = (ex[:, dy:dy + g, dz:dz + g] + ey[:, :, dz:dz + g]
                         + wz * (p_near[2, dx:dx + g, dy:dy + g, dz:dz + g] - centre) ** 2)
                    better = d < cur_d
                    cur = np.where(better, p_best[dx:dx + g, dy:dy + g, dz:dz + g], cur)
                    cur_d = np.minimum(d, cur_d)
        best = cur
    rows = finite[best.reshape(-1)]
    total = coords.shape[0]
    count = min(GUESS_ROWS, total)
    start = np.clip(rows - count // 2, 0, total - count)
    queue = (start << _QUEUE_BITS) | count
    frame = np.stack([lo, scale]).astype(coords.dtype)
    return queue.astype(np.int32), frame
