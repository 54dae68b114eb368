"""`calibrate rig`: the joint refinement on simulated captures (truth known), against the separate solves."""

from __future__ import annotations

import math
import shutil

import mrcal
import numpy as np
import pytest

from calib.camera_model import pinhole_model
from calib.cli import main as calibrate_main
from calib.rig import read_rig
from fabscan.pipeline import rig_errors


@pytest.fixture(scope="session")
def joint_sim(tmp_path_factory):
    """Simulated captures, the separate solves (camera, laser, turntable) and the joint refinement."""
    from acquire.sim import simulate_capture
    from calib.camera_files import calibrate_camera_files
    from calib.rig_files import calibrate_laser_capture, calibrate_turntable_capture

    root = tmp_path_factory.mktemp("jointsim")
    for kind, name in (("camera-calibration", "cam"), ("laser-calibration", "laser"), ("turntable-calibration", "tt")):
        simulate_capture(kind, root / name, preset="small", seed=1)
    sep = root / "sep"
    calibrate_camera_files([root / "cam"], None, sep / "camera.cameramodel", plots=False)
    calibrate_laser_capture(root / "laser", sep / "camera.cameramodel", sep / "rig.json")
    calibrate_turntable_capture(root / "tt", sep / "camera.cameramodel", sep / "rig.json")
    # the joint run through the command, keeping its detections in the camera stage's detection cache
    rc = calibrate_main(["rig", "--camera-capture", str(root / "cam"), "--laser-capture", str(root / "laser"),
                         "--turntable-capture", str(root / "tt"), "--camera", str(sep / "camera.cameramodel"),
                         "--rig", str(sep / "rig.json"), "-o", str(root / "joint" / "rig.json"),
                         "--detection-cache", str(sep / "camera.detections.json")])
    assert rc == 0
    return root


def projection_error_px(model: mrcal.cameramodel, truth: mrcal.cameramodel, distance_mm: float = 300.0) -> float:
    """RMS pixel offset over a grid on the image between a model and the truth (camera frame shared)."""
    w, h = truth.imagersize()
    q = np.array([[x, y] for x in np.linspace(0, w - 1, 17) for y in np.linspace(0, h - 1, 13)], float)
    v = mrcal.unproject(q, *truth.intrinsics(), normalize=True) * distance_mm
    return float(np.sqrt(np.mean(np.sum((mrcal.project(v, *model.intrinsics()) - q) ** 2, axis=1))))


def sigmas(rig, truth) -> dict[str, float]:
    """1-sigma of each rig_errors entry from the rig's uncertainty block."""
    u = rig.uncertainty
    out = {}
    c = truth.turntable.point
    for las in rig.lasers:
        lu = u["lasers"][str(las.id)]
        P = np.asarray(lu["plane_cov_with_camera"])  # how far the plane itself may be from the truth
        g = np.concatenate([c, [-1.0]])
        out[f"laser{las.id}_normal_deg"] = lu["normal_sigma_deg"]
        out[f"laser{las.id}_offset_mm"] = math.sqrt(g @ P @ g)
        if lu.get("axis_sigma_deg") is not None:
            out[f"laser{las.id}_axis_deg"] = lu["axis_sigma_deg"]
    out["turntable_axis_deg"] = u["turntable"]["axis_sigma_deg"]
    out["turntable_point_across_mm"] = u["turntable"]["point_sigma_mm"]
    return out


