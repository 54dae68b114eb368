"""`fabscan serve --device serial:PORT`: the page's jobs on a FabScan over serial — the firmware in simavr on a
pty, its camera the virtual scanner rendering what the firmware's pins show (as tests/fabscan/test_scan_serial.py)
— and the one-line errors of a scanner that is not there."""

from __future__ import annotations

import json
import struct
import sys
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

TESTS = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(TESTS / "firmware"))
sys.path.insert(0, str(TESTS / "acquire"))

from fabscan.serve.app import ServeConfig, create_app  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
LOCAL = "http://127.0.0.1:8000"
POST = {"X-FabScan": "1"}


def _wait(c, pred, timeout=120.0) -> dict:
    t = time.monotonic()
    while time.monotonic() - t < timeout:
        job = c.get("/api/job").json()["job"]
        if pred(job):
            return job
        time.sleep(0.2)
    raise AssertionError(f"the job did not get there: {job}")


def test_a_scanner_that_is_not_there_is_one_line(tmp_path):
    app = create_app(ServeConfig(workdir=tmp_path / "work", device="serial:/dev/no-such-port", camera="0",
                                 board="chessboard:9x6:15mm"))
    with TestClient(app, base_url=LOCAL) as c:
        st = c.get("/api/status").json()["device"]
        assert st["connected"] is False and st["port"] == "/dev/no-such-port" and st["board"] == "9x6 chessboard"
        r = c.post("/api/device", json={"laser": True}, headers=POST)
        assert r.status_code == 400 and "/dev/no-such-port" in r.json()["error"]
        c.post("/api/calibrate/camera", headers=POST)
        job = _wait(c, lambda j: j["state"] != "running")
        assert job["state"] == "failed" and "/dev/no-such-port" in job["error"] and "\n" not in job["error"]
        assert "hold the board" in c.get("/api/status").json()["calibration"]["camera"]["instructions"].lower()


@pytest.fixture
def serial_scanner(monkeypatch):
    from fabscan_harness import Harness, build_firmware
    from test_e2e_simavr import FirmwarePins, open_camera_as
    from test_hardware import SimulatedCameraSource

    from acquire.sim import SimScanner

    harness = Harness(build_firmware())
    source = SimulatedCameraSource(SimScanner(REPO / "datasets" / "scenes" / "cone.toml", preset="small"),
                                   FirmwarePins(harness))
    open_camera_as(monkeypatch, source)
    yield harness, source
    harness.stop()


def _serial_app(serial_scanner, tmp_path):
    """The app on the harness's FabScan, with the rig the virtual scanner is built from as its calibration."""
    from calib.rig import write_rig

    harness, source = serial_scanner
    work = tmp_path / "work"
    cal = work / "calibration"
    cal.mkdir(parents=True)
    source.sim.scene.camera.write(str(cal / "camera.cameramodel"))
    write_rig(cal / "rig.json", source.sim.scene.rig(cal / "camera.cameramodel"))
    return create_app(ServeConfig(workdir=work, device=f"serial:{harness.pty}", camera="0", size=(640, 480),
                                  board="chessboard:9x6:15mm"))


def test_the_page_shows_the_scanner_and_asks_for_the_board(serial_scanner, tmp_path):
    import cv2

    harness, source = serial_scanner
    with TestClient(_serial_app(serial_scanner, tmp_path), base_url=LOCAL) as c:
        st = c.get("/api/status").json()
        assert st["calibration"]["ready"]
        assert c.post("/api/device", json={"laser": True, "light": 50}, headers=POST).json()["connected"]
        st = c.get("/api/status").json()["device"]
        assert st["name"] == "fabscan-serial" and st["port"] == harness.pty and st["firmware"].startswith("fabscan")
        assert c.post("/api/device", json={"exposure": 200}, headers=POST).json()["exposure"] == 200
        assert source.props[cv2.CAP_PROP_EXPOSURE] == 200.0  # the camera got it
        # a calibration step waits for the user to place the board, and goes on when told
        job = c.post("/api/calibrate/laser", headers=POST).json()
        asked = _wait(c, lambda j: j["prompt"] is not None, timeout=30)
        assert "board" in asked["prompt"].lower()
        with c.websocket_connect("/ws/preview", headers={"Host": "127.0.0.1:8000"}) as ws:  # live while it waits
            buf = ws.receive_bytes()
            n = struct.unpack("<I", buf[:4])[0]
            assert json.loads(buf[4:4 + n])["source"] == "preview" and buf[4 + n:4 + n + 2] == b"\xff\xd8"
        c.post(f"/api/job/{job['id']}/continue", headers=POST)
        _wait(c, lambda j: j["prompt"] is None and j["done"] >= 1, timeout=30)
        c.post(f"/api/job/{job['id']}/cancel", headers=POST)
        assert _wait(c, lambda j: j["state"] != "running")["state"] == "cancelled"


@pytest.mark.slow
def test_a_scan_over_serial(serial_scanner, tmp_path):
    harness, _ = serial_scanner
    with TestClient(_serial_app(serial_scanner, tmp_path), base_url=LOCAL) as c:
        tt0 = harness.status()["tt_steps"]
        c.post("/api/scan", json={"resolution": "lowest", "name": "serial cone"}, headers=POST)
        job = _wait(c, lambda j: j["state"] != "running", timeout=300)
        assert job["state"] == "done", (job["error"], job["log"])
        s = c.get("/api/scans/serial-cone").json()
        assert s["state"] == "done" and s["points"] > 1000 and s["mesh"]["written"]
        assert s["device"]["kind"] == "serial"
        assert harness.status()["tt_steps"] - tt0 == 19 * 160  # the firmware made exactly the scan's steps
