"""The scanner behind ``fabscan serve``: the simulated FabScan or a real one on a serial port, its live
preview and the overlays drawn over it.

:class:`ServeDevice` owns the device. Between jobs a preview thread grabs frames (only while a page
watches) with the laser, light and exposure the user set, finds the board's corners and the laser line
in them (:func:`preview_overlay`), and keeps the newest as a JPEG. During a job the job drives the device
(:mod:`fabscan.serve.flows`) and its frames become the preview instead (:meth:`ServeDevice.show_job_frame`),
so nothing else touches the device while a capture runs.

Overlay coordinates are image pixels (x right, y down) of the frame they came with.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calib.boards import BoardSpec, parse_board
from calib.errors import FabScanError

log = logging.getLogger("fabscan.serve")

PREVIEW_FPS = 8.0
JOB_PREVIEW_FPS = 5.0
DETECT_EVERY_S = 0.4  # full board detection at most this often (SB/ChArUco take 0.1-1 s a frame)


def preview_overlay(image: np.ndarray, board: BoardSpec | None, laser_colour: str | None,
                    detect_board_now: bool = True) -> dict[str, Any]:
    """What the preview draws over ``image`` (uint8 grey or BGR): ``corners`` [[x, y], ...] px of the board
    (empty when not found or ``board`` is None), ``laser`` [[x, y], ...] px of the stripe centres (every
    other row; empty without ``laser_colour``), and ``board_found``."""
    out: dict[str, Any] = {"corners": [], "laser": [], "board_found": False}
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if board is not None and detect_board_now:
        from calib.detect import DetectorOptions, detect_board

        # a chessboard is ruled out in milliseconds by OpenCV's own quick check before the full detector runs
        maybe = board.type != "chessboard" or bool(cv2.checkChessboard(grey, (board.cols, board.rows)))
        if maybe:
            det = detect_board(grey, board, DetectorOptions(detector="classic" if board.type == "chessboard"
                                                            else "auto"))
            if det.found:
                out["corners"] = np.round(det.points, 1).tolist()
                out["board_found"] = True
    if laser_colour is not None:
        from reconstruct.laser_line import extract_laser_line

        line = extract_laser_line(image, None, colour=laser_colour, candidates=1)
        if len(line.rows):
            pts = np.column_stack([line.cols, line.rows.astype(float)])[::2]
            out["laser"] = np.round(pts, 1).tolist()
    return out


def encode_jpeg(image: np.ndarray, quality: int = 80, max_width: int = 1280) -> bytes:
    """``image`` (uint8 grey or BGR) as JPEG bytes, scaled down to ``max_width`` px if wider."""
    if image.shape[1] > max_width:
        s = max_width / image.shape[1]
        image = cv2.resize(image, (max_width, int(round(image.shape[0] * s))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise FabScanError("could not encode the preview frame")
    return buf.tobytes()


class ServeDevice:
    """The device ``spec`` (``sim`` or ``serial[:PORT]``) with its preview.

    Simulator: ``scene`` (default the cone), ``preset`` (``full`` or ``small``), ``seed``. Real scanner:
    ``camera`` (index or device path), ``board`` (the calibration board, e.g. ``chessboard:9x6:15mm``), ``size``
    (the camera resolution to ask for, default 1280x960).
    ``prompt(message)`` is how a real scanner asks the user to place the board (the running job's
    question on the page). A real scanner is opened on first use; a failure is kept as :attr:`error`
    (one line) and tried again on the next use.
    """

    def __init__(self, spec: str = "sim", camera: str | None = None, *, scene: Path | str | None = None,
                 preset: str = "full", seed: int = 0, board: str | None = None, size: tuple[int, int] | None = None,
                 prompt=None) -> None:
        if not (spec == "sim" or spec == "serial" or spec.startswith("serial:")):
            raise FabScanError(f"device must be sim, serial or serial:PORT, not '{spec}'")
        self.spec = spec
        self.kind = "sim" if spec == "sim" else "serial"
        self.port = spec.partition(":")[2] or None
        self.camera_source = camera
        self.scene, self.preset, self.seed = scene, preset, int(seed)
        self.board_text = board
        self.size = tuple(size) if size is not None else (1280, 960)
        self._board: BoardSpec | None = parse_board(board) if board else None
        self.prompt = prompt
        self.lock = threading.RLock()  # held while the device is driven (preview grab, settings, job)
        self.scanner: Any = None
        self.error: str | None = None
        self.laser_on = False
        self.light = 200
        self.exposure: float | None = None
        self.board_on_table = False  # simulator: the board stands on the turntable in the preview
        self.overlay_corners = True
        self.overlay_laser = True
        self.job_running = False
        self.job_waiting = False  # the job waits for the user (to place the board): the preview runs meanwhile
        self._frame: tuple[int, bytes, dict[str, Any]] | None = None  # (seq, jpeg, meta)
        self._seq = 0
        self._watchers = 0
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_detect = 0.0
        self._corners: list = []
        self._last_job_frame = 0.0

    # ---------------------------------------------------------------- the device
    def open(self) -> Any:
        """The scanner, opened if need be (a one-line FabScanError if it cannot be)."""
        with self.lock:
            if self.scanner is not None:
                return self.scanner
            try:
                if self.kind == "sim":
                    from acquire.sim import SimScanner

                    self.scanner = SimScanner(self.scene, seed=self.seed, preset=self.preset)
                    self.exposure = float(self.scanner.scene.sensor.exposure)
                else:
                    from acquire.hardware import open_scanner

                    self.scanner = open_scanner(self.port, 0 if self.camera_source is None else self.camera_source,
                                                size=self.size, prompt=self._ask)
                    self.exposure = getattr(self.scanner.camera, "exposure", None)
                self.error = None
            except FabScanError as e:
                self.error = str(e)
                raise
            self.scanner.set_light(self.light)
            return self.scanner

    def _ask(self, message: str) -> None:
        if self.prompt is None:
            raise FabScanError(f"the scanner needs the user: {message}")
        self.prompt(message)

    @property
    def board(self) -> BoardSpec | None:
        """The calibration board: the simulator's own, or the one given (``--board`` or the page)."""
        if self._board is not None:
            return self._board
        if self.kind == "sim":
            try:
                return self.open().board_spec
            except FabScanError:
                return None
        return None

    def set_board(self, text: str) -> BoardSpec:
        """Use the board ``text`` (e.g. ``chessboard:9x6:15mm``) from now on."""
        self._board = parse_board(text)
        self.board_text = text
        return self._board

    def laser_colour(self) -> str:
        sc = self.scanner
        lasers = getattr(sc, "lasers", None) or []
        return (lasers[0].colour if lasers and lasers[0].colour else None) or "red"

    def status(self) -> dict[str, Any]:
        """Device status for the page: kind, name, firmware, port, camera, image size, lasers, settings."""
        if self.scanner is None and self.kind == "sim":
            try:
                self.open()
            except FabScanError:
                pass
        d: dict[str, Any] = {"kind": self.kind, "spec": self.spec, "connected": False, "error": self.error,
                             "laser_on": self.laser_on, "light": self.light, "exposure": self.exposure,
                             "board_on_table": self.board_on_table, "job_running": self.job_running,
                             "overlay": {"corners": self.overlay_corners, "laser": self.overlay_laser}}
        board = self._board
        sc = self.scanner
        if sc is not None:
            info = sc.info()
            d.update({"connected": True, "name": info.get("name"), "firmware": info.get("firmware"),
                      "port": info.get("port", "simulated" if self.kind == "sim" else self.port),
                      "camera": info.get("camera"), "image_size": list(sc.image_size),
                      "lasers": [{"id": las.id, "colour": las.colour or "red", "movable": las.movable}
                                 for las in sc.lasers]})
            if self.kind == "sim":
                d.update({"scene": info.get("scene"), "preset": info.get("preset")})
                board = sc.board_spec if board is None else board
        else:
            d.update({"name": "fabscan-serial", "port": self.port or "auto", "camera": self.camera_source or "0"})
        d["board"] = None if board is None else board.label
        return d

    def settings(self, *, laser: bool | None = None, light: int | None = None, exposure: float | None = None,
                 board_on_table: bool | None = None, overlay_corners: bool | None = None,
                 overlay_laser: bool | None = None) -> None:
        """Change what the preview shows; refused (one line) while a job drives the device."""
        if self.job_running and any(v is not None for v in (laser, light, exposure, board_on_table)):
            raise FabScanError("the scanner is busy with a job: its laser, light and exposure are the job's now")
        with self.lock:
            sc = self.open()
            if laser is not None:
                for las in sc.lasers:
                    sc.set_laser(bool(laser) and las.id == sc.lasers[0].id, las.id)
                self.laser_on = bool(laser)
            if light is not None:
                if not 0 <= int(light) <= 255:
                    raise FabScanError(f"light level must be 0..255, got {light}")
                sc.set_light(int(light))
                self.light = int(light)
            if exposure is not None:
                self._set_exposure(sc, float(exposure))
            if board_on_table is not None:
                if self.kind != "sim":
                    raise FabScanError("on a real scanner you place the board yourself")
                sc.mount_board() if board_on_table else sc.remove_board()
                self.board_on_table = bool(board_on_table)
        if overlay_corners is not None:
            self.overlay_corners = bool(overlay_corners)
        if overlay_laser is not None:
            self.overlay_laser = bool(overlay_laser)

    def _set_exposure(self, sc: Any, value: float) -> None:
        if not value > 0:
            raise FabScanError(f"exposure must be positive, got {value:g}")
        if self.kind == "sim":
            if value > 20:
                raise FabScanError(f"the simulator's exposure is a gain of about 1 (0.05 to 20), not {value:g}")
            sc.scene.sensor.exposure = value  # the preview's scanner only: captures use the scene's own
        else:
            setter = getattr(sc.camera, "set_exposure", None)
            if setter is None:
                raise FabScanError("this camera cannot be given an exposure")
            setter(value)
        self.exposure = value

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(2.0)
        with self.lock:
            if self.scanner is not None:
                try:
                    self.scanner.close()
                except Exception:  # closing a device that went away: nothing left to do
                    pass
                self.scanner = None

    # ---------------------------------------------------------------- the preview
    def watch(self) -> None:
        """A page starts watching the preview (starts the preview thread)."""
        with self._cond:
            self._watchers += 1
            if self._thread is None or not self._thread.is_alive():
                self._stop.clear()
                self._thread = threading.Thread(target=self._preview_loop, name="fabscan-preview", daemon=True)
                self._thread.start()

    def unwatch(self) -> None:
        with self._cond:
            self._watchers = max(0, self._watchers - 1)

    def latest(self, after: int, timeout: float) -> tuple[int, bytes, dict[str, Any]] | None:
        """The newest preview frame newer than sequence number ``after`` (waits up to ``timeout`` s)."""
        with self._cond:
            if self._frame is None or self._frame[0] <= after:
                self._cond.wait(timeout)
            f = self._frame
            return f if f is not None and f[0] > after else None

    def _publish(self, jpeg: bytes, meta: dict[str, Any]) -> None:
        with self._cond:
            self._seq += 1
            self._frame = (self._seq, jpeg, meta)
            self._cond.notify_all()

    def _preview_loop(self) -> None:
        period = 1.0 / PREVIEW_FPS
        while not self._stop.is_set():
            with self._cond:
                if self._watchers == 0:
                    self._thread = None
                    return
            t0 = time.monotonic()
            if not self.job_running or self.job_waiting:
                try:
                    self._preview_once()
                except FabScanError as e:
                    self._publish(b"", {"error": str(e), "source": "preview"})
                    self._stop.wait(1.0)
                except Exception:  # a bug in a preview frame must not end the preview: log it, go on
                    log.exception("preview frame failed")
                    self._stop.wait(1.0)
            self._stop.wait(max(0.0, period - (time.monotonic() - t0)))

    def _preview_once(self) -> None:
        with self.lock:
            if self.job_running and not self.job_waiting:
                return
            sc = self.open()
            image = sc.grab()
        now = time.monotonic()
        detect = self.overlay_corners and now - self._last_detect >= DETECT_EVERY_S
        overlay = preview_overlay(image, self.board if self.overlay_corners else None,
                                  self.laser_colour() if self.overlay_laser and self.laser_on else None,
                                  detect_board_now=detect)
        if detect:
            self._last_detect = now
            self._corners = overlay["corners"]
        else:
            overlay["corners"] = self._corners if self.overlay_corners else []
            overlay["board_found"] = bool(overlay["corners"])
        h, w = image.shape[:2]
        self._publish(encode_jpeg(image), {"source": "preview", "width": w, "height": h, **overlay})

    def begin_job(self) -> None:
        """A job drives the device from now on (waits for a preview frame being grabbed)."""
        self.job_running = True
        with self.lock:
            pass

    def end_job(self) -> None:
        self.job_running = False
        self.job_waiting = False

    def wait_for_user(self, ask) -> None:
        """``ask()`` (the job's question to the user) with the live preview running meanwhile, so that the user
        sees the board's corners while placing it; the device is the job's again when it returns."""
        self.job_waiting = True
        try:
            ask()
        finally:
            self.job_waiting = False
            with self.lock:  # a preview grab in progress ends before the job moves the device again
                pass

    def show_job_frame(self, image: np.ndarray, caption: str) -> None:
        """A frame a job has just taken, as the preview (at most :data:`JOB_PREVIEW_FPS` a second)."""
        now = time.monotonic()
        if now - self._last_job_frame < 1.0 / JOB_PREVIEW_FPS or self._watchers == 0:
            return
        self._last_job_frame = now
        h, w = image.shape[:2]
        self._publish(encode_jpeg(image, quality=70), {"source": "job", "caption": caption, "width": w, "height": h,
                                                       "corners": [], "laser": [], "board_found": False})
