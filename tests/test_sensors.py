"""Cameras from calibrations and traceable look_at; LiDAR scans in a closed box room,
checked against exact distances and independent NumPy formulas."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

import jaxcast as jc

W, H = 12, 7
K = np.array([[15.0, 0.0, 5.2], [0.0, 13.5, 3.9], [0.0, 0.0, 1.0]])


def _extrinsic(seed=0):
    rng = np.random.default_rng(seed)
    e = np.eye(4)
    e[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    e[:3, 3] = rng.normal(size=3)
    return e


def _pinhole_numpy(k, extrinsic, width, height):
    """Independent reference: origin -R^T t; direction R^T K^-1 (j + 1/2, i + 1/2, 1)."""
    r, t = extrinsic[:3, :3], extrinsic[:3, 3]
    jj, ii = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    pix = np.stack([jj, ii, np.ones_like(jj)], -1).reshape(-1, 3)
    d = pix @ np.linalg.inv(k).T @ r  # rows: R^T K^-1 p
    return np.broadcast_to(-r.T @ t, d.shape), d / np.linalg.norm(d, axis=1, keepdims=True)


# --- cameras ------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1])
def test_from_intrinsics_matches_numpy_formula(seed):
    e = _extrinsic(seed)
    rays = jc.Camera.from_intrinsics(K, e, W, H).rays()
    o_ref, d_ref = _pinhole_numpy(K, e, W, H)
    assert rays.count == W * H
    np.testing.assert_allclose(np.asarray(rays.origins), o_ref, atol=1e-5)
    np.testing.assert_allclose(np.asarray(rays.directions), d_ref, atol=1e-5)


def test_from_intrinsics_matches_open3d():
    o3d = pytest.importorskip("open3d")
    for seed in (0, 1):
        e = _extrinsic(seed)
        ref = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            o3d.core.Tensor(K), o3d.core.Tensor(e), W, H).numpy().reshape(-1, 6)
        rays = jc.Camera.from_intrinsics(K, e, W, H).rays()
        d_ref = ref[:, 3:] / np.linalg.norm(ref[:, 3:], axis=1, keepdims=True)
        np.testing.assert_allclose(np.asarray(rays.origins), ref[:, :3], atol=1e-5)
        np.testing.assert_allclose(np.asarray(rays.directions), d_ref, atol=1e-5)


def test_look_at_is_a_centred_pinhole():
    """look_at: x right, up up in the image, fx = fy = (h/2)/tan(fov/2), centre cx = w/2."""
    eye, target, fov = np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.2, 0.0]), 50.0
    cam = jc.Camera.look_at(eye, target, fov_deg=fov, width=W, height=H)
    back = (eye - target) / np.linalg.norm(eye - target)
    right = np.cross([0.0, 1.0, 0.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    tan = np.tan(np.deg2rad(fov) / 2)
    px = ((np.arange(W) + 0.5) / W * 2 - 1) * tan * W / H
    py = (1 - (np.arange(H) + 0.5) / H * 2) * tan
    d = px[None, :, None] * right + py[:, None, None] * up - back
    d = (d / np.linalg.norm(d, axis=-1, keepdims=True)).reshape(-1, 3)
    np.testing.assert_allclose(np.asarray(cam.rays().directions), d, atol=1e-6)
    np.testing.assert_allclose(float(cam.fov_deg), fov, rtol=1e-6)
    # The same camera through its own calibration.
    again = jc.Camera.from_intrinsics(np.asarray(cam.K), np.asarray(cam.extrinsic), W, H)
    np.testing.assert_allclose(np.asarray(again.rays().directions), d, atol=1e-6)
    np.testing.assert_allclose(np.asarray(again.eye), eye, atol=1e-6)


@pytest.fixture(scope="module")
def floor_bvh():
    # A large quad on z = 0 that every test camera sees entirely.
    v = np.array([[-50.0, -50.0, 0.0], [50.0, -50.0, 0.0], [50.0, 50.0, 0.0], [-50.0, 50.0, 0.0]])
    return jc.BVH.build(jc.Mesh(v, np.array([[0, 1, 2], [0, 2, 3]])))


def test_look_at_under_vmap_jit_and_grad(floor_bvh):
    target = jnp.zeros(3)
    eyes = jnp.array([[0.0, -1.0, 3.0], [0.5, -0.5, 2.0], [-1.0, -2.0, 4.0]])
    # The call from the issue: vmap over eyes.
    hits = jax.vmap(lambda e: jc.closest_hit(
        floor_bvh, jc.Camera.look_at(e, target, width=8, height=8).rays()))(eyes)
    assert hits.t.shape == (3, 64) and bool(jnp.all(hits.prim >= 0))
    for k in range(3):  # each equals the eager camera
        eager = jc.closest_hit(floor_bvh, jc.Camera.look_at(np.asarray(eyes[k]), np.zeros(3),
                                                           width=8, height=8).rays())
        np.testing.assert_allclose(np.asarray(hits.t[k]), np.asarray(eager.t), rtol=1e-6)

    def depth(eye, tgt):
        return jnp.sum(jc.closest_hit(floor_bvh, jc.Camera.look_at(eye, tgt, width=8, height=8).rays()).t)

    depth_jit = jax.jit(depth)  # one compile, reused for the finite differences
    np.testing.assert_allclose(float(depth_jit(eyes[0], target)), float(jnp.sum(hits.t[0])), rtol=1e-6)
    g_eye, g_target = jax.jit(jax.grad(depth, argnums=(0, 1)))(eyes[0], target)
    for g, x, which in ((g_eye, eyes[0], 0), (g_target, target, 1)):
        assert bool(jnp.all(jnp.isfinite(g)))
        for axis in range(3):
            step = jnp.zeros(3).at[axis].set(1e-2)
            args_p = [eyes[0], target]
            args_m = [eyes[0], target]
            args_p[which], args_m[which] = x + step, x - step
            fd = (depth_jit(*args_p) - depth_jit(*args_m)) / 2e-2
            np.testing.assert_allclose(float(g[axis]), float(fd), rtol=2e-2, atol=2e-2)


def test_from_intrinsics_is_differentiable(floor_bvh):
    e = np.eye(4)
    e[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking down -z from above
    e[:3, 3] = [0.2, 0.1, 3.0]

    def depth(k, ext):
        return jnp.sum(jc.closest_hit(floor_bvh, jc.Camera.from_intrinsics(k, ext, 8, 6).rays()).t)

    gk, ge = jax.grad(depth, argnums=(0, 1))(jnp.asarray(K), jnp.asarray(e))
    depth = jax.jit(depth)
    assert bool(jnp.all(jnp.isfinite(gk))) and bool(jnp.all(jnp.isfinite(ge)))
    for g, which, index in ((gk, 0, (0, 0)), (gk, 0, (1, 2)), (ge, 1, (2, 3))):
        base = [jnp.asarray(K), jnp.asarray(e)]
        plus, minus = list(base), list(base)
        plus[which] = base[which].at[index].add(1e-2)
        minus[which] = base[which].at[index].add(-1e-2)
        fd = (depth(*plus) - depth(*minus)) / 2e-2
        np.testing.assert_allclose(float(g[index]), float(fd), rtol=2e-2, atol=1e-3)


def test_camera_bad_input():
    e = _extrinsic()
    bad_k = {
        "not 3x3": np.eye(4), "nan": np.where(np.eye(3) > 0, np.nan, 0.0),
        "zero fx": np.diag([0.0, 10.0, 1.0]), "zero fy": np.diag([10.0, 0.0, 1.0]),
        "last row": np.array([[10.0, 0, 5], [0, 10, 5], [0, 0, 2.0]]),
    }
    for why, k in bad_k.items():
        with pytest.raises(ValueError, match="^K must"):
            jc.Camera.from_intrinsics(k, e, W, H)
    scaled, sheared, mirrored, inf = e.copy(), e.copy(), e.copy(), e.copy()
    scaled[:3, :3] *= 2
    sheared[0, 1] += 0.1
    mirrored[:3, 0] *= -1
    inf[0, 3] = np.inf
    bottom = e.copy()
    bottom[3, 0] = 1.0
    for ext in (scaled, sheared, mirrored, inf, bottom, np.eye(3)):
        with pytest.raises(ValueError, match="^extrinsic must"):
            jc.Camera.from_intrinsics(K, ext, W, H)
    for w, h, name in ((0, 5, "width"), (5, 0, "height"), (True, 5, "width"), (2.5, 5, "width")):
        with pytest.raises(ValueError, match=f"^{name} must"):
            jc.Camera.from_intrinsics(K, e, w, h)
    with pytest.raises(ValueError, match="^target must differ"):
        jc.Camera.look_at((1.0, 2.0, 3.0), (1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="^up must not be parallel"):
        jc.Camera.look_at((0.0, 3.0, 0.0), (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="^eye must"):
        jc.Camera.look_at((0.0, np.nan, 0.0), (0.0, 0.0, 0.0))


# --- LiDAR ------------------------------------------------------------------------------
ROOM = np.array([8.0, 6.0, 3.0])  # a closed box room centred at the origin
ELEVATIONS = [-90.0, -45.0, -15.0, -2.5, 0.0, 7.0, 30.0, 90.0]
AZIMUTHS = 64


@pytest.fixture(scope="module")
def room_bvh():
    return jc.BVH.build(jc.Mesh.from_trimesh(trimesh.creation.box(extents=ROOM)))


def _wall_distance(p, d):
    """Exact distance from p (inside) along unit d to the room's walls, float64."""
    half = ROOM / 2
    with np.errstate(divide="ignore"):
        t = np.where(d > 0, (half - p) / d, np.where(d < 0, (-half - p) / d, np.inf))
    return t.min(axis=-1)


