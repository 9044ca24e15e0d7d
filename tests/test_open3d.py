"""The Open3D adapter (:mod:`jaxcast.open3d`) against jaxcast.testing's float64
references, with Open3D's documented keys, dtypes and shapes (these need no Open3D);
then a few checks against real Open3D where it is installed; and leading batch shapes
in the core API (reshaped shared batches, so no new compiles).

The adapter runs on the contract's scene (two spheres, one geometry each) in batches
of CONTRACT_CHUNK, so its queries reuse the contract's compiled programs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcast as jc
import jaxcast.open3d as jo3d
from conftest import CONTRACT_CHUNK, N_RAYS, assert_closest_hits_match, float32_ambiguity, two_spheres
from jaxcast.testing import closest_point as ref_closest, hit_distances, random_rays, winding_number

INVALID = np.uint32(jo3d.INVALID_ID)


@pytest.fixture(scope="module")
def spheres():
    """``(vertices float32, faces, split)``: the two spheres, faces ``[split:]`` the second."""
    v, f = two_spheres()
    return v.astype(np.float32), f, f.shape[0] // 2


@pytest.fixture(scope="module")
def spheres_scene(spheres):
    v, f, split = spheres
    scene = jo3d.RaycastingScene()
    assert scene.add_triangles(v[: f[:split].max() + 1], f[:split]) == 0
    second = f[split:] - f[split:].min()
    assert scene.add_triangles(v[f[split:].min():], second.astype(np.uint32)) == 1
    return scene


@pytest.fixture(scope="module")
def spheres_rays(spheres):
    """``(64, 6)`` float32 rays through the spheres' box."""
    v, _, _ = spheres
    o, d = random_rays(np.random.default_rng(2), v.min(0), v.max(0), CONTRACT_CHUNK)
    return np.concatenate([o, d], axis=1).astype(np.float32)


def _unit_normals(v, f):
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def test_cast_rays_matches_the_float64_reference_in_open3d_shapes(spheres, spheres_scene,
                                                                 spheres_rays):
    v, f, split = spheres
    v = v.astype(np.float64)
    scene, rays = spheres_scene, spheres_rays.reshape(8, -1, 6)
    ans = scene.cast_rays(rays)
    shapes = {"t_hit": (), "geometry_ids": (), "primitive_ids": (), "primitive_uvs": (2,),
              "primitive_normals": (3,)}
    dtypes = {"t_hit": np.float32, "geometry_ids": np.uint32, "primitive_ids": np.uint32,
              "primitive_uvs": np.float32, "primitive_normals": np.float32}
    assert set(ans) == set(shapes)
    for key, value in ans.items():
        assert isinstance(value, np.ndarray) and value.dtype == dtypes[key], key
        assert value.shape == rays.shape[:-1] + shapes[key], key
    flat = {k: x.reshape((CONTRACT_CHUNK,) + x.shape[2:]) for k, x in ans.items()}
    hit = flat["geometry_ids"] != INVALID
    prim = np.where(hit, flat["primitive_ids"].astype(np.int64) + split * flat["geometry_ids"], -1)
    o, d = (x.astype(np.float64) for x in np.split(spheres_rays, 2, axis=1))
    hits = jc.Hits(t=flat["t_hit"], prim=prim, u=flat["primitive_uvs"][:, 0],
                   v=flat["primitive_uvs"][:, 1], geom=None, row=None)
    clear, _, p_ref = assert_closest_hits_match(hits, v, f, o, d)
    assert np.all(flat["primitive_ids"][~hit] == INVALID) and np.all(flat["primitive_uvs"][~hit] == 0)
    assert np.all((flat["geometry_ids"][hit] == 1) == (prim[hit] >= split))
    np.testing.assert_allclose(flat["primitive_normals"][hit], _unit_normals(v, f)[prim[hit]], atol=1e-6)
    # The barycentrics place the hit on its ray.
    a, b, c = (v[f[prim[hit], k]] for k in range(3))
    uv = flat["primitive_uvs"][hit].astype(np.float64)
    point = (1 - uv.sum(1))[:, None] * a + uv[:, :1] * b + uv[:, 1:] * c
    ray_point = o[hit] + flat["t_hit"][hit, None] * d[hit]
    assert np.abs(point - ray_point).max() < 1e-4 * np.abs(v).max()
    # test_occlusions answers as cast_rays, and tnear/tfar bound the interval.
    occluded = scene.test_occlusions(rays)
    assert occluded.dtype == bool and occluded.shape == rays.shape[:-1]
    np.testing.assert_array_equal(occluded.reshape(-1)[clear], (p_ref >= 0)[clear])
    t = flat["t_hit"]
    beyond = scene.test_occlusions(rays, tfar=float(np.median(t[hit])) / 2).reshape(-1)
    assert not np.any(beyond & clear & (t > float(np.median(t[hit]))))


