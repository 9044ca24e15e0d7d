"""Ray/triangle and ray/box tests, written over per-lane scalar components.

Every function here takes and returns arrays of one shape (a batch of "lanes", one ray
per lane) and uses only elementwise operations, so it runs as the same batched code
whether called on a batch or under ``vmap``. :func:`intersect` gathers each lane's
triangle row from a :class:`~jaxcast.geometry.TriangleTable`'s ``(F, 9)`` coordinates;
rays arrive as a :class:`RayLanes`, precomputed per ray.

Kernels:

* ``"watertight"`` (default): Woop, Benthin and Wald, "Watertight Ray/Triangle
  Intersection", JCGT 2(1), 2013. The ray is sheared so that it runs along +z; each
  triangle edge's 2D edge function then depends only on that edge's two vertices, and
  evaluating it for the neighbouring triangle gives exactly the negated value, so a ray
  through a shared edge or vertex can never slip between the triangles. Edge functions
  that come out exactly zero count as inside (a ray through an edge may hit both
  faces: a duplicate, never a leak). The paper's double-precision re-test of zero edge
  functions is not done. ``t`` is the distance to the triangle's plane rather than the
  paper's barycentric interpolation of the vertices' depths, which cancels on long
  slivers seen along their length (see ``_watertight``).
* ``"moller"``: Möller and Trumbore, "Fast, Minimum Storage Ray/Triangle Intersection",
  JGT 1997, without an epsilon on the determinant (only exactly parallel rays are
  rejected). Cheaper, but rounding in ``u`` and ``v`` lets rays through edges miss both
  neighbours.

Both are two-sided: they report front and back faces alike.

The box test is the slab test made conservative as in pbrt-v3/v4 (the far distance is
multiplied by ``1 + 2 gamma_3``); boxes are additionally stored one ulp larger than the
geometry (see :func:`widen_boxes`), which also makes a zero direction component safe: a
ray lying exactly in a widened box face cannot touch the geometry inside.

Subnormal numbers may be flushed to zero (XLA's CPU backend does): results for inputs
within about 1e-38 (float32) of each other are decided as if equal.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ._pytree import pytree_dataclass

__all__ = ["KERNELS", "RayLanes", "prepare_lanes", "ray_box", "intersect", "gamma", "slab_widening",
           "widen_boxes", "check_kernel", "PointLanes", "point_box_distance2",
           "closest_point_on_triangle", "closest_point_on_rows", "closest_point_smooth",
           "FEATURE_FACE", "FEATURE_EDGES", "FEATURE_VERTICES", "FEATURE_COUNT"]

KERNELS = ("watertight", "moller")


def check_kernel(kernel: str) -> str:
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    return kernel


def gamma(n: int, dtype) -> float:
    """pbrt's gamma_n = n u / (1 - n u), u the unit roundoff of ``dtype``."""
    u = float(np.finfo(dtype).eps) / 2
    return n * u / (1 - n * u)


@pytree_dataclass
class RayLanes:
    """Per-ray constants the hot loop reads, one array entry per lane.

    ``inv_*`` are ``1 / direction`` (``+-inf`` for ``+-0``). ``kx, ky, kz`` and
    ``sx, sy, sz`` are the watertight kernel's axis permutation and shear: ``kz`` is the
    axis of the largest ``|direction|``, ``kx, ky`` follow it cyclically (swapped when
    ``direction[kz] < 0`` to keep the winding).
    """

    ox: jax.Array
    oy: jax.Array
    oz: jax.Array
    dx: jax.Array
    dy: jax.Array
    dz: jax.Array
    inv_x: jax.Array
    inv_y: jax.Array
    inv_z: jax.Array
    tmin: jax.Array
    tmax: jax.Array
    kx: jax.Array
    ky: jax.Array
    kz: jax.Array
    sx: jax.Array
    sy: jax.Array
    sz: jax.Array


def _pick(k: jax.Array, x: jax.Array, y: jax.Array, z: jax.Array) -> jax.Array:
    return jnp.where(k == 0, x, jnp.where(k == 1, y, z))


