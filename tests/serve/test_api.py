"""`fabscan serve`'s API with the framework's test client and a real uvicorn: the token on a non-local bind
(nothing served without it), hosts and origins, no path outside the work folder, size-limited uploads, every
error a one-line JSON message, one device job at a time, pause/resume/cancel, and the vendored three.js."""

from __future__ import annotations

import hashlib
import json
import re
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from starlette.routing import Mount, WebSocketRoute
from starlette.websockets import WebSocketDisconnect

from fabscan.serve.app import STATIC, ServeConfig, create_app
from fabscan.serve.workfolder import OutsideWorkFolder, WorkFolder

LOCAL = "http://127.0.0.1:8000"
POST = {"X-FabScan": "1"}
WS = {"Host": "127.0.0.1:8000"}  # the test client's WebSockets say "testserver" otherwise
CONE = 'format = "fabscan.object/1"\nname = "test cone"\ntype = "truncated_cone"\nbottom_radius_mm = 40.0\ntop_radius_mm = 20.0\nheight_mm = 80.0\n'


@pytest.fixture
def client(tmp_path):
    app = create_app(ServeConfig(workdir=tmp_path / "work", preset="small"))
    with TestClient(app, base_url=LOCAL, raise_server_exceptions=False) as c:
        yield c


def _one_line_json(r, status: int) -> str:
    assert r.status_code == status, (r.status_code, r.text)
    assert r.headers["content-type"].startswith("application/json")
    msg = r.json()["error"]
    assert msg and "\n" not in msg and "Traceback" not in msg
    return msg


def _wait(c, pred, timeout=60.0) -> dict:
    t = time.monotonic()
    while time.monotonic() - t < timeout:
        job = c.get("/api/job").json()["job"]
        if pred(job):
            return job
        time.sleep(0.1)
    raise AssertionError(f"job did not get there: {job}")


# ---------------------------------------------------------------- the token

def _every_request(app) -> list[tuple[str, str]]:
    """(method, path) of every route the app has, path parameters filled in, and some it has not."""
    out = []
    for r in app.routes:
        if isinstance(r, Mount):
            out += [("GET", "/static/app.js"), ("GET", "/static/vendor/three.module.min.js")]
        elif isinstance(r, WebSocketRoute):
            continue
        else:
            path = re.sub(r"\{[^}]+\}", lambda m: {"{step}": "camera", "{job_id}": "1", "{action}": "cancel",
                                                    "{fmt}": "ply", "{path:path}": "calibration/rig.json"}
                          .get(m.group(0), "x"), r.path)
            out += [(m, path) for m in sorted(r.methods - {"HEAD"})]
    return out + [("GET", "/no/such/page"), ("POST", "/api/nothing"), ("GET", "/files/../../etc/passwd")]


def test_a_non_local_bind_serves_nothing_without_the_token(tmp_path):
    cfg = ServeConfig(workdir=tmp_path / "work", host="0.0.0.0", preset="small")
    assert cfg.token and len(cfg.token) >= 32  # generated: the bind is not local
    app = create_app(cfg)
    requests = _every_request(app)
    assert len(requests) > 20
    with TestClient(app, base_url="http://192.0.2.7:8000", raise_server_exceptions=False) as c:
        for method, path in requests:
            for headers in ({}, {"X-FabScan-Token": "wrong"}, {"Authorization": "Bearer " + cfg.token[:-1]}):
                r = c.request(method, path, headers={**POST, **headers})
                assert "token" in _one_line_json(r, 401), (method, path)
        for path in ("/ws/events", "/ws/preview", "/ws/events?token=nope"):
            with pytest.raises(WebSocketDisconnect) as e:
                with c.websocket_connect(path):
                    pass
            assert e.value.code == 1008
        # with the token, in any of its forms, the same requests are served
        assert c.get(f"/api/status?token={cfg.token}").status_code == 200
        assert c.get("/api/status", headers={"Authorization": f"Bearer {cfg.token}"}).status_code == 200
        c.cookies.clear()
        r = c.get(f"/?token={cfg.token}")
        assert r.status_code == 200 and "fabscan_token" in r.headers.get("set-cookie", "")
        assert c.get("/static/app.js").status_code == 200  # the cookie the page load set
        c.cookies.clear()
        assert c.get("/static/app.js").status_code == 401
        with c.websocket_connect(f"/ws/events?token={cfg.token}") as ws:
            assert json.loads(ws.receive_text())["type"] == "job"


