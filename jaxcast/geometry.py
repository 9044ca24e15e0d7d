"""Triangle meshes: loading, validation and the triangle table the accelerators share.

A :class:`Mesh` is what users hand to ``build``: vertices ``(V, 3)`` and faces ``(F, 3)``.
Accelerators reorder triangles for locality and keep a :class:`TriangleTable`, one row
of nine coordinates per triangle in their own order plus the original face index, so
that the kernels and the queries never depend on which accelerator produced it.
:class:`Frame` keeps float32 accurate for scenes far from the origin.
"""

from __future__ import annotations

import gzip
import io
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._pytree import pytree_dataclass
from ._shapes import pad_rows

__all__ = ["Mesh", "Frame", "normalized", "load", "TriangleTable", "float_dtype", "default_scene_path", "as_one_mesh", "not_a_mesh_hint", "welded_ids",
           "face_normal", "unit_normal"]


def float_dtype(*arrays: Any) -> np.dtype:
    """The floating dtype jaxcast computes in for these inputs.

    float32 unless ``jax_enable_x64`` is on and some input is float64.
    """
    if jax.config.jax_enable_x64 and any(
        getattr(a, "dtype", None) == np.float64 for a in arrays
    ):
        return np.dtype(np.float64)
    return np.dtype(np.float32)


def is_concrete(x: Any) -> bool:
    """``x`` holds values (not a tracer inside ``jit``), so it can be validated."""
    return not isinstance(x, jax.core.Tracer)


