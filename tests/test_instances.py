"""Instances (a two-level BVH) against the flattened scene: every instance's mesh
transformed in float64 and concatenated, answered by the float64 brute-force references
of jaxcast.testing. Transforms include reflections and non-uniform scales."""

from __future__ import annotations

from types import SimpleNamespace

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import jaxcast as jc
from conftest import N_RAYS, assert_closest_hits_match, float32_ambiguity
from jaxcast.testing import all_hits_reference, closest_point as reference_closest_point
from jaxcast.testing import closest_point_triangles, random_rays, winding_number


def random_transforms(rng, n: int, spread: float = 4.0) -> np.ndarray:
    """``(n, 4, 4)`` affine maps: a random rotation, a non-uniform scale in [0.5, 2],
    a reflection for about half of them, a translation within ``spread``."""
    out = np.zeros((n, 4, 4))
    out[:, 3, 3] = 1
    for i in range(n):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        scale = rng.uniform(0.5, 2.0, 3) * np.where(rng.random() < 0.5, -1, 1)
        out[i, :3, :3] = q @ np.diag(scale)
        out[i, :3, 3] = rng.uniform(-spread, spread, 3)
    return out


def flattened(meshes, mesh_index, transforms):
    """``(vertices float64, faces, face offsets per instance)`` of the scene as one mesh."""
    verts, faces, first, off = [], [], [0], 0
    for k, t in zip(mesh_index, transforms):
        m = meshes[k]
        v = np.asarray(m.vertices, np.float64) @ t[:3, :3].T + t[:3, 3]
        verts.append(v)
        faces.append(np.asarray(m.faces) + off)
        off += len(v)
        first.append(first[-1] + m.num_faces)
    return np.concatenate(verts), np.concatenate(faces), np.asarray(first)


def global_prim(hits, first) -> np.ndarray:
    geom, prim = np.asarray(hits.geom), np.asarray(hits.prim)
    return np.where(prim >= 0, first[np.maximum(geom, 0)] + prim, -1)


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(11)
    shapes = [trimesh.creation.icosphere(subdivisions=2), trimesh.creation.box(),
              trimesh.creation.capsule(height=1.0, radius=0.4, count=[8, 8])]
    meshes = [jc.Mesh(s.vertices.astype(np.float32), s.faces) for s in shapes]
    mesh_index = np.array([0, 1, 2, 0, 1, 2, 0, 2, 1, 0, 2, 0])
    transforms = random_transforms(rng, len(mesh_index), spread=2.5)
    inst = jc.Instances.build(meshes, mesh_index, transforms)
    v, f, first = flattened(meshes, mesh_index, transforms)
    lo, hi = v.min(0), v.max(0)
    o, d = random_rays(np.random.default_rng(12), lo, hi, N_RAYS, target_spread=0.4)
    return SimpleNamespace(meshes=meshes, mesh_index=mesh_index, transforms=transforms,
                           inst=inst, v=v, f=f, first=first, o=o, d=d, shapes=shapes)


@pytest.mark.xla_numerics
def test_closest_hits_match_the_flattened_scene_in_float64(scene):
    """Same instance, face and t (within the rounding bound, and 1e-5 relative) as the
    float64 brute force over the flattened scene, on every ray float32 cannot decide
    differently; any_hit agrees with it, and the crossing counts on every ray whose
    crossings are all clear."""
    rays = jc.Rays(scene.o, scene.d)
    hits = jc.closest_hit(scene.inst, rays)
    flat = SimpleNamespace(prim=global_prim(hits, scene.first), t=np.asarray(hits.t))
    coord_scale = float(np.abs(scene.v).max())
    clear, t_ref, p_ref = assert_closest_hits_match(flat, scene.v, scene.f, scene.o, scene.d,
                                                    coord_scale=coord_scale)
    assert (p_ref[clear] >= 0).mean() > 0.1  # the rays do meet the instances
    hit = clear & (p_ref >= 0)
    np.testing.assert_allclose(flat.t[hit], t_ref[hit], rtol=1e-5)
    anyh = np.asarray(jc.any_hit(scene.inst, rays))
    assert np.array_equal(anyh[clear], p_ref[clear] >= 0)
    amb = float32_ambiguity(scene.v, scene.f, scene.o, scene.d, coord_scale=coord_scale)
    counts = np.asarray(jc.count_hits(scene.inst, rays))
    ref = np.array([len(h) for h in all_hits_reference(scene.v, scene.f, scene.o, scene.d)])
    sure = ~amb.crossings
    assert sure.mean() > 0.95
    assert np.array_equal(counts[sure], ref[sure])


