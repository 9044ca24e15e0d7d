"""jc.contains through its solid-cell table (jaxcast.query.solid_cells) against a float64
winding number, analytic solids, and the same query without the table."""

from __future__ import annotations

import importlib

import jax
import numpy as np
import pytest
import trimesh

import jaxcast as jc
from conftest import N_RAYS
from jaxcast.testing import closest_point, winding_number

solid_cells = importlib.import_module("jaxcast.query.solid_cells")
containment_module = importlib.import_module("jaxcast.query.containment")


@pytest.mark.slow
@pytest.mark.xla_numerics
def test_table_matches_winding_number_and_rays_on_a_cad_mesh(fandisk_tm, fandisk_bvh, monkeypatch):
    """Points in and around fandisk (closed, large flat faces) and points 1e-3 of the
    diagonal off its surface, where the table's surface cells send them to short
    segments: the table's answers are the float64 winding number's."""
    monkeypatch.setattr(solid_cells, "GRID_CELLS", (40, 40))  # a small table: cheap to build
    tm = fandisk_tm
    rng = np.random.default_rng(11)
    lo, hi = tm.bounds
    box = rng.uniform(lo - 0.15 * (hi - lo), hi + 0.15 * (hi - lo), (N_RAYS - 256, 3))
    s, face = trimesh.sample.sample_surface(tm, 256, seed=12)
    off = 1e-3 * np.linalg.norm(hi - lo) * rng.choice([-1.0, 1.0], (256, 1))
    points = np.concatenate([box, s + off * tm.face_normals[face]]).astype(np.float32)
    truth = winding_number(tm.vertices, tm.faces, points.astype(np.float64)) > 0.5
    got = jc.containment(fandisk_bvh, points, table=True)
    np.testing.assert_array_equal(np.asarray(got.inside), truth)
    assert not np.asarray(got.undecided).any()
    # The table is built once per accelerator and kernel, then reused.
    table = containment_module._solid_cells_of(fandisk_bvh, "watertight")
    jc.contains(fandisk_bvh, points[:8], table=True)
    assert containment_module._solid_cells_of(fandisk_bvh, "watertight") is table


def test_table_cavity_is_outside_and_far_points_are_free():
    """A box with a box-shaped cavity (inner shell reversed): points in the cavity are
    outside, points in the wall inside, points beyond the box outside; every point in
    a cell away from the walls is answered without a ray; the near-surface test keeps
    every point near a triangle."""
    outer = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    inner = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    inner.invert()
    tm = trimesh.util.concatenate([outer, inner])
    bvh = jc.BVH.build(jc.Mesh(tm.vertices.astype(np.float32), tm.faces))
    rng = np.random.default_rng(13)
    points = rng.uniform(-1.3, 1.3, (N_RAYS, 3)).astype(np.float32)
    far = np.abs(points).max(axis=1)
    keep = (np.abs(far - 1.0) > 1e-3) & (np.abs(far - 0.5) > 1e-3)
    points = points[keep]
    radius = np.abs(points).max(axis=1)
    truth = (radius < 1.0) & (radius > 0.5)
    np.testing.assert_array_equal(np.asarray(jc.contains(bvh, points, table=True)), truth)
    cells = containment_module._solid_cells_of(bvh, "watertight")
    assert cells.shadowed is None  # closed: no boundary edges, no shadows
    flat, in_grid = cells.cell_of(points)
    known = np.all(np.asarray(cells.counts)[flat] >= 0, axis=1)
    assert known[in_grid].mean() > 0.7  # most points need no ray at all
    _check_near_surface(tm, bvh, cells, rng)
    # Points on the walls and 1e-6 of the diagonal either side of them (within the
    # near-surface tolerance: the nearest feature's side decides; many of them, so it
    # runs before the segments): on the surface or inside the wall is inside.
    wall = rng.choice([0.5, 1.0], 300)[:, None]
    on = rng.uniform(-0.45, 0.45, (300, 3)) * 2 * wall
    axis = rng.integers(0, 3, 300)
    on[np.arange(300), axis] = wall[:, 0] * rng.choice([-1.0, 1.0], 300)
    step = 1e-6 * np.sqrt(12.0) * np.sign(on[np.arange(300), axis])
    points = np.concatenate([on + k * step[:, None] * np.eye(3)[axis] for k in (-1, 0, 1)]).astype(np.float32)
    radius = np.abs(points.astype(np.float64)).max(axis=1)
    truth = (radius <= 1.0) & (radius >= 0.5)
    assert 0 < truth.mean() < 1
    np.testing.assert_array_equal(np.asarray(jc.contains(bvh, points, table=True)), truth)


