"""Gradients of hit attributes against central finite differences, float64.

Traversal picks the triangle (no gradient); t, u, v are then smooth functions of the
ray and that triangle's vertices. Rays here stay well inside triangles, so a small
perturbation does not change which triangle is hit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import jaxcast as jc

EPS = 1e-6


@pytest.fixture(scope="module")
def scene():
    with jax.enable_x64(True):
        tm = trimesh.creation.icosphere(subdivisions=1)
        rng = np.random.default_rng(4)
        vertices = tm.vertices * (1 + 0.1 * rng.uniform(size=(len(tm.vertices), 1)))
        mesh = jc.Mesh(np.asarray(vertices, np.float64), tm.faces)
        bvh = jc.BVH.build(mesh)
        # Aim at triangle centroids, so rays are far from edges.
        faces = rng.choice(len(tm.faces), 16, replace=False)
        targets = vertices[tm.faces[faces]].mean(axis=1)
        origins = targets * 3 + rng.normal(size=targets.shape) * 0.2
        directions = targets - origins
        yield dict(mesh=mesh, bvh=bvh, origins=origins, directions=directions,
                   vertices=np.asarray(vertices, np.float64),
                   weights=rng.normal(size=(3, len(faces))))


def _loss(bvh, vertices, origins, directions, weights):
    hits = jc.closest_hit(bvh.refit(vertices), jc.Rays(origins, directions))
    return jnp.sum(weights[0] * hits.t + weights[1] * hits.u + weights[2] * hits.v)


def _central_difference(f, x, eps=EPS):
    x = np.asarray(x, np.float64)
    g = np.zeros_like(x)
    flat = g.reshape(-1)
    for i in range(x.size):
        dx = np.zeros(x.size)
        dx[i] = eps
        dx = dx.reshape(x.shape)
        flat[i] = (float(f(x + dx)) - float(f(x - dx))) / (2 * eps)
    return g


@pytest.mark.parametrize("wrt", ["origins", "directions", "vertices"])
def test_reverse_mode_matches_finite_differences(scene, wrt):
    with jax.enable_x64(True):
        args = dict(vertices=scene["vertices"], origins=scene["origins"],
                    directions=scene["directions"])

        @jax.jit
        def f(x):
            return _loss(scene["bvh"], **{**args, wrt: x}, weights=scene["weights"])

        hits = jc.closest_hit(scene["bvh"], jc.Rays(scene["origins"], scene["directions"]))
        assert np.all(np.asarray(hits.prim) >= 0)
        assert hits.t.dtype == jnp.float64
        grad = np.asarray(jax.grad(f)(jnp.asarray(args[wrt])))
        x = args[wrt]
        if wrt == "vertices":
            # Only vertices of hit triangles matter; check those (and that the rest are 0).
            used = np.unique(np.asarray(scene["mesh"].faces)[np.asarray(hits.prim)])
            fd = np.zeros_like(x)
            for i in used:
                def fi(row, i=i):
                    xx = x.copy()
                    xx[i] = row
                    return f(xx)
                fd[i] = _central_difference(fi, x[i])
            unused = np.setdiff1d(np.arange(len(x)), used)
            np.testing.assert_array_equal(grad[unused], 0)
        else:
            fd = _central_difference(f, x)
        assert np.abs(fd).max() > 1e-3
        np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-7)


def test_forward_mode_matches_reverse_mode(scene):
    with jax.enable_x64(True):
        def attrs(origins):
            h = jc.closest_hit(scene["bvh"], jc.Rays(origins, scene["directions"]))
            return jnp.stack([h.t, h.u, h.v])

        o = jnp.asarray(scene["origins"])
        fwd = jax.jacfwd(attrs)(o)
        rev = jax.jacrev(attrs)(o)
        np.testing.assert_allclose(np.asarray(fwd), np.asarray(rev), rtol=1e-10, atol=1e-12)
        # And against finite differences along one direction.
        dv = np.random.default_rng(0).normal(size=o.shape)
        fd = (np.asarray(attrs(o + EPS * dv)) - np.asarray(attrs(o - EPS * dv))) / (2 * EPS)
        jvp = np.asarray(jax.jvp(attrs, (o,), (jnp.asarray(dv),))[1])
        np.testing.assert_allclose(jvp, fd, rtol=1e-5, atol=1e-7)


def test_gradient_through_refit_under_jit(scene):
    """The gradient computed inside jit (refit and traversal traced together) against
    central differences of the loss along three random directions of all vertices,
    float64: step 1e-6 on a mesh of size ~1 gives a truncation error ~1e-12 and a
    rounding error ~1e-16 * |loss| / 1e-6 ~ 1e-9, far below rtol 1e-6."""
    with jax.enable_x64(True):
        f = jax.jit(lambda v: _loss(scene["bvh"], v, scene["origins"], scene["directions"],
                                    scene["weights"]))
        g = np.asarray(jax.jit(jax.grad(f))(jnp.asarray(scene["vertices"])))
        assert g.shape == scene["vertices"].shape
        rng = np.random.default_rng(7)
        for _ in range(3):
            w = rng.normal(size=g.shape)
            fd = (float(f(scene["vertices"] + EPS * w)) - float(f(scene["vertices"] - EPS * w))) / (2 * EPS)
            assert abs(fd) > 1e-2
            np.testing.assert_allclose(float(np.sum(g * w)), fd, rtol=1e-6)


def test_misses_have_zero_gradient_and_no_nan():
    mesh = jc.Mesh(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32), [[0, 1, 2]])
    bvh = jc.BVH.build(mesh)
    o = jnp.array([[0.2, 0.2, 1.0], [5.0, 5.0, 1.0]])
    d = jnp.array([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])

    def f(o):
        h = jc.closest_hit(bvh, jc.Rays(o, d))
        return jnp.sum(jnp.where(h.hit, h.t + h.u + h.v, 0.0))

    g = np.asarray(jax.grad(f)(o))
    assert np.isfinite(g).all()
    np.testing.assert_array_equal(g[1], 0)
    np.testing.assert_allclose(g[0], [1.0, 1.0, 1.0], atol=1e-6)  # du/dx = dv/dy = dt/dz = 1
