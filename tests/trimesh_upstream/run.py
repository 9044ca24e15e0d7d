"""Run trimesh's own ray tests with jaxcast as every ray engine of trimesh.

    python tests/trimesh_upstream/run.py                      # jaxcast as the engine
    python tests/trimesh_upstream/run.py --engine trimesh     # trimesh's own engines
    python tests/trimesh_upstream/run.py --trimesh-source DIR # trimesh's own models
    python tests/trimesh_upstream/run.py -- -k contains -x    # arguments after -- go to pytest

Downloads the source distribution of the installed trimesh version with pip (or takes
``--sdist FILE``), copies its ``tests/test_ray.py`` and ``tests/test_ray_upstream.py``
into a temporary folder with this folder's ``generic.py`` (the helper those tests
import) and ``upstream_conftest.py`` (as ``conftest.py``: it installs jaxcast), and runs
pytest there. Exits with pytest's status.

trimesh's source distribution has neither ``tests/generic.py`` nor the ``models/`` and
``tests/data/`` those tests read. With ``--trimesh-source`` pointing at a trimesh
source checkout (of the same version) they come from there; without it the runner
writes stand-ins: meshes of the same names and the shapes the tests assume, made with
trimesh (see :func:`write_stand_ins`), and a ``ray_data.json`` of rays through them.
"""

from __future__ import annotations

import argparse
import gzip
import io
import json
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile

import numpy as np
import trimesh

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
TEST_FILES = ("test_ray.py", "test_ray_upstream.py")


def download_sdist(version: str, dest: str) -> str:
    subprocess.run([sys.executable, "-m", "pip", "download", "--quiet", "--no-deps",
                    "--no-binary", ":all:", f"trimesh=={version}", "-d", dest], check=True)
    (name,) = [f for f in os.listdir(dest) if f.startswith("trimesh-") and f.endswith(".tar.gz")]
    return os.path.join(dest, name)


def extract_tests(sdist: str, dest: str) -> None:
    with tarfile.open(sdist) as tar:
        for member in tar.getmembers():
            parts = member.name.split("/")
            if len(parts) == 3 and parts[1] == "tests" and parts[2] in TEST_FILES:
                with tar.extractfile(member) as src, open(os.path.join(dest, parts[2]), "wb") as dst:
                    dst.write(src.read())
    missing = [f for f in TEST_FILES if not os.path.exists(os.path.join(dest, f))]
    if missing:
        raise SystemExit(f"{sdist} has no tests/{', tests/'.join(missing)}")


def _grid_solid(filled: np.ndarray) -> trimesh.Trimesh:
    """The closed surface of a union of unit voxels (``filled[i, j, k]``): every voxel
    face with an empty neighbour, as two triangles, vertices merged (watertight)."""
    quads = {  # axis, side -> corners of the face (counter-clockwise seen from outside)
        (0, 1): [(1, 0, 0), (1, 1, 0), (1, 1, 1), (1, 0, 1)],
        (0, 0): [(0, 0, 0), (0, 0, 1), (0, 1, 1), (0, 1, 0)],
        (1, 1): [(0, 1, 0), (0, 1, 1), (1, 1, 1), (1, 1, 0)],
        (1, 0): [(0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1)],
        (2, 1): [(0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)],
        (2, 0): [(0, 0, 0), (0, 1, 0), (1, 1, 0), (1, 0, 0)],
    }
    padded = np.pad(filled, 1)
    vertices, faces = [], []
    for i, j, k in np.argwhere(filled):
        for (axis, side), corners in quads.items():
            n = np.array([i, j, k]) + 1
            n[axis] += 1 if side else -1
            if padded[tuple(n)]:
                continue
            base = len(vertices)
            vertices.extend(np.array(corners) + (i, j, k))
            faces.extend([[base, base + 1, base + 2], [base, base + 2, base + 3]])
    mesh = trimesh.Trimesh(np.array(vertices, float), np.array(faces))
    mesh.merge_vertices()
    return mesh


