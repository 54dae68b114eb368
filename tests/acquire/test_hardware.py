"""The real scanner's host side without hardware: the camera (settling, refused properties), the
HardwareScanner over a fake serial device, sequences (resolutions, alternating laser sweeps,
guided calibration captures) and the command's options.

The camera stand-in is the simulated scanner's renderer (:class:`SimulatedCameraSource`): it
renders the state that a ``pins()`` callable reports (here a fake serial device, in
test_e2e_simavr.py the firmware's pins as counted by the simavr harness).
"""

from __future__ import annotations

import hashlib
import io
from pathlib import Path

import cv2
import numpy as np
import pytest

from acquire import camera as camera_module
from acquire.camera import CameraError, OpenCVCamera, frame_change, parse_camera_source
from acquire.capture import read_capture
from acquire.cli import Progress, build_parser, main as acquire_main
from acquire.device import Scanner
from acquire.hardware import HardwareScanner, hardware_capture
from acquire.sequences import RESOLUTIONS, SequenceOptions, plan_capture, preset_options, resolution_positions
from acquire.device import LaserInfo
from acquire.serial_device import LASER_STEPPER, TURNTABLE_STEPPER, DeviceError, FirmwareInfo
from acquire.sim import SimScanner
from calib.boards import parse_board
from calib.errors import FabScanError

REPO = Path(__file__).resolve().parents[2]
CONE = REPO / "datasets" / "scenes" / "cone.toml"


def image_key(img: np.ndarray) -> str:
    return hashlib.sha1(np.ascontiguousarray(img).tobytes()).hexdigest()


class SimulatedCameraSource:
    """A ``cv2.VideoCapture`` stand-in that renders the virtual scanner in the state ``pins()`` reports.

    ``pins()`` returns ``(turntable_step, laser_step, laser_on, light_level)``: where the motors
    physically are and what the laser and light pins do. Every rendered image is logged by its
    hash with its state (``rendered``), so a test can tell which state a recorded frame shows.
    ``refuse`` names properties it does not take (their ``set`` fails, ``get`` gives ``stuck``).
    """

    def __init__(self, sim: SimScanner, pins, refuse=("autofocus",), stuck: float = 1.0) -> None:
        self.sim = sim
        self.pins = pins
        w, h = sim.image_size
        self.props = {cv2.CAP_PROP_FRAME_WIDTH: float(w), cv2.CAP_PROP_FRAME_HEIGHT: float(h),
                      cv2.CAP_PROP_BUFFERSIZE: 4.0, cv2.CAP_PROP_AUTO_EXPOSURE: 3.0,
                      cv2.CAP_PROP_EXPOSURE: 156.0, cv2.CAP_PROP_AUTO_WB: 1.0, cv2.CAP_PROP_AUTOFOCUS: 1.0,
                      cv2.CAP_PROP_FOCUS: 0.0}
        self.refuse = {getattr(cv2, f"CAP_PROP_{n.upper()}") for n in refuse}
        self.stuck = stuck
        self.reads = 0
        self.rendered: dict[str, tuple[int, int, bool, int]] = {}
        self._last: tuple | None = None
        self._image: np.ndarray | None = None
        self.opened = True

    def isOpened(self) -> bool:
        return self.opened

    def set(self, prop: int, value: float) -> bool:
        if prop in self.refuse:
            self.props[prop] = self.stuck
            return False
        if prop in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT):
            return False  # renders at the scene's size only; the read-back tells
        self.props[prop] = float(value)
        return True

    def get(self, prop: int) -> float:
        return self.props.get(prop, 0.0)

    def read(self):
        self.reads += 1
        state = tuple(self.pins())
        if state != self._last:
            tt, ls, laser, light = state
            self.sim.turntable_step = int(tt)
            if self.sim.laser_steps:
                self.sim.laser_steps[0] = int(ls)
                self.sim.lasers_on[0] = bool(laser)
            self.sim.light = int(light)
            self._image = self.sim.grab()
            self.rendered[image_key(self._image)] = state
            if self._image.ndim == 3:  # a scan keeps laser and background frames as the red channel
                self.rendered[image_key(np.ascontiguousarray(self._image[:, :, 2]))] = state
            self._last = state
        return True, self._image.copy()

    def release(self) -> None:
        self.opened = False


