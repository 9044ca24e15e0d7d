"""Boundary terms of a render's derivative, by edge sampling (Li, Aittala, Durand and
Lehtinen 2018).

A pixel is the integral of the radiance ``f`` over its square. Where ``f`` jumps along
a curve that moves with the parameters ``theta`` (vertices, lights, camera), the
derivative of the integral holds, besides the integral of ``df/dtheta`` (what ``grad``
of the sampled render gives), the boundary term::

    integral over the curve of (f(x - eps n) - f(x + eps n)) (n . dx/dtheta) dl

with ``n`` the curve's unit normal in the image. :func:`boundary_term` estimates it
with points sampled on the curves:

* **primary visibility and shading creases**: silhouette and boundary edges seen
  from the eye, the segments where two triangles cross, and edges across which the
  shading jumps (two materials; in a lit scene, differing vertex normals or bent
  flat-shaded faces), projected into the image and sampled uniformly along their total
  projected length (clipped to the image and to the front of the camera);
* **attached shadows**: silhouette edges seen from a shadowing light that are neither
  silhouettes seen from the eye nor creases, projected likewise (one face is lit, the
  other turned from the light: with smooth shading the lit side is bright up to it);
* **shadows of point lights** that cast them: silhouette and boundary edges seen from
  the light, sampled by their angular length seen from it; the ray from the light past
  the edge point finds the point ``y`` on the receiver where the shadow's edge lies,
  and ``y``'s image is the curve point (its density in image length follows from the
  derivative of the image point along the edge).

Each sample counts once its curve point is found visible (nothing between it and the
eye, and for cast shadows between the light and the edge). It renders the radiance on
both sides of its curve (:func:`side_rays`: camera rays a few ulps of the image's size
off it, or on the side a mesh edge's faces leave, what lies behind the edge; a side
covered by the edge's own faces is shaded at the edge point itself, :func:`on_curve`; on a
cast shadow, whether the light reaches each side is traced from the light,
:func:`cast_shadow_side_rays`) and adds
to its pixel ``w (n . (x - stop_gradient(x)))``, with ``w`` the jump over the sample's
density (no gradient). That term is exactly zero, so the forward
image is unchanged, and its derivative in any direction (``jvp``, ``vjp``, ``grad``)
is the estimated boundary term, because ``x`` is computed from the vertices, the
lights and the camera by the same smooth formulas as everything else.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .. import kernels
from ..query import Hits, any_hit, closest_hit
from ..query.hits import hit_faces
from ..rays import EMPTY_TMAX, EMPTY_TMIN, Camera, Rays, unchecked_rays
from .edges import NO_FACE, segment_points

__all__ = ["BoundarySamples", "primary_samples", "shadow_samples", "terminator_samples",
           "side_rays", "on_curve", "cast_shadow_side_rays", "boundary_term", "SIDE_OFFSET_ULPS"]

# Distance of the two evaluation points from the curve, in units of the rounding of
# the image's pixel coordinates (this many ulps of the image's size): far enough that
# the two camera rays fall on the right sides of the edge as traversal decides it, close
# enough that hardly any other edge lies in between (on a tessellated smooth surface,
# fold edges crowd within a few ulps of the visible contour; the bias this leaves grows
# with the offset: see benchmarks/README.md).
SIDE_OFFSET_ULPS = 32
# The ray that sees what lies behind an edge starts past the edge point by this factor
# of its distance; a surface nearer than CONTACT_FRACTION past it touches the edge.
BEHIND_FROM = 1 + 1e-4
CONTACT_FRACTION = 1e-3
# A shadow ray from the light starts past the edge point at ``t = 1 + SHADOW_SKIP``
# (``t`` in units of light-to-edge distance): past the faces that share the edge.
SHADOW_SKIP = 1e-4
# Edges are clipped to the part in front of the camera at this fraction of their
# farthest end's depth.
NEAR_FRACTION = 1e-4
# Two flat-shaded faces meet at a crease where the sine of their angle exceeds this.
BENT = 1e-6
# A curve point counts as seen when nothing lies on the segment to it short of this
# fraction of its distance (the surfaces through the point itself are hit at it).
VISIBLE_BEFORE = 1 - 1e-4


class BoundarySamples(NamedTuple):
    """Points on discontinuity curves of the image, ``(N,)`` / ``(N, 2)``.

    Attributes:
      xy: image points (column, row in pixels), differentiable in the scene and camera.
      normal: unit normal of the curve in the image (no gradient).
      weight: one over (density in image length times ``N``): the estimator's weight
        (no gradient); 0 for samples that found no curve.
      faces_side: ``+1`` or ``-1`` for a sample on a mesh edge seen from the eye: the
        side of the curve (along ``normal``) its faces cover; the other side is what
        lies behind the edge, seen by the ray through ``xy`` itself past ``behind``.
        0 where both sides are sampled just off the curve (crossings, shadows).
      behind: distance from the eye to the edge point (where ``faces_side != 0``).
      rows: ``(N, 2)`` int32 triangle-table rows of the faces of the mesh edge the
        sample lies on (:data:`~jaxcast.renderer.edges.NO_FACE` for a boundary edge's
        missing face, and both for crossings and shadows, which lie on no edge). Where
        ``faces_side == 0`` (creases, attached shadows), the face behind the curve
        first and the face ahead second.
      light: index of the light whose cast shadow the sample lies on, -1 elsewhere.
      occluder: on a cast shadow, where the edge that casts it lies on the segment from
        the light to the curve point, as a fraction of that segment (no gradient); 0
        elsewhere.
    """

    xy: jax.Array
    normal: jax.Array
    weight: jax.Array
    faces_side: jax.Array
    behind: jax.Array
    rows: jax.Array
    light: jax.Array
    occluder: jax.Array


def _safe_div(a: jax.Array, b: jax.Array) -> jax.Array:
    ok = b != 0
    return jnp.where(ok, a / jnp.where(ok, b, 1), 0)


def _perp(d: jax.Array) -> jax.Array:
    """Unit normals of 2D directions ``d`` ``(N, 2)`` (0 for zero vectors)."""
    length = jnp.linalg.norm(d, axis=-1)
    n = jnp.stack([-d[:, 1], d[:, 0]], axis=-1)
    return n * _safe_div(jnp.ones_like(length), length)[:, None]


def _edge_corners(scene, coords: jax.Array):
    """Per edge of ``scene.edges``: its ends ``p0, p1``, face A's third vertex ``qa`` and
    face B's ``qb`` (``qa`` again where there is no face B), ``(E, 3)`` each."""
    tri = coords.reshape(-1, 3, 3)
    e = scene.edges
    ka = e.corner_a
    p0, p1, qa = tri[e.row_a, ka], tri[e.row_a, (ka + 1) % 3], tri[e.row_a, (ka + 2) % 3]
    has_b = e.row_b != NO_FACE
    qb = tri[jnp.where(has_b, e.row_b, 0), (e.corner_b + 2) % 3]
    return p0, p1, qa, jnp.where(has_b[:, None], qb, qa), has_b


