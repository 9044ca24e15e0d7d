"""Binary space partition (Fuchs, Kedem and Naylor 1980): painter's order for any
viewpoint, and front-to-back ray casting.

Built once on the host, the tree answers the painter's problem for a moving camera
without a per-frame sort: an in-order walk that visits, at every node, the subtree on
the far side of the node's plane, then the node's polygons, then the near side,
lists the polygons back to front (:func:`painter_order`). Walked the other way round
along a ray it lists them front to back, so the first polygon hit is the nearest
(the accelerator protocol of :mod:`jaxcast.accel.base`, used by
:func:`jaxcast.closest_hit` and :func:`jaxcast.any_hit` for 3D trees). Point queries
(:func:`jaxcast.closest_point`) sweep the input triangles (:attr:`BSP.point_triangles`,
degenerate ones included), as :class:`jaxcast.BruteForce` does: exact, ``F / 2`` loop
iterations per point.

Conventions:

* A triangle ``(a, b, c)`` faces the side its normal ``(b - a) x (c - a)`` points to;
  a 2D segment ``p0 -> p1`` faces its left, normal ``(p1 - p0)`` rotated by +90 deg.
  Each node's plane is its splitter's plane with the splitter's orientation; "front"
  children hold what lies on the normal's side.
* A point is *on* a plane when its distance is at most ``tolerance * diameter`` (the
  scene's bounding-box diagonal). A polygon with every vertex on the plane is
  **coplanar** and is stored in the node, whichever way it faces (its own facing is
  kept in ``fragment_flipped``); one with vertices strictly on both sides is split,
  and a vertex on the plane is never split off, so near-coplanar and nearly-touching
  polygons make no slivers. Split points are interpolated from an edge's two
  endpoints in a fixed (lexicographic) order, so two triangles sharing an edge get
  the same point and no crack opens between them.
* Every fragment keeps the exact plane of its input polygon (planes are computed once,
  in float64, from the inputs), so fragments tile their polygon: same plane, same
  total area.
* Degenerate inputs (a segment shorter than the tolerance; a triangle thinner than
  it) have no plane, cover nothing and are dropped; ``stats["degenerate"]`` counts
  them. Input with no non-degenerate polygon raises ``ValueError``.

Layout (``m`` fragments, ``N`` nodes, ``D`` = 2 or 3 dimensions, ``K`` = D vertices):

=======================  ===============  ===========================================
array                    shape, dtype     meaning
=======================  ===============  ===========================================
``fragments``            (m, K, D) float  fragment geometry, node by node (the node's
                                          splitter first), nodes in breadth-first order
``source``               (m,) int32       input polygon of each fragment
``fragment_faces``       (m, K*D) float   that input polygon's vertices: what rays are
                                          tested against (see below)
``fragment_node``        (m,) int32       node that stores the fragment
``fragment_flipped``     (m,) bool        fragment faces against its node's normal
``node_plane``           (N, D+1) float   unit normal and offset: ``n . x = offset``
``node_front``           (N,) int32       front child node, -1 if none (root is 0)
``node_back``            (N,) int32       back child node, -1 if none
``node_start``           (N,) int32       first fragment of the node
``node_count``           (N,) int32       fragments stored in the node (>= 1)
=======================  ===============  ===========================================

Rays meet a fragment's *input triangle* (``fragment_faces``), not the fragment: the
fragments' split vertices are rounded to the stored dtype, which leaves cracks between
fragments where a ray through a shared edge can slip through, while the input
triangles are watertight under the watertight kernel. A hit outside the fragment's
region is still a real hit, and traversal keeps the nearest, so the answer is the
same; a face met through several fragments is one crossing for ``all_hits``.
"""

from __future__ import annotations

import functools
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .. import kernels
from .._pytree import pytree_dataclass, replace, static_field
from ..geometry import Mesh, TriangleTable, float_dtype
from .._checks import check_int
from .base import (Accelerator, BuildInfo, array_bytes, gather_rows, point_triangle_distance2,
                   test_triangles)
from .brute import sweep_rows
from .stack import NO_NODE, read_slot, write_slot

__all__ = ["BSP", "painter_order", "SPLITTERS"]

SPLITTERS = ("first", "random", "sampled")
# Painter's stack holds visit entries (node id >= 0) and emit entries ``-2 - fragment``.
_EMIT_CHUNK = 8  # fragments a node emits per loop iteration (more: it re-queues itself)
# Rounding of a plane distance evaluated in the compute dtype at the scene's coordinates,
# in ulps of the larger of its coordinate magnitude and diameter: the ray traversal's
# margin on top of the build's tolerance (a dot product of 3 terms and an offset, with
# room for the fragments' own rounding).
PLANE_DISTANCE_ULPS = 64
# The smallest "on the plane" tolerance, in float64 ulps of the diameter.
MIN_TOLERANCE_ULPS = 8
#: Input triangles a point query's lane tests per loop iteration (as BruteForce's default).
POINT_SWEEP_PER_STEP = 2


