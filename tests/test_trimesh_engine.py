"""jaxcast.trimesh.RayMeshIntersector against trimesh's own engines.

Every call here traces at most 256 rays, so each (mesh, query) pair compiles one
program (rays are padded to the 256 bucket); fixtures are module-scoped so the
intersectors, and their cached BVHs, are shared between tests.
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import trimesh
from trimesh.ray.ray_triangle import RayMeshIntersector as NumpyEngine

from conftest import float32_ambiguity
from jaxcast.trimesh import RayMeshIntersector
from jaxcast.testing import brute_force, hit_distances, load_trimesh


def cavity_mesh() -> trimesh.Trimesh:
    """A 2x2x2 box with a 1x1x1 cavity: a boolean difference if trimesh has a backend,
    else the outer box plus the inner box with inverted faces (the same solid)."""
    outer = trimesh.creation.box(extents=(2, 2, 2))
    inner = trimesh.creation.box(extents=(1, 1, 1))
    try:
        return outer.difference(inner)
    except Exception:
        inner.invert()
        return trimesh.util.concatenate([outer, inner])


MESHES = {
    "box": lambda: trimesh.creation.box(extents=(1.0, 2.0, 3.0)),
    "icosphere": lambda: trimesh.creation.icosphere(subdivisions=2),
    "cylinder": lambda: trimesh.creation.cylinder(radius=1.0, height=2.0, sections=16),
    "uv_sphere": lambda: trimesh.creation.uv_sphere(radius=1.0, count=[12, 12]),
    "cavity": cavity_mesh,
    "fandisk": lambda: load_trimesh("fandisk"),
    "rocker-arm": lambda: load_trimesh("rocker-arm"),
}


@pytest.fixture(scope="module")
def engines():
    """name -> (mesh, jaxcast engine, trimesh numpy engine)."""
    out = {}
    for name, make in MESHES.items():
        mesh = make()
        out[name] = (mesh, RayMeshIntersector(mesh), NumpyEngine(mesh))
    return out


@pytest.fixture(scope="module")
def embree():
    """trimesh's Embree engine class; a skip (allowed: an optional peer) only when
    embreex is not installed: a broken install fails at the import."""
    if importlib.util.find_spec("embreex") is None:
        pytest.skip("optional peer not installed: embreex")
    from trimesh.ray.ray_pyembree import RayMeshIntersector as EmbreeEngine

    return EmbreeEngine


def random_rays(mesh, n, seed):
    rng = np.random.default_rng(seed)
    c, r = mesh.bounds.mean(axis=0), float(np.linalg.norm(mesh.extents))
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origins = c + dirs * r
    targets = c + rng.normal(size=(n, 3)) * 0.25 * mesh.extents
    return origins, targets - origins


def probe_rays(mesh, seed, n_random=96, n_special=32):
    """``n_random`` random rays, then ``n_special`` aimed from the same shell at vertices
    and edge midpoints, exactly (a quarter of them) or off by 1e-7 to 1e-3 of the mesh
    scale in a random direction: the rays on which float32 engines may differ, and their
    close neighbours, on which they must not."""
    origins, directions = random_rays(mesh, n_random + n_special, seed)
    rng = np.random.default_rng(seed + 100)
    features = np.vstack([mesh.vertices, mesh.vertices[mesh.edges_unique].mean(axis=1)])
    target = features[rng.choice(len(features), n_special, replace=len(features) < n_special)]
    off = rng.normal(size=(n_special, 3))
    off *= (10.0 ** rng.uniform(-7, -3, n_special) * mesh.scale / np.linalg.norm(off, axis=1))[:, None]
    off[: n_special // 4] = 0
    special = origins[n_random:]
    directions[n_random:] = target + off - special
    return origins, directions


def ray_t(origins, directions, index_ray, locations):
    d = directions[index_ray]
    return np.einsum("ij,ij->i", locations - origins[index_ray], d) / np.einsum("ij,ij->i", d, d)


def per_ray_distances(origins, directions, index_ray, locations, n, merge=None):
    """Sorted hit distances per ray; with ``merge``, distances closer than it are one."""
    t = ray_t(origins, directions, index_ray, locations)
    out = []
    for i in range(n):
        ti = np.sort(t[index_ray == i])
        if merge is not None and ti.size:
            ti = ti[np.concatenate([[True], np.diff(ti) > merge])]
        out.append(ti)
    return out


def float32_scale(mesh, origins) -> float:
    """Largest coordinate (mesh units) where a float32 engine rounds these inputs:
    jaxcast's engine maps the mesh into a unit box centred at 1.5, trimesh's Embree
    engine scales it uniformly (so its rounding is relative to the mesh's own
    coordinates)."""
    pts = np.vstack([mesh.vertices, origins])
    lo, hi = mesh.bounds
    extent = float((hi - lo).max())
    mapped = float(np.abs((pts - (lo + hi) / 2) / extent + 1.5).max()) * extent
    return max(mapped, float(np.abs(pts).max()))


def first_hit_reference(mesh, origins, directions):
    """float64 ``(t, face)`` of each ray's nearest hit and which rays are clear: their
    nearest crossing is not within float32 rounding of an edge, a vertex, another
    crossing or the origin (``conftest.float32_ambiguity``)."""
    t, face, _, _ = brute_force(mesh.vertices, mesh.faces, origins, directions)
    amb = float32_ambiguity(mesh.vertices, mesh.faces, origins, directions,
                            coord_scale=float32_scale(mesh, origins))
    clear = ~amb.closest
    assert clear.mean() > 0.75, clear.mean()
    assert clear[-24:].sum() >= 4, "no ray near a vertex or an edge is clear: nothing close compared"
    assert (face[clear] >= 0).any() and (face[clear] < 0).any(), "hits and misses compared"
    return t, face, clear


def all_hits_reference(mesh, origins, directions):
    """float64 faces crossed by each ray, nearest first (a list of arrays), and which
    rays are clear: none of their crossings is within float32 rounding of an edge, a
    vertex, another crossing or the origin."""
    dist = hit_distances(mesh.vertices, mesh.faces, origins, directions)
    faces = [np.flatnonzero(np.isfinite(row))[np.argsort(row[np.isfinite(row)])] for row in dist]
    amb = float32_ambiguity(mesh.vertices, mesh.faces, origins, directions,
                            coord_scale=float32_scale(mesh, origins))
    clear = ~amb.crossings
    assert clear.mean() > 0.75, clear.mean()
    assert clear[-24:].sum() >= 4, "no ray near a vertex or an edge is clear: nothing close compared"
    counts = np.array([f.size for f in faces])
    assert (counts[clear] >= 2).any() and (counts[clear] == 0).any(), "crossings and misses compared"
    return faces, clear


def hits_by_ray(origins, directions, index_tri, index_ray, locations, n):
    """Per ray: ``(faces, locations)`` sorted by distance."""
    t = ray_t(origins, directions, index_ray, locations)
    order = np.lexsort((t, index_ray))
    tri, ray, loc = index_tri[order], index_ray[order], locations[order]
    return [(tri[ray == i], loc[ray == i]) for i in range(n)]


# The second repo mesh adds compiles but no new kind of case: slow only.
MESH_PARAMS = [pytest.param(n, marks=pytest.mark.slow) if n in ("rocker-arm", "fandisk") else n
               for n in MESHES]


@pytest.mark.parametrize("name", MESH_PARAMS)
def test_first_hit_matches_float64_and_trimesh_engine(engines, name):
    """96 random rays and 32 at or near vertices and edges: on every clear ray (at
    least 75%; the random rays are nearly all clear), the face and the hit point of the
    float64 reference and of trimesh's numpy engine (points to 1e-9 of the mesh scale:
    both recompute them in float64 on the hit face's plane)."""
    mesh, ours, numpy_engine = engines[name]
    origins, directions = probe_rays(mesh, seed=1)
    first = ours.intersects_first(origins, directions)
    assert first.shape == (128,) and first.dtype == np.int64
    t_ref, face_ref, clear = first_hit_reference(mesh, origins, directions)
    np.testing.assert_array_equal(first[clear], face_ref[clear])
    reference = numpy_engine.intersects_first(origins, directions)
    np.testing.assert_array_equal(first[clear], reference[clear])
    tri, ray, loc = ours.intersects_id(origins, directions, multiple_hits=False, return_locations=True)
    np.testing.assert_array_equal(ray, np.flatnonzero(first >= 0))
    np.testing.assert_array_equal(tri, first[ray])
    sel = clear[ray]
    np.testing.assert_allclose(ray_t(origins, directions, ray, loc)[sel], t_ref[ray][sel], rtol=1e-9)
    want = origins[ray] + t_ref[ray][:, None] * directions[ray]
    np.testing.assert_allclose(loc[sel], want[sel], rtol=0, atol=1e-9 * mesh.scale)
    tri_r, ray_r, loc_r = numpy_engine.intersects_id(origins, directions, multiple_hits=False,
                                                     return_locations=True)
    by_ray = {int(i): p for i, p in zip(ray_r, loc_r)}
    np.testing.assert_allclose(loc[sel], np.array([by_ray[int(i)] for i in ray[sel]]),
                               rtol=0, atol=1e-9 * mesh.scale)
    np.testing.assert_array_equal(ours.intersects_any(origins, directions), first >= 0)


