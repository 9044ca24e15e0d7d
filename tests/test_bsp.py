"""BSP trees: build, painter's order, ray casting and the painter's renderer.

Checked against float64 NumPy brute force (``jaxcast.testing``, and a 2D one here): every
fragment listed once, nearer fragments drawn later along any sight line, fragments
tiling their input polygons, the painter image equal to the closest-hit image away
from edges, and BSP ray casting equal to the BVH. Scenes are small (<= 60 triangles,
images <= 64 x 64) and each compiled program is shared by tests through
module-scoped trees, to keep JAX compiles few.
"""

from __future__ import annotations

import numpy as np
import pytest

import jax
import jax.numpy as jnp

import jaxcast as jc
from jaxcast.renderer.painter import render_painter
from jaxcast.testing import brute_force, hit_distances, random_rays, random_soup


# --- float64 NumPy helpers --------------------------------------------------------------
def fragment_distances(tris, origins, directions):
    """``(R, m)`` distance of every ray to every fragment (inf: miss), ``t > 0``: the
    shared float64 reference on the fragments as a triangle soup."""
    tris = np.asarray(tris, np.float64)
    faces = np.arange(3 * len(tris)).reshape(-1, 3)
    return hit_distances(tris.reshape(-1, 3), faces, origins, directions, tmin=np.nextafter(0, 1))


def all_hits_2d(segs, origins, directions):
    """``(R, m)`` hit distance of every 2D ray against every segment (inf: miss)."""
    segs = np.asarray(segs, np.float64)
    p0, e = segs[:, 0], segs[:, 1] - segs[:, 0]
    cross = lambda a, b: a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]  # noqa: E731
    d = directions[:, None, :]
    den = cross(d, e[None])
    w = p0[None] - origins[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = cross(w, e[None]) / den
        s = cross(w, d) / den
    ok = (den != 0) & (s >= 0) & (s <= 1) & (t > 0)
    return np.where(ok, t, np.inf)


def assert_back_to_front(order, hits, tol):
    """Along every ray, of two fragments hit at clearly different distances the nearer
    one comes later in ``order`` (``hits``: ``(R, m)`` distances, inf = miss). Returns
    how many pairs it compared: callers assert (per viewer or over all viewers, see
    :func:`assert_compared`) that some were."""
    order = np.asarray(order)
    listed = order[order >= 0]
    rank = np.full(hits.shape[1], -1)
    rank[listed] = np.arange(listed.size)
    checked = 0
    for t in hits:
        hit = np.flatnonzero(np.isfinite(t))
        if hit.size < 2:
            continue
        assert (rank[hit] >= 0).all(), "a fragment hit by a sight line is missing from the order"
        ti, tj = t[hit][:, None], t[hit][None, :]
        nearer = ti < tj - tol
        ri, rj = np.broadcast_arrays(rank[hit][:, None], rank[hit][None, :])
        assert np.all(ri[nearer] > rj[nearer]), "a nearer fragment is drawn before a farther one"
        checked += int(nearer.sum())
    return checked


def assert_compared(checked: int) -> None:
    assert checked > 0, "no sight line met two fragments at different distances: nothing compared"


def sphere_directions(rng, n, dim):
    d = rng.normal(size=(n, dim))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def areas(tris):
    tris = np.asarray(tris, np.float64)
    return 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)


# --- scenes ------------------------------------------------------------------------------
SOUP_N = 60
IMAGE = 48  # image side; also the ray count of the ray-casting test (IMAGE**2)


def dense_soup(seed, n=SOUP_N, size=0.25):
    """``n`` random triangles in the cube ``[-1, 1]^3``, large enough to overlap and
    cross each other often (60 of them make about 650 fragments)."""
    rng = np.random.default_rng(seed)
    tris = rng.uniform(-1, 1, size=(n, 1, 3)) + rng.normal(size=(n, 3, 3)) * size
    return tris.reshape(-1, 3), np.arange(3 * n).reshape(n, 3)


