"""Camera calibration against synthetic truth (mrcal's board simulator): values and honesty of
the reported uncertainty."""

from __future__ import annotations

import mrcal
import numpy as np
import pytest

from calib.boards import parse_board
from calib.camera_calibration import calibrate_mrcal, calibrate_opencv
from calib.detect import Detection

TRUE_INTRINSICS = np.array([520.0, 518.0, 318.0, 243.0, -0.25, 0.08, 0.0006, -0.0004, -0.01])
SIZE = (640, 480)
BOARD = parse_board("chessboard:10x8:30mm")


def synthetic_detections(seed: int, n_frames: int = 24, noise_px: float = 0.3):
    """Detections of a 10x8 board seen by the true camera, with Gaussian pixel noise."""
    model = mrcal.cameramodel(intrinsics=("LENSMODEL_OPENCV5", TRUE_INTRINSICS), imagersize=SIZE)
    np.random.seed(seed)  # mrcal's simulator draws board poses from numpy's global generator
    q, Rt_ref_board = mrcal.synthesize_board_observations(
        [model], object_width_n=10, object_height_n=8, object_spacing=30.0, calobject_warp=None,
        rt_ref_boardcenter=np.array([0.0, 0.0, 0.0, 0.0, 0.0, 700.0]),
        rt_ref_boardcenter__noiseradius=np.array([np.radians(35), np.radians(35), np.radians(25), 200.0, 150.0, 250.0]),
        Nframes=n_frames, which="all-cameras-must-see-full-board")
    rng = np.random.default_rng(seed)
    dets = []
    for i in range(n_frames):
        pts = q[i, 0].reshape(-1, 2) + rng.normal(0, noise_px, (80, 2))
        dets.append(Detection(f"synthetic{i:02d}", SIZE, pts, np.arange(80), "synthetic"))
    return dets, model, Rt_ref_board


def frame_compensated_error(cal, model_true, Rt_ref_board, q_probe, distance):
    """Projection error (px) at probe pixels, compensating the solve's reference-frame shift by
    mapping each point through the true and solved board poses (mrcal's 'mean-pcam' idea)."""
    v = mrcal.unproject(q_probe, *model_true.intrinsics(), normalize=True)
    p_cam = v * distance
    Rt_board_ref = mrcal.invert_Rt(Rt_ref_board)
    p_board = mrcal.transform_point_Rt(Rt_board_ref[:, None, :, :], p_cam[None])
    Rt_solved = mrcal.Rt_from_rt(cal.rt_cam_board)
    p_cam_solved = np.mean(mrcal.transform_point_Rt(Rt_solved[:, None, :, :], p_board), axis=0)
    q_solved = mrcal.project(p_cam_solved, *cal.model.intrinsics())
    q_true = mrcal.project(p_cam, *model_true.intrinsics())
    cov = mrcal.projection_uncertainty(p_cam_solved, cal.model, method="mean-pcam")
    return q_solved - q_true, cov


def test_intrinsics_within_reported_uncertainty():
    dets, model, _ = synthetic_detections(seed=3)
    cal = calibrate_mrcal(dets, BOARD, outlier_rejection=False, regularization=False)
    err = cal.intrinsics[:4] - TRUE_INTRINSICS[:4]
    sig = cal.intrinsics_sigma[:4]
    assert np.all(sig > 0) and np.all(sig < 2.0)
    assert np.all(np.abs(err) < 3 * sig), (err, sig)
    assert abs(cal.pixel_sigma - 0.3) < 0.03  # the noise put in is the noise inferred
    assert abs(cal.rms_per_axis - 0.3) < 0.03


def test_a_wrong_answer_fails_the_tolerance():
    """The tolerance above can fail: a 1% focal-length error is far outside 3 sigma."""
    dets, _, _ = synthetic_detections(seed=3)
    cal = calibrate_mrcal(dets, BOARD, outlier_rejection=False, regularization=False)
    assert abs(cal.intrinsics[0] * 1.01 - TRUE_INTRINSICS[0]) > 3 * cal.intrinsics_sigma[0]