@pytest.mark.parametrize("name", MESH_PARAMS)
def test_first_hit_matches_embree(engines, embree, name):
    """The same 128 rays against trimesh's Embree engine: on every clear ray, Embree's
    face is the float64 reference's and jaxcast's, and its hit point jaxcast's (1e-9 of
    the mesh scale)."""
    mesh, ours, _ = engines[name]
    engine = embree(mesh)
    origins, directions = probe_rays(mesh, seed=1)
    _, face_ref, clear = first_hit_reference(mesh, origins, directions)
    first = ours.intersects_first(origins, directions)
    theirs = engine.intersects_first(origins, directions)
    np.testing.assert_array_equal(theirs[clear], face_ref[clear])
    np.testing.assert_array_equal(first[clear], theirs[clear])
    n = len(origins)
    ours_hits = hits_by_ray(origins, directions, *ours.intersects_id(
        origins, directions, multiple_hits=False, return_locations=True), n)
    their_hits = hits_by_ray(origins, directions, *engine.intersects_id(
        origins, directions, multiple_hits=False, return_locations=True), n)
    for i in np.flatnonzero(clear):
        np.testing.assert_array_equal(ours_hits[i][0], their_hits[i][0], err_msg=f"ray {i}")
        np.testing.assert_allclose(ours_hits[i][1], their_hits[i][1], rtol=0, atol=1e-9 * mesh.scale,
                                   err_msg=f"ray {i}")


