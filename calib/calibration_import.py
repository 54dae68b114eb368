"""Import the calibrations of other scanner software: Horus/Ciclop and FabScanPi → rig + camera model.

Both programs share one calibration model (FabScanPi took Horus's): OpenCV intrinsics (camera matrix
and distortion, in the frame of the images as the program processes them, i.e. after its
rotate/flip of the camera's frames), laser planes ``n·Xc = d`` in the camera frame (mm, ``n_z > 0``),
and the platform extrinsics ``R, t`` with ``Xc = R·Xp + t``: ``t`` is on the turntable axis at the
table surface (the fitted circle centre of the board origin moved down by the pattern's origin
distance), ``R``'s third column the table's up direction.

Conventions, as the two programs' point-cloud code applies them (``compute_point_cloud``):

- Horus (bq/horus ``point_cloud_generation.py``): a point seen at motor angle θ is
  ``Rz(-θ)·Rᵀ(Xc - t)`` in the object's frame, θ the angle the motor was commanded to turn
  (``ciclop_scan.py``: ``theta += motor_step``): the table turns by +θ right-handed about up, our
  ``direction = +1``.
- FabScanPi (mariolukas/FabScanPi-Server ``FSImageProcessor.process_image``): the angle is negated
  first (``_theta = deg2rad(-angle)``), so the table turns by -angle: ``direction = -1``. (Its
  2017 version did not negate; ``direction`` can be overridden.)

This toolkit's rig (``docs/formats.md``): the turntable ``point`` is ``t``, its ``axis`` ``R[:, 2]``;
each laser's plane is ``(n, d)`` scaled to ``|n| = 1`` and signed so that ``d >= 0`` (the plane faces
away from the camera). Our turntable frame's x axis is the camera's x projected on the table, so
reconstructed points differ from the other program's by a fixed turn about the up axis, nothing else.
The camera becomes an mrcal model ``LENSMODEL_OPENCV4/5/8/12`` from OpenCV's K and distortion (all
zeros: ``OPENCV5`` with zero terms, so that ``calibrate rig`` can refine it).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mrcal
import numpy as np

from calib.errors import FabScanError, FormatError
from calib.fileformat import default_file_mode, read_text
from calib.rig import Laser, Rig, Turntable, laser_colour_name, write_rig

HORUS_LASERS = ((0, "left"), (1, "right"))  # Horus's laser index and its settings' name
FABSCANPI_COLOURS = {"R": "red", "G": "green", "B": "blue"}  # its laser.color "R (RGB)" ... (the channel read)


@dataclass
class ImportedCalibration:
    """A calibration read from another program: the camera model and the rig (camera frame, mm).

    ``rig.camera`` is a placeholder until :func:`write_imported_calibration` names the model's file.
    ``notes`` says what was assumed or left out, in plain words.
    """

    source: str  # "horus" or "fabscanpi"
    path: Path
    model: mrcal.cameramodel
    rig: Rig
    notes: list[str] = field(default_factory=list)


def opencv_camera_model(K: np.ndarray, distortion: np.ndarray | None, image_size: tuple[int, int],
                        where: str = "camera") -> mrcal.cameramodel:
    """An mrcal model from OpenCV's 3x3 camera matrix ``K`` (px) and distortion (k1, k2, p1, p2[, k3[, k4,
    k5, k6[, s1..s4]]]) for images of ``image_size`` = (width, height) px.

    4, 5, 8 or 12 terms → ``LENSMODEL_OPENCV4/5/8/12``; none or all zero → ``LENSMODEL_OPENCV5`` with
    zeros; 14 terms (OpenCV's tilted model) only if the two tilt terms are zero. Skew is refused
    (mrcal's OpenCV models have none).
    """
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise FormatError(f"{where}: the camera matrix must be 3x3 finite numbers")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (fx > 0 and fy > 0):
        raise FormatError(f"{where}: the camera matrix has no positive focal lengths (fx {fx:g}, fy {fy:g})")
    if abs(K[0, 1]) > 1e-9 * fx or np.any(np.abs(K[1:, :] - [[0, fy, cy], [0, 0, 1]]) > 1e-9 * fx):
        raise FormatError(f"{where}: the camera matrix is not [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] "
                          "(skew is not supported)")
    d = np.zeros(5) if distortion is None else np.asarray(distortion, dtype=float).ravel()
    if d.size == 0:
        d = np.zeros(5)
    if not np.all(np.isfinite(d)):
        raise FormatError(f"{where}: the distortion terms are not finite")
    if d.size == 14:
        if np.any(d[12:] != 0):
            raise FormatError(f"{where}: OpenCV's tilted-sensor terms (tauX, tauY) are not supported")
        d = d[:12]
    if d.size not in (4, 5, 8, 12):
        raise FormatError(f"{where}: has {d.size} distortion terms; expected 4, 5, 8, 12 or 14 (OpenCV's order)")
    w, h = (int(v) for v in image_size)
    if not (0 < cx < w and 0 < cy < h):
        raise FormatError(f"{where}: the principal point ({cx:.1f}, {cy:.1f}) px lies outside the {w}x{h} px "
                          "image (a rotated image? give --image-size)")
    return mrcal.cameramodel(intrinsics=(f"LENSMODEL_OPENCV{d.size}", np.r_[fx, fy, cx, cy, d]),
                             imagersize=(w, h))


def centred_principal_point(model: mrcal.cameramodel, where: str, notes: list[str] | None = None,
                            limit: float = 0.1) -> None:
    """Refuse (or, with ``notes``, note) a principal point more than ``limit`` of the image's width or
    height from its centre: the intrinsics are most likely for the frames turned by 90° (Horus's and
    FabScanPi's ``rotate``), and the image size read from the settings is the other way round."""
    w, h = model.imagersize()
    cx, cy = model.intrinsics()[1][2:4]
    if abs(cx - w / 2) <= limit * w and abs(cy - h / 2) <= limit * h:
        return
    text = (f"{where}: the principal point ({cx:.1f}, {cy:.1f}) px is far from the centre of the {w}x{h} px "
            "image: the intrinsics look like those of the frames turned by 90°")
    if notes is None:
        raise FormatError(text + " (give --image-size)")
    notes.append(text)


def laser_from_plane(laser_id: int, normal: Any, distance: Any, colour: str, where: str) -> Laser | None:
    """Our :class:`Laser` from a plane ``normal·X = distance`` (camera frame, mm); None if the plane is
    all zeros (the program's "not calibrated"). The sign is chosen so that ``d >= 0``."""
    n = np.asarray(normal if normal is not None else [], dtype=float).ravel()
    if n.size == 0 or (np.all(n == 0) and not distance):
        return None
    if n.size != 3 or not np.all(np.isfinite(n)):
        raise FormatError(f"{where}: the laser normal must be 3 finite numbers, got {normal!r}")
    try:
        dist = float(distance)
    except (TypeError, ValueError):
        raise FormatError(f"{where}: the laser distance must be a number, got {distance!r}") from None
    norm = float(np.linalg.norm(n))
    if not math.isfinite(dist) or norm < 1e-9:
        raise FormatError(f"{where}: the laser plane (normal {n.tolist()}, distance {distance}) is degenerate")
    if abs(norm - 1.0) > 0.01:
        raise FormatError(f"{where}: the laser normal {n.tolist()} is not a unit vector (|n| = {norm:.4f})")
    plane = np.r_[n, dist] / norm
    if plane[3] < 0:
        plane = -plane
    return Laser(id=laser_id, plane=plane, axis=None, colour=colour)


def turntable_from_platform(R: Any, t: Any, steps_per_revolution: int, direction: int,
                            where: str) -> Turntable | None:
    """Our :class:`Turntable` from platform extrinsics ``Xc = R·Xp + t`` (mm); None if ``R`` is all zeros
    (not calibrated). ``R`` must be a rotation (orthonormal within 1e-3, determinant +1)."""
    R = np.asarray(R if R is not None else [], dtype=float)
    t = np.asarray(t if t is not None else [], dtype=float).ravel()
    if R.size == 0 or np.all(R == 0):
        return None
    if R.shape != (3, 3) or t.shape != (3,) or not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise FormatError(f"{where}: the platform rotation must be 3x3 and its translation 3 finite numbers")
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > 1e-3 or np.linalg.det(R) < 0:
        raise FormatError(f"{where}: the platform rotation is not a rotation (|RᵀR - I| {err:.2g}, "
                          f"det {np.linalg.det(R):.3f})")
    return Turntable(point=t, axis=R[:, 2], steps_per_revolution=steps_per_revolution, direction=direction)


def _size(text: Any, where: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text)
    except (TypeError, ValueError):
        raise FormatError(f"{where}: image size must be (width, height), got {text!r}") from None
    if w < 1 or h < 1:
        raise FormatError(f"{where}: image size must be positive, got {w}x{h}")
    return w, h


def _truthy(v: Any) -> bool:
    return v is True or str(v).strip().lower() in ("true", "1", "yes")


def read_horus_calibration(path: Path | str, *, steps_per_revolution: int = 3200, laser_colour: str = "red",
                           image_size: tuple[int, int] | None = None, direction: int | None = None
                           ) -> ImportedCalibration:
    """Read Horus's ``~/.horus/calibration.json`` (or ``settings.json``): its ``calibration_settings``.

    Keys (each ``{"value": ...}``): ``camera_matrix``, ``distortion_vector``, ``normal_left`` /
    ``distance_left`` (laser 0) and ``normal_right`` / ``distance_right`` (laser 1),
    ``rotation_matrix`` / ``translation_vector`` (the platform), ``camera_width`` / ``camera_height``
    (the camera's frames, 1280x960 by default) and ``camera_rotate`` (Horus turns the frames to
    portrait by default: the intrinsics are for ``camera_height`` x ``camera_width``), and the pattern.
    Horus counts the table in degrees; ``steps_per_revolution`` says how many of this toolkit's steps
    make a turn (the Ciclop's 200-step motor at 1/16 microstepping: 3200). ``image_size`` overrides
    the size derived from the settings.
    """
    path = Path(path)
    if int(steps_per_revolution) < 1:
        raise FabScanError(f"steps per revolution must be positive, got {steps_per_revolution}")
    doc = _read_json(path)
    settings = doc.get("calibration_settings") if isinstance(doc, dict) else None
    if not isinstance(settings, dict):
        raise FormatError(f"{path}: not a Horus calibration file (no 'calibration_settings'; Horus keeps it in "
                          "~/.horus/calibration.json or settings.json)")

    def value(key: str, default: Any = None) -> Any:
        v = settings.get(key, default)
        return v.get("value", default) if isinstance(v, dict) else v

    notes = []
    colour = laser_colour_name(laser_colour, "--laser-colour")
    if value("camera_matrix") is None:
        raise FormatError(f"{path}: has no camera_matrix")
    if image_size is None:
        w, h = value("camera_width"), value("camera_height")
        if w is None or h is None:
            w, h = 1280, 960
            notes.append("no camera_width/camera_height: Horus's default 1280x960 assumed")
        rotate = value("camera_rotate", True)
        size = _size((h, w), str(path)) if _truthy(rotate) else _size((w, h), str(path))
        if _truthy(rotate):
            notes.append(f"camera_rotate: the intrinsics are for Horus's rotated {size[0]}x{size[1]} frames "
                         "(cv2.transpose, then the flips); import frames as Horus saved them")
    else:
        size = _size(image_size, "--image-size")
    model = opencv_camera_model(value("camera_matrix"), value("distortion_vector"), size, str(path))
    centred_principal_point(model, str(path), notes if image_size is not None else None)
    lasers = []
    for lid, side in HORUS_LASERS:
        las = laser_from_plane(lid, value(f"normal_{side}"), value(f"distance_{side}"), colour,
                               f"{path}: {side} laser")
        if las is None:
            notes.append(f"the {side} laser (laser {lid}) is not calibrated (zero normal): left out")
        else:
            lasers.append(las)
    if not lasers:
        raise FormatError(f"{path}: no laser plane is calibrated (normal_left and normal_right are zero)")
    tt = turntable_from_platform(value("rotation_matrix"), value("translation_vector"), steps_per_revolution,
                                 1 if direction is None else direction, f"{path}: platform")
    if tt is None:
        notes.append("no platform extrinsics (rotation_matrix is zero): run `calibrate turntable` for the turntable")
    if value("use_distortion") is not None and not _truthy(value("use_distortion")):
        notes.append("Horus had use_distortion off; the distortion terms are imported all the same")
    pattern = {k: value(f"pattern_{k}") for k in ("rows", "columns", "square_width", "origin_distance")}
    if None not in (pattern["rows"], pattern["columns"], pattern["square_width"]):
        notes.append(f"pattern: --board chessboard:{pattern['columns']}x{pattern['rows']}:{pattern['square_width']}mm"
                     + (f", --board-base-mm {pattern['origin_distance']}" if pattern["origin_distance"] else ""))
    rig = Rig(camera=Path("camera.cameramodel"), turntable=tt, lasers=lasers,
              provenance={"tool": "fabscan calibrate import", "inputs": [str(path.resolve())], "source": "horus",
                          "source_conventions": "Horus compute_point_cloud: Xw = Rz(-theta) R^T (Xc - t)",
                          "pattern": pattern, "notes": notes})
    return ImportedCalibration("horus", path, model, rig, notes)


def read_fabscanpi_config(path: Path | str, *, image_size: tuple[int, int] | None = None,
                          laser_colour: str | None = None, steps_per_revolution: int | None = None,
                          direction: int | None = None) -> ImportedCalibration:
    """Read FabScanPi's ``*.config.json``: ``calibration`` (``camera_matrix``, ``distortion_vector``,
    ``laser_planes[i].normal`` / ``.distance``, ``platform_rotation``, ``platform_translation``),
    ``turntable.steps`` (steps per revolution), ``laser.color`` (``"R (RGB)"``: the channel it reads)
    and ``camera.resolution`` with ``camera.rotate`` (its image processor works on frames turned to
    portrait: width and height swapped). Options override what the file says.
    """
    path = Path(path)
    doc = _read_json(path)
    cal = doc.get("calibration") if isinstance(doc, dict) else None
    if not isinstance(cal, dict):
        raise FormatError(f"{path}: not a FabScanPi config (no 'calibration')")
    notes = []
    if not cal.get("camera_matrix"):
        raise FormatError(f"{path}: the camera is not calibrated (calibration.camera_matrix is empty)")
    spr = steps_per_revolution
    if spr is None:
        try:
            spr = int((doc.get("turntable") or {})["steps"])
        except (KeyError, TypeError, ValueError):
            spr = 3200
            notes.append("no turntable.steps: 3200 steps per revolution assumed")
    if int(spr) < 1:
        raise FabScanError(f"{path}: turntable steps per revolution must be positive, got {spr}")
    if laser_colour is None:
        channel = str((doc.get("laser") or {}).get("color", "R (RGB)")).strip()[:1].upper()
        colour = FABSCANPI_COLOURS.get(channel)
        if colour is None:
            colour = "red"
            notes.append(f"laser.color '{(doc.get('laser') or {}).get('color')}' is not an RGB channel: red assumed")
    else:
        colour = laser_colour_name(laser_colour, "--laser-colour")
    if image_size is None:
        cam = doc.get("camera") or {}
        res = cam.get("resolution") or {}
        try:
            w, h = int(res["width"]), int(res["height"])
        except (KeyError, TypeError, ValueError):
            raise FormatError(f"{path}: no camera.resolution width/height (give --image-size)") from None
        rotate = _truthy(cam.get("rotate", "True"))
        size = _size((h, w) if rotate else (w, h), str(path))
        if rotate:
            notes.append(f"camera.rotate: the intrinsics are for FabScanPi's rotated {size[0]}x{size[1]} frames "
                         "(its raw_laser images are saved before the turn)")
    else:
        size = _size(image_size, "--image-size")
    model = opencv_camera_model(cal["camera_matrix"], cal.get("distortion_vector"), size, str(path))
    centred_principal_point(model, str(path), notes if image_size is not None else None)
    lasers = []
    planes = cal.get("laser_planes") or []
    if not isinstance(planes, list):
        raise FormatError(f"{path}: calibration.laser_planes must be a list")
    for i, p in enumerate(planes):
        if not isinstance(p, dict):
            raise FormatError(f"{path}: calibration.laser_planes[{i}] must be an object")
        las = laser_from_plane(i, p.get("normal"), p.get("distance"), colour, f"{path}: laser_planes[{i}]")
        if las is None:
            notes.append(f"laser {i} is not calibrated (empty normal): left out")
        else:
            lasers.append(las)
    if not lasers:
        raise FormatError(f"{path}: no laser plane is calibrated (calibration.laser_planes are empty)")
    tt = turntable_from_platform(cal.get("platform_rotation"), cal.get("platform_translation"), int(spr),
                                 -1 if direction is None else direction, f"{path}: platform")
    if tt is None:
        notes.append("no platform extrinsics (platform_rotation is empty): run `calibrate turntable` for the turntable")
    pattern = cal.get("pattern") or {}
    if all(k in pattern for k in ("columns", "rows", "square_size")):
        notes.append(f"pattern: --board chessboard:{pattern['columns']}x{pattern['rows']}:{pattern['square_size']}mm"
                     + (f", --board-base-mm {pattern['origin_distance']}" if pattern.get("origin_distance") else ""))
    notes.append("FabScanPi triangulates through the pinhole K only; this rig also undoes the lens distortion")
    rig = Rig(camera=Path("camera.cameramodel"), turntable=tt, lasers=lasers,
              provenance={"tool": "fabscan calibrate import", "inputs": [str(path.resolve())], "source": "fabscanpi",
                          "source_conventions": "FabScanPi process_image: Xw = Rz(+angle) R^T (Xc - t)",
                          "pattern": pattern, "notes": notes})
    return ImportedCalibration("fabscanpi", path, model, rig, notes)


def _read_json(path: Path) -> Any:
    text = read_text(path)
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise FormatError(f"{path}: not valid JSON (line {e.lineno}: {e.msg})") from None


def write_imported_calibration(cal: ImportedCalibration, rig_path: Path | str, camera_path: Path | str | None = None,
                               overwrite: bool = False) -> list[Path]:
    """Write the camera model (default ``camera.cameramodel`` beside the rig) and the rig file.

    Refuses to replace existing files unless ``overwrite``. Both are written to temporary files and
    renamed into place, the model first, so a reader never sees a rig naming a half-written model.
    """
    rig_path = Path(rig_path)
    camera_path = Path(camera_path) if camera_path is not None else rig_path.parent / "camera.cameramodel"
    if rig_path.resolve() == camera_path.resolve():
        raise FabScanError(f"{rig_path}: the rig and the camera model need two files")
    for p in (rig_path, camera_path):
        if p.exists() and not overwrite:
            raise FabScanError(f"{p}: already exists (give --overwrite to replace it)")
    camera_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{camera_path.name}.", suffix=".tmp", dir=camera_path.parent)
    os.close(fd)
    try:
        cal.model.write(tmp, note=f"fabscan calibrate import: {cal.source} {cal.path.resolve()}")
        os.chmod(tmp, default_file_mode())
        os.replace(tmp, camera_path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    cal.rig.camera = camera_path.resolve()
    write_rig(rig_path, cal.rig)
    return [camera_path, rig_path]


def import_calibration(horus: Path | str | None = None, fabscanpi: Path | str | None = None,
                       **options: Any) -> ImportedCalibration:
    """Read one calibration: ``horus=`` a Horus calibration.json or ``fabscanpi=`` a FabScanPi config."""
    if (horus is None) == (fabscanpi is None):
        raise FabScanError("give one calibration to import: --horus FILE or --fabscanpi FILE")
    if horus is not None:
        if options.get("steps_per_revolution") is None:
            options["steps_per_revolution"] = 3200
        if options.get("laser_colour") is None:
            options["laser_colour"] = "red"
        return read_horus_calibration(horus, **options)
    return read_fabscanpi_config(fabscanpi, **options)