def _edge_rows(scene) -> jax.Array:
    """``(E, 2)`` int32 rows of each edge's faces (face B :data:`NO_FACE` where none)."""
    return jnp.stack([scene.edges.row_a, scene.edges.row_b], axis=-1).astype(jnp.int32)


def _folds(p0, p1, qa, qb, has_b, viewpoint) -> jax.Array:
    """``(E,)`` bool: silhouette seen from ``viewpoint`` (both faces on one side of the
    plane through it and the edge), boundary or non-manifold edge: where the surface
    ends, seen from there."""
    m = jnp.cross(p0 - viewpoint, p1 - viewpoint)
    sa = jnp.sum(m * (qa - viewpoint), axis=-1)
    sb = jnp.sum(m * (qb - viewpoint), axis=-1)
    return ~has_b | (sa * sb >= 0)


def _creases(scene, p0, p1, qa, qb, has_b) -> jax.Array:
    """``(E,)`` bool: the shading jumps across the edge: two materials meet there, or,
    in a scene with lights, vertex normals differ or flat-shaded faces bend."""
    shading = scene.edge_shading
    if not scene.lights:  # the image is the albedo: normals do not show
        return has_b & shading.materials
    na = jnp.cross(p1 - p0, qa - p0)
    nb = jnp.cross(p1 - p0, qb - p0)
    size = jnp.linalg.norm(na, axis=-1) * jnp.linalg.norm(nb, axis=-1)
    bent = jnp.linalg.norm(jnp.cross(na, nb), axis=-1) > BENT * size
    return has_b & (shading.materials | shading.normals | (shading.flat & bent))


