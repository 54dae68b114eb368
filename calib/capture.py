"""Capture directories (``fabscan.capture/1``): written frame by frame, read by every later stage.

Layout (see ``docs/formats.md``)::

    <capture>/capture.json
    <capture>/frames/000000.png ...

``capture.json`` is rewritten atomically after every frame, so a capture interrupted at any
moment is a valid, shorter capture that can be resumed.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calib.errors import FabScanError, FormatError
from calib.fileformat import (OutputError, check_format, make_folder, read_image, read_json,
                              write_bytes_atomic, write_json_atomic)
from calib.validate import (MAX_IMAGE_SIDE, MAX_STEPS_PER_REVOLUTION, Fields, check_integer, check_number,
                            check_relative_file)
from calib.rig import DEFAULT_LASER_COLOUR, LASER_COLOURS, laser_colour_name  # noqa: F401  (re-exported)

CAPTURE_FORMAT = "fabscan.capture"
CAPTURE_MAJOR = 1
KINDS = ("scan", "camera-calibration", "laser-calibration", "turntable-calibration")
ROLES = ("background", "laser", "texture", "board")
# Frames are PNG at zlib level 1 without row filters: decoding is what bounds `reconstruct` (two frames
# per step), and unfiltered rows decode 10-40% faster than libpng's adaptive filters (1280x960: 18-21
# ms against 20-23 simulated, 12-20 against 17-27 on Ciclop webcam frames), for files 5% smaller on
# simulated frames and up to 35% larger on noisy webcam frames (bench/bench_reconstruct.py).
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]


@dataclass(frozen=True)
class Frame:
    """One frame's record: its file (relative to the capture) and the scanner state it was taken in.

    ``laser`` is the id of the laser that is on, or None; steps are integer microsteps
    counted from the start of the capture. ``pose`` (optional) groups the frames of one board
    pose when the board is not moved by the turntable (a hand-held laser calibration); None: the
    turntable step identifies the pose.
    """

    file: str
    role: str
    turntable_step: int = 0
    laser: int | None = None
    laser_step: int = 0
    laser_on: bool = False
    pose: int | None = None

    def to_dict(self) -> dict[str, Any]:
        d = {
            "file": self.file,
            "role": self.role,
            "turntable_step": self.turntable_step,
            "laser": self.laser,
            "laser_step": self.laser_step,
            "laser_on": self.laser_on,
        }
        if self.pose is not None:
            d["pose"] = self.pose
        return d

    @property
    def pose_key(self) -> tuple[str, int]:
        """What identifies this frame's board pose: its ``pose`` if set, else its turntable step."""
        return ("pose", self.pose) if self.pose is not None else ("turntable_step", self.turntable_step)