POSITION = np.array([0.7, -0.4, 0.3])
YAW = Rotation.from_euler("zyx", [35.0, 5.0, -3.0], degrees=True).as_matrix()


def test_spinning_lidar_measures_the_room(room_bvh):
    lidar = jc.Lidar.spinning(POSITION, ELEVATIONS, AZIMUTHS, rotation=YAW)
    assert lidar.count == len(ELEVATIONS) * AZIMUTHS == lidar.rays().count
    result = jc.scan(room_bvh, lidar)
    world = np.asarray(lidar.directions, np.float64) @ YAW.T
    exact = _wall_distance(POSITION, world)
    assert bool(jnp.all(result.returned))
    np.testing.assert_allclose(np.asarray(result.range), exact, atol=1e-5)
    image = np.asarray(jc.range_image(lidar, result))
    assert image.shape == (len(ELEVATIONS), AZIMUTHS)
    np.testing.assert_allclose(image, exact.reshape(len(ELEVATIONS), AZIMUTHS), atol=1e-5)


def test_each_elevation_holds_azimuth_count_rays():
    lidar = jc.Lidar.spinning(POSITION, ELEVATIONS, AZIMUTHS)
    d = np.asarray(lidar.directions, np.float64)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1, atol=1e-6)
    el = np.rad2deg(np.arcsin(np.clip(d[:, 2], -1, 1)))
    nearest = np.abs(el[:, None] - np.asarray(ELEVATIONS)[None]).argmin(axis=1)
    np.testing.assert_allclose(el, np.asarray(ELEVATIONS)[nearest], atol=0.05)
    np.testing.assert_array_equal(np.bincount(nearest), [AZIMUTHS] * len(ELEVATIONS))
    np.testing.assert_array_equal(nearest, np.repeat(np.arange(len(ELEVATIONS)), AZIMUTHS))
    # Azimuth 0 along x, then counterclockwise seen from above (x towards y), REP 103.
    row = d[4 * AZIMUTHS:5 * AZIMUTHS]  # elevation 0
    az = np.rad2deg(np.arctan2(row[:, 1], row[:, 0])) % 360
    np.testing.assert_allclose(az, 360 * np.arange(AZIMUTHS) / AZIMUTHS, atol=1e-4)


