"""A drop-in ``RaycastingScene`` for Open3D, backed by jaxcast's BVH::

    import open3d as o3d
    import jaxcast.open3d

    scene = jaxcast.open3d.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.create_box())
    rays = scene.create_rays_pinhole(fov_deg=60, center=[0.5, 0.5, 0.5], eye=[2, 2, 2],
                                     up=[0, 0, 1], width_px=64, height_px=48)
    ans = scene.cast_rays(rays)             # ans["t_hit"]: (48, 64)

    jaxcast.open3d.install()                # o3d.t.geometry.RaycastingScene is this one
    with jaxcast.open3d.installed(): ...    # only inside the block

Same constructor, methods, arguments, defaults, returned keys, dtypes and shapes as
Open3D's ``open3d.t.geometry.RaycastingScene``: rays ``(..., 6)`` rows ``[ox, oy, oz,
dx, dy, dz]`` and query points ``(..., 3)`` of any leading shape ``(...)``; results
``(...)`` or ``(..., k)``; ``t_hit`` in units of each ray's direction length; ids
``uint32`` with :data:`INVALID_ID` for a miss, counts ``int32``, floats ``float32``.

Inputs may be NumPy or JAX arrays (or anything ``np.asarray`` takes), or, with Open3D
installed, ``open3d.core.Tensor`` and ``open3d.t.geometry.TriangleMesh`` (and the
legacy ``open3d.geometry.TriangleMesh``). Results are of the input's kind: Open3D
tensors for Open3D tensors, JAX arrays for JAX arrays, NumPy arrays otherwise.
:func:`install` puts :class:`Open3DRaycastingScene` in Open3D's place, which returns
Open3D tensors whatever the input, as Open3D's own scene does.

Where this scene and Open3D's differ:

* **Intersection test.** Rays are traced in float32 with jaxcast's watertight test
  (:mod:`jaxcast.kernels`) through a BVH; Open3D uses Embree. ``t_hit`` agrees to float32
  rounding; a ray through a shared edge or vertex may report either face there.
* **Counting and listing.** ``count_intersections`` and ``list_intersections`` count
  each surface crossing once (a ray through a shared edge or vertex crosses once; see
  :func:`jaxcast.all_hits`), and ``list_intersections`` lists each ray's hits nearest
  first. Counts saturate at the last of :data:`HIT_BUCKETS`.
* **Occupancy and sign.** ``compute_occupancy`` is :func:`jaxcast.contains` (three rays
  per point and a majority vote of their parities, with the nearest feature's side
  within rounding of the surface), whatever ``nsamples``; points on the surface are
  inside. ``compute_signed_distance`` is ``compute_distance`` with that sign.
* **Threads and devices.** ``nthreads`` is accepted and ignored: eager queries use the
  machine's cores (see :func:`jaxcast.query.dispatch.num_threads`). ``device`` must be
  Open3D's CPU device (``"CPU:0"``); JAX places the work.
* **Dtypes in.** Any real dtype is accepted and traced as float32 (Open3D asks for
  float32 rays and points and uint32 triangle indices).
* **Bad rays.** Rays with a zero, NaN or infinite component miss. Query points must be
  finite (``ValueError`` naming ``query_points``).

The BVH is built on the first query after :meth:`RaycastingScene.add_triangles` (all
geometries in one). Queries run in chunks of at most :data:`CHUNK` rows, padded to a
power of two (at least :data:`SMALLEST_CHUNK`), so calls of different sizes reuse a
handful of compiled programs and memory stays bounded. For queries inside ``jit``,
``vmap`` or ``grad`` use jaxcast's own API (:func:`jaxcast.closest_hit` and the rest);
this adapter runs on the host.
"""

from __future__ import annotations

import contextlib
import math
from typing import Any, Iterator

import jax
import jax.numpy as jnp
import numpy as np