def prepare_lanes(origins: jax.Array, directions: jax.Array, tmin: jax.Array,
                  tmax: jax.Array) -> RayLanes:
    """``origins, directions``: ``(..., 3)``; ``tmin, tmax``: ``(...)``."""
    ox, oy, oz = origins[..., 0], origins[..., 1], origins[..., 2]
    dx, dy, dz = directions[..., 0], directions[..., 1], directions[..., 2]
    ax, ay, az = jnp.abs(dx), jnp.abs(dy), jnp.abs(dz)
    kz = jnp.where((ax >= ay) & (ax >= az), 0, jnp.where(ay >= az, 1, 2)).astype(jnp.int32)
    kx = (kz + 1) % 3
    ky = (kx + 1) % 3
    dkz = _pick(kz, dx, dy, dz)
    flip = dkz < 0
    kx, ky = jnp.where(flip, ky, kx), jnp.where(flip, kx, ky)
    one = jnp.ones_like(dx)
    inv_x, inv_y, inv_z = one / dx, one / dy, one / dz
    # The shear reuses the reciprocal (three divisions fewer per ray; the lanes are
    # recomputed every loop iteration). Any constants work for watertightness as long
    # as a ray uses the same ones for every triangle.
    sz = _pick(kz, inv_x, inv_y, inv_z)
    sx = _pick(kx, dx, dy, dz) * sz
    sy = _pick(ky, dx, dy, dz) * sz
    return RayLanes(
        ox=ox, oy=oy, oz=oz, dx=dx, dy=dy, dz=dz,
        inv_x=inv_x, inv_y=inv_y, inv_z=inv_z,
        tmin=tmin, tmax=tmax, kx=kx, ky=ky, kz=kz, sx=sx, sy=sy, sz=sz,
    )


def slab_widening(dtype) -> float:
    """Factor ``1 + 2 gamma_3`` the slab test's far distance is multiplied by, so that
    rounding of the three slab distances can never cull a box the ray touches (pbrt)."""
    return 1 + 2 * gamma(3, dtype)


def ray_box(r: RayLanes, lo_x, lo_y, lo_z, hi_x, hi_y, hi_z, t_limit: jax.Array):
    """Conservative slab test of each lane's ray against one box per lane.

    Returns ``(hit, t_near)``: ``hit`` where the ray's ``[tmin, t_limit]`` overlaps the
    box. NaN anywhere yields a miss.
    """
    widen = slab_widening(r.ox.dtype)
    t0x, t1x = (lo_x - r.ox) * r.inv_x, (hi_x - r.ox) * r.inv_x
    t0y, t1y = (lo_y - r.oy) * r.inv_y, (hi_y - r.oy) * r.inv_y
    t0z, t1z = (lo_z - r.oz) * r.inv_z, (hi_z - r.oz) * r.inv_z
    t_near = jnp.maximum(
        jnp.maximum(jnp.minimum(t0x, t1x), jnp.minimum(t0y, t1y)),
        jnp.maximum(jnp.minimum(t0z, t1z), r.tmin),
    )
    t_far = jnp.minimum(
        jnp.minimum(jnp.maximum(t0x, t1x), jnp.maximum(t0y, t1y)), jnp.maximum(t0z, t1z)
    ) * widen
    t_far = jnp.minimum(t_far, t_limit)
    return t_near <= t_far, t_near


def _edge(p, q, r, s):
    """Twice the 2D edge function ``p*q - r*s``, exactly antisymmetric:
    ``_edge(r, s, p, q) == -_edge(p, q, r, s)`` bit for bit, and invariant to swapping the
    factors of each product, whether or not the compiler fuses multiply-adds."""
    return (p * q - r * s) - (r * s - p * q)


