"""Acceleration structures. Each is a pytree of fixed-size arrays with a host-side
``build`` and a traversal step driven by :mod:`jaxcast.query`."""

from .brute import BruteForce
from .bsp import BSP, painter_order
from .bvh import BVH
from .grid import Grid
from .octree import Octree
from .instances import Instances

__all__ = ["BVH", "BruteForce", "BSP", "painter_order", "Grid", "Octree", "Instances"]