def _stratified_pick(key: jax.Array, weights: jax.Array, n: int):
    """``n`` stratified draws from the discrete distribution ``weights`` ``(E,)``: the index
    drawn, the position within its cell of the CDF in [0, 1), and the total weight."""
    cdf = jnp.cumsum(weights)
    total = cdf[-1]
    u = (jnp.arange(n, dtype=weights.dtype) + jax.random.uniform(key, (n,), weights.dtype)) / n
    target = u * total
    index = jnp.clip(jnp.searchsorted(cdf, target, side="right"), 0, weights.shape[0] - 1)
    before = cdf[index] - weights[index]
    local = jnp.clip(_safe_div(target - before, weights[index]), 0, 1)
    return index, local, total


def _clip_to_image(a: jax.Array, b: jax.Array, width: int, height: int):
    """Liang-Barsky: the parameter range ``[lo, hi]`` of segments ``a -> b`` ``(E, 2)``
    inside ``[0, width] x [0, height]`` (``lo > hi``: outside)."""
    d = b - a
    lo = jnp.zeros(a.shape[0], a.dtype)
    hi = jnp.ones(a.shape[0], a.dtype)
    for axis, size in ((0, width), (1, height)):
        for p, q in ((-d[:, axis], a[:, axis]), (d[:, axis], size - a[:, axis])):
            r = _safe_div(q, p)
            lo = jnp.where(p < 0, jnp.maximum(lo, r), lo)
            hi = jnp.where(p > 0, jnp.minimum(hi, r), hi)
            lo = jnp.where((p == 0) & (q < 0), 2, lo)  # parallel and outside
    return lo, hi


def _crossing_segments(scene, coords: jax.Array):
    """Ends ``(P, 3)`` of the segments where the scene's crossing pairs intersect, and
    whether they still do (two edge-triangle crossings)."""
    tri = coords.reshape(-1, 3, 3)
    pairs = scene.crossing_pairs
    points, valid = segment_points(tri[pairs[:, 0]], tri[pairs[:, 1]], xp=jnp)
    order = jnp.argsort(~valid, axis=1, stable=True)[:, :2]
    ends = jnp.take_along_axis(points, order[:, :, None], axis=1)
    ok = jnp.sum(valid, axis=1) >= 2
    return ends[:, 0], ends[:, 1], ok


def _seen(scene, origin: jax.Array, point: jax.Array) -> jax.Array:
    """``(N,)`` bool: nothing lies between ``origin`` ``(3,)`` and each of ``point``
    ``(N, 3)`` (before :data:`VISIBLE_BEFORE` of the way). A sample on an edge that is
    hidden, or on a receiver point in another shadow, has nothing to add; without this
    test, hidden fold edges just behind a visible contour would add."""
    fixed = jax.lax.stop_gradient
    origin, point = fixed(origin), fixed(point)
    rays = unchecked_rays(jnp.broadcast_to(origin, point.shape), point - origin, tmax=VISIBLE_BEFORE)
    return ~any_hit(fixed(scene.bvh), rays, scene.kernel)


