"""Import a folder of frames from any scanner into a capture directory (``fabscan.capture/1``).

Each frame's role (``laser``, ``background``, ``texture``, ``board``) and scanner state (turntable
step or angle, laser id, laser step or angle, pose group) come from file-name patterns, one or more
per role, or from a sidecar file (CSV or TOML, one row per file), or both (then they must agree).
See ``docs/import.md`` for the pattern syntax, the sidecar's columns and a worked example.

Pattern syntax (matched against the file's path relative to the source folder, ``/``-separated,
the whole path): ``{step}``, ``{laser}``, ``{laser_step}`` (integers), ``{angle}``, ``{laser_angle}``
(degrees, converted to steps), ``{index}`` (a frame number: the table turned by ``--index-degrees``
per number), ``{pose}`` (any text: frames with the same text show one board pose),
``*`` (any characters but ``/``); everything else is literal. ``re:REGEX`` is a Python regular
expression whose named groups are those fields.

Everything is checked before anything is written: readable 8-bit images of one size, roles that fit
the capture kind, one frame per role and scanner state, each laser frame's background partner (or
none at all: a laser-on-only capture, said in the summary), the declared laser colour against the
stripe in the laser frames, and angles that are whole steps. The capture is built in a temporary
folder beside the output and renamed into place at the end.

Frames: JPEG and 8-bit grey/BGR PNG files are copied byte for byte (``frames/000000.jpg`` or
``.png``; every reader decodes them with OpenCV, so the pixels are the source's); JPEGs whose EXIF
orientation would make readers disagree, PNGs with alpha and every other format are written as
lossless PNG of the pixels as stored (EXIF orientation ignored: the sensor's frame, which a camera
calibration describes).
"""

from __future__ import annotations

import csv
import math
import os
import re
import shutil
import tempfile
import time
import tomllib
from collections import Counter
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from acquire.capture import CAPTURE_FORMAT, CAPTURE_MAJOR, KINDS, PNG_PARAMS, ROLES, read_capture
from calib.errors import FabScanError, FormatError
from calib.fileformat import read_text, write_json_atomic
from calib.rig import LASER_COLOURS, laser_colour_name

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp")
ROLE_ORDER = {"texture": 0, "board": 1, "background": 2, "laser": 3}  # frames of one pose, in capture order

# pattern field -> (canonical state key, regex)
_INT = r"[+-]?\d+"
_FLOAT = r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)"
PATTERN_FIELDS = {
    "step": ("turntable_step", _INT),
    "angle": ("turntable_angle_deg", _FLOAT),
    "laser": ("laser", _INT),
    "laser_step": ("laser_step", _INT),
    "laser_angle": ("laser_angle_deg", _FLOAT),
    "pose": ("pose", r"[^/]+?"),
    "index": ("index", r"\d+"),
}
STATE_KEYS = ("turntable_step", "turntable_angle_deg", "laser", "laser_step", "laser_angle_deg", "pose")
SIDECAR_KEYS = ("file", "role", *STATE_KEYS)

# which roles each kind may hold, and which it needs
KIND_ROLES = {
    "scan": {"laser", "background", "texture"},
    "camera-calibration": {"board"},
    "laser-calibration": {"board", "laser", "background"},
    "turntable-calibration": {"board", "laser", "background"},
}
KIND_NEEDS = {"scan": ("laser",), "camera-calibration": ("board",), "laser-calibration": ("board", "laser"),
              "turntable-calibration": ("board",)}

COLOUR_SAMPLE_FRAMES = 6  # laser frames per laser whose stripe colour is checked
STRIPE_EXCESS = 20.0  # grey levels a row's stripe pixel must exceed the other channels by (or, white, all rise)
STRIPE_NOISE_K = 8.0  # ... and this many times the row's robust noise (dark webcam frames are noisy in colour)
STRIPE_MAX_WIDTH = 31  # px: laser-on-only frames, features wider than this are the scene, not a stripe


def natural_key(text: str) -> tuple:
    """Sort key that orders ``frame2`` before ``frame10``."""
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", text))


@dataclass(frozen=True)
class FramePattern:
    """A file-name pattern for one role: ``text`` as the user gave it, compiled to ``regex``."""

    role: str
    text: str
    regex: re.Pattern

    @classmethod
    def parse(cls, role: str, text: str) -> FramePattern:
        """Compile a ``{field}`` pattern or an ``re:REGEX`` for ``role``; a bad one is a one-line error."""
        if role not in ROLES:
            raise FabScanError(f"frame role '{role}' is not one of {', '.join(ROLES)}")
        where = f"{_option(role)} '{text}'"
        if text.startswith("re:"):
            try:
                rx = re.compile(text[3:])
            except re.error as e:
                raise FabScanError(f"{where}: not a valid regular expression ({e})") from None
            unknown = set(rx.groupindex) - set(PATTERN_FIELDS)
            if unknown:
                raise FabScanError(f"{where}: unknown group(s) {', '.join(sorted(unknown))} "
                                   f"(fields: {', '.join(PATTERN_FIELDS)})")
            return cls(role, text, rx)
        parts, seen, pos = [], set(), 0
        for m in re.finditer(r"\{([^{}]*)\}|\*", text):
            parts.append(re.escape(text[pos:m.start()]))
            pos = m.end()
            if m.group(0) == "*":
                parts.append(r"[^/]*")
                continue
            name = m.group(1)
            if name not in PATTERN_FIELDS:
                raise FabScanError(f"{where}: unknown field {{{name}}} (fields: "
                                   + ", ".join(f"{{{f}}}" for f in PATTERN_FIELDS) + ")")
            if name in seen:
                raise FabScanError(f"{where}: field {{{name}}} appears twice")
            seen.add(name)
            parts.append(f"(?P<{name}>{PATTERN_FIELDS[name][1]})")
        parts.append(re.escape(text[pos:]))
        if "{" in text[pos:] or "}" in text[pos:]:
            raise FabScanError(f"{where}: unbalanced brace")
        return cls(role, text, re.compile("".join(parts)))

    @property
    def label(self) -> str:
        return f"{_option(self.role)} '{self.text}'"

    def match(self, relpath: str) -> dict[str, str] | None:
        """The fields of ``relpath`` (canonical state keys → text) if the whole path matches, else None."""
        m = self.regex.fullmatch(relpath)
        if m is None:
            return None
        return {PATTERN_FIELDS[k][0]: v for k, v in m.groupdict().items() if v is not None}


