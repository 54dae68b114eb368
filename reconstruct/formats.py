"""The output formats ``reconstruct`` writes, by option name: (file name, ASCII). Kept apart from
:mod:`reconstruct.scan` so that the command's ``--help`` and argument errors need none of its imports."""

from __future__ import annotations

POINT_FORMATS = {"ply": ("points.ply", False), "ply-ascii": ("points.ply", True),
                 "pcd": ("points.pcd", False), "pts": ("points.pts", False)}
MESH_FORMATS = {"stl": ("mesh.stl", False), "stl-ascii": ("mesh.stl", True), "obj": ("mesh.obj", False),
                "ply": ("mesh.ply", False)}
MESHERS = ("range", "poisson")
