"""Fast host BVH build: binned SAH over Morton cells, least-SAH trees inside them, in NumPy.

A top-down binned SAH build touches every triangle once per tree level (20 to 25
levels for a million triangles), and NumPy pays several full-array passes per level.
This build runs its per-level passes over cells of up to eight triangles instead:

1. Sort the triangles once by the 63-bit Morton code of their centroids.
2. Cut the sorted order into **cells**: one Morton cell each, at most ``CELL`` (8)
   triangles. A cell is a compact box, so a SAH plane rarely wants to cut through one.
3. Binned SAH (all three axes, ``bins`` bins) over the cells, down to single cells
   (optionally first over groups of cells, ``GROUP > CELL``; on the bunny that made
   trees of 4% to 8% higher SAH cost for little time, so groups are off).
4. Inside each cell, the tree of least SAH cost among those whose nodes are contiguous
   ranges of the cell's Morton order, by interval dynamic programming vectorized over
   all cells (leaf or split decided by the same cost).

Every node covers a contiguous range of the final triangle order, so node boxes are
computed bottom-up from the leaves, once. Bin boxes and areas only rank candidate
splits, so they are float32.
"""

from __future__ import annotations

import numpy as np

__all__ = ["build_topology", "morton_codes"]

GROUP = 8  # most triangles in a group of cells
CELL = 8  # most triangles in a cell
_BITS = 21  # per axis: 63-bit codes


def _spread_bits(x: np.ndarray) -> np.ndarray:
    """Insert two zero bits between the low 21 bits of ``x`` (uint64)."""
    x = x & np.uint64(0x1FFFFF)
    for shift, mask in ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
                        (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)):
        x = (x | (x << np.uint64(shift))) & np.uint64(mask)
    return x


def morton_codes(cent: np.ndarray) -> np.ndarray:
    """``(F,)`` uint64 Morton codes of points ``(F, 3)`` quantized to their bounding box."""
    lo, hi = cent.min(axis=0), cent.max(axis=0)
    extent = np.where(hi > lo, hi - lo, 1.0)
    q = ((cent - lo) * ((2**_BITS - 1) / extent)).astype(np.uint64)
    return (_spread_bits(q[:, 0]) << np.uint64(2)) | (_spread_bits(q[:, 1]) << np.uint64(1)) \
        | _spread_bits(q[:, 2])


def _cell_clusters(code: np.ndarray, max_size: int) -> np.ndarray:
    """Starts of clusters of at most ``max_size`` consecutive sorted codes, each inside
    one Morton cell: the finest cell level whose occupied cells hold ``max_size / 2``
    on average, cells holding more cut into runs of ``max_size``."""
    n = code.size
    if max_size <= 1:
        return np.arange(n)
    diff = code[1:] ^ code[:-1]
    shift = 0
    for shift in range(0, 3 * _BITS + 3, 3):
        cells = 1 + np.count_nonzero(diff >> np.uint64(shift))
        if n / cells >= max_size / 2:
            break
    new = np.empty(n, bool)
    new[0] = True
    new[1:] = (diff >> np.uint64(shift)) != 0
    idx = np.arange(n)
    cell_start = np.maximum.accumulate(np.where(new, idx, 0))
    return np.flatnonzero(new | ((idx - cell_start) % max_size == 0))


def _area(lo, hi):
    d = np.maximum(hi - lo, 0.0)
    return d[..., 0] * d[..., 1] + d[..., 1] * d[..., 2] + d[..., 2] * d[..., 0]


