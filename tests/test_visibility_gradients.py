"""Boundary gradients of jc.render (edge sampling) against closed forms and finite
differences, pixel sampling (spp, alpha, the box filter), and the visibility edges.

The closed forms use a pure-visibility image (no lights: the image is the albedo, on a
black background), where every bit of the derivative is a boundary term, and weights
``w`` that are a ramp over the columns, so the jumps on both sides of a shape do not
cancel. Renders share one 32 x 32 camera size so programs are compiled once.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import jaxcast as jc
from jaxcast.renderer.edges import NO_FACE, crossing_pairs, edge_table, segment_points

SIZE = 32
RAMP = jnp.broadcast_to((jnp.arange(SIZE) + 0.5) / SIZE, (SIZE, SIZE))
SQUARE = np.array([[-.5, -.5, 0], [.5, -.5, 0], [.5, .5, 0], [-.5, .5, 0]], np.float32)
SQUARE_FACES = np.array([[0, 1, 2], [0, 2, 3]])
DISTANCE = 3.0
KEYS = 4


def _keys(n, start=0):
    return jnp.stack([jax.random.key(start + i) for i in range(n)])


def _over_keys(grad):
    """``grad(*args, key)`` over a batch of keys (the last argument), jitted: one key
    after another (``lax.map``): the render's loops compile as they are, where ``vmap``
    would batch every ``while_loop`` of the render, which takes longer to compile and
    runs no faster (benchmarks/README.md, "Renders over keys"). ``vmap``
    over renders has its own test."""
    return jax.jit(lambda *args: jax.lax.map(lambda key: grad(*args[:-1], key), args[-1]))


def _column_overlap(lo: float, hi: float) -> np.ndarray:
    """``(SIZE,)`` length of ``[lo, hi]`` inside each pixel column."""
    j = np.arange(SIZE)
    return np.clip(np.minimum(j + 1, hi) - np.maximum(j, lo), 0, None)


@pytest.fixture(scope="module")
def square_scene():
    return jc.Scene([jc.Mesh(SQUARE, SQUARE_FACES)], materials=[jc.Material((1, 1, 1))],
                    background=(0, 0, 0))


def _square_cam():
    # Off-centre, so the square's edges fall inside pixels, not on their borders.
    return jc.Camera.look_at((0.1, 0.05, DISTANCE), (0.1, 0.05, 0), fov_deg=40.0, width=SIZE,
                             height=SIZE)


@pytest.fixture(scope="module")
def square_gradients(square_scene):
    """d/dtheta sum(w * alpha) for translation along x and scale about the centre,
    with and without edge samples: one compiled program over the keys gives both
    motions' derivatives (the gradient with respect to both parameters at 0)."""
    cam = _square_cam()

    def loss(motion, key, edge_samples):
        translate, scale = motion[0], motion[1]
        v = jnp.asarray(SQUARE) * (1 + scale) + translate * jnp.array([1.0, 0, 0])
        out = jc.render(square_scene.refit(v), cam, spp=4, key=key, edge_samples=edge_samples)
        return jnp.sum(RAMP * out.alpha)

    out = {}
    for n in (0, 512):
        grad = _over_keys(jax.grad(lambda m, k: loss(m, k, n)))
        both = np.asarray(grad(jnp.zeros(2), _keys(KEYS)))
        out["translate", n], out["scale", n] = both[:, 0], both[:, 1]
    return out


def _square_closed_forms():
    """The two derivatives of sum(w * alpha) for the box-filtered image, exactly."""
    cam = _square_cam()
    f, cx, cy = float(cam.K[0, 0]), float(cam.K[0, 2]), float(cam.K[1, 2])
    left, right = cx + f * (-0.5 - 0.1) / DISTANCE, cx + f * (0.5 - 0.1) / DISTANCE
    top, bottom = cy - f * (0.5 - 0.05) / DISTANCE, cy - f * (-0.5 - 0.05) / DISTANCE
    w = (np.arange(SIZE) + 0.5) / SIZE
    height = bottom - top
    speed = f / DISTANCE  # pixels per unit of x at the square's depth
    translate = speed * height * (w[int(right)] - w[int(left)])
    # Scale about the centre: each edge moves outward at speed times its distance to
    # the centre (0.5 of a unit).
    vertical = 0.5 * speed * height * (w[int(right)] + w[int(left)])
    horizontal = 2 * 0.5 * speed * float(np.sum(w * _column_overlap(left, right)))
    return dict(translate=translate, scale=vertical + horizontal)