def test_count_and_list_intersections_match_the_reference(spheres, spheres_scene, spheres_rays):
    v, f, split = spheres
    v = v.astype(np.float64)
    scene, rays, n = spheres_scene, spheres_rays, CONTRACT_CHUNK
    o, d = (x.astype(np.float64) for x in np.split(rays, 2, axis=1))
    counts = scene.count_intersections(rays)
    assert counts.dtype == np.int32 and counts.shape == (n,)
    listed = scene.list_intersections(rays)
    assert set(listed) == {"ray_splits", "ray_ids", "geometry_ids", "primitive_ids",
                           "primitive_uvs", "t_hit"}
    x = int(counts.sum())
    assert listed["ray_splits"].shape == (n + 1,) and listed["ray_splits"].dtype == np.uint32
    for key, shape, dtype in (("ray_ids", (x,), np.uint32), ("geometry_ids", (x,), np.uint32),
                              ("primitive_ids", (x,), np.uint32), ("primitive_uvs", (x, 2), np.float32),
                              ("t_hit", (x,), np.float32)):
        assert listed[key].shape == shape and listed[key].dtype == dtype, key
    np.testing.assert_array_equal(np.diff(listed["ray_splits"].astype(np.int64)), counts)
    np.testing.assert_array_equal(listed["ray_ids"], np.repeat(np.arange(n), counts))
    t_all = hit_distances(v, f, o, d)  # (rays, faces), inf where a face is not hit
    clear = ~float32_ambiguity(v, f, o, d).crossings
    assert clear.mean() > 0.9
    np.testing.assert_array_equal(counts[clear], np.isfinite(t_all).sum(axis=1)[clear])
    splits = listed["ray_splits"].astype(np.int64)
    prim = listed["primitive_ids"].astype(np.int64) + split * listed["geometry_ids"]
    for i in np.flatnonzero(clear):
        part = slice(splits[i], splits[i + 1])
        faces = np.flatnonzero(np.isfinite(t_all[i]))
        faces = faces[np.argsort(t_all[i, faces])]
        np.testing.assert_array_equal(prim[part], faces)
        np.testing.assert_allclose(listed["t_hit"][part], t_all[i, faces], rtol=1e-5, atol=1e-6)