def _moller(r: RayLanes, coords: jax.Array, row: jax.Array, t_limit):
    rows = coords.at[row.astype(jnp.uint32)].get(mode="promise_in_bounds")
    v0x, v0y, v0z, v1x, v1y, v1z, v2x, v2y, v2z = (rows[..., k] for k in range(9))
    e1x, e1y, e1z = v1x - v0x, v1y - v0y, v1z - v0z
    e2x, e2y, e2z = v2x - v0x, v2y - v0y, v2z - v0z
    px = r.dy * e2z - r.dz * e2y
    py = r.dz * e2x - r.dx * e2z
    pz = r.dx * e2y - r.dy * e2x
    det = e1x * px + e1y * py + e1z * pz
    inv = 1 / det
    sx, sy, sz = r.ox - v0x, r.oy - v0y, r.oz - v0z
    u = (sx * px + sy * py + sz * pz) * inv
    qx = sy * e1z - sz * e1y
    qy = sz * e1x - sx * e1z
    qz = sx * e1y - sy * e1x
    v = (r.dx * qx + r.dy * qy + r.dz * qz) * inv
    t = (e2x * qx + e2y * qy + e2z * qz) * inv
    hit = (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= r.tmin) & (t <= t_limit)
    return hit, t


def _watertight(r: RayLanes, coords: jax.Array, row: jax.Array, t_limit):
    rows = coords.at[row.astype(jnp.uint32)].get(mode="promise_in_bounds")
    tri = tuple(rows[..., k] for k in range(9))
    v0x, v0y, v0z, v1x, v1y, v1z, v2x, v2y, v2z = tri
    # Vertices relative to the origin, then permuted so the ray runs along +z.
    a = (v0x - r.ox, v0y - r.oy, v0z - r.oz)
    b = (v1x - r.ox, v1y - r.oy, v1z - r.oz)
    c = (v2x - r.ox, v2y - r.oy, v2z - r.oz)

    def shear(p):
        pz = _pick(r.kz, *p)
        return _pick(r.kx, *p) - r.sx * pz, _pick(r.ky, *p) - r.sy * pz

    ax, ay = shear(a)
    bx, by = shear(b)
    cx, cy = shear(c)
    # Each edge function reads one edge's two vertices only, and the neighbour across
    # the edge must compute exactly its negation. XLA's CPU backend contracts
    # ``p*q - r*s`` into a fused multiply-add, which breaks that antisymmetry; the
    # difference of both orders is antisymmetric with or without contraction.
    u = _edge(cx, by, cy, bx)
    v = _edge(ax, cy, ay, cx)
    w = _edge(bx, ay, by, ax)
    inside = ~(((u < 0) | (v < 0) | (w < 0)) & ((u > 0) | (v > 0) | (w > 0)))
    det = u + v + w
    # Distance from the triangle's plane, not the paper's barycentric interpolation of
    # the vertices' depths: for long slivers seen along their length the depths are
    # large and opposite, and T = U*Az + V*Bz + W*Cz cancels to garbage (a hit at 0.12
    # computed as -2 between depths of +-100), which lost the hit the edge test found.
    t = _plane_distance(r, a, b, c)
    hit = inside & (det != 0) & (t >= r.tmin) & (t <= t_limit)
    return hit, t


def _plane_distance(r: RayLanes, a, b, c):
    """``t`` where the ray meets the plane of the triangle with vertices ``a, b, c``
    given relative to the ray origin: ``n . a / n . d`` with ``n = (b - a) x (c - a)``."""
    e1x, e1y, e1z = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    e2x, e2y, e2z = c[0] - a[0], c[1] - a[1], c[2] - a[2]
    nx = e1y * e2z - e1z * e2y
    ny = e1z * e2x - e1x * e2z
    nz = e1x * e2y - e1y * e2x
    return (nx * a[0] + ny * a[1] + nz * a[2]) / (nx * r.dx + ny * r.dy + nz * r.dz)



_KERNEL_FNS: dict[str, Callable] = {"watertight": _watertight, "moller": _moller}


