"""Shared fixtures. Compiles are the slow part of this suite on small machines, so
meshes, accelerators and ray batches are built once per session and tests reuse the
same shapes (a jitted query compiles once per accelerator layout and ray count)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

import jaxcast as jc
from reference import load_trimesh, random_rays, random_soup

N_RAYS = 1024  # one ray count for most tests, so compiled programs are shared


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