def test_world_normals_and_closest_points_match_the_flattened_scene(scene):
    """hit_normals are the world-space normals of the flattened faces (reflections
    flip the winding, and so the normal, exactly as flattening does); closest points
    and distances equal the float64 reference over the flattened scene."""
    rays = jc.Rays(scene.o, scene.d)
    hits = jc.closest_hit(scene.inst, rays)
    n = np.asarray(jc.hit_normals(scene.inst, hits))
    p = global_prim(hits, scene.first)
    hit = p >= 0
    tri = scene.v[scene.f[p[hit]]]
    ref = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    np.testing.assert_allclose(n[hit], ref, atol=2e-4)
    assert np.all(n[~hit] == 0)

    rng = np.random.default_rng(13)
    lo, hi = scene.v.min(0), scene.v.max(0)
    points = rng.uniform(lo - 1, hi + 1, (N_RAYS, 3)).astype(np.float32)
    cp = jc.closest_point(scene.inst, points)
    ref_point, ref_d, ref_face = reference_closest_point(scene.v, scene.f, points)[:3]
    np.testing.assert_allclose(np.asarray(cp.distance), ref_d, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(cp.point), ref_point, atol=1e-4)
    # The reported face is a nearest one (of faces meeting at the nearest edge or
    # vertex, any may be reported): its float64 distance is the nearest distance.
    tri = scene.v[scene.f[global_prim(cp, scene.first)]]
    q = closest_point_triangles(points.astype(np.float64), tri[:, 0], tri[:, 1], tri[:, 2])
    np.testing.assert_allclose(np.linalg.norm(q - points, axis=1), ref_d, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(jc.distance(scene.inst, points)),
                               np.asarray(cp.distance))


