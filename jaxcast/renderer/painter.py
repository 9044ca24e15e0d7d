"""The painter's algorithm over a BSP tree: draw fragments back to front, later ones
cover earlier ones, no depth buffer.

Each fragment is rasterized with 2D homogeneous edge functions (Olano and Greer,
"Triangle Scan Conversion using 2D Homogeneous Coordinates", 1997): in camera space a
pixel centre is the homogeneous screen point ``(x, y, -1)`` and each triangle edge the
line through the eye and that edge, so the point-in-triangle test is three dot
products per pixel, all pixels at once. The test has the sign of the ray's hit
parameter built in, so triangles behind the camera or crossing its plane need no
clipping. Pixel centres are those of :meth:`jaxcast.Camera.rays`, so the image equals
the closest-hit image of the same scene away from edges.
"""

from __future__ import annotations

import functools
import jax
import jax.numpy as jnp

from ..accel.bsp import BSP, painter_order_unchecked
from ..rays import Camera

__all__ = ["render_painter", "rasterize_in_order"]


def rasterize_in_order(triangles: jax.Array, labels: jax.Array, order: jax.Array,
                       camera: Camera) -> jax.Array:
    """Draw ``triangles[order[i]]`` for i = 0, 1, ... with later ones covering earlier
    ones (no depth test): ``(H, W)`` int32 image of ``labels`` (-1: background).

    ``triangles (m, 3, 3)``, ``labels (m,)`` int32, ``order (k,)`` int32 ids into them
    (-1 entries are skipped). Jittable; this is the painter's algorithm for any order,
    correct only for a back-to-front one (e.g. :func:`jaxcast.painter_order`).
    """
    dtype = triangles.dtype
    eye = camera.eye.astype(dtype)
    rot = camera.rotation.astype(dtype)
    # Vertices in camera space (eye at the origin).
    a, b, c = ((triangles[:, k] - eye) @ rot for k in range(3))
    # Edge planes through the eye: pixel direction r is inside iff r = alpha a + beta b
    # + gamma c with alpha, beta, gamma >= 0, i.e. r . (b x c), r . (c x a), r . (a x b)
    # all share the sign of det = a . (b x c) (det = 0: seen edge-on, never drawn).
    edges = jnp.stack([jnp.cross(b, c), jnp.cross(c, a), jnp.cross(a, b)], axis=1)  # (m, 3, 3)
    det = jnp.sum(a * edges[:, 0], axis=-1)
    edges = edges * jnp.sign(det)[:, None, None]
    x, y = camera.pixel_grid(dtype)  # pixel rays (x[i, j], y[i], 1) in camera space

    def draw(i, image):
        f = order[i]
        safe = jnp.maximum(f, 0)
        e = edges[safe]  # (3, 3)
        # r = (x, y, 1): the three edge functions over the whole image
        val = e[:, 0, None, None] * x[None] + e[:, 1, None, None] * y[None, :, None] + e[:, 2, None, None]
        inside = jnp.all(val >= 0, axis=0) & (f >= 0) & (det[safe] != 0)
        return jnp.where(inside, labels[safe], image)

    image = jnp.full((camera.height, camera.width), -1, jnp.int32)
    return jax.lax.fori_loop(0, order.shape[0], draw, image)


@functools.partial(jax.jit, static_argnames=("cull_backfaces",))
def _render(tree: BSP, camera: Camera, cull_backfaces: bool) -> jax.Array:
    order = painter_order_unchecked(tree, camera.eye.astype(tree.fragments.dtype), cull_backfaces)
    return rasterize_in_order(tree.fragments, tree.source, order, camera)


def render_painter(tree: BSP, camera: Camera, cull_backfaces: bool = False) -> jax.Array:
    """Index image of a 3D BSP scene by the painter's algorithm.

    Args:
      tree: a 3D :class:`jaxcast.BSP` (triangles).
      camera: a :class:`jaxcast.Camera` (``width x height`` pixels).
      cull_backfaces: skip fragments facing away from the camera (static); for closed,
        outward-oriented meshes the image is unchanged and cheaper to get.

    Returns:
      ``(height, width)`` int32: per pixel the input triangle (``tree.source``) drawn
      last, -1 for background. Away from triangle edges it equals
      ``closest_hit(bvh, camera.rays()).prim.reshape(height, width)``.

    Cost is O(fragments x pixels) (every fragment is tested against every pixel).
    Jittable; a camera with a NaN pose inside ``jit`` yields a background image.
    """
    if not isinstance(tree, BSP):
        raise ValueError(f"tree must be a jaxcast.BSP, got {type(tree).__name__}")
    if tree.dim != 3:
        raise ValueError("tree must be a 3D BSP of triangles to render; this one holds 2D segments")
    if not isinstance(camera, Camera):
        raise ValueError(f"camera must be a jaxcast.Camera, got {type(camera).__name__}")
    if not isinstance(cull_backfaces, (bool,)):
        raise ValueError(f"cull_backfaces must be a bool, got {cull_backfaces!r}")
    return _render(tree, camera, cull_backfaces=bool(cull_backfaces))
