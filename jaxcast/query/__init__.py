"""Queries, one implementation for every accelerator.

=====================  ==============================================================
module                 concern
=====================  ==============================================================
``driver``             the lane-pool ``while_loop`` every query runs through; checks
``accumulators``       the Accumulator protocol; what each query keeps per lane
``hits``               :class:`Hits`, :func:`hit_faces` and the smooth re-evaluation
``dispatch``           traversal views, per-device dispatch of sharded batches
``casting``            the public ray queries
``proximity``          the public point queries (closest point, signed distance)
``containment``        inside/outside of points (parity rays, nearest feature's side)
``solid_cells``        the per-accelerator table of containment rays' crossing counts
``normals``            geometric and interpolated normals at hits
``spawn``              secondary rays off the surface
=====================  ==============================================================
"""

from .casting import all_hits, any_hit, closest_hit, count_hits
from .containment import CONTAINS_DIRECTIONS, Containment, containment, contains
from .driver import DEFAULT_POOL_SIZE
from .proximity import ClosestPoint, closest_point, distance, signed_distance
from .hits import Hits

__all__ = ["Hits", "closest_hit", "any_hit", "all_hits", "count_hits", "contains",
           "containment", "Containment", "CONTAINS_DIRECTIONS", "DEFAULT_POOL_SIZE",
           "ClosestPoint", "closest_point", "distance", "signed_distance"]
