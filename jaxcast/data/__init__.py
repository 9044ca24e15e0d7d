"""The meshes shipped with jaxcast, by name::

    import jaxcast as jc
    mesh = jc.data.load("spot")            # a jc.Mesh
    path = jc.data.path("fandisk")         # the file, for trimesh, Open3D or a viewer

``NAMES`` lists them:

- ``"spot"``: Spot by Keenan Crane (5,856 triangles, CC0), the ``jaxcast render``
  scene. y up, facing -z, about one unit tall.
- ``"fandisk"``: Hugues Hoppe's CAD part (12,946 triangles, closed; sharp edges, long
  thin triangles).
- ``"rocker-arm"``: INRIA, via the AIM@SHAPE repository (20,088 triangles, closed).

All as collected by Alec Jacobson's common-3d-test-models, which names each original
source. The files are gzipped OBJ (``.obj.gz``); :func:`jaxcast.load` reads them, and
so does ``trimesh.load(path, file_type="obj")`` on the unpacked bytes.
"""

from __future__ import annotations

import os
from typing import Any

__all__ = ["NAMES", "DIR", "path", "load"]

#: The folder holding the shipped mesh files.
DIR = os.path.dirname(os.path.abspath(__file__))
#: Names of the shipped meshes, for :func:`path` and :func:`load`.
NAMES = ("spot", "fandisk", "rocker-arm")


def path(name: str) -> str:
    """The file of the shipped mesh ``name`` (one of :data:`NAMES`).

    Arguments:
      name: ``"spot"``, ``"fandisk"`` or ``"rocker-arm"``.

    Returns:
      The absolute path of ``<name>.obj.gz`` inside the installed package.

    Raises ``ValueError`` naming the known meshes for any other name.
    """
    if name not in NAMES:
        raise ValueError(f"name must be one of {', '.join(map(repr, NAMES))}, got {name!r}")
    return os.path.join(DIR, f"{name}.obj.gz")


def load(name: str, **kwargs: Any):
    """The shipped mesh ``name`` as a :class:`jaxcast.Mesh`: :func:`jaxcast.load` of
    :func:`path` (keyword arguments go to it)."""
    from ..geometry import load as load_file

    return load_file(path(name), **kwargs)