@pytest.mark.xla_numerics
@pytest.mark.parametrize("motion", ["translate", "scale"])
def test_square_silhouette_matches_closed_form(square_gradients, motion):
    expected = _square_closed_forms()[motion]
    got = square_gradients[motion, 512]
    assert abs(got.mean() - expected) <= 0.01 * abs(expected), (got, expected)
    # Without edge samples the derivative of coverage is zero: visibility is discrete.
    assert np.all(square_gradients[motion, 0] == 0)


def test_forward_values_unchanged_by_edge_samples(square_scene):
    cam = _square_cam()
    key = jax.random.key(3)
    plain = jc.render(square_scene, cam, spp=4, key=key)
    edged = jc.render(square_scene, cam, spp=4, key=key, edge_samples=256)
    for field in ("image", "alpha", "depth", "normal", "albedo"):
        np.testing.assert_array_equal(np.asarray(getattr(plain, field)), np.asarray(getattr(edged, field)))
    # Two side rays, a visibility ray and a ray behind the edge per sample (no lights).
    assert plain.stats.rays["boundary"] == 0 and edged.stats.rays["boundary"] == 4 * 256


def test_jvp_vjp_and_vmap_over_cameras_agree(square_scene):
    """Forward and reverse mode give the same boundary derivative (one key), and a vmap
    over camera translations gives what each camera gives alone."""
    key = jax.random.key(5)

    def loss(theta, shift):
        # The camera at (0.1 - shift, 0.05, DISTANCE) looking down -z, x right, y down.
        extrinsic = jnp.eye(4).at[:3, 3].set(jnp.stack([-0.1 + shift, 0.05, DISTANCE]))
        extrinsic = extrinsic @ jnp.diag(jnp.array([1.0, -1.0, -1.0, 1.0]))
        cam = jc.Camera.from_intrinsics(_square_cam().K, extrinsic, SIZE, SIZE)
        v = jnp.asarray(SQUARE) + theta * jnp.array([1.0, 0, 0])
        return jnp.sum(RAMP * jc.render(square_scene.refit(v), cam, spp=4, key=key,
                                        edge_samples=512).alpha)

    # One program gives both derivatives, and serves every camera of the loop below.
    both = jax.jit(jax.grad(loss, argnums=(0, 1)))
    reverse, camera = both(0.0, 0.0)
    forward = jax.jit(lambda t: jax.jvp(lambda s: loss(s, 0.0), (t,), (1.0,))[1])(0.0)
    np.testing.assert_allclose(float(forward), float(reverse), rtol=1e-5)
    # The camera moving by -s moves the image as the mesh moving by +s does.
    np.testing.assert_allclose(float(camera), float(reverse), rtol=0.02)
    shifts = jnp.array([0.0, 0.05])
    batched = jax.vmap(both, in_axes=(None, 0))(0.0, shifts)
    for s, b_mesh, b_camera in zip(shifts, *batched):
        alone = both(0.0, s)
        np.testing.assert_allclose(float(b_mesh), float(alone[0]), rtol=1e-4)
        np.testing.assert_allclose(float(b_camera), float(alone[1]), rtol=1e-4)