class FakeSerialDevice:
    """A SerialDevice stand-in: counts positions like the driver (signed microsteps since open)."""

    def __init__(self) -> None:
        self.position = {TURNTABLE_STEPPER: 0, LASER_STEPPER: 0}
        self.laser = False
        self.light = 0
        self.firmware = FirmwareInfo((1, 0), 0x0F)
        self.port = "/dev/fake"
        self.step_rate, self.acceleration = 10000.0, 0.0
        self.calls: list[tuple] = []
        self.fail_after: int | None = None
        self.closed = False

    def _call(self, *c) -> None:
        if self.fail_after is not None and len(self.calls) >= self.fail_after:
            raise DeviceError(f"lost the FabScan on {self.port}: the device disconnected")
        self.calls.append(c)

    def turn_table(self, steps: int) -> None:
        self._call("table", steps)
        self.position[TURNTABLE_STEPPER] += steps

    def turn_laser(self, steps: int) -> None:
        self._call("laser-stepper", steps)
        self.position[LASER_STEPPER] += steps

    def set_laser(self, on: bool) -> None:
        self._call("laser", on)
        self.laser = on

    def set_light(self, level: int) -> None:
        self._call("light", level)
        self.light = level

    def ping(self) -> float:
        self._call("ping")
        return 0.001

    def close(self) -> None:
        self.closed = True


def rig(prompt=None, refuse=("autofocus",)):
    """A HardwareScanner over a fake device, the camera rendering the device's state (small cone scene)."""
    sim = SimScanner(CONE, preset="small")
    dev = FakeSerialDevice()
    base = {"tt": 0, "ls": 0}  # where the motors stood when the device was opened

    def pins():
        return (base["tt"] + dev.position[TURNTABLE_STEPPER], base["ls"] + dev.position[LASER_STEPPER],
                dev.laser, dev.light)

    source = SimulatedCameraSource(sim, pins, refuse=refuse)
    cam = OpenCVCamera(source, size=(640, 480), warmup_frames=2)
    return HardwareScanner(dev, cam, prompt=prompt), dev, source, sim, base


# ------------------------------------------------------------------ the camera


def test_frame_change_sees_a_laser_line_not_noise():
    rng = np.random.default_rng(0)
    base = rng.normal(60, 2.0, (480, 640, 3))
    a = np.clip(base + rng.normal(0, 2.0, base.shape), 0, 255).astype(np.uint8)
    b = np.clip(base + rng.normal(0, 2.0, base.shape), 0, 255).astype(np.uint8)
    assert frame_change(a, b) < 1.5  # sensor noise only
    lit = b.copy()
    lit[:, 300:303, 2] = 250  # a 3 px laser line switched on
    assert frame_change(a, lit) > 10
    assert frame_change(a, a[:, :, 0]) == float("inf")


def test_camera_reads_back_and_lists_refused_properties():
    sim = SimScanner(CONE, preset="small")
    source = SimulatedCameraSource(sim, lambda: (0, 0, False, 0), refuse=("autofocus", "auto_wb"))
    cam = OpenCVCamera(source, size=(1280, 960), warmup_frames=1)
    assert cam.image_size == (640, 480)
    info = cam.info()
    refused = " ".join(info["camera_refused"])
    assert "width (asked 1280, got 640)" in refused and "height (asked 960, got 480)" in refused
    assert "autofocus (asked 0, got 1)" in refused and "auto_white_balance" in refused
    assert "exposure" not in refused  # manual exposure taken, locked at what the automatic chose
    assert info["exposure"] == "156 (locked from auto)"
    assert cam.settings["auto_exposure"]["got"] == 1.0 and cam.settings["buffer_size"]["got"] == 1.0
    assert cam.flush_frames == 1
    img = cam.grab()
    assert img.dtype == np.uint8 and img.shape == (480, 640, 3)
    cam.close()
    assert not source.opened


