"""Fast host BVH build: binned SAH over Morton cells, least-SAH trees inside them, in NumPy.

A top-down binned SAH build touches every triangle once per tree level (20 to 25
levels for a million triangles), and NumPy pays several full-array passes per level.
This build runs its per-level passes over cells of up to eight triangles instead:

1. Sort the triangles once by the 63-bit Morton code of their centroids.
2. Cut the sorted order into **cells**: one Morton cell each, at most ``CELL`` (8)
   triangles. A cell is a compact box, so a SAH plane rarely wants to cut through one.
3. Binned SAH (all three axes, ``bins`` bins) over the cells, down to single cells.
   Nodes of more than ``GROUP_SPLIT`` groups (Morton runs of cells, at most ``GROUP``
   triangles) are split over the groups instead: a plane through such a node moves few
   groups that it cuts, and the levels over the groups touch fewer elements. (Groups
   all the way down to single groups made trees of 4% to 8% higher SAH cost.)
4. Inside each cell, the tree of least SAH cost among those whose nodes are contiguous
   ranges of the cell's Morton order, by interval dynamic programming vectorized over
   all cells (leaf or split decided by the same cost).

Every node covers a contiguous range of the final triangle order, so node boxes are
computed bottom-up from the leaves, once. Bin boxes and areas only rank candidate
splits, so they are float32.
"""

from __future__ import annotations

import numpy as np

from .morton import HOST_BITS, morton_codes

__all__ = ["build_topology"]

GROUP = 64  # most triangles in a group of cells
GROUP_SPLIT = 512  # nodes of more groups than this split over groups
CELL = 8  # most triangles in a cell


def _morton_order(code: np.ndarray) -> np.ndarray:
    """``argsort(code)``, ties by index: a sort of values (several times faster in NumPy
    than an argsort) over the codes' top bits with the index in the low bits, then a
    stable argsort of the nearly sorted codes where dropped bits left them out of order."""
    n = code.size
    idx_bits = max(1, (n - 1).bit_length())
    keep = min(63, 64 - idx_bits)  # top code bits that fit beside the index
    packed = (code >> np.uint64(63 - keep)) << np.uint64(idx_bits)
    packed |= np.arange(n, dtype=np.uint64)
    packed.sort()
    order = (packed & np.uint64(2**idx_bits - 1)).astype(np.int64)
    del packed
    sorted_code = code[order]
    if (sorted_code[1:] < sorted_code[:-1]).any():
        order = order[np.argsort(sorted_code, kind="stable")]
    return order


def _cell_clusters(code: np.ndarray, max_size: int) -> np.ndarray:
    """Starts of clusters of at most ``max_size`` consecutive sorted codes, each inside
    one Morton cell: the finest cell level whose occupied cells hold ``max_size / 2``
    on average, cells holding more cut into runs of ``max_size``."""
    n = code.size
    if max_size <= 1:
        return np.arange(n)
    diff = code[1:] ^ code[:-1]
    # Occupied cells shrink with the level: bisect for the finest level with enough
    # codes per cell (the coarsest level if none has).
    levels = list(range(0, 3 * HOST_BITS + 3, 3))
    lo_i, hi_i = 0, len(levels) - 1
    while lo_i < hi_i:
        mid = (lo_i + hi_i) // 2
        if n / (1 + np.count_nonzero(diff >> np.uint64(levels[mid]))) >= max_size / 2:
            hi_i = mid
        else:
            lo_i = mid + 1
    shift = levels[lo_i]
    new = np.empty(n, bool)
    new[0] = True
    np.not_equal(diff >> np.uint64(shift), 0, out=new[1:])
    del diff
    # Cells of more than max_size codes are cut into runs of max_size.
    starts = np.flatnonzero(new)
    runs = (np.diff(np.r_[starts, n]) - 1) // max_size + 1
    if (runs == 1).all():
        return starts
    first = np.cumsum(runs) - runs
    return np.repeat(starts, runs) + (np.arange(runs.sum()) - np.repeat(first, runs)) * max_size


def _area_t(lo, hi):  # boxes along the first axis
    d = np.maximum(hi - lo, 0.0)
    return d[0] * d[1] + d[1] * d[2] + d[2] * d[0]