@pytest.mark.xla_numerics
def test_intersection_edge_matches_closed_form():
    """A square tilted through a flat one: along their intersection line the visible
    surface changes, and translating the tilted square moves the line with it."""
    x0, slope = 0.1, 1.0
    flat = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float32)
    tilted = np.array([[x0 - .5, -.5, -.5 * slope], [x0 + .5, -.5, .5 * slope],
                       [x0 + .5, .5, .5 * slope], [x0 - .5, .5, -.5 * slope]], np.float32)
    a_flat, a_tilted = 0.2, 0.9
    scene = jc.Scene([jc.Mesh(flat, SQUARE_FACES), jc.Mesh(tilted, SQUARE_FACES)],
                     materials=[jc.Material((a_flat,) * 3), jc.Material((a_tilted,) * 3)],
                     background=(0, 0, 0))
    assert scene.crossing_pairs.shape[0] >= 2
    distance = 4.0
    cam = jc.Camera.look_at((0, 0, distance), (0, 0, 0), fov_deg=40.0, width=SIZE, height=SIZE)
    f, cx, cy = float(cam.K[0, 0]), float(cam.K[0, 2]), float(cam.K[1, 2])
    line = cx + f * x0 / distance  # the intersection line's column (it is vertical)
    # Weights on a window around the line, away from every other edge.
    half = 0.5 * f / distance
    rows = np.arange(int(np.ceil(cy - half)) + 2, int(np.floor(cy + half)) - 2)
    cols = np.arange(int(line) - 3, int(line) + 4)
    w = np.zeros((SIZE, SIZE))
    w[np.ix_(rows, cols)] = (cols + 0.5) / SIZE
    w = jnp.asarray(w)

    def loss(theta, key):
        v = jnp.concatenate([jnp.asarray(flat), jnp.asarray(tilted) + theta * jnp.array([1.0, 0, 0])])
        return jnp.sum(w * jc.render(scene.refit(v), cam, spp=4, key=key, edge_samples=512).image[..., 0])

    got = _over_keys(jax.grad(loss))(0.0, _keys(KEYS)).mean()
    expected = (a_flat - a_tilted) * (f / distance) * len(rows) * (int(line) + 0.5) / SIZE
    assert abs(float(got) - expected) <= 0.01 * abs(expected), (float(got), expected)


def _shadow_window_loss(light_y, light_x, scene, cam, w, key):
    """``sum(w * red)`` of ``scene`` lit by its light moved to ``(light_x, light_y, 0)``."""
    light = jnp.stack([light_x, light_y, jnp.zeros_like(light_y)])
    lit = scene.replace(lights=[jc.PointLight(light, SHADOW_POWER, shadows=True)])
    return jnp.sum(w * jc.render(lit, cam, spp=16, key=key, edge_samples=2048).image[..., 0])


# d/d light_y over keys: one program for every placement of the light and the square.
_shadow_window_gradients = _over_keys(jax.grad(_shadow_window_loss))
SHADOW_POWER = 10.0


@pytest.mark.xla_numerics
@pytest.mark.parametrize("light_x, light_y, height, eye_shift, batches, tolerance",
                         [(0.0, 3.0, 1.0, 0.0, 1, 0.01), (-3.0, 1.0, 0.3, -0.01, 4, 0.05)],
                         ids=["overhead", "grazing"])
