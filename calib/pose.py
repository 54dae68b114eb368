"""Board poses from one image, through the full lens model (camera frame, mm)."""

from __future__ import annotations

import cv2
import mrcal
import numpy as np
from scipy.optimize import least_squares

from calib.errors import FabScanError


def Rt_to_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform from R (3,3) and t (3,)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def rt_to_Rt(rt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """mrcal-style rt (Rodrigues rotation, translation) (6,) → (R (3,3), t (3,))."""
    R, _ = cv2.Rodrigues(np.asarray(rt[:3], float))
    return R, np.asarray(rt[3:], float)


def project_board(model: mrcal.cameramodel, rt_cam_board: np.ndarray, object_points: np.ndarray) -> np.ndarray:
    """Pixels (N,2) of board points (N,3) mm with the board at pose ``rt_cam_board`` (6,)."""
    p = mrcal.transform_point_rt(np.asarray(rt_cam_board, float), np.asarray(object_points, float))
    return mrcal.project(p, *model.intrinsics())


def board_pose(
    model: mrcal.cameramodel, object_points: np.ndarray, pixels: np.ndarray, refine: bool = True
) -> tuple[np.ndarray, float]:
    """Pose ``rt_cam_board`` (6,) of a board whose points (N,3) mm were seen at ``pixels`` (N,2).

    Seeded by ``solvePnP`` on the undistorted (normalized) observations, then refined by
    minimising the reprojection error through the full lens model. Returns the pose and the
    RMS reprojection error (px per point).
    """
    obj = np.asarray(object_points, float)
    q = np.asarray(pixels, float)
    if len(obj) < 4:
        raise FabScanError(f"a board pose needs at least 4 points, got {len(obj)}")
    v = mrcal.unproject(q, *model.intrinsics())
    xn = (v[:, :2] / v[:, 2:3]).astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, xn, np.eye(3), None, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise FabScanError("solvePnP failed on a board detection")
    rt = np.concatenate([rvec.ravel(), tvec.ravel()])
    if refine:
        def f(x):
            return (project_board(model, x, obj) - q).ravel()

        rt = least_squares(f, rt, method="lm", x_scale="jac").x
    e = project_board(model, rt, obj) - q
    return rt, float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


def board_plane(rt_cam_board: np.ndarray) -> np.ndarray:
    """The board's plane ``(n, d)`` (4,) in the camera frame (n is the board's z axis)."""
    R, t = rt_to_Rt(rt_cam_board)
    n = R[:, 2]
    return np.concatenate([n, [n @ t]])


def intersect_rays_plane(rays: np.ndarray, plane: np.ndarray, min_cos: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Points (N,3) where camera rays (N,3, from the origin) meet ``plane`` (4,); and a valid mask.

    Rays within ``asin(min_cos)`` of parallel to the plane, or meeting it behind the camera,
    are invalid (their points are NaN) rather than far away.
    """
    rays = np.asarray(rays, float)
    n, d = plane[:3], plane[3]
    denom = rays @ n
    norm = np.linalg.norm(rays, axis=-1)
    valid = np.abs(denom) > min_cos * norm
    s = np.where(valid, d / np.where(valid, denom, 1.0), np.nan)
    valid &= s > 0
    pts = rays * np.where(valid, s, np.nan)[..., None]
    return pts, valid
