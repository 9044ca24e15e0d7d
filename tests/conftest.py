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

import jax  # noqa: E402  (after XLA_FLAGS: XLA reads them when JAX starts)

jax.config.update("jax_compilation_cache_dir", os.environ["JAXCAST_TEST_COMPILE_CACHE"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)

import numpy as np
import pytest
import trimesh

import jaxcast as jc
from jaxcast.testing import load_trimesh, random_rays, random_soup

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
