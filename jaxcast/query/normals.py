"""Normals at hits: the geometric normal of the hit face, and smooth shading normals
interpolated from a mesh's vertex normals.

Both are plain JAX on top of :class:`~jaxcast.Hits` (jittable, vmappable and
differentiable in the vertex positions through ``refit``), for any accelerator and for
structures built from a list of meshes (``hits.geom`` picks the mesh).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..accel.base import is_accelerator
from ..geometry import Mesh, as_one_mesh, is_concrete, normalized
from .hits import Hits, hit_faces

__all__ = ["hit_normals", "shading_normals"]


def _check(accel: Any, hits: Any) -> None:
    if not is_accelerator(accel):
        raise ValueError(f"accel must be a jaxcast accelerator (BVH, BruteForce, ...), got {type(accel).__name__}")
    if not isinstance(hits, Hits):
        raise ValueError(f"hits must be a jaxcast.Hits, got {type(hits).__name__}")


def hit_normals(accel: Any, hits: Hits) -> jax.Array:
    """Unit geometric normal ``(v1 - v0) x (v2 - v0)`` of each hit face, ``(..., 3)``
    like ``hits.t``; 0 where a ray missed.

    The orientation follows the face's winding (outward for a consistently wound closed
    mesh), not the ray: flip with ``-sign(n . d)`` for a normal facing the viewer.
    Differentiable in the vertex positions (through ``refit``). ``accel`` is the
    structure that produced ``hits`` (or its refit).
    """
    _check(accel, hits)
    return _hit_normals(accel, hits)


@jax.jit
def _hit_normals(accel: Any, hits: Hits) -> jax.Array:
    coords = hit_faces(accel, hits)
    v0, v1, v2 = coords[..., 0:3], coords[..., 3:6], coords[..., 6:9]
    n = normalized(jnp.cross(v1 - v0, v2 - v0))
    return jnp.where(hits.hit[..., None], n, 0)


def corner_normals(meshes: Any) -> jax.Array | None:
    """``(F, 3, 3)`` vertex normals at the three corners of every face of ``meshes`` (a
    :class:`~jaxcast.Mesh` or the list a structure was built from), in the order of
    their concatenation; ``None`` when no mesh carries vertex normals. A mesh without
    them gets its faces' geometric normal at all three corners (flat)."""
    meshes = [meshes] if isinstance(meshes, Mesh) else list(meshes)
    as_one_mesh(meshes, "meshes")  # validates the list
    if all(m.vertex_normals is None for m in meshes):
        return None
    parts = []
    for m in meshes:
        faces = np.asarray(m.faces)
        if m.vertex_normals is not None:
            parts.append(jnp.asarray(m.vertex_normals)[faces])
        else:
            v = jnp.asarray(m.vertices)[faces]
            n = normalized(jnp.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]))
            parts.append(jnp.repeat(n[:, None], 3, axis=1))
    dtype = jnp.result_type(*parts)
    return jnp.concatenate([p.astype(dtype) for p in parts])


def interpolate_corners(corners: jax.Array, hits: Hits, face: jax.Array) -> jax.Array:
    """``(..., 3)`` unit interpolation ``(1-u-v) n0 + u n1 + v n2`` of ``corners``
    ``(F, 3, 3)`` at faces ``face`` (indices into the concatenation); 0 at misses."""
    hit = hits.prim >= 0
    c = corners[jnp.where(hit, face, 0)]
    u = hits.u.astype(c.dtype)[..., None]
    v = hits.v.astype(c.dtype)[..., None]
    n = normalized((1 - u - v) * c[..., 0, :] + u * c[..., 1, :] + v * c[..., 2, :])
    return jnp.where(hit[..., None], n, 0)


def shading_normals(accel: Any, hits: Hits, meshes: Any) -> jax.Array:
    """Smooth unit normals at the hits, ``(..., 3)``: the vertex normals of ``meshes``
    (the :class:`~jaxcast.Mesh` or list the structure was built from) interpolated
    with the hit's barycentrics. Where a mesh has no vertex normals, the geometric
    normal (:func:`hit_normals`); 0 at misses.

    The vertex normals are those the meshes carry: a structure refit to moved vertices
    keeps them (rotate them yourself for rigid motion). Interpolated normals need not
    agree in sign with the geometric one on badly wound meshes.
    """
    _check(accel, hits)
    meshes = [meshes] if isinstance(meshes, Mesh) else meshes
    corners = corner_normals(meshes)
    if corners is None:
        return hit_normals(accel, hits)
    offsets = accel.triangles.geom_offsets
    prim = accel.triangles.prim
    faces = sum(m.num_faces for m in meshes)
    if ((offsets is not None and offsets.shape[0] != len(meshes) + 1)
            or (is_concrete(prim) and prim.shape[0] and int(jnp.max(prim)) >= faces)):
        raise ValueError("meshes must be the mesh or the list the accelerator was built from")
    has = jnp.asarray([m.vertex_normals is not None for m in meshes])
    return _shading_normals(accel, hits, corners, has)


@jax.jit
def _shading_normals(accel, hits, corners, has):
    smooth = interpolate_corners(corners, hits, accel.triangles.global_prim(hits.geom, hits.prim))
    flat = _hit_normals(accel, hits)
    return jnp.where(has[jnp.maximum(hits.geom, 0)][..., None], smooth, flat)
