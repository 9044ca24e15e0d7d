"""A drop-in ray engine for trimesh, backed by jaxcast's BVH::

    import trimesh
    import jaxcast.trimesh

    jaxcast.trimesh.install()               # every mesh created from now on uses jaxcast
    mesh = trimesh.load("bunny.obj")
    index_tri = mesh.ray.intersects_first(origins, directions)
    inside = mesh.contains(points)          # trimesh routes this to mesh.ray

    mesh.ray = jaxcast.trimesh.RayMeshIntersector(mesh)   # or one mesh at a time

:func:`install` hooks the one place trimesh picks an engine (``Trimesh.__init__``,
for every ``Trimesh``: loaded, created, primitives such as ``trimesh.primitives.Box``,
copies, ``mesh.bounding_box``, scenes' meshes). Meshes that exist already keep their
engine, and ``trimesh.ray.ray_triangle.RayMeshIntersector`` and
``trimesh.ray.ray_pyembree.RayMeshIntersector`` stay trimesh's own when named
directly. :func:`uninstall` restores trimesh's choice; ``with installed(): ...`` does
both.

Same constructor, methods, arguments, defaults and return types as trimesh's
``trimesh.ray.ray_pyembree.RayMeshIntersector`` (and, where they agree, its
``ray_triangle`` engine). Where the two engines differ this one does the following:

* **Shared edges and vertices.** ``ray_triangle`` reports every face a ray touches at an
  edge or vertex (two or more hits for one crossing; ``return_locations=True`` then
  drops exact duplicate points only). ``ray_pyembree`` reports one, by stepping the ray
  past each hit by ``1e-6 * mesh.scale`` — which also skips any genuine surface closer
  than that. We follow ``ray_pyembree``'s one-hit-per-crossing (it is what counting
  and parity need) without its skipping: crossings are deduplicated by the rule of
  :func:`jaxcast.all_hits` (same facing, same ``t`` up to rounding), so two walls that
  touch face to face are both reported, and a ray grazing a silhouette edge reports its
  entry and exit.
* **Order.** ``ray_triangle`` groups hits by ray in R-tree order; ``ray_pyembree``
  lists all first hits, then all second hits, ... Here hits are grouped by ray
  (ascending ray index) and nearest first within a ray.
* **Empty results.** ``locations`` is always ``(h, 3)`` float64 (``ray_triangle``
  returns shape ``(0,)`` when nothing is hit).
* **Behind the origin.** ``ray_triangle`` accepts hits up to ``1e-6`` behind the origin;
  ``ray_pyembree`` and this engine only ``t >= 0``.
* **Precision.** Rays are traced in float32 (float64 with ``jax_enable_x64`` and
  float64 data); hit locations are recomputed in float64 on the hit face's plane, as
  both trimesh engines do, so they lie on their rays to float64 rounding.
* **contains_points.** Points on the surface count as inside; see
  :func:`jaxcast.contains` for the method (three rays per point and a vote, robust where
  one ray meets an edge or vertex).

Rays with a zero direction hit nothing (as with both trimesh engines); NaN or inf in
origins, directions or points, and mismatched shapes, raise ``ValueError`` naming the
argument.

The constructor only stores the mesh, as trimesh's own engines do: trimesh builds its
engine inside ``Trimesh.__init__``, before a primitive has vertices. The BVH is built
on first use and cached on the intersector; the cache is keyed on the mesh's content
hash (``mesh.__hash__``, as trimesh's own engines do), so editing the mesh's vertices
or faces (or a primitive's parameters) rebuilds it. Rays are traced in chunks of at most
:data:`CHUNK` and padded to a power of two (at least :data:`SMALLEST_CHUNK`), so calls
with different ray counts reuse a handful of compiled programs. Memory is that of the
inputs, one chunk's hit slots and the hits found: ``intersects_id`` and
``intersects_location`` with ``multiple_hits=True`` compact each chunk's hits before
tracing the next, whatever ``max_hits``.
"""

from __future__ import annotations

import contextlib
import types
from typing import Any, Iterator

import jax.numpy as jnp
import numpy as np
from trimesh import caching

from . import query
from ._checks import check_int
from ._shapes import bucket
from .accel import BVH
from .geometry import Mesh, float_dtype
from .rays import unchecked_rays
from ._drop_in import installed_within

