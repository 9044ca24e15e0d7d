"""BVH build from JAX operations only: a linear BVH (LBVH), traceable inside ``jit``.

Vertices may be traced; faces are concrete, so every array size is static.

1. 30-bit Morton codes of the triangle centroids in the box of the finite centroids.
2. The codes sorted, ties in index order (:func:`jaxcast.accel.morton.sorting_order`).
3. Karras, "Maximizing Parallelism in the Construction of BVHs, Octrees, and k-d
   Trees", HPG 2012: every internal node's range and split from binary searches over
   the common-prefix length of sorted codes, ties between equal codes broken by the
   index, so the tree is well defined for any input (all codes equal included).
4. Leaf collapsing: an LBVH node covering at most ``leaf_size`` triangles becomes a
   leaf; the kept internal nodes are compacted in Karras's order (root first).
5. Node boxes bottom-up: a ``while_loop`` that unions children's boxes into their
   parents until nothing changes (one sweep per tree level), over fixed-size arrays.

The result is a :class:`~jaxcast.BVH` with the host build's layout, so queries,
:meth:`~jaxcast.BVH.refit`, ``vmap`` and sharding work unchanged. It keeps ``F - 1``
internal-node slots (the most an LBVH over ``F`` triangles can need); the slots past
the real nodes are never referenced. Every node's split raises the common-prefix
length of its codes (30 code bits, then the index's bits), so internal nodes sit at
most ``30 + bit_length(F)`` deep: that static bound is the traversal stack size.

Triangles with a non-finite vertex get Morton code 0 and an empty box: they are in
some leaf but in no node box, so no ray reaches or hits them, and the rest of the mesh
is traced as usual.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from .. import kernels
from .._pytree import replace
from ..geometry import TriangleTable, float_dtype
from .base import BuildInfo
from .morton import morton30, sorting_order

__all__ = ["build_device", "tree_bounds"]

_MAX_LEAF = 16  # matches bvh.MAX_LEAF_SIZE: leaf codes are -1 - (start * 16 + count - 1)


def _triangle_boxes(coords):
    """``(F, 3)`` boxes of ``(F, 9)`` rows; empty (``inf, -inf``) for non-finite rows."""
    pts = coords.reshape(-1, 3, 3)
    finite = jnp.all(jnp.isfinite(coords), axis=1)
    lo = jnp.where(finite[:, None], pts.min(axis=1), jnp.inf)
    hi = jnp.where(finite[:, None], pts.max(axis=1), -jnp.inf)
    return lo, hi, finite


def _morton(lo, hi, finite):
    return morton30(0.5 * (lo + hi), finite)


def _karras(codes):
    """Internal nodes of the LBVH over sorted ``codes`` ``(n,)`` uint32, n >= 2.

    Returns per internal node ``i`` (``n - 1``, root 0): ``first, last`` (its range of
    sorted triangles) and ``split`` (the left child covers ``first..split``).
    """
    n = codes.shape[0]
    idx = jnp.arange(n - 1, dtype=jnp.int32)
    bits = max(int(n - 1).bit_length(), 1) + 1

    def delta(i, j):
        """Common-prefix length of keys i and j (code, then index); -1 out of range."""
        inside = (j >= 0) & (j < n)
        jc = jnp.clip(j, 0, n - 1)
        x = codes[i] ^ codes[jc]
        same = x == 0
        pref = jnp.where(same, 32 + jax.lax.clz((i ^ jc).astype(jnp.uint32)).astype(jnp.int32),
                         jax.lax.clz(x).astype(jnp.int32))
        return jnp.where(inside, pref, -1)

    d = jnp.where(delta(idx, idx + 1) > delta(idx, idx - 1), 1, -1).astype(jnp.int32)
    dmin = delta(idx, idx - d)

    def grow(_, lmax):
        return jnp.where(delta(idx, idx + lmax * d) > dmin, lmax * 2, lmax)

    lmax = jax.lax.fori_loop(0, bits, grow, jnp.full_like(idx, 2))

    def search_len(k, carry):
        l, t = carry
        t = t // 2
        ok = (t > 0) & (delta(idx, idx + (l + t) * d) > dmin)
        return jnp.where(ok, l + t, l), t

    length, _ = jax.lax.fori_loop(0, bits + 1, search_len, (jnp.zeros_like(idx), lmax))
    j = idx + length * d
    dnode = delta(idx, j)

    def search_split(k, s):
        t = (length + (1 << k) - 1) >> k
        ok = (t > 0) & (delta(idx, idx + (s + t) * d) > dnode)
        return jnp.where(ok, s + t, s)

    s = jax.lax.fori_loop(1, bits + 2, search_split, jnp.zeros_like(idx))
    split = idx + s * d + jnp.minimum(d, 0)
    return jnp.minimum(idx, j), jnp.maximum(idx, j), split


def tree_bounds(coords, children, leaf_rows):
    """``(I, 12)`` child boxes of any BVH topology, bottom-up by a ``while_loop``.

    Jacobi sweeps: every internal node takes the union of its children's boxes, until
    no box changes (as many sweeps as the tree is deep). Used by the device build and
    by :meth:`jaxcast.BVH.refit` on its trees; unused node slots get empty boxes.
    """
    tri_lo, tri_hi, _ = _triangle_boxes(coords)
    valid = leaf_rows >= 0
    safe = jnp.where(valid, leaf_rows, 0)
    leaf_lo = jnp.where(valid[..., None], tri_lo[safe], jnp.inf).min(axis=2)  # (I, 2, 3)
    leaf_hi = jnp.where(valid[..., None], tri_hi[safe], -jnp.inf).max(axis=2)
    is_int = (children >= 0)[..., None]
    kid = jnp.where(children >= 0, children, 0)

    def sweep(state):
        lo, hi, _ = state  # node boxes (I, 3)
        new_lo = jnp.where(is_int, lo[kid], leaf_lo).min(axis=1)
        new_hi = jnp.where(is_int, hi[kid], leaf_hi).max(axis=1)
        changed = jnp.any(new_lo != lo) | jnp.any(new_hi != hi)
        return new_lo, new_hi, changed

    n = children.shape[0]
    init = (jnp.full((n, 3), jnp.inf, coords.dtype), jnp.full((n, 3), -jnp.inf, coords.dtype),
            jnp.array(True))
    lo, hi, _ = jax.lax.while_loop(lambda s: s[2], sweep, init)
    child_lo = jnp.where(is_int, lo[kid], leaf_lo)
    child_hi = jnp.where(is_int, hi[kid], leaf_hi)
    child_lo, child_hi = kernels.widen_boxes(child_lo, child_hi)
    return jnp.concatenate([child_lo, child_hi], axis=-1).reshape(-1, 12)


def _topology(codes, leaf_size):
    """Collapsed LBVH: ``(children (F-1, 2), leaf_rows (F-1, 2, L))`` in sorted rows."""
    n = codes.shape[0]
    first, last, split = _karras(codes)
    size = last - first + 1
    kept = size > leaf_size  # internal nodes that stay internal (the root does: n > L)
    new_id = jnp.cumsum(kept.astype(jnp.int32)) - 1
    slots = jnp.arange(leaf_size, dtype=jnp.int32)
    codes_out, rows_out = [], []
    for lo_, hi_, child in ((first, split, split), (split + 1, last, split + 1)):
        c_size = hi_ - lo_ + 1
        internal = (c_size > leaf_size) & (c_size > 1)
        leaf_code = -1 - (lo_ * _MAX_LEAF + (jnp.minimum(c_size, leaf_size) - 1))
        codes_out.append(jnp.where(internal, new_id[jnp.clip(child, 0, n - 2)], leaf_code))
        rows_out.append(jnp.where(~internal[:, None] & (slots < c_size[:, None]),
                                  lo_[:, None] + slots, -1))
    child_code = jnp.stack(codes_out, axis=1).astype(jnp.int32)  # (n-1, 2)
    rows = jnp.stack(rows_out, axis=1).astype(jnp.int32)  # (n-1, 2, L)
    dest = jnp.where(kept, new_id, n - 1)  # dropped
    children = jnp.zeros((n - 1, 2), jnp.int32).at[dest].set(child_code, mode="drop")
    leaf_rows = jnp.full((n - 1, 2, leaf_size), -1, jnp.int32).at[dest].set(rows, mode="drop")
    return children, leaf_rows


def _device_arrays(vertices, faces, leaf_size):
    """Everything the BVH holds, from traced ``vertices`` and concrete ``faces``."""
    n = faces.shape[0]
    dtype = float_dtype(vertices)
    v = jnp.asarray(vertices, dtype)
    faces_j = jnp.asarray(faces, jnp.int32)
    coords_in = v[faces_j].reshape(-1, 9)
    flat = jax.lax.stop_gradient(coords_in)
    lo, hi, finite = _triangle_boxes(flat)
    codes = _morton(lo, hi, finite)
    perm = sorting_order(codes)
    sorted_codes = codes[perm]
    children, leaf_rows = _topology(sorted_codes, leaf_size)
    faces_sorted = faces_j[perm]
    coords = v[faces_sorted].reshape(-1, 9)  # gradients flow to v through this gather
    bounds = tree_bounds(jax.lax.stop_gradient(coords), children, leaf_rows)
    return coords, perm, faces_sorted, children, leaf_rows, bounds


def build_device(cls, mesh, leaf_size: int):
    """:meth:`jaxcast.BVH.build` with ``method="device"`` (see the module docstring)."""
    t0 = time.perf_counter()
    faces = np.asarray(mesh.faces)
    n = faces.shape[0]
    traced = isinstance(mesh.vertices, jax.core.Tracer)
    if n <= leaf_size:
        # One leaf: an internal root whose second child is an empty leaf, as on the host.
        children = jnp.asarray(np.array([[-1 - (n - 1), -1]], np.int32))
        rows = np.full((1, 2, leaf_size), -1, np.int32)
        rows[0, 0, :n] = np.arange(n)
        dtype = float_dtype(mesh.vertices)
        coords = jnp.asarray(mesh.vertices, dtype)[jnp.asarray(faces)].reshape(-1, 9)
        leaf_rows = jnp.asarray(rows)
        bounds = tree_bounds(jax.lax.stop_gradient(coords), children, leaf_rows)
        perm = jnp.arange(n, dtype=jnp.int32)
        faces_sorted = jnp.asarray(faces, jnp.int32)
        stack = 1
    else:
        fn = _device_arrays if traced else _compiled(n, leaf_size)
        if traced:
            coords, perm, faces_sorted, children, leaf_rows, bounds = fn(mesh.vertices, faces, leaf_size)
        else:
            coords, perm, faces_sorted, children, leaf_rows, bounds = fn(mesh.vertices, faces)
        stack = 30 + int(n).bit_length()
    obj = cls(triangles=TriangleTable(coords=coords, prim=perm), node_bounds=bounds,
              node_children=children, faces=faces_sorted, leaf_rows=leaf_rows, levels=(),
              num_vertices=mesh.num_vertices, stack_size=stack, leaf_size=leaf_size,
              info=BuildInfo(0.0))
    if not traced:
        jax.block_until_ready(obj.node_bounds)
    seconds = time.perf_counter() - t0
    return replace(obj, info=BuildInfo(seconds, (
        ("triangles", n), ("internal_node_slots", int(children.shape[0])), ("method", "device"),
        ("depth_bound", stack))))


_CACHE: dict = {}


def _compiled(n, leaf_size):
    """The device build jitted for concrete vertices (one compile per mesh size)."""
    key = (n, leaf_size)
    if key not in _CACHE:
        _CACHE[key] = jax.jit(lambda v, f: _device_arrays(v, f, leaf_size))
    return _CACHE[key]