def test_shadow_edge_matches_closed_form(light_x, light_y, height, eye_shift, batches, tolerance):
    """The shadow of a square on a plane from a point light: the derivative of a window
    of the image around the shadow's far edge with respect to the light's height,
    interior (irradiance) and boundary (the edge moves) terms together, against a
    float64 quadrature of the box-filtered image. With the light straight above the
    square, and low beside it (meeting the floor at 11 degrees at the edge: the
    render's shadow rays leave from points moved off the floor, and decide the light
    where the shadow line lies farther off the curve than the edge samples' two sides,
    which must still read the jump: without it they read the interior term alone).
    The grazing edge's samples spread wider: 4 batches of keys (one program), within
    5%, three standard errors of their mean."""
    side, albedo, power = 1.0, 0.8, SHADOW_POWER
    ground = np.array([[-4, 0, -4], [4, 0, -4], [4, 0, 4], [-4, 0, 4]], np.float32)
    occluder = SQUARE[:, [0, 2, 1]] * side + np.array([0, height, 0], np.float32)
    scene = jc.Scene([jc.Mesh(ground, SQUARE_FACES), jc.Mesh(occluder, SQUARE_FACES)],
                     materials=[jc.Material((albedo,) * 3), jc.Material((0.3,) * 3)],
                     lights=[jc.PointLight((light_x, light_y, 0), power, shadows=True)], ambient=0.0,
                     background=(0, 0, 0))
    stretch = light_y / (light_y - height)  # the shadow's size over the square's
    edge_x = light_x + (0.5 * side - light_x) * stretch
    # Looking straight down from above the shadow's far edge (or just short of it):
    # image columns follow x, rows follow z.
    eye_x, eye_y = edge_x + eye_shift, 4.0
    cam = jc.Camera.look_at((eye_x, eye_y, 0), (eye_x, 0, 0), up=(0, 0, -1), fov_deg=40.0,
                            width=SIZE, height=SIZE)
    f, cx, cy = float(cam.K[0, 0]), float(cam.K[0, 2]), float(cam.K[1, 2])
    edge_col = cx + f * (edge_x - eye_x) / eye_y
    occluder_col = cx + f * (0.5 * side - eye_x) / (eye_y - height)
    cols = np.arange(int(edge_col) - 2, int(edge_col) + 3)
    assert cols[0] > occluder_col + 1  # the occluder's image stays out of the window
    half = 0.5 * side * stretch  # the far edge's shadow spans |z| < half
    rows = np.arange(int(cy - 0.6 * f * half / eye_y), int(cy + 0.6 * f * half / eye_y))
    w = np.zeros((SIZE, SIZE), np.float32)
    w[np.ix_(rows, cols)] = (cols + 0.5) / SIZE

    got = float(np.mean([_shadow_window_gradients(jnp.float32(light_y), jnp.float32(light_x), scene,
                                                  cam, jnp.asarray(w), _keys(KEYS, KEYS * b))
                         for b in range(batches)]))

    # Quadrature: radiance albedo * power * L / r^3 on the lit ground (x > edge_x).
    sub = 256
    u = (np.arange(sub) + 0.5) / sub
    col = (cols[:, None] + u[None, :]).reshape(-1)  # sub-columns of the window
    row = (rows[:, None] + u[None, :]).reshape(-1)
    x = eye_x + (col - cx) * eye_y / f
    z = (row - cy) * eye_y / f
    r2 = (x[None, :] - light_x) ** 2 + z[:, None] ** 2 + light_y ** 2
    d_radiance = albedo * power * (r2 ** -1.5 - 3 * light_y ** 2 * r2 ** -2.5)
    weight = np.repeat((cols + 0.5) / SIZE, sub)[None, :]
    interior = np.sum(weight * d_radiance * (x[None, :] > edge_x)) / sub ** 2
    d_edge_col = (f / eye_y) * (0.5 * side - light_x) * -height / (light_y - height) ** 2
    r2_edge = (edge_x - light_x) ** 2 + z ** 2 + light_y ** 2
    radiance_edge = albedo * power * light_y * r2_edge ** -1.5
    boundary = -(int(edge_col) + 0.5) / SIZE * d_edge_col * np.sum(radiance_edge) / sub
    expected = interior + boundary
    assert abs(boundary) > 0.3 * abs(interior)  # the edge's part is not negligible
    assert abs(got - expected) <= tolerance * abs(expected), (got, expected, interior, boundary)


def _edge_gradients_and_differences(loss, samples, fd_spp, h=0.01):
    """``loss(theta, key, spp, edge_samples)``'s derivative at 0: edge-sampled with
    ``samples = (spp, edge_samples)`` over 32 keys, central differences of ``fd_spp``
    renders over 2 keys, and the standard error of their difference."""
    grads = np.asarray(_over_keys(jax.grad(lambda t, k: loss(t, k, *samples)))(0.0, _keys(32)))
    value = jax.jit(lambda t, k: loss(t, k, fd_spp, 0))
    fd = np.array([(float(value(h, k)) - float(value(-h, k))) / (2 * h) for k in _keys(2, 100)])
    se = np.sqrt(grads.var(ddof=1) / grads.size + fd.var(ddof=1) / fd.size)
    return grads, fd, se


