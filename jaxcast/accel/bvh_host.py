"""Fast host BVH build: binned SAH over Morton clusters, in NumPy.

A top-down binned SAH build touches every triangle once per tree level (20 to 25
levels for a million triangles), and NumPy pays several full-array passes per level.
This build makes the passes over triangles O(1) instead:

1. Sort the triangles once by the 63-bit Morton code of their centroids.
2. Cut the sorted order into **small clusters** (one Morton cell, at most
   ``min(leaf_size, 2)`` triangles) and those into **large clusters** (one Morton cell,
   at most 64 triangles). A cell is a compact box, so a SAH plane rarely wants to cut
   through one.
3. Binned SAH (all three axes, ``bins`` bins) over the large clusters, down to single
   large clusters; then binned SAH over the small clusters inside each of them, down to
   single small clusters. Both passes see a few clusters instead of the triangles.
4. Inside each small cluster of two triangles, the SAH's choice between one leaf and
   two. (Clusters of four with an exact choice among their seven bipartitions made
   worse trees: 12% higher SAH cost on the bunny against 4% for pairs.)

Every node covers a contiguous range of the final triangle order, so node boxes are
computed bottom-up from the leaves, once. Bin boxes and areas only rank candidate
splits, so they are float32.
"""

from __future__ import annotations

import numpy as np

__all__ = ["build_topology", "morton_codes"]

LARGE_CLUSTER = 8
SMALL_CLUSTER = 2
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


def _sweep_stage(nodes: _Nodes, lo, hi, ids, start, count, depth, leaf_size, trav_cost):
    """Split nodes ``ids`` (ranges ``start, count`` of triangles ``lo, hi`` in their
    final order) top-down, each at the position of its range that the SAH likes best,
    until the SAH or a single triangle makes a leaf and no leaf holds more than
    ``leaf_size`` triangles.

    The triangles never move: a node's children are the two halves of its range. Per
    level, nodes are grouped by size (``S`` up to a power of two); a group's boxes are
    gathered into ``(S, k, 3)`` arrays, so the prefix and suffix boxes over a node's
    range are ``S`` elementwise steps over all ``k`` nodes at once.
    """
    n = lo.shape[0]
    while ids.size:
        split = count > 1
        ids, start, count, depth = ids[split], start[split], count[split], depth[split]
        if not ids.size:
            break
        cut = np.empty(ids.size, np.int64)  # left child's size; 0: the node stays a leaf
        size_class = np.ceil(np.log2(count)).astype(np.int64)
        for cls in np.unique(size_class):
            sel = np.flatnonzero(size_class == cls)
            cnt = count[sel]
            s = int(cnt.max())
            pos = np.arange(s)[:, None]
            valid = pos < cnt  # (S, k)
            rows = np.minimum(start[sel] + pos, n - 1)
            g_lo = np.where(valid[..., None], lo[rows], np.inf)  # (S, k, 3)
            g_hi = np.where(valid[..., None], hi[rows], -np.inf)
            p_lo, p_hi, q_lo, q_hi = g_lo.copy(), g_hi.copy(), g_lo.copy(), g_hi.copy()
            for j in range(1, s):  # prefix boxes, then suffix boxes
                np.minimum(p_lo[j - 1], p_lo[j], out=p_lo[j])
                np.maximum(p_hi[j - 1], p_hi[j], out=p_hi[j])
                np.minimum(q_lo[s - j], q_lo[s - j - 1], out=q_lo[s - j - 1])
                np.maximum(q_hi[s - j], q_hi[s - j - 1], out=q_hi[s - j - 1])
            left_n = np.arange(1, s, dtype=np.float32)[:, None]
            right_n = cnt.astype(np.float32) - left_n
            cost = left_n * _area(p_lo[:-1], p_hi[:-1]) + right_n * _area(q_lo[1:], q_hi[1:])
            cost = np.where(right_n > 0, cost, np.inf)  # (S - 1, k)
            best = cost.argmin(axis=0)
            best_cost = cost[best, np.arange(sel.size)]
            last = cnt - 1
            node_area = _area(p_lo[last, np.arange(sel.size)], p_hi[last, np.arange(sel.size)])
            with np.errstate(invalid="ignore", divide="ignore"):
                split_cost = trav_cost + np.where(node_area > 0, best_cost / node_area, cnt)
            leaf = (cnt <= leaf_size) & (cnt <= split_cost)
            cut[sel] = np.where(leaf, 0, best + 1)
        keep = cut > 0
        ids, start, count, depth, cut = ids[keep], start[keep], count[keep], depth[keep], cut[keep]
        if not ids.size:
            break
        child_start = np.stack([start, start + cut], axis=1).ravel()
        child_count = np.stack([cut, count - cut], axis=1).ravel()
        child_depth = np.repeat(depth + 1, 2)
        child_ids = nodes.add(child_start, child_count, child_depth)
        nodes.link(ids, child_ids[::2])
        ids, start, count, depth = child_ids, child_start, child_count, child_depth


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
    # Clusters: Morton cells of at most LARGE_CLUSTER triangles, in Morton order.
    large = _cell_clusters(code, LARGE_CLUSTER)
    del code
    large_count = np.diff(np.r_[large, n])
    g_lo = np.minimum.reduceat(lo32, large, axis=0)
    g_hi = np.maximum.reduceat(hi32, large, axis=0)

    nodes = _Nodes()
    root = nodes.add(np.zeros(1, np.int64), np.array([large.size]), np.zeros(1, np.int64))
    # Top levels: binned SAH over the clusters, down to single clusters.
    perm_g, g_leaves, _ = _sah_stage(nodes, g_lo, g_hi, large_count.astype(np.float64), root,
                                     np.zeros(1, np.int64), np.array([large.size]),
                                     np.zeros(1, np.int64), bins, trav_cost, 0)
    # Clusters in their new order, triangles in Morton order inside each.
    cum_t = np.r_[0, np.cumsum(large_count[perm_g])]
    tri_order = np.repeat(large[perm_g] - cum_t[:-1], large_count[perm_g]) + np.arange(n)
    st = np.concatenate(nodes.start)
    ct = np.concatenate(nodes.count)
    t_start, t_count = cum_t[st], cum_t[st + ct] - cum_t[st]
    nodes.start, nodes.count = [t_start], [t_count]
    depth = np.concatenate(nodes.depth)
    # Bottom levels: SAH sweeps over the Morton order inside each cluster.
    _sweep_stage(nodes, lo32[tri_order], hi32[tri_order], g_leaves, t_start[g_leaves],
                 t_count[g_leaves], depth[g_leaves], leaf_size, trav_cost)
    start = np.concatenate(nodes.start)
    count = np.concatenate(nodes.count)
    left = np.full(nodes.size, -1, np.int64)
    for parent, l_ids in zip(nodes.parent, nodes.left):
        left[parent] = l_ids
    right = np.where(left >= 0, left + 1, -1)
    return order[tri_order], dict(start=start, count=count, left=left, right=right,
                                  depth=np.concatenate(nodes.depth))
