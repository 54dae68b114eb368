"""`calibrate import`: Horus/Ciclop and FabScanPi calibrations → rig.json + camera model.

The check that matters: a pixel reconstructed through the imported rig lands where the other program's
own point-cloud code (transcribed below from its source) puts it, up to the fixed turn about the up axis
between the two programs' turntable frames; and the published Ciclop values come through unchanged.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import mrcal
import numpy as np
import pytest

from calib.calibration_import import (
    import_calibration,
    opencv_camera_model,
    read_fabscanpi_config,
    read_horus_calibration,
    write_imported_calibration,
)
from calib.cli import main as calibrate_main
from calib.errors import FabScanError
from calib.rig import read_rig
from reconstruct.triangulate import Triangulator

# Ciclop notebook 6's worked example (Jesus89/3DScanScience, CC BY-SA 4.0; also in
# ../shared/data/ciclop/reference/published_values.json): portrait 960x1280 frames, the left laser
K_EX = [[1430.0, 0.0, 480.0], [0.0, 1430.0, 640.0], [0.0, 0.0, 1.0]]
PLANE_EX = ([-0.86952, -0.020884, 0.493456], 156.11)
R_EX = [[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]]
T_EX = [-3.0, 22.0, 315.0]
UV_EX = [353.21, 231.96]
XC_EX = [-24.00891089, -77.26631436, 270.78430923]
XW_THETA_EX = [44.21569077, -21.00891089, 99.26631436]
DIST = [0.0271918728, -0.230991447, -0.000868588435, -0.0000713362835, 0.508921101]


def horus_file(path: Path, K=K_EX, dist=(0, 0, 0, 0, 0), left=PLANE_EX, right=None, R=R_EX, t=T_EX,
               size=(1280, 960), rotate=True, extra=None) -> Path:
    """A calibration.json as Horus writes it (profile.py: every setting is {"value": ...})."""
    v = lambda x: {"value": x}
    right = right or ([0.0, 0.0, 0.0], 0.0)
    s = {"camera_matrix": v(K), "distortion_vector": v(list(dist)), "normal_left": v(left[0]),
         "distance_left": v(left[1]), "normal_right": v(right[0]), "distance_right": v(right[1]),
         "rotation_matrix": v(R), "translation_vector": v(t), "camera_width": v(size[0]),
         "camera_height": v(size[1]), "camera_rotate": v(rotate), "pattern_rows": v(6), "pattern_columns": v(11),
         "pattern_square_width": v(13.0), "pattern_origin_distance": v(37.2), **(extra or {})}
    path.write_text(json.dumps({"settings_version": 1, "calibration_settings": s}, indent=4))
    return path


def fabscanpi_file(path: Path, K=K_EX, dist=(0, 0, 0, 0, 0), planes=None, R=R_EX, t=T_EX, steps=6400,
                   color="G (RGB)", resolution=(1280, 960), rotate="True") -> Path:
    """A *.config.json as FabScanPi writes it (FSCalibration.py stores these keys)."""
    planes = planes if planes is not None else [{"deviation": 0.05, "distance": PLANE_EX[1], "normal": PLANE_EX[0]},
                                                {"deviation": 0, "distance": 0, "normal": []}]
    doc = {"laser": {"interleaved": "False", "numbers": len(planes), "color": color},
           "calibration": {"camera_matrix": K, "distortion_vector": list(dist), "laser_planes": planes,
                           "platform_rotation": R, "platform_translation": t,
                           "pattern": {"square_size": 10, "rows": 6, "columns": 8, "origin_distance": 37.2}},
           "turntable": {"steps": steps, "radius": 70},
           "camera": {"resolution": {"width": resolution[0], "height": resolution[1]}, "rotate": rotate}}
    path.write_text(json.dumps(doc, indent=4))
    return path


def horus_point(uv: np.ndarray, K, dist, plane, R, t, theta: float) -> np.ndarray:
    """Horus's point_cloud_generation.compute_point_cloud for one laser, transcribed (bq/horus)."""
    und = cv2.undistortPoints(np.asarray(uv, float).reshape(-1, 1, 2), np.asarray(K, float), np.asarray(dist, float))
    x = np.c_[und.reshape(-1, 2), np.ones(len(uv))].T
    x = x / np.linalg.norm(x, axis=0)
    n, d = np.asarray(plane[0]), plane[1]
    Xc = d / (n @ x) * x
    R, t = np.asarray(R, float), np.asarray(t, float).reshape(3, 1)
    Xwo = R.T @ Xc - R.T @ t
    c, s = np.cos(-theta), np.sin(-theta)
    return (np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ Xwo).T


