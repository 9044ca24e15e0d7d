"""jc.render: effects from the scene's static structure, ray counts, images, gradients.

Compiles dominate on small machines: every scene here shares one geometry (a ground
slab, a box resting on it, a box floating above it) and one 24x24 camera, and scenes
differ only through ``Scene.replace`` (same BVH, so compiled queries are reused).
"""

from __future__ import annotations

import functools

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import jaxcast as jc
from jaxcast._shapes import batch_bucket
from jaxcast.renderer.scene import DEFAULT_BACKGROUND

SIZE = 24
GROUND_ALBEDO = (0.6, 0.6, 0.6)
RED, BLUE = (0.9, 0.1, 0.1), (0.1, 0.1, 0.9)


def _meshes():
    ground = trimesh.creation.box((6.0, 0.2, 6.0))
    ground.apply_translation((0, -0.1, 0))  # top face at y = 0
    resting = trimesh.creation.box((1.0, 1.0, 1.0))
    resting.apply_translation((-1.2, 0.5, 0))
    floating = trimesh.creation.box((0.8, 0.4, 0.8))
    floating.apply_translation((1.2, 1.2, 0))
    return [ground, resting, floating]


def _camera(dtype=np.float32):
    return jc.Camera.look_at(np.asarray((0.0, 3.5, 5.0), dtype), (0.0, 0.4, 0.0), fov_deg=50.0,
                             width=SIZE, height=SIZE)


@pytest.fixture(scope="module")
def cam():
    return _camera()


@pytest.fixture(scope="module")
def base():
    """No lights, no AO, no mirrors."""
    return jc.Scene(_meshes(), materials=[jc.Material(GROUND_ALBEDO), jc.Material(RED),
                                          jc.Material(BLUE)])


@pytest.fixture(scope="module")
def top_light():
    return jc.PointLight((0.0, 6.0, 0.0), intensity=36.0, shadows=True)


@pytest.fixture(scope="module")
def shadowed(base, top_light):
    return base.replace(lights=[top_light])


@pytest.fixture(scope="module")
def unshadowed(base, top_light):
    return base.replace(lights=[jc.PointLight(top_light.position, 36.0, shadows=False)])


@pytest.fixture(scope="module")
def mirrored(base, top_light):
    return base.replace(lights=[top_light], materials=[
        jc.Material(GROUND_ALBEDO, mirror=0.8), jc.Material(RED), jc.Material(BLUE)])


def _points(out, cam):
    rays = cam.rays()
    depth = np.asarray(out.depth).reshape(-1)
    p = np.asarray(rays.origins) + np.where(np.isfinite(depth), depth, 0)[:, None] * np.asarray(
        rays.directions)
    return p.reshape(SIZE, SIZE, 3), np.isfinite(depth).reshape(SIZE, SIZE)


def _ground_mask(out):
    return np.all(np.isclose(np.asarray(out.albedo), GROUND_ALBEDO), axis=-1)


def _sub_jaxprs(value):
    """Jaxprs held by an equation's parameter (jit, cond branches, loop bodies)."""
    if isinstance(value, (list, tuple)):
        for v in value:
            yield from _sub_jaxprs(v)
    elif isinstance(value, jax.extend.core.ClosedJaxpr):
        yield value.jaxpr
    elif isinstance(value, jax.extend.core.Jaxpr):
        yield value


def _count_loops(jaxpr) -> int:
    """``while`` loops in a jaxpr, sub-jaxprs (jit, cond, loop bodies) included."""
    count = 0
    for eqn in jaxpr.eqns:
        count += eqn.primitive.name == "while"
        for param in eqn.params.values():
            for sub in _sub_jaxprs(param):
                count += _count_loops(sub)
    return count


def _loops(scene, cam) -> int:
    return _count_loops(jax.make_jaxpr(lambda s: jc.render(s, cam).image)(scene).jaxpr)


