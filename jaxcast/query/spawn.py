"""Secondary rays that do not hit the surface they leave: :func:`spawn`.

A hit point computed in floating point lies a little off its triangle, on either
side. A ray started there (shadow, reflection, transmission, the next segment of a
multi-hit walk) can then hit the very triangle it leaves at ``t ~ 0`` ("shadow acne",
self-intersection). The usual fix, one fixed epsilon (``tmin = 1e-4``), fails both
ways: at large coordinates the rounding error exceeds it (self-hits again), at small
scales it skips real geometry.

:func:`spawn` instead moves the origin off the surface by an amount that follows the
floating-point error of the hit point, in the manner of pbrt-v4 (Pharr, Jakob and
Humphreys, "Physically Based Rendering", 4th ed., sections 6.8.5-6.8.6) and of Wächter
and Binder ("A Fast and Robust Method for Avoiding Self-Intersection", Ray Tracing
Gems, 2019):

1. **Point.** With ``accel`` given, the hit point is re-evaluated from the hit
   triangle's vertices and the barycentrics, ``p = (1-u-v) v0 + u v1 + v v2``. Its
   error is at most ``gamma_7 * max_k |v_k|`` per component (pbrt-v4 eq. 6.26), and
   unlike ``o + t d`` it does not grow with the distance the ray travelled.
2. **Offset.** ``p`` moves along the triangle's unit geometric normal ``n`` by
   ``delta = SPAWN_ULPS * eps * M`` towards the side ``directions`` points to, where
   ``M = max(|v0|, |v1|, |v2|, |p|)`` (largest absolute coordinate of the triangle and the
   point) and ``eps`` the machine epsilon of the compute dtype. ``delta`` covers the
   error of ``p`` and the rounding of the triangle test that the new ray goes through
   (the kernels subtract the ray origin from the vertices, so their error is relative to
   ``M``, never to the scene's size): it scales with the geometry, so it is as right at
   1e-3 as at 1e6.
3. **Rounding.** Each coordinate of the moved point is then stepped one more
   representable number away from the surface (at least by the smallest normal number,
   since XLA's CPU backend flushes subnormals to zero), so the rounding of ``p + delta n``
   cannot land back on the surface (pbrt's ``OffsetRayOrigin``).

The new rays have ``tmin = 0`` and ``tmax`` as given; their directions are
``directions`` unchanged (not normalized).

Which triangle: ``hits.prim`` is the *input face index* (within mesh ``hits.geom``:
:meth:`~jaxcast.geometry.TriangleTable.global_prim` turns the pair into the index in
the meshes' concatenation); accelerators keep triangles in their own row order
(:class:`~jaxcast.geometry.TriangleTable`), so the row is found by binary search of
that index in ``accel.triangles.prim`` (sorted once per call; a
permutation for BVH, BruteForce, Grid and Octree). A :class:`~jaxcast.BSP` splits
triangles into fragments that share ``prim``; any of them leads to the input triangle
(:meth:`~jaxcast.accel.base.Accelerator.face_coords`), whose ``u, v`` hits report.

Without ``accel`` (weaker fallback): no triangle is known, hence no normal. The point is
``p = o + t d``, and the origin moves *along the new direction* by
``delta = SPAWN_ULPS * eps * (max|o| + t max|d|)`` (the error of ``p``). This is as good
as a per-ray ``tmin`` scaled to the error: it removes self-hits for directions well away
from the surface but not for directions within about ``delta / |p - v|`` radians of
the surface plane; pass ``accel`` for robust rays.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..accel.base import is_accelerator
from ..geometry import face_normal, unit_normal
from .hits import Hits, hit_faces
from ..rays import EMPTY_TMAX, EMPTY_TMIN, Rays, flat_rays, unchecked_rays, unflatten

__all__ = ["spawn", "SPAWN_ULPS"]

# Offset in units of eps * (largest coordinate of the triangle and the point). The
# point's own error is below 3.5 such units (gamma_7 / eps) and the triangle test of the
# new ray rounds by a few more; 16 leaves a wide margin over the smallest offset that
# gave no self-hit (measured in benchmarks/README.md, spawned rays).
SPAWN_ULPS = 16


def _check(rays: Any, hits: Any, directions: Any, accel: Any, tmax: Any):
    if not isinstance(rays, Rays):
        raise ValueError(f"rays must be a jaxcast.Rays, got {type(rays).__name__}")
    if not isinstance(hits, Hits):
        raise ValueError(f"hits must be a jaxcast.Hits (from closest_hit), got {type(hits).__name__}")
    batch = rays.shape
    for name, field in hits._asdict().items():
        shape = tuple(field.shape)
        if shape != batch:
            raise ValueError(
                f"hits.{name} must have shape {batch} like the rays (one closest hit per ray; "
                f"for all_hits, spawn per slot), got {shape}")
    if not isinstance(directions, (np.ndarray, jax.Array)):
        directions = np.asarray(directions)
    if tuple(directions.shape) != batch + (3,):
        raise ValueError(f"directions must have shape {batch + (3,)}, got {tuple(directions.shape)}")
    if not isinstance(directions, jax.core.Tracer):
        d = np.asarray(directions)
        if not np.issubdtype(d.dtype, np.number):
            raise ValueError(f"directions must be numeric, got dtype {d.dtype}")
        if not isinstance(hits.prim, jax.core.Tracer):
            hit = np.asarray(hits.prim) >= 0
            bad = hit & ~(np.isfinite(d).all(axis=-1) & np.any(d != 0, axis=-1))
            if bad.any():
                first = np.unravel_index(int(np.flatnonzero(bad)[0]), batch)
                raise ValueError(
                    f"directions must be finite and non-zero where a ray hit: {int(bad.sum())} "
                    f"rows are not (first: row {first[0] if len(batch) == 1 else first})")
    if accel is not None and not is_accelerator(accel):
        raise ValueError(
            f"accel must be a jaxcast accelerator (BVH, BruteForce, ...) or None, got "
            f"{type(accel).__name__}")
    if not isinstance(tmax, (np.ndarray, jax.Array)):
        tmax = np.asarray(tmax)
    if tmax.size != 1 and tuple(tmax.shape) != batch:
        raise ValueError(f"tmax must be a scalar or have shape {batch}, got {tuple(tmax.shape)}")
    if not isinstance(tmax, jax.core.Tracer) and np.isnan(np.asarray(tmax)).any():
        raise ValueError("tmax must not be NaN")
    return directions, tmax


def _max_abs(x: jax.Array) -> jax.Array:
    """``(N,)`` largest ``|component|`` of ``(N, 3)``."""
    return jnp.max(jnp.abs(x), axis=-1)


def _step_away(x: jax.Array, direction: jax.Array) -> jax.Array:
    """``x`` moved one representable number towards ``sign(direction)`` (and at least
    by the smallest normal number, which survives flush-to-zero); unchanged where
    ``direction == 0``. Bit arithmetic via ``bitcast_convert_type``."""
    dtype = x.dtype
    itype = jnp.int32 if dtype == jnp.float32 else jnp.int64
    bits = jax.lax.bitcast_convert_type(x, itype)
    # For x != 0, +1 on the bit pattern moves away from zero, -1 towards it.
    away = (x > 0) == (direction > 0)
    nxt = jax.lax.bitcast_convert_type(bits + jnp.where(away, 1, -1).astype(itype), dtype)
    nxt = jnp.where(x == 0, x, nxt)
    tiny = jnp.asarray(jnp.finfo(dtype).tiny, dtype)
    up = jnp.maximum(nxt, x + tiny)
    down = jnp.minimum(nxt, x - tiny)
    return jnp.where(direction > 0, up, jnp.where(direction < 0, down, x))


def _spawn_impl(accel, rays: Rays, hits: Hits, directions: jax.Array, tmax: jax.Array) -> Rays:
    coords_dtype = accel.triangles.coords.dtype if accel is not None else rays.origins.dtype
    dtype = jnp.result_type(rays.origins.dtype, coords_dtype)
    eps = float(jnp.finfo(dtype).eps)
    o = rays.origins.astype(dtype)
    d_in = rays.directions.astype(dtype)
    w = directions.astype(dtype)
    ok_w = jnp.all(jnp.isfinite(w), axis=-1) & jnp.any(w != 0, axis=-1)
    hit = (hits.prim >= 0) & jnp.isfinite(hits.t) & ok_w
    # Safe stand-ins where there is no hit, so no NaN reaches values or gradients.
    t = jnp.where(hit, hits.t.astype(dtype), 0)
    u = jnp.where(hit, hits.u.astype(dtype), 0)
    v = jnp.where(hit, hits.v.astype(dtype), 0)
    w = jnp.where(hit[:, None], w, 1)
    p_ray = o + t[:, None] * d_in
    err_ray = SPAWN_ULPS * eps * (_max_abs(jax.lax.stop_gradient(o))
                                  + jnp.abs(jax.lax.stop_gradient(t)) * _max_abs(d_in))

    if accel is None:
        p = p_ray
        w_sg = jax.lax.stop_gradient(w)
        w_len = jnp.linalg.norm(w_sg, axis=-1)
        moved = jax.lax.stop_gradient(p) + (jax.lax.stop_gradient(err_ray) / w_len)[:, None] * w_sg
        push = w_sg
    else:
        hit = hit & (hits.row >= 0)
        tri = hit_faces(accel, hits).astype(dtype)
        v0, v1, v2 = tri[:, 0:3], tri[:, 3:6], tri[:, 6:9]
        p = (1 - u - v)[:, None] * v0 + u[:, None] * v1 + v[:, None] * v2
        p_sg = jax.lax.stop_gradient(p)
        tri_sg = jax.lax.stop_gradient(tri)
        s0, s1, s2 = tri_sg[:, 0:3], tri_sg[:, 3:6], tri_sg[:, 6:9]
        n, degenerate = unit_normal(face_normal(s0, s1, s2))
        # A zero-area triangle has no normal (and is never hit by the kernels; it can be
        # the smooth fallback's triangle): move back against the incoming ray.
        back = -jax.lax.stop_gradient(d_in) / jnp.linalg.norm(
            jax.lax.stop_gradient(d_in), axis=-1, keepdims=True)
        n = jnp.where(degenerate[:, None], back, n)
        m = jnp.maximum(jnp.maximum(_max_abs(s0), _max_abs(s1)),
                        jnp.maximum(_max_abs(s2), _max_abs(p_sg)))
        delta = SPAWN_ULPS * eps * m
        side = jnp.sum(n * jax.lax.stop_gradient(w), axis=-1)
        n = jnp.where((side < 0)[:, None], -n, n)
        moved = p_sg + delta[:, None] * n
        push = n
    moved = _step_away(moved, push)
    # Value: the moved point exactly; gradient: that of the hit point.
    origins = moved + (p - jax.lax.stop_gradient(p))
    origins = jnp.where(hit[:, None], origins, jax.lax.stop_gradient(jnp.where(
        jnp.isfinite(o), o, 0)))
    n_rays = o.shape[0]
    tmax = jnp.broadcast_to(jnp.asarray(tmax, dtype), (n_rays,))
    # Misses: an empty interval, which every query reports as a miss.
    tmin_out = jnp.where(hit, jnp.zeros((n_rays,), dtype), EMPTY_TMIN)
    tmax_out = jnp.where(hit, tmax, EMPTY_TMAX)
    return unchecked_rays(origins, w, tmin_out, tmax_out)


_spawn_jit = jax.jit(_spawn_impl)


def spawn(rays: Rays, hits: Hits, directions: Any, accel: Any = None, *,
          tmax: Any = jnp.inf) -> Rays:
    """Secondary rays from the hit points of ``rays``, offset off the surface so they
    never hit the triangle they leave.

    Args:
      rays: the :class:`~jaxcast.Rays` ``(...)`` that produced ``hits`` (any batch
        shape: ``(N,)``, an image's ``(H, W)``).
      hits: their closest hits, :class:`~jaxcast.Hits` with ``(...)`` fields (from
        :func:`jaxcast.closest_hit`; for :func:`jaxcast.all_hits` call once per slot).
      directions: ``(..., 3)`` directions of the new rays (any non-zero length, kept as
        given). The origin moves to the side of the surface ``directions`` points to:
        towards the light for shadow rays, into the surface for transmission.
      accel: the accelerator ``hits`` came from. Given, the hit point is recomputed from
        the triangle's vertices and the offset follows the geometric normal (robust);
        ``None`` selects the weaker fallback (see the module docstring).
      tmax: scalar or ``(...)`` end of the new rays (e.g. ``1 - 1e-3`` for a shadow ray
        whose direction is ``light - hit point``), ``inf`` by default.

    Returns:
      :class:`~jaxcast.Rays` ``(...)``: origins ``(..., 3)`` off the surface, directions
      ``directions``, ``tmin = 0``, ``tmax`` as given. Rays whose ``hits`` entry is a
      miss come back *empty*: origin unchanged, ``tmin = 1 > tmax = 0``; every query
      reports them as misses, so a batch keeps its shape.

    Bad input (``ValueError`` naming the argument): ``rays``/``hits`` of the wrong type,
    mismatched shapes, NaN ``tmax``, a non-accelerator ``accel``, and, outside ``jit``,
    non-finite or zero ``directions`` on a ray that hit. Inside ``jit`` such a ray comes
    back empty (a miss), like a ray that missed.

    Jittable and vmappable; float32 or float64 as the inputs (the compute dtype is that
    of :func:`jaxcast.closest_hit`). Gradients of the new origins are those of the hit
    point (with respect to ray origins and directions and, through ``refit``, vertex
    positions); the offset itself carries none. No NaN gradients, misses included.
    """
    directions, tmax = _check(rays, hits, directions, accel, tmax)
    if rays.count == 0:
        return rays
    flat, batch = flat_rays(rays)
    directions = jnp.asarray(directions).reshape(-1, 3)
    tmax = jnp.asarray(tmax)
    tmax = tmax.reshape(-1) if tmax.size > 1 else tmax.reshape(())
    hits = Hits(*(f.reshape(-1) for f in hits))
    return unflatten(_spawn_jit(accel, flat, hits, directions, tmax), batch)
