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