# --- which passes exist ------------------------------------------------------------------
def test_no_lights_traces_only_primary_rays(base, cam):
    out = jc.render(base, cam)
    assert out.image.shape == (SIZE, SIZE, 3) and out.depth.shape == (SIZE, SIZE)
    assert out.normal.shape == (SIZE, SIZE, 3) and out.albedo.shape == (SIZE, SIZE, 3)
    assert out.stats.rays == dict(primary=SIZE * SIZE, shadow=0, ao=0, reflection=0, boundary=0)
    hit = np.isfinite(np.asarray(out.depth))
    assert 0.3 < hit.mean() < 1.0
    # Unlit: ambient 1 shows the albedo; misses show the background.
    np.testing.assert_allclose(np.asarray(out.image)[hit], np.asarray(out.albedo)[hit], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(out.image)[~hit],
                               np.broadcast_to(DEFAULT_BACKGROUND, ((~hit).sum(), 3)), rtol=1e-6)
    n = np.asarray(out.normal)[hit]
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1, rtol=1e-5)


def test_programs_contain_only_the_passes_asked_for(base, shadowed, unshadowed, mirrored, cam):
    none, lit, shadow = _loops(base, cam), _loops(unshadowed, cam), _loops(shadowed, cam)
    assert none == lit  # Lambert adds no traversal
    assert shadow > none
    ao = _loops(shadowed.replace(ambient_occlusion=4), cam)
    assert ao > shadow
    # Mirror scenes under tracing use the static capacity (no host decision).
    assert _loops(mirrored, cam) > shadow
    # A whole render compiles and runs under jit (no-mirror scenes trace end to end).
    image = jax.jit(lambda s: jc.render(s, cam).image)(base)
    np.testing.assert_allclose(image, jc.render(base, cam).image, rtol=1e-6)


def test_shadows_false_traces_no_shadow_rays(unshadowed, cam):
    out = jc.render(unshadowed, cam)
    assert out.stats.rays["shadow"] == 0 and out.stats.slots["shadow"] == 0


# --- counts -----------------------------------------------------------------------------
def test_stats_count_rays_per_effect(base, top_light, cam):
    two_lights = base.replace(lights=[top_light, jc.PointLight((3.0, 3.0, 3.0), 9.0, shadows=False)],
                              ambient_occlusion=4)
    out = jc.render(two_lights, cam, profile=True)
    visible = int(np.isfinite(np.asarray(out.depth)).sum())
    assert out.stats.rays == dict(primary=SIZE * SIZE, shadow=visible, ao=4 * visible,
                                  reflection=0, boundary=0)
    # Eager renders trace shadow and AO rays from the visible points only (compacted
    # into a batch_bucket of them), not from every pixel.
    assert visible < SIZE * SIZE
    assert out.stats.slots["shadow"] == batch_bucket(visible) < SIZE * SIZE
    assert out.stats.slots["ao"] == 4 * batch_bucket(visible)
    assert set(out.stats.seconds) == {"primary", "lights", "shadow", "ao"}
    assert all(s >= 0 for s in out.stats.seconds.values())


def test_rows_dealt_over_threads_give_the_same_image(mirrored, cam, monkeypatch):
    """Eager secondary batches deal their points over the query threads (hand j gets
    every T-th point); the order changes nothing in the image or the counts."""
    scene = mirrored.replace(ambient_occlusion=4)
    monkeypatch.setenv("JAXCAST_NUM_THREADS", "1")
    one = jc.render(scene, cam)
    monkeypatch.setenv("JAXCAST_NUM_THREADS", "3")
    dealt = jc.render(scene, cam)
    np.testing.assert_allclose(dealt.image, one.image, atol=1e-6)
    assert dealt.stats.rays == one.stats.rays and dealt.stats.slots == one.stats.slots


