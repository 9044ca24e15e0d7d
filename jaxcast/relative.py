"""Relative coordinates: keep float32 accurate for scenes far from the origin.

The kernels already work relative to each ray's origin (they subtract it from the
vertices first), so a float32 scene at 1e6 loses nothing *in the ray casting*: against
the float32 inputs, every clear hit is kept (see ``tests/test_numerics.py``). What is
lost is the rounding of the inputs themselves: at 1e6 one float32 step is 0.0625, so
a mesh and rays rounded to float32 in world coordinates are centimetres off, and about
2% of the rays at a 10 m object change their answer against the exact geometry.

The remedy (what survey and GIS pipelines do) is to subtract an anchor *in float64 on
the host, before rounding*: a :class:`Frame`. Ray casting is translation invariant
(``t``, ``prim``, ``u``, ``v`` do not change; directions are not translated), so only
points leaving jaxcast (hit points, spawned origins) go back with :meth:`Frame.to_world`.

    frame = Frame.around(world_vertices)             # float64 anchor: bounds centre
    bvh = jc.BVH.build(jc.Mesh(frame.to_local(world_vertices), faces))
    hits = jc.closest_hit(bvh, jc.Rays(frame.to_local(world_origins), directions))
    points = frame.to_world(rays.at(hits.t))         # float64 world coordinates
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["Frame"]


class Frame:
    """A float64 anchor; local coordinates are ``world - anchor``, rounded to ``dtype``."""

    def __init__(self, anchor: Any, dtype: Any = np.float32):
        anchor = np.asarray(anchor, np.float64)
        if anchor.shape != (3,) or not np.all(np.isfinite(anchor)):
            raise ValueError(f"anchor must be a finite 3-vector, got {anchor.tolist()}")
        self.anchor = anchor
        self.dtype = np.dtype(dtype)

    @classmethod
    def around(cls, points: Any, dtype: Any = np.float32) -> "Frame":
        """A frame anchored at the centre of the bounds of ``points`` ``(N, 3)``."""
        p = np.asarray(points, np.float64)
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
            raise ValueError(f"points must have shape (N, 3) with N >= 1, got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError("points must be finite")
        return cls((p.min(0) + p.max(0)) / 2, dtype)

    def to_local(self, points: Any) -> np.ndarray:
        """``(N, 3)`` world points (float64 or better) to local ``dtype`` coordinates."""
        return (np.asarray(points, np.float64) - self.anchor).astype(self.dtype)

    def to_world(self, points: Any) -> np.ndarray:
        """``(N, 3)`` local points to float64 world coordinates."""
        return np.asarray(points, np.float64) + self.anchor
