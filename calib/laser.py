"""Laser planes (fixed, or on a stepper turning about an axis) from laser stripes on a board.

Pipeline per observation: the board's pose (from its corners, through the full lens model), the
sub-pixel laser stripe on the board, and the 3D stripe points where the undistorted rays meet the
board plane. A robust total-least-squares plane seeds an image-space refinement of the plane(s),
the stepper axis and every board pose together: board corners against their projections, and laser
pixels against the image of the line where the laser plane cuts the board. Camera frame, mm, px.

The refinement (:func:`calibrate_laser`) is a sparse least-squares problem: a view's residuals
depend on its own pose (6 parameters) and on the laser's 3 to 8. Its Jacobian is exact — carried
through the residuals by forward-mode differentiation in numpy (:mod:`calib.forward_mode`), the lens
by mrcal's own projection gradients, so every mrcal lens model works — and sparse (scipy CSR, about
10 non-zeros a row); each Levenberg-Marquardt step solves the normal equations by the Schur
complement on the laser's parameters (:class:`_NormalEquations`), never a dense system over the
poses. Measured on 104 simulated 640x480 views (32k residuals, 629 parameters; a shared 2-core
machine): the whole solve 9.6 s against 123 s for the dense finite-difference Jacobian and MINPACK's
dense Levenberg-Marquardt it replaces (a 162 MB Jacobian); the exact Jacobian takes 0.24 s.
casadi, once listed as a dependency and never imported, was measured for the same job and dropped:
its ``Function.map`` takes 0.37-0.55 s for the lens-free part of the stripe residual's Jacobian
on 20.9k stripe pixels where numpy's forward mode takes 0.13 s, and it cannot differentiate
mrcal's lens models (``bench/bench_laser_calibration.py``, ``docs/calibration.md``).

Outliers: residuals beyond ``reject_k`` robust sigmas of their group are dropped, and a view whose
stripe fits far worse than the others (a stripe on the wrong surface, a bad board pose) is left out
and reported; the covariance is clustered by view (a stripe's pixels share the speckle and the
board pose, so they are not independent), see :func:`clustered_covariance`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import mrcal
import numpy as np
import scipy.sparse as sp

from calib import forward_mode as fm
from calib.errors import FabScanError
from calib.forward_mode import Fwd
from calib.pose import board_plane, board_pose, intersect_rays_plane
from calib.rig import Laser, LaserAxis, rotation_about_axis

MIN_POSES = 3
MIN_STRIPE_SPREAD_MM = 2.0  # stripe points must spread this far across their line (2nd principal std)
REJECT_K = 4.0  # residuals beyond this many robust sigmas of their group are outliers
VIEW_REJECT_RATIO = 3.0  # a view whose stripe RMS exceeds this times the median view's is left out
MIN_CLUSTERS = 8  # fewer views than this: the clustered covariance is too noisy, the white one is used
MAX_ITERATIONS = 60  # Levenberg-Marquardt iterations per solve
BAD_FIT_PX = 2.0  # a stripe RMS across the line above this (after rejection) is a failed calibration
NOISY_FACTOR = 4.0  # residuals this many times the stripe's own measured noise earn a warning


@dataclass
class Stripe:
    """The laser stripe's centre pixels (M,2) px on the board, at one laser step.

    ``noise_px``: the extractor's own estimate of a centre's random error (median of its
    ``centre_sigma``), px, or None; the solve compares its residuals with it.
    """

    laser_step: int
    pixels: np.ndarray
    noise_px: float | None = None


@dataclass
class LaserView:
    """One board pose and the laser stripes seen on it (one per laser step).

    ``board_pixels`` (N,2) px of board points ``board_ids`` (N,), from the board frame of the pose;
    ``stripes`` from the laser frames of the same pose. ``turntable_step`` is the pose's turntable
    step; ``pose`` the capture's ``pose`` group of a hand-held board (None: the turntable step
    identifies the pose).
    """

    board_pixels: np.ndarray
    board_ids: np.ndarray
    stripes: list[Stripe]
    turntable_step: int = 0
    name: str = ""
    pose: int | None = None


@dataclass
class LaserCalibration:
    """Result of :func:`calibrate_laser`.

    ``laser``: plane at step 0 (and axis for a stepper laser). ``covariance``: ``plane`` (4,4) of
    (nx, ny, nz, d) with the camera's own uncertainty, ``plane_given_camera`` without it, and for a
    stepper laser ``axis_direction`` (3,3), ``axis_point`` (3,3), ``step_scale`` (1,1);
    ``plane_given_camera_white`` and ``plane_given_camera_clustered`` are the two covariances
    ``plane_given_camera`` is the larger of (``(JᵀJ)⁻¹σ²``, independent residuals; clustered by view),
    for comparison. ``covariance_kind``: ``"clustered by view, at least white"`` or ``"white"``.
    ``plane_rms_mm``: RMS distance of the 3D stripe points from the fitted plane(s);
    ``laser_rms_px``/``corner_rms_px``: image residuals of the inliers after refinement;
    ``stripe_noise_px``: the extractor's own centre noise (median over the stripes), or None.
    ``per_observation``: one entry per view (rejected ones too, with ``rejected`` saying why);
    ``rejected_points``: stripe pixels and corners dropped as outliers; ``iterations`` and
    ``converged``: of the last solve.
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
    covariance_kind: str = "white"
    stripe_noise_px: float | None = None
    rejected_points: dict[str, int] = field(default_factory=dict)
    iterations: int = 0
    converged: bool = True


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


