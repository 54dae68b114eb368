"""``calibrate rig``: one least-squares problem over the whole rig, from all three calibration captures.

Parameters: the camera intrinsics (the model's lens model; optionally held fixed), the board pose of
every camera-calibration frame, the turntable axis (direction and point, in tangent coordinates),
the pose of the turntable-calibration board on the table, the pose of the laser-calibration board
on the table (in a laser-calibration capture the board stands on the turntable too, so its pose at
turntable step k is ``T_cam_table · Rz(θ_k) · T_table_board2``: that couples the lasers to the
turntable), and every laser's plane at step 0 with its stepper axis held in the plane (as
:func:`calib.laser.calibrate_laser` does with ``axis_in_plane``).

Residuals: every board corner of the three captures (px, through the full lens model) and every
stripe pixel across the image of the line where its laser plane cuts the board (px). Each group is
weighted by its own noise (re-estimated), points beyond ``reject_k`` sigmas of their group are
rejected and the problem re-solved. The Jacobian is by finite differences, grouped by the residual
blocks each parameter touches (board poses of different frames share evaluations). The covariance
comes from the Jacobian at the optimum; with the intrinsics held fixed, what the camera
calibration's own uncertainty adds is propagated (as the separate solves do).
Camera frame, mm, px.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import mrcal
import numpy as np
from scipy.optimize import least_squares

from calib.capture import Capture, read_capture
from calib.boards import BoardSpec, board_from_dict
from calib.camera_model import check_image_size, read_cameramodel
from calib.errors import FabScanError
from calib.fileformat import Publication
from calib.laser import _basis, _plane_at, _plane_from_params, stripe_line_residual
from calib.pose import board_pose
from calib.rig import Laser, LaserAxis, Rig, Turntable, _jsonable, read_rig, write_rig
from calib.turntable import _tangent_basis

CORNER_GROUPS = ("camera", "turntable", "laser_board")


@dataclass
class JointResult:
    """Result of :func:`refine_rig`.

    ``rig``: the refined rig (as written). ``model``: the camera model the rig points at (refined
    unless ``fixed_intrinsics``). ``intrinsics_cov``: covariance of the refined intrinsics (None if
    fixed). ``sigma_px``: each residual group's fitted noise (corners per axis, stripes across the
    line); ``rms_px``: inlier RMS per group (corners per point); ``points`` and ``rejected``: inlier
    and rejected observations per group (corners or stripe pixels).
    """

    rig: Rig
    model: mrcal.cameramodel
    fixed_intrinsics: bool
    intrinsics_cov: np.ndarray | None
    sigma_px: dict[str, float]
    rms_px: dict[str, float]
    points: dict[str, int]
    rejected: dict[str, int]
    iterations: int
    warnings: list[str] = field(default_factory=list)
    written: list[Path] = field(default_factory=list)


class _Lens:
    def __init__(self, lensmodel, intrinsics):
        self.lm, self.intr = lensmodel, intrinsics


def _open(path: Path | str, kind: str, option: str, model: mrcal.cameramodel) -> tuple[Capture, BoardSpec]:
    cap = read_capture(path)
    if cap.kind != kind:
        raise FabScanError(f"{cap.path}: is a {cap.kind} capture; `calibrate rig {option}` needs a {kind} capture")
    check_image_size(model, cap.image_size, str(cap.path))
    if cap.board is None:
        raise FabScanError(f"{cap.path}: capture.json has no 'board' entry")
    return cap, board_from_dict(cap.board)


def _rz_apply(X: np.ndarray, th: np.ndarray) -> np.ndarray:
    c, s = np.cos(th), np.sin(th)
    return np.column_stack([c * X[:, 0] - s * X[:, 1], s * X[:, 0] + c * X[:, 1], X[:, 2]])


def _Rz(th: float) -> np.ndarray:
    c, s = math.cos(th), math.sin(th)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _line_residual(lens: _Lens, plane: np.ndarray, B: np.ndarray, rays: np.ndarray, q: np.ndarray) -> np.ndarray:
    """:func:`calib.laser.stripe_line_residual` with the lens as a tuple."""
    return stripe_line_residual(lens.lm, lens.intr, plane, B, rays, q)


class _LaserParam:
    """A laser's plane at step 0 (and stepper axis in the plane) around its seed."""

    def __init__(self, laser: Laser):
        self.laser = laser
        p0 = laser.plane
        self.n0 = p0[:3].copy()
        self.d0 = float(p0[3])
        self.e1, self.e2 = _basis(self.n0)
        self.stepper = laser.axis is not None
        if self.stepper:
            n0 = self.n0
            a0 = laser.axis.direction - (laser.axis.direction @ n0) * n0
            self.a0 = a0 / np.linalg.norm(a0)
            self.c0 = laser.axis.point - (laser.axis.point @ n0 - self.d0) * n0
            self.e_in = np.cross(n0, self.a0)
        self.size = 5 if self.stepper else 3
        self.spr = laser.steps_per_revolution

    def x0(self) -> np.ndarray:
        return np.array([0.0, 0.0, self.d0] + ([0.0, 0.0] if self.stepper else []))

    def unpack(self, x):
        plane0 = _plane_from_params(self.n0, self.e1, self.e2, x[:3])
        if not self.stepper:
            return plane0, None, None
        n, d = plane0[:3], plane0[3]
        a = self.a0 + x[3] * self.e_in
        a = a - (a @ n) * n
        a /= np.linalg.norm(a)
        c = self.c0 + x[4] * self.e_in
        c = c - (c @ n - d) * n
        return plane0, a, c

    def plane_at(self, x, step: int) -> np.ndarray:
        plane0, a, c = self.unpack(x)
        if not self.stepper or step == 0:
            return plane0
        return _plane_at(plane0[:3], plane0[3], a, c, 2 * math.pi * step / self.spr)


