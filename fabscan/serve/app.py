"""The web app of ``fabscan serve``: routes over :mod:`fabscan.serve.flows` (thin: check, call, answer JSON).

:func:`create_app` builds it from a :class:`ServeConfig`. Pages and scripts come from ``static/`` (three.js
vendored there, nothing fetched from elsewhere); the API under ``/api``; the work folder's files under
``/files/PATH`` (only inside it); two WebSockets: ``/ws/preview`` (camera frames with their overlays) and
``/ws/events`` (the job's progress as JSON, and the growing cloud of a scan as binary messages). Binary
formats: :func:`pack_cloud`, :func:`pack_mesh`, :func:`pack_frame` (docs/serve.md). Every error is
``{"error": "one line"}`` with a 4xx status (5xx for a bug, whose traceback goes to the server's log only).
"""

from __future__ import annotations

import asyncio
import json
import logging
import struct
import time
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import FastAPI, Request, WebSocket, WebSocketDisconnect
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from calib.errors import FabScanError
from fabscan.serve.device import ServeDevice
from fabscan.serve.flows import RESOLUTIONS, Flows, cloud_arrays, mesh_arrays
from fabscan.serve.jobs import Busy, JobRunner
from fabscan.serve.security import Guard, is_local, new_token
from fabscan.serve.workfolder import OutsideWorkFolder, WorkFolder

log = logging.getLogger("fabscan.serve")
STATIC = Path(__file__).resolve().parent / "static"
MAX_VIEW_POINTS = 400_000
EVENTS_PERIOD_S = 0.1
CLOUD_PERIOD_S = 0.12  # the growing cloud at most this often (about 8 a second)
DOWNLOADS = {"ply": ("points.ply", "application/octet-stream"), "stl": ("mesh.stl", "model/stl"),
             "obj": ("mesh.obj", "model/obj")}


@dataclass
class ServeConfig:
    """How ``fabscan serve`` runs: the work folder, the device (``sim`` or ``serial[:PORT]``, ``camera``,
    the simulator's ``scene``/``preset``/``seed``, a real camera's ``size`` and the calibration ``board``), where it listens, the token
    (None: generated when the bind is not local, none on a local one), the largest request body (bytes) and
    the points a live cloud shows at most."""

    workdir: Path
    device: str = "sim"
    camera: str | None = None
    host: str = "127.0.0.1"
    port: int = 8000
    token: str | None = None
    scene: Path | None = None
    preset: str = "full"
    seed: int = 0
    board: str | None = None
    size: tuple[int, int] | None = None
    max_body: int = 1 << 20
    live_points: int = 60_000

    def __post_init__(self) -> None:
        if self.token is None and not is_local(self.host):
            self.token = new_token()


def pack_cloud(positions: np.ndarray, colours: np.ndarray | None) -> bytes:
    """``FSP1``, uint32 count, uint32 flags (1: colours), float32 (N,3) mm, then uint8 (N,3) RGB; little-endian."""
    pos = np.ascontiguousarray(positions, "<f4").reshape(-1, 3)
    flags = 1 if colours is not None else 0
    parts = [b"FSP1", struct.pack("<II", len(pos), flags), pos.tobytes()]
    if colours is not None:
        parts.append(np.ascontiguousarray(colours, np.uint8).reshape(-1, 3).tobytes())
    return b"".join(parts)


def pack_mesh(vertices: np.ndarray, faces: np.ndarray, colours: np.ndarray | None) -> bytes:
    """``FSM1``, uint32 vertices, uint32 faces, uint32 flags (1: colours), float32 (V,3) mm, uint32 (F,3),
    then uint8 (V,3) RGB; little-endian."""
    v = np.ascontiguousarray(vertices, "<f4").reshape(-1, 3)
    f = np.ascontiguousarray(faces, "<u4").reshape(-1, 3)
    flags = 1 if colours is not None else 0
    parts = [b"FSM1", struct.pack("<III", len(v), len(f), flags), v.tobytes(), f.tobytes()]
    if colours is not None:
        parts.append(np.ascontiguousarray(colours, np.uint8).reshape(-1, 3).tobytes())
    return b"".join(parts)


def pack_frame(jpeg: bytes, meta: dict[str, Any]) -> bytes:
    """A preview frame: uint32 length of the JSON ``meta`` (overlays, size, caption), the JSON, the JPEG."""
    m = json.dumps(meta, separators=(",", ":")).encode()
    return struct.pack("<I", len(m)) + m + jpeg


class DeviceSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")
    laser: bool | None = None
    light: int | None = None
    exposure: float | None = None
    board_on_table: bool | None = None
    overlay_corners: bool | None = None
    overlay_laser: bool | None = None


class CalibrateRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    board: str | None = None


class ScanRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    resolution: str | None = None
    positions: int | None = None
    name: str | None = None
    reference: str | None = None


class AccuracyRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    reference: str


def create_app(config: ServeConfig) -> FastAPI:
    """The app for ``config`` (see the module docstring); its ``state`` holds ``work``, ``device``, ``runner``,
    ``flows`` and ``config``."""
    work = WorkFolder(config.workdir)
    device = ServeDevice(config.device, config.camera, scene=config.scene, preset=config.preset, seed=config.seed,
                         board=config.board, size=config.size)
    runner = JobRunner()
    flows = Flows(work, device, runner)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        yield
        job = runner.current
        if job is not None:
            job.cancel()
            await run_in_threadpool(runner.wait, 30.0)
        await run_in_threadpool(device.close)

    app = FastAPI(title="fabscan serve", docs_url=None, redoc_url=None, openapi_url=None, lifespan=lifespan)
    app.state.work, app.state.device, app.state.runner, app.state.flows = work, device, runner, flows
    app.state.config = config
    app.add_middleware(Guard, token=config.token, local=is_local(config.host), max_body=config.max_body)

    # ---------------------------------------------------------------- errors: JSON, one line
    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):
        msg = exc.detail if isinstance(exc.detail, str) else "error"
        if exc.status_code == 404 and msg == "Not Found":
            msg = f"there is nothing at {request.url.path[:120]}"
        return JSONResponse({"error": msg}, status_code=exc.status_code)

    @app.exception_handler(RequestValidationError)
    async def bad_request(request: Request, exc: RequestValidationError):
        errs = exc.errors()
        first = errs[0] if errs else {}
        where = ".".join(str(p) for p in first.get("loc", ()) if p != "body")
        return JSONResponse({"error": f"bad request: {where or 'body'}: {first.get('msg', 'invalid')}"},
                            status_code=422)

    @app.exception_handler(FabScanError)
    async def user_error(request: Request, exc: FabScanError):
        status = 409 if isinstance(exc, Busy) else 403 if isinstance(exc, OutsideWorkFolder) else 400
        return JSONResponse({"error": str(exc).splitlines()[0] if str(exc) else type(exc).__name__},
                            status_code=status)

    @app.exception_handler(Exception)
    async def bug(request: Request, exc: Exception):
        log.exception("request %s %s failed", request.method, request.url.path)
        return JSONResponse({"error": f"internal error ({type(exc).__name__}); the server's log has the details"},
                            status_code=500)

    # ---------------------------------------------------------------- pages
    @app.get("/", include_in_schema=False)
    async def index():
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})

    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/files/{path:path}")
    async def files(path: str):
        p = work.resolve(path)
        if not p.is_file():
            raise StarletteHTTPException(404, f"no file '{path[:120]}' in the work folder")
        # files written by the toolkit (plots, accuracy.html): shown, never run with this page's rights
        return FileResponse(p, headers={"Content-Security-Policy": "sandbox", "X-Content-Type-Options": "nosniff"})

    # ---------------------------------------------------------------- status and device
    def status() -> dict[str, Any]:
        job = runner.current or runner.latest
        return {"device": device.status(), "calibration": flows.calibration_status(),
                "job": None if job is None else job.snapshot(), "workdir": str(work.root),
                "token_required": config.token is not None, "resolutions": list(RESOLUTIONS),
                "references": flows.references(), "limits": {"upload_bytes": config.max_body}}

    @app.get("/api/status")
    async def api_status():
        return await run_in_threadpool(status)

    @app.post("/api/device")
    async def api_device(s: DeviceSettings):
        await run_in_threadpool(lambda: device.settings(**s.model_dump()))
        return await run_in_threadpool(device.status)

    # ---------------------------------------------------------------- jobs
    @app.post("/api/calibrate/{step}")
    async def api_calibrate(step: str, body: CalibrateRequest | None = None):
        job = await run_in_threadpool(flows.calibrate, step, body.board if body else None)
        return job.snapshot()

    @app.post("/api/scan")
    async def api_scan(body: ScanRequest):
        job = await run_in_threadpool(flows.scan, body.resolution, body.positions, body.name, body.reference)
        return job.snapshot()

    @app.get("/api/job")
    async def api_job():
        job = runner.current or runner.latest
        return {"job": None if job is None else job.snapshot()}

    @app.post("/api/job/{job_id}/{action}")
    async def api_job_action(job_id: int, action: str):
        job = runner.get(job_id)
        actions = {"pause": job.pause, "resume": job.resume, "cancel": job.cancel, "continue": job.answer}
        if action not in actions:
            raise FabScanError(f"'{action[:40]}' is not one of {', '.join(actions)}")
        if not job.active:
            raise FabScanError(f"job {job_id} ({job.title}) is {job.state} already")
        actions[action]()
        return job.snapshot()

    # ---------------------------------------------------------------- results
    @app.get("/api/scans")
    async def api_scans():
        return {"scans": await run_in_threadpool(work.list_scans)}

    @app.get("/api/scans/{name}")
    async def api_scan_summary(name: str):
        d = work.scan_dir(name)
        if not d.is_dir():
            raise StarletteHTTPException(404, f"there is no scan '{name[:80]}'")
        return await run_in_threadpool(work.scan_summary, name)

    @app.delete("/api/scans/{name}")
    async def api_scan_delete(name: str):
        import shutil

        d = work.scan_dir(name)
        job = runner.current
        if job is not None and (job.result or {}).get("scan") == name:
            raise Busy(f"scan '{name}' is being taken: cancel it first")
        if not d.is_dir():
            raise StarletteHTTPException(404, f"there is no scan '{name[:80]}'")
        await run_in_threadpool(shutil.rmtree, d)
        return {"deleted": name}

    def _scan_file(name: str, rel: str) -> Path:
        p = work.scan_dir(name) / rel
        if not p.is_file():
            raise StarletteHTTPException(404, f"scan '{name[:80]}' has no {Path(rel).name}")
        return p

    @app.get("/api/scans/{name}/points.bin")
    async def api_points(name: str):
        p = _scan_file(name, "reconstruction/points.ply")
        pos, col = await run_in_threadpool(cloud_arrays, p, MAX_VIEW_POINTS)
        return Response(pack_cloud(pos, col), media_type="application/octet-stream")

    @app.get("/api/scans/{name}/mesh.bin")
    async def api_mesh(name: str):
        p = _scan_file(name, "reconstruction/mesh.stl")
        v, f, c = await run_in_threadpool(mesh_arrays, p, work.scan_dir(name) / "reconstruction" / "points.ply")
        return Response(pack_mesh(v, f, c), media_type="application/octet-stream")

    @app.get("/api/scans/{name}/download/{fmt}")
    async def api_download(name: str, fmt: str):
        if fmt not in DOWNLOADS:
            raise FabScanError(f"download format '{fmt[:20]}' is not one of {', '.join(DOWNLOADS)}")
        file, media = DOWNLOADS[fmt]
        if fmt == "obj":
            stl = _scan_file(name, "reconstruction/mesh.stl")
            obj = stl.with_name(file)
            if not obj.is_file() or obj.stat().st_mtime < stl.stat().st_mtime:
                await run_in_threadpool(_stl_to_obj, stl, obj)
        p = _scan_file(name, f"reconstruction/{file}")
        return FileResponse(p, media_type=media, filename=f"{name}-{file}")

    @app.post("/api/scans/{name}/accuracy")
    async def api_accuracy(name: str, body: AccuracyRequest):
        job = await run_in_threadpool(flows.accuracy, name, body.reference)
        return job.snapshot()

    # ---------------------------------------------------------------- uploads (raw bodies, size-limited)
    @app.post("/api/upload/reference")
    async def api_upload_reference(request: Request, name: str):
        from fabscan.serve.workfolder import NAME_RE

        stem = name[:-5] if name.endswith(".toml") else name
        if not NAME_RE.match(stem):
            raise FabScanError(f"'{name[:80]}' is not a file name for a reference object (letters, digits, . _ -)")
        body = await request.body()
        return await run_in_threadpool(_save_reference, work, stem, body)

    @app.post("/api/upload/calibration")
    async def api_upload_calibration(request: Request, source: str):
        if source not in ("horus", "fabscanpi"):
            raise FabScanError(f"calibration source '{source[:40]}' is not one of horus, fabscanpi")
        if runner.current is not None:
            raise Busy("the scanner is busy with a job: import the calibration when it is done")
        body = await request.body()
        return await run_in_threadpool(_import_calibration, work, flows, source, body)

    # ---------------------------------------------------------------- WebSockets
    @app.websocket("/ws/preview")
    async def ws_preview(ws: WebSocket):
        await ws.accept()
        device.watch()
        seq = 0
        closed = asyncio.Event()

        async def reader():
            try:
                while True:
                    await ws.receive_text()
            except (WebSocketDisconnect, RuntimeError):
                closed.set()

        task = asyncio.create_task(reader())
        try:
            while not closed.is_set():
                frame = await run_in_threadpool(device.latest, seq, 0.5)
                if frame is None:
                    continue
                seq, jpeg, meta = frame
                await ws.send_bytes(pack_frame(jpeg, meta))
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            task.cancel()
            device.unwatch()

    @app.websocket("/ws/events")
    async def ws_events(ws: WebSocket):
        await ws.accept()
        closed = asyncio.Event()

        async def reader():
            try:
                while True:
                    await ws.receive_text()
            except (WebSocketDisconnect, RuntimeError):
                closed.set()

        task = asyncio.create_task(reader())
        version, sent_points, last_cloud = -1, -1, 0.0
        try:
            while not closed.is_set():
                job = runner.current or runner.latest
                if runner.version != version:
                    version = runner.version
                    await ws.send_text(json.dumps({"type": "job", "job": None if job is None else job.snapshot()}))
                live = None if job is None else job.live
                rec = None if live is None else live.reconstruction
                now = time.monotonic()
                if rec is not None and live.points != sent_points and now - last_cloud >= CLOUD_PERIOD_S:
                    sent_points, last_cloud = live.points, now
                    pos, col = await run_in_threadpool(rec.points_so_far, config.live_points)
                    await ws.send_bytes(pack_cloud(pos, col))
                await asyncio.sleep(EVENTS_PERIOD_S)
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            task.cancel()

    return app