@pytest.mark.xla_numerics
def test_rays_into_vertices_and_edges_of_a_transformed_closed_mesh_never_leak():
    """From inside a closed mesh that is reflected, sheared and scaled non-uniformly,
    rays aimed exactly at the world images of its vertices and edge midpoints (float32,
    so within an ulp of the feature) all hit: the kernel runs on the object-space
    triangles, watertight within an instance."""
    rng = np.random.default_rng(5)
    tm = trimesh.creation.icosphere(subdivisions=3)
    mesh = jc.Mesh(tm.vertices.astype(np.float32), tm.faces)
    t = np.eye(4)
    t[:3, :3] = np.array([[-1.7, 0.3, 0.0], [0.2, 0.6, 0.1], [0.0, -0.4, 2.3]])
    t[:3, 3] = [3.0, -2.0, 1.5]
    inst = jc.Instances.build([mesh, mesh], [0, 0], np.stack([t, np.eye(4)]))
    verts = tm.vertices[rng.choice(len(tm.vertices), N_RAYS // 2, replace=False)]
    edges = tm.edges_unique[rng.choice(len(tm.edges_unique), N_RAYS // 2, replace=False)]
    targets = np.concatenate([verts, tm.vertices[edges].mean(axis=1)])
    world = targets @ t[:3, :3].T + t[:3, 3]
    o = np.broadcast_to(t[:3, 3], world.shape)
    rays = jc.Rays(o.astype(np.float32), (world - o).astype(np.float32))
    hits = jc.closest_hit(inst, rays)
    assert np.all(np.asarray(hits.geom) == 0), "a ray leaked out of the transformed sphere"
    np.testing.assert_allclose(np.asarray(hits.t), 1.0, rtol=1e-5)  # convex: at the target
    assert np.all(np.asarray(jc.any_hit(inst, rays)))


@pytest.mark.xla_numerics
def test_world_boxes_hold_every_transformed_vertex_and_are_tight(scene):
    """Each instance's top-level world box holds every vertex of its mesh mapped in
    float64, here and far from the origin; it is the exact box (to the rounding
    widening) for the box mesh (8 vertices: its own hull points), and within the
    26-DOP's slack of the exact box for the sphere and capsule."""
    far = scene.transforms.copy()
    far[:, :3, 3] += 1000.0
    for transforms in (scene.transforms, far):
        moved = scene.inst.move(transforms)
        lo, hi = (np.asarray(x, np.float64) for x in moved._world_boxes(
            jnp.asarray(transforms, jnp.float32)[:, :3]))
        eps = float(np.finfo(np.float32).eps)
        for i, (k, t) in enumerate(zip(scene.mesh_index, transforms)):
            v = np.asarray(scene.meshes[k].vertices, np.float64) @ t[:3, :3].T + t[:3, 3]
            assert np.all(lo[i] <= v.min(0)) and np.all(v.max(0) <= hi[i]), i
            slack = np.max(np.maximum(v.min(0) - lo[i], hi[i] - v.max(0)))
            extent = np.max(np.ptp(v, axis=0))
            bound = 64 * eps * (np.abs(v).max() + extent) if k == 1 else 0.15 * extent
            assert slack < bound, (i, slack, bound)


def test_move_under_jit_and_vmap_matches_building_each_environment(scene):
    """vmap over environments of jit(move + closest_hit), with per-environment rays,
    equals building each environment's instances on the host."""
    rng = np.random.default_rng(21)
    envs = np.stack([random_transforms(rng, len(scene.mesh_index)) for _ in range(2)])
    rays_o = np.stack([scene.o[:64], scene.o[64:128]]).astype(np.float32)
    rays_d = np.stack([scene.d[:64], scene.d[64:128]]).astype(np.float32)

    @jax.jit
    def step(transforms, o, d):
        return jax.vmap(lambda T, o, d: jc.closest_hit(scene.inst.move(T), jc.Rays(o, d)))(
            transforms, o, d)

    hits = step(jnp.asarray(envs, jnp.float32), rays_o, rays_d)
    for e in range(2):
        built = jc.Instances.build(scene.meshes, scene.mesh_index, envs[e])
        ref = jc.closest_hit(built, jc.Rays(rays_o[e], rays_d[e]))
        assert np.array_equal(np.asarray(hits.geom[e]), np.asarray(ref.geom))
        assert np.array_equal(np.asarray(hits.prim[e]), np.asarray(ref.prim))
        np.testing.assert_allclose(np.asarray(hits.t[e]), np.asarray(ref.t), rtol=1e-5)


def _while_loop_lanes(jaxpr) -> set:
    """Shapes of the loop counters (int32 carries) of every while loop in ``jaxpr``."""
    shapes = set()
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "while":
            shapes |= {v.aval.shape for v in eqn.outvars if v.aval.dtype == jnp.int32}
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            shapes |= _while_loop_lanes(sub)
    return shapes


@pytest.mark.xla_numerics
def test_vmap_over_environments_is_one_lane_pool_with_each_environments_answers(scene):
    """Under vmap over environments (moved instances, per-environment rays), closest
    hits equal each environment's own query exactly (instance, face, t) and gradients
    of t through move equal each environment's; the search is one lane pool over all
    environments' rays, not a pool per environment."""
    rng = np.random.default_rng(23)
    moved = scene.transforms.copy()
    moved[:, :3, 3] += rng.uniform(-0.3, 0.3, (len(moved), 3))
    envs = jnp.asarray(np.stack([scene.transforms, moved]), jnp.float32)
    o = np.stack([scene.o[:64], scene.o[128:192]]).astype(np.float32)
    d = np.stack([scene.d[:64], scene.d[128:192]]).astype(np.float32)

    def query(T, o, d):
        return jc.closest_hit(scene.inst.move(T), jc.Rays(o, d))

    def loss(T, o, d):  # the hits as well, so each program traverses once
        h = query(T, o, d)
        return jnp.sum(jnp.where(h.hit, h.t, 0)), h

    grad = jax.grad(loss, has_aux=True)
    grads, hits = jax.jit(jax.vmap(grad))(envs, o, d)
    one = jax.jit(grad)
    for e in range(2):
        ref_grad, ref = one(envs[e], o[e], d[e])
        assert np.asarray(ref.hit).mean() > 0.1
        for field in ("geom", "prim", "t"):
            assert np.array_equal(np.asarray(getattr(hits, field)[e]),
                                  np.asarray(getattr(ref, field))), field
        np.testing.assert_allclose(np.asarray(grads[e]), np.asarray(ref_grad), rtol=1e-5,
                                   atol=1e-5)
    assert np.abs(np.asarray(grads)).max() > 0
    # One pool of both environments' 128 rays, not two pools of 64 in lockstep.
    lanes = _while_loop_lanes(jax.make_jaxpr(jax.vmap(query))(envs, o, d).jaxpr)
    assert (128,) in lanes and (2, 64) not in lanes, lanes


def test_gradients_with_respect_to_a_transform_match_finite_differences(scene):
    """d(sum of t + 3 sum of signed distances)/d(transforms) through move, against
    central differences in float64 on the flattened scene (the hit faces, nearest faces
    and signs fixed); w.r.t. the points, the signed distance's gradient is the sign
    times the unit vector from the closest point. One program computes both."""
    rays = jc.Rays(scene.o[:256], scene.d[:256])
    points = np.random.default_rng(3).uniform(-3, 3, (64, 3)).astype(np.float32)
    T0 = jnp.asarray(scene.transforms, jnp.float32)
    base = jc.closest_hit(scene.inst, rays)
    geom, prim = np.asarray(base.geom), np.asarray(base.prim)
    near = jc.closest_point(scene.inst, points)

    def loss(T, p):  # t and signed distances apart by a weight, so that both are checked
        inst = scene.inst.move(T)
        h = jc.closest_hit(inst, rays)
        sd = jc.signed_distance(inst, p)
        return jnp.sum(jnp.where(h.hit, h.t, 0)) + 3 * jnp.sum(sd), sd

    (g, g_p), sd = jax.grad(loss, argnums=(0, 1), has_aux=True)(T0, jnp.asarray(points))
    sign = np.sign(np.asarray(sd))
    assert (sign < 0).any() and (sign > 0).any()
    np.testing.assert_allclose(np.abs(np.asarray(sd)), np.asarray(near.distance), rtol=1e-6)
    g_p = g_p / 3
    unit = (points - np.asarray(near.point)) / np.asarray(near.distance)[:, None]
    np.testing.assert_allclose(np.asarray(g_p), sign[:, None] * unit, atol=1e-4)

    def flat_values(T):
        v, f, first = flattened(scene.meshes, scene.mesh_index, T)
        hit = prim >= 0
        tri = v[f[first[geom[hit]] + prim[hit]]]
        o = np.asarray(scene.o[:256], np.float64)[hit]
        d = np.asarray(scene.d[:256], np.float64)[hit]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        t = np.sum(n * (tri[:, 0] - o), 1) / np.sum(n * d, 1)
        # Each point's signed distance to its own nearest face.
        tri = v[f[first[np.asarray(near.geom)] + np.asarray(near.prim)]]
        q = closest_point_triangles(points.astype(np.float64), tri[:, 0], tri[:, 1], tri[:, 2])
        return t.sum(), np.sum(sign * np.linalg.norm(q - points, axis=1))

    rng = np.random.default_rng(4)
    h = 1e-4
    for _ in range(4):
        i, r, c = rng.integers(0, len(scene.mesh_index)), rng.integers(0, 3), rng.integers(0, 4)
        plus, minus = scene.transforms.copy(), scene.transforms.copy()
        plus[i, r, c] += h
        minus[i, r, c] -= h
        (t_plus, d_plus), (t_minus, d_minus) = flat_values(plus), flat_values(minus)
        fd = (t_plus - t_minus + 3 * (d_plus - d_minus)) / (2 * h)
        np.testing.assert_allclose(float(g[i, r, c]), fd, rtol=2e-3, atol=2e-3)


def test_bad_transforms_and_indices_raise_naming_the_argument(scene):
    meshes, idx, T = scene.meshes, scene.mesh_index, scene.transforms
    singular = T.copy()
    singular[0, :3, 0] = 0
    not_affine = T.copy()
    not_affine[1, 3, 0] = 0.5
    nan = T.copy()
    nan[2, 0, 0] = np.nan
    for bad in (singular, not_affine, nan, T[:, :3]):
        with pytest.raises(ValueError, match="transforms"):
            jc.Instances.build(meshes, idx, bad)
        with pytest.raises(ValueError, match="transforms"):
            scene.inst.move(bad)
    with pytest.raises(ValueError, match="mesh_index"):
        jc.Instances.build(meshes, np.where(idx == 2, 3, idx), T)
    with pytest.raises(ValueError, match="mesh_index"):
        jc.Instances.build(meshes, -idx, T)
    with pytest.raises(ValueError, match="meshes"):
        jc.Instances.build([meshes[0], "box"], idx, T)


def test_bvh_of_a_list_of_meshes_builds_inside_jit(scene):
    """BVH.build([meshes]) with traced vertices (the device build) reports the same
    geometry ids and faces as the build outside jit."""
    rays = jc.Rays(scene.o[:64], scene.d[:64])
    v, f, first = flattened(scene.meshes, scene.mesh_index[:3], scene.transforms[:3])
    parts = [jc.Mesh(v[f[first[i]:first[i + 1]]].reshape(-1, 3).astype(np.float32),
                     np.arange(3 * (first[i + 1] - first[i])).reshape(-1, 3)) for i in range(3)]

    @jax.jit
    def traced(vs):
        bvh = jc.BVH.build([jc.Mesh(x, p.faces) for x, p in zip(vs, parts)])
        h = jc.closest_hit(bvh, rays)
        return h.geom, h.prim

    geom, prim = traced([p.vertices for p in parts])
    ref = jc.closest_hit(jc.BVH.build(parts), rays)
    assert np.array_equal(np.asarray(geom), np.asarray(ref.geom))
    assert np.array_equal(np.asarray(prim), np.asarray(ref.prim))
    assert (np.asarray(ref.geom) >= 0).any()


def instance_windings(scene, points) -> np.ndarray:
    """``(M, N)`` float64 winding number of each instance's flattened mesh at the points
    (+-1 inside: a reflected instance's flattened faces wind the other way)."""
    return np.stack([winding_number(*flattened(scene.meshes, scene.mesh_index[i:i + 1],
                                               scene.transforms[i:i + 1])[:2], points)
                     for i in range(len(scene.mesh_index))])


def test_signed_distance_and_contains_match_winding_numbers_of_the_flattened_scene(scene):
    """The sign of signed_distance is the inside of the nearest instance's own solid
    (reflected instances included) by the float64 winding number of that instance's
    flattened mesh, and its magnitude the distance; contains is the union of the
    instances' solids (some points lie in two overlapping instances), and points
    within the near-surface tolerance get the nearest instance's side."""
    rng = np.random.default_rng(13)
    lo, hi = scene.v.min(0), scene.v.max(0)
    points = rng.uniform(lo - 1, hi + 1, (N_RAYS, 3)).astype(np.float32)
    # A quarter of the points just off the surface, on either side.
    cp = np.asarray(jc.closest_point(scene.inst, points).point)[:N_RAYS // 4]
    off = rng.choice([-1e-3, 1e-3], N_RAYS // 4)[:, None] * rng.normal(size=(N_RAYS // 4, 3))
    points[:N_RAYS // 4] = cp + off.astype(np.float32)
    windings = np.abs(instance_windings(scene, points.astype(np.float64))) > 0.5
    reflected = np.linalg.det(scene.transforms[:, :3, :3]) < 0
    sd = np.asarray(jc.signed_distance(scene.inst, points))
    near = jc.closest_point(scene.inst, points)
    geom = np.asarray(near.geom)
    np.testing.assert_allclose(np.abs(sd), np.asarray(near.distance), rtol=1e-6)
    own = windings[geom, np.arange(N_RAYS)]
    assert own[reflected[geom]].sum() > 5 and own[~reflected[geom]].sum() > 5
    assert np.array_equal(sd < 0, own)

    # Containment casts three rays a point: on 256 of them, every point inside some
    # instance (the near-surface ones among them) and the rest outside.
    union = np.any(windings, axis=0)
    pick = np.argsort(~union, kind="stable")[:N_RAYS // 4]
    assert np.sum(windings[:, pick].sum(axis=0) > 1) > 3  # overlapping instances are tested
    found = jc.containment(scene.inst, points[pick])
    assert np.array_equal(np.asarray(found.inside), union[pick])
    assert 0 < union[pick].sum() < pick.size
    assert not np.asarray(found.undecided).any()


def test_lidar_scan_matches_the_flattened_scene(scene):
    """jc.scan over Instances: ranges (instance and face) as the float64 brute force over
    the flattened scene on every beam float32 decides alike, intensities
    |cos(incidence)| / range^2 with the flattened faces' normals."""
    lidar = jc.Lidar.spinning(position=(0.3, -0.2, 0.1), elevations_deg=np.linspace(-40, 40, 8),
                              azimuth_count=N_RAYS // 8, max_range=20.0)
    got = jc.scan(scene.inst, lidar)
    rays = lidar.rays()
    o, d = np.asarray(rays.origins, np.float64), np.asarray(rays.directions, np.float64)
    flat = SimpleNamespace(prim=global_prim(got.hits, scene.first), t=np.asarray(got.hits.t))
    clear, t_ref, p_ref = assert_closest_hits_match(flat, scene.v, scene.f, o, d,
                                                    coord_scale=float(np.abs(scene.v).max()))
    hit = clear & (p_ref >= 0)
    assert hit.mean() > 0.3
    length = np.linalg.norm(d, axis=1)
    rng_ref = t_ref * length
    np.testing.assert_allclose(np.asarray(got.range)[hit], rng_ref[hit], rtol=1e-5)
    assert np.all(~np.isfinite(np.asarray(got.range)[clear & (p_ref < 0)]))
    tri = scene.v[scene.f[p_ref[hit]]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    cos = np.abs(np.sum(n * d[hit], 1)) / (np.linalg.norm(n, axis=1) * length[hit])
    np.testing.assert_allclose(np.asarray(got.intensity)[hit], cos / rng_ref[hit] ** 2,
                               rtol=1e-4, atol=1e-7)


@pytest.mark.slow  # two scenes' render programs: ~4 s of compiling
def test_render_of_an_instanced_scene_equals_the_flattened_scene(scene):
    """jc.render of a Scene of Instances (per-mesh materials, a shadowing light) equals
    the render of the Scene of the flattened meshes (one material per instance), to
    rounding; edge samples raise, naming edge_samples."""
    palette = [jc.Material((0.9, 0.2, 0.2)), jc.Material((0.2, 0.9, 0.2)), jc.Material((0.3, 0.3, 0.9))]
    light = jc.PointLight((4.0, 6.0, 5.0), 60.0, shadows=True)
    instanced = jc.Scene(scene.inst, palette, lights=[light])
    parts = []
    for i in range(len(scene.mesh_index)):
        v, f, _ = flattened(scene.meshes, scene.mesh_index[i:i + 1], scene.transforms[i:i + 1])
        parts.append(jc.Mesh(v.astype(np.float32), f))
    flat = jc.Scene(parts, [palette[k] for k in scene.mesh_index], lights=[light],
                    ao_distance=instanced.ao_distance)
    cam = jc.Camera.look_at((7.0, 5.0, 8.0), (0.0, 0.0, 0.0), width=32, height=32)
    a, b = jc.render(instanced, cam), jc.render(flat, cam)
    same = np.asarray(jnp.isfinite(a.depth) == jnp.isfinite(b.depth))
    assert np.asarray(jnp.isfinite(a.depth)).mean() > 0.2
    assert same.mean() > 0.99
    # Silhouette pixels may flip by rounding (object- vs world-space triangles); every
    # other pixel, shadows included, is the same colour.
    np.testing.assert_allclose(np.asarray(a.image)[same], np.asarray(b.image)[same], atol=1e-4)
    with pytest.raises(ValueError, match="edge_samples"):
        jc.render(instanced, cam, key=jax.random.key(0), edge_samples=16)
    with pytest.raises(ValueError, match="materials"):
        jc.Scene(scene.inst, palette[:2])