def test_a_real_server_with_a_token_refuses_every_request_without_it(tmp_path):
    import httpx2 as httpx
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    from fabscan.serve.server import BackgroundServer

    cfg = ServeConfig(workdir=tmp_path / "work", port=0, preset="small", token="s3cret-token-for-this-test-only")
    with BackgroundServer(cfg) as srv:
        paths = [p for m, p in _every_request(srv.app) if m == "GET"]
        with httpx.Client(base_url=srv.base) as h:
            served = [p for p in paths if h.get(p).status_code != 401]
            assert not served
            assert h.get("/api/status", params={"token": cfg.token}).status_code == 200
        for path in ("/ws/events", "/ws/preview"):
            with pytest.raises(InvalidStatus) as e:
                connect(f"ws://127.0.0.1:{srv.port}{path}", open_timeout=5).close()
            assert e.value.response.status_code == 403
        with connect(f"ws://127.0.0.1:{srv.port}/ws/events?token={cfg.token}", open_timeout=5) as ws:
            assert json.loads(ws.recv(timeout=5))["type"] == "job"


def test_a_local_bind_answers_only_to_localhost_and_to_the_page(client):
    assert client.get("/api/status").status_code == 200
    r = client.get("/api/status", headers={"Host": "attacker.example:8000"})  # DNS rebinding
    assert "localhost" in _one_line_json(r, 403)
    assert "X-FabScan" in _one_line_json(client.post("/api/device", json={"laser": True}), 403)
    r = client.post("/api/device", json={"laser": True}, headers={**POST, "Origin": "http://attacker.example"})
    assert "origin" in _one_line_json(r, 403)
    with pytest.raises(WebSocketDisconnect):
        with client.websocket_connect("/ws/events", headers={"Origin": "http://attacker.example", **WS}):
            pass
    r = client.post("/api/device", json={"laser": True}, headers={**POST, "Origin": LOCAL})
    assert r.status_code == 200 and r.json()["laser_on"] is True


# ---------------------------------------------------------------- paths

def test_no_request_reaches_a_path_outside_the_work_folder(client, tmp_path):
    work = tmp_path / "work"
    secret = tmp_path / "secret.txt"
    secret.write_text("not for the web")
    (work / "calibration").mkdir(parents=True, exist_ok=True)
    (work / "calibration" / "ok.txt").write_text("fine")
    (work / "link").symlink_to(tmp_path)  # a link inside that leads out
    (work / "scans").mkdir(exist_ok=True)
    (work / "scans" / "out").symlink_to(tmp_path)
    assert client.get("/files/calibration/ok.txt").text == "fine"
    for path in ("/files/..%2fsecret.txt", "/files/%2e%2e/secret.txt", "/files/calibration/..%2f..%2fsecret.txt",
                 "/files/%2Ftmp%2Fsecret.txt", "/files/link/secret.txt", "/files/link%2fsecret.txt",
                 "/files/calibration%5c..%5c..%5csecret.txt", "/files/ok.txt%00.png", "/files/C:%2fwindows",
                 "/api/scans/..%2f..%2fsecret/points.bin", "/api/scans/out/download/ply", "/api/scans/..",
                 "/api/scans/%2e%2e%2f%2e%2e/download/stl", "/static/..%2f..%2fcalib%2ferrors.py",
                 "/static/%2e%2e/app.py", "/static/vendor/..%2f..%2f..%2fserve%2fapp.py"):
        r = client.get(path)
        assert r.status_code in (403, 404), (path, r.status_code)
        assert "not for the web" not in r.text
        _one_line_json(r, r.status_code)
    wf = WorkFolder(work)
    for bad in ("../secret.txt", "/etc/passwd", "a/../../x", "link/secret.txt", "x\x00y", "a\\..\\b"):
        with pytest.raises(OutsideWorkFolder):
            wf.resolve(bad)
    with pytest.raises(OutsideWorkFolder):
        wf.scan_dir("../x")
    assert wf.resolve("scans/a/b.ply") == work.resolve() / "scans" / "a" / "b.ply"