def test_joint_no_worse_than_separate_and_honest(joint_sim):
    truth = read_rig(joint_sim / "laser" / "truth" / "rig.json")
    true_cam = mrcal.cameramodel(str(joint_sim / "laser" / "truth" / "camera.cameramodel"))
    sep = read_rig(joint_sim / "sep" / "rig.json")
    joint = read_rig(joint_sim / "joint" / "rig.json")
    e_sep, e_joint = rig_errors(sep, truth), rig_errors(joint, truth)
    print("separate", e_sep, "\njoint", e_joint)
    for k, v in e_sep.items():
        assert e_joint[k] <= 1.05 * v + 1e-3, (k, e_joint[k], v)
    # the joint uncertainties contain the errors
    for k, s in sigmas(joint, truth).items():
        assert e_joint[k] < 3 * s, (k, e_joint[k], s)
    # the refined camera model, next to the rig, and the rig points at it
    cam = joint.load_camera()
    assert joint.camera.name == "camera-refined.cameramodel" and joint.camera.parent == (joint_sim / "joint").resolve()
    p_sep = projection_error_px(sep.load_camera(), true_cam)
    p_joint = projection_error_px(cam, true_cam)
    print("projection error px: separate", p_sep, "joint", p_joint)
    assert p_joint <= 1.05 * p_sep + 0.01
    cu = joint.uncertainty["camera"]
    err = cam.intrinsics()[1] - true_cam.intrinsics()[1]
    assert np.all(np.abs(err) < 3 * np.asarray(cu["intrinsics_sigma"]))
    # residual groups: noise near the simulator's, outliers few
    rig_prov = joint.provenance["rig"]
    assert set(rig_prov["sigma_px"]) == {"camera", "turntable", "laser_board", "stripes0"}
    assert all(0 < s < 0.2 for s in rig_prov["sigma_px"].values())
    assert all(rig_prov["rejected"][g] <= 0.02 * rig_prov["points"][g] for g in rig_prov["points"])
    lu = joint.uncertainty["lasers"]["0"]
    assert np.array(lu["plane_cov"]).shape == (4, 4) and 0 < lu["stripe_sigma_px"] < 0.2
    # given the camera, the plane is known better than with the camera's share
    assert np.trace(np.array(lu["plane_cov"])) < np.trace(np.array(lu["plane_cov_with_camera"]))
    tu = joint.uncertainty["turntable"]
    assert np.array(tu["axis_cov"]).shape == (3, 3)
    for k in ("axis_cov", "point_cov"):  # the turntable likewise, given the camera and with its share
        assert np.trace(np.array(tu[k])) < np.trace(np.array(tu[f"{k}_with_camera"]))
    assert joint.turntable.direction == truth.turntable.direction
    assert e_joint["turntable_point_along_mm"] < 0.2  # the table surface, from the board's base height
    import json

    rep = json.loads((joint_sim / "joint" / "rig-report.json").read_text())
    assert rep["format"] == "fabscan.rig-report/1" and set(rep["groups"]) == set(rig_prov["sigma_px"])
    assert rep["changes_from_seed"]["turntable_axis_deg"] < 0.1


def test_fix_intrinsics(joint_sim, tmp_path):
    from calib.rig_joint import refine_rig

    sep = joint_sim / "sep"
    res = refine_rig(None, joint_sim / "laser", joint_sim / "tt", sep / "camera.cameramodel", sep / "rig.json",
                     output=tmp_path / "rig.json", fix_intrinsics=True,
                     detection_cache=joint_sim / "sep" / "camera.detections.json")
    rig = read_rig(tmp_path / "rig.json")
    assert res.fixed_intrinsics and res.intrinsics_cov is None and "camera" not in rig.uncertainty
    assert rig.camera == (sep / "camera.cameramodel").resolve()
    assert not (tmp_path / "camera-refined.cameramodel").exists()
    truth = read_rig(joint_sim / "laser" / "truth" / "rig.json")
    e = rig_errors(rig, truth)
    for k, s in sigmas(rig, truth).items():  # the camera's own uncertainty is propagated
        assert e[k] < 3 * s, (k, e[k], s)


def run(args, capsys):
    rc = calibrate_main(args)
    out = capsys.readouterr()
    return rc, out.out, out.err


def one_line_error(rc, err):
    assert rc == 2 and "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return lines[0]


