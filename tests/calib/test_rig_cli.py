"""`calibrate laser` and `calibrate turntable` on simulated captures (truth known), and bad input."""

from __future__ import annotations

import json
import math
import shutil

import cv2
import numpy as np
import pytest

from acquire.capture import CaptureWriter, read_capture
from calib.camera_model import pinhole_model
from calib.cli import main as calibrate_main
from calib.rig import read_rig


@pytest.fixture(scope="session")
def sim_captures(tmp_path_factory):
    from acquire.sim import simulate_capture

    root = tmp_path_factory.mktemp("rigsim")
    simulate_capture("laser-calibration", root / "laser", preset="small", seed=1)
    simulate_capture("turntable-calibration", root / "tt", preset="small", seed=1)
    return root


def run(args, capsys):
    rc = calibrate_main(args)
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_laser_and_turntable_against_truth(sim_captures, tmp_path, capsys):
    cam = sim_captures / "laser" / "truth" / "camera.cameramodel"
    rig_path = tmp_path / "rig.json"
    rc, out, err = run(["laser", str(sim_captures / "laser"), "--camera", str(cam), "-o", str(rig_path)], capsys)
    assert rc == 0, err
    rig = read_rig(rig_path)
    assert rig.turntable is None  # not yet calibrated
    rc, out, err = run(["turntable", str(sim_captures / "tt"), "--camera", str(cam), "--rig", str(rig_path)], capsys)
    assert rc == 0, err
    rig = read_rig(rig_path)
    truth = read_rig(sim_captures / "laser" / "truth" / "rig.json")
    unc = rig.uncertainty

    # turntable: axis within 0.05°, point on the axis within 0.1 mm (perpendicular) and on the table
    tt, tt_true = rig.turntable, truth.turntable
    axis_err = math.degrees(math.acos(min(1.0, tt.axis @ tt_true.axis)))
    d = tt.point - tt_true.point
    assert axis_err < 0.05 and axis_err < 3 * unc["turntable"]["axis_sigma_deg"]
    for k in ("axis_cov", "point_cov"):  # given the camera (what reconstruct uses) and with its share
        assert np.trace(np.array(unc["turntable"][k])) <= np.trace(np.array(unc["turntable"][f"{k}_with_camera"]))
    assert np.linalg.norm(d - (d @ tt_true.axis) * tt_true.axis) < 0.1
    assert abs(d @ tt_true.axis) < 0.2  # the table surface, from the board's base height
    assert tt.direction == tt_true.direction

    # laser: normal within 0.05°, and the plane within 0.05 mm where the object stands
    las, las_true = rig.laser(0), truth.laser(0)
    p = las.plane
    q = las_true.plane if las_true.plane[:3] @ p[:3] > 0 else -las_true.plane
    normal_err = math.degrees(math.acos(min(1.0, abs(p[:3] @ q[:3]))))
    assert normal_err < 0.05
    c = tt_true.point
    assert abs((p[:3] @ c - p[3]) - (q[:3] @ c - q[3])) < 0.05
    assert las.axis is not None  # the default scene's laser is on a stepper
    # the axis within the laser plane; the scene tilts the true axis 0.18° out of the plane, which
    # changes the planes of a ±7.4° sweep only to second order (0.002°): unobservable, and the solve
    # holds the axis in the plane
    n = las.plane[:3]
    ta = las_true.axis.direction - (las_true.axis.direction @ n) * n
    ta /= np.linalg.norm(ta)
    axis_dir_err = math.degrees(math.acos(min(1.0, abs(las.axis.direction @ ta))))
    assert axis_dir_err < 0.1 and axis_dir_err < 3 * unc["lasers"]["0"]["axis_sigma_deg"]
    for s in (-66, 66):
        ps, qs = las.plane_at_step(s), las_true.plane_at_step(s)
        assert math.degrees(math.acos(min(1.0, abs(ps[:3] @ qs[:3])))) < 0.06
    lu = unc["lasers"]["0"]
    assert np.array(lu["plane_cov"]).shape == (4, 4) and 0 < lu["stripe_sigma_px"] < 0.2
    report = json.loads((tmp_path / "laser-report.json").read_text())
    assert report["lasers"]["0"]["plane_rms_mm"] < 0.05
    assert (tmp_path / "turntable-report.json").is_file() and (tmp_path / "laser-report.png").is_file()


