"""BVH builders: host (clustered SAH), reference SAH and device (LBVH in JAX).

Trees are checked for structure (every triangle in exactly one leaf, boxes contain
their triangles) and through queries against float64 brute force; the device build
also inside jit, under vmap and through gradients.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcast as jc
from reference import brute_force, random_rays, random_soup

METHODS = ("host", "sah", "device")


def _leaf_rows(bvh) -> np.ndarray:
    """Triangle rows referenced by the leaves reachable from the root."""
    children = np.asarray(bvh.node_children)
    rows = np.asarray(bvh.leaf_rows)
    out, stack = [], [0]
    while stack:
        node = stack.pop()
        for c in range(2):
            code = int(children[node, c])
            if code >= 0:
                stack.append(code)
            else:
                r = rows[node, c]
                out.append(r[r >= 0])
    return np.concatenate(out)


def _check_structure(bvh, mesh):
    f = mesh.num_faces
    rows = _leaf_rows(bvh)
    assert np.array_equal(np.sort(rows), np.arange(f)), "every triangle in exactly one leaf"
    assert np.array_equal(np.sort(np.asarray(bvh.triangles.prim)), np.arange(f))
    coords = np.asarray(bvh.triangles.coords).reshape(-1, 3, 3)
    want = np.asarray(mesh.vertices)[np.asarray(mesh.faces)[np.asarray(bvh.triangles.prim)]]
    np.testing.assert_array_equal(coords, want)
    # Every leaf child's box contains its triangles.
    children = np.asarray(bvh.node_children)
    bounds = np.asarray(bvh.node_bounds).reshape(-1, 2, 6)
    leaf_rows = np.asarray(bvh.leaf_rows)
    for node in range(min(children.shape[0], 5000)):
        for c in range(2):
            if children[node, c] < 0:
                r = leaf_rows[node, c]
                r = r[r >= 0]
                if r.size and (node == 0 or children[node].any()):
                    pts = coords[r].reshape(-1, 3)
                    finite = np.isfinite(pts).all(axis=1)
                    assert (bounds[node, c, :3] <= pts[finite]).all()
                    assert (bounds[node, c, 3:] >= pts[finite]).all()


@pytest.mark.parametrize("method", METHODS)
def test_builders_match_brute_force(method, soup, soup_rays):
    bvh = jc.BVH.build(soup, method=method)
    _check_structure(bvh, soup)
    o, d = soup_rays
    hits = jc.closest_hit(bvh, jc.Rays(o, d))
    t, prim, _, _ = brute_force(soup.vertices, soup.faces, o, d)
    got = np.asarray(hits.prim)
    agree = (got == prim) | np.isclose(np.asarray(hits.t), t, rtol=1e-5)
    assert agree.mean() > 0.995


@pytest.mark.slow
def test_device_build_finds_host_faces(fandisk, fandisk_bvh, fandisk_rays):
    dev = jc.BVH.build(fandisk, method="device")
    _check_structure(dev, fandisk)
    rays = jc.Rays(*fandisk_rays)
    a, b = jc.closest_hit(fandisk_bvh, rays), jc.closest_hit(dev, rays)
    same = (np.asarray(a.prim) == np.asarray(b.prim)) | (np.asarray(a.t) == np.asarray(b.t))
    assert same.mean() >= 0.999


@pytest.mark.slow
def test_device_build_in_jit_and_vmap(soup, soup_rays):
    faces = np.asarray(soup.faces)
    o, d = soup_rays
    rays = jc.Rays(o, d)

    def trace(v):
        return jc.closest_hit(jc.BVH.build(jc.Mesh(v, faces)), rays).t

    v = jnp.asarray(soup.vertices)
    host_t = np.asarray(jc.closest_hit(jc.BVH.build(soup), rays).t)
    np.testing.assert_array_equal(np.asarray(jax.jit(trace)(v)), host_t)
    shifted = jnp.stack([v, v + jnp.array([0.0, 0.0, 0.25])])
    both = np.asarray(jax.jit(jax.vmap(trace))(shifted))  # batched kernels round differently
    np.testing.assert_allclose(both[0], host_t, rtol=1e-6)
    moved = np.asarray(jc.closest_hit(jc.BVH.build(jc.Mesh(np.asarray(shifted[1]), faces)), rays).t)
    np.testing.assert_allclose(both[1], moved, rtol=1e-6)


@pytest.mark.slow
def test_device_build_gradients_match_refit(soup, soup_rays):
    faces = np.asarray(soup.faces)
    o, d = soup_rays
    rays = jc.Rays(o, d)
    host = jc.BVH.build(soup)
    v = jnp.asarray(soup.vertices)

    def through_build(v):
        h = jc.closest_hit(jc.BVH.build(jc.Mesh(v, faces)), rays)
        return jnp.sum(jnp.where(h.prim >= 0, h.t, 0.0))

    def through_refit(v):
        h = jc.closest_hit(host.refit(v), rays)
        return jnp.sum(jnp.where(h.prim >= 0, h.t, 0.0))

    g_build = np.asarray(jax.grad(through_build)(v))
    g_refit = np.asarray(jax.grad(through_refit)(v))
    assert np.abs(g_build).sum() > 0
    np.testing.assert_allclose(g_build, g_refit, rtol=1e-4, atol=1e-5)


def test_refit_of_device_tree(soup, soup_rays):
    dev = jc.BVH.build(soup, method="device")
    moved_v = np.asarray(soup.vertices) * 1.5 + 0.1
    refit = dev.refit(moved_v)
    fresh = jc.BVH.build(jc.Mesh(moved_v, soup.faces))
    rays = jc.Rays(*soup_rays)
    np.testing.assert_array_equal(np.asarray(jc.closest_hit(refit, rays).t),
                                  np.asarray(jc.closest_hit(fresh, rays).t))


def _tiny_rays(vertices, n=64, seed=3):
    v = np.asarray(vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    pad = np.maximum(hi - lo, 1e-3)
    return random_rays(np.random.default_rng(seed), lo - 0.1 * pad, hi + 0.1 * pad, n)


def _hard_meshes():
    rng = np.random.default_rng(11)
    v, f = random_soup(rng, 40)
    one = (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]), np.array([[0, 1, 2]]))
    two = (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.5]]), np.array([[0, 1, 2], [1, 3, 2]]))
    degenerate_f = f.copy()
    degenerate_f[::3, 2] = degenerate_f[::3, 1]  # repeated vertex: zero area
    collinear_v = v.copy()
    collinear_v[f[1::4, 2]] = 0.5 * (collinear_v[f[1::4, 0]] + collinear_v[f[1::4, 1]])
    point = (np.full((30, 3), 0.25), rng.integers(0, 30, (20, 3)))  # all codes equal
    return {
        "one": one, "two": two, "repeated-vertex": (v, degenerate_f),
        "zero-area": (collinear_v, f), "one-point": point,
        "offset-1e6": (v + 1e6, f),
    }


@pytest.mark.slow
@pytest.mark.parametrize("name", list(_hard_meshes()))
@pytest.mark.parametrize("method", METHODS)
def test_hard_inputs(name, method):
    v, f = _hard_meshes()[name]
    mesh = jc.Mesh(v, f)
    bvh = jc.BVH.build(mesh, method=method)
    _check_structure(bvh, mesh)
    o, d = _tiny_rays(np.asarray(mesh.vertices))
    hits = jc.closest_hit(bvh, jc.Rays(o, d))
    ref = jc.closest_hit(jc.BruteForce.build(mesh), jc.Rays(o, d))
    np.testing.assert_array_equal(np.isfinite(np.asarray(hits.t)), np.isfinite(np.asarray(ref.t)))
    np.testing.assert_allclose(np.asarray(hits.t), np.asarray(ref.t), rtol=1e-6)


@pytest.mark.slow
def test_non_finite_vertices():
    v, f = random_soup(np.random.default_rng(5), 60)
    with pytest.raises(ValueError, match="vertices"):
        jc.BVH.build(jc.Mesh(np.where(np.arange(v.shape[0])[:, None] == 3, np.nan, v), f))
    bad = np.asarray(f)[:, 0] == 3
    o, d = _tiny_rays(v)
    good = jc.closest_hit(jc.BVH.build(jc.Mesh(v, f[~bad])), jc.Rays(o, d))

    @jax.jit
    def trace(verts):
        return jc.closest_hit(jc.BVH.build(jc.Mesh(verts, f)), jc.Rays(o, d))

    for value in (np.nan, np.inf):
        hits = trace(jnp.asarray(v).at[3].set(value))
        # Triangles with a non-finite vertex are never hit; the others are.
        np.testing.assert_array_equal(np.asarray(hits.t), np.asarray(good.t))


def test_method_is_validated(soup):
    with pytest.raises(ValueError, match="method"):
        jc.BVH.build(soup, method="lbvh")
    with pytest.raises(ValueError, match="traced"):
        jax.jit(lambda v: jc.BVH.build(jc.Mesh(v, soup.faces), method="host").node_bounds)(
            jnp.asarray(soup.vertices))


@pytest.mark.slow
@pytest.mark.parametrize("leaf_size", [1, 2, 3, 8])
def test_leaf_sizes(leaf_size, soup, soup_rays):
    rays = jc.Rays(*soup_rays)
    want = np.asarray(jc.closest_hit(jc.BVH.build(soup, method="sah"), rays).t)
    for method in ("host", "device"):
        bvh = jc.BVH.build(soup, leaf_size=leaf_size, method=method)
        _check_structure(bvh, soup)
        counts = (np.asarray(bvh.leaf_rows) >= 0).sum(axis=2)
        assert counts.max() <= leaf_size
        np.testing.assert_array_equal(np.asarray(jc.closest_hit(bvh, rays).t), want)
