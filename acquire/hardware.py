"""The real FabScan: a :class:`acquire.device.Scanner` over the serial firmware and a camera.

:class:`HardwareScanner` joins a :class:`acquire.serial_device.SerialDevice` (the steppers, the
laser, the light) and a camera (:class:`acquire.camera.OpenCVCamera`, or any object with
``image_size``, ``grab()``, ``invalidate()``, ``info()``, ``close()``). The user places the
calibration board when asked (:class:`acquire.device.PromptingBoardHooks`).

Every motion is acknowledged by the firmware before the call returns; laser and light commands
are confirmed by a ping before the next frame (the firmware runs commands in order), and the
camera then settles, so a frame always shows the state the capture records.

Steps across a resume: the firmware counts steps from its own start (a restarted or re-plugged
board starts at 0 again), the capture counts them from the capture's start. On resume
:meth:`HardwareScanner.restore_state` is told where the capture left the motors and keeps the
offset (``capture step = offset + firmware position``); the motors themselves are assumed not
to have moved in between, since a FabScan has no home switch. Each session is logged in
``capture.json``'s ``sessions`` (see :func:`acquire.sequences.run_capture`).

:func:`hardware_capture` is what ``acquire KIND --device serial[:PORT]`` calls.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from acquire.camera import OpenCVCamera, parse_camera_source
from acquire.capture import Frame, read_capture
from acquire.device import LaserInfo, PromptingBoardHooks
from acquire.sequences import CaptureSummary, SequenceOptions, Shot, run_capture
from acquire.serial_device import LASER_STEPPER, TURNTABLE_STEPPER, SerialDevice
from calib.boards import BoardSpec, board_from_dict
from calib.errors import FabScanError

DEVICE_NAME = "fabscan-serial"


class Camera(Protocol):
    """What :class:`HardwareScanner` needs of a camera (see :class:`acquire.camera.OpenCVCamera`)."""

    image_size: tuple[int, int]

    def grab(self) -> np.ndarray: ...
    def invalidate(self) -> None: ...
    def info(self) -> dict[str, Any]: ...
    def close(self) -> None: ...


class HardwareScanner(PromptingBoardHooks):
    """A FabScan: ``device`` (a :class:`SerialDevice`) and ``camera``.

    ``laser_movable``: the laser sits on the shield's laser stepper (FabScan); False for a fixed
    laser. ``turntable_steps_per_revolution`` and ``laser_steps_per_revolution`` are microsteps
    (FabScan: 200 x 16 = 3200). ``prompt`` shows the board instructions and waits for the user
    (default: ``input``).
    """

    def __init__(
        self,
        device: SerialDevice,
        camera: Camera,
        *,
        laser_movable: bool = True,
        turntable_steps_per_revolution: int = 3200,
        laser_steps_per_revolution: int = 3200,
        prompt: Callable[[str], Any] | None = None,
    ) -> None:
        super().__init__(prompt)
        self.device = device
        self.camera = camera
        self.image_size = tuple(camera.image_size)
        self.turntable_steps_per_revolution = int(turntable_steps_per_revolution)
        self.lasers = [LaserInfo(0, int(laser_steps_per_revolution), bool(laser_movable))]
        #: capture step of firmware position 0, per motor ("turntable", laser id)
        self.offset: dict[Any, int] = {"turntable": 0, 0: 0}
        self._unsynced = False

    # ---- Scanner ----

    def _check_laser(self, laser: int) -> None:
        if laser != 0:
            raise FabScanError(f"the FabScan has one laser (0), not laser {laser}")

    def turn_table(self, steps: int) -> None:
        self.device.turn_table(int(steps))
        self.camera.invalidate()

    def turn_laser(self, steps: int, laser: int = 0) -> None:
        self._check_laser(laser)
        if not self.lasers[0].movable:
            raise FabScanError("the laser is fixed (--fixed-laser); it has no stepper to turn")
        self.device.turn_laser(int(steps))
        self.camera.invalidate()

    def set_laser(self, on: bool, laser: int = 0) -> None:
        self._check_laser(laser)
        self.device.set_laser(bool(on))
        self._unsynced = True
        self.camera.invalidate()

    def set_light(self, level: int) -> None:
        if not 0 <= int(level) <= 255:
            raise FabScanError(f"light level must be 0..255, got {level}")
        self.device.set_light(int(level))
        self._unsynced = True
        self.camera.invalidate()

    def grab(self) -> np.ndarray:
        if self._unsynced:
            self.device.ping()  # answered once the laser and light commands before it are done
            self._unsynced = False
        return self.camera.grab()

    def position(self) -> dict[Any, int]:
        """Where the motors are in capture steps: ``{"turntable": s, 0: laser step}``."""
        pos = self.device.position
        return {"turntable": self.offset["turntable"] + pos[TURNTABLE_STEPPER], 0: self.offset[0] + pos[LASER_STEPPER]}

    def restore_state(self, turntable_step: int, laser_steps: dict[int, int]) -> None:
        """On resume: the motors stand at these capture steps (they did not move while stopped)."""
        pos = self.device.position
        self.offset["turntable"] = int(turntable_step) - pos[TURNTABLE_STEPPER]
        self.offset[0] = int(laser_steps.get(0, 0)) - pos[LASER_STEPPER]

    def info(self) -> dict[str, Any]:
        d = {
            "name": DEVICE_NAME,
            "firmware": self.device.firmware.name,
            "port": self.device.port,
            "step_rate": self.device.step_rate,
            "acceleration": self.device.acceleration,
        }
        d.update(self.camera.info())
        return d

    def close(self) -> None:
        try:
            self.device.close()
        finally:
            self.camera.close()


def open_scanner(
    port: str | None,
    camera: int | str | Camera = 0,
    *,
    size: tuple[int, int] | None = (1280, 960),
    exposure: float | None = None,
    focus: float | None = None,
    step_rate: int | None = 2000,
    acceleration: int | None = 10000,
    laser_movable: bool = True,
    prompt: Callable[[str], Any] | None = None,
    **camera_options: Any,
) -> HardwareScanner:
    """Open the FabScan on ``port`` (None: discover it) and the camera ``camera``.

    ``camera`` is an index, a device path, a video file or a ready camera object; ``size``,
    ``exposure``, ``focus`` and ``camera_options`` go to :class:`OpenCVCamera`. ``step_rate``
    (steps/s) and ``acceleration`` (steps/s^2) are the motors' (None: the firmware's default).
    Raises :class:`acquire.serial_device.DeviceError` or :class:`acquire.camera.CameraError`.
    """
    device = SerialDevice(port, step_rate=step_rate, acceleration=acceleration)
    try:
        if isinstance(camera, (int, str)):
            cam = OpenCVCamera(parse_camera_source(str(camera)), size=size, exposure=exposure, focus=focus,
                               **camera_options)
        else:
            cam = camera
    except BaseException:
        device.close()
        raise
    return HardwareScanner(device, cam, laser_movable=laser_movable, prompt=prompt)


def hardware_capture(
    kind: str,
    out: Path | str,
    port: str | None = None,
    camera: int | str | Camera | None = None,
    options: SequenceOptions | None = None,
    board: BoardSpec | None = None,
    resume: bool = False,
    overwrite: bool = False,
    progress: Callable[[int, int], None] | None = None,
    on_frame: Callable[[Frame, Shot], None] | None = None,
    stop_after: int | None = None,
    on_image: Callable[[Frame, Any], None] | None = None,
    **scanner_options: Any,
) -> CaptureSummary:
    """Make a capture of ``kind`` with the FabScan on ``port`` and ``camera`` (see :func:`open_scanner`).

    On ``resume`` the capture's own image size, board and (unless given) camera are used, and the
    capture goes on from its last frame. A lost device or camera raises a :class:`FabScanError`;
    the frames recorded so far stay a valid capture.
    """
    out = Path(out)
    if resume and (out / "capture.json").is_file():
        cap = read_capture(out)
        dev = cap.device
        if dev.get("name") != DEVICE_NAME:
            raise FabScanError(f"{out}: was taken with {dev.get('name', 'another device')}, not the serial FabScan; "
                               "resume it with that device")
        if camera is None:
            camera = dev.get("camera_source", 0)
        scanner_options["size"] = cap.image_size
        if cap.board is not None:
            board = board_from_dict(cap.board)
        laser = next((las for las in cap.lasers if las.get("id") == 0), None)
        if laser is not None:
            scanner_options["laser_movable"] = bool(laser.get("movable", True))
    scanner = open_scanner(port, 0 if camera is None else camera, **scanner_options)
    try:
        size = scanner_options.get("size")
        if resume and size is not None and tuple(scanner.image_size) != tuple(size):
            w, h = scanner.image_size
            raise FabScanError(f"{out}: the capture is {size[0]}x{size[1]} px but the camera delivers {w}x{h}")
        return run_capture(kind, scanner, out, options, board=board, resume=resume, overwrite=overwrite,
                           on_frame=on_frame, progress=progress, stop_after=stop_after, on_image=on_image)
    finally:
        scanner.close()