def test_table_segments_and_full_rays_dealt_over_threads_answer_as_the_rays(monkeypatch):
    """An icosphere with a hole (boundary edges: shadows, so some points need full
    rays besides their short segments), two threads: both kinds of rows are dealt to
    both threads' parts, in one program each, and every answer is the one the three
    full rays give without the table."""
    tm = trimesh.creation.icosphere(subdivisions=3)
    tm = trimesh.Trimesh(tm.vertices, tm.faces[tm.triangles_center[:, 2] < 0.8], process=False)
    bvh = jc.BVH.build(jc.Mesh(tm.vertices.astype(np.float32), tm.faces))
    points = np.random.default_rng(17).uniform(-1.3, 1.3, (N_RAYS, 3)).astype(np.float32)
    monkeypatch.setenv("JAXCAST_NUM_THREADS", "2")
    monkeypatch.setattr(containment_module, "MIN_SEGMENT_ROWS", 16)
    dealt = []
    deal = containment_module._dealt

    def spy(program, batch, long_from, min_rows):
        calls, rows = deal(program, batch, long_from, min_rows)
        if long_from < jax.tree_util.tree_leaves(batch)[0].shape[0]:  # the segments (no other stage has long rows)
            dealt.append((long_from, rows))
        return calls, rows

    monkeypatch.setattr(containment_module, "_dealt", spy)
    got = np.asarray(jc.contains(bvh, points, table=True))
    (long_from, rows), = dealt
    assert len(rows) == 2 and all((r < long_from).any() and (r >= long_from).any() for r in rows)
    np.testing.assert_array_equal(np.sort(np.concatenate(rows)), np.arange(sum(r.size for r in rows)))
    np.testing.assert_array_equal(got, np.asarray(jc.contains(bvh, points, table=False)))
    assert 0 < got.sum() < got.size


def _check_near_surface(tm, bvh, cells, rng):
    """The table's near-surface test (which points look for their nearest feature's
    side): every point within its reach of the surface (float64 closest points) is
    kept, and few points well beyond it are."""
    s, face = trimesh.sample.sample_surface(tm, 512, seed=3)
    unit = float(containment_module._tolerance(bvh, np.ones((1, 3), np.float32))[0][0])
    off = rng.choice(unit * np.array([0, 0.5, 1, 1.5, 1.9, 3, 8, 30, 1e3]), (512, 1))
    off *= rng.choice([-1.0, 1.0], (512, 1))
    points = np.concatenate([s + off * tm.face_normals[face], tm.vertices]).astype(np.float32)
    reach = 2 * np.asarray(containment_module._tolerance(bvh, points)[0])
    near = np.asarray(jax.jit(solid_cells.near_surface, static_argnames="shape")(
        points, reach, cells.surface_cells, cells.surface_start, cells.surface_rows, cells.triangles,
        cells.origin.astype(np.float32), np.float32(cells.size), shape=tuple(int(x) for x in cells.shape)))
    distance = closest_point(tm.vertices, tm.faces, points.astype(np.float64))[1]
    assert near[distance <= reach].all() and (distance <= reach).sum() > 100
    far = distance > 4 * reach
    assert far.sum() > 100 and near[far].mean() < 0.1


def test_table_argument_is_checked(fandisk_bvh):
    with pytest.raises(ValueError, match="table"):
        jc.contains(fandisk_bvh, np.zeros((2, 3)), table="yes")