def _stripe_residual(lensmodel: str, intrinsics: np.ndarray, plane: Fwd, board: Fwd, rays: np.ndarray,
                     q: np.ndarray) -> Fwd:
    """:func:`stripe_line_residual` on :class:`Fwd` planes (M,4) and boards (M,4): value (M,1) and,
    when they carry derivatives, its exact derivative (through the lens by mrcal's gradients)."""
    n, d, nb, db = plane[0:3], plane[3], board[0:3], board[3]
    den = fm.dot(nb, rays)
    ray_norm = np.linalg.norm(rays, axis=-1, keepdims=True)
    ok = (np.abs(den.v) > 0.02 * ray_norm) & (db.v * den.v > 0)
    den = fm.where(ok[..., 0], den, 1.0)
    Xb = fm.lift(rays) * (db / den)
    ur = fm.cross(n, nb)
    un = fm.norm(ur)
    good = un.v[..., 0] > 1e-6
    un = fm.where(good, un, 1.0)
    u = ur / un
    c = fm.dot(n, nb)
    # the point on both planes nearest the origin (both normals are unit vectors)
    L0 = (n * (d - c * db) + nb * (db - c * d)) / fm.where(good, 1.0 - c * c, 1.0)
    XL = L0 + u * fm.dot(Xb - L0, u)
    qL = fm.project(XL, lensmodel, intrinsics)
    t = fm.project(XL + u * 0.5, lensmodel, intrinsics) - qL
    t = t / fm.norm(t)
    across = fm.concat([-t[1], t[0]])
    r = fm.dot(qL - q, across)
    r = fm.where(ok[..., 0], r, 0.0)
    return fm.where(good, r, 1e3)