@pytest.fixture(scope="module")
def soup_mesh():
    return jc.Mesh(*dense_soup(3))


@pytest.fixture(scope="module")
def soup_tris(soup_mesh):
    return np.asarray(soup_mesh.vertices, np.float64)[np.asarray(soup_mesh.faces)]


@pytest.fixture(scope="module")
def soup_tree(soup_tris):
    return jc.BSP.build(soup_tris, splitter="first")


@pytest.fixture(scope="module")
def soup_bvh(soup_mesh):
    return jc.BVH.build(soup_mesh)


def classic_segments():
    """The lecture's example: a along the x axis facing +y; b vertical at x = 1 facing
    -x, crossing a's line (b1 above it, b2 below); c above a, left of b."""
    a = [[-2.0, 0.0], [2.0, 0.0]]
    b = [[1.0, -2.0], [1.0, 2.0]]
    c = [[-1.0, 1.0], [0.0, 1.0]]
    return np.array([a, b, c])


# --- the classic 2D example -------------------------------------------------------------
def test_classic_2d_example_tree_and_order():
    tree = jc.BSP.build(classic_segments(), splitter="first")
    src = np.asarray(tree.source)
    frags = np.asarray(tree.fragments)
    start, front, back = (np.asarray(x) for x in (tree.node_start, tree.node_front, tree.node_back))
    frag_of = lambda node: int(start[node])  # noqa: E731  (one fragment per node here)
    # a at the root
    assert src[frag_of(0)] == 0
    # b split into b1 (front of a, y > 0) and b2 (behind, y < 0), the root's children
    b1, b2 = front[0], back[0]
    assert src[frag_of(b1)] == 1 and src[frag_of(b2)] == 1
    assert np.all(frags[frag_of(b1)][:, 1] >= 0) and np.all(frags[frag_of(b2)][:, 1] <= 0)
    np.testing.assert_array_equal(frags[frag_of(b1)], [[1, 0], [1, 2]])
    np.testing.assert_array_equal(frags[frag_of(b2)], [[1, -2], [1, 0]])
    # c under b1, on its front side; b2 and c are leaves
    c = front[b1]
    assert src[frag_of(c)] == 2 and back[b1] == -1
    assert front[c] == back[c] == front[b2] == back[b2] == -1
    assert tree.num_fragments == 4 and tree.num_nodes == 4 and tree.depth == 3
    assert tree.stats["splits"] == 1
    # viewer behind a (y < 0) and in front of b2 (x < 1): b1, c, a, b2
    order = np.asarray(jc.painter_order(tree, np.array([0.0, -1.0])))
    names = {frag_of(0): "a", frag_of(b1): "b1", frag_of(c): "c", frag_of(b2): "b2"}
    assert [names[int(f)] for f in order] == ["b1", "c", "a", "b2"]
    # and from in front of a and of b: b2, a, b1, c
    order = np.asarray(jc.painter_order(tree, np.array([0.0, 3.0])))
    assert [names[int(f)] for f in order] == ["b2", "a", "b1", "c"]


def test_classic_2d_viewer_on_planes():
    tree = jc.BSP.build(classic_segments())
    rng = np.random.default_rng(0)
    # on a's line, on b's line, and on both (their crossing point)
    checked = 0
    for viewer in ([3.0, 0.0], [1.0, 3.0], [1.0, 0.0], [-1.5, 0.0]):
        viewer = np.array(viewer)
        order = jc.painter_order(tree, viewer)
        assert sorted(np.asarray(order).tolist()) == list(range(tree.num_fragments))
        dirs = sphere_directions(rng, 400, 2)
        hits = all_hits_2d(tree.fragments, np.broadcast_to(viewer, dirs.shape), dirs)
        checked += assert_back_to_front(order, hits, 1e-6)
    assert_compared(checked)