def _option(role: str) -> str:
    return f"--{role}-files"


@dataclass
class _Record:
    """One frame record being built: a source file, its role, and its state fields with their origin."""

    src: str  # path relative to the source folder
    role: str
    fields: dict[str, tuple[str, str]]  # canonical key -> (text, where it came from)
    origin: str
    turntable_step: int = 0
    laser: int | None = None
    laser_step: int = 0
    pose: int | None = None

    @property
    def pose_key(self) -> tuple[str, int]:
        return ("pose", self.pose) if self.pose is not None else ("turntable_step", self.turntable_step)

    def where(self) -> str:
        return f"pose {self.pose}" if self.pose is not None else f"turntable step {self.turntable_step}"


@dataclass
class _Image:
    """What decoding a source file told us."""

    size: tuple[int, int]  # (width, height) px
    channels: int  # 1 grey, 3 BGR, 4 BGRA
    copy: bool  # the file can be copied byte for byte
    suffix: str  # the frame file's suffix in the capture
    note: str | None = None


@dataclass
class ImportSummary:
    """What :func:`import_frames` made."""

    path: Path
    kind: str
    image_size: tuple[int, int]
    frames: int  # frame records in capture.json
    files: int  # image files written
    roles: dict[str, str]  # role -> one line saying what there is
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def lines(self) -> list[str]:
        """The summary a command prints: one line for the capture, one per role, then the notes."""
        out = [f"imported {self.frames} frames ({self.files} files) into {self.path}: a {self.kind} capture, "
               f"{self.image_size[0]}x{self.image_size[1]} px ({self.seconds:.1f} s)"]
        out += [f"  {role}: {text}" for role, text in self.roles.items()]
        out += [f"  note: {n}" for n in self.notes]
        return out


# ---------------------------------------------------------------- the source folder and its rules


def list_images(source: Path) -> list[str]:
    """Image files under ``source`` (recursively), as ``/``-separated relative paths, in natural order."""
    found = []
    for dirpath, dirnames, filenames in os.walk(source):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in filenames:
            if name.lower().endswith(IMAGE_SUFFIXES) and not name.startswith("."):
                found.append((Path(dirpath) / name).relative_to(source).as_posix())
    return sorted(found, key=natural_key)


def read_sidecar(path: Path | str) -> list[tuple[str, dict[str, str]]]:
    """Rows of a sidecar file: ``(where, {column: text})``, ``where`` naming the file and row.

    CSV: a header row with ``file``, ``role`` and any of the state columns
    (``turntable_step``, ``turntable_angle_deg``, ``laser``, ``laser_step``, ``laser_angle_deg``,
    ``pose``); empty cells are absent. TOML: an array of tables ``[[frames]]`` with the same keys.
    """
    path = Path(path)
    text = read_text(path)
    rows: list[tuple[str, dict[str, str]]] = []
    if path.suffix.lower() == ".toml":
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise FormatError(f"{path}: not valid TOML ({e})") from None
        frames = doc.get("frames")
        if not isinstance(frames, list) or not all(isinstance(f, dict) for f in frames):
            raise FormatError(f"{path}: expected an array of tables [[frames]], one per file")
        unknown_top = set(doc) - {"frames"}
        if unknown_top:
            raise FormatError(f"{path}: unknown key(s) {', '.join(sorted(unknown_top))} (only [[frames]])")
        for i, f in enumerate(frames):
            rows.append((f"{path} frames[{i}]", {str(k): _toml_text(v) for k, v in f.items()}))
    elif path.suffix.lower() == ".csv":
        lines = text.splitlines()
        reader = csv.DictReader(lines, skipinitialspace=True)
        if reader.fieldnames is None:
            raise FormatError(f"{path}: empty sidecar (expected a header row: file,role,...)")
        header = [h.strip() for h in reader.fieldnames]
        for i, row in enumerate(reader):
            if None in row:
                raise FormatError(f"{path} line {reader.line_num}: more cells than the header has columns")
            rows.append((f"{path} line {reader.line_num}",
                         {k.strip(): (v or "").strip() for k, v in zip(header, row.values())
                          if (v or "").strip() != ""}))
    else:
        raise FormatError(f"{path}: a sidecar is a .csv or a .toml file")
    for where, row in rows:
        unknown = set(row) - set(SIDECAR_KEYS)
        if unknown:
            raise FormatError(f"{where}: unknown column(s) {', '.join(sorted(unknown))} "
                              f"(columns: {', '.join(SIDECAR_KEYS)})")
        for key in ("file", "role"):
            if key not in row:
                raise FormatError(f"{where}: has no '{key}'")
        if row["role"] not in ROLES:
            raise FormatError(f"{where}: role '{row['role']}' is not one of {', '.join(ROLES)}")
    return rows


