"""The contract every accelerator fulfils, checked for every accelerator and every query.

Each accelerator of ``conftest.ACCELERATORS`` runs each query of :data:`QUERIES` on the
same small scenes and rays, against the one float64 reference (:mod:`jaxcast.testing`):

* answers: hit/miss, ``t``, the hit triangle and ``u, v`` (closest_hit), occlusion
  (any_hit), every crossing (all_hits, count_hits), inside/outside (contains), on rays
  whose float64 answer is clear (it survives growing and shrinking every triangle);
* batches of one ray equal the same ray in a batch; empty batches give empty results
  with the right shapes and dtypes;
* refit: hits after small vertex moves and finite-difference gradients through it;
* structure: a NumPy-only check of the build (no JAX compile), per accelerator type.

Adding a query is one entry in :data:`QUERIES`; adding an accelerator, one line in
``conftest.ACCELERATORS``. Every checker asserts that it compared something: some rays
hit and some missed, some points inside and some outside.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcast as jc
from conftest import ACCELERATORS, CONTRACT_CHUNK, two_spheres
from jaxcast.accel.base import Accelerator
from jaxcast.testing import brute_force, hit_distances, random_rays, triangle_box_overlap

# Every answer here is checked against float64 near its rounding limits: the whole
# contract runs again under XLA's default compile options (conftest, .ci/run).
pytestmark = pytest.mark.xla_numerics

N = 512  # rays per contract scene
N_POINTS = 128  # contains points (three rays of up to 32 crossings each: the costly query)
# Queries run on slices of CHUNK rays: a batch of one pads to the same bucket
# (jaxcast._shapes.batch_bucket), so each accelerator and query compiles one program for all checks.
CHUNK = CONTRACT_CHUNK
MAX_HITS = 8
REL_T = 1e-5
AMBIGUOUS = 1e-4  # barycentric margin within which float32 may decide either way


# --- scenes ------------------------------------------------------------------------------
class Scene:
    """A small mesh, its rays (half from outside, half from inside its box, half of
    them with finite ``[tmin, tmax]`` windows), points for ``contains`` and the float64
    reference answers."""

    def __init__(self, name, vertices, faces, seed, closed):
        self.name = name
        self.closed = closed
        self.mesh = jc.Mesh(np.asarray(vertices, np.float32), faces)
        v = np.asarray(self.mesh.vertices, np.float64)  # what jaxcast sees
        f = np.asarray(self.mesh.faces)
        self.v, self.f = v, f
        rng = np.random.default_rng(seed)
        lo, hi = self.mesh.bounds()
        o1, d1 = random_rays(rng, lo, hi, N // 2, target_spread=0.3)
        o2 = rng.uniform(lo, hi, size=(N // 2, 3)) * 0.8 + 0.1 * (lo + hi)
        d2 = rng.normal(size=(N // 2, 3))
        o = np.concatenate([o1, o2]).astype(np.float32)
        d = np.concatenate([d1, d2]).astype(np.float32)
        scale = float(np.linalg.norm(hi - lo))
        tmin = np.zeros(N)
        tmax = np.full(N, np.inf)
        window = rng.random(N) < 0.5
        tmin[window] = rng.uniform(0, 0.5, window.sum()) * scale / np.linalg.norm(d[window], axis=1)
        tmax[window] = tmin[window] + rng.uniform(0.2, 1.5, window.sum()) * scale / np.linalg.norm(
            d[window], axis=1)
        self.o, self.d = o, d
        self.tmin, self.tmax = tmin.astype(np.float32), tmax.astype(np.float32)
        args = (v, f, o, d, self.tmin.astype(np.float64), self.tmax.astype(np.float64))
        self.ref = brute_force(*args)
        self.dist = hit_distances(*args)
        grow = hit_distances(*args, edge_tolerance=AMBIGUOUS)
        shrink = hit_distances(*args, edge_tolerance=-AMBIGUOUS)
        # Clear rays: growing or shrinking triangles changes no triangle's answer, and no
        # two crossings are closer than 1e-4 of the scene (the crossings' dedup rule).
        same = np.isfinite(grow) == np.isfinite(shrink)
        srt = np.sort(self.dist, axis=1)
        with np.errstate(invalid="ignore"):
            gaps = np.diff(srt, axis=1) * np.linalg.norm(d, axis=1)[:, None]
        close = np.any(np.isfinite(srt[:, 1:]) & (gaps < 1e-4 * scale), axis=1)
        # A hit too near a window end may fall on either side in float32.
        with np.errstate(invalid="ignore"):
            near_end = np.any(np.isfinite(grow) & (
                (np.abs(grow - self.tmin[:, None]) < 1e-4 * grow) |
                (np.abs(grow - self.tmax[:, None]) < 1e-4 * grow)), axis=1)
        self.clear = same.all(axis=1) & ~close & ~near_end
        self.count = np.isfinite(self.dist).sum(axis=1)
        if closed:
            self.points, self.inside = _points_and_parity(v, f, rng, lo, hi)


def _points_and_parity(v, f, rng, lo, hi, n=N_POINTS):
    """Points in and around a closed mesh and float64 parity along three directions,
    kept where all three agree and no crossing is near an edge or the point."""
    pts = rng.uniform(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo), size=(2 * n, 3))
    votes, sure = [], np.ones(len(pts), bool)
    for _ in range(3):
        w = rng.normal(size=3)
        dirs = np.broadcast_to(w / np.linalg.norm(w), pts.shape)
        t = hit_distances(v, f, pts, dirs)
        grow = hit_distances(v, f, pts, dirs, edge_tolerance=AMBIGUOUS)
        shrink = hit_distances(v, f, pts, dirs, edge_tolerance=-AMBIGUOUS)
        sure &= np.all(np.isfinite(grow) == np.isfinite(shrink), axis=1)
        sure &= ~np.any(np.isfinite(t) & (t < 1e-3 * np.linalg.norm(hi - lo)), axis=1)
        votes.append(np.isfinite(t).sum(axis=1) % 2 == 1)
    votes = np.array(votes)
    sure &= (votes == votes[0]).all(axis=0)
    pts = pts[sure][:n]
    assert len(pts) == n
    return pts.astype(np.float32), votes[0][sure][:n]


# One scene for every accelerator and query (compiles are per scene and query).
SCENES = {
    "two-spheres": lambda: Scene("two-spheres", *two_spheres(), seed=11, closed=True),
}
SCENE = "two-spheres"
_BUILT: dict = {}


def _scene(name) -> Scene:
    if name not in _BUILT:
        _BUILT[name] = SCENES[name]()
    return _BUILT[name]


def _accel(accel_name, scene_name):
    key = (accel_name, scene_name)
    if key not in _BUILT:
        _BUILT[key] = dict(ACCELERATORS)[accel_name](_scene(scene_name).mesh)
    return _BUILT[key]


# --- queries: each checks one batch against the reference ------------------------------
def _assert_some_hit_some_missed(hit):
    hit = np.asarray(hit)
    assert hit.any() and not hit.all(), f"{hit.sum()} of {hit.size} rays hit: nothing compared"


def _chunked(call, sel, n=N):
    """``call(rows)`` on slices of :data:`CHUNK` of the rows ``sel`` of ``n``, concatenated."""
    rows = np.arange(n)[sel]
    parts = [call(rows[i:i + CHUNK]) for i in range(0, rows.size, CHUNK)]
    return jax.tree_util.tree_map(lambda *x: np.concatenate([np.asarray(a) for a in x]), *parts)


def check_closest_hit(accel, scene, sel):
    hits = _chunked(lambda rows: jc.closest_hit(accel, _rays(scene, rows)), sel)
    t_ref, p_ref, u_ref, v_ref = (x[sel] for x in scene.ref)
    clear = scene.clear[sel]
    assert clear.mean() > 0.85, clear.mean()
    t, prim = np.asarray(hits.t), np.asarray(hits.prim)
    _assert_some_hit_some_missed(p_ref[clear] >= 0)
    np.testing.assert_array_equal(prim[clear] >= 0, p_ref[clear] >= 0, err_msg="hit/miss")
    both = clear & (p_ref >= 0)
    np.testing.assert_allclose(t[both], t_ref[both], rtol=REL_T, err_msg="t")
    np.testing.assert_array_equal(prim[both], p_ref[both], err_msg="prim")
    np.testing.assert_allclose(np.asarray(hits.u)[both], u_ref[both], atol=1e-4, err_msg="u")
    np.testing.assert_allclose(np.asarray(hits.v)[both], v_ref[both], atol=1e-4, err_msg="v")
    miss = prim < 0
    assert np.all(np.isinf(t[miss])) and np.all(np.asarray(hits.u)[miss] == 0)
    return hits


def check_any_hit(accel, scene, sel):
    got = _chunked(lambda rows: jc.any_hit(accel, _rays(scene, rows)), sel)
    want = scene.ref[1][sel] >= 0
    clear = scene.clear[sel]
    _assert_some_hit_some_missed(want[clear])
    np.testing.assert_array_equal(got[clear], want[clear])
    return got


def check_all_hits(accel, scene, sel):
    hits = _chunked(lambda rows: jc.all_hits(accel, _rays(scene, rows), max_hits=MAX_HITS), sel)
    t = np.asarray(hits.t)
    assert t.shape == (int(np.size(np.arange(N)[sel])), MAX_HITS)
    clear = scene.clear[sel]
    dist = scene.dist[sel]
    count = scene.count[sel]
    _assert_some_hit_some_missed(count[clear] > 0)
    assert (count[clear] > 1).any(), "no ray crosses twice: nothing compared"
    got = np.asarray(hits.hit).sum(axis=1)
    np.testing.assert_array_equal(got[clear], np.minimum(count[clear], MAX_HITS))
    ref = np.sort(dist, axis=1)[:, :MAX_HITS]
    for i in np.flatnonzero(clear):
        k = min(MAX_HITS, count[i])
        np.testing.assert_allclose(t[i, :k], ref[i, :k], rtol=REL_T)
        assert np.all(np.isinf(t[i, k:])) and np.all(np.asarray(hits.prim)[i, k:] == -1)
        # the triangles: the reference's, in distance order
        np.testing.assert_array_equal(np.asarray(hits.prim)[i, :k], np.argsort(dist[i])[:k])
    np.testing.assert_array_equal(np.sort(t, axis=1), t)
    return hits


def check_count_hits(accel, scene, sel):
    got = _chunked(lambda rows: jc.count_hits(accel, _rays(scene, rows), max_hits=MAX_HITS), sel)
    assert got.dtype == np.int32
    clear = scene.clear[sel]
    count = scene.count[sel]
    assert (count[clear] > 1).any() and (count[clear] == 0).any()
    np.testing.assert_array_equal(got[clear], np.minimum(count[clear], MAX_HITS))
    return got


def check_contains(accel, scene, sel):
    if not scene.closed:
        return None  # inside is defined for closed meshes only
    got = _chunked(lambda rows: jc.contains(accel, scene.points[rows]), sel, N_POINTS)
    want = scene.inside[sel]
    _assert_some_hit_some_missed(want)
    np.testing.assert_array_equal(got, want)
    return got


QUERIES = {
    "closest_hit": check_closest_hit,
    "any_hit": check_any_hit,
    "all_hits": check_all_hits,
    "count_hits": check_count_hits,
    "contains": check_contains,
}

# What each query returns for an empty batch: callable -> (shape, dtype) per field.
EMPTY = {
    "closest_hit": (lambda a, r, p: jc.closest_hit(a, r),
                    dict(t=((0,), "float32"), prim=((0,), "int32"), u=((0,), "float32"),
                         v=((0,), "float32"), geom=((0,), "int32"), row=((0,), "int32"))),
    "any_hit": (lambda a, r, p: dict(hit=jc.any_hit(a, r)), dict(hit=((0,), "bool"))),
    "all_hits": (lambda a, r, p: jc.all_hits(a, r, max_hits=3),
                 dict(t=((0, 3), "float32"), prim=((0, 3), "int32"), u=((0, 3), "float32"),
                      v=((0, 3), "float32"), geom=((0, 3), "int32"), row=((0, 3), "int32"))),
    "count_hits": (lambda a, r, p: dict(count=jc.count_hits(a, r)), dict(count=((0,), "int32"))),
    "contains": (lambda a, r, p: dict(inside=jc.contains(a, p)), dict(inside=((0,), "bool"))),
}


def _rays(scene, sel):
    return jc.Rays(scene.o[sel], scene.d[sel], tmin=scene.tmin[sel], tmax=scene.tmax[sel])


ACCEL_NAMES = [name for name, _ in ACCELERATORS]


def test_every_query_has_an_empty_batch_contract():
    assert set(EMPTY) == set(QUERIES)


# --- agreement with the float64 reference ------------------------------------------------
@pytest.mark.parametrize("scene_name", list(SCENES))
@pytest.mark.parametrize("query", list(QUERIES))
@pytest.mark.parametrize("accel_name", ACCEL_NAMES)
def test_query_agrees_with_float64_reference(accel_name, query, scene_name):
    scene = _scene(scene_name)
    QUERIES[query](_accel(accel_name, scene_name), scene, slice(None))


@pytest.mark.parametrize("query", list(QUERIES))
@pytest.mark.parametrize("accel_name", ACCEL_NAMES)
def test_one_ray_batch_equals_the_same_ray_in_a_batch(accel_name, query):
    """Padding, lane refill and a batch of one must not change an answer: a hit and a
    miss, each alone, give what they give in a full batch (checked against the
    reference: the scene's first chunks, up to the picked rays)."""
    scene = _scene(SCENE)
    accel = _accel(accel_name, SCENE)
    clear = scene.clear if query != "contains" else np.ones(N_POINTS, bool)
    if query == "contains":
        picks = [int(np.flatnonzero(scene.inside)[0]), int(np.flatnonzero(~scene.inside)[0])]
    else:
        picks = [int(np.flatnonzero(clear & (scene.ref[1] >= 0))[0]),
                 int(np.flatnonzero(clear & (scene.ref[1] < 0))[0])]
    full = QUERIES[query](accel, scene, slice(0, -(-(max(picks) + 1) // CHUNK) * CHUNK))
    for i in picks:
        sel = slice(i, i + 1)
        if query == "contains":
            alone = np.asarray(jc.contains(accel, scene.points[sel]))
            np.testing.assert_array_equal(alone, np.asarray(full)[sel])
            continue
        alone = {"closest_hit": lambda: jc.closest_hit(accel, _rays(scene, sel)),
                 "any_hit": lambda: jc.any_hit(accel, _rays(scene, sel)),
                 "all_hits": lambda: jc.all_hits(accel, _rays(scene, sel), max_hits=MAX_HITS),
                 "count_hits": lambda: jc.count_hits(accel, _rays(scene, sel), max_hits=MAX_HITS),
                 }[query]()
        for a, b in zip(jax.tree_util.tree_leaves(alone), jax.tree_util.tree_leaves(full)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[sel])


@pytest.mark.parametrize("query", list(EMPTY))
@pytest.mark.parametrize("accel_name", ACCEL_NAMES)
def test_empty_batch_gives_empty_results(accel_name, query):
    accel = _accel(accel_name, SCENE)
    rays = jc.Rays(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32))
    run, want = EMPTY[query]
    out = run(accel, rays, np.zeros((0, 3), np.float32))
    fields = out._asdict() if hasattr(out, "_asdict") else out
    assert set(fields) == set(want)
    for name, (shape, dtype) in want.items():
        assert fields[name].shape == shape and fields[name].dtype == np.dtype(dtype), \
            (name, fields[name].shape, fields[name].dtype)


# --- refit: hits and gradients ----------------------------------------------------------------
def _refit_step(accel, scene):
    """How far vertices may move for this accelerator: within the listing margin for
    structures whose cell lists depend on positions, else a visible move."""
    margin = accel.stats.get("margin")
    size = float(np.linalg.norm(np.ptp(scene.v, axis=0)))
    return 0.4 * margin if margin is not None else 0.01 * size


@pytest.mark.parametrize("accel_name", ACCEL_NAMES)
def test_refit_follows_moved_vertices(accel_name):
    """Hits after refit equal the float64 reference on the moved mesh (clear rays);
    accelerators that cannot refit say so."""
    scene = _scene(SCENE)
    accel = _accel(accel_name, SCENE)
    if type(accel).refit is Accelerator.refit:
        with pytest.raises(NotImplementedError, match="build it again"):
            accel.refit(scene.v)
        return
    step = _refit_step(accel, scene)
    moved = (scene.v + np.random.default_rng(0).uniform(-1, 1, scene.v.shape) * step).astype(np.float32)
    refit = accel.refit(moved)
    hits = _chunked(lambda rows: jc.closest_hit(refit, _rays(scene, rows)), slice(None))
    t_ref, p_ref, _, _ = brute_force(moved.astype(np.float64), scene.f, scene.o, scene.d,
                                     scene.tmin, scene.tmax)
    grow = brute_force(moved.astype(np.float64), scene.f, scene.o, scene.d, scene.tmin, scene.tmax,
                       edge_tolerance=AMBIGUOUS)
    shrink = brute_force(moved.astype(np.float64), scene.f, scene.o, scene.d, scene.tmin,
                         scene.tmax, edge_tolerance=-AMBIGUOUS)
    clear = scene.clear & (grow[1] == shrink[1]) & (grow[1] == p_ref)
    assert clear.mean() > 0.8
    _assert_some_hit_some_missed(p_ref[clear] >= 0)
    np.testing.assert_array_equal(np.asarray(hits.prim)[clear], p_ref[clear])
    both = clear & (p_ref >= 0)
    np.testing.assert_allclose(np.asarray(hits.t)[both], t_ref[both], rtol=REL_T)
    # and the answers moved: t differs from the unmoved mesh's somewhere
    assert np.any(np.asarray(hits.t)[both] != scene.ref[0][both].astype(np.float32))


@pytest.mark.parametrize("accel_name", ACCEL_NAMES)
def test_gradients_through_refit_match_finite_differences(accel_name):
    """d(sum of w * (t, u, v)) / d(vertices) along a random direction, float64, against
    central differences, with the step inside the refit tolerance."""
    scene = _scene(SCENE)
    with jax.enable_x64(True):
        mesh = jc.Mesh(scene.v, scene.f)
        accel = dict(ACCELERATORS)[accel_name](mesh)
        if type(accel).refit is Accelerator.refit:
            with pytest.raises(NotImplementedError):
                accel.refit(scene.v)
            return
        sure = scene.clear & (scene.ref[1] >= 0) & (scene.tmax == np.inf)
        idx = np.flatnonzero(sure)[:32]
        assert idx.size == 32
        o, d = jnp.asarray(scene.o[idx], jnp.float64), jnp.asarray(scene.d[idx], jnp.float64)
        w = jnp.asarray(np.random.default_rng(1).normal(size=(3, idx.size)))

        def loss(v):
            h = jc.closest_hit(accel.refit(v), jc.Rays(o, d) if not isinstance(v, jax.core.Tracer)
                               else jc.rays.unchecked_rays(o, d))
            return jnp.sum(w[0] * h.t + w[1] * h.u + w[2] * h.v)

        loss = jax.jit(loss)  # one compile for the differences, one for the gradient
        v0 = jnp.asarray(scene.v)
        direction = jnp.asarray(np.random.default_rng(2).normal(size=scene.v.shape))
        grad = jax.jit(jax.grad(loss))(v0)
        h = min(1e-6, 0.1 * _refit_step(accel, scene))
        fd = (loss(v0 + h * direction) - loss(v0 - h * direction)) / (2 * h)
        analytic = float(jnp.sum(grad * direction))
        assert abs(float(fd)) > 1e-3
        np.testing.assert_allclose(analytic, float(fd), rtol=1e-5)


# --- structure: NumPy only, no compile ------------------------------------------------------
def check_bvh_structure(bvh, v, f):
    """Rows are the mesh's faces (a permutation), each leaf's rows contiguous, each row
    in exactly one leaf, and every child box contains the triangles below it."""
    from jaxcast.accel.bvh import MAX_LEAF_SIZE

    prim = np.asarray(bvh.triangles.prim)
    np.testing.assert_array_equal(np.sort(prim), np.arange(len(f)))  # each face in one row
    coords = np.asarray(bvh.triangles.coords, np.float64).reshape(-1, 3, 3)
    np.testing.assert_array_equal(coords, v[f[prim]].astype(np.float32))
    children = np.asarray(bvh.node_children)
    bounds = np.asarray(bvh.node_bounds, np.float64).reshape(-1, 2, 2, 3)  # node, child, lo/hi
    leaf_rows = np.asarray(bvh.leaf_rows)
    tlo, thi = coords.min(axis=1), coords.max(axis=1)
    leaves, reached = [], []

    def below(node):  # rows under an internal node; checks its two child boxes
        reached.append(node)
        out = []
        for slot in range(2):
            code = int(children[node, slot])
            if code >= 0:
                rows = below(code)
            else:
                rows = leaf_rows[node, slot]
                rows = rows[rows >= 0]
                start, last = divmod(-1 - code, MAX_LEAF_SIZE)
                np.testing.assert_array_equal(rows, np.arange(start, start + last + 1))
                assert 1 <= rows.size <= bvh.leaf_size
                leaves.append(rows)
            lo, hi = bounds[node, slot]
            assert np.all(tlo[rows] >= lo) and np.all(thi[rows] <= hi), (node, slot)
            out.append(rows)
        return np.concatenate(out)

    below(0)
    np.testing.assert_array_equal(np.sort(reached), np.arange(children.shape[0]))  # a tree
    np.testing.assert_array_equal(np.sort(np.concatenate(leaves)), np.arange(len(prim)))


def _listed_vs_overlap(cell_lo, cell_hi, cells_of_tri, tris, margin, overlap="triangle"):
    """Every (cell, triangle) pair that overlaps (independent float64 test) is listed.
    ``overlap="triangle"``: every listed pair overlaps the cell grown by four margins
    (the build grows cells by one; its separating-axis test and this linear program
    disagree by up to about two on triangles that just touch a grown cell).
    ``overlap="box"``: a pair is listed when the triangle's bounding box meets the cell
    grown by one margin: every pair whose bounding box meets the cell is listed, every
    listed one meets it grown by two margins, and some listed triangles do not touch
    their cell (else the box test was not used)."""
    k, m = cell_lo.shape[0], tris.shape[0]
    tlo, thi = tris.min(axis=1), tris.max(axis=1)
    pairs = []
    for s in range(0, k, 512):  # candidate pairs: boxes within four margins
        near = np.all((tlo[None] <= cell_hi[s:s + 512, None] + 4 * margin) &
                      (thi[None] >= cell_lo[s:s + 512, None] - 4 * margin), axis=2)
        c, t = np.nonzero(near)
        pairs.append((c + s, t))
    ci = np.concatenate([p[0] for p in pairs])
    ti = np.concatenate([p[1] for p in pairs])
    overlaps = triangle_box_overlap(tris[ti], cell_lo[ci], cell_hi[ci])
    key = ci * m + ti
    listed_keys = np.array([c * m + t for c, ts in enumerate(cells_of_tri) for t in ts], np.int64)
    listed = np.isin(key, listed_keys)
    missing = overlaps & ~listed
    assert not missing.any(), f"{missing.sum()} (cell, triangle) overlaps not listed"
    assert overlaps.sum() >= m, "some triangle is in no cell"
    if overlap == "triangle":
        overlaps_grown = triangle_box_overlap(tris[ti], cell_lo[ci], cell_hi[ci], tol=4 * margin)
        assert np.isin(listed_keys, key[overlaps_grown]).all(), "a cell lists a triangle it does not touch"
    else:
        def boxes_meet(grow):
            return np.all((tlo[ti] <= cell_hi[ci] + grow) & (thi[ti] >= cell_lo[ci] - grow), axis=1)

        missing = boxes_meet(0.0) & ~listed
        assert not missing.any(), f"{missing.sum()} (cell, triangle box) overlaps not listed"
        assert np.isin(listed_keys, key[boxes_meet(2 * margin)]).all(), \
            "a cell lists a triangle whose bounding box does not reach it"
        assert (listed & ~overlaps).any(), "box overlap listed only triangles that touch their cells"
    return int(overlaps.sum())


def check_grid_structure(grid, v, f, overlap="triangle"):
    tris = v[f]
    offsets = np.asarray(grid.cell_offsets)
    listed = np.asarray(grid.cell_tris)
    nx, ny, nz = grid.resolution
    c = np.arange(nx * ny * nz)
    ijk = np.stack([c % nx, (c // nx) % ny, c // (nx * ny)], axis=1)
    lower = np.asarray(grid.lower, np.float64)
    size = np.asarray(grid.cell_size, np.float64)
    upper = np.asarray(grid.upper, np.float64)
    assert np.all(tris.min(axis=(0, 1)) >= lower) and np.all(tris.max(axis=(0, 1)) <= upper)
    np.testing.assert_allclose(lower + size * np.array(grid.resolution), upper, rtol=1e-6)
    cells = [listed[offsets[i]:offsets[i + 1]] for i in c]
    _listed_vs_overlap(lower + ijk * size, lower + (ijk + 1) * size, cells, tris, float(grid.margin),
                       overlap)


def check_octree_structure(octree, v, f):
    from jaxcast.accel.stack import NO_NODE

    tris = v[f]
    cube = np.asarray(octree.node_cube, np.float64)
    children = np.asarray(octree.node_children)
    offsets = np.asarray(octree.leaf_offsets)
    listed = np.asarray(octree.leaf_tris)
    margin = float(octree.margin)
    n_leaves = offsets.size - 1
    leaf_lo = np.full((n_leaves, 3), np.nan)
    leaf_size = np.full(n_leaves, np.nan)
    absent_lo, absent_size = np.zeros((0, 3)), np.zeros(0)
    octants = np.array([[(j >> a) & 1 for a in range(3)] for j in range(8)])
    if int(octree.root_code) < 0:  # the root is the only leaf
        assert n_leaves == 1
        root = np.asarray(octree.root_box, np.float64)
        leaf_lo[0], leaf_size[0] = root[:3] + margin, (root[3:] - root[:3] - 2 * margin).max()
    else:
        half = np.broadcast_to(cube[:, None, 3] / 2, children.shape)  # (I, 8)
        lo = cube[:, None, :3] + octants[None] * half[..., None]  # (I, 8, 3) octant corners
        absent, leaf = children == NO_NODE, children < 0
        inner = ~absent & ~leaf
        absent_lo, absent_size = lo[absent], half[absent]
        leaf_lo[-1 - children[leaf]], leaf_size[-1 - children[leaf]] = lo[leaf], half[leaf]
        np.testing.assert_allclose(cube[children[inner]],
                                   np.concatenate([lo[inner], half[inner][:, None]], axis=1),
                                   rtol=1e-6)
    assert not np.isnan(leaf_size).any(), "a leaf is not reachable"
    cells = [listed[offsets[i]:offsets[i + 1]] for i in range(n_leaves)]
    all_lo = np.concatenate([leaf_lo, absent_lo])
    all_size = np.concatenate([leaf_size, absent_size])
    cells += [np.zeros(0, int)] * len(absent_size)  # absent octants list nothing
    _listed_vs_overlap(all_lo, all_lo + all_size[:, None], cells, tris, margin)
    # the root cube holds the mesh
    root = np.asarray(octree.root_box, np.float64)
    assert np.all(tris.min(axis=(0, 1)) >= root[:3]) and np.all(tris.max(axis=(0, 1)) <= root[3:])


def check_brute_structure(brute, v, f):
    prim = np.asarray(brute.triangles.prim)
    np.testing.assert_array_equal(np.sort(prim), np.arange(len(f)))
    coords = np.asarray(brute.triangles.coords).reshape(-1, 3, 3)
    np.testing.assert_array_equal(coords, v[f[prim]].astype(coords.dtype))


def check_bsp_structure(tree, v, f):
    """Fragments cover their sources: same plane, inside the source, the source's area."""
    tris = v[f]
    frags = np.asarray(tree.fragments, np.float64)
    src = np.asarray(tree.source)
    assert sorted(set(src.tolist())) == list(range(len(f)))
    area = lambda t: 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)  # noqa: E731
    a_in = area(tris)
    np.testing.assert_allclose(np.bincount(src, weights=area(frags), minlength=len(f)), a_in,
                               rtol=1e-5, atol=1e-6 * a_in.max())
    t = tris[src]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    assert np.abs(np.einsum("mkd,md->mk", frags - t[:, :1], n)).max() < 1e-5
    # fragment vertices lie inside their source (barycentrics >= 0)
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    p = frags - t[:, :1]
    d11, d12, d22 = (e1 * e1).sum(-1), (e1 * e2).sum(-1), (e2 * e2).sum(-1)
    p1, p2 = np.einsum("mkd,md->mk", p, e1), np.einsum("mkd,md->mk", p, e2)
    den = (d11 * d22 - d12 ** 2)[:, None]
    b1 = (d22[:, None] * p1 - d12[:, None] * p2) / den
    b2 = (d11[:, None] * p2 - d12[:, None] * p1) / den
    assert np.all(np.stack([1 - b1 - b2, b1, b2]) >= -1e-5)


STRUCTURE = {
    jc.BVH: check_bvh_structure,
    jc.BruteForce: check_brute_structure,
    jc.Grid: check_grid_structure,
    jc.Octree: check_octree_structure,
    jc.BSP: check_bsp_structure,
}


@pytest.mark.parametrize("scene_name", list(SCENES))
@pytest.mark.parametrize("accel_name", ACCEL_NAMES)
def test_build_structure(accel_name, scene_name):
    scene = _scene(scene_name)
    accel = _accel(accel_name, scene_name)
    assert type(accel) in STRUCTURE, f"no structural check for {type(accel).__name__}: add one to STRUCTURE"
    STRUCTURE[type(accel)](accel, scene.v, scene.f)


# Boundary builds: structure only (NumPy), the hard parameter corners of each build.
BOUNDARY_BUILDS = {
    "grid-resolution-1": lambda m: jc.Grid.build(m, resolution=1),
    "grid-flat-40x17x5": lambda m: jc.Grid.build(m, resolution=(40, 17, 5)),
    "grid-box-overlap": lambda m: jc.Grid.build(m, resolution=7, overlap="box"),
    "octree-root-is-the-only-leaf": lambda m: jc.Octree.build(m, max_depth=0),
    "octree-deep-leaf-size-1": lambda m: jc.Octree.build(m, max_depth=5, leaf_size=1),
    "bvh-leaf-size-1": lambda m: jc.BVH.build(m, leaf_size=1),
    "bvh-leaf-size-16": lambda m: jc.BVH.build(m, leaf_size=16),
}


@pytest.mark.parametrize("build", list(BOUNDARY_BUILDS))
def test_boundary_build_structure(build):
    scene = _scene(SCENE)
    accel = BOUNDARY_BUILDS[build](scene.mesh)
    if build == "grid-box-overlap":
        # Box overlap lists by bounding boxes: checked against them.
        check_grid_structure(accel, scene.v, scene.f, overlap="box")
        return
    STRUCTURE[type(accel)](accel, scene.v, scene.f)


def test_unexpected_skips_fail_and_allowed_ones_pass():
    import conftest

    class Report:
        skipped = True
        outcome = "skipped"

        def __init__(self, reason):
            self.longrepr = ("file", 1, f"Skipped: {reason}")

    bad = Report("Grid cannot run closest_hit here")
    conftest._forbid_unexpected_skip(bad)
    assert bad.outcome == "failed" and "unexpected skip" in bad.longrepr
    ok = Report(conftest.ALLOWED_SKIPS[0] + " open3d")
    conftest._forbid_unexpected_skip(ok)
    assert ok.outcome == "skipped"
