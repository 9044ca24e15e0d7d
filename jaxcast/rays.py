"""Rays and pinhole cameras, with validation of user input at the API boundary."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._pytree import pytree_dataclass, replace, static_field, unchecked
from ._checks import check_int
from .geometry import float_dtype, is_concrete, normalized

__all__ = ["Rays", "Camera", "unchecked_rays", "as_points", "flat_points", "flat_rays", "unflatten",
           "EMPTY_TMIN", "EMPTY_TMAX", "RIGID_TOLERANCE"]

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


#: Offending entries an error message lists.
SHOWN_FAULTS = 5


@jax.jit
def _count_and_first(bad: jax.Array):
    return jnp.sum(bad, dtype=jnp.int32), jnp.nonzero(bad, size=SHOWN_FAULTS, fill_value=-1)[0]


def _faults(bad: Any) -> tuple[int, list[int]]:
    """How many entries of the bool array ``bad`` are set, and the flat indices of the
    first :data:`SHOWN_FAULTS` of them."""
    if not isinstance(bad, jax.Array):  # NumPy (a 0-d comparison gives a NumPy scalar)
        bad = np.asarray(bad)
    if isinstance(bad, np.ndarray):
        rows = np.flatnonzero(bad)
        return int(rows.size), [int(i) for i in rows[:SHOWN_FAULTS]]
    count, first = _count_and_first(bad.reshape(-1))
    return int(count), [int(i) for i in np.asarray(first) if i >= 0]


def _which(count: int, first: list[int], shape: tuple) -> str:
    """``"3 rays (first: 0, 5, 9)"``-style: where the faults are, as indices into the
    batch ``shape`` (tuples when it has several axes)."""
    if len(shape) <= 1:
        where = ", ".join(str(i) for i in first)
    else:
        where = ", ".join(str(tuple(int(j) for j in np.unravel_index(i, shape))) for i in first)
    more = ", ..." if count > len(first) else ""
    return f"(first: {where}{more})"


def as_points(name: str, x: Any) -> Any:
    """``x`` checked as ``(..., 3)`` finite numbers (values only where concrete);
    ``ValueError`` naming ``name`` otherwise. Returns ``x`` (NumPy for non-arrays), its
    shape kept (see :func:`flat_points`)."""
    if not isinstance(x, jax.Array):
        x = np.asarray(x)
    if x.ndim < 1 or x.shape[-1] != 3:
        hint = ("; for Open3D-style rays [ox oy oz dx dy dz] use jc.Rays.from_open3d(rays)"
                if x.ndim >= 1 and x.shape[-1] == 6 else "")
        raise ValueError(f"{name} must have shape (N, 3) or (..., 3), got {tuple(x.shape)}{hint}")
    if is_concrete(x):
        if not np.issubdtype(x.dtype, np.number):
            raise ValueError(f"{name} must be numeric, got dtype {x.dtype}")
        values = _values(x)
        # One sum first: finite only where every value is (an overflow, or a fault,
        # goes on to the row-by-row check).
        if isinstance(values, np.ndarray):
            with np.errstate(over="ignore", invalid="ignore"):
                if np.isfinite(np.sum(values)):
                    return x
        count, first = _faults(~_xp(values).isfinite(values).all(axis=-1))
        if count:
            raise ValueError(f"{name} must be finite: {count} rows hold NaN or inf "
                             f"{_which(count, first, x.shape[:-1])}")
    return x


def flat_points(name: str, x: Any) -> tuple[Any, tuple]:
    """``x`` checked by :func:`as_points` and flattened to ``(N, 3)``, with its batch
    shape ``(...)`` (give results their shape back with :func:`unflatten`)."""
    x = as_points(name, x)
    shape = tuple(x.shape[:-1])
    return (x if x.ndim == 2 else x.reshape(-1, 3)), shape


def flat_rays(rays: "Rays") -> tuple["Rays", tuple]:
    """``rays`` flattened to ``(N,)`` rays, with their batch shape ``(...)``."""
    shape = rays.shape
    return (rays if len(shape) == 1 else rays.reshape(-1)), shape


def unflatten(tree: Any, shape: tuple) -> Any:
    """Every leaf of ``tree`` (leading axis ``N``, from a flattened batch) reshaped to
    ``shape + leaf.shape[1:]``; a one-axis batch is returned as it is."""
    if len(shape) == 1:
        return tree
    return jax.tree_util.tree_map(lambda a: a.reshape(tuple(shape) + a.shape[1:]), tree)


def _as_limit(name: str, x: Any, shape: tuple) -> Any:
    if not isinstance(x, jax.Array) or (is_concrete(x) and x.size == 1):
        x = np.asarray(x)  # a scalar limit is broadcast where the rays live
    try:
        fits = np.broadcast_shapes(tuple(x.shape), shape) == shape
    except ValueError:
        fits = False
    if not fits:
        raise ValueError(f"{name} must be a scalar or have shape {shape} (or one that "
                         f"broadcasts to it), got {tuple(x.shape)}")
    if is_concrete(x):
        values = _values(x)
        if bool(_xp(values).isnan(values).any()):
            raise ValueError(f"{name} must not be NaN")
    return x


def _along_rays(x: Any, dtype: np.dtype, shape: tuple, origins: Any) -> jax.Array:
    """Limit ``x`` (a host value that broadcasts to the batch ``shape``, or an array) as
    a ``shape`` array of ``dtype``, placed like the rays' batch axes when it is a host
    value."""
    if isinstance(x, jax.Array):
        return jnp.broadcast_to(x.astype(dtype), shape)
    values = np.broadcast_to(np.asarray(x, dtype), shape)
    if not _on_device(origins):
        return jnp.asarray(values)
    sharding = origins.sharding
    if isinstance(sharding, jax.sharding.NamedSharding):
        spec = tuple(sharding.spec)[:len(shape)] or (None,)
        along = jax.sharding.NamedSharding(sharding.mesh, jax.sharding.PartitionSpec(*spec))
        # From a callback, so each process supplies only its own devices' entries.
        return jax.make_array_from_callback(shape, along, lambda index: values[index])
    if len(sharding.device_set) == 1:
        return jax.device_put(values, sharding)
    return jnp.asarray(values)


@pytree_dataclass
class Rays:
    """A batch of rays ``origin + t * direction`` for ``t`` in ``[tmin, tmax]``.

    Attributes:
      origins: ``(N, 3)``, or any batch shape ``(..., 3)`` (an image's ``(H, W, 3)``).
      directions: the same shape, any non-zero length (not normalized: ``t`` is measured
        in units of the direction's length, as in trimesh, Embree and Open3D).
      tmin, tmax: ``(N,)`` (the batch shape ``(...)``); scalars are broadcast.

    Every query takes any batch shape: results come back shaped ``(...)`` (or
    ``(..., k)``, ``(..., 3)``) like the rays. Inside, the batch is flattened (see
    :meth:`reshape`), so an ``(H, W)`` batch costs what ``H * W`` rays cost.
    Open3D's ``(..., 6)`` rows ``[ox oy oz dx dy dz]`` become rays with
    :meth:`from_open3d`.

    The constructor raises ``ValueError`` naming the argument for: shapes other than
    ``(..., 3)``, origins and directions of different batch shapes, NaN or inf in
    origins or directions, zero-length directions, NaN limits, ``tmin < 0`` and
    ``tmin > tmax`` (the messages name the first few offending rays).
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
        shape = tuple(origins.shape[:-1])
        if tuple(directions.shape[:-1]) != shape:
            raise ValueError(
                f"origins and directions must have the same N (batch shape), got {shape} and "
                f"{tuple(directions.shape[:-1])}"
            )
        if is_concrete(directions):
            values = _values(directions)
            count, first = _faults(~_xp(values).any(values != 0, axis=-1))
            if count:
                raise ValueError(f"directions must be non-zero: {count} rows are zero vectors "
                                 f"{_which(count, first, shape)}")
        tmin = _as_limit("tmin", tmin, shape)
        tmax = _as_limit("tmax", tmax, shape)
        if is_concrete(tmin) and is_concrete(tmax):
            lo, hi = _values(tmin), _values(tmax)
            count, first = _faults(lo < 0)
            if count:
                raise ValueError(f"tmin must be >= 0: {count} entries are negative "
                                 f"{_which(count, first, lo.shape)}")
            if isinstance(lo, np.ndarray) != isinstance(hi, np.ndarray):
                # One spread over processes, the other a host value: compare on device.
                host, dev = (lo, hi) if isinstance(lo, np.ndarray) else (hi, lo)
                host = jax.device_put(host, dev.sharding) if host.shape == dev.shape else host.item()
                lo, hi = (host, dev) if isinstance(lo, np.ndarray) else (dev, host)
            bad = lo > hi
            count, first = _faults(bad)
            if count:
                raise ValueError(f"tmin must be <= tmax for every ray: {count} rays have tmin > "
                                 f"tmax {_which(count, first, tuple(bad.shape))}")
        dtype = float_dtype(origins, directions)
        for name, value in (("origins", origins), ("directions", directions)):
            # astype keeps a device array where it is (and how it is sharded).
            value = value.astype(dtype) if isinstance(value, jax.Array) else jnp.asarray(value, dtype)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "tmin", _along_rays(tmin, dtype, shape, self.origins))
        object.__setattr__(self, "tmax", _along_rays(tmax, dtype, shape, self.origins))

    @classmethod
    def from_open3d(cls, rays: Any, tmin: Any = 0.0, tmax: Any = jnp.inf) -> "Rays":
        """Rays from Open3D's ``(..., 6)`` rows ``[ox, oy, oz, dx, dy, dz]`` (NumPy, JAX,
        or an ``open3d.core.Tensor``, as ``RaycastingScene.create_rays_pinhole`` makes),
        validated like the constructor; the batch shape ``(...)`` is kept. ``t`` keeps
        Open3D's unit: the length of each direction."""
        if type(rays).__module__.startswith("open3d"):
            rays = rays.cpu().numpy() if hasattr(rays, "cpu") else rays.numpy()
        if not isinstance(rays, jax.Array):
            rays = np.asarray(rays)
        if rays.ndim < 1 or rays.shape[-1] != 6:
            raise ValueError(f"rays must have shape (..., 6) (rows ox oy oz dx dy dz), got "
                             f"{tuple(rays.shape)}")
        return cls(rays[..., :3], rays[..., 3:], tmin, tmax)

    @property
    def shape(self) -> tuple:
        """The batch shape ``(...)``: ``(N,)`` for a plain batch."""
        return tuple(self.origins.shape[:-1])

    @property
    def count(self) -> int:
        """How many rays: the product of :attr:`shape` (``len(rays)`` too)."""
        return int(np.prod(self.shape, dtype=np.int64))

    @property
    def dtype(self) -> np.dtype:
        return self.origins.dtype

    def __len__(self) -> int:
        return self.count

    def reshape(self, *shape: Any) -> "Rays":
        """The same rays with batch shape ``shape`` (NumPy's rules, ``-1`` allowed);
        ``rays.reshape(-1)`` is the flat batch. No re-validation."""
        shape = tuple(shape[0]) if len(shape) == 1 and isinstance(shape[0], (tuple, list)) else shape
        return replace(self, origins=self.origins.reshape(shape + (3,)),
                       directions=self.directions.reshape(shape + (3,)),
                       tmin=self.tmin.reshape(shape), tmax=self.tmax.reshape(shape))

    def __getitem__(self, index: Any) -> "Rays":
        """Select rays (NumPy-style index on the batch axes); no re-validation."""
        return replace(
            self,
            origins=self.origins[index],
            directions=self.directions[index],
            tmin=self.tmin[index],
            tmax=self.tmax[index],
        )

    def at(self, t: jax.Array) -> jax.Array:
        """``(..., 3)`` points ``origins + t * directions`` for ``t`` of the batch shape."""
        return self.origins + t[..., None] * self.directions


def _concrete_matrix(name: str, x: Any, shape: tuple) -> Any:
    """``x`` shape-checked as ``shape``; returns its float64 values when concrete, else
    ``None`` (traced: nothing more can be checked)."""
    if tuple(np.shape(x)) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(np.shape(x))}")
    if not is_concrete(x):
        return None
    try:
        values = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numeric") from None
    if not np.all(np.isfinite(values)):
        raise ValueError(f"{name} must be finite, got {values.tolist()}")
    return values


