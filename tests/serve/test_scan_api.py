"""A scan through the API on the simulator with its true rig as the calibration: the live cloud on the events
socket, the result's binary viewer data against its files, the downloads, the accuracy against the scene's truth;
and a cancelled scan, kept and listed as such, refused deletion while it runs."""

from __future__ import annotations

import json
import struct
import time

import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient

from acquire.sim import SimScanner
from calib.rig import write_rig
from fabscan.serve.app import ServeConfig, create_app

LOCAL = "http://127.0.0.1:8000"
POST = {"X-FabScan": "1"}
WS = {"Host": "127.0.0.1:8000"}


def _wait(c, pred, timeout=180.0) -> dict:
    t = time.monotonic()
    while time.monotonic() - t < timeout:
        job = c.get("/api/job").json()["job"]
        if pred(job):
            return job
        time.sleep(0.1)
    raise AssertionError(f"the job did not get there: {job}")


@pytest.fixture
def client(tmp_path):
    work = tmp_path / "work"
    cal = work / "calibration"
    cal.mkdir(parents=True)
    scene = SimScanner(None, preset="small").scene
    scene.camera.write(str(cal / "camera.cameramodel"))
    write_rig(cal / "rig.json", scene.rig(cal / "camera.cameramodel"))
    with TestClient(create_app(ServeConfig(workdir=work, preset="small")), base_url=LOCAL) as c:
        yield c


def _cloud(buf: bytes) -> tuple[np.ndarray, np.ndarray | None]:
    assert buf[:4] == b"FSP1"
    n, flags = struct.unpack("<II", buf[4:12])
    pos = np.frombuffer(buf, "<f4", 3 * n, 12).reshape(n, 3)
    col = np.frombuffer(buf, np.uint8, 3 * n, 12 + 12 * n).reshape(n, 3) if flags & 1 else None
    return pos, col


def test_a_scan_grows_on_the_events_socket_and_its_results_match_its_files(client, tmp_path):
    assert client.get("/api/status").json()["calibration"]["ready"]
    clouds = []
    with client.websocket_connect("/ws/events", headers=WS) as ws:
        job = client.post("/api/scan", json={"positions": 20, "name": "cone"}, headers=POST).json()
        assert job["kind"] == "scan"
        while True:
            m = ws.receive()
            if m.get("bytes") is not None:
                clouds.append(_cloud(m["bytes"]))
            else:
                j = json.loads(m["text"])["job"]
                if j is not None and j["state"] not in ("running", "paused"):
                    break
    end = client.get("/api/job").json()["job"]
    assert end["state"] == "done", end
    counts = [len(p) for p, _ in clouds]
    assert len(clouds) >= 3 and counts == sorted(counts) and counts[-1] > 1000  # it grew
    assert clouds[-1][1] is not None  # coloured from the texture frames
    s = client.get("/api/scans/cone").json()
    assert s["state"] == "done" and s["points"] > 1000 and s["mesh"]["written"] and not s["partial"]
    assert s["accuracy"]["reference"] == "truncated cone" and s["accuracy"]["within_tolerance"] is True
    assert s["accuracy"]["truth_rms_mm"] < 0.2
    work = tmp_path / "work" / "scans" / "cone"
    ply = trimesh.load(work / "reconstruction" / "points.ply")
    pos, col = _cloud(client.get("/api/scans/cone/points.bin").content)
    np.testing.assert_allclose(pos, np.asarray(ply.vertices, np.float32))
    np.testing.assert_array_equal(col, np.asarray(ply.colors)[:, :3])
    buf = client.get("/api/scans/cone/mesh.bin").content
    nv, nf, flags = struct.unpack("<III", buf[4:16])
    stl = trimesh.load(work / "reconstruction" / "mesh.stl", process=False)
    assert buf[:4] == b"FSM1" and (nv, nf) == (len(stl.vertices), len(stl.faces)) and flags == 1
    faces = np.frombuffer(buf, "<u4", 3 * nf, 16 + 12 * nv).reshape(nf, 3)
    np.testing.assert_array_equal(faces, stl.faces)
    for fmt, kind in (("ply", "ply"), ("stl", "stl"), ("obj", "obj")):
        r = client.get(f"/api/scans/cone/download/{fmt}")
        assert r.status_code == 200 and f'filename="cone-' in r.headers["content-disposition"]
        (tmp_path / f"d.{fmt}").write_bytes(r.content)
        m = trimesh.load(tmp_path / f"d.{fmt}", file_type=kind)
        assert len(m.vertices) > 1000
    assert client.get(f"/files/{s['files']['accuracy_html']}").headers["content-security-policy"] == "sandbox"
    # measured again, as a job: against the repository's cone, and against a cylinder it is not (one line)
    acc = work / "accuracy" / "accuracy.json"
    before = acc.stat().st_mtime_ns
    job = client.post("/api/scans/cone/accuracy", json={"reference": "cone"}, headers=POST).json()
    assert _wait(client, lambda j: j["id"] == job["id"] and j["state"] != "running")["state"] == "done"
    assert acc.stat().st_mtime_ns > before
    job = client.post("/api/scans/cone/accuracy", json={"reference": "cylinder"}, headers=POST).json()
    end = _wait(client, lambda j: j["id"] == job["id"] and j["state"] != "running")
    assert end["state"] == "done" or (end["state"] == "failed" and "\n" not in end["error"]
                                      and "internal" not in end["error"]), end


def test_a_cancelled_scan_is_kept_and_listed(client, tmp_path):
    job = client.post("/api/scan", json={"positions": 60, "name": "stopped"}, headers=POST).json()
    _wait(client, lambda j: j["done"] >= 12)
    r = client.delete("/api/scans/stopped", headers=POST)
    assert r.status_code == 409 and "cancel it first" in r.json()["error"]
    client.post(f"/api/job/{job['id']}/cancel", headers=POST)
    assert _wait(client, lambda j: j["state"] != "running", timeout=60)["state"] == "cancelled"
    rows = {r["name"]: r for r in client.get("/api/scans").json()["scans"]}
    assert rows["stopped"]["state"] == "cancelled" and 12 <= rows["stopped"]["frames"] < 180
    assert not (tmp_path / "work" / "scans" / "stopped" / "reconstruction" / "reconstruct-report.json").exists()
    assert client.delete("/api/scans/stopped", headers=POST).json() == {"deleted": "stopped"}
    assert client.get("/api/scans").json()["scans"] == []
