"""Scenes for :func:`jaxcast.render` (the function): meshes with materials, point lights, effects.

A :class:`Scene` is a pytree. Its *leaves* are what one differentiates or varies
inside ``jit``: light positions and intensities, material albedo and mirror weight,
background, ambient level, the triangle coordinates (through :meth:`Scene.refit`).
Its *static structure* decides which passes the compiled program contains: how many
lights, which of them cast shadows, whether ambient occlusion is on and with how many
samples, whether any material was built with ``mirror > 0``, the bounce depth.

Several meshes are traced together through **one BVH over all of them**
(``jc.BVH.build(meshes)``: their vertices and faces are concatenated, mesh ``i``'s faces
keep their order after those of meshes ``0..i-1``); a hit's ``geom`` is the index of
its mesh, and so of its material. One
tree gives one traversal per ray whatever the number of meshes (instance transforms
would need a traversal per instance, or a two-level tree); the price is that moving
one mesh means refitting the shared tree (:meth:`Scene.refit`, cheap and jittable).
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import check_int
from ..kernels import check_kernel
from .._pytree import pytree_dataclass, replace, static_field
from ..accel.bvh import BVH
from ..accel.instances import Instances
from ..geometry import Mesh, float_dtype, welded_ids
from ..query.normals import corner_normals
from .edges import EdgeShading, EdgeTable, crossing_pairs, edge_shading, edge_table

__all__ = ["Material", "PointLight", "Scene", "DEFAULT_BACKGROUND", "DEFAULT_ALBEDO"]

DEFAULT_BACKGROUND = (0.05, 0.06, 0.08)
DEFAULT_ALBEDO = (0.8, 0.8, 0.8)


def _traced(x: Any) -> bool:
    return isinstance(x, jax.core.Tracer)


def _vector(name: str, x: Any, size: int | None) -> jax.Array:
    """``x`` as a float array of shape ``(size,)`` (``()`` for ``size=None``).

    Concrete values must be finite (``ValueError`` naming ``name``); traced values are
    only shape-checked.
    """
    shape = () if size is None else (size,)
    if _traced(x):
        if tuple(x.shape) != shape:
            raise ValueError(f"{name} must have shape {shape}, got {tuple(x.shape)}")
        return x
    try:
        a = np.asarray(x, dtype=np.float64) if not hasattr(x, "dtype") else np.asarray(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numeric, got {x!r}") from None
    if not np.issubdtype(a.dtype, np.number) or a.shape != shape:
        raise ValueError(f"{name} must be a number array of shape {shape}, got {a.tolist()!r}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a.tolist()}")
    return jnp.asarray(a, float_dtype(a))


@pytree_dataclass
class Material:
    """A two-sided surface: Lambert with ``albedo``, plus a perfect mirror of weight ``mirror``.

    Attributes:
      albedo: ``(3,)`` linear RGB reflectance (differentiable).
      mirror: ``()`` in [0, 1]: the pixel's colour is ``(1 - mirror) * diffuse + mirror *
        reflected`` (differentiable where the reflection pass exists).
      reflective: static, ``True`` when the material was built with ``mirror > 0`` (or a
        traced ``mirror``); only then does a scene contain the reflection pass.

    ``ValueError`` naming the argument for a non-finite or wrongly shaped ``albedo`` and
    a ``mirror`` outside [0, 1]. Traced values are not checked (inside ``jit`` a NaN
    albedo gives NaN pixels; nothing raises).
    """

    albedo: jax.Array
    mirror: jax.Array
    reflective: bool = static_field()

    def __init__(self, albedo: Any = DEFAULT_ALBEDO, mirror: Any = 0.0):
        albedo = _vector("albedo", albedo, 3)
        mirror = _vector("mirror", mirror, None)
        if not _traced(mirror) and not 0.0 <= float(mirror) <= 1.0:
            raise ValueError(f"mirror must lie in [0, 1], got {float(mirror)!r}")
        object.__setattr__(self, "albedo", albedo)
        object.__setattr__(self, "mirror", mirror)
        object.__setattr__(self, "reflective", _traced(mirror) or float(mirror) > 0.0)


@pytree_dataclass
class PointLight:
    """An isotropic point light: irradiance ``intensity * max(0, cos) / distance**2``.

    Attributes:
      position: ``(3,)`` (differentiable).
      intensity: ``()`` (differentiable; negative values are allowed for traced inputs
        but rejected when concrete).
      shadows: static; ``True`` traces one any-hit ray per visible point toward the light.

    ``ValueError`` naming the argument for a non-finite or wrongly shaped ``position``,
    and a non-finite or negative ``intensity``. Inside ``jit`` values are not checked: a
    NaN position gives NaN pixels wherever the light reaches.
    """

    position: jax.Array
    intensity: jax.Array
    shadows: bool = static_field()

    def __init__(self, position: Any, intensity: Any = 1.0, shadows: bool = True):
        position = _vector("position", position, 3)
        intensity = _vector("intensity", intensity, None)
        if not _traced(intensity) and float(intensity) < 0:
            raise ValueError(f"intensity must be >= 0, got {float(intensity)!r}")
        if not isinstance(shadows, (bool, np.bool_)):
            raise ValueError(f"shadows must be True or False, got {shadows!r}")
        object.__setattr__(self, "position", position)
        object.__setattr__(self, "intensity", intensity)
        object.__setattr__(self, "shadows", bool(shadows))


def _as_mesh(i: int, m: Any) -> Mesh:
    if isinstance(m, Mesh):
        return m
    if hasattr(m, "vertices") and hasattr(m, "faces"):
        return Mesh.from_trimesh(m)
    raise ValueError(f"meshes[{i}] must be a jaxcast.Mesh or trimesh.Trimesh, got {type(m).__name__}")


def _check_lights(lights: Any) -> tuple:
    if isinstance(lights, PointLight):
        lights = (lights,)
    lights = tuple(lights or ())
    for i, light in enumerate(lights):
        if not isinstance(light, PointLight):
            raise ValueError(f"lights[{i}] must be a jaxcast.PointLight, got {type(light).__name__}")
    return lights


def _check_materials(materials: Any, num_meshes: int) -> tuple:
    if materials is None:
        return tuple(Material() for _ in range(num_meshes))
    if isinstance(materials, Material):
        materials = (materials,)
    materials = tuple(materials)
    if len(materials) != num_meshes:
        raise ValueError(
            f"materials must hold one Material per mesh: got {len(materials)} materials for "
            f"{num_meshes} meshes")
    for i, m in enumerate(materials):
        if not isinstance(m, Material):
            raise ValueError(f"materials[{i}] must be a jaxcast.Material, got {type(m).__name__}")
    return materials


def _check_samples(ambient_occlusion: Any) -> int | None:
    if ambient_occlusion is None:
        return None
    if (isinstance(ambient_occlusion, bool) or not isinstance(ambient_occlusion, (int, np.integer))
            or ambient_occlusion < 1):
        raise ValueError(
            f"ambient_occlusion must be None or a positive number of samples, got {ambient_occlusion!r}")
    return int(ambient_occlusion)


@pytree_dataclass
class NoEdgeTable:
    """The edge table of an instanced scene: there is none. Reading it (what
    ``render(..., edge_samples=N)`` does first) raises ``ValueError``."""

    @property
    def row_a(self):
        raise ValueError("edge_samples must be 0 for a Scene built from jc.Instances: "
                         "visibility-edge gradients need the scene's edge table, which "
                         "instanced scenes do not build; render with edge_samples=0, or "
                         "build the Scene from the flattened meshes")


@pytree_dataclass
class Scene:
    """Meshes with one material each, point lights and the effects to simulate.

    Args:
      meshes: a :class:`jaxcast.Mesh` (or ``trimesh.Trimesh``) or a sequence of them;
        or a :class:`jaxcast.Instances` (an instanced scene, below).
      materials: one :class:`Material` per mesh; ``None`` gives every mesh a grey
        Lambert material (albedo 0.8). For :class:`~jaxcast.Instances`: one per
        instance, or one per shared mesh (each instance then takes its mesh's; a
        length equal to both counts is per instance).
      lights: :class:`PointLight` s (possibly none).
      ambient_occlusion: ``None`` (off) or the number of cosine-distributed AO rays per
        visible point; AO scales the ambient term.
      background: ``(3,)`` colour of rays that hit nothing.
      ambient: ambient light level (scaled by AO when on). ``None``: 1 for a scene
        without lights (the image shows albedo), else 0.1.
      ao_distance: how far AO rays look; ``None``: a quarter of the scene's bounding-box
        diagonal.
      max_bounces: reflection depth for mirror materials (static), >= 1.
      leaf_size: leaf size of the BVH built over all meshes.
      ao_seed: seed of the (fixed, reproducible) AO sample pattern, >= 0.
      kernel: the ray/triangle test of every ray the scene traces, ``"watertight"``
        (default) or ``"moller"`` (see :mod:`jaxcast.kernels`).

    Raises ``ValueError`` naming the argument for a materials count that does not match
    the meshes, bad lights or materials, a bad number of AO samples and bad
    ``max_bounces`` / ``ao_distance``.

    Attributes (pytree leaves): ``bvh`` (one tree over all meshes; a hit's ``geom`` is
    its mesh, hence its material), ``edges`` (the
    :class:`~jaxcast.renderer.edges.EdgeTable` of the triangle rows), ``edge_shading``
    (:class:`~jaxcast.renderer.edges.EdgeShading`: where the shading jumps across them)
    and
    ``crossing_pairs`` ``(P, 2)`` (rows of triangles that intersect, as built: see
    :func:`jaxcast.render`'s boundary gradients), ``materials``,
    ``corner_normals`` ``(F, 3, 3)`` the vertex normals at each face's corners (meshes
    with ``vertex_normals`` shade smooth; a mesh without them gets its face normal at
    every corner) or ``None`` when no mesh has them (flat shading), ``lights``,
    ``background``, ``ambient``,
    ``ao_distance``. Static: ``ambient_occlusion``, ``max_bounces``, ``ao_seed``,
    ``vertex_counts`` (vertices per mesh, for :meth:`refit`), ``kernel``.

    An instanced scene (``meshes`` a :class:`~jaxcast.Instances`) traces the two-level
    tree itself: ``bvh`` is the Instances, a hit's ``geom`` its instance and so its
    material; :meth:`move` moves the instances (jittable, differentiable: gradients of
    the interior terms reach the transforms). It renders primary hits, lights with
    shadows, ambient occlusion and mirrors as a scene of the flattened meshes does (the
    same images, to rounding), with flat shading (vertex normals of the shared meshes
    are not used). Not offered: ``render(..., edge_samples > 0)`` (no edge table is
    built: ``ValueError``), :meth:`refit` (``ValueError``: use :meth:`move`);
    ``leaf_size`` is ignored (the Instances' trees are built already).
    """

    bvh: BVH
    edges: EdgeTable
    edge_shading: EdgeShading
    crossing_pairs: jax.Array
    corner_normals: Any
    materials: tuple
    lights: tuple
    background: jax.Array
    ambient: Any
    ao_distance: jax.Array
    ambient_occlusion: Any = static_field()
    max_bounces: int = static_field()
    ao_seed: int = static_field()
    vertex_counts: tuple = static_field()
    kernel: str = static_field()

    def __init__(self, meshes: Any, materials: Sequence[Material] | None = None,
                 lights: Sequence[PointLight] = (), ambient_occlusion: int | None = None,
                 background: Any = DEFAULT_BACKGROUND, ambient: Any = None,
                 ao_distance: Any = None, max_bounces: int = 1, leaf_size: int = 4,
                 ao_seed: int = 0, kernel: str = "watertight"):
        if isinstance(meshes, Instances):
            self._init_instances(meshes, materials, lights, ambient_occlusion, background,
                                 ambient, ao_distance, max_bounces, ao_seed, kernel)
            return
        if isinstance(meshes, Mesh) or (hasattr(meshes, "vertices") and hasattr(meshes, "faces")):
            meshes = [meshes]
        meshes = [_as_mesh(i, m) for i, m in enumerate(meshes)]
        if not meshes:
            raise ValueError("meshes must hold at least one mesh")
        materials = _check_materials(materials, len(meshes))
        lights = _check_lights(lights)
        samples = _check_samples(ambient_occlusion)
        max_bounces = check_int("max_bounces", max_bounces, 1)
        ao_seed = check_int("ao_seed", ao_seed, 0)
        check_kernel(kernel)
        background = _vector("background", background, 3)
        if ambient is not None:
            ambient = _vector("ambient", ambient, None)

        # One tree over all meshes; hits report which mesh (= which material).
        combined = Mesh.concatenate(meshes)
        bvh = BVH.build(meshes, leaf_size=leaf_size)

        lo, hi = combined.bounds()
        if ao_distance is None:
            diagonal = float(np.linalg.norm(hi - lo))
            ao_distance = 0.25 * diagonal if diagonal > 0 else 1.0
        ao_distance = _vector("ao_distance", ao_distance, None)
        if not _traced(ao_distance) and float(ao_distance) <= 0:
            raise ValueError(f"ao_distance must be > 0, got {float(ao_distance)!r}")

        # Visibility edges for boundary gradients (render(..., edge_samples=N)): the
        # topology, and the triangles that cross, as built.
        coords = np.asarray(bvh.triangles.coords)
        vid = welded_ids(coords)
        table = edge_table(coords, vid)
        row_face = np.asarray(bvh.triangles.prim)
        mesh_of_face = np.repeat(np.arange(len(meshes)), [m.num_faces for m in meshes])
        corners = corner_normals(meshes)
        shading = edge_shading(
            table, coords, mesh_of_face[row_face],
            None if corners is None else np.asarray(corners)[row_face],
            np.asarray([m.vertex_normals is not None for m in meshes])[mesh_of_face[row_face]])
        for k, v in dict(
            bvh=bvh, edges=EdgeTable(*map(jnp.asarray, table)),
            edge_shading=EdgeShading(*map(jnp.asarray, shading)),
            crossing_pairs=jnp.asarray(crossing_pairs(coords, vid)),
            corner_normals=corners,
            materials=materials, lights=lights, background=background, ambient=ambient,
            ao_distance=ao_distance, ambient_occlusion=samples, max_bounces=int(max_bounces),
            ao_seed=int(ao_seed), vertex_counts=tuple(m.num_vertices for m in meshes),
            kernel=kernel,
        ).items():
            object.__setattr__(self, k, v)

    def _init_instances(self, inst, materials, lights, ambient_occlusion, background, ambient,
                        ao_distance, max_bounces, ao_seed, kernel):
        """An instanced scene: ``bvh`` is the :class:`~jaxcast.Instances` itself (a hit's
        ``geom`` is its instance), ``materials`` one per instance (per-mesh materials
        are given each instance of their mesh), flat shading, no edge tables."""
        mesh_index = np.asarray(inst.mesh_index)
        num_meshes, m = inst.num_meshes, int(mesh_index.shape[0])
        if materials is not None:
            given = (materials,) if isinstance(materials, Material) else tuple(materials)
            if len(given) == num_meshes and len(given) != m:
                materials = [given[k] for k in mesh_index]
            elif len(given) != m:
                raise ValueError(
                    f"materials must hold one Material per instance ({m}) or per mesh "
                    f"({num_meshes}) of the Instances, got {len(given)}")
        materials = _check_materials(materials, m)
        samples = _check_samples(ambient_occlusion)
        check_kernel(kernel)
        background = _vector("background", background, 3)
        if ambient is not None:
            ambient = _vector("ambient", ambient, None)
        if ao_distance is None:
            lo, hi = (np.asarray(x) for x in inst._world_boxes(np.asarray(inst.transforms)[:, :3]))
            diagonal = float(np.linalg.norm(hi.max(0) - lo.min(0)))
            ao_distance = 0.25 * diagonal if diagonal > 0 else 1.0
        ao_distance = _vector("ao_distance", ao_distance, None)
        if not _traced(ao_distance) and float(ao_distance) <= 0:
            raise ValueError(f"ao_distance must be > 0, got {float(ao_distance)!r}")
        for k, v in dict(
            bvh=inst, edges=NoEdgeTable(), edge_shading=None,
            crossing_pairs=jnp.zeros((0, 2), jnp.int32), corner_normals=None,
            materials=materials, lights=_check_lights(lights), background=background,
            ambient=ambient, ao_distance=ao_distance, ambient_occlusion=samples,
            max_bounces=int(check_int("max_bounces", max_bounces, 1)),
            ao_seed=int(check_int("ao_seed", ao_seed, 0)), vertex_counts=(), kernel=kernel,
        ).items():
            object.__setattr__(self, k, v)

    @property
    def instanced(self) -> bool:
        """The scene was built from :class:`~jaxcast.Instances`."""
        return isinstance(self.bvh, Instances)

    def move(self, transforms: Any) -> "Scene":
        """An instanced scene with its instances at new object-to-world ``transforms``
        ``(M, 4, 4)`` (:meth:`jaxcast.Instances.move`: jittable, differentiable)."""
        if not self.instanced:
            raise ValueError("move needs a Scene built from jc.Instances; move the vertices "
                             "of a Scene of meshes with refit")
        return replace(self, bvh=self.bvh.move(transforms))

    # --- variations that keep the tree ------------------------------------------------
    def replace(self, *, lights: Any = None, materials: Any = None, background: Any = None,
                ambient: Any = None, ambient_occlusion: Any = "keep",
                ao_distance: Any = None) -> "Scene":
        """A copy with some of ``lights``, ``materials``, ``background``, ``ambient``,
        ``ambient_occlusion``, ``ao_distance`` changed; the BVH is shared, not rebuilt.

        Works with traced values (inside ``jit`` / ``grad``), e.g.
        ``scene.replace(lights=[jc.PointLight(traced_position)])``. Same validation as the
        constructor.
        """
        changes = {}
        if lights is not None:
            changes["lights"] = _check_lights(lights)
        if materials is not None:
            changes["materials"] = _check_materials(materials, len(self.materials))
        if background is not None:
            changes["background"] = _vector("background", background, 3)
        if ambient is not None:
            changes["ambient"] = _vector("ambient", ambient, None)
        if ambient_occlusion != "keep":
            changes["ambient_occlusion"] = _check_samples(ambient_occlusion)
        if ao_distance is not None:
            changes["ao_distance"] = _vector("ao_distance", ao_distance, None)
        return replace(self, **changes)

    def refit(self, vertices: Any) -> "Scene":
        """The scene with moved vertices (same topology); jittable and differentiable.

        ``vertices``: a sequence with one ``(V_i, 3)`` array per mesh, or one ``(V, 3)``
        array of all meshes' vertices in order. Gradients of a render then reach these
        vertices (see :meth:`jaxcast.BVH.refit`). Smooth-shading normals
        (``corner_normals``) are kept as built.
        """
        if self.instanced:
            raise ValueError("refit does not accept an instanced Scene (its meshes are "
                             "shared by the instances); move the instances with move")
        if isinstance(vertices, (list, tuple)):
            if len(vertices) != len(self.vertex_counts):
                raise ValueError(
                    f"vertices must hold one array per mesh: got {len(vertices)} for "
                    f"{len(self.vertex_counts)} meshes")
            for i, (v, n) in enumerate(zip(vertices, self.vertex_counts)):
                if tuple(jnp.shape(v)) != (n, 3):
                    raise ValueError(f"vertices[{i}] must have shape ({n}, 3), got {tuple(jnp.shape(v))}")
            vertices = jnp.concatenate([jnp.asarray(v) for v in vertices])
        return replace(self, bvh=self.bvh.refit(vertices))

    # --- what the program will contain (static) ---------------------------------------
    @property
    def num_meshes(self) -> int:
        if self.instanced:
            return self.bvh.num_meshes
        return len(self.vertex_counts)

    @property
    def has_mirrors(self) -> bool:
        """Some material was built with ``mirror > 0``: the reflection pass exists."""
        return any(m.reflective for m in self.materials)

    @property
    def effects(self) -> dict:
        """The passes a render of this scene runs (decided from static structure)."""
        return dict(
            primary=True,
            lights=len(self.lights),
            shadow_lights=sum(light.shadows for light in self.lights),
            ao_samples=self.ambient_occlusion or 0,
            reflection_bounces=self.max_bounces if self.has_mirrors else 0,
        )

    def __repr__(self) -> str:
        return (f"Scene(meshes={self.num_meshes}, triangles={self.bvh.triangles.size}, "
                f"effects={self.effects})")
