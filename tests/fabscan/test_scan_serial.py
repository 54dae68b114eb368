"""`fabscan scan --device serial:PORT` end to end against the firmware in simavr.

The firmware runs in the simavr harness on its own pty; the camera is the virtual scanner rendering
the state the firmware's pins show (the STEP pulses the harness counted), as in
tests/acquire/test_e2e_simavr.py. The calibration is reused (``--calibration``: the rig the virtual
scanner was built from), so the command takes the scan over serial, reconstructs it and measures it
against the reference cone.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(TESTS / "firmware"))
sys.path.insert(0, str(TESTS / "acquire"))
from fabscan_harness import Harness, build_firmware  # noqa: E402
from test_e2e_simavr import FirmwarePins, open_camera_as  # noqa: E402
from test_hardware import SimulatedCameraSource  # noqa: E402

from acquire.capture import read_capture  # noqa: E402
from acquire.sim import SimScanner  # noqa: E402
from acquire.sim.truth import write_static_truth  # noqa: E402
from fabscan.cli import main as fabscan_main  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
CONE = REPO / "datasets" / "scenes" / "cone.toml"


@pytest.fixture
def scanner(monkeypatch):
    harness = Harness(build_firmware())
    pins = FirmwarePins(harness)
    source = SimulatedCameraSource(SimScanner(CONE, preset="small"), pins)
    open_camera_as(monkeypatch, source)
    yield harness, source
    harness.stop()


def test_fabscan_scan_over_serial_with_an_existing_calibration(scanner, tmp_path, capsys):
    harness, source = scanner
    cal = write_static_truth(tmp_path / "rig", source.sim.scene)  # camera.cameramodel + rig.json
    out = tmp_path / "scan"
    rc = fabscan_main(["scan", "--device", f"serial:{harness.pty}", "--camera", "0", "--size", "640x480",
                       "--resolution", "lowest", "--calibration", str(cal),
                       "--reference", str(REPO / "datasets" / "objects" / "cone.toml"), "-o", str(out)])
    printed = capsys.readouterr().out
    assert rc == 0, printed
    for st in ("acquire scan", "reconstruct", "accuracy"):
        assert f"== {st}" in printed
    assert "== calibrate" not in printed  # the calibration was reused
    cap = read_capture(out / "captures" / "scan")
    assert cap.device["name"] == "fabscan-serial" and cap.image_size == (640, 480)
    assert len({f.turntable_step for f in cap.frames}) == 20  # "lowest": 20 table positions
    assert harness.status()["tt_steps"] == 19 * 160  # the firmware made exactly those steps
    acc = json.loads((out / "accuracy" / "accuracy.json").read_text())
    dims = {d["name"]: d for d in acc["dimensions"]}
    # 20 positions is a sparse scan, but every point lies on the cone where its steps say
    assert abs(dims["bottom_radius_mm"]["fitted"] - 40.0) < 0.3
    assert abs(dims["top_radius_mm"]["fitted"] - 20.0) < 0.3
    assert acc["deviation_from_fitted"]["robust_sigma_mm"] < 0.1
    assert (out / "reconstruction" / "points.ply").stat().st_size > 10_000
