"""Checked reading of the toolkit's documents: every value's type, finiteness and range, one line per fault.

Each loader (capture, rig, camera model, marker layout, reference object, scene) reads its document through
a :class:`Fields` over it, so that a bad value is reported the same way everywhere::

    <file>: <key> = <value>: <what it must be>

e.g. ``scan/capture.json: turntable.steps_per_revolution = 0: must be an integer >= 1``. Checked functions
instead of a schema library: no import cost at a command's start (pydantic takes 0.38 s, msgspec 0.08 s to
import on this machine; every check here is plain Python), the message is this one-line form without
reformatting a library's, and the checks a schema cannot say — a zero normal, a laser plane through the
camera centre, two files that disagree — are code in any case (``docs/formats.md``, "Validation").
"""

from __future__ import annotations

import math
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from calib.errors import FormatError

MAX_STEPS_PER_REVOLUTION = 10_000_000
"""More microsteps per revolution than any stepper drive makes (3200 on the FabScan, 51200 at 1/256)."""

MAX_IMAGE_SIDE = 65_535
"""Largest image side a capture or camera model may state (px)."""

MAX_MAGNITUDE = 1e7
"""Largest entry of a vector in a document (mm, px: 10 km is no scanner's)."""

MAX_STEP = 2**53
"""Largest magnitude of a step count (an integer a JSON reader keeps exactly)."""

_MISSING = object()


def show(value: Any, limit: int = 60) -> str:
    """A value as a message shows it: JSON-like, cut to ``limit`` characters."""
    if isinstance(value, str):
        text = f'"{value}"'
    elif value is None:
        text = "null"
    elif isinstance(value, bool):
        text = "true" if value else "false"
    else:
        text = repr(value.tolist() if isinstance(value, np.ndarray) else value)
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


class Fields:
    """Checked access to one object of a document: ``path`` (the file) and ``where`` (its key path) name
    every fault; each getter returns the value converted, or raises a one-line :class:`FormatError`."""

    def __init__(self, doc: Any, path: Path | str, where: str = "") -> None:
        self.path = Path(path)
        self.where = where
        if not isinstance(doc, dict):
            self.fail_value(where or "the document", doc, "must be an object ({...})")
        self.doc: dict[str, Any] = doc

    # ------------------------------------------------------------ messages

    def key(self, name: str) -> str:
        return f"{self.where}.{name}" if self.where else name

    def fail(self, message: str) -> None:
        raise FormatError(f"{self.path}: {message}")

    def fail_value(self, key: str, value: Any, rule: str) -> None:
        raise FormatError(f"{self.path}: {key} = {show(value)}: {rule}")

    # ------------------------------------------------------------ getters

    def has(self, name: str) -> bool:
        return name in self.doc

    def raw(self, name: str, default: Any = _MISSING) -> Any:
        if name not in self.doc:
            if default is _MISSING:
                self.fail(f"{self.key(name)} is missing")
            return default
        return self.doc[name]

    def sub(self, name: str, default: Any = _MISSING, nullable: bool = False) -> "Fields | None":
        """The object under ``name`` (None when absent with ``default`` None, or null with ``nullable``)."""
        v = self.raw(name, default)
        if v is None and (nullable or (default is None and name not in self.doc)):
            return None
        return Fields(v, self.path, self.key(name))

    def items(self, name: str, default: Any = _MISSING) -> list[Any]:
        """The list under ``name`` (absent or null with a ``default``: that)."""
        v = self.raw(name, default)
        if v is None and default is not _MISSING:
            return list(default or [])
        if not isinstance(v, list):
            self.fail_value(self.key(name), v, "must be a list ([...])")
        return v

    def string(self, name: str, default: Any = _MISSING, choices: tuple[str, ...] | None = None,
               nullable: bool = False) -> str | None:
        v = self.raw(name, default)
        if v is None and (nullable or default is None):
            return None
        if not isinstance(v, str) or not v.strip():
            self.fail_value(self.key(name), v, "must be a non-empty string")
        if choices is not None and v not in choices:
            self.fail_value(self.key(name), v, f"must be one of {', '.join(choices)}")
        return v

    def boolean(self, name: str, default: Any = _MISSING) -> bool:
        v = self.raw(name, default)
        if not isinstance(v, bool):
            self.fail_value(self.key(name), v, "must be true or false")
        return v

    def integer(self, name: str, default: Any = _MISSING, minimum: int | None = None,
                maximum: int | None = None, nullable: bool = False, what: str = "") -> int | None:
        v = self.raw(name, default)
        if v is None and nullable:
            return None
        return check_integer(v, self.path, self.key(name), minimum, maximum, what)

    def number(self, name: str, default: Any = _MISSING, minimum: float | None = None,
               maximum: float | None = None, positive: bool = False, nullable: bool = False,
               what: str = "") -> float | None:
        v = self.raw(name, default)
        if v is None and nullable:
            return None
        return check_number(v, self.path, self.key(name), minimum, maximum, positive, what)

    def vector(self, name: str, n: int, nonzero: bool = False, default: Any = _MISSING) -> np.ndarray:
        v = self.raw(name, default)
        return check_vector(v, n, self.path, self.key(name), nonzero)

    def matrix(self, name: str, shape: tuple[int, int]) -> np.ndarray | None:
        """An optional (absent or null) finite matrix of ``shape``."""
        v = self.raw(name, None)
        if v is None:
            return None
        try:
            m = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            m = None
        if m is None or m.shape != shape:
            self.fail_value(self.key(name), v, f"must be a {shape[0]}x{shape[1]} matrix of numbers")
        if not np.all(np.isfinite(m)):
            self.fail_value(self.key(name), v, "must be finite (no NaN or infinity)")
        return m


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def check_integer(v: Any, path: Path | str, key: str, minimum: int | None = None, maximum: int | None = None,
                  what: str = "") -> int:
    """``v`` as an int (an integral float such as 3200.0 is accepted), in ``[minimum, maximum]``."""
    what = f" ({what})" if what else ""
    lo = "" if minimum is None else f" >= {minimum}"
    hi = "" if maximum is None else (f" <= {maximum}" if not lo else f" and <= {maximum}")
    rule = f"must be an integer{lo}{hi}{what}"
    if not _is_number(v) or not math.isfinite(float(v)) or float(v) != int(v):
        raise FormatError(f"{path}: {key} = {show(v)}: {rule}")
    i = int(v)
    limit_hi = MAX_STEP if maximum is None else maximum
    if (minimum is not None and i < minimum) or i > limit_hi or i < -MAX_STEP:
        raise FormatError(f"{path}: {key} = {show(v)}: {rule}")
    return i