def fabscanpi_point(uv: np.ndarray, K, plane, R, t, angle_deg: float) -> np.ndarray:
    """FabScanPi's FSImageProcessor.process_image → compute_point_cloud, transcribed (pinhole, no distortion)."""
    K = np.asarray(K, float)
    u, v = np.asarray(uv, float).T
    x = np.vstack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(len(u))])
    n, d = np.asarray(plane[0]), plane[1]
    Xc = d / (n @ x) * x
    R, t = np.asarray(R, float), np.asarray(t, float).reshape(3, 1)
    Xwo = R.T @ Xc - R.T @ t
    theta = np.deg2rad(-angle_deg)
    c, s = np.cos(-theta), np.sin(-theta)
    return (np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ Xwo).T


def frame_turn(cal, R_theirs) -> np.ndarray:
    """C with ``their object point = C · ours``: a fixed turn about the shared up axis."""
    R_ours, _ = cal.rig.turntable.T_cam_table()
    C = np.asarray(R_theirs, float).T @ R_ours
    np.testing.assert_allclose(C[2], [0, 0, 1], atol=1e-9)
    return C


def pixels(n: int = 40) -> np.ndarray:
    rng = np.random.default_rng(3)
    return np.c_[rng.uniform(250, 700, n), rng.uniform(100, 1200, n)]


def test_horus_worked_example(tmp_path):
    """The worked example's pixel → Xc and its platform-frame point, to 0.01 mm, through the imported rig."""
    cal = read_horus_calibration(horus_file(tmp_path / "calibration.json"))
    assert cal.model.intrinsics()[0] == "LENSMODEL_OPENCV5" and tuple(cal.model.imagersize()) == (960, 1280)
    las = cal.rig.lasers[0]
    assert [x.id for x in cal.rig.lasers] == [0]  # the right laser is not calibrated: left out, said so
    assert any("right laser (laser 1) is not calibrated" in n for n in cal.notes)
    assert las.plane[3] > 0 and abs(np.linalg.norm(las.plane[:3]) - 1) < 1e-12
    tt = cal.rig.turntable
    np.testing.assert_allclose(tt.point, T_EX)
    np.testing.assert_allclose(tt.axis, [0, -1, 0])  # R's third column: up, against the camera's y
    assert tt.direction == 1 and tt.steps_per_revolution == 3200
    tri = Triangulator(cal.rig, cal.model)
    out = tri.triangulate(np.array([UV_EX]), 0, 0, 0)
    np.testing.assert_allclose(out.points_cam[0], XC_EX, atol=0.01)
    C = frame_turn(cal, R_EX)
    np.testing.assert_allclose(C @ out.positions[0], XW_THETA_EX, atol=0.01)


@pytest.mark.parametrize("theta_deg", [4.5, -37.35, 200.25])
def test_horus_points_match_horus_code(tmp_path, theta_deg):
    """With distortion, at any table angle: our points are Horus's (its compute_point_cloud) within 1 µm."""
    cal = read_horus_calibration(horus_file(tmp_path / "c.json", dist=DIST), steps_per_revolution=3200)
    step = theta_deg * 3200 / 360
    uv = pixels()
    out = Triangulator(cal.rig, cal.model).triangulate(uv, 0, 0, step)
    ref = horus_point(uv[out.kept], K_EX, DIST, PLANE_EX, R_EX, T_EX, np.deg2rad(theta_deg))
    C = frame_turn(cal, R_EX)
    np.testing.assert_allclose(out.positions @ C.T, ref, atol=1e-3)
    # and the check can fail: the other rotation sign is centimetres off
    cal.rig.turntable.direction = -1
    wrong = Triangulator(cal.rig, cal.model).triangulate(uv, 0, 0, step)
    assert np.abs(wrong.positions @ C.T - ref).max() > 10.0


@pytest.mark.parametrize("angle_deg", [4.5, 90.0, -33.75])
def test_fabscanpi_points_match_fabscanpi_code(tmp_path, angle_deg):
    cal = read_fabscanpi_config(fabscanpi_file(tmp_path / "default.config.json"))
    assert cal.rig.turntable.steps_per_revolution == 6400 and cal.rig.turntable.direction == -1
    assert [las.colour for las in cal.rig.lasers] == ["green"]  # "G (RGB)"
    assert tuple(cal.model.imagersize()) == (960, 1280)  # rotate: width and height swapped
    step = angle_deg * 6400 / 360
    uv = pixels()
    out = Triangulator(cal.rig, cal.model).triangulate(uv, 0, 0, step)
    ref = fabscanpi_point(uv[out.kept], K_EX, PLANE_EX, R_EX, T_EX, angle_deg)
    C = frame_turn(cal, R_EX)
    np.testing.assert_allclose(out.positions @ C.T, ref, atol=1e-3)
    cal.rig.turntable.direction = 1
    wrong = Triangulator(cal.rig, cal.model).triangulate(uv, 0, 0, step)
    assert np.abs(wrong.positions @ C.T - ref).max() > 10.0


