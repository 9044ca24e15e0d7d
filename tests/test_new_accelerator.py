"""The accelerator contract seen from outside the package: a structure defined here, in
the test file, runs every ray and point query and what follows hits (normals, spawned
rays) with no change to jaxcast, and agrees with the float64 references. A class that
leaves a required method out fails when it is defined."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import jaxcast as jc
from jaxcast._pytree import pytree_dataclass, static_field
from jaxcast.accel import base
from jaxcast.accel.base import Accelerator, BuildInfo, REQUIRED_METHODS, accepts_meshes
from jaxcast.geometry import TriangleTable
from jaxcast.testing import brute_force, closest_point as reference_closest_point, random_rays


@pytree_dataclass
class ReversedSweep(Accelerator):
    """Every triangle, one per traversal step, stored in reverse face order (so that
    table rows and face indices differ, as in every real structure)."""

    triangles: TriangleTable
    info: BuildInfo = static_field()

    @classmethod
    @accepts_meshes
    def build(cls, mesh: jc.Mesh) -> "ReversedSweep":
        faces = np.asarray(mesh.faces)[::-1]
        coords = np.asarray(mesh.vertices, np.float32)[faces].reshape(-1, 9)
        prim = np.arange(mesh.num_faces, dtype=np.int32)[::-1].copy()
        return cls(triangles=TriangleTable(jnp.asarray(coords), jnp.asarray(prim)),
                   info=BuildInfo(0.0))

    def _init(self, shape):
        return dict(row=jnp.zeros(shape, jnp.int32))

    def traversal_init(self, lanes):
        return self._init(lanes.ox.shape)

    def traversal_active(self, st):
        return st["row"] < self.triangles.size

    def traversal_step(self, st, lanes, acc, acc_state, kernel):
        row = jnp.minimum(st["row"], self.triangles.size - 1)
        acc_state = base.test_triangles(self.triangles, lanes, row, self.traversal_active(st), acc,
                                   acc_state, kernel)
        return dict(row=jnp.where(acc.done(acc_state), self.triangles.size, st["row"] + 1)), acc_state

    def point_traversal_init(self, lanes):
        return self._init(lanes.px.shape)

    def point_traversal_active(self, st):
        return self.traversal_active(st)

    def point_traversal_step(self, st, lanes, acc, acc_state):
        row = jnp.minimum(st["row"], self.triangles.size - 1)
        d2 = base.point_triangle_distance2(self.triangles, lanes, row, self.traversal_active(st),
                                      acc.limit(acc_state, lanes))
        acc_state = acc.update(acc_state, d2 < jnp.inf, d2, row)
        return dict(row=st["row"] + 1), acc_state


@pytest.fixture(scope="module")
def sphere():
    tm = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    return tm, jc.Mesh.from_trimesh(tm)


@pytest.fixture(scope="module")
def sweep(sphere):
    return ReversedSweep.build(sphere[1])


@pytest.mark.xla_numerics
def test_new_accelerator_runs_every_ray_query_against_float64(sphere, sweep):
    tm, mesh = sphere
    o, d = random_rays(np.random.default_rng(3), *mesh.bounds(), 256)
    rays = jc.Rays(o, d)
    t_ref, prim_ref, _, _ = brute_force(tm.vertices, tm.faces, o, d)
    hits = jc.closest_hit(sweep, rays)
    hit = np.isfinite(t_ref)
    assert np.array_equal(np.asarray(hits.hit), hit)
    np.testing.assert_allclose(np.asarray(hits.t)[hit], t_ref[hit], rtol=1e-5)
    # The reported face is the input face, not the (reversed) table row.
    assert np.array_equal(np.asarray(hits.prim)[hit], prim_ref[hit])
    assert np.array_equal(np.asarray(hits.row)[hit], mesh.num_faces - 1 - prim_ref[hit])
    assert np.array_equal(np.asarray(jc.any_hit(sweep, rays)), hit)
    every = jc.all_hits(sweep, rays, max_hits=4)
    np.testing.assert_allclose(np.asarray(every.t)[hit, 0], t_ref[hit], rtol=1e-5)
    # A closed sphere: every ray from outside that hits crosses it twice.
    counts = np.asarray(jc.count_hits(sweep, rays))
    assert np.array_equal(counts, np.where(hit, 2, 0))
    normals = np.asarray(jc.hit_normals(sweep, hits))
    faces = np.asarray(tm.face_normals)
    np.testing.assert_allclose(normals[hit], faces[prim_ref[hit]], atol=1e-5)
    # Spawned rays leave the surface: outward they escape, inward they hit the far side.
    n = jnp.asarray(normals)
    out = jc.spawn(rays, hits, n, sweep)
    assert not np.any(np.asarray(jc.any_hit(sweep, out)))
    back = jc.closest_hit(sweep, jc.spawn(rays, hits, -n, sweep))
    assert np.array_equal(np.asarray(back.hit), hit)
    assert np.all(np.asarray(back.t)[hit] > 1e-3)


@pytest.mark.xla_numerics
def test_new_accelerator_runs_every_point_query_against_float64(sphere, sweep):
    tm, mesh = sphere
    rng = np.random.default_rng(4)
    points = rng.uniform(-1.6, 1.6, (256, 3)).astype(np.float32)
    _, d_ref, face_ref = reference_closest_point(tm.vertices, tm.faces, points)
    cp = jc.closest_point(sweep, points)
    np.testing.assert_allclose(np.asarray(cp.distance), d_ref, atol=1e-6)
    np.testing.assert_allclose(np.asarray(jc.distance(sweep, points)), d_ref, atol=1e-6)
    inside = np.asarray(trimesh.Trimesh(tm.vertices, tm.faces).contains(points))
    sd = np.asarray(jc.signed_distance(sweep, points))
    np.testing.assert_allclose(np.abs(sd), d_ref, atol=1e-6)
    assert np.array_equal(sd < 0, inside)
    assert np.array_equal(np.asarray(jc.contains(sweep, points)), inside)
    limited = jc.closest_point(sweep, points, max_distance=0.1)
    assert np.array_equal(np.asarray(limited.prim) >= 0, d_ref <= 0.1)


def test_a_class_missing_a_required_method_fails_when_defined():
    with pytest.raises(TypeError, match="point_traversal_step"):
        class NoPoints(Accelerator):  # noqa: F841
            @classmethod
            def build(cls, mesh):
                return cls()

            def traversal_init(self, lanes):
                return {}

            def traversal_step(self, st, lanes, acc, acc_state, kernel):
                return st, acc_state

            def traversal_active(self, st):
                return jnp.zeros((), bool)

            def point_traversal_init(self, lanes):
                return {}

            def point_traversal_active(self, st):
                return jnp.zeros((), bool)

    class Partial(Accelerator, abstract=True):  # an intermediate base may leave them out
        pass

    assert set(REQUIRED_METHODS) >= {"build", "traversal_step", "point_traversal_step"}