__all__ = ["RayMeshIntersector", "install", "uninstall", "installed", "is_installed",
           "closest_point", "signed_distance", "SMALLEST_CHUNK", "CHUNK"]

#: A call traces ``ceil(n / CHUNK)`` chunks of rays, each padded to a power of two of
#: at least ``SMALLEST_CHUNK`` rows.
SMALLEST_CHUNK = 256
CHUNK = 1 << 16
#: Slots per ray tried in turn by ``intersects_id(multiple_hits=True)``: rays that fill
#: one size are traced again with the next, up to ``max_hits``.
HIT_BUCKETS = (8, 32, 128)
#: Slots per containment ray, first try and retry for points left undecided.
CONTAINS_HITS = (32, 256)
# With scale_to_box the mesh is mapped into [1, 2]^3: float32 spacing is uniform there,
# and no coordinate is near zero, where box bounds widened by one ulp would be denormal
# and flushed to zero on CPU (a ray with zero direction components lying in such a box
# face would then compute 0 * inf and miss).
_BOX_OFFSET = 1.5


def _as_rays_array(name: str, x: Any) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} must be finite: {int((~np.isfinite(a).all(axis=1)).sum())} rows hold NaN or inf")
    return a


def _bucket(m: int) -> int:
    return bucket(m, SMALLEST_CHUNK)


