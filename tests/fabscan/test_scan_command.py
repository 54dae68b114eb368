"""`fabscan scan`: every stage with a scanner, reusing a calibration; and its bad input."""

from __future__ import annotations

import json

from fabscan.cli import main as fabscan_main


def test_scan_with_existing_calibration(tmp_path, capsys):
    from acquire.sim import simulate_capture

    # a calibration folder: the simulator's true camera model and rig
    simulate_capture("laser-calibration", tmp_path / "any", preset="small")
    calib = tmp_path / "any" / "truth"
    out = tmp_path / "scan"
    rc = fabscan_main(["scan", "--device", "sim", "--preset", "small", "-o", str(out), "--calibration", str(calib),
                       "--reference", "datasets/objects/cone.toml"])
    printed = capsys.readouterr()
    assert rc == 0, printed.err
    assert "== acquire scan" in printed.out and "== reconstruct" in printed.out and "calibrate camera" not in printed.out
    acc = json.loads((out / "accuracy" / "accuracy.json").read_text())
    dims = {d["name"]: d for d in acc["dimensions"]}
    assert abs(dims["bottom_radius_mm"]["fitted"] - 40.0) < 0.1
    assert acc["truth"]["points_to_truth"]["rms_mm"] < 0.1
    assert (out / "reconstruction" / "mesh.stl").is_file()
    verdict = json.loads((out / "verdict.json").read_text())  # points and mesh side by side
    assert set(verdict["ok"]) == {"points", "mesh"} and verdict["ok"]["points"] is True
    assert (out / "accuracy-mesh" / "accuracy.json").is_file() and "points and mesh against" in printed.out


def _one_line(rc, err):
    assert rc == 2 and "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines, err
    return lines[-1]


def test_calibration_folder_without_files(tmp_path, capsys):
    (tmp_path / "cal").mkdir()
    rc = fabscan_main(["scan", "-o", str(tmp_path / "out"), "--calibration", str(tmp_path / "cal")])
    err = capsys.readouterr().err
    assert "holds no camera.cameramodel" in _one_line(rc, err)


def test_no_scanner_on_the_port(tmp_path, capsys):
    rc = fabscan_main(["scan", "--device", "serial:/dev/does-not-exist", "-o", str(tmp_path / "out"),
                       "--board", "chessboard:9x6:15mm"])
    err = capsys.readouterr().err
    assert "/dev/does-not-exist" in err and "Traceback" not in err and rc == 2
