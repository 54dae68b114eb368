"""The rig model: turntable axis, laser planes and their stepper axes, and the rig file.

All geometry is in the camera frame (OpenCV/mrcal: x right, y down, z forward), in mm.
Planes are ``n·x = d`` with ``|n| = 1``. See ``docs/formats.md`` for the file format
``fabscan.rig/1``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calib.errors import FormatError
from calib.fileformat import check_format, read_json, write_json_atomic

RIG_FORMAT = "fabscan.rig"
RIG_MAJOR = 1


def rotation_about_axis(direction: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix (3,3) turning right-handed by ``angle`` (rad) about unit vector ``direction``."""
    k = np.asarray(direction, dtype=float)
    k = k / np.linalg.norm(k)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def normalize_plane(plane: np.ndarray) -> np.ndarray:
    """Scale a plane ``(nx, ny, nz, d)`` so that ``|n| = 1`` (the sign is kept)."""
    p = np.asarray(plane, dtype=float)
    return p / np.linalg.norm(p[:3])


@dataclass
class Turntable:
    """The turntable in the camera frame.

    ``point`` (3,) mm lies on the table surface on the rotation axis; ``axis`` (3,) is the
    unit vector pointing up. Step ``s`` turns the table by
    ``direction·2π·s/steps_per_revolution`` rad, right-handed about ``axis``.
    """

    point: np.ndarray
    axis: np.ndarray
    steps_per_revolution: int = 3200
    direction: int = 1

    def __post_init__(self) -> None:
        self.point = np.asarray(self.point, dtype=float).reshape(3)
        self.axis = np.asarray(self.axis, dtype=float).reshape(3)
        self.axis = self.axis / np.linalg.norm(self.axis)
        self.steps_per_revolution = int(self.steps_per_revolution)
        self.direction = 1 if self.direction >= 0 else -1

    def angle(self, step: int | float) -> float:
        """Table angle (rad) at turntable ``step`` (microsteps from the start of the capture)."""
        return self.direction * 2.0 * math.pi * float(step) / self.steps_per_revolution

    def T_cam_table(self) -> tuple[np.ndarray, np.ndarray]:
        """``(R, t)`` with ``x_cam = R x_table + t`` for the turntable frame at step 0.

        The turntable frame has its origin at ``point``, z along ``axis``; its x axis is the
        camera's x axis projected onto the table plane (so x points to the image's right and
        y = z × x points away from the camera, for a camera looking at the table from the side).
        """
        z = self.axis
        x = np.array([1.0, 0.0, 0.0]) - z[0] * z
        if np.linalg.norm(x) < 1e-6:  # axis along camera x: fall back to camera z
            x = np.array([0.0, 0.0, 1.0]) - z[2] * z
        x = x / np.linalg.norm(x)
        y = np.cross(z, x)
        return np.column_stack([x, y, z]), self.point.copy()

    def camera_to_object(self, points_cam: np.ndarray, step: int | float) -> np.ndarray:
        """Points (...,3) seen in the camera frame at turntable ``step`` → turntable frame at step 0.

        That is the frame attached to the object: a point fixed on the object maps to the
        same coordinates whatever the step it was seen at.
        """
        R, t = self.T_cam_table()
        p_table = (np.asarray(points_cam, dtype=float) - t) @ R  # R^T (p - t)
        Rz = rotation_about_axis(np.array([0.0, 0.0, 1.0]), -self.angle(step))
        return p_table @ Rz.T

    def object_to_camera(self, points_obj: np.ndarray, step: int | float) -> np.ndarray:
        """Inverse of :meth:`camera_to_object`: turntable-frame points (...,3) → camera frame at ``step``."""
        R, t = self.T_cam_table()
        Rz = rotation_about_axis(np.array([0.0, 0.0, 1.0]), self.angle(step))
        return (np.asarray(points_obj, dtype=float) @ Rz.T) @ R.T + t


@dataclass
class LaserAxis:
    """The line a stepper laser turns about: ``point`` (3,) mm and unit ``direction`` (3,)."""

    point: np.ndarray
    direction: np.ndarray

    def __post_init__(self) -> None:
        self.point = np.asarray(self.point, dtype=float).reshape(3)
        self.direction = np.asarray(self.direction, dtype=float).reshape(3)
        self.direction = self.direction / np.linalg.norm(self.direction)


LASER_COLOURS = {"blue": 0, "green": 1, "red": 2, "white": None}
"""A laser's colour and the BGR channel its stripe is brightest in (white: every channel)."""
DEFAULT_LASER_COLOUR = "red"  # the FabScan's and the Ciclop's; a capture or rig without ``colour``