def intersect(kernel: str, r: RayLanes, coords: jax.Array, row: jax.Array, t_limit: jax.Array):
    """Test each lane's ray against triangle ``row`` of ``coords``.

    Args:
      kernel: ``"watertight"`` or ``"moller"`` (static).
      r: the lanes' rays.
      coords: ``(F, 9)`` triangle rows ``v0x v0y v0z v1x ... v2z``.
      row: per-lane row index, in range everywhere.
      t_limit: accept only ``t <= t_limit`` (and ``t >= r.tmin``).

    Returns:
      ``(hit, t)``; ``t`` is meaningless where ``hit`` is False.
    """
    return _KERNEL_FNS[kernel](r, coords, row, t_limit)


def widen_boxes(lo, hi, xp=jnp):
    """Move box faces outwards by one ulp, and at least by the smallest normal number
    (``xp``: ``numpy`` or ``jax.numpy``).

    Boxes then strictly contain their geometry, which keeps the slab test's
    ``0 * inf`` case (a ray lying exactly in a box face) away from real geometry. The
    minimum step matters at 0: one ulp there is subnormal, and CPUs that flush
    subnormals to zero (XLA's do) would turn it back into 0.
    """
    tiny = xp.finfo(lo.dtype).tiny
    lo = xp.minimum(xp.nextafter(lo, xp.full_like(lo, -xp.inf)), lo - tiny)
    hi = xp.maximum(xp.nextafter(hi, xp.full_like(hi, xp.inf)), hi + tiny)
    return lo, hi


# --- points ---------------------------------------------------------------------------
# Closest-point queries run through the same lane pool as rays; a lane holds one query
# point (and the largest squared distance still of interest, for padding lanes -1).

#: Nearest-feature codes of :func:`closest_point_on_triangle`: the face's interior,
#: edge k (from vertex k to vertex k+1 mod 3), vertex k.
FEATURE_FACE = 0
FEATURE_EDGES = (1, 2, 3)
FEATURE_VERTICES = (4, 5, 6)
FEATURE_COUNT = 7


@pytree_dataclass
class PointLanes:
    """Per-point constants: the point ``px, py, pz`` and ``max_d2``, the largest squared
    distance of interest (``-1``: a lane with nothing to do)."""

    px: jax.Array
    py: jax.Array
    pz: jax.Array
    max_d2: jax.Array


def point_box_distance2(p: PointLanes, lo_x, lo_y, lo_z, hi_x, hi_y, hi_z) -> jax.Array:
    """Squared distance from each lane's point to one box per lane (0 inside; NaN for a
    NaN point or box, which fails every ``<=`` test)."""
    dx = jnp.maximum(jnp.maximum(lo_x - p.px, p.px - hi_x), 0)
    dy = jnp.maximum(jnp.maximum(lo_y - p.py, p.py - hi_y), 0)
    dz = jnp.maximum(jnp.maximum(lo_z - p.pz, p.pz - hi_z), 0)
    return dx * dx + dy * dy + dz * dz


def _safe_ratio(num, den):
    """``num / den`` clamped to [0, 1]; 0 where ``den`` is 0 (a zero-length edge)."""
    ok = den > 0
    return jnp.where(ok, jnp.clip(num / jnp.where(ok, den, 1), 0, 1), 0)


def closest_point_on_triangle(p: PointLanes, coords: jax.Array, row: jax.Array):
    """Closest point of triangle ``row`` of ``coords`` to each lane's point.

    The nearest feature (face interior, edge or vertex: the Voronoi regions of
    Ericson, Real-Time Collision Detection, 5.1.5) is found in coordinates relative to
    the query point, so the result is as accurate far from the origin as near it:
    the point's projection onto the plane where it falls inside the triangle, else
    the nearest of the three edges, each a segment projection clamped to its end
    points (a vertex where it clamps). The boundary branch is exact for every
    degenerate triangle as well: zero area, colinear or repeated vertices give their
    true nearest point, and no division by a zero length or area is taken, so
    nothing is NaN unless the point is.

    Returns ``(d2, u, v, feature, rx, ry, rz)``: squared distance, barycentrics of the
    closest point ``q = (1-u-v) v0 + u v1 + v v2``, the feature code
    (:data:`FEATURE_FACE`, :data:`FEATURE_EDGES`, :data:`FEATURE_VERTICES`) and
    ``q - point``. The traversal keeps only ``d2``; XLA drops the rest there.
    """
    return closest_point_on_rows(p, coords.at[row.astype(jnp.uint32)].get(mode="promise_in_bounds"))


