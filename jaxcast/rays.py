"""Rays and pinhole cameras, with validation of user input at the API boundary."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._pytree import pytree_dataclass, replace, static_field, unchecked
from .geometry import float_dtype, is_concrete

__all__ = ["Rays", "Camera", "unchecked_rays", "as_points", "EMPTY_TMIN", "EMPTY_TMAX"]

# A ray with nothing to find: ``tmin > tmax`` (an empty interval) misses everything
# without a branch. Used for padding and for rays masked off.
EMPTY_TMIN = 1.0
EMPTY_TMAX = 0.0


def _on_device(x: Any) -> bool:
    """A concrete ``jax.Array``: kept where it lives, with its sharding."""
    return isinstance(x, jax.Array) and is_concrete(x)


def _values(x: Any) -> Any:
    """``x``'s values to check: a NumPy copy where this process can read them all, else
    (an array spread over several processes) the array itself, checked on device."""
    if _on_device(x) and not x.is_fully_addressable:
        return x
    return np.asarray(x)


def _xp(values: Any):
    return np if isinstance(values, np.ndarray) else jnp


@jax.jit
def _count_and_first(bad: jax.Array):
    return jnp.sum(bad, dtype=jnp.int32), jnp.argmax(bad)


def _faults(bad: Any) -> tuple[int, int]:
    """How many entries of the bool vector ``bad`` are set, and the first of them."""
    if isinstance(bad, np.ndarray):
        rows = np.flatnonzero(bad)
        return int(rows.size), int(rows[0]) if rows.size else -1
    count, first = _count_and_first(bad)
    return int(count), int(first)


def as_points(name: str, x: Any) -> Any:
    """``x`` checked as ``(N, 3)`` finite numbers (values only where concrete);
    ``ValueError`` naming ``name`` otherwise. Returns ``x`` (NumPy for non-arrays)."""
    if not isinstance(x, jax.Array):
        x = np.asarray(x)
    if x.ndim != 2 or x.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {tuple(x.shape)}")
    if is_concrete(x):
        if not np.issubdtype(x.dtype, np.number):
            raise ValueError(f"{name} must be numeric, got dtype {x.dtype}")
        values = _values(x)
        count, first = _faults(~_xp(values).isfinite(values).all(axis=1))
        if count:
            raise ValueError(
                f"{name} must be finite: {count} rows hold NaN or inf (first: row {first})"
            )
    return x


def _as_limit(name: str, x: Any, n: int) -> Any:
    if not isinstance(x, jax.Array) or (is_concrete(x) and x.size == 1):
        x = np.asarray(x)  # a scalar limit is broadcast where the rays live
    if x.ndim == 0:
        x = x.reshape(1)
    if x.ndim != 1 or x.shape[0] not in (1, n):
        raise ValueError(f"{name} must be a scalar or have shape ({n},), got {tuple(x.shape)}")
    if is_concrete(x):
        values = _values(x)
        if bool(_xp(values).isnan(values).any()):
            raise ValueError(f"{name} must not be NaN")
    return x


def _along_rays(x: Any, dtype: np.dtype, n: int, origins: Any) -> jax.Array:
    """Limit ``x`` (a host value of size 1 or N, or an array) as an ``(N,)`` array of
    ``dtype``, placed like the rays' ray axis when it is a host value."""
    if isinstance(x, jax.Array):
        return jnp.broadcast_to(x.astype(dtype), (n,))
    values = np.broadcast_to(np.asarray(x, dtype), (n,))
    if not _on_device(origins):
        return jnp.asarray(values)
    sharding = origins.sharding
    if isinstance(sharding, jax.sharding.NamedSharding):
        spec = tuple(sharding.spec)[:1] or (None,)
        along = jax.sharding.NamedSharding(sharding.mesh, jax.sharding.PartitionSpec(*spec))
        # From a callback, so each process supplies only its own devices' entries.
        return jax.make_array_from_callback((n,), along, lambda index: values[index])
    if len(sharding.device_set) == 1:
        return jax.device_put(values, sharding)
    return jnp.asarray(values)


