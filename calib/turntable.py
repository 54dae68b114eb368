"""Turntable axis from a target turning with the table, by nonlinear least squares.

A *target* is any rigid set of points fixed to the turntable and detected in every frame it is
seen in: a board standing on the table (:func:`calibrate_turntable`), ArUco/AprilTag markers lying
on the table with a known layout (the same solve, the layout as the object points), or markers
whose layout is not known (:func:`calibrate_turntable_markers`: each marker's pose on the table is
solved together with the axis). Every point seen at step ``s`` is modelled as
``T_cam_table · Rz(direction·scale·2π·s/spr) · T_table_part · X_part``; the axis (point and
direction), each part's pose on the table and optionally a step scale (a check of the
microstepping) are solved from all points of all frames by minimising their reprojection error
through the full lens model. The rotation sign (``direction``) is chosen from the data, from the
turn each view shows against the turn its step asks for, wrapped, so that any span (a half turn,
a full turn, two turns) gives the right sign. Camera frame, mm, px.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import mrcal
import numpy as np
from scipy.optimize import least_squares

from calib.errors import FabScanError
from calib.pose import board_pose
from calib.rig import Turntable

MIN_POSES = 3

MIN_CLUSTERS = 33
"""The point-clustered covariance needs at least this many distinct target points (3x the 11
parameters of a board solve); with fewer the white-noise covariance is used."""

FIT_WARN_RATIO = 1.5
"""A solve whose noise (per axis) is more than this many times the noise of free per-view poses warns."""
FIT_FAIL_RATIO = 4.0
FIT_FAIL_PX = 1.0
"""... and fails when it is more than ``FIT_FAIL_RATIO`` times that and above ``FIT_FAIL_PX`` px RMS:
the turntable model does not describe the views (a wrong rotation sign or step count, a target that
moved on the table), and its axis is not to be trusted."""

TILT_WARN_DEG = 1.0
"""Markers whose common plane is tilted more than this from the plane perpendicular to the axis warn."""


@dataclass
class BoardObservation:
    """Target points seen in one frame: ``pixels`` (N,2) px of target points ``ids`` (N,) at a step.

    For a board the ids index :meth:`calib.boards.BoardSpec.object_points`; for markers a point id is
    ``4·marker_id + corner`` (corners in OpenCV's order, see :mod:`calib.markers`).
    """

    turntable_step: int
    pixels: np.ndarray
    ids: np.ndarray
    name: str = ""


@dataclass
class TurntableCalibration:
    """Result of :func:`calibrate_turntable` and :func:`calibrate_turntable_markers`.

    ``turntable``: axis point (on the table surface) and unit up direction in the camera frame,
    with the fitted direction sign. ``rt_table_board`` (6,): the target's pose on the table at step 0
    (a board or a known marker layout; zeros for a fitted marker layout, whose parts are in
    ``marker_corners``). ``step_scale``: fitted scale of the step angle (1 = the configured steps per
    revolution is right). ``covariance``: ``axis`` (3,3), ``point`` (3,3) mm² (across the axis),
    ``step_scale`` (1,1); ``axis_sigma_deg`` and ``point_sigma_mm`` are their 1-sigma summaries
    (largest direction). ``frame_rms_px`` (Nframes,): reprojection RMS per frame.
    ``covariance_kind``: ``"clustered by board point"`` (see :func:`calibrate_turntable`) or
    ``"white"`` (too few distinct target points).

    ``pixel_sigma`` is the solve's noise per axis (px); ``noise_px`` the same for free per-view poses
    of the target (its parts: each marker on its own), i.e. the detection noise with no turntable
    model; ``fit_ratio`` = ``pixel_sigma / noise_px`` is about 1 when the turntable model fits.
    ``table_source`` says where the table surface (the axis point's height) came from: ``"base_mm"``
    (the board's lowest row minus its base offset), ``"lowest board row"`` (no base offset known) or
    ``"markers"`` (the plane of the markers lying on the table, at the axis; minus ``base_mm`` if
    given); ``table_sigma_mm`` its 1-sigma along the axis (None: unknown). For markers
    ``table_tilt_deg`` is the angle between their plane and the plane perpendicular to the axis and
    ``table_plane_rms_mm`` their corners' RMS distance from that plane; ``marker_corners`` maps each
    marker id to its corners (4,3) mm in the turntable frame at step 0 (table surface at z = 0).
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
    noise_px: float = float("nan")
    fit_ratio: float = float("nan")
    table_source: str = "base_mm"
    table_sigma_mm: float | None = None
    table_tilt_deg: float | None = None
    table_plane_rms_mm: float | None = None
    marker_corners: dict[int, np.ndarray] = field(default_factory=dict)
    frame_steps: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    frame_names: list[str] = field(default_factory=list)


def _tangent_basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors ``(e1, e2)`` across ``a`` with ``e1 × e2 = a`` (right-handed about ``a``)."""
    t = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 0, 1.0])
    e1 = np.cross(a, t)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(a, e1)


def _concentric_circles(xy: np.ndarray, track: np.ndarray) -> np.ndarray:
    """The common centre (2,) of circles through the points ``xy`` (N,2), one circle per ``track`` label."""
    labels, inv = np.unique(track, return_inverse=True)
    A = np.zeros((len(xy), 2 + len(labels)))
    A[:, :2] = 2 * xy
    A[np.arange(len(xy)), 2 + inv] = 1.0
    sol, *_ = np.linalg.lstsq(A, np.sum(xy**2, axis=1), rcond=None)
    return sol[:2]


def _T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def signed_turn(R: np.ndarray, a: np.ndarray) -> float:
    """The angle (rad, in (-π, π]) of rotation ``R`` (3,3) about the unit axis ``a``, right-handed."""
    s = 0.5 * a @ np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    c = 0.5 * (np.trace(R) - 1.0)
    return math.atan2(s, c)


@dataclass
class TurnRate:
    """How the table turned: ``rate`` = direction × step scale (signed), the RMS (rad) of the
    wrapped differences between the measured and the modelled turns, and the best RMS the other
    sign can reach (``other_rms``). ``ambiguous``: the other sign explains the views nearly as well."""

    rate: float
    rms: float
    other_rms: float

    @property
    def direction(self) -> int:
        return 1 if self.rate >= 0 else -1

    @property
    def ambiguous(self) -> bool:
        return bool(self.other_rms < 3 * self.rms + math.radians(1.0))


def turn_rate(theta: np.ndarray, phi: np.ndarray, fit_scale: bool = True) -> TurnRate:
    """The table's turn per configured radian from views at configured turns ``theta`` (rad, signed,
    from a reference view: ``2π·Δstep/spr``) that show measured turns ``phi`` (rad, wrapped to
    (-π, π], right-handed about the axis).

    Measured turns are known only modulo 2π (a view turned by 200° looks turned by −160°), so each
    candidate rate ω is scored by the RMS of ``wrap(phi − ω·theta)``; the sign of the best ω is the
    rotation direction. With ``fit_scale`` ω's size is searched too (from every power of two from
    1/16 to 16, refined; a near tie goes to the configured scale 1), else it is ±1.
    """
    theta = np.asarray(theta, float)
    phi = np.asarray(phi, float)
    tt = float(theta @ theta)
    if tt <= 0:
        raise FabScanError("the views were all taken at the same turntable step: turn the table between them")
    sizes = [2.0**k for k in range(-4, 5)] if fit_scale else [1.0]
    best: dict[int, tuple[float, float]] = {}
    for sgn in (1, -1):
        cands = []
        for size in sizes:
            w = sgn * size
            if fit_scale:
                for _ in range(8):
                    w += float(_wrap(phi - w * theta) @ theta) / tt
                if w * sgn <= 0:
                    continue
            cands.append((float(np.sqrt(np.mean(_wrap(phi - w * theta) ** 2))), w))
        if not cands:
            best[sgn] = (math.inf, float(sgn))
            continue
        low = min(c[0] for c in cands)
        # on a near tie the rate nearest the configured one (|ω| = 1)
        near = [c for c in cands if c[0] <= 1.2 * low + 1e-9]
        best[sgn] = min(near, key=lambda c: abs(math.log(abs(c[1]))))
    sgn = 1 if best[1][0] <= best[-1][0] else -1
    return TurnRate(rate=best[sgn][1], rms=best[sgn][0], other_rms=best[-sgn][0])


def initial_axis(
    poses_rt: np.ndarray,
    steps: np.ndarray,
    up_hint: np.ndarray = np.array([0.0, -1.0, 0.0]),
    steps_per_revolution: int = 3200,
    fit_step_scale: bool = False,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Axis direction (unit, pointing along ``up_hint``), a point on it, and the rotation sign,
    from per-frame target poses ``rt_cam_target`` (Nframes,6) and their steps, without iteration.
    See :func:`turn_rate` for how the sign is found (it holds over any span)."""
    a, point, rate, _ = _initial_from_poses(poses_rt, steps, up_hint, steps_per_revolution, fit_step_scale)
    return a, point, rate.direction


def _initial_from_poses(poses_rt, steps, up_hint, spr, fit_scale) -> tuple[np.ndarray, np.ndarray, TurnRate, float]:
    """``initial_axis`` and the :class:`TurnRate`, and the angle the poses span (rad)."""
    R = [cv2.Rodrigues(np.asarray(r[:3], float))[0] for r in poses_rt]
    steps = np.asarray(steps, float)
    ref = int(np.argmin(steps))
    rel = [R[k] @ R[ref].T for k in range(len(R))]
    ws = np.array([cv2.Rodrigues(Rk)[0].ravel() for Rk in rel])
    ang = np.linalg.norm(ws, axis=1)
    use = ang > np.radians(3)
    if not use.any():
        raise FabScanError("the target's poses span less than 3 degrees: turn the table further between frames")
    # every rotation vector is ± the axis (beyond a half turn the sign flips): align before summing
    w0 = ws[use][np.argmax(ang[use])]
    a = np.sum(ws[use] * np.sign(ws[use] @ w0)[:, None], axis=0)
    a /= np.linalg.norm(a)
    if a @ up_hint < 0:
        a = -a
    phi = np.array([signed_turn(Rk, a) for Rk in rel])
    theta = 2 * math.pi * (steps - steps[ref]) / spr
    rate = turn_rate(theta, phi, fit_scale)
    # the axis line holds the points each relative motion leaves fixed: (I - R_rel) x = t_rel
    t = np.array([p[3:] for p in poses_rt], float)
    A = np.concatenate([np.eye(3) - rel[k] for k in np.flatnonzero(use)])
    b = np.concatenate([t[k] - rel[k] @ t[ref] for k in np.flatnonzero(use)])
    x0, *_ = np.linalg.lstsq(A, b, rcond=None)
    point = x0 - (x0 @ a) * a + np.mean(t @ a) * a
    return a, point, rate, float(np.max(ang))


def clustered_covariance(J: np.ndarray, residual: np.ndarray, cluster: np.ndarray, n_params: int) -> np.ndarray:
    """Cluster-robust (sandwich) covariance of a least-squares solution: ``A (sum_g J_g^T r_g r_g^T J_g) A``
    with ``A = (J^T J)^-1``, scaled by ``G/(G-1) (m-1)/(m-n)`` (the usual small-sample factor).

    ``J`` (m, n) the Jacobian and ``residual`` (m,) the residuals at the solution, ``cluster`` (m,) a
    label per residual: residuals of one cluster may be correlated in any way, those of different
    clusters not. On independent errors it estimates the same as ``A σ²``.
    """
    from calib.uncertainty import cluster_score_outer

    A = np.linalg.inv(J.T @ J)
    meat, g = cluster_score_outer(J * residual[:, None], cluster)  # per cluster: J_g^T r_g
    m = len(residual)
    factor = g / max(g - 1, 1) * (m - 1) / max(m - n_params, 1)
    return A @ meat @ A * factor


# ---------------------------------------------------------------------------------------------
# the solve over rigid parts


@dataclass
class _Points:
    """All observed target points: pixel ``q`` (M,2), ``frame`` (M,) index, ``part`` (M,) index and
    ``local`` (M,3) mm coordinates in that part's frame, ``cluster`` (M,) the target point's id."""

    q: np.ndarray
    frame: np.ndarray
    part: np.ndarray
    local: np.ndarray
    cluster: np.ndarray


@dataclass
class _Solved:
    x: np.ndarray
    direction: int
    cost: float
    keep: np.ndarray
    fun: np.ndarray
    jac: np.ndarray
    r_all: np.ndarray
    cam_table: Callable
    table_points: Callable  # x -> (M,3) every observed point in the table frame (step 0)
    part_poses: Callable  # x -> (P,6)
    resid: Callable


def _solve_parts(model, pts: _Points, steps: np.ndarray, spr: float, n_parts: int, a0, p0, direction: int,
                 parts0: np.ndarray, scale0: float, fit_step_scale: bool, reject_sigma: float) -> _Solved:
    """Least squares over the axis (tangent coordinates about ``a0``, ``p0``), the parts' poses on the
    table (P,6 rt, table frame at step 0) and the log step scale, with k-sigma outlier rejection."""
    e1, e2 = _tangent_basis(a0)
    lens = model.intrinsics()
    step_of = steps[pts.frame]
    n_axis = 4
    sl_parts = slice(n_axis, n_axis + 6 * n_parts)

    def cam_table(x):
        a = a0 + x[0] * e1 + x[1] * e2
        a /= np.linalg.norm(a)
        p = p0 + x[2] * e1 + x[3] * e2
        R, _ = Turntable(p, a).T_cam_table()
        return R, p, a

    def part_poses(x):
        return x[sl_parts].reshape(n_parts, 6)

    def table_points(x):
        rt = part_poses(x)
        Rp = np.array([cv2.Rodrigues(r[:3])[0] for r in rt])
        return np.einsum("mij,mj->mi", Rp[pts.part], pts.local) + rt[pts.part, 3:]

    def points_cam(x):
        R_ct, p, _ = cam_table(x)
        X = table_points(x)
        scale = math.exp(x[-1]) if fit_step_scale else 1.0
        th = direction * scale * 2 * math.pi * step_of / spr
        c, s = np.cos(th), np.sin(th)
        Xr = np.column_stack([c * X[:, 0] - s * X[:, 1], s * X[:, 0] + c * X[:, 1], X[:, 2]])
        return Xr @ R_ct.T + p

    keep = np.ones(len(pts.q), bool)

    def resid(x, intrinsics=None):
        lm, intr = lens if intrinsics is None else (lens[0], intrinsics)
        return (mrcal.project(points_cam(x), lm, intr) - pts.q)[keep].ravel()

    x = np.concatenate([np.zeros(n_axis), np.asarray(parts0, float).ravel(),
                        [math.log(scale0)] if fit_step_scale else []])
    for _ in range(5):
        sol = least_squares(resid, x, method="lm", x_scale="jac")
        x = sol.x
        keep_all = keep.copy()
        keep[:] = True
        e = np.linalg.norm(mrcal.project(points_cam(x), *lens) - pts.q, axis=1)
        robust = 1.4826 * np.median(e) / math.sqrt(2 * math.log(2))  # Rayleigh median -> per-axis sigma
        if reject_sigma > 0:
            keep = e <= reject_sigma * robust
        if np.array_equal(keep, keep_all):
            break
    r_all = mrcal.project(points_cam(x), *lens) - pts.q
    return _Solved(x, direction, float(np.sum(sol.fun**2)), keep, sol.fun, sol.jac, r_all, cam_table,
                   table_points, part_poses, resid)


def _free_noise(sq_sums: Sequence[float], n_points: Sequence[int]) -> float:
    """Per-axis noise of free per-view poses: their squared residuals (px², one sum per view) over their
    degrees of freedom (2 per point, 6 per pose), leaving out views more than 10 times the median's noise
    (a misdetected corner there would otherwise set the scale the solve is judged against)."""
    sq = np.asarray(sq_sums, float)
    dof = 2 * np.asarray(n_points, float) - 6
    ok = dof > 0
    if not ok.any():
        return float("nan")
    per = sq[ok] / dof[ok]
    keep = per <= 100 * np.median(per)
    return math.sqrt(float(np.sum(sq[ok][keep]) / np.sum(dof[ok][keep])))


def _finish(model, solved: _Solved, pts: _Points, obs: Sequence[BoardObservation], steps: np.ndarray, spr: float,
            fit_step_scale: bool, camera_uncertainty: bool, noise_px: float, table: Callable,
            warnings: list[str], what: str) -> TurntableCalibration:
    """Covariances, checks and the result, given the table surface's height ``table(x)`` in the table frame."""
    x, keep = solved.x, solved.keep
    m, n = solved.fun.size, x.size
    sigma2 = float(np.sum(solved.fun**2) / max(m - n, 1))
    J = solved.jac
    try:
        cov_x = np.linalg.inv(J.T @ J) * sigma2
    except np.linalg.LinAlgError:
        raise FabScanError(f"the turntable solve is degenerate: the {what} poses do not constrain the axis") from None
    point_ids = pts.cluster[keep]
    covariance_kind = "white"
    if len(np.unique(point_ids)) >= MIN_CLUSTERS:
        cov_x = clustered_covariance(J, solved.fun, np.repeat(point_ids, 2), n)
        covariance_kind = "clustered by board point"
    cov_given = cov_x
    if camera_uncertainty:
        from calib.camera_calibration import intrinsics_covariance
        from calib.uncertainty import camera_covariance_contribution

        C = intrinsics_covariance(model)
        if C is not None:
            cov_x = cov_x + camera_covariance_contribution(J, lambda th: solved.resid(x, th), model.intrinsics()[1], C)

    R_ct, p, a = solved.cam_table(x)
    a0 = solved.cam_table(np.zeros_like(x))[2]
    e1, e2 = _tangent_basis(a0)
    E = np.column_stack([e1, e2])
    # d a / d u: projection of the tangent step onto the sphere at a
    P = np.eye(3) - np.outer(a, a)
    Ja = P @ E / np.linalg.norm(a0 + x[0] * e1 + x[1] * e2)
    cov_axis = Ja @ cov_x[0:2, 0:2] @ Ja.T
    cov_point = E @ cov_x[2:4, 2:4] @ E.T
    cov_axis_given = Ja @ cov_given[0:2, 0:2] @ Ja.T
    cov_point_given = E @ cov_given[2:4, 2:4] @ E.T
    scale = math.exp(x[-1]) if fit_step_scale else 1.0
    scale_sigma = scale * math.sqrt(cov_x[-1, -1]) if fit_step_scale else 0.0

    # the table surface: its height in the table frame and that height's sigma (finite differences)
    z_table, z_info = table(x)
    z_sigma = None
    if z_info.get("sigma", True):
        h = np.sqrt(np.clip(np.diag(cov_x), 1e-18, None)) * 1e-3
        gz = np.array([(table(x + h[i] * np.eye(n)[i])[0] - z_table) / h[i] for i in range(n)])
        z_sigma = float(math.sqrt(max(gz @ cov_x @ gz, 0.0)))
    p_surface = p + z_table * a

    r_all = solved.r_all
    frame_rms = np.array([float(np.sqrt(np.mean(np.sum(r_all[pts.frame == k] ** 2, axis=1))))
                          for k in range(len(obs))])
    rms = float(np.sqrt(np.mean(np.sum(solved.fun.reshape(-1, 2) ** 2, axis=1))))
    pixel_sigma = math.sqrt(sigma2)
    ratio = pixel_sigma / noise_px if noise_px > 0 else float("nan")
    direction = solved.direction
    if ratio > FIT_FAIL_RATIO and rms > FIT_FAIL_PX:
        raise FabScanError(
            f"the turntable model does not fit the {what} views: reprojection RMS {rms:.2f} px, {ratio:.1f} times "
            f"the noise of free per-view poses ({noise_px:.2f} px per axis) — a wrong rotation sign or step count, "
            "or a target that moved on the table; nothing was solved")
    if ratio > FIT_WARN_RATIO:
        warnings.append(f"the solve's noise is {ratio:.1f} times that of free per-view poses ({pixel_sigma:.3f} "
                        f"against {noise_px:.3f} px per axis): the turntable model fits the views only roughly "
                        "(a wobbling table, a target that slipped, or detection errors the views do not share)")
    rejected = int((~keep).sum())
    if rejected > 0.1 * len(keep):
        warnings.append(f"{rejected} of {len(keep)} points ({100 * rejected / len(keep):.0f} %) were rejected as "
                        "outliers: check the views")
    med = float(np.median(frame_rms))
    for o, fr in zip(obs, frame_rms):
        if fr > max(3 * med, med + 0.3):
            warnings.append(f"{o.name or o.turntable_step}: RMS {fr:.2f} px against a median of {med:.2f} px "
                            "(an oblique or blurred view; consider removing it)")
    span = float(np.degrees(2 * math.pi * (steps.max() - steps.min()) / spr))
    if span < 90:
        warnings.append(f"the {what} poses span only {span:.0f} degrees: 160 or more pins the axis down much better")
    if len(obs) < 10:
        warnings.append(f"only {len(obs)} {what} poses: 20 or more are recommended")
    if fit_step_scale and abs(scale - 1) > max(5 * scale_sigma, 0.01):
        better = spr / scale
        warnings.append(
            f"the turntable turned {scale:.4f} times the expected angle per step: the data fit "
            f"{better:.0f} steps per revolution better than the configured {spr:.0f} (check the microstepping)"
        )
    tt = Turntable(p_surface, a, int(spr), direction)
    axis_sigma = float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(cov_axis).max(), 0))))
    point_sigma = float(np.sqrt(max(np.linalg.eigvalsh(cov_point).max(), 0)))
    return TurntableCalibration(
        turntable=tt,
        rt_table_board=np.zeros(6),
        step_scale=scale,
        step_scale_sigma=scale_sigma,
        covariance={"axis": cov_axis, "point": cov_point, "step_scale": np.array([[scale_sigma**2]]),
                    "axis_given_camera": cov_axis_given, "point_given_camera": cov_point_given},
        axis_sigma_deg=axis_sigma,
        point_sigma_mm=point_sigma,
        rms_px=rms,
        frame_rms_px=frame_rms,
        pixel_sigma=pixel_sigma,
        angle_span_deg=span,
        warnings=warnings,
        rejected=rejected,
        covariance_kind=covariance_kind,
        noise_px=noise_px,
        fit_ratio=ratio,
        table_source=z_info["source"],
        table_sigma_mm=z_sigma,
        table_tilt_deg=z_info.get("tilt_deg"),
        table_plane_rms_mm=z_info.get("plane_rms_mm"),
        frame_steps=steps.astype(int),
        frame_names=[o.name for o in obs],
    )


