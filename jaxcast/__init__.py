"""jaxcast: ray casting in JAX.

Build an acceleration structure on the host, then cast batches of rays inside JAX
programs (``jit``, ``vmap``, ``grad``)::

    import jaxcast as jc
    mesh = jc.load("bunny.obj")
    bvh = jc.BVH.build(mesh)
    hits = jc.closest_hit(bvh, jc.Rays(origins, directions))
"""

from .accel import BVH, BruteForce
from .geometry import Mesh, load
from .query import Hits, any_hit, closest_hit
from .rays import Camera, Rays

__version__ = "0.1.0"

__all__ = ["Mesh", "load", "Rays", "Camera", "BVH", "BruteForce", "Hits", "closest_hit",
           "any_hit", "__version__"]
