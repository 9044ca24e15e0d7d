"""The ``generic`` helper that trimesh's ray tests import (``import generic as g``),
reduced to the names ``test_ray.py`` and ``test_ray_upstream.py`` use. Written for
jaxcast's runner (trimesh's own helper is not in its source distribution); the
runner copies it next to those two files.

Models are read from ``$TRIMESH_MODELS`` and JSON test data from ``$TRIMESH_TEST_DATA``
(set by ``run.py``: trimesh's own ``models/`` and ``tests/data/`` from a source checkout,
or the runner's stand-ins).
"""

import json
import logging
import os
import time  # noqa: F401  (the tests use g.time)

import numpy as np
import trimesh

dir_models = os.environ["TRIMESH_MODELS"]
dir_data = os.environ["TRIMESH_TEST_DATA"]

log = logging.getLogger("trimesh")
log.addHandler(logging.NullHandler())

random = np.random.random


def get_mesh(file_name, *args, **kwargs):
    """``trimesh.load`` of a model by file name; keyword arguments go to the mesh."""
    return trimesh.load(os.path.join(dir_models, file_name), *args, **kwargs)


def _load_data():
    data = {}
    for file_name in os.listdir(dir_data):
        name, extension = os.path.splitext(file_name)
        if extension == ".json":
            with open(os.path.join(dir_data, file_name)) as f:
                data[name] = json.load(f)
    return data


data = _load_data()