class _Problem:
    """Parameter layout, residual blocks and their finite-difference Jacobian."""

    def __init__(self, model, fix_intrinsics, cam_obs, tt_obs, lb_obs, stripes, rig, obj_cam, obj_tt, obj_lb):
        self.lm, intr = model.intrinsics()
        self.intr0 = np.asarray(intr, float).copy()
        self.fix = fix_intrinsics
        tt = rig.turntable
        self.direction, self.spr = tt.direction, float(tt.steps_per_revolution)
        self.a0, self.p0 = tt.axis.copy(), tt.point.copy()
        self.te1, self.te2 = _tangent_basis(self.a0)
        # only the lasers with stripes are parameters (another would leave the problem singular)
        self.lasers = {las.id: _LaserParam(las) for las in rig.lasers if las.id in {st[0] for st in stripes}}

        # observations, flattened per block
        def flat(obs, obj):
            fi = np.concatenate([np.full(len(o[1]), k) for k, o in enumerate(obs)]) if obs else np.zeros(0, int)
            P = np.concatenate([obj[o[1]] for o in obs]) if obs else np.zeros((0, 3))
            Q = np.concatenate([o[0] for o in obs]) if obs else np.zeros((0, 2))
            return fi.astype(int), P, Q

        self.cam_obs = [] if fix_intrinsics else cam_obs
        self.cam_fi, self.cam_P, self.cam_Q = flat(self.cam_obs, obj_cam)
        self.tt_steps = np.array([o[2] for o in tt_obs], float)
        self.tt_fi, self.tt_P, self.tt_Q = flat(tt_obs, obj_tt)
        self.lb_steps = np.array([o[2] for o in lb_obs], float)
        self.lb_index = {int(o[2]): k for k, o in enumerate(lb_obs)}
        self.lb_fi, self.lb_P, self.lb_Q = flat(lb_obs, obj_lb)
        self.stripes = stripes  # (laser id, turntable step, laser step, q (M,2))
        self.stripe_groups = sorted({s[0] for s in stripes})

        # parameter layout
        n = 0
        self.sl = {}

        def add(name, size):
            nonlocal n
            self.sl[name] = slice(n, n + size)
            n += size

        if not self.fix:
            add("intr", len(self.intr0))
        add("cam_poses", 6 * len(self.cam_obs))
        add("tt", 4)
        add("tb", 6)
        add("lb", 6)
        for lid, lp in self.lasers.items():
            add(f"laser{lid}", lp.size)
        self.n = n

        # residual layout
        self.groups = list(CORNER_GROUPS) + [f"stripes{lid}" for lid in self.stripe_groups]
        sizes = {"camera": 2 * len(self.cam_P), "turntable": 2 * len(self.tt_P), "laser_board": 2 * len(self.lb_P)}
        for lid in self.stripe_groups:
            sizes[f"stripes{lid}"] = sum(len(s[3]) for s in stripes if s[0] == lid)
        self.rows = {}
        m = 0
        for g in self.groups:
            self.rows[g] = slice(m, m + sizes[g])
            m += sizes[g]
        self.m = m
        self.w = np.ones(m)  # per-row weight (1/sigma of its group), 0 for a rejected observation
        self._rays_key = None

    # -- seeds -------------------------------------------------------------------------------
    def T_cam_table(self, xt):
        a = self.a0 + xt[0] * self.te1 + xt[1] * self.te2
        a /= np.linalg.norm(a)
        p = self.p0 + xt[2] * self.te1 + xt[3] * self.te2
        R, _ = Turntable(p, a).T_cam_table()
        return R, p, a

    def seed_on_table(self, model, obs, obj) -> np.ndarray:
        """rt_table_board from the per-frame poses: each frame's estimate, the median of them."""
        R_ct, p, _ = self.T_cam_table(np.zeros(4))
        rts = []
        for q, ids, step in obs:
            rt, _ = board_pose(model, obj[ids], q)
            Rcb = cv2.Rodrigues(rt[:3])[0]
            Rz = _Rz(self.direction * 2 * math.pi * step / self.spr)
            M = (R_ct @ Rz).T
            rts.append(np.concatenate([cv2.Rodrigues(M @ Rcb)[0].ravel(), M @ (rt[3:] - p)]))
        return np.median(np.array(rts), axis=0)

    def x0(self, model, tt_obs, lb_obs, obj_cam, obj_tt, obj_lb) -> np.ndarray:
        x = np.zeros(self.n)
        if not self.fix:
            x[self.sl["intr"]] = self.intr0
        if self.cam_obs:
            x[self.sl["cam_poses"]] = np.concatenate([board_pose(model, obj_cam[ids], q)[0] for q, ids, _ in self.cam_obs])
        x[self.sl["tb"]] = self.seed_on_table(model, tt_obs, obj_tt)
        x[self.sl["lb"]] = self.seed_on_table(model, lb_obs, obj_lb)
        for lid, lp in self.lasers.items():
            x[self.sl[f"laser{lid}"]] = lp.x0()
        return x

    # -- residuals ---------------------------------------------------------------------------
    def intrinsics(self, x):
        return self.intr0 if self.fix else x[self.sl["intr"]]

    def _rays(self, intr):
        key = intr.tobytes()
        if key != self._rays_key:
            self._rays_cache = [mrcal.unproject(np.ascontiguousarray(s[3]), self.lm, intr, normalize=True) for s in self.stripes]
            self._rays_key = key
        return self._rays_cache

    def _on_table(self, x, rt_tb, steps, fi, P):
        R_ct, p, _ = self.T_cam_table(x[self.sl["tt"]])
        Xt = mrcal.transform_point_rt(rt_tb, P)
        th = self.direction * 2 * math.pi * steps[fi] / self.spr
        return _rz_apply(Xt, th) @ R_ct.T + p

    def blocks(self, x, which, intr=None):
        """Unweighted residuals of the residual groups in ``which`` (dict group → array)."""
        intr = self.intrinsics(x) if intr is None else intr
        out = {}
        if "camera" in which:
            if len(self.cam_P):
                rts = x[self.sl["cam_poses"]].reshape(-1, 6)[self.cam_fi]
                X = mrcal.transform_point_rt(rts, self.cam_P)
                out["camera"] = (mrcal.project(X, self.lm, intr) - self.cam_Q).ravel()
            else:
                out["camera"] = np.zeros(0)
        if "turntable" in which:
            X = self._on_table(x, x[self.sl["tb"]], self.tt_steps, self.tt_fi, self.tt_P)
            out["turntable"] = (mrcal.project(X, self.lm, intr) - self.tt_Q).ravel()
        if "laser_board" in which:
            X = self._on_table(x, x[self.sl["lb"]], self.lb_steps, self.lb_fi, self.lb_P)
            out["laser_board"] = (mrcal.project(X, self.lm, intr) - self.lb_Q).ravel()
        sg = [g for g in which if g.startswith("stripes")]
        if sg:
            lens = _Lens(self.lm, intr)
            rays = self._rays(intr)
            R_ct, p, _ = self.T_cam_table(x[self.sl["tt"]])
            rt_lb = x[self.sl["lb"]]
            R_lb = cv2.Rodrigues(rt_lb[:3])[0]
            parts: dict[str, list] = {g: [] for g in sg}
            planes_cache = {}
            for i, (lid, tstep, lstep, q) in enumerate(self.stripes):
                g = f"stripes{lid}"
                if g not in parts:
                    continue
                M = R_ct @ _Rz(self.direction * 2 * math.pi * tstep / self.spr)
                nb = (M @ R_lb)[:, 2]
                B = np.concatenate([nb, [nb @ (M @ rt_lb[3:] + p)]])
                key = (lid, lstep)
                if key not in planes_cache:
                    planes_cache[key] = self.lasers[lid].plane_at(x[self.sl[f"laser{lid}"]], lstep)
                parts[g].append(_line_residual(lens, planes_cache[key], B, rays[i], q))
            for g in sg:
                out[g] = np.concatenate(parts[g]) if parts[g] else np.zeros(0)
        return out

    def resid(self, x, intr=None):
        b = self.blocks(x, self.groups, intr)
        return self.w * np.concatenate([b[g] for g in self.groups])

    def raw(self, x):
        b = self.blocks(x, self.groups)
        return {g: b[g] for g in self.groups}

    def jac(self, x):
        groups = self.groups
        stripes = [g for g in groups if g.startswith("stripes")]
        f0 = self.blocks(x, groups)
        J = np.zeros((self.m, self.n))

        def column(idx, touched, h):
            xp = x.copy()
            xp[idx] += h
            fb = self.blocks(xp, touched)
            for g in touched:
                J[self.rows[g], idx] = (fb[g] - f0[g]) / h

        def touched_by(name):
            if name == "intr":
                return groups
            if name == "tt":
                return ["turntable", "laser_board"] + stripes
            if name == "tb":
                return ["turntable"]
            if name == "lb":
                return ["laser_board"] + stripes
            return [f"stripes{name[5:]}"] if f"stripes{name[5:]}" in groups else []

        for name, sl in self.sl.items():
            if name == "cam_poses":
                continue
            touched = touched_by(name)
            if not touched:
                continue
            for i in range(sl.start, sl.stop):
                column(i, touched, 1e-6 * max(1.0, abs(x[i])))
        if len(self.cam_obs):
            # a frame's pose touches only that frame's corners: perturb one component of every frame at once
            start = self.sl["cam_poses"].start
            rows = np.arange(self.rows["camera"].start, self.rows["camera"].stop)
            frame_of_row = np.repeat(self.cam_fi, 2)
            for c in range(6):
                idx = start + 6 * np.arange(len(self.cam_obs)) + c
                h = 1e-6 * np.maximum(1.0, np.abs(x[idx]))
                xp = x.copy()
                xp[idx] += h
                df = self.blocks(xp, ["camera"])["camera"] - f0["camera"]
                J[rows, idx[frame_of_row]] = df / h[frame_of_row]
        return self.w[:, None] * J