# ---------------------------------------------------------------- uploads and errors

def test_uploads_are_size_limited_and_checked(client):
    big = b"#" * (2 << 20)
    assert "limit" in _one_line_json(client.post("/api/upload/reference?name=big.toml", content=big, headers=POST), 413)

    def chunks():  # no Content-Length: counted as it is read
        for _ in range(40):
            yield b"#" * 65536

    r = client.post("/api/upload/reference?name=big.toml", content=chunks(), headers=POST)
    assert "limit" in _one_line_json(r, 413)
    r = client.post("/api/upload/reference?name=cone2.toml", content=CONE.encode(), headers=POST)
    assert r.status_code == 200 and r.json() == {"reference": "uploaded:cone2", "type": "truncated_cone"}
    refs = [x["name"] for x in client.get("/api/status").json()["references"]]
    assert "uploaded:cone2" in refs and "cone" in refs
    _one_line_json(client.post("/api/upload/reference?name=bad.toml", content=b"type = 'pyramid'", headers=POST), 400)
    _one_line_json(client.post("/api/upload/reference?name=../evil.toml", content=CONE.encode(), headers=POST), 400)
    _one_line_json(client.post("/api/upload/calibration?source=horus", content=b"{not json", headers=POST), 400)


def test_every_error_is_a_one_line_json_message(client):
    app = client.app

    @app.get("/api/test-bug")
    async def bug():
        raise RuntimeError("a bug\nwith lines")

    assert "internal error (RuntimeError)" in _one_line_json(client.get("/api/test-bug"), 500)
    _one_line_json(client.get("/no/such/page"), 404)
    _one_line_json(client.post("/api/calibrate/elbow", headers=POST), 400)
    _one_line_json(client.post("/api/scan", content=b"{nope", headers={**POST, "Content-Type": "application/json"}), 422)
    _one_line_json(client.post("/api/scan", json={"positions": "many"}, headers=POST), 422)
    _one_line_json(client.post("/api/scan", json={"bogus": 1}, headers=POST), 422)
    assert "calibrate" in _one_line_json(client.post("/api/scan", json={}, headers=POST), 400)
    assert "camera first" in _one_line_json(client.post("/api/calibrate/laser", headers=POST), 400)
    _one_line_json(client.post("/api/job/99/pause", headers=POST), 400)
    _one_line_json(client.get("/api/scans/nothing"), 404)
    _one_line_json(client.get("/api/scans/nothing/download/exe"), 400)
    _one_line_json(client.post("/api/device", json={"light": 999}, headers=POST), 400)
    _one_line_json(client.post("/api/scans/nothing/accuracy", json={"reference": "../../etc"}, headers=POST), 400)


# ---------------------------------------------------------------- jobs

