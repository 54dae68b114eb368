"""Synthetic rigs with exact truth for the calibration tests (no images: projected points)."""

from __future__ import annotations

import math

import cv2
import mrcal
import numpy as np

from calib.boards import parse_board
from calib.rig import Laser, LaserAxis, Turntable, rotation_about_axis

BOARD = parse_board("chessboard:9x6:12mm")
LARGE_BOARD = parse_board("chessboard:15x10:12mm")
SIZE = (1280, 960)
INTRINSICS = np.array([1400.0, 1398.0, 641.0, 478.0, 0.05, -0.2, 0.0005, -0.0003, 0.3])


def camera():
    return mrcal.cameramodel(intrinsics=("LENSMODEL_OPENCV5", INTRINSICS), imagersize=SIZE)


def turntable(tilt_deg=4.0):
    """Table 300 mm in front of the camera, 60 mm below its axis, axis tilted towards the camera."""
    a = rotation_about_axis(np.array([1.0, 0, 0]), math.radians(-tilt_deg)) @ np.array([0.0, -1.0, 0.0])
    return Turntable(point=np.array([3.0, 60.0, 300.0]), axis=a, steps_per_revolution=3200, direction=1)


def board_on_table(base_mm=10.0, toward_camera_mm=5.0, board=BOARD):
    """rt_table_board: the board upright on the table, its points facing the camera at step 0,
    its lowest row ``base_mm`` above the table, its origin (first row) at the top, its face
    ``toward_camera_mm`` in front of the axis (off-axis boards sweep the laser plane)."""
    # board x along table x, board y pointing down (−z table), board z towards −y table (away)...
    R = np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    top = base_mm + (board.rows - 1) * board.square_mm
    t = np.array([-(board.cols - 1) * board.square_mm / 2, -toward_camera_mm, top])
    return np.concatenate([cv2.Rodrigues(R)[0].ravel(), t])


def board_points_cam(tt: Turntable, rt_table_board: np.ndarray, step: int, board=BOARD) -> np.ndarray:
    R = cv2.Rodrigues(rt_table_board[:3])[0]
    X_table = board.object_points() @ R.T + rt_table_board[3:]
    return tt.object_to_camera(X_table, step)


def fixed_laser():
    """A laser 30° to the camera's left-right, its plane through the turntable axis region."""
    n = np.array([math.cos(math.radians(30)), 0.0, math.sin(math.radians(30))])
    x0 = np.array([3.0, 0.0, 300.0])
    return Laser(id=0, plane=np.concatenate([n, [n @ x0]]))


def stepper_laser():
    """A FabScan-style laser on a stepper 150 mm to the right of the camera, axis vertical, plane containing it."""
    axis = LaserAxis(point=np.array([150.0, 0.0, 60.0]), direction=np.array([0.0, -1.0, 0.0]))
    to_table = np.array([3.0, 0.0, 300.0]) - axis.point
    n = np.cross(axis.direction, to_table)
    n /= np.linalg.norm(n)
    return Laser(id=0, plane=np.concatenate([n, [n @ axis.point]]), axis=axis, steps_per_revolution=3200)
