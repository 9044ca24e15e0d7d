"""jaxcast: ray casting in JAX.

Build an acceleration structure on the host, then cast batches of rays inside JAX
programs (``jit``, ``vmap``, ``grad``)::

    import jaxcast as jc
    mesh = jc.load("bunny.obj")
    bvh = jc.BVH.build(mesh)
    hits = jc.closest_hit(bvh, jc.Rays(origins, directions))
"""

from .accel import BSP, BVH, painter_order, BruteForce, Grid, Octree
from .accel import Instances
from .geometry import Mesh, load
from .query import (Containment, Hits, all_hits, any_hit, closest_hit, containment, contains,
                    count_hits)
from .query import ClosestPoint, closest_point, distance, signed_distance
from .rays import Camera, Rays, unchecked_rays
from .query.normals import hit_normals, shading_normals
from .sensors import Lidar, LidarScan, intensity, point_cloud, range_image, scan
from .geometry import Frame
from .query.spawn import spawn
from .renderer import Material, PointLight, Scene, render
from . import data
from .compilation import enable_compilation_cache
from .query.dispatch import show_progress

__version__ = "0.1.0"

__all__ = ["Mesh", "load", "Rays", "unchecked_rays", "Camera", "BVH", "BruteForce", "BSP", "painter_order", "Grid", "Octree", "Instances", "Hits", "closest_hit",
           "any_hit", "all_hits", "count_hits", "contains", "containment", "Containment", "spawn", "Frame", "Scene", "Material",
           "PointLight", "render", "hit_normals", "shading_normals", "Lidar", "LidarScan", "scan",
           "range_image", "point_cloud", "intensity", "ClosestPoint", "closest_point", "distance",
           "signed_distance", "data", "enable_compilation_cache", "show_progress", "__version__"]
