"""Grid and octree against the float64 NumPy reference and BruteForce.

Meshes and ray batches are conftest's (fandisk, the soup, N_RAYS rays each) plus a few
hand-made scenes of N_SMALL rays, so compiled programs are reused. The contract suite
(``test_contract.py``) checks both structures' every query and their builds' cell
lists; this file holds their parameter corners and hard rays.
"""

from __future__ import annotations

import numpy as np
import pytest

import trimesh

import jaxcast as jc
from conftest import N_RAYS
from jaxcast.testing import brute_force, random_rays

N_SMALL = 64
REL = 1e-5


def _mesh(vertices, faces):
    return jc.Mesh(np.asarray(vertices, np.float32), np.asarray(faces))


def _check_against_reference(accel, mesh, origins, directions, tmin=0.0, tmax=np.inf,
                             expect_misses=True):
    """Closest and any hit of ``accel`` agree with the float64 brute force; some rays
    hit and (unless ``expect_misses`` is False) some miss."""
    o = np.asarray(origins, np.float32)
    d = np.asarray(directions, np.float32)
    rays = jc.Rays(o, d, tmin=tmin, tmax=tmax)
    ref_t, ref_p, _, _ = brute_force(np.asarray(mesh.vertices), np.asarray(mesh.faces), o, d, tmin, tmax)
    hits = jc.closest_hit(accel, rays)
    t = np.asarray(hits.t)
    ref_hit = np.isfinite(ref_t)
    assert ref_hit.any(), "no ray hits: nothing compared"
    assert not expect_misses or not ref_hit.all(), "every ray hits: misses not compared"
    assert np.array_equal(np.asarray(hits.hit), ref_hit), "hit/miss differs from the reference"
    np.testing.assert_allclose(t[ref_hit], ref_t[ref_hit], rtol=REL, atol=0)
    assert np.array_equal(np.asarray(jc.any_hit(accel, rays)), ref_hit), "any_hit differs"
    return hits


@pytest.fixture(scope="module")
def small():
    """A small closed mesh for the builds whose traversal is slow on big meshes (one
    cell, one leaf) and for the deepest trees."""
    tm = trimesh.creation.icosphere(subdivisions=2)
    mesh = jc.Mesh(np.asarray(tm.vertices, np.float32), tm.faces)
    return mesh, random_rays(np.random.default_rng(9), *mesh.bounds(), N_RAYS)


# --- agreement ---------------------------------------------------------------------------
@pytest.mark.parametrize("resolution", [None, pytest.param(9, marks=pytest.mark.slow)])
def test_grid_fandisk(fandisk, fandisk_rays, resolution):
    grid = jc.Grid.build(fandisk, resolution=resolution)
    _check_against_reference(grid, fandisk, *fandisk_rays)


@pytest.mark.parametrize("max_depth,leaf_size", [(None, 8), pytest.param(3, 4, marks=pytest.mark.slow)])
def test_octree_fandisk(fandisk, fandisk_rays, max_depth, leaf_size):
    octree = jc.Octree.build(fandisk, max_depth=max_depth, leaf_size=leaf_size)
    _check_against_reference(octree, fandisk, *fandisk_rays)


@pytest.mark.parametrize("build", [
    lambda m: jc.Grid.build(m, resolution=1),
    lambda m: jc.Grid.build(m, resolution=(40, 17, 5)),
    lambda m: jc.Octree.build(m, max_depth=0, leaf_size=8),
    lambda m: jc.Octree.build(m, max_depth=10, leaf_size=1),
], ids=["grid-one-cell", "grid-40x17x5", "octree-root-is-the-only-leaf", "octree-depth-10-leaf-size-1"])
def test_boundary_builds_keep_every_hit(small, build):
    """One cell holding everything, a flat non-cubic grid, a root that is its only leaf,
    a deep tree of single-triangle leaves: traversal's corner cases, on a small mesh."""
    mesh, rays = small
    accel = build(mesh)
    if isinstance(accel, jc.Octree):
        assert (accel.stats["depth"] == 0) == (accel.stats["max_depth"] == 0)
    _check_against_reference(accel, mesh, *rays)


@pytest.mark.parametrize("build", [
    lambda m: jc.Grid.build(m, resolution=16),
    lambda m: jc.Grid.build(m, resolution=64, overlap="box"),
    lambda m: jc.Octree.build(m, max_depth=6, leaf_size=2),
    lambda m: jc.Octree.build(m, max_depth=4, overlap="box"),
], ids=["grid16", "grid64-box", "octree6", "octree4-box"])
def test_soup(soup, soup_rays, build):
    accel = build(soup)
    hits = _check_against_reference(accel, soup, *soup_rays)
    ref = jc.closest_hit(jc.BruteForce.build(soup), jc.Rays(*(np.asarray(x, np.float32) for x in soup_rays)))
    np.testing.assert_allclose(np.asarray(hits.t), np.asarray(ref.t), rtol=REL)


