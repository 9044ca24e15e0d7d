"""Instances: copies of shared meshes, each with its own affine transform (a two-level BVH).

Each mesh gets one bottom-level :class:`~jaxcast.BVH`, built once, in object space;
their arrays are concatenated into one table. The top level is a BVH over the
instances' world boxes, built on the host by :meth:`Instances.build` and inside
``jit`` by :meth:`Instances.move` (the device build of :mod:`jaxcast.accel.bvh_device`
over one box per instance), so moving every instance costs a build over ``M`` boxes,
never over the triangles. An instance's world box is the box of the images of a few
object-space points per mesh whose hull holds the mesh (:func:`_hull_points`: its
vertices, or its 26-DOP's), widened for rounding: exact, or close to the box of the
transformed mesh under any rotation, where the box of a rotated object box would let
many missing rays enter the instance.

Traversal walks both levels with one stack. At an instance leaf the lane's ray (or
point) is taken into the instance's object space by the stored inverse transform, and
the walk goes on in that instance's bottom tree; when it pops an entry of the top tree
again it is back in world space. Either change of space takes no iteration of its own:
the iteration that enters an instance tests its root's children in object space, the
one that leaves tests the next top node's children with the world ray. The object-space direction is the transformed
direction, not renormalised, so a hit's ray parameter ``t`` is the same in both
spaces and the triangle kernel runs on the object-space triangles: watertightness holds
within each instance exactly as for one mesh. Across instances it does not: two
instances whose surfaces meet along a seam are tested in different frames, and a ray
through the seam may slip between them (or hit both).

Point queries measure distances in world space: triangles are transformed to world
space when tested, and a bottom box is skipped when its object-space distance times the
transform's smallest singular value is beyond the best so far (a bound that holds for
any non-singular affine map), so answers are exact for non-uniform scales too.

Row encoding: hits report a row per (instance, face) as ``code = first[i] + r`` with
``first[i]`` the number of faces of the instances before ``i`` and ``r`` the row in
the instance's mesh's bottom table; ``first[M]`` (the faces of the flattened scene)
must stay below ``2**31``. :meth:`Instances.face_coords` decodes a code by a binary
search over ``first``.

Nodes: the bottom trees' rows come first in ``node_bounds`` / ``node_children`` (each
mesh's root where its rows start). As built, the top tree's ``M - 1`` rows (at least
one) follow them from ``top_offset``, so a traversal step gathers each node once;
:meth:`Instances.move` keeps them apart instead (``top_bounds`` / ``top_children``),
so that under ``vmap`` over transforms the bottom rows stay one shared table and each
environment holds only its top tree (a step then gathers from both tables). Node codes
(int32): a bottom internal node ``n`` is ``n``; top internal node ``n`` is ``TOP | n``
(``TOP = 2**30``); a bottom leaf is the BVH's ``-1 - (row * 16 + count - 1)`` in the
concatenated triangle table; the leaf of instance ``i`` is ``-1 - (TOP + i)``.

Under ``vmap`` over environments, ray queries run one lane pool over every
environment's rays (:meth:`Instances.batched_pool`): the environments' top trees are
stacked into one table, environment ``e``'s internal codes offset by ``e`` times the
top rows and its instance leaves by ``e * M``, so one traversal serves them all, each
lane starting at its own environment's top root.

Signed distances take the sign from the nearest instance's own mesh: the feature
pseudonormals are those of each shared mesh in object space (:meth:`row_vertex_ids`
welds vertices within each mesh only), taken to world space by the cofactor matrix of
the inverse transpose of the instance's linear part (:meth:`world_normals`; the
outside stays outside under a reflection, which reverses the world winding). Containment
(:func:`jaxcast.contains`) is of the union of the instances' solids, with crossings
counted per instance (see :mod:`jaxcast.query.containment`).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .. import kernels
from .._pytree import pytree_dataclass, replace, static_field
from ..geometry import Mesh, TriangleTable, is_concrete, welded_ids
from .base import (Accelerator, BuildInfo, array_bytes, gather_rows, select_lanes,
                   triangle_distance)
from .bvh import BVH, MAX_LEAF_SIZE
from .stack import NO_NODE, read_slot, write_slot

__all__ = ["Instances"]

TOP = np.int32(1 << 30)
_INDEX = np.int32((1 << 30) - 1)
_LEAF_SHIFT = MAX_LEAF_SIZE.bit_length() - 1
_QUEUE_BITS = _LEAF_SHIFT + 1
_QUEUE_COUNT = np.int32((1 << _QUEUE_BITS) - 1)
# Bottom leaf codes and the triangle queue pack a row with 5 bits: rows below 2**25.
MAX_BOTTOM_FACES = (1 << 30) // (1 << _QUEUE_BITS) - 1
MAX_INSTANCES = (1 << 30) - 1


def _check_meshes(meshes: Any) -> list:
    if isinstance(meshes, Mesh):
        meshes = [meshes]
    if not isinstance(meshes, (list, tuple)) or not meshes:
        raise ValueError("meshes must be a non-empty list of jaxcast.Mesh, got "
                         f"{type(meshes).__name__}")
    for k, m in enumerate(meshes):
        if not isinstance(m, Mesh):
            raise ValueError(f"meshes[{k}] must be a jaxcast.Mesh, got {type(m).__name__}")
        if isinstance(m.vertices, jax.core.Tracer):
            raise ValueError(f"meshes[{k}].vertices must be concrete: the bottom-level trees "
                             "are built once on the host (move the instances instead)")
    return list(meshes)


def _check_mesh_index(mesh_index: Any, num_meshes: int) -> np.ndarray:
    if isinstance(mesh_index, jax.core.Tracer):
        raise ValueError("mesh_index must be concrete (NumPy): which mesh each instance "
                         "shows fixes the array sizes")
    idx = np.asarray(mesh_index)
    if idx.ndim != 1 or idx.shape[0] == 0:
        raise ValueError(f"mesh_index must have shape (M,) with M >= 1, got {idx.shape}")
    if not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"mesh_index must hold integers, got dtype {idx.dtype}")
    if idx.min() < 0 or idx.max() >= num_meshes:
        raise ValueError(f"mesh_index must lie in [0, {num_meshes - 1}] (one of the "
                         f"{num_meshes} meshes), got values in [{idx.min()}, {idx.max()}]")
    if idx.shape[0] > MAX_INSTANCES:
        raise ValueError(f"mesh_index holds {idx.shape[0]} instances; at most "
                         f"{MAX_INSTANCES} are supported")
    return idx.astype(np.int32)


def _check_transforms(transforms: Any, count: int) -> Any:
    """``(M, 4, 4)`` affine, finite, non-singular where concrete (``ValueError`` naming
    ``transforms``); traced ones are checked for shape only."""
    if not hasattr(transforms, "shape"):
        transforms = np.asarray(transforms)
    if tuple(transforms.shape) != (count, 4, 4):
        raise ValueError(f"transforms must have shape ({count}, 4, 4), one per instance, "
                         f"got {tuple(transforms.shape)}")
    if isinstance(transforms, jax.core.Tracer):
        return transforms
    t = np.asarray(transforms, np.float64)
    bad = ~np.isfinite(t).all(axis=(1, 2))
    if bad.any():
        raise ValueError(f"transforms must be finite: instance {int(np.argmax(bad))} holds "
                         "NaN or inf")
    bottom = t[:, 3, :]
    affine = np.all(bottom == np.array([0, 0, 0, 1.0]), axis=1)
    if not affine.all():
        i = int(np.argmin(affine))
        raise ValueError(f"transforms must be affine (last row 0 0 0 1): instance {i} has "
                         f"last row {bottom[i].tolist()}")
    lin = t[:, :3, :3]
    sv = np.linalg.svd(lin, compute_uv=False)
    singular = ~(sv[:, -1] > 1e-6 * sv[:, 0])
    if singular.any():
        i = int(np.argmax(singular))
        raise ValueError(f"transforms must be invertible: instance {i}'s 3x3 part is "
                         f"singular (singular values {sv[i].tolist()})")
    return transforms


def _affine_points(m: jax.Array, p: jax.Array) -> jax.Array:
    """``(..., 3)`` points ``p`` through ``(..., 3, 4)`` affine maps ``m``."""
    return jnp.einsum("...ij,...j->...i", m[..., :3], p) + m[..., 3]


def _inverse_rows(transforms: jax.Array) -> jax.Array:
    """``(M, 3, 4)`` world-to-object maps of ``(M, 4, 4)`` object-to-world affine maps."""
    lin_inv = jnp.linalg.inv(transforms[:, :3, :3])
    shift = -jnp.einsum("mij,mj->mi", lin_inv, transforms[:, :3, 3])
    return jnp.concatenate([lin_inv, shift[..., None]], axis=-1)


def _dop_directions() -> np.ndarray:
    """``(13, 3)`` unit normals of the 26-DOP's slabs: the axes, the face diagonals and
    the body diagonals (each slab bounds both signs)."""
    axes = np.eye(3)
    faces = np.array([[1, 1, 0], [1, -1, 0], [1, 0, 1], [1, 0, -1], [0, 1, 1], [0, 1, -1]])
    body = np.array([[1, 1, 1], [1, 1, -1], [1, -1, 1], [-1, 1, 1]])
    d = np.concatenate([axes, faces, body]).astype(np.float64)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


# A mesh with at most this many distinct vertices keeps them as its hull points (the
# exact world box); one with more gets the 26-DOP's vertices (at most 48).
HULL_POINTS = 48


def _hull_points(coords: np.ndarray) -> np.ndarray:
    """``(P, 3)`` float64 object-space points whose convex hull holds every vertex of
    the triangles ``coords`` ``(F, 9)``, so that the box of their images under any
    affine map holds the mapped mesh: the distinct vertices when there are at most
    :data:`HULL_POINTS`, else the vertices of the mesh's 26-DOP (the intersection of
    13 slabs, see :func:`_dop_directions`), its slabs widened by a few float32 ulps of
    the coordinates so that the points still hold the mesh once rounded to float32.
    Under random rotations the 26-DOP's world box is within about 15% of the exact one
    in surface area, where the box of the rotated object box is about twice as large."""
    v = np.unique(np.asarray(coords, np.float64).reshape(-1, 3), axis=0)
    if len(v) <= HULL_POINTS:
        return v
    d = _dop_directions()
    d = np.concatenate([d, -d])
    scale = float(np.abs(v).max()) + float(np.ptp(v, axis=0).max())
    support = (v @ d.T).max(axis=0) + 8 * float(np.finfo(np.float32).eps) * scale
    # Every vertex of the polytope is where three of its planes meet.
    triples = np.array([(a, b, c) for a in range(len(d)) for b in range(a + 1, len(d))
                        for c in range(b + 1, len(d))])
    planes = d[triples]
    regular = np.abs(np.linalg.det(planes)) > 1e-6
    triples, planes = triples[regular], planes[regular]
    x = np.linalg.solve(planes, support[triples][..., None])[..., 0]
    x = x[np.all(x @ d.T <= support + 1e-9 * scale, axis=1)]
    # Corners where more than three planes meet come once per triple: keep one.
    _, keep = np.unique(np.round(x / (1e-7 * scale)).astype(np.int64), axis=0, return_index=True)
    return x[np.sort(keep)]


@pytree_dataclass
class Instances(Accelerator):
    """Instances of shared meshes, each with its own affine transform: a two-level BVH.

    Build with :meth:`Instances.build`, move with :meth:`Instances.move` (jittable,
    differentiable); every query accepts it like any accelerator. Hits report
    ``geom`` = the instance index, ``prim`` = the face within that instance's mesh,
    ``t`` the world-space ray parameter. See the module docstring for the layout.
    """

    triangles: TriangleTable  # bottom rows of every mesh, object space; prim: face in its mesh
    node_bounds: jax.Array  # (B + T, 12) child boxes: bottom (object space), then top (world)
    node_children: jax.Array  # (B + T, 2) child codes: bottom, then top
    transforms: jax.Array  # (M, 4, 4) object-to-world, as given
    inverse: jax.Array  # (M, 12) world-to-object rows (3x4)
    min_scale2: jax.Array  # (M,) squared smallest singular value of the linear part
    mesh_index: jax.Array  # (M,) int32
    root: jax.Array  # (M,) int32 bottom root node of each instance's mesh
    code_base: jax.Array  # (M,) int32: first[i] - first row of the instance's mesh
    first: jax.Array  # (M+1,) int32 faces of the instances before each (the row codes)
    mesh_points: jax.Array  # (K, P, 3) object points whose hull holds each mesh (see build)
    stack_size: int = static_field()
    bottom_stack: int = static_field()
    info: BuildInfo = static_field()
    bottom_nodes: int = static_field()  # B: rows of the bottom trees in the node tables
    # B where the top tree's rows follow the bottom ones in node_bounds / node_children
    # (as built); -1 where they are top_bounds / top_children (after move).
    top_offset: int = static_field()
    top_bounds: Any = None  # (T, 12) top child boxes (world) after move, else None
    top_children: Any = None  # (T, 2) top child codes after move, else None
    # K+1 first bottom rows of each mesh (and the table's size): which rows weld together.
    mesh_rows: tuple = static_field(default=())

    # --- building -------------------------------------------------------------------
    @classmethod
    def build(cls, meshes: Any, mesh_index: Any, transforms: Any) -> "Instances":
        """Build the bottom-level trees once and the top level over the instances.

        Args:
          meshes: a list of ``K`` :class:`jaxcast.Mesh` (one bottom-level BVH each,
            concrete vertices).
          mesh_index: ``(M,)`` int, the mesh each instance shows, in ``[0, K)``.
          transforms: ``(M, 4, 4)`` object-to-world affine matrices (rotation,
            translation, non-uniform scale and reflection allowed).

        Returns:
          the :class:`Instances`. ``ValueError`` naming the argument for meshes that are
          not :class:`~jaxcast.Mesh`, indices out of range, and transforms that are not
          finite, not affine (last row ``0 0 0 1``) or singular.
        """
        t0 = time.perf_counter()
        meshes = _check_meshes(meshes)
        mesh_index = _check_mesh_index(mesh_index, len(meshes))
        transforms = _check_transforms(transforms, mesh_index.shape[0])
        bvhs = [BVH.build(m) for m in meshes]
        counts = np.array([b.triangles.size for b in bvhs], np.int64)
        if counts.sum() > MAX_BOTTOM_FACES:
            raise ValueError(f"meshes hold {counts.sum()} faces together; at most "
                             f"{MAX_BOTTOM_FACES} fit in the bottom-level table")
        row_start = np.concatenate([[0], np.cumsum(counts)])
        inner = np.array([b.node_children.shape[0] for b in bvhs], np.int64)
        node_start = np.concatenate([[0], np.cumsum(inner)])
        children = []
        for b, r0, n0 in zip(bvhs, row_start, node_start):
            c = np.asarray(b.node_children).astype(np.int64)
            children.append(np.where(c >= 0, c + n0, c - r0 * MAX_LEAF_SIZE))
        faces_per_instance = counts[mesh_index]
        first = np.concatenate([[0], np.cumsum(faces_per_instance)])
        if first[-1] >= 2**31:
            raise ValueError(f"the instances hold {first[-1]} faces together; hits encode "
                             "(instance, face) in int32, so at most 2^31 - 1 fit")
        bounds = np.concatenate([np.asarray(b.node_bounds) for b in bvhs])
        hull = [_hull_points(np.asarray(b.triangles.coords)) for b in bvhs]
        count = max(len(h) for h in hull)
        # Padded with repeats of a mesh's first point: the same hull.
        mesh_points = np.stack([np.concatenate([h, np.repeat(h[:1], count - len(h), 0)])
                                for h in hull]).astype(bounds.dtype)
        dtype = bounds.dtype
        bottom = dict(
            triangles=TriangleTable(
                coords=jnp.asarray(np.concatenate([np.asarray(b.triangles.coords) for b in bvhs])),
                prim=jnp.asarray(np.concatenate([np.asarray(b.triangles.prim) for b in bvhs]))),
            node_bounds=jnp.asarray(bounds),
            node_children=jnp.asarray(np.concatenate(children).astype(np.int32)),
            mesh_index=jnp.asarray(mesh_index),
            root=jnp.asarray(node_start[:-1][mesh_index].astype(np.int32)),
            code_base=jnp.asarray((first[:-1] - row_start[:-1][mesh_index]).astype(np.int32)),
            first=jnp.asarray(first.astype(np.int32)),
            mesh_points=jnp.asarray(mesh_points),
        )
        bottom_stack = max(b.stack_size for b in bvhs)
        placeholder = cls(transforms=None, inverse=None, min_scale2=None, stack_size=0,
                          bottom_stack=bottom_stack, info=BuildInfo(0.0),
                          bottom_nodes=int(bounds.shape[0]), top_offset=-1,
                          mesh_rows=tuple(int(r) for r in row_start), **bottom)
        moved = placeholder.move(jnp.asarray(np.asarray(transforms), dtype), _checked=True)
        # As built, both levels share one table: each traversal step gathers a node once.
        inst = replace(moved, node_bounds=jnp.concatenate([moved.node_bounds, moved.top_bounds]),
                       node_children=jnp.concatenate([moved.node_children, moved.top_children]),
                       top_bounds=None, top_children=None, top_offset=placeholder.bottom_nodes)
        jax.block_until_ready(inst.node_bounds)
        info = BuildInfo(time.perf_counter() - t0, (
            ("meshes", len(meshes)), ("instances", int(mesh_index.shape[0])),
            ("bottom_triangles", int(counts.sum())), ("instanced_triangles", int(first[-1])),
            ("bottom_depth", bottom_stack), ("top_depth", inst.stack_size - bottom_stack)))
        return replace(inst, info=info)

    def move(self, transforms: Any, _checked: bool = False) -> "Instances":
        """The same instances at new object-to-world ``transforms`` ``(M, 4, 4)``.

        Jittable with traced transforms (the top level is rebuilt over the instances'
        world boxes inside the program, by the device build) and differentiable: hits'
        ``t, u, v``, closest points and distances carry gradients to ``transforms``.
        Concrete transforms are checked as in :meth:`build`; traced ones are not (a
        singular or non-finite matrix then gives unspecified answers for that
        instance; NaN boxes are never entered).
        """
        m = int(self.mesh_index.shape[0])
        if not _checked:
            transforms = _check_transforms(transforms, m)
        dtype = self.node_bounds.dtype
        transforms = jnp.asarray(transforms).astype(dtype)
        fixed = jax.lax.stop_gradient(transforms)
        rows = fixed[:, :3, :]
        inverse = _inverse_rows(fixed)
        sv = jnp.linalg.svd(fixed[:, :3, :3], compute_uv=False)
        lo, hi = self._world_boxes(rows)
        top = _top_tree(lo, hi)
        # The bottom levels stay as they are, shared (not copied per environment under
        # vmap); the top tree is kept apart from them.
        b = self.bottom_nodes
        return replace(self, node_bounds=self.node_bounds[:b], node_children=self.node_children[:b],
                       top_bounds=top.node_bounds.astype(dtype), top_children=_top_codes(top),
                       top_offset=-1,
                       transforms=transforms, inverse=inverse.reshape(m, 12),
                       min_scale2=(sv[:, -1] * sv[:, -1]).astype(dtype),
                       stack_size=top.stack_size + self.bottom_stack)

    def _world_boxes(self, rows: jax.Array):
        """``(M, 3)`` world boxes of the instances: the boxes of the images of their
        meshes' hull points (:func:`_hull_points`; each is the box of the transformed
        polytope, so it holds the transformed mesh), widened for the rounding of
        transforming them. Per instance a box costs ``P`` transformed points, written
        elementwise so that XLA fuses the transform into the reduction."""
        pts = self.mesh_points[self.mesh_index]  # (M, P, 3)
        world = [sum(rows[:, None, i, j] * pts[..., j] for j in range(3)) + rows[:, None, i, 3]
                 for i in range(3)]
        lo = jnp.stack([w.min(axis=1) for w in world], axis=-1)
        hi = jnp.stack([w.max(axis=1) for w in world], axis=-1)
        eps = float(np.finfo(lo.dtype).eps)
        # Transformed points and the rays' transform round by a few ulps of the
        # magnitudes: widen so that no ray that reaches the geometry in object space
        # misses the box in world space.
        pad = 16 * eps * (jnp.maximum(jnp.abs(lo), jnp.abs(hi)) + (hi - lo))
        return lo - pad, hi + pad

    # --- what queries read ------------------------------------------------------------
    @property
    def num_instances(self) -> int:
        return int(self.mesh_index.shape[0])

    @property
    def num_meshes(self) -> int:
        return int(self.mesh_points.shape[0])

    def decode(self, codes: jax.Array):
        """``(instance, row)`` of hit row codes (in range everywhere)."""
        inst = jnp.searchsorted(self.first, codes, side="right").astype(jnp.int32) - 1
        inst = jnp.clip(inst, 0, self.num_instances - 1)
        return inst, codes - self.code_base[inst]

    def _world_coords(self, codes: jax.Array) -> jax.Array:
        inst, row = self.decode(codes)
        obj = self.triangles.coords[row].reshape(codes.shape + (3, 3))
        m = self.transforms[inst][..., None, :3, :]
        return _affine_points(m.astype(obj.dtype), obj).reshape(codes.shape + (9,))

    def face_coords(self, rows: jax.Array) -> jax.Array:
        """World-space ``rows.shape + (9,)`` coordinates of the faces hit rows (codes)
        name, differentiable in :attr:`transforms`."""
        return self._world_coords(rows)

    def point_face_coords(self, rows: jax.Array) -> jax.Array:
        return self._world_coords(rows)

    def corners(self, rows: jax.Array):
        c = self._world_coords(rows)
        return c[..., 0:3], c[..., 3:6], c[..., 6:9]

    def row_prim(self, rows: jax.Array) -> jax.Array:
        """Face index in the flattened scene (instances in order, each its mesh's faces)."""
        inst, row = self.decode(rows)
        return self.first[inst] + self.triangles.prim[row]

    @property
    def hit_rows(self) -> "Instances":
        return self

    def hit_geom_prim(self, rows: jax.Array):
        inst, row = self.decode(rows)
        return inst, self.triangles.prim[row]

    def point_geom_prim(self, rows: jax.Array):
        return self.hit_geom_prim(rows)

    def coordinate_extent(self) -> jax.Array:
        root = self.node_bounds[self.top_offset] if self.top_offset >= 0 else self.top_bounds[0]
        b = jax.lax.stop_gradient(root).reshape(2, 2, 3)
        full = jnp.all(b[:, 0] <= b[:, 1], axis=-1)
        mag = jnp.max(jnp.abs(b), axis=(1, 2))
        return jnp.max(jnp.where(full, mag, 0))

    def row_vertex_ids(self) -> np.ndarray:
        """``(F, 3)`` vertex ids of the bottom rows, welded within each shared mesh only
        (two meshes' vertices at one object-space position stay apart)."""
        coords = self.triangles.coords
        if not is_concrete(coords):
            raise ValueError("accel: Instances with traced bottom triangles (an Instances "
                             "passed into jit as an argument) have no known vertex sharing; "
                             "close over the built Instances and move it inside jit instead")
        coords = np.asarray(coords)
        ids, offset = [], 0
        for r0, r1 in zip(self.mesh_rows[:-1], self.mesh_rows[1:]):
            part = welded_ids(coords[r0:r1]) + offset if r1 > r0 else np.zeros((0, 3), np.int64)
            offset = int(part.max()) + 1 if part.size else offset
            ids.append(part)
        return np.concatenate(ids).astype(np.int32)

    def world_normals(self, inst: jax.Array, normals: jax.Array) -> jax.Array:
        """``(N, 3)`` object-space normals ``normals`` of instances ``inst`` ``(N,)`` in
        world space: ``A^-T n``, not renormalised (only the side is read). A direction
        ``d`` with ``n . d > 0`` maps to ``A d`` with ``A^-T n . A d > 0``: the outside
        of a mesh stays its instance's outside, reflected or not (where the world
        winding, and so the flattened face's normal, turns inward). No gradient."""
        lin_inv = jax.lax.stop_gradient(gather_rows(self.inverse, inst)).reshape(-1, 3, 4)[..., :3]
        return jnp.einsum("kji,kj->ki", lin_inv.astype(normals.dtype), normals)

    @property
    def nbytes(self) -> int:
        return array_bytes((self.triangles, self.node_bounds, self.node_children,
                            self.mesh_points,
                            self.top_bounds, self.top_children, self.transforms, self.inverse,
                            self.min_scale2, self.mesh_index, self.root, self.code_base,
                            self.first))

    @property
    def stats(self) -> dict:
        return {**self.info.as_dict(), "nbytes": self.nbytes}

    def __repr__(self) -> str:
        return (f"Instances(instances={self.num_instances}, meshes={self.num_meshes}, "
                f"bottom_triangles={self.triangles.size})")

    # --- vmap over environments: one lane pool -------------------------------------------
    def batched_pool(self, copies: int, batched: Any, rows: int) -> "Instances | None":
        """Under ``vmap`` over ``copies`` environments (moved instances: each its own
        transforms and top tree, the bottom trees shared), one structure over all of
        them: the environments' top trees side by side in one table (node codes and
        instance indices offset per environment), whose lanes each start at their own
        environment's top root. ``None`` where the bottom trees themselves are batched
        or the top tree shares the bottom table (an :class:`Instances` from
        :meth:`build`, not :meth:`move`, stacked), which vmap then batches as usual.
        """
        bottom_batched = (batched.triangles, batched.node_bounds, batched.node_children,
                          batched.first, batched.mesh_points)
        if self.top_offset >= 0 or any(jax.tree_util.tree_leaves(bottom_batched)):
            return None

        def per_copy(name):  # (copies, ...), broadcast where vmap left it unbatched
            x = getattr(self, name)
            return x if getattr(batched, name) else jnp.broadcast_to(x, (copies,) + x.shape)

        def stacked(name):
            x = per_copy(name)
            return x.reshape((-1,) + x.shape[2:])

        top_nodes, count = self.top_children.shape[-2], self.inverse.shape[-2]
        copy = jnp.arange(copies, dtype=jnp.int32)[:, None, None]
        children = per_copy("top_children")
        # Internal top nodes TOP | n move by the top rows before their copy, instance
        # leaves -1 - (TOP + i) by the instances before it.
        children = jnp.where(children >= 0, children + copy * top_nodes, children - copy * count)
        envs, rays, env_top = self._pool_layout(rows, top_nodes)
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(Instances)}
        fields.update({name: stacked(name) for name in (
            "top_bounds", "transforms", "inverse", "min_scale2", "mesh_index", "root",
            "code_base")})
        fields["top_children"] = children.reshape(-1, 2)
        return _PooledInstances(**fields, pool_envs=copies * envs, pool_rays=rays,
                                pool_top=env_top)

    def _pool_layout(self, rows: int, top_nodes: int) -> tuple[int, int, int]:
        """``(environments, rays per environment, top rows per environment)`` of one
        copy whose queue holds ``rows`` rays and whose top table ``top_nodes`` rows."""
        return 1, rows, top_nodes

    # --- traversal ----------------------------------------------------------------------
    # Per-lane state: as the BVH's (see BVH._walk), plus ``inst``: the instance whose
    # object space the walk is in (-1: world space, the top tree). The triangles in the
    # queue always belong to ``inst``: the walk leaves an instance (or enters the next)
    # only once its queue is empty.
    def _init(self, p: tuple, dtype) -> dict:
        zero = jnp.zeros(p, jnp.int32)
        return dict(node=jnp.full(p, TOP, jnp.int32), inst=jnp.full(p, -1, jnp.int32),
                    near0=jnp.full(p, jnp.inf, dtype), near1=jnp.full(p, jnp.inf, dtype),
                    tested=jnp.zeros(p, bool),
                    stack=jnp.zeros(p + (self.stack_size,), jnp.int32), sp=zero, queue=zero,
                    tri_t=jnp.full(p, jnp.inf, dtype), tri_code=zero)

    def traversal_init(self, lanes: kernels.RayLanes) -> dict:
        return self._init(lanes.ox.shape, lanes.ox.dtype)

    def point_traversal_init(self, lanes: kernels.PointLanes) -> dict:
        return self._init(lanes.px.shape, lanes.px.dtype)

    def traversal_active(self, st: dict) -> jax.Array:
        return ((st["node"] != NO_NODE) | ((st["queue"] & _QUEUE_COUNT) != 0)
                | (st["tri_t"] < jnp.inf))

    def point_traversal_active(self, st: dict) -> jax.Array:
        return self.traversal_active(st)

    def traversal_restart(self, st: dict, mask: jax.Array, lanes) -> dict:
        zero = jnp.zeros_like(st["sp"])
        return dict(st, node=jnp.where(mask, TOP, st["node"]),
                    inst=jnp.where(mask, -1, st["inst"]), tested=st["tested"] & ~mask,
                    sp=jnp.where(mask, zero, st["sp"]), queue=jnp.where(mask, zero, st["queue"]),
                    tri_t=jnp.where(mask, jnp.inf, st["tri_t"]))

    def point_traversal_restart(self, st: dict, mask: jax.Array, lanes) -> dict:
        return self.traversal_restart(st, mask, lanes)

    def _inverse_of(self, inst: jax.Array) -> list:
        m = gather_rows(self.inverse, inst)
        return [m[..., k] for k in range(12)]

    def traversal_step(self, st: dict, lanes: kernels.RayLanes, acc, acc_state, kernel: str):
        """One iteration: the BVH's step over both levels (see the class comment)."""
        def local(inst, inside):
            m = self._inverse_of(inst)
            o = (lanes.ox, lanes.oy, lanes.oz)
            d = (lanes.dx, lanes.dy, lanes.dz)
            oo = jnp.stack([m[4 * i] * o[0] + m[4 * i + 1] * o[1] + m[4 * i + 2] * o[2]
                            + m[4 * i + 3] for i in range(3)], axis=-1)
            dd = jnp.stack([m[4 * i] * d[0] + m[4 * i + 1] * d[1] + m[4 * i + 2] * d[2]
                            for i in range(3)], axis=-1)
            obj = kernels.prepare_lanes(oo, dd, lanes.tmin, lanes.tmax)
            return select_lanes(inside, obj, lanes)

        def triangle(ray, inst, row, valid, limit):
            return triangle_distance(self.triangles, ray, row, valid, limit, kernel)

        def child(ray, inst, inside, box, limit):
            hit, t_near = kernels.ray_box(ray, *box, limit)
            return jnp.where(hit, t_near, jnp.inf)

        return self._walk(st, acc, acc_state, lanes, local, triangle, child)

    def point_traversal_step(self, st: dict, lanes: kernels.PointLanes, acc, acc_state):
        """One iteration of the point traversal: distances in world space (triangles
        transformed when tested; bottom boxes bounded through the smallest singular
        value)."""
        def local(inst, inside):
            m = self._inverse_of(inst)
            p = (lanes.px, lanes.py, lanes.pz)
            q = [m[4 * i] * p[0] + m[4 * i + 1] * p[1] + m[4 * i + 2] * p[2] + m[4 * i + 3]
                 for i in range(3)]
            obj = kernels.PointLanes(px=q[0], py=q[1], pz=q[2], max_d2=lanes.max_d2)
            return select_lanes(inside, obj, lanes)

        def triangle(point, inst, row, valid, limit):
            tri = self.triangles.coords.at[row.astype(jnp.uint32)].get(mode="promise_in_bounds")
            m = gather_rows(self.transforms, inst)
            world = _affine_points(m[:, None, :3, :], tri.reshape(-1, 3, 3)).reshape(-1, 9)
            d2 = kernels.closest_point_on_triangle(lanes, world,
                                                   jnp.arange(world.shape[0]))[0]
            return jnp.where(valid & (d2 <= limit), d2, jnp.inf)

        def child(point, inst, inside, box, limit):
            d = kernels.point_box_distance2(point, *box)
            # Two lower bounds of the world distance to what an object-space box holds:
            # its distance times the smallest singular value, and the distance to the
            # world box around its image (centre A c + b, half-extents |A| h, widened
            # for rounding). The first is tight for rotations, the second for scales.
            m = gather_rows(self.transforms, inst)
            c = [(box[k] + box[k + 3]) / 2 for k in range(3)]
            h = [(box[k + 3] - box[k]) / 2 for k in range(3)]
            eps = float(np.finfo(d.dtype).eps)
            world = []
            for i in range(3):
                ci = m[:, i, 0] * c[0] + m[:, i, 1] * c[1] + m[:, i, 2] * c[2] + m[:, i, 3]
                hi = (jnp.abs(m[:, i, 0]) * h[0] + jnp.abs(m[:, i, 1]) * h[1]
                      + jnp.abs(m[:, i, 2]) * h[2])
                hi = hi + 8 * eps * (jnp.abs(ci) + hi)
                world.append((ci, hi))
            d_world = kernels.point_box_distance2(
                lanes, *[ci - hi for ci, hi in world], *[ci + hi for ci, hi in world])
            bound = jnp.maximum(d * gather_rows(self.min_scale2, inst), d_world)
            d = jnp.where(inside, bound, d)
            return jnp.where(d <= limit, d, jnp.inf)

        return self._walk(st, acc, acc_state, lanes, local, triangle, child)

    def _node_rows(self, bottom, top, is_internal, is_top, index):
        """Rows of a node table (children or bounds) for internal nodes ``index`` of
        either level: one gather where the levels share a table, else one from each."""
        if self.top_offset >= 0:
            row = jnp.where(is_top, index + self.top_offset, index)
            return gather_rows(bottom, jnp.where(is_internal, row, 0))
        return jnp.where(is_top[..., None],
                         gather_rows(top, jnp.where(is_internal & is_top, index, 0)),
                         gather_rows(bottom, jnp.where(is_internal & ~is_top, index, 0)))

    def _walk(self, st: dict, acc, acc_state, lanes, local, triangle, child):
        node, stack, sp, queue, inst = st["node"], st["stack"], st["sp"], st["queue"], st["inst"]
        acc_state = acc.update(acc_state, st["tri_t"] < jnp.inf, st["tri_t"], st["tri_code"])
        done = acc.done(acc_state)
        limit = acc.limit(acc_state, lanes)
        inside = inst >= 0

        # The next triangle of the queue (the current instance's), popped.
        pending = (queue & _QUEUE_COUNT) != 0
        tri_row = jnp.minimum(queue >> _QUEUE_BITS, self.triangles.size - 1)
        queue = jnp.where(pending, queue + _QUEUE_COUNT, queue)
        queue_free = (queue & _QUEUE_COUNT) == 0

        # Step through the tree with last iteration's child distances.
        is_internal = (node >= 0) & (node != NO_NODE)
        is_top = (node & TOP) != 0
        decide = is_internal & st["tested"]
        near0, near1 = st["near0"], st["near1"]
        hit0, hit1 = near0 < jnp.inf, near1 < jnp.inf
        index = node & _INDEX
        kids = self._node_rows(self.node_children, self.top_children, is_internal, is_top, index)
        first_is_1 = hit1 & (~hit0 | (near1 < near0))
        first = jnp.where(first_is_1, kids[..., 1], kids[..., 0])
        second = jnp.where(first_is_1, kids[..., 0], kids[..., 1])
        push = decide & hit0 & hit1
        cur = jnp.where(decide & (hit0 | hit1), first, node)
        code = -1 - cur  # >= 0 at leaves
        leaf = cur < 0
        instance_leaf = leaf & ((code & TOP) != 0)
        load = leaf & ~instance_leaf & queue_free
        # An instance is entered from world space only (where the queue is always
        # empty: the walk leaves an instance only once its triangles are done).
        enter = instance_leaf & queue_free & ~inside
        entered = code & _INDEX

        # The lane's ray (or point) in the space of the instance it is in or enters, so
        # that the entered root's children are tested in this same iteration. The
        # queued triangles belong to ``inst``, which entering lanes have none of.
        at = jnp.where(inside, inst, jnp.where(enter, entered, 0))
        ray = local(at, inside | enter)
        tri_t = triangle(ray, at, tri_row, pending, limit)
        tri_code = tri_row + gather_rows(self.code_base, at)

        start = code >> _LEAF_SHIFT
        queue = jnp.where(load, (start << _QUEUE_BITS) | ((code & (MAX_LEAF_SIZE - 1)) + 1), queue)
        pop = (decide & ~(hit0 | hit1)) | load
        swap = push & pop
        push, pop = push & ~swap, pop & ~swap
        stack = write_slot(stack, push, sp, second)
        popped = jnp.where(sp > 0, read_slot(stack, sp - 1), NO_NODE)
        root = gather_rows(self.root, jnp.where(enter, entered, 0))
        node = jnp.where(swap, second, jnp.where(pop, popped, jnp.where(enter, root, cur)))
        sp = sp - (pop & (sp > 0)).astype(jnp.int32) + push.astype(jnp.int32)

        # Back in world space once the walk reaches a top-level entry with the queue empty.
        top_entry = (((node >= 0) & (node != NO_NODE) & ((node & TOP) != 0))
                     | ((node < 0) & (((-1 - node) & TOP) != 0)))
        # (The queue as it is now: a leaf loaded this iteration still belongs to ``inst``.)
        drained = (queue & _QUEUE_COUNT) == 0
        leave = inside & top_entry & drained
        new_inst = jnp.where(enter, entered, jnp.where(leave, -1, inst))

        node = jnp.where(done, NO_NODE, node)
        queue = jnp.where(done, 0, queue)
        tri_t = jnp.where(done, jnp.inf, tri_t)

        # Children of the new node, tested in the space the lane is in now: the world
        # ray where it has left its instance, else this iteration's ray. A top node
        # reached with the instance's triangles still queued waits for them.
        is_internal = (node >= 0) & (node != NO_NODE)
        is_top = (node & TOP) != 0
        index = node & _INDEX
        b = self._node_rows(self.node_bounds, self.top_bounds, is_internal, is_top, index)
        now_inside = new_inst >= 0
        tested = is_internal & (is_top != now_inside)
        ray = select_lanes(leave, lanes, ray)
        near0 = child(ray, at, now_inside, [b[..., k] for k in range(6)], limit)
        near1 = child(ray, at, now_inside, [b[..., k] for k in range(6, 12)], limit)
        return dict(node=node, inst=new_inst, near0=near0, near1=near1, tested=tested,
                    stack=stack, sp=sp, queue=queue, tri_t=tri_t, tri_code=tri_code), acc_state