def closest_point_on_rows(p: PointLanes, rows: jax.Array):
    """:func:`closest_point_on_triangle` of each lane's own triangle, ``rows`` ``(N, 9)``
    its coordinates (already gathered)."""
    v0x, v0y, v0z, v1x, v1y, v1z, v2x, v2y, v2z = (rows[..., k] for k in range(9))
    # Vertices relative to the point; edges from the coordinates themselves.
    a = (v0x - p.px, v0y - p.py, v0z - p.pz)
    b = (v1x - p.px, v1y - p.py, v1z - p.pz)
    c = (v2x - p.px, v2y - p.py, v2z - p.pz)
    e0 = (v1x - v0x, v1y - v0y, v1z - v0z)  # v0 -> v1
    e1 = (v2x - v1x, v2y - v1y, v2z - v1z)  # v1 -> v2
    e2 = (v0x - v2x, v0y - v2y, v0z - v2z)  # v2 -> v0
    best_d, u, v, feature, r = _nearest_on_boundary((a, b, c), (e0, e1, e2))
    fd, fu, fv, r_face, inside = _projection_inside((a, b, c), (e0, e1, e2))
    inside = inside & (fd <= best_d)
    d2 = jnp.where(inside, fd, best_d)
    u = jnp.where(inside, fu, u)
    v = jnp.where(inside, fv, v)
    feature = jnp.where(inside, FEATURE_FACE, feature).astype(jnp.int32)
    rx, ry, rz = (jnp.where(inside, rf, re) for rf, re in zip(r_face, r))
    return d2, u, v, feature, rx, ry, rz


def _dot3(x, y):
    return x[0] * y[0] + x[1] * y[1] + x[2] * y[2]


def _nearest_on_boundary(corners, edges):
    """The triangle's boundary nearest the point: ``(d2, u, v, feature, r)`` over its
    three edges (segment projections clamped to their end points), ``corners`` the
    vertices relative to the point and ``edges`` ``v0->v1, v1->v2, v2->v0``, each a
    tuple of ``x, y, z`` component arrays; ``r = q - point``."""

    def on_edge(s, e):
        t = _safe_ratio(-_dot3(s, e), _dot3(e, e))
        r = (s[0] + t * e[0], s[1] + t * e[1], s[2] + t * e[2])
        return t, r, _dot3(r, r)

    (t0, r0, d0), (t1, r1, d1), (t2, r2, d2) = (on_edge(s, e) for s, e in zip(corners, edges))
    # Nearest edge (ties to the lower index: vertex k is then reached from edge k).
    pick1 = d1 < d0
    best_d = jnp.minimum(d0, d1)
    pick2 = d2 < best_d
    best_d = jnp.minimum(best_d, d2)
    k = jnp.where(pick2, 2, jnp.where(pick1, 1, 0))
    t = jnp.where(pick2, t2, jnp.where(pick1, t1, t0))
    r = tuple(jnp.where(pick2, r2[i], jnp.where(pick1, r1[i], r0[i])) for i in range(3))
    # Edge k runs from vertex k to vertex k+1: barycentrics (weights of v1, v2).
    u = jnp.where(k == 0, t, jnp.where(k == 1, 1 - t, 0))
    v = jnp.where(k == 0, 0, jnp.where(k == 1, t, 1 - t))
    vertex0, edge0 = FEATURE_VERTICES[0], FEATURE_EDGES[0]
    feature = jnp.where(t <= 0, vertex0 + k, jnp.where(t >= 1, vertex0 + (k + 1) % 3, edge0 + k))
    return best_d, u, v, feature, r


