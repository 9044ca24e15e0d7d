"""Queries, one implementation for every accelerator.

=====================  ==============================================================
module                 concern
=====================  ==============================================================
``driver``             the lane-pool ``while_loop`` every query runs through; checks
``accumulators``       what each query keeps per lane (closest, any, k nearest)
``hits``               :class:`Hits` and the smooth re-evaluation of hit attributes
``sharding``           traversal views, per-device dispatch of sharded batches
``casting``            the public ray queries
``proximity``          the public point queries (closest point, signed distance)
=====================  ==============================================================
"""

from .casting import (CONTAINS_DIRECTIONS, Containment, all_hits, any_hit, closest_hit,
                      containment, contains, count_hits)
from .driver import DEFAULT_POOL_SIZE
from .proximity import ClosestPoint, closest_point, distance, signed_distance
from .hits import Hits

__all__ = ["Hits", "closest_hit", "any_hit", "all_hits", "count_hits", "contains",
           "containment", "Containment", "CONTAINS_DIRECTIONS", "DEFAULT_POOL_SIZE",
           "ClosestPoint", "closest_point", "distance", "signed_distance"]