def test_plane_sign_and_lens_models(tmp_path):
    """A plane given as -n·x = -d comes out with d >= 0; 4, 5, 8, 12 terms map to mrcal's OpenCV models."""
    cal = read_horus_calibration(horus_file(tmp_path / "c.json", left=([0.86952, 0.020884, -0.493456], -156.11)))
    np.testing.assert_allclose(cal.rig.lasers[0].plane, np.r_[PLANE_EX[0], PLANE_EX[1]] / np.linalg.norm(PLANE_EX[0]))
    for n in (4, 5, 8, 12):
        m = opencv_camera_model(K_EX, np.arange(n) * 1e-3, (960, 1280))
        assert m.intrinsics()[0] == f"LENSMODEL_OPENCV{n}"
        np.testing.assert_allclose(m.intrinsics()[1], np.r_[1430, 1430, 480, 640, np.arange(n) * 1e-3])
    assert opencv_camera_model(K_EX, None, (960, 1280)).intrinsics()[0] == "LENSMODEL_OPENCV5"
    # OpenCV projects the same pixels as the mrcal model made from its K and distortion
    X = np.array([[10.0, -30.0, 280.0], [-60.0, 90.0, 300.0]])
    for n in (5, 8):
        d = np.array(DIST + [0.01, -0.02, 0.03])[:n]
        m = opencv_camera_model(K_EX, d, (960, 1280))
        q_cv = cv2.projectPoints(X, np.zeros(3), np.zeros(3), np.array(K_EX), d)[0].reshape(-1, 2)
        np.testing.assert_allclose(mrcal.project(X, *m.intrinsics()), q_cv, atol=1e-6)