def stripe_line_residual(lensmodel: str, intrinsics: np.ndarray, plane: np.ndarray, board: np.ndarray,
                         rays: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Signed image distance (M,) px of stripe pixels ``q`` (M,2) from the image of the line where the
    laser ``plane`` (4,) cuts the ``board`` plane (4,), both camera frame, mm.

    For each pixel: its ray (M,3) meets the board at X_b; the nearest point X_L on the line, and a
    point a little along the line, are projected; the residual is the pixel's offset from the
    projected line, across it (the stripe's position along itself is not observed). A pixel whose
    ray misses the board gets 0; planes (nearly) parallel to each other give 1000 px everywhere.
    """
    q = np.asarray(q, float)
    P = Fwd(np.broadcast_to(np.asarray(plane, float), (len(q), 4)))
    B = Fwd(np.broadcast_to(np.asarray(board, float), (len(q), 4)))
    return _stripe_residual(lensmodel, intrinsics, P, B, np.asarray(rays, float), q).v[:, 0]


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


def clustered_covariance(J: sp.spmatrix, residual: np.ndarray, cluster: np.ndarray, shared: np.ndarray,
                         A_SS: np.ndarray) -> np.ndarray:
    """Cluster-robust (sandwich) covariance of the ``shared`` parameters of a least-squares solution.

    ``J`` (m,n) the (weighted, sparse) Jacobian and ``residual`` (m,) the weighted residuals at the
    solution, ``cluster`` (m,) a label per residual (here the view): residuals of one cluster may be
    correlated in any way, those of different clusters not; ``A_SS`` the ``shared`` block of
    ``(JᵀJ)⁻¹``. Every parameter not in ``shared`` must belong to one cluster only (here a view's
    board pose).

    Returns ``A_SS (Σ_g s_g s_gᵀ) A_SS`` with the bias-reduced (CR2, Bell and McCaffrey) scores
    ``s_g = J̃_gᵀ (I − H_g)^(-1/2) r_g``, ``H_g = J̃_g A_SS J̃_gᵀ``, where ``J̃_g`` is the cluster's
    Jacobian of the shared parameters with its own parameters partialled out (``H_g`` has the rank
    of the shared parameters, so its inverse square root costs a small eigenproblem per cluster).
    A cluster's residuals are shrunk by its own pull on the shared parameters: the plain sandwich
    (``J_gᵀ r_g``) read the plane's sigma 25 % low on 14 synthetic views, the jackknife (CR3,
    ``(I − H_g)^-1``) 45 % high; CR2 is unbiased when the errors are independent and equal, and then
    estimates what ``A σ²`` does.
    (:func:`calib.turntable.clustered_covariance` is the plain sandwich, clustered by board point.)
    """
    J = sp.csr_matrix(J)
    shared = np.asarray(shared)
    is_shared = np.zeros(J.shape[1], bool)
    is_shared[shared] = True
    labels, inverse = np.unique(cluster, return_inverse=True)
    order = np.argsort(inverse, kind="stable")
    bounds = np.searchsorted(inverse[order], np.arange(len(labels) + 1))
    total = np.zeros((len(shared), len(shared)))
    for g in range(len(labels)):
        idx = order[bounds[g] : bounds[g + 1]]
        Jg = J[idx]
        local = np.unique(Jg.indices)
        local = local[~is_shared[local]]
        JS = Jg[:, shared].toarray()
        if len(local):
            JL = Jg[:, local].toarray()
            JS = JS - JL @ np.linalg.lstsq(JL, JS, rcond=None)[0]
        Q, R = np.linalg.qr(JS)
        lam, V = np.linalg.eigh(R @ A_SS @ R.T)  # H_g = Q (R A Rᵀ) Qᵀ
        z = Q.T @ residual[idx]
        z = z + V @ ((1.0 / np.sqrt(np.clip(1.0 - lam, 1e-6, None)) - 1.0) * (V.T @ z))
        v = A_SS @ (R.T @ z)
        total += np.outer(v, v)
    return total


def larger_in_every_direction(C: np.ndarray, W: np.ndarray) -> np.ndarray:
    """The covariance that in every direction has the larger variance of ``C`` and ``W`` (n,n), ``W``
    positive definite: ``L V max(Λ, 1) Vᵀ Lᵀ`` with ``W = L Lᵀ`` and ``L⁻¹ C L⁻ᵀ = V Λ Vᵀ``.

    The clustered covariance from a dozen views is itself noisy — on simulated captures split into
    subsets of 10-12 views it came out smaller than the white one in some direction often enough that
    the subsets scattered 1.38 times their sigmas (pooled over 5 captures), against 1.08 for the white
    one — while the white one misses the errors a view's pixels share (1.97 times too small on
    synthetic views with such errors, where the clustered one was 1.08). The larger of the two in
    every direction keeps both within x1.5.
    """
    L = np.linalg.cholesky(W)
    Li = np.linalg.inv(L)
    lam, V = np.linalg.eigh(Li @ C @ Li.T)
    B = L @ V
    return (B * np.maximum(lam, 1.0)) @ B.T


class _LaserModel:
    """The laser's parameters ``x`` (its plane at step 0 in tangent coordinates about a seed, the
    stepper axis, the log step scale) and the planes they give at each laser step."""

    def __init__(self, p0: np.ndarray, stepper: bool, axis_in_plane: bool, fit_step_scale: bool,
                 a0: np.ndarray | None, c0: np.ndarray | None, scale0: float, steps_per_revolution: int) -> None:
        self.n0 = p0[:3].copy()
        self.e1, self.e2 = _basis(self.n0)
        self.stepper, self.axis_in_plane = stepper, axis_in_plane
        self.fit_step_scale = stepper and fit_step_scale
        self.spr = steps_per_revolution
        n_axis = (2 if axis_in_plane else 4) if stepper else 0
        self.size = 3 + n_axis + int(self.fit_step_scale)
        self.i_scale = 3 + n_axis
        x0 = [0.0, 0.0, float(p0[3])] + [0.0] * n_axis + ([math.log(scale0)] if self.fit_step_scale else [])
        self.x0 = np.array(x0)
        if stepper:
            if axis_in_plane:  # the seed's axis, moved into the step-0 plane
                a0 = a0 - (a0 @ self.n0) * self.n0
                a0 = a0 / np.linalg.norm(a0)
                c0 = c0 - (c0 @ self.n0 - p0[3]) * self.n0
                self.e_in = np.cross(self.n0, a0)  # in the plane, across the axis
            self.a0, self.c0 = a0, c0
            self.ea1, self.ea2 = _basis(a0)

    def unpack(self, x: Fwd) -> tuple[Fwd, Fwd | None, Fwd | None, Fwd]:
        """The plane at step 0 (4,), the axis direction and a point on it (3,) (None for a fixed
        laser) and the step scale (1,), with their derivatives if ``x`` carries them."""
        n = fm.normalized(self.n0 + x[0] * self.e1 + x[1] * self.e2)
        d = x[2]
        one = Fwd(np.ones(1))
        sc = fm.exp(x[self.i_scale]) if self.fit_step_scale else one
        plane0 = fm.concat([n, d])
        if not self.stepper:
            return plane0, None, None, sc
        if self.axis_in_plane:
            a = self.a0 + x[3] * self.e_in
            a = fm.normalized(a - n * fm.dot(a, n))
            c = self.c0 + x[4] * self.e_in
            c = c - n * (fm.dot(c, n) - d)
        else:
            a = fm.normalized(self.a0 + x[3] * self.ea1 + x[4] * self.ea2)
            c = self.c0 + x[5] * self.ea1 + x[6] * self.ea2
        return plane0, a, c, sc

    def planes(self, x: Fwd, steps: np.ndarray) -> Fwd:
        """The laser's planes (S,4) at laser ``steps`` (S,)."""
        plane0, a, c, sc = self.unpack(x)
        S = len(steps)
        if not self.stepper:
            d = None if plane0.d is None else np.broadcast_to(plane0.d, (S,) + plane0.d.shape)
            return Fwd(np.broadcast_to(plane0.v, (S, 4)), d)
        n, d = plane0[0:3], plane0[3]
        th = sc * (2 * math.pi * np.asarray(steps, float)[:, None] / self.spr)  # (S,1)
        cth, sth = fm.cos(th), fm.sin(th)
        # Rodrigues: n turned right-handed by th about a
        ns = n * cth + fm.cross(a, n) * sth + a * (fm.dot(a, n) * (1.0 - cth))
        ds = fm.dot(ns, c) + d - fm.dot(n, c)
        return fm.concat([ns, ds])


def _board_planes(poses: np.ndarray) -> Fwd:
    """Board planes (V,4) of poses ``rt_cam_board`` (V,6), with their exact derivative (V,4,6)."""
    R, dR = mrcal.R_from_r(np.ascontiguousarray(poses[:, :3]), get_gradients=True)  # (V,3,3), (V,3,3,3)
    nb = R[:, :, 2]
    dnb = dR[:, :, 2, :]  # (V,3,3): d nb / d r
    t = poses[:, 3:]
    db = np.sum(nb * t, axis=1)
    d = np.zeros((len(poses), 4, 6))
    d[:, :3, :3] = dnb
    d[:, 3, :3] = np.einsum("vir,vi->vr", dnb, t)
    d[:, 3, 3:] = nb
    return Fwd(np.column_stack([nb, db]), d)


