"""Reference objects: their loader lives in :mod:`calib.objects` (the file formats' floor, which every stage
imports downward); this module keeps the old import path working."""

from calib.objects import *  # noqa: F401,F403
from calib.objects import (  # noqa: F401
    _UP,
    OBJECT_FORMAT,
    OBJECT_TYPES,
    ReferenceObject,
    load_object,
    mesh_distance,
    object_mesh,
    surface_distance,
)