def _toml_text(v: Any) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    return repr(v) if isinstance(v, float) else str(v)


def _records(source: Path, files: list[str], patterns: Sequence[FramePattern],
             sidecar: Path | None) -> tuple[list[_Record], list[str]]:
    """Frame records from the patterns and the sidecar, and the files neither names."""
    by_file: dict[str, list[_Record]] = {}
    used: set[FramePattern] = set()
    for rel in files:
        hits = [(p, f) for p in patterns if (f := p.match(rel)) is not None]
        if len(hits) > 1:
            raise FabScanError(
                f"{source / rel}: matches both {hits[0][0].label} and {hits[1][0].label}; make the patterns "
                "exclusive (a file under two roles is listed twice in a sidecar, or see --board-from-laser)")
        if hits:
            p, f = hits[0]
            used.add(p)
            by_file[rel] = [_Record(rel, p.role, {k: (v, f"the file name by {p.label}") for k, v in f.items()},
                                    p.label)]
    for p in patterns:
        if p not in used:
            raise FabScanError(f"{p.label} matches no file in {source}")
    if sidecar is not None:
        present = set(files)
        sidecar_roles: dict[tuple[str, str], str] = {}
        for where, row in read_sidecar(sidecar):
            rel = Path(row["file"]).as_posix()
            if rel not in present:
                raise FabScanError(f"{where}: file '{row['file']}' is not an image in {source}")
            role = row["role"]
            if (rel, role) in sidecar_roles:
                raise FabScanError(f"{where}: lists {rel} as a {role} frame again (also {sidecar_roles[rel, role]})")
            sidecar_roles[rel, role] = where
            state = {k: (v, where) for k, v in row.items() if k in STATE_KEYS}
            recs = by_file.setdefault(rel, [])
            from_pattern = [r for r in recs if r.origin.startswith("--")]
            if from_pattern:
                r = from_pattern[0]
                if r.role != role:
                    raise FabScanError(f"{where}: says {rel} is a {role} frame but its name matches {r.origin} "
                                       f"(role {r.role})")
                for k, (v, w) in state.items():
                    if k in r.fields and not _same_value(k, r.fields[k][0], v):
                        raise FabScanError(f"{where}: {k} {v} contradicts {r.fields[k][0]} from {r.fields[k][1]} "
                                           f"({rel})")
                    r.fields.setdefault(k, (v, w))
            else:
                recs.append(_Record(rel, role, state, where))
    records = [r for rel in files for r in by_file.get(rel, [])]
    ignored = [rel for rel in files if rel not in by_file]
    return records, ignored


def _same_value(key: str, a: str, b: str) -> bool:
    if key == "pose":
        return a.strip() == b.strip()
    try:
        return float(a) == float(b)
    except ValueError:
        return a.strip() == b.strip()


# ---------------------------------------------------------------- state: steps, lasers, poses


def angle_to_steps(text: str, steps_per_revolution: int, where: str) -> int:
    """Whole steps for an angle in degrees written as ``text``.

    The angle is accepted when the nearest whole step lies within the rounding of its printed
    digits and within 0.1 step (``0.11`` at 3200 steps per revolution is 0.978 steps, and ``0.11``
    may stand for anything in [0.105, 0.115]°: step 1); otherwise it is not a whole number of steps
    and refused (``0.2`` is 1.78 steps: refused, though 0.225° = 2 steps also prints as ``0.2``).
    """
    try:
        deg = float(text)
    except ValueError:
        raise FabScanError(f"{where}: angle '{text}' is not a number of degrees") from None
    if not math.isfinite(deg):
        raise FabScanError(f"{where}: angle '{text}' is not finite")
    steps = deg * steps_per_revolution / 360.0
    digits = text.strip().lstrip("+-")
    decimals = len(digits.split(".")[1]) if "." in digits and "e" not in digits.lower() else 0
    slack = min(0.5 * 10.0 ** (-decimals) * steps_per_revolution / 360.0, 0.1) + 1e-9 * max(1.0, abs(steps))
    nearest = round(steps)
    if abs(steps - nearest) > slack:
        raise FabScanError(
            f"{where}: {deg:g}° is {steps:.4f} steps at {steps_per_revolution} steps per revolution, not a whole "
            "step (give the right --steps-per-revolution)")
    return int(nearest)


def _integer(text: str, where: str, what: str) -> int:
    try:
        v = float(text)
    except ValueError:
        raise FabScanError(f"{where}: {what} '{text}' is not an integer") from None
    if not v.is_integer():
        raise FabScanError(f"{where}: {what} '{text}' is not an integer")
    return int(v)