class _Problem:
    """The refinement's residuals and their exact sparse Jacobian.

    Parameters: the laser's (``model.size``), then 6 per view (``rt_cam_board``). Residuals: the
    corners of every view (x and y, px), then every stripe pixel (across the line, px).
    """

    def __init__(self, model: mrcal.cameramodel, obj: np.ndarray, views: list[LaserView], laser: _LaserModel) -> None:
        self.lm, self.intr = model.intrinsics()
        self.imagersize = model.imagersize()
        self.laser = laser
        self.nview = len(views)
        self.ng = laser.size
        self.n = self.ng + 6 * self.nview
        self.corner_view = np.concatenate([np.full(len(v.board_ids), k) for k, v in enumerate(views)])
        self.corner_P = np.concatenate([obj[v.board_ids] for v in views])
        self.corner_q = np.concatenate([np.asarray(v.board_pixels, float) for v in views])
        sv, ss, sq, sid = [], [], [], []
        self.stripe_list: list[tuple[int, int, int]] = []  # (view, laser step, number of pixels)
        for k, v in enumerate(views):
            for st in v.stripes:
                q = np.asarray(st.pixels, float)
                sv.append(np.full(len(q), k))
                ss.append(np.full(len(q), int(st.laser_step)))
                sid.append(np.full(len(q), len(self.stripe_list)))
                sq.append(q)
                self.stripe_list.append((k, int(st.laser_step), len(q)))
        self.stripe_view = np.concatenate(sv)
        self.stripe_of_pixel = np.concatenate(sid)
        self.steps, self.step_index = np.unique(np.concatenate(ss), return_inverse=True)
        self.stripe_step = np.concatenate(ss)
        self.stripe_q = np.concatenate(sq)
        self.rays = mrcal.unproject(self.stripe_q, self.lm, self.intr, normalize=True)
        self.mc = 2 * len(self.corner_P)
        self.m = self.mc + len(self.stripe_q)
        self.is_corner = np.arange(self.m) < self.mc
        self.view_of_row = np.concatenate([np.repeat(self.corner_view, 2), self.stripe_view])
        # sparsity pattern of the Jacobian (fixed)
        cr = np.repeat(np.arange(self.mc), 6)
        cc = (self.ng + 6 * np.repeat(self.corner_view, 2)[:, None] + np.arange(6)).ravel()
        ns = len(self.stripe_q)
        sr = np.repeat(self.mc + np.arange(ns), self.ng + 6)
        sc = np.concatenate([np.broadcast_to(np.arange(self.ng), (ns, self.ng)),
                             self.ng + 6 * self.stripe_view[:, None] + np.arange(6)], axis=1).ravel()
        self._rows, self._cols = np.concatenate([cr, sr]), np.concatenate([cc, sc])

    def residuals(self, x: np.ndarray, jacobian: bool = False, intrinsics: np.ndarray | None = None
                  ) -> tuple[np.ndarray, sp.csr_matrix | None]:
        """Unweighted residuals (m,) px and, with ``jacobian``, their exact Jacobian (m,n) (CSR).
        ``intrinsics``: other intrinsics of the same lens model (the stripes' rays recomputed)."""
        intr = self.intr if intrinsics is None else intrinsics
        rays = self.rays if intrinsics is None else mrcal.unproject(self.stripe_q, self.lm, intr, normalize=True)
        xg = Fwd.inputs(x[: self.ng]) if jacobian else Fwd(x[: self.ng])
        poses = x[self.ng :].reshape(-1, 6)
        planes = self.laser.planes(xg, self.steps)
        boards = _board_planes(poses)
        # corners
        X, dX, _ = mrcal.transform_point_rt(poses[self.corner_view], self.corner_P, get_gradients=True)
        qc = fm.project(Fwd(X, dX if jacobian else None), self.lm, intr)
        rc = (qc.v - self.corner_q).ravel()
        # stripes: the derivatives over (laser parameters, the view's pose)
        ns = len(self.stripe_q)
        P = planes.v[self.step_index]
        B = boards.v[self.stripe_view]
        if jacobian:
            dP = np.zeros((ns, 4, self.ng + 6))
            dP[:, :, : self.ng] = planes.d[self.step_index]
            dB = np.zeros((ns, 4, self.ng + 6))
            dB[:, :, self.ng :] = boards.d[self.stripe_view]
            Pf, Bf = Fwd(P, dP), Fwd(B, dB)
        else:
            Pf, Bf = Fwd(P), Fwd(B)
        rs = _stripe_residual(self.lm, intr, Pf, Bf, rays, self.stripe_q)
        r = np.concatenate([rc, rs.v[:, 0]])
        if not jacobian:
            return r, None
        data = np.concatenate([qc.d.ravel(), rs.d.ravel()])
        J = sp.csr_matrix((data, (self._rows, self._cols)), shape=(self.m, self.n))
        return r, J


