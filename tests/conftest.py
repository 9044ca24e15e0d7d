"""Shared fixtures, the accelerator registry, and the no-silent-skip rule.

Compiles are the slow part of this suite on small machines (see ``TEST_XLA_FLAGS``),
so meshes, accelerators and ray batches are built once per session and tests reuse the
same shapes (a jitted query compiles once per accelerator layout and ray count). Every
test module takes its meshes, rays and references from here and from
:mod:`jaxcast.testing`; none defines its own.

**Adding an accelerator** to the contract suite (``test_contract.py``) is one line in
:data:`ACCELERATORS`: a name and a builder from a :class:`jaxcast.Mesh`. The contract
then runs every query against the float64 reference on it, checks empty and one-ray
batches, refit and gradients, and asks for a NumPy structural check of its build.

**Skips.** A skipped test is a failure unless its reason starts with one of
:data:`ALLOWED_SKIPS` (optional peers that are not installed). So a crash that a test
turns into a skip, or a dependency missing from the ``test`` extra, cannot leave the
suite green.
"""

from __future__ import annotations

import atexit
import os
import platform
import shutil
import tempfile
from typing import NamedTuple

# XLA's CPU compiler spends most of this suite's time, nearly all of it in LLVM. For the
# tests only: legacy loop emitters, LLVM without optimization (XLA's own HLO passes all
# still run) and (on x86) 128-bit SSE4.2 code instead of AVX2. The suite's programs are
# many, small and brief, so compiling faster gains more than running slower costs
# (measured in benchmarks/README.md, "The test suite's XLA options"). Set
# JAXCAST_TEST_XLA_DEFAULTS=1 to run the suite with XLA's defaults.
TEST_XLA_FLAGS = ("--xla_cpu_use_fusion_emitters=false --xla_llvm_disable_expensive_passes=true"
                  " --xla_backend_optimization_level=0")
if platform.machine().lower() in ("x86_64", "amd64"):
    TEST_XLA_FLAGS += " --xla_cpu_max_isa=SSE4_2"
if not os.environ.get("JAXCAST_TEST_XLA_DEFAULTS"):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()

# One compilation cache per test run, shared by the pytest-xdist workers (they inherit
# the variable from the process that starts them), so a program two workers need is
# compiled once. Removed when that process exits; never reused by a later run.
if "JAXCAST_TEST_COMPILE_CACHE" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="jaxcast-test-compile-cache-")
    os.environ["JAXCAST_TEST_COMPILE_CACHE"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)

# pytest-xdist already runs one worker per core: eager queries split over threads inside
# each worker would only oversubscribe the cores (tests/test_threads.py sets its own).
os.environ.setdefault("JAXCAST_NUM_THREADS", "1")

import jax  # noqa: E402  (after XLA_FLAGS: XLA reads them when JAX starts)