def test_max_and_min_range(room_bvh):
    lidar = jc.Lidar.spinning(POSITION, ELEVATIONS, AZIMUTHS, max_range=3.0, min_range=1.0)
    rays = lidar.rays()
    assert float(rays.tmax[0]) == 3.0 and float(rays.tmin[0]) == 1.0  # prunes traversal
    result = jc.scan(room_bvh, lidar)
    exact = _wall_distance(POSITION, np.asarray(lidar.directions, np.float64))
    clear = np.abs(exact - 3.0) > 1e-4
    got = np.asarray(result.range)
    assert np.all(np.isinf(got[clear & (exact > 3.0)]))
    np.testing.assert_allclose(got[exact < 3.0 - 1e-4], exact[exact < 3.0 - 1e-4], atol=1e-5)
    assert ((exact > 3.0) & clear).any() and (exact < 3.0).any()
    assert np.all(got[np.isfinite(got)] >= 1.0)


def test_min_range_sees_through_near_clutter():
    # A small box 0.5 in front of the sensor: with min_range 1 the beams pass it.
    clutter = trimesh.creation.box(extents=(0.2, 0.2, 0.2))
    clutter.apply_translation(POSITION + [0.6, 0.0, 0.0])
    bvh = jc.BVH.build([jc.Mesh.from_trimesh(trimesh.creation.box(extents=ROOM)),
                        jc.Mesh.from_trimesh(clutter)])
    lidar = jc.Lidar.spinning(POSITION, ELEVATIONS, AZIMUTHS, min_range=1.0)
    near = jc.Lidar.spinning(POSITION, ELEVATIONS, AZIMUTHS)
    blocked = np.asarray(jc.scan(bvh, near).hits.geom) == 1
    assert blocked.sum() >= 1
    result = jc.scan(bvh, lidar)
    exact = _wall_distance(POSITION, np.asarray(lidar.directions, np.float64))
    np.testing.assert_allclose(np.asarray(result.range), exact, atol=1e-5)
    assert np.all(np.asarray(result.hits.geom) == 0)


