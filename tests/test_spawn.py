"""Secondary rays from ``jc.spawn``: they never hit the surface they leave, at any scale."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import jaxcast as jc
from conftest import N_RAYS

SCALES = (1e-3, 1.0, 1e6)


def _primary(tm, scale, rng, n=N_RAYS, dtype=np.float32):
    v = (tm.vertices * scale).astype(dtype)
    lo, hi = v.min(0).astype(np.float64), v.max(0).astype(np.float64)
    c, r = (lo + hi) / 2, np.linalg.norm(hi - lo)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = c + u * r
    d = rng.uniform(lo, hi, size=(n, 3)) - o
    return jc.Mesh(v, tm.faces), jc.Rays(o.astype(dtype), d.astype(dtype))


def _directions(tm_faces, v, prim, rng):
    """Half random directions (both sides), half grazing: tangent plus 1e-1 .. 1e-7 of
    the normal (either side), some exactly tangent."""
    n = len(prim)
    v = np.asarray(v, np.float64)
    f = tm_faces[np.maximum(prim, 0)]
    nrm = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
    tang = np.cross(nrm, rng.normal(size=(n, 3)))
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-300)
    k = rng.integers(1, 9, n)
    ang = np.where(k == 8, 0.0, 10.0 ** -k.astype(float)) * rng.choice([-1, 1], n)
    w = np.where((rng.random(n) < 0.5)[:, None], tang + ang[:, None] * nrm, rng.normal(size=(n, 3)))
    w[~np.any(w != 0, axis=1)] = 1
    return w, nrm


@pytest.fixture(scope="module")
def scaled_scenes(fandisk_tm):
    rng = np.random.default_rng(11)
    out = {}
    for scale in SCALES:
        mesh, rays = _primary(fandisk_tm, scale, rng)
        bvh = jc.BVH.build(mesh)
        hits = jc.closest_hit(bvh, rays)
        w, nrm = _directions(fandisk_tm.faces, mesh.vertices, np.asarray(hits.prim), rng)
        out[scale] = (mesh, bvh, rays, hits, w.astype(np.float32), nrm)
    return out


@pytest.mark.parametrize("scale", SCALES)
def test_spawned_rays_never_hit_the_surface_they_leave_at_any_scale(scale, scaled_scenes):
    """The shadow-acne failure: a ray started at a computed hit point re-hits its own
    triangle at t ~ 0. jc.spawn's offset follows the point's rounding error, so it holds
    at 1e-3, 1 and 1e6, for random and grazing (down to exactly tangent) directions."""
    mesh, bvh, rays, hits, w, _ = scaled_scenes[scale]
    prim = np.asarray(hits.prim)
    hit = prim >= 0
    assert hit.sum() > 500
    new = jc.spawn(rays, hits, w, accel=bvh)
    again = np.asarray(jc.closest_hit(bvh, new).prim)
    assert int(((again == prim) & hit).sum()) == 0
    assert not np.asarray(jc.any_hit(bvh, new))[~hit].any()  # misses spawn empty rays


def test_fixed_epsilon_self_hits_at_large_scale_where_spawn_does_not(scaled_scenes):
    """The classic `tmin = 1e-4` epsilon (trimesh/pyembree users' fix): at 1e6 the hit
    point's rounding error (~0.06) dwarfs it and the rays hit their own triangle."""
    mesh, bvh, rays, hits, w, _ = scaled_scenes[1e6]
    prim = np.asarray(hits.prim)
    hit = prim >= 0
    p = np.where(hit[:, None], np.asarray(rays.at(hits.t)), np.asarray(rays.origins))
    naive = np.asarray(jc.closest_hit(bvh, jc.Rays(p, w, tmin=1e-4)).prim)
    assert ((naive == prim) & hit).sum() > 50


def test_spawn_offset_is_tiny_and_on_the_side_the_direction_points_to(scaled_scenes):
    for scale in SCALES:
        mesh, bvh, rays, hits, w, nrm = scaled_scenes[scale]
        hit = np.asarray(hits.prim) >= 0
        new = jc.spawn(rays, hits, w, accel=bvh)
        v = np.asarray(mesh.vertices, np.float64)
        f = mesh.faces[np.maximum(np.asarray(hits.prim), 0)]
        v0 = v[f[:, 0]]
        height = np.sum((np.asarray(new.origins, np.float64) - v0) * nrm, axis=1)
        side = np.sum(w.astype(np.float64) * nrm, axis=1)
        sure = hit & (np.abs(side) > 1e-3 * np.linalg.norm(w, axis=1))
        assert np.all(np.sign(height[sure]) == np.sign(side[sure]))
        m = np.abs(v[f]).max(axis=(1, 2))
        eps = np.finfo(np.float32).eps
        assert np.all(np.abs(height[hit]) <= 64 * eps * m[hit]), scale
        np.testing.assert_array_equal(np.asarray(new.tmin)[hit], 0)
        assert np.all(np.asarray(new.tmin)[~hit] > np.asarray(new.tmax)[~hit])


def test_spawn_without_accel_is_the_documented_weaker_fallback(scaled_scenes):
    """Without accel (no normal known), directions well away from the surface are
    safe; grazing ones are not guaranteed (documented)."""
    for scale in SCALES:
        mesh, bvh, rays, hits, w, nrm = scaled_scenes[scale]
        prim = np.asarray(hits.prim)
        steep = (prim >= 0) & (np.abs(np.sum(w * nrm, 1)) > 0.3 * np.linalg.norm(w, axis=1))
        again = np.asarray(jc.closest_hit(bvh, jc.spawn(rays, hits, w)).prim)
        assert steep.sum() > 100
        assert int((again == prim)[steep].sum()) == 0, scale


def test_spawn_float64(fandisk_tm):
    with jax.enable_x64(True):
        rng = np.random.default_rng(2)
        mesh, rays = _primary(fandisk_tm, 1e6, rng, n=512, dtype=np.float64)
        bvh = jc.BVH.build(mesh)
        hits = jc.closest_hit(bvh, rays)
        w, _ = _directions(fandisk_tm.faces, mesh.vertices, np.asarray(hits.prim), rng)
        new = jc.spawn(rays, hits, w, accel=bvh)
        assert new.origins.dtype == jnp.float64
        prim = np.asarray(hits.prim)
        again = np.asarray(jc.closest_hit(bvh, new).prim)
        assert (prim >= 0).sum() > 200 and int(((again == prim) & (prim >= 0)).sum()) == 0


@pytest.fixture(scope="module")
def ico():
    tm = trimesh.creation.icosphere(subdivisions=2)
    return tm, jc.Mesh.from_trimesh(tm)


@pytest.mark.parametrize("kind", ["BruteForce", "Grid", "Octree", "BSP"])
def test_spawn_with_other_accelerators(kind, ico):
    """Row lookup by input face index works for every table layout (BSP: fragments)."""
    tm, mesh = ico
    accel = getattr(jc, kind).build(mesh)
    rng = np.random.default_rng(4)
    o = rng.normal(size=(256, 3)) * 0.2  # inside the sphere
    d = rng.normal(size=(256, 3))
    rays = jc.Rays(o, d)
    hits = jc.closest_hit(accel, rays)
    prim = np.asarray(hits.prim)
    assert np.all(prim >= 0)
    w, nrm = _directions(tm.faces, tm.vertices, prim, rng)
    new = jc.spawn(rays, hits, w, accel=accel)
    again = jc.closest_hit(accel, new)
    assert int((np.asarray(again.prim) == prim).sum()) == 0
    # Bouncing inside a closed mesh: the continuation never escapes.
    inward = -np.asarray(rays.at(hits.t))  # towards the centre
    bounce = jc.closest_hit(accel, jc.spawn(rays, hits, inward, accel=accel))
    assert np.all(np.asarray(bounce.prim) >= 0)


def test_spawn_is_jittable_vmappable_and_has_no_nan_gradients(fandisk_bvh, fandisk_rays):
    o, d = fandisk_rays
    o, d = o[:256].astype(np.float32), d[:256].astype(np.float32)
    w = np.tile(np.float32([0.3, 0.5, 0.8]), (256, 1))
    rays = jc.Rays(o, d)
    hits = jc.closest_hit(fandisk_bvh, rays)
    hit = np.asarray(hits.prim) >= 0
    assert 0 < hit.sum() < 256  # hits and misses
    eager = jc.spawn(rays, hits, w, accel=fandisk_bvh)
    jitted = jax.jit(lambda r, h: jc.spawn(r, h, w, accel=fandisk_bvh))(rays, hits)
    np.testing.assert_array_equal(np.asarray(eager.origins), np.asarray(jitted.origins))
    # vmap over an extra axis (two batches).
    from jaxcast.rays import unchecked_rays

    stack = lambda x: jnp.stack([x, x])  # noqa: E731
    rr = jax.tree_util.tree_map(stack, rays)
    hh = jax.tree_util.tree_map(stack, hits)
    vm = jax.vmap(lambda r, h: jc.spawn(r, h, w, accel=fandisk_bvh))(rr, hh)
    np.testing.assert_array_equal(np.asarray(vm.origins[1]), np.asarray(eager.origins))

    def loss(origins):
        r = jc.Rays(origins, jnp.asarray(d)) if not isinstance(origins, jax.core.Tracer) else \
            unchecked_rays(origins, jnp.asarray(d))
        h = jc.closest_hit(fandisk_bvh, r)
        return jnp.sum(jc.spawn(r, h, w, accel=fandisk_bvh).origins)

    g = jax.grad(loss)(jnp.asarray(o))
    assert np.all(np.isfinite(np.asarray(g)))
    # Hits: the gradient is that of the hit point o + t d, where t moves with o.
    assert np.any(np.asarray(g)[hit] != 0)
    np.testing.assert_array_equal(np.asarray(g)[~hit], 0)


def test_spawn_rejects_bad_input(fandisk_bvh, fandisk_rays):
    o, d = fandisk_rays
    rays = jc.Rays(o[:8], d[:8])
    hits = jc.closest_hit(fandisk_bvh, rays)
    w = np.ones((8, 3))
    with pytest.raises(ValueError, match="rays"):
        jc.spawn((o, d), hits, w)
    with pytest.raises(ValueError, match="hits"):
        jc.spawn(rays, (hits.t, hits.prim), w)
    with pytest.raises(ValueError, match="hits.t"):
        jc.spawn(rays, jc.Hits(*(x[:4] for x in hits)), w)
    with pytest.raises(ValueError, match="directions"):
        jc.spawn(rays, hits, np.ones((7, 3)))
    bad = w.copy()
    bad[np.flatnonzero(np.asarray(hits.prim) >= 0)[0]] = 0
    with pytest.raises(ValueError, match="directions"):
        jc.spawn(rays, hits, bad)
    with pytest.raises(ValueError, match="accel"):
        jc.spawn(rays, hits, w, accel="bvh")
    with pytest.raises(ValueError, match="tmax"):
        jc.spawn(rays, hits, w, tmax=np.ones(3))