jax.config.update("jax_compilation_cache_dir", os.environ["JAXCAST_TEST_COMPILE_CACHE"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)

import numpy as np
import pytest
import trimesh

import jaxcast as jc
from jaxcast._shapes import batch_bucket
from jaxcast.testing import brute_force, float64_inputs, load_trimesh, random_rays, random_soup

N_RAYS = 1024  # one ray count for most tests, so compiled programs are shared

# name -> builder from a jc.Mesh. BSP casting is slow on big meshes: the contract runs
# every accelerator on small meshes only.
ACCELERATORS = [
    ("bvh", lambda mesh: jc.BVH.build(mesh, leaf_size=4)),
    ("brute", lambda mesh: jc.BruteForce.build(mesh)),
    ("grid", lambda mesh: jc.Grid.build(mesh, resolution=None)),
    ("octree", lambda mesh: jc.Octree.build(mesh, max_depth=None, leaf_size=8)),
    ("bsp", lambda mesh: jc.BSP.build(np.asarray(mesh.vertices)[np.asarray(mesh.faces)])),
]

# The contract suite's scene and batch size (test_contract.py). Other tests that run
# ray queries on it in batches of CONTRACT_CHUNK, with per-ray tmin and tmax as the
# contract's rays have, use the contract's compiled programs.
CONTRACT_CHUNK = batch_bucket(1)  # a batch of one ray pads to it


def two_spheres():
    """Two interpenetrating bumpy icospheres (2 x 320 faces), ``(vertices, faces)``:
    each closed, together non-convex, with triangles crossing each other along the
    intersection curve."""
    tm = trimesh.creation.icosphere(subdivisions=2)
    rng = np.random.default_rng(3)
    parts = []
    for center in ([-0.45, 0.0, 0.0], [0.5, 0.2, 0.1]):
        bumpy = tm.vertices * (1 + 0.15 * rng.uniform(size=(len(tm.vertices), 1)))
        parts.append(bumpy * 0.8 + center)
    return np.concatenate(parts), np.concatenate([tm.faces, tm.faces + len(tm.vertices)])


def chunked_rays(origins, directions):
    """``jc.Rays`` of CONTRACT_CHUNK rays each (the last padded with copies of the first
    ray), with per-ray ``tmin = 0, tmax = inf`` float32, as the contract's batches are,
    and the number of real rays in each."""
    o = np.asarray(origins, np.float32)
    d = np.asarray(directions, np.float32)
    out = []
    for s in range(0, len(o), CONTRACT_CHUNK):
        k = min(CONTRACT_CHUNK, len(o) - s)
        oc = np.concatenate([o[s:s + k], np.repeat(o[:1], CONTRACT_CHUNK - k, axis=0)])
        dc = np.concatenate([d[s:s + k], np.repeat(d[:1], CONTRACT_CHUNK - k, axis=0)])
        out.append((jc.Rays(oc, dc, tmin=np.zeros(CONTRACT_CHUNK, np.float32),
                            tmax=np.full(CONTRACT_CHUNK, np.inf, np.float32)), k))
    return out


# Skip reasons that may pass: peers the suite compares with when they are installed,
# outside the package's ``test`` extra. Anything else skipped fails the run.
ALLOWED_SKIPS = (
    "optional peer not installed:",
    "could not import 'open3d'",
)


def _forbid_unexpected_skip(report) -> None:
    if not report.skipped or hasattr(report, "wasxfail"):
        return
    reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
    reason = reason.removeprefix("Skipped: ")
    if not reason.startswith(ALLOWED_SKIPS):
        report.outcome = "failed"
        report.longrepr = (f"unexpected skip: {reason!r}. A skip is allowed only for reasons "
                           f"starting with one of {ALLOWED_SKIPS} (tests/conftest.py)")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    _forbid_unexpected_skip(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    _forbid_unexpected_skip(outcome.get_result())


# Modules whose tests run longest (a subprocess of its own, edge-sampled renders against
# finite differences, every query on several thread counts): collected first, so that
# pytest-xdist's workers start on them and the run ends on short tests, not with one
# worker idle while the other finishes a long one. Whole modules keep their order (and
# their module fixtures).
LONG_MODULES_FIRST = ("test_sharding.py", "test_visibility_gradients.py", "test_threads.py",
                      "test_instances.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: k for k, name in enumerate(LONG_MODULES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: order kept within


@pytest.fixture(scope="session")
def fandisk_tm() -> trimesh.Trimesh:
    return load_trimesh("fandisk")


@pytest.fixture(scope="session")
def fandisk(fandisk_tm) -> jc.Mesh:
    return jc.Mesh.from_trimesh(fandisk_tm)


@pytest.fixture(scope="session")
def fandisk_bvh(fandisk) -> jc.BVH:
    return jc.BVH.build(fandisk)


@pytest.fixture(scope="session")
def fandisk_brute(fandisk) -> jc.BruteForce:
    return jc.BruteForce.build(fandisk)


@pytest.fixture(scope="session")
def fandisk_rays(fandisk):
    lo, hi = fandisk.bounds()
    return random_rays(np.random.default_rng(1), lo, hi, N_RAYS)


@pytest.fixture(scope="session")
def soup():
    """A random triangle soup (overlapping, intersecting triangles)."""
    vertices, faces = random_soup(np.random.default_rng(7), 300)
    return jc.Mesh(vertices, faces)


@pytest.fixture(scope="session")
def soup_rays(soup):
    lo, hi = soup.bounds()
    return random_rays(np.random.default_rng(8), lo, hi, N_RAYS, target_spread=0.4)


# --- which rays float32 may answer differently from float64 --------------------------
EPS32 = float(np.finfo(np.float32).eps)


def rounded(x) -> np.ndarray:
    """``x`` rounded to float32, as float64: the input a float32 query sees, for the
    float64 references."""
    return np.asarray(x, np.float32).astype(np.float64)


AMBIGUITY_ULPS = 8  # rounding bounds below, in units of eps32 times the magnitudes involved
# Two crossings closer than this (in eps32 times the coordinate scale, per side) may be
# merged by all_hits' dedup rule (DEDUP_ULPS in jaxcast.query.accumulators): twice it.
DEDUP_ULPS = 32


class Ambiguity(NamedTuple):
    """What :func:`float32_ambiguity` finds per ray."""

    closest: np.ndarray
    crossings: np.ndarray
    t_tol: np.ndarray
    t_tol_all: np.ndarray


def float32_ambiguity(vertices, faces, origins, directions, tmin=0.0, tmax=np.inf, *,
                      coord_scale=0.0, ulps=AMBIGUITY_ULPS, chunk=1 << 18):
    """Rays whose answer float32 rounding may change, found in float64.

    For each ray and each triangle, the three edge functions ``d . ((b - o) x (c - o))``
    (unit ``d``) and the plane distance ``t`` are computed in float64 with a bound on
    what float32 evaluation of them may be off by: ``ulps * eps32`` times the
    magnitudes of the operands (for an edge function ``(p_b + p_c) (|b - o| + |c - o| +
    2 m)``, ``p`` the distance of a vertex from the ray's line; for ``t``, ``(max |v -
    o| + m) / |cos|``), ``m = coord_scale`` the size of the coordinates where the inputs
    were rounded to float32 (0 when the reference sees the float32 inputs themselves).

    A crossing is *sure* when every edge function has the same strict sign beyond its
    bound and ``t`` lies in ``[tmin, tmax]`` beyond its bound; *maybe* when the ray
    passes within the bound of an edge or vertex (no edge function excludes the
    triangle by more than its bound) or a sure crossing's ``t`` is within its bound of
    ``tmin`` or ``tmax``.

    Returns :class:`Ambiguity`, ``(N,)`` fields: ``closest``, the nearest crossing may
    differ (a maybe crossing no farther than the nearest sure one, or two sure crossings
    tied within their bounds there); ``crossings``, some crossing may differ (any maybe
    crossing, or two sure crossings closer than their bounds plus the all_hits dedup
    tolerance); ``t_tol`` and ``t_tol_all``, the bound on the nearest sure crossing's
    ``t`` and the largest over all sure crossings (0 where there is none), in units of
    the given directions.
    """
    v, f, o, d, tmin, tmax = float64_inputs(vertices, faces, origins, directions, tmin, tmax)
    n_rays = o.shape[0]
    length = np.linalg.norm(d, axis=1)
    unit = d / np.where(length > 0, length, 1)[:, None]
    m = float(coord_scale)
    tri = v[f]  # (F, 3, 3)
    centre = tri.mean(axis=1)
    radius = np.linalg.norm(tri - centre[:, None], axis=2).max(axis=1)
    # All-crossings dedup tolerance of jaxcast (per ray, in t units of d).
    dedup = DEDUP_ULPS * EPS32 * (np.abs(o).max(axis=1) + np.abs(v).max() + m) / np.maximum(
        np.abs(d).max(axis=1), 1e-300)
    rows, t_all, err_all, sure_all, maybe_all = [], [], [], [], []
    step = max(1, chunk // max(len(f), 1))
    for s in range(0, n_rays, step):
        oc, uc = o[s:s + step], unit[s:s + step]
        # Candidate pairs: the ray's line passes within a triangle's bounding sphere
        # (grown generously for the rounding bounds).
        rel = centre[None] - oc[:, None]
        perp = np.linalg.norm(np.cross(rel, uc[:, None]), axis=2)
        grow = 1e-3 * radius + 1e-4 * (np.linalg.norm(rel, axis=2) + m)
        r, c = np.nonzero(perp <= radius[None] + grow)
        r = r + s
        if not r.size:
            continue
        dn = unit[r]
        abc = tri[c] - o[r][:, None]  # (P, 3, 3) vertices relative to the origin
        dist = np.linalg.norm(abc, axis=2)  # (P, 3)
        p = np.linalg.norm(np.cross(abc, dn[:, None]), axis=2)  # distance from the line
        edges = []
        for i, j in ((1, 2), (2, 0), (0, 1)):
            e = np.einsum("pk,pk->p", dn, np.cross(abc[:, i], abc[:, j]))
            bound = ulps * EPS32 * (p[:, i] + p[:, j]) * (dist[:, i] + dist[:, j] + 2 * m)
            edges.append((e, bound))
        pos = np.all([e > b for e, b in edges], axis=0)
        neg = np.all([e < -b for e, b in edges], axis=0)
        can_pos = np.all([e >= -b for e, b in edges], axis=0)
        can_neg = np.all([e <= b for e, b in edges], axis=0)
        inside_sure = pos | neg
        inside_maybe = (can_pos | can_neg) & ~inside_sure
        nrm = np.cross(abc[:, 1] - abc[:, 0], abc[:, 2] - abc[:, 0])
        with np.errstate(divide="ignore", invalid="ignore"):
            nlen = np.linalg.norm(nrm, axis=1)
            ndot = np.einsum("pk,pk->p", nrm, dn)
            t_unit = np.einsum("pk,pk->p", nrm, abc[:, 0]) / ndot
            cos = np.abs(ndot) / nlen
            err_unit = ulps * EPS32 * (dist.max(axis=1) + m) / cos
            t = t_unit / length[r]
            err = err_unit / length[r]
            lo, hi = tmin[r], tmax[r]
            in_sure = (t >= lo + err) & (t <= hi - err)
            in_maybe = (t >= lo - err) & (t <= hi + err)
        ok = nlen > 0  # zero-area triangles are never hit
        sure = ok & inside_sure & in_sure
        maybe = ok & ((inside_maybe & in_maybe) | (inside_sure & in_maybe & ~in_sure))
        keep = sure | maybe
        rows.append(r[keep]), t_all.append(t[keep])
        err_all.append(err[keep]), sure_all.append(sure[keep]), maybe_all.append(maybe[keep])
    closest = np.zeros(n_rays, bool)
    crossings = np.zeros(n_rays, bool)
    t_tol = np.zeros(n_rays)
    t_tol_all = np.zeros(n_rays)
    if not rows:
        return Ambiguity(closest, crossings, t_tol, t_tol_all)
    r, t, err = np.concatenate(rows), np.concatenate(t_all), np.concatenate(err_all)
    sure, maybe = np.concatenate(sure_all), np.concatenate(maybe_all)
    # A maybe crossing whose t or bound is not finite (a ray nearly in the triangle's
    # plane) may lie anywhere along the ray.
    t_key = np.where(np.isfinite(t), t, -np.inf)
    t_low = np.where(np.isfinite(t) & np.isfinite(err), t - err, -np.inf)
    crossings[r[maybe]] = True
    order = np.lexsort((t_key, r))
    r, t_key, t_low, err, sure, maybe = (x[order] for x in (r, t_key, t_low, err, sure, maybe))
    # Nearest sure crossing per ray.
    first_sure = np.full(n_rays, np.inf)
    first_err = np.zeros(n_rays)
    idx = np.flatnonzero(sure)
    ray_first = np.unique(r[idx], return_index=True)
    first_sure[ray_first[0]] = t_key[idx[ray_first[1]]]
    first_err[ray_first[0]] = err[idx[ray_first[1]]]
    t_tol[:] = np.where(np.isfinite(first_sure), first_err, 0)
    np.maximum.at(t_tol_all, r[sure], err[sure])
    closest[r[maybe & (t_low <= first_sure[r] + first_err[r])]] = True
    # Ties between consecutive sure crossings of a ray.
    rs, ts, es = r[idx], t_key[idx], err[idx]
    same = rs[1:] == rs[:-1]
    gap = ts[1:] - ts[:-1]
    tied = same & (gap <= es[1:] + es[:-1] + 2 * dedup[rs[1:]])
    crossings[rs[1:][tied]] = True
    at_first = tied & (ts[:-1] == first_sure[rs[:-1]])
    closest[rs[1:][at_first & (gap <= es[1:] + es[:-1])]] = True
    return Ambiguity(closest, crossings, t_tol, t_tol_all)


def assert_closest_hits_match(hits, vertices, faces, origins, directions, tmin=0.0, tmax=np.inf,
                              *, coord_scale=0.0, min_clear=0.99):
    """``hits`` (a :func:`jaxcast.closest_hit` answer) equal the float64 brute force on
    every ray whose nearest crossing float32 cannot decide differently
    (:func:`float32_ambiguity`): hit or miss, the face, and ``t`` within its rounding
    bound. At least ``min_clear`` of the rays must be clear. Returns the clear mask and
    the reference ``(t, prim)``."""
    t_ref, p_ref, _, _ = brute_force(vertices, faces, origins, directions, tmin, tmax)
    amb = float32_ambiguity(vertices, faces, origins, directions, tmin, tmax,
                            coord_scale=coord_scale)
    clear, t_tol = ~amb.closest, amb.t_tol
    assert clear.mean() >= min_clear, f"only {clear.mean():.3f} of the rays are clear"
    prim, t = np.asarray(hits.prim), np.asarray(hits.t)
    wrong = np.flatnonzero(clear & (prim != p_ref))
    assert wrong.size == 0, (f"{wrong.size} of {clear.sum()} clear rays hit another face than the "
                             f"float64 reference (rays {wrong[:8]}: {prim[wrong[:8]]} vs {p_ref[wrong[:8]]})")
    both = clear & (p_ref >= 0)
    off = np.flatnonzero(both)
    off = off[~(np.abs(t[off] - t_ref[off]) <= t_tol[off])]
    assert off.size == 0, (f"{off.size} clear hits off the float64 t by more than their rounding "
                           f"bound (rays {off[:8]}: {t[off[:8]]} vs {t_ref[off[:8]]})")
    assert np.all(np.isinf(t[clear & (p_ref < 0)]))
    return clear, t_ref, p_ref