def _check_intrinsics(K: Any) -> None:
    k = _concrete_matrix("K", K, (3, 3))
    if k is None:
        return
    if k[0, 0] == 0 or k[1, 1] == 0:
        raise ValueError(f"K must have non-zero focal lengths K[0, 0] and K[1, 1], got {k.tolist()}")
    if k[1, 0] != 0 or k[2, 0] != 0 or k[2, 1] != 0 or k[2, 2] != 1:
        raise ValueError(f"K must be upper triangular with last row (0, 0, 1), got {k.tolist()}")


#: Largest ``|R^T R - I|`` entry accepted for the rotation of a rigid transform.
RIGID_TOLERANCE = 1e-4


def _check_extrinsic(extrinsic: Any) -> None:
    e = _concrete_matrix("extrinsic", extrinsic, (4, 4))
    if e is None:
        return
    r = e[:3, :3]
    error = float(np.abs(r.T @ r - np.eye(3)).max())
    if not np.array_equal(e[3], [0.0, 0.0, 0.0, 1.0]) or error > RIGID_TOLERANCE or np.linalg.det(r) <= 0:
        raise ValueError(
            "extrinsic must be a rigid transform [[R, t], [0, 0, 0, 1]] with R a rotation "
            f"(orthonormal, det +1; |R^T R - I| = {error:.2g}), got {e.tolist()}")