def _observations(cap: Capture, board: BoardSpec, cache: Path | None) -> tuple[list[tuple], list[str]]:
    from calib.rig_files import detect_board_frames

    found, missing = detect_board_frames(cap, board, cache_file=cache)
    return [(b.pixels, b.ids, int(b.turntable_step)) for b in found if len(b.ids) >= 4], missing


def refine_rig(
    camera_capture: Path | str | None,
    laser_capture: Path | str,
    turntable_capture: Path | str,
    camera_model: Path | str,
    rig: Path | str,
    output: Path | str | None = None,
    fix_intrinsics: bool = False,
    reject_k: float = 4.0,
    camera_output: Path | str | None = None,
    max_rounds: int = 6,
    detection_cache: Path | str | None = None,
) -> JointResult:
    """Refine camera intrinsics, turntable, lasers and all board poses jointly; write the rig.

    ``rig`` (with a turntable and lasers, from ``calibrate laser`` and ``calibrate turntable``)
    seeds the solve; ``output`` (default: ``rig``) is written with the refined geometry and its
    covariances. Unless ``fix_intrinsics``, the refined camera model is written to
    ``camera_output`` (default: ``camera-refined.cameramodel`` next to the output) and the rig
    points at it; the camera-calibration capture is needed then (with fixed intrinsics its frames
    would only fix their own poses, and it may be None). Board detections are cached in
    ``detection_cache`` (default: ``<output stem>.detections.json`` next to the output).
    """
    rig_path = Path(rig)
    output = Path(output) if output is not None else rig_path
    cache = Path(detection_cache) if detection_cache is not None else output.with_name(output.stem + ".detections.json")
    model = read_cameramodel(camera_model)
    if not fix_intrinsics and camera_capture is None:
        raise FabScanError("refining the intrinsics needs the camera-calibration capture (or fix the intrinsics)")
    cam_cap = cam_board = None
    if camera_capture is not None:
        cam_cap, cam_board = _open(camera_capture, "camera-calibration", "--camera-capture", model)
    las_cap, las_board = _open(laser_capture, "laser-calibration", "--laser-capture", model)
    if any(f.pose is not None for f in las_cap.frames):
        raise FabScanError(f"{las_cap.path}: is a hand-held laser calibration (frames grouped by 'pose'); the joint "
                           "refinement needs the laser-calibration board standing on the turntable")
    tt_cap, tt_board = _open(turntable_capture, "turntable-calibration", "--turntable-capture", model)
    if tt_board.is_markers:
        raise FabScanError(f"{tt_cap.path}: its target is {tt_board.label}: `calibrate rig` refines a board's "
                           "turntable capture only; keep the turntable from `calibrate turntable`")
    seed = read_rig(rig_path)
    seed.require_turntable()
    if not seed.lasers:
        raise FabScanError(f"{rig_path}: the rig has no lasers yet — run `calibrate laser` first")
    lm, intr0 = model.intrinsics()
    if not fix_intrinsics and not lm.startswith(("LENSMODEL_OPENCV", "LENSMODEL_PINHOLE")):
        # splined models have hundreds of intrinsics and need mrcal's regularisation
        raise FabScanError(f"refining {lm} intrinsics is not supported; use --fix-intrinsics")

    from calib.rig_files import laser_views

    warnings: list[str] = []
    cam_obs = []
    if cam_cap is not None and not fix_intrinsics:
        cam_obs, _ = _observations(cam_cap, cam_board, cache)
        if len(cam_obs) < 3:
            raise FabScanError(f"{cam_cap.path}: only {len(cam_obs)} board frames with a board; at least 3 are needed")
    tt_obs, tt_missing = _observations(tt_cap, tt_board, cache)
    if len(tt_obs) < 3:
        raise FabScanError(f"{tt_cap.path}: only {len(tt_obs)} usable board poses; at least 3 are needed")
    views, las_missing = laser_views(las_cap, model, las_board, cache_file=cache)
    lb_obs, seen, stripes = [], set(), []
    for lid, vs in sorted(views.items()):
        seed.laser(lid)  # a laser the rig does not know is an error naming the ids it has
        for v in vs:
            if v.turntable_step not in seen and len(v.board_ids) >= 4:
                seen.add(v.turntable_step)
                lb_obs.append((v.board_pixels, v.board_ids, int(v.turntable_step)))
            if len(v.board_ids) >= 4:
                stripes += [(lid, int(v.turntable_step), int(s.laser_step), np.asarray(s.pixels, float))
                            for s in v.stripes if len(s.pixels) >= 5]
    if not stripes:
        raise FabScanError(f"{las_cap.path}: no usable laser stripe on the board")
    missing_lasers = [las.id for las in seed.lasers if las.id not in {st[0] for st in stripes}]
    if missing_lasers:
        warnings.append(f"lasers {missing_lasers} have no stripes in the laser capture: kept as they were")

    prob = _Problem(model, fix_intrinsics, cam_obs, tt_obs, lb_obs, stripes, seed,
                    cam_board.object_points() if cam_board else None, tt_board.object_points(), las_board.object_points())
    x = prob.x0(model, tt_obs, lb_obs, cam_board.object_points() if cam_board else None,
                tt_board.object_points(), las_board.object_points())

    # row bookkeeping for rejection: corners reject both coordinates of a point
    def group_sigma_and_mask(r):
        sig, keep = {}, {}
        for g in prob.groups:
            rg = r[g]
            k = prob.w[prob.rows[g]] > 0
            if g in CORNER_GROUPS:
                e = np.linalg.norm(rg.reshape(-1, 2), axis=1)
                kp = k[::2]
                s = math.sqrt(np.mean(e[kp] ** 2) / 2) if kp.any() else 1.0
                s = max(s, 1e-4)
                keep[g] = np.repeat(e <= reject_k * s, 2)
            else:
                s = math.sqrt(np.mean(rg[k] ** 2)) if k.any() else 1.0
                s = max(s, 1e-4)
                keep[g] = np.abs(rg) <= reject_k * s
            sig[g] = s
        return sig, keep

    # initial weights: 1/RMS of each group at the seed (robustly, from the median)
    r = prob.raw(x)
    for g in prob.groups:
        rg = r[g]
        s = max(1.4826 * np.median(np.abs(rg)), 1e-3) if len(rg) else 1.0
        prob.w[prob.rows[g]] = np.where(np.abs(rg) <= 6 * s, 1.0 / s, 0.0) if len(rg) else 1.0
    rounds = 0
    for rounds in range(1, max_rounds + 1):
        sol = least_squares(prob.resid, x, jac=prob.jac, method="lm", x_scale="jac")
        x = sol.x
        r = prob.raw(x)
        sig, keep = group_sigma_and_mask(r)
        old = prob.w.copy()
        for g in prob.groups:
            prob.w[prob.rows[g]] = np.where(keep[g], 1.0 / sig[g], 0.0)
        same_mask = np.array_equal(old > 0, prob.w > 0)
        ratio = prob.w[old > 0] / old[old > 0]
        if same_mask and np.all(np.abs(ratio[np.isfinite(ratio)] - 1) < 0.02):
            break
    sol = least_squares(prob.resid, x, jac=prob.jac, method="lm", x_scale="jac")
    x = sol.x
    J = prob.jac(x)
    active = prob.w > 0
    f = prob.resid(x)
    dof = max(int(active.sum()) - prob.n, 1)
    s2 = float(np.sum(f**2) / dof)
    Ja = J[active]
    try:
        cov = np.linalg.inv(Ja.T @ Ja) * s2
    except np.linalg.LinAlgError:
        raise FabScanError("the joint solve is degenerate: the captures do not constrain the rig") from None
    if not np.all(np.isfinite(cov)):
        raise FabScanError("the joint solve is degenerate: the captures do not constrain the rig")
    # the covariance *given the camera model* (as `calibrate laser` writes plane_cov): the intrinsics held
    # at their values, i.e. the inverse of the rest of the information matrix
    if fix_intrinsics:
        cov_given = cov.copy()
    else:
        rest = np.setdiff1d(np.arange(prob.n), np.arange(prob.n)[prob.sl["intr"]])
        cov_given = np.zeros_like(cov)
        cov_given[np.ix_(rest, rest)] = np.linalg.inv((Ja.T @ Ja)[np.ix_(rest, rest)]) * s2
    if fix_intrinsics:
        from calib.camera_calibration import intrinsics_covariance
        from calib.uncertainty import camera_covariance_contribution

        C = intrinsics_covariance(model)
        if C is not None:
            cov = cov + camera_covariance_contribution(Ja, lambda th: prob.resid(x, th)[active], prob.intr0, C)
        else:
            warnings.append("the camera model keeps no optimization inputs: its own uncertainty is not included")

    # --- the rig from the parameters ---
    R_ct, p, a = prob.T_cam_table(x[prob.sl["tt"]])
    xt = x[prob.sl["tt"]]
    E = np.column_stack([prob.te1, prob.te2])
    Pa = np.eye(3) - np.outer(a, a)
    Jax = Pa @ E / np.linalg.norm(prob.a0 + xt[0] * prob.te1 + xt[1] * prob.te2)
    st = prob.sl["tt"].start
    cov_axis = Jax @ cov[st : st + 2, st : st + 2] @ Jax.T
    cov_point = E @ cov[st + 2 : st + 4, st + 2 : st + 4] @ E.T
    cov_axis_given = Jax @ cov_given[st : st + 2, st : st + 2] @ Jax.T
    cov_point_given = E @ cov_given[st + 2 : st + 4, st + 2 : st + 4] @ E.T
    rt_tb = x[prob.sl["tb"]]
    z_board = mrcal.transform_point_rt(rt_tb, tt_board.object_points())[:, 2]
    z_table = float(np.min(z_board))
    base_mm = (tt_cap.board or {}).get("base_mm")
    if base_mm is None:
        warnings.append("no board base offset in the turntable capture: the table surface is taken at the board's lowest row of points")
    else:
        z_table -= float(base_mm)
    turntable = Turntable(p + z_table * a, a, seed.turntable.steps_per_revolution, seed.turntable.direction)

    rfin = prob.raw(x)
    lasers, las_unc = [], {}
    old_unc = dict(seed.uncertainty.get("lasers", {}) or {})
    for las in seed.lasers:
        if las.id not in prob.lasers:
            lasers.append(las)
            if str(las.id) in old_unc:
                las_unc[str(las.id)] = old_unc[str(las.id)]
            continue
        lp = prob.lasers[las.id]
        sl = prob.sl[f"laser{las.id}"]
        xl = x[sl]
        plane0, la, lc = lp.unpack(xl)
        nraw = lp.n0 + xl[0] * lp.e1 + xl[1] * lp.e2
        Pn = (np.eye(3) - np.outer(plane0[:3], plane0[:3])) / np.linalg.norm(nraw)
        Jp = np.zeros((4, lp.size))
        Jp[:3, 0], Jp[:3, 1], Jp[3, 2] = Pn @ lp.e1, Pn @ lp.e2, 1.0
        cl = cov[sl, sl]
        cov_plane = Jp @ cl @ Jp.T
        entry: dict[str, Any] = {"plane_cov": Jp @ cov_given[sl, sl] @ Jp.T, "plane_cov_with_camera": cov_plane,
                                 "axis_direction_cov": None, "axis_point_cov": None, "axis_sigma_deg": None}
        axis = None
        if lp.stepper:
            Jac = np.zeros((6, lp.size))
            for i in range(lp.size):
                h = 1e-7 * max(1.0, abs(xl[i]))
                xp = xl.copy()
                xp[i] += h
                _, ap, cp = lp.unpack(xp)
                Jac[:3, i], Jac[3:, i] = (ap - la) / h, (cp - lc) / h
            cac = Jac @ cl @ Jac.T
            Pl = np.eye(3) - np.outer(la, la)
            entry["axis_direction_cov"] = cac[:3, :3]
            entry["axis_point_cov"] = Pl @ cac[3:, 3:] @ Pl
            entry["axis_sigma_deg"] = float(np.degrees(math.sqrt(max(np.linalg.eigvalsh(cac[:3, :3]).max(), 0))))
            axis = LaserAxis(lc, la)
        entry["normal_sigma_deg"] = float(np.degrees(math.sqrt(max(np.linalg.eigvalsh(cov_plane[:3, :3]).max(), 0))))
        entry["distance_sigma_mm"] = float(math.sqrt(max(cov_plane[3, 3], 0)))
        g = f"stripes{las.id}"
        kg = prob.w[prob.rows[g]] > 0
        entry["stripe_sigma_px"] = float(math.sqrt(np.mean(rfin[g][kg] ** 2))) if kg.any() else None
        las_unc[str(las.id)] = entry
        lasers.append(Laser(las.id, plane0, axis, las.steps_per_revolution))

    # --- residual summaries ---
    rf = prob.raw(x)
    sigma_px, rms_px, points, rejected = {}, {}, {}, {}
    for g in prob.groups:
        k = prob.w[prob.rows[g]] > 0
        rg = rf[g]
        if g in CORNER_GROUPS:
            e2 = np.sum(rg.reshape(-1, 2) ** 2, axis=1)
            kp = k[::2]
            points[g], rejected[g] = int(kp.sum()), int((~kp).sum())
            rms_px[g] = float(math.sqrt(np.mean(e2[kp]))) if kp.any() else float("nan")
            sigma_px[g] = rms_px[g] / math.sqrt(2)
        else:
            points[g], rejected[g] = int(k.sum()), int((~k).sum())
            rms_px[g] = sigma_px[g] = float(math.sqrt(np.mean(rg[k] ** 2))) if k.any() else float("nan")
    if fix_intrinsics:
        for g in ("camera",):
            sigma_px.pop(g, None), rms_px.pop(g, None), points.pop(g, None), rejected.pop(g, None)

    intr_cov = None
    written: list[Path] = []
    if fix_intrinsics:
        out_model = model
        cam_path = Path(camera_model).resolve()
    else:
        si = prob.sl["intr"]
        intr_cov = cov[si, si]
        out_model = mrcal.cameramodel(intrinsics=(lm, x[si].copy()), imagersize=model.imagersize())
        cam_path = Path(camera_output) if camera_output is not None else output.with_name("camera-refined.cameramodel")
        model_path = cam_path  # written with the rig and its report, as one (below)
        written.append(cam_path)
        cam_path = cam_path.resolve()

    unc = dict(seed.uncertainty)
    unc["turntable"] = {
        "axis_cov": cov_axis_given, "point_cov": cov_point_given, "step_scale_sigma": 0.0,
        "axis_cov_with_camera": cov_axis, "point_cov_with_camera": cov_point,
        "axis_sigma_deg": float(np.degrees(math.sqrt(max(np.linalg.eigvalsh(cov_axis).max(), 0)))),
        "point_sigma_mm": float(math.sqrt(max(np.linalg.eigvalsh(cov_point).max(), 0))),
        "pixel_sigma_px": sigma_px["turntable"],
    }
    unc["lasers"] = las_unc
    if intr_cov is not None:
        unc["camera"] = {"lensmodel": lm, "intrinsics_cov": intr_cov,
                         "intrinsics_sigma": np.sqrt(np.clip(np.diag(intr_cov), 0, None)),
                         "pixel_sigma_px": sigma_px.get("camera")}
    else:
        unc.pop("camera", None)
    prov = dict(seed.provenance)
    prov.setdefault("tool", "fabscan calibrate")
    prov["rig"] = {
        "camera_capture": None if cam_cap is None else str(cam_cap.path.resolve()),
        "laser_capture": str(las_cap.path.resolve()), "turntable_capture": str(tt_cap.path.resolve()),
        "seed_rig": str(rig_path.resolve()), "seed_camera": str(Path(camera_model).resolve()),
        "fix_intrinsics": bool(fix_intrinsics), "reject_k": reject_k, "rounds": rounds,
        "sigma_px": sigma_px, "rms_px": rms_px, "points": points, "rejected": rejected,
        "step_scale": "held at 1 (the configured steps per revolution)",
    }
    prov["rig"]["board_frames_without_board"] = {"laser": las_missing, "turntable": tt_missing}
    out_rig = Rig(camera=cam_path, turntable=turntable, lasers=lasers, uncertainty=unc, provenance=prov)
    written.insert(0, output)
    # how far the joint solve moved the separate solves' results
    changes: dict[str, Any] = {
        "turntable_axis_deg": math.degrees(math.acos(min(1.0, float(turntable.axis @ seed.turntable.axis)))),
        "turntable_point_mm": float(np.linalg.norm(turntable.point - seed.turntable.point)),
    }
    for las in lasers:
        old_l = seed.laser(las.id)
        changes[f"laser{las.id}_normal_deg"] = math.degrees(math.acos(min(1.0, abs(float(las.plane[:3] @ old_l.plane[:3])))))
        changes[f"laser{las.id}_d_mm"] = float(abs(las.plane[3] - old_l.plane[3]))
    if not fix_intrinsics:
        changes["intrinsics"] = (out_model.intrinsics()[1] - intr0).tolist()
    report = {
        "format": "fabscan.rig-report/1", "fix_intrinsics": bool(fix_intrinsics), "rounds": rounds,
        "groups": {g: {"sigma_px": sigma_px[g], "rms_px": rms_px[g], "points": points[g], "rejected": rejected[g]}
                   for g in sigma_px},
        "changes_from_seed": changes, "warnings": warnings,
    }
    rpath = output.with_name("rig-report.json")
    with Publication(output.parent) as pub:  # model, rig and report as one (docs/formats.md, "Atomicity")
        if not fix_intrinsics:
            out_model.write(str(pub.temp(model_path)), note="fabscan calibrate rig: intrinsics refined jointly with "
                            "the rig")
        write_rig(pub.temp(output), out_rig)
        pub.json(rpath, _jsonable(report))
    written.append(rpath)
    for g, n in rejected.items():
        tot = n + points[g]
        if tot and n > 0.05 * tot:
            warnings.append(f"{n} of {tot} {g.replace('_', ' ')} observations rejected as outliers")
    return JointResult(out_rig, out_model, fix_intrinsics, intr_cov, sigma_px, rms_px, points, rejected, rounds,
                       warnings, written)