@pytree_dataclass
class Rays:
    """A batch of rays ``origin + t * direction`` for ``t`` in ``[tmin, tmax]``.

    Attributes:
      origins: ``(N, 3)``.
      directions: ``(N, 3)``, any non-zero length (not normalized: ``t`` is measured in
        units of the direction's length, as in trimesh and Embree).
      tmin, tmax: ``(N,)``; scalars are broadcast.

    The constructor raises ``ValueError`` naming the argument for: shapes other than
    ``(N, 3)``, origins and directions of different ``N``, NaN or inf in origins or
    directions, zero-length directions, NaN limits, ``tmin < 0`` and ``tmin > tmax``.
    ``jax.Array`` inputs stay where they are: rays built from arrays sharded over
    devices (or processes) stay sharded, and scalar limits are broadcast with the same
    sharding along the ray axis. Values are checked on a host copy when this process
    holds them all, else on device.
    Inside ``jit`` the values are not visible and only shapes are checked; there a ray
    with a NaN component or a zero direction simply misses (``t = inf, prim = -1``), and
    an empty interval ``tmin > tmax`` misses too.
    """

    origins: jax.Array
    directions: jax.Array
    tmin: jax.Array
    tmax: jax.Array

    def __init__(self, origins: Any, directions: Any, tmin: Any = 0.0, tmax: Any = jnp.inf):
        origins = as_points("origins", origins)
        directions = as_points("directions", directions)
        n = origins.shape[0]
        if directions.shape[0] != n:
            raise ValueError(
                f"origins and directions must have the same N, got {origins.shape[0]} and "
                f"{directions.shape[0]}"
            )
        if is_concrete(directions):
            values = _values(directions)
            count, first = _faults(~_xp(values).any(values != 0, axis=1))
            if count:
                raise ValueError(
                    f"directions must be non-zero: {count} rows are zero vectors (first: row {first})"
                )
        tmin = _as_limit("tmin", tmin, n)
        tmax = _as_limit("tmax", tmax, n)
        if is_concrete(tmin) and is_concrete(tmax):
            lo, hi = _values(tmin), _values(tmax)
            if bool((lo < 0).any()):
                raise ValueError("tmin must be >= 0")
            if isinstance(lo, np.ndarray) != isinstance(hi, np.ndarray):
                # One spread over processes, the other a host value: compare on device.
                host, dev = (lo, hi) if isinstance(lo, np.ndarray) else (hi, lo)
                host = jax.device_put(host, dev.sharding) if host.size == n else host.item()
                lo, hi = (host, dev) if isinstance(lo, np.ndarray) else (dev, host)
            if bool((lo > hi).any()):
                raise ValueError("tmin must be <= tmax for every ray")
        dtype = float_dtype(origins, directions)
        for name, value in (("origins", origins), ("directions", directions)):
            # astype keeps a device array where it is (and how it is sharded).
            value = value.astype(dtype) if isinstance(value, jax.Array) else jnp.asarray(value, dtype)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "tmin", _along_rays(tmin, dtype, n, self.origins))
        object.__setattr__(self, "tmax", _along_rays(tmax, dtype, n, self.origins))

    @property
    def count(self) -> int:
        return int(self.origins.shape[0])

    @property
    def dtype(self) -> np.dtype:
        return self.origins.dtype

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, index: Any) -> "Rays":
        """Select rays (NumPy-style index on the ray axis); no re-validation."""
        return replace(
            self,
            origins=self.origins[index],
            directions=self.directions[index],
            tmin=self.tmin[index],
            tmax=self.tmax[index],
        )

    def at(self, t: jax.Array) -> jax.Array:
        """``(N, 3)`` points ``origins + t * directions``."""
        return self.origins + t[:, None] * self.directions