@pytree_dataclass
class Camera:
    """A pinhole camera, in the OpenCV / Open3D convention.

    Attributes:
      eye: ``(3,)`` centre of projection in world coordinates.
      rotation: ``(3, 3)`` camera-to-world rotation. Its columns are the camera's axes
        in world coordinates: x (right in the image), y (down in the image), z (forward:
        the viewing direction).
      K: ``(3, 3)`` intrinsics ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in pixels.
        Pixel (row ``i``, column ``j``) covers ``[j, j+1] x [i, i+1]``; its ray passes
        through its centre ``(j + 0.5, i + 0.5)``, i.e. along ``K^-1 (j + 0.5, i + 0.5,
        1)`` in camera coordinates (the convention of Open3D's
        ``RaycastingScene.create_rays_pinhole``).
      width, height: image size in pixels (static: they fix array shapes).

    ``eye``, ``rotation`` and ``K`` are pytree leaves, so a camera can be traced,
    vmapped and differentiated (pose and intrinsics gradients). Build one with
    :meth:`look_at` or :meth:`from_intrinsics` (which validate); the plain constructor
    takes the fields as they are.
    """

    eye: jax.Array  # (3,)
    rotation: jax.Array  # (3, 3)
    K: jax.Array  # (3, 3)
    width: int = static_field()
    height: int = static_field()

    @classmethod
    def look_at(
        cls,
        eye: Any,
        target: Any,
        up: Any = (0.0, 1.0, 0.0),
        fov_deg: Any = 45.0,
        width: int = 640,
        height: int = 480,
    ) -> "Camera":
        """A camera at ``eye`` looking at ``target`` with ``up`` pointing up in the image.

        ``fov_deg`` is the vertical field of view: ``fx = fy = (height / 2) /
        tan(fov / 2)``, principal point at the image centre (square pixels).

        Traceable: ``eye``, ``target``, ``up`` and ``fov_deg`` may be traced (``jit``,
        ``vmap``, ``grad``). Concrete values are validated (``ValueError`` naming the
        argument): non-finite vectors, ``eye == target``, ``up`` parallel to the view
        direction, ``fov_deg`` outside (0, 180), image sizes below 1. Traced values are
        not: there ``eye == target`` or a parallel ``up`` give NaN rays, which miss.
        """
        width, height = check_int("width", width), check_int("height", height)
        if is_concrete(fov_deg):
            try:
                fov = float(fov_deg)
            except (TypeError, ValueError):
                raise ValueError(f"fov_deg must be a number, got {fov_deg!r}") from None
            if not (0.0 < fov < 180.0):
                raise ValueError(f"fov_deg must lie in (0, 180), got {fov_deg!r}")
        values = {}
        for name, v in (("eye", eye), ("target", target), ("up", up)):
            if tuple(np.shape(v)) != (3,):
                raise ValueError(f"{name} must be a 3-vector, got shape {tuple(np.shape(v))}")
            if is_concrete(v):
                a = np.asarray(v, dtype=np.float64)
                if not np.all(np.isfinite(a)):
                    raise ValueError(f"{name} must be a finite 3-vector, got {a.tolist()}")
                values[name] = a
        if "eye" in values and "target" in values:
            if np.array_equal(values["eye"], values["target"]):
                raise ValueError("target must differ from eye")
            if "up" in values:
                back = values["eye"] - values["target"]
                back = back / np.linalg.norm(back)
                cross = np.cross(values["up"], back)
                if np.linalg.norm(cross) <= 1e-12 * max(np.linalg.norm(values["up"]), 1e-300):
                    raise ValueError("up must not be parallel to the view direction (target - eye)")
        dtype = float_dtype(eye if hasattr(eye, "dtype") else np.asarray(eye))
        eye = jnp.asarray(eye, dtype)
        target = jnp.asarray(target, dtype)
        up = jnp.asarray(up, dtype)
        backward = normalized(eye - target)
        right = normalized(jnp.cross(up, backward))
        true_up = jnp.cross(backward, right)
        rotation = jnp.stack([right, -true_up, -backward], axis=1)
        focal = (height / 2) / jnp.tan(jnp.deg2rad(jnp.asarray(fov_deg, dtype)) / 2)
        zero, one = jnp.zeros((), dtype), jnp.ones((), dtype)
        K = jnp.stack([jnp.stack([focal, zero, jnp.asarray(width / 2, dtype)]),
                       jnp.stack([zero, focal, jnp.asarray(height / 2, dtype)]),
                       jnp.stack([zero, zero, one])])
        return cls(eye=eye, rotation=rotation, K=K, width=width, height=height)

    @classmethod
    def from_intrinsics(cls, K: Any, extrinsic: Any, width: int, height: int) -> "Camera":
        """A camera from a calibration, as Open3D's ``create_rays_pinhole(K, extrinsic,
        width, height)``: the same rays (origins, and directions up to length; here unit
        length), row-major.

        Args:
          K: ``(3, 3)`` intrinsics ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (pixels).
          extrinsic: ``(4, 4)`` world-to-camera rigid transform ``[[R, t], [0, 0, 0,
            1]]``; camera axes x right, y down, z forward (OpenCV / Open3D). The camera
            sits at ``-R^T t``.
          width: image width in pixels.
          height: image height in pixels.

        Differentiable with respect to ``K`` and ``extrinsic`` (both may be traced).
        Concrete input is validated (``ValueError`` naming the argument): ``K`` not
        3x3, non-finite, with a zero focal length or not upper triangular with last row
        (0, 0, 1); ``extrinsic`` not 4x4, non-finite or not rigid (``R^T R = I`` within
        :data:`RIGID_TOLERANCE`, ``det R = +1``, last row (0, 0, 0, 1)); sizes below 1.
        """
        width, height = check_int("width", width), check_int("height", height)
        _check_intrinsics(K)
        _check_extrinsic(extrinsic)
        dtype = float_dtype(*(x if hasattr(x, "dtype") else np.asarray(x) for x in (K, extrinsic)))
        K = jnp.asarray(K, dtype)
        extrinsic = jnp.asarray(extrinsic, dtype)
        r, t = extrinsic[:3, :3], extrinsic[:3, 3]
        return cls(eye=-(r.T @ t), rotation=r.T, K=K, width=width, height=height)

    @property
    def extrinsic(self) -> jax.Array:
        """``(4, 4)`` world-to-camera transform (the inverse of the camera pose)."""
        r = self.rotation.T
        top = jnp.concatenate([r, -(r @ self.eye)[:, None]], axis=1)
        return jnp.concatenate([top, jnp.asarray([[0, 0, 0, 1]], top.dtype)])

    @property
    def fov_deg(self) -> jax.Array:
        """Vertical field of view in degrees, ``2 atan((height / 2) / fy)`` (for a
        principal point at the image centre)."""
        return jnp.rad2deg(2 * jnp.arctan((self.height / 2) / jnp.abs(self.K[1, 1])))

    def pixel_grid(self, dtype: Any = None) -> tuple[jax.Array, jax.Array]:
        """Camera-space ``x`` ``(H, W)`` and ``y`` ``(H,)`` of the pixel centres' rays
        on the plane ``z = 1`` (``y`` grows downwards, row 0 is the top of the image)."""
        dtype = dtype or self.eye.dtype
        k = self.K.astype(dtype)
        u = jnp.arange(self.width, dtype=dtype) + 0.5
        v = jnp.arange(self.height, dtype=dtype) + 0.5
        y = (v - k[1, 2]) / k[1, 1]
        x = (u[None, :] - k[0, 2] - k[0, 1] * y[:, None]) / k[0, 0]
        return x, y

    def project(self, points: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Image coordinates of world ``points`` ``(..., 3)``: ``(xy (..., 2), z (...))``.

        ``xy`` is ``(column, row)`` in pixels on the convention of :attr:`K` (pixel
        ``(i, j)`` covers ``[j, j+1] x [i, i+1]``), ``z`` the depth along the optical
        axis (negative behind the camera, where ``xy`` is meaningless). Differentiable
        in the points and the camera; the inverse of :meth:`rays_at` for points in front.
        """
        dtype = jnp.result_type(points, self.eye)
        local = (points.astype(dtype) - self.eye.astype(dtype)) @ self.rotation.astype(dtype)
        k = self.K.astype(dtype)
        z = local[..., 2]
        safe = jnp.where(z != 0, z, 1)
        x, y = local[..., 0] / safe, local[..., 1] / safe
        column = k[0, 0] * x + k[0, 1] * y + k[0, 2]
        row = k[1, 1] * y + k[1, 2]
        return jnp.stack([column, row], axis=-1), z

    def rays_at(self, xy: jax.Array) -> Rays:
        """Unit-length rays from the eye through image points ``xy`` ``(N, 2)`` or
        ``(..., 2)`` (``(column, row)`` in pixels: ``(j + 0.5, i + 0.5)`` is pixel
        ``(i, j)``'s centre); the rays' batch shape is ``xy``'s ``(...)``.

        Differentiable in ``xy`` and the camera. ``t`` of a hit is the distance from the eye.
        """
        dtype = jnp.result_type(xy, self.eye)
        k = self.K.astype(dtype)
        y = (xy[..., 1].astype(dtype) - k[1, 2]) / k[1, 1]
        x = (xy[..., 0].astype(dtype) - k[0, 2] - k[0, 1] * y) / k[0, 0]
        local = jnp.stack([x, y, jnp.ones_like(x)], axis=-1)
        directions = local @ self.rotation.astype(dtype).T
        directions = directions / jnp.linalg.norm(directions, axis=-1, keepdims=True)
        origins = jnp.broadcast_to(self.eye.astype(dtype), directions.shape)
        return unchecked_rays(origins, directions)

    def rays(self, flat: bool = True) -> Rays:
        """One unit-length ray per pixel centre, row-major (row 0 is the top of the image):
        ``(H * W,)`` rays, or with ``flat=False`` an ``(H, W)`` batch, so every query's
        results come back as images.

        ``t`` of a hit is then the distance from the eye.
        """
        dtype = self.eye.dtype
        column, row = jnp.meshgrid(jnp.arange(self.width, dtype=dtype) + 0.5,
                                   jnp.arange(self.height, dtype=dtype) + 0.5)
        xy = jnp.stack([column, row], axis=-1)
        return self.rays_at(xy.reshape(-1, 2) if flat else xy)


def unchecked_rays(origins: jax.Array, directions: jax.Array, tmin: Any = 0.0,
                   tmax: Any = jnp.inf) -> Rays:
    """:class:`Rays` without validation, for arrays whose values are known good (or
    traced: inside ``jit`` :class:`Rays` checks only shapes anyway).

    Args:
      origins: ``(N, 3)`` (or ``(..., 3)``) float array; its dtype is the rays' dtype.
      directions: the same shape, cast to that dtype.
      tmin: scalar or ``(N,)`` (the batch shape), broadcast. It may be negative here (a
        query that must see surfaces through its origin); ``tmin > tmax`` (see
        :data:`EMPTY_TMIN`) is a ray that misses.
      tmax: scalar or ``(N,)`` (the batch shape), broadcast.

    What bad values give is documented in :class:`Rays` (a NaN or zero ray misses).
    """
    shape = tuple(origins.shape[:-1])
    dtype = origins.dtype
    return unchecked(Rays, origins=origins, directions=directions.astype(dtype),
                     tmin=jnp.broadcast_to(jnp.asarray(tmin, dtype), shape),
                     tmax=jnp.broadcast_to(jnp.asarray(tmax, dtype), shape))
