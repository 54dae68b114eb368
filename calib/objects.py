"""Reference objects (``datasets/objects/*.toml``): their definition, mesh and true surface.

Every object lives in its own *object frame* (mm): z up, standing on the plane z = 0, its
axis (or its bounding box's centre) on the z axis. Analytic objects (truncated cone, cylinder,
sphere) are tessellated finely enough (chord error < 0.001 mm) for the renderer; their surface
distance is computed analytically, so a test scores against the exact shape.

File format (``format = "fabscan.object/1"``)::

    type = "truncated_cone"   # bottom_radius_mm, top_radius_mm, height_mm
    type = "cylinder"         # radius_mm, height_mm
    type = "sphere"           # radius_mm (resting on the table, centre at z = radius)
    type = "mesh"             # path (relative to the .toml), scale (mm per mesh unit), up ("+y", ...)
    albedo = [0.8, 0.75, 0.7] # diffuse reflectance, R G B in 0..1 (optional)
    tolerance_mm = 0.2        # how far each dimension may be from nominal (optional; the accuracy report)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from calib.tomlfields import Fields, read_toml
from calib.errors import FormatError
from calib.fileformat import check_format

if TYPE_CHECKING:
    import trimesh

OBJECT_FORMAT = "fabscan.object"
OBJECT_TYPES = ("truncated_cone", "cylinder", "sphere", "mesh")
_UP = {"+x": (0, 1.0), "-x": (0, -1.0), "+y": (1, 1.0), "-y": (1, -1.0), "+z": (2, 1.0), "-z": (2, -1.0)}

# sections per revolution for analytic solids: chord error r(1 - cos(pi/N)) < 0.0003 mm for r <= 100
_SECTIONS = 1440


@dataclass
class ReferenceObject:
    """A reference object: its ``type``, its size parameters (mm), albedo (R,G,B), source file and
    the tolerance (mm) its dimensions are made to (None: not stated)."""

    type: str
    params: dict[str, Any]
    albedo: np.ndarray = field(default_factory=lambda: np.array([0.8, 0.78, 0.72]))
    name: str = ""
    path: Path | None = None
    tolerance_mm: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """The definition as written to ``truth/object.json`` (paths absolute)."""
        d: dict[str, Any] = {"type": self.type, "name": self.name}
        for k, v in self.params.items():
            d[k] = str(v) if isinstance(v, Path) else v
        d["albedo"] = self.albedo.tolist()
        if self.path is not None:
            d["source"] = str(self.path)
        if self.tolerance_mm is not None:
            d["tolerance_mm"] = self.tolerance_mm
        return d


def load_object(path: Path | str) -> ReferenceObject:
    """Read a ``datasets/objects/*.toml`` reference object; errors name the field."""
    path = Path(path)
    doc = read_toml(path)
    check_format(doc, path, OBJECT_FORMAT, 1)
    f = Fields(doc, path)
    f.string("format")
    t = f.string("type", choices=OBJECT_TYPES)
    name = f.string("name", path.stem)
    albedo = f.vector("albedo", 3, [0.8, 0.78, 0.72], lo=0.0)
    tolerance = f.number("tolerance_mm", lo=0.0) if f.has("tolerance_mm") else None
    return ReferenceObject(t, _object_params(f, t, path), albedo, name, path.resolve(), tolerance)


def _object_params(f: Fields, t: str, path: Path) -> dict[str, Any]:
    p: dict[str, Any] = {}
    if t == "truncated_cone":
        p["bottom_radius_mm"] = f.number("bottom_radius_mm", positive=True)
        p["top_radius_mm"] = f.number("top_radius_mm", lo=0.0)
        p["height_mm"] = f.number("height_mm", positive=True)
    elif t == "cylinder":
        p["radius_mm"] = f.number("radius_mm", positive=True)
        p["height_mm"] = f.number("height_mm", positive=True)
    elif t == "sphere":
        p["radius_mm"] = f.number("radius_mm", positive=True)
    else:
        mesh_path = (path.parent / f.string("path")).resolve()
        if not mesh_path.is_file():
            raise f.fail("path", f"names {mesh_path}, which does not exist")
        p["path"] = mesh_path
        p["scale"] = f.number("scale", positive=True)
        p["up"] = f.string("up", "+z", choices=tuple(_UP))
    f.done()
    return p


def object_mesh(obj: ReferenceObject) -> "trimesh.Trimesh":
    """The object's triangle mesh in its object frame (mm, z up, base at z = 0, outward normals)."""
    import trimesh

    p = obj.params
    if obj.type in ("truncated_cone", "cylinder"):
        rb = p.get("bottom_radius_mm", p.get("radius_mm"))
        rt = p.get("top_radius_mm", p.get("radius_mm"))
        h = p["height_mm"]
        # (r, z) profile from the top centre down the side to the bottom centre, with points along
        # every segment: long sliver triangles make embree's BVH slow
        top = [(r, h) for r in np.linspace(0.0, rt, 9)] if rt > 0 else [(0.0, h)]
        side = [(rt + (rb - rt) * k / 32, h - h * k / 32) for k in range(1, 33)]
        bottom = [(r, 0.0) for r in np.linspace(rb, 0.0, 9)[1:]]
        mesh = trimesh.creation.revolve(np.array(top + side + bottom), sections=_SECTIONS)
    elif obj.type == "sphere":
        r = p["radius_mm"]
        mesh = trimesh.creation.icosphere(subdivisions=6, radius=r)
        mesh.apply_translation([0.0, 0.0, r])
    else:
        try:
            mesh = trimesh.load(str(p["path"]), force="mesh", process=False)
        except Exception as e:  # trimesh raises many kinds on a bad file
            raise FormatError(f"{p['path']}: not a readable mesh ({type(e).__name__}: {e})") from None
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise FormatError(f"{p['path']}: holds no triangles")
        v = np.asarray(mesh.vertices, dtype=float) * p["scale"]
        axis, sign = _UP[p["up"]]
        v = v @ _up_rotation(axis, sign).T
        lo, hi = v.min(axis=0), v.max(axis=0)
        v -= np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
        mesh = trimesh.Trimesh(v, np.asarray(mesh.faces), process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _up_rotation(axis: int, sign: float) -> np.ndarray:
    """Rotation taking the mesh's up axis (``axis`` index, ``sign``) onto +z, right-handed."""
    if axis == 2:
        return np.eye(3) if sign > 0 else np.diag([1.0, -1.0, -1.0])
    if axis == 1:  # y up: rotate +90 deg about x (y -> z, z -> -y)
        R = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    else:  # x up: rotate -90 deg about y (x -> z)
        R = np.array([[0, 0, -1.0], [0, 1.0, 0], [1.0, 0, 0]])
    return R if sign > 0 else np.diag([1.0, -1.0, -1.0]) @ R


def surface_distance(obj: ReferenceObject, points_obj: np.ndarray, mesh: trimesh.Trimesh | None = None) -> np.ndarray:
    """Unsigned distance (N,) in mm from points (N,3) in the object frame to the true surface.

    Analytic for the cone, cylinder and sphere; the mesh's closest point for a mesh object
    (``mesh``, if given, must be :func:`object_mesh` of ``obj``).
    """
    q = np.asarray(points_obj, dtype=float).reshape(-1, 3)
    p = obj.params
    if obj.type == "sphere":
        r = p["radius_mm"]
        return np.abs(np.linalg.norm(q - [0.0, 0.0, r], axis=1) - r)
    if obj.type in ("truncated_cone", "cylinder"):
        rb = p.get("bottom_radius_mm", p.get("radius_mm"))
        rt = p.get("top_radius_mm", p.get("radius_mm"))
        h = p["height_mm"]
        rho = np.hypot(q[:, 0], q[:, 1])
        z = q[:, 2]
        # distance in the (rho, z) half-plane to the profile's three segments
        d_side = _segment_distance(rho, z, (rb, 0.0), (rt, h))
        d_bottom = _segment_distance(rho, z, (0.0, 0.0), (rb, 0.0))
        d_top = _segment_distance(rho, z, (0.0, h), (rt, h)) if rt > 0 else np.full_like(rho, np.inf)
        return np.minimum(d_side, np.minimum(d_bottom, d_top))
    mesh = mesh if mesh is not None else object_mesh(obj)
    return mesh_distance(mesh, q)


def mesh_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Unsigned distance (N,) mm from points (N,3) to a triangle mesh: exact point-to-triangle
    distances through libigl's AABB tree (gpytoolbox ``squared_distance``)."""
    import gpytoolbox

    p = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    if len(p) == 0:
        return np.zeros(0)
    d2, _, _ = gpytoolbox.squared_distance(p, np.asarray(mesh.vertices, dtype=np.float64),
                                           np.asarray(mesh.faces, dtype=np.int32), use_cpp=True)
    return np.sqrt(np.maximum(np.asarray(d2, dtype=np.float64).reshape(-1), 0.0))


def _segment_distance(x: np.ndarray, y: np.ndarray, a: tuple[float, float], b: tuple[float, float]) -> np.ndarray:
    ax, ay = a
    dx, dy = b[0] - ax, b[1] - ay
    s = np.clip(((x - ax) * dx + (y - ay) * dy) / (dx * dx + dy * dy), 0.0, 1.0)
    return np.hypot(x - ax - s * dx, y - ay - s * dy)