@pytest.fixture(scope="module")
def spot_scene():
    mesh = jc.load(jc.geometry.default_scene_path())
    v = np.asarray(mesh.vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    v = ((v - (lo + hi) / 2) / (np.linalg.norm(hi - lo) / 2)).astype(np.float32)
    return jc.Scene([jc.Mesh(v, mesh.faces)], materials=[jc.Material((1, 1, 1))],
                    background=(0, 0, 0)), v


def test_scan_gradient_is_unbiased_against_finite_differences(spot_scene):
    """Spot (5,856 faces, its self-occlusions included): the mean of the edge-sampled
    derivative over 32 keys lies within 3 standard errors of central differences of
    supersampled renders (the two estimates' errors combined)."""
    scene, v0 = spot_scene
    cam = jc.Camera.look_at((1.2, 0.6, 2.2), (0, 0, 0), fov_deg=45.0, width=SIZE, height=SIZE)
    direction = jnp.array([0.8, 0.6, 0.0])

    def loss(theta, key, spp, edge_samples):
        v = jnp.asarray(v0) + theta * direction
        return jnp.sum(RAMP * jc.render(scene.refit(v), cam, spp=spp, key=key,
                                        edge_samples=edge_samples).image[..., 0])

    grads, fd, se = _edge_gradients_and_differences(loss, (1, 1024), 1024)
    assert abs(grads.mean()) > 20 * se  # a real signal, not noise around zero
    assert abs(grads.mean() - fd.mean()) <= 3 * se, (grads.mean(), fd, se)


def test_pixel_samples_box_filter(square_scene):
    """spp jittered samples: alpha integrates coverage (the square's image area), the
    depth of partly covered pixels is that of their covered samples, normals are unit."""
    cam = _square_cam()
    out = jc.render(square_scene, cam, spp=16, key=jax.random.key(0))
    f = float(cam.K[0, 0])
    area = (f / DISTANCE) ** 2
    assert abs(float(out.alpha.sum()) - area) <= 0.01 * area
    alpha = np.asarray(out.alpha)
    partial = (alpha > 0) & (alpha < 1)
    assert partial.sum() > 20
    # The square faces the camera: depth is the distance to the plane z = 0.
    xy = np.stack(np.meshgrid(np.arange(SIZE) + 0.5, np.arange(SIZE) + 0.5), -1).reshape(-1, 2)
    rays = cam.rays_at(jnp.asarray(xy, jnp.float32))
    centre_depth = DISTANCE / np.abs(np.asarray(rays.directions)[:, 2]).reshape(SIZE, SIZE)
    depth = np.asarray(out.depth)
    assert np.all(np.isinf(depth[alpha == 0]))
    np.testing.assert_allclose(depth[alpha == 1], centre_depth[alpha == 1], rtol=1e-3)
    normal = np.asarray(out.normal)
    np.testing.assert_allclose(np.linalg.norm(normal[alpha > 0], axis=-1), 1, rtol=1e-5)
    assert np.all(normal[alpha == 0] == 0)
    # One sample at the pixel centre without a key: today's image.
    centre = jc.render(square_scene, cam)
    assert set(np.unique(np.asarray(centre.alpha))) <= {0.0, 1.0}


def test_render_argument_errors(square_scene):
    cam = _square_cam()
    with pytest.raises(ValueError, match="key"):
        jc.render(square_scene, cam, spp=4)
    with pytest.raises(ValueError, match="key"):
        jc.render(square_scene, cam, edge_samples=8)
    with pytest.raises(ValueError, match="key"):
        jc.render(square_scene, cam, spp=2, key=123)
    with pytest.raises(ValueError, match="spp"):
        jc.render(square_scene, cam, spp=0, key=jax.random.key(0))
    with pytest.raises(ValueError, match="edge_samples"):
        jc.render(square_scene, cam, edge_samples=-1, key=jax.random.key(0))


def test_camera_project_inverts_rays_at():
    cam = jc.Camera.look_at((0.3, 1.0, 2.0), (0, 0, 0), fov_deg=50.0, width=40, height=30)
    xy = jnp.asarray(np.random.default_rng(0).uniform(0, 30, (64, 2)), jnp.float32)
    rays = cam.rays_at(xy)
    points = rays.origins + 2.5 * rays.directions
    back, z = cam.project(points)
    np.testing.assert_allclose(np.asarray(back), np.asarray(xy), atol=2e-4)
    assert np.all(np.asarray(z) > 0)
    centres = cam.rays_at(jnp.asarray([[0.5, 0.5], [39.5, 29.5]], jnp.float32)).directions
    grid = cam.rays().directions
    np.testing.assert_allclose(np.asarray(centres), np.asarray(grid)[[0, -1]], atol=1e-6)


def test_edge_table_faces_and_welding():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    coords = sphere.vertices[sphere.faces].reshape(-1, 9)
    table = edge_table(coords)
    assert len(table.row_a) == 3 * len(sphere.faces) // 2 and np.all(table.row_b != NO_FACE)
    # Split vertices (every face its own three vertices) weld back into the same edges.
    split = trimesh.Trimesh(coords.reshape(-1, 3), np.arange(coords.size // 3).reshape(-1, 3),
                            process=False)
    assert len(edge_table(split.vertices[split.faces].reshape(-1, 9)).row_a) == len(table.row_a)
    square = edge_table(SQUARE[SQUARE_FACES].reshape(-1, 9))
    assert len(square.row_a) == 5 and np.sum(square.row_b == NO_FACE) == 4
    # Each edge's two rows really share its two end points.
    tri = coords.reshape(-1, 3, 3)
    a0 = tri[table.row_a, table.corner_a]
    a1 = tri[table.row_a, (table.corner_a + 1) % 3]
    b0 = tri[table.row_b, table.corner_b]
    b1 = tri[table.row_b, (table.corner_b + 1) % 3]
    assert np.all((np.all(a0 == b1, 1) & np.all(a1 == b0, 1)) | (np.all(a0 == b0, 1) & np.all(a1 == b1, 1)))


def test_crossing_pairs_against_all_pairs():
    """The hashed search finds exactly the crossing pairs a test of every pair finds."""
    rng = np.random.default_rng(7)
    centres = rng.uniform(-1, 1, (60, 1, 3))
    tri = centres + rng.normal(0, 0.3, (60, 3, 3))
    tri[0] = [[-3, -0.01, -3], [3, 0.02, -3], [0, 0, 3]]  # a large one, tested against all
    i, j = np.triu_indices(60, 1)
    _, valid = segment_points(tri[i], tri[j])
    expected = {(a, b) for a, b, ok in zip(i, j, valid.sum(1) >= 2) if ok}
    assert len(expected) > 10
    assert {tuple(p) for p in crossing_pairs(tri.reshape(-1, 9))} == expected
    # Triangles sharing a vertex meet there; that is no crossing.
    fan = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 0], [0, 1, 1], [1, 0, -1]]], float)
    assert crossing_pairs(fan.reshape(-1, 9)).shape == (0, 2)