class _NormalEquations:
    """``JᵀJ`` of the refinement, kept as its blocks: the laser's (ng,ng) ``V``, the coupling (ng,6)
    ``W[k]`` and the (6,6) ``U[k]`` of each view's pose (poses do not couple to each other). Solves
    by the Schur complement on the laser's parameters: no dense (6·views)-square system, whose
    multithreaded BLAS solve crawls on a shared machine."""

    def __init__(self, J: sp.csr_matrix, ng: int) -> None:
        JtJ = (J.T @ J).tocsr()
        self.ng = ng
        nv = (J.shape[1] - ng) // 6
        self.V = JtJ[:ng, :ng].toarray()
        self.W = JtJ[:ng, ng:].toarray().reshape(ng, nv, 6).transpose(1, 0, 2)  # (nv, ng, 6)
        Ub = sp.bsr_matrix(JtJ[ng:, ng:], blocksize=(6, 6))
        Ub.sort_indices()
        self.U = np.zeros((nv, 6, 6))
        rows = np.repeat(np.arange(nv), np.diff(Ub.indptr))
        on_diag = Ub.indices == rows
        self.U[rows[on_diag]] = Ub.data[on_diag]

    def diagonal(self) -> np.ndarray:
        return np.concatenate([np.diag(self.V), np.einsum("kii->ki", self.U).ravel()])

    def solve(self, rhs: np.ndarray, damping: np.ndarray | None = None) -> np.ndarray:
        """``(JᵀJ + diag(damping)) x = rhs`` for rhs (n,) or (n,c)."""
        ng = self.ng
        V, U = self.V, self.U
        if damping is not None:
            V = V + np.diag(damping[:ng])
            U = U + damping[ng:].reshape(-1, 6)[:, :, None] * np.eye(6)
        Ui = np.linalg.inv(U)
        vec = rhs.ndim == 1
        b = rhs[:, None] if vec else rhs
        bg, bp = b[:ng], b[ng:].reshape(len(U), 6, -1)
        Y = np.einsum("kgi,kij->kgj", self.W, Ui)  # W_k U_k⁻¹
        S = V - np.einsum("kgi,khi->gh", Y, self.W)
        xg = np.linalg.solve(S, bg - np.einsum("kgi,kic->gc", Y, bp))
        xp = np.einsum("kij,kjc->kic", Ui, bp - np.einsum("kgi,gc->kic", self.W, xg))
        x = np.concatenate([xg, xp.reshape(-1, b.shape[1])])
        return x[:, 0] if vec else x

    def laser_block_inverse(self) -> np.ndarray:
        """The laser parameters' block (ng,ng) of ``(JᵀJ)⁻¹``: the inverse of the Schur complement."""
        Ui = np.linalg.inv(self.U)
        S = self.V - np.einsum("kgi,kij,khj->gh", self.W, Ui, self.W)
        return np.linalg.inv(S)


