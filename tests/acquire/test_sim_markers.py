"""The simulator's marker turntable: markers printed on the plate, their corners, their capture."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import cv2
import mrcal
import numpy as np
import pytest

from acquire.capture import read_capture
from acquire.cli import main as acquire_main
from acquire.sequences import run_capture
from acquire.sim import SimScanner, simulate_capture
from acquire.sim.scene import load_scene
from calib.errors import FabScanError
from calib.markers import detect_markers

REPO = Path(__file__).resolve().parents[2]
MARKERS = REPO / "datasets" / "scenes" / "cone-markers.toml"


def _bare_table(scene, step):
    dev = SimScanner(scene, seed=5, preset="small")
    dev.clear_table()
    dev.set_light(200)
    dev.turn_table(step)
    return dev, dev.grab()


def test_markers_change_only_their_own_pixels():
    scene = load_scene(MARKERS, "small")
    plain = dataclasses.replace(scene, markers=None)
    dev, img = _bare_table(scene, 300)
    _, img0 = _bare_table(plain, 300)
    diff = np.any(img != img0, axis=2)
    # the printed sheets (each marker on its white square), projected, and a few pixels for the blur
    mask = np.zeros(diff.shape, np.uint8)
    mk = scene.markers
    for c, a in zip(mk.centres, mk.angles):
        h = mk.spec.marker_mm / 2 + mk.margin_mm
        u = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        sheet = np.column_stack([u @ R.T + c, np.zeros(4)])
        q = mrcal.project(scene.turntable.object_to_camera(sheet, 300), *scene.camera.intrinsics())
        cv2.fillPoly(mask, [np.round(q).astype(np.int32)], 1)
    mask = cv2.dilate(mask, np.ones((7, 7), np.uint8)).astype(bool)
    assert diff.any() and not (diff & ~mask).any()
    assert mask.mean() < 0.25


def test_rendered_marker_corners_match_the_truth():
    scene = load_scene(MARKERS, "small")
    corners = scene.markers.corners_table()
    errors = []
    for step in (0, 1100, 2300):
        _, img = _bare_table(scene, step)
        det = detect_markers(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), scene.markers.spec)
        assert sorted(set(det.ids // 4)) == [0, 1, 2, 3] and det.method == "aruco+edges"
        for q, pid in zip(det.points, det.ids):
            X = scene.turntable.object_to_camera(corners[pid // 4][pid % 4], step)
            errors.append(q - mrcal.project(X, *scene.camera.intrinsics()))
    e = np.array(errors)
    assert np.all(np.sqrt(np.mean(e**2, axis=0)) < 0.08) and np.abs(e).max() < 0.3, np.sqrt(np.mean(e**2, axis=0))


def test_marker_turntable_calibration_capture(tmp_path, capsys):
    out = tmp_path / "tt"
    rc = acquire_main(["turntable-calibration", "--device", "sim", "--scene", str(MARKERS), "--preset", "small",
                       "--steps", "4", "-o", str(out)])
    assert rc == 0, capsys.readouterr().err
    cap = read_capture(out)
    assert cap.board == {"type": "markers", "dictionary": "DICT_4X4_50", "marker_mm": 30.0, "ids": [0, 1, 2, 3]}
    assert [f.turntable_step for f in cap.frames] == [0, 800, 1600, 2400]  # the full turn
    assert {f.role for f in cap.frames} == {"board"} and cap.extra["sequence"]["turntable_target"] == "markers"
    layout = json.loads((out / "truth" / "markers.json").read_text())
    assert layout["format"] == "fabscan.marker-layout/1" and [m["id"] for m in layout["markers"]] == [0, 1, 2, 3]
    assert not (out / "truth" / "board_poses.json").exists()  # no board in view
    # the same capture, interrupted and resumed, is the same bytes
    part = tmp_path / "part"
    simulate_capture("turntable-calibration", part, scene=MARKERS, preset="small", marker_positions=4, stop_after=2)
    simulate_capture("turntable-calibration", part, resume=True)
    for a, b in zip(read_capture(out).frames, read_capture(part).frames):
        assert (out / a.file).read_bytes() == (part / b.file).read_bytes()


def test_a_marker_target_serves_turntable_calibration_only(tmp_path):
    dev = SimScanner(MARKERS, preset="small")
    with pytest.raises(FabScanError, match="turntable calibration only; a laser-calibration capture needs a board"):
        run_capture("laser-calibration", dev, tmp_path / "x", board=dev.marker_spec)
    assert not (tmp_path / "x" / "capture.json").exists()


@pytest.mark.parametrize(
    "old, new, message",
    [
        (r"^size_mm = .*$", "size_mm = -3.0", "turntable.markers.size_mm must be positive"),
        (r"^ids = .*$", "ids = [0, 1, 2]", "turntable.markers.positions_mm must be 3 lists of 2 numbers"),
        (r"^ids = .*$", "ids = [0, 1, 2, 2]", "turntable.markers.ids repeat an id"),
        (r"^ids = .*$", "ids = [0, 1, 2, 99]",
         "turntable.markers.ids is wrong: marker ids [99] are not in DICT_4X4_50"),
        (r'^dictionary = .*$', 'dictionary = "DICT_9X9_1"', "unknown marker dictionary 'DICT_9X9_1'"),
        (r"^positions_mm = .*$", "positions_mm = [[95.0, 0.0], [0.0, 60.0], [-60.0, 0.0], [0.0, -60.0]]",
         "turntable.markers.positions_mm put a marker past the table's edge"),
        (r"^margin_mm = .*$", "margin = 3.0", "turntable.markers.margin is not a known field"),
    ],
)
def test_bad_marker_fields_are_named(tmp_path, old, new, message):
    text = MARKERS.read_text()
    assert re.search(old, text, flags=re.M), old
    p = tmp_path / "scene.toml"
    text = re.sub(old, new, text, count=1, flags=re.M)
    p.write_text(text.replace("../objects/", str(REPO / "datasets/objects") + "/"))
    with pytest.raises(FabScanError) as e:
        load_scene(p)
    assert message in str(e.value) and "\n" not in str(e.value), str(e.value)