def _projected_samples(scene, cam: Camera, key: jax.Array, n: int, p0, p1, qa, usable,
                       is_edge, rows) -> BoundarySamples:
    """``n`` points on the image of segments ``p0 -> p1`` ``(E, 3)`` where ``usable``,
    uniform along their total projected length clipped to the image and to the front
    of the camera. ``is_edge`` marks mesh edges whose faces (third vertex ``qa``) all
    lie on one side of the curve: their other side is what lies behind them. ``rows``
    ``(E, 2)``: the faces of each segment that is a mesh edge (:data:`NO_FACE` else)."""
    fixed = jax.lax.stop_gradient
    eye = cam.eye.astype(p0.dtype)
    # Clip to the part in front of the camera (depth >= NEAR_FRACTION of the far end).
    _, z0 = cam.project(fixed(p0))
    _, z1 = cam.project(fixed(p1))
    near = NEAR_FRACTION * jnp.maximum(z0, z1)
    cut = _safe_div(near - z0, z1 - z0)
    lam0 = jnp.where(z0 < near, cut, 0)
    lam1 = jnp.where(z1 < near, cut, 1)
    usable = usable & (jnp.maximum(z0, z1) > 0) & (lam0 < lam1)
    c0 = p0 + lam0[:, None] * (p1 - p0)
    c1 = p0 + lam1[:, None] * (p1 - p0)
    a, za = cam.project(fixed(c0))
    b, zb = cam.project(fixed(c1))
    mu0, mu1 = _clip_to_image(a, b, cam.width, cam.height)
    length = jnp.linalg.norm(b - a, axis=-1) * jnp.maximum(mu1 - mu0, 0)
    length = jnp.where(usable & jnp.isfinite(length), length, 0)

    index, local, total = _stratified_pick(key, length, n)
    mu = mu0[index] + local * (mu1[index] - mu0[index])
    # Image-space fraction mu to the fraction along the 3D segment (perspective).
    lam = _safe_div(mu * za[index], (1 - mu) * zb[index] + mu * za[index])
    lam = lam0[index] + lam * (lam1[index] - lam0[index])
    point = p0[index] + fixed(lam)[:, None] * (p1[index] - p0[index])
    xy, _ = cam.project(point)
    normal = _perp(fixed(b[index] - a[index]))
    seen = _seen(scene, eye, point)
    weight = jnp.where((total > 0) & (length[index] > 0) & seen, total / n, 0)
    # Which side face A covers: where its third vertex projects (a fold's two faces
    # project to the same side).
    third, _ = cam.project(fixed(qa[index]))
    side = jnp.sign(jnp.sum(normal * (third - fixed(xy)), axis=-1))
    faces_side = jnp.where(is_edge[index], side, 0)
    behind = jnp.linalg.norm(fixed(point) - fixed(eye), axis=-1)
    # A crease's or attached shadow's faces lie one on each side: face A's row first
    # where A lies behind the curve (along -normal), else face B's.
    rows = rows[index]
    swap = ~is_edge[index] & (side > 0)
    rows = jnp.where(swap[:, None], rows[:, ::-1], rows)
    zero = jnp.zeros_like(behind)
    return BoundarySamples(xy=xy, normal=normal, weight=fixed(weight), faces_side=faces_side,
                           behind=behind, rows=rows, light=jnp.full(n, -1, jnp.int32),
                           occluder=zero)


def _scene_coords(scene, *others) -> jax.Array:
    coords = scene.bvh.triangles.coords
    return coords.astype(jnp.result_type(coords.dtype, *(o.dtype for o in others)))