def test_one_device_job_at_a_time_with_pause_resume_and_cancel(client):
    r = client.post("/api/calibrate/camera", headers=POST)
    assert r.status_code == 200
    job = r.json()
    assert job["state"] == "running" and job["title"] == "calibrate camera"
    msg = _one_line_json(client.post("/api/calibrate/camera", headers=POST), 409)
    assert "calibrate camera" in msg and "busy" in msg
    assert "busy" in _one_line_json(client.post("/api/upload/calibration?source=horus", content=b"{}", headers=POST), 409)
    assert "busy" in _one_line_json(client.post("/api/device", json={"laser": True}, headers=POST), 400)
    _wait(client, lambda j: j["done"] >= 2)
    job = client.post(f"/api/job/{job['id']}/pause", headers=POST).json()
    assert job["state"] == "paused"
    time.sleep(0.5)
    frozen = client.get("/api/job").json()["job"]["done"]
    time.sleep(1.0)
    assert client.get("/api/job").json()["job"]["done"] == frozen  # no frame while paused
    client.post(f"/api/job/{job['id']}/resume", headers=POST)
    _wait(client, lambda j: j["done"] > frozen)
    client.post(f"/api/job/{job['id']}/cancel", headers=POST)
    end = _wait(client, lambda j: j["state"] != "running", timeout=30)
    assert end["state"] == "cancelled"
    assert "already" in _one_line_json(client.post(f"/api/job/{job['id']}/resume", headers=POST), 400)
    # the capture kept what it took: a valid, shorter capture
    cap = json.loads((Path(client.app.state.work.root) / "captures" / "camera" / "capture.json").read_text())
    assert 2 <= len(cap["frames"]) < 24
    assert not client.get("/api/status").json()["calibration"]["camera"]["done"]


def test_the_events_socket_reports_the_job(client):
    with client.websocket_connect("/ws/events", headers=WS) as ws:
        assert json.loads(ws.receive_text()) == {"type": "job", "job": None}
        job = client.post("/api/calibrate/camera", headers=POST).json()
        seen = []
        while not seen or seen[-1]["done"] < 2:
            m = json.loads(ws.receive_text())
            seen.append(m["job"])
        assert all(j["id"] == job["id"] for j in seen)
        client.post(f"/api/job/{job['id']}/cancel", headers=POST)
    _wait(client, lambda j: j["state"] != "running", timeout=30)


def test_the_preview_shows_the_board_and_the_laser_line(client):
    import struct

    client.post("/api/device", json={"board_on_table": True, "laser": True, "light": 120}, headers=POST)
    with client.websocket_connect("/ws/preview", headers=WS) as ws:
        for _ in range(30):
            buf = ws.receive_bytes()
            n = struct.unpack("<I", buf[:4])[0]
            meta = json.loads(buf[4:4 + n])
            if meta["board_found"] and meta["laser"]:
                break
    assert buf[4 + n:4 + n + 2] == b"\xff\xd8"  # a JPEG
    assert (meta["width"], meta["height"]) == (640, 480)
    assert len(meta["corners"]) == 54  # the simulator's 9x6 board
    xs = [p[0] for p in meta["corners"]]
    assert 0 < min(xs) < max(xs) < 640
    assert len(meta["laser"]) > 50


# ---------------------------------------------------------------- the page's files

def test_the_page_fetches_nothing_from_elsewhere_and_three_is_the_vendored_build():
    for name in ("index.html", "app.js", "viewer.js", "style.css"):
        text = (STATIC / name).read_text()
        assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}/", text, re.I), name
    manifest = json.loads((STATIC / "vendor" / "MANIFEST.json").read_text())
    assert manifest["package"] == "three"
    for file, digest in manifest["files"].items():
        assert hashlib.sha256((STATIC / "vendor" / file).read_bytes()).hexdigest() == digest, file
    assert "from\"./three.core.min.js\"" in (STATIC / "vendor" / "three.module.min.js").read_text()


def test_the_command_refuses_bad_options_in_one_line(capsys):
    import socket

    from fabscan.cli import main

    assert main(["serve", "--device", "usb"]) == 2
    assert capsys.readouterr().err.strip().count("\n") == 0
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert main(["serve", "--port", str(port), "--workdir", "/tmp/fabscan-serve-test-unused"]) == 2
    err = capsys.readouterr().err.strip()
    assert "cannot listen" in err and err.count("\n") == 0