def laser_colour_name(value: Any, where: str = "laser colour") -> str:
    """A laser colour as stored (``red``, ``green``, ``blue`` or ``white``; None: red); a one-line
    FormatError naming ``where`` otherwise."""
    if value is None:
        return DEFAULT_LASER_COLOUR
    name = str(value).strip().lower()
    if name not in LASER_COLOURS:
        raise FormatError(f"{where}: colour '{value}' is not one of {', '.join(LASER_COLOURS)}")
    return name


@dataclass
class Laser:
    """One line laser: its plane ``(nx, ny, nz, d)`` at laser step 0, its axis (None if fixed), and its
    colour (``red``, ``green``, ``blue`` or ``white``: the signal its stripe is extracted on)."""

    id: int
    plane: np.ndarray
    axis: LaserAxis | None = None
    steps_per_revolution: int = 3200
    colour: str = DEFAULT_LASER_COLOUR

    def __post_init__(self) -> None:
        self.plane = normalize_plane(self.plane)
        self.id = int(self.id)
        self.steps_per_revolution = int(self.steps_per_revolution)
        self.colour = laser_colour_name(self.colour, f"laser {self.id}")

    def plane_at_step(self, step: int | float) -> np.ndarray:
        """The laser plane ``(n, d)`` (4,) at laser ``step``: the step-0 plane turned about the axis.

        A fixed laser (``axis is None``) has the same plane at every step.
        """
        if self.axis is None or step == 0:
            return self.plane.copy()
        angle = 2.0 * math.pi * float(step) / self.steps_per_revolution
        R = rotation_about_axis(self.axis.direction, angle)
        n = R @ self.plane[:3]
        # a point on the plane, turned about the axis line, stays on the turned plane
        x0 = self.plane[:3] * self.plane[3]
        x1 = R @ (x0 - self.axis.point) + self.axis.point
        return np.concatenate([n, [n @ x1]])


@dataclass
class Rig:
    """The calibrated scanner: camera model path, turntable and lasers (camera frame, mm)."""

    camera: Path
    turntable: Turntable | None
    lasers: list[Laser]
    uncertainty: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)

    def laser(self, laser_id: int) -> Laser:
        """The laser with this id; a :class:`FormatError` names the ids there are."""
        for las in self.lasers:
            if las.id == laser_id:
                return las
        raise FormatError(
            f"the rig has no laser {laser_id} (it has {[las.id for las in self.lasers]})"
        )

    def require_turntable(self) -> Turntable:
        """The turntable, or a :class:`FormatError` saying how to calibrate it."""
        if self.turntable is None:
            raise FormatError("the rig has no turntable calibration yet — run `calibrate turntable` first")
        return self.turntable

    def load_camera(self):  # -> mrcal.cameramodel
        """The mrcal camera model the rig names."""
        from calib.camera_model import read_cameramodel

        return read_cameramodel(self.camera)


def _vec(doc: dict, key: str, n: int, path: Path | str, where: str) -> np.ndarray:
    try:
        v = np.asarray(doc[key], dtype=float).reshape(n)
    except KeyError:
        raise FormatError(f"{path}: {where} has no '{key}'") from None
    except (TypeError, ValueError):
        raise FormatError(f"{path}: {where}.{key} must be {n} numbers") from None
    if not np.all(np.isfinite(v)):
        raise FormatError(f"{path}: {where}.{key} is not finite")
    return v


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    return x


def rig_to_dict(rig: Rig, rig_path: Path | str) -> dict[str, Any]:
    """The ``fabscan.rig/1`` document for ``rig``, with the camera path relative to ``rig_path``."""
    rig_dir = Path(rig_path).resolve().parent
    cam = Path(rig.camera).resolve()
    try:
        cam_rel = str(cam.relative_to(rig_dir))
    except ValueError:
        cam_rel = str(cam)
    return {
        "format": f"{RIG_FORMAT}/{RIG_MAJOR}",
        "camera": cam_rel,
        "turntable": None
        if rig.turntable is None
        else {
            "point": rig.turntable.point.tolist(),
            "axis": rig.turntable.axis.tolist(),
            "steps_per_revolution": rig.turntable.steps_per_revolution,
            "direction": rig.turntable.direction,
        },
        "lasers": [
            {
                "id": las.id,
                "plane": las.plane.tolist(),
                "axis": None
                if las.axis is None
                else {"point": las.axis.point.tolist(), "direction": las.axis.direction.tolist()},
                "steps_per_revolution": las.steps_per_revolution,
                "colour": las.colour,
            }
            for las in rig.lasers
        ],
        "uncertainty": _jsonable(rig.uncertainty),
        "provenance": _jsonable(rig.provenance),
    }


def write_rig(path: Path | str, rig: Rig) -> None:
    """Write ``rig`` as ``fabscan.rig/1`` JSON (atomically), after checking it as :func:`read_rig` will
    (a solve that produced NaN, a zero axis or a plane through the camera is refused in one line and
    nothing is written)."""
    doc = rig_to_dict(rig, path)
    try:
        parse_rig(doc, Path(path))
    except FormatError as e:
        raise FormatError(f"not written: {e}") from None
    write_json_atomic(path, doc)


