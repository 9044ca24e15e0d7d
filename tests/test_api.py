"""The API boundary: bad input raises ValueError naming the argument; jit, vmap and
float64 work through the public functions."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcast as jc

TRI_V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
TRI_F = np.array([[0, 1, 2]])
O = np.array([[0.2, 0.2, 1.0], [0.3, 0.3, 1.0]])
D = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])


@pytest.mark.parametrize("kwargs,name", [
    (dict(origins=np.zeros((2, 2)), directions=D), "origins"),
    (dict(origins=O, directions=np.zeros((2, 3, 1))), "directions"),
    (dict(origins=np.array([[0, 0, np.nan], [0, 0, 0]]), directions=D), "origins"),
    (dict(origins=O, directions=np.array([[0, 0, np.inf], [0, 0, 1]])), "directions"),
    (dict(origins=O, directions=np.array([[0, 0, 0], [0, 0, 1.0]])), "directions"),
    (dict(origins=O, directions=D[:1]), "same N"),
    (dict(origins=O, directions=D, tmin=2.0, tmax=1.0), "tmin"),
    (dict(origins=O, directions=D, tmin=-1.0), "tmin"),
    (dict(origins=O, directions=D, tmax=np.array([1.0, np.nan])), "tmax"),
    (dict(origins=O, directions=D, tmax=np.ones(3)), "tmax"),
])
def test_bad_rays_raise_value_error_naming_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=name):
        jc.Rays(**kwargs)


@pytest.mark.parametrize("vertices,faces,name", [
    (TRI_V, np.array([[0, 1, 3]]), "faces"),
    (TRI_V, np.array([[0, 1, -1]]), "faces"),
    (TRI_V, np.zeros((0, 3), int), "faces"),
    (TRI_V, np.array([[0, 1]]), "faces"),
    (np.zeros((0, 3)), TRI_F, "vertices"),
    (TRI_V[:, :2], TRI_F, "vertices"),
    (np.array([[0, 0, 0], [1, np.nan, 0], [0, 1, 0]]), TRI_F, "vertices"),
    (np.array([[0, 0, 0], [1, np.inf, 0], [0, 1, 0]]), TRI_F, "vertices"),
])
def test_bad_meshes_raise_value_error_naming_the_argument(vertices, faces, name):
    with pytest.raises(ValueError, match=name):
        jc.Mesh(vertices, faces)


def test_bad_build_and_query_arguments():
    mesh = jc.Mesh(TRI_V, TRI_F)
    with pytest.raises(ValueError, match="leaf_size"):
        jc.BVH.build(mesh, leaf_size=0)
    with pytest.raises(ValueError, match="leaf_size"):
        jc.BVH.build(mesh, leaf_size=17)
    with pytest.raises(ValueError, match="mesh"):
        jc.BVH.build(TRI_V)
    bvh = jc.BVH.build(mesh)
    rays = jc.Rays(O, D)
    with pytest.raises(ValueError, match="kernel"):
        jc.closest_hit(bvh, rays, kernel="fast")
    with pytest.raises(ValueError, match="rays"):
        jc.closest_hit(bvh, (O, D))
    with pytest.raises(ValueError, match="accel"):
        jc.any_hit(mesh, rays)
    with pytest.raises(ValueError, match="vertices"):
        bvh.refit(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="vertices"):
        bvh.refit(np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="path"):
        jc.load("/nonexistent/mesh.obj")


def test_nan_rays_inside_jit_miss_and_zero_directions_too():
    """Inside jit values cannot be validated: documented to miss."""
    bvh = jc.BVH.build(jc.Mesh(TRI_V, TRI_F))

    @jax.jit
    def cast(o, d):
        return jc.closest_hit(bvh, jc.Rays(o, d))

    o = jnp.array([[0.2, 0.2, 1.0], [jnp.nan, 0.2, 1.0], [0.2, 0.2, 1.0]])
    d = jnp.array([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 0.0]])
    hits = cast(o, d)
    np.testing.assert_array_equal(np.asarray(hits.prim), [0, -1, -1])
    assert np.isinf(np.asarray(hits.t)[1:]).all()


def test_jit_and_vmap_over_cameras(fandisk_bvh, fandisk):
    lo, hi = fandisk.bounds()
    center = (lo + hi) / 2
    r = float(np.linalg.norm(hi - lo))
    cams = [jc.Camera.look_at(center + r * np.array(e), center, width=16, height=12)
            for e in ([0, 0, 1.5], [1.5, 0, 0], [0, 1.5, 0.1])]
    origins = jnp.stack([c.rays().origins for c in cams])
    dirs = jnp.stack([c.rays().directions for c in cams])
    batched = jax.jit(jax.vmap(lambda o, d: jc.closest_hit(fandisk_bvh, jc.Rays(o, d))))(origins, dirs)
    for i, c in enumerate(cams):
        single = jc.closest_hit(fandisk_bvh, c.rays())
        np.testing.assert_array_equal(np.asarray(batched.prim[i]), np.asarray(single.prim))
        np.testing.assert_allclose(np.asarray(batched.t[i]), np.asarray(single.t), rtol=1e-6)
    assert (np.asarray(batched.prim) >= 0).any()


def test_vmap_over_meshes_of_one_topology():
    mesh = jc.Mesh(TRI_V, TRI_F)
    bvh = jc.BVH.build(mesh)
    heights = jnp.array([0.0, 0.25, 0.5])
    verts = jnp.asarray(TRI_V)[None] + heights[:, None, None] * jnp.array([0, 0, 1.0])
    t = jax.vmap(lambda v: jc.closest_hit(bvh.refit(v), jc.Rays(O, D)).t)(verts)
    np.testing.assert_allclose(np.asarray(t), 1 - np.asarray(heights)[:, None] * np.ones(2), rtol=1e-6)


def test_float64_when_x64_is_enabled():
    with jax.enable_x64(True):
        v = TRI_V.astype(np.float64) + 1e8  # far from the origin: float32 would round
        bvh = jc.BVH.build(jc.Mesh(v, TRI_F))
        o = np.array([[0.2, 0.2, 1.0]]) + 1e8
        hits = jc.closest_hit(bvh, jc.Rays(o, np.array([[0.0, 0.0, -1.0]])))
        assert hits.t.dtype == jnp.float64
        np.testing.assert_allclose(float(hits.t[0]), 1.0 + 1e8 - 1e8, rtol=1e-12)
        np.testing.assert_allclose([float(hits.u[0]), float(hits.v[0])], [0.2, 0.2], rtol=1e-6)
    # Without x64, the same input computes in float32.
    bvh32 = jc.BVH.build(jc.Mesh(TRI_V, TRI_F))
    assert jc.closest_hit(bvh32, jc.Rays(O, D)).t.dtype == jnp.float32


def test_camera_validation_and_rays():
    with pytest.raises(ValueError, match="fov_deg"):
        jc.Camera.look_at((0, 0, 1), (0, 0, 0), fov_deg=180)
    with pytest.raises(ValueError, match="width"):
        jc.Camera.look_at((0, 0, 1), (0, 0, 0), width=0)
    with pytest.raises(ValueError, match="target"):
        jc.Camera.look_at((0, 0, 1), (0, 0, 1))
    with pytest.raises(ValueError, match="up"):
        jc.Camera.look_at((0, 0, 1), (0, 0, 0), up=(0, 0, 1))
    with pytest.raises(ValueError, match="eye"):
        jc.Camera.look_at((0, np.nan, 1), (0, 0, 0))
    cam = jc.Camera.look_at((0, 0, 5), (0, 0, 0), width=5, height=3)
    rays = cam.rays()
    assert rays.origins.shape == (15, 3)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(rays.directions), axis=1), 1, rtol=1e-6)
    # The centre pixel looks at the target; row 0 is the top of the image.
    np.testing.assert_allclose(np.asarray(rays.directions[7]), [0, 0, -1], atol=1e-6)
    assert float(rays.directions[0, 1]) > 0 and float(rays.directions[0, 0]) < 0


def test_load_through_trimesh(tmp_path):
    import trimesh
    path = tmp_path / "box.stl"
    trimesh.creation.box().export(path)
    mesh = jc.load(path)
    assert mesh.num_faces == 12
    assert jc.load(jc.geometry.default_scene_path()).num_faces > 1000


def test_meshes_of_similar_size_share_one_compiled_query():
    """Traversal arrays are padded to size buckets, so a second mesh of similar size
    (different triangle count, different tree) reuses the compiled program."""
    import trimesh

    from jaxcast.query import casting

    a = trimesh.creation.icosphere(subdivisions=3)  # 1280 faces
    b = trimesh.Trimesh(a.vertices * [1.0, 0.8, 1.2], a.faces[:1100], process=False)
    bvh_a = jc.BVH.build(jc.Mesh.from_trimesh(a))
    bvh_b = jc.BVH.build(jc.Mesh.from_trimesh(b))
    assert bvh_a.node_children.shape != bvh_b.node_children.shape
    rng = np.random.default_rng(0)
    o = rng.normal(size=(257, 3)) * 3
    rays = jc.Rays(o, -o)
    jc.closest_hit(bvh_a, rays)
    before = casting._closest_hit._cache_size()
    hits = jc.closest_hit(bvh_b, rays)
    assert casting._closest_hit._cache_size() == before
    ref = jc.closest_hit(jc.BruteForce.build(jc.Mesh.from_trimesh(b)), rays)
    np.testing.assert_array_equal(np.asarray(hits.prim), np.asarray(ref.prim))
