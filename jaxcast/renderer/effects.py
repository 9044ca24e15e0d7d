"""``jaxcast.renderer``: a ray-cast renderer whose compiled program holds only the effects
the scene calls for, and which is differentiable.

Passes, each present only when the scene's static structure asks for it (Python
decides while tracing, so an absent effect is not in the program at all, not masked):

=============  =======================================  ==========================
effect         present when                             rays traced
=============  =======================================  ==========================
primary        always                                   one per pixel
lights         ``len(scene.lights) > 0``                none (Lambert per light)
shadow         per light with ``shadows=True``          one any-hit per visible point
ao             ``ambient_occlusion=N``                  N any-hit per visible point
reflection     some material built with ``mirror > 0``  one per pixel seeing a mirror,
                                                        per bounce (compacted)
=============  =======================================  ==========================

Colour of a visible point with albedo ``a``, unit normal ``n`` facing the ray::

    diffuse = a * (ambient * ao + sum_lights I * max(0, n.l) / r**2 * visible)
    colour  = (1 - mirror) * diffuse + mirror * colour(reflected ray)

``ao`` is the fraction of AO rays (cosine-distributed about ``n``, up to
``scene.ao_distance``) that escape; it multiplies only the ambient term. Reflected hits
are shaded with lights, shadows and ambient, without AO (AO is a primary-only effect);
at the last bounce a mirror is shaded as if diffuse. Rays that hit nothing get
``scene.background``. The image is linear RGB, not clipped (clipping would cut
gradients); :func:`jaxcast.renderer.shading.to_uint8` clips and encodes for PNG.

**Compaction of shadow and AO rays.** An eager render (``render`` outside ``jit``)
reads which pixels see something and traces shadow and AO rays from those points only,
gathered into one batch (padded to :func:`jaxcast._shapes.batch_bucket` of their count,
so frames with similar counts share compiled programs) and scattered back. Each batch
goes to :func:`jaxcast.any_hit` as a concrete batch, which splits it over the cores
(:mod:`jaxcast.query.dispatch`), as it does the primary and reflection rays. Under
``jit`` every pixel has a slot (empty rays where nothing is seen); the image is the same
to within rounding.

**Compaction of mirror rays.** Reflection rays are gathered from the pixels whose
material has ``mirror > 0`` into a batch of ``capacity`` rays, traced, and scattered
back, so traversal work follows the number of mirror pixels. ``capacity`` is a static
shape, which needs a host decision: when ``render`` runs eagerly (the count is
concrete) it reads the count and rounds it up to :func:`jaxcast._shapes.batch_bucket`
of it (at most the pixel count; no pass at all when the count is 0), so a few shapes
are compiled once each. Under ``jax.jit``/``grad`` the count is a tracer: ``capacity`` is then
``mirror_capacity`` if given, else every pixel; unused slots hold empty rays that
finish at the first traversal step. Pixels beyond a too small ``mirror_capacity``
are shaded as diffuse. Scenes without mirror materials make no host decision at all:
``jax.jit(render)`` and ``jax.make_jaxpr`` trace them end to end.

**Gradients** flow to light positions and intensities, albedo, mirror weights,
background, ambient, camera pose and intrinsics (``cam.eye``, ``cam.rotation``, ``cam.K``) and
vertices (:meth:`Scene.refit`), through the smooth hit attributes of
:func:`jaxcast.closest_hit` and of the reflected rays (:func:`jaxcast.spawn` keeps the
hit point's gradient): the *interior* terms, exact inside triangles.

**Boundary terms** (``render(..., edge_samples=N)``): a pixel is the box filter of the
radiance over its square (``spp`` samples estimate it), and where the radiance jumps
along a curve that moves with the parameters, the pixel's derivative has a term on the
curve. With ``edge_samples > 0`` the derivative of ``image`` and ``alpha`` includes,
by edge sampling (:mod:`jaxcast.renderer.boundary`), the terms of primary visibility
(silhouettes and occlusion edges seen from the camera, edges of open meshes, the
segments where two triangles cross), of shading creases (two materials meeting; in a
lit scene also flat-shaded faces that bend and vertex normals that differ across an
edge), and of the shadows of point lights with ``shadows=True`` (the edges their
shadows are cast from, carried to the receivers, and the edges where attached shadows
begin); the forward values are unchanged. Still not differentiated: ambient-occlusion
visibility, silhouettes and shadow edges seen in a mirror, ``max(0, n.l)`` at the
terminator (continuous: its subgradient is 0 there, which is exact), and crossings of
triangles that did not cross when the scene was built (``Scene.crossing_pairs`` is
found once, on the host). Smooth shading of coarse meshes makes the image jump with the
motion itself where a face turns from the light (it switches from lit to shadowed
while its smooth normal still faces the light): the gradient is that of the pieces
between such jumps.
"""

from __future__ import annotations

import contextlib
import functools
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..query import Hits, closest_hit, any_hit
from ..query.hits import hit_faces
from ..query.dispatch import is_traced, num_threads
from ..rays import Camera, Rays, unchecked_rays
from ..query.normals import interpolate_corners
from ..query.spawn import spawn
from .._checks import check_int
from .._shapes import batch_bucket
from ..geometry import face_normal, normalized, unit_normal
from .boundary import (BoundarySamples, boundary_term, cast_shadow_side_rays, on_curve, primary_samples,
                       shadow_samples, side_rays, terminator_samples)