def test_tmin_tmax_and_inside_starts(soup):
    """Rays starting inside the grid (origins in the soup), with tmin > 0 and finite tmax."""
    rng = np.random.default_rng(4)
    o = rng.uniform(-0.8, 0.8, size=(N_RAYS, 3))
    d = rng.normal(size=(N_RAYS, 3))
    tmin = rng.uniform(0, 0.3, N_RAYS)
    tmax = tmin + rng.uniform(0.1, 2.0, N_RAYS)
    for accel in (jc.Grid.build(soup, resolution=12), jc.Octree.build(soup, max_depth=5)):
        _check_against_reference(accel, soup, o, d, tmin=tmin, tmax=tmax)


# --- the voxel-membership trap ---------------------------------------------------------------
def _trap_scene(resolution):
    """The ray runs along +x through the row of cells ``(i, j, j)`` at height ``c``, the
    centre of cell ``j``. A slanted triangle A reaches into cell 0 of that row (so it is
    listed and met there first) but the ray hits it at ``x = 1.9 w``, inside cell 1; a
    small triangle B, entirely in cell 1, is hit nearer, at ``x = 1.5 w``. A grid that
    ended its search at A's hit while visiting cell 0 would report A."""
    n = resolution
    w = 1.0 / n  # cell width; two point-like triangles at the corners fix the box to [0, 1]^3
    c = (n // 2 + 0.5) * w
    a = [[2.85 * w, c - 0.4 * w, c - 0.4 * w], [2.85 * w, c + 0.4 * w, c - 0.4 * w],
         [0.95 * w, c, c + 0.4 * w]]
    b = [[1.5 * w, c - 0.2 * w, c - 0.2 * w], [1.5 * w, c + 0.2 * w, c - 0.2 * w],
         [1.5 * w, c, c + 0.2 * w]]
    c0 = [[0.0, 0.0, 0.0]] * 3
    c1 = [[1.0, 1.0, 1.0]] * 3
    tris = np.array([a, b, c0, c1], np.float64)
    return tris.reshape(-1, 3), np.arange(12).reshape(4, 3), c


@pytest.mark.parametrize("resolution", [3, 16, pytest.param(4, marks=pytest.mark.slow),
                                        pytest.param(7, marks=pytest.mark.slow)])
def test_voxel_membership_trap(resolution):
    v, f, c = _trap_scene(resolution)
    mesh = _mesh(v, f)
    grid = jc.Grid.build(mesh, resolution=resolution)
    assert grid.resolution == (resolution,) * 3
    j = resolution // 2
    assert (0, j, j) in _cells_of(grid, 0)
    assert {cell[0] for cell in _cells_of(grid, 1)} == {1}
    # Rays along +x in the trap's row, from outside the grid and from inside cell 0.
    o = np.zeros((N_SMALL, 3))
    o[:, 0] = np.linspace(-0.5, 0.9 / resolution, N_SMALL)
    o[:, 1:] = c
    d = np.tile([1.0, 0.0, 0.0], (N_SMALL, 1))
    hits = _check_against_reference(grid, mesh, o, d, expect_misses=False)
    assert np.all(np.asarray(hits.prim) == 1)
    octree = jc.Octree.build(mesh, max_depth=int(np.ceil(np.log2(resolution))), leaf_size=1)
    hits = _check_against_reference(octree, mesh, o, d, expect_misses=False)
    assert np.all(np.asarray(hits.prim) == 1)


def _cells_of(grid, tri):
    offsets = np.asarray(grid.cell_offsets)
    tris = np.asarray(grid.cell_tris)
    cell = np.repeat(np.arange(offsets.size - 1), np.diff(offsets))[tris == tri]
    nx, ny, _ = grid.resolution
    return [(c % nx, (c // nx) % ny, c // (nx * ny)) for c in cell]


# --- hard rays -----------------------------------------------------------------------------
def _axis_rays(mesh, resolution):
    """Axis-aligned rays with +-0 components: through cell corners and along grid planes
    (origins on planes x = lower + k * cell), plus rays that miss the box."""
    lo, hi = mesh.bounds()
    rng = np.random.default_rng(5)
    o, d = [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            k = N_SMALL // 8
            pts = lo + rng.uniform(0, 1, size=(k, 3)) * (hi - lo)
            # Snap the two other coordinates to grid planes for half of the rays.
            others = [a for a in range(3) if a != axis]
            cell = (hi - lo) / resolution
            snapped = lo + np.round((pts - lo) / cell) * cell
            pts[: k // 2, others] = snapped[: k // 2, others]
            pts[:, axis] = (lo[axis] - 1.0) if sign > 0 else (hi[axis] + 1.0)
            dirs = np.zeros((k, 3))
            dirs[:, axis] = sign
            dirs[: k // 2, others] = -0.0  # negative zeros: inv = -inf
            o.append(pts)
            d.append(dirs)
    o, d = np.concatenate(o), np.concatenate(d)
    # Rays that miss the box entirely, and rays pointing away from it.
    miss_o = np.tile(hi + 1.0, (N_SMALL - len(o), 1))
    miss_d = np.tile([1.0, 0.0, 0.0], (N_SMALL - len(o), 1))
    miss_d[::2] = [0.3, 0.2, 1.0]
    return np.concatenate([o, miss_o]), np.concatenate([d, miss_d])


@pytest.mark.xla_numerics
@pytest.mark.parametrize("resolution", [pytest.param(4, marks=pytest.mark.slow), 16])
def test_axis_aligned_and_grid_plane_rays(fandisk, resolution):
    grid = jc.Grid.build(fandisk, resolution=(resolution,) * 3)
    octree = jc.Octree.build(fandisk, max_depth=int(np.log2(resolution)), leaf_size=1)
    o, d = _axis_rays(fandisk, resolution)
    assert np.any(np.signbit(d) & (d == 0))
    for accel in (grid, octree):
        _check_against_reference(accel, fandisk, o, d)


@pytest.mark.xla_numerics
def test_rays_in_a_shared_plane():
    """A flat mesh lying exactly in a grid plane (z = 0.5 of a unit box): rays inside
    that plane (zero z component) and rays crossing it."""
    v = np.array([[0, 0, 0.5], [1, 0, 0.5], [1, 1, 0.5], [0, 1, 0.5], [0, 0, 0], [1, 1, 1]], float)
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 4, 4], [5, 5, 5]])
    mesh = _mesh(v, f)
    rng = np.random.default_rng(6)
    o = rng.uniform(0.05, 0.95, size=(N_SMALL, 3))
    o[:, 2] = np.where(np.arange(N_SMALL) % 2 == 0, 1.5, -0.5)
    d = np.tile([0.0, 0.0, -1.0], (N_SMALL, 1))
    d[1::2, 2] = 1.0
    d[::4, :2] = -0.0
    for accel in (jc.Grid.build(mesh, resolution=(4, 4, 2)), jc.Octree.build(mesh, max_depth=1, leaf_size=1)):
        # every ray here meets the unit square (from above or below, in the plane or not)
        _check_against_reference(accel, mesh, o, d, expect_misses=False)


# --- API -------------------------------------------------------------------------------
def test_stats_refit_and_errors(soup):
    grid = jc.Grid.build(soup, resolution=8)
    octree = jc.Octree.build(soup, max_depth=3)
    for accel in (grid, octree):
        s = accel.stats
        assert s["build_seconds"] >= 0 and s["nbytes"] == accel.nbytes > 0
        assert s["references"] >= soup.num_faces
        same = accel.refit(soup.vertices + 0.1 * s["margin"])
        assert same.triangles.coords.shape == accel.triangles.coords.shape
        with pytest.raises(ValueError, match="rebuild"):
            accel.refit(np.asarray(soup.vertices) + 1.0)
        with pytest.raises(ValueError, match="vertices"):
            accel.refit(np.zeros((3, 3)))
    assert grid.stats["resolution"] == (8, 8, 8) or max(grid.stats["resolution"]) == 8
    for bad in (0, -1, 2000, (8, 8), (8, 0, 8), 2.5, "x"):
        with pytest.raises(ValueError, match="resolution"):
            jc.Grid.build(soup, resolution=bad)
    for bad in (-1, 1.5, 99):
        with pytest.raises(ValueError, match="max_depth"):
            jc.Octree.build(soup, max_depth=bad)
    for bad in (0, -3):
        with pytest.raises(ValueError, match="leaf_size"):
            jc.Octree.build(soup, leaf_size=bad)
    with pytest.raises(ValueError, match="overlap"):
        jc.Grid.build(soup, overlap="sphere")
    with pytest.raises(ValueError, match="mesh"):
        jc.Grid.build(np.zeros((3, 3)))


def test_default_parameters():
    assert jc.accel.grid.default_resolution(1000, np.array([2.0, 1.0, 0.0])) == (30, 15, 1)
    assert jc.accel.octree.default_max_depth(1000) == 6