@pytest.mark.parametrize("name", MESH_PARAMS)
def test_multiple_hits_match_float64_and_trimesh_engine(engines, name):
    mesh, ours, numpy_engine = engines[name]
    origins, directions = probe_rays(mesh, seed=2)
    n = len(origins)
    tri, ray, loc = ours.intersects_id(origins, directions, multiple_hits=True, return_locations=True)
    assert tri.dtype == np.int64 and ray.dtype == np.int64 and loc.shape == (tri.size, 3)
    # Grouped by ray, nearest first.
    t = ray_t(origins, directions, ray, loc)
    assert np.all(np.diff(ray) >= 0)
    assert np.all(np.diff(t)[np.diff(ray) == 0] >= 0)
    ours_t = per_ray_distances(origins, directions, ray, loc, n)
    # trimesh's numpy engine reports both faces at an edge: merge equal distances.
    tri_r, ray_r, loc_r = numpy_engine.intersects_id(origins, directions, multiple_hits=True,
                                                     return_locations=True)
    ref_t = per_ray_distances(origins, directions, ray_r, loc_r, n, merge=1e-9 * mesh.scale)
    for i in range(96):  # the random rays
        assert ours_t[i].size == ref_t[i].size, f"ray {i}: {ours_t[i]} vs {ref_t[i]}"
        np.testing.assert_allclose(ours_t[i], ref_t[i], rtol=1e-5, atol=1e-6 * mesh.scale)
    # On every clear ray: the float64 reference's faces in order, and the numpy
    # engine's faces and hit points (both in float64 on the faces' planes).
    faces_ref, clear = all_hits_reference(mesh, origins, directions)
    ours_hits = hits_by_ray(origins, directions, tri, ray, loc, n)
    their_hits = hits_by_ray(origins, directions, tri_r, ray_r, loc_r, n)
    for i in np.flatnonzero(clear):
        np.testing.assert_array_equal(ours_hits[i][0], faces_ref[i], err_msg=f"ray {i}")
        np.testing.assert_array_equal(their_hits[i][0], faces_ref[i], err_msg=f"ray {i}")
        np.testing.assert_allclose(ours_hits[i][1], their_hits[i][1], rtol=0, atol=1e-9 * mesh.scale,
                                   err_msg=f"ray {i}")
    # intersects_location is intersects_id with locations, reordered.
    loc2, ray2, tri2 = ours.intersects_location(origins, directions)
    np.testing.assert_array_equal(tri2, tri)
    np.testing.assert_array_equal(ray2, ray)
    np.testing.assert_allclose(loc2, loc)


@pytest.mark.parametrize("name", MESH_PARAMS)
def test_multiple_hits_match_embree(engines, embree, name):
    """Every crossing of the same 128 rays against trimesh's Embree engine (which casts
    again from each hit): on every clear ray, the same faces in the same order as
    jaxcast and the float64 reference, and the same hit points (1e-9 of the scale)."""
    mesh, ours, _ = engines[name]
    engine = embree(mesh)
    origins, directions = probe_rays(mesh, seed=2)
    n = len(origins)
    faces_ref, clear = all_hits_reference(mesh, origins, directions)
    ours_hits = hits_by_ray(origins, directions, *ours.intersects_id(
        origins, directions, multiple_hits=True, return_locations=True), n)
    their_hits = hits_by_ray(origins, directions, *engine.intersects_id(
        origins, directions, multiple_hits=True, return_locations=True), n)
    for i in np.flatnonzero(clear):
        np.testing.assert_array_equal(their_hits[i][0], faces_ref[i], err_msg=f"ray {i}")
        np.testing.assert_array_equal(ours_hits[i][0], their_hits[i][0], err_msg=f"ray {i}")
        np.testing.assert_allclose(ours_hits[i][1], their_hits[i][1], rtol=0, atol=1e-9 * mesh.scale,
                                   err_msg=f"ray {i}")