from .scene import Scene

__all__ = ["render", "render_rays", "RenderResult", "RenderStats", "EFFECTS"]

EFFECTS = ("primary", "shadow", "ao", "reflection", "boundary")
# Shadow rays run toward the light up to t = 1 (direction = light - point); stop just
# short so a light placed on a surface does not shadow itself.
SHADOW_TMAX = 1 - 1e-4
# Rays per chunk of pixel samples (render with spp > 1): bounds memory, so that 64 spp
# at 512 x 512 traces in 16 chunks.
CHUNK_RAYS = 1 << 20


class RenderStats(NamedTuple):
    """What a render traced.

    Attributes:
      rays: rays traced per effect (``primary, shadow, ao, reflection``): Python ints when
        rendered eagerly, int32 scalars under ``jit``. Rays from points that see nothing
        (or padding slots) are not counted.
      slots: ray slots allocated per effect (known while tracing; like every output, int32
        arrays when returned from ``jit``): above ``rays`` where batches keep a fixed
        shape (under ``jit``, points that see nothing; compaction padding), which costs
        about one traversal step per empty slot.
      seconds: wall time per effect (``primary, lights, shadow, ao, reflection``), only
        with ``render(..., profile=True)`` outside ``jit``; else empty.
    """

    rays: dict
    slots: dict
    seconds: dict


class RenderResult(NamedTuple):
    """Output of :func:`render` for an ``H x W`` camera.

    Every field is the box filter of the pixel's samples (one sample, the pixel
    centre, by default; ``spp`` stratified samples with a ``key``).

    Attributes:
      image: ``(H, W, 3)`` linear RGB: the mean of the samples' colours.
      depth: ``(H, W)`` distance from the eye to the visible point: the mean over the
        samples that hit something (a partly covered pixel gives the depth of its
        covered part); ``inf`` where none does.
      normal: ``(H, W, 3)`` unit normal the point is shaded with, turned toward the
        camera: interpolated vertex normals for meshes with ``vertex_normals`` (smooth
        shading), else the face's geometric normal; the normalized mean over the
        samples that hit; 0 where none does.
      albedo: ``(H, W, 3)`` material albedo of the visible point, the background colour
        for samples that miss; the mean over all samples.
      stats: :class:`RenderStats`.
      alpha: ``(H, W)`` the fraction of the pixel's samples that hit geometry (0 or 1
        with one sample).
    """

    image: jax.Array
    depth: jax.Array
    normal: jax.Array
    albedo: jax.Array
    stats: RenderStats
    alpha: jax.Array


class Surface(NamedTuple):
    """Visible points of a batch of rays, ``(K,)`` / ``(K, 3)`` arrays."""

    hit: jax.Array
    point: jax.Array
    normal: jax.Array  # unit, facing the incoming ray
    albedo: jax.Array
    mirror: jax.Array
    direction: jax.Array  # the incoming ray's direction