def test_mirror_rays_follow_mirror_pixels(mirrored, cam):
    out = jc.render(mirrored, cam)
    ground = _ground_mask(out)
    assert out.stats.rays["reflection"] == int(ground.sum())
    # Compacted: a batch_bucket of the mirror pixels, never more than the pixels.
    assert out.stats.slots["reflection"] == min(batch_bucket(ground.sum()), SIZE * SIZE)
    # One shadow ray per visible point, primary and reflected.
    _, hit = _points(out, cam)
    assert out.stats.rays["shadow"] > hit.sum()


# --- images -------------------------------------------------------------------------------
def test_shadow_under_object_lit_from_above(shadowed, unshadowed, cam):
    out = jc.render(shadowed, cam)
    p, _ = _points(out, cam)
    ground = _ground_mask(out)
    # Ground under the floating box (x in 1.2 +- 0.4), away from its edges.
    under = ground & (np.abs(p[..., 0] - 1.2) < 0.25) & (np.abs(p[..., 2]) < 0.25)
    lit = ground & (np.abs(p[..., 0]) < 0.3) & (p[..., 2] > 0.8)
    assert under.sum() >= 2 and lit.sum() >= 2
    image = np.asarray(out.image).mean(-1)
    assert image[under].max() < 0.3 * image[lit].min()
    # Without shadows the same pixels are lit.
    plain = np.asarray(jc.render(unshadowed, cam).image).mean(-1)
    assert plain[under].min() > 0.7 * plain[lit].min()


def test_ambient_occlusion_darkens_the_crease(base, cam):
    out = jc.render(base.replace(ambient_occlusion=16, ambient=1.0), cam)
    assert out.stats.rays["ao"] == 16 * int(np.isfinite(np.asarray(out.depth)).sum())
    p, _ = _points(out, cam)
    ground = _ground_mask(out)
    image = np.asarray(out.image).mean(-1)
    # Ground along the resting box's front face (z = 0.5) vs open ground.
    crease = ground & (np.abs(p[..., 0] + 1.2) < 0.4) & (p[..., 2] > 0.5) & (p[..., 2] < 0.8)
    open_ground = ground & (np.abs(p[..., 0]) < 0.4) & (p[..., 2] > 1.5)
    assert crease.sum() >= 1 and open_ground.sum() >= 2
    assert image[crease].mean() < 0.8 * image[open_ground].mean()
    # Unoccluded ground keeps (almost) its full ambient.
    assert image[open_ground].mean() > 0.9 * GROUND_ALBEDO[0]


def test_mirror_shows_reflected_object(mirrored, shadowed, cam):
    out = jc.render(mirrored, cam)
    ground = _ground_mask(out)
    img = np.asarray(out.image)
    redness = img[..., 0] - img[..., 2]
    # Some ground pixels show the red box; without the mirror none does.
    assert (ground & (redness > 0.05)).sum() >= 3
    plain = np.asarray(jc.render(shadowed, cam).image)
    assert (ground & (plain[..., 0] - plain[..., 2] > 0.05)).sum() == 0