class RayMeshIntersector:
    """Ray queries on a ``trimesh.Trimesh`` with jaxcast (see the module docstring).

    Args:
      mesh: the ``trimesh.Trimesh`` to query (kept by reference, like trimesh's engines).
      scale_to_box: map the mesh into a unit box before building (rays are mapped the
        same way): keeps float32 tracing accurate for very large, very small or
        far-from-origin meshes. Results are in the mesh's own coordinates either way.
    """

    def __init__(self, mesh: Any, scale_to_box: bool = True):
        # Look at the mesh's type only: trimesh calls this from ``Trimesh.__init__``,
        # where reading ``mesh.vertices`` of a primitive would build it too early.
        if not all(hasattr(type(mesh), k) or k in getattr(mesh, "__dict__", {})
                   for k in ("vertices", "faces")):
            raise ValueError(f"mesh must be a trimesh.Trimesh, got {type(mesh).__name__}")
        self.mesh = mesh
        self._scale_to_box = bool(scale_to_box)
        self._cache = caching.Cache(id_function=self._mesh_id)

    def _mesh_id(self):
        """The cache key: the mesh's content hash (read at each query, never before)."""
        return self.mesh.__hash__()

    # --- cached acceleration structure ---------------------------------------------
    @caching.cache_decorator
    def _accel(self) -> dict:
        """The BVH and the affine map ``x -> (x - center) * scale + offset`` into it."""
        vertices = np.asarray(self.mesh.vertices, dtype=np.float64)
        faces = np.asarray(self.mesh.faces)
        if self._scale_to_box:
            lo, hi = vertices.min(axis=0), vertices.max(axis=0)
            extent = float((hi - lo).max())
            center, scale, offset = (lo + hi) / 2, (1.0 / extent if extent > 0 else 1.0), _BOX_OFFSET
        else:
            center, scale, offset = np.zeros(3), 1.0, 0.0
        mapped = (vertices - center) * scale + offset
        # Keep float64 only when JAX computes in float64 anyway.
        dtype = float_dtype(mapped)
        bvh = BVH.build(Mesh(mapped.astype(dtype), faces))
        lo, hi = mapped.min(axis=0), mapped.max(axis=0)
        return dict(bvh=bvh, center=center, scale=scale, offset=offset, dtype=dtype,
                    pad_point=np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2,
                                        hi[2] + (hi[2] - lo[2]) + 1.0 + abs(hi[2])]))

    def _map_points(self, points: np.ndarray) -> np.ndarray:
        a = self._accel
        return (points - a["center"]) * a["scale"] + a["offset"]

    def _prepare(self, ray_origins: Any, ray_directions: Any):
        origins = _as_rays_array("ray_origins", ray_origins)
        directions = _as_rays_array("ray_directions", ray_directions)
        if origins.shape != directions.shape:
            raise ValueError(
                f"ray_origins and ray_directions must have the same shape, got {origins.shape} "
                f"and {directions.shape}")
        length = np.linalg.norm(directions, axis=1)
        valid = length > 0
        unit = directions / np.where(valid, length, 1.0)[:, None]
        return origins, unit, valid

    def _trace(self, fn, origins: np.ndarray, unit: np.ndarray, valid: np.ndarray) -> list:
        """``fn(bvh, rays)`` over chunks of mapped rays; returns NumPy outputs per ray.

        ``fn`` returns an array or tuple of arrays with leading axis = rays. Invalid rays
        (zero direction) and padding get an empty interval, so they finish at once.
        """
        a = self._accel
        n = origins.shape[0]
        mapped = self._map_points(origins)
        pieces = []
        for start in range(0, n, CHUNK):
            m = min(CHUNK, n - start)
            size = _bucket(m)
            o = np.tile(a["pad_point"], (size, 1))
            d = np.tile([0.0, 0.0, 1.0], (size, 1))
            live = np.zeros(size, bool)
            o[:m], d[:m], live[:m] = mapped[start:start + m], unit[start:start + m], valid[start:start + m]
            d[~live] = (0.0, 0.0, 1.0)
            rays = unchecked_rays(jnp.asarray(o, a["dtype"]), jnp.asarray(d, a["dtype"]),
                             tmin=jnp.asarray(np.where(live, 0.0, 1.0), a["dtype"]),
                             tmax=jnp.asarray(np.where(live, np.inf, 0.0), a["dtype"]))
            out = fn(a["bvh"], rays)
            out = out if isinstance(out, tuple) else (out,)
            pieces.append(tuple(np.asarray(x)[:m] for x in out))
        if not pieces:
            return []
        return [np.concatenate(parts) for parts in zip(*pieces)]

    def _locations(self, origins, unit, index_ray, index_tri, t_mapped) -> np.ndarray:
        """Hit points in float64 on each hit face's plane, on the ray; where the ray is
        nearly parallel to the plane, ``origin + t * direction`` with jaxcast's ``t``."""
        if index_ray.size == 0:
            return np.zeros((0, 3), np.float64)
        o, d = origins[index_ray], unit[index_ray]
        normals = np.asarray(self.mesh.face_normals, np.float64)[index_tri]
        p0 = np.asarray(self.mesh.vertices, np.float64)[np.asarray(self.mesh.faces)[index_tri, 0]]
        denom = np.einsum("ij,ij->i", d, normals)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_plane = np.einsum("ij,ij->i", p0 - o, normals) / denom
        t_fallback = t_mapped / self._accel["scale"]
        ok = np.isfinite(t_plane) & (np.abs(denom) > 1e-9)
        t = np.where(ok, t_plane, t_fallback)
        return o + t[:, None] * d

    # --- trimesh's API ---------------------------------------------------------------
    def intersects_id(self, ray_origins: Any, ray_directions: Any, multiple_hits: bool = True,
                      max_hits: int = 100, return_locations: bool = False):
        """Faces hit by each ray, optionally every hit along it.

        Args:
          ray_origins: ``(n, 3)`` float.
          ray_directions: ``(n, 3)`` float (any non-zero length).
          multiple_hits: every crossing along each ray (up to ``max_hits``), or only the
            nearest.
          max_hits: most hits per ray.
          return_locations: also return the hit points.

        Returns:
          ``index_tri (h,) int64`` (faces of ``mesh.faces``), ``index_ray (h,) int64``
          and, with ``return_locations``, ``locations (h, 3) float64``. Grouped by ray
          in ascending order, nearest first; one entry per surface crossing.
        """
        origins, unit, valid = self._prepare(ray_origins, ray_directions)
        check_int("max_hits", max_hits)
        n = origins.shape[0]
        empty_i = np.zeros(0, np.int64)
        if n == 0:
            return (empty_i, empty_i, np.zeros((0, 3))) if return_locations else (empty_i, empty_i)
        if not multiple_hits:
            t, prim = self._trace(lambda b, r: _closest(b, r), origins, unit, valid)
            index_ray = np.flatnonzero(prim >= 0).astype(np.int64)
            index_tri = prim[index_ray].astype(np.int64)
            t_hit = t[index_ray]
        else:
            index_ray, index_tri, t_hit = self._multi_hits(origins, unit, valid, int(max_hits))
        if return_locations:
            return index_tri, index_ray, self._locations(origins, unit, index_ray, index_tri, t_hit)
        return index_tri, index_ray

    def _multi_hits(self, origins, unit, valid, max_hits: int):
        """``(index_ray, index_tri, t)`` of every hit (up to ``max_hits`` per ray),
        grouped by ray in ascending order, nearest first.

        Rays go in chunks of :data:`CHUNK`; within a chunk, rays that fill a hit bucket
        are traced again with the next one, and each chunk's hits are compacted before
        the next chunk, so memory is that of one chunk's slots plus the hits found.
        """
        n = origins.shape[0]
        sizes = [k for k in HIT_BUCKETS if k < max_hits] + [max_hits]
        sizes = sorted(set(min(k, max_hits) for k in sizes))
        # First try with the smallest bucket even when max_hits is small, so that common
        # max_hits values share one compiled program; cut to max_hits afterwards.
        first = HIT_BUCKETS[0] if max_hits <= HIT_BUCKETS[0] else sizes[0]
        plan = [first] + [k for k in sizes if k > first]
        rays_out, tri_out, t_out = [], [], []
        for start in range(0, n, CHUNK):
            todo = np.arange(start, min(start + CHUNK, n))
            for k in plan:
                t, prim = self._trace(lambda b, r, k=k: _multi(b, r, k), origins[todo], unit[todo], valid[todo])
                full = (prim[:, -1] >= 0) & (k < max_hits)
                # Rays that did not fill their slots are done: keep their hits. Each ray
                # is done in exactly one bucket, so a stable sort by ray below keeps
                # every ray's hits nearest first.
                done_t, done_prim = t[~full, :max_hits], prim[~full, :max_hits]
                row, slot = np.nonzero(done_prim >= 0)
                rays_out.append(todo[~full][row])
                tri_out.append(done_prim[row, slot].astype(np.int64))
                t_out.append(done_t[row, slot].astype(np.float64))
                todo = todo[full]
                if todo.size == 0:
                    break
        index_ray = np.concatenate(rays_out).astype(np.int64)
        order = np.argsort(index_ray, kind="stable")
        return index_ray[order], np.concatenate(tri_out)[order], np.concatenate(t_out)[order]

    def intersects_location(self, ray_origins: Any, ray_directions: Any, multiple_hits: bool = True):
        """``(locations (h, 3) float64, index_ray (h,) int64, index_tri (h,) int64)``;
        see :meth:`intersects_id`."""
        index_tri, index_ray, locations = self.intersects_id(
            ray_origins=ray_origins, ray_directions=ray_directions, multiple_hits=multiple_hits,
            return_locations=True)
        return locations, index_ray, index_tri

    def intersects_first(self, ray_origins: Any, ray_directions: Any) -> np.ndarray:
        """``(n,) int64``: the face each ray hits first, ``-1`` for a miss."""
        origins, unit, valid = self._prepare(ray_origins, ray_directions)
        if origins.shape[0] == 0:
            return np.zeros(0, np.int64)
        _, prim = self._trace(lambda b, r: _closest(b, r), origins, unit, valid)
        return prim.astype(np.int64)

    def intersects_any(self, ray_origins: Any, ray_directions: Any) -> np.ndarray:
        """``(n,) bool``: the ray hits the mesh (traversal stops at the first hit)."""
        origins, unit, valid = self._prepare(ray_origins, ray_directions)
        if origins.shape[0] == 0:
            return np.zeros(0, bool)
        (hit,) = self._trace(lambda b, r: query.any_hit(b, r), origins, unit, valid)
        return hit.astype(bool)

    def contains_points(self, points: Any) -> np.ndarray:
        """``(n,) bool``: each point lies inside the (closed) mesh.

        Points on the surface count as inside. Method: :func:`jaxcast.contains` (three
        rays per point, parity of distinct crossings, majority vote); points it leaves
        undecided (every ray filled its hit slots) are retried with more slots.
        """
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must have shape (n, 3), got {points.shape}")
        if not np.isfinite(points).all():
            raise ValueError("points must be finite")
        result = np.zeros(points.shape[0], bool)
        if points.shape[0] == 0:
            return result
        bounds = np.asarray(self.mesh.bounds, np.float64)
        margin = 1e-6 * max(float(np.abs(bounds).max()), 1e-300)
        near = np.flatnonzero(np.all((points >= bounds[0] - margin) & (points <= bounds[1] + margin), axis=1))
        todo = near
        for k in CONTAINS_HITS:
            if todo.size == 0:
                break
            inside, undecided = self._trace_points(points[todo], k)
            result[todo] = inside
            todo = todo[undecided]
        return result

    def _trace_points(self, points: np.ndarray, max_hits: int):
        a = self._accel
        mapped = self._map_points(points)
        inside, undecided = [], []
        for start in range(0, mapped.shape[0], CHUNK):
            m = min(CHUNK, mapped.shape[0] - start)
            p = np.tile(a["pad_point"], (_bucket(m), 1))
            p[:m] = mapped[start:start + m]
            votes = query.containment(a["bvh"], jnp.asarray(p, a["dtype"]), max_hits=max_hits)
            inside.append(np.asarray(votes.inside)[:m])
            undecided.append(np.asarray(votes.undecided)[:m])
        return np.concatenate(inside), np.concatenate(undecided)

    # --- copying and pickling, as trimesh's embree engine ---------------------------
    def __getstate__(self):
        state = self.__dict__.copy()
        state.pop("_cache", None)  # the BVH is rebuilt on demand
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._cache = caching.Cache(id_function=self._mesh_id)

    def __copy__(self, *args):
        return RayMeshIntersector(self.mesh, scale_to_box=self._scale_to_box)

    def __deepcopy__(self, *args):
        return self.__copy__()