def _resolve_state(records: list[_Record], kind: str, spr: int, laser_spr: int, laser_id: int,
                   index_degrees: str | None = None) -> None:
    """Fill every record's turntable step, laser, laser step and pose from its fields.

    ``{index}`` (a frame number) is a turntable angle of ``index × index_degrees``, which must be a
    whole step (exactly: ``index_degrees`` is taken as written, e.g. ``1.125``).
    """
    per_index = None
    if index_degrees is not None:
        try:
            per_index = Fraction(str(index_degrees).strip())
        except (ValueError, ZeroDivisionError):
            raise FabScanError(f"--index-degrees '{index_degrees}' is not a number of degrees") from None
    pose_texts = sorted({r.fields["pose"][0] for r in records if "pose" in r.fields}, key=natural_key)
    if all(re.fullmatch(_INT, t) for t in pose_texts):
        pose_number = {t: int(t) for t in pose_texts}
    else:
        pose_number = {t: i for i, t in enumerate(pose_texts)}
    for r in records:
        f = r.fields
        steps: list[tuple[int, str, str]] = []  # (step, what gave it, where)
        if "turntable_step" in f:
            text, where = f["turntable_step"]
            steps.append((_integer(text, where, "turntable step"), f"turntable step {text}", where))
        if "turntable_angle_deg" in f:
            text, where = f["turntable_angle_deg"]
            steps.append((angle_to_steps(text, spr, where), f"angle {text}°", where))
        if "index" in f:
            text, where = f["index"]
            if per_index is None:
                raise FabScanError(f"{where}: the {{index}} field needs --index-degrees (the table's turn per "
                                   f"frame number) ({r.src})")
            exact = int(text) * per_index * spr / 360
            if exact.denominator != 1:
                raise FabScanError(f"{where}: frame {int(text)} × {index_degrees}° is {float(exact):.4f} steps at "
                                   f"{spr} steps per revolution, not a whole step ({r.src})")
            steps.append((int(exact), f"frame {int(text)} × {index_degrees}°", where))
        for other in steps[1:]:
            if other[0] != steps[0][0]:
                raise FabScanError(f"{other[2]}: {other[1]} is step {other[0]}, but {steps[0][2]} gives step "
                                   f"{steps[0][0]} ({r.src})")
        r.turntable_step = steps[0][0] if steps else 0
        lsteps = []
        if "laser_step" in f:
            lsteps.append((_integer(f["laser_step"][0], f["laser_step"][1], "laser step"), f["laser_step"]))
        if "laser_angle_deg" in f:
            lsteps.append((angle_to_steps(f["laser_angle_deg"][0], laser_spr, f["laser_angle_deg"][1]),
                           f["laser_angle_deg"]))
        if len(lsteps) == 2 and lsteps[0][0] != lsteps[1][0]:
            raise FabScanError(f"{lsteps[1][1][1]}: laser angle {lsteps[1][1][0]}° is laser step {lsteps[1][0]}, "
                               f"but {lsteps[0][1][1]} gives {lsteps[0][0]} ({r.src})")
        r.laser_step = lsteps[0][0] if lsteps else 0
        if r.role == "laser":
            r.laser = _integer(f["laser"][0], f["laser"][1], "laser id") if "laser" in f else int(laser_id)
            if r.laser < 0:
                raise FabScanError(f"{f['laser'][1]}: laser id {r.laser} is negative ({r.src})")
        elif "laser" in f:
            raise FabScanError(f"{f['laser'][1]}: a {r.role} frame has no laser on, so it takes no laser id "
                               f"({r.src})")
        r.pose = pose_number[f["pose"][0]] if "pose" in f else None
    # hand-held camera-calibration views: each its own pose, in file order, unless the rules say otherwise
    boards = [r for r in records if r.role == "board"]
    if kind == "camera-calibration" and not any(
            k in r.fields for r in boards for k in ("turntable_step", "turntable_angle_deg", "index", "pose")):
        for i, r in enumerate(boards):
            r.pose = i


def _check_unique(records: list[_Record]) -> None:
    """Two frames with the same role and scanner state are ambiguous."""
    seen: dict[tuple, _Record] = {}
    for r in records:
        if r.role == "laser":
            key = (r.role, r.pose_key, r.laser, r.laser_step)
            state = f"{r.where()}, laser {r.laser}, laser step {r.laser_step}"
        elif r.role == "background":
            key = (r.role, r.pose_key, r.laser_step)
            state = f"{r.where()}, laser step {r.laser_step}"
        else:
            key = (r.role, r.pose_key)
            state = r.where()
        if key in seen:
            o = seen[key]
            rule = o.origin if o.origin == r.origin else f"{o.origin} and {r.origin}"
            raise FabScanError(f"{r.src} and {o.src} are both {r.role} frames at {state} ({rule}); "
                               "give each its own step, laser, laser step or pose")
        seen[key] = r