@pytree_dataclass
class Mesh:
    """A triangle mesh.

    Attributes:
      vertices: ``(V, 3)`` float positions.
      faces: ``(F, 3)`` int32 vertex indices; face ``f`` is ``(v0, v1, v2)``. A hit's
        barycentrics ``u, v`` weight ``v1`` and ``v2``. Any integer dtype is accepted,
        and so are floats holding whole values (cast to int32); other floats raise.
      vertex_normals: ``(V, 3)`` per-vertex normals for smooth (shading) normals, or
        ``None``. Any non-zero length; :func:`jaxcast.shading_normals` interpolates
        them with the hit's barycentrics and normalizes.

    ``Mesh(vertices, faces, vertex_normals=None)`` validates concrete input and raises
    ``ValueError`` naming the offending argument (and the first offending rows): wrong
    shapes, no faces, non-whole face values, non-finite vertices or normals, face
    indices out of range. Vertices may be traced (inside
    ``jit``, only shapes are checked then); faces must be concrete, since builds read the
    topology on the host.
    """

    vertices: jax.Array
    faces: jax.Array
    vertex_normals: Any = None

    def __init__(self, vertices: Any, faces: Any, vertex_normals: Any = None):
        faces = _validate_faces(faces)
        vertices = _validate_vertices(vertices, faces)
        if vertex_normals is not None:
            vertex_normals = _validate_normals(vertex_normals, vertices)
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "faces", faces)
        object.__setattr__(self, "vertex_normals", vertex_normals)

    @classmethod
    def from_trimesh(cls, tm: Any, vertex_normals: bool | None = None) -> "Mesh":
        """Wrap a ``trimesh.Trimesh`` (vertices, faces and normals are copied).

        ``vertex_normals``: ``None`` (default) keeps the vertex normals the mesh carries
        (those read from its file, e.g. OBJ ``vn`` lines, or set by hand); ``True`` also
        takes the ones trimesh computes from the faces when it carries none (smooth
        shading of any mesh); ``False`` keeps none.
        """
        if not hasattr(tm, "vertices") or not hasattr(tm, "faces"):
            raise ValueError(
                f"tm must be a trimesh.Trimesh, got {type(tm).__name__}; "
                "for a trimesh.Scene use scene.to_mesh() (or scene.dump(concatenate=True))"
            )
        if vertex_normals not in (None, True, False):
            raise ValueError(f"vertex_normals must be None, True or False, got {vertex_normals!r}")
        normals = None
        carried = "vertex_normals" in getattr(getattr(tm, "_cache", None), "cache", {})
        if vertex_normals or (vertex_normals is None and carried):
            normals = np.asarray(tm.vertex_normals)
        return cls(np.asarray(tm.vertices), np.asarray(tm.faces), normals)

    @classmethod
    def from_open3d(cls, mesh: Any, vertex_normals: bool | None = None) -> "Mesh":
        """Wrap an Open3D triangle mesh: ``open3d.t.geometry.TriangleMesh`` (on any
        device) or the legacy ``open3d.geometry.TriangleMesh`` (vertices, faces and
        normals are copied to the host).

        ``vertex_normals``: ``None`` (default) keeps the vertex normals the mesh carries,
        ``False`` keeps none, ``True`` requires them (``ValueError`` if it has none;
        compute them first with ``mesh.compute_vertex_normals()``).
        """
        if vertex_normals not in (None, True, False):
            raise ValueError(f"vertex_normals must be None, True or False, got {vertex_normals!r}")

        def host(x):
            x = x.cpu() if hasattr(x, "cpu") else x
            return x.numpy() if hasattr(x, "numpy") else np.asarray(x)

        if hasattr(mesh, "vertex") and hasattr(mesh, "triangle"):  # open3d.t.geometry
            vertices, faces = host(mesh.vertex.positions), host(mesh.triangle.indices)
            normals = host(mesh.vertex.normals) if "normals" in mesh.vertex else None
        elif hasattr(mesh, "vertices") and hasattr(mesh, "triangles"):  # legacy open3d.geometry
            vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
            normals = np.asarray(mesh.vertex_normals) if mesh.has_vertex_normals() else None
        else:
            raise ValueError(
                "mesh must be an open3d.t.geometry.TriangleMesh or open3d.geometry.TriangleMesh, "
                f"got {type(mesh).__name__}")
        if vertex_normals and normals is None:
            raise ValueError("vertex_normals=True but the mesh has none; call "
                             "mesh.compute_vertex_normals() first")
        return cls(vertices, faces.astype(np.int64), None if vertex_normals is False else normals)

    @classmethod
    def concatenate(cls, meshes: Any) -> "Mesh":
        """One mesh of all ``meshes`` (a list of :class:`Mesh`): vertices in list order,
        faces of mesh ``i`` after those of meshes ``0..i-1`` (indices shifted). Vertex
        normals are kept when every mesh has them. See :func:`as_one_mesh`."""
        return as_one_mesh(meshes, "meshes")[0]

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    def bounds(self) -> np.ndarray:
        """``(2, 3)`` axis-aligned bounds of the referenced vertices (host, NumPy)."""
        v = np.asarray(self.vertices)[np.unique(np.asarray(self.faces))]
        return np.stack([v.min(0), v.max(0)])

    def __repr__(self) -> str:
        return f"Mesh(vertices={self.num_vertices}, faces={self.num_faces}, dtype={self.vertices.dtype})"


def _validate_faces(faces: Any) -> np.ndarray:
    if isinstance(faces, jax.core.Tracer):
        raise ValueError("faces must be concrete (NumPy), not traced: topology is static")
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {faces.shape}")
    if faces.shape[0] == 0:
        raise ValueError("faces is empty: a mesh needs at least one triangle")
    if not np.issubdtype(faces.dtype, np.integer):
        # Whole-valued floats (faces read from a float array or a text file) are cast.
        if not np.issubdtype(faces.dtype, np.floating):
            raise ValueError(f"faces must hold integer vertex indices (an integer array, or "
                             f"floats with whole values), got dtype {faces.dtype}")
        bad = np.flatnonzero(~np.all(faces == np.round(faces), axis=1))
        if bad.size:
            raise ValueError(f"faces must hold integer vertex indices (an integer array, or "
                             f"floats with whole values): {bad.size} rows of the {faces.dtype} "
                             f"faces hold other values, first at rows {_first_rows(bad)}")
        faces = faces.astype(np.int64)
    return faces.astype(np.int32)