def _levenberg_marquardt(fun, x0: np.ndarray, ng: int, max_iterations: int = MAX_ITERATIONS, ftol: float = 1e-10,
                         xtol: float = 1e-10) -> tuple[np.ndarray, int, bool]:
    """Minimise ``|r(x)|²`` with ``fun(x, jacobian) -> (r, J)`` (J sparse, the laser's ``ng``
    parameters first, then 6 per view); returns x, iterations and whether it converged (False:
    stopped at ``max_iterations``). Marquardt's damping of the diagonal of JᵀJ."""
    x = x0.copy()
    r, J = fun(x, True)
    cost = float(r @ r)
    lam = 1e-3
    for it in range(1, max_iterations + 1):
        N = _NormalEquations(J, ng)
        g = J.T @ r
        diag = np.maximum(N.diagonal(), 1e-12)
        while True:
            try:
                step = N.solve(-g, lam * diag)
            except np.linalg.LinAlgError:
                step = None
            if step is not None:
                xn = x + step
                rn, _ = fun(xn, False)
                cn = float(rn @ rn)
                if np.isfinite(cn) and cn <= cost:
                    break
            lam *= 10
            if lam > 1e12:
                return x, it, True  # no step lowers the cost: at the minimum to rounding
        small_step = np.linalg.norm(step) <= xtol * (np.linalg.norm(x) + xtol)
        small_gain = cost - cn <= ftol * cost
        x, cost = xn, cn
        lam = max(lam / 10, 1e-12)
        r, J = fun(x, True)
        if small_step or small_gain:
            return x, it, True
    return x, max_iterations, False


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
    reject_k: float = REJECT_K,
    colour: str = "red",
    max_iterations: int = MAX_ITERATIONS,
) -> LaserCalibration:
    """Solve a laser's plane (and, with ``stepper``, its rotation axis) from stripes on a board.

    Each view is one board pose (from its corners) with the stripes seen on it. A fixed laser
    needs at least 3 board poses at different tilts; a stepper laser needs stripes at 2 or more
    laser steps. The plane at step 0, the axis and every board pose are refined jointly in image
    space (corners against their projections; stripe pixels against the image of the line where
    the laser plane cuts the board), each residual group weighted by its own fitted noise.
    Residuals beyond ``reject_k`` robust sigmas of their group are dropped (0: none), and a view whose
    inlier stripe RMS is more than :data:`VIEW_REJECT_RATIO` times the median view's (and above
    the noise) is left out; both are reported. A fit whose stripes stay more than
    :data:`BAD_FIT_PX` px RMS from their lines is refused; residuals far above the stripe's own
    noise, or a solve stopped at its iteration limit, give a warning.

    Covariances come from the Jacobian at the optimum: from :data:`MIN_CLUSTERS` views on, the
    larger in every direction (:func:`larger_in_every_direction`) of the covariance clustered by view
    (the sandwich :func:`clustered_covariance`) and the white ``(JᵀJ)⁻¹σ²``; with fewer, the white one.

    ``axis_in_plane`` (stepper lasers): the axis lies in the laser's plane, as when the line
    generator sits on the motor shaft (FabScan). The axis' tilt and offset out of the plane change
    the plane at step s only to second order in the sweep angle, so a sweep of a few degrees cannot
    measure them (nor do they matter there); ``False`` fits them anyway. With the constraint, the
    axis covariance describes the axis within the plane.
    With ``camera_uncertainty`` the covariances include what the camera calibration's own
    uncertainty adds (when the model keeps its optimization inputs). ``colour`` is stored in the
    returned :class:`calib.rig.Laser`. ``max_iterations``: Levenberg-Marquardt iterations per solve.
    """
    obj = np.asarray(object_points, float)
    lens = model.intrinsics()
    views = [
        LaserView(v.board_pixels, v.board_ids, [st for st in v.stripes if len(st.pixels) >= 5], v.turntable_step,
                  v.name, v.pose)
        for v in views
        if len(v.board_ids) >= 4
    ]
    views = [v for v in views if v.stripes]
    if len(views) < MIN_POSES:
        raise FabScanError(
            f"only {len(views)} usable board poses with a laser stripe on them; at least {MIN_POSES} are needed"
        )
    poses = [board_pose(model, obj[v.board_ids], v.board_pixels)[0] for v in views]
    warnings: list[str] = []
    by_step: dict[int, list[tuple[int, np.ndarray]]] = {}
    for k, v in enumerate(views):
        for st in v.stripes:
            q = np.asarray(st.pixels, float)
            by_step.setdefault(int(st.laser_step), []).append((k, mrcal.unproject(q, *lens, normalize=True)))
    if stepper and len(by_step) < 2:
        raise FabScanError("a stepper laser needs stripes at 2 or more laser steps; this capture has one")
    normals = np.array([board_plane(p)[:3] for p in poses])
    spread = 0.0
    for idx in by_step.values():
        nn = normals[[k for k, _ in idx]]
        if len(nn) > 1:
            spread = max(spread, float(np.degrees(np.arccos(np.clip(np.min(np.abs(nn @ nn.T)), -1, 1)))))
    if not stepper and spread < 3.0:
        raise FabScanError(
            "all board poses are nearly parallel (within 3 degrees): the laser plane is not determined — "
            "tilt or turn the board between frames"
        )

    # seed: robust TLS per laser step
    plane_by_step = {}
    for ls, idx in by_step.items():
        P = np.concatenate([intersect_rays_plane(rays, board_plane(poses[k]))[0] for k, rays in idx])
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
    else:
        p0 = plane_by_step[next(iter(by_step))]
        a0 = c0 = None
        scale0 = 1.0
    lmodel = _LaserModel(p0, stepper, axis_in_plane, fit_step_scale, a0, c0, scale0, steps_per_revolution)
    noises = [st.noise_px for v in views for st in v.stripes if st.noise_px is not None]
    stripe_noise = float(np.median(noises)) if noises else None

    # --- refinement with outlier rejection (points, then whole views) ---
    active = list(range(len(views)))  # views in the problem
    rejected_views: dict[int, str] = {}
    x_pose = {k: np.asarray(poses[k], float) for k in range(len(views))}
    xg = lmodel.x0.copy()
    keep_rows: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # view -> (corner point mask, stripe pixel mask)
    for _ in range(len(views)):
        prob = _Problem(model, obj, [views[k] for k in active], lmodel)
        x = np.concatenate([xg] + [x_pose[k] for k in active])
        r, _ = prob.residuals(x)
        keep = np.ones(prob.m, bool)
        first = not keep_rows
        for j, k in enumerate(active):
            if k in keep_rows:
                cm, smk = keep_rows[k]
                keep[np.flatnonzero((prob.view_of_row == j) & prob.is_corner)] = np.repeat(cm, 2)
                keep[np.flatnonzero((prob.view_of_row == j) & ~prob.is_corner)] = smk
        sig = _group_sigmas(r, keep, prob.is_corner, robust=first)
        if first and reject_k > 0:  # at the seed: drop gross outliers only
            keep &= _inliers(r, prob.is_corner, sig, 6.0)
        x, iterations, converged, w, keep = _solve_reweighted(prob, x, keep, reject_k, max_iterations)
        xg = x[: prob.ng]
        for j, k in enumerate(active):
            x_pose[k] = x[prob.ng + 6 * j : prob.ng + 6 * j + 6]
        r, _ = prob.residuals(x)
        for j, k in enumerate(active):
            rows = prob.view_of_row == j
            keep_rows[k] = (keep[rows & prob.is_corner][::2], keep[rows & ~prob.is_corner])
        # views whose stripes fit far worse than the others'
        view_rms = np.array([_rms(r[(prob.view_of_row == j) & ~prob.is_corner & keep]) for j in range(len(active))])
        out_frac = np.array([1 - np.mean(keep[(prob.view_of_row == j) & ~prob.is_corner]) for j in range(len(active))])
        floor = max(float(np.median(view_rms)), stripe_noise or 0.0)
        bad = [(j, f"stripe residuals {view_rms[j]:.2f} px RMS, {view_rms[j] / floor:.1f} times the median view's")
               for j in range(len(active)) if view_rms[j] > VIEW_REJECT_RATIO * floor]
        bad += [(j, f"{100 * out_frac[j]:.0f}% of its stripe pixels are outliers")
                for j in range(len(active)) if out_frac[j] > 0.3 and j not in {b for b, _ in bad}]
        if not bad or reject_k <= 0 or len(active) - len(bad) < MIN_POSES:
            break
        # all at once (the median view is not moved by a few bad ones), then solve again without them
        for j, why in bad:
            rejected_views[active[j]] = why
        active = [k for j, k in enumerate(active) if j not in {b for b, _ in bad}]

    # --- the result and its covariance ---
    r, J = prob.residuals(x, jacobian=True)
    rw = w * r
    Jw = sp.diags(w) @ J
    dof = max(int(np.count_nonzero(w)) - prob.n, 1)
    s2 = float(rw @ rw / dof)  # ~1 once the groups are weighted by their noise
    normal = _NormalEquations(Jw, prob.ng)
    try:
        A_gg = normal.laser_block_inverse()
    except np.linalg.LinAlgError:
        raise FabScanError("the laser solve is degenerate: the stripes do not constrain the plane") from None
    if not np.all(np.isfinite(A_gg)):
        raise FabScanError("the laser solve is degenerate: the stripes do not constrain the plane")
    g = np.arange(prob.ng)
    cov_white = A_gg * s2
    in_use = w > 0
    if len(active) >= MIN_CLUSTERS:
        cov_clustered = clustered_covariance(Jw[in_use], rw[in_use], prob.view_of_row[in_use], g, A_gg)
        cov_given = larger_in_every_direction(cov_clustered, cov_white)
        kind = "clustered by view, at least white"
    else:
        cov_given = cov_clustered = cov_white
        kind = "white"
    cov = cov_given.copy()
    if camera_uncertainty:
        from calib.camera_calibration import intrinsics_covariance

        C = intrinsics_covariance(model)
        if C is not None:
            cov = cov + _camera_contribution(prob, x, w, Jw, normal, C)

    xf = Fwd.inputs(xg)
    plane0f, af, cf, scf = lmodel.unpack(xf)
    plane0 = plane0f.v
    Jp = plane0f.d  # (4, ng): exact
    cov_plane = Jp @ cov @ Jp.T
    # given the camera model: what a reconstruction through the same model sees (the camera's own
    # errors then largely cancel: the plane was fitted through the same lens)
    covariance = {"plane": cov_plane, "plane_given_camera": Jp @ cov_given @ Jp.T,
                  "plane_given_camera_white": Jp @ cov_white @ Jp.T,
                  "plane_given_camera_clustered": Jp @ cov_clustered @ Jp.T}
    axis = None
    axis_sigma = None
    sc = float(scf.v[0])
    if stepper:
        a, c = af.v, cf.v
        covariance["axis_direction"] = af.d @ cov @ af.d.T
        # the point's slide along the axis is meaningless: keep the part across it
        Pa = np.eye(3) - np.outer(a, a)
        covariance["axis_point"] = Pa @ (cf.d @ cov @ cf.d.T) @ Pa
        if lmodel.fit_step_scale:
            var_s = float(cov[lmodel.i_scale, lmodel.i_scale])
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
    laser = Laser(laser_id, plane0, axis, steps_per_revolution, colour=colour)

    # --- summaries: final 3D stripe points with the refined poses, residuals per view ---
    keep = in_use
    rc_in = r[prob.is_corner & keep]
    rl_in = r[~prob.is_corner & keep]
    final_pts, dists, per_view = [], [], []
    pos = {k: j for j, k in enumerate(active)}
    for k, v in enumerate(views):
        entry = {"name": v.name, "turntable_step": int(v.turntable_step), "pose": v.pose,
                 "laser_steps": [int(st.laser_step) for st in v.stripes],
                 "laser_points": int(sum(len(st.pixels) for st in v.stripes))}
        if k not in pos:
            entry["rejected"] = rejected_views[k]
            per_view.append(entry)
            continue
        j = pos[k]
        rt = x[prob.ng + 6 * j : prob.ng + 6 * j + 6]
        vr = prob.view_of_row == j
        cr = r[vr & prob.is_corner & keep]
        lr = r[vr & ~prob.is_corner & keep]
        vd = []
        for st in v.stripes:
            rays = mrcal.unproject(np.asarray(st.pixels, float), *lens, normalize=True)
            P, ok = intersect_rays_plane(rays, board_plane(rt))
            pl = laser.plane_at_step(st.laser_step)
            final_pts.append(P[ok])
            vd.append(P[ok] @ pl[:3] - pl[3])
        dists += vd
        entry.update({
            "corner_rms_px": float(np.sqrt(np.mean(cr**2) * 2)) if len(cr) else float("nan"),
            "laser_rms_px": _rms(lr),
            "plane_rms_mm": _rms(np.concatenate(vd)),
            "outliers": int(np.count_nonzero(vr & ~keep)),
        })
        per_view.append(entry)
    dall = np.concatenate(dists)
    laser_rms = _rms(rl_in)
    rejected_points = {"corners": int(np.count_nonzero(prob.is_corner & ~keep) // 2),
                       "stripe_pixels": int(np.count_nonzero(~prob.is_corner & ~keep))}
    n_rej = len(rejected_views)
    if n_rej:
        warnings.append(f"{n_rej} of {len(views)} board poses left out: their stripes fit far worse than the others' "
                        "(see the report's per_view)")
    n_stripe = int(np.count_nonzero(~prob.is_corner))
    if rejected_points["stripe_pixels"] > 0.05 * n_stripe:
        warnings.append(f"{rejected_points['stripe_pixels']} of {n_stripe} stripe pixels rejected as outliers")
    if laser_rms > BAD_FIT_PX:
        limit = "" if converged else f" (the solver stopped at its iteration limit, {iterations})"
        raise FabScanError(
            f"the laser stripes do not fit one plane: {laser_rms:.1f} px RMS across the line after rejecting outliers"
            f"{limit}, expected a fraction of a pixel — are the stripes the laser's (not board edges or reflections), "
            "and is the camera model the one of these images?"
        )
    if not converged:
        warnings.append(f"the solver stopped at its iteration limit ({iterations}) before converging: the plane may be "
                        "off; check the per-view residuals")
    if stripe_noise is not None and laser_rms > NOISY_FACTOR * stripe_noise and laser_rms > 0.3:
        warnings.append(
            f"stripe residuals {laser_rms:.2f} px RMS are {laser_rms / stripe_noise:.0f} times the stripe's own noise "
            f"({stripe_noise:.2f} px): the stripe centres are biased (board edges, reflections, blur) or the camera "
            "model does not fit; the plane's sigma is scaled to the residuals"
        )
    hits = [len(st.pixels) for k in active for st in views[k].stripes]
    if min(hits) < 30:
        warnings.append(f"the laser hits some boards in only {min(hits)} rows: aim it across the board's middle")
    if len(active) < MIN_CLUSTERS:
        warnings.append(f"only {len(active)} board poses with a stripe: {MIN_CLUSTERS} or more at varied tilts are "
                        "recommended (with fewer, the plane's sigma takes the stripe pixels as independent and may be "
                        "optimistic)")
    nsig = float(np.degrees(math.sqrt(max(np.linalg.eigvalsh(cov_plane[:3, :3]).max(), 0))))
    return LaserCalibration(
        laser=laser,
        covariance=covariance,
        normal_sigma_deg=nsig,
        distance_sigma_mm=float(math.sqrt(cov_plane[3, 3])),
        axis_sigma_deg=axis_sigma,
        step_scale=sc,
        plane_rms_mm=_rms(dall),
        laser_rms_px=laser_rms,
        corner_rms_px=float(np.sqrt(np.mean(rc_in**2) * 2)),
        points_cam=final_pts,
        per_observation=per_view,
        warnings=warnings,
        covariance_kind=kind,
        stripe_noise_px=stripe_noise,
        rejected_points=rejected_points,
        iterations=iterations,
        converged=converged,
    )


def _rms(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(r**2))) if len(r) else float("nan")