def primary_samples(scene, cam: Camera, key: jax.Array, n: int) -> BoundarySamples:
    """``n`` points on the image's primary-visibility curves (module docstring)."""
    coords = _scene_coords(scene, cam.eye)
    p0, p1, qa, qb, has_b = _edge_corners(scene, coords)
    fixed = jax.lax.stop_gradient
    folds = _folds(p0, p1, qa, qb, has_b, fixed(cam.eye.astype(coords.dtype)))
    # Shading creases that are not folds have faces on both sides: sampled off the curve
    # on both.
    creases = _creases(scene, *(fixed(x) for x in (p0, p1, qa, qb)), has_b)
    usable = folds | creases
    is_edge = folds
    rows = _edge_rows(scene)
    if scene.crossing_pairs.shape[0]:
        s0, s1, ok = _crossing_segments(scene, coords)
        p0, p1 = jnp.concatenate([p0, s0]), jnp.concatenate([p1, s1])
        qa = jnp.concatenate([qa, s0])
        usable = jnp.concatenate([usable, ok])
        is_edge = jnp.concatenate([is_edge, jnp.zeros(s0.shape[0], bool)])
        rows = jnp.concatenate([rows, jnp.full((s0.shape[0], 2), NO_FACE, rows.dtype)])
    return _projected_samples(scene, cam, key, n, p0, p1, qa, usable, is_edge, rows)


def terminator_samples(scene, cam: Camera, light_index: int, key: jax.Array, n: int) -> BoundarySamples:
    """``n`` points on the image of the edges where light ``light_index``'s attached
    shadow begins: silhouettes seen from the light that are neither silhouettes seen
    from the eye nor creases (those are primary curves already). Across such an edge one face is lit and
    the other faces away from the light or is shadowed by its neighbour; with smooth
    shading the lit side is not dark there, so the image jumps."""
    light = scene.lights[light_index].position
    coords = _scene_coords(scene, cam.eye, light)
    fixed = jax.lax.stop_gradient
    p0, p1, qa, qb, has_b = _edge_corners(scene, coords)
    from_light = _folds(p0, p1, qa, qb, has_b, fixed(light.astype(coords.dtype)))
    from_eye = _folds(p0, p1, qa, qb, has_b, fixed(cam.eye.astype(coords.dtype)))
    # Creases are primary curves too (their jump includes the light's).
    creases = _creases(scene, *(fixed(x) for x in (p0, p1, qa, qb)), has_b)
    usable = has_b & from_light & ~from_eye & ~creases
    return _projected_samples(scene, cam, key, n, p0, p1, qa, usable, jnp.zeros(p0.shape[0], bool),
                              _edge_rows(scene))


def _plane_point(light: jax.Array, through: jax.Array, tri: jax.Array) -> jax.Array:
    """Where the line from ``light`` through ``through`` ``(N, 3)`` meets the planes of
    triangles ``tri`` ``(N, 3, 3)``."""
    v0 = tri[:, 0]
    n = jnp.cross(tri[:, 1] - v0, tri[:, 2] - v0)
    d = through - light
    s = _safe_div(jnp.sum(n * (v0 - light), axis=-1), jnp.sum(n * d, axis=-1))
    return light + s[:, None] * d