def _first_rows(rows: np.ndarray, shown: int = 5) -> str:
    """``rows``'s first few indices, for error messages: ``"3, 17, 40"`` or ``"3, 17, ..."``."""
    text = ", ".join(str(int(r)) for r in rows[:shown])
    return text + (", ..." if rows.size > shown else "")


def _validate_normals(normals: Any, vertices: jax.Array) -> jax.Array:
    if not hasattr(normals, "shape"):
        normals = np.asarray(normals)
    if tuple(normals.shape) != tuple(vertices.shape):
        raise ValueError(f"vertex_normals must have shape {tuple(vertices.shape)} like vertices, "
                         f"got {tuple(normals.shape)}")
    if is_concrete(normals):
        n = np.asarray(normals)
        if not np.issubdtype(n.dtype, np.number) or not np.all(np.isfinite(n)):
            raise ValueError("vertex_normals must be finite numbers")
        return jnp.asarray(n, vertices.dtype)
    return jnp.asarray(normals).astype(vertices.dtype)


def not_a_mesh_hint(obj: Any) -> str:
    """How to make a :class:`Mesh` of ``obj``, for the message of a build that got
    something else: ``"; convert it with ..."`` (or ``""`` when there is no advice)."""
    kind = type(obj)
    module = kind.__module__ or ""
    if module.startswith("trimesh"):
        if hasattr(obj, "to_mesh"):  # a trimesh.Scene
            return "; convert it with jc.Mesh.from_trimesh(scene.to_mesh())"
        return "; convert it with jc.Mesh.from_trimesh(mesh)"
    if module.startswith("open3d") and hasattr(Mesh, "from_open3d"):
        return "; convert it with jc.Mesh.from_open3d(mesh)"
    if isinstance(obj, np.ndarray) or hasattr(obj, "__array__"):
        return "; wrap arrays with jc.Mesh(vertices, faces)"
    return ""


def as_one_mesh(meshes: Any, name: str = "mesh") -> tuple["Mesh", np.ndarray]:
    """A :class:`Mesh` or a list of them as one mesh, and where each one's faces start.

    Args:
      meshes: a :class:`Mesh`, or a non-empty list or tuple of them.
      name: the argument's name, for error messages.

    Returns:
      ``(mesh, geom_offsets)``: the concatenation (vertices in list order; the faces of
      mesh ``i`` follow those of meshes ``0..i-1``, their indices shifted by the vertex
      counts before them; vertex normals kept when every mesh has them) and the
      ``(G+1,)`` int32 face offsets: mesh ``i`` owns faces ``[geom_offsets[i],
      geom_offsets[i+1])``. A single mesh is returned as is, with ``[0, F]``.

    ``ValueError`` naming ``name`` (and the bad index) for an empty list or an entry
    that is not a :class:`Mesh`.
    """
    if isinstance(meshes, Mesh):
        return meshes, np.array([0, meshes.num_faces], np.int32)
    if not isinstance(meshes, (list, tuple)):
        raise ValueError(f"{name} must be a jaxcast.Mesh or a list of them, got "
                         f"{type(meshes).__name__}{not_a_mesh_hint(meshes)}")
    if not meshes:
        raise ValueError(f"{name} must hold at least one jaxcast.Mesh, got an empty list")
    for i, m in enumerate(meshes):
        if not isinstance(m, Mesh):
            raise ValueError(f"{name}[{i}] must be a jaxcast.Mesh, got {type(m).__name__}"
                             f"{not_a_mesh_hint(m)}")
    face_counts = [m.num_faces for m in meshes]
    offsets = np.concatenate([[0], np.cumsum(face_counts)])
    if offsets[-1] >= 2**31:
        raise ValueError(f"{name} hold {offsets[-1]} faces together; at most 2^31 - 1 fit")
    if len(meshes) == 1:
        return meshes[0], offsets.astype(np.int32)
    vertex_starts = np.cumsum([0] + [m.num_vertices for m in meshes])[:-1]
    dtype = np.result_type(*[m.vertices.dtype for m in meshes])
    # Traced vertices (a build inside jit) are joined by JAX; faces stay concrete.
    xp = jnp if any(isinstance(m.vertices, jax.core.Tracer) for m in meshes) else np
    vertices = xp.concatenate([xp.asarray(m.vertices).astype(dtype) for m in meshes])
    faces = np.concatenate([np.asarray(m.faces, np.int64) + s for m, s in zip(meshes, vertex_starts)])
    normals = None
    if all(m.vertex_normals is not None for m in meshes):
        normals = xp.concatenate([xp.asarray(m.vertex_normals).astype(dtype) for m in meshes])
    return Mesh(vertices, faces, normals), offsets.astype(np.int32)