def test_camera_settles_after_a_change_and_gives_bgr():
    frames = [np.full((8, 8), v, np.uint8) for v in (0, 0, 10, 40, 80, 81, 81, 200, 90)]

    class Source:
        def __init__(self):
            self.i = 0
            self.props = {}

        def isOpened(self):
            return True

        def set(self, prop, value):
            self.props[prop] = value
            return True

        def get(self, prop):
            return self.props.get(prop, 0.0)

        def read(self):
            f = frames[min(self.i, len(frames) - 1)]
            self.i += 1
            return True, f

        def release(self):
            pass

    src = Source()
    cam = OpenCVCamera(src, size=None, exposure=5, flush_frames=0, settle_threshold=3.0)
    assert cam.refused == [] and cam.info()["exposure"] == "5 (fixed)"
    assert src.i == 2  # one frame before and one after the exposure was fixed
    img = cam.grab()  # reads 10, 40, 80, 81: stable at the pair 80/81
    assert img.shape == (8, 8, 3) and int(img[0, 0, 0]) == 81 and src.i == 6
    assert cam.grab()[0, 0, 0] == 81 and src.i == 7  # nothing changed: one fresh frame
    cam.settle_max_frames = 2
    cam.invalidate()
    cam.grab()  # 200 then 90: not stable within 2 frames
    assert cam.unsettled == 1


def test_camera_that_does_not_open_or_stops():
    class Dead:
        def isOpened(self):
            return False

    with pytest.raises(CameraError, match="^cannot open camera 7$"):
        OpenCVCamera(7, opener=lambda s: Dead())
    with pytest.raises(CameraError, match="cannot open camera /no/such/video.avi"):
        OpenCVCamera("/no/such/video.avi")
    assert parse_camera_source("2") == 2 and parse_camera_source("/dev/video2") == "/dev/video2"


# ------------------------------------------------------------------ the scanner


def test_hardware_scanner_is_a_scanner_and_syncs_before_grabbing():
    scanner, dev, source, sim, _ = rig()
    assert isinstance(scanner, Scanner)
    assert scanner.image_size == (640, 480) and scanner.lasers == [LaserInfo(0, 3200, True)]
    scanner.set_laser(True)
    img = scanner.grab()
    assert dev.calls[-1] == ("ping",) and source.rendered[image_key(img)] == (0, 0, True, 0)
    scanner.turn_table(400)
    scanner.turn_laser(-30)
    scanner.set_light(200)
    assert source.rendered[image_key(scanner.grab())] == (400, -30, True, 200)
    info = scanner.info()
    assert info["name"] == "fabscan-serial" and info["firmware"] == "fabscan-firmware 1.0"
    assert "autofocus (asked 0, got 1)" in info["camera_refused"]
    with pytest.raises(FabScanError, match="one laser"):
        scanner.set_laser(True, 1)
    with pytest.raises(FabScanError, match="light level"):
        scanner.set_light(256)
    scanner.close()
    assert dev.closed and not source.opened