def write_stand_ins(models: str, data: str, seed: int = 0) -> None:
    """Stand-ins for the models trimesh's ray tests load, and their ``ray_data.json``.

    * ``unit_cube.STL``: the unit cube centred at the origin.
    * ``unit_sphere.STL``: a unit icosphere.
    * ``7_8ths_cube.stl``: the cube [-10, 10]^3 less the octant [0, 10]^3 (the points
      of ``test_on_edge`` lie on its inner edges' planes: inside but for the first).
    * ``teapot.stl``: an open (not watertight) surface: a sphere of radius 10 with a
      cap cut off.
    * ``featuretype.STL``: a CAD-like part with sharp edges: this repository's fandisk.
    """
    os.makedirs(models, exist_ok=True)
    os.makedirs(data, exist_ok=True)
    notch = np.ones((2, 2, 2), bool)
    notch[1, 1, 1] = False
    seven_eighths = _grid_solid(notch)
    seven_eighths.apply_scale(10.0)
    seven_eighths.apply_translation([-10.0, -10.0, -10.0])
    teapot = trimesh.creation.uv_sphere(radius=10.0, count=[16, 16])
    teapot.update_faces(teapot.triangles_center[:, 2] < 8.0)
    with gzip.open(os.path.join(REPO, "jaxcast", "data", "fandisk.obj.gz"), "rb") as f:
        fandisk = trimesh.load(io.BytesIO(f.read()), file_type="obj")
    meshes = {
        "unit_cube.STL": trimesh.creation.box(),
        "unit_sphere.STL": trimesh.creation.icosphere(subdivisions=2),
        "7_8ths_cube.stl": seven_eighths,
        "teapot.stl": teapot,
        "featuretype.STL": fandisk,
    }
    rng = np.random.default_rng(seed)
    rays, load_kwargs = {}, []
    for name, mesh in meshes.items():
        mesh.export(os.path.join(models, name))
        center, radius = mesh.bounds.mean(axis=0), float(np.linalg.norm(mesh.extents))
        origins = center + rng.normal(size=(64, 3)) * radius
        targets = center + rng.uniform(-0.6, 0.6, size=(64, 3)) * mesh.extents
        rays[name] = {"ray_origins": origins.tolist(), "ray_directions": (targets - origins).tolist()}
        # The same rays on the mesh loaded with each engine trimesh picks: hits must agree.
        load_kwargs += [{"file_name": name}, {"file_name": name, "use_embree": False}]
    with open(os.path.join(data, "ray_data.json"), "w") as f:
        json.dump({"load_kwargs": load_kwargs, "rays": rays}, f)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--engine", choices=("jaxcast", "trimesh"), default="jaxcast")
    parser.add_argument("--sdist", help="trimesh source distribution (.tar.gz); default: pip download")
    parser.add_argument("--trimesh-source", help="a trimesh source checkout: its models/ and tests/data/")
    parser.add_argument("--keep", help="work in this folder and keep it (default: a temporary one)")
    parser.add_argument("pytest_args", nargs="*", help="more pytest arguments (after --)")
    args = parser.parse_args(argv)

    work = args.keep or tempfile.mkdtemp(prefix="jaxcast-trimesh-upstream-")
    os.makedirs(work, exist_ok=True)
    try:
        tests = os.path.join(work, "tests")
        os.makedirs(tests, exist_ok=True)
        sdist = args.sdist or download_sdist(trimesh.__version__, work)
        extract_tests(sdist, tests)
        shutil.copy(os.path.join(HERE, "generic.py"), os.path.join(tests, "generic.py"))
        shutil.copy(os.path.join(HERE, "upstream_conftest.py"), os.path.join(tests, "conftest.py"))
        with open(os.path.join(work, "pytest.ini"), "w") as f:
            f.write("[pytest]\n")
        env = dict(os.environ, JAXCAST_UPSTREAM_ENGINE=args.engine)
        if args.trimesh_source:
            env["TRIMESH_MODELS"] = os.path.join(os.path.abspath(args.trimesh_source), "models")
            env["TRIMESH_TEST_DATA"] = os.path.join(os.path.abspath(args.trimesh_source), "tests", "data")
        else:
            env["TRIMESH_MODELS"] = os.path.join(work, "models")
            env["TRIMESH_TEST_DATA"] = os.path.join(work, "data")
            write_stand_ins(env["TRIMESH_MODELS"], env["TRIMESH_TEST_DATA"])
        # This checkout's jaxcast first, whatever is installed.
        env["PYTHONPATH"] = os.pathsep.join([REPO] + [p for p in [env.get("PYTHONPATH")] if p])
        cmd = [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-q", "-rfEs",
               *[os.path.join(tests, f) for f in TEST_FILES], *args.pytest_args]
        return subprocess.run(cmd, cwd=work, env=env).returncode
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