def _validate_vertices(vertices: Any, faces: np.ndarray) -> jax.Array:
    if not hasattr(vertices, "shape"):
        vertices = np.asarray(vertices)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {tuple(vertices.shape)}")
    if vertices.shape[0] == 0:
        raise ValueError("vertices is empty: a mesh needs at least three vertices")
    lo, hi = int(faces.min()), int(faces.max())
    if lo < 0 or hi >= vertices.shape[0]:
        raise ValueError(
            f"faces index vertices out of range: indices span [{lo}, {hi}] "
            f"but there are {vertices.shape[0]} vertices"
        )
    dtype = float_dtype(vertices)
    if is_concrete(vertices):
        v = np.asarray(vertices)
        if not np.issubdtype(v.dtype, np.number):
            raise ValueError(f"vertices must be numeric, got dtype {v.dtype}")
        if not np.all(np.isfinite(v)):
            bad = np.flatnonzero(~np.isfinite(v).all(axis=1))
            raise ValueError(f"vertices must be finite: {bad.size} vertices hold NaN or inf, "
                             f"first at rows {_first_rows(bad)}")
        return jax.device_put(np.asarray(v, dtype=dtype))  # converted on the host: no program
    return jnp.asarray(vertices).astype(dtype)


def load(path: str | os.PathLike, vertex_normals: bool | None = None, **kwargs: Any) -> Mesh:
    """Load a triangle mesh through trimesh (any format it reads; ``.gz`` is unpacked).

    Scenes with several meshes are concatenated. ``vertex_normals`` as in
    :meth:`Mesh.from_trimesh` (default: those the file holds). Extra keyword arguments
    go to ``trimesh.load``.
    """
    import trimesh

    path = os.fspath(path)
    if not os.path.exists(path):
        raise ValueError(f"path does not exist: {path!r}")
    if path.endswith(".gz"):
        with gzip.open(path, "rb") as f:
            data = io.BytesIO(f.read())
        file_type = os.path.splitext(path[:-3])[1].lstrip(".")
        loaded = trimesh.load(data, file_type=file_type, process=False, **kwargs)
    else:
        loaded = trimesh.load(path, process=False, **kwargs)
    if isinstance(loaded, trimesh.Scene):
        if not loaded.geometry:
            raise ValueError(f"path holds no geometry: {path!r}")
        loaded = loaded.to_mesh()
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ValueError(f"path holds no triangles: {path!r}")
    return Mesh.from_trimesh(loaded, vertex_normals=vertex_normals)


def default_scene_path() -> str:
    """Path of the built-in mesh (Keenan Crane's Spot, CC0): ``jaxcast.data.path("spot")``."""
    from .data import path

    return path("spot")