def test_resolutions_and_alternating_laser_sweep():
    assert {k: resolution_positions(k) for k in RESOLUTIONS} == {
        "lowest": 20, "low": 40, "normal": 80, "high": 160, "higher": 320, "overkill": 3200}
    assert [3200 // resolution_positions(k) for k in RESOLUTIONS] == [160, 80, 40, 20, 10, 1]
    with pytest.raises(FabScanError, match="resolution 'fine'"):
        resolution_positions("fine")
    laser = [LaserInfo(0, 3200, True)]
    opts = SequenceOptions(scan_positions=4, laser_steps=[-10, 0, 10])
    plan = plan_capture("scan", laser, 3200, opts)
    laser_steps = [(s.turntable_step, s.laser_step) for s in plan if s.role == "laser"]
    assert laser_steps == [(0, -10), (0, 0), (0, 10), (800, 10), (800, 0), (800, -10),
                           (1600, -10), (1600, 0), (1600, 10), (2400, 10), (2400, 0), (2400, -10)]
    # the texture frame is taken where the sweep ended: no laser motion for it
    assert [(s.turntable_step, s.laser_step) for s in plan if s.role == "texture"] == [
        (0, 10), (800, -10), (1600, 10), (2400, -10)]
    # the laser travels 20 steps per turntable position, never back to its start
    travel = sum(abs(b.laser_step - a.laser_step) for a, b in zip(plan, plan[1:]))
    assert travel == 4 * 20
    forward = plan_capture("scan", laser, 3200, SequenceOptions(scan_positions=4, laser_steps=[-10, 0, 10],
                                                               alternate_laser_sweep=False))
    assert sum(abs(b.laser_step - a.laser_step) for a, b in zip(forward, forward[1:])) == 4 * 20 + 3 * 20


def test_scan_on_the_hardware_scanner_records_the_physical_steps(tmp_path):
    scanner, dev, source, sim, _ = rig()
    opts = preset_options("small", scan_positions=6, scan_degrees=180.0, laser_steps=[-20, 20])
    out = tmp_path / "scan"
    s = run(scanner, out, opts)
    cap = read_capture(out)
    assert s.frames_total == len(cap.frames) == 3 * (2 * 2 + 1)
    for f in cap.frames:
        tt, ls, laser, light = source.rendered[image_key(cap.image(f))]
        assert (tt, ls, laser) == (f.turntable_step, f.laser_step, f.role == "laser")
        assert light == (200 if f.role == "texture" else 0)
    assert cap.device["name"] == "fabscan-serial" and cap.extra["sessions"][0]["first_frame"] == 0
    assert not dev.laser and dev.light == 0


def run(scanner, out, opts, **kw):
    from acquire.sequences import run_capture

    return run_capture("scan", scanner, out, opts, **kw)


def test_lost_device_keeps_the_capture_and_resume_carries_the_steps_over(tmp_path):
    scanner, dev, source, sim, base = rig()
    opts = preset_options("small", scan_positions=8, scan_degrees=180.0, laser_steps=[-20, 20])
    out = tmp_path / "scan"
    dev.fail_after = 23
    with pytest.raises(DeviceError, match="^lost the FabScan on /dev/fake: the device disconnected$"):
        run(scanner, out, opts)
    partial = read_capture(out)
    n = len(partial.frames)
    assert 0 < n < 20
    # the board is re-plugged: a new firmware session counts from 0, the motors stayed put
    base["tt"] += dev.position[TURNTABLE_STEPPER]
    base["ls"] += dev.position[LASER_STEPPER]
    dev2 = FakeSerialDevice()
    pins_dev = {"d": dev2}
    source.pins = lambda: (base["tt"] + pins_dev["d"].position[TURNTABLE_STEPPER],
                           base["ls"] + pins_dev["d"].position[LASER_STEPPER], pins_dev["d"].laser,
                           pins_dev["d"].light)
    scanner2 = HardwareScanner(dev2, scanner.camera)
    s = run(scanner2, out, None, resume=True)
    cap = read_capture(out)
    assert s.resumed_from == n and len(cap.frames) == 4 * (2 * 2 + 1)
    plan = plan_capture("scan", scanner.lasers, 3200, opts)
    assert all(p.matches(f) for p, f in zip(plan, cap.frames))  # none lost, none twice
    for f in cap.frames:
        tt, ls, laser, _ = source.rendered[image_key(cap.image(f))]
        assert (tt, ls, laser) == (f.turntable_step, f.laser_step, f.role == "laser")
    sessions = cap.extra["sessions"]
    last = partial.frames[-1]
    assert [x["first_frame"] for x in sessions] == [0, n]
    assert sessions[1]["turntable_step"] == last.turntable_step
    assert scanner2.offset["turntable"] == last.turntable_step


@pytest.mark.parametrize("kind", ["laser-calibration", "turntable-calibration"])
def test_guided_calibration_captures_prompt_and_turn_the_board(tmp_path, kind):
    prompts: list[str] = []
    holder: dict = {}

    def user(message: str) -> None:  # the user does what the prompt says, on the virtual scanner
        prompts.append(message)
        sim = holder["sim"]
        if "Stand the board" in message:
            sim.mount_board()
        elif "Take the board off" in message:
            sim.remove_board()

    scanner, dev, source, sim, _ = rig(prompt=user)
    holder["sim"] = sim
    opts = SequenceOptions(laser_calibration_degrees=[-20.0, 20.0], laser_calibration_laser_steps=[-30, 30],
                           turntable_positions=3, turntable_degrees=60.0)
    from acquire.sequences import run_capture

    out = tmp_path / kind
    run_capture(kind, scanner, out, opts, board=parse_board("chessboard:9x6:15mm"))
    cap = read_capture(out)
    assert len(prompts) == 1 and prompts[0].startswith("Stand the board on the turntable")
    boards = cap.frames_with_role("board")
    if kind == "turntable-calibration":
        assert [f.turntable_step for f in boards] == [-267, 0, 267]
    else:
        assert [f.turntable_step for f in boards] == [-178, 178]
        assert [f.laser_step for f in cap.frames_with_role("laser")] == [-30, 30, 30, -30]
    grey = cv2.cvtColor(cap.image(boards[1]), cv2.COLOR_BGR2GRAY)
    found, _ = cv2.findChessboardCorners(grey, (9, 6))
    assert found  # the board the prompt had mounted, turned by the turntable
    assert cap.board["inner_corners"] == [9, 6]


# ------------------------------------------------------------------ the command


def test_command_options():
    p = build_parser()
    a = p.parse_args(["scan", "-o", "x", "--device", "serial:/dev/ttyACM1", "--camera", "/dev/video2",
                      "--resolution", "high", "--size", "640x480"])
    assert (a.device, a.camera, a.resolution, a.size) == ("serial:/dev/ttyACM1", "/dev/video2", "high", (640, 480))
    assert p.parse_args(["scan", "-o", "x", "--device", "serial"]).device == "serial"
    for bad in (["--device", "usb"], ["--size", "big"], ["--resolution", "fine"],
                ["--resolution", "low", "--steps", "3"]):
        with pytest.raises(SystemExit):
            p.parse_args(["scan", "-o", "x", *bad])


def test_command_without_a_scanner_is_one_line(tmp_path, capsys, monkeypatch):
    from acquire import serial_device

    monkeypatch.setattr(serial_device.serial.tools.list_ports, "comports", lambda: [])
    assert acquire_main(["scan", "--device", "serial", "-o", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert err == "acquire: error: no FabScan found: no serial port looks like an Arduino (give the port)\n"
    assert acquire_main(["laser-calibration", "--device", "serial:/dev/null", "-o", str(tmp_path / "c")]) == 2
    assert "needs the board: give --board" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


def test_command_refuses_to_resume_a_sim_capture_on_hardware(tmp_path, capsys):
    out = tmp_path / "c"
    assert acquire_main(["scan", "--preset", "small", "--steps", "1", "--no-texture", "-o", str(out)]) == 0
    capsys.readouterr()
    assert acquire_main(["scan", "--device", "serial:/dev/null", "-o", str(out), "--resume"]) == 2
    assert "was taken with fabscan-sim; resume it with the same kind of device" in capsys.readouterr().err


def test_progress_line():
    class Tty(io.StringIO):
        def isatty(self):
            return True

    p = Progress("scan", stream=Tty())
    p.frame(400, 3200)
    p.t0 = 100.0
    p.first = 10
    assert p.line(30, 110, now=110.0) == ("scan [######..................] 30/110 frames    45.00 deg  "
                                          "2.0 fr/s  left 0:40")
    p(30, 110)
    p.end()
    assert p.stream.getvalue().startswith("\rscan [") and p.stream.getvalue().endswith("\n")


def test_command_on_hardware_ctrl_c_keeps_the_capture_and_resumes(tmp_path, capsys, monkeypatch):
    import acquire.hardware as hardware

    scanner, dev, source, sim, _ = rig()
    opened: list[dict] = []

    def open_scanner(port, camera, **options):
        opened.append({"port": port, "camera": camera, **options})
        source.opened = True
        cam = OpenCVCamera(camera, size=options.get("size"), warmup_frames=1, opener=lambda s: source)
        return HardwareScanner(dev, cam)

    monkeypatch.setattr(hardware, "open_scanner", open_scanner)
    calls = {"n": 0}
    real_turn = dev.turn_table

    def turn_table(steps):  # the user presses Ctrl-C during the third move
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        real_turn(steps)

    dev.turn_table = turn_table
    out = tmp_path / "scan"
    argv = ["scan", "--device", "serial:/dev/ttyACM7", "--camera", "/dev/video2", "--resolution", "lowest",
            "--degrees", "90", "--no-texture", "-o", str(out)]
    assert acquire_main(argv) == 130
    err = capsys.readouterr().err
    assert err == (f"acquire: interrupted; the 6 frames so far are kept: continue with acquire scan -o {out} "
                   "--resume\n")
    assert opened[0]["port"] == "/dev/ttyACM7" and opened[0]["camera"] == "/dev/video2"
    assert opened[0]["step_rate"] == 2000 and opened[0]["acceleration"] == 10000
    assert len(read_capture(out).frames) == 6 and not dev.laser
    assert acquire_main(["scan", "-o", str(out), "--resume"]) == 0  # serial again, by the capture's device
    assert opened[1]["port"] is None and opened[1]["camera"] == "/dev/video2" and opened[1]["size"] == (640, 480)
    cap = read_capture(out)
    assert [f.turntable_step for f in cap.frames if f.role == "laser"] == [0, 160, 320, 480, 640]
    assert "(resumed after 6)" in capsys.readouterr().out