def test_wrong_capture_kinds(joint_sim, tmp_path, capsys):
    s = joint_sim
    cam = s / "sep" / "camera.cameramodel"
    common = ["--camera", str(cam), "--rig", str(s / "sep" / "rig.json"), "-o", str(tmp_path / "r.json")]
    rc, _, err = run(["rig", "--camera-capture", str(s / "tt"), "--laser-capture", str(s / "laser"),
                      "--turntable-capture", str(s / "tt")] + common, capsys)
    assert "is a turntable-calibration capture; `calibrate rig --camera-capture` needs a camera-calibration capture" \
        in one_line_error(rc, err)
    rc, _, err = run(["rig", "--camera-capture", str(s / "cam"), "--laser-capture", str(s / "tt"),
                      "--turntable-capture", str(s / "tt")] + common, capsys)
    assert "needs a laser-calibration capture" in one_line_error(rc, err)
    rc, _, err = run(["rig", "--camera-capture", str(s / "cam"), "--laser-capture", str(s / "laser"),
                      "--turntable-capture", str(s / "laser")] + common, capsys)
    assert "needs a turntable-calibration capture" in one_line_error(rc, err)
    rc, _, err = run(["rig", "--laser-capture", str(s / "laser"), "--turntable-capture", str(s / "tt")] + common, capsys)
    assert "needs the camera-calibration capture" in one_line_error(rc, err)
    assert not (tmp_path / "r.json").exists()


def test_camera_of_another_size(joint_sim, tmp_path, capsys):
    s = joint_sim
    other = tmp_path / "big.cameramodel"
    pinhole_model(1400, 1400, 640, 480, (1280, 960)).write(str(other))
    rc, _, err = run(["rig", "--camera-capture", str(s / "cam"), "--laser-capture", str(s / "laser"),
                      "--turntable-capture", str(s / "tt"), "--camera", str(other), "--rig", str(s / "sep" / "rig.json"),
                      "-o", str(tmp_path / "r.json")], capsys)
    assert "images of 640x480 px but the camera model is for 1280x960 px" in one_line_error(rc, err)


def test_rig_without_turntable(joint_sim, tmp_path, capsys):
    from calib.rig import write_rig

    s = joint_sim
    rig = read_rig(s / "sep" / "rig.json")
    rig.turntable = None
    write_rig(tmp_path / "seed.json", rig)
    rc, _, err = run(["rig", "--camera-capture", str(s / "cam"), "--laser-capture", str(s / "laser"),
                      "--turntable-capture", str(s / "tt"), "--camera", str(s / "sep" / "camera.cameramodel"),
                      "--rig", str(tmp_path / "seed.json"), "-o", str(tmp_path / "r.json")], capsys)
    assert "calibrate turntable" in one_line_error(rc, err)


def test_outliers_rejected(joint_sim, tmp_path):
    """Corners moved by 2 px in the detections (via a doctored detection cache) are rejected, and the rig stays put."""
    import json

    from calib.rig_joint import refine_rig

    doc = json.loads((joint_sim / "sep" / "camera.detections.json").read_text())
    paths = sorted({d["path"] for d in doc["detections"].values()
                    if ("/tt/frames/" in d["path"] or "/cam/frames/" in d["path"]) and len(d["points"]) > 30})
    doctored = set(paths[::5])
    for det in doc["detections"].values():  # every entry of these images (whatever detector options made it)
        if det["path"] in doctored:
            for j in (5, 17, 30):
                det["points"][j][0] += 2.0
    moved = 3 * len(doctored)
    cache = tmp_path / "doctored.detections.json"
    cache.write_text(json.dumps(doc))
    sep = joint_sim / "sep"
    res = refine_rig(joint_sim / "cam", joint_sim / "laser", joint_sim / "tt", sep / "camera.cameramodel",
                     sep / "rig.json", output=tmp_path / "rig.json", detection_cache=cache)
    print("moved", moved, res.rejected, res.sigma_px)
    assert res.rejected["camera"] + res.rejected["turntable"] >= moved
    assert res.sigma_px["camera"] < 0.08 and res.sigma_px["turntable"] < 0.08
    clean = read_rig(joint_sim / "joint" / "rig.json")
    e_clean = rig_errors(clean, read_rig(joint_sim / "laser" / "truth" / "rig.json"))
    e = rig_errors(res.rig, read_rig(joint_sim / "laser" / "truth" / "rig.json"))
    for k in e:
        assert e[k] < e_clean[k] + 0.02, (k, e[k], e_clean[k])