@pytree_dataclass
class TriangleTable:
    """Triangles in an accelerator's order.

    Attributes:
      coords: ``(F, 9)`` rows ``v0x v0y v0z v1x v1y v1z v2x v2y v2z``. One row is one
        contiguous 36- or 72-byte gather in the hot loop.
      prim: ``(F,)`` int32 index of each row's face in the input mesh (for a list of
        meshes, in their concatenation: see :func:`as_one_mesh`). Padding rows hold -1
        and are never referenced.
      geom_offsets: ``(G+1,)`` int32: mesh ``g`` of the list the structure was built
        from owns faces ``[geom_offsets[g], geom_offsets[g+1])``; ``None`` for a
        structure over one mesh that did not record it (``geom`` is then 0).
    """

    coords: jax.Array
    prim: jax.Array
    geom_offsets: Any = None

    @property
    def size(self) -> int:
        return int(self.coords.shape[0])

    def corners(self, rows: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """``(v0, v1, v2)``, each ``rows.shape + (3,)``, of the triangles in ``rows``
        (in range everywhere: one gather of the nine coordinates per row)."""
        c = self.coords.at[rows.astype(jnp.uint32)].get(mode="promise_in_bounds")
        return c[..., 0:3], c[..., 3:6], c[..., 6:9]

    def row_prim(self, rows: jax.Array) -> jax.Array:
        """``prim`` of rows ``rows`` (in range everywhere)."""
        return self.prim.at[rows.astype(jnp.uint32)].get(mode="promise_in_bounds")

    def padded(self, rows: int) -> "TriangleTable":
        """The table with rows of zeros (``prim = -1``) appended up to ``rows``, for the
        padded traversal views; differentiable (a concatenation)."""
        return TriangleTable(coords=pad_rows(self.coords, rows, 0), prim=pad_rows(self.prim, rows, -1),
                             geom_offsets=self.geom_offsets)

    def split_prim(self, prim: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``(geom, local)`` of face indices ``prim`` into the concatenation: which mesh
        of the list, and the face index within it; ``(-1, -1)`` where ``prim < 0``."""
        prim = jnp.asarray(prim)
        miss = prim < 0
        if self.geom_offsets is None:
            return jnp.where(miss, -1, 0).astype(jnp.int32), jnp.where(miss, -1, prim)
        offsets = self.geom_offsets
        geom = jnp.searchsorted(offsets, prim, side="right").astype(jnp.int32) - 1
        geom = jnp.clip(geom, 0, offsets.shape[0] - 2)
        local = prim - offsets[geom]
        return jnp.where(miss, -1, geom), jnp.where(miss, -1, local)

    def global_prim(self, geom: jax.Array, prim: jax.Array) -> jax.Array:
        """Face index into the concatenation of mesh ``geom``'s face ``prim`` (the
        inverse of :meth:`split_prim`); -1 where ``prim < 0``."""
        prim = jnp.asarray(prim)
        if self.geom_offsets is None:
            return prim
        safe = jnp.clip(jnp.asarray(geom), 0, self.geom_offsets.shape[0] - 2)
        return jnp.where(prim < 0, -1, self.geom_offsets[safe] + prim)

    def refit(self, vertices: Any, faces: Any) -> "TriangleTable":
        """The same rows over moved ``vertices`` ``(V, 3)``, row ``i`` being triangle
        ``faces[i]``; jittable and differentiable in ``vertices``."""
        dtype = float_dtype(vertices, self.coords)
        coords = jnp.asarray(vertices, dtype)[faces].reshape(-1, 9)
        return TriangleTable(coords=coords, prim=self.prim, geom_offsets=self.geom_offsets)


def welded_ids(coords: np.ndarray) -> np.ndarray:
    """``(R, 3)`` int64 vertex ids of the corners of triangle rows ``coords`` ``(R, 9)``:
    corners at equal positions share an id (split vertices are one vertex)."""
    pts = np.asarray(coords, np.float64).reshape(-1, 3)
    _, inverse = np.unique(pts, axis=0, return_inverse=True)
    return inverse.reshape(-1, 3).astype(np.int64)


def face_normal(v0: jax.Array, v1: jax.Array, v2: jax.Array) -> jax.Array:
    """``(v1 - v0) x (v2 - v0)`` over ``(..., 3)`` corners: the unnormalized normal, of
    length twice the area, oriented by the winding ``v0 -> v1 -> v2``."""
    e1, e2 = v1 - v0, v2 - v0
    return jnp.stack([e1[..., 1] * e2[..., 2] - e1[..., 2] * e2[..., 1],
                      e1[..., 2] * e2[..., 0] - e1[..., 0] * e2[..., 2],
                      e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]], axis=-1)


def unit_normal(n: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(n / |n|, degenerate)`` for ``(..., 3)`` vectors; ``degenerate`` where ``n`` is
    zero or not finite (the unit vector is then 0).

    Scaled by the largest component first, so the squares of tiny normals (tiny
    triangles) do not underflow; no NaN reaches values or gradients at zero.
    """
    scale = jnp.max(jnp.abs(n), axis=-1)
    degenerate = ~(scale > 0) | ~jnp.isfinite(scale)
    m = n / jnp.where(degenerate, 1, scale)[..., None]
    sq = jnp.sum(m * m, axis=-1)
    m = m * jax.lax.rsqrt(jnp.where(degenerate, 1, sq))[..., None]
    return jnp.where(degenerate[..., None], 0, m), degenerate


def normalized(v: jax.Array) -> jax.Array:
    """``(..., 3)`` unit vectors along ``v``; 0 where ``v`` is zero or not finite (the
    one normaliser of the package: :func:`unit_normal` without the flag)."""
    return unit_normal(v)[0]


# --- relative coordinates for scenes far from the origin ------------------------------
class Frame:
    """A float64 anchor; local coordinates are ``world - anchor``, rounded to ``dtype``.
    Relative coordinates keep float32 accurate for scenes far from the origin.

    The kernels already work relative to each ray's origin (they subtract it from the
    vertices first), so a float32 scene at 1e6 loses nothing *in the ray casting*: against
    the float32 inputs, every clear hit is kept (see ``tests/test_numerics.py``). What is
    lost is the rounding of the inputs themselves: at 1e6 one float32 step is 0.0625, so
    a mesh and rays rounded to float32 in world coordinates are centimetres off, and about
    2% of the rays at a 10 m object change their answer against the exact geometry.

    The remedy (what survey and GIS pipelines do) is to subtract an anchor *in float64 on
    the host, before rounding*: a :class:`Frame`. Ray casting is translation invariant
    (``t``, ``prim``, ``u``, ``v`` do not change; directions are not translated), so only
    points leaving jaxcast (hit points, spawned origins) go back with :meth:`Frame.to_world`.

        frame = Frame.around(world_vertices)             # float64 anchor: bounds centre
        bvh = jc.BVH.build(jc.Mesh(frame.to_local(world_vertices), faces))
        hits = jc.closest_hit(bvh, jc.Rays(frame.to_local(world_origins), directions))
        points = frame.to_world(rays.at(hits.t))         # float64 world coordinates
    """

    def __init__(self, anchor: Any, dtype: Any = np.float32):
        anchor = np.asarray(anchor, np.float64)
        if anchor.shape != (3,) or not np.all(np.isfinite(anchor)):
            raise ValueError(f"anchor must be a finite 3-vector, got {anchor.tolist()}")
        self.anchor = anchor
        self.dtype = np.dtype(dtype)

    @classmethod
    def around(cls, points: Any, dtype: Any = np.float32) -> "Frame":
        """A frame anchored at the centre of the bounds of ``points`` ``(N, 3)``."""
        p = np.asarray(points, np.float64)
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
            raise ValueError(f"points must have shape (N, 3) with N >= 1, got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError("points must be finite")
        return cls((p.min(0) + p.max(0)) / 2, dtype)

    def to_local(self, points: Any) -> np.ndarray:
        """``(N, 3)`` world points (float64 or better) to local ``dtype`` coordinates."""
        return (np.asarray(points, np.float64) - self.anchor).astype(self.dtype)

    def to_world(self, points: Any) -> np.ndarray:
        """``(N, 3)`` local points to float64 world coordinates."""
        return np.asarray(points, np.float64) + self.anchor
