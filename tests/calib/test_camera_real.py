"""Camera calibration on real images with published reference values."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from calib.cli import main as calibrate_main
from calib.camera_model import read_cameramodel


def _run(args, capsys):
    rc = calibrate_main(["camera", *args, "--quiet"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    return out.out


def _report(dirpath):
    return json.loads((dirpath / "camera-report.json").read_text())


def test_opencv_left_reproduces_opencv_unit_test(shared_data, tmp_path, capsys):
    """OpenCV's own test procedure (classic detector, cornerSubPix 5x5 eps 0.1, flags 0) with
    --solver opencv reproduces its asserted result, and our tighter bounds."""
    data = shared_data("opencv-left-9x6")
    ref = json.loads((data / "reference" / "opencv_test_reference.json").read_text())
    images = sorted(str(p) for p in data.glob("left*.jpg"))
    assert len(images) == 13
    out = tmp_path / "cv"
    _run([*images, "--board", "chessboard:9x6:30mm", "-o", str(out / "cam.cameramodel"), "--solver", "opencv",
          "--detector", "classic", "--subpix-window", "5", "--subpix-iters", "30", "--subpix-eps", "0.1",
          "--reject-sigma", "0"], capsys)
    model = read_cameramodel(out / "cam.cameramodel")
    lensmodel, intr = model.intrinsics()
    assert lensmodel == "LENSMODEL_OPENCV5"
    K_ref = np.array(ref["camera_matrix"])
    K = np.array([[intr[0], 0, intr[2]], [0, intr[1], intr[3]], [0, 0, 1]])
    dist_ref = np.array(ref["dist_coeffs_k1_k2_p1_p2_k3"])
    rms = _report(out)["summary"]["rms_px_per_point"]
    tol = ref["tolerances_used_by_opencv_test"]
    # OpenCV's own tolerances
    assert abs(rms - ref["rms"]) < tol["abs_rms"]
    assert np.abs(K - K_ref).sum() < tol["L1_camera_matrix"]
    assert np.abs(intr[4:] - dist_ref).sum() < tol["L1_dist_coeffs_current"]
    # ours, tighter
    assert abs(rms - 0.19633) < 0.002
    for i, j in [(0, 0), (1, 1), (0, 2), (1, 2)]:
        assert abs(K[i, j] - K_ref[i, j]) < 1.0

    # the mrcal solve of the same detections agrees within its own 2-sigma
    out_m = tmp_path / "mrcal"
    _run([*images, "--board", "chessboard:9x6:30mm", "-o", str(out_m / "cam.cameramodel"),
          "--detector", "classic", "--subpix-window", "5", "--subpix-eps", "0.1"], capsys)
    s = _report(out_m)["summary"]
    for name, i in [("fx", 0), ("fy", 1), ("cx", 2), ("cy", 3)]:
        sigma = s["intrinsics_sigma"][name]
        assert 0 < sigma < 2.0
        assert abs(s["intrinsics"][name] - intr[i]) < 2 * sigma, name


def test_opencv_left_default_rejection_keeps_reference(shared_data, tmp_path, capsys):
    """The default k-sigma loop (4 sigma) drops at most a few corners and stays within our bounds."""
    data = shared_data("opencv-left-9x6")
    images = sorted(str(p) for p in data.glob("left*.jpg"))
    _run([*images, "--board", "chessboard:9x6:30mm", "-o", str(tmp_path / "cam.cameramodel"), "--solver", "opencv",
          "--detector", "classic", "--subpix-eps", "0.1", "--no-plots"], capsys)
    s = _report(tmp_path)["summary"]
    assert s["points_rejected"] <= 5
    assert abs(s["rms_px_per_point"] - 0.19633) < 0.002
    assert abs(s["intrinsics"]["fx"] - 532.80992) < 1 and abs(s["intrinsics"]["cx"] - 342.49522) < 1


def test_ciclop_published_intrinsics(shared_data, tmp_path, capsys):
    """Ciclop's 16 views, rotated to 1280x960 landscape as published, reproduce its intrinsics."""
    data = shared_data("ciclop", "camera_calibration")
    ref = json.loads((data.parent / "reference" / "published_values.json").read_text())
    pub = ref["camera_calibration_notebook_4.2"]
    rot = tmp_path / "landscape"
    rot.mkdir()
    for p in sorted(data.glob("frame*.jpg")):
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(str(rot / (p.stem + ".png")), cv2.flip(cv2.transpose(img), 1))
    _run([str(rot), "--board", "chessboard:11x6:13mm", "-o", str(tmp_path / "cam.cameramodel"), "--solver", "opencv",
          "--detector", "classic", "--subpix-window", "11", "--subpix-eps", "0.001", "--reject-sigma", "0",
          "--no-plots"], capsys)
    s = _report(tmp_path)["summary"]
    assert s["image_size"] == [1280, 960]
    K = np.array(pub["camera_matrix"])
    got = s["intrinsics"]
    for name, ref_v in [("fx", K[0, 0]), ("fy", K[1, 1]), ("cx", K[0, 2]), ("cy", K[1, 2])]:
        assert abs(got[name] - ref_v) < 0.5, (name, got[name], ref_v)
    assert abs(s["rms_px_per_point"] - 0.2415) < 0.01