def test_random_2d_segments_back_to_front():
    rng = np.random.default_rng(11)
    centers = rng.uniform(-1, 1, size=(40, 1, 2))
    segs = centers + rng.normal(size=(40, 2, 2)) * 0.4
    tree = jc.BSP.build(segs)
    assert tree.stats["splits"] > 0
    viewers = rng.uniform(-1.5, 1.5, size=(6, 2))
    orders = jax.vmap(lambda v: jc.painter_order(tree, v))(jnp.asarray(viewers, jnp.float32))
    checked = 0
    for viewer, order in zip(viewers, np.asarray(orders)):
        assert sorted(order.tolist()) == list(range(tree.num_fragments))
        dirs = sphere_directions(rng, 300, 2)
        hits = all_hits_2d(tree.fragments, np.broadcast_to(viewer, dirs.shape), dirs)
        checked += assert_back_to_front(order, hits, 1e-5)
    assert checked > 100


# --- 3D build ----------------------------------------------------------------------------
@pytest.mark.parametrize("splitter", ["first", "random", "sampled"])
def test_fragments_tile_their_triangles(soup_tris, splitter):
    tree = soup_tree_for(soup_tris, splitter)
    frags = np.asarray(tree.fragments, np.float64)
    src = np.asarray(tree.source)
    assert tree.num_fragments > SOUP_N  # splits happened
    assert sorted(set(src.tolist())) == list(range(SOUP_N))
    # same total area
    a_in = areas(soup_tris)
    a_frag = np.bincount(src, weights=areas(frags), minlength=SOUP_N)
    np.testing.assert_allclose(a_frag, a_in, rtol=1e-5, atol=1e-6 * a_in.max())
    # same plane, inside the source triangle, same winding
    tri = soup_tris[src]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    dist = np.einsum("mkd,md->mk", frags - tri[:, :1], n)
    assert np.abs(dist).max() < 1e-5
    n_frag = np.cross(frags[:, 1] - frags[:, 0], frags[:, 2] - frags[:, 0])
    assert np.all(np.einsum("md,md->m", n_frag, n) > 0)
    # random points of each input lie in exactly one of its fragments (none overlap)
    rng = np.random.default_rng(5)
    w = rng.dirichlet(np.ones(3), size=(SOUP_N, 20))
    pts = np.einsum("nsk,nkd->nsd", w, soup_tris)
    for s in range(SOUP_N):
        mine = frags[src == s]
        bary = _barycentric(mine, pts[s])
        inside = (bary >= -1e-5).all(axis=-1)
        strict = (bary > 1e-4).all(axis=-1)
        assert np.all(inside.sum(axis=1) >= 1)
        assert np.all(strict.sum(axis=1) <= 1)


_TREES = {}


def soup_tree_for(tris, splitter):
    key = splitter
    if key not in _TREES:
        _TREES[key] = jc.BSP.build(tris, splitter=splitter)
    return _TREES[key]


def _barycentric(tris, pts):
    """``(P, m, 3)`` barycentrics of points ``(P, 3)`` in coplanar-ish triangles."""
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    e1, e2 = b - a, c - a
    d = pts[:, None, :] - a[None]
    d11, d12, d22 = (e1 * e1).sum(-1), (e1 * e2).sum(-1), (e2 * e2).sum(-1)
    p1, p2 = (d * e1).sum(-1), (d * e2).sum(-1)
    den = d11 * d22 - d12 ** 2
    v = (d22 * p1 - d12 * p2) / den
    w = (d11 * p2 - d12 * p1) / den
    return np.stack([1 - v - w, v, w], axis=-1)