@dataclass
class Capture:
    """A capture directory as read from disk."""

    path: Path
    kind: str
    image_size: tuple[int, int]
    turntable_steps_per_revolution: int
    lasers: list[dict[str, Any]]
    board: dict[str, Any] | None
    device: dict[str, Any]
    frames: list[Frame]
    extra: dict[str, Any] = field(default_factory=dict)

    def image(self, frame: Frame, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
        """Decode one frame's image (uint8, grey (H,W) or BGR (H,W,3)); a missing, truncated or unreadable
        file, or one of another size than the capture's, is a one-line :class:`FormatError`."""
        p = self.path / frame.file
        img = read_image(p, flags)
        h, w = img.shape[:2]
        if (w, h) != tuple(self.image_size):
            raise FormatError(
                f"{p}: is {w}x{h} px but {self.path / 'capture.json'} says {self.image_size[0]}x{self.image_size[1]}"
            )
        if img.dtype != np.uint8:
            raise FormatError(f"{p}: is a {img.dtype} image; frames are 8-bit")
        return img

    def check_files(self, roles: tuple[str, ...] = ROLES) -> None:
        """Refuse, before any work, a capture whose frame files of these roles are missing or empty (one
        line: the first such file and how many there are)."""
        bad = []
        for f in self.frames:
            if f.role not in roles:
                continue
            try:
                st = (self.path / f.file).stat()
                ok = st.st_size > 0 and not (self.path / f.file).is_dir()
            except OSError:
                ok = False
            if not ok:
                bad.append(f.file)
        if bad:
            more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
            raise FormatError(f"{self.path / bad[0]}: listed in capture.json but missing or empty{more}")

    def laser_pairs(self, require_background: bool = True) -> Iterator[tuple[Frame, Frame | None]]:
        """``(laser_frame, background_frame)`` pairs: same pose (turntable step, or ``pose``) and laser
        step, in capture order.

        A laser frame without a background frame (a scanner that takes none: "laser-on only") raises
        :class:`FormatError`, or with ``require_background=False`` comes with None (the reader then
        estimates the background).
        """
        backgrounds = {
            (f.pose_key, f.laser_step): f for f in self.frames if f.role == "background"
        }
        for f in self.frames:
            if f.role != "laser":
                continue
            bg = backgrounds.get((f.pose_key, f.laser_step))
            if bg is None and require_background:
                where = f"pose {f.pose}" if f.pose is not None else f"turntable step {f.turntable_step}"
                raise FormatError(
                    f"{self.path}: laser frame {f.file} has no background frame at {where}, laser step {f.laser_step}"
                )
            yield f, bg

    def laser_colour(self, laser_id: int | None) -> str:
        """The colour of laser ``laser_id`` (``lasers[].colour``; red when the capture does not say)."""
        for meta in self.lasers:
            if laser_id is None or int(meta.get("id", 0)) == int(laser_id):
                return laser_colour_name(meta.get("colour"), f"{self.path / 'capture.json'}: lasers[{laser_id}]")
        return DEFAULT_LASER_COLOUR

    def frames_with_role(self, role: str) -> list[Frame]:
        return [f for f in self.frames if f.role == role]


def _frame_from_dict(d: Any, path: Path, i: int, laser_ids: set[int] | None = None) -> Frame:
    """One checked ``frames[i]`` record (``laser_ids``: the capture's lasers, when it lists any)."""
    f = Fields(d, path, f"frames[{i}]")
    file = check_relative_file(f.raw("file"), path, f.key("file"))
    role = f.string("role", choices=ROLES)
    laser = f.integer("laser", None, minimum=0, nullable=True)
    if laser is not None and laser_ids and laser not in laser_ids:
        f.fail_value(f.key("laser"), laser, f"the capture has no laser {laser} (its lasers: "
                     f"{', '.join(str(k) for k in sorted(laser_ids))})")
    if role == "laser" and laser is None:
        f.fail_value(f.key("laser"), None, "a laser frame must say which laser was on (its id)")
    return Frame(
        file=file,
        role=role,
        turntable_step=f.integer("turntable_step", 0, what="microsteps"),
        laser=laser,
        laser_step=f.integer("laser_step", 0, what="microsteps"),
        laser_on=f.boolean("laser_on", laser is not None and role == "laser"),
        pose=f.integer("pose", None, nullable=True),
    )


def _lasers_from_doc(top: Fields) -> list[dict[str, Any]]:
    """The checked ``lasers`` list (ids unique integers, steps per revolution positive, colours known)."""
    out, seen = [], set()
    for i, item in enumerate(top.items("lasers", [])):
        f = Fields(item, top.path, f"lasers[{i}]")
        lid = f.integer("id", 0, minimum=0)
        if lid in seen:
            f.fail_value(f.key("id"), lid, "is listed twice")
        seen.add(lid)
        f.integer("steps_per_revolution", 3200, minimum=1, maximum=MAX_STEPS_PER_REVOLUTION)
        if f.has("colour"):
            laser_colour_name(f.raw("colour"), f"{top.path}: {f.key('colour')}")
        if f.has("movable"):
            f.boolean("movable")
        out.append(dict(item))
    return out


def parse_capture(doc: Any, jpath: Path) -> dict[str, Any]:
    """The checked fields of a ``capture.json`` document (``jpath`` names it in messages): the keyword
    arguments of :class:`Capture` but ``path``. Every fault is one line naming the file, the key and the
    value (:mod:`calib.validate`)."""
    check_format(doc, jpath, CAPTURE_FORMAT, CAPTURE_MAJOR)
    top = Fields(doc, jpath)
    kind = top.string("kind", choices=KINDS)
    size = top.raw("image_size")
    if not isinstance(size, list) or len(size) != 2:
        top.fail_value("image_size", size, "must be [width, height] in px")
    w = check_integer(size[0], jpath, "image_size[0]", 1, MAX_IMAGE_SIDE, "width, px")
    h = check_integer(size[1], jpath, "image_size[1]", 1, MAX_IMAGE_SIDE, "height, px")
    tt = top.sub("turntable", None, nullable=True)
    spr = 3200 if tt is None else tt.integer("steps_per_revolution", 3200, minimum=1,
                                               maximum=MAX_STEPS_PER_REVOLUTION, what="microsteps")
    lasers = _lasers_from_doc(top)
    board = top.raw("board", None)
    if board is not None:
        Fields(board, jpath, "board")
        from calib.boards import board_from_dict

        try:
            board_from_dict(board)
        except FormatError:
            raise
        except FabScanError as e:
            raise FormatError(f"{jpath}: board: {e}") from None
        if "base_mm" in board and board["base_mm"] is not None:
            check_number(board["base_mm"], jpath, "board.base_mm", minimum=-1000.0, maximum=1000.0)
    device = top.sub("device", None, nullable=True)
    ids = {int(m.get("id", 0)) for m in lasers}
    frames = [_frame_from_dict(d, jpath, i, ids) for i, d in enumerate(top.items("frames", []))]
    known = {"format", "kind", "image_size", "turntable", "lasers", "board", "device", "frames"}
    return dict(kind=kind, image_size=(w, h), turntable_steps_per_revolution=spr, lasers=lasers, board=board,
                device={} if device is None else dict(device.doc), frames=frames,
                extra={k: v for k, v in doc.items() if k not in known})


def read_capture(path: Path | str) -> Capture:
    """Read and check a capture directory's ``capture.json`` (images are decoded on demand)."""
    path = Path(path)
    if not path.is_dir():
        if path.is_file() and path.name == "capture.json":
            raise FormatError(f"{path}: give the capture directory, not its capture.json")
        raise FormatError(f"{path}: no such capture directory")
    jpath = path / "capture.json"
    return Capture(path=path, **parse_capture(read_json(jpath), jpath))


class CaptureWriter:
    """Writes a capture directory frame by frame; ``capture.json`` is valid after every frame.

    Use :meth:`create` for a new capture and :meth:`resume` to append to an interrupted one.
    """

    def __init__(self, path: Path, doc: dict[str, Any]) -> None:
        self.path = Path(path)
        self._doc = doc
        make_folder(self.path / "frames")

    @classmethod
    def create(
        cls,
        path: Path | str,
        kind: str,
        image_size: tuple[int, int],
        turntable_steps_per_revolution: int = 3200,
        lasers: list[dict[str, Any]] | None = None,
        board: dict[str, Any] | None = None,
        device: dict[str, Any] | None = None,
        overwrite: bool = False,
        **extra: Any,
    ) -> "CaptureWriter":
        """Start a new capture; refuses a non-empty existing capture unless ``overwrite``."""
        path = Path(path)
        if kind not in KINDS:
            raise FormatError(f"capture kind '{kind}' is not one of {', '.join(KINDS)}")
        if (path / "capture.json").exists() and not overwrite:
            raise FormatError(f"{path}: already holds a capture: continue it with --resume, replace it with "
                              "--overwrite, or give another -o")
        if path.exists() and not path.is_dir():
            raise OutputError(f"cannot write {path}: is a file, not a folder")
        if overwrite and (path / "frames").is_dir():
            for p in (path / "frames").iterdir():
                if p.is_file():
                    p.unlink()
        doc: dict[str, Any] = {
            "format": f"{CAPTURE_FORMAT}/{CAPTURE_MAJOR}",
            "kind": kind,
            "image_size": [int(image_size[0]), int(image_size[1])],
            "turntable": {"steps_per_revolution": int(turntable_steps_per_revolution)},
            "lasers": copy.deepcopy(lasers or []),
            "device": copy.deepcopy(device or {}),
            "frames": [],
        }
        if board is not None:
            doc["board"] = copy.deepcopy(board)
        doc.update(copy.deepcopy(extra))
        w = cls(path, doc)
        w._flush()
        return w

    @classmethod
    def resume(cls, path: Path | str) -> "CaptureWriter":
        """Reopen an existing capture to append frames; frame files not in ``capture.json`` are dropped."""
        path = Path(path)
        cap = read_capture(path)  # validates
        doc = read_json(path / "capture.json")
        # a frame listed but gone (deleted, or emptied by a full disk) is taken again, and every frame after
        # it: the plan is taken in order
        for i, f in enumerate(cap.frames):
            try:
                ok = (path / f.file).stat().st_size > 0
            except OSError:
                ok = False
            if not ok:
                doc["frames"] = doc["frames"][:i]
                break
        listed = {f["file"] for f in doc["frames"]}
        if (path / "frames").is_dir():
            for p in (path / "frames").iterdir():
                if p.is_file() and f"frames/{p.name}" not in listed:
                    p.unlink()  # written but never recorded: the interruption came between the two
        w = cls(path, doc)
        if len(doc["frames"]) < len(cap.frames):
            w._flush()
        return w

    @property
    def frames(self) -> list[Frame]:
        return [_frame_from_dict(d, self.path, i) for i, d in enumerate(self._doc["frames"])]

    def has_frame(self, role: str, turntable_step: int, laser: int | None, laser_step: int) -> bool:
        """Whether a frame with this role and scanner state is already recorded (for resuming)."""
        return any(
            d["role"] == role
            and d["turntable_step"] == turntable_step
            and d["laser"] == laser
            and d["laser_step"] == laser_step
            for d in self._doc["frames"]
        )

    def add_frame(
        self,
        image: np.ndarray,
        role: str,
        turntable_step: int = 0,
        laser: int | None = None,
        laser_step: int = 0,
        laser_on: bool | None = None,
    ) -> Frame:
        """Write one frame (PNG, lossless) and record it; returns its record."""
        if role not in ROLES:
            raise ValueError(f"frame role '{role}' is not one of {', '.join(ROLES)}")
        img = np.asarray(image)
        if img.dtype != np.uint8 or img.ndim not in (2, 3):
            raise ValueError("frames must be uint8 grey (H,W) or BGR (H,W,3)")
        h, w = img.shape[:2]
        if [w, h] != self._doc["image_size"]:
            raise ValueError(f"frame is {w}x{h} px, the capture is {self._doc['image_size']}")
        n = len(self._doc["frames"])
        rel = f"frames/{n:06d}.png"
        ok, png = cv2.imencode(".png", img, PNG_PARAMS)
        if not ok:
            raise FormatError(f"{self.path}: cannot encode {rel}")
        write_bytes_atomic(self.path / rel, png.tobytes())
        frame = Frame(
            file=rel,
            role=role,
            turntable_step=int(turntable_step),
            laser=None if laser is None else int(laser),
            laser_step=int(laser_step),
            laser_on=bool(laser is not None and role == "laser") if laser_on is None else bool(laser_on),
        )
        self._doc["frames"].append(frame.to_dict())
        self._flush()
        return frame

    def set(self, key: str, value: Any) -> None:
        """Set a top-level key of ``capture.json`` (e.g. ``device``) and rewrite it."""
        self._doc[key] = copy.deepcopy(value)
        self._flush()

    def _flush(self) -> None:
        write_json_atomic(self.path / "capture.json", self._doc)