def _best_splits(lo, hi, cent, weight, counts, bins, trav_cost, leaf_size):
    """Best binned-SAH split of k nodes whose E elements are node-contiguous.

    Args: element boxes ``lo, hi`` and centroids ``cent`` ``(E, 3)`` float32, weights
    ``(E,)`` (triangles per element), node element counts ``(k,)`` (all >= 2).

    Returns ``(go_left (E,) bool, leaf (k,) bool)``: per element whether it goes left
    (every node gets two non-empty sides; nodes whose centroids coincide are halved by
    position), per node whether one leaf costs less than the split by the SAH (only for
    nodes of at most ``leaf_size`` triangles).
    """
    k = counts.size
    if (counts == 2).all():  # one way to split a pair
        a_lo, a_hi, b_lo, b_hi = lo[0::2], hi[0::2], lo[1::2], hi[1::2]
        node_area = _area(np.minimum(a_lo, b_lo), np.maximum(a_hi, b_hi))
        w = weight.reshape(-1, 2)
        with np.errstate(invalid="ignore", divide="ignore"):
            split_cost = trav_cost + np.where(
                node_area > 0, (w[:, 0] * _area(a_lo, a_hi) + w[:, 1] * _area(b_lo, b_hi)) / node_area,
                w.sum(axis=1))
        tris = w.sum(axis=1)
        go_left = np.zeros(2 * k, bool)
        go_left[0::2] = True
        return go_left, (tris <= leaf_size) & (tris <= split_cost)
    offs = np.zeros(k, np.int64)
    np.cumsum(counts[:-1], out=offs[1:])
    seg = np.repeat(np.arange(k), counts)
    cmin = np.minimum.reduceat(cent, offs, axis=0)
    cmax = np.maximum.reduceat(cent, offs, axis=0)
    extent = cmax - cmin
    scale = np.where(extent > 0, bins / np.where(extent > 0, extent, 1), 0).astype(np.float32)
    ebin = ((cent - np.repeat(cmin, counts, axis=0)) * np.repeat(scale, counts, axis=0)).astype(np.int32)
    np.clip(ebin, 0, bins - 1, out=ebin)
    nkeys = k * bins
    cnt = np.empty((3, nkeys), np.float32)
    blo = np.full((3, 3, nkeys), np.inf, np.float32)  # (axis, dim, key)
    bhi = np.full((3, 3, nkeys), -np.inf, np.float32)
    lo_t, hi_t = np.ascontiguousarray(lo.T), np.ascontiguousarray(hi.T)
    for a in range(3):
        key = ebin[:, a] * k + seg
        cnt[a] = np.bincount(key, weights=weight, minlength=nkeys)
        for d in range(3):
            np.minimum.at(blo[a, d], key, lo_t[d])
            np.maximum.at(bhi[a, d], key, hi_t[d])
    # (axis, dim, bin, node): prefix and suffix boxes along the bins run vectorized over
    # the nodes (a short last axis would make every accumulate a slow row loop).
    blo, bhi, cnt = blo.reshape(3, 3, bins, k), bhi.reshape(3, 3, bins, k), cnt.reshape(3, bins, k)

    def area(lo_, hi_):  # (3 axis, 3 dim, n, k) -> (3, n, k)
        d = np.maximum(hi_ - lo_, 0)
        return d[:, 0] * d[:, 1] + d[:, 1] * d[:, 2] + d[:, 2] * d[:, 0]

    left_n = np.cumsum(cnt, axis=1)[:, :-1]
    right_n = left_n[:, -1:] + cnt[:, -1:] - left_n
    # Prefix and suffix boxes by one elementwise step per bin (an accumulate along a
    # middle axis, or over a reversed view, is many times slower).
    llo, lhi, rlo, rhi = blo.copy(), bhi.copy(), blo, bhi
    for j in range(1, bins):
        np.minimum(llo[:, :, j - 1], llo[:, :, j], out=llo[:, :, j])
        np.maximum(lhi[:, :, j - 1], lhi[:, :, j], out=lhi[:, :, j])
        np.minimum(rlo[:, :, bins - j], rlo[:, :, bins - j - 1], out=rlo[:, :, bins - j - 1])
        np.maximum(rhi[:, :, bins - j], rhi[:, :, bins - j - 1], out=rhi[:, :, bins - j - 1])
    left_a = area(llo, lhi)[:, :-1]
    right_a = area(rlo[:, :, 1:], rhi[:, :, 1:])
    cost = left_n * left_a + right_n * right_a  # (3, bins - 1, k)
    cost = np.where((left_n > 0) & (right_n > 0), cost, np.inf).transpose(2, 0, 1).reshape(k, -1)
    best = cost.argmin(axis=1)
    ok = np.isfinite(cost[np.arange(k), best])
    axis, edge = best // (bins - 1), best % (bins - 1)
    rank = np.arange(seg.size) - offs[seg]
    go_left = np.where(ok[seg], ebin[np.arange(seg.size), axis[seg]] <= edge[seg],
                       rank < (counts // 2)[seg])
    tris = np.add.reduceat(weight, offs)
    node_area = _area(np.minimum.reduceat(lo, offs, axis=0), np.maximum.reduceat(hi, offs, axis=0))
    with np.errstate(invalid="ignore", divide="ignore"):
        split_cost = trav_cost + np.where(node_area > 0, cost[np.arange(k), best] / node_area, tris)
    leaf = (tris <= leaf_size) & ((tris <= split_cost) | ~ok)
    return go_left, leaf


class _Nodes:
    """Tree nodes as they are made: ranges of the current element order, depth, children."""

    def __init__(self):
        self.start, self.count, self.depth = [], [], []
        self.parent, self.left = [], []
        self.size = 0

    def add(self, start, count, depth):
        ids = self.size + np.arange(start.size)
        self.start.append(start)
        self.count.append(count)
        self.depth.append(depth)
        self.size += start.size
        return ids

    def link(self, parent, left_ids):
        self.parent.append(parent)
        self.left.append(left_ids)


def _sah_stage(nodes: _Nodes, lo, hi, weight, ids, start, count, depth, bins, trav_cost,
               leaf_size):
    """Split nodes ``ids`` (element ranges ``start, count``) top-down by binned SAH
    until each holds one element or the SAH makes it a leaf.

    Returns the element permutation, the ids of the one-element nodes and of the leaves
    the SAH chose.
    """
    cent = 0.5 * (lo + hi)
    perm = np.arange(lo.shape[0])
    leaves, sah_leaves = [], []
    while ids.size:
        done = count <= 1
        leaves.append(ids[done])
        ids, start, count, depth = ids[~done], start[~done], count[~done], depth[~done]
        if not ids.size:
            break
        size_class = np.select([count == 2, count <= 4, count <= 8], [0, 1, 2], 3)
        go_left = None
        order = np.argsort(size_class, kind="stable")  # group nodes by their bin count
        ids, start, count, depth, size_class = (x[order] for x in (ids, start, count, depth, size_class))
        offs = np.zeros(ids.size, np.int64)
        np.cumsum(count[:-1], out=offs[1:])
        pos = np.arange(count.sum()) - np.repeat(offs - start, count)
        el = perm[pos]
        e_lo, e_hi = np.take(lo, el, axis=0), np.take(hi, el, axis=0)
        e_c, e_w = np.take(cent, el, axis=0), weight[el]
        go_left = np.empty(el.size, bool)
        leaf = np.zeros(ids.size, bool)
        for cls, nb in ((0, 2), (1, 4), (2, 8), (3, bins)):
            sel = np.flatnonzero(size_class == cls)
            if not sel.size:
                continue
            a, b = offs[sel[0]], offs[sel[-1]] + count[sel[-1]]
            go_left[a:b], leaf[sel] = _best_splits(e_lo[a:b], e_hi[a:b], e_c[a:b], e_w[a:b], count[sel],
                                                   min(nb, bins), trav_cost, leaf_size)
        if leaf.any():
            sah_leaves.append(ids[leaf])
            keep = ~leaf
            el_keep = np.repeat(keep, count)
            ids, start, count, depth = ids[keep], start[keep], count[keep], depth[keep]
            el, go_left = el[el_keep], go_left[el_keep]
            offs = np.zeros(ids.size, np.int64)
            np.cumsum(count[:-1], out=offs[1:])
            if not ids.size:
                break
        seg = np.repeat(np.arange(ids.size), count)
        # Stable partition of every node's range: left part, then right part.
        n_left = np.bincount(seg, weights=go_left, minlength=ids.size).astype(np.int64)
        left_rank = np.cumsum(go_left) - go_left
        left_before = np.repeat(np.r_[0, np.cumsum(n_left)[:-1]], count)
        rank = np.arange(el.size) - np.repeat(offs, count)
        dest = np.where(go_left, left_rank - left_before,
                        np.repeat(n_left, count) + rank - (left_rank - left_before))
        perm[np.repeat(start, count) + dest] = el
        child_start = np.stack([start, start + n_left], axis=1).ravel()
        child_count = np.stack([n_left, count - n_left], axis=1).ravel()
        child_depth = np.repeat(depth + 1, 2)
        child_ids = nodes.add(child_start, child_count, child_depth)
        nodes.link(ids, child_ids[::2])
        ids, start, count, depth = child_ids, child_start, child_count, child_depth
    return perm, np.concatenate(leaves), np.concatenate(sah_leaves or [np.zeros(0, np.int64)])


def _cluster_trees(nodes: _Nodes, lo, hi, ids, start, count, depth, size, leaf_size, trav_cost):
    """Below nodes ``ids``, each over a cluster of at most ``size`` triangles (range
    ``start, count`` of ``lo, hi`` in their final order): the tree of least SAH cost
    among all trees whose nodes are contiguous ranges of the cluster's order.

    Interval dynamic programming, vectorized over the clusters: ``cost[i, m]`` is the
    least cost of a subtree over the ``m`` triangles from position ``i``:
    ``A * m`` as one leaf (``m <= leaf_size``), or ``trav_cost * A`` plus the best
    ``cost[i, l] + cost[i + l, m - l]``. About ``size**2 / 2`` elementwise steps over all
    clusters; the triangles never move.
    """
    c = ids.size
    if not c:
        return
    pos = np.arange(size)[:, None]
    rows = start + np.minimum(pos, count - 1)  # (size, C); past the end: repeat the last
    t_lo, t_hi = lo[rows], hi[rows]  # (size, C, 3)
    # Ranges of m triangles from position i, for every i at once: row off[m] + i.
    off = np.r_[0, 0, np.cumsum(np.arange(size, 0, -1))]
    area = np.empty((off[-1], c), np.float32)
    cost = np.empty((off[-1], c), np.float32)
    choice = np.zeros((off[-1], c), np.int8)  # left child's size; 0: one leaf
    b_lo, b_hi = t_lo.copy(), t_hi.copy()
    area[off[1]:off[2]] = cost[off[1]:off[2]] = _area(b_lo, b_hi)
    for m in range(2, size + 1):
        k = size - m + 1  # ranges of m triangles start at 0 .. k - 1
        b_lo, b_hi = np.minimum(b_lo[:k], t_lo[m - 1:]), np.maximum(b_hi[:k], t_hi[m - 1:])
        a_m = area[off[m]:off[m + 1]] = _area(b_lo, b_hi)
        best = np.full((k, c), np.inf, np.float32)
        pick = np.zeros((k, c), np.int8)
        for left in range(1, m):
            split = cost[off[left]:off[left] + k] + cost[off[m - left] + left:off[m - left] + left + k]
            np.copyto(pick, np.int8(left), where=split < best)
            np.minimum(best, split, out=best)
        best += trav_cost * a_m
        if m <= leaf_size:
            leaf_cost = a_m * m
            leaf = leaf_cost <= best
            np.copyto(pick, np.int8(0), where=leaf)
            np.minimum(best, leaf_cost, out=best)
        cost[off[m]:off[m + 1]], choice[off[m]:off[m + 1]] = best, pick
    del cost, area, t_lo, t_hi, b_lo, b_hi
    # Emit the chosen trees top-down, all clusters at once.
    clus, first, m = np.arange(c), np.zeros(c, np.int64), count.astype(np.int64)
    while ids.size:
        left = choice[off[m] + first, clus].astype(np.int64)
        go = left > 0
        ids, clus, first, m, depth = ids[go], clus[go], first[go], m[go], depth[go]
        left = left[go]
        if not ids.size:
            break
        c_first = np.stack([first, first + left], axis=1).ravel()
        c_m = np.stack([left, m - left], axis=1).ravel()
        c_clus = np.repeat(clus, 2)
        c_depth = np.repeat(depth + 1, 2)
        child_ids = nodes.add(start[c_clus] + c_first, c_m, c_depth)
        nodes.link(ids, child_ids[::2])
        ids, clus, first, m, depth = child_ids, c_clus, c_first, c_m, c_depth


def build_topology(lo: np.ndarray, hi: np.ndarray, leaf_size: int, bins: int,
                   trav_cost: float = 0.5):
    """Clustered SAH build (see the module docstring).

    Args:
      lo, hi: ``(F, 3)`` triangle boxes.
      leaf_size: most triangles per leaf.
      bins: SAH bins per axis (top levels).
      trav_cost: a traversal step's cost relative to a triangle test.

    Returns ``(order, nodes)`` as ``bvh._build_topology``: the triangle order (leaves
    contiguous) and per node ``start, count, left, right, depth`` (``left = -1`` for
    leaves; node 0 is the root).
    """
    n = lo.shape[0]
    lo32, hi32 = lo.astype(np.float32), hi.astype(np.float32)
    code = morton_codes(0.5 * (lo32 + hi32))
    order = np.argsort(code)
    code = code[order]
    lo32, hi32 = lo32[order], hi32[order]
    # Cells: Morton cells of at most CELL triangles; groups: cells of at most
    # GROUP // CELL cells (by the code of their first triangle). Both in Morton order.
    cell = _cell_clusters(code, CELL)
    cell_count = np.diff(np.r_[cell, n])
    group = _cell_clusters(code[cell], GROUP // CELL)  # GROUP == CELL: one cell each
    del code
    group_count = np.diff(np.r_[group, cell.size])
    c_lo = np.minimum.reduceat(lo32, cell, axis=0)
    c_hi = np.maximum.reduceat(hi32, cell, axis=0)
    g_lo = np.minimum.reduceat(c_lo, group, axis=0)
    g_hi = np.maximum.reduceat(c_hi, group, axis=0)
    g_w = np.add.reduceat(cell_count, group).astype(np.float64)

    nodes = _Nodes()
    zero = np.zeros(1, np.int64)
    root = nodes.add(zero, np.array([group.size]), zero)
    # Top levels: binned SAH over the groups, down to single groups.
    perm_g, g_leaves, _ = _sah_stage(nodes, g_lo, g_hi, g_w, root, zero, np.array([group.size]),
                                     zero, bins, trav_cost, 0)
    # Node ranges in groups to ranges in cells (groups in their new order).
    cum_c = np.r_[0, np.cumsum(group_count[perm_g])]
    cell_perm = np.repeat(group[perm_g] - cum_c[:-1], group_count[perm_g]) + np.arange(cell.size)
    st, ct = np.concatenate(nodes.start), np.concatenate(nodes.count)
    c_start, c_count = cum_c[st], cum_c[st + ct] - cum_c[st]
    nodes.start, nodes.count = [c_start], [c_count]
    depth = np.concatenate(nodes.depth)
    # Middle levels: binned SAH over the cells of each group, down to single cells.
    perm_c, c_leaves, _ = _sah_stage(
        nodes, c_lo[cell_perm], c_hi[cell_perm], cell_count[cell_perm].astype(np.float64),
        g_leaves, c_start[g_leaves], c_count[g_leaves], depth[g_leaves], bins, trav_cost, 0)
    cell_final = cell_perm[perm_c]
    # Node ranges in cells to ranges in triangles; triangles in Morton order in a cell.
    cum_t = np.r_[0, np.cumsum(cell_count[cell_final])]
    tri_order = np.repeat(cell[cell_final] - cum_t[:-1], cell_count[cell_final]) + np.arange(n)
    st, ct = np.concatenate(nodes.start), np.concatenate(nodes.count)
    t_start, t_count = cum_t[st], cum_t[st + ct] - cum_t[st]
    nodes.start, nodes.count = [t_start], [t_count]
    g_leaves = c_leaves
    depth = np.concatenate(nodes.depth)
    # Bottom levels: inside each cell, the best tree over its Morton order.
    _cluster_trees(nodes, lo32[tri_order], hi32[tri_order], g_leaves, t_start[g_leaves],
                   t_count[g_leaves], depth[g_leaves], int(cell_count.max()), leaf_size, trav_cost)
    start = np.concatenate(nodes.start)
    count = np.concatenate(nodes.count)
    left = np.full(nodes.size, -1, np.int64)
    for parent, l_ids in zip(nodes.parent, nodes.left):
        left[parent] = l_ids
    right = np.where(left >= 0, left + 1, -1)
    return order[tri_order], dict(start=start, count=count, left=left, right=right,
                                  depth=np.concatenate(nodes.depth))