def _group_sigmas(r: np.ndarray, keep: np.ndarray, is_corner: np.ndarray, robust: bool) -> dict[str, float]:
    """Each group's noise (corners per axis, stripes across the line) over the kept residuals: their
    RMS, or with ``robust`` 1.4826·MAD (at the seed, before outliers are known)."""
    out = {}
    for g, sel in (("corner", is_corner), ("laser", ~is_corner)):
        rg = r[sel & keep]
        if not len(rg):
            out[g] = 1.0
        elif robust:
            out[g] = max(1.4826 * float(np.median(np.abs(rg))), 1e-4)
        else:
            out[g] = max(_rms(rg), 1e-4)
    return out


def _inliers(r: np.ndarray, is_corner: np.ndarray, sig: dict[str, float], k: float) -> np.ndarray:
    """Rows within ``k`` sigmas of their group (a corner's two rows go together, by its distance)."""
    keep = np.abs(r) <= k * sig["laser"]
    e = np.hypot(r[is_corner][0::2], r[is_corner][1::2])
    keep[is_corner] = np.repeat(e <= k * math.sqrt(2) * sig["corner"], 2)
    return keep


def _solve_reweighted(prob: _Problem, x: np.ndarray, keep: np.ndarray, reject_k: float, max_iterations: int
                      ) -> tuple[np.ndarray, int, bool, np.ndarray, np.ndarray]:
    """Solve with each group weighted by 1/its noise, re-estimate the noise and the outliers, repeat
    until both settle (at most 6 rounds). Returns x, the last solve's iterations and convergence,
    the final row weights (0 for an outlier) and inlier mask."""
    iterations, converged = 0, True
    for _ in range(6):
        r, _ = prob.residuals(x)
        sig = _group_sigmas(r, keep, prob.is_corner, robust=False)
        w = np.where(prob.is_corner, 1.0 / sig["corner"], 1.0 / sig["laser"]) * keep

        def fun(xx, jac, w=w):
            rr, JJ = prob.residuals(xx, jacobian=jac)
            return w * rr, (sp.diags(w) @ JJ if jac else None)

        x, iterations, converged = _levenberg_marquardt(fun, x, prob.ng, max_iterations)
        r, _ = prob.residuals(x)
        new_sig = _group_sigmas(r, keep, prob.is_corner, robust=False)
        new_keep = _inliers(r, prob.is_corner, new_sig, reject_k) if reject_k > 0 else keep
        settled = np.array_equal(new_keep, keep) and all(abs(new_sig[g] / sig[g] - 1) < 0.02 for g in sig)
        keep = new_keep
        if settled:
            break
    r, _ = prob.residuals(x)
    sig = _group_sigmas(r, keep, prob.is_corner, robust=False)
    w = np.where(prob.is_corner, 1.0 / sig["corner"], 1.0 / sig["laser"]) * keep
    return x, iterations, converged, w, keep