def _stl_to_obj(stl: Path, obj: Path) -> None:
    import trimesh

    from reconstruct.export import write_mesh

    m = trimesh.load(stl, process=False, force="mesh")
    write_mesh(obj, m.vertices, m.faces, fmt="obj", require_closed=False)


def _save_reference(work: WorkFolder, stem: str, body: bytes) -> dict[str, Any]:
    """An uploaded reference object (a ``datasets/objects``-style TOML of a cone, cylinder or sphere), checked
    by the same loader as ``reconstruct accuracy --reference``, kept in ``uploads/``."""
    from reconstruct.accuracy import load_reference

    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError:
        raise FabScanError("the reference object is not a UTF-8 TOML file") from None
    work.uploads.mkdir(parents=True, exist_ok=True)
    tmp = work.uploads / f"{stem}.upload.toml"  # its name is in the loader's messages
    tmp.write_text(text)
    try:
        ref = load_reference(tmp)
        tmp.replace(work.uploads / f"{stem}.toml")
    finally:
        tmp.unlink(missing_ok=True)
    return {"reference": f"uploaded:{stem}", "type": ref.type}


def _import_calibration(work: WorkFolder, flows: Flows, source: str, body: bytes) -> dict[str, Any]:
    """An uploaded Horus/Ciclop or FabScanPi calibration, through ``calibrate import``'s functions, as the work
    folder's calibration (camera model and rig)."""
    from calib.calibration_import import import_calibration, write_imported_calibration

    work.uploads.mkdir(parents=True, exist_ok=True)
    path = work.uploads / f"{source}-calibration.json"
    path.write_bytes(body)
    cal = import_calibration(**{source: path})
    work.calibration.mkdir(parents=True, exist_ok=True)
    written = write_imported_calibration(cal, work.rig, work.camera_model, overwrite=True)
    for name in ("camera-report.json", "laser-report.json", "turntable-report.json"):
        (work.calibration / name).unlink(missing_ok=True)  # they describe the calibration just replaced
    return {"imported": source, "notes": list(cal.notes), "written": [work.relative(p) for p in written],
            "calibration": flows.calibration_status()}