def test_locations_lie_on_their_rays(engines):
    mesh, ours, _ = engines["fandisk"]
    origins, directions = random_rays(mesh, 96, seed=3)
    loc, ray, tri = ours.intersects_location(origins, directions)
    assert ray.size > 50
    d = directions[ray] / np.linalg.norm(directions[ray], axis=1, keepdims=True)
    off = loc - origins[ray]
    along = np.einsum("ij,ij->i", off, d)
    perp = np.linalg.norm(off - along[:, None] * d, axis=1)
    assert np.all(along >= 0)
    assert perp.max() <= 1e-9 * mesh.scale
    # ... and on their triangle (its plane, within its bounds).
    tris = mesh.triangles[tri]
    plane = np.abs(np.einsum("ij,ij->i", loc - tris[:, 0], mesh.face_normals[tri]))
    assert plane.max() <= 1e-9 * mesh.scale
    assert np.all(loc >= tris.min(axis=1) - 1e-6 * mesh.scale)
    assert np.all(loc <= tris.max(axis=1) + 1e-6 * mesh.scale)


def box_special_rays(mesh):
    """Rays from outside through every corner and edge midpoint of a box, each aimed at
    the centre (so it enters at that corner or edge and leaves at the opposite one)."""
    corners = trimesh.bounds.corners(mesh.bounds)
    edges = mesh.vertices[mesh.edges_unique]
    targets = np.vstack([corners, edges.mean(axis=1)])
    c = mesh.bounds.mean(axis=0)
    origins = c + 3 * (targets - c)
    return origins, c - origins


