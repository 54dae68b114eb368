"""Ground truth written beside a simulated capture, in ``<capture>/truth/``.

- ``rig.json`` (``fabscan.rig/1``) and ``camera.cameramodel``: the true rig and camera.
- ``object.json`` (``fabscan.truth-object/1``): the object's definition and its pose in the
  turntable frame at step 0 (``x_table = R x_obj + t``, mm), with ``object.ply``, its mesh in
  that frame (for the analytic objects a fine tessellation; score against the definition).
- ``board_poses.json`` (``fabscan.board-poses/1``): per board frame, the camera-from-board pose
  ``x_cam = R x_board + t`` (mm, board frame of :mod:`calib.boards`).
- ``markers.json`` (``fabscan.marker-layout/1``, scenes with markers on the turntable only): each
  marker's corners (mm) in the turntable frame at step 0, on the table surface (z = 0).
- ``turntable.json`` (``fabscan.truth-turntable/1``): per commanded turntable step a frame was taken at, the
  step and angle the table really stood at (they differ after a missed step, ``turntable.missed_steps``).
- ``scene.toml``: a verbatim copy of the scene file the capture was made from, for the record: its
  object ``file`` is relative to the original's folder, which ``capture.json``'s ``device.scene``
  names (load that one; the object itself is in ``object.json`` / ``object.ply``).

The capture's ``frames/`` holds only what a real scanner would produce.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np

from acquire.capture import Frame
from acquire.sim.objects import object_mesh
from acquire.sim.scene import Scene
from calib.fileformat import check_format, read_json, write_json_atomic
from calib.rig import write_rig

TRUTH_DIR = "truth"
OBJECT_FORMAT = "fabscan.truth-object/1"
BOARD_POSES_FORMAT = "fabscan.board-poses/1"
TURNTABLE_FORMAT = "fabscan.truth-turntable/1"


def write_static_truth(capture_dir: Path | str, scene: Scene) -> Path:
    """Write the rig, camera, object and scene copy into ``capture_dir/truth``; returns that folder."""
    tdir = Path(capture_dir) / TRUTH_DIR
    tdir.mkdir(parents=True, exist_ok=True)
    cam_path = tdir / "camera.cameramodel"
    tmp = tdir / ".camera.cameramodel.tmp"
    scene.camera.write(str(tmp))
    tmp.replace(cam_path)
    write_rig(tdir / "rig.json", scene.rig(cam_path))
    if scene.path.is_file():
        shutil.copyfile(scene.path, tdir / "scene.toml")
    if scene.markers is not None:
        from calib.markers import layout_document

        write_json_atomic(tdir / "markers.json", layout_document(
            scene.markers.corners_table(), scene.markers.spec,
            "turntable frame at step 0 (calib.rig.Turntable.T_cam_table of rig.json), mm; the table surface is z = 0"))
    if scene.object is not None:
        po = scene.object
        R, t = po.T_table_obj
        mesh = object_mesh(po.object)
        mesh.vertices = np.asarray(mesh.vertices) @ R.T + t
        mesh.export(str(tdir / "object.ply"))
        write_json_atomic(tdir / "object.json", {
            "format": OBJECT_FORMAT,
            "frame": "turntable frame at step 0 (calib.rig.Turntable.T_cam_table of rig.json), mm",
            "object": po.object.to_dict(),
            "albedo": po.albedo.tolist(),
            "placement": po.placement,
            "R_table_object": R.tolist(),
            "t_table_object": t.tolist(),
            "mesh": "object.ply",
        })
    return tdir


class BoardPoseLog:
    """``truth/board_poses.json``, appended to frame by frame (kept across a resume)."""

    def __init__(self, capture_dir: Path | str, scene: Scene) -> None:
        self.path = Path(capture_dir) / TRUTH_DIR / "board_poses.json"
        R_tb, t_tb = scene.board.T_table_board
        self.doc: dict[str, Any] = {
            "format": BOARD_POSES_FORMAT,
            "board": scene.board.spec.to_dict(),
            "margin_mm": scene.board.margin_mm,
            "pose": "x_cam = R x_board + t, mm",
            "R_table_board": R_tb.tolist(),  # the board standing on the turntable, table frame at step 0
            "t_table_board": t_tb.tolist(),
            "frames": {},
        }
        if self.path.is_file():
            old = read_json(self.path)
            check_format(old, self.path, "fabscan.board-poses", 1)
            self.doc["frames"] = dict(old.get("frames", {}))

    def record(self, frame: Frame, pose: tuple[np.ndarray, np.ndarray] | None, where: str) -> None:
        """Record the board's pose for ``frame`` (None: no board in view)."""
        if pose is None:
            return
        R, t = pose
        self.doc["frames"][frame.file] = {
            "R": np.asarray(R).tolist(), "t": np.asarray(t).tolist(),
            "turntable_step": frame.turntable_step, "board": where,
        }
        write_json_atomic(self.path, self.doc)


def read_board_poses(capture_dir: Path | str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{frame file: (R, t)}`` camera-from-board poses from a simulated capture's truth."""
    path = Path(capture_dir) / TRUTH_DIR / "board_poses.json"
    doc = read_json(path)
    check_format(doc, path, "fabscan.board-poses", 1)
    return {k: (np.array(v["R"]), np.array(v["t"])) for k, v in doc["frames"].items()}


class TurntableLog:
    """``truth/turntable.json``: per commanded turntable step, where the table really was (kept across a
    resume). Written when a frame is taken at a step not yet in it."""

    def __init__(self, capture_dir: Path | str, scene: Scene) -> None:
        self.path = Path(capture_dir) / TRUTH_DIR / "turntable.json"
        self.scene = scene
        self.doc: dict[str, Any] = {
            "format": TURNTABLE_FORMAT,
            "steps_per_revolution": scene.turntable.steps_per_revolution,
            "missed_steps": [list(m) for m in scene.missed_steps],
            "angle": "table angle, degrees, right-handed about the rig's turntable axis, from the start (step 0); "
                     "error_deg = true - commanded",
            "steps": {},
        }
        if self.path.is_file():
            old = read_json(self.path)
            check_format(old, self.path, "fabscan.truth-turntable", 1)
            self.doc["steps"] = dict(old.get("steps", {}))

    def record(self, commanded_step: int) -> None:
        key = str(int(commanded_step))
        if key in self.doc["steps"]:
            return
        tt = self.scene.turntable
        true = self.scene.true_turntable_step(commanded_step)
        self.doc["steps"][key] = {"true_step": true, "angle_deg": float(np.degrees(tt.angle(true))),
                                  "error_deg": float(np.degrees(tt.angle(true) - tt.angle(commanded_step)))}
        write_json_atomic(self.path, self.doc)


def read_turntable_truth(capture_dir: Path | str) -> dict[int, int]:
    """``{commanded turntable step: true step}`` (microsteps) from a simulated capture's truth."""
    path = Path(capture_dir) / TRUTH_DIR / "turntable.json"
    doc = read_json(path)
    check_format(doc, path, "fabscan.truth-turntable", 1)
    return {int(k): int(v["true_step"]) for k, v in doc["steps"].items()}