def _projection_inside(corners, edges):
    """The point's projection onto the triangle's plane: ``(d2, u, v, r, inside)``,
    ``inside`` where it falls inside a triangle of nonzero area (arguments as
    :func:`_nearest_on_boundary`).

    Its barycentrics are the signed areas n . ((v_k - q) x e_k) / |n|^2 of the
    sub-triangles on the three edges, written (e_k x n) . (v_k - point) (the same, as
    q - point is along n): in-plane edge normals from the coordinates, vertices
    relative to the point, accurate however thin the triangle is. (Barycentrics from
    the Gram system of two edges square its condition number and decide slivers by
    rounding.)"""
    a, b, c = corners
    e0, e1, e2 = edges
    f = (-e2[0], -e2[1], -e2[2])  # v0 -> v2
    nx = e0[1] * f[2] - e0[2] * f[1]
    ny = e0[2] * f[0] - e0[0] * f[2]
    nz = e0[0] * f[1] - e0[1] * f[0]
    nn = nx * nx + ny * ny + nz * nz
    area = nn > 0
    inv = 1 / jnp.where(area, nn, 1)
    na = nx * a[0] + ny * a[1] + nz * a[2]
    s = na * inv
    fd = na * s  # (n . a)^2 / |n|^2

    def sub_area(vertex, e):  # (e x n) . vertex
        return ((e[1] * nz - e[2] * ny) * vertex[0] + (e[2] * nx - e[0] * nz) * vertex[1]
                + (e[0] * ny - e[1] * nx) * vertex[2])

    w0, w1, w2 = sub_area(a, e0), sub_area(b, e1), sub_area(c, e2)  # weights of v2, v0, v1
    inside = area & (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
    return fd, w2 * inv, w0 * inv, (nx * s, ny * s, nz * s), inside


def closest_point_smooth(points: jax.Array, tri: jax.Array, feature: jax.Array):
    """The adjoint side of :func:`closest_point_on_triangle`: the closest point on the
    known ``feature`` of each triangle, as a smooth function of ``points (N, 3)`` and
    the triangles' vertices ``tri (N, 9)``, for gradients.

    Returns ``(r, u, v)``: ``r = q - point`` ``(N, 3)`` and the barycentrics of ``q``.
    """
    v0, v1, v2 = tri[:, 0:3], tri[:, 3:6], tri[:, 6:9]
    verts = (v0, v1, v2)
    rel = tuple(x - points for x in verts)

    def dot(x, y):
        return jnp.sum(x * y, axis=-1)

    # Face: r = n (n . a) / |n|^2; barycentrics as signed sub-triangle areas (see
    # closest_point_on_triangle).
    n = jnp.cross(v1 - v0, v2 - v0)
    nn = dot(n, n)
    ok = nn > 0
    inv = 1 / jnp.where(ok, nn, 1)
    s = dot(n, rel[0]) * inv
    r_face = n * s[:, None]
    fu = dot(jnp.cross(v0 - v2, n), rel[2]) * inv
    fv = dot(jnp.cross(v1 - v0, n), rel[0]) * inv
    r, u, v = r_face, fu, fv
    for k in range(3):
        s0, e = rel[k], verts[(k + 1) % 3] - verts[k]
        ee = dot(e, e)
        t = -dot(s0, e) / jnp.where(ee > 0, ee, 1)
        r_edge = s0 + t[:, None] * e
        eu = (t, 1 - t, jnp.zeros_like(t))[k]
        ev = (jnp.zeros_like(t), t, 1 - t)[k]
        on = feature == FEATURE_EDGES[k]
        r = jnp.where(on[:, None], r_edge, r)
        u, v = jnp.where(on, eu, u), jnp.where(on, ev, v)
    for k in range(3):
        on = feature == FEATURE_VERTICES[k]
        r = jnp.where(on[:, None], rel[k], r)
        u = jnp.where(on, float(k == 1), u)
        v = jnp.where(on, float(k == 2), v)
    return r, u, v