def test_flat_shaded_sphere_with_shadows_matches_finite_differences():
    """A flat-shaded icosphere (80 faces) over a floor, lit from the side with shadows:
    moving it moves its silhouette, the creases between its faces (each face its own
    shade), among them the line where its attached shadow begins, and its cast shadow.
    The mean over 32 keys lies within 3 standard errors of central differences of
    512-spp renders. (Smooth shading of so coarse a sphere is no test: a face turning
    from the light switches from lit to shadowed while its smooth normal still faces
    the light, so the image jumps with the motion itself and central differences
    straddle the jumps.)"""
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=0.6)
    sphere.apply_translation((0, 0.7, 0))
    floor = np.array([[-3, 0, -3], [3, 0, -3], [3, 0, 3], [-3, 0, 3]], np.float32)
    scene = jc.Scene([jc.Mesh(np.asarray(sphere.vertices, np.float32), sphere.faces),
                      jc.Mesh(floor, SQUARE_FACES)],
                     materials=[jc.Material((0.9, 0.5, 0.2)), jc.Material((0.7, 0.7, 0.7))],
                     lights=[jc.PointLight((2.0, 2.5, 0.5), 10.0, shadows=True)], ambient=0.05,
                     background=(0, 0, 0))
    cam = jc.Camera.look_at((0.3, 2.2, 3.0), (0, 0.4, 0), fov_deg=50.0, width=SIZE, height=SIZE)
    v0 = jnp.asarray(sphere.vertices, jnp.float32)

    def loss(theta, key, spp, edge_samples):
        moved = scene.refit([v0 + theta * jnp.array([1.0, 0, 0]), jnp.asarray(floor)])
        out = jc.render(moved, cam, spp=spp, key=key, edge_samples=edge_samples)
        return jnp.sum(RAMP[..., None] * out.image)

    grads, fd, se = _edge_gradients_and_differences(loss, (4, 2048), 512)
    interior = float(jax.jit(jax.grad(lambda t: loss(t, jax.random.key(0), 4, 0)))(0.0))
    assert abs(interior - fd.mean()) > 6 * se  # the boundary terms matter here
    assert abs(grads.mean() - fd.mean()) <= 3 * se, (grads.mean(), fd, se, interior)