# --- build (host, NumPy) ---------------------------------------------------------------
def _validate_polygons(polygons: Any) -> np.ndarray:
    if isinstance(polygons, Mesh):
        if isinstance(polygons.vertices, jax.core.Tracer):
            raise ValueError("polygons (a Mesh) must have concrete vertices to build a BSP, not traced")
        verts, faces = np.asarray(polygons.vertices), np.asarray(polygons.faces)
        return verts[faces].astype(np.float64)
    if isinstance(polygons, jax.core.Tracer):
        raise ValueError("polygons must be concrete (NumPy) to build a BSP, not traced")
    try:
        arr = np.asarray(polygons)
    except (ValueError, TypeError) as e:
        raise ValueError(f"polygons must be an array of shape (n, 2, 2) or (n, 3, 3): {e}") from None
    if arr.ndim != 3 or arr.shape[1:] not in ((2, 2), (3, 3)):
        raise ValueError(
            "polygons must have shape (n, 2, 2) (2D segments) or (n, 3, 3) (3D triangles), "
            f"got {arr.shape}")
    if arr.shape[0] == 0:
        raise ValueError("polygons is empty: a BSP needs at least one polygon")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"polygons must be numeric, got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    finite = np.isfinite(arr).all(axis=(1, 2))
    if not finite.all():
        raise ValueError(
            f"polygons must be finite: {int((~finite).sum())} polygons hold NaN or inf "
            f"(first: polygon {int(np.flatnonzero(~finite)[0])})")
    return arr


def _planes(polys: np.ndarray, eps: float):
    """Unit normals ``(n, D)``, offsets ``(n,)`` and a degenerate mask ``(n,)``."""
    if polys.shape[-1] == 2:
        d = polys[:, 1] - polys[:, 0]
        length = np.linalg.norm(d, axis=1)
        normal = np.stack([-d[:, 1], d[:, 0]], axis=1)
        degenerate = length <= eps
        norm = length
    else:
        a, b, c = polys[:, 0], polys[:, 1], polys[:, 2]
        normal = np.cross(b - a, c - a)
        norm = np.linalg.norm(normal, axis=1)
        longest = np.max(np.linalg.norm(polys - np.roll(polys, 1, axis=1), axis=2), axis=1)
        # twice the area over the longest edge: the triangle's smallest height
        degenerate = (longest <= eps) | (norm <= eps * longest)
    normal = normal / np.where(degenerate, 1.0, norm)[:, None]
    offset = np.einsum("nd,nd->n", normal, polys.mean(axis=1))
    return normal, offset, degenerate


def _ragged_arange(counts: np.ndarray) -> np.ndarray:
    """``concatenate([arange(c) for c in counts])`` without a Python loop."""
    total = int(counts.sum())
    starts = np.cumsum(counts) - counts
    return np.arange(total) - np.repeat(starts, counts)


