"""Laser planes (fixed, or on a stepper turning about an axis) from laser stripes on a board.

Pipeline per observation: the board's pose (from its corners, through the full lens model), the
sub-pixel laser stripe on the board, and the 3D stripe points where the undistorted rays meet the
board plane. A robust total-least-squares plane seeds an image-space refinement of the plane(s),
the stepper axis and every board pose together: board corners against their projections, and laser
pixels against the image of the line where the laser plane cuts the board. Camera frame, mm, px.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import mrcal
import numpy as np
from scipy.optimize import least_squares

from calib.errors import FabScanError
from calib.pose import board_plane, board_pose, intersect_rays_plane, project_board
from calib.rig import Laser, LaserAxis, rotation_about_axis

MIN_POSES = 3
MIN_STRIPE_SPREAD_MM = 2.0  # stripe points must spread this far across their line (2nd principal std)


@dataclass
class Stripe:
    """The laser stripe's centre pixels (M,2) px on the board, at one laser step."""

    laser_step: int
    pixels: np.ndarray


@dataclass
class LaserView:
    """One board pose and the laser stripes seen on it (one per laser step).

    ``board_pixels`` (N,2) px of board points ``board_ids`` (N,), from the board frame taken at
    ``turntable_step``; ``stripes`` from the laser/background pairs at the same turntable step.
    """

    board_pixels: np.ndarray
    board_ids: np.ndarray
    stripes: list[Stripe]
    turntable_step: int = 0
    name: str = ""


@dataclass
class LaserCalibration:
    """Result of :func:`calibrate_laser`.

    ``laser``: plane at step 0 (and axis for a stepper laser). ``covariance``: ``plane`` (4,4) of
    (nx, ny, nz, d), and for a stepper laser ``axis_direction`` (3,3), ``axis_point`` (3,3),
    ``step_scale`` (1,1). ``plane_rms_mm``: RMS distance of the 3D stripe points from the fitted
    plane(s); ``laser_rms_px``/``corner_rms_px``: image residuals of each group after refinement.
    """

    laser: Laser
    covariance: dict[str, np.ndarray]
    normal_sigma_deg: float
    distance_sigma_mm: float
    axis_sigma_deg: float | None
    step_scale: float
    plane_rms_mm: float
    laser_rms_px: float
    corner_rms_px: float
    points_cam: list[np.ndarray]
    per_observation: list[dict]
    warnings: list[str] = field(default_factory=list)


