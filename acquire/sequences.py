"""Capture sequences for every capture kind, for any :class:`acquire.device.Scanner`.

A sequence is first *planned* — the list of frames to take, each with the full scanner state
it needs (:class:`Shot`) — and then *run*: the runner moves the scanner from shot to shot
(relative motions, counted from the capture's start), grabs and records each frame with
:class:`acquire.capture.CaptureWriter`. The plan is a pure function of the kind, the scanner's
lasers and the options, and the options are stored in ``capture.json``, so an interrupted
capture resumes by re-planning and skipping the frames already recorded.

Kinds (``capture.json`` roles in brackets):

- ``scan``: per turntable position, per laser step, one background (laser off) and one laser
  frame per laser; then optionally one texture frame (light on). A stepper laser sweeps its
  steps forward at one turntable position and back at the next (``alternate_laser_sweep``), as
  the FabScan does, so it never runs back to its start between positions.
- ``camera-calibration``: board frames, the board held in a new pose each time.
- ``laser-calibration``: the board on the turntable; per turntable position and laser step a
  board frame (light on), a background and one laser frame per laser (light low); the laser
  sweep alternates as in ``scan``.
- ``turntable-calibration``: the board on the turntable, board frames over ``turntable_degrees``
  centred on the start position (the board faces the camera at step 0). With a marker target
  (markers on the turntable, ``turntable_target = "markers"``) the table is cleared instead
  (``clear_table()``) and ``marker_positions`` board frames are taken over ``marker_degrees``
  (default the full turn, from the start position).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from acquire.capture import KINDS, CaptureWriter, Frame, read_capture
from acquire.device import LaserInfo, Scanner
from calib.boards import BoardSpec
from calib.errors import FabScanError
from calib.fileformat import FolderLock, OutputError

TURNTABLE = "turntable"
MARKERS = "markers"  # the bare turntable, its markers in view
TURNTABLE_TARGETS = ("board", "markers")
LASER_FRAMES = {"blue": 0, "green": 1, "red": 2, "colour": None}  # BGR channel a scan's laser frames keep


@dataclass
class SequenceOptions:
    """What a capture takes; the defaults are the ``full`` preset, :data:`PRESETS` has others.

    Angles are in degrees (the user's edge); they are turned into microsteps by rounding.
    """

    scan_positions: int = 400  # turntable positions per revolution (the "resolution")
    scan_degrees: float = 360.0
    laser_steps: list[int] = field(default_factory=lambda: [0])  # positions of movable lasers while scanning
    texture: bool = True
    board_poses: int = 30  # camera calibration
    laser_calibration_degrees: list[float] = field(default_factory=lambda: [-45.0, -30.0, -15.0, 0.0, 15.0, 30.0, 45.0])
    laser_calibration_laser_steps: list[int] = field(default_factory=lambda: [-66, 0, 66])  # movable lasers
    turntable_degrees: float = 180.0
    turntable_positions: int = 73
    turntable_target: str = "board"  # or "markers": the turntable's own markers (set from the capture's board)
    marker_degrees: float = 360.0  # a marker target is seen from every side: the full turn
    marker_positions: int = 72
    scan_light: int = 0  # LED level for background and laser frames
    texture_light: int = 200
    board_light: int = 200
    alternate_laser_sweep: bool = True  # stepper lasers: sweep back at every other turntable position
    # scans store their laser and background frames as the laser's colour channel only (a grey PNG):
    # "red", "green" or "blue" — the one channel `reconstruct` reads, a third of the bytes to write
    # and decode — or "colour" to keep the camera's frames; "laser" (the default) is the lasers' own
    # colour (colour frames for a white laser or lasers of several colours). Texture frames always stay
    # in colour.
    laser_frames: str = "laser"
    # False: no laser-off frames (a scanner that takes none; `reconstruct` and `calibrate laser` then
    # estimate the background)
    background_frames: bool = True

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SequenceOptions":
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


PRESETS: dict[str, dict[str, Any]] = {
    "full": {},
    "small": {
        "scan_positions": 60,
        "board_poses": 24,
        "laser_calibration_degrees": [-40.0, -20.0, 0.0, 20.0, 40.0],
        "laser_calibration_laser_steps": [-66, 0, 66],
        "turntable_positions": 37,
        "marker_positions": 36,
    },
}


# The FabScan thesis's scan resolutions: degrees the turntable turns between positions.
RESOLUTIONS: dict[str, float] = {
    "lowest": 18.0,
    "low": 9.0,
    "normal": 4.5,
    "high": 2.25,
    "higher": 1.125,
    "overkill": 0.1125,
}


def resolution_positions(resolution: str) -> int:
    """Turntable positions per revolution of a named resolution (lowest 20 ... overkill 3200).

    With 3200 microsteps per revolution that is a turntable step of 160 (lowest), 80, 40, 20, 10
    or 1 (overkill) microsteps.
    """
    if resolution not in RESOLUTIONS:
        raise FabScanError(f"resolution '{resolution}' is not one of {', '.join(RESOLUTIONS)}")
    return int(round(360.0 / RESOLUTIONS[resolution]))


def preset_options(preset: str, **overrides: Any) -> SequenceOptions:
    """The options of a preset (``full`` or ``small``), with ``overrides`` that are not None."""
    if preset not in PRESETS:
        raise FabScanError(f"preset '{preset}' is not one of {', '.join(PRESETS)}")
    d = SequenceOptions().to_dict()
    d.update(PRESETS[preset])
    d.update({k: v for k, v in overrides.items() if v is not None})
    return SequenceOptions.from_dict(d)


@dataclass(frozen=True)
class Shot:
    """One frame to take and the scanner state it needs.

    ``laser`` is the id of the one laser on (None: all off); ``laser_steps`` the position of
    every movable laser; ``board`` None, :data:`TURNTABLE` or the index of a hand-held pose.
    """

    role: str
    turntable_step: int
    laser_steps: tuple[tuple[int, int], ...]  # (laser id, step) for movable lasers
    laser: int | None
    light: int
    board: int | str | None = None

    @property
    def laser_step(self) -> int:
        """The laser step recorded with the frame: the lit laser's, else the movable lasers' common one."""
        steps = dict(self.laser_steps)
        if self.laser is not None:
            return steps.get(self.laser, 0)
        return self.laser_steps[0][1] if self.laser_steps else 0

    def matches(self, f: Frame) -> bool:
        return (f.role, f.turntable_step, f.laser, f.laser_step) == (
            self.role, self.turntable_step, self.laser, self.laser_step)


def _degrees_to_steps(deg: float, spr: int) -> int:
    return int(round(deg / 360.0 * spr))


def plan_capture(kind: str, lasers: list[LaserInfo], turntable_spr: int, opts: SequenceOptions) -> list[Shot]:
    """The frames a capture of ``kind`` takes, in order (see the module docstring)."""
    if kind not in KINDS:
        raise FabScanError(f"capture kind '{kind}' is not one of {', '.join(KINDS)}")
    if not lasers and kind in ("scan", "laser-calibration"):
        raise FabScanError(f"a {kind} capture needs a scanner with a laser")
    movable = [las.id for las in lasers if las.movable]
    shots: list[Shot] = []

    def at(s: int) -> tuple[tuple[int, int], ...]:
        return tuple((lid, s) for lid in movable)

    def sweep(steps: list[int], k: int) -> list[int]:
        steps = steps if movable else [0]
        return steps[::-1] if opts.alternate_laser_sweep and k % 2 else steps

    def laser_block(tt: int, steps: list[int], light: int, board: Any, with_board_frame: bool) -> None:
        for i, s in enumerate(steps):
            if with_board_frame and i == 0:
                shots.append(Shot("board", tt, at(s), None, opts.board_light, board))
            if opts.background_frames:
                shots.append(Shot("background", tt, at(s), None, light, board))
            for las in lasers:
                shots.append(Shot("laser", tt, at(s), las.id, light, board))

    if kind == "scan":
        n = _positive(opts.scan_positions, "scan positions (--steps)")
        if n > turntable_spr:
            raise FabScanError(f"--steps {n}: more turntable positions than the turntable's {turntable_spr} "
                               "microsteps per revolution")
        if not 0 < float(opts.scan_degrees) <= 360.0:
            raise FabScanError(f"--degrees {opts.scan_degrees:g}: must be more than 0 and at most 360")
        for s in opts.laser_steps:
            if abs(int(s)) > 4 * MAX_LASER_STEPS:
                raise FabScanError(f"--laser-steps {s}: beyond any laser's travel")
        count = max(1, int(round(n * opts.scan_degrees / 360.0)))
        for k in range(count):
            tt = int(round(k * turntable_spr / n))
            steps = sweep(list(opts.laser_steps), k)
            laser_block(tt, steps, opts.scan_light, None, False)
            if opts.texture:
                shots.append(Shot("texture", tt, at(steps[-1]), None, opts.texture_light, None))
    elif kind == "camera-calibration":
        n = _positive(opts.board_poses, "board poses")
        shots += [Shot("board", 0, at(0), None, opts.board_light, i) for i in range(n)]
    elif kind == "laser-calibration":
        for k, deg in enumerate(opts.laser_calibration_degrees):
            laser_block(_degrees_to_steps(deg, turntable_spr), sweep(list(opts.laser_calibration_laser_steps), k),
                        opts.scan_light, TURNTABLE, True)
    elif opts.turntable_target == "markers":
        n = _positive(opts.marker_positions, "turntable positions")
        for k in range(n):
            deg = opts.marker_degrees * k / n  # a full turn's last view would repeat the first
            shots.append(Shot("board", _degrees_to_steps(deg, turntable_spr), at(0), None, opts.board_light, MARKERS))
    else:
        if opts.turntable_target not in TURNTABLE_TARGETS:
            raise FabScanError(f"turntable target '{opts.turntable_target}' is not one of "
                               f"{', '.join(TURNTABLE_TARGETS)}")
        n = _positive(opts.turntable_positions, "turntable positions")
        half = opts.turntable_degrees / 2.0
        for k in range(n):
            deg = -half + (opts.turntable_degrees * k / (n - 1) if n > 1 else half)
            shots.append(Shot("board", _degrees_to_steps(deg, turntable_spr), at(0), None, opts.board_light, TURNTABLE))
    return shots


MAX_LASER_STEPS = 3200
"""A laser's steps per revolution on the FabScan: its sweep stays well within one turn."""

MAX_POSITIONS = 100_000
"""More frames of one kind than any capture takes (a sanity bound before anything is written)."""


def _positive(v: int, what: str) -> int:
    if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or int(v) < 1:
        raise FabScanError(f"the number of {what} must be an integer of at least 1, got {v}")
    if int(v) > MAX_POSITIONS:
        raise FabScanError(f"the number of {what} must be at most {MAX_POSITIONS}, got {v}")
    return int(v)


@dataclass
class CaptureSummary:
    """What :func:`run_capture` did: where, what kind, frames taken now and in all, and how long."""

    path: Path
    kind: str
    frames_taken: int
    frames_total: int
    seconds: float
    resumed_from: int = 0


def _laser_channel(options: SequenceOptions, out: Path, lasers: list[LaserInfo] | None = None) -> int | None:
    """The BGR channel a scan's laser and background frames keep (None: colour); a one-line error else.

    ``laser_frames`` "laser" is resolved here, in ``options``, from the ``lasers``' colours: the channel of
    their one colour, or colour frames for a white laser or lasers of different colours."""
    if options.laser_frames == "laser":
        colours = {las.colour or "red" for las in (lasers or [])} or {"red"}
        options.laser_frames = colours.pop() if len(colours) == 1 and colours <= {"red", "green", "blue"} \
            else "colour"
    if options.laser_frames not in LASER_FRAMES:
        raise FabScanError(f"{out}: laser frames '{options.laser_frames}' is not one of "
                           f"{', '.join(LASER_FRAMES)}, laser")
    return LASER_FRAMES[options.laser_frames]


def run_capture(
    kind: str,
    device: Scanner,
    out: Path | str,
    options: SequenceOptions | None = None,
    board: BoardSpec | None = None,
    resume: bool = False,
    overwrite: bool = False,
    on_frame: Callable[[Frame, Shot], None] | None = None,
    on_image: Callable[[Frame, np.ndarray], None] | None = None,
    progress: Callable[[int, int], None] | None = None,
    stop_after: int | None = None,
) -> CaptureSummary:
    """Take a capture of ``kind`` with ``device`` into the directory ``out``.

    ``board`` is required for calibration kinds (its spec goes to ``capture.json``).
    ``resume`` continues an interrupted capture with the options it was started with (the
    scanner must still be where the capture left it). ``on_frame(frame, shot)`` is called after
    each recorded frame, ``on_image(frame, image)`` too with the image as stored (a live reconstruction,
    :mod:`reconstruct.live`), and ``progress(done, total)``. ``stop_after`` ends the run after that
    many new frames (to test interruptions). Lasers and light are switched off at the end.
    """
    out = Path(out)
    if kind != "scan" and board is None:
        raise FabScanError(f"a {kind} capture needs a board (e.g. --board chessboard:9x6:15mm)")
    if out.exists() and not out.is_dir():
        raise OutputError(f"cannot write {out}: is a file, not a folder")
    if resume and not (out / "capture.json").is_file():
        raise FabScanError(f"{out}: there is no capture to resume (no capture.json)")
    made = not out.exists()
    with FolderLock(out, f"acquire {kind}"):
        try:
            return _run_capture(kind, device, out, options, board, resume, overwrite, on_frame, on_image, progress,
                                stop_after)
        except BaseException:
            if not resume:
                _remove_if_empty(out, made)
            raise


def _remove_if_empty(out: Path, made: bool) -> None:
    """After a failed new capture: if it recorded no frame, remove what it made (an empty capture would
    only stand in the way of the next run)."""
    try:
        cap = read_capture(out)
    except FabScanError:
        return
    if cap.frames:
        return
    if made:
        for p in sorted(out.rglob("*"), key=lambda q: len(q.parts), reverse=True):
            if p.name != ".fabscan.lock":
                p.unlink() if p.is_file() or p.is_symlink() else p.rmdir()
    else:
        (out / "capture.json").unlink(missing_ok=True)
        frames = out / "frames"
        if frames.is_dir() and not any(frames.iterdir()):
            frames.rmdir()


def _run_capture(kind: str, device: Scanner, out: Path, options: SequenceOptions | None, board: BoardSpec | None,
                 resume: bool, overwrite: bool, on_frame: Callable[[Frame, Shot], None] | None,
                 on_image: Callable[[Frame, np.ndarray], None] | None,
                 progress: Callable[[int, int], None] | None, stop_after: int | None) -> CaptureSummary:
    t0 = time.monotonic()
    if resume:
        if not (out / "capture.json").is_file():
            raise FabScanError(f"{out}: there is no capture to resume (no capture.json)")
        cap = read_capture(out)
        if cap.kind != kind:
            raise FabScanError(f"{out}: holds a {cap.kind} capture, not a {kind} capture")
        stored = cap.extra.get("sequence")
        if not isinstance(stored, dict):
            raise FabScanError(f"{out}: capture.json has no 'sequence' options to resume with")
        # captures planned before the sweep alternated keep their plan, and those from before frames were
        # stored as the laser's channel keep their colour frames
        options = SequenceOptions.from_dict({"alternate_laser_sweep": False, "laser_frames": "colour", **stored})
        channel = _laser_channel(options, out, device.lasers)
        writer = CaptureWriter.resume(out)
    else:
        options = replace(options) if options is not None else SequenceOptions()
        channel = _laser_channel(options, out, device.lasers)
        if board is not None and board.is_markers and kind != "scan":
            if kind != "turntable-calibration":
                raise FabScanError(f"a marker target ({board.label}) serves turntable calibration only; a {kind} "
                                   "capture needs a board (e.g. --board chessboard:9x6:15mm)")
            options = replace(options, turntable_target="markers")
        board_entry = None if board is None or kind == "scan" else board.to_dict()
        plan_capture(kind, device.lasers, device.turntable_steps_per_revolution, options)  # refused before writing
        base = getattr(device, "board_base_mm", None)
        base = base if isinstance(base, (int, float)) else None  # a device without it (or a test double)
        if (board_entry is not None and kind in ("laser-calibration", "turntable-calibration") and base is not None
                and not board.is_markers):
            board_entry["base_mm"] = base  # the board's lowest row of points above the table surface
        writer = CaptureWriter.create(
            out, kind, device.image_size, device.turntable_steps_per_revolution,
            lasers=[las.to_dict() for las in device.lasers],
            board=board_entry,
            device=device.info(), overwrite=overwrite, sequence=options.to_dict(),
        )
    plan = plan_capture(kind, device.lasers, device.turntable_steps_per_revolution, options)
    done = writer.frames
    if len(done) > len(plan):
        raise FabScanError(f"{out}: holds {len(done)} frames, more than its plan of {len(plan)}")
    for i, f in enumerate(done):
        if not plan[i].matches(f):
            raise FabScanError(f"{out}: frame {f.file} does not match the capture's plan; start a new capture")

    movable = [las.id for las in device.lasers if las.movable]
    # where the motors are, from the capture's start
    if done:
        last = plan[len(done) - 1]
        tt_pos, laser_pos = last.turntable_step, dict(last.laser_steps)
        device.restore_state(tt_pos, dict(laser_pos))
    else:
        tt_pos, laser_pos = 0, {lid: 0 for lid in movable}
    # one entry per run: where it started (capture steps) and on what, so a resumed capture
    # says which frames came from which session of the device
    sessions = list(cap.extra.get("sessions") or []) if resume else []
    if sessions and sessions[-1].get("first_frame") == len(done):
        sessions.pop()  # that run recorded no frame
    if len(done) < len(plan) or not sessions:
        sessions.append({"first_frame": len(done), "turntable_step": tt_pos,
                         "laser_steps": {str(k): v for k, v in laser_pos.items()},
                         "device": device.info() if done else {"name": device.info().get("name")}})
        writer.set("sessions", sessions)
    lit: dict[int, bool] = {}
    light: int | None = None
    board_state: Any = None  # assume no board at the start; on resume the hook is called again
    taken = 0
    try:
        for las in device.lasers:
            device.set_laser(False, las.id)
            lit[las.id] = False
        for shot in plan[len(done):]:
            if stop_after is not None and taken >= stop_after:
                break
            if shot.board != board_state:
                if shot.board is None:
                    device.remove_board()
                elif shot.board == TURNTABLE:
                    device.mount_board()
                elif shot.board == MARKERS:
                    device.clear_table()
                else:
                    device.present_board(int(shot.board), options.board_poses)
                board_state = shot.board
            if shot.turntable_step != tt_pos:
                device.turn_table(shot.turntable_step - tt_pos)
                tt_pos = shot.turntable_step
            for lid, s in shot.laser_steps:
                if s != laser_pos.get(lid, 0):
                    device.turn_laser(s - laser_pos.get(lid, 0), lid)
                    laser_pos[lid] = s
            for las in device.lasers:
                want = shot.laser == las.id
                if lit.get(las.id) != want:
                    device.set_laser(want, las.id)
                    lit[las.id] = want
            if shot.light != light:
                device.set_light(shot.light)
                light = shot.light
            image = device.grab()
            if kind == "scan" and channel is not None and shot.role in ("laser", "background") and image.ndim == 3:
                image = np.ascontiguousarray(image[:, :, channel])
            frame = writer.add_frame(image, shot.role, shot.turntable_step, shot.laser, shot.laser_step)
            taken += 1
            if on_frame is not None:
                on_frame(frame, shot)
            if on_image is not None:
                on_image(frame, image)
            if progress is not None:
                progress(len(done) + taken, len(plan))
    finally:
        for las in device.lasers:
            if lit.get(las.id):
                device.set_laser(False, las.id)
        if light:
            device.set_light(0)
    return CaptureSummary(out, kind, taken, len(done) + taken, time.monotonic() - t0, len(done))