def test_splitters_shape_and_reproducibility(soup_tris):
    first = soup_tree_for(soup_tris, "first")
    again = jc.BSP.build(soup_tris, splitter="first")
    np.testing.assert_array_equal(np.asarray(first.fragments), np.asarray(again.fragments))
    np.testing.assert_array_equal(np.asarray(first.source), np.asarray(again.source))
    sampled = soup_tree_for(soup_tris, "sampled")
    assert sampled.num_fragments < first.num_fragments
    stats = sampled.stats
    for key in ("fragments", "inputs", "splits", "nodes", "depth", "build_seconds", "nbytes"):
        assert key in stats
    assert stats["inputs"] == SOUP_N and stats["fragments"] == sampled.num_fragments
    # the root stores the first input under "first"
    assert int(first.source[0]) == 0
    # a Mesh builds the same tree as its triangle array
    vertices, faces = dense_soup(3)
    from_mesh = jc.BSP.build(jc.Mesh(vertices, faces))
    np.testing.assert_array_equal(np.asarray(from_mesh.source), np.asarray(first.source))


# --- painter's order in 3D ----------------------------------------------------------------
@pytest.fixture(scope="module")
def viewers(soup_tris):
    rng = np.random.default_rng(9)
    outside = sphere_directions(rng, 3, 3) * 3.0
    inside = rng.uniform(-0.8, 0.8, size=(3, 3))
    return np.concatenate([outside, inside]).astype(np.float32)


@pytest.fixture(scope="module")
def soup_orders(soup_tree, viewers):
    """Painter's orders for all viewers at once (vmap)."""
    return np.asarray(jax.vmap(lambda v: jc.painter_order(soup_tree, v))(jnp.asarray(viewers)))


def test_every_fragment_exactly_once(soup_tree, soup_orders):
    for order in soup_orders:
        assert sorted(order.tolist()) == list(range(soup_tree.num_fragments))


def test_vmap_matches_single_viewer(soup_tree, viewers, soup_orders):
    for v, order in zip(viewers[:2], soup_orders[:2]):
        np.testing.assert_array_equal(np.asarray(jc.painter_order(soup_tree, v)), order)
    jitted = jax.jit(lambda v: jc.painter_order(soup_tree, v))
    np.testing.assert_array_equal(np.asarray(jitted(viewers[2])), soup_orders[2])


def test_nearer_fragment_drawn_later(soup_tree, viewers, soup_orders):
    rng = np.random.default_rng(2)
    checked = 0
    for viewer, order in zip(viewers, soup_orders):
        toward = rng.uniform(-0.8, 0.8, size=(800, 3)) - viewer  # rays through the soup
        hits = fragment_distances(soup_tree.fragments, np.broadcast_to(viewer.astype(np.float64), toward.shape), toward)
        checked += assert_back_to_front(order, hits, 1e-5)
    assert checked > 1000  # many overlapping pairs were compared