@pytest.mark.parametrize("solver", ["mrcal", "opencv"])
def test_injected_outliers_are_all_flagged(solver):
    dets, _, _ = synthetic_detections(seed=11)
    rng = np.random.default_rng(0)
    injected = set()
    for i in range(8):
        d = dets[rng.integers(len(dets))]
        j = int(rng.integers(80))
        d.points[j] += rng.choice([-1, 1], 2) * rng.uniform(3.0, 8.0, 2)
        injected.add((d.path, j))
    solve = calibrate_mrcal if solver == "mrcal" else calibrate_opencv
    cal = solve(dets, BOARD)
    flagged = {(cal.image_paths[int(i)], int(p)) for i, p in zip(cal.image_index[~cal.inlier], cal.point_id[~cal.inlier])}
    assert injected <= flagged, injected - flagged
    assert len(flagged) <= len(injected) + 8  # and not many good points with them
    assert abs(cal.intrinsics[0] - TRUE_INTRINSICS[0]) < 3 * cal.intrinsics_sigma[0]


def test_projection_uncertainty_is_calibrated():
    """Over 30 seeds the frame-compensated projection errors match mrcal's predicted covariance:
    at least 85% within the predicted 2 sigma (per axis), and the mean squared Mahalanobis
    distance near its expected value 2 (neither over- nor under-stated)."""
    w, h = SIZE
    q_probe = np.array([[w / 2, h / 2], [w * 0.25, h * 0.3], [w * 0.75, h * 0.7], [w * 0.2, h * 0.8], [w * 0.8, h * 0.2]])
    within, maha = [], []
    for seed in range(30):
        dets, model, Rt = synthetic_detections(seed=100 + seed, n_frames=16)
        cal = calibrate_mrcal(dets, BOARD, outlier_rejection=False, regularization=False)
        err, cov = frame_compensated_error(cal, model, Rt, q_probe, distance=700.0)
        sig = np.sqrt(np.diagonal(cov, axis1=-2, axis2=-1))
        within.append(np.abs(err) < 2 * sig)
        maha.append(np.einsum("ni,nij,nj->n", err, np.linalg.inv(cov), err))
    frac = np.mean(within)
    mean_m2 = np.mean(maha)
    assert frac >= 0.85, frac
    assert 1.2 < mean_m2 < 3.0, mean_m2


def test_splined_lens_model_solves():
    """The splined stereographic model (for wide lenses) fits synthetic boards to the noise level."""
    dets, _, _ = synthetic_detections(seed=5, n_frames=30)
    cal = calibrate_mrcal(dets, BOARD, lensmodel="LENSMODEL_SPLINED_STEREOGRAPHIC")
    assert cal.lensmodel.startswith("LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12")
    assert abs(cal.rms_per_axis - 0.3) < 0.03
    assert abs(cal.pixel_sigma - 0.3) < 0.03


def test_report_warns_of_an_outlier_image_and_poor_coverage():
    from calib.camera_report import build_report

    dets, _, _ = synthetic_detections(seed=7, n_frames=16)
    rng = np.random.default_rng(1)
    dets[4].points += rng.normal(0, 1.2, dets[4].points.shape)  # a blurred, badly detected view
    cal = calibrate_mrcal(dets, BOARD, outlier_rejection=False)
    warnings = build_report(cal).warnings
    assert any("synthetic04 is an outlier image" in w for w in warnings), warnings
    assert not any("synthetic05" in w for w in warnings)
    # all boards far away in the top-left of the image: poor coverage is said in plain words
    model = mrcal.cameramodel(intrinsics=("LENSMODEL_OPENCV5", TRUE_INTRINSICS), imagersize=SIZE)
    np.random.seed(8)
    q, _ = mrcal.synthesize_board_observations(
        [model], object_width_n=10, object_height_n=8, object_spacing=30.0, calobject_warp=None,
        rt_ref_boardcenter=np.array([0.0, 0.0, 0.0, -500.0, -330.0, 1600.0]),
        rt_ref_boardcenter__noiseradius=np.array([np.radians(30), np.radians(30), np.radians(10), 60.0, 40.0, 100.0]),
        Nframes=12, which="all-cameras-must-see-full-board")
    rng = np.random.default_rng(0)
    corner = [Detection(f"corner{i}", SIZE, q[i, 0].reshape(-1, 2) + rng.normal(0, 0.3, (80, 2)), np.arange(80))
              for i in range(12)]
    assert all(np.all(d.points[:, 0] < SIZE[0] / 2) and np.all(d.points[:, 1] < SIZE[1] / 2) for d in corner)
    cal = calibrate_mrcal(corner, BOARD, outlier_rejection=False)
    assert any("poor coverage" in w for w in build_report(cal).warnings)
