"""Brute force: every ray against every triangle. The reference the other accelerators
are tested against, and what MuJoCo MJX does for meshes."""

from __future__ import annotations

import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .. import kernels
from .._pytree import pytree_dataclass, replace, static_field
from ..geometry import Mesh, TriangleTable, float_dtype, is_concrete
from .._checks import check_int
from .base import (Accelerator, BuildInfo, accepts_meshes, array_bytes, check_refit_vertices,
                   point_triangle_distance2, triangle_distance)

__all__ = ["BruteForce", "sweep_rows"]


def sweep_rows(st: dict, lanes: Any, acc, acc_state, distance, rows: int, per_step: int):
    """One iteration of a sweep over table rows ``0 .. rows-1``: each lane tests its
    next ``per_step`` rows (``st["row"]`` onwards) and offers what it meets to the
    accumulator. ``distance(row, valid, limit)`` is the ray's ``t`` or the point's
    squared distance (``inf``: missed). Returns ``(state, acc_state)``; a lane is done
    once ``st["row"] >= rows``."""
    row = st["row"]
    for k in range(per_step):
        r = jnp.minimum(row + k, rows - 1)
        d = distance(r, row + k < rows, acc.limit(acc_state, lanes))
        acc_state = acc.update(acc_state, d < jnp.inf, d, r)
    row = jnp.where(acc.done(acc_state), rows, row + per_step)
    return dict(row=row), acc_state


@pytree_dataclass
class BruteForce(Accelerator):
    """All triangles in input order; traversal tests ``per_step`` of them per iteration.

    Attributes:
      triangles: the mesh's triangles, rows in face order.
      faces: ``(F, 3)`` int32, for :meth:`refit`.
    """

    triangles: TriangleTable
    faces: jax.Array
    num_vertices: int = static_field()
    per_step: int = static_field()
    info: BuildInfo = static_field()

    @classmethod
    @accepts_meshes
    def build(cls, mesh: Mesh, per_step: int = 2) -> "BruteForce":
        """All of ``mesh``'s triangles, tested ``per_step`` per loop iteration (unrolled:
        more per step compiles larger programs and ran no faster on the CPU)."""
        if not isinstance(mesh, Mesh):
            raise ValueError(f"mesh must be a jaxcast.Mesh, got {type(mesh).__name__}")
        per_step = check_int("per_step", per_step, 1)
        t0 = time.perf_counter()
        dtype = float_dtype(mesh.vertices)
        if is_concrete(mesh.vertices) and is_concrete(mesh.faces):
            # Gathered on the host and put on the device: no program per mesh size.
            faces = jax.device_put(np.asarray(mesh.faces))
            coords = jax.device_put(np.asarray(mesh.vertices, dtype)[np.asarray(mesh.faces)].reshape(-1, 9))
        else:
            faces = jnp.asarray(mesh.faces)
            coords = jnp.asarray(mesh.vertices, dtype)[faces].reshape(-1, 9)
        prim = jax.device_put(np.arange(mesh.num_faces, dtype=np.int32))
        table = TriangleTable(coords=coords, prim=prim)
        return cls(triangles=table, faces=faces, num_vertices=mesh.num_vertices,
                   per_step=int(per_step), info=BuildInfo(time.perf_counter() - t0))

    def row_faces(self) -> jax.Array:
        return self.faces

    def refit(self, vertices: Any) -> "BruteForce":
        """The same triangles over moved vertices ``(V, 3)``; jittable, differentiable."""
        vertices = check_refit_vertices(vertices, self.num_vertices)
        return replace(self, triangles=self.triangles.refit(vertices, self.faces))

    @property
    def nbytes(self) -> int:
        return array_bytes(self.triangles)

    @property
    def stats(self) -> dict:
        return {**self.info.as_dict(), "nbytes": self.nbytes}

    def traversal_init(self, lanes: kernels.RayLanes) -> dict:
        return dict(row=jnp.zeros(lanes.ox.shape, jnp.int32))

    def traversal_active(self, st: dict) -> jax.Array:
        return st["row"] < self.triangles.size

    def traversal_restart(self, st: dict, mask: jax.Array, lanes: Any) -> dict:
        return dict(row=jnp.where(mask, 0, st["row"]))

    def traversal_step(self, st, lanes, acc, acc_state, kernel):
        def distance(row, valid, limit):
            return triangle_distance(self.triangles, lanes, row, valid, limit, kernel)

        return self._sweep(st, lanes, acc, acc_state, distance)

    def _sweep(self, st, lanes, acc, acc_state, distance):
        """The next ``per_step`` rows for every lane; ``distance(row, valid, limit)`` is
        the ray's ``t`` or the point's squared distance (``inf``: missed)."""
        return sweep_rows(st, lanes, acc, acc_state, distance, self.triangles.size, self.per_step)

    # --- point traversal (closest point): the same sweep over all rows ---------------
    def point_traversal_init(self, lanes: kernels.PointLanes) -> dict:
        return dict(row=jnp.zeros(lanes.px.shape, jnp.int32))

    def point_traversal_active(self, st: dict) -> jax.Array:
        return self.traversal_active(st)

    def point_traversal_restart(self, st: dict, mask: jax.Array, lanes: kernels.PointLanes) -> dict:
        return self.traversal_restart(st, mask, lanes)

    def point_traversal_step(self, st, lanes, acc, acc_state):
        def distance(row, valid, limit):
            return point_triangle_distance2(self.triangles, lanes, row, valid, limit)

        return self._sweep(st, lanes, acc, acc_state, distance)