def _normalize(name: str, v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if not np.isfinite(n) or n == 0:
        raise ValueError(f"{name} must be a finite non-zero vector, got {v.tolist()}")
    return v / n


@pytree_dataclass
class Camera:
    """A pinhole camera.

    Attributes:
      eye: ``(3,)`` position.
      rotation: ``(3, 3)`` camera-to-world rotation; columns are right, up and backward
        (the camera looks along ``-rotation[:, 2]``).
      fov_deg: vertical field of view in degrees, in (0, 180).
      width, height: image size in pixels (static: they fix array shapes).

    ``eye``, ``rotation`` and ``fov_deg`` are pytree leaves, so a camera can be traced,
    vmapped and differentiated (camera pose gradients).
    """

    eye: jax.Array
    rotation: jax.Array
    fov_deg: jax.Array
    width: int = static_field()
    height: int = static_field()

    @classmethod
    def look_at(
        cls,
        eye: Any,
        target: Any,
        up: Any = (0.0, 1.0, 0.0),
        fov_deg: float = 45.0,
        width: int = 640,
        height: int = 480,
    ) -> "Camera":
        """A camera at ``eye`` looking at ``target`` with ``up`` pointing up in the image.

        Raises ``ValueError`` naming the argument for non-finite vectors, ``eye ==
        target``, ``up`` parallel to the view direction, ``fov_deg`` outside (0, 180) and
        image sizes below 1.
        """
        for name, size in (("width", width), ("height", height)):
            if not isinstance(size, (int, np.integer)) or isinstance(size, bool) or size < 1:
                raise ValueError(f"{name} must be a positive integer, got {size!r}")
        fov = float(fov_deg)
        if not (0.0 < fov < 180.0):
            raise ValueError(f"fov_deg must lie in (0, 180), got {fov_deg!r}")
        eye_np = np.asarray(eye, dtype=np.float64).reshape(-1)
        target_np = np.asarray(target, dtype=np.float64).reshape(-1)
        up_np = np.asarray(up, dtype=np.float64).reshape(-1)
        for name, v in (("eye", eye_np), ("target", target_np), ("up", up_np)):
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"{name} must be a finite 3-vector, got {v.tolist()}")
        if np.array_equal(eye_np, target_np):
            raise ValueError("target must differ from eye")
        backward = _normalize("target - eye", eye_np - target_np)
        right = np.cross(up_np, backward)
        if np.linalg.norm(right) <= 1e-12 * max(np.linalg.norm(up_np), 1e-300):
            raise ValueError("up must not be parallel to the view direction (target - eye)")
        right = right / np.linalg.norm(right)
        true_up = np.cross(backward, right)
        rotation = np.stack([right, true_up, backward], axis=1)
        dtype = float_dtype(np.asarray(eye))
        return cls(eye=jnp.asarray(eye_np, dtype), rotation=jnp.asarray(rotation, dtype),
                   fov_deg=jnp.asarray(fov, dtype), width=int(width), height=int(height))

    def rays(self) -> Rays:
        """One unit-length ray per pixel centre, row-major (row 0 is the top of the image).

        ``t`` of a hit is then the distance from the eye.
        """
        dtype = self.eye.dtype
        tan_half = jnp.tan(jnp.deg2rad(self.fov_deg) / 2)
        aspect = self.width / self.height
        px = (jnp.arange(self.width, dtype=dtype) + 0.5) / self.width * 2 - 1
        py = 1 - (jnp.arange(self.height, dtype=dtype) + 0.5) / self.height * 2
        x = jnp.broadcast_to(px[None, :] * tan_half * aspect, (self.height, self.width))
        y = jnp.broadcast_to(py[:, None] * tan_half, (self.height, self.width))
        local = jnp.stack([x, y, -jnp.ones_like(x)], axis=-1).reshape(-1, 3)
        directions = local @ self.rotation.T
        directions = directions / jnp.linalg.norm(directions, axis=-1, keepdims=True)
        origins = jnp.broadcast_to(self.eye, directions.shape)
        return unchecked_rays(origins, directions)


def unchecked_rays(origins: jax.Array, directions: jax.Array, tmin: Any = 0.0,
                   tmax: Any = jnp.inf) -> Rays:
    """:class:`Rays` without validation, for arrays whose values are known good (or
    traced: inside ``jit`` :class:`Rays` checks only shapes anyway).

    Args:
      origins: ``(N, 3)`` float array; its dtype is the rays' dtype.
      directions: ``(N, 3)``, cast to that dtype.
      tmin, tmax: scalars or ``(N,)``, broadcast. ``tmin`` may be negative here (a
        query that must see surfaces through its origin); ``tmin > tmax`` (see
        :data:`EMPTY_TMIN`) is a ray that misses.

    What bad values give is documented in :class:`Rays` (a NaN or zero ray misses).
    """
    n = origins.shape[0]
    dtype = origins.dtype
    return unchecked(Rays, origins=origins, directions=directions.astype(dtype),
                     tmin=jnp.broadcast_to(jnp.asarray(tmin, dtype), (n,)),
                     tmax=jnp.broadcast_to(jnp.asarray(tmax, dtype), (n,)))
