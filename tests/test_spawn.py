"""Secondary rays from ``jc.spawn``: they never hit the surface they leave, at any scale."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcast as jc
from conftest import ACCELERATORS, N_RAYS, chunked_rays, two_spheres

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


@pytest.mark.xla_numerics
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


@pytest.mark.xla_numerics
def test_fixed_epsilon_self_hits_at_large_scale_where_spawn_does_not(scaled_scenes):
    """The classic `tmin = 1e-4` epsilon (trimesh/pyembree users' fix): at 1e6 the hit
    point's rounding error (~0.06) dwarfs it and the rays hit their own triangle."""
    mesh, bvh, rays, hits, w, _ = scaled_scenes[1e6]
    prim = np.asarray(hits.prim)
    hit = prim >= 0
    p = np.where(hit[:, None], np.asarray(rays.at(hits.t)), np.asarray(rays.origins))
    naive = np.asarray(jc.closest_hit(bvh, jc.Rays(p, w, tmin=1e-4)).prim)
    assert ((naive == prim) & hit).sum() > 50


@pytest.mark.xla_numerics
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


@pytest.mark.xla_numerics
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


_FLOAT64: dict = {}


def _float64_scene(fandisk_tm):
    """Fandisk at 1e6 in float64, 512 rays, their hits and spawn directions (built
    once: the tests below share its compiled programs). Call inside enable_x64."""
    if not _FLOAT64:
        rng = np.random.default_rng(2)
        mesh, rays = _primary(fandisk_tm, 1e6, rng, n=512, dtype=np.float64)
        bvh = jc.BVH.build(mesh)
        hits = jc.closest_hit(bvh, rays)
        w, _ = _directions(fandisk_tm.faces, mesh.vertices, np.asarray(hits.prim), rng)
        _FLOAT64.update(mesh=mesh, bvh=bvh, rays=rays, hits=hits, w=w)
    return _FLOAT64


@pytest.mark.xla_numerics
def test_spawn_float64(fandisk_tm):
    with jax.enable_x64(True):
        scene = _float64_scene(fandisk_tm)
        bvh, rays, hits, w = scene["bvh"], scene["rays"], scene["hits"], scene["w"]
        new = jc.spawn(rays, hits, w, accel=bvh)
        assert new.origins.dtype == jnp.float64
        prim = np.asarray(hits.prim)
        again = np.asarray(jc.closest_hit(bvh, new).prim)
        assert (prim >= 0).sum() > 200 and int(((again == prim) & (prim >= 0)).sum()) == 0


def test_spawn_gradients_match_finite_differences(fandisk_tm):
    """Gradients of the spawned origins with respect to the ray origins are those of the
    hit point (the offset carries none): per ray, the 3x3 Jacobian from central
    differences of spawn's output, float64, against jax.grad of a random weighting.
    At 1e6 the hit points' coordinates are ~2e7 (rounding ~1e-8) and the triangles ~1e5
    across; a step of 1 moves no hit by more than 1e-4 of its triangle (rays whose face
    changes anyway are left out, per axis) and the offset and the one-ulp step away
    change by at most ~1e-8, so each difference quotient is good to ~1e-7 of the
    O(1 / cos) Jacobian: rtol 1e-6 with atol 1e-6."""
    from jaxcast.rays import unchecked_rays

    with jax.enable_x64(True):
        scene = _float64_scene(fandisk_tm)
        bvh, rays, w = scene["bvh"], scene["rays"], jnp.asarray(scene["w"])
        o = np.asarray(rays.origins)
        d = jnp.asarray(rays.directions)

        def spawned(origins):
            r = (unchecked_rays(origins, d) if isinstance(origins, jax.core.Tracer)
                 else jc.Rays(origins, d))
            h = jc.closest_hit(bvh, r)
            return jc.spawn(r, h, w, accel=bvh).origins, h.prim

        c = np.random.default_rng(5).normal(size=o.shape)
        g = np.asarray(jax.grad(lambda x: jnp.sum(c * spawned(x)[0]))(jnp.asarray(o)))
        prim = np.asarray(scene["hits"].prim)
        hit = prim >= 0
        assert np.isfinite(g).all()
        np.testing.assert_array_equal(g[~hit], 0)  # misses: unchanged origins, no gradient
        step = 1.0
        compared = 0
        for k in range(3):
            e = np.zeros(3)
            e[k] = step
            (plus, prim_plus), (minus, prim_minus) = spawned(o + e), spawned(o - e)
            column = (np.asarray(plus) - np.asarray(minus)) / (2 * step)  # J[:, k] per ray
            same = hit & (np.asarray(prim_plus) == prim) & (np.asarray(prim_minus) == prim)
            assert same.sum() > 0.9 * hit.sum()
            np.testing.assert_allclose(g[same, k], np.sum(c * column, axis=1)[same], rtol=1e-6, atol=1e-6)
            compared += int(same.sum())
        assert compared > 600


@pytest.mark.xla_numerics
@pytest.mark.parametrize("kind", ["brute", "grid", "octree", "bsp"])
def test_spawn_with_other_accelerators(kind):
    """Row lookup by input face index works for every table layout (BSP: fragments).
    On the contract suite's scene and in its batches of rays (conftest: its compiled
    traversals serve here): 256 rays from inside the first of its two closed spheres."""
    vertices, faces = two_spheres()
    mesh = jc.Mesh(vertices.astype(np.float32), faces)
    accel = dict(ACCELERATORS)[kind](mesh)
    centre = np.array([-0.45, 0.0, 0.0])  # of the first sphere (radius >= 0.8)
    rng = np.random.default_rng(4)
    o = centre + rng.normal(size=(256, 3)) * 0.1
    d = rng.normal(size=(256, 3))
    for rays, _ in chunked_rays(o, d):
        hits = jc.closest_hit(accel, rays)
        prim = np.asarray(hits.prim)
        assert np.all(prim >= 0)
        w, nrm = _directions(faces, mesh.vertices, prim, rng)
        new = jc.spawn(rays, hits, w.astype(np.float32), accel=accel)
        again = jc.closest_hit(accel, new)
        assert int((np.asarray(again.prim) == prim).sum()) == 0
        # Bouncing inside a closed mesh: the continuation never escapes.
        inward = (centre - np.asarray(rays.at(hits.t))).astype(np.float32)
        bounce = jc.closest_hit(accel, jc.spawn(rays, hits, inward, accel=accel))
        assert np.all(np.asarray(bounce.prim) >= 0)


@pytest.mark.xla_numerics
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
    # No NaN, and none for misses; the values against finite differences:
    # test_spawn_gradients_match_finite_differences.
    assert np.all(np.isfinite(np.asarray(g)))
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