def shadow_samples(scene, cam: Camera, light_index: int, key: jax.Array, n: int) -> BoundarySamples:
    """``n`` points on the image curves where light ``light_index``'s shadows end."""
    light = scene.lights[light_index].position
    coords = _scene_coords(scene, cam.eye, light)
    light = light.astype(coords.dtype)
    fixed = jax.lax.stop_gradient
    p0, p1, qa, qb, has_b = _edge_corners(scene, coords)
    usable = _folds(p0, p1, qa, qb, has_b, fixed(light))
    # Angular length seen from the light: the part of the edge across the line of sight
    # over the distance.
    mid = fixed(0.5 * (p0 + p1)) - fixed(light)
    span = fixed(p1 - p0)
    dist2 = jnp.sum(mid * mid, axis=-1)
    across = jnp.linalg.norm(jnp.cross(span, mid), axis=-1)
    angular = _safe_div(across, dist2)
    angular = jnp.where(usable & jnp.isfinite(angular), angular, 0)

    index, lam, total = _stratified_pick(key, angular, n)
    lam = fixed(lam)
    e0, e1 = p0[index], p1[index]
    edge_point = e0 + lam[:, None] * (e1 - e0)
    direction = fixed(edge_point - light)
    rays = unchecked_rays(jnp.broadcast_to(fixed(light), direction.shape), direction,
                          tmin=1 + SHADOW_SKIP)
    hits = closest_hit(fixed(scene.bvh), rays, scene.kernel)
    hit = hits.prim >= 0
    receiver = coords.reshape(-1, 3, 3)[jnp.where(hit, hits.row, 0)]

    def image_point(lam_, e0_, e1_, light_, receiver_, cam_):
        through = e0_ + lam_[:, None] * (e1_ - e0_)
        return cam_.project(_plane_point(light_, through, receiver_))

    xy, z = image_point(lam, e0, e1, light, receiver, cam)
    # Image length per unit of lam: the density's change of variables.
    still = jax.tree_util.tree_map(fixed, (e0, e1, light, receiver, cam))
    _, (dxy, _) = jax.jvp(lambda lam_: image_point(lam_, *still), (lam,), (jnp.ones_like(lam),))
    speed = jnp.linalg.norm(dxy, axis=-1)
    receiver_point = fixed(light) + fixed(hits.t)[:, None] * direction
    ok = hit & (z > 0) & (speed > 0) & jnp.isfinite(speed) & (angular[index] > 0)
    # The light reaches the edge point, and the camera sees the receiver point.
    seen_point = jnp.where(hit[:, None], receiver_point, 0)
    ok = ok & _seen(scene, light, edge_point) & _seen(scene, cam.eye, seen_point)
    density = _safe_div(angular[index], total)  # per unit lam
    weight = jnp.where(ok, _safe_div(speed, density) / n, 0)
    xy = jnp.where(ok[:, None], xy, 0)
    zero = jnp.zeros_like(weight)
    return BoundarySamples(xy=xy, normal=_perp(fixed(dxy)), weight=fixed(weight), faces_side=zero,
                           behind=zero, rows=jnp.full((n, 2), NO_FACE, jnp.int32),
                           light=jnp.full(n, light_index, jnp.int32),
                           occluder=jnp.where(ok, _safe_div(1.0, fixed(hits.t)), 0).astype(weight.dtype))


def side_rays(scene, cam: Camera, samples: BoundarySamples) -> Rays:
    """``2N`` camera rays: just behind (first ``N``) and just ahead of each sample.

    A side point lies :data:`SIDE_OFFSET_ULPS` ulps of the image's size off the curve.
    On the side of a mesh edge that its faces do not cover, the ray through that point
    is kept only where it finds a surface at the edge (within :data:`CONTACT_FRACTION`
    of its distance: a floor under an object); elsewhere that side is what lies behind
    the edge, seen by the ray through the sample itself from past the edge point on. So
    a contour crowded by other edges (a scan's small folds) is not counted twice where
    an offset point would cross the next edge. :func:`on_curve` then moves the sides a
    mesh edge's own faces cover onto the curve.
    """
    fixed = jax.lax.stop_gradient
    xy = fixed(samples.xy)
    eps = SIDE_OFFSET_ULPS * jnp.finfo(xy.dtype).eps * max(cam.width, cam.height)
    sign = jnp.asarray([-1, 1], xy.dtype)[:, None]  # behind, ahead
    rays = fixed(cam).rays_at((xy + eps * sign[..., None] * samples.normal).reshape(-1, 2))
    # The offset ray on the side the faces leave: does it find a surface at the edge?
    has_away = samples.faces_side != 0
    away_ray = fixed(cam).rays_at(xy - eps * samples.faces_side[:, None] * samples.normal)
    away_ray = unchecked_rays(away_ray.origins, away_ray.directions,
                              tmin=jnp.where(has_away, 0, EMPTY_TMIN).astype(xy.dtype),
                              tmax=jnp.where(has_away, jnp.inf, EMPTY_TMAX).astype(xy.dtype))
    found = closest_hit(fixed(scene.bvh), away_ray, scene.kernel)
    at_edge = found.t <= (1 + CONTACT_FRACTION) * samples.behind
    use_behind = ((samples.faces_side[None, :] * sign < 0) & ~at_edge[None, :]).reshape(-1)
    through = fixed(cam).rays_at(xy)
    directions = jnp.where(use_behind[:, None], jnp.tile(through.directions, (2, 1)), rays.directions)
    tmin = jnp.where(use_behind, BEHIND_FROM * jnp.tile(samples.behind, 2), 0)
    return unchecked_rays(rays.origins, directions, tmin=tmin.astype(xy.dtype))


