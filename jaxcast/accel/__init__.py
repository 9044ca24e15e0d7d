"""Acceleration structures. Each is a pytree of fixed-size arrays with a host-side
``build`` and a traversal step driven by :mod:`jaxcast.query`."""

from .brute import BruteForce
from .bvh import BVH

__all__ = ["BVH", "BruteForce"]
