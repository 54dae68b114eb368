"""Turntable axis against synthetic truth: values, reported uncertainty, bad input."""

from __future__ import annotations

import math

import mrcal
import numpy as np
import pytest

from calib.errors import FabScanError
from calib.turntable import BoardObservation, calibrate_turntable

from synthetic_rig import BOARD, board_on_table, board_points_cam, camera, turntable


def observe(seed, steps, noise=0.3, steps_per_rev_true=3200, base_mm=10.0):
    model, tt = camera(), turntable()
    tt.steps_per_revolution = steps_per_rev_true
    rt_tb = board_on_table(base_mm)
    rng = np.random.default_rng(seed)
    obs = []
    for s in steps:
        q = mrcal.project(board_points_cam(tt, rt_tb, int(s)), *model.intrinsics())
        obs.append(BoardObservation(int(s), q + rng.normal(0, noise, q.shape), np.arange(BOARD.n_points)))
    return model, tt, obs


def angle_deg(a, b):
    return math.degrees(math.acos(np.clip(abs(a @ b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


def perp_dist(p, q, axis):
    d = p - q
    return np.linalg.norm(d - (d @ axis) * axis)


STEPS = np.arange(-666, 667, 74)  # -75..75 degrees, 19 poses (a board edge-on is not detected)


def test_axis_recovered_within_targets_and_3_sigma():
    model, tt, obs = observe(1, STEPS)
    cal = calibrate_turntable(model, BOARD.object_points(), obs, 3200, base_mm=10.0)
    err_deg = angle_deg(cal.turntable.axis, tt.axis)
    err_pt = perp_dist(cal.turntable.point, tt.point, tt.axis)
    assert cal.turntable.axis @ tt.axis > 0 and cal.turntable.direction == 1
    assert err_deg < 0.05 and err_pt < 0.1
    assert err_deg < 3 * cal.axis_sigma_deg and err_pt < 3 * cal.point_sigma_mm
    # the table surface point, along the axis too
    assert np.linalg.norm(cal.turntable.point - tt.point) < 0.2
    assert abs(cal.step_scale - 1) < 1e-3 and not cal.warnings
    assert abs(cal.pixel_sigma - 0.3) < 0.03


def test_reported_spread_matches_observed_over_seeds():
    """Over 24 seeds the axis and point errors scatter as the covariance predicts (within 25%)."""
    errs_axis, errs_pt, pred_axis, pred_pt = [], [], [], []
    for seed in range(24):
        model, tt, obs = observe(100 + seed, STEPS)
        cal = calibrate_turntable(model, BOARD.object_points(), obs, 3200, base_mm=10.0, fit_step_scale=False)
        e1 = np.cross(tt.axis, [1.0, 0, 0]); e1 /= np.linalg.norm(e1); e2 = np.cross(tt.axis, e1)
        da = cal.turntable.axis - tt.axis
        errs_axis.append([da @ e1, da @ e2])
        pred_axis.append([e1 @ cal.covariance["axis"] @ e1, e2 @ cal.covariance["axis"] @ e2])
        dp = cal.turntable.point - tt.point
        errs_pt.append([dp @ e1, dp @ e2])
        pred_pt.append([e1 @ cal.covariance["point"] @ e1, e2 @ cal.covariance["point"] @ e2])
    for errs, pred in ((errs_axis, pred_axis), (errs_pt, pred_pt)):
        observed = np.sqrt(np.mean(np.square(errs), axis=0))
        predicted = np.sqrt(np.mean(pred, axis=0))
        ratio = observed / predicted
        assert np.all((ratio > 0.75) & (ratio < 1.25)), ratio


def test_wrong_microstepping_is_detected():
    # the table really has 1600 steps per revolution (1/8 microstepping), the rig says 3200
    model, tt, obs = observe(2, STEPS // 2, steps_per_rev_true=1600)
    cal = calibrate_turntable(model, BOARD.object_points(), obs, 3200, base_mm=10.0)
    assert abs(cal.step_scale - 2.0) < 0.01
    assert any("1600 steps per revolution" in w for w in cal.warnings)


def test_reverse_direction_is_found():
    model, tt, obs = observe(3, STEPS)
    for o in obs:
        o.turntable_step = -o.turntable_step
    cal = calibrate_turntable(model, BOARD.object_points(), obs, 3200, base_mm=10.0)
    assert cal.turntable.direction == -1
    assert angle_deg(cal.turntable.axis, tt.axis) < 0.05


def test_too_few_poses_and_no_rotation():
    model, tt, obs = observe(4, STEPS)
    with pytest.raises(FabScanError, match="only 2 usable board poses"):
        calibrate_turntable(model, BOARD.object_points(), obs[:2], 3200)
    model, tt, obs = observe(4, [0, 0, 0, 0])
    with pytest.raises(FabScanError, match="span less than 3 degrees"):
        calibrate_turntable(model, BOARD.object_points(), obs, 3200)


def test_small_span_warns():
    model, tt, obs = observe(5, np.arange(0, 400, 40))
    cal = calibrate_turntable(model, BOARD.object_points(), obs, 3200, base_mm=10.0)
    assert any("span only" in w for w in cal.warnings)


def _spread_ratio(point_offset_px: float, white_px: float, seeds: int = 24) -> tuple[np.ndarray, list[str]]:
    """Observed RMS error / predicted sigma (axis, point; both directions across the axis) over seeds,
    with a detection error that belongs to each board point (the same in every view of a seed) on top
    of white noise."""
    errs, preds, kinds = [], [], []
    for seed in range(seeds):
        model, tt = camera(), turntable()
        rt_tb = board_on_table(10.0)
        rng = np.random.default_rng(500 + seed)
        offset = rng.normal(0.0, point_offset_px, (BOARD.n_points, 2))
        obs = []
        for s in STEPS:
            q = mrcal.project(board_points_cam(tt, rt_tb, int(s)), *model.intrinsics())
            obs.append(BoardObservation(int(s), q + offset + rng.normal(0, white_px, q.shape), np.arange(BOARD.n_points)))
        cal = calibrate_turntable(model, BOARD.object_points(), obs, 3200, base_mm=10.0, fit_step_scale=False)
        kinds.append(cal.covariance_kind)
        e1 = np.cross(tt.axis, [1.0, 0, 0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(tt.axis, e1)
        da, dp = cal.turntable.axis - tt.axis, cal.turntable.point - tt.point
        errs.append([da @ e1, da @ e2, dp @ e1, dp @ e2])
        ca, cp = cal.covariance["axis"], cal.covariance["point"]
        preds.append([e1 @ ca @ e1, e2 @ ca @ e2, e1 @ cp @ e1, e2 @ cp @ e2])
    return np.sqrt(np.mean(np.square(errs), axis=0) / np.mean(preds, axis=0)), kinds


def test_errors_that_repeat_per_board_point_are_in_the_sigma(monkeypatch):
    # A board point's error repeats over the views (its print, its place under the light): the
    # covariance clustered by board point follows it; the white-noise one is 2x too small.
    ratio, kinds = _spread_ratio(0.2, 0.1)
    assert set(kinds) == {"clustered by board point"}
    assert np.all((ratio > 0.7) & (ratio < 1.35)), ratio
    import calib.turntable as turntable_module

    monkeypatch.setattr(turntable_module, "MIN_CLUSTERS", 10**6)  # too few points: the white one
    white, kinds = _spread_ratio(0.2, 0.1)
    assert set(kinds) == {"white"} and np.max(white) > 1.8, white


def test_clustered_covariance_is_the_white_one_on_independent_errors():
    from calib.turntable import clustered_covariance

    rng = np.random.default_rng(9)
    J = rng.normal(size=(4000, 3))
    cov = np.zeros((3, 3))
    for _ in range(20):
        r = rng.normal(0.0, 0.5, 4000)
        cov += clustered_covariance(J, r, np.arange(4000) // 20, 3) / 20  # 200 clusters of 20
    white = np.linalg.inv(J.T @ J) * 0.25
    assert np.allclose(np.diag(cov), np.diag(white), rtol=0.1), (np.diag(cov), np.diag(white))
