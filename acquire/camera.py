"""The scanner's camera over OpenCV's ``VideoCapture`` (V4L2 on Linux), with settled frames.

:class:`OpenCVCamera` opens a webcam (an index or a device path) or a video file, asks for a
resolution, a fixed exposure and auto white balance and autofocus off, and reads back every
property it set: what the camera refused is listed in :meth:`OpenCVCamera.info` (webcams
differ widely in what they let a program change). After the scanner's state changes
(:meth:`OpenCVCamera.invalidate`), :meth:`OpenCVCamera.grab` first drops the frames a V4L2
driver may still hold from before, then reads until two consecutive frames agree
(:func:`frame_change` below ``settle_threshold``), at most ``settle_max_frames``.

The capture object is injectable: anything with ``VideoCapture``'s ``read``/``set``/``get``/
``isOpened``/``release`` will do (tests use the simulated scanner's renderer). Frames are
uint8 BGR (H,W,3); grey sources are expanded to BGR.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any, Protocol

import cv2
import numpy as np

from calib.errors import FabScanError


class CameraError(FabScanError):
    """The camera cannot be opened or stopped delivering frames; the message is one line."""


class VideoSource(Protocol):
    """What :class:`OpenCVCamera` needs of a ``cv2.VideoCapture``."""

    def read(self) -> tuple[bool, np.ndarray | None]: ...
    def set(self, prop: int, value: float) -> bool: ...
    def get(self, prop: int) -> float: ...
    def isOpened(self) -> bool: ...
    def release(self) -> None: ...


def open_video_capture(source: int | str) -> VideoSource:
    """``cv2.VideoCapture`` of a camera index, a ``/dev/video*`` path (both V4L2 on Linux) or a file."""
    is_device = isinstance(source, int) or str(source).startswith("/dev/video")
    if is_device and sys.platform.startswith("linux"):
        return cv2.VideoCapture(source, cv2.CAP_V4L2)
    return cv2.VideoCapture(source)


def parse_camera_source(text: str) -> int | str:
    """``--camera`` text: a number is a camera index, anything else a device path or a file."""
    text = text.strip()
    return int(text) if text.isdigit() else text


def frame_change(a: np.ndarray, b: np.ndarray, block: int = 16) -> float:
    """How much two frames differ (DN): the largest change of a ``block``-px block's mean, any channel.

    Averaging over a block cancels sensor noise (by ``block`` times), while a thin laser line
    switching on or a turning table still moves the mean of the blocks it crosses. The block
    means are rounded to whole DN (cheap on full frames), so the result is within 1 DN.
    ``a``, ``b``: uint8 images of the same shape, grey (H,W) or BGR (H,W,3).
    """
    if a.shape != b.shape:
        return float("inf")
    h, w = a.shape[:2]
    size = (max(1, w // block), max(1, h // block))
    ma = cv2.resize(a, size, interpolation=cv2.INTER_AREA).astype(np.int16)
    mb = cv2.resize(b, size, interpolation=cv2.INTER_AREA).astype(np.int16)
    return float(np.abs(ma - mb).max())


# The properties set on open: name, OpenCV id. Values are read back; a different value is a refusal.
_PROPS = {
    "width": cv2.CAP_PROP_FRAME_WIDTH,
    "height": cv2.CAP_PROP_FRAME_HEIGHT,
    "buffer_size": cv2.CAP_PROP_BUFFERSIZE,
    "auto_exposure": cv2.CAP_PROP_AUTO_EXPOSURE,
    "exposure": cv2.CAP_PROP_EXPOSURE,
    "auto_white_balance": cv2.CAP_PROP_AUTO_WB,
    "autofocus": cv2.CAP_PROP_AUTOFOCUS,
    "focus": cv2.CAP_PROP_FOCUS,
}
# V4L2's exposure modes through OpenCV: 1 manual (3 aperture priority); older OpenCV builds
# map them to 0.25 and 0.75.
_MANUAL_EXPOSURE = (1.0, 0.25)


class OpenCVCamera:
    """A webcam (or video file) through OpenCV, giving settled uint8 BGR frames.

    ``source``: camera index, device path or file (see :func:`open_video_capture`), or an already
    opened :class:`VideoSource`. ``size`` ``(w, h)`` px to ask for (None: the camera's own).
    ``exposure``: a fixed exposure in the driver's units (V4L2: 100 us); None locks the
    exposure the camera's automatic settled on after ``warmup_frames``. ``focus``: a fixed focus
    (driver units), None leaves it where autofocus left it. ``settle_threshold`` (DN, see
    :func:`frame_change`) and ``settle_max_frames`` bound the wait for a stable image after a
    change; ``flush_frames`` are dropped first (None: the driver's buffer count, 4 if unknown).

    Raises :class:`CameraError` when the camera does not open or gives no frame.
    """

    def __init__(
        self,
        source: int | str | VideoSource = 0,
        size: tuple[int, int] | None = (1280, 960),
        exposure: float | None = None,
        focus: float | None = None,
        settle_threshold: float = 3.0,
        settle_max_frames: int = 30,
        flush_frames: int | None = None,
        warmup_frames: int = 10,
        opener: Callable[[int | str], VideoSource] | None = None,
    ) -> None:
        self.settle_threshold = float(settle_threshold)
        self.settle_max_frames = max(2, int(settle_max_frames))
        if isinstance(source, (int, str)):
            self.source = str(source)
            self._cap = (opener or open_video_capture)(source)
        else:
            self.source = type(source).__name__
            self._cap = source
        if self._cap is None or not self._cap.isOpened():
            raise CameraError(f"cannot open camera {self.source}")
        #: what was asked of the camera and what it reported back, per property
        self.settings: dict[str, dict[str, float]] = {}
        #: the properties the camera did not take (see :meth:`info`)
        self.refused: list[str] = []
        #: grabs that reached ``settle_max_frames`` without two agreeing frames
        self.unsettled = 0
        self.frames_read = 0
        self._changed = True

        if size is not None:
            self._ask("width", size[0])
            self._ask("height", size[1])
        buffers = self._ask("buffer_size", 1)
        if flush_frames is None:
            flush_frames = int(buffers) if buffers is not None and buffers >= 1 else 4
        self.flush_frames = max(0, int(flush_frames))
        self._ask("auto_white_balance", 0)
        self._ask("autofocus", 0)
        if focus is not None:
            self._ask("focus", focus)

        first = self._read()
        if exposure is None:
            for _ in range(max(0, warmup_frames)):  # let the automatic exposure settle, then keep it
                first = self._read()
            exposure = self._cap.get(cv2.CAP_PROP_EXPOSURE)
            self.exposure_mode = "locked from auto"
        else:
            self.exposure_mode = "fixed"
        manual = False
        for mode in _MANUAL_EXPOSURE:
            if self._cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, mode) and self._cap.get(cv2.CAP_PROP_AUTO_EXPOSURE) == mode:
                self.settings["auto_exposure"] = {"asked": mode, "got": mode}
                manual = True
                break
        if not manual:
            self._refuse("auto_exposure", _MANUAL_EXPOSURE[0], self._cap.get(cv2.CAP_PROP_AUTO_EXPOSURE))
            self.exposure_mode = "automatic (the camera refused manual exposure)"
        self.exposure = self._ask("exposure", float(exposure)) if exposure else None

        first = self._read()
        h, w = first.shape[:2]
        self.image_size = (int(w), int(h))
        asked_size = size is not None and self.image_size != tuple(size)
        if asked_size and not any(r.startswith(("width", "height")) for r in self.refused):
            self.refused.append(f"size {size[0]}x{size[1]} (delivers {w}x{h})")

    # ---- properties ----

    def _ask(self, name: str, value: float) -> float | None:
        """Set a property, read it back; a refusal (set fails or reads back otherwise) is recorded."""
        prop = _PROPS[name]
        ok = bool(self._cap.set(prop, float(value)))
        got = float(self._cap.get(prop))
        self.settings[name] = {"asked": float(value), "got": got}
        if not ok or abs(got - float(value)) > 1e-6 * max(1.0, abs(float(value))):
            self._refuse(name, value, got)
        return got

    def _refuse(self, name: str, asked: float, got: float) -> None:
        self.refused.append(f"{name} (asked {asked:g}, got {got:g})")

    # ---- frames ----

    def _read(self) -> np.ndarray:
        ok, frame = self._cap.read()
        if not ok or frame is None:
            raise CameraError(f"camera {self.source} gave no frame")
        self.frames_read += 1
        frame = np.asarray(frame)
        if frame.dtype != np.uint8:
            frame = cv2.convertScaleAbs(frame)
        if frame.ndim == 2:
            frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
        elif frame.shape[2] == 4:
            frame = cv2.cvtColor(frame, cv2.COLOR_BGRA2BGR)
        return frame

    def set_exposure(self, exposure: float) -> float | None:
        """Fix the exposure (driver units) from now on; what the camera reports back. The next grab settles."""
        self.exposure = self._ask("exposure", float(exposure))
        self.exposure_mode = "fixed"
        self._changed = True
        return self.exposure

    def invalidate(self) -> None:
        """Tell the camera the scene changed (a move, a laser or the light): the next grab settles."""
        self._changed = True

    def grab(self) -> np.ndarray:
        """A frame of the scene as it is now: uint8 BGR (H,W,3).

        After :meth:`invalidate`: drops ``flush_frames``, then reads until two consecutive frames
        differ by less than ``settle_threshold`` (or ``settle_max_frames`` were read) and returns
        the last. Otherwise one fresh frame.
        """
        if not self._changed:
            return self._read()
        for _ in range(self.flush_frames):
            self._read()
        previous = self._read()
        for _ in range(self.settle_max_frames - 1):
            frame = self._read()
            if frame_change(previous, frame) < self.settle_threshold:
                break
            previous = frame
        else:
            self.unsettled += 1
        self._changed = False
        return frame

    def info(self) -> dict[str, Any]:
        """What ``capture.json``'s ``device`` records of the camera (and what it refused)."""
        w, h = self.image_size
        return {
            "camera": f"{self.source} {w}x{h}",
            "camera_source": self.source,
            "exposure": f"{self.exposure:g} ({self.exposure_mode})" if self.exposure is not None
            else self.exposure_mode,
            "camera_settings": self.settings,
            "camera_refused": list(self.refused),
        }

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