def _concrete(x: Any):
    """``x`` as NumPy if its value is known now (eager, not traced), else ``None``."""
    if isinstance(x, jax.core.Tracer):
        return None
    try:
        return np.asarray(x)
    except (jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
        return None


class _Recorder:
    """Ray counts and (optionally) times per effect."""

    def __init__(self, profile: bool):
        self.profile = profile
        self.rays = {e: 0 for e in EFFECTS}
        self.slots = {e: 0 for e in EFFECTS}
        self.seconds: dict[str, float] = {}

    def count(self, effect: str, traced: jax.Array, slots: int) -> None:
        self.rays[effect] = self.rays[effect] + traced
        self.slots[effect] += int(slots)

    @contextlib.contextmanager
    def timed(self, effect: str, outputs: list):
        """Times the block when profiling; the block appends what it computed to
        ``outputs`` so the wait covers the work (JAX dispatches asynchronously)."""
        if not self.profile:
            yield
            return
        start = time.perf_counter()
        yield
        jax.block_until_ready(outputs)
        self.seconds[effect] = self.seconds.get(effect, 0.0) + time.perf_counter() - start


# --- passes (each jitted on its own so that an eager render compiles small programs and
# can be timed per effect; under an outer jit they simply inline) ----------------------
@jax.jit
def _surface(scene: Scene, rays: Rays, hits: Hits) -> Surface:
    hit = hits.prim >= 0
    face = jnp.where(hit, scene.bvh.triangles.global_prim(hits.geom, hits.prim), 0)
    coords = hit_faces(scene.bvh, hits)
    dtype = jnp.result_type(coords.dtype, rays.origins.dtype)
    coords = coords.astype(dtype)
    v0, v1, v2 = coords[:, 0:3], coords[:, 3:6], coords[:, 6:9]
    n = normalized(jnp.cross(v1 - v0, v2 - v0))
    d = rays.directions.astype(dtype)
    n = jnp.where(jnp.sum(n * d, axis=-1, keepdims=True) > 0, -n, n)  # two-sided
    if scene.corner_normals is not None:
        # Smooth shading: interpolated vertex normals, turned to the geometric normal's
        # side (the one facing the ray).
        smooth = interpolate_corners(scene.corner_normals.astype(dtype), hits, face)
        smooth = jnp.where(jnp.sum(smooth * n, axis=-1, keepdims=True) < 0, -smooth, smooth)
        n = jnp.where(jnp.sum(smooth * smooth, axis=-1, keepdims=True) > 0, smooth, n)
    t = jnp.where(hit, hits.t, 0).astype(dtype)  # no inf * 0 in values or gradients
    point = rays.origins.astype(dtype) + t[:, None] * d
    material = jnp.where(hit, hits.geom, 0)
    albedo = jnp.stack([m.albedo for m in scene.materials]).astype(dtype)[material]
    mirror = jnp.stack([m.mirror for m in scene.materials]).astype(dtype)[material]
    zero = jnp.zeros_like(mirror)
    return Surface(hit=hit, point=point, normal=jnp.where(hit[:, None], n, 0), albedo=albedo,
                   mirror=jnp.where(hit, mirror, zero), direction=d)


@jax.jit
def _irradiance(scene: Scene, surface: Surface) -> jax.Array:
    """``(L, K)`` unshadowed Lambert irradiance of each light at each point."""
    out = []
    for light in scene.lights:
        to_light = light.position.astype(surface.point.dtype) - surface.point
        r2 = jnp.maximum(jnp.sum(to_light * to_light, axis=-1), jnp.finfo(to_light.dtype).tiny)
        cos = jnp.sum(surface.normal * to_light, axis=-1) * jax.lax.rsqrt(r2)
        out.append(light.intensity * jnp.maximum(cos, 0) / r2)
    return jnp.stack(out)


def _rows_where(known: np.ndarray, size: int | None = None) -> jax.Array:
    """``(C,)`` int32 rows where the concrete mask ``known`` ``(K,)`` holds, padded with
    ``K`` (no row) up to ``size`` (default :func:`jaxcast._shapes.batch_bucket` of their
    count, so frames with similar counts share compiled programs).

    The rows are dealt round-robin over :func:`jaxcast.query.dispatch.num_threads`
    (row ``j`` to hand ``j % T``, hands one after the other): the queries split an eager
    batch into that many contiguous slices, one per core, and each slice then holds
    points from the whole image rather than, say, its top half, which costs less or
    more to trace than the bottom."""
    rows = np.flatnonzero(known)
    hands = num_threads()
    if hands > 1:
        rows = np.concatenate([rows[j::hands] for j in range(hands)])
    index = np.full(batch_bucket(rows.size) if size is None else size, known.shape[0], np.int32)
    index[:rows.size] = rows
    return jnp.asarray(index)


def _visible_rows(hit: jax.Array) -> jax.Array | None:
    """The rows a secondary pass traces from: for a concrete ``hit`` mask (an eager
    render) the rows that hit (:func:`_rows_where`; an empty array when none does); for
    a traced mask ``None``: every row (fixed shapes)."""
    known = _concrete(hit)
    if known is None:
        return None
    if not known.any():
        return jnp.zeros((0,), jnp.int32)
    return _rows_where(known)


def _select(rays: Rays, hits: Hits, surface: Surface, index: jax.Array | None):
    """``rays, hits, surface`` at rows ``index`` (``(C,)``; ``>= K`` marks an unused
    slot, made a miss); all rows for ``index=None``."""
    if index is None:
        return rays, hits, surface
    k = surface.hit.shape[0]
    valid = index < k
    take = lambda x: x[jnp.minimum(index, k - 1)]  # noqa: E731
    rays, hits, surface = (jax.tree_util.tree_map(take, x) for x in (rays, hits, surface))
    return (rays, hits._replace(prim=jnp.where(valid, hits.prim, -1)),
            surface._replace(hit=surface.hit & valid))


def _scattered(index: jax.Array | None, values: jax.Array, k: int, fill) -> jax.Array:
    """``(K, ...)``: ``values`` of rows ``index`` put back in place, ``fill`` elsewhere;
    ``values`` itself for ``index=None``."""
    if index is None:
        return values
    return jnp.full((k,) + values.shape[1:], fill, values.dtype).at[index].set(values, mode="drop")


@functools.partial(jax.jit, static_argnames=("light_index",))
def _shadow_rays(scene: Scene, rays: Rays, hits: Hits, surface: Surface, index: jax.Array | None,
                 light_index: int) -> Rays:
    """Rays from the points ``index`` toward light ``light_index`` (direction ``light -
    point``, so ``t = 1`` is the light); empty rays where there is no point."""
    rays, hits, surface = _select(rays, hits, surface, index)
    light = scene.lights[light_index]
    to_light = jax.lax.stop_gradient(light.position.astype(surface.point.dtype) - surface.point)
    return spawn(rays, hits, jnp.where(surface.hit[:, None], to_light, 1), scene.bvh,
                 tmax=SHADOW_TMAX)


def _joined(batches: list) -> Rays:
    """The rays of ``batches`` one after another."""
    if len(batches) == 1:
        return batches[0]
    return unchecked_rays(*(jnp.concatenate([getattr(r, f) for r in batches])
                            for f in ("origins", "directions", "tmin", "tmax")))


@functools.partial(jax.jit, static_argnames=("k",))
def _unblocked(index: jax.Array | None, blocked: jax.Array, k: int) -> jax.Array:
    """``(K,)`` bool: no hit on the shadow ray of each point (True where none was traced)."""
    return _scattered(index, ~blocked, k, True)


def _frames(n: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Two unit tangents completing ``n`` ``(K, 3)`` to an orthonormal frame."""
    helper = jnp.where((jnp.abs(n[:, 0]) < 0.9)[:, None], jnp.asarray([1.0, 0, 0], n.dtype),
                       jnp.asarray([0, 1.0, 0], n.dtype))
    t = normalized(jnp.cross(helper, n))
    return t, jnp.cross(n, t)


def _ao_pattern(seed: int, k: int, samples: int, dtype: Any) -> jax.Array:
    """``(K, samples, 2)`` uniform numbers of the AO directions: a fixed pattern per
    scene (``ao_seed``) and pixel, so renders are reproducible, finite differences see
    the same samples, and compaction does not change them."""
    return jax.random.uniform(jax.random.PRNGKey(seed), (k, samples, 2), dtype)


# Eager renders draw the pattern once per (seed, pixels, samples, dtype), in a program of
# its own: fused into the gather of the visible points' rows, XLA drew it again per row.
_stored_ao_pattern = functools.lru_cache(maxsize=2)(
    jax.jit(_ao_pattern, static_argnums=(0, 1, 2, 3)))


def _ao_rays(scene: Scene, rays: Rays, hits: Hits, surface: Surface,
             index: jax.Array | None) -> Rays:
    """``scene.ambient_occlusion`` cosine-distributed rays about the normal of each point
    ``index`` (point-major), up to ``scene.ao_distance``; empty where there is no point."""
    k, dtype = surface.point.shape[0], surface.point.dtype
    args = (scene.ao_seed, k, scene.ambient_occlusion, np.dtype(dtype))
    xi = _ao_pattern(*args) if index is None else _stored_ao_pattern(*args)
    return _ao_rays_of(scene, rays, hits, surface, index, xi)


@jax.jit
def _ao_rays_of(scene: Scene, rays: Rays, hits: Hits, surface: Surface,
                index: jax.Array | None, xi: jax.Array) -> Rays:
    """:func:`_ao_rays` with the pattern ``xi`` ``(K, samples, 2)`` given."""
    samples = scene.ambient_occlusion
    if index is not None:
        xi = xi[jnp.minimum(index, xi.shape[0] - 1)]
    rays, hits, surface = _select(rays, hits, surface, index)
    c = surface.point.shape[0]
    n = jax.lax.stop_gradient(jnp.where(surface.hit[:, None], surface.normal,
                                        jnp.asarray([0, 0, 1.0], surface.normal.dtype)))
    tangent, bitangent = _frames(n)
    r, phi = jnp.sqrt(xi[..., 0]), 2 * jnp.pi * xi[..., 1]
    z = jnp.sqrt(jnp.maximum(1 - xi[..., 0], 0))
    local = (r * jnp.cos(phi), r * jnp.sin(phi), z)
    dirs = (local[0][..., None] * tangent[:, None] + local[1][..., None] * bitangent[:, None]
            + local[2][..., None] * n[:, None])  # (C, samples, 3)
    # spawn moves an origin off the surface to the side of the geometric normal its
    # direction points to, and depends on the direction only through that side: spawn
    # each point twice, once per side, and give each sample the origin of its side.
    dtype = jnp.result_type(rays.origins.dtype, scene.bvh.triangles.coords.dtype)
    tri = jax.lax.stop_gradient(hit_faces(scene.bvh, hits).astype(dtype))
    geometric, degenerate = unit_normal(face_normal(tri[:, 0:3], tri[:, 3:6], tri[:, 6:9]))
    d_in = jax.lax.stop_gradient(rays.directions.astype(dtype))
    # spawn's own stand-in where a triangle has no normal: back against the incoming ray.
    geometric = jnp.where(degenerate[:, None],
                          -d_in / jnp.linalg.norm(d_in, axis=-1, keepdims=True), geometric)
    front, back = (spawn(rays, hits, jnp.where(surface.hit[:, None], side, 1), scene.bvh,
                         tmax=scene.ao_distance) for side in (geometric, -geometric))
    below = jnp.sum(geometric[:, None] * dirs.astype(dtype), axis=-1) < 0  # (C, samples)
    origins = jnp.where(below[..., None], back.origins[:, None], front.origins[:, None])
    rep = lambda x: jnp.repeat(x, samples, axis=0)  # noqa: E731
    return unchecked_rays(origins.reshape(c * samples, 3),
                          jnp.where(rep(surface.hit)[:, None], dirs.reshape(c * samples, 3), 1),
                          rep(front.tmin), rep(front.tmax))


@functools.partial(jax.jit, static_argnames=("k", "dtype"))
def _escaped(index: jax.Array | None, blocked: jax.Array, k: int, dtype: Any) -> jax.Array:
    """``(K,)`` fraction of each point's AO rays that escape (1 where none was traced)."""
    c = index.shape[0] if index is not None else k
    blocked = blocked.reshape(c, -1)
    return _scattered(index, 1 - jnp.mean(blocked.astype(dtype), axis=-1), k, 1)


@jax.jit
def _diffuse(scene: Scene, surface: Surface, irradiance: jax.Array | None,
             visible: jax.Array | None, ao: jax.Array | None) -> jax.Array:
    """``(K, 3)``: Lambert colour, background where nothing is hit."""
    dtype = surface.point.dtype
    ambient = scene.ambient if scene.ambient is not None else (0.1 if scene.lights else 1.0)
    light = jnp.full(surface.hit.shape, ambient, dtype)
    if ao is not None:
        light = light * ao
    if irradiance is not None:
        if visible is not None:
            irradiance = irradiance * visible.astype(dtype)
        light = light + jnp.sum(irradiance, axis=0)
    color = surface.albedo * light[:, None]
    return jnp.where(surface.hit[:, None], color, scene.background.astype(dtype))


@jax.jit
def _reflection_rays(scene: Scene, rays: Rays, hits: Hits, surface: Surface,
                     index: jax.Array) -> Rays:
    """Mirror-reflected rays of the points ``index`` (``(C,)``; ``>= K`` marks an unused
    slot: an empty ray)."""
    rays, hits, surface = _select(rays, hits, surface, index)
    d, n = surface.direction, surface.normal
    reflected = d - 2 * jnp.sum(d * n, axis=-1, keepdims=True) * n
    reflected = jnp.where(surface.hit[:, None], reflected, 1)
    return spawn(rays, hits, reflected, scene.bvh)


@jax.jit
def _mirrored(color: jax.Array, surface: Surface, index: jax.Array,
              reflected: jax.Array) -> jax.Array:
    """``(K, 3)``: ``color`` blended with the colours ``reflected`` of the reflection
    rays of points ``index`` by their mirror weight (pixels without one keep ``color``)."""
    k = color.shape[0]
    gathered = jnp.zeros_like(color).at[index].set(reflected, mode="drop")
    traced = jnp.zeros((k,), bool).at[index].set(True, mode="drop")
    m = jnp.where(traced, surface.mirror, 0)[:, None]
    return (1 - m) * color + m * gathered


def _mirror_capacity(mask: jax.Array, mirror_capacity: int | None) -> int | None:
    """Static size of the reflection batch (see the module docstring); ``None``: skip."""
    k = int(mask.shape[0])
    known = _concrete(mask)
    if known is None:
        return min(int(mirror_capacity), k) if mirror_capacity is not None else k
    count = int(known.sum())
    if count == 0:
        return None
    return min(batch_bucket(count), k)


def _shade(scene: Scene, rays: Rays, hits: Hits, bounces_left: int, primary: bool,
           rec: _Recorder, mirror_capacity: int | None, from_light: dict | None = None):
    """``(K, 3)`` colour of rays with closest ``hits``, and their :class:`Surface`.

    ``from_light`` maps a light's index to ``(rows (C,), rays (C,))``: those points'
    visibility of that light is decided by rays of its own (from the light to the sides
    of its cast shadows' edge samples: lit where they hit nothing) in place of their
    shadow rays; they are traced in the shadow rays' batch.

    Shadow and AO rays leave only from visible points: an eager render gathers those
    into a batch (:func:`_visible_rows`) that the queries split over the cores
    (:func:`jaxcast.query.dispatch.dispatch`) and scatters the answers back; under
    ``jit`` every point has its slot (rays of points that see nothing are empty).
    """
    out: list = []
    with rec.timed("primary" if primary else "reflection", out):
        surface = _surface(scene, rays, hits)
        out.append(surface)
    k = surface.hit.shape[0]
    visible_points = jnp.sum(surface.hit, dtype=jnp.int32)
    shadowing = [i for i, light in enumerate(scene.lights) if light.shadows]
    ao_samples = scene.ambient_occlusion if primary else None
    index = _visible_rows(surface.hit) if shadowing or ao_samples else None
    traced = k if index is None else int(index.shape[0])  # slots per point's ray

    irradiance = visible = ao = None
    if scene.lights:
        with rec.timed("lights", out):
            irradiance = _irradiance(scene, surface)
            out.append(irradiance)
        if shadowing:
            with rec.timed("shadow", out):
                rows = [jnp.ones((k,), bool)] * len(scene.lights)
                for i in shadowing:
                    batch = [_shadow_rays(scene, rays, hits, surface, index, light_index=i)] if traced else []
                    own = from_light.get(i) if from_light else None
                    if own is not None:
                        batch.append(own[1])
                    if batch:
                        # One traversal for the light's every ray.
                        blocked = any_hit(scene.bvh, _joined(batch), scene.kernel)
                        if traced:
                            rows[i] = _unblocked(index, blocked[:traced], k)
                        if own is not None:
                            rows[i] = rows[i].at[own[0]].set(~blocked[traced:])
                    rec.count("shadow", visible_points, traced)
                visible = jnp.stack(rows)
                out.append(visible)
    if ao_samples:
        with rec.timed("ao", out):
            ao = jnp.ones((k,), surface.point.dtype)
            if traced:
                blocked = any_hit(scene.bvh, _ao_rays(scene, rays, hits, surface, index),
                                  scene.kernel)
                ao = _escaped(index, blocked, k, surface.point.dtype)
            out.append(ao)
        rec.count("ao", visible_points * ao_samples, traced * ao_samples)
    with rec.timed("lights" if scene.lights else "primary", out):
        color = _diffuse(scene, surface, irradiance, visible, ao)
        out.append(color)

    if scene.has_mirrors and bounces_left > 0:
        mask = surface.hit & (surface.mirror > 0)
        capacity = _mirror_capacity(mask, mirror_capacity)
        if capacity is not None:
            refl_out: list = []
            with rec.timed("reflection", refl_out):
                known = _concrete(mask)
                index = (jnp.nonzero(mask, size=capacity, fill_value=k)[0] if known is None
                         else _rows_where(known, capacity))
                new_rays = _reflection_rays(scene, rays, hits, surface, index)
                new_hits = closest_hit(scene.bvh, new_rays, scene.kernel)
                refl_out.append(new_hits)
            rec.count("reflection", jnp.sum(index < k, dtype=jnp.int32), capacity)
            reflected, _ = _shade(scene, new_rays, new_hits, bounces_left - 1, False, rec,
                                  mirror_capacity)
            color = _mirrored(color, surface, index, reflected)
    return color, surface


def _check_scene(scene: Any) -> None:
    if not isinstance(scene, Scene):
        raise ValueError(f"scene must be a jaxcast.Scene, got {type(scene).__name__}")


def _finish_counts(rec: _Recorder) -> dict:
    known = {e: _concrete(v) for e, v in rec.rays.items()}
    if all(v is not None for v in known.values()):
        return {e: int(v) for e, v in known.items()}
    return {e: jnp.asarray(v, jnp.int32) for e, v in rec.rays.items()}


def render_rays(scene: Scene, rays: Rays, *, profile: bool = False,
                mirror_capacity: int | None = None):
    """Render arbitrary rays: ``(color (N, 3), depth (N,), normal (N, 3), albedo (N, 3),
    stats)``. :func:`render` is this for one camera; the command line renders tiles."""
    _check_scene(scene)
    if not isinstance(rays, Rays):
        raise ValueError(f"rays must be a jaxcast.Rays, got {type(rays).__name__}")
    if mirror_capacity is not None:
        check_int("mirror_capacity", mirror_capacity)
    return _render_hits(scene, rays, None, profile, mirror_capacity)


def _render_hits(scene: Scene, rays: Rays, adjust, profile: bool, mirror_capacity: int | None,
                 from_light=None):
    """:func:`render_rays`, with ``adjust(rays, hits) -> (rays, hits)`` (or ``None``)
    applied to the primary hits before shading, and ``from_light(rays, hits)`` (or
    ``None``) giving :func:`_shade`'s ``from_light`` rays."""
    rec = _Recorder(profile)
    out: list = []
    with rec.timed("primary", out):
        hits = closest_hit(scene.bvh, rays, scene.kernel)
        if adjust is not None:
            rays, hits = adjust(rays, hits)
        out.append(hits)
    rec.count("primary", rays.count, rays.count)
    own_rays = from_light(rays, hits) if from_light is not None else None
    color, surface = _shade(scene, rays, hits, scene.max_bounces, True, rec, mirror_capacity,
                            own_rays)
    depth = jnp.where(surface.hit, hits.t, jnp.inf)
    albedo = jnp.where(surface.hit[:, None], surface.albedo,
                       scene.background.astype(surface.albedo.dtype))
    stats = RenderStats(rays=_finish_counts(rec), slots=dict(rec.slots), seconds=rec.seconds)
    return color, depth, surface.normal, albedo, stats


def _check_key(key: Any, spp: int, edge_samples: int) -> None:
    if key is None:
        if spp > 1 or edge_samples > 0:
            raise ValueError(
                "key must be a jax.random key when spp > 1 or edge_samples > 0 (it draws the "
                "pixel jitter and the edge samples): pass e.g. key=jax.random.key(0)")
        return
    dtype = getattr(key, "dtype", None)
    typed = dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key)
    raw = dtype == jnp.uint32 and tuple(getattr(key, "shape", ())) == (2,)
    if not (typed or raw):
        raise ValueError(f"key must be a jax.random key (jax.random.key(seed)), got {key!r}")


def _strata(spp: int) -> tuple[int, int]:
    """Rows and columns of the jittered grid of ``spp`` samples: as square as divides."""
    rows = max(d for d in range(1, int(np.sqrt(spp)) + 1) if spp % d == 0)
    return rows, spp // rows


def _chunk_samples(spp: int, pixels: int) -> int:
    """Samples per pixel traced in one chunk: the largest divisor of ``spp`` that keeps
    a chunk within :data:`CHUNK_RAYS` rays (at least 1)."""
    fits = [d for d in range(1, spp + 1) if spp % d == 0 and d * pixels <= CHUNK_RAYS]
    return max(fits) if fits else 1


def _sample_points(cam: Camera, key: jax.Array, chunk: jax.Array, per_chunk: int,
                   spp: int) -> jax.Array:
    """``(H * W * per_chunk, 2)`` image points of samples ``chunk * per_chunk ...`` of each
    pixel (pixel-major): cell ``s`` of the pixel's jittered grid, uniform within it."""
    rows, cols = _strata(spp)
    dtype = cam.eye.dtype
    s = chunk * per_chunk + jnp.arange(per_chunk)
    cell = jnp.stack([s % cols, s // cols], axis=-1).astype(dtype)  # (per_chunk, 2)
    u = jax.random.uniform(jax.random.fold_in(key, chunk), (cam.height, cam.width, per_chunk, 2), dtype)
    j = jnp.arange(cam.width, dtype=dtype)[None, :, None]
    i = jnp.arange(cam.height, dtype=dtype)[:, None, None]
    x = j + (cell[:, 0] + u[..., 0]) / cols
    y = i + (cell[:, 1] + u[..., 1]) / rows
    return jnp.stack([x, y], axis=-1).reshape(-1, 2)


def _sum_samples(color, depth, normal, albedo, per_chunk: int):
    """Per-pixel sums over a chunk's samples: colour, albedo, normal and depth of the
    samples that hit, and their count."""
    hit = jnp.isfinite(depth)
    split = lambda x: x.reshape((-1, per_chunk) + x.shape[1:])  # noqa: E731
    hit_ = split(hit)
    return (split(color).sum(1), split(albedo).sum(1),
            jnp.where(hit_[..., None], split(normal), 0).sum(1),
            jnp.where(hit_, split(depth), 0).sum(1), hit_.sum(1, dtype=jnp.int32))


def _render_samples(scene: Scene, cam: Camera, key: jax.Array, spp: int, profile: bool,
                    mirror_capacity: int | None):
    """Box-filtered fields of ``spp`` jittered samples per pixel, traced in chunks of at
    most :data:`CHUNK_RAYS` rays: a Python loop when eager, ``lax.scan`` when traced."""
    pixels = cam.width * cam.height
    per_chunk = _chunk_samples(spp, pixels)
    chunks = spp // per_chunk

    def one(chunk):
        xy = _sample_points(cam, key, chunk, per_chunk, spp)
        *fields, stats = render_rays(scene, cam.rays_at(xy), profile=profile,
                                     mirror_capacity=mirror_capacity)
        return _sum_samples(*fields, per_chunk), stats

    if chunks == 1 or not is_traced((scene, cam, key)):
        sums, rays, slots, seconds = None, {}, {}, {}
        for c in range(chunks):
            part, stats = one(c)
            sums = part if sums is None else tuple(a + b for a, b in zip(sums, part))
            for total, new in ((rays, stats.rays), (slots, stats.slots), (seconds, stats.seconds)):
                for e, v in new.items():
                    total[e] = total.get(e, 0) + v
        return sums, RenderStats(rays=rays, slots=slots, seconds=seconds)

    def body(carry, c):
        part, st = one(c)
        return tuple(a + b for a, b in zip(carry, part)), {e: jnp.asarray(v, jnp.int32)
                                                           for e, v in st.rays.items()}

    first, first_stats = one(0)
    sums, rays = jax.lax.scan(body, first, jnp.arange(1, chunks))
    rays = {e: jnp.asarray(first_stats.rays[e], jnp.int32) + jnp.sum(v) for e, v in rays.items()}
    # Slots are static: the same in every chunk.
    return sums, RenderStats(rays=rays, slots={e: chunks * v for e, v in first_stats.slots.items()},
                             seconds={})


def _boundary(scene: Scene, cam: Camera, key: jax.Array, edge_samples: int,
              mirror_capacity: int | None):
    """``(term (H, W, 4), rays traced, ray slots)``: zero, with the derivative of the
    image's and alpha's boundary terms (:mod:`jaxcast.renderer.boundary`)."""
    if scene.edges.row_a.shape[0] == 0:  # every triangle degenerate: no curve to sample
        return jnp.zeros((cam.height, cam.width, 4), cam.eye.dtype), 0, 0
    fixed = jax.lax.stop_gradient
    still = fixed(scene)
    shadowing = [i for i, light in enumerate(scene.lights) if light.shadows]
    # Half the samples to the lights' shadow edges, each light's share half to the
    # edges its shadows are cast from and half to where its attached shadows begin.
    per_light = edge_samples // (2 * len(shadowing)) if shadowing else 0
    cast = per_light // 2
    keys = jax.random.split(key, 1 + 2 * len(shadowing))
    n = edge_samples
    parts = [primary_samples(scene, cam, keys[0], edge_samples - per_light * len(shadowing))]
    cast_rows = {}  # light: rows of its cast-shadow samples' side rays (of 2n)
    for j, i in enumerate(shadowing):
        if cast:
            start = sum(p.weight.shape[0] for p in parts)
            cast_rows[i] = np.r_[start:start + cast, n + start:n + start + cast].astype(np.int32)
            parts.append(shadow_samples(scene, cam, i, keys[1 + 2 * j], cast))
        if per_light - cast:
            parts.append(terminator_samples(scene, cam, i, keys[2 + 2 * j], per_light - cast))
    samples = BoundarySamples(*(jnp.concatenate(x) for x in zip(*parts)))

    def from_light(rays, hits):
        # Whether the light reaches each side of a cast shadow is traced from the light.
        return {i: (rows, cast_shadow_side_rays(still, samples, rays, hits, i, rows))
                for i, rows in cast_rows.items()}

    # The side a mesh edge's faces cover is shaded on the curve itself (on_curve).
    color, depth, _, _, stats = _render_hits(
        still, side_rays(still, cam, samples),
        lambda rays, hits: on_curve(still, cam, samples, rays, hits), False, mirror_capacity,
        from_light)
    f = jnp.concatenate([color, jnp.isfinite(depth)[:, None].astype(color.dtype)], axis=1)
    term = boundary_term(samples, f[:n] - f[n:], cam.width, cam.height)
    # Per sample: a visibility ray and a look at the side its edge's faces leave; per
    # cast-shadow sample one more visibility ray, a closest hit from the light and a
    # ray from the light to each side.
    from_lights = 2 * edge_samples + 4 * cast * len(shadowing)
    return term, sum(stats.rays.values()) + from_lights, sum(stats.slots.values()) + from_lights


def _check_render(scene: Any, cam: Any, spp: Any, key: Any, edge_samples: Any) -> tuple[int, int]:
    """:func:`render`'s argument checks; returns ``(spp, edge_samples)``."""
    _check_scene(scene)
    if not isinstance(cam, Camera):
        raise ValueError(f"cam must be a jaxcast.Camera, got {type(cam).__name__}")
    check_int("cam.width", cam.width)
    check_int("cam.height", cam.height)
    k = _concrete(cam.K)
    if k is not None and (k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] == 0
                          or k[1, 1] == 0):
        raise ValueError(f"cam.K must be a finite 3x3 matrix with non-zero focal lengths, got {k.tolist()}")
    spp = check_int("spp", spp, 1)
    edge_samples = check_int("edge_samples", edge_samples, 0)
    _check_key(key, spp, edge_samples)
    return spp, edge_samples


def render(scene: Scene, cam: Camera, *, spp: int = 1, key: Any = None, edge_samples: int = 0,
           profile: bool = False, mirror_capacity: int | None = None) -> RenderResult:
    """Render ``scene`` through camera ``cam`` (``H = cam.height``, ``W = cam.width``).

    Args:
      scene: a :class:`jaxcast.Scene`; its static structure decides the passes.
      cam: a :class:`jaxcast.Camera`.
      spp: samples per pixel (static), on a jittered grid over the pixel's square
        (``rows x cols = spp``, as square as divides) and box-filtered. ``spp=1`` with
        ``key=None`` traces the pixel centre. Traced in chunks of at most
        :data:`CHUNK_RAYS` rays, so memory stays bounded.
      key: a ``jax.random`` key for the jitter and the edge samples; required when
        ``spp > 1`` or ``edge_samples > 0``.
      edge_samples: points sampled on visibility edges per call (static; 0: the
        gradient has the interior terms only). With ``edge_samples > 0`` the values are
        unchanged and derivatives of ``image`` and ``alpha`` (``grad``, ``vjp``,
        ``jvp``) with respect to vertices (:meth:`Scene.refit`), light positions and the
        camera include the boundary terms of silhouettes, occlusion edges, edges of
        open meshes, triangle-triangle intersections and the shadow edges of point
        lights with ``shadows=True``: an unbiased estimate of the derivative of the
        box-filtered image (see :mod:`jaxcast.renderer.boundary`). Half the samples go
        to the shadow edges when some light casts shadows (split evenly between those
        lights, and for each between cast and attached shadows), the rest to primary
        visibility and shading creases.
      profile: record wall time per effect in ``stats.seconds`` (blocks after each pass;
        only outside ``jit``).
      mirror_capacity: static size of the reflection batch under ``jit``/``grad``
        (default: every pixel); ignored when rendering eagerly, where the batch is sized
        from the actual count. See the module docstring on compaction.

    Returns:
      :class:`RenderResult`: ``image (H, W, 3)``, ``depth (H, W)``, ``normal (H, W, 3)``,
      ``albedo (H, W, 3)``, ``alpha (H, W)``, ``stats`` (rays traced per effect in
      ``stats.rays``; ``boundary`` counts the edge samples' rays).

    Jittable (``jax.jit(lambda s, c, k: jc.render(s, c, spp=4, key=k).image)``), vmappable
    over cameras and differentiable; see the module docstring for what the gradient
    includes. Bad input raises ``ValueError`` naming the argument (``spp < 1``,
    ``edge_samples < 0``, a missing ``key``; zero-size images, ``fov_deg`` outside (0,
    180) and bad intrinsics are rejected by :meth:`jaxcast.Camera.look_at` and
    :meth:`jaxcast.Camera.from_intrinsics`; ``render`` re-checks a camera built otherwise).
    """
    spp, edge_samples = _check_render(scene, cam, spp, key, edge_samples)
    h, w = cam.height, cam.width
    if key is None:
        color, depth, normal, albedo, stats = render_rays(
            scene, cam.rays(), profile=profile, mirror_capacity=mirror_capacity)
        alpha = jnp.isfinite(depth).astype(color.dtype)
    else:
        pixel_key, edge_key = jax.random.split(key)
        (color, albedo, normal, depth, count), stats = _render_samples(
            scene, cam, pixel_key, spp, profile, mirror_capacity)
        color, albedo = color / spp, albedo / spp
        alpha = count.astype(color.dtype) / spp
        depth = jnp.where(count > 0, depth / jnp.maximum(count, 1), jnp.inf)
        normal = normalized(normal)
    if edge_samples:
        out: list = []
        rec = _Recorder(profile)
        with rec.timed("boundary", out):
            term, traced, slots = _boundary(scene, cam, edge_key, edge_samples, mirror_capacity)
            out.append(term)
        term = term.reshape(h * w, 4)
        color, alpha = color + term[:, :3], alpha + term[:, 3]
        stats = RenderStats(rays={**stats.rays, "boundary": traced},
                            slots={**stats.slots, "boundary": slots},
                            seconds={**stats.seconds, **rec.seconds})
    return RenderResult(image=color.reshape(h, w, 3), depth=depth.reshape(h, w),
                        normal=normal.reshape(h, w, 3), albedo=albedo.reshape(h, w, 3),
                        stats=stats, alpha=alpha.reshape(h, w))
