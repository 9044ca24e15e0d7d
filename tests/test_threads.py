"""Eager batches split over threads (one slice per core) give, bit for bit, the answers
of one call, for every query."""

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
    return dict(closest_hit=jc.closest_hit(bvh, rays), any_hit=jc.any_hit(bvh, rays),
                all_hits=jc.all_hits(bvh, rays, max_hits=4),
                closest_point=jc.closest_point(bvh, points),
                signed_distance=jc.signed_distance(bvh, points),
                containment=jc.containment(bvh, points))


@pytest.mark.xla_numerics
def test_threaded_batches_equal_one_call_bit_for_bit(fandisk_bvh, fandisk, monkeypatch):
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
    for name in one:
        for a, b in zip(jax.tree_util.tree_leaves(one[name]), jax.tree_util.tree_leaves(split[name])):
            assert a.shape == b.shape, name
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)
