"""BVH builders: host (clustered SAH), reference SAH and device (LBVH in JAX).

Trees are checked for structure (every triangle in exactly one leaf, boxes contain
their triangles) and through queries against float64 brute force on every ray whose
answer float32 rounding cannot change (``conftest.float32_ambiguity``); the device build
also inside jit, under vmap and through gradients (against finite differences). The
hard meshes (degenerate, one point, far from the origin) run through every builder
and every accelerator of ``conftest.ACCELERATORS``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcast as jc
from conftest import ACCELERATORS, assert_closest_hits_match, rounded
from jaxcast.testing import brute_force, random_rays, random_soup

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
    o, d = (rounded(x) for x in soup_rays)
    hits = jc.closest_hit(bvh, jc.Rays(o, d))
    # Every clear ray (at least 99% of them): the reference's face and t.
    clear, _, prim = assert_closest_hits_match(hits, rounded(soup.vertices), soup.faces, o, d)
    assert 0.1 < (prim[clear] >= 0).mean() < 0.9  # hits and misses compared


@pytest.mark.slow
def test_device_build_finds_host_faces(fandisk, fandisk_bvh, fandisk_rays):
    dev = jc.BVH.build(fandisk, method="device")
    _check_structure(dev, fandisk)
    rays = jc.Rays(*fandisk_rays)
    a, b = jc.closest_hit(fandisk_bvh, rays), jc.closest_hit(dev, rays)
    same = (np.asarray(a.prim) == np.asarray(b.prim)) | (np.asarray(a.t) == np.asarray(b.t))
    assert same.mean() >= 0.999


def _traced_build(faces, rays):
    """``vertices -> t`` of ``rays`` against a BVH built from them: under jit, the device
    build. The same faces and rays give the same program (test_non_finite_vertices
    reuses this one's)."""
    def trace(v):
        return jc.closest_hit(jc.BVH.build(jc.Mesh(v, faces)), rays).t

    return trace


@pytest.mark.xla_numerics
def test_device_build_in_jit_and_vmap(soup, soup_rays):
    faces = np.asarray(soup.faces)
    rays = jc.Rays(*soup_rays)
    trace = _traced_build(faces, rays)
    v = jnp.asarray(soup.vertices)
    host_t = np.asarray(jc.closest_hit(jc.BVH.build(soup), rays).t)
    np.testing.assert_array_equal(np.asarray(jax.jit(trace)(v)), host_t)
    shifted = jnp.stack([v, v + jnp.array([0.0, 0.0, 0.25])])
    both = np.asarray(jax.jit(jax.vmap(trace))(shifted))  # batched kernels round differently
    np.testing.assert_allclose(both[0], host_t, rtol=1e-6)
    moved = np.asarray(jc.closest_hit(jc.BVH.build(jc.Mesh(np.asarray(shifted[1]), faces)), rays).t)
    np.testing.assert_allclose(both[1], moved, rtol=1e-6)


def test_device_build_gradients_match_refit_and_finite_differences(soup, soup_rays):
    faces = np.asarray(soup.faces)
    o, d = soup_rays
    rays = jc.Rays(o, d)
    host = jc.BVH.build(soup)
    v = jnp.asarray(soup.vertices)
    # Rays whose face survives growing and shrinking every triangle by 5% of its size:
    # the finite-difference steps below cannot move them off it.
    t_ref, p_ref, _, _ = brute_force(rounded(soup.vertices), faces, rounded(o), rounded(d))
    grow = brute_force(rounded(soup.vertices), faces, rounded(o), rounded(d), edge_tolerance=0.05)[1]
    shrink = brute_force(rounded(soup.vertices), faces, rounded(o), rounded(d), edge_tolerance=-0.05)[1]
    robust = (p_ref >= 0) & (grow == p_ref) & (shrink == p_ref)
    assert robust.sum() > 80

    def through_build(v):
        h = jc.closest_hit(jc.BVH.build(jc.Mesh(v, faces)), rays)
        return jnp.sum(jnp.where(robust, h.t, 0.0))

    def through_refit(v):
        h = jc.closest_hit(host.refit(v), rays)
        return jnp.sum(jnp.where(robust, h.t, 0.0))

    g_build = np.asarray(jax.grad(through_build)(v))  # traced: the device build
    g_refit = np.asarray(jax.grad(through_refit)(v))
    np.testing.assert_allclose(g_build, g_refit, rtol=1e-4, atol=1e-5)
    # Central differences along a random direction w (|w_i| <= ~4), float32 traces
    # summed in float64. Step 1e-3 moves vertices by at most ~4e-3, under the 5% margin
    # of the robust rays (triangles are ~0.2 across; twice the step already moves some
    # ray off its face); each t (~3) is off by up to a few eps32 * 3 ~ 1e-6, so the
    # quotient of ~100 such t's is off by up to ~5e-3 against a derivative of ~2 (the
    # truncation error, (h / size)^2 ~ 3e-5, is far below): rtol 5e-3.
    step = 1e-3
    w = np.random.default_rng(0).normal(size=v.shape).astype(np.float32)

    def loss64(x):
        h = jc.closest_hit(jc.BVH.build(jc.Mesh(x, faces)), rays)
        np.testing.assert_array_equal(np.asarray(h.prim)[robust], p_ref[robust])
        return float(np.sum(np.asarray(h.t, np.float64)[robust]))

    fd = (loss64(np.asarray(v) + step * w) - loss64(np.asarray(v) - step * w)) / (2 * step)
    assert abs(fd) > 0.5
    np.testing.assert_allclose(float(np.sum(g_build.astype(np.float64) * w)), fd, rtol=5e-3)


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


HARD_MESHES = _hard_meshes()
# Every BVH builder, and every accelerator of the contract suite.
BUILDERS = {**{f"bvh-{m}": (lambda mesh, m=m: jc.BVH.build(mesh, method=m)) for m in METHODS},
            **{name: build for name, build in ACCELERATORS if name != "bvh"}}


@pytest.mark.parametrize("name", list(HARD_MESHES))
@pytest.mark.parametrize("builder", list(BUILDERS))
def test_hard_inputs(name, builder):
    """One and two triangles, zero-area triangles (a repeated vertex; a vertex on the
    opposite edge), a mesh whose vertices are all one point, and a soup 1e6 from the
    origin: every builder gives a structure whose hits are the float64 reference's (64
    rays, all clear rays; the float32 inputs as the reference's input)."""
    v, f = HARD_MESHES[name]
    mesh = jc.Mesh(v, f)
    if builder == "bsp" and name == "one-point":
        with pytest.raises(ValueError, match="degenerate"):  # documented: nothing to build
            BUILDERS[builder](mesh)
        return
    accel = BUILDERS[builder](mesh)
    if isinstance(accel, jc.BVH):
        _check_structure(accel, mesh)
    if isinstance(accel, jc.Octree):
        # Traversal grows every octant by the listing margin: octants smaller than the
        # margin are met by every ray, which then visits every leaf (checked before the
        # query, which would take minutes).
        finest = float(np.asarray(accel.node_cube)[:, 3].min()) / 2 if accel.stats["depth"] else np.inf
        assert finest > accel.stats["margin"], (
            f"octree split below its listing margin {accel.stats['margin']:.3g}: octants of "
            f"{finest:.3g}, {accel.stats['leaves']} leaves of {accel.stats['mean_leaf_size']} "
            f"triangles each ({accel.stats['references_per_triangle']:.0f} references per "
            f"triangle); every ray visits every leaf")
    o, d = (rounded(x) for x in _tiny_rays(np.asarray(mesh.vertices)))
    hits = jc.closest_hit(accel, jc.Rays(o, d))
    clear, _, prim = assert_closest_hits_match(hits, rounded(mesh.vertices), np.asarray(mesh.faces),
                                               o, d, min_clear=0.95)
    if name == "one-point":
        assert not np.any(prim >= 0)  # nothing to hit
    else:
        assert np.any(prim[clear] >= 0)
    np.testing.assert_array_equal(np.asarray(jc.any_hit(accel, jc.Rays(o, d)))[clear], prim[clear] >= 0)


@pytest.mark.xla_numerics
def test_non_finite_vertices(soup, soup_rays):
    """A NaN or inf vertex: the host build refuses it; built under jit, the triangles
    using it are never hit and every other answer is that of the mesh without them."""
    v, f = np.asarray(soup.vertices), np.asarray(soup.faces)
    rays = jc.Rays(*soup_rays)
    full = np.asarray(jc.closest_hit(jc.BVH.build(soup), rays).prim)
    vertex = f[np.bincount(full[full >= 0]).argmax(), 0]  # a vertex of the most hit face
    with pytest.raises(ValueError, match="vertices"):
        jc.BVH.build(jc.Mesh(np.where(np.arange(v.shape[0])[:, None] == vertex, np.nan, v), f))
    bad = np.any(f == vertex, axis=1)
    good = jc.closest_hit(jc.BVH.build(jc.Mesh(v, f[~bad])), rays)
    assert np.any(np.asarray(good.t) != np.asarray(jc.closest_hit(jc.BVH.build(soup), rays).t))
    trace = jax.jit(_traced_build(f, rays))
    for value in (np.nan, np.inf):
        t = trace(jnp.asarray(v).at[vertex].set(value))
        np.testing.assert_array_equal(np.asarray(t), np.asarray(good.t))


def test_method_is_validated(soup):
    with pytest.raises(ValueError, match="method"):
        jc.BVH.build(soup, method="lbvh")
    with pytest.raises(ValueError, match="traced"):
        jax.jit(lambda v: jc.BVH.build(jc.Mesh(v, soup.faces), method="host").node_bounds)(
            jnp.asarray(soup.vertices))


@pytest.mark.xla_numerics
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
