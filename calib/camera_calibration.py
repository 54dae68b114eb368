"""Camera intrinsics from board detections: mrcal (default) or OpenCV, with outlier rejection
and uncertainty.

Both solvers end in the same :class:`CameraCalibration`: an mrcal camera model that keeps its
optimization inputs (so mrcal can recompute projection uncertainty later), the residuals of
every observed board point, the rejected points, and the intrinsics' 1-sigma.

Conventions: pixels are OpenCV/mrcal's (centre of the top-left pixel at (0,0)); the camera
frame is x right, y down, z forward; board frames as in :mod:`calib.boards`; mm.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import mrcal
import numpy as np

from calib.boards import BoardSpec
from calib.detect import Detection
from calib.errors import FabScanError

LENSMODELS = ("LENSMODEL_OPENCV4", "LENSMODEL_OPENCV5", "LENSMODEL_OPENCV8", "LENSMODEL_SPLINED_STEREOGRAPHIC")
MIN_IMAGES = 3


@dataclass
class CameraCalibration:
    """The result of a camera calibration.

    - ``model``: mrcal cameramodel (with ``optimization_inputs`` kept).
    - ``image_paths``: the images used, in frame order; ``image_index`` (M,), ``point_id`` (M,),
      ``observed`` (M,2) px and ``residuals`` (M,2) px (projected − observed) for every detected
      point, ``inlier`` (M,) bool (False: rejected as an outlier).
    - ``rt_cam_board`` (Nimages,6): board poses (mrcal rt: Rodrigues rotation, translation mm).
    - ``intrinsics_sigma`` (Nintrinsics,): 1-sigma of the intrinsics vector, same order as
      ``model.intrinsics()[1]`` (fx, fy, cx, cy, distortion...); NaN where not computable.
    - ``pixel_sigma``: the observation noise (px, per axis) inferred from the inlier residuals.
    """

    model: mrcal.cameramodel
    solver: str
    image_paths: list[str]
    image_index: np.ndarray
    point_id: np.ndarray
    observed: np.ndarray
    residuals: np.ndarray
    inlier: np.ndarray
    rt_cam_board: np.ndarray
    intrinsics_sigma: np.ndarray
    pixel_sigma: float
    notes: list[str] = field(default_factory=list)

    @property
    def lensmodel(self) -> str:
        return self.model.intrinsics()[0]

    @property
    def intrinsics(self) -> np.ndarray:
        return self.model.intrinsics()[1]

    @property
    def rms_per_point(self) -> float:
        """RMS over inlier points of the reprojection error's length ``|e|`` (OpenCV's 'RMS'), px."""
        e = self.residuals[self.inlier]
        return float(np.sqrt(np.mean(np.sum(e**2, axis=1)))) if len(e) else float("nan")

    @property
    def rms_per_axis(self) -> float:
        """RMS over inlier points of each coordinate of the error (x and y pooled; mrcal's 'RMS'), px."""
        return self.rms_per_point / np.sqrt(2.0)

    def per_image_rms(self) -> np.ndarray:
        """Per-image RMS of ``|e|`` over that image's inliers (Nimages,), px."""
        out = np.full(len(self.image_paths), np.nan)
        for i in range(len(self.image_paths)):
            m = (self.image_index == i) & self.inlier
            if m.any():
                out[i] = np.sqrt(np.mean(np.sum(self.residuals[m] ** 2, axis=1)))
        return out


def _usable(detections: Sequence[Detection], board: BoardSpec) -> list[Detection]:
    dets = [d for d in detections if d.found]
    if not dets:
        raise FabScanError(
            f"no {board.label} found in any of {len(detections)} images — check --board"
        )
    sizes = sorted({tuple(d.image_size) for d in detections})
    if len(sizes) > 1:
        raise FabScanError(
            "images of mixed sizes: " + ", ".join(f"{w}x{h}" for w, h in sizes) + " — calibrate one camera mode at a time"
        )
    if len(dets) < MIN_IMAGES:
        raise FabScanError(
            f"only {len(dets)} of {len(detections)} images show the {board.label}; at least {MIN_IMAGES} are needed "
            "(10-20 at varied tilts are recommended)"
        )
    return dets


def _observations(dets: Sequence[Detection], board: BoardSpec) -> np.ndarray:
    """mrcal board observations (Nframes, Hn, Wn, 3): x, y, weight (−1 where not seen)."""
    wn, hn = board.grid_size
    gi = board.grid_indices()
    obs = np.zeros((len(dets), hn, wn, 3))
    obs[..., 2] = -1.0
    for k, d in enumerate(dets):
        g = gi[d.ids]
        obs[k, g // wn, g % wn, :2] = d.points
        obs[k, g // wn, g % wn, 2] = 1.0
    return obs


def _opencv_lists(dets: Sequence[Detection], board: BoardSpec, keep: list[np.ndarray] | None = None):
    objp = board.object_points()
    obj, img = [], []
    for k, d in enumerate(dets):
        m = np.ones(len(d.ids), bool) if keep is None else keep[k]
        obj.append(objp[d.ids[m]].astype(np.float32).reshape(-1, 1, 3))
        img.append(d.points[m].astype(np.float32).reshape(-1, 1, 2))
    return obj, img


def _focal_seed(dets: Sequence[Detection], board: BoardSpec, size: tuple[int, int]) -> float:
    obj, img = _opencv_lists(dets, board)
    K = cv2.initCameraMatrix2D(obj, img, size)
    f = float(np.sqrt(K[0, 0] * K[1, 1]))
    if not np.isfinite(f) or f <= 0:
        f = float(size[0])
    return f


def _expand_intrinsics(lensmodel: str, core: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    n = mrcal.lensmodel_num_params(lensmodel)
    if lensmodel.startswith("LENSMODEL_SPLINED"):
        out = np.zeros(n)
        out[:4] = core[:4]
        return out
    out = np.zeros(n)
    out[:4] = core[:4]
    return out


def _splined_name(lensmodel: str, size: tuple[int, int], fov_deg: float) -> str:
    if lensmodel != "LENSMODEL_SPLINED_STEREOGRAPHIC":
        return lensmodel
    # mrcal's usual choice: order 3, a 16x12-ish grid over the whole imager
    return "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12_fov_x_deg=" + str(int(np.ceil(fov_deg)))


def _residuals(oi: dict, dets: Sequence[Detection], board: BoardSpec) -> np.ndarray:
    """Projected − observed (M,2) px for every detected point, in detection order."""
    lensmodel, intr = oi["lensmodel"], oi["intrinsics"][0]
    objp = board.object_points()
    res = []
    for k, d in enumerate(dets):
        p = mrcal.transform_point_rt(oi["rt_ref_frame"][k], objp[d.ids])
        q = mrcal.project(p, lensmodel, intr)
        res.append(q - d.points)
    return np.concatenate(res, axis=0)


def _intrinsics_cov(oi: dict) -> tuple[np.ndarray, float]:
    """Covariance (Nintr,Nintr) of the intrinsics from the solve's Jacobian, and the pixel noise (px).

    The marginal over the board poses: the intrinsics block of σ²(JᵀJ)⁻¹ of the whole state,
    with σ inferred from the residuals of the points used. NaN where not computable (rows and
    columns of intrinsics the solve held fixed are zero).
    """
    n_intr = mrcal.lensmodel_num_params(oi["lensmodel"])
    nan = np.full((n_intr, n_intr), np.nan)
    try:
        _, x, J, _ = mrcal.optimizer_callback(**oi, no_factorization=True)
    except Exception:  # pragma: no cover - mrcal refuses a degenerate problem
        return nan, float("nan")
    n_board = mrcal.num_measurements_boards(**oi)
    xb = x[:n_board]
    w = oi["observations_board"][..., 2].ravel()
    used = np.repeat(w > 0, 2)
    Jd = J.toarray()
    n_state = Jd.shape[1]
    dof = max(int(used.sum()) - n_state, 1)
    sigma = float(np.sqrt(np.sum(xb[used] ** 2) / dof))
    try:
        cov_packed = np.linalg.inv(Jd.T @ Jd) * sigma**2
    except np.linalg.LinAlgError:
        return nan, sigma
    scale = np.ones(n_state)
    mrcal.unpack_state(scale, **oi)
    cov = cov_packed * np.outer(scale, scale)
    i0 = mrcal.state_index_intrinsics(0, **oi)
    if i0 is None or i0 < 0:
        return nan, sigma
    nstate_intr = mrcal.num_states_intrinsics(**oi)
    first = n_intr - nstate_intr  # the optimized intrinsics are the last ones when the core is fixed
    out = np.zeros((n_intr, n_intr))
    out[first:, first:] = cov[i0 : i0 + nstate_intr, i0 : i0 + nstate_intr]
    return out, sigma


def _intrinsics_sigma(oi: dict) -> tuple[np.ndarray, float]:
    """1-sigma of the intrinsics from the solve's Jacobian, and the inferred pixel noise (px)."""
    cov, sigma = _intrinsics_cov(oi)
    return np.sqrt(np.clip(np.diag(cov), 0, None)), sigma


def intrinsics_covariance(model: mrcal.cameramodel) -> np.ndarray | None:
    """Covariance (Nintr,Nintr) of a calibrated model's intrinsics (mrcal's order), from the
    optimization inputs it keeps; None for a model without them (e.g. one typed in by hand)."""
    oi = model.optimization_inputs()
    if oi is None:
        return None
    cov, _ = _intrinsics_cov(oi)
    return None if not np.all(np.isfinite(cov)) else cov


def _result(oi: dict, dets, board, solver: str, notes: list[str]) -> CameraCalibration:
    model = mrcal.cameramodel(optimization_inputs=oi, icam_intrinsics=0)
    res = _residuals(oi, dets, board)
    wn, _ = board.grid_size
    gi = board.grid_indices()
    inl = []
    for k, d in enumerate(dets):
        g = gi[d.ids]
        inl.append(oi["observations_board"][k, g // wn, g % wn, 2] > 0)
    sig, pix = _intrinsics_sigma(oi)
    return CameraCalibration(
        model=model,
        solver=solver,
        image_paths=[d.path for d in dets],
        image_index=np.concatenate([np.full(len(d.ids), k) for k, d in enumerate(dets)]),
        point_id=np.concatenate([d.ids for d in dets]),
        observed=np.concatenate([d.points for d in dets]),
        residuals=res,
        inlier=np.concatenate(inl),
        rt_cam_board=np.array(oi["rt_ref_frame"]),
        intrinsics_sigma=sig,
        pixel_sigma=pix,
        notes=notes,
    )


def _base_inputs(lensmodel: str, intrinsics: np.ndarray, rt_ref_frame: np.ndarray, obs: np.ndarray,
                 size: tuple[int, int], spacing: float) -> dict:
    n = len(obs)
    return dict(
        intrinsics=np.array([intrinsics], float),
        rt_cam_ref=np.zeros((0, 6)),
        rt_ref_frame=np.array(rt_ref_frame, float),
        points=None,
        observations_board=obs,
        indices_frame_camintrinsics_camextrinsics=np.column_stack(
            [np.arange(n), np.zeros(n), -np.ones(n)]
        ).astype(np.int32),
        observations_point=None,
        indices_point_camintrinsics_camextrinsics=None,
        lensmodel=lensmodel,
        imagersizes=np.array([size], dtype=np.int32),
        calobject_warp=None,
        do_optimize_intrinsics_core=True,
        do_optimize_intrinsics_distortions=True,
        do_optimize_extrinsics=False,
        do_optimize_frames=True,
        do_optimize_calobject_warp=False,
        calibration_object_spacing=spacing,
        do_apply_outlier_rejection=False,
        do_apply_regularization=False,
        verbose=False,
    )


def calibrate_mrcal(
    detections: Sequence[Detection],
    board: BoardSpec,
    lensmodel: str = "LENSMODEL_OPENCV5",
    outlier_rejection: bool = True,
    regularization: bool | None = None,
) -> CameraCalibration:
    """Solve the intrinsics with mrcal: seed, stereographic core, then ``lensmodel``.

    Follows ``mrcal-calibrate-cameras``: a stereographic seed from the detections
    (focal length from OpenCV's homography-based estimate), a geometry-only and a core-only
    solve, then the full model with mrcal's regularization and outlier rejection.
    ``LENSMODEL_SPLINED_STEREOGRAPHIC`` picks order 3, 16x12 knots over the field of view.
    ``regularization`` (None: only for the splined model, which needs it) keeps mrcal's
    regularization in the final solve; for the OpenCV models it biased the distortion terms by
    1.5 sigma on simulated truth (fabscan demo's camera), so they end unregularized.
    """
    if lensmodel.split("_order")[0] not in LENSMODELS:
        raise FabScanError(f"lens model '{lensmodel}' is not one of {', '.join(LENSMODELS)}")
    dets = _usable(detections, board)
    size = tuple(int(v) for v in dets[0].image_size)
    obs = _observations(dets, board)
    obs_seen = obs.copy()
    f = _focal_seed(dets, board, size)
    n = len(dets)
    intr, _, rt_ref_frame = mrcal.seed_stereographic(
        imagersizes=np.array([size]),
        focal_estimate=f,
        indices_frame_camera=np.column_stack([np.arange(n), np.zeros(n)]).astype(np.int32),
        observations=obs,
        object_spacing=board.square_mm,
    )
    oi = _base_inputs("LENSMODEL_STEREOGRAPHIC", intr[0], rt_ref_frame, obs, size, board.square_mm)
    oi.update(do_optimize_intrinsics_core=False, do_optimize_intrinsics_distortions=False)
    mrcal.optimize(**oi)
    oi.update(do_optimize_intrinsics_core=True)
    mrcal.optimize(**oi)

    fov = 2 * np.degrees(np.arctan(size[0] / 2 / oi["intrinsics"][0][0])) * 1.1
    name = _splined_name(lensmodel, size, fov)
    oi["intrinsics"] = np.array([_expand_intrinsics(name, oi["intrinsics"][0], size)])
    oi["lensmodel"] = name
    if name.startswith("LENSMODEL_SPLINED"):
        oi["do_optimize_intrinsics_core"] = False  # redundant with the spline surface
    oi.update(
        do_optimize_intrinsics_distortions=True,
        do_apply_regularization=True,
        do_apply_outlier_rejection=outlier_rejection,
    )
    mrcal.optimize(**oi)
    if regularization is None:
        regularization = name.startswith("LENSMODEL_SPLINED")
    if not regularization:
        oi["do_apply_regularization"] = False
        mrcal.optimize(**oi)
    notes = []
    rejected = int(np.sum(oi["observations_board"][..., 2] <= 0) - np.sum(obs_seen[..., 2] <= 0))
    if rejected:
        notes.append(f"mrcal rejected {rejected} outlier points")
    return _result(oi, dets, board, "mrcal", notes)


_CV_FLAGS = {
    "LENSMODEL_OPENCV4": cv2.CALIB_FIX_K3,
    "LENSMODEL_OPENCV5": 0,
    "LENSMODEL_OPENCV8": cv2.CALIB_RATIONAL_MODEL,
}


def calibrate_opencv(
    detections: Sequence[Detection],
    board: BoardSpec,
    lensmodel: str = "LENSMODEL_OPENCV5",
    reject_sigma: float = 4.0,
    max_rounds: int = 10,
) -> CameraCalibration:
    """Solve the intrinsics with OpenCV's ``calibrateCamera`` inside a k-sigma reject loop.

    After each solve, points whose reprojection error ``|e|`` exceeds ``reject_sigma`` times
    the per-axis RMS of the inliers are dropped and the solve is repeated, until nothing
    changes (at most ``max_rounds``). ``reject_sigma <= 0`` disables rejection. The result is
    written into mrcal optimization inputs (no regularization) so uncertainty works the same
    as for the mrcal solver.
    """
    if lensmodel not in _CV_FLAGS:
        raise FabScanError(f"--solver opencv supports {', '.join(_CV_FLAGS)}, not {lensmodel}")
    dets = _usable(detections, board)
    size = tuple(int(v) for v in dets[0].image_size)
    keep = [np.ones(len(d.ids), bool) for d in dets]
    objp = board.object_points()
    notes: list[str] = []
    for _round in range(max_rounds):
        obj, img = _opencv_lists(dets, board, keep)
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, size, None, None, flags=_CV_FLAGS[lensmodel])
        # residuals of every detected point, kept or not
        errs = []
        for k, d in enumerate(dets):
            q, _ = cv2.projectPoints(objp[d.ids], rvecs[k], tvecs[k], K, dist)
            errs.append(np.linalg.norm(q.reshape(-1, 2) - d.points, axis=1))
        if reject_sigma <= 0:
            break
        all_e = np.concatenate(errs)
        all_keep = np.concatenate(keep)
        sigma_axis = np.sqrt(np.mean(all_e[all_keep] ** 2) / 2.0)
        new_keep = [e <= reject_sigma * sigma_axis for e in errs]
        if all(np.array_equal(a, b) for a, b in zip(new_keep, keep)):
            break
        keep = new_keep
    ndist = {"LENSMODEL_OPENCV4": 4, "LENSMODEL_OPENCV5": 5, "LENSMODEL_OPENCV8": 8}[lensmodel]
    intr = np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], dist.ravel()[:ndist]])
    rt = np.array([np.concatenate([r.ravel(), t.ravel()]) for r, t in zip(rvecs, tvecs)])
    obs = _observations(dets, board)
    wn, _ = board.grid_size
    gi = board.grid_indices()
    for k, d in enumerate(dets):
        g = gi[d.ids[~keep[k]]]
        obs[k, g // wn, g % wn, 2] = 0.0  # mrcal's mark for an outlier
    oi = _base_inputs(lensmodel, intr, rt, obs, size, board.square_mm)
    nrej = int(sum((~k).sum() for k in keep))
    if nrej:
        notes.append(f"k-sigma loop ({reject_sigma:g} sigma) rejected {nrej} points")
    result = _result(oi, dets, board, "opencv", notes)
    result.notes.append(f"OpenCV calibrateCamera RMS {rms:.5f} px")
    return result


def projection_sigma(model: mrcal.cameramodel, pixels: np.ndarray, distance_mm: float | None = None) -> np.ndarray:
    """Worst-direction 1-sigma (px) of projecting points seen at ``pixels`` (...,2).

    The points are at ``distance_mm`` along their rays (None: at infinity), uncertainty from
    mrcal's propagation of the calibration's observation noise (the model must keep its
    optimization inputs).
    """
    v = mrcal.unproject(np.asarray(pixels, float), *model.intrinsics(), normalize=True)
    if distance_mm is None:
        return mrcal.projection_uncertainty(v, model, atinfinity=True, what="worstdirection-stdev")
    return mrcal.projection_uncertainty(v * distance_mm, model, what="worstdirection-stdev")


def lensmodel_name(name: str) -> str:
    """Accept ``opencv5``, ``OPENCV5`` or ``LENSMODEL_OPENCV5`` (and ``splined``)."""
    n = name.strip().upper()
    if n in ("SPLINED", "SPLINED_STEREOGRAPHIC"):
        return "LENSMODEL_SPLINED_STEREOGRAPHIC"
    if not n.startswith("LENSMODEL_"):
        n = "LENSMODEL_" + n
    if n not in LENSMODELS and not re.match(r"LENSMODEL_SPLINED_STEREOGRAPHIC_order=", name):
        raise FabScanError(f"unknown lens model '{name}' (use opencv4, opencv5, opencv8 or splined)")
    return n