def test_write_and_command(tmp_path, capsys):
    src = horus_file(tmp_path / "calibration.json", dist=DIST)
    out = tmp_path / "rig" / "rig.json"
    assert calibrate_main(["import", "--horus", str(src), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "laser 0 (red): plane n = (-0.86952, -0.02088, 0.49346), d = 156.110 mm" in text
    assert "turntable: axis (0.00000, -1.00000, 0.00000) through (-3.00, 22.00, 315.00) mm" in text
    rig = read_rig(out)
    assert rig.camera == (tmp_path / "rig" / "camera.cameramodel").resolve()
    np.testing.assert_allclose(rig.load_camera().intrinsics()[1], np.r_[1430, 1430, 480, 640, DIST])
    assert rig.provenance["source"] == "horus"
    # refuses to replace, one line, nothing changed
    before = out.read_bytes()
    assert calibrate_main(["import", "--horus", str(src), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "already exists (give --overwrite to replace it)" in err
    assert out.read_bytes() == before
    assert calibrate_main(["import", "--fabscanpi", str(fabscanpi_file(tmp_path / "f.json")), "-o", str(out),
                           "--overwrite", "--laser-colour", "blue", "--turntable-direction", "1"]) == 0
    rig = read_rig(out)
    assert rig.lasers[0].colour == "blue" and rig.turntable.direction == 1 and rig.provenance["source"] == "fabscanpi"


@pytest.mark.parametrize("make, match", [
    (lambda p: p.write_text("{not json"), r"c.json: not valid JSON"),
    (lambda p: p.write_text('{"settings_version": 1}'), r"c.json: not a Horus calibration file"),
    (lambda p: horus_file(p, K=[[1430, 0.5, 480], [0, 1430, 640], [0, 0, 1]]), r"skew is not supported"),
    (lambda p: horus_file(p, rotate=False), r"principal point \(480.0, 640.0\) px is far from the centre of the "
                                            r"1280x960 px image: .*turned by 90° \(give --image-size\)"),
    (lambda p: horus_file(p, K=[[1430, 0, 480], [0, 1430, 1300], [0, 0, 1]]), r"lies outside the 960x1280 px image"),
    (lambda p: horus_file(p, R=[[1, 0, 0], [0, 1, 0], [0, 0, -1]]), r"platform rotation is not a rotation"),
    (lambda p: horus_file(p, left=([0, 0, 0], 0.0)), r"no laser plane is calibrated"),
    (lambda p: horus_file(p, left=([0.5, 0, 0.5], 150.0)), r"left laser: the laser normal .* is not a unit vector"),
    (lambda p: horus_file(p, dist=[0.1, 0.2, 0.0]), r"has 3 distortion terms"),
])
def test_bad_horus_files(tmp_path, capsys, make, match):
    p = tmp_path / "c.json"
    make(p)
    with pytest.raises(FabScanError, match=match) as e:
        read_horus_calibration(p)
    assert "\n" not in str(e.value)
    assert calibrate_main(["import", "--horus", str(p), "-o", str(tmp_path / "out" / "rig.json")]) == 2
    assert capsys.readouterr().err.count("\n") == 1
    assert not (tmp_path / "out").exists()


def test_bad_fabscanpi_files(tmp_path):
    p = tmp_path / "f.json"
    fabscanpi_file(p, K=[])
    with pytest.raises(FabScanError, match=r"f.json: the camera is not calibrated"):
        read_fabscanpi_config(p)
    fabscanpi_file(p, planes=[{"distance": 0, "normal": []}])
    with pytest.raises(FabScanError, match=r"no laser plane is calibrated"):
        read_fabscanpi_config(p)
    fabscanpi_file(p, R=[], t=[])
    cal = read_fabscanpi_config(p)
    assert cal.rig.turntable is None and any("calibrate turntable" in n for n in cal.notes)
    with pytest.raises(FabScanError, match="give one calibration to import"):
        import_calibration()


def portrait_from_published(pub: dict) -> tuple[list, list]:
    """Ciclop's published intrinsics (computed on the frames turned to 1280x960 landscape by
    cv2.transpose then cv2.flip(.., 1)) for the stored 960x1280 portrait frames Horus works on:
    landscape (x_l, y_l) = (1279 - y_p, x_p), so fx_p = fy_l, cx_p = cy_l, cy_p = 1279 - cx_l, and
    OpenCV's tangential terms turn with the axes: (p1, p2)_p = (-p2, p1)_l. (The same as docs/import.md.)"""
    cam = pub["camera_calibration_notebook_4.2"]
    K = cam["camera_matrix"]
    k1, k2, p1, p2, k3 = cam["dist_coeffs_k1_k2_p1_p2_k3"]
    return ([[K[1][1], 0.0, K[1][2]], [0.0, K[0][0], 1279.0 - K[0][2]], [0.0, 0.0, 1.0]], [k1, k2, -p2, p1, k3])


def test_ciclop_published_calibration(shared_data, tmp_path):
    """Ciclop's published calibration, written as Horus's calibration.json, comes through: the portrait
    model projects exactly as the published landscape one (turned), the plane and the table are the published ones."""
    pub = json.loads(shared_data("ciclop", "reference", "published_values.json").read_text())
    K_p, d_p = portrait_from_published(pub)
    laser = pub["laser_plane_from_laser-pc.ply_notebook_4.4"]["svd_fit"]
    tt = pub["turntable_calibration_notebook_4.5"]
    cal = read_horus_calibration(horus_file(tmp_path / "calibration.json", K=K_p, dist=d_p, left=([0, 0, 0], 0),
                                            right=(laser["normal"], laser["distance_mm"]), R=tt["R"], t=tt["t_mm"]))
    cam = pub["camera_calibration_notebook_4.2"]
    rng = np.random.default_rng(0)
    X_p = np.c_[rng.uniform(-80, 80, 50), rng.uniform(-120, 120, 50), rng.uniform(200, 400, 50)]
    X_l = np.c_[-X_p[:, 1], X_p[:, 0], X_p[:, 2]]  # the landscape camera's axes
    q_l = cv2.projectPoints(X_l, np.zeros(3), np.zeros(3), np.array(cam["camera_matrix"]),
                            np.array(cam["dist_coeffs_k1_k2_p1_p2_k3"]))[0].reshape(-1, 2)
    q_p = mrcal.project(X_p, *cal.model.intrinsics())
    np.testing.assert_allclose(q_p, np.c_[q_l[:, 1], 1279.0 - q_l[:, 0]], atol=1e-6)
    # the wrong turn of the tangential terms is visible: the check can fail
    bad = opencv_camera_model(K_p, [d_p[0], d_p[1], d_p[3], d_p[2], d_p[4]], (960, 1280))
    assert np.abs(mrcal.project(X_p, *bad.intrinsics()) - np.c_[q_l[:, 1], 1279.0 - q_l[:, 0]]).max() > 0.05
    (las,) = cal.rig.lasers
    assert las.id == 1 and las.colour == "red"
    np.testing.assert_allclose(las.plane, np.r_[laser["normal"], laser["distance_mm"]], atol=1e-6)
    np.testing.assert_allclose(cal.rig.turntable.point, tt["t_mm"])
    np.testing.assert_allclose(cal.rig.turntable.axis, tt["plane_normal"], atol=1e-6)
    paths = write_imported_calibration(cal, tmp_path / "rig.json")
    assert read_rig(paths[1]).lasers[0].plane[3] == pytest.approx(laser["distance_mm"], rel=1e-6)