def _solve_with_sign(solve: Callable[[int], _Solved], rate: TurnRate, noise_px: float,
                     warnings: list[str]) -> _Solved:
    """Solve with the sign the views show; where the other sign explains them nearly as well, solve
    both and keep the better fit, or fail if both fit and neither is clearly better."""
    first = solve(rate.direction)
    if not rate.ambiguous:
        return first
    other = solve(-rate.direction)
    lo, hi = sorted((first, other), key=lambda s: s.cost)
    sigma = math.sqrt(lo.cost / max(lo.fun.size - lo.x.size, 1))
    if hi.cost < 2.0 * lo.cost and not sigma > FIT_WARN_RATIO * noise_px:
        raise FabScanError(
            "the turntable's rotation sign is ambiguous: the views fit both directions (e.g. views half a turn "
            "apart); take views closer together, at least every 90 degrees")
    if hi.cost >= 2.0 * lo.cost:
        warnings.append("the rotation sign was close to ambiguous from the views' turns; "
                        "the better-fitting one was kept")
    return lo


def _plane_table(points: np.ndarray) -> tuple[float, float, float]:
    """Plane through ``points`` (N,3) (table frame): its height at the axis (x = y = 0), its tilt from
    the plane perpendicular to the axis (deg) and the points' RMS distance from it (mm)."""
    c = points.mean(axis=0)
    _, s, vt = np.linalg.svd(points - c, full_matrices=False)
    nrm = vt[2] if vt[2, 2] >= 0 else -vt[2]
    z0 = float(c[2] + (nrm[0] * c[0] + nrm[1] * c[1]) / nrm[2])
    tilt = float(np.degrees(math.acos(min(1.0, abs(nrm[2])))))
    return z0, tilt, float(s[2] / math.sqrt(len(points)))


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
    markers: bool = False,
) -> TurntableCalibration:
    """Solve the turntable axis from a board standing on the table (or markers with a known layout),
    seen at many steps.

    ``object_points`` (N,3) mm in the target frame; each observation holds the pixels of the
    target points it saw. ``base_mm`` is the distance from the board's lowest row of points down
    to the table surface (Horus' "pattern origin distance"); the axis point is put on the table
    surface with it (None: on the lowest row's height, with a warning). With ``markers`` the target is
    markers lying on the table (a known layout, point ids ``4·id + corner``): the table surface is
    their plane at the axis (minus ``base_mm`` if given) and "up" is the side the camera sees them
    from. ``up_hint`` is the camera-frame direction that is roughly up (default: −y, an upright camera).
    Points beyond ``reject_sigma`` robust sigmas are dropped and the solve repeated (0: keep all). With
    ``camera_uncertainty`` the covariances include what the camera calibration's own uncertainty
    (from the model's optimization inputs, if it keeps them) adds.

    The covariance given the camera is the sandwich clustered by board point
    (:func:`clustered_covariance`), not ``(J^T J)^-1 σ²``: a board point's detection error repeats from
    view to view (its print, where it sits under the light and in the lens; on rendered captures the
    per-corner error is 0.05 px RMS and nearly the same in every seed of the same views), and treated
    as white it made the axis point's σ 1.6x too small (20 rendered seeds: mean χ² 5.1 for 2 dof; now
    2.4). On white noise the two agree. Fewer than ``MIN_CLUSTERS`` distinct points: the white one.

    A solve whose noise is far above that of free per-view poses fails (see :data:`FIT_FAIL_RATIO`);
    a rotation sign the views cannot tell fails too.
    """
    what = "marker" if markers else "board"
    obs = [o for o in observations if len(o.ids) >= 4]
    if len(obs) < MIN_POSES:
        raise FabScanError(f"only {len(obs)} usable {what} poses; at least {MIN_POSES} are needed "
                           "(20+ over 160 degrees recommended)")
    steps = np.array([o.turntable_step for o in obs], float)
    obj = np.asarray(object_points, float)
    spr = float(steps_per_revolution)
    fitted = [board_pose(model, obj[o.ids], o.pixels) for o in obs]
    poses = np.array([f[0] for f in fitted])
    noise_px = _free_noise([f[1] ** 2 * len(o.ids) for f, o in zip(fitted, obs)], [len(o.ids) for o in obs])
    warnings: list[str] = []
    if markers:
        # markers are seen from above the table: up is the camera's side of the target
        up_hint = -np.mean(poses[:, 3:], axis=0)
    # the start from the views that pin their pose down (one marker alone may show its mirror pose)
    sure = np.array([len(o.ids) >= 8 for o in obs]) if markers else np.ones(len(obs), bool)
    sure = sure if sure.sum() >= MIN_POSES else np.ones(len(obs), bool)
    a0, p0, rate, _ = _initial_from_poses(poses[sure], steps[sure], up_hint, spr, fit_step_scale)
    first = int(np.flatnonzero(sure)[0])
    if not markers and abs(a0 @ up_hint) / np.linalg.norm(up_hint) < 0.3:
        warnings.append("the axis is nearly perpendicular to the up hint: which way is up (and so the sign of the "
                        "rotation) may be wrong")
    pts = _Points(np.concatenate([o.pixels for o in obs]),
                  np.concatenate([np.full(len(o.ids), k) for k, o in enumerate(obs)]),
                  np.zeros(sum(len(o.ids) for o in obs), int),
                  np.concatenate([obj[o.ids] for o in obs]),
                  np.concatenate([np.asarray(o.ids) for o in obs]))
    scale0 = abs(rate.rate) if fit_step_scale else 1.0

    def solve(direction: int) -> _Solved:
        # the target's pose on the table from the first (sure) frame
        R_ct, _ = Turntable(p0, a0).T_cam_table()
        theta0 = direction * scale0 * 2 * math.pi * steps[first] / spr
        Rz = cv2.Rodrigues(np.array([0.0, 0.0, theta0]))[0]
        T_cb = _T(cv2.Rodrigues(poses[first, :3])[0], poses[first, 3:])
        T_tb = np.linalg.inv(_T(R_ct @ Rz, p0)) @ T_cb
        part0 = np.concatenate([cv2.Rodrigues(T_tb[:3, :3])[0].ravel(), T_tb[:3, 3]])
        return _solve_parts(model, pts, steps, spr, 1, a0, p0, direction, part0[None], scale0, fit_step_scale,
                            reject_sigma)

    solved = _solve_with_sign(solve, rate, noise_px, warnings)

    def table(x):
        rt = solved.part_poses(x)[0]
        X = obj[np.unique(pts.cluster)] @ cv2.Rodrigues(rt[:3])[0].T + rt[3:]
        if markers:
            z0, tilt, prms = _plane_table(X)
            return z0 - (base_mm or 0.0), {"source": "markers", "tilt_deg": tilt, "plane_rms_mm": prms}
        z = float(np.min(obj @ cv2.Rodrigues(rt[:3])[0].T[:, 2] + rt[5]))
        if base_mm is None:
            return z, {"source": "lowest board row", "sigma": False}
        return z - float(base_mm), {"source": "base_mm"}

    if not markers and base_mm is None:
        warnings.append("no board base offset given: the table surface is taken at the board's lowest row of points")
    cal = _finish(model, solved, pts, obs, steps, spr, fit_step_scale, camera_uncertainty, noise_px, table,
                  warnings, what)
    z_table = table(solved.x)[0]
    rt = solved.part_poses(solved.x)[0]
    cal.rt_table_board = np.concatenate([rt[:3], rt[3:] - np.array([0, 0, z_table])])
    if markers:
        R = cv2.Rodrigues(rt[:3])[0]
        ids = np.unique(pts.cluster)
        for mid in np.unique(ids // 4):
            c = obj[4 * mid: 4 * mid + 4] @ R.T + rt[3:] - np.array([0, 0, z_table])
            cal.marker_corners[int(mid)] = c
        _marker_table_warnings(cal)
    return cal


def _marker_table_warnings(cal: TurntableCalibration) -> None:
    if cal.table_tilt_deg is not None and cal.table_tilt_deg > TILT_WARN_DEG:
        cal.warnings.append(
            f"the markers' plane is tilted {cal.table_tilt_deg:.2f} degrees from the plane perpendicular to the axis "
            "(a wobbling plate, or markers not lying flat): the table surface is their plane's height at the axis")
    if cal.table_plane_rms_mm is not None and cal.table_plane_rms_mm > 0.5:
        cal.warnings.append(
            f"the markers do not lie in one plane (corners {cal.table_plane_rms_mm:.2f} mm RMS from it): if they are "
            "not all on the table, give the layout or the table's offset (--base-mm)")


def marker_square(size_mm: float) -> np.ndarray:
    """The corners (4,3) mm of one square marker of side ``size_mm`` in its own frame: centre at the
    origin, x to the right and y down in the marker's image, z into the marker; in OpenCV's detection
    order (top-left, top-right, bottom-right, bottom-left)."""
    h = size_mm / 2
    return np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])