def check_number(v: Any, path: Path | str, key: str, minimum: float | None = None, maximum: float | None = None,
                 positive: bool = False, what: str = "") -> float:
    """``v`` as a finite float, > 0 with ``positive``, in ``[minimum, maximum]``."""
    what = f" ({what})" if what else ""
    if not _is_number(v):
        raise FormatError(f"{path}: {key} = {show(v)}: must be a number{what}")
    x = float(v)
    if not math.isfinite(x):
        raise FormatError(f"{path}: {key} = {show(v)}: must be finite (no NaN or infinity){what}")
    if positive and not x > 0:
        raise FormatError(f"{path}: {key} = {show(v)}: must be positive{what}")
    if minimum is not None and x < minimum:
        raise FormatError(f"{path}: {key} = {show(v)}: must be at least {minimum:g}{what}")
    if maximum is not None and x > maximum:
        raise FormatError(f"{path}: {key} = {show(v)}: must be at most {maximum:g}{what}")
    return x


def check_vector(v: Any, n: int, path: Path | str, key: str, nonzero: bool = False) -> np.ndarray:
    """``v`` as a finite float array (n,); with ``nonzero`` its first three entries not all zero."""
    if not isinstance(v, (list, tuple, np.ndarray)) or len(v) != n or not all(_is_number(x) for x in v):
        raise FormatError(f"{path}: {key} = {show(v)}: must be a list of {n} numbers")
    a = np.asarray(v, dtype=float)
    if not np.all(np.isfinite(a)):
        raise FormatError(f"{path}: {key} = {show(v)}: must be finite (no NaN or infinity)")
    if np.any(np.abs(a) > MAX_MAGNITUDE):
        raise FormatError(f"{path}: {key} = {show(v)}: must be within ±{MAX_MAGNITUDE:g} in every entry")
    if nonzero and not np.linalg.norm(a[:3]) > 1e-12:
        raise FormatError(f"{path}: {key} = {show(v)}: is a zero vector (it must give a direction)")
    if nonzero and not np.isfinite(np.linalg.norm(a[:3])):
        raise FormatError(f"{path}: {key} = {show(v)}: is too large to give a direction")
    return a


def check_relative_file(v: Any, path: Path | str, key: str) -> str:
    """A file name relative to a folder that stays inside it (no absolute path, no ``..``)."""
    if not isinstance(v, str) or not v.strip():
        raise FormatError(f"{path}: {key} = {show(v)}: must be a file name relative to the capture")
    p = PurePosixPath(v.replace("\\", "/"))
    if p.is_absolute() or ".." in p.parts or v.startswith("~") or "\x00" in v:
        raise FormatError(f"{path}: {key} = {show(v)}: must be a file inside the capture folder "
                          "(relative, without '..')")
    return v