def test_viewer_on_a_plane():
    rng = np.random.default_rng(4)
    vertices, faces = random_soup(rng, 40)
    tris = vertices[faces]
    # the root splitter lies in the plane z = 0, so viewers with z = 0 sit exactly on it
    tris[0] = [[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [0.0, 1.0, 0.0]]
    tree = jc.BSP.build(tris)
    np.testing.assert_array_equal(np.asarray(tree.node_plane[0]), [0, 0, 1, 0])
    checked = 0
    for viewer in (np.array([0.1, 0.2, 0.0]), np.array([3.0, -0.5, 0.0]), tris[5, 0]):
        order = jc.painter_order(tree, viewer.astype(np.float32))
        assert sorted(np.asarray(order).tolist()) == list(range(tree.num_fragments))
        dirs = sphere_directions(rng, 300, 3)
        hits = fragment_distances(tree.fragments, np.broadcast_to(viewer, dirs.shape), dirs)
        checked += assert_back_to_front(order, hits, 1e-5)
        if viewer[2] == 0:  # with culling, the root seen edge-on is dropped
            culled = np.asarray(jc.painter_order(tree, viewer.astype(np.float32), cull_backfaces=True))
            assert 0 not in culled.tolist() and (culled >= 0).sum() < tree.num_fragments
    assert_compared(checked)


# --- coplanar and degenerate input ----------------------------------------------------------
def cube_triangles(center=(0.0, 0.0, 0.0), half=1.0):
    import trimesh

    box = trimesh.creation.box(extents=[2 * half] * 3)
    return np.asarray(box.vertices)[np.asarray(box.faces)] + np.asarray(center)


def test_cube_coplanar_pairs_share_nodes():
    tris = cube_triangles()
    tree = jc.BSP.build(tris)
    assert tree.num_fragments == 12 and tree.num_nodes == 6 and tree.stats["splits"] == 0
    assert np.all(np.asarray(tree.node_count) == 2)
    assert not np.asarray(tree.fragment_flipped).any()
    viewer = np.array([3.0, 2.0, 2.5], np.float32)  # sees three faces
    visible = np.asarray(jc.painter_order(tree, viewer, cull_backfaces=True))
    assert (visible >= 0).sum() == 6 and np.all(visible[6:] == -1)
    assert np.all(np.asarray(tree.node_plane)[np.asarray(tree.fragment_node)[visible[:6]], :3]
                  @ viewer > 1)


def test_all_coplanar_and_opposite_facing():
    rng = np.random.default_rng(6)
    pts = np.concatenate([rng.uniform(-1, 1, size=(8, 3, 2)), np.zeros((8, 3, 1))], axis=2)
    tris = pts.copy()
    flip = np.arange(8) % 2 == 1
    tris[flip] = tris[flip][:, ::-1]  # every other one faces -z
    tree = jc.BSP.build(tris)
    assert tree.num_nodes == 1 and tree.depth == 1 and tree.num_fragments == 8  # overlap: no splits
    normal0 = np.cross(tris[0, 1] - tris[0, 0], tris[0, 2] - tris[0, 0])[2] > 0
    flipped = np.asarray(tree.fragment_flipped)[np.argsort(np.asarray(tree.source))]
    facing_up = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])[:, 2] > 0
    np.testing.assert_array_equal(flipped, facing_up != normal0)
    above = np.asarray(jc.painter_order(tree, np.array([0, 0, 2.0], np.float32), cull_backfaces=True))
    shown = np.asarray(tree.source)[above[above >= 0]]
    np.testing.assert_array_equal(np.sort(shown), np.flatnonzero(facing_up))


def test_degenerate_inputs_are_dropped():
    tris = cube_triangles()
    bad = np.array([[[0, 0, 0], [1, 1, 1], [2, 2, 2]],  # collinear
                    [[0.5, 0.5, 0.5]] * 3])  # a point
    tree = jc.BSP.build(np.concatenate([bad[:1], tris, bad[1:]]))
    assert tree.stats["degenerate"] == 2 and tree.num_fragments == 12
    assert set(np.asarray(tree.source).tolist()) == set(range(1, 13))
    with pytest.raises(ValueError, match="polygons"):
        jc.BSP.build(bad)
    with pytest.raises(ValueError, match="polygons"):
        jc.BSP.build(np.array([[[0.0, 0.0], [0.0, 0.0]]]))


def test_near_coplanar_and_nearly_touching_make_no_slivers():
    base = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    nearly_coplanar = base * 0.5 + [0.2, 0.1, 0.0]
    nearly_coplanar[:, 2] = [1e-9, -1e-9, 2e-9]
    touching = np.array([[0.0, 0.0, -1e-9], [0.3, 0.0, 1.0], [0.0, 0.3, 1.0]])  # tip on the plane
    tree = jc.BSP.build(np.stack([base, nearly_coplanar, touching]))
    assert tree.stats["splits"] == 0 and tree.num_fragments == 3
    assert int(tree.node_count[0]) == 2  # the near-coplanar one is stored with the root


