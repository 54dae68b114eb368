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

from calib.errors import FormatError
from calib.fileformat import check_format, read_json, write_json_atomic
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
        """Decode one frame's image (uint8, grey (H,W) or BGR (H,W,3)); see :func:`read_image`."""
        p = self.path / frame.file
        img = read_image(p, flags)
        if img is None:
            raise FormatError(f"{p}: missing or not a readable image")
        h, w = img.shape[:2]
        if (w, h) != tuple(self.image_size):
            raise FormatError(
                f"{p}: is {w}x{h} px but {self.path / 'capture.json'} says {self.image_size[0]}x{self.image_size[1]}"
            )
        return img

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


def read_image(path: Path | str, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray | None:
    """A frame's pixels as OpenCV's ``imread(path, flags)`` gives them (BGR channel order), or None when
    the file is missing or unreadable.

    A PNG read unchanged is decoded by imagecodecs (zlib-ng and libpng's filters, without OpenCV's copies:
    half the time of ``cv2.imread`` on 1280x960 frames, grey or colour; bench/bench_reconstruct.py), its
    RGB(A) turned to BGR(A); anything else, and a PNG imagecodecs refuses, by OpenCV.
    """
    p = Path(path)
    if flags == cv2.IMREAD_UNCHANGED and p.suffix.lower() == ".png":
        try:
            import imagecodecs

            img = imagecodecs.png_decode(p.read_bytes())
        except Exception:  # not a PNG imagecodecs reads (or no such file): OpenCV decides
            img = None
        if img is not None:
            if img.ndim == 3 and img.shape[2] in (3, 4):  # cvtColor: 10x faster than numpy's fancy index
                img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR if img.shape[2] == 3 else cv2.COLOR_RGBA2BGRA)
            elif img.ndim == 3 and img.shape[2] == 1:
                img = img[:, :, 0]
            return img
    return cv2.imread(str(p), flags)


def _frame_from_dict(d: dict[str, Any], path: Path, i: int) -> Frame:
    try:
        role = str(d["role"])
        file = str(d["file"])
    except (KeyError, TypeError):
        raise FormatError(f"{path}: frames[{i}] needs 'file' and 'role'") from None
    if role not in ROLES:
        raise FormatError(f"{path}: frames[{i}] has role '{role}', expected one of {', '.join(ROLES)}")
    laser = d.get("laser")
    pose = d.get("pose")
    return Frame(
        file=file,
        role=role,
        turntable_step=int(d.get("turntable_step", 0)),
        laser=None if laser is None else int(laser),
        laser_step=int(d.get("laser_step", 0)),
        laser_on=bool(d.get("laser_on", laser is not None and role == "laser")),
        pose=None if pose is None else int(pose),
    )


def read_capture(path: Path | str) -> Capture:
    """Read a capture directory's ``capture.json`` (images are decoded on demand)."""
    path = Path(path)
    if not path.is_dir():
        raise FormatError(f"{path}: no such capture directory")
    jpath = path / "capture.json"
    doc = read_json(jpath)
    check_format(doc, jpath, CAPTURE_FORMAT, CAPTURE_MAJOR)
    kind = doc.get("kind")
    if kind not in KINDS:
        raise FormatError(f"{jpath}: kind '{kind}' is not one of {', '.join(KINDS)}")
    try:
        w, h = (int(v) for v in doc["image_size"])
    except (KeyError, TypeError, ValueError):
        raise FormatError(f"{jpath}: 'image_size' must be [width, height]") from None
    known = {"format", "kind", "image_size", "turntable", "lasers", "board", "device", "frames"}
    return Capture(
        path=path,
        kind=kind,
        image_size=(w, h),
        turntable_steps_per_revolution=int((doc.get("turntable") or {}).get("steps_per_revolution", 3200)),
        lasers=list(doc.get("lasers") or []),
        board=doc.get("board"),
        device=dict(doc.get("device") or {}),
        frames=[_frame_from_dict(d, jpath, i) for i, d in enumerate(doc.get("frames") or [])],
        extra={k: v for k, v in doc.items() if k not in known},
    )


class CaptureWriter:
    """Writes a capture directory frame by frame; ``capture.json`` is valid after every frame.

    Use :meth:`create` for a new capture and :meth:`resume` to append to an interrupted one.
    """

    def __init__(self, path: Path, doc: dict[str, Any]) -> None:
        self.path = Path(path)
        self._doc = doc
        (self.path / "frames").mkdir(parents=True, exist_ok=True)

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
            raise FormatError(f"{path}: already holds a capture (use --resume to continue it, or another -o)")
        if overwrite and (path / "frames").is_dir():
            for p in (path / "frames").glob("*.png"):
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
        read_capture(path)  # validates
        doc = read_json(path / "capture.json")
        listed = {f["file"] for f in doc["frames"]}
        for p in (path / "frames").glob("*.png"):
            if f"frames/{p.name}" not in listed:
                p.unlink()  # written but never recorded: the interruption came between the two
        return cls(path, doc)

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
        tmp = self.path / "frames" / f".{n:06d}.tmp.png"
        if not cv2.imwrite(str(tmp), img, PNG_PARAMS):
            raise FormatError(f"{self.path}: cannot write {rel}")
        tmp.replace(self.path / rel)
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