def test_lambert_falloff_and_shadow_pixels_equal_the_formula():
    """Pixel values against the documented formula, to 1e-5: a big quad z = 0 facing
    +z, a point light above it, a small occluder triangle under the light. A lit pixel
    of the quad is ``a * (ambient + I * cos(theta) / r**2)`` (theta between the normal
    and the direction to the light, r its distance), a shadowed one ``a * ambient``;
    the hit points come from the camera's rays in float64."""
    albedo, ambient, intensity = np.array([0.7, 0.5, 0.3]), 0.1, 5.0
    light = np.array([0.3, -0.2, 2.0])
    quad = trimesh.Trimesh([[-4, -4, 0], [4, -4, 0], [4, 4, 0], [-4, 4, 0]],
                           [[0, 1, 2], [0, 2, 3]], process=False)
    occluder = trimesh.Trimesh([[0.0, -0.5, 1.0], [0.8, -0.5, 1.0], [0.3, 0.3, 1.0]], [[0, 1, 2]],
                               process=False)
    scene = jc.Scene([quad, occluder], materials=[jc.Material(albedo), jc.Material((0.1, 0.9, 0.1))],
                     lights=[jc.PointLight(light, intensity, shadows=True)], ambient=ambient)
    cam = jc.Camera.look_at((1.5, 1.0, 3.0), (0.0, 0.0, 0.0), fov_deg=70.0, width=SIZE, height=SIZE)
    out = jc.render(scene, cam)
    rays = cam.rays()
    o, d = np.asarray(rays.origins, np.float64), np.asarray(rays.directions, np.float64)
    t = -o[:, 2] / d[:, 2]
    p = o + t[:, None] * d
    on_quad = (t > 0) & np.all(np.abs(p[:, :2]) < 4, axis=1)
    # Where the segment from p to the light crosses the occluder's plane z = 1, and that
    # point's barycentrics in the occluder (clear of its edges by a margin).
    q = p + ((1.0 - p[:, 2]) / (light[2] - p[:, 2]))[:, None] * (light - p)
    a, b, c = np.asarray(occluder.vertices)[:, :2]
    m = np.column_stack([b - a, c - a])
    uv = np.linalg.solve(m, (q[:, :2] - a).T).T
    bary = np.column_stack([1 - uv.sum(1), uv])
    shadowed = np.all(bary > 0.02, axis=1)
    lit = np.any(bary < -0.02, axis=1)
    # Pixels that see the quad itself (not the occluder in front of it).
    depth = np.asarray(out.depth).reshape(-1)
    sees_quad = on_quad & np.isclose(depth, t, rtol=1e-5)
    to_light = light - p
    r2 = np.sum(to_light ** 2, axis=1)
    cos = to_light[:, 2] / np.sqrt(r2)
    want_lit = albedo * (ambient + intensity * cos / r2)[:, None]
    image = np.asarray(out.image, np.float64).reshape(-1, 3)
    lit_px, dark_px = sees_quad & lit, sees_quad & shadowed
    assert lit_px.sum() >= 20 and dark_px.sum() >= 5, (lit_px.sum(), dark_px.sum())
    np.testing.assert_allclose(image[lit_px], want_lit[lit_px], rtol=1e-5)
    np.testing.assert_allclose(image[dark_px], np.broadcast_to(albedo * ambient, (dark_px.sum(), 3)),
                               rtol=1e-5)
    # the falloff shows: lit pixels differ from each other
    assert np.ptp(image[lit_px][:, 0]) > 0.05


# --- bad input ---------------------------------------------------------------------------
def test_bad_input_names_the_argument(base):
    meshes = _meshes()
    with pytest.raises(ValueError, match="materials"):
        jc.Scene(meshes, materials=[jc.Material()])
    with pytest.raises(ValueError, match="position"):
        jc.PointLight((0.0, np.nan, 0.0))
    with pytest.raises(ValueError, match="position"):
        jc.PointLight((0.0, np.inf, 0.0))
    with pytest.raises(ValueError, match="intensity"):
        jc.PointLight((0.0, 1.0, 0.0), intensity=-1.0)
    with pytest.raises(ValueError, match="albedo"):
        jc.Material(albedo=(1.0, 0.5))
    with pytest.raises(ValueError, match="mirror"):
        jc.Material(mirror=1.5)
    with pytest.raises(ValueError, match="ambient_occlusion"):
        base.replace(ambient_occlusion=0)
    with pytest.raises(ValueError, match="lights"):
        base.replace(lights=["not a light"])
    with pytest.raises(ValueError, match="width"):
        jc.Camera.look_at((0, 0, 3), (0, 0, 0), width=0, height=8)
    with pytest.raises(ValueError, match="height"):
        jc.Camera.look_at((0, 0, 3), (0, 0, 0), width=8, height=0)
    for fov in (0.0, 180.0, -5.0, 200.0):
        with pytest.raises(ValueError, match="fov_deg"):
            jc.Camera.look_at((0, 0, 3), (0, 0, 0), fov_deg=fov, width=8, height=8)
    cam = jc.Camera.look_at((0, 0, 3), (0, 0, 0), width=8, height=8)
    with pytest.raises(ValueError, match="scene"):
        jc.render("scene", cam)
    with pytest.raises(ValueError, match="cam"):
        jc.render(base, "camera")


