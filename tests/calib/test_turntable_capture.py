"""`calibrate turntable` on a rendered marker turntable (truth known), and its bad input."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from acquire.capture import CaptureWriter, read_capture
from calib.cli import main as calibrate_main
from calib.rig import read_rig

SCENE = Path(__file__).resolve().parents[2] / "datasets" / "scenes" / "cone-markers.toml"


@pytest.fixture(scope="module")
def marker_capture(tmp_path_factory):
    from acquire.sim import simulate_capture

    root = tmp_path_factory.mktemp("markers")
    # a full turn, every 20 degrees, 640x480
    simulate_capture("turntable-calibration", root / "tt", scene=SCENE, preset="small", seed=3, marker_positions=18)
    return root / "tt"


def run(args, capsys):
    rc = calibrate_main(args)
    out = capsys.readouterr()
    return rc, out.out, out.err


def one_line_error(rc, err):
    assert rc == 2 and err.count("\n") == 1 and err.startswith("calibrate turntable: error: "), err
    return err


def errors(cap, rig_path):
    truth, est = read_rig(cap / "truth" / "rig.json").turntable, read_rig(rig_path)
    u, tt = est.uncertainty["turntable"], est.turntable
    d = tt.point - truth.point
    return (math.degrees(math.acos(min(1.0, tt.axis @ truth.axis))), u["axis_sigma_deg"],
            float(np.linalg.norm(d - (d @ truth.axis) * truth.axis)), u["point_sigma_mm"],
            float(d @ truth.axis), u["table_height_sigma_mm"], tt.direction == truth.direction)


def test_marker_turntable_against_truth(marker_capture, tmp_path, capsys):
    cap = read_capture(marker_capture)
    assert cap.board["type"] == "markers" and "base_mm" not in cap.board and len(cap.frames) == 18
    steps = [f.turntable_step for f in cap.frames]
    assert steps[0] == 0 and max(steps) - min(steps) == 3200 * 17 // 18  # a full turn
    cam = marker_capture / "truth" / "camera.cameramodel"
    rig = tmp_path / "rig.json"
    rc, out, err = run(["turntable", str(marker_capture), "--camera", str(cam), "--rig", str(rig)], capsys)
    assert rc == 0, err
    assert "table surface: the markers' plane at the axis" in out and "warning" not in out, out
    ang, s_ang, across, s_across, along, s_along, same_sign = errors(marker_capture, rig)
    assert same_sign
    assert ang < 0.01 and ang < 4 * s_ang, (ang, s_ang)
    assert across < 0.05 and across < 4 * s_across, (across, s_across)
    # the table surface straight from the markers, no base offset given: within 0.1 mm (and 4 sigma)
    assert abs(along) < 0.1 and abs(along) < 4 * s_along, (along, s_along)
    report = json.loads((tmp_path / "turntable-report.json").read_text())
    assert report["table"]["source"] == "markers" and report["target"]["type"] == "markers"
    assert 0.7 < report["fit_ratio"] < 1.4
    # the fitted layout is written, in the turntable frame, and agrees with the truth's
    fitted = json.loads((tmp_path / "turntable-markers.json").read_text())
    truth = json.loads((marker_capture / "truth" / "markers.json").read_text())
    assert fitted["format"] == "fabscan.marker-layout/1"
    for a, b in zip(fitted["markers"], truth["markers"]):
        assert a["id"] == b["id"] and np.max(np.abs(np.subtract(a["corners_mm"], b["corners_mm"]))) < 0.1

    # a known layout (the truth's) solves too, and agrees
    rig2 = tmp_path / "rig-layout.json"
    rc, out, err = run(["turntable", str(marker_capture), "--camera", str(cam), "--rig", str(rig2),
                        "--marker-layout", str(marker_capture / "truth" / "markers.json")], capsys)
    assert rc == 0, err
    ang, s_ang, across, s_across, along, s_along, same_sign = errors(marker_capture, rig2)
    assert same_sign and ang < 0.01 and across < 0.05 and abs(along) < 0.1, (ang, across, along)


def _copy(src, dst, keep):
    cap = read_capture(src)
    w = CaptureWriter.create(dst, cap.kind, cap.image_size, cap.turntable_steps_per_revolution,
                             lasers=cap.lasers, board=cap.board, device=cap.device)
    for f in cap.frames:
        img = keep(f, cap.image(f))
        if img is not None:
            w.add_frame(img, f.role, f.turntable_step, f.laser, f.laser_step, f.laser_on)
    shutil.copytree(src / "truth", dst / "truth")
    return dst


def test_markers_not_found_or_too_few_views(marker_capture, tmp_path, capsys):
    cam = marker_capture / "truth" / "camera.cameramodel"
    rig = tmp_path / "rig.json"
    blank = _copy(marker_capture, tmp_path / "blank", lambda f, im: np.full_like(im, 40))
    rc, _, err = run(["turntable", str(blank), "--camera", str(cam), "--rig", str(rig)], capsys)
    message = "no DICT_4X4_50 markers (30 mm) found in any of its 18 board frames; nothing written"
    assert message in one_line_error(rc, err)
    two = _copy(marker_capture, tmp_path / "two", lambda f, im: im if f.turntable_step < 300 else None)
    rc, _, err = run(["turntable", str(two), "--camera", str(cam), "--rig", str(rig)], capsys)
    assert "no marker was seen in 3 or more views" in one_line_error(rc, err)
    assert not rig.exists() and not (tmp_path / "turntable-report.json").exists()


def test_bad_marker_layouts(marker_capture, tmp_path, capsys):
    cam = marker_capture / "truth" / "camera.cameramodel"
    rig = tmp_path / "rig.json"
    truth = json.loads((marker_capture / "truth" / "markers.json").read_text())
    cases = {
        "missing.json": (None, "no such file"),
        "notjson.json": ("{", "not a valid marker layout file"),
        "other.json": (json.dumps({"format": "fabscan.rig/1"}),
                       "is a 'fabscan.rig/1' file, expected fabscan.marker-layout/1"),
        "size.json": (json.dumps({**truth, "marker_mm": 25.0}), "its markers are 25.0 mm, the target's 30 mm"),
        "entry.json": (json.dumps({"format": "fabscan.marker-layout/1", "markers": [{"id": 1}]}),
                       "markers[0] = {'id': 1}: needs 'id'"),
        "twice.json": (json.dumps({"format": "fabscan.marker-layout/1", "markers": [
            {"id": 1, "centre_mm": [0, 0]}, {"id": 1, "centre_mm": [50, 0]}]}), "marker id 1 is listed twice"),
        "small.toml": ('format = "fabscan.marker-layout/1"\n[[markers]]\nid = 0\ncorners_mm = '
                       '[[0, 0, 0], [20, 0, 0], [20, 20, 0], [0, 20, 0]]\n',
                       "marker 0 of the layout is 20.00 mm across"),
        "unknown.json": (json.dumps({"format": "fabscan.marker-layout/1", "markers": [{"id": 7, "centre_mm": [0, 0]}]}),
                         "the marker layout names ids [7] that are not in the target"),
    }
    for name, (text, message) in cases.items():
        path = tmp_path / name
        if text is not None:
            path.write_text(text)
        rc, _, err = run(["turntable", str(marker_capture), "--camera", str(cam), "--rig", str(rig),
                          "--marker-layout", str(path)], capsys)
        assert message in one_line_error(rc, err), (name, err)
    assert not rig.exists()


def test_calibrate_rig_refuses_a_marker_capture(marker_capture, tmp_path, capsys):
    cap = read_capture(marker_capture)
    laser = tmp_path / "laser"
    CaptureWriter.create(laser, "laser-calibration", cap.image_size, 3200, lasers=[{"id": 0}],
                         board={"type": "chessboard", "inner_corners": [9, 6], "square_mm": 15.0}, device={})
    rig = tmp_path / "rig.json"
    rc = calibrate_main(["rig", "--laser-capture", str(laser), "--turntable-capture", str(marker_capture),
                         "--camera", str(marker_capture / "truth" / "camera.cameramodel"), "--rig", str(rig),
                         "--fix-intrinsics"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "`calibrate rig` refines a board's turntable capture only" in err, err


def test_marker_target_elsewhere_is_refused(marker_capture, tmp_path, capsys):
    from calib.boards import parse_board
    from calib.errors import FabScanError

    with pytest.raises(FabScanError, match="has no point grid: it serves `calibrate turntable` only"):
        parse_board("markers:DICT_4X4_50:20mm").object_points()
    rc = calibrate_main(["camera", str(marker_capture), "-o", str(tmp_path / "c.cameramodel")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "has no point grid: it serves `calibrate turntable` only" in err, err
    assert not (tmp_path / "c.cameramodel").exists()