# --- making jaxcast trimesh's engine -------------------------------------------------
class _RayModuleView(types.ModuleType):
    """What ``trimesh.base`` sees as ``trimesh.ray`` while jaxcast is installed.

    ``Trimesh.__init__`` picks ``ray.ray_pyembree.RayMeshIntersector`` when
    ``ray.has_embree`` and its ``use_embree`` argument allow, else
    ``ray.ray_triangle.RayMeshIntersector``: both name this engine here. Any other
    name is the real module's.
    """

    def __init__(self, original: types.ModuleType):
        super().__init__(original.__name__)
        self._original = original
        self.has_embree = True
        self.ray_pyembree = self.ray_triangle = types.SimpleNamespace(
            RayMeshIntersector=RayMeshIntersector)

    def __getattr__(self, name: str):
        return getattr(self._original, name)


def is_installed() -> bool:
    """Whether :func:`install` is in effect."""
    import trimesh.base

    return isinstance(trimesh.base.ray, _RayModuleView)


def install() -> None:
    """Make :class:`RayMeshIntersector` the engine of every ``trimesh.Trimesh`` created
    from now on (``mesh.ray``, and so ``mesh.contains`` and the rest of trimesh that
    casts rays). Calling it again does nothing; :func:`uninstall` undoes it."""
    import trimesh.base

    if not is_installed():
        trimesh.base.ray = _RayModuleView(trimesh.base.ray)