from . import query
from ._checks import check_int
from ._shapes import batch_bucket, bucket
from .accel import BVH
from .geometry import Mesh
from .rays import unchecked_rays
from ._drop_in import installed_within

__all__ = ["RaycastingScene", "Open3DRaycastingScene", "INVALID_ID", "install", "uninstall",
           "installed", "is_installed", "SMALLEST_CHUNK", "CHUNK", "HIT_BUCKETS"]

#: The id of "no geometry" and "no primitive", as Open3D's (Embree's) ``uint32`` value.
INVALID_ID = 4294967295
#: A query runs ``ceil(n / CHUNK)`` chunks, each padded to a power of two of at least
#: ``SMALLEST_CHUNK`` rows.
SMALLEST_CHUNK = batch_bucket(1)
CHUNK = 1 << 16
#: Slots per ray tried in turn by ``count_intersections`` and ``list_intersections``:
#: rays that fill one size are traced again with the next; counts saturate at the last.
HIT_BUCKETS = (8, 32, 128, 1024)
#: Slots per containment ray, first try and retry for points left undecided.
CONTAINS_HITS = (32, 256)
_DTYPE = np.float32


# --- inputs and outputs of Open3D's, JAX's or NumPy's kind ---------------------------
def _is_open3d(x: Any) -> bool:
    return type(x).__module__.startswith("open3d")


def _numpy(x: Any) -> np.ndarray:
    """``x``'s values on the host: Open3D tensors from any device, JAX arrays, lists."""
    if _is_open3d(x) and hasattr(x, "numpy"):
        return x.cpu().numpy() if hasattr(x, "cpu") else x.numpy()
    return np.asarray(x)


def _kind(x: Any) -> str:
    if _is_open3d(x):
        return "open3d"
    return "jax" if isinstance(x, jax.Array) else "numpy"


def _output(value: np.ndarray, kind: str) -> Any:
    if kind == "open3d":
        import open3d

        return open3d.core.Tensor(np.ascontiguousarray(value))
    return jnp.asarray(value) if kind == "jax" else value


def _check_device(device: Any) -> None:
    if device is None:
        return
    name = str(device).upper()
    if name in ("CPU", "CPU:0") or name.startswith("DEVICE(\"CPU\""):
        return
    raise ValueError(f"device must be Open3D's CPU device (open3d.core.Device('CPU:0')), got "
                     f"{device}; jaxcast places the work on JAX's devices itself")


def _real(name: str, x: Any, last: int) -> np.ndarray:
    a = _numpy(x)
    if a.ndim < 1 or a.shape[-1] != last:
        raise ValueError(f"{name} must have shape (..., {last}), got {tuple(a.shape)}")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ValueError(f"{name} must be a real array, got dtype {a.dtype}")
    return a


def _cast_matrix(name: str, x: Any, shape: tuple) -> np.ndarray:
    a = np.asarray(_numpy(x), np.float64)
    if a.shape != shape or not np.isfinite(a).all():
        raise ValueError(f"{name} must be a finite {shape} matrix, got shape {a.shape}")
    return a