@pytest.mark.xla_numerics
def test_rays_through_box_edges_and_corners_hit(engines):
    mesh, ours, _ = engines["box"]
    origins, directions = box_special_rays(mesh)
    assert np.all(ours.intersects_first(origins, directions) >= 0)
    assert np.all(ours.intersects_any(origins, directions))
    # Also rays parallel to the axes through the edges, from both sides.
    lo, hi = mesh.bounds
    edge_points = np.array([[x, y, 0.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
    o = np.vstack([edge_points + [0, 0, -10], edge_points + [0, 0, 10]])
    d = np.vstack([np.tile([0, 0, 1.0], (4, 1)), np.tile([0, 0, -1.0], (4, 1))])
    assert np.all(ours.intersects_first(o, d) >= 0)


@pytest.mark.xla_numerics
def test_box_edge_and_corner_crossings_counted_once(engines):
    mesh, ours, numpy_engine = engines["box"]
    origins, directions = box_special_rays(mesh)
    n = len(origins)
    tri, ray = ours.intersects_id(origins, directions)
    np.testing.assert_array_equal(np.bincount(ray, minlength=n), 2)
    # trimesh's numpy engine reports every face at a corner or edge.
    _, ray_r = numpy_engine.intersects_id(origins, directions)
    assert np.all(np.bincount(ray_r, minlength=n) >= 2)
    assert np.bincount(ray_r, minlength=n).sum() > 2 * n


@pytest.mark.xla_numerics
def test_cylinder_axis_rays_hit_exactly_twice(engines):
    mesh, ours, _ = engines["cylinder"]
    sections = 16
    radius = np.concatenate([[0.0], np.linspace(0.05, 0.95, 7)])  # apothem 0.98
    # Angles on the cap fan's radial edges and between them.
    angle = np.arange(2 * sections) * np.pi / sections
    r, a = np.meshgrid(radius, angle)
    x, y = (r * np.cos(a)).ravel(), (r * np.sin(a)).ravel()
    n = x.size
    origins = np.column_stack([x, y, np.full(n, -5.0)])
    up = np.tile([0, 0, 1.0], (n, 1))
    for o, d in ((origins, up), (origins * [1, 1, -1], -up)):
        tri, ray, loc = ours.intersects_id(o, d, return_locations=True)
        np.testing.assert_array_equal(np.bincount(ray, minlength=n), 2)
        np.testing.assert_allclose(np.sort(loc[:, 2].reshape(n, 2), axis=1),
                                   np.tile([-1.0, 1.0], (n, 1)), atol=1e-12)


@pytest.mark.xla_numerics
def test_single_ray_same_as_in_batch(engines):
    mesh, ours, _ = engines["fandisk"]
    origins, directions = random_rays(mesh, 64, seed=4)
    first = ours.intersects_first(origins, directions)
    tri, ray = ours.intersects_id(origins, directions)
    for i in (0, 7, 31, 63):
        assert ours.intersects_first(origins[i:i + 1], directions[i:i + 1])[0] == first[i]
        tri_i, ray_i = ours.intersects_id(origins[i:i + 1], directions[i:i + 1])
        np.testing.assert_array_equal(tri_i, tri[ray == i])
        np.testing.assert_array_equal(ray_i, 0)


@pytest.mark.xla_numerics
def test_contains_sphere_ground_truth(engines):
    mesh, ours, _ = engines["icosphere"]
    rng = np.random.default_rng(5)
    dirs = rng.normal(size=(200, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    radius = np.concatenate([rng.uniform(0, 0.9, 100), rng.uniform(1.01, 2.0, 100)])
    points = dirs * radius[:, None]
    inside = ours.contains_points(points)
    assert inside.dtype == bool and inside.shape == (200,)
    np.testing.assert_array_equal(inside, radius < 1)
    # mesh.contains routes to mesh.ray.
    copy = mesh.copy()
    copy.ray = RayMeshIntersector(copy)
    np.testing.assert_array_equal(copy.contains(points), radius < 1)
    # Vertices (on the surface) count as inside.
    assert np.all(ours.contains_points(mesh.vertices[:40]))


def winding_number(mesh, points):
    """Generalized winding number in float64 (Van Oosterom and Strackee's solid angle)."""
    tri = mesh.triangles[None] - points[:, None, None, :]  # (P, F, 3, 3)
    a, b, c = tri[:, :, 0], tri[:, :, 1], tri[:, :, 2]
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    num = np.einsum("pfk,pfk->pf", a, np.cross(b, c))
    den = (la * lb * lc + np.einsum("pfk,pfk->pf", a, b) * lc + np.einsum("pfk,pfk->pf", b, c) * la
           + np.einsum("pfk,pfk->pf", c, a) * lb)
    return np.arctan2(num, den).sum(axis=1) / (2 * np.pi)


@pytest.mark.xla_numerics
def test_contains_where_the_first_ray_meets_vertices_and_edges(engines):
    """Points whose first containment ray passes (to rounding) through a vertex or an
    edge midpoint; ground truth from the winding number."""
    from jaxcast.query import CONTAINS_DIRECTIONS

    mesh, ours, _ = engines["icosphere"]
    d = CONTAINS_DIRECTIONS[0] / np.linalg.norm(CONTAINS_DIRECTIONS[0])
    special = np.vstack([mesh.vertices, mesh.vertices[mesh.edges_unique].mean(axis=1)])[:120]
    points = np.vstack([special - 0.3 * d, special - 1.5 * d])[:256]
    truth = winding_number(mesh, points) > 0.5
    assert 0 < truth.sum() < truth.size
    np.testing.assert_array_equal(ours.contains_points(points), truth)


def test_cavity_is_outside(engines):
    mesh, ours, _ = engines["cavity"]
    points = np.array([[0.0, 0.0, 0.0], [0.1, -0.2, 0.3], [0.75, 0.0, 0.0], [0.0, -0.8, 0.1],
                       [1.5, 0.0, 0.0], [0.0, 0.0, -3.0]])
    np.testing.assert_array_equal(ours.contains_points(points), [False, False, True, True, False, False])
    # A ray from the cavity outwards crosses the inner wall and the outer wall.
    _, ray = ours.intersects_id(np.zeros((1, 3)), np.array([[1.0, 0.2, 0.1]]))
    assert ray.size == 2


def test_empty_inputs(engines):
    _, ours, _ = engines["box"]
    e = np.zeros((0, 3))
    tri, ray = ours.intersects_id(e, e)
    assert tri.shape == (0,) and ray.shape == (0,) and tri.dtype == ray.dtype == np.int64
    tri, ray, loc = ours.intersects_id(e, e, return_locations=True)
    assert loc.shape == (0, 3) and loc.dtype == np.float64
    loc, ray, tri = ours.intersects_location(e, e)
    assert loc.shape == (0, 3) and ray.shape == (0,) and tri.shape == (0,)
    assert ours.intersects_first(e, e).shape == (0,) and ours.intersects_first(e, e).dtype == np.int64
    assert ours.intersects_any(e, e).shape == (0,) and ours.intersects_any(e, e).dtype == bool
    assert ours.contains_points(e).shape == (0,)
    # Rays that miss everything: empty hit lists, -1 and False.
    o, d = np.array([[10.0, 10, 10]]), np.array([[1.0, 0, 0]])
    tri, ray, loc = ours.intersects_id(o, d, return_locations=True)
    assert tri.shape == (0,) and loc.shape == (0, 3)
    assert ours.intersects_first(o, d).tolist() == [-1]
    assert ours.intersects_any(o, d).tolist() == [False]
    # A zero direction hits nothing (as in trimesh's engines).
    assert ours.intersects_first(np.zeros((1, 3)), np.zeros((1, 3))).tolist() == [-1]


def test_max_hits_and_retrace_of_full_rays():
    """Rays through 20 parallel plates need more than the first 8 hit slots."""
    plates = [trimesh.creation.box(extents=(2, 2, 0.01)).apply_translation([0, 0, z])
              for z in np.arange(20) * 0.1]
    mesh = trimesh.util.concatenate(plates)
    ours = RayMeshIntersector(mesh)
    o, d = np.array([[0.1, 0.2, -1.0], [0.3, 0.1, 5.0]]), np.array([[0, 0, 1.0], [0.01, 0, -1]])
    tri, ray = ours.intersects_id(o, d)
    np.testing.assert_array_equal(np.bincount(ray), [40, 40])
    tri, ray = ours.intersects_id(o, d, max_hits=5)
    np.testing.assert_array_equal(np.bincount(ray), [5, 5])
    _, ray, loc = ours.intersects_id(o, d, max_hits=12, return_locations=True)
    np.testing.assert_array_equal(np.bincount(ray), [12, 12])
    np.testing.assert_allclose(loc[:12, 2], np.repeat(np.arange(6) * 0.1, 2) + np.tile([-0.005, 0.005], 6),
                               atol=1e-9)


def test_multiple_hits_memory_is_bounded_by_the_hits(engines, monkeypatch):
    """65,536 rays, an eighth of them through the box: ``intersects_id`` (``max_hits``
    100) allocates a small fraction of dense ``(n, max_hits)`` float64 and int64 slots
    (1,600 bytes per ray), and reports each crossing ray's two faces, bottom first.
    Chunks of ``SMALLEST_CHUNK`` rays: the program the other tests compile."""
    import tracemalloc

    import jaxcast.trimesh

    monkeypatch.setattr(jaxcast.trimesh, "CHUNK", jaxcast.trimesh.SMALLEST_CHUNK)
    mesh, ours, _ = engines["box"]  # extents (1, 2, 3), centred at the origin
    n = 1 << 16
    rng = np.random.default_rng(5)
    xy = rng.uniform(-2, 2, (n, 2))
    # Keep rays off the box's side faces (at |x| = 0.5, |y| = 1) by 1e-3.
    for axis, half in ((0, 0.5), (1, 1.0)):
        near = np.abs(np.abs(xy[:, axis]) - half) < 1e-3
        xy[near, axis] += np.sign(xy[near, axis]) * 2e-3
    origins = np.column_stack([xy, np.full(n, -5.0)])
    directions = np.tile([0.0, 0.0, 1.0], (n, 1))
    tracemalloc.start()
    try:
        tri, ray = ours.intersects_id(origins, directions, max_hits=100)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 200 * n, f"{peak / n:.0f} bytes per ray"
    through = (np.abs(xy[:, 0]) < 0.5) & (np.abs(xy[:, 1]) < 1.0)
    np.testing.assert_array_equal(ray, np.repeat(np.flatnonzero(through), 2))
    normals_z = mesh.face_normals[tri, 2]
    assert np.all(normals_z[0::2] < -0.99) and np.all(normals_z[1::2] > 0.99)


def test_bvh_cached_and_rebuilt_when_mesh_changes():
    mesh = trimesh.creation.box()
    ours = RayMeshIntersector(mesh)
    o, d = np.array([[0.0, 0.0, -5.0]]), np.array([[0, 0, 1.0]])
    _, _, loc = ours.intersects_id(o, d, multiple_hits=False, return_locations=True)
    bvh = ours._accel["bvh"]
    ours.intersects_first(o, d)
    assert ours._accel["bvh"] is bvh
    mesh.vertices = mesh.vertices * 2
    _, _, loc2 = ours.intersects_id(o, d, multiple_hits=False, return_locations=True)
    assert ours._accel["bvh"] is not bvh
    np.testing.assert_allclose(loc[0, 2], -0.5)
    np.testing.assert_allclose(loc2[0, 2], -1.0)


def test_bad_input_names_the_argument(engines):
    _, ours, _ = engines["box"]
    good = np.zeros((2, 3))
    with pytest.raises(ValueError, match="ray_origins"):
        ours.intersects_first(np.zeros((2, 2)), good)
    with pytest.raises(ValueError, match="ray_directions"):
        ours.intersects_id(good, np.full((2, 3), np.nan))
    with pytest.raises(ValueError, match="same shape"):
        ours.intersects_any(good, np.ones((3, 3)))
    with pytest.raises(ValueError, match="max_hits"):
        ours.intersects_id(good, np.ones((2, 3)), max_hits=0)
    with pytest.raises(ValueError, match="points"):
        ours.contains_points(np.zeros((2, 4)))
    with pytest.raises(ValueError, match="points"):
        ours.contains_points(np.array([[np.inf, 0, 0]]))
    with pytest.raises(ValueError, match="mesh"):
        RayMeshIntersector(np.zeros((3, 3)))


def test_module_does_not_shadow_trimesh():
    import importlib

    import jaxcast.trimesh as ours_module

    assert importlib.import_module("trimesh") is trimesh
    assert trimesh.__file__ != ours_module.__file__
    assert hasattr(trimesh, "Trimesh")


# --- jaxcast as trimesh's engine: install(), primitives, copies, pickles, edits -------
# Meshes here share face counts with the fixtures above where they can (Sphere with the
# icosphere, Cylinder with the cylinder, Box with the box), so their BVHs have the same
# shapes and reuse the compiled programs; every call traces at most 256 rays.


def numpy_engine(mesh):
    """trimesh's numpy engine on a new mesh of the same vertices and faces: none of the
    mesh's caches (an unpickled mesh's cached R-tree answers no query in trimesh)."""
    return NumpyEngine(trimesh.Trimesh(np.array(mesh.vertices), np.array(mesh.faces), process=False))


def assert_matches_numpy_engine(mesh, seed, n=96):
    """``mesh.ray`` (jaxcast) against a fresh trimesh numpy engine on the same mesh:
    which rays hit, and every crossing's distance (the numpy engine's duplicates at
    edges merged)."""
    assert isinstance(mesh.ray, RayMeshIntersector)
    origins, directions = random_rays(mesh, n, seed=seed)
    _, ray, loc = mesh.ray.intersects_id(origins, directions, multiple_hits=True, return_locations=True)
    _, ray_r, loc_r = numpy_engine(mesh).intersects_id(origins, directions, multiple_hits=True,
                                                       return_locations=True)
    assert ray.size > n // 4
    ours_t = per_ray_distances(origins, directions, ray, loc, n)
    ref_t = per_ray_distances(origins, directions, ray_r, loc_r, n, merge=1e-9 * mesh.scale)
    for i in range(n):
        assert ours_t[i].size == ref_t[i].size, f"ray {i}: {ours_t[i]} vs {ref_t[i]}"
        np.testing.assert_allclose(ours_t[i], ref_t[i], rtol=1e-5, atol=1e-6 * mesh.scale)


def assert_contains_matches_numpy_engine(mesh, seed, n=200):
    """``mesh.contains`` (routed to jaxcast) against the numpy engine, on random points
    in the bounding box not within ``1e-3 * scale`` of the surface (closest points by
    trimesh's R-tree query, which casts no rays)."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(*(mesh.bounds + [[-0.1], [0.1]] * mesh.extents), size=(n, 3))
    _, distance, _ = trimesh.proximity.closest_point(mesh, points)
    points = points[distance > 1e-3 * mesh.scale]
    expected = numpy_engine(mesh).contains_points(points)
    assert 0 < expected.sum() < expected.size
    np.testing.assert_array_equal(mesh.contains(points), expected)


PRIMITIVES = {
    "Box": lambda: trimesh.primitives.Box(extents=(1.0, 2.0, 0.5)),
    "Sphere": lambda: trimesh.primitives.Sphere(radius=0.7, subdivisions=2),
    "Cylinder": lambda: trimesh.primitives.Cylinder(radius=0.5, height=2.0, sections=16),
    "Capsule": lambda: trimesh.primitives.Capsule(radius=0.5, height=2.0, sections=8),
}


def test_install_makes_jaxcast_the_engine_of_new_meshes():
    from trimesh.ray import ray_triangle

    import jaxcast.trimesh as jt

    default = type(trimesh.creation.box().ray)
    assert not jt.is_installed() and default is not RayMeshIntersector
    before = trimesh.creation.box()
    with jt.installed():
        assert jt.is_installed()
        jt.install()  # a second call changes nothing
        made = [trimesh.creation.box(), trimesh.creation.box(use_embree=False),
                trimesh.creation.icosphere(), trimesh.Trimesh(), before.copy(),
                *[make() for make in PRIMITIVES.values()]]
        for mesh in made:
            assert type(mesh.ray) is RayMeshIntersector and mesh.ray.mesh is mesh
        assert type(before.ray) is default  # meshes made before keep their engine
        # Named directly, trimesh's engines are still trimesh's.
        assert ray_triangle.RayMeshIntersector is NumpyEngine
        assert type(NumpyEngine(before)) is NumpyEngine
        with jt.installed():  # nested: leaves it installed
            pass
        assert jt.is_installed()
    assert not jt.is_installed()
    assert type(trimesh.creation.box().ray) is default
    assert all(type(mesh.ray) is RayMeshIntersector for mesh in made)
    jt.uninstall()  # when not installed: nothing to do
    jt.install()
    try:
        assert type(trimesh.primitives.Box().ray) is RayMeshIntersector
    finally:
        jt.uninstall()
    assert type(trimesh.primitives.Box().ray) is default


@pytest.fixture(scope="module")
def installed_primitives():
    import jaxcast.trimesh as jt

    with jt.installed():
        return {name: make() for name, make in PRIMITIVES.items()}


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in ("Cylinder", "Capsule")
                                  else n for n in PRIMITIVES])
def test_primitives_match_numpy_engine(installed_primitives, name):
    """trimesh builds a primitive's engine before the primitive has vertices: jaxcast's
    engine reads the mesh only at its first query."""
    mesh = installed_primitives[name]
    assert_matches_numpy_engine(mesh, seed=10)
    assert_contains_matches_numpy_engine(mesh, seed=11)


def test_bounding_box_copy_and_scene_use_jaxcast():
    import jaxcast.trimesh as jt

    with jt.installed():
        sphere = trimesh.creation.icosphere(subdivisions=2)
        sphere.apply_translation([0.3, -0.2, 0.1])
        box = sphere.bounding_box  # a Box primitive, built lazily
        copy = sphere.copy()
        scene = trimesh.Scene({"sphere": sphere,
                               "cylinder": trimesh.creation.cylinder(radius=0.5, height=2.0,
                                                                     sections=16)})
        scene.graph.update("cylinder", matrix=trimesh.transformations.translation_matrix([2.5, 0, 0]))
        combined = scene.to_mesh()
    assert type(box).__name__ == "Box"
    np.testing.assert_allclose(box.bounds, sphere.bounds)
    assert_matches_numpy_engine(box, seed=12)
    assert copy.ray is not sphere.ray and copy.ray.mesh is copy
    assert_matches_numpy_engine(copy, seed=13)
    for mesh in scene.geometry.values():
        assert isinstance(mesh.ray, RayMeshIntersector) and mesh.ray.mesh is mesh
    assert len(combined.faces) == 320 + 64
    assert_matches_numpy_engine(combined, seed=14)
    # A camera's rays through the scene, as in trimesh's ray-tracing example.
    scene.set_camera(resolution=(12, 8), fov=(60, 45))  # frames the whole scene
    origins, directions, _ = scene.camera_rays()
    first = combined.ray.intersects_first(origins, directions)
    reference = numpy_engine(combined).intersects_first(origins, directions)
    assert (first >= 0).sum() > 10
    np.testing.assert_array_equal(first >= 0, reference >= 0)


def test_pickled_meshes_keep_a_working_engine():
    import pickle

    import jaxcast.trimesh as jt

    with jt.installed():
        box = trimesh.primitives.Box(extents=(1.0, 2.0, 0.5))
        sphere = trimesh.creation.icosphere(subdivisions=2)
    fresh = pickle.loads(pickle.dumps(box))  # before any query: nothing built yet
    assert type(fresh).__name__ == "Box" and fresh.ray.mesh is fresh
    assert_matches_numpy_engine(fresh, seed=15)
    assert_matches_numpy_engine(sphere, seed=16)  # builds and caches the BVH
    restored = pickle.loads(pickle.dumps(sphere))
    assert restored.ray.mesh is restored and "_accel" not in restored.ray._cache.cache
    assert_matches_numpy_engine(restored, seed=16)


def test_results_follow_mesh_edits():
    """Edits after the first query: moved vertices, removed faces, flipped faces, a
    primitive's new parameters; each checked against a numpy engine on the edited mesh."""
    import jaxcast.trimesh as jt

    with jt.installed():
        sphere = trimesh.creation.icosphere(subdivisions=2)
        box = trimesh.primitives.Box(extents=(1.0, 2.0, 0.5))
    assert_matches_numpy_engine(sphere, seed=17)
    engine = sphere.ray
    sphere.apply_translation([0.5, 0.0, -0.25])
    sphere.apply_scale(1.5)
    assert sphere.ray is engine
    assert_matches_numpy_engine(sphere, seed=17)
    assert_contains_matches_numpy_engine(sphere, seed=18)
    sphere.vertices = sphere.vertices * [1.0, 0.5, 1.0]  # assign new vertices
    assert_matches_numpy_engine(sphere, seed=19)
    # Faces removed (an open mesh): rays through the hole cross once fewer.
    keep = sphere.triangles_center[:, 2] < sphere.centroid[2] + 0.5
    sphere.update_faces(keep)
    assert len(sphere.faces) < 320
    assert_matches_numpy_engine(sphere, seed=20)
    # Faces replaced by themselves reversed: same crossings, flipped normals.
    o, d = np.array([[0.5, 0.0, -5.0]]), np.array([[0.0, 0.0, 1.0]])
    tri, _ = sphere.ray.intersects_id(o, d, multiple_hits=False)
    np.testing.assert_array_less(sphere.face_normals[tri, 2], 0.0)
    sphere.faces = sphere.faces[:, ::-1]
    tri2, _ = sphere.ray.intersects_id(o, d, multiple_hits=False)
    np.testing.assert_array_less(0.0, sphere.face_normals[tri2, 2])
    assert_matches_numpy_engine(sphere, seed=20)
    # A primitive whose parameters change rebuilds its mesh, and jaxcast follows.
    assert_matches_numpy_engine(box, seed=21)
    box.primitive.extents = (2.0, 0.5, 1.0)
    box.primitive.transform = trimesh.transformations.rotation_matrix(0.3, [1, 1, 0])
    np.testing.assert_allclose(box.volume, 1.0)
    assert_matches_numpy_engine(box, seed=21)
    assert_contains_matches_numpy_engine(box, seed=22)