def test_point_clouds_and_intensity(room_bvh):
    lidar = jc.Lidar.spinning(POSITION, ELEVATIONS, AZIMUTHS, rotation=YAW)
    result = jc.scan(room_bvh, lidar, albedo=0.6)
    local, ok = jc.point_cloud(lidar, result, frame="sensor")
    world, ok_w = jc.point_cloud(lidar, result, frame="world")
    assert bool(jnp.all(ok)) and bool(jnp.all(ok_w))
    np.testing.assert_allclose(np.asarray(world), np.asarray(local) @ YAW.T + POSITION, atol=1e-5)
    # World points lie on the walls.
    on_wall = np.abs(np.abs(np.asarray(world)) - ROOM / 2).min(axis=1)
    assert on_wall.max() < 1e-5
    # Intensity: albedo |cos| / r^2 with the wall's normal (the axis of the nearest wall).
    d = np.asarray(lidar.directions, np.float64) @ YAW.T
    axis = np.abs(np.abs(np.asarray(world)) - ROOM / 2).argmin(axis=1)
    cos = np.abs(d[np.arange(d.shape[0]), axis])
    r = _wall_distance(POSITION, d)
    np.testing.assert_allclose(np.asarray(result.intensity), 0.6 * cos / r**2, rtol=1e-4, atol=1e-7)


