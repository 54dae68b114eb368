"""Turntable axis from a board standing on the turntable, by nonlinear least squares.

Every board pose is modelled as ``T_cam_table · Rz(direction·scale·2π·step/spr) · T_table_board``
and the axis (point and direction), the board's pose on the table, and optionally a step scale
(a check of the microstepping) are solved from all corners of all frames by minimising their
reprojection error through the full lens model. The rotation sign (``direction``) is chosen from
the data. Camera frame, mm, px.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import mrcal
import numpy as np
from scipy.optimize import least_squares

from calib.errors import FabScanError
from calib.pose import board_pose
from calib.rig import Turntable, rotation_about_axis

MIN_POSES = 3

MIN_CLUSTERS = 33
"""The board-point-clustered covariance needs at least this many distinct board points (3x the 11
parameters); with fewer the white-noise covariance is used."""


@dataclass
class BoardObservation:
    """Board points seen in one frame: ``pixels`` (N,2) px of board points ``ids`` (N,) at a step."""

    turntable_step: int
    pixels: np.ndarray
    ids: np.ndarray
    name: str = ""


@dataclass
class TurntableCalibration:
    """Result of :func:`calibrate_turntable`.

    ``turntable``: axis point (on the table surface) and unit up direction in the camera frame,
    with the fitted direction sign. ``rt_table_board`` (6,): the board's pose on the table at step 0.
    ``step_scale``: fitted scale of the step angle (1 = the configured steps per revolution is right).
    ``covariance``: ``axis`` (3,3), ``point`` (3,3) mm², ``step_scale`` (1,1); ``axis_sigma_deg``
    and ``point_sigma_mm`` are their 1-sigma summaries (largest direction).
    ``frame_rms_px`` (Nframes,): reprojection RMS per frame. ``covariance_kind``: ``"clustered by board
    point"`` (see :func:`calibrate_turntable`) or ``"white"`` (too few distinct board points).
    """

    turntable: Turntable
    rt_table_board: np.ndarray
    step_scale: float
    step_scale_sigma: float
    covariance: dict[str, np.ndarray]
    axis_sigma_deg: float
    point_sigma_mm: float
    rms_px: float
    frame_rms_px: np.ndarray
    pixel_sigma: float
    angle_span_deg: float
    warnings: list[str] = field(default_factory=list)
    rejected: int = 0
    covariance_kind: str = "white"


def _tangent_basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 0, 1.0])
    e1 = np.cross(a, t)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(a, e1)


def _kasa_circle(xy: np.ndarray) -> np.ndarray:
    A = np.column_stack([2 * xy, np.ones(len(xy))])
    b = np.sum(xy**2, axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    return sol[:2]


def _T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def initial_axis(
    poses_rt: np.ndarray, steps: np.ndarray, up_hint: np.ndarray = np.array([0.0, -1.0, 0.0])
) -> tuple[np.ndarray, np.ndarray, int]:
    """Axis direction (unit, pointing along ``up_hint``), a point on it, and the rotation sign,
    from per-frame board poses (Nframes,6) and their steps, without iteration."""
    R = [cv2.Rodrigues(np.asarray(r[:3], float))[0] for r in poses_rt]
    ref = int(np.argmin(steps))
    ws = []
    for k in range(len(R)):
        w, _ = cv2.Rodrigues(R[k] @ R[ref].T)
        ws.append(w.ravel())
    ws = np.array(ws)
    ang = np.linalg.norm(ws, axis=1)
    use = ang > np.radians(3)
    if not use.any():
        raise FabScanError("the board poses span less than 3 degrees: turn the table further between frames")
    # all rotation vectors are ± the axis: align their signs before summing
    w0 = ws[use][np.argmax(ang[use])]
    a = np.sum(ws[use] * np.sign(ws[use] @ w0)[:, None], axis=0)
    a /= np.linalg.norm(a)
    if a @ up_hint < 0:
        a = -a
    dsteps = steps - steps[ref]
    s = np.sum((ws[use] @ a) * dsteps[use])
    direction = 1 if s >= 0 else -1
    # board origins go round a circle about the axis
    t = np.array([p[3:] for p in poses_rt])
    e1, e2 = _tangent_basis(a)
    c2 = _kasa_circle(np.column_stack([t @ e1, t @ e2]))
    point = c2[0] * e1 + c2[1] * e2 + np.mean(t @ a) * a
    return a, point, direction


def clustered_covariance(J: np.ndarray, residual: np.ndarray, cluster: np.ndarray, n_params: int) -> np.ndarray:
    """Cluster-robust (sandwich) covariance of a least-squares solution: ``A (sum_g J_g^T r_g r_g^T J_g) A``
    with ``A = (J^T J)^-1``, scaled by ``G/(G-1) (m-1)/(m-n)`` (the usual small-sample factor).

    ``J`` (m, n) the Jacobian and ``residual`` (m,) the residuals at the solution, ``cluster`` (m,) a
    label per residual: residuals of one cluster may be correlated in any way, those of different
    clusters not. On independent errors it estimates the same as ``A σ²``.
    """
    A = np.linalg.inv(J.T @ J)
    labels, inverse = np.unique(cluster, return_inverse=True)
    scores = np.zeros((len(labels), J.shape[1]))
    np.add.at(scores, inverse, J * residual[:, None])  # per cluster: J_g^T r_g
    m, g = len(residual), len(labels)
    factor = g / max(g - 1, 1) * (m - 1) / max(m - n_params, 1)
    return A @ (scores.T @ scores) @ A * factor


def calibrate_turntable(
    model: mrcal.cameramodel,
    object_points: np.ndarray,
    observations: Sequence[BoardObservation],
    steps_per_revolution: int = 3200,
    base_mm: float | None = None,
    fit_step_scale: bool = True,
    up_hint: np.ndarray = np.array([0.0, -1.0, 0.0]),
    camera_uncertainty: bool = True,
    reject_sigma: float = 4.0,
) -> TurntableCalibration:
    """Solve the turntable axis from a board standing on the table, seen at many steps.

    ``object_points`` (N,3) mm in the board frame; each observation holds the pixels of the
    board points it saw. ``base_mm`` is the distance from the board's lowest row of points down
    to the table surface (Horus' "pattern origin distance"); the axis point is put on the table
    surface with it (None: on the lowest row's height, with a warning). ``up_hint`` is the
    camera-frame direction that is roughly up (default: −y, an upright camera). Corners beyond
    ``reject_sigma`` robust sigmas are dropped and the solve repeated (0: keep all). With
    ``camera_uncertainty`` the covariances include what the camera calibration's own uncertainty
    (from the model's optimization inputs, if it keeps them) adds.

    The covariance given the camera is the sandwich clustered by board point
    (:func:`clustered_covariance`), not ``(J^T J)^-1 σ²``: a board point's detection error repeats from
    view to view (its print, where it sits under the light and in the lens; on rendered captures the
    per-corner error is 0.05 px RMS and nearly the same in every seed of the same views), and treated
    as white it made the axis point's σ 1.6x too small (20 rendered seeds: mean χ² 5.1 for 2 dof; now
    2.4). On white noise the two agree. Fewer than ``MIN_CLUSTERS`` distinct points: the white one.
    """
    obs = [o for o in observations if len(o.ids) >= 4]
    if len(obs) < MIN_POSES:
        raise FabScanError(f"only {len(obs)} usable board poses; at least {MIN_POSES} are needed (20+ over 160 degrees recommended)")
    steps = np.array([o.turntable_step for o in obs], float)
    obj = np.asarray(object_points, float)
    poses = np.array([board_pose(model, obj[o.ids], o.pixels)[0] for o in obs])
    a0, p0, direction = initial_axis(poses, steps, up_hint)
    e1, e2 = _tangent_basis(a0)
    spr = float(steps_per_revolution)

    def cam_table(x):
        a = a0 + x[0] * e1 + x[1] * e2
        a /= np.linalg.norm(a)
        p = p0 + x[2] * e1 + x[3] * e2
        R, _ = Turntable(p, a).T_cam_table()
        return R, p, a

    # board pose on the table from the first frame
    R_ct, p_init, _ = cam_table(np.zeros(4))
    ref = 0
    theta0 = direction * 2 * math.pi * steps[ref] / spr
    T_cb = _T(cv2.Rodrigues(poses[ref, :3])[0], poses[ref, 3:])
    T_tb = np.linalg.inv(_T(R_ct @ rotation_about_axis(np.array([0, 0, 1.0]), theta0), p_init)) @ T_cb
    x0 = np.concatenate([np.zeros(4), cv2.Rodrigues(T_tb[:3, :3])[0].ravel(), T_tb[:3, 3], [0.0] if fit_step_scale else []])
    ids_all = [o.ids for o in obs]
    q_all = np.concatenate([o.pixels for o in obs])
    lens = model.intrinsics()

    def points_cam(x):
        R_ct, p, _ = cam_table(x)
        R_tb = cv2.Rodrigues(x[4:7])[0]
        scale = math.exp(x[10]) if fit_step_scale else 1.0
        out = []
        for k, o in enumerate(obs):
            th = direction * scale * 2 * math.pi * steps[k] / spr
            Rz = rotation_about_axis(np.array([0, 0, 1.0]), th)
            X = obj[ids_all[k]] @ R_tb.T + x[7:10]
            out.append((X @ Rz.T) @ R_ct.T + p)
        return np.concatenate(out)

    keep = np.ones(len(q_all), bool)

    def resid(x, intrinsics=None):
        lm, intr = lens if intrinsics is None else (lens[0], intrinsics)
        return (mrcal.project(points_cam(x), lm, intr) - q_all)[keep].ravel()

    # k-sigma outlier rejection: points whose error exceeds reject_sigma robust sigmas (per axis)
    # are dropped and the solve repeated, so one blurred or oblique view does not inflate the noise
    x = x0
    for _ in range(5):
        sol = least_squares(resid, x, method="lm", x_scale="jac")
        x = sol.x
        keep_all = keep.copy()
        keep[:] = True
        e = np.linalg.norm((mrcal.project(points_cam(x), *lens) - q_all), axis=1)
        robust = 1.4826 * np.median(e) / math.sqrt(2 * math.log(2))  # Rayleigh median -> per-axis sigma
        if reject_sigma > 0:
            keep = e <= reject_sigma * robust
        if np.array_equal(keep, keep_all):
            break
    r_all = (mrcal.project(points_cam(x), *lens) - q_all)
    r = sol.fun.reshape(-1, 2)
    m, n = sol.fun.size, x.size
    sigma2 = float(np.sum(sol.fun**2) / max(m - n, 1))
    J = sol.jac
    try:
        cov_x = np.linalg.inv(J.T @ J) * sigma2
    except np.linalg.LinAlgError:
        raise FabScanError("the turntable solve is degenerate: the board poses do not constrain the axis") from None
    point_ids = np.concatenate([np.asarray(o.ids) for o in obs])[keep]
    covariance_kind = "white"
    if len(np.unique(point_ids)) >= MIN_CLUSTERS:
        cov_x = clustered_covariance(J, sol.fun, np.repeat(point_ids, 2), n)
        covariance_kind = "clustered by board point"
    cov_given = cov_x
    if camera_uncertainty:
        from calib.camera_calibration import intrinsics_covariance
        from calib.uncertainty import camera_covariance_contribution

        C = intrinsics_covariance(model)
        if C is not None:
            cov_x = cov_x + camera_covariance_contribution(J, lambda th: resid(x, th), lens[1], C)

    R_ct, p, a = cam_table(x)
    E = np.column_stack([e1, e2])
    # d a / d u: projection of the tangent step onto the sphere at a
    P = np.eye(3) - np.outer(a, a)
    Ja = P @ E / np.linalg.norm(a0 + x[0] * e1 + x[1] * e2)
    cov_axis = Ja @ cov_x[0:2, 0:2] @ Ja.T
    cov_point = E @ cov_x[2:4, 2:4] @ E.T
    cov_axis_given = Ja @ cov_given[0:2, 0:2] @ Ja.T
    cov_point_given = E @ cov_given[2:4, 2:4] @ E.T
    scale = math.exp(x[10]) if fit_step_scale else 1.0
    scale_sigma = scale * math.sqrt(cov_x[10, 10]) if fit_step_scale else 0.0

    # put the axis point on the table surface: the lowest board row, minus the base offset
    R_tb = cv2.Rodrigues(x[4:7])[0]
    z_board = (obj @ R_tb.T + x[7:10])[:, 2]
    warnings = []
    z_table = float(np.min(z_board))
    if base_mm is None:
        warnings.append("no board base offset given: the table surface is taken at the board's lowest row of points")
    else:
        z_table -= float(base_mm)
    p_surface = p + z_table * a
    t_tb = x[7:10] - np.array([0, 0, z_table])

    frame_rms = []
    i = 0
    for o in obs:
        k = len(o.ids)
        frame_rms.append(float(np.sqrt(np.mean(np.sum(r_all[i : i + k] ** 2, axis=1)))))
        i += k
    med = float(np.median(frame_rms))
    for o, fr in zip(obs, frame_rms):
        if fr > max(3 * med, med + 0.3):
            warnings.append(f"{o.name or o.turntable_step}: RMS {fr:.2f} px against a median of {med:.2f} px "
                            "(an oblique or blurred view; consider removing it)")
    span = float(np.degrees(2 * math.pi * (steps.max() - steps.min()) / spr))
    if span < 90:
        warnings.append(f"the board poses span only {span:.0f} degrees: 160 or more pins the axis down much better")
    if len(obs) < 10:
        warnings.append(f"only {len(obs)} board poses: 20 or more are recommended")
    if fit_step_scale and abs(scale - 1) > max(5 * scale_sigma, 0.01):
        better = spr / scale
        warnings.append(
            f"the turntable turned {scale:.4f} times the expected angle per step: the data fit "
            f"{better:.0f} steps per revolution better than the configured {spr:.0f} (check the microstepping)"
        )
    tt = Turntable(p_surface, a, int(steps_per_revolution), direction)
    axis_sigma = float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(cov_axis).max(), 0))))
    point_sigma = float(np.sqrt(max(np.linalg.eigvalsh(cov_point).max(), 0)))
    return TurntableCalibration(
        turntable=tt,
        rt_table_board=np.concatenate([x[4:7], t_tb]),
        step_scale=scale,
        step_scale_sigma=scale_sigma,
        covariance={"axis": cov_axis, "point": cov_point, "step_scale": np.array([[scale_sigma**2]]),
                    "axis_given_camera": cov_axis_given, "point_given_camera": cov_point_given},
        axis_sigma_deg=axis_sigma,
        point_sigma_mm=point_sigma,
        rms_px=float(np.sqrt(np.mean(np.sum(r**2, axis=1)))),
        frame_rms_px=np.array(frame_rms),
        pixel_sigma=math.sqrt(sigma2),
        angle_span_deg=span,
        warnings=warnings,
        rejected=int((~keep).sum()),
        covariance_kind=covariance_kind,
    )