# --- gradients ------------------------------------------------------------------------------
def test_gradients_match_finite_differences():
    """One reverse pass for light position and intensity, albedo, mirror weight, camera
    eye and vertices (through refit), each checked along a random direction against
    central differences in float64. The scene shadows and reflects, so gradients pass
    through every pass; the step is small enough that no pixel changes triangle."""
    with jax.enable_x64(True):
        meshes = _meshes()
        cam = _camera(np.float64)
        scene = jc.Scene(meshes, materials=[jc.Material(np.asarray(GROUND_ALBEDO), mirror=0.3),
                                            jc.Material(np.asarray(RED)), jc.Material(np.asarray(BLUE))])
        vertices = jnp.concatenate([jnp.asarray(m.vertices, jnp.float64) for m in meshes])
        weights = jnp.asarray(np.random.default_rng(0).uniform(size=(SIZE, SIZE, 3)))
        # Strongly typed float64 leaves: a weakly typed scalar would compile the loss
        # again each time a difference step makes it strong.
        f64 = functools.partial(jnp.asarray, dtype=jnp.float64)
        params = dict(light=f64([0.5, 5.0, 1.0]), intensity=f64(30.0), albedo=f64(RED),
                      mirror=f64(0.3), eye=f64(cam.eye), vertices=vertices)

        def loss(p):
            s = scene.refit(p["vertices"]).replace(
                lights=[jc.PointLight(p["light"], p["intensity"], shadows=True)],
                materials=[jc.Material(np.asarray(GROUND_ALBEDO), mirror=p["mirror"]),
                           jc.Material(p["albedo"]), scene.materials[2]])
            c = jc.Camera(eye=p["eye"], rotation=cam.rotation, K=cam.K, width=cam.width, height=cam.height)
            return jnp.sum(weights * jc.render(s, c).image)

        # One compiled program each for the loss and its gradient (fewer compiles than
        # eager stage-by-stage tracing in float64).
        grads = jax.jit(jax.grad(loss))(params)
        loss = jax.jit(loss)
        rng = np.random.default_rng(1)
        h = 1e-6
        for name in params:
            direction = jnp.asarray(rng.normal(size=np.shape(params[name])))
            plus = dict(params, **{name: params[name] + h * direction})
            minus = dict(params, **{name: params[name] - h * direction})
            fd = (loss(plus) - loss(minus)) / (2 * h)
            analytic = jnp.sum(grads[name] * direction)
            assert abs(float(fd)) > 1e-3, name  # the loss does depend on it
            np.testing.assert_allclose(float(analytic), float(fd), rtol=1e-5, err_msg=name)


# --- whole-program jit of a mirror scene -------------------------------------------------------
def test_jitted_mirror_render_matches_eager(mirrored, cam):
    """Under jit no batch is compacted by count (the mirror batch has a slot per pixel,
    shadow and AO rays one per pixel, empty where nothing is seen); the image and the
    counts are those of the compacted eager render."""
    scene = mirrored.replace(ambient_occlusion=4)
    eager = jc.render(scene, cam)
    jitted = jax.jit(lambda s: jc.render(s, cam))(scene)
    np.testing.assert_allclose(jitted.image, eager.image, atol=1e-5)
    assert {k: int(v) for k, v in jitted.stats.rays.items()} == eager.stats.rays
    assert int(jitted.stats.slots["reflection"]) == SIZE * SIZE