def _chunks(n: int, shorter: int = 1):
    """``(start, rows, padded size)`` of each chunk of ``n`` rows, chunks ``shorter``
    times shorter than :data:`CHUNK` (retries with more hit slots per row keep a
    chunk's memory that of the first try)."""
    rows = max(SMALLEST_CHUNK, CHUNK // shorter)
    for start in range(0, n, rows):
        m = min(rows, n - start)
        yield start, m, bucket(m, SMALLEST_CHUNK)


class RaycastingScene:
    """Open3D's ``open3d.t.geometry.RaycastingScene`` on jaxcast (see the module docstring).

    Args:
      nthreads: accepted for Open3D's signature; jaxcast uses the machine's cores.
      device: ``None`` or Open3D's CPU device (``open3d.core.Device("CPU:0")``);
        anything else raises ``ValueError``.
    """

    INVALID_ID = INVALID_ID
    # Open3D tensors out for any input (the installed scene), else the input's kind.
    _open3d_out = False

    def __init__(self, nthreads: int = 0, device: Any = None):
        check_int("nthreads", nthreads, lo=0)
        _check_device(device)
        self._meshes: list[tuple[np.ndarray, np.ndarray]] = []
        self._built: dict | None = None

    # --- geometry ------------------------------------------------------------------
    def add_triangles(self, vertex_positions: Any, triangle_indices: Any = None) -> int:
        """Add a triangle mesh; returns its geometry id (0, 1, ... in order of adding).

        Either ``add_triangles(vertex_positions (V, 3), triangle_indices (F, 3))`` or
        ``add_triangles(mesh)`` with an ``open3d.t.geometry.TriangleMesh``, an
        ``open3d.geometry.TriangleMesh`` or a :class:`jaxcast.Mesh`.
        """
        if triangle_indices is None:
            mesh = vertex_positions
            if not isinstance(mesh, Mesh):
                if not _is_open3d(mesh):
                    raise ValueError(
                        "add_triangles takes (vertex_positions, triangle_indices) or a mesh "
                        f"(open3d.t.geometry.TriangleMesh, jaxcast.Mesh), got {type(mesh).__name__}")
                mesh = Mesh.from_open3d(mesh)
        else:
            mesh = Mesh(_real("vertex_positions", vertex_positions, 3).astype(np.float64),
                        _real("triangle_indices", triangle_indices, 3).astype(np.int64))
        self._meshes.append((np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces)))
        self._built = None
        return len(self._meshes) - 1

    def _scene(self) -> dict | None:
        """The BVH over every geometry (built on first use after a change), the faces'
        offsets per geometry and their unit normals; ``None`` for an empty scene."""
        if self._built is None and self._meshes:
            vertices, faces, offsets, shift = [], [], [0], 0
            for v, f in self._meshes:
                vertices.append(v)
                faces.append(f + shift)
                shift += v.shape[0]
                offsets.append(offsets[-1] + f.shape[0])
            v, f = np.concatenate(vertices), np.concatenate(faces)
            a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
            normals = np.cross(b - a, c - a)
            length = np.linalg.norm(normals, axis=1, keepdims=True)
            normals = np.where(length > 0, normals / np.where(length > 0, length, 1), 0)
            self._built = dict(bvh=BVH.build(Mesh(v.astype(_DTYPE), f)),
                               offsets=np.asarray(offsets[:-1], np.int64),
                               normals=normals.astype(_DTYPE), faces=int(f.shape[0]))
        return self._built

    def _ids(self, prim: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(geometry_ids, primitive_ids)`` ``uint32`` of global face indices (``-1``:
        a miss, :data:`INVALID_ID` in both)."""
        offsets = self._scene()["offsets"]
        hit = prim >= 0
        geom = np.searchsorted(offsets, np.where(hit, prim, 0), side="right") - 1
        local = np.where(hit, prim, 0) - offsets[geom]
        return (np.where(hit, geom, INVALID_ID).astype(np.uint32),
                np.where(hit, local, INVALID_ID).astype(np.uint32))

    # --- rays ----------------------------------------------------------------------
    def _rays(self, rays: Any) -> tuple[np.ndarray, tuple, str]:
        a = _real("rays", rays, 6)
        return a.reshape(-1, 6).astype(_DTYPE), a.shape[:-1], _kind(rays)

    def _out(self, kind: str):
        kind = "open3d" if self._open3d_out else kind
        return lambda value: _output(value, kind)

    def _trace(self, fn, rays: np.ndarray, tnear: float = 0.0, tfar: float = np.inf,
               shorter: int = 1) -> list:
        """``fn(bvh, chunk)`` over padded chunks of rays; returns NumPy outputs per ray.
        Rays with a zero or non-finite component, and padding, get an empty interval."""
        bvh = self._scene()["bvh"]
        pieces = []
        for start, m, size in _chunks(rays.shape[0], shorter):
            r = np.zeros((size, 6), _DTYPE)
            r[:, 5] = 1
            r[:m] = rays[start:start + m]
            live = np.isfinite(r).all(axis=1) & (r[:, 3:] != 0).any(axis=1)
            live[m:] = False
            r[~live] = (0, 0, 0, 0, 0, 1)
            chunk = unchecked_rays(jnp.asarray(r[:, :3]), jnp.asarray(r[:, 3:]),
                                   tmin=jnp.asarray(np.where(live, tnear, 1), _DTYPE),
                                   tmax=jnp.asarray(np.where(live, tfar, 0), _DTYPE))
            out = fn(bvh, chunk)
            pieces.append(tuple(np.asarray(x)[:m] for x in (out if isinstance(out, tuple) else (out,))))
        return [np.concatenate(parts) for parts in zip(*pieces)]

    def cast_rays(self, rays: Any, nthreads: int = 0) -> dict:
        """The first hit of each ray.

        Args:
          rays: ``(..., 6)`` rows ``[ox, oy, oz, dx, dy, dz]``; directions of any length.
          nthreads: accepted and ignored.

        Returns:
          dict of ``t_hit (...)`` float32 (in units of the direction's length; ``inf``
          for a miss), ``geometry_ids (...)`` and ``primitive_ids (...)`` uint32
          (:data:`INVALID_ID` for a miss), ``primitive_uvs (..., 2)`` float32 (the hit's
          barycentrics ``u, v``: ``(1-u-v) v0 + u v1 + v v2``; 0 for a miss) and
          ``primitive_normals (..., 3)`` float32 (the hit face's unit normal, ``(v1 - v0)
          x (v2 - v0)`` normalized; 0 for a miss).
        """
        r, shape, kind = self._rays(rays)
        n = r.shape[0]
        t, prim = np.full(n, np.inf, _DTYPE), np.full(n, -1, np.int64)
        uv = np.zeros((n, 2), _DTYPE)
        if n and self._scene() is not None:
            t, prim, u, v = self._trace(_closest, r)
            uv = np.stack([u, v], axis=-1).astype(_DTYPE)
        hit = prim >= 0
        normals = np.zeros((n, 3), _DTYPE)
        if self._scene() is not None:
            normals[hit] = self._scene()["normals"][prim[hit]]
            geom, local = self._ids(prim)
        else:
            geom = local = np.full(n, INVALID_ID, np.uint32)
        uv[~hit] = 0
        out = self._out(kind)
        return {"t_hit": out(np.where(hit, t, np.inf).astype(_DTYPE).reshape(shape)),
                "geometry_ids": out(geom.reshape(shape)),
                "primitive_ids": out(local.reshape(shape)),
                "primitive_uvs": out(uv.reshape(shape + (2,))),
                "primitive_normals": out(normals.reshape(shape + (3,)))}

    def test_occlusions(self, rays: Any, tnear: float = 0.0, tfar: float = np.inf,
                        nthreads: int = 0) -> Any:
        """``(...)`` bool: the ray hits something with ``tnear <= t <= tfar``.

        Args:
          rays: ``(..., 6)`` as in :meth:`cast_rays`.
          tnear: where the interval searched starts, in units of the direction's length.
          tfar: where it ends, in the same units.
        """
        r, shape, kind = self._rays(rays)
        tnear, tfar = _limit("tnear", tnear), _limit("tfar", tfar)
        hit = np.zeros(r.shape[0], bool)
        if r.shape[0] and self._scene() is not None:
            (hit,) = self._trace(query.any_hit, r, tnear, tfar)
        return self._out(kind)(hit.astype(bool).reshape(shape))

    def _crossings(self, r: np.ndarray) -> tuple[np.ndarray, ...]:
        """Every crossing of every ray, grouped by ray (ascending), nearest first:
        ``(ray_ids, t, prim, u, v)``, one entry per crossing. Rays are traced with the
        first of :data:`HIT_BUCKETS` slots; those that fill them again with the next
        (up to the last, or the scene's face count, where counts saturate)."""
        todo = np.arange(r.shape[0])
        parts = []
        for i, k in enumerate(HIT_BUCKETS):
            t, prim, u, v = self._trace(lambda bvh, rays: _multi(bvh, rays, k), r[todo],
                                        shorter=k // HIT_BUCKETS[0])
            last = i == len(HIT_BUCKETS) - 1 or k >= self._scene()["faces"]
            done = (prim[:, -1] < 0) | last
            rows, slots = np.nonzero((prim >= 0) & done[:, None])  # by ray, nearest first
            parts.append((todo[rows], t[rows, slots], prim[rows, slots], u[rows, slots],
                          v[rows, slots]))
            todo = todo[~done]
            if todo.size == 0:
                break
        ray_ids, t, prim, u, v = (np.concatenate(x) for x in zip(*parts))
        order = np.argsort(ray_ids, kind="stable")
        return tuple(x[order] for x in (ray_ids, t, prim, u, v))

    def count_intersections(self, rays: Any, nthreads: int = 0) -> Any:
        """``(...)`` int32: surface crossings of each ray with ``t >= 0`` (each crossed
        once, see the module docstring)."""
        r, shape, kind = self._rays(rays)
        count = np.zeros(r.shape[0], np.int32)
        if r.shape[0] and self._scene() is not None:
            count = np.bincount(self._crossings(r)[0], minlength=r.shape[0]).astype(np.int32)
        return self._out(kind)(count.reshape(shape))

    def list_intersections(self, rays: Any, nthreads: int = 0) -> dict:
        """Every crossing of every ray, grouped by ray (in ray order), nearest first.

        Returns:
          dict of ``ray_splits (R + 1,)`` uint32 (ray ``i``'s crossings are entries
          ``ray_splits[i]:ray_splits[i+1]``; ``R`` the number of rays), and per crossing
          ``(X,)``: ``ray_ids`` uint32 (flat index of the ray), ``geometry_ids``,
          ``primitive_ids`` uint32, ``primitive_uvs (X, 2)`` and ``t_hit`` float32.
        """
        r, _, kind = self._rays(rays)
        n = r.shape[0]
        ray_ids, prim = np.zeros(0, np.int64), np.zeros(0, np.int64)
        t = u = v = np.zeros(0, _DTYPE)
        if n and self._scene() is not None:
            ray_ids, t, prim, u, v = self._crossings(r)
        splits = np.concatenate([[0], np.cumsum(np.bincount(ray_ids, minlength=n))])
        if self._scene() is not None:
            geom, local = self._ids(prim)
        else:
            geom = local = np.zeros(0, np.uint32)
        out = self._out(kind)
        return {"ray_splits": out(splits.astype(np.uint32)), "ray_ids": out(ray_ids.astype(np.uint32)),
                "geometry_ids": out(geom), "primitive_ids": out(local),
                "primitive_uvs": out(np.stack([u, v], axis=-1).astype(_DTYPE).reshape(-1, 2)),
                "t_hit": out(t.astype(_DTYPE))}

    # --- points --------------------------------------------------------------------
    def _points(self, query_points: Any) -> tuple[np.ndarray, tuple, str]:
        a = _real("query_points", query_points, 3)
        flat = a.reshape(-1, 3).astype(_DTYPE)
        bad = ~np.isfinite(flat).all(axis=1)
        if bad.any():
            raise ValueError(f"query_points must be finite: {int(bad.sum())} points hold NaN or "
                             f"inf (first: {np.unravel_index(int(np.argmax(bad)), a.shape[:-1])})")
        return flat, a.shape[:-1], _kind(query_points)

    def _trace_points(self, fn, points: np.ndarray, shorter: int = 1) -> list:
        bvh = self._scene()["bvh"]
        pieces = []
        for start, m, size in _chunks(points.shape[0], shorter):
            p = np.empty((size, 3), _DTYPE)
            p[:m] = points[start:start + m]
            p[m:] = points[start]
            out = fn(bvh, jnp.asarray(p))
            pieces.append(tuple(np.asarray(x)[:m] for x in (out if isinstance(out, tuple) else (out,))))
        return [np.concatenate(parts) for parts in zip(*pieces)]

    def _closest(self, points: np.ndarray) -> tuple[np.ndarray, ...]:
        n = points.shape[0]
        if not n or self._scene() is None:
            return (np.full((n, 3), np.inf, _DTYPE), np.full(n, np.inf, _DTYPE),
                    np.full(n, -1, np.int64), np.zeros(n, _DTYPE), np.zeros(n, _DTYPE))
        return tuple(self._trace_points(_closest_point, points))

    def compute_closest_points(self, query_points: Any, nthreads: int = 0) -> dict:
        """The closest point of the scene's surfaces to each query point.

        Args:
          query_points: ``(..., 3)``.

        Returns:
          dict of ``points (..., 3)`` float32, ``geometry_ids (...)`` and ``primitive_ids
          (...)`` uint32, ``primitive_uvs (..., 2)`` float32 (barycentrics of the closest
          point in its triangle) and ``primitive_normals (..., 3)`` float32 (that
          triangle's unit normal). An empty scene gives ``inf`` points and
          :data:`INVALID_ID`.
        """
        p, shape, kind = self._points(query_points)
        point, _, prim, u, v = self._closest(p)
        normals = np.zeros((p.shape[0], 3), _DTYPE)
        if self._scene() is not None:
            hit = prim >= 0
            normals[hit] = self._scene()["normals"][prim[hit]]
            geom, local = self._ids(prim)
        else:
            geom = local = np.full(p.shape[0], INVALID_ID, np.uint32)
        out = self._out(kind)
        return {"points": out(point.astype(_DTYPE).reshape(shape + (3,))),
                "geometry_ids": out(geom.reshape(shape)), "primitive_ids": out(local.reshape(shape)),
                "primitive_uvs": out(np.stack([u, v], axis=-1).astype(_DTYPE).reshape(shape + (2,))),
                "primitive_normals": out(normals.reshape(shape + (3,)))}

    def compute_distance(self, query_points: Any, nthreads: int = 0) -> Any:
        """``(...)`` float32: distance from each query point to the scene's surfaces."""
        p, shape, kind = self._points(query_points)
        return self._out(kind)(self._closest(p)[1].astype(_DTYPE).reshape(shape))

    def _inside(self, points: np.ndarray) -> np.ndarray:
        """``(n,)`` bool: :func:`jaxcast.containment`, points it leaves undecided retried
        with more hit slots."""
        inside = np.zeros(points.shape[0], bool)
        if self._scene() is None:
            return inside
        todo = np.arange(points.shape[0])
        for k in CONTAINS_HITS:
            if todo.size == 0:
                break
            votes, undecided = self._trace_points(
                lambda bvh, p: tuple(query.containment(bvh, p, max_hits=k)), points[todo],
                shorter=k // CONTAINS_HITS[0])
            inside[todo] = votes
            todo = todo[undecided]
        return inside

    def compute_signed_distance(self, query_points: Any, nthreads: int = 0, nsamples: int = 1) -> Any:
        """``(...)`` float32: :meth:`compute_distance`, negative inside (as
        :meth:`compute_occupancy` decides; ``nsamples`` is accepted and ignored)."""
        check_int("nsamples", nsamples, lo=1)
        p, shape, kind = self._points(query_points)
        d = self._closest(p)[1]
        d = np.where(self._inside(p), -d, d)
        return self._out(kind)(d.astype(_DTYPE).reshape(shape))

    def compute_occupancy(self, query_points: Any, nthreads: int = 0, nsamples: int = 1) -> Any:
        """``(...)`` float32: 1 where a query point lies inside the scene's closed
        surfaces (on the surface counts as inside), else 0. Method:
        :func:`jaxcast.contains`, whatever ``nsamples`` (accepted for Open3D's
        signature)."""
        check_int("nsamples", nsamples, lo=1)
        p, shape, kind = self._points(query_points)
        return self._out(kind)(self._inside(p).astype(_DTYPE).reshape(shape))

    # --- cameras -------------------------------------------------------------------
    @classmethod
    def create_rays_pinhole(cls, *args: Any, **kwargs: Any) -> Any:
        """``(height_px, width_px, 6)`` float32 rays of a pinhole camera, as Open3D's:

        * ``create_rays_pinhole(intrinsic_matrix (3, 3), extrinsic_matrix (4, 4),
          width_px, height_px)``: ``extrinsic_matrix`` world-to-camera; every ray starts
          at the camera centre ``-R^T t`` with direction ``R^T K^-1 (x + 0.5, y + 0.5,
          1)`` for pixel column ``x``, row ``y``: not normalized, so ``t_hit`` of a hit
          is its depth along the optical axis, not its distance.
        * ``create_rays_pinhole(fov_deg, center, eye, up, width_px, height_px)``: a
          camera at ``eye`` looking at ``center``, ``fov_deg`` the horizontal field of
          view, principal point at the image centre; built as Open3D builds it (the
          camera's y axis is ``up``, so image row 0 looks along ``-up``).

        Returns an Open3D tensor when the matrices (or ``center``) are Open3D tensors,
        and always from :class:`Open3DRaycastingScene`; else a NumPy array. (A class
        method called as Open3D's static one: ``RaycastingScene.create_rays_pinhole``.)
        """
        by_fov = "fov_deg" in kwargs or (
            bool(args) and np.ndim(_numpy(args[0])) == 0 and "intrinsic_matrix" not in kwargs)
        if by_fov:
            names = ("fov_deg", "center", "eye", "up", "width_px", "height_px")
        else:
            names = ("intrinsic_matrix", "extrinsic_matrix", "width_px", "height_px")
        if len(args) > len(names):
            raise ValueError(f"create_rays_pinhole takes {len(names)} arguments ({', '.join(names)})")
        given = dict(zip(names, args))
        for name in kwargs:
            if name not in names or name in given:
                raise ValueError(f"create_rays_pinhole got an unexpected or repeated argument {name!r}; "
                                 f"it takes ({', '.join(names)})")
        given.update(kwargs)
        missing = [n for n in names if n not in given]
        if missing:
            raise ValueError(f"create_rays_pinhole is missing {', '.join(missing)}")
        width = check_int("width_px", given["width_px"])
        height = check_int("height_px", given["height_px"])
        if names[0] == "fov_deg":
            first = given["center"]
            K, extrinsic = _look_at(float(given["fov_deg"]), *(
                np.asarray(_numpy(given[n]), np.float64) for n in ("center", "eye", "up")),
                width=width, height=height)
        else:
            first = given["intrinsic_matrix"]
            K = _cast_matrix("intrinsic_matrix", first, (3, 3))
            extrinsic = _cast_matrix("extrinsic_matrix", given["extrinsic_matrix"], (4, 4))
        kind = "open3d" if cls._open3d_out or _is_open3d(first) else "numpy"
        return _output(_pinhole(K, extrinsic, width, height), kind)


class Open3DRaycastingScene(RaycastingScene):
    """:class:`RaycastingScene` returning ``open3d.core.Tensor`` whatever the input, as
    Open3D's own scene does; what :func:`install` puts in Open3D's place."""

    _open3d_out = True


def _limit(name: str, x: Any) -> float:
    try:
        value = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {x!r}") from None
    if math.isnan(value):
        raise ValueError(f"{name} must not be NaN")
    return value


def _pinhole(K: np.ndarray, extrinsic: np.ndarray, width: int, height: int) -> np.ndarray:
    """Open3D's rays: ``R^T K^-1`` in float64, rounded to float32 and applied to the
    float32 pixel centres, the centre ``-R^T t`` rounded to float32."""
    rt = extrinsic[:3, :3].T
    centre = (-rt @ extrinsic[:3, 3]).astype(np.float32)
    m = (rt @ np.linalg.inv(K)).astype(np.float32)
    x, y = np.meshgrid(np.arange(width, dtype=np.float32) + np.float32(0.5),
                       np.arange(height, dtype=np.float32) + np.float32(0.5))
    directions = x[..., None] * m[:, 0] + y[..., None] * m[:, 1] + m[:, 2]
    rays = np.empty((height, width, 6), np.float32)
    rays[..., :3] = centre
    rays[..., 3:] = directions
    return rays


def _look_at(fov_deg: float, center: np.ndarray, eye: np.ndarray, up: np.ndarray, *,
             width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Open3D's intrinsics and extrinsic for its ``fov_deg, center, eye, up`` overload."""
    for name, v in (("center", center), ("eye", eye), ("up", up)):
        if v.shape != (3,) or not np.isfinite(v).all():
            raise ValueError(f"{name} must be a finite 3-vector, got {v.tolist()}")
    if not 0 < fov_deg < 180:
        raise ValueError(f"fov_deg must lie in (0, 180), got {fov_deg}")
    if np.array_equal(center, eye):
        raise ValueError("center must differ from eye")
    focal = 0.5 * width / math.tan(0.5 * math.radians(fov_deg))
    K = np.array([[focal, 0, 0.5 * width], [0, focal, 0.5 * height], [0, 0, 1]])
    forward = (center - eye) / np.linalg.norm(center - eye)
    right = np.cross(up / np.linalg.norm(up), forward)
    if np.linalg.norm(right) == 0:
        raise ValueError("up must not be parallel to center - eye")
    right /= np.linalg.norm(right)
    R = np.stack([right, np.cross(forward, right), forward])
    extrinsic = np.eye(4)
    extrinsic[:3, :3], extrinsic[:3, 3] = R, -R @ eye
    return K, extrinsic


def _closest(bvh, rays):
    hits = query.closest_hit(bvh, rays)
    return hits.t, hits.prim, hits.u, hits.v


def _multi(bvh, rays, k: int):
    hits = query.all_hits(bvh, rays, max_hits=k)
    return hits.t, hits.prim, hits.u, hits.v


def _closest_point(bvh, points):
    # One mesh in the scene's BVH: prim is the face in the concatenation (see _ids).
    found = query.closest_point(bvh, points)
    return found.point, found.distance, found.prim, found.u, found.v


# --- putting this scene in Open3D's place ---------------------------------------------
_ORIGINAL: dict = {}


def is_installed() -> bool:
    """Whether :func:`install` is in effect."""
    return "RaycastingScene" in _ORIGINAL


def install() -> None:
    """Make ``open3d.t.geometry.RaycastingScene`` :class:`Open3DRaycastingScene` (every
    scene created from now on, by that name, is jaxcast's). Calling it again does
    nothing; :func:`uninstall` undoes it. Needs Open3D."""
    import open3d

    if not is_installed():
        _ORIGINAL["RaycastingScene"] = open3d.t.geometry.RaycastingScene
        open3d.t.geometry.RaycastingScene = Open3DRaycastingScene


def uninstall() -> None:
    """Give Open3D back its own ``RaycastingScene`` (scenes created meanwhile stay
    jaxcast's). Does nothing when not installed."""
    if is_installed():
        import open3d

        open3d.t.geometry.RaycastingScene = _ORIGINAL.pop("RaycastingScene")


@contextlib.contextmanager
def installed() -> Iterator[None]:
    """``with installed(): ...``: :func:`install` inside the block; afterwards, Open3D's
    scene as it was before the block."""
    with installed_within(install, uninstall, is_installed):
        yield