def test_noise_and_dropout_with_a_key(room_bvh):
    lidar = jc.Lidar.spinning(POSITION, ELEVATIONS, AZIMUTHS)
    exact = _wall_distance(POSITION, np.asarray(lidar.directions, np.float64))
    noisy = jax.jit(lambda k: jc.scan(room_bvh, lidar, k, range_noise=0.02, dropout=0.25))
    a, b, c = noisy(jax.random.PRNGKey(0)), noisy(jax.random.PRNGKey(0)), noisy(jax.random.PRNGKey(1))
    np.testing.assert_array_equal(np.asarray(a.range), np.asarray(b.range))  # reproducible
    assert not np.array_equal(np.asarray(a.range), np.asarray(c.range))
    ranges = np.concatenate([np.asarray(a.range), np.asarray(c.range)])
    truth = np.concatenate([exact, exact])
    kept = np.isfinite(ranges)
    assert 0.18 < 1 - kept.mean() < 0.32  # 1024 beams, p = 0.25
    err = ranges[kept] - truth[kept]
    assert abs(err.mean()) < 0.004 and 0.016 < err.std() < 0.024
    assert np.all(np.asarray(a.intensity)[~np.isfinite(np.asarray(a.range))] == 0)


def test_scans_vmap_over_poses(room_bvh):
    lidar = jc.Lidar.spinning(POSITION, ELEVATIONS, AZIMUTHS)
    poses = jnp.array([[0.0, 0.0, 0.0], [1.5, 1.0, -0.5], [-3.0, 2.0, 1.0]])
    images = jax.jit(jax.vmap(lambda p: jc.range_image(lidar, jc.scan(room_bvh, lidar.at(p)))))(poses)
    assert images.shape == (3, len(ELEVATIONS), AZIMUTHS)
    d = np.asarray(lidar.directions, np.float64)
    for k in range(3):
        exact = _wall_distance(np.asarray(poses[k], np.float64), d)
        np.testing.assert_allclose(np.asarray(images[k]).reshape(-1), exact, atol=1e-5)


def test_lidar_from_a_direction_table(room_bvh):
    rng = np.random.default_rng(5)
    table = rng.normal(size=(512, 3)) * rng.uniform(0.5, 3.0, size=(512, 1))
    lidar = jc.Lidar.from_directions(POSITION, table, max_range=100.0)
    result = jc.scan(room_bvh, lidar)
    unit = table / np.linalg.norm(table, axis=1, keepdims=True)
    np.testing.assert_allclose(np.asarray(result.range), _wall_distance(POSITION, unit), atol=1e-5)
    assert jc.range_image(lidar, result).shape == (1, 512)


def test_lidar_bad_input():
    with pytest.raises(ValueError, match="^elevations_deg must lie in"):
        jc.Lidar.spinning(POSITION, [0.0, 91.0], 8)
    with pytest.raises(ValueError, match="^elevations_deg must lie in"):
        jc.Lidar.spinning(POSITION, [-90.5], 8)
    with pytest.raises(ValueError, match="^elevations_deg must"):
        jc.Lidar.spinning(POSITION, [], 8)
    for count in (0, -3, True, 4.0):
        with pytest.raises(ValueError, match="^azimuth_count must"):
            jc.Lidar.spinning(POSITION, [0.0], count)
    with pytest.raises(ValueError, match="^min_range must be <= max_range"):
        jc.Lidar.spinning(POSITION, [0.0], 8, max_range=1.0, min_range=2.0)
    with pytest.raises(ValueError, match="^min_range must"):
        jc.Lidar.spinning(POSITION, [0.0], 8, min_range=-1.0)
    with pytest.raises(ValueError, match="^rotation must"):
        jc.Lidar.spinning(POSITION, [0.0], 8, rotation=2 * np.eye(3))
    with pytest.raises(ValueError, match="^position must"):
        jc.Lidar.spinning((0.0, np.nan, 0.0), [0.0], 8)
    with pytest.raises(ValueError, match="^directions must"):
        jc.Lidar.from_directions(POSITION, np.zeros((4, 3)))
    lidar = jc.Lidar.spinning(POSITION, [0.0], 8)
    bvh = jc.BruteForce.build(jc.Mesh.from_trimesh(trimesh.creation.box()))
    with pytest.raises(ValueError, match="^key must"):
        jc.scan(bvh, lidar, range_noise=0.1)
    with pytest.raises(ValueError, match="^dropout must"):
        jc.scan(bvh, lidar, jax.random.PRNGKey(0), dropout=1.5)