def uninstall() -> None:
    """Give trimesh back its own choice of engine for meshes created from now on
    (meshes created meanwhile keep jaxcast's). Does nothing when not installed."""
    import trimesh.base

    if is_installed():
        trimesh.base.ray = trimesh.base.ray._original


@contextlib.contextmanager
def installed() -> Iterator[None]:
    """``with installed(): ...``: :func:`install` inside the block; afterwards, trimesh's
    choice as it was before the block."""
    with installed_within(install, uninstall, is_installed):
        yield


def _closest(bvh, rays):
    hits = query.closest_hit(bvh, rays)
    return hits.t, hits.prim


def _multi(bvh, rays, k: int):
    hits = query.all_hits(bvh, rays, max_hits=k)
    return hits.t, hits.prim


# --- point queries, with trimesh.proximity's signatures ----------------------------
_PROXIMITY: dict = {}


def _proximity_accel(mesh: Any) -> dict:
    """The BVH of ``mesh`` mapped into a unit box (float32 stays accurate wherever the
    mesh lies), kept while the mesh lives and rebuilt when its content hash changes."""
    import weakref

    key = id(mesh)
    stamp = mesh.__hash__()
    entry = _PROXIMITY.get(key)
    if entry is not None and entry["stamp"] == stamp:
        return entry
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    extent = float((hi - lo).max())
    center, scale = (lo + hi) / 2, (1.0 / extent if extent > 0 else 1.0)
    mapped = (vertices - center) * scale
    dtype = float_dtype(mapped)
    entry = dict(stamp=stamp, bvh=BVH.build(Mesh(mapped.astype(dtype), faces)), center=center,
                 scale=scale, dtype=dtype)
    if key not in _PROXIMITY:
        weakref.finalize(mesh, _PROXIMITY.pop, key, None)
    _PROXIMITY[key] = entry
    return entry


