"""Eager batches split over threads (one slice per core) give the answers of one call,
for a ray query, a point query and containment (every query goes through the same split):
the same triangles, features and decisions exactly, and the same
distances and barycentrics to within rounding (XLA compiles programs of different batch
sizes into different instruction sequences, which may round differently in the last
bits)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import jaxcast as jc
from jaxcast.query import dispatch
from jaxcast.testing import random_rays

# Three slices of N_RAYS rows (the suite's shared batch size), the last one padded.
ROWS = 3000


def _queries(bvh, rays, points):
    # One query of each kind the split serves: rays with a tuple result, points (sorted
    # into Morton order and scattered back inside the program), and containment (rays
    # and a point query in one program, a pair of results).
    return dict(closest_hit=jc.closest_hit(bvh, rays), closest_point=jc.closest_point(bvh, points),
                containment=jc.containment(bvh, points))


# Rounding allowed on floats: this many ulps of the mesh's coordinate scale.
ULPS = 16


@pytest.mark.xla_numerics
def test_threaded_batches_equal_one_call(fandisk_bvh, fandisk, monkeypatch):
    lo, hi = fandisk.bounds()
    o, d = random_rays(np.random.default_rng(5), lo, hi, ROWS)
    rays = jc.Rays(o, d)
    points = np.random.default_rng(6).uniform(lo, hi, (ROWS, 3)).astype(np.float32)
    monkeypatch.setenv("JAXCAST_NUM_THREADS", "1")
    one = _queries(fandisk_bvh, rays, points)
    monkeypatch.setenv("JAXCAST_NUM_THREADS", "3")
    monkeypatch.setattr(dispatch, "MIN_ROWS_PER_THREAD", 512)
    assert dispatch.num_threads() == 3
    split = _queries(fandisk_bvh, rays, points)
    tol = ULPS * np.finfo(np.float32).eps * float(np.abs(np.asarray(fandisk.vertices)).max())
    for name in one:
        for a, b in zip(jax.tree_util.tree_leaves(one[name]), jax.tree_util.tree_leaves(split[name])):
            a, b = np.asarray(a), np.asarray(b)
            assert a.shape == b.shape, name
            if a.dtype.kind == "f":
                np.testing.assert_array_equal(np.isfinite(a), np.isfinite(b), err_msg=name)
                np.testing.assert_allclose(a, b, rtol=0, atol=tol, err_msg=name)
            else:  # which triangle, which mesh, hit or not, inside or not
                np.testing.assert_array_equal(a, b, err_msg=name)


def test_gradient_through_refit_runs_on_the_calling_thread(fandisk_bvh, fandisk, monkeypatch):
    """Eager rays with an accelerator traced by ``grad`` (through refit) are not split
    over threads, whose programs could not see the trace: the gradient is the one of a
    single call."""
    lo, hi = fandisk.bounds()
    o, d = random_rays(np.random.default_rng(7), lo, hi, ROWS)
    rays = jc.Rays(o, d)
    v0 = np.asarray(fandisk.vertices)

    def loss(v):
        hits = jc.closest_hit(fandisk_bvh.refit(v), rays)
        return jax.numpy.sum(jax.numpy.where(hits.hit, hits.t, 0.0))

    monkeypatch.setenv("JAXCAST_NUM_THREADS", "1")
    one = np.asarray(jax.grad(loss)(v0))
    monkeypatch.setenv("JAXCAST_NUM_THREADS", "3")
    monkeypatch.setattr(dispatch, "MIN_ROWS_PER_THREAD", 512)
    split = np.asarray(jax.grad(loss)(v0))
    assert np.any(one != 0)
    np.testing.assert_array_equal(one, split)


@pytest.mark.xla_numerics
def test_progress_pieces_give_the_answers_of_one_call(fandisk_bvh, fandisk, capsys):
    """Under ``jc.show_progress`` a batch runs in pieces of the given rows (the suite's
    shared batch size here, the last piece padded into the same program) with a bar on
    stderr, and answers as one call does."""
    lo, hi = fandisk.bounds()
    o, d = random_rays(np.random.default_rng(8), lo, hi, ROWS)
    rays = jc.Rays(o, d)
    one = jc.closest_hit(fandisk_bvh, rays)
    with jc.show_progress(rows=1024):
        pieces = jc.closest_hit(fandisk_bvh, rays)
    assert "jaxcast" in capsys.readouterr().err
    tol = ULPS * np.finfo(np.float32).eps * float(np.abs(np.asarray(fandisk.vertices)).max())
    np.testing.assert_array_equal(np.asarray(one.prim), np.asarray(pieces.prim))
    np.testing.assert_allclose(np.asarray(one.t), np.asarray(pieces.t), rtol=0, atol=tol)
    with pytest.raises(ValueError, match="rows"):
        with jc.show_progress(rows=0):
            pass