def test_point_queries_match_the_reference(spheres, spheres_scene):
    v, f, split = spheres
    v = v.astype(np.float64)
    scene = spheres_scene
    lo, hi = v.min(0), v.max(0)
    rng = np.random.default_rng(5)
    points = rng.uniform(lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo), (4, CONTRACT_CHUNK // 4, 3))
    points = points.astype(np.float32)
    flat = points.reshape(-1, 3).astype(np.float64)
    q_ref, d_ref, _ = ref_closest(v, f, flat)
    diag = float(np.linalg.norm(hi - lo))
    ans = scene.compute_closest_points(points)
    assert set(ans) == {"points", "geometry_ids", "primitive_ids", "primitive_uvs", "primitive_normals"}
    for key, shape, dtype in (("points", (3,), np.float32), ("geometry_ids", (), np.uint32),
                              ("primitive_ids", (), np.uint32), ("primitive_uvs", (2,), np.float32),
                              ("primitive_normals", (3,), np.float32)):
        assert ans[key].shape == points.shape[:-1] + shape and ans[key].dtype == dtype, key
    np.testing.assert_allclose(np.linalg.norm(ans["points"].reshape(-1, 3) - flat, axis=1), d_ref,
                               atol=1e-5 * diag)
    prim = (ans["primitive_ids"].astype(np.int64) + split * ans["geometry_ids"]).reshape(-1)
    np.testing.assert_allclose(ans["primitive_normals"].reshape(-1, 3), _unit_normals(v, f)[prim], atol=1e-6)
    distance = scene.compute_distance(points)
    assert distance.shape == points.shape[:-1] and distance.dtype == np.float32
    np.testing.assert_allclose(distance.reshape(-1), d_ref, atol=1e-5 * diag)
    # Occupancy is parity (Open3D's rule): the spheres' overlap, wound twice, is outside.
    inside = np.round(winding_number(v, f, flat)) % 2 == 1
    off_surface = d_ref > 1e-4 * diag
    occupancy = scene.compute_occupancy(points)
    assert occupancy.shape == points.shape[:-1] and occupancy.dtype == np.float32
    np.testing.assert_array_equal(occupancy.reshape(-1)[off_surface], inside[off_surface])
    signed = scene.compute_signed_distance(points, nsamples=3)
    np.testing.assert_allclose(signed.reshape(-1)[off_surface],
                               np.where(inside, -d_ref, d_ref)[off_surface], atol=1e-5 * diag)


def test_pinhole_rays_are_open3d_s_and_jaxcast_s_camera():
    K = np.array([[100.0, 0.5, 32.0], [0.0, 110.0, 24.0], [0.0, 0.0, 1.0]])
    angle = 0.3
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    extrinsic = np.eye(4)
    extrinsic[:3, :3], extrinsic[:3, 3] = R, [0.1, -0.2, 2.0]
    width, height = 12, 7  # test_sensors' image size: its camera programs are reused
    rays = jo3d.RaycastingScene.create_rays_pinhole(K, extrinsic, width, height)
    assert rays.shape == (height, width, 6) and rays.dtype == np.float32
    camera = jc.Camera.from_intrinsics(K, extrinsic, width, height)
    assert jax.eval_shape(lambda: camera.rays(flat=False)).shape == (height, width)
    ours = camera.rays().reshape(height, width)
    np.testing.assert_allclose(rays[..., :3], np.asarray(ours.origins), atol=1e-6)
    # Open3D's directions are K^-1 (x + 0.5, y + 0.5, 1) in world axes: depth 1 along the
    # optical axis, parallel to jaxcast's unit directions.
    d = rays[..., 3:].astype(np.float64)
    np.testing.assert_allclose(d @ R.T[:, 2], 1.0, atol=1e-6)
    unit = d / np.linalg.norm(d, axis=-1, keepdims=True)
    np.testing.assert_allclose(unit, np.asarray(ours.directions), atol=1e-6)
    looking = jo3d.RaycastingScene.create_rays_pinhole(fov_deg=60.0, center=[0.0, 0.0, 0.0],
                                                       eye=[1.0, 2.0, 3.0], up=[0.0, 1.0, 0.0],
                                                       width_px=8, height_px=6)
    assert looking.shape == (6, 8, 6)
    np.testing.assert_allclose(looking[..., :3], np.broadcast_to([1.0, 2.0, 3.0], (6, 8, 3)), atol=1e-6)
    centre = looking[..., 3:].mean(axis=(0, 1))
    np.testing.assert_allclose(centre / np.linalg.norm(centre), -np.array([1, 2, 3]) / np.sqrt(14), atol=1e-6)


def test_bad_arguments_name_themselves():
    with pytest.raises(ValueError, match="device"):
        jo3d.RaycastingScene(device="CUDA:0")
    scene = jo3d.RaycastingScene()
    with pytest.raises(ValueError, match="vertex_positions"):
        scene.add_triangles(np.zeros((3, 2)), np.zeros((1, 3), int))
    with pytest.raises(ValueError, match="add_triangles"):
        scene.add_triangles("mesh.obj")
    scene.add_triangles(np.eye(3), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="rays"):
        scene.cast_rays(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="query_points"):
        scene.compute_distance(np.full((2, 3), np.nan))
    with pytest.raises(ValueError, match="tfar"):
        scene.test_occlusions(np.zeros((1, 6)), tfar=float("nan"))
    with pytest.raises(ValueError, match="create_rays_pinhole"):
        jo3d.RaycastingScene.create_rays_pinhole(np.eye(3), np.eye(4), 4)


def test_an_empty_scene_misses_everything():
    scene = jo3d.RaycastingScene()
    rays = np.tile([0.0, 0, 0, 0, 0, 1], (2, 3, 1))
    ans = scene.cast_rays(rays)
    assert ans["t_hit"].shape == (2, 3) and np.all(np.isinf(ans["t_hit"]))
    assert np.all(ans["geometry_ids"] == INVALID)
    assert scene.count_intersections(rays).sum() == 0
    assert scene.list_intersections(rays)["ray_splits"].shape == (7,)
    assert np.all(scene.compute_occupancy(np.zeros((5, 3))) == 0)


# --- against real Open3D ---------------------------------------------------------------
def test_open3d_tensors_in_and_out_and_install(spheres, spheres_rays):
    o3d = pytest.importorskip("open3d")
    v, f, _ = spheres
    theirs = o3d.t.geometry.RaycastingScene()
    theirs.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f.astype(np.uint32)))
    ours = jo3d.RaycastingScene()
    legacy = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v.astype(np.float64)),
                                       o3d.utility.Vector3iVector(f.astype(np.int32)))
    assert ours.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(legacy)) == 0
    assert jc.Mesh.from_open3d(legacy).num_faces == f.shape[0]
    rays = o3d.core.Tensor(spheres_rays)
    want, got = theirs.cast_rays(rays), ours.cast_rays(rays)
    assert set(got) == set(want)
    for key in want:
        assert isinstance(got[key], o3d.core.Tensor), key
        assert got[key].dtype == want[key].dtype and got[key].shape == want[key].shape, key
    want, got = ({k: x.numpy() for k, x in a.items()} for a in (want, got))
    o, d = (x.astype(np.float64) for x in np.split(spheres_rays, 2, axis=1))
    clear = ~float32_ambiguity(v.astype(np.float64), f, o, d).closest
    np.testing.assert_array_equal(got["primitive_ids"][clear], want["primitive_ids"][clear])
    hit = clear & (want["geometry_ids"] != INVALID)
    np.testing.assert_allclose(got["t_hit"][hit], want["t_hit"][hit], rtol=1e-5)
    np.testing.assert_allclose(got["primitive_normals"][hit], want["primitive_normals"][hit], atol=1e-5)
    np.testing.assert_allclose(got["primitive_uvs"][hit], want["primitive_uvs"][hit], atol=1e-4)
    look = (60.0, [0.0, 0, 0], [1.0, 2, 3], [0.0, 1, 0], 8, 6)  # fov, center, eye, up, w, h
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(*look)
    np.testing.assert_allclose(jo3d.RaycastingScene.create_rays_pinhole(*look), rays.numpy(),
                               rtol=1e-6, atol=1e-7)
    K = np.array([[100.0, 0.5, 32.0], [0.0, 110.0, 24.0], [0.0, 0.0, 1.0]])
    extrinsic = np.array([[0.0, 1, 0, 0.1], [-1, 0, 0, 0.2], [0, 0, 1, 2], [0, 0, 0, 1]])
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(o3d.core.Tensor(K), o3d.core.Tensor(extrinsic),
                                                              8, 6)
    ours = jo3d.RaycastingScene.create_rays_pinhole(o3d.core.Tensor(K), o3d.core.Tensor(extrinsic), 8, 6)
    assert isinstance(ours, o3d.core.Tensor)
    np.testing.assert_allclose(ours.numpy(), rays.numpy(), rtol=1e-6, atol=1e-7)
    original = o3d.t.geometry.RaycastingScene
    with jo3d.installed():
        assert jo3d.is_installed() and o3d.t.geometry.RaycastingScene is jo3d.Open3DRaycastingScene
        installed = o3d.t.geometry.RaycastingScene()
        installed.add_triangles(v, f)
        assert isinstance(installed.compute_distance(np.zeros((2, 3), np.float32)), o3d.core.Tensor)
    assert not jo3d.is_installed() and o3d.t.geometry.RaycastingScene is original
    jo3d.install()
    jo3d.install()
    jo3d.uninstall()
    assert o3d.t.geometry.RaycastingScene is original