LASER_PLANE_MIN_DISTANCE_MM = 1.0
"""A laser plane closer than this to the camera centre is seen edge-on: its stripe's rays run within the
plane and cannot be triangulated (a plane of a real rig lies 50-500 mm from the camera)."""


def parse_rig(doc: Any, path: Path) -> Rig:
    """The rig of a ``fabscan.rig/1`` document; every fault a one-line FormatError naming ``path``, the key
    and the value (:mod:`calib.validate`): numbers finite, directions and normals not zero, steps per
    revolution positive integers, the direction +1 or -1, ids unique, no laser plane through the camera
    centre, covariances of the right shape."""
    from calib.validate import MAX_STEPS_PER_REVOLUTION, Fields

    check_format(doc, path, RIG_FORMAT, RIG_MAJOR)
    top = Fields(doc, path)
    camera = top.raw("camera")
    if not isinstance(camera, str) or not camera.strip():
        top.fail_value("camera", camera, "must be the path of the camera model (.cameramodel), relative to "
                       "the rig file")
    tt = top.sub("turntable", None, nullable=True)
    turntable = None
    if tt is not None:
        direction = tt.integer("direction", 1)
        if direction not in (1, -1):
            tt.fail_value(tt.key("direction"), direction, "must be 1 or -1 (the rotation's sign)")
        turntable = Turntable(
            point=tt.vector("point", 3),
            axis=tt.vector("axis", 3, nonzero=True),
            steps_per_revolution=tt.integer("steps_per_revolution", 3200, minimum=1,
                                            maximum=MAX_STEPS_PER_REVOLUTION, what="microsteps"),
            direction=direction,
        )
    lasers, seen = [], set()
    for i, item in enumerate(top.items("lasers", [])):
        ld = Fields(item, path, f"lasers[{i}]")
        lid = ld.integer("id", i, minimum=0)
        if lid in seen:
            ld.fail_value(ld.key("id"), lid, "is listed twice")
        seen.add(lid)
        plane = ld.vector("plane", 4, nonzero=True)
        d = plane[3] / np.linalg.norm(plane[:3])
        if abs(d) < LASER_PLANE_MIN_DISTANCE_MM:
            ld.fail_value(ld.key("plane"), plane, f"passes through the camera centre (d = {d:.3g} mm): the "
                          "camera sees it edge-on and cannot triangulate; calibrate the laser again")
        ax = ld.sub("axis", None, nullable=True)
        axis = None if ax is None else LaserAxis(ax.vector("point", 3), ax.vector("direction", 3, nonzero=True))
        lasers.append(
            Laser(
                id=lid,
                plane=plane,
                axis=axis,
                steps_per_revolution=ld.integer("steps_per_revolution", 3200, minimum=1,
                                                maximum=MAX_STEPS_PER_REVOLUTION, what="microsteps"),
                colour=laser_colour_name(ld.raw("colour", None), f"{path}: {ld.key('colour')}"),
            )
        )
    unc = top.sub("uncertainty", None, nullable=True)
    prov = top.sub("provenance", None, nullable=True)
    if unc is not None:
        _check_uncertainty(unc)
    return Rig(
        camera=(path.parent / camera).resolve(),
        turntable=turntable,
        lasers=lasers,
        uncertainty={} if unc is None else unc.doc,
        provenance={} if prov is None else prov.doc,
    )


def _check_uncertainty(unc: Any) -> None:
    """The covariances `reconstruct` propagates: absent or null, or finite matrices of their shape."""
    from calib.validate import Fields

    tt = unc.sub("turntable", None, nullable=True)
    if tt is not None:
        for k in ("axis_cov", "point_cov", "axis_cov_with_camera", "point_cov_with_camera"):
            tt.matrix(k, (3, 3))
    lasers = unc.sub("lasers", None, nullable=True)
    if lasers is not None:
        for lid, item in lasers.doc.items():
            if item is None:
                continue
            ld = Fields(item, unc.path, f"{lasers.key(str(lid))}")
            for k in ("plane_cov", "plane_cov_with_camera"):
                ld.matrix(k, (4, 4))
            for k in ("axis_direction_cov", "axis_point_cov"):
                ld.matrix(k, (3, 3))
            if ld.raw("stripe_sigma_px", None) is not None:
                ld.number("stripe_sigma_px", minimum=0.0)


def read_rig(path: Path | str) -> Rig:
    """Read and check a ``fabscan.rig/1`` file (:func:`parse_rig`); the camera path is resolved relative
    to the rig file."""
    from calib.fileformat import recover_folder

    path = Path(path)
    if path.is_dir():
        raise FormatError(f"{path}: is a folder; give the rig file (rig.json)")
    recover_folder(path.parent)  # a calibration killed while publishing: complete it first
    return parse_rig(read_json(path), path)