def test_split_of_a_shared_edge_leaves_no_crack():
    p, q = np.array([0.1234, 0.2, 0.05]), np.array([0.9, 0.31, -0.2])
    splitter = np.array([[0.51, -3.0, -3.0], [0.47, 3.0, -3.0], [0.5, 0.0, 3.0]])
    left = np.stack([p, q, [0.3, 0.9, 0.1]])
    right = np.stack([q, p, [0.6, -0.7, 0.0]])
    tree = jc.BSP.build(np.stack([splitter, left, right]))
    frags = np.asarray(tree.fragments, np.float64)
    src = np.asarray(tree.source)
    assert tree.stats["splits"] > 0

    def on_edge(points):
        rel = points - p
        off = np.linalg.norm(np.cross(rel, q - p), axis=1) / np.linalg.norm(q - p)
        inner = (np.linalg.norm(points - p, axis=1) > 1e-6) & (np.linalg.norm(points - q, axis=1) > 1e-6)
        return {tuple(x) for x in points[(off < 1e-6) & inner]}

    a, b = on_edge(frags[src == 1].reshape(-1, 3)), on_edge(frags[src == 2].reshape(-1, 3))
    assert a and a == b  # the same split point, bit for bit


# --- ray casting --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def soup_rays(soup_mesh):
    lo, hi = soup_mesh.bounds()
    rng = np.random.default_rng(12)
    # as many rays as the rendering tests' pixels, so the BVH query compiles once
    o, d = random_rays(rng, lo, hi, IMAGE * IMAGE - 512, target_spread=0.25)
    # and 512 rays that start inside the soup
    o2 = rng.uniform(-0.7, 0.7, size=(512, 3))
    d2 = rng.normal(size=(512, 3))
    return jc.Rays(np.concatenate([o, o2]), np.concatenate([d, d2]))


def test_bsp_closest_hit_agrees_with_bvh_and_reference(soup_tree, soup_bvh, soup_rays, soup_mesh):
    got = jc.closest_hit(soup_tree, soup_rays)
    want = jc.closest_hit(soup_bvh, soup_rays)
    g_prim, w_prim = np.asarray(got.prim), np.asarray(want.prim)
    assert (w_prim >= 0).mean() > 0.2
    np.testing.assert_array_equal(g_prim >= 0, w_prim >= 0)
    np.testing.assert_allclose(np.asarray(got.t)[w_prim >= 0], np.asarray(want.t)[w_prim >= 0], rtol=1e-5)
    # the triangle may differ only where two are hit at the same distance
    differ = g_prim != w_prim
    assert differ.mean() < 0.01
    t_ref, p_ref, _, _ = brute_force(soup_mesh.vertices, soup_mesh.faces, soup_rays.origins,
                                     soup_rays.directions)
    np.testing.assert_array_equal(g_prim >= 0, p_ref >= 0)
    np.testing.assert_allclose(np.asarray(got.t)[p_ref >= 0], t_ref[p_ref >= 0], rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(jc.any_hit(soup_tree, soup_rays)), p_ref >= 0)


def test_ray_casting_needs_3d():
    tree = jc.BSP.build(classic_segments())
    rays = jc.Rays(np.zeros((2, 3)), np.ones((2, 3)))
    with pytest.raises(ValueError, match="3D"):
        jc.closest_hit(tree, rays)


# --- painter's renderer -----------------------------------------------------------------

def stable_pixels(tree, camera, delta=2e-4):
    """Pixels whose nearest fragment's source does not change when every fragment grows
    or shrinks by ``delta`` in barycentrics: away from all fragment edges."""
    rays = camera.rays()
    frags = np.asarray(tree.fragments, np.float64)
    verts, faces = frags.reshape(-1, 3), np.arange(frags.shape[0] * 3).reshape(-1, 3)
    src = np.append(np.asarray(tree.source), -1)
    out = []
    for tol in (delta, -delta):
        _, prim, _, _ = brute_force(verts, faces, rays.origins, rays.directions, edge_tolerance=tol)
        out.append(src[prim])
    return (out[0] == out[1]).reshape(camera.height, camera.width)