def fit_plane(points: np.ndarray, reject_k: float = 4.5, iterations: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Robust total-least-squares plane ``(n, d)`` through points (N,3); and the inlier mask.

    SVD fit, then points farther than ``reject_k`` robust sigmas (1.4826·MAD) are dropped and the
    fit repeated. The normal is oriented so that ``d >= 0`` (the camera is on the negative side).
    """
    pts = np.asarray(points, float)
    if len(pts) < 3:
        raise FabScanError(f"a plane needs at least 3 points, got {len(pts)}")
    keep = np.all(np.isfinite(pts), axis=1)
    for _ in range(iterations):
        c = pts[keep].mean(axis=0)
        _, _, vt = np.linalg.svd(pts[keep] - c, full_matrices=False)
        n = vt[2]
        dist = (pts - c) @ n
        s = 1.4826 * np.median(np.abs(dist[keep])) + 1e-12
        new = np.isfinite(dist) & (np.abs(dist) <= reject_k * s)
        if np.array_equal(new, keep):
            break
        keep = new
    d = float(n @ c)
    if d < 0:
        n, d = -n, -d
    return np.concatenate([n, [d]]), keep


def stripe_points(model: mrcal.cameramodel, rt_cam_board: np.ndarray, laser_pixels: np.ndarray) -> np.ndarray:
    """3D points (M,3) mm where the rays of ``laser_pixels`` (M,2) meet the board plane."""
    rays = mrcal.unproject(np.asarray(laser_pixels, float), *model.intrinsics(), normalize=True)
    pts, ok = intersect_rays_plane(rays, board_plane(rt_cam_board))
    return pts[ok]


def _plane_from_params(n0: np.ndarray, e1: np.ndarray, e2: np.ndarray, x: np.ndarray) -> np.ndarray:
    n = n0 + x[0] * e1 + x[1] * e2
    n = n / np.linalg.norm(n)
    return np.concatenate([n, [x[2]]])


def _basis(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = np.array([1.0, 0, 0]) if abs(v[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(v, t)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(v, e1)


def stripe_line_residual(lensmodel: str, intrinsics: np.ndarray, plane: np.ndarray, board: np.ndarray,
                         rays: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Signed image distance (M,) px of stripe pixels ``q`` (M,2) from the image of the line where the
    laser ``plane`` (4,) cuts the ``board`` plane (4,), both camera frame, mm.

    For each pixel: its ray (M,3) meets the board at X_b; the nearest point X_L on the line, and a
    point a little along the line, are projected; the residual is the pixel's offset from the
    projected line, across it (the stripe's position along itself is not observed).
    """
    Xb, ok = intersect_rays_plane(rays, board)
    n, d = plane[:3], plane[3]
    nb, db = board[:3], board[3]
    u = np.cross(n, nb)
    un = np.linalg.norm(u)
    if un < 1e-6:
        return np.full(len(q), 1e3)
    u /= un
    # a point on both planes: least-norm solution of [n; nb] x = [d; db]
    A = np.stack([n, nb])
    L0 = A.T @ np.linalg.solve(A @ A.T, np.array([d, db]))
    XL = L0 + ((np.nan_to_num(Xb) - L0) @ u)[:, None] * u
    qL = mrcal.project(XL, lensmodel, intrinsics)
    t = mrcal.project(XL + 0.5 * u, lensmodel, intrinsics) - qL
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    r = np.sum((qL - q) * np.column_stack([-t[:, 1], t[:, 0]]), axis=1)
    r[~ok] = 0.0
    return r


def _line_residual(model, plane, rt_cam_board, rays, q):
    """:func:`stripe_line_residual` for a board at pose ``rt_cam_board`` seen by ``model``."""
    return stripe_line_residual(*model.intrinsics(), plane, board_plane(rt_cam_board), rays, q)


def initial_stepper_axis(planes: dict[int, np.ndarray], steps_per_revolution: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Axis direction, a point on the axis, and the step scale from planes fitted at several steps.

    Turning a plane about an axis keeps ``n·a`` and the distance from the axis constant, so
    ``(n_s − n_0)·a = 0`` and ``n_s·c − d_s = const`` for a point ``c`` on the axis.
    """
    steps = sorted(planes)
    N = np.array([planes[s][:3] for s in steps])
    D = np.array([planes[s][3] for s in steps])
    _, _, vt = np.linalg.svd(N[1:] - N[0], full_matrices=True)
    a = vt[-1] if len(steps) > 2 else np.cross(N[0], N[1])
    a /= np.linalg.norm(a)
    # [n_s, -1]·[c; k] = d_s with c·a = 0
    A = np.vstack([np.column_stack([N, -np.ones(len(N))]), np.concatenate([a, [0.0]])])
    b = np.concatenate([D, [0.0]])
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:3]
    # scale from the angles between the step-0 plane and the others
    ratios = []
    for s, n in zip(steps[1:], N[1:]):
        n0p, nsp = N[0] - (N[0] @ a) * a, n - (n @ a) * a
        ang = math.atan2(np.cross(n0p, nsp) @ a, n0p @ nsp)
        nominal = 2 * math.pi * (s - steps[0]) / steps_per_revolution
        if abs(nominal) > 1e-9:
            ratios.append(ang / nominal)
    scale = float(np.median(ratios)) if ratios else 1.0
    if scale < 0:  # the direction's sign carries the motor's sign
        a, scale = -a, -scale
    return a, c, scale


def _plane_at(n0, d0, a, c, angle):
    R = rotation_about_axis(a, angle)
    n = R @ n0
    return np.concatenate([n, [n @ c + (d0 - n0 @ c)]])


def calibrate_laser(
    model: mrcal.cameramodel,
    object_points: np.ndarray,
    views: Sequence[LaserView],
    stepper: bool = False,
    steps_per_revolution: int = 3200,
    fit_step_scale: bool = False,
    laser_id: int = 0,
    axis_in_plane: bool = True,
    camera_uncertainty: bool = True,
) -> LaserCalibration:
    """Solve a laser's plane (and, with ``stepper``, its rotation axis) from stripes on a board.

    Each view is one board pose (from its corners) with the stripes seen on it. A fixed laser
    needs at least 3 board poses at different tilts; a stepper laser needs stripes at 2 or more
    laser steps. The plane at step 0, the axis and every board pose are refined jointly in image
    space (corners against their projections; stripe pixels against the image of the line where
    the laser plane cuts the board). Covariances come from the Jacobian at the optimum, each
    residual group weighted by its own fitted noise.

    ``axis_in_plane`` (stepper lasers): the axis lies in the laser's plane, as when the line
    generator sits on the motor shaft (FabScan). The axis' tilt and offset out of the plane change
    the plane at step s only to second order in the sweep angle, so a sweep of a few degrees cannot
    measure them (nor do they matter there); ``False`` fits them anyway. With the constraint, the
    axis covariance describes the axis within the plane.
    With ``camera_uncertainty`` the covariances include what the camera calibration's own
    uncertainty adds (when the model keeps its optimization inputs).
    """
    obj = np.asarray(object_points, float)
    lens = model.intrinsics()
    views = [
        LaserView(v.board_pixels, v.board_ids, [st for st in v.stripes if len(st.pixels) >= 5], v.turntable_step, v.name)
        for v in views
        if len(v.board_ids) >= 4
    ]
    views = [v for v in views if v.stripes]
    if len(views) < MIN_POSES:
        raise FabScanError(
            f"only {len(views)} usable board poses with a laser stripe on them; at least {MIN_POSES} are needed"
        )
    poses = [board_pose(model, obj[v.board_ids], v.board_pixels)[0] for v in views]
    # flat list of stripes: (view index, laser step, rays, pixels)
    stripes = []
    for k, v in enumerate(views):
        for st in v.stripes:
            q = np.asarray(st.pixels, float)
            stripes.append((k, int(st.laser_step), mrcal.unproject(q, *lens, normalize=True), q))
    warnings: list[str] = []
    by_step: dict[int, list[int]] = {}
    for i, (k, ls, _, _) in enumerate(stripes):
        by_step.setdefault(ls, []).append(i)
    if stepper and len(by_step) < 2:
        raise FabScanError("a stepper laser needs stripes at 2 or more laser steps; this capture has one")
    normals = np.array([board_plane(p)[:3] for p in poses])
    spread = 0.0
    for idx in by_step.values():
        nn = normals[[stripes[i][0] for i in idx]]
        if len(nn) > 1:
            spread = max(spread, float(np.degrees(np.arccos(np.clip(np.min(np.abs(nn @ nn.T)), -1, 1)))))
    if not stepper and spread < 3.0:
        raise FabScanError(
            "all board poses are nearly parallel (within 3 degrees): the laser plane is not determined — "
            "tilt or turn the board between frames"
        )

    # seed: robust TLS per laser step
    def pts_of(i, rt):
        return intersect_rays_plane(stripes[i][2], board_plane(rt))[0]

    plane_by_step = {}
    for ls, idx in by_step.items():
        P = np.concatenate([pts_of(i, poses[stripes[i][0]]) for i in idx])
        P = P[np.all(np.isfinite(P), axis=1)]
        # stripes that all fall on one line (a laser through the axis the board turns about) leave
        # the plane free to turn about that line: such a step cannot seed, only constrain
        width = np.linalg.svd(P - P.mean(axis=0), compute_uv=False)[1] / math.sqrt(len(P)) if len(P) > 3 else 0.0
        if width < MIN_STRIPE_SPREAD_MM:
            if not stepper:
                raise FabScanError(
                    f"the laser stripes on all board poses lie on one line (spread {width:.1f} mm): the plane is not "
                    "determined — stand the board off the turntable axis or tilt it, so the stripe moves across it"
                )
            continue
        plane_by_step[ls], _ = fit_plane(P)
        if stepper and len(idx) < 2:
            warnings.append(f"laser step {ls} has a stripe on one board pose only")
    if stepper and len(plane_by_step) < 2:
        raise FabScanError(
            "the stripes determine a plane at fewer than 2 laser steps: the laser's axis cannot be found — "
            "stand the board off the turntable axis or use more laser steps"
        )
    if stepper:
        a0, c0, scale0 = initial_stepper_axis(plane_by_step, steps_per_revolution)
        s_ref = min(plane_by_step, key=abs)
        th = 2 * math.pi * s_ref / steps_per_revolution * scale0
        p0 = _plane_at(plane_by_step[s_ref][:3], plane_by_step[s_ref][3], a0, c0, -th)
        ea1, ea2 = _basis(a0)
    else:
        p0 = plane_by_step[next(iter(by_step))]
        a0 = c0 = None
        scale0 = 1.0
    n0 = p0[:3]
    e1, e2 = _basis(n0)

    nview = len(views)
    n_axis = (2 if axis_in_plane else 4) if stepper else 0
    n_plane = 3 + n_axis + int(stepper and fit_step_scale)
    i_scale = 3 + n_axis
    if stepper and axis_in_plane:
        # the seed's axis, moved into the step-0 plane
        a0 = a0 - (a0 @ n0) * n0
        a0 /= np.linalg.norm(a0)
        c0 = c0 - (c0 @ n0 - p0[3]) * n0
        e_in = np.cross(n0, a0)  # in the plane, across the axis
    x0 = [np.array([0.0, 0.0, p0[3]])]
    if stepper:
        x0.append(np.zeros(n_axis))
        if fit_step_scale:
            x0.append([math.log(scale0)])
    x0 = np.concatenate(x0 + [np.asarray(p, float) for p in poses])

    def unpack(x):
        plane0 = _plane_from_params(n0, e1, e2, x[:3])
        if not stepper:
            return plane0, None, None, 1.0
        if axis_in_plane:
            n, d = plane0[:3], plane0[3]
            a = a0 + x[3] * e_in
            a = a - (a @ n) * n
            a /= np.linalg.norm(a)
            c = c0 + x[4] * e_in
            c = c - (c @ n - d) * n
        else:
            a = a0 + x[3] * ea1 + x[4] * ea2
            a /= np.linalg.norm(a)
            c = c0 + x[5] * ea1 + x[6] * ea2
        sc = math.exp(x[i_scale]) if fit_step_scale else 1.0
        return plane0, a, c, sc

    def planes_for(x):
        plane0, a, c, sc = unpack(x)
        if not stepper:
            return {ls: plane0 for ls in by_step}
        return {ls: _plane_at(plane0[:3], plane0[3], a, c, 2 * math.pi * ls / steps_per_revolution * sc) for ls in by_step}

    stripes_of = [[i for i, st in enumerate(stripes) if st[0] == k] for k in range(nview)]
    n_corner = [2 * len(v.board_ids) for v in views]
    n_rows = [n_corner[k] + sum(len(stripes[i][3]) for i in stripes_of[k]) for k in range(nview)]
    row_start = np.concatenate([[0], np.cumsum(n_rows)])
    m = int(row_start[-1])
    w = {"corner": 1.0, "laser": 1.0}

    def resid(x, mdl=None):
        """Weighted residuals; ``mdl``: another camera model (the stripes' rays recomputed with it)."""
        mdl = model if mdl is None else mdl
        planes = planes_for(x)
        out = []
        for k, v in enumerate(views):
            rt = x[n_plane + 6 * k : n_plane + 6 * k + 6]
            out.append(w["corner"] * (project_board(mdl, rt, obj[v.board_ids]) - v.board_pixels).ravel())
            for i in stripes_of[k]:
                _, ls, rays, q = stripes[i]
                if mdl is not model:
                    rays = mrcal.unproject(q, *mdl.intrinsics(), normalize=True)
                out.append(w["laser"] * _line_residual(mdl, planes[ls], rt, rays, q))
        return np.concatenate(out)

    def jac(x):
        # pose k's 6 parameters touch only view k's rows: one evaluation perturbs the same pose
        # component of every view at once (6 + n_plane evaluations, not 6·Nviews + n_plane)
        f0 = resid(x)
        J = np.zeros((m, x.size))
        for i in range(n_plane):
            h = 1e-6 * max(1.0, abs(x[i]))
            xp = x.copy()
            xp[i] += h
            J[:, i] = (resid(xp) - f0) / h
        for c in range(6):
            idx = n_plane + 6 * np.arange(nview) + c
            h = 1e-6 * np.maximum(1.0, np.abs(x[idx]))
            xp = x.copy()
            xp[idx] += h
            df = resid(xp) - f0
            for k in range(nview):
                sl = slice(row_start[k], row_start[k + 1])
                J[sl, idx[k]] = df[sl] / h[k]
        return J

    corner_rows = np.zeros(m, bool)
    for k in range(nview):
        corner_rows[row_start[k] : row_start[k] + n_corner[k]] = True

    x = x0
    for _ in range(4):  # re-weight each residual group by its own noise
        sol = least_squares(resid, x, jac=jac, method="lm", x_scale="jac")
        x = sol.x
        rc = sol.fun[corner_rows] / w["corner"]
        rl = sol.fun[~corner_rows] / w["laser"]
        new = {"corner": 1.0 / max(math.sqrt(np.mean(rc**2)), 1e-4), "laser": 1.0 / max(math.sqrt(np.mean(rl**2)), 1e-4)}
        done = all(abs(new[g] / w[g] - 1) < 0.02 for g in w)
        w = new
        if done:
            break
    sol = least_squares(resid, x, jac=jac, method="lm", x_scale="jac")
    x = sol.x
    J = sol.jac
    dof = max(m - x.size, 1)
    s2 = float(np.sum(sol.fun**2) / dof)  # ~1 once the groups are weighted by their noise
    try:
        cov = np.linalg.inv(J.T @ J) * s2
    except np.linalg.LinAlgError:
        raise FabScanError("the laser solve is degenerate: the stripes do not constrain the plane") from None
    cov_given_camera = cov.copy()
    if camera_uncertainty:
        from calib.camera_calibration import intrinsics_covariance
        from calib.uncertainty import camera_covariance_contribution

        C = intrinsics_covariance(model)
        if C is not None:
            lm = lens[0]
            size = model.imagersize()

            def resid_intr(th):
                return resid(x, mrcal.cameramodel(intrinsics=(lm, th), imagersize=size))

            cov = cov + camera_covariance_contribution(J, resid_intr, lens[1], C)

    plane0, a, c, sc = unpack(x)
    nraw = n0 + x[0] * e1 + x[1] * e2
    Pn = (np.eye(3) - np.outer(plane0[:3], plane0[:3])) / np.linalg.norm(nraw)
    Jp = np.zeros((4, 3))
    Jp[:3, 0], Jp[:3, 1], Jp[3, 2] = Pn @ e1, Pn @ e2, 1.0
    cov_plane = Jp @ cov[:3, :3] @ Jp.T
    # given the camera model: what a reconstruction through the same model sees (the camera's own
    # errors then largely cancel: the plane was fitted through the same lens)
    covariance = {"plane": cov_plane, "plane_given_camera": Jp @ cov_given_camera[:3, :3] @ Jp.T}
    axis = None
    axis_sigma = None
    if stepper:
        # axis covariances through the parametrisation (numerical Jacobian of (a, c) in x)
        Jac = np.zeros((6, n_plane))
        for i in range(n_plane):
            h = 1e-7 * max(1.0, abs(x[i]))
            xp = x.copy()
            xp[i] += h
            _, ap, cp, _ = unpack(xp)
            Jac[:3, i], Jac[3:, i] = (ap - a) / h, (cp - c) / h
        cov_ac = Jac @ cov[:n_plane, :n_plane] @ Jac.T
        covariance["axis_direction"] = cov_ac[:3, :3]
        # the point's slide along the axis is meaningless: keep the part across it
        Pa = np.eye(3) - np.outer(a, a)
        covariance["axis_point"] = Pa @ cov_ac[3:, 3:] @ Pa
        if fit_step_scale:
            var_s = cov[i_scale, i_scale]
            covariance["step_scale"] = np.array([[sc**2 * var_s]])
            if abs(sc - 1) > max(5 * sc * math.sqrt(var_s), 0.01):
                warnings.append(
                    f"the laser turned {sc:.4f} times the expected angle per step: the data fit "
                    f"{steps_per_revolution / sc:.0f} steps per revolution better than {steps_per_revolution}"
                )
        elif abs(scale0 - 1) > 0.02:
            warnings.append(f"the laser's plane turned {scale0:.3f} times the expected angle per step (check its microstepping)")
        axis = LaserAxis(c, a)
        axis_sigma = float(np.degrees(math.sqrt(max(np.linalg.eigvalsh(covariance["axis_direction"]).max(), 0))))
    laser = Laser(laser_id, plane0, axis, steps_per_revolution)

    # final 3D stripe points with the refined poses, and their distances from the planes
    rc_all = sol.fun[corner_rows] / w["corner"]
    rl_all = sol.fun[~corner_rows] / w["laser"]
    final_pts, dists, per_view = [], [], []
    for k, v in enumerate(views):
        rt = x[n_plane + 6 * k : n_plane + 6 * k + 6]
        rows = sol.fun[row_start[k] : row_start[k + 1]]
        cr = rows[: n_corner[k]] / w["corner"]
        lr = rows[n_corner[k] :] / w["laser"]
        for i in stripes_of[k]:
            P, ok = intersect_rays_plane(stripes[i][2], board_plane(rt))
            pl = laser.plane_at_step(stripes[i][1])
            final_pts.append(P[ok])
            dists.append(P[ok] @ pl[:3] - pl[3])
        per_view.append({
            "name": v.name, "turntable_step": int(v.turntable_step),
            "laser_steps": [int(stripes[i][1]) for i in stripes_of[k]],
            "laser_points": int(sum(len(stripes[i][3]) for i in stripes_of[k])),
            "corner_rms_px": float(np.sqrt(np.mean(cr**2) * 2)),
            "laser_rms_px": float(np.sqrt(np.mean(lr**2))) if len(lr) else float("nan"),
            "plane_rms_mm": float(np.sqrt(np.mean(np.concatenate([dists[-1 - j] for j in range(len(stripes_of[k]))]) ** 2))),
        })
    dall = np.concatenate(dists)
    hits = [len(st[3]) for st in stripes]
    if min(hits) < 30:
        warnings.append(f"the laser hits some boards in only {min(hits)} rows: aim it across the board's middle")
    if nview < 6:
        warnings.append(f"only {nview} board poses with a stripe: 8 or more at varied tilts are recommended")
    nsig = float(np.degrees(math.sqrt(max(np.linalg.eigvalsh(cov_plane[:3, :3]).max(), 0))))
    return LaserCalibration(
        laser=laser,
        covariance=covariance,
        normal_sigma_deg=nsig,
        distance_sigma_mm=float(math.sqrt(cov_plane[3, 3])),
        axis_sigma_deg=axis_sigma,
        step_scale=sc,
        plane_rms_mm=float(np.sqrt(np.mean(dall**2))),
        laser_rms_px=float(np.sqrt(np.mean(rl_all**2))),
        corner_rms_px=float(np.sqrt(np.mean(rc_all**2) * 2)),
        points_cam=final_pts,
        per_observation=per_view,
        warnings=warnings,
    )