def _edge_point(p: np.ndarray, q: np.ndarray, dp: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """Where the plane crosses edge ``p q`` (signed distances ``dp``, ``dq`` of opposite
    signs), interpolated from the lexicographically smaller endpoint so that both
    triangles sharing the edge compute the same point bit for bit."""
    swap = np.zeros(p.shape[0], bool)
    decided = np.zeros(p.shape[0], bool)
    for k in range(p.shape[1]):
        diff = p[:, k] != q[:, k]
        swap |= ~decided & diff & (p[:, k] > q[:, k])
        decided |= diff
    a = np.where(swap[:, None], q, p)
    b = np.where(swap[:, None], p, q)
    da = np.where(swap, dq, dp)
    db = np.where(swap, dp, dq)
    return a + (da / (da - db))[:, None] * (b - a)


def _split(geo: np.ndarray, dist: np.ndarray, side: np.ndarray):
    """Split polygons that the plane crosses into pieces on either side.

    Args: ``geo (X, K, D)``, vertex distances ``dist (X, K)``, vertex sides
    ``side (X, K)`` in ``{-1, 0, 1}`` (0: on the plane); every polygon has a +1 and a
    -1 vertex.

    Returns ``(pieces (Y, K, D), parent (Y,) index into X, piece_side (Y,) +-1,
    piece_rank (Y,))``. Pieces keep their parent's winding.
    """
    x = geo.shape[0]
    if x == 0:
        empty = np.zeros(0, np.int64)
        return geo[:0], empty, empty, empty
    if geo.shape[1] == 2:  # segment: one piece each side of the crossing point
        p = _edge_point(geo[:, 0], geo[:, 1], dist[:, 0], dist[:, 1])
        pieces = np.concatenate([np.stack([geo[:, 0], p], 1), np.stack([p, geo[:, 1]], 1)])
        parent = np.concatenate([np.arange(x), np.arange(x)])
        pside = np.concatenate([side[:, 0], side[:, 1]])
        rank = np.repeat([0, 1], x)
        return pieces, parent, pside, rank
    zero = side == 0
    has_zero = zero.any(axis=1)
    lone_sign = -np.sign(side.sum(axis=1))  # (+,+,-) sums to 1: the '-' vertex is alone
    first = np.where(has_zero, np.argmax(zero, axis=1), np.argmax(side == lone_sign[:, None], axis=1))
    idx = (first[:, None] + np.arange(3)) % 3  # rotate: winding is kept
    v = np.take_along_axis(geo, idx[:, :, None], axis=1)
    d = np.take_along_axis(dist, idx, axis=1)
    s = np.take_along_axis(side, idx, axis=1)
    v0, v1, v2 = v[:, 0], v[:, 1], v[:, 2]
    out, parent, pside, rank = [], [], [], []
    # One vertex on the plane: the opposite edge is cut, two triangles.
    a = np.flatnonzero(has_zero)
    if a.size:
        p = _edge_point(v1[a], v2[a], d[a, 1], d[a, 2])
        out += [np.stack([v0[a], v1[a], p], 1), np.stack([v0[a], p, v2[a]], 1)]
        parent += [a, a]
        pside += [s[a, 1], s[a, 2]]
        rank += [np.zeros_like(a), np.ones_like(a)]
    # One vertex alone on its side: two edges are cut, a triangle and a quad (two).
    b = np.flatnonzero(~has_zero)
    if b.size:
        p01 = _edge_point(v0[b], v1[b], d[b, 0], d[b, 1])
        p02 = _edge_point(v0[b], v2[b], d[b, 0], d[b, 2])
        out += [np.stack([v0[b], p01, p02], 1), np.stack([p01, v1[b], v2[b]], 1),
                np.stack([p01, v2[b], p02], 1)]
        parent += [b, b, b]
        pside += [s[b, 0], -s[b, 0], -s[b, 0]]
        rank += [np.zeros_like(b), np.ones_like(b), np.full_like(b, 2)]
    return (np.concatenate(out), np.concatenate(parent), np.concatenate(pside).astype(np.int64),
            np.concatenate(rank))


def _classify(geo, normal, offset, eps):
    """Vertex distances ``(X, K)`` and sides in ``{-1, 0, 1}`` to one plane per polygon."""
    dist = np.einsum("xkd,xd->xk", geo, normal) - offset[:, None]
    side = np.where(dist > eps, 1, np.where(dist < -eps, -1, 0))
    return dist, side


def _choose_splitters(splitter, geo, src, starts, counts, normal, offset, eps, rng,
                      candidates, split_weight):
    """Position (into the level's polygon arrays) of each set's splitter."""
    if splitter == "first":
        return starts
    if splitter == "random":
        return starts + (rng.random(counts.size) * counts).astype(np.int64)
    # "sampled": the first polygon plus up to candidates-1 random ones per set, scored
    # by split_weight * splits + |front - back| over all polygons of the set.
    n_cand = np.minimum(counts, candidates)
    cand_set = np.repeat(np.arange(counts.size), n_cand)
    within = _ragged_arange(n_cand)
    many = counts[cand_set] > candidates
    random_pick = (rng.random(cand_set.size) * counts[cand_set]).astype(np.int64)
    cand_pos = starts[cand_set] + np.where(many & (within > 0), random_pick, within)
    pair_cand = np.repeat(np.arange(cand_set.size), counts[cand_set])
    pair_poly = starts[cand_set][pair_cand] + _ragged_arange(counts[cand_set])
    plane_src = src[cand_pos][pair_cand]
    _, side = _classify(geo[pair_poly], normal[plane_src], offset[plane_src], eps)
    pos, neg = (side > 0).any(axis=1), (side < 0).any(axis=1)
    nc = cand_set.size
    splits = np.bincount(pair_cand, weights=pos & neg, minlength=nc)
    front = np.bincount(pair_cand, weights=pos & ~neg, minlength=nc)
    back = np.bincount(pair_cand, weights=neg & ~pos, minlength=nc)
    score = split_weight * splits + np.abs(front - back)
    best = np.lexsort((within, score, cand_set))  # per set: lowest score, then earliest
    first_of_set = np.concatenate([[0], np.cumsum(n_cand)[:-1]])
    return cand_pos[best[first_of_set]]


def _build(polys: np.ndarray, splitter: str, eps: float, candidates: int, seed: int,
           split_weight: float):
    """Level-synchronous classic build: every open node of a level is split at once.

    Returns a dict of host arrays (see the module docstring) plus ``depth``.
    """
    normal, offset, degenerate = _planes(polys, eps)
    keep = np.flatnonzero(~degenerate)
    if keep.size == 0:
        raise ValueError(
            f"polygons are all degenerate (shorter or thinner than the tolerance {eps:.3g}); "
            "nothing to build")
    rng = np.random.default_rng(seed)
    geo = polys[keep]
    src = keep.astype(np.int64)
    set_id = np.zeros(keep.size, np.int64)  # polygons sorted by set, input order inside
    set_node = np.array([0])
    node_src = [np.zeros(0, np.int64)]
    node_front, node_back = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    n_nodes, depth = 1, 0
    stored_geo, stored_src, stored_node, stored_key = [], [], [], []
    order_base = 0
    while geo.shape[0]:
        depth += 1
        counts = np.bincount(set_id, minlength=set_node.size)
        starts = np.cumsum(counts) - counts
        split_pos = _choose_splitters(splitter, geo, src, starts, counts, normal, offset, eps, rng,
                                      candidates, split_weight)
        split_src = src[split_pos]
        node_src.append(split_src)
        plane_src = split_src[set_id]
        dist, side = _classify(geo, normal[plane_src], offset[plane_src], eps)
        pos, neg = (side > 0).any(axis=1), (side < 0).any(axis=1)
        is_splitter = np.zeros(geo.shape[0], bool)
        is_splitter[split_pos] = True
        coplanar = is_splitter | (~pos & ~neg)
        # Stored in the node: splitter first, then the coplanar rest in set order.
        c = np.flatnonzero(coplanar)
        stored_geo.append(geo[c])
        stored_src.append(src[c])
        stored_node.append(set_node[set_id[c]])
        stored_key.append(order_base + 2 * c + (~is_splitter[c]) * 2 * geo.shape[0])
        order_base += 4 * geo.shape[0]
        # Everything else goes to a child set: 2 * set + (0 front, 1 back).
        whole = np.flatnonzero(~coplanar & ~(pos & neg))
        span = np.flatnonzero(~coplanar & pos & neg)
        pieces, parent, pside, prank = _split(geo[span], dist[span], side[span])
        child_geo = np.concatenate([geo[whole], pieces])
        child_src = np.concatenate([src[whole], src[span][parent]])
        child_key = np.concatenate([set_id[whole] * 2 + neg[whole], set_id[span][parent] * 2 + (pside < 0)])
        child_order = np.concatenate([4 * whole, 4 * span[parent] + prank])
        perm = np.lexsort((child_order, child_key))
        geo, src, child_key = child_geo[perm], child_src[perm], child_key[perm]
        set_id, new_nodes, front, back = _child_nodes(child_key, set_node.size, n_nodes)
        node_front.append(front)
        node_back.append(back)
        set_node = new_nodes
        n_nodes += new_nodes.size
    node_src = np.concatenate(node_src)
    frag_node = np.concatenate(stored_node)
    perm = np.lexsort((np.concatenate(stored_key), frag_node))
    frag_node = frag_node[perm]
    frag_src = np.concatenate(stored_src)[perm]
    counts = np.bincount(frag_node, minlength=n_nodes)
    return dict(
        fragments=np.concatenate(stored_geo)[perm],
        source=frag_src,
        fragment_node=frag_node,
        fragment_flipped=np.einsum("md,md->m", normal[frag_src], normal[node_src[frag_node]]) < 0,
        node_plane=np.concatenate([normal[node_src], offset[node_src][:, None]], axis=1),
        node_front=np.concatenate(node_front),
        node_back=np.concatenate(node_back),
        node_start=np.cumsum(counts) - counts,
        node_count=counts,
        depth=depth,
        degenerate=int(degenerate.sum()),
        inputs=int(polys.shape[0]),
    )


def _child_nodes(child_key: np.ndarray, open_sets: int, n_nodes: int):
    """The next level's nodes from the sorted child keys ``2 * set + (0 front, 1 back)``
    of its polygons: ``(set_id, new_nodes, front, back)``, each polygon's new set, the
    new nodes' ids (from ``n_nodes`` on), and each of the ``open_sets`` current sets'
    front and back child (-1: none)."""
    unique_keys, set_id = np.unique(child_key, return_inverse=True)
    new_nodes = n_nodes + np.arange(unique_keys.size)
    front = np.full(open_sets, -1, np.int64)
    back = np.full(open_sets, -1, np.int64)
    is_back = unique_keys % 2 == 1
    front[unique_keys[~is_back] // 2] = new_nodes[~is_back]
    back[unique_keys[is_back] // 2] = new_nodes[is_back]
    return set_id.reshape(-1), new_nodes, front, back


@pytree_dataclass
class BSP(Accelerator):
    """A binary space partition over 2D segments or 3D triangles.

    Build with :meth:`BSP.build`; order with :func:`painter_order`; for 3D trees, cast
    rays with :func:`jaxcast.closest_hit` / :func:`jaxcast.any_hit` and find closest
    points with :func:`jaxcast.closest_point` (over :attr:`point_triangles`). The layout
    and the geometric conventions are in this module's docstring.
    """

    fragments: jax.Array
    source: jax.Array
    fragment_faces: jax.Array
    polygons: jax.Array
    fragment_node: jax.Array
    fragment_flipped: jax.Array
    node_plane: jax.Array
    node_front: jax.Array
    node_back: jax.Array
    node_start: jax.Array
    node_count: jax.Array
    margin: jax.Array
    dim: int = static_field()
    depth: int = static_field()
    max_node_fragments: int = static_field()
    info: BuildInfo = static_field()

    @classmethod
    def build(cls, polygons: Any, splitter: str = "first", *, tolerance: float = 1e-6,
              candidates: int = 8, split_weight: float = 4.0, seed: int = 0) -> "BSP":
        """Build on the host (NumPy), the classic way: pick a splitter, keep the polygons
        coplanar with it in the node, send the others to the front or back child
        (splitting those its plane crosses), and recurse -- here one tree level at a
        time, vectorized over all nodes of the level.

        Args:
          polygons: ``(n, 2, 2)`` 2D segments, ``(n, 3, 3)`` 3D triangles, or a
            :class:`jaxcast.Mesh` (its faces, in order). Concrete, finite.
          splitter: ``"first"`` (each node takes its first polygon in input order:
            reproducible, the textbook rule), ``"random"`` (a uniformly random one) or
            ``"sampled"`` (the best of the first and ``candidates - 1`` random ones by
            ``split_weight * splits + |front - back|``: fewer fragments, shallower).
          tolerance: "on the plane" distance, relative to the scene's bounding-box
            diagonal (see the module docstring), in ``(0, 0.01]``.
          candidates: candidates scored per node by ``"sampled"``, >= 1.
          split_weight: weight of a split against one polygon of imbalance, >= 0.
          seed: random generator seed for ``"random"`` and ``"sampled"``.

        Raises ``ValueError`` naming the argument for wrong shapes, non-finite or
        non-numeric polygons, an unknown splitter, bad numbers, or input in which every
        polygon is degenerate.
        """
        if splitter not in SPLITTERS:
            raise ValueError(f"splitter must be one of {SPLITTERS}, got {splitter!r}")
        if not isinstance(tolerance, (int, float, np.floating)) or not 0 < float(tolerance) <= 1e-2:
            raise ValueError(f"tolerance must be a number in (0, 0.01], got {tolerance!r}")
        candidates = check_int("candidates", candidates, 1)
        if not isinstance(split_weight, (int, float, np.floating)) or not 0 <= float(split_weight) < np.inf:
            raise ValueError(f"split_weight must be a finite number >= 0, got {split_weight!r}")
        seed = check_int("seed", seed, 0)
        dtype = float_dtype(polygons.vertices if isinstance(polygons, Mesh) else polygons)
        t0 = time.perf_counter()
        polys = _validate_polygons(polygons)
        flat = polys.reshape(-1, polys.shape[-1])
        diameter = float(np.linalg.norm(flat.max(axis=0) - flat.min(axis=0)))
        # Scale-relative, but never below what the stored dtype can resolve.
        eps = max(float(tolerance), MIN_TOLERANCE_ULPS * float(np.finfo(np.float64).eps)) * diameter
        host = _build(polys, splitter, eps, int(candidates), int(seed), float(split_weight))
        # Ray traversal tolerance: the build's, plus float rounding of plane distances
        # evaluated in the compute dtype at the scene's coordinates.
        extent = float(np.abs(flat).max())
        margin = 2 * eps + PLANE_DISTANCE_ULPS * float(np.finfo(dtype).eps) * max(extent, diameter)
        i32 = lambda a: jnp.asarray(np.asarray(a, np.int32))  # noqa: E731
        obj = cls(
            fragments=jnp.asarray(host["fragments"], dtype),
            source=i32(host["source"]),
            fragment_faces=jnp.asarray(polys.reshape(polys.shape[0], -1)[host["source"]], dtype),
            polygons=jnp.asarray(polys, dtype),
            fragment_node=i32(host["fragment_node"]),
            fragment_flipped=jnp.asarray(host["fragment_flipped"]),
            node_plane=jnp.asarray(host["node_plane"], dtype),
            node_front=i32(host["node_front"]),
            node_back=i32(host["node_back"]),
            node_start=i32(host["node_start"]),
            node_count=i32(host["node_count"]),
            margin=jnp.asarray(margin, dtype),
            dim=int(polys.shape[-1]),
            depth=int(host["depth"]),
            max_node_fragments=int(host["node_count"].max()),
            info=None,
        )
        jax.block_until_ready(obj.fragments)
        seconds = time.perf_counter() - t0
        m = int(host["source"].size)
        return replace(obj, info=BuildInfo(seconds, (
            ("splitter", splitter),
            ("inputs", host["inputs"]),
            ("degenerate", host["degenerate"]),
            ("fragments", m),
            ("splits", m - (host["inputs"] - host["degenerate"])),
            ("nodes", int(host["node_count"].size)),
            ("depth", int(host["depth"])),
            ("max_node_fragments", int(host["node_count"].max())),
            ("tolerance", eps),
        )))

    # --- views -----------------------------------------------------------------------
    @property
    def num_fragments(self) -> int:
        return self.source.size

    @property
    def num_nodes(self) -> int:
        return self.node_count.size

    @property
    def triangles(self) -> TriangleTable:
        """The fragments' input triangles as a triangle table (3D trees): rows are
        fragment ids, ``prim`` is the input triangle (``source``); see the module
        docstring for why rays meet the input triangle."""
        self._check_3d("ray casting")
        return TriangleTable(coords=self.fragment_faces, prim=self.source)

    def face_coords(self, rows: jax.Array) -> jax.Array:
        """The input triangle of each fragment row (the rows of :attr:`triangles`)."""
        return self.fragment_faces[rows]

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays the traversals read."""
        return array_bytes(self)

    @property
    def stats(self) -> dict:
        """Build time (s), tree size (fragments vs inputs, nodes, depth), memory."""
        return {**self.info.as_dict(), "nbytes": self.nbytes}

    def __repr__(self) -> str:
        return (f"BSP(dim={self.dim}, fragments={self.num_fragments}, nodes={self.num_nodes}, "
                f"depth={self.depth})")

    # --- ray traversal (accelerator protocol, 3D) --------------------------------------
    def traversal_init(self, lanes: kernels.RayLanes) -> dict:
        self._check_3d("ray casting")
        p = lanes.ox.shape
        zero = jnp.zeros(p, jnp.int32)
        stack_size = max(self.depth, 1)
        return dict(
            node=zero,  # the root, over the ray's whole interval
            lo=lanes.tmin, hi=lanes.tmax,
            stack=jnp.zeros(p + (stack_size,), jnp.int32),
            stack_lo=jnp.zeros(p + (stack_size,), lanes.ox.dtype),
            stack_hi=jnp.zeros(p + (stack_size,), lanes.ox.dtype),
            sp=zero,
            row=zero,  # next fragment of the node being tested
            row_end=zero,
        )

    def traversal_active(self, st: dict) -> jax.Array:
        return (st["node"] != NO_NODE) | (st["row"] < st["row_end"])

    def traversal_step(self, st: dict, lanes: kernels.RayLanes, acc, acc_state, kernel: str):
        """One iteration: test one fragment of the current node (if any) and, at the
        same time, descend: split the lane's ``[lo, hi]`` interval at the node's plane,
        go to the near side and push the far side (nearer first: front to back).

        The sides overlap by ``margin`` around the plane, which is where the node's
        own fragments can be hit; they are tested only when that band meets the
        interval. Intervals are clipped to the nearest hit so far (``acc.limit``), so
        after a hit the far sides drop out and the ray stops.
        """
        node, lo, hi = st["node"], st["lo"], st["hi"]
        stack, stack_lo, stack_hi, sp = st["stack"], st["stack_lo"], st["stack_hi"], st["sp"]
        row, row_end = st["row"], st["row_end"]
        pending = row < row_end
        acc_state = test_triangles(self.triangles, lanes, jnp.minimum(row, self.num_fragments - 1),
                                   pending, acc, acc_state, kernel)
        row = row + pending.astype(jnp.int32)
        queue_free = row >= row_end
        done = acc.done(acc_state)

        valid = node != NO_NODE
        safe = jnp.where(valid, node, 0)
        plane = gather_rows(self.node_plane, safe)
        nx, ny, nz, off = plane[..., 0], plane[..., 1], plane[..., 2], plane[..., 3]
        d0 = nx * lanes.ox + ny * lanes.oy + nz * lanes.oz - off
        dn = nx * lanes.dx + ny * lanes.dy + nz * lanes.dz
        m = self.margin.astype(d0.dtype)
        hi_eff = jnp.minimum(hi, acc.limit(acc_state, lanes))
        inf = jnp.asarray(jnp.inf, d0.dtype)
        moving = dn != 0
        safe_dn = jnp.where(moving, dn, 1)
        t_front = (-m - d0) / safe_dn  # dist(t) = d0 + t dn crosses -margin
        t_back = (m - d0) / safe_dn  # ... and +margin
        # Front side: dist >= -margin; back side: dist <= +margin.
        f_lo = jnp.where(moving, jnp.where(dn > 0, t_front, -inf), jnp.where(d0 >= -m, -inf, inf))
        f_hi = jnp.where(moving, jnp.where(dn > 0, inf, t_front), jnp.where(d0 >= -m, inf, -inf))
        b_lo = jnp.where(moving, jnp.where(dn > 0, -inf, t_back), jnp.where(d0 <= m, -inf, inf))
        b_hi = jnp.where(moving, jnp.where(dn > 0, t_back, inf), jnp.where(d0 <= m, inf, -inf))
        f_lo, f_hi = jnp.maximum(f_lo, lo), jnp.minimum(f_hi, hi_eff)
        b_lo, b_hi = jnp.maximum(b_lo, lo), jnp.minimum(b_hi, hi_eff)
        band = valid & (jnp.maximum(f_lo, b_lo) <= jnp.minimum(f_hi, b_hi))
        # A node whose fragments need testing waits until the previous node's are done.
        expand = valid & (queue_free | ~band)
        load = expand & band
        start = gather_rows(self.node_start, safe)
        row = jnp.where(load, start, row)
        row_end = jnp.where(load, start + gather_rows(self.node_count, safe), row_end)

        front_child = gather_rows(self.node_front, safe)
        back_child = gather_rows(self.node_back, safe)
        go_f = (front_child >= 0) & (f_lo <= f_hi)
        go_b = (back_child >= 0) & (b_lo <= b_hi)
        front_first = go_f & (~go_b | (f_lo <= b_lo))
        near = jnp.where(front_first, front_child, back_child)
        near_lo = jnp.where(front_first, f_lo, b_lo)
        near_hi = jnp.where(front_first, f_hi, b_hi)
        far = jnp.where(front_first, back_child, front_child)
        far_lo = jnp.where(front_first, b_lo, f_lo)
        far_hi = jnp.where(front_first, b_hi, f_hi)
        any_child = go_f | go_b
        push = expand & go_f & go_b

        pop = expand & ~any_child
        popped = jnp.where(sp > 0, read_slot(stack, sp - 1), NO_NODE)
        popped_lo = read_slot(stack_lo, sp - 1)
        popped_hi = read_slot(stack_hi, sp - 1)
        descend = expand & any_child
        node = jnp.where(descend, near, jnp.where(pop, popped, node))
        lo = jnp.where(descend, near_lo, jnp.where(pop, popped_lo, lo))
        hi = jnp.where(descend, near_hi, jnp.where(pop, popped_hi, hi))
        sp = sp - (pop & (sp > 0)).astype(jnp.int32)
        stack = write_slot(stack, push, sp, far)
        stack_lo = write_slot(stack_lo, push, sp, far_lo)
        stack_hi = write_slot(stack_hi, push, sp, far_hi)
        sp = sp + push.astype(jnp.int32)

        node = jnp.where(done, NO_NODE, node)
        row_end = jnp.where(done, row, row_end)
        return dict(node=node, lo=lo, hi=hi, stack=stack, stack_lo=stack_lo, stack_hi=stack_hi,
                    sp=sp, row=row, row_end=row_end), acc_state

    # --- point traversal (closest point, 3D): a sweep over the input triangles -------
    # A half-space bounds nothing but the distance to its plane, so a nearest-first
    # descent tests nearly every fragment for a point off the mesh (all 208,089 of
    # fandisk's default tree, 16 times its 12,946 triangles, from 1000 diagonals
    # away): one test per input triangle costs less. Rows are input triangles
    # (point_triangles), so the answer's feature (face, edge, vertex) and
    # barycentrics are those of the input triangle.
    @property
    def point_triangles(self) -> TriangleTable:
        """The input triangles as a triangle table (3D trees): row ``i`` is input
        triangle ``i`` (``prim = i``), degenerate ones included. Point queries report
        these rows."""
        self._check_3d("closest-point search")
        count = self.polygons.shape[0]
        return TriangleTable(coords=self.polygons.reshape(count, 9),
                             prim=jnp.arange(count, dtype=jnp.int32))

    def _check_3d(self, what: str) -> None:
        if self.dim != 3:
            raise ValueError(f"BSP {what} needs a 3D tree of triangles; this tree holds 2D segments")

    def point_traversal_init(self, lanes: kernels.PointLanes) -> dict:
        """Every input triangle from the first; lanes with ``max_d2 < 0`` have none."""
        rows = self.point_triangles.size
        return dict(row=jnp.where(lanes.max_d2 >= 0, 0, rows).astype(jnp.int32))

    def point_traversal_active(self, st: dict) -> jax.Array:
        return st["row"] < self.polygons.shape[0]

    def point_traversal_step(self, st: dict, lanes: kernels.PointLanes, acc, acc_state):
        """The next :data:`POINT_SWEEP_PER_STEP` input triangles of every lane."""
        table = self.point_triangles

        def distance(row, valid, limit):
            return point_triangle_distance2(table, lanes, row, valid, limit)

        return sweep_rows(st, lanes, acc, acc_state, distance, table.size, POINT_SWEEP_PER_STEP)


# --- painter's order ------------------------------------------------------------------------
@functools.partial(jax.jit, static_argnames=("cull_backfaces",))
def painter_order_unchecked(tree: BSP, viewer: jax.Array, cull_backfaces: bool) -> jax.Array:
    """:func:`painter_order` with its arguments known good (jitted; for callers that
    checked them, or trace them)."""
    m = tree.num_fragments
    dim = tree.dim
    dtype = tree.node_plane.dtype
    viewer = viewer.astype(dtype)
    chunk = min(_EMIT_CHUNK, tree.max_node_fragments)
    # Visiting a node pops 1 and pushes at most 3 (near, emit, far): 2 per level.
    stack_size = 2 * tree.depth + 2
    stack = jnp.zeros(stack_size, jnp.int32)  # root visit entry: node 0
    lanes = jnp.arange(chunk, dtype=jnp.int32)

    def side(node):
        plane = gather_rows(tree.node_plane, node)
        return jnp.dot(plane[:dim], viewer) - plane[dim]

    def body(carry):
        stack, sp, out, pos = carry
        entry = stack[sp - 1]
        sp = sp - 1
        is_visit = entry >= 0
        # visit: push near (drawn last), the node's fragments, far (popped next)
        node = jnp.where(is_visit, entry, 0)
        in_front = side(node) >= 0  # on the plane counts as in front (see painter_order)
        front, back = gather_rows(tree.node_front, node), gather_rows(tree.node_back, node)
        near = jnp.where(in_front, front, back)
        far = jnp.where(in_front, back, front)
        start = gather_rows(tree.node_start, node)
        # emit: list fragments [f, f + chunk) of the fragment's node, re-queue the rest
        frag = jnp.where(is_visit, 0, -2 - entry)
        owner = gather_rows(tree.fragment_node, frag)
        end = gather_rows(tree.node_start, owner) + gather_rows(tree.node_count, owner)
        ids = frag + lanes
        emit = ~is_visit & (ids < end)
        if cull_backfaces:
            dist = side(owner)
            flipped = tree.fragment_flipped.at[jnp.minimum(ids, m - 1)].get(mode="promise_in_bounds")
            emit &= jnp.where(flipped, -dist, dist) > 0  # edge-on (viewer on the plane) culls
        slot = jnp.where(emit, pos + jnp.cumsum(emit) - 1, m)
        out = out.at[slot].set(ids, mode="drop")
        pos = pos + jnp.sum(emit, dtype=jnp.int32)
        rest = ~is_visit & (frag + chunk < end)
        values = jnp.stack([near, -2 - start, far, -2 - (frag + chunk)]).astype(jnp.int32)
        keep = jnp.stack([is_visit & (near >= 0), is_visit, is_visit & (far >= 0), rest])
        slots = jnp.where(keep, sp + jnp.cumsum(keep) - 1, stack_size)
        stack = stack.at[slots].set(values, mode="drop")
        sp = sp + jnp.sum(keep, dtype=jnp.int32)
        return stack, sp, out, pos

    carry = (stack, jnp.int32(1), jnp.full(m, -1, jnp.int32), jnp.int32(0))
    return jax.lax.while_loop(lambda c: c[1] > 0, body, carry)[2]


def painter_order(tree: BSP, viewer: Any, cull_backfaces: bool = False) -> jax.Array:
    """Fragment ids back to front for a viewer at ``viewer``: drawing them in this order
    with "later covers earlier" gives the visible surface.

    Args:
      tree: a :class:`BSP`.
      viewer: ``(D,)`` viewpoint (D = ``tree.dim``). May be traced: ``jit`` and
        ``jax.vmap`` over viewpoints work.
      cull_backfaces: leave out fragments that face away from the viewer (static).

    Returns:
      ``(m,)`` int32 ids into ``tree.fragments``, back to front, padded at the end with
      -1 (only when culling drops some).

    A viewer exactly on a node's plane counts as in front of it: from a point on the
    plane no sight line crosses it, so the two sides cannot hide each other and either
    order is correct. With culling, fragments seen edge-on (viewer on their plane) are
    dropped. A NaN viewer inside ``jit`` (where it cannot be validated) yields an
    ordering of all fragments, by no particular viewpoint.
    """
    if not isinstance(tree, BSP):
        raise ValueError(f"tree must be a jaxcast.BSP, got {type(tree).__name__}")
    if not hasattr(viewer, "shape"):
        viewer = np.asarray(viewer)
    if tuple(viewer.shape) != (tree.dim,):
        raise ValueError(f"viewer must have shape ({tree.dim},) for this {tree.dim}D tree, "
                         f"got {tuple(viewer.shape)}")
    if not isinstance(viewer, jax.core.Tracer):
        v = np.asarray(viewer)
        if not np.issubdtype(v.dtype, np.number) or not np.all(np.isfinite(v)):
            raise ValueError(f"viewer must be a finite point, got {v.tolist()}")
    if not isinstance(cull_backfaces, (bool, np.bool_)):
        raise ValueError(f"cull_backfaces must be a bool, got {cull_backfaces!r}")
    return painter_order_unchecked(tree, jnp.asarray(viewer), cull_backfaces=bool(cull_backfaces))