@pytest.mark.parametrize("eye", [(0.4, 0.6, 3.0), (-2.5, -0.5, -1.5), (0.1, 0.05, 0.2)])
def test_painter_image_equals_closest_hit(soup_tree, soup_bvh, eye):
    cam = jc.Camera.look_at(eye, (0.0, 0.0, 0.0), width=IMAGE, height=IMAGE, fov_deg=60.0)
    image = np.asarray(render_painter(soup_tree, cam))
    want = np.asarray(jc.closest_hit(soup_bvh, cam.rays()).prim).reshape(IMAGE, IMAGE)
    stable = stable_pixels(soup_tree, cam)
    assert stable.mean() > 0.8 and (want[stable] >= 0).mean() > 0.2
    np.testing.assert_array_equal(image[stable], want[stable])
    assert (image != want).mean() < 0.05


def test_painter_image_closed_mesh_with_culling():
    # two interpenetrating boxes: closed, outward facing, and splits happen
    tris = np.concatenate([cube_triangles(), cube_triangles((0.8, 0.45, 0.35), 0.7)])
    tree = jc.BSP.build(tris, splitter="sampled")
    assert tree.stats["splits"] > 0
    cam = jc.Camera.look_at((4.0, 2.5, 3.0), (0.3, 0.2, 0.1), width=IMAGE, height=IMAGE)
    culled = np.asarray(render_painter(tree, cam, cull_backfaces=True))
    full = np.asarray(render_painter(tree, cam))
    rays = cam.rays()  # closest hit by the float64 reference (no new compile)
    verts, faces = tris.reshape(-1, 3), np.arange(tris.shape[0] * 3).reshape(-1, 3)
    want = brute_force(verts, faces, rays.origins, rays.directions)[1].reshape(IMAGE, IMAGE)
    stable = stable_pixels(tree, cam)
    assert stable.mean() > 0.8
    np.testing.assert_array_equal(culled[stable], want[stable])
    np.testing.assert_array_equal(full[stable], want[stable])


# --- bad input -------------------------------------------------------------------------------
@pytest.mark.parametrize("polygons, match", [
    (np.zeros((4, 3, 2)), "shape"),
    (np.zeros((4, 4, 3)), "shape"),
    (np.zeros((3, 3)), "shape"),
    (np.zeros((0, 3, 3)), "empty"),
    (np.array([[[0, 0, 0], [1, 0, 0], [0, np.nan, 0]]]), "finite"),
    (np.array([[[0, 0], [np.inf, 1]]]), "finite"),
    (np.array([[["a", "b"], ["c", "d"]]]), "numeric"),
    ([[[0, 0, 0], [1, 0]]], "polygons"),
])
def test_bad_polygons(polygons, match):
    with pytest.raises(ValueError, match="polygons") as err:
        jc.BSP.build(polygons)
    assert match in str(err.value)


@pytest.mark.parametrize("kwargs, name", [
    (dict(splitter="best"), "splitter"),
    (dict(tolerance=0.0), "tolerance"),
    (dict(tolerance=float("nan")), "tolerance"),
    (dict(candidates=0), "candidates"),
    (dict(split_weight=-1.0), "split_weight"),
    (dict(seed=1.5), "seed"),
])
def test_bad_build_options(kwargs, name):
    with pytest.raises(ValueError, match=name):
        jc.BSP.build(classic_segments(), **kwargs)


def test_bad_painter_and_render_arguments():
    tree2d = jc.BSP.build(classic_segments())
    with pytest.raises(ValueError, match="viewer"):
        jc.painter_order(tree2d, np.zeros(3))
    with pytest.raises(ValueError, match="viewer"):
        jc.painter_order(tree2d, np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="tree"):
        jc.painter_order("not a tree", np.zeros(2))
    with pytest.raises(ValueError, match="cull_backfaces"):
        jc.painter_order(tree2d, np.zeros(2), cull_backfaces="yes")
    cam = jc.Camera.look_at((0, 0, 3.0), (0, 0, 0), width=8, height=8)
    with pytest.raises(ValueError, match="tree"):
        render_painter(tree2d, cam)
    with pytest.raises(ValueError, match="camera"):
        render_painter(jc.BSP.build(cube_triangles()), "camera")