def _check_roles(records: list[_Record], kind: str, board: dict | None, board_from_laser: bool) -> list[str]:
    """Roles against the kind; laser/background partners. Returns notes for the summary."""
    notes = []
    roles = Counter(r.role for r in records)
    if not records:
        raise FabScanError("no frame to import: no file matched the patterns or the sidecar")
    for role in roles:
        if role not in KIND_ROLES[kind]:
            first = next(r for r in records if r.role == role)
            raise FabScanError(f"{first.src}: a {kind} capture has no {role} frames ({first.origin}); "
                               f"give --kind or drop the rule")
    if kind != "scan" and board is None:
        raise FabScanError(f"a {kind} capture needs the board: give --board, e.g. chessboard:9x6:30mm")
    for role in KIND_NEEDS[kind]:
        if not roles[role] and not (role == "board" and board_from_laser and roles["laser"]):
            raise FabScanError(f"a {kind} capture needs {role} frames and none matched (give {_option(role)})")
    lasers = [r for r in records if r.role == "laser"]
    backgrounds = {(r.pose_key, r.laser_step): r for r in records if r.role == "background"}
    unpaired = [r for r in lasers if (r.pose_key, r.laser_step) not in backgrounds]
    if lasers and unpaired and len(unpaired) < len(lasers):
        r = unpaired[0]
        raise FabScanError(
            f"{r.src}: laser frame at {r.where()}, laser step {r.laser_step} has no background frame, while "
            f"{len(lasers) - len(unpaired)} of {len(lasers)} laser frames have one (check {_option('background')})")
    if lasers and len(unpaired) == len(lasers):
        notes.append(f"laser-on only: none of the {len(lasers)} laser frames has a background frame; "
                     "calibrate laser and reconstruct estimate the background themselves")
    partnered = {(r.pose_key, r.laser_step) for r in lasers}
    orphans = [r for r in records if r.role == "background" and (r.pose_key, r.laser_step) not in partnered]
    if orphans:
        notes.append(f"{len(orphans)} background frames have no laser frame at their state (e.g. {orphans[0].src}); "
                     "kept, unused")
    if kind == "laser-calibration":
        board_poses = {r.pose_key for r in records if r.role == "board"}
        for r in lasers:
            if r.pose_key not in board_poses and not board_from_laser:
                raise FabScanError(f"{r.src}: laser frame at {r.where()} has no board frame of its pose "
                                   f"(give {_option('board')} or --board-from-laser)")
    return notes


def _add_boards_from_laser(records: list[_Record]) -> int:
    """A board record for every pose that has laser frames but no board frame: its first laser frame's image."""
    have = {r.pose_key for r in records if r.role == "board"}
    added = []
    for r in records:
        if r.role == "laser" and r.pose_key not in have:
            have.add(r.pose_key)
            added.append(_Record(r.src, "board", dict(r.fields), "--board-from-laser",
                                 r.turntable_step, None, r.laser_step, r.pose))
    records.extend(added)
    return len(added)


# ---------------------------------------------------------------- images