def _closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest points on triangles ``a, b, c`` to ``p`` ``(n, 3)``, float64: the plane
    projection where it falls inside, else the nearest of the clamped edges."""
    def dot(x, y):
        return np.einsum("ij,ij->i", x, y)

    best = None
    best_d = np.full(p.shape[0], np.inf)
    for s, e in ((a, b - a), (b, c - b), (c, a - c)):
        ee = dot(e, e)
        t = np.clip(np.divide(dot(p - s, e), ee, out=np.zeros_like(ee), where=ee > 0), 0, 1)
        q = s + t[:, None] * e
        d = dot(q - p, q - p)
        closer = d < best_d
        best = q if best is None else np.where(closer[:, None], q, best)
        best_d = np.where(closer, d, best_d)
    n = np.cross(b - a, c - a)
    nn = dot(n, n)
    ok = nn > 0
    q = p - n * np.divide(dot(p - a, n), nn, out=np.zeros_like(nn), where=ok)[:, None]
    inside = ok.copy()
    for s, e in ((a, b - a), (b, c - b), (c, a - c)):
        inside &= dot(np.cross(e, q - s), n) >= 0
    return np.where(inside[:, None], q, best)


def _query_points(mesh: Any, points: Any, signed: bool):
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError("points must be finite")
    a = _proximity_accel(mesh)
    mapped = (points - a["center"]) * a["scale"]
    n = mapped.shape[0]
    prim = np.zeros(n, np.int64)
    sign = np.ones(n)
    for start in range(0, n, CHUNK):
        m = min(CHUNK, n - start)
        p = np.repeat(mapped[start:start + 1], _bucket(m), axis=0)
        p[:m] = mapped[start:start + m]
        p = jnp.asarray(p, a["dtype"])
        prim[start:start + m] = np.asarray(query.closest_point(a["bvh"], p).prim)[:m]
        if signed:
            sign[start:start + m] = np.where(np.asarray(query.signed_distance(a["bvh"], p))[:m] < 0, -1.0, 1.0)
    tri = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)[prim]]
    closest = _closest_on_triangles(points, tri[:, 0], tri[:, 1], tri[:, 2])
    dist = np.linalg.norm(points - closest, axis=1)
    return closest, dist, prim, sign


def closest_point(mesh: Any, points: Any):
    """``trimesh.proximity.closest_point`` with jaxcast's BVH: ``(closest (n, 3),
    distance (n,), triangle_id (n,))``, float64.

    The nearest triangle is found in float32 (float64 with ``jax_enable_x64``) in the
    mesh mapped to a unit box; the closest point on it and its distance are then
    computed in float64 from the mesh's own vertices. Of triangles at equal distance
    (a point nearest to a shared edge or vertex) one is reported, not necessarily the
    one trimesh reports. Non-finite or misshapen ``points`` raise ``ValueError``.
    """
    closest, dist, prim, _ = _query_points(mesh, points, signed=False)
    return closest, dist, prim


def signed_distance(mesh: Any, points: Any) -> np.ndarray:
    """``trimesh.proximity.signed_distance`` with jaxcast's BVH: ``(n,)`` float64
    distances, positive inside the mesh, negative outside (trimesh's convention, the
    opposite of :func:`jaxcast.signed_distance`). The side is that of the nearest
    feature's angle-weighted pseudonormal (see :func:`jaxcast.signed_distance`); the
    magnitude as in :func:`closest_point`."""
    _, dist, _, sign = _query_points(mesh, points, signed=True)
    return -sign * dist