# --- leading batch shapes in the core API ------------------------------------------------
def test_queries_keep_the_batch_shape(fandisk_bvh, fandisk_rays):
    o, d = (np.asarray(x, np.float32) for x in fandisk_rays)
    flat = jc.Rays(o, d)
    image = jc.Rays(o.reshape(32, 32, 3), d.reshape(32, 32, 3))
    assert image.shape == (32, 32) and image.count == N_RAYS and image.reshape(-1).shape == (N_RAYS,)
    want, got = jc.closest_hit(fandisk_bvh, flat), jc.closest_hit(fandisk_bvh, image)
    for name, value in got._asdict().items():
        assert value.shape == (32, 32), name
        np.testing.assert_array_equal(np.asarray(value).reshape(-1), getattr(want, name), err_msg=name)
    np.testing.assert_array_equal(np.asarray(image.at(got.t)).reshape(-1, 3), flat.at(want.t))
    # Secondary rays keep the image's shape: the same rays as spawned from the flat batch.
    light = np.broadcast_to(np.float32([0.3, 1.0, 0.2]), (32, 32, 3))
    spawned = jc.spawn(image, got, light, fandisk_bvh, tmax=np.full((32, 32), 2.0))
    spawned_flat = jc.spawn(flat, want, light.reshape(-1, 3), fandisk_bvh, tmax=2.0)
    assert spawned.shape == (32, 32)
    for a, b in zip(jax.tree_util.tree_leaves(spawned), jax.tree_util.tree_leaves(spawned_flat)):
        np.testing.assert_array_equal(np.asarray(a).reshape(np.shape(b)), b)
    points = o.reshape(4, 8, 32, 3)
    want, got = jc.closest_point(fandisk_bvh, o), jc.closest_point(fandisk_bvh, points)
    assert got.point.shape == (4, 8, 32, 3) and got.distance.shape == (4, 8, 32)
    np.testing.assert_array_equal(np.asarray(got.distance).reshape(-1), want.distance)
    np.testing.assert_array_equal(np.asarray(got.point).reshape(-1, 3), want.point)
    # Traced (jit, grad: shapes only, nothing compiled) the batch shape is kept too.
    t = jax.eval_shape(lambda a, b: jc.closest_hit(fandisk_bvh, jc.Rays(a, b)).t,
                       o.reshape(32, 32, 3), d.reshape(32, 32, 3))
    assert t.shape == (32, 32)
    grad = jax.eval_shape(jax.grad(lambda p: jnp.sum(jc.distance(fandisk_bvh, p))), points)
    assert grad.shape == points.shape


