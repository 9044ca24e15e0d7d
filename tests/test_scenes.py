"""Several meshes in one structure: ``Hits.geom`` and per-mesh face indices for every
accelerator, refit of parts, spawn and the renderer over a list of meshes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import jaxcast as jc
from conftest import float32_ambiguity, rounded
from jaxcast.testing import brute_force, hit_distances

N_PER_MESH = 160  # rays aimed at each mesh (3 meshes + misses: 512 rays)
CENTERS = np.array([[-3.0, 0.0, 0.0], [0.0, 0.0, 0.5], [3.0, 0.5, 0.0]])


def _parts() -> list[trimesh.Trimesh]:
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    box = trimesh.creation.box(extents=(1.5, 1.2, 1.0),
                               transform=trimesh.transformations.rotation_matrix(0.4, (1, 1, 0)))
    cylinder = trimesh.creation.cylinder(radius=0.8, height=1.5, sections=24)
    parts = [sphere, box, cylinder]
    for tm, c in zip(parts, CENTERS):
        tm.apply_translation(c)
    return parts


@pytest.fixture(scope="module")
def parts():
    return _parts()


@pytest.fixture(scope="module")
def meshes(parts):
    return [jc.Mesh.from_trimesh(tm) for tm in parts]


def _aimed_rays(rng):
    """Rays from above each mesh to random points inside its bounding sphere, then rays
    that pass above everything (misses)."""
    origins, targets, aimed = [], [], []
    for g, c in enumerate(CENTERS):
        o = c + np.array([0.0, 6.0, 0.0]) + rng.uniform(-0.3, 0.3, (N_PER_MESH, 3))
        t = c + rng.uniform(-0.45, 0.45, (N_PER_MESH, 3))
        origins.append(o), targets.append(t), aimed.append(np.full(N_PER_MESH, g))
    n_miss = 512 - 3 * N_PER_MESH
    o = np.column_stack([rng.uniform(-4, 4, n_miss), np.full(n_miss, 6.0), rng.uniform(-1, 1, n_miss)])
    origins.append(o), targets.append(o + np.array([1.0, 0.2, 0.0])), aimed.append(np.full(n_miss, -1))
    o, t = np.concatenate(origins), np.concatenate(targets)
    return o, t - o, np.concatenate(aimed)


def _reference(parts, o, d):
    """Closest hit over the meshes, each traced alone in float64: (t, geom, prim)."""
    per = [brute_force(tm.vertices, tm.faces, o, d) for tm in parts]
    ts = np.stack([p[0] for p in per])
    geom = np.argmin(ts, axis=0)
    t = ts[geom, np.arange(o.shape[0])]
    prim = np.stack([p[1] for p in per])[geom, np.arange(o.shape[0])]
    hit = np.isfinite(t)
    return t, np.where(hit, geom, -1), np.where(hit, prim, -1)


@pytest.fixture(scope="module")
def aimed(parts):
    o, d, target = _aimed_rays(np.random.default_rng(3))
    return o, d, target, _reference(parts, o, d)


ACCELERATORS = {
    "BVH": lambda m: jc.BVH.build(m),
    "BruteForce": lambda m: jc.BruteForce.build(m),
    "Grid": lambda m: jc.Grid.build(m),
    "Octree": lambda m: jc.Octree.build(m),
}


@pytest.mark.parametrize("name", sorted(ACCELERATORS))
def test_geom_and_local_face_index(name, meshes, aimed):
    o, d, target, (t_ref, geom_ref, prim_ref) = aimed
    accel = ACCELERATORS[name](meshes)
    hits = jc.closest_hit(accel, jc.Rays(o, d))
    geom, prim, t = np.asarray(hits.geom), np.asarray(hits.prim), np.asarray(hits.t)
    assert hits.geom.dtype == jnp.int32
    # Every aimed ray reports the mesh it was aimed at; misses report -1 in both fields.
    np.testing.assert_array_equal(geom, target)
    np.testing.assert_array_equal(geom_ref, target)
    np.testing.assert_array_equal(prim < 0, target < 0)
    # The face index is that mesh's own (a shared edge may pick either neighbour).
    same = prim == prim_ref
    assert same.mean() > 0.99
    np.testing.assert_allclose(t[target >= 0], t_ref[target >= 0], rtol=1e-5, atol=1e-5)
    for g, tm in enumerate(meshes):
        assert prim[geom == g].max() < tm.num_faces


def test_single_mesh_reports_geom_zero(fandisk_bvh, fandisk_rays):
    hits = jc.closest_hit(fandisk_bvh, jc.Rays(*fandisk_rays))
    prim = np.asarray(hits.prim)
    assert (prim >= 0).any() and (prim < 0).any()
    np.testing.assert_array_equal(np.asarray(hits.geom), np.where(prim >= 0, 0, -1))


def test_all_hits_and_any_hit_over_meshes(meshes):
    """64 rays along +x through the three meshes (8 of them above everything): every
    crossing, nearest first, with its mesh and that mesh's own face, as the float64
    reference of each mesh alone finds them, on every ray whose crossings float32
    cannot decide differently."""
    rng = np.random.default_rng(5)
    n = 64
    y = np.where(np.arange(n) < 56, rng.uniform(-0.6, 0.9, n), 3.0)
    o = rounded(np.column_stack([np.full(n, -6.0), y, rng.uniform(-0.6, 0.9, n)]))
    d = rounded(np.column_stack([np.ones(n), rng.normal(0, 0.02, (n, 2))]))
    bvh = jc.BVH.build(meshes)
    max_hits = 8
    hits = jc.all_hits(bvh, jc.Rays(o, d), max_hits=max_hits)
    # Reference: each mesh alone, every triangle crossed, merged by distance.
    crossings = [[] for _ in range(n)]
    for g, m in enumerate(meshes):
        dist = hit_distances(rounded(m.vertices), np.asarray(m.faces), o, d)
        for i, f in zip(*np.nonzero(np.isfinite(dist))):
            crossings[i].append((dist[i, f], g, f))
    crossings = [sorted(c) for c in crossings]
    one = jc.Mesh.concatenate(meshes)
    amb = float32_ambiguity(rounded(one.vertices), np.asarray(one.faces), o, d)
    clear = ~amb.crossings
    assert clear.mean() > 0.9
    counts = np.array([len(c) for c in crossings])
    assert counts.max() < max_hits and (counts[clear] == 6).any() and (counts[clear] == 0).any()
    t, geom, prim = (np.asarray(x) for x in (hits.t, hits.geom, hits.prim))
    for i in np.flatnonzero(clear):
        k = counts[i]
        want_t, want_geom, want_prim = (np.array([c[j] for c in crossings[i]]) for j in range(3))
        np.testing.assert_array_equal(geom[i, :k], want_geom.astype(int), err_msg=f"ray {i}")
        np.testing.assert_array_equal(prim[i, :k], want_prim.astype(int), err_msg=f"ray {i}")
        assert np.all(np.abs(t[i, :k] - want_t) <= amb.t_tol_all[i]), (i, t[i, :k], want_t)
        assert np.all(geom[i, k:] == -1) and np.all(prim[i, k:] == -1) and np.all(np.isinf(t[i, k:]))
    np.testing.assert_array_equal(np.asarray(jc.any_hit(bvh, jc.Rays(o, d)))[clear], counts[clear] > 0)


def test_bad_mesh_lists(meshes):
    for build in (jc.BVH.build, jc.BruteForce.build, jc.Grid.build, jc.Octree.build):
        with pytest.raises(ValueError, match=r"mesh\[1\] must be a jaxcast.Mesh"):
            build([meshes[0], "box"])
        with pytest.raises(ValueError, match="mesh must hold at least one"):
            build([])
        with pytest.raises(ValueError, match="mesh must be a jaxcast.Mesh"):
            build(42)


def test_concatenate(meshes):
    one = jc.Mesh.concatenate(meshes)
    assert one.num_faces == sum(m.num_faces for m in meshes)
    assert one.num_vertices == sum(m.num_vertices for m in meshes)
    f1 = np.asarray(one.faces)[meshes[0].num_faces]
    np.testing.assert_array_equal(f1, np.asarray(meshes[1].faces)[0] + meshes[0].num_vertices)


@pytest.mark.parametrize("name", ["BVH"])
def test_refit_moves_one_part(name, parts, meshes, aimed):
    """Refit with the concatenated vertices: the moved part is hit where it went, with its
    own face indices, exactly as a structure built over the moved meshes."""
    o, d, target, _ = aimed
    accel = ACCELERATORS[name](meshes)
    moved = [np.asarray(m.vertices) for m in meshes]
    shift = np.array([0.0, -1.5, 0.0])
    moved[2] = moved[2] + shift  # the cylinder drops
    refit = jax.jit(lambda v: jc.closest_hit(accel.refit(v), jc.Rays(o, d)))(
        jnp.concatenate([jnp.asarray(v) for v in moved]))
    fresh_parts = _parts()
    fresh_parts[2].apply_translation(shift)
    t_ref, geom_ref, prim_ref = _reference(fresh_parts, o, d)
    np.testing.assert_array_equal(np.asarray(refit.geom), geom_ref)
    assert np.mean(np.asarray(refit.prim) == prim_ref) > 0.99
    hit = geom_ref >= 0
    np.testing.assert_allclose(np.asarray(refit.t)[hit], t_ref[hit], rtol=1e-5, atol=1e-5)


@pytest.mark.xla_numerics
def test_spawn_finds_the_right_triangle(meshes, aimed):
    """spawn re-evaluates the hit point from the hit face: with several meshes it must
    map (geom, prim) to the right row, so the new origins sit at the hit points."""
    o, d, target, _ = aimed
    bvh = jc.BVH.build(meshes)
    rays = jc.Rays(o, d)
    hits = jc.closest_hit(bvh, rays)
    up = np.tile([0.0, 1.0, 0.0], (o.shape[0], 1))
    new = jc.spawn(rays, hits, up, bvh)
    hit = np.asarray(hits.prim) >= 0
    points = o + np.where(hit, np.asarray(hits.t), 0)[:, None] * d
    np.testing.assert_allclose(np.asarray(new.origins)[hit], points[hit], atol=1e-4)
    # Leaving upward (toward the origins), nothing of the own mesh is hit right away.
    again = jc.closest_hit(bvh, new)
    assert np.all(np.asarray(again.t)[hit] > 1e-3)


@pytest.mark.slow  # test_render covers materials of several meshes; this pins them to geom
def test_scene_materials_follow_geom(meshes):
    albedos = [(0.9, 0.1, 0.1), (0.1, 0.9, 0.1), (0.1, 0.1, 0.9)]
    scene = jc.Scene(meshes, materials=[jc.Material(a) for a in albedos])
    cam = jc.Camera.look_at((0.0, 8.0, 0.1), (0.0, 0.0, 0.0), fov_deg=70.0, width=24, height=16)
    out = jc.render(scene, cam)
    hits = jc.closest_hit(scene.bvh, cam.rays())
    geom = np.asarray(hits.geom).reshape(16, 24)
    assert set(np.unique(geom)) == {-1, 0, 1, 2}
    for g, a in enumerate(albedos):
        np.testing.assert_allclose(np.asarray(out.albedo)[geom == g], np.tile(a, ((geom == g).sum(), 1)),
                                   atol=1e-6)


# --- normals ------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["BVH", "Grid"])
def test_hit_normals_are_the_hit_faces_normals(name, parts, meshes, aimed):
    o, d, target, _ = aimed
    accel = ACCELERATORS[name](meshes)
    hits = jc.closest_hit(accel, jc.Rays(o, d))
    n = np.asarray(jc.hit_normals(accel, hits))
    geom, prim = np.asarray(hits.geom), np.asarray(hits.prim)
    for g, tm in enumerate(parts):
        at = geom == g
        np.testing.assert_allclose(n[at], tm.face_normals[prim[at]], atol=1e-5)
    assert np.all(n[geom < 0] == 0)


def test_shading_normals_interpolate_vertex_normals(parts, aimed):
    o, d, target, _ = aimed
    sphere = parts[0]
    smooth = jc.Mesh.from_trimesh(sphere, vertex_normals=True)
    assert smooth.vertex_normals is not None
    assert jc.Mesh.from_trimesh(sphere, vertex_normals=False).vertex_normals is None
    meshes = [smooth] + [jc.Mesh.from_trimesh(tm, vertex_normals=False) for tm in parts[1:]]
    bvh = jc.BVH.build(meshes)
    hits = jc.closest_hit(bvh, jc.Rays(o, d))
    shade = np.asarray(jc.shading_normals(bvh, hits, meshes))
    flat = np.asarray(jc.hit_normals(bvh, hits))
    geom = np.asarray(hits.geom)
    point = o + np.where(geom >= 0, np.asarray(hits.t), 0)[:, None] * d
    radial = point - CENTERS[0]
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    on_sphere = geom == 0
    err_smooth = np.linalg.norm(shade[on_sphere] - radial[on_sphere], axis=1)
    err_flat = np.linalg.norm(flat[on_sphere] - radial[on_sphere], axis=1)
    assert err_smooth.max() < 0.03 and err_smooth.mean() < 0.5 * err_flat.mean()
    # The other meshes have no vertex normals: their geometric normals.
    np.testing.assert_allclose(shade[geom > 0], flat[geom > 0], atol=1e-6)
    assert np.all(shade[geom < 0] == 0)


def test_renderer_shades_smooth_meshes_smooth(parts):
    """With vertex normals the renderer's normals follow the sphere (not its facets)."""
    mesh = jc.Mesh.from_trimesh(parts[0], vertex_normals=True)
    scene = jc.Scene([mesh])
    cam = jc.Camera.look_at(CENTERS[0] + [0.0, 0.5, 3.0], CENTERS[0], fov_deg=45.0, width=24, height=16)
    out = jc.render(scene, cam)
    hit = np.isfinite(np.asarray(out.depth)).reshape(-1)
    rays = cam.rays()
    o, d = np.asarray(rays.origins), np.asarray(rays.directions)
    point = o + np.where(hit, np.asarray(out.depth).reshape(-1), 0)[:, None] * d
    radial = point - CENTERS[0]
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    normal = np.asarray(out.normal).reshape(-1, 3)
    flat = np.asarray(jc.hit_normals(scene.bvh, jc.closest_hit(scene.bvh, rays)))
    flat = flat * -np.sign(np.sum(flat * d, axis=1, keepdims=True))  # towards the camera
    err_smooth = np.linalg.norm(normal[hit] - radial[hit], axis=1)
    err_flat = np.linalg.norm(flat[hit] - radial[hit], axis=1)
    assert hit.sum() > 50
    assert err_smooth.max() < 0.03 and err_smooth.mean() < 0.5 * err_flat.mean()