def _barycentrics(coords: jax.Array, point: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``u, v`` ``(N,)`` of ``point`` ``(N, 3)`` projected into triangles ``coords``
    ``(N, 9)`` (``point = (1-u-v) v0 + u v1 + v v2``; 1/3 each for degenerate ones): the
    face feature of :func:`~jaxcast.kernels.closest_point_smooth` (signed sub-areas,
    accurate on slivers)."""
    face = jnp.full(point.shape[:1], kernels.FEATURE_FACE, jnp.int32)
    _, u, v = kernels.closest_point_smooth(point, coords, face)
    v0, v1, v2 = coords[:, 0:3], coords[:, 3:6], coords[:, 6:9]
    n = jnp.cross(v1 - v0, v2 - v0)
    area = jnp.sum(n * n, axis=-1) > 0
    return jnp.where(area, u, 1 / 3), jnp.where(area, v, 1 / 3)


def on_curve(scene, cam: Camera, samples: BoundarySamples, rays: Rays, hits: Hits):
    """``(rays, hits)`` of :func:`side_rays` with the sides a mesh edge's faces cover
    moved onto the curve: the hit becomes that side's face at the edge point (seen
    along the ray through the sample, barycentrics of the point on the face). A
    crease's or an attached shadow's two faces lie one on each side; a fold's both on
    one, and there the face its offset ray hit, if it is one of them, is the one seen.
    The side behind a fold is left as it is (it is seen through the sample already).

    The radiance on that side is then the face's at the curve, not
    :data:`SIDE_OFFSET_ULPS` into it. Along a contour the faces are seen nearly
    edge-on: a face at cosine ``c`` to the view is a sliver about ``c`` times its size
    wide in the image, across which smooth shading changes as fast as ``1 / c``, so a
    point a fixed distance in reads part of that change, which the interior term
    already counts (benchmarks/README.md measures what that costs on a scan). Where a
    fold's offset ray found another face (a crowded contour), the hit is kept.
    """
    fixed = jax.lax.stop_gradient
    xy = fixed(samples.xy)
    sign = jnp.asarray([-1, 1], xy.dtype)[:, None]  # behind, ahead (as side_rays)
    # A fold's faces cover one side: the offset ray tells which of them is seen there.
    fold_side = (samples.faces_side[None, :] * sign > 0).reshape(-1)
    rows = jnp.tile(samples.rows, (2, 1))
    own = fold_side & (hits.row >= 0) & jnp.any(hits.row[:, None] == rows, axis=-1)
    # A crease's or an attached shadow's faces lie one on each side (rows: behind,
    # ahead), each seen at the curve however thin it is in the image; the offset ray
    # may have crossed it.
    flanked = jnp.tile(samples.faces_side == 0, 2)
    side_row = jnp.concatenate([samples.rows[:, 0], samples.rows[:, 1]])
    flanked = flanked & (side_row != NO_FACE)
    triangles = fixed(scene.bvh).triangles
    geom, prim = triangles.split_prim(triangles.prim[jnp.where(flanked, side_row, 0)])
    hits = hits._replace(row=jnp.where(flanked, side_row, hits.row).astype(hits.row.dtype),
                         prim=jnp.where(flanked, prim, hits.prim).astype(hits.prim.dtype),
                         geom=jnp.where(flanked, geom, hits.geom).astype(hits.geom.dtype))
    own = own | flanked
    through = fixed(cam).rays_at(xy)
    origins = jnp.tile(through.origins, (2, 1)).astype(rays.origins.dtype)
    directions = jnp.tile(through.directions, (2, 1)).astype(rays.directions.dtype)
    behind = jnp.tile(samples.behind, 2).astype(hits.t.dtype)
    coords = hit_faces(fixed(scene.bvh), hits).astype(origins.dtype)
    u, v = _barycentrics(coords, origins + behind[:, None].astype(origins.dtype) * directions)
    hits = hits._replace(t=jnp.where(own, behind, hits.t),
                         u=jnp.where(own, u.astype(hits.u.dtype), hits.u),
                         v=jnp.where(own, v.astype(hits.v.dtype), hits.v))
    rays = unchecked_rays(jnp.where(own[:, None], origins, rays.origins),
                          jnp.where(own[:, None], directions, rays.directions),
                          tmin=rays.tmin, tmax=rays.tmax)
    return rays, hits


def cast_shadow_side_rays(scene, samples: BoundarySamples, rays: Rays, hits: Hits,
                          light_index: int, index) -> Rays:
    """``(C,)`` rays from light ``light_index`` towards the points that the side rays
    ``index`` (rows of :func:`side_rays`' ``2N``, on samples of that light's cast
    shadows) hit, stopping halfway between the edge that casts the shadow and the
    point: the light reaches a point where its ray hits nothing (an empty ray where the
    side ray hit nothing). The render traces them with its shadow rays, in one batch.

    A shadow ray of the render leaves from its point moved off the receiver towards the
    light (:func:`~jaxcast.query.spawn.spawn`, a few ulps of the coordinates): its decision
    is the one at that moved point, whose shadow line lies off the receiver's by the
    offset over the tangent of the angle between the receiver and the plane through
    the light and the edge. Where the light grazes the receiver (a fold's shadow on the
    surface next to it) that exceeds the side rays' distance from the curve
    (:data:`SIDE_OFFSET_ULPS`), and both sides would read the same. From the light, the
    decision is the one at the receiver point itself, on whichever side of the curve.
    """
    fixed = jax.lax.stop_gradient
    dtype = rays.origins.dtype
    light = fixed(scene.lights[light_index].position).astype(dtype)
    hit = hits.prim[index] >= 0
    t = jnp.where(hit, hits.t[index], 0).astype(dtype)
    point = fixed(rays.origins[index] + t[:, None] * rays.directions[index])
    occluder = jnp.tile(samples.occluder, 2)[index].astype(dtype)
    hit = hit & (occluder > 0)
    return unchecked_rays(jnp.broadcast_to(light, point.shape),
                          jnp.where(hit[:, None], point - light, 1),
                          tmin=jnp.where(hit, 0, EMPTY_TMIN).astype(dtype),
                          tmax=jnp.where(hit, (1 + occluder) / 2, EMPTY_TMAX).astype(dtype))


def boundary_term(samples: BoundarySamples, jump: jax.Array, width: int, height: int) -> jax.Array:
    """``(H, W, C)``: zero, with the derivative of the boundary term.

    ``jump`` ``(N, C)``: the integrand behind minus ahead of each sample (no gradient).
    """
    fixed = jax.lax.stop_gradient
    xy = samples.xy
    pixel = jnp.floor(fixed(xy)).astype(jnp.int32)
    inside = ((pixel[:, 0] >= 0) & (pixel[:, 0] < width) & (pixel[:, 1] >= 0)
              & (pixel[:, 1] < height) & (samples.weight > 0))
    xy = jnp.where(inside[:, None], xy, 0)
    motion = jnp.sum(samples.normal * (xy - fixed(xy)), axis=-1)
    w = jnp.where(inside[:, None], fixed(jump) * samples.weight[:, None], 0)
    index = jnp.where(inside, pixel[:, 1] * width + pixel[:, 0], 0)
    term = jnp.zeros((height * width, jump.shape[1]), w.dtype).at[index].add(w * motion[:, None])
    return term.reshape(height, width, -1)