def _best_splits(lo, hi, cent, weight, counts, offs, seg, bins, trav_cost, leaf_size):
    """Best binned-SAH split of k nodes whose E elements are node-contiguous.

    Args: element boxes ``lo, hi`` and doubled centroids ``cent`` ``(3, E)`` float32,
    weights ``(E,)`` (triangles per element), node element counts ``(k,)`` (all >= 2),
    their offsets ``(k,)`` and each element's node ``seg (E,)``.

    Returns ``(go_left (E,) bool, leaf (k,) bool)``: per element whether it goes left
    (every node gets two non-empty sides; nodes whose centroids coincide are halved by
    position), per node whether one leaf costs less than the split by the SAH (only for
    nodes of at most ``leaf_size`` triangles).
    """
    k = counts.size
    if (counts == 2).all():  # one way to split a pair
        a_lo, a_hi, b_lo, b_hi = lo[:, 0::2], hi[:, 0::2], lo[:, 1::2], hi[:, 1::2]
        node_area = _area_t(np.minimum(a_lo, b_lo), np.maximum(a_hi, b_hi))
        w0, w1 = weight[0::2].astype(np.float64), weight[1::2].astype(np.float64)
        tris = w0 + w1
        with np.errstate(invalid="ignore", divide="ignore"):
            split_cost = trav_cost + np.where(
                node_area > 0, (w0 * _area_t(a_lo, a_hi) + w1 * _area_t(b_lo, b_hi)) / node_area, tris)
        go_left = np.zeros(2 * k, bool)
        go_left[0::2] = True
        return go_left, (tris <= leaf_size) & (tris <= split_cost)
    cmin = np.minimum.reduceat(cent, offs, axis=1)
    cmax = np.maximum.reduceat(cent, offs, axis=1)
    extent = cmax - cmin
    scale = np.where(extent > 0, bins / np.where(extent > 0, extent, 1), 0).astype(np.float32)
    ebin = ((cent - np.repeat(cmin, counts, axis=1)) * np.repeat(scale, counts, axis=1)).astype(np.int32)
    np.clip(ebin, 0, bins - 1, out=ebin)
    nkeys = k * bins
    cnt = np.empty((3, nkeys), np.float32)
    blo = np.full((3, 3, nkeys), np.inf, np.float32)  # (axis, dim, key)
    bhi = np.full((3, 3, nkeys), -np.inf, np.float32)
    key = ebin * np.int32(k)
    key += seg
    for a in range(3):
        cnt[a] = np.bincount(key[a], weights=weight, minlength=nkeys)
        for d in range(3):
            np.minimum.at(blo[a, d], key[a], lo[d])
            np.maximum.at(bhi[a, d], key[a], hi[d])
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
    best_cost = cost[np.arange(k), best]
    ok = np.isfinite(best_cost)
    axis, edge = best // (bins - 1), best % (bins - 1)
    go_left = np.take_along_axis(ebin, np.repeat(axis, counts)[None], axis=0)[0] <= np.repeat(edge, counts)
    if not ok.all():
        rank = np.arange(seg.size) - np.repeat(offs, counts)
        halve = np.repeat(~ok, counts)
        go_left[halve] = (rank < np.repeat(counts // 2, counts))[halve]
    # The node's box is every bin's box along any axis.
    tris = (left_n[0, -1] + cnt[0, -1]).astype(np.float64)
    node_area = _area_t(llo[0, :, -1], lhi[0, :, -1])
    with np.errstate(invalid="ignore", divide="ignore"):
        split_cost = trav_cost + np.where(node_area > 0, best_cost / node_area, tris)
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


_SIZE_CLASSES = ((2, 2), (4, 4), (8, 8))  # (most elements, bins) below the full bin count


def _size_class(count):
    return np.searchsorted(np.array([c for c, _ in _SIZE_CLASSES]), count).astype(np.int8)


def _stage_splits(x, count, offs, seg, bins, trav_cost, leaf_size):
    """Binned SAH splits of the live nodes of a stage, one size class at a time (fewer
    bins for small nodes): ``(go_left (E,), leaf (K,))`` for their elements ``x`` (rows
    0-5 boxes, row 6 weights; node ``i`` owns ``count[i]`` elements from ``offs[i]``,
    ``seg`` the node of each element)."""
    cent = x[0:3] + x[3:6]
    go_left = np.empty(x.shape[1], bool)
    leaf = np.zeros(count.size, bool)
    bounds = np.searchsorted(_size_class(count), np.arange(len(_SIZE_CLASSES) + 2))
    for c in range(len(_SIZE_CLASSES) + 1):
        n0, n1 = bounds[c], bounds[c + 1]
        if n0 == n1:
            continue
        nb = min(_SIZE_CLASSES[c][1] if c < len(_SIZE_CLASSES) else bins, bins)
        e0, e1 = offs[n0], offs[n1 - 1] + count[n1 - 1]
        go_left[e0:e1], leaf[n0:n1] = _best_splits(
            x[0:3, e0:e1], x[3:6, e0:e1], cent[:, e0:e1], x[6, e0:e1], count[n0:n1],
            offs[n0:n1] - e0, seg[e0:e1] - np.int32(n0), nb, trav_cost, leaf_size)
    return go_left, leaf


def _sah_stage(nodes: _Nodes, lo, hi, weight, ids, start, count, depth, bins, trav_cost,
               leaf_size, min_count=1):
    """Split nodes ``ids`` (element ranges ``start, count``) top-down by binned SAH
    until each holds at most ``min_count`` elements or the SAH makes it a leaf.

    Returns the element permutation, the ids of the nodes of at most ``min_count``
    elements and of the leaves the SAH chose.
    """
    perm = np.arange(lo.shape[0])
    leaves, sah_leaves = [], []
    one = count <= min_count
    leaves.append(ids[one])
    # The live nodes' elements are kept node-contiguous and in place in ``x``: boxes
    # (rows 0 to 5) and weights (row 6), component-major, nodes grouped by size class
    # (fewer bins for small nodes).
    keep = ~one
    order = np.argsort(_size_class(count[keep]), kind="stable")
    ids, start, count, depth = (v[keep][order] for v in (ids, start, count, depth))
    offs = np.cumsum(count) - count
    src = np.arange(count.sum()) + np.repeat(start - offs, count)
    x = np.take(np.concatenate([lo.T, hi.T, weight.astype(np.float32)[None]]), src, axis=1)
    el = src
    while ids.size:
        k = ids.size
        offs = np.zeros(k, np.int64)
        np.cumsum(count[:-1], out=offs[1:])
        seg = np.repeat(np.arange(k, dtype=np.int32), count)
        go_left, leaf = _stage_splits(x, count, offs, seg, bins, trav_cost, leaf_size)
        if leaf.any():
            sah_leaves.append(ids[leaf])
            go_left[np.repeat(leaf, count)] = True  # stays whole; dropped below
        # Stable partition of every node's range: left part, then right part.
        before = np.zeros(el.size + 1, np.int64)
        np.cumsum(go_left, out=before[1:])
        n_left = before[offs + count] - before[offs]
        n_left[leaf] = count[leaf]
        child_start = np.stack([start, start + n_left], axis=1).ravel()
        child_count = np.stack([n_left, count - n_left], axis=1).ravel()
        split = np.repeat(~leaf, 2)
        child_start, child_count = child_start[split], child_count[split]
        child_depth = np.repeat(depth[~leaf] + 1, 2)
        child_ids = nodes.add(child_start, child_count, child_depth)
        nodes.link(ids[~leaf], child_ids[::2])
        # Each element's child (2 per node; -1: the node became a leaf) and rank in it.
        rank = before[:-1] - np.repeat(before[offs], count)  # left rank
        pos = np.arange(el.size) - np.repeat(offs, count)
        rank = np.where(go_left, rank, pos - rank)
        slot = np.full(2 * k, -1, np.int64)
        slot[split] = np.arange(child_ids.size)
        child = slot[2 * seg + ~go_left]
        # Leaves and small children are done; the rest go on, grouped by class.
        done = child_count <= min_count
        leaves.append(child_ids[done])
        live = ~done
        live_ids = np.flatnonzero(live)
        order = live_ids[np.argsort(_size_class(child_count[live]), kind="stable")]
        new_off = np.full(child_ids.size, -1, np.int64)
        new_off[order] = np.cumsum(child_count[order]) - child_count[order]
        tgt = np.where(child >= 0, new_off[np.maximum(child, 0)], -1)
        final = (tgt < 0) & (child >= 0)  # in children that are done
        perm[child_start[child[final]] + rank[final]] = el[final]
        if leaf.any():
            in_leaf = child < 0
            perm[np.repeat(start[leaf], count[leaf]) + rank[in_leaf]] = el[in_leaf]
        move = tgt >= 0
        dest = tgt[move] + rank[move]
        src = np.empty(dest.size, np.int64)
        src[dest] = np.flatnonzero(move)
        x = np.take(x, src, axis=1)
        el = el[src]
        ids, start, count, depth = (child_ids[order], child_start[order], child_count[order],
                                    child_depth[order])
    return perm, np.concatenate(leaves), np.concatenate(sah_leaves or [np.zeros(0, np.int64)])


def _cluster_trees(nodes: _Nodes, lo, hi, rows_of, ids, start, count, depth, size, leaf_size,
                   trav_cost):
    """Below nodes ``ids``, each over a cluster of at most ``size`` triangles (range
    ``start, count`` of the final order; triangle boxes ``lo[rows_of], hi[rows_of]``
    ``(F, 3)`` in that order): the tree of least SAH cost among all trees whose nodes
    are contiguous ranges of the cluster's order.

    Interval dynamic programming, vectorized over the clusters: ``cost[i, m]`` is the
    least cost of a subtree over the ``m`` triangles from position ``i``:
    ``A * m`` as one leaf (``m <= leaf_size``), or ``trav_cost * A`` plus the best
    ``cost[i, l] + cost[i + l, m - l]``. About ``size**3 / 6`` elementwise steps, each
    over the clusters that hold its range; the triangles never move.
    """
    big = count > 1  # a one-triangle cluster is a leaf already
    ids, start, count, depth = ids[big], start[big], count[big], depth[big]
    # Largest clusters first: those holding ranges of m triangles are a prefix.
    order = np.argsort(-count.astype(np.int8), kind="stable")
    ids, start, count, depth = ids[order], start[order], count[order], depth[order]
    c = ids.size
    if not c:
        return
    n_at_least = np.searchsorted(-count, -np.arange(size + 2), side="right")  # clusters with >= m
    # Ranges of m triangles from position i, for every i at once: row off[m] + i.
    off = np.r_[0, 0, np.cumsum(np.arange(size, 0, -1))]
    cost = np.empty((off[-1], c), np.float32)  # entries past a cluster's end stay unset
    choice = np.zeros((off[-1], c), np.int8)  # left child's size; 0: one leaf
    # (3, size, C): triangle i of each cluster; each coordinate's rows contiguous.
    t_lo = np.empty((3, size, c), np.float32)
    t_hi = np.empty((3, size, c), np.float32)
    for i in range(size):
        w = n_at_least[i + 1]
        rows = np.take(rows_of, start[:w] + i)
        t_lo[:, i, :w] = np.take(lo, rows, axis=0).T
        t_hi[:, i, :w] = np.take(hi, rows, axis=0).T
        cost[off[1] + i, :w] = _area_t(t_lo[:, i, :w], t_hi[:, i, :w])
    b_lo, b_hi = t_lo.copy(), t_hi.copy()  # row i: the box of the range from i, in place
    for m in range(2, size + 1):
        for i in range(size - m + 1):
            w = n_at_least[m + i]  # the clusters holding the range of m from i
            if not w:
                break
            lo_i, hi_i = b_lo[:, i, :w], b_hi[:, i, :w]
            np.minimum(lo_i, t_lo[:, i + m - 1, :w], out=lo_i)
            np.maximum(hi_i, t_hi[:, i + m - 1, :w], out=hi_i)
            a_m = _area_t(lo_i, hi_i)
            best = np.full(w, np.inf, np.float32)
            pick = np.zeros(w, np.int8)
            for left in range(1, m):
                split = cost[off[left] + i, :w] + cost[off[m - left] + i + left, :w]
                np.copyto(pick, np.int8(left), where=split < best)
                np.minimum(best, split, out=best)
            best += trav_cost * a_m
            if m <= leaf_size:
                leaf_cost = a_m * m
                np.copyto(pick, np.int8(0), where=leaf_cost <= best)
                np.minimum(best, leaf_cost, out=best)
            cost[off[m] + i, :w], choice[off[m] + i, :w] = best, pick
    del cost, t_lo, t_hi, b_lo, b_hi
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

    Returns ``(order, nodes, (lo, hi))``: ``order, nodes`` as ``bvh._build_topology``
    (the triangle order, leaves contiguous, and per node ``start, count, left, right,
    depth``; ``left = -1`` for leaves; node 0 is the root), and the boxes in that order
    (the input's dtype).
    """
    n = lo.shape[0]
    lo32, hi32 = lo.astype(np.float32, copy=False), hi.astype(np.float32, copy=False)
    code = morton_codes(lo32 + hi32)  # doubled centroids: the same quantized codes
    order = _morton_order(code)
    code = code[order]
    lo_m, hi_m = np.take(lo, order, axis=0), np.take(hi, order, axis=0)  # Morton order
    lo32, hi32 = lo_m.astype(np.float32, copy=False), hi_m.astype(np.float32, copy=False)
    # Cells: Morton cells of at most CELL triangles; groups: runs of at most
    # GROUP // CELL cells in one Morton cell (by the code of their first triangle).
    cell = _cell_clusters(code, CELL)
    cell_count = np.diff(np.r_[cell, n])
    group = _cell_clusters(code[cell], GROUP // CELL)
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
    # Top levels: binned SAH over the groups while a node holds many.
    perm_g, g_leaves, _ = _sah_stage(nodes, g_lo, g_hi, g_w, root, zero, np.array([group.size]),
                                     zero, bins, trav_cost, 0, min_count=GROUP_SPLIT)
    # Node ranges in groups to ranges in cells (groups in their new order).
    cum_c = np.r_[0, np.cumsum(group_count[perm_g])]
    cell_perm = np.repeat(group[perm_g] - cum_c[:-1], group_count[perm_g]) + np.arange(cell.size)
    st, ct = np.concatenate(nodes.start), np.concatenate(nodes.count)
    c_start, c_count = cum_c[st], cum_c[st + ct] - cum_c[st]
    nodes.start, nodes.count = [c_start], [c_count]
    depth = np.concatenate(nodes.depth)
    # Middle levels: binned SAH over the cells, down to single cells.
    perm_c, c_leaves, _ = _sah_stage(
        nodes, np.take(c_lo, cell_perm, axis=0), np.take(c_hi, cell_perm, axis=0),
        cell_count[cell_perm].astype(np.float64), g_leaves, c_start[g_leaves], c_count[g_leaves],
        depth[g_leaves], bins, trav_cost, 0)
    cell_final = cell_perm[perm_c]
    # Node ranges in cells to ranges in triangles; triangles in Morton order in a cell.
    cum_t = np.r_[0, np.cumsum(cell_count[cell_final])]
    tri_order = np.repeat(cell[cell_final] - cum_t[:-1], cell_count[cell_final]) + np.arange(n)
    st, ct = np.concatenate(nodes.start), np.concatenate(nodes.count)
    t_start, t_count = cum_t[st], cum_t[st + ct] - cum_t[st]
    nodes.start, nodes.count = [t_start], [t_count]
    depth = np.concatenate(nodes.depth)
    # Bottom levels: inside each cell, the best tree over its Morton order.
    _cluster_trees(nodes, lo32, hi32, tri_order, c_leaves, t_start[c_leaves], t_count[c_leaves],
                   depth[c_leaves], int(cell_count.max()), leaf_size, trav_cost)
    start = np.concatenate(nodes.start)
    count = np.concatenate(nodes.count)
    left = np.full(nodes.size, -1, np.int64)
    for parent, l_ids in zip(nodes.parent, nodes.left):
        left[parent] = l_ids
    right = np.where(left >= 0, left + 1, -1)
    boxes = np.take(lo_m, tri_order, axis=0), np.take(hi_m, tri_order, axis=0)
    return order[tri_order], dict(start=start, count=count, left=left, right=right,
                                  depth=np.concatenate(nodes.depth)), boxes