def _camera_contribution(prob: _Problem, x: np.ndarray, w: np.ndarray, Jw: sp.csr_matrix, normal: _NormalEquations,
                         C: np.ndarray) -> np.ndarray:
    """Covariance (ng,ng) that the camera intrinsics' uncertainty ``C`` adds to the laser parameters:
    ``dx/dθ = −(JᵀJ)⁻¹ Jᵀ ∂r/∂θ`` (``normal``: JᵀJ), as
    :func:`calib.uncertainty.camera_covariance_contribution` does for a dense Jacobian."""
    theta = np.asarray(prob.intr, float)
    idx = [i for i in range(len(theta)) if C[i, i] > 0]
    if not idx:
        return np.zeros((prob.ng, prob.ng))
    r0 = w * prob.residuals(x)[0]
    Jt = np.empty((len(r0), len(idx)))
    for j, i in enumerate(idx):
        h = 1e-3 * math.sqrt(C[i, i])  # a fraction of the parameter's own uncertainty
        tp = theta.copy()
        tp[i] += h
        Jt[:, j] = (w * prob.residuals(x, intrinsics=tp)[0] - r0) / h
    dx = -normal.solve(np.asarray(Jw.T @ Jt))[: prob.ng]
    return dx @ C[np.ix_(idx, idx)] @ dx.T