def _marker_view_poses(model, square: np.ndarray, pixels: np.ndarray) -> tuple[list[np.ndarray], float]:
    """Camera-from-marker poses (rt) consistent with one marker's 4 corners ``pixels`` (4,2): both of
    the planar pose ambiguity's solutions (IPPE on the undistorted corners, each refined through the
    full lens model), best first; and the best one's squared reprojection error sum (px²)."""
    lens = model.intrinsics()
    q = np.asarray(pixels, float)
    v = mrcal.unproject(q, *lens)
    xn = (v[:, :2] / v[:, 2:3]).astype(np.float64)
    n, rvecs, tvecs, _ = cv2.solvePnPGeneric(square, xn, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE)
    if not n:
        raise FabScanError("a marker's pose could not be found from its corners")

    def f(rt):
        return (mrcal.project(mrcal.transform_point_rt(rt, square), *lens) - q).ravel()

    cands = []
    for r, t in zip(rvecs[:n], tvecs[:n]):
        sol = least_squares(f, np.concatenate([r.ravel(), t.ravel()]), method="lm", x_scale="jac")
        cands.append((float(np.sum(sol.fun**2)), sol.x))
    cands.sort(key=lambda c: c[0])
    return [c[1] for c in cands], cands[0][0]


def calibrate_turntable_markers(
    model: mrcal.cameramodel,
    observations: Sequence[BoardObservation],
    marker_mm: float,
    steps_per_revolution: int = 3200,
    base_mm: float | None = None,
    fit_step_scale: bool = True,
    camera_uncertainty: bool = True,
    reject_sigma: float = 4.0,
    min_views: int = MIN_POSES,
) -> TurntableCalibration:
    """Solve the turntable axis from square markers on the table whose layout is not known.

    Each observation holds the corners of the markers seen in one frame, point id ``4·marker_id +
    corner`` (corners in :func:`marker_square`'s order), ``marker_mm`` the side of every marker (its
    black square). Each marker's pose on the table (6 dof: flat or not) is solved with the axis and the
    step scale; markers seen in fewer than ``min_views`` views are left out (with a warning). The
    table surface is the markers' plane at the axis (minus ``base_mm``, if the markers lie that far
    above the table), and "up" is the side the camera sees the markers from. The covariance is the
    white one (a few markers' corners are too few clusters for the sandwich of
    :func:`calibrate_turntable`); its other options are as there.

    Initial values: each marker's centre (its pose from its 4 corners alone) traces a circle about
    the axis, so the circles' common plane gives the axis direction, their common centre a point on
    it, and the angle each has gone round the turn and its sign (:func:`turn_rate`); then each
    marker's pose on the table is the consensus of its per-view poses (per view, the one of the planar
    ambiguity's two solutions nearer the consensus).
    """
    if not marker_mm > 0:
        raise FabScanError(f"the marker size must be positive, got {marker_mm}")
    square = marker_square(marker_mm)
    spr = float(steps_per_revolution)
    obs_all = [o for o in observations if len(o.ids) >= 4]
    seen: dict[int, int] = {}
    for o in obs_all:
        for mid in np.unique(np.asarray(o.ids) // 4):
            seen[int(mid)] = seen.get(int(mid), 0) + 1
    warnings: list[str] = []
    dropped = sorted(m for m, c in seen.items() if c < min_views)
    kept_ids = sorted(m for m, c in seen.items() if c >= min_views)
    if not kept_ids:
        raise FabScanError(f"no marker was seen in {min_views} or more views (seen: "
                           f"{', '.join(f'id {m} in {c}' for m, c in sorted(seen.items())) or 'none'}); "
                           "at least one marker in 3 views over 20+ degrees is needed")
    if dropped:
        warnings.append(f"markers {', '.join(map(str, dropped))} were seen in fewer than {min_views} views and are "
                        "left out")
    part_of = {m: i for i, m in enumerate(kept_ids)}
    # per view and marker: its corners complete (4 of them, in order), one track per marker
    obs, per = [], []
    for o in obs_all:
        ids = np.asarray(o.ids)
        rows = []
        for mid in kept_ids:
            sel = np.flatnonzero(ids // 4 == mid)
            if len(sel) == 4:
                order = sel[np.argsort(ids[sel] % 4)]
                if np.array_equal(ids[order] % 4, np.arange(4)):
                    rows.append((mid, order))
        if rows:
            keep_sel = np.concatenate([r[1] for r in rows])
            obs.append(BoardObservation(o.turntable_step, np.asarray(o.pixels, float)[keep_sel], ids[keep_sel], o.name))
            per.append([r[0] for r in rows])
    if len(obs) < MIN_POSES:
        raise FabScanError(f"only {len(obs)} views show a marker; at least {MIN_POSES} are needed "
                           "(36+ over a full turn recommended)")
    steps = np.array([o.turntable_step for o in obs], float)

    # per view and marker: its pose from its own corners (both planar solutions), for the start
    views = []  # (view k, marker id, [rt candidates])
    sq_sums = []
    for k, o in enumerate(obs):
        for j, mid in enumerate(per[k]):
            q = o.pixels[4 * j: 4 * j + 4]
            cands, err = _marker_view_poses(model, square, q)
            views.append((k, mid, cands))
            sq_sums.append(err)
    noise_px = _free_noise(sq_sums, [4] * len(sq_sums))

    # the axis from the markers' centre tracks: their circles' common plane and centre
    C = np.array([v[2][0][3:] for v in views])
    track = np.array([v[1] for v in views])
    k_of = np.array([v[0] for v in views])
    centred = []
    for mid in kept_ids:
        sel = track == mid
        centred.append(C[sel] - C[sel].mean(axis=0))
    _, sv, vt = np.linalg.svd(np.concatenate(centred), full_matrices=False)
    if sv[1] < 1e-3 * max(sv[0], 1e-12) or sv[1] < 0.5:
        raise FabScanError("the markers' centres hardly move between the views: turn the table further, or put "
                           "markers away from the axis")
    a0 = vt[2]
    # up is the camera's side of the markers (they are seen from above the table)
    normals = np.array([-cv2.Rodrigues(v[2][0][:3])[0][:, 2] for v in views])
    if a0 @ normals.mean(axis=0) < 0:
        a0 = -a0
    e1, e2 = _tangent_basis(a0)
    uv = np.column_stack([C @ e1, C @ e2])
    c2 = _concentric_circles(uv, track)
    p0 = c2[0] * e1 + c2[1] * e2 + np.mean(C @ a0) * a0
    ang = np.arctan2(uv[:, 1] - c2[1], uv[:, 0] - c2[0])
    theta, phi = [], []
    for mid in kept_ids:
        sel = np.flatnonzero(track == mid)
        ref = sel[np.argmin(steps[k_of[sel]])]
        theta.append(2 * math.pi * (steps[k_of[sel]] - steps[k_of[ref]]) / spr)
        phi.append(_wrap(ang[sel] - ang[ref]))
    theta, phi = np.concatenate(theta), np.concatenate(phi)
    if np.max(np.abs(phi)) < math.radians(3) and np.max(np.abs(theta)) < math.radians(3):
        raise FabScanError("the markers' views span less than 3 degrees: turn the table further between frames")
    rate = turn_rate(theta, phi, fit_step_scale)
    scale0 = abs(rate.rate) if fit_step_scale else 1.0
    R_ct0, _ = Turntable(p0, a0).T_cam_table()

    # observed points: part = marker, local = its square's corner
    pts = _Points(np.concatenate([o.pixels for o in obs]),
                  np.concatenate([np.full(len(o.ids), k) for k, o in enumerate(obs)]),
                  np.concatenate([[part_of[int(i) // 4] for i in o.ids] for o in obs]).astype(int),
                  np.concatenate([square[np.asarray(o.ids) % 4] for o in obs]),
                  np.concatenate([np.asarray(o.ids) for o in obs]))

    def parts_start(direction: int) -> np.ndarray:
        out = np.zeros((len(kept_ids), 6))
        for mid in kept_ids:
            cand_table = []
            for k, m, cands in views:
                if m != mid:
                    continue
                th = direction * scale0 * 2 * math.pi * steps[k] / spr
                Rz = cv2.Rodrigues(np.array([0.0, 0.0, th]))[0]
                M = (R_ct0 @ Rz).T
                cand_table.append([(M @ cv2.Rodrigues(c[:3])[0], M @ (c[3:] - p0)) for c in cands])
            chosen = [c[0] for c in cand_table]
            for _ in range(3):
                U, _, Vt = np.linalg.svd(sum(R for R, _ in chosen))
                Rm = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
                chosen = [min(cs, key=lambda c: np.linalg.norm(c[0] - Rm)) for cs in cand_table]
            U, _, Vt = np.linalg.svd(sum(R for R, _ in chosen))
            Rm = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
            tm = np.median(np.array([t for _, t in chosen]), axis=0)
            out[part_of[mid]] = np.concatenate([cv2.Rodrigues(Rm)[0].ravel(), tm])
        return out

    def solve(direction: int) -> _Solved:
        return _solve_parts(model, pts, steps, spr, len(kept_ids), a0, p0, direction, parts_start(direction), scale0,
                            fit_step_scale, reject_sigma)

    solved = _solve_with_sign(solve, rate, noise_px, warnings)
    corners_all = np.array([square] * len(kept_ids))

    def corners_table(x):
        rt = solved.part_poses(x)
        return np.concatenate([corners_all[i] @ cv2.Rodrigues(rt[i, :3])[0].T + rt[i, 3:] for i in range(len(rt))])

    def table(x):
        z0, tilt, prms = _plane_table(corners_table(x))
        return z0 - (base_mm or 0.0), {"source": "markers", "tilt_deg": tilt, "plane_rms_mm": prms}

    # the white covariance: the markers' corners are few clusters
    pts_white = _Points(pts.q, pts.frame, pts.part, pts.local, np.zeros(len(pts.q), int))
    cal = _finish(model, solved, pts_white, obs, steps, spr, fit_step_scale, camera_uncertainty, noise_px, table,
                  warnings, "marker")
    z_table = table(solved.x)[0]
    X = corners_table(solved.x) - np.array([0, 0, z_table])
    cal.marker_corners = {mid: X[4 * i: 4 * i + 4] for i, mid in enumerate(kept_ids)}
    _marker_table_warnings(cal)
    return cal
