"""Turntable solves over any span, and marker targets, against synthetic truth (projected points, no images)."""

from __future__ import annotations

import math
import re

import mrcal
import numpy as np
import pytest

from calib.errors import FabScanError
from calib.turntable import (BoardObservation, calibrate_turntable, calibrate_turntable_markers, marker_square,
                             turn_rate)

from synthetic_rig import BOARD, board_on_table, board_points_cam, camera, turntable

MARKER_MM = 25.0


def angle_deg(a, b):
    return math.degrees(math.acos(np.clip(abs(a @ b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


def across(d, axis):
    return d - (d @ axis) * axis


def board_views(seed, steps, noise=0.3, direction=1, spr_true=3200):
    model, tt = camera(), turntable()
    tt.direction, tt.steps_per_revolution = direction, spr_true
    rt_tb = board_on_table(10.0)
    rng = np.random.default_rng(seed)
    obs = []
    for s in steps:
        q = mrcal.project(board_points_cam(tt, rt_tb, int(s)), *model.intrinsics())
        obs.append(BoardObservation(int(s), q + rng.normal(0, noise, q.shape), np.arange(BOARD.n_points)))
    return model, tt, obs


def marker_layout(n=4, radius=62.0, height=0.0):
    """Corners (n,4,3) of ``n`` flat markers on the table (turntable frame at step 0), each turned
    its own way, ``height`` above the table surface."""
    out = []
    for i in range(n):
        ang = 2 * math.pi * i / n + 0.3
        yaw = 0.7 * i + 0.2
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ np.diag([1.0, -1.0, -1.0])  # face up: z into the table
        centre = np.array([radius * math.cos(ang), radius * math.sin(ang) + 8.0 * (i % 2), height])
        out.append(marker_square(MARKER_MM) @ R.T + centre)
    return np.array(out)


def marker_views(seed, steps, noise=0.15, direction=1, layout=None, tilt_deg=-30.0, spr_true=3200):
    """Views of flat markers on a table seen from 30-40 degrees above it."""
    model, tt = camera(), turntable(tilt_deg)
    tt.direction, tt.steps_per_revolution = direction, spr_true
    layout = marker_layout() if layout is None else layout
    rng = np.random.default_rng(seed)
    obs = []
    for s in steps:
        X = tt.object_to_camera(layout.reshape(-1, 3), int(s))
        q = mrcal.project(X, *model.intrinsics())
        obs.append(BoardObservation(int(s), q + rng.normal(0, noise, q.shape), np.arange(4 * len(layout))))
    return model, tt, obs, layout


FULL = np.arange(0, 3200, 3200 // 36)  # a full turn, every 10 degrees


def test_turn_rate_sign_holds_over_any_span():
    rng = np.random.default_rng(0)
    for span_deg in (40, 180, 360, 720):
        theta = np.radians(np.linspace(0, span_deg, 30))
        for rate in (1.0, -1.0, 2.0, -0.5):
            phi = (rate * theta + rng.normal(0, 0.002, theta.shape) + math.pi) % (2 * math.pi) - math.pi
            r = turn_rate(theta, phi, fit_scale=True)
            assert abs(r.rate - rate) < 5e-3 and not r.ambiguous, (span_deg, rate, r)
    # views half a turn apart look the same turned either way
    theta = np.radians([0.0, 180.0, 360.0, 540.0])
    r = turn_rate(theta, (theta + math.pi) % (2 * math.pi) - math.pi, fit_scale=False)
    assert r.ambiguous


@pytest.mark.parametrize("degrees,direction", [(360, 1), (720, 1), (360, -1)])
def test_board_over_a_full_turn_keeps_its_sign(degrees, direction):
    # fails on the old start (rotation vectors of R_k R_ref^T flip beyond 180 degrees): direction -1, 19 px
    steps = np.arange(0, int(degrees / 360 * 3200), 3200 // 36)
    model, tt, obs = board_views(11, steps, direction=direction)
    cal = calibrate_turntable(model, BOARD.object_points(), obs, 3200, base_mm=10.0)
    assert cal.turntable.direction == direction
    assert angle_deg(cal.turntable.axis, tt.axis) < 0.02 and cal.turntable.axis @ tt.axis > 0
    assert np.linalg.norm(across(cal.turntable.point - tt.point, tt.axis)) < 0.05
    assert cal.rms_px < 0.5 and 0.8 < cal.fit_ratio < 1.2, (cal.rms_px, cal.fit_ratio)
    assert abs(cal.step_scale - 1) < 1e-3


def test_full_turn_with_a_wrong_microstepping_is_found():
    # the table has 1600 steps per revolution, the rig says 3200: two turns by the configured count
    model, tt, obs = board_views(12, np.arange(0, 1600, 1600 // 36), spr_true=1600)
    cal = calibrate_turntable(model, BOARD.object_points(), obs, 3200, base_mm=10.0)
    assert abs(cal.step_scale - 2.0) < 1e-3 and cal.turntable.direction == 1
    assert any("1600 steps per revolution" in w for w in cal.warnings)


def test_a_model_that_does_not_fit_fails():
    # the same wrong microstepping without the step-scale fit: nothing fits, and it says so
    model, tt, obs = board_views(12, np.arange(0, 1600, 1600 // 36), spr_true=1600)
    with pytest.raises(FabScanError, match="does not fit"):
        calibrate_turntable(model, BOARD.object_points(), obs, 3200, base_mm=10.0, fit_step_scale=False)


def test_a_roughly_fitting_model_warns():
    # the board slips by up to 1 mm on the table: the model fits, but far worse than the detection noise
    model, tt, obs = board_views(13, FULL[:18], noise=0.1)
    rng = np.random.default_rng(3)
    for o in obs:
        o.pixels = o.pixels + rng.normal(0, 0.3, 2)  # one shift per view, as a slip would give
    cal = calibrate_turntable(model, BOARD.object_points(), obs, 3200, base_mm=10.0)
    assert cal.fit_ratio > 1.5 and any("times that of free per-view poses" in w for w in cal.warnings)


def test_views_half_a_turn_apart_are_ambiguous():
    model, tt, obs, _ = marker_views(14, [0, 1600, 3200, 4800, 6400])
    with pytest.raises(FabScanError, match="rotation sign is ambiguous"):
        calibrate_turntable_markers(model, obs, MARKER_MM, 3200, fit_step_scale=False)


@pytest.mark.parametrize("degrees,direction", [(360, 1), (720, -1)])
def test_fitted_marker_layout(degrees, direction):
    steps = np.arange(0, int(degrees / 360 * 3200), 3200 // 36)
    model, tt, obs, layout = marker_views(20, steps, direction=direction)
    cal = calibrate_turntable_markers(model, obs, MARKER_MM, 3200)
    assert cal.turntable.direction == direction and cal.turntable.axis @ tt.axis > 0
    err_axis = angle_deg(cal.turntable.axis, tt.axis)
    err_point = np.linalg.norm(across(cal.turntable.point - tt.point, tt.axis))
    assert err_axis < 0.05 and err_axis < 4 * cal.axis_sigma_deg
    assert err_point < 0.1 and err_point < 4 * cal.point_sigma_mm
    # the table surface from the markers, with no base offset: along the axis too
    dz = (cal.turntable.point - tt.point) @ tt.axis
    assert cal.table_source == "markers" and abs(dz) < 0.05, dz
    assert abs(dz) < 4 * cal.table_sigma_mm, (dz, cal.table_sigma_mm)
    assert cal.table_tilt_deg < 0.2 and cal.table_plane_rms_mm < 0.05
    for i in range(len(layout)):
        assert np.max(np.abs(cal.marker_corners[i] - layout[i])) < 0.2
    assert 0.7 < cal.fit_ratio < 1.3 and not cal.warnings, (cal.fit_ratio, cal.warnings)


def test_known_marker_layout_and_markers_above_the_table():
    layout = marker_layout(height=3.0)  # on a 3 mm plate
    model, tt, obs, _ = marker_views(21, FULL, layout=layout)
    obj = layout.reshape(-1, 3) + np.array([5.0, -2.0, 10.0])  # the layout's own frame: any rigid offset
    cal = calibrate_turntable(model, obj, obs, 3200, base_mm=3.0, markers=True)
    assert cal.turntable.direction == 1
    assert angle_deg(cal.turntable.axis, tt.axis) < 0.05
    assert abs((cal.turntable.point - tt.point) @ tt.axis) < 0.05
    assert cal.table_source == "markers" and not cal.warnings
    assert np.max(np.abs(cal.marker_corners[2] - layout[2])) < 0.2  # 3 mm above the table surface


def test_fitted_marker_sigma_matches_the_scatter_over_seeds():
    """Over 16 seeds the axis, the point across it and the table height scatter as predicted (chi^2)."""
    chi_axis, chi_point, z_ratio = [], [], []
    for seed in range(16):
        model, tt, obs, _ = marker_views(300 + seed, FULL)
        cal = calibrate_turntable_markers(model, obs, MARKER_MM, 3200, fit_step_scale=False)
        da = cal.turntable.axis - tt.axis
        dp = across(cal.turntable.point - tt.point, tt.axis)
        chi_axis.append(da @ np.linalg.pinv(cal.covariance["axis"], 1e-9) @ da)
        chi_point.append(dp @ np.linalg.pinv(cal.covariance["point"], 1e-9) @ dp)
        z_ratio.append(((cal.turntable.point - tt.point) @ tt.axis) / cal.table_sigma_mm)
    # 2 dof each: mean 2 if honest (a 16-seed mean scatters by about +-0.5)
    assert 1.0 < np.mean(chi_axis) < 3.2 and 1.0 < np.mean(chi_point) < 3.2, (np.mean(chi_axis), np.mean(chi_point))
    assert 0.6 < np.sqrt(np.mean(np.square(z_ratio))) < 1.5, z_ratio


def test_too_few_markers_or_views():
    model, tt, obs, _ = marker_views(22, FULL[:8])
    with pytest.raises(FabScanError, match="no marker was seen in 3 or more views .seen: id 0 in 2, id 1 in 2"):
        calibrate_turntable_markers(model, obs[:2], MARKER_MM, 3200)
    # marker 3 only in the first two views: left out, said so
    for o in obs[2:]:
        o.pixels, o.ids = o.pixels[:12], o.ids[:12]
    cal = calibrate_turntable_markers(model, obs, MARKER_MM, 3200)
    assert sorted(cal.marker_corners) == [0, 1, 2] and any("markers 3 were seen in fewer" in w for w in cal.warnings)
    for o in obs:
        o.pixels, o.ids = o.pixels[:0], o.ids[:0]
    with pytest.raises(FabScanError, match="no marker was seen in 3 or more views"):
        calibrate_turntable_markers(model, obs, MARKER_MM, 3200)


def test_marker_target_strings_and_capture_entries_round_trip():
    from calib.boards import board_from_dict, parse_board
    from calib.markers import flat_marker_corners, make_markers

    for text in ("markers:DICT_4X4_50:20mm", "markers:DICT_APRILTAG_36h11:30mm:0-3,7", "markers:DICT_5X5_100:12.5"):
        b = parse_board(text)
        assert b.is_markers and board_from_dict(b.to_dict()) == b
    b = parse_board("markers:DICT_APRILTAG_36h11:30mm:0-3,7")
    assert b.ids == (0, 1, 2, 3, 7) and b.marker_mm == 30.0 and b.to_dict()["ids"] == [0, 1, 2, 3, 7]
    layout = {i: flat_marker_corners(np.array([60.0 * math.cos(i), 60.0 * math.sin(i)]), 20.0 * i, 25.0)
              for i in range(3)}
    b = make_markers("DICT_4X4_50", 25.0, None, layout)
    again = board_from_dict(b.to_dict())
    assert again == b and np.allclose(again.object_points()[8:12], layout[2])
    assert np.allclose(np.linalg.norm(np.diff(layout[1], axis=0), axis=1), 25.0)
    for bad, message in (("markers:DICT_NOPE:20mm", "unknown marker dictionary"),
                         ("markers:DICT_4X4_50:0mm", "must be positive"),
                         ("markers:DICT_4X4_50:20mm:49-51", "marker ids [50, 51] are not in DICT_4X4_50"),
                         ("markers:4x4:20mm", "expected markers:DICT:SIZEmm")):
        with pytest.raises(FabScanError, match=re.escape(message)):
            parse_board(bad)
    with pytest.raises(FabScanError, match="marker board entry"):
        board_from_dict({"type": "markers", "marker_mm": 20.0})


@pytest.mark.parametrize("dictionary", ["DICT_4X4_50", "DICT_APRILTAG_36h11"])
def test_markers_are_detected_by_detect_board(dictionary):
    import cv2

    from calib.boards import parse_board
    from calib.detect import detect_board
    from calib.markers import marker_dictionary

    board = parse_board(f"markers:{dictionary}:20mm:0-1")
    d = marker_dictionary(dictionary)
    img = np.full((200, 400), 230, np.uint8)
    for k, mid in enumerate((1, 5)):  # 5 is not in the target
        img[40:140, 40 + 180 * k: 140 + 180 * k] = cv2.aruco.generateImageMarker(d, mid, 100)
    det = detect_board(img, board)
    assert det.found and list(det.ids) == [4, 5, 6, 7]
    # the black square's corners, pixel centres: the marker spans pixels 40..139
    assert np.allclose(det.points, [[39.5, 39.5], [139.5, 39.5], [139.5, 139.5], [39.5, 139.5]], atol=0.1), det.points
    assert not detect_board(np.full((200, 400), 230, np.uint8), board).found