def one_line_error(rc, err):
    assert rc == 2 and "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return lines[0]


def test_wrong_capture_kind(sim_captures, tmp_path, capsys):
    cam = sim_captures / "laser" / "truth" / "camera.cameramodel"
    rc, _, err = run(["turntable", str(sim_captures / "laser"), "--camera", str(cam), "--rig", str(tmp_path / "r.json")], capsys)
    assert "is a laser-calibration capture" in one_line_error(rc, err)
    rc, _, err = run(["laser", str(sim_captures / "tt"), "--camera", str(cam), "-o", str(tmp_path / "r.json")], capsys)
    assert "needs a laser-calibration capture" in one_line_error(rc, err)
    assert not (tmp_path / "r.json").exists()


def test_camera_of_another_size(sim_captures, tmp_path, capsys):
    other = tmp_path / "big.cameramodel"
    pinhole_model(1400, 1400, 640, 480, (1280, 960)).write(str(other))
    rc, _, err = run(["laser", str(sim_captures / "laser"), "--camera", str(other), "-o", str(tmp_path / "r.json")], capsys)
    assert "images of 640x480 px but the camera model is for 1280x960 px" in one_line_error(rc, err)


def _partial_copy(src, dst, keep):
    """A copy of capture ``src`` holding only the frames ``keep(frame)`` accepts (images may be replaced)."""
    cap = read_capture(src)
    w = CaptureWriter.create(dst, cap.kind, cap.image_size, cap.turntable_steps_per_revolution,
                             lasers=cap.lasers, board=cap.board, device=cap.device)
    for f in cap.frames:
        img = keep(f, cap.image(f))
        if img is not None:
            w.add_frame(img, f.role, f.turntable_step, f.laser, f.laser_step, f.laser_on)
    shutil.copytree(src / "truth", dst / "truth")
    return dst


def test_no_board_and_too_few_poses(sim_captures, tmp_path, capsys):
    cam = sim_captures / "tt" / "truth" / "camera.cameramodel"
    blank = _partial_copy(sim_captures / "tt", tmp_path / "blank", lambda f, im: np.full_like(im, 40))
    rc, _, err = run(["turntable", str(blank), "--camera", str(cam), "--rig", str(tmp_path / "r.json")], capsys)
    assert "only 0 usable board poses" in one_line_error(rc, err)
    steps = sorted({f.turntable_step for f in read_capture(sim_captures / "tt").frames})
    two = _partial_copy(sim_captures / "tt", tmp_path / "two", lambda f, im: im if f.turntable_step in steps[15:17] else None)
    rc, _, err = run(["turntable", str(two), "--camera", str(cam), "--rig", str(tmp_path / "r.json")], capsys)
    assert "only 2 usable board poses; at least 3 are needed" in one_line_error(rc, err)


def test_laser_absent(sim_captures, tmp_path, capsys):
    cam = sim_captures / "laser" / "truth" / "camera.cameramodel"
    src = sim_captures / "laser"
    cap = read_capture(src)
    backgrounds = {(f.turntable_step, f.laser_step): cap.image(f) for f in cap.frames if f.role == "background"}
    dark = _partial_copy(src, tmp_path / "dark",
                         lambda f, im: backgrounds[(f.turntable_step, f.laser_step)] if f.role == "laser" else im)
    rc, _, err = run(["laser", str(dark), "--camera", str(cam), "-o", str(tmp_path / "r.json")], capsys)
    assert "no laser stripe found on the board" in one_line_error(rc, err)


def test_all_poses_parallel(sim_captures, tmp_path, capsys):
    """Every board frame at the same table angle: the turntable axis cannot be found."""
    cam = sim_captures / "tt" / "truth" / "camera.cameramodel"
    cap = read_capture(sim_captures / "tt")
    first = next(f for f in cap.frames if f.turntable_step == 0)
    img0 = cap.image(first)
    same = _partial_copy(sim_captures / "tt", tmp_path / "same", lambda f, im: img0 if abs(f.turntable_step) < 400 else None)
    rc, _, err = run(["turntable", str(same), "--camera", str(cam), "--rig", str(tmp_path / "r.json")], capsys)
    assert "span less than 3 degrees" in one_line_error(rc, err)