@pytree_dataclass
class _EnvRayLanes(kernels.RayLanes):
    """Ray lanes that also know their environment (an index into the pooled copies)."""

    env: jax.Array


_RAY_LANE_FIELDS = tuple(f.name for f in dataclasses.fields(kernels.RayLanes))


def _ray_lanes_only(lanes: _EnvRayLanes) -> kernels.RayLanes:
    return kernels.RayLanes(**{name: getattr(lanes, name) for name in _RAY_LANE_FIELDS})


@pytree_dataclass
class _PooledInstances(Instances):
    """The instances of ``pool_envs`` environments traversed as one structure (see
    :meth:`Instances.batched_pool`): ``pool_envs`` top trees of ``pool_top`` rows each,
    side by side in ``top_bounds`` / ``top_children``, over the instances of every
    environment in order; queue rows ``pool_rays`` per environment, environment after
    environment. Only the ray traversal is defined for it (the driver pools no other
    query); hits report the row codes of the ray's own environment."""

    pool_envs: int = static_field(default=1)
    pool_rays: int = static_field(default=1)
    pool_top: int = static_field(default=1)

    def _pool_layout(self, rows: int, top_nodes: int) -> tuple[int, int, int]:
        return self.pool_envs, self.pool_rays, self.pool_top

    def lanes_of_rows(self, lanes: kernels.RayLanes, ids: jax.Array) -> _EnvRayLanes:
        env = jnp.minimum(ids // self.pool_rays, self.pool_envs - 1).astype(jnp.int32)
        return _EnvRayLanes(**{name: getattr(lanes, name) for name in _RAY_LANE_FIELDS}, env=env)

    def _top_root(self, lanes: _EnvRayLanes) -> jax.Array:
        return TOP | (lanes.env * self.pool_top)

    def traversal_init(self, lanes: _EnvRayLanes) -> dict:
        return dict(super().traversal_init(lanes), node=self._top_root(lanes))

    def traversal_restart(self, st: dict, mask: jax.Array, lanes: _EnvRayLanes) -> dict:
        st = super().traversal_restart(st, mask, lanes)
        return dict(st, node=jnp.where(mask, self._top_root(lanes), st["node"]))

    def traversal_step(self, st: dict, lanes: _EnvRayLanes, acc, acc_state, kernel: str):
        return super().traversal_step(st, _ray_lanes_only(lanes), acc, acc_state, kernel)


def _top_tree(lo: jax.Array, hi: jax.Array) -> BVH:
    """A BVH with one instance per leaf over world boxes ``(M, 3)``: each box is a
    degenerate triangle ``lo, hi, hi`` (whose box it is), built on the host for
    concrete boxes and by the device build inside ``jit``."""
    m = lo.shape[0]
    vertices = jnp.stack([lo, hi, hi], axis=1).reshape(-1, 3)
    faces = np.arange(3 * m, dtype=np.int32).reshape(m, 3)
    if is_concrete(vertices):
        vertices = np.asarray(vertices)
    return BVH.build(Mesh(vertices, faces), leaf_size=1)


def _top_codes(top: BVH) -> jax.Array:
    """The top tree's child codes in the instance encoding (module docstring)."""
    c = top.node_children
    start = (-1 - c) >> _LEAF_SHIFT
    inst = top.triangles.prim[jnp.clip(start, 0, top.triangles.size - 1)]
    return jnp.where(c >= 0, c | TOP, -1 - (TOP + inst)).astype(jnp.int32)