def test_habits_from_other_libraries_get_told_what_to_do(fandisk_bvh, fandisk_rays):
    o, d = fandisk_rays
    with pytest.raises(ValueError, match=r"jc\.Rays\(origins, directions\)"):
        jc.closest_hit(fandisk_bvh, o, d)
    with pytest.raises(ValueError, match=r"jc\.Rays\(origins, directions\)"):
        jc.all_hits(fandisk_bvh, o, d)
    with pytest.raises(ValueError, match=r"from_open3d"):
        jc.any_hit(fandisk_bvh, np.concatenate([o, d], axis=1))
    tmin = np.zeros(len(o))
    tmin[[3, 17]] = 5.0
    with pytest.raises(ValueError, match=r"2 rays have tmin > tmax \(first: 3, 17\)"):
        jc.Rays(o, d, tmin=tmin, tmax=1.0)
    with pytest.raises(ValueError, match=r"\(first: \(0, 3\), \(0, 17\)\)"):
        jc.Rays(o.reshape(32, 32, 3), d.reshape(32, 32, 3), tmin=tmin.reshape(32, 32), tmax=1.0)
    rays = jc.Rays.from_open3d(np.concatenate([o, d], axis=1).reshape(2, -1, 6))
    assert rays.shape == (2, N_RAYS // 2)
    np.testing.assert_array_equal(np.asarray(rays.directions).reshape(-1, 3), np.asarray(d, np.float32))
