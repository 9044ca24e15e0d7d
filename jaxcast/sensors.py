"""LiDAR sensors and what a scan gives: ranges, range images, point clouds, noise,
dropout and intensities, in pure JAX on top of the ray queries.

Frames follow ROS REP 103: the sensor's x axis points forward, y left, z up. A beam
at elevation ``el`` (from the x-y plane, positive up) and azimuth ``az`` (about z,
0 along x, positive towards y) has the unit direction ``(cos el cos az, cos el sin az,
sin el)`` in the sensor frame; ``rotation`` (sensor to world) and ``position`` place
the sensor in the world.

Everything here is jittable and vmappable: a :class:`Lidar` is a pytree whose pose
and beam directions are leaves, so many poses scan in one call::

    poses = jnp.stack([...])                                    # (P, 3) positions
    scans = jax.vmap(lambda p: jc.scan(bvh, lidar.at(p)))(poses)
    images = jax.vmap(jc.range_image, in_axes=(None, 0))(lidar, scans)   # (P, beams, az)

``max_range`` is the rays' ``tmax``: traversal prunes everything beyond it (boxes,
cells and triangles farther away are never tested), it is not a filter applied
afterwards. ``min_range`` is the rays' ``tmin``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_int
from ._pytree import pytree_dataclass, replace, static_field
from .geometry import float_dtype, is_concrete
from .query.normals import hit_normals
from .query import Hits, closest_hit
from .rays import RIGID_TOLERANCE, Rays, unchecked_rays

__all__ = ["Lidar", "LidarScan", "scan", "range_image", "point_cloud", "intensity"]


def _check_rotation(rotation: Any, dtype) -> jax.Array:
    if rotation is None:
        return jnp.eye(3, dtype=dtype)
    if tuple(np.shape(rotation)) != (3, 3):
        raise ValueError(f"rotation must have shape (3, 3), got {tuple(np.shape(rotation))}")
    if is_concrete(rotation):
        r = np.asarray(rotation, np.float64)
        if not np.all(np.isfinite(r)):
            raise ValueError("rotation must be finite")
        error = float(np.abs(r.T @ r - np.eye(3)).max())
        if error > RIGID_TOLERANCE or np.linalg.det(r) <= 0:
            raise ValueError(f"rotation must be a rotation matrix (orthonormal, det +1; "
                             f"|R^T R - I| = {error:.2g})")
    return jnp.asarray(rotation, dtype)


def _check_position(position: Any) -> Any:
    if tuple(np.shape(position)) != (3,):
        raise ValueError(f"position must be a 3-vector, got shape {tuple(np.shape(position))}")
    if is_concrete(position) and not np.all(np.isfinite(np.asarray(position, np.float64))):
        raise ValueError(f"position must be finite, got {np.asarray(position).tolist()}")
    return position


def _check_ranges(min_range: Any, max_range: Any) -> None:
    for name, x in (("min_range", min_range), ("max_range", max_range)):
        if np.ndim(x) != 0:
            raise ValueError(f"{name} must be a scalar, got shape {np.shape(x)}")
    lo = float(min_range) if is_concrete(min_range) else None
    hi = float(max_range) if is_concrete(max_range) else None
    if lo is not None and not (np.isfinite(lo) and lo >= 0):
        raise ValueError(f"min_range must be finite and >= 0, got {min_range!r}")
    if hi is not None and (np.isnan(hi) or hi <= 0):
        raise ValueError(f"max_range must be > 0 (inf for no limit), got {max_range!r}")
    if lo is not None and hi is not None and lo > hi:
        raise ValueError(f"min_range must be <= max_range, got min_range={lo} > max_range={hi}")


@pytree_dataclass
class Lidar:
    """A LiDAR: a pose, beam directions in the sensor frame, and a range window.

    Attributes:
      position: ``(3,)`` sensor origin in the world.
      rotation: ``(3, 3)`` sensor-to-world rotation (columns: the sensor's x forward, y
        left, z up in world coordinates).
      directions: ``(N, 3)`` unit beam directions in the sensor frame. For a spinning
        sensor, row-major over ``(beams, azimuth_count)``: ray ``b * azimuth_count + k``
        is beam (elevation) ``b`` at azimuth ``k``.
      min_range, max_range: ``()``; returns nearer than ``min_range`` or farther than
        ``max_range`` are not reported (the rays' ``tmin`` / ``tmax``).
      beams, azimuth_count: static layout of the range image (``(beams,
        azimuth_count)``); for a table of directions, ``(1, N)``.

    Build with :meth:`spinning` or :meth:`from_directions`; move with :meth:`at`.
    """

    position: jax.Array  # (3,)
    rotation: jax.Array  # (3, 3)
    directions: jax.Array  # (N, 3)
    min_range: jax.Array  # ()
    max_range: jax.Array  # ()
    beams: int = static_field()
    azimuth_count: int = static_field()

    @classmethod
    def spinning(cls, position: Any, elevations_deg: Any, azimuth_count: int,
                 max_range: Any = np.inf, min_range: Any = 0.0, rotation: Any = None) -> "Lidar":
        """A spinning multi-beam LiDAR (Velodyne, Ouster style).

        Args:
          position: ``(3,)`` sensor origin in the world.
          elevations_deg: ``(B,)`` beam elevations in degrees, in [-90, 90] (from the
            sensor's x-y plane, positive up).
          azimuth_count: azimuth steps per revolution, >= 1: azimuth ``k`` is ``360 k /
            azimuth_count`` degrees about z, starting at x, counterclockwise seen from
            above (towards y).
          max_range: the far end of the range window (``0 <= min_range <= max_range``).
          min_range: its near end.
          rotation: ``(3, 3)`` sensor-to-world rotation; identity by default.

        ``lidar.rays()`` then has ``B * azimuth_count`` rays. ``ValueError`` naming the
        argument for elevations outside [-90, 90] (or not finite, or none), an
        ``azimuth_count`` that is not a positive integer, ``min_range > max_range``, a
        negative ``min_range``, a non-finite ``position`` or a ``rotation`` that is not
        a rotation. ``position`` and ``rotation`` may be traced.
        """
        check_int("azimuth_count", azimuth_count)
        if not is_concrete(elevations_deg):
            raise ValueError("elevations_deg must be concrete (it fixes the beam layout)")
        el = np.asarray(elevations_deg, np.float64).reshape(-1) if np.ndim(elevations_deg) <= 1 else None
        if el is None or el.size == 0:
            raise ValueError(f"elevations_deg must be a non-empty 1-D list of angles, got shape "
                             f"{np.shape(elevations_deg)}")
        if not np.all(np.isfinite(el)) or np.any(np.abs(el) > 90):
            bad = el[~(np.abs(el) <= 90)]
            raise ValueError(f"elevations_deg must lie in [-90, 90], got {bad.tolist()}")
        position = _check_position(position)
        _check_ranges(min_range, max_range)
        dtype = float_dtype(position if hasattr(position, "dtype") else np.asarray(position))
        el_rad = np.deg2rad(el)[:, None]
        az = 2 * np.pi * np.arange(int(azimuth_count)) / int(azimuth_count)
        # Exact at the poles and on the axes: sin(+-90 deg) = +-1 with cos = 0.
        cos_el = np.where(np.abs(el) == 90, 0.0, np.cos(el_rad[:, 0]))[:, None]
        sin_el = np.where(np.abs(el) == 90, np.sign(el), np.sin(el_rad[:, 0]))[:, None]
        dirs = np.stack(np.broadcast_arrays(cos_el * np.cos(az), cos_el * np.sin(az), sin_el), -1)
        return cls(position=jnp.asarray(position, dtype), rotation=_check_rotation(rotation, dtype),
                   directions=jnp.asarray(dirs.reshape(-1, 3), dtype),
                   min_range=jnp.asarray(min_range, dtype), max_range=jnp.asarray(max_range, dtype),
                   beams=int(el.size), azimuth_count=int(azimuth_count))

    @classmethod
    def from_directions(cls, position: Any, directions: Any, max_range: Any = np.inf,
                        min_range: Any = 0.0, rotation: Any = None) -> "Lidar":
        """A LiDAR with an explicit table of beam directions ``(N, 3)`` in the sensor frame
        (non-repetitive or irregular patterns, e.g. Livox rosettes); any non-zero length,
        normalized here so ranges are distances. The range image is ``(1, N)``.

        ``ValueError`` naming the argument for directions that are not ``(N, 3)``,
        finite and non-zero, and as in :meth:`spinning` for the rest.
        """
        position = _check_position(position)
        _check_ranges(min_range, max_range)
        if np.ndim(directions) != 2 or np.shape(directions)[1] != 3 or np.shape(directions)[0] == 0:
            raise ValueError(f"directions must have shape (N, 3) with N >= 1, got {np.shape(directions)}")
        if is_concrete(directions):
            d = np.asarray(directions, np.float64)
            if not np.all(np.isfinite(d)) or np.any(np.all(d == 0, axis=1)):
                raise ValueError("directions must be finite and non-zero")
        dtype = float_dtype(position if hasattr(position, "dtype") else np.asarray(position))
        d = jnp.asarray(directions, dtype)
        d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
        return cls(position=jnp.asarray(position, dtype), rotation=_check_rotation(rotation, dtype),
                   directions=d, min_range=jnp.asarray(min_range, dtype),
                   max_range=jnp.asarray(max_range, dtype), beams=1, azimuth_count=int(d.shape[0]))

    @property
    def count(self) -> int:
        """Rays per scan, ``beams * azimuth_count``."""
        return int(self.directions.shape[0])

    def at(self, position: Any, rotation: Any = None) -> "Lidar":
        """The same sensor at another pose (``rotation`` kept when ``None``); traceable,
        for ``vmap`` over poses. Values are not checked (they may be traced)."""
        dtype = self.position.dtype
        changes = dict(position=jnp.asarray(position, dtype))
        if rotation is not None:
            changes["rotation"] = jnp.asarray(rotation, dtype)
        return replace(self, **changes)

    def world_directions(self) -> jax.Array:
        """``(N, 3)`` unit beam directions in the world frame."""
        return self.directions @ self.rotation.T

    def rays(self) -> Rays:
        """The beams as :class:`jaxcast.Rays`: unit directions from ``position``, ``tmin =
        min_range``, ``tmax = max_range``, so ``t`` of a hit is its range."""
        d = self.world_directions()
        return unchecked_rays(jnp.broadcast_to(self.position, d.shape), d, self.min_range,
                              self.max_range)


class LidarScan(NamedTuple):
    """One scan, ``(N,)`` per beam in the order of :attr:`Lidar.directions`.

    Attributes:
      range: measured range (noise included); ``inf`` where there is no return (nothing
        in the range window, or dropped out).
      intensity: returned intensity (see :func:`intensity`); 0 without a return.
      hits: the noise-free closest hits of the beams (``hits.geom``, ``hits.prim``
        say which mesh and face each beam hit; a dropped-out beam still has its hit).
    """

    range: jax.Array
    intensity: jax.Array
    hits: Hits

    @property
    def returned(self) -> jax.Array:
        """``(N,)`` bool: the beam has a return."""
        return jnp.isfinite(self.range)


def intensity(accel: Any, lidar: Lidar, hits: Hits, albedo: Any = 1.0) -> jax.Array:
    """``(N,)`` Lambertian return intensity ``albedo * |cos(incidence)| / range**2``.

    ``incidence`` is the angle between the beam and the hit face's geometric normal
    (:func:`jaxcast.hit_normals`), ``range`` the hit distance (clamped below at
    ``1e-6`` scene units). ``albedo``: a scalar, or ``(G,)`` one reflectance per mesh
    of the list the accelerator was built from (indexed by ``hits.geom``). 0 where a
    beam missed. Units are relative: multiply by the sensor's gain for counts.
    """
    n = hit_normals(accel, hits)
    d = lidar.world_directions().astype(n.dtype)
    cos = jnp.abs(jnp.sum(n * d, axis=-1))
    albedo = jnp.asarray(albedo, n.dtype)
    a = albedo[jnp.maximum(hits.geom, 0)] if albedo.ndim == 1 else albedo
    hit = hits.prim >= 0
    r = jnp.maximum(jnp.where(hit, hits.t, 1), 1e-6)
    return jnp.where(hit, a * cos / (r * r), 0)


def _check_probability(name: str, x: Any) -> None:
    if is_concrete(x):
        value = float(x)
        if not (0.0 <= value <= 1.0):
            raise ValueError(f"{name} must lie in [0, 1], got {x!r}")


def scan(accel: Any, lidar: Lidar, key: Any = None, *, range_noise: Any = 0.0,
         dropout: Any = 0.0, albedo: Any = 1.0) -> LidarScan:
    """Scan ``accel`` with ``lidar``: closest hits within ``[min_range, max_range]`` (the
    traversal itself stops at ``max_range``), then noise, dropout and intensities.

    Args:
      accel: an accelerator (``jc.BVH.build(meshes)`` for a scene of several meshes).
      lidar: a :class:`Lidar`.
      key: a ``jax.random`` key; needed when ``range_noise`` or ``dropout`` is set.
      range_noise: standard deviation of zero-mean Gaussian noise added to each range
        (scene units). Ranges are clamped at 0; noise may carry a return a little past
        ``max_range``, as on a real sensor.
      dropout: probability that a return is lost (independent per beam).
      albedo: reflectance for :func:`intensity`, a scalar or one per mesh.

    Returns:
      :class:`LidarScan`. Jittable and vmappable (e.g. over ``lidar.at(pose)`` or keys);
      the noise-free range is differentiable like :func:`jaxcast.closest_hit`.
      ``ValueError`` for a missing ``key``, a negative ``range_noise`` or a ``dropout``
      outside [0, 1] (when concrete).
    """
    if not isinstance(lidar, Lidar):
        raise ValueError(f"lidar must be a jaxcast.Lidar, got {type(lidar).__name__}")
    if is_concrete(range_noise) and not float(range_noise) >= 0:
        raise ValueError(f"range_noise must be >= 0, got {range_noise!r}")
    _check_probability("dropout", dropout)
    noisy = not (is_concrete(range_noise) and float(range_noise) == 0)
    drops = not (is_concrete(dropout) and float(dropout) == 0)
    if (noisy or drops) and key is None:
        raise ValueError("key must be a jax.random key when range_noise or dropout is set")
    hits = closest_hit(accel, lidar.rays())
    hit = hits.prim >= 0
    value = hits.t
    if noisy or drops:
        k_noise, k_drop = jax.random.split(key)
    if noisy:
        noise = jax.random.normal(k_noise, value.shape, value.dtype) * jnp.asarray(range_noise, value.dtype)
        value = jnp.maximum(jnp.where(hit, value, 0) + noise, 0)
    if drops:
        hit = hit & ~jax.random.bernoulli(k_drop, jnp.asarray(dropout, value.dtype), hit.shape)
    power = intensity(accel, lidar, hits, albedo)
    return LidarScan(range=jnp.where(hit, value, jnp.inf), intensity=jnp.where(hit, power, 0),
                     hits=hits)


def range_image(lidar: Lidar, result: LidarScan) -> jax.Array:
    """``(beams, azimuth_count)`` ranges (``inf``: no return); row ``b`` is elevation
    ``b`` as given to :meth:`Lidar.spinning`, column ``k`` azimuth ``k``."""
    return result.range.reshape(result.range.shape[:-1] + (lidar.beams, lidar.azimuth_count))


def point_cloud(lidar: Lidar, result: LidarScan, frame: str = "sensor") -> tuple[jax.Array, jax.Array]:
    """``(points (N, 3), returned (N,))``: each beam's return ``range * direction`` in
    the ``"sensor"`` frame (REP 103) or the ``"world"`` frame. Rows without a return
    hold 0 (fixed shapes under ``jit``); keep ``points[returned]`` on the host."""
    if frame not in ("sensor", "world"):
        raise ValueError(f"frame must be 'sensor' or 'world', got {frame!r}")
    ok = jnp.isfinite(result.range)
    r = jnp.where(ok, result.range, 0)[..., None]
    if frame == "sensor":
        points = r * lidar.directions
    else:
        points = lidar.position + r * lidar.world_directions()
    return jnp.where(ok[..., None], points, 0), ok