def _probe(path: Path) -> tuple[np.ndarray, _Image]:
    """Decode one source image as every reader will (``IMREAD_UNCHANGED``) and decide how to store it."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FormatError(f"{path}: not a readable image")
    if img.dtype != np.uint8:
        raise FormatError(f"{path}: is a {img.dtype} image; frames are 8-bit (convert it, e.g. to 8-bit PNG)")
    channels = 1 if img.ndim == 2 else img.shape[2]
    if channels not in (1, 3, 4):
        raise FormatError(f"{path}: has {channels} channels; frames are grey or BGR")
    h, w = img.shape[:2]
    suffix = path.suffix.lower()
    if suffix in (".jpg", ".jpeg"):
        # readers that apply EXIF orientation (IMREAD_COLOR, IMREAD_GRAYSCALE) and those that do not
        # (IMREAD_UNCHANGED) would see other pixels: store the pixels as the sensor wrote them
        a = cv2.imread(str(path), cv2.IMREAD_REDUCED_GRAYSCALE_8)
        b = cv2.imread(str(path), cv2.IMREAD_REDUCED_GRAYSCALE_8 | cv2.IMREAD_IGNORE_ORIENTATION)
        if a is None or b is None or a.shape != b.shape or not np.array_equal(a, b):
            return img, _Image((w, h), channels, False, ".png", "EXIF orientation ignored")
        return img, _Image((w, h), channels, True, ".jpg")
    if suffix == ".png" and channels != 4:
        return img, _Image((w, h), channels, True, ".png")
    return img, _Image((w, h), channels, False, ".png", "alpha dropped" if channels == 4 else None)


def _as_frame(img: np.ndarray) -> np.ndarray:
    return img[:, :, :3] if img.ndim == 3 and img.shape[2] == 4 else img


def _probe_all(source: Path, files: list[str], workers: int | None) -> dict[str, _Image]:
    """Decode every file once (in parallel: OpenCV releases the GIL) and check they share one size."""
    def one(rel: str) -> tuple[str, _Image]:
        return rel, _probe(source / rel)[1]

    with ThreadPoolExecutor(max_workers=workers or min(8, os.cpu_count() or 1)) as pool:
        info = dict(pool.map(one, files))
    first = files[0]
    for rel in files:
        if info[rel].size != info[first].size:
            w, h = info[rel].size
            w0, h0 = info[first].size
            raise FormatError(f"{source / rel}: is {w}x{h} px but {first} is {w0}x{h0} px "
                              "(the frames of one capture have one size)")
    return info


def stripe_rows(laser: np.ndarray, background: np.ndarray | None) -> dict[str, int]:
    """How many image rows hold a stripe of each laser colour, for a BGR laser frame.

    With a background frame, a row holds a red, green or blue stripe where some pixel's change
    ``laser - background`` in that channel exceeds the mean change of the other two by
    :data:`STRIPE_EXCESS` grey levels over the row's median (and by :data:`STRIPE_NOISE_K` times the
    row's robust noise), and a white stripe where some pixel rises by that much in every channel.
    Without one (laser-on only), the excess of that channel over the other two is taken in the frame
    itself, after a horizontal top-hat that keeps only features narrower than
    :data:`STRIPE_MAX_WIDTH` px (a coloured wall or object is no stripe); white cannot be told from
    the scene then and is not counted. Grey things (a board's black and white squares, lit or not)
    have no excess and count for no colour. Laser-on-only evidence is weak on colourful scenes: the
    counts are meant to catch a colour that is clearly not there.
    """
    img = laser[:, :, :3].astype(np.float32)
    d = img - background[:, :, :3].astype(np.float32) if background is not None else img
    narrow = cv2.getStructuringElement(cv2.MORPH_RECT, (STRIPE_MAX_WIDTH, 1))
    rows = {}
    for name, ch in LASER_COLOURS.items():
        if ch is None:
            if background is None:
                continue
            e = d.min(axis=2)
        else:
            others = [c for c in range(3) if c != ch]
            e = d[:, :, ch] - 0.5 * (d[:, :, others[0]] + d[:, :, others[1]])
            if background is None:  # a coloured wall or object is wide; a stripe is narrow
                e = cv2.morphologyEx(np.ascontiguousarray(e), cv2.MORPH_TOPHAT, narrow)
        med = np.median(e, axis=1)
        noise = 1.4826 * np.median(np.abs(e - med[:, None]), axis=1)
        peak = e.max(axis=1) - med
        rows[name] = int(np.count_nonzero(peak >= np.maximum(STRIPE_EXCESS, STRIPE_NOISE_K * noise)))
    return rows


def _check_colours(source: Path, records: list[_Record], colours: dict[int, str],
                   info: dict[str, _Image]) -> list[str]:
    """Refuse a declared laser colour the laser frames do not show; notes on what was checked."""
    notes = []
    backgrounds = {(r.pose_key, r.laser_step): r for r in records if r.role == "background"}
    for lid in sorted(colours):
        frames = [r for r in records if r.role == "laser" and r.laser == lid]
        if not frames:
            continue
        if info[frames[0].src].channels == 1:
            notes.append(f"laser {lid}: grey frames, their own signal; the colour ({colours[lid]}) is not checked")
            continue
        wanted = colours[lid]
        if wanted == "white" and not any(backgrounds.get((r.pose_key, r.laser_step)) for r in frames):
            notes.append(f"laser {lid}: white, laser-on only: the colour is not checked")
            continue
        idx = np.unique(np.linspace(0, len(frames) - 1, min(COLOUR_SAMPLE_FRAMES, len(frames))).round().astype(int))
        total: Counter = Counter()
        first_bad = None
        n_rows = 0
        for i in idx:
            r = frames[int(i)]
            bg = backgrounds.get((r.pose_key, r.laser_step))
            laser_img = _as_frame(_probe(source / r.src)[0])
            bg_img = None if bg is None else _as_frame(_probe(source / bg.src)[0])
            if bg_img is not None and bg_img.ndim != 3:
                bg_img = None
            rows = stripe_rows(laser_img, bg_img)
            n_rows += laser_img.shape[0]
            total.update(rows)
            best = max(rows, key=rows.get)
            if first_bad is None and rows.get(wanted, 0) < 0.5 * rows[best]:
                first_bad = (r.src, best)
        best = max(total, key=total.get)
        if total[best] < max(10, 0.01 * n_rows):
            raise FabScanError(
                f"{source / frames[int(idx[0])].src}: no laser stripe found in the laser frames of laser {lid} "
                f"({len(idx)} checked; rows with a stripe: {_rows_text(total)}); check {_option('laser')} "
                "and --background-files, or give --no-colour-check")
        if total[wanted] < 0.5 * total[best]:
            src, seen = first_bad if first_bad is not None else (frames[int(idx[0])].src, best)
            raise FabScanError(
                f"{source / src}: laser {lid} is declared {wanted} but its frames show a {seen} stripe (rows with "
                f"a stripe over {len(idx)} frames: {_rows_text(total)}); give --laser-colour {seen}")
        others = sorted((k for k in total if k != wanted), key=total.get, reverse=True)
        weak = total[wanted] < 1.5 * total[others[0]] if others else False
        notes.append(f"laser {lid}: {wanted} stripe found ({total[wanted]} rows over {len(idx)} frames checked"
                     + (f"; weak evidence: {_rows_text(total)}" if weak else "") + ")")
    return notes


def _rows_text(rows: Mapping[str, int]) -> str:
    return ", ".join(f"{k} {rows[k]}" for k in LASER_COLOURS if k in rows)


# ---------------------------------------------------------------- the import


def parse_laser_colours(values: Sequence[str] | str | None) -> dict[int | None, str]:
    """``red`` (every laser) or ``ID=COLOUR`` items → ``{id or None: colour}``; one-line errors."""
    if values is None:
        return {}
    if isinstance(values, str):
        values = [values]
    out: dict[int | None, str] = {}
    for item in values:
        for part in str(item).split(","):
            part = part.strip()
            if not part:
                continue
            key, sep, colour = part.rpartition("=")
            lid = None
            if sep:
                try:
                    lid = int(key)
                except ValueError:
                    raise FabScanError(f"--laser-colour '{part}': expected COLOUR or ID=COLOUR, e.g. 0=green") from None
            out[lid] = laser_colour_name(colour, f"--laser-colour '{part}'")
    return out


def import_frames(
    source: Path | str,
    output: Path | str,
    *,
    kind: str = "scan",
    patterns: Mapping[str, Sequence[str]] | None = None,
    sidecar: Path | str | None = None,
    steps_per_revolution: int = 3200,
    laser_steps_per_revolution: int | None = None,
    laser_colours: Mapping[int | None, str] | Sequence[str] | str | None = None,
    laser_id: int = 0,
    index_degrees: float | str | None = None,
    board: Any = None,
    board_base_mm: float | None = None,
    board_from_laser: bool = False,
    check_colour: bool = True,
    overwrite: bool = False,
    device_name: str | None = None,
    workers: int | None = None,
) -> ImportSummary:
    """Turn a folder of frames into a capture directory; nothing is written unless all of it is valid.

    source: the folder of image files (searched recursively).
    output: the capture directory to make; one that holds a capture is replaced only with ``overwrite``.
    kind: ``scan``, ``camera-calibration``, ``laser-calibration`` or ``turntable-calibration``.
    patterns: role → file-name patterns (module docstring); sidecar: a CSV or TOML file, one row per frame.
    steps_per_revolution: turntable microsteps per revolution (angles → steps);
    laser_steps_per_revolution: the same for a laser on a stepper (default: the turntable's).
    laser_colours: ``"green"`` for every laser, ``{0: "red", 1: "green"}`` or ``["0=red", "1=green"]``
    (default red). laser_id: the id of the laser frames whose names carry no ``{laser}`` field.
    index_degrees: the table's turn per frame number, for patterns with ``{index}`` (``1.125``: frame
    ``n`` is at ``n × 1.125``°, which must be a whole step).
    board: a ``--board`` string (``calib.boards.parse_board``) or an object with ``to_dict()``;
    stored as its ``to_dict()``, with ``base_mm`` (mm above the table of the board's lowest row of
    points) when given. board_from_laser: a pose without a board frame uses its laser frame as its
    board frame (one file under two roles: laser-on images of the board without a laser-off one).
    check_colour: refuse a declared colour the laser frames do not show.
    Returns what was made; every problem is a one-line :class:`FabScanError` naming the file and the rule.
    """
    t0 = time.perf_counter()
    source, output = Path(source), Path(output)
    if kind not in KINDS:
        raise FabScanError(f"capture kind '{kind}' is not one of {', '.join(KINDS)}")
    if not source.is_dir():
        raise FabScanError(f"{source}: no such folder")
    if int(steps_per_revolution) < 1:
        raise FabScanError(f"steps per revolution must be positive, got {steps_per_revolution}")
    spr = int(steps_per_revolution)
    laser_spr = int(laser_steps_per_revolution or spr)
    if laser_spr < 1:
        raise FabScanError(f"laser steps per revolution must be positive, got {laser_steps_per_revolution}")
    _check_output(output, overwrite)
    if source.resolve() == output.resolve() or output.resolve().is_relative_to(source.resolve()):
        raise FabScanError(f"{output}: the capture cannot be made inside the folder it imports ({source})")
    board_dict = _board_dict(board, board_base_mm)
    compiled = [FramePattern.parse(role, text) for role, texts in (patterns or {}).items() for text in texts]
    if not compiled and sidecar is None:
        raise FabScanError("give file-name patterns (--laser-files, --background-files, --texture-files, "
                           "--board-files) or a --sidecar")
    files = list_images(source)
    if not files:
        raise FabScanError(f"{source}: holds no image files ({', '.join(IMAGE_SUFFIXES)})")
    records, ignored = _records(source, files, compiled, Path(sidecar) if sidecar is not None else None)
    _resolve_state(records, kind, spr, laser_spr, laser_id, index_degrees)
    if board_from_laser:
        added = _add_boards_from_laser(records)
    notes = _check_roles(records, kind, board_dict, board_from_laser)
    _check_unique(records)
    if board_from_laser:
        notes.append(f"--board-from-laser: {added} laser frames are also their pose's board frame")
    used = sorted({r.src for r in records}, key=natural_key)
    info = _probe_all(source, used, workers)
    grey = {info[r.src].channels == 1 for r in records if r.role in ("laser", "background")}
    if len(grey) > 1:
        first = next(r for r in records if r.role in ("laser", "background") and info[r.src].channels == 1)
        raise FormatError(f"{source / first.src}: is grey but other laser/background frames are colour; "
                          "a laser frame and its background must be alike")
    lasers = sorted({r.laser for r in records if r.role == "laser"})
    colour_map = parse_laser_colours(laser_colours) if not isinstance(laser_colours, Mapping) else {
        k: laser_colour_name(v, f"laser {k} colour") for k, v in laser_colours.items()}
    for lid in colour_map:
        if lid is not None and lid not in lasers:
            raise FabScanError(f"--laser-colour names laser {lid}, but the laser frames are of laser(s) "
                               f"{', '.join(map(str, lasers)) or 'none'}")
    colours = {lid: colour_map.get(lid, colour_map.get(None, "red")) for lid in lasers}
    if check_colour and lasers:
        notes += _check_colours(source, records, colours, info)
    stored = Counter(info[s].note for s in used if info[s].note)
    for what, n in stored.items():
        notes.append(f"{n} files written as PNG ({what})")
    if ignored:
        notes.append(f"{len(ignored)} image files match no rule and were left out (e.g. {ignored[0]})")
    size = info[used[0]].size
    records.sort(key=lambda r: (r.pose_key[0], r.pose_key[1], ROLE_ORDER[r.role], r.laser_step,
                                -1 if r.laser is None else r.laser))
    frame_file: dict[str, str] = {}
    for r in records:
        if r.src not in frame_file:
            frame_file[r.src] = f"frames/{len(frame_file):06d}{info[r.src].suffix}"
    doc: dict[str, Any] = {
        "format": f"{CAPTURE_FORMAT}/{CAPTURE_MAJOR}",
        "kind": kind,
        "image_size": [int(size[0]), int(size[1])],
        "turntable": {"steps_per_revolution": spr},
        "lasers": [{"id": lid, "steps_per_revolution": laser_spr, "colour": colours[lid]} for lid in lasers],
        "device": {"name": device_name or "imported", "source": str(source.resolve())},
        "frames": [],
    }
    if board_dict is not None:
        doc["board"] = board_dict
    for r in records:
        d = {"file": frame_file[r.src], "role": r.role, "turntable_step": r.turntable_step, "laser": r.laser,
             "laser_step": r.laser_step, "laser_on": r.role == "laser"}
        if r.pose is not None:
            d["pose"] = r.pose
        doc["frames"].append(d)
    doc["import"] = {
        "source": str(source.resolve()),
        "patterns": {role: list(texts) for role, texts in (patterns or {}).items() if texts},
        "sidecar": None if sidecar is None else str(Path(sidecar).resolve()),
        "board_from_laser": bool(board_from_laser),
        "files": {frame_file[rel]: rel for rel in frame_file},
        "notes": notes,
    }
    _write(source, output, doc, frame_file, info, overwrite)
    roles = _role_lines(records, lasers, colours, spr)
    return ImportSummary(output, kind, size, len(records), len(frame_file), roles, notes, time.perf_counter() - t0)


def _board_dict(board: Any, base_mm: float | None) -> dict[str, Any] | None:
    if board is None:
        if base_mm is not None:
            raise FabScanError("--board-base-mm needs --board")
        return None
    if isinstance(board, str):
        from calib.boards import parse_board

        board = parse_board(board)
    d = dict(board.to_dict()) if hasattr(board, "to_dict") else dict(board)
    if base_mm is not None:
        if not math.isfinite(float(base_mm)) or float(base_mm) < 0:
            raise FabScanError(f"--board-base-mm must be a height >= 0 mm, got {base_mm}")
        d["base_mm"] = float(base_mm)
    return d


def _check_output(output: Path, overwrite: bool) -> None:
    if output.exists():
        if not output.is_dir():
            raise FabScanError(f"{output}: exists and is not a folder")
        if (output / "capture.json").exists():
            if not overwrite:
                raise FabScanError(f"{output}: already holds a capture (give --overwrite to replace it)")
        elif any(output.iterdir()):
            raise FabScanError(f"{output}: exists, is not empty and holds no capture; not replacing it")


def _write(source: Path, output: Path, doc: dict, frame_file: dict[str, str], info: dict[str, _Image],
           overwrite: bool) -> None:
    """Build the capture in a temporary folder beside ``output``, check it, and rename it into place."""
    output.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{output.name}.import-", dir=output.parent))
    old = None
    try:
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp's folders are 0700; a capture is an ordinary folder
        (tmp / "frames").mkdir()
        for rel, name in frame_file.items():
            dst = tmp / name
            if info[rel].copy:
                shutil.copyfile(source / rel, dst)
            else:
                img = _as_frame(_probe(source / rel)[0])
                if not cv2.imwrite(str(dst), img, PNG_PARAMS):
                    raise FormatError(f"{dst}: cannot write")
        write_json_atomic(tmp / "capture.json", doc)
        cap = read_capture(tmp)
        list(cap.laser_pairs(require_background=False))
        if output.exists():
            if not overwrite:  # appeared while we worked
                raise FabScanError(f"{output}: already exists (give --overwrite to replace it)")
            old = output.parent / f"{tmp.name}.old"
            output.rename(old)
        tmp.rename(output)
    except BaseException:
        if old is not None and not output.exists():
            old.rename(output)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _role_lines(records: list[_Record], lasers: list[int], colours: dict[int, str],
                spr: int) -> dict[str, str]:
    lines = {}
    uses = Counter(r.src for r in records)
    for role in ("laser", "background", "texture", "board"):
        rs = [r for r in records if r.role == role]
        if not rs:
            continue
        text = f"{len(rs)} frame{'s' if len(rs) != 1 else ''}"
        if role == "laser" and len(lasers) == 1:
            text += f" of laser {lasers[0]} ({colours[lasers[0]]})"
        elif role == "laser":
            text += " (" + ", ".join(f"laser {lid}, {colours[lid]}: {sum(r.laser == lid for r in rs)}"
                                     for lid in lasers) + ")"
        steps = sorted({r.turntable_step for r in rs})
        poses = sorted({r.pose for r in rs if r.pose is not None})
        if poses:
            text += f", {len(poses)} poses"
        if len(steps) > 1 or steps[0] != 0:
            text += (f", turntable steps {steps[0]}..{steps[-1]} ({len(steps)} positions, "
                     f"{360.0 * (steps[-1] - steps[0]) / spr:.1f}° of {spr} steps per revolution)")
        lsteps = sorted({r.laser_step for r in rs})
        if len(lsteps) > 1 or lsteps[0] != 0:
            text += f", laser steps {', '.join(map(str, lsteps))}"
        shared = sum(1 for r in rs if uses[r.src] > 1)
        if shared:
            text += f" ({shared} share their image with another role)"
        lines[role] = text
    return lines
