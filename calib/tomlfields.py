"""Reading TOML tables field by field, with errors that name the file and the field.

Every user error reads like ``datasets/scenes/x.toml: camera.focal_px is missing``.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from calib.errors import FormatError
from calib.fileformat import read_text

_MISSING = object()
MAX_MAGNITUDE = 1e7
"""No entry of a vector is larger (mm, px, degrees: 10 km is no scanner's)."""


def read_toml(path: Path | str) -> dict[str, Any]:
    """Parse a TOML file; a missing or malformed file is a one-line :class:`FormatError`."""
    path = Path(path)
    text = read_text(path)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise FormatError(f"{path}: not valid TOML ({e})") from None


class Fields:
    """One TOML table being read: typed getters that name ``prefix.key`` in their errors.

    Call :meth:`done` after the last getter to refuse fields nobody asked for (a misspelt
    field then fails instead of being silently ignored).
    """

    def __init__(self, doc: Any, path: Path | str, prefix: str = "") -> None:
        self.path = Path(path)
        self.prefix = prefix
        if not isinstance(doc, dict):
            raise FormatError(f"{self.path}: {prefix.rstrip('.') or 'the file'} must be a table")
        self.doc = doc
        self._used: set[str] = set()

    def name(self, key: str) -> str:
        return f"{self.prefix}{key}"

    def fail(self, key: str, what: str) -> FormatError:
        return FormatError(f"{self.path}: {self.name(key)} {what}")

    def has(self, key: str) -> bool:
        return key in self.doc

    def _get(self, key: str, default: Any) -> Any:
        self._used.add(key)
        if key not in self.doc:
            if default is _MISSING:
                raise self.fail(key, "is missing")
            return default
        return self.doc[key]

    def number(self, key: str, default: Any = _MISSING, lo: float | None = None, hi: float | None = None,
               positive: bool = False) -> float:
        v = self._get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.fail(key, f"must be a number, got {v!r}")
        v = float(v)
        if not np.isfinite(v):
            raise self.fail(key, "must be finite")
        if positive and not v > 0:
            raise self.fail(key, f"must be positive, got {v:g}")
        if lo is not None and v < lo:
            raise self.fail(key, f"must be at least {lo:g}, got {v:g}")
        if hi is not None and v > hi:
            raise self.fail(key, f"must be at most {hi:g}, got {v:g}")
        return v

    def integer(self, key: str, default: Any = _MISSING, lo: int | None = None) -> int:
        v = self._get(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(key, f"must be an integer, got {v!r}")
        if lo is not None and v < lo:
            raise self.fail(key, f"must be at least {lo}, got {v}")
        return int(v)

    def vector(self, key: str, n: int | tuple[int, ...], default: Any = _MISSING,
               lo: float | None = None) -> np.ndarray:
        v = self._get(key, default)
        sizes = (n,) if isinstance(n, int) else n
        ok = isinstance(v, (list, tuple)) and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in v
        )
        if not ok or len(v) not in sizes:
            want = " or ".join(str(s) for s in sizes)
            raise self.fail(key, f"must be a list of {want} numbers, got {v!r}")
        a = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(a)):
            raise self.fail(key, "must be finite")
        if np.any(np.abs(a) > MAX_MAGNITUDE):
            raise self.fail(key, f"must be within ±{MAX_MAGNITUDE:g} in every entry, got {v!r}")
        if lo is not None and np.any(a < lo):
            raise self.fail(key, f"must be at least {lo:g} in every entry, got {v!r}")
        return a

    def integer_list(self, key: str, default: Any = _MISSING) -> list[int]:
        """A non-empty list of integers."""
        v = self._get(key, default)
        if not isinstance(v, list) or not v or not all(isinstance(i, int) and not isinstance(i, bool) for i in v):
            raise self.fail(key, f"must be a list of integers, got {v!r}")
        return [int(i) for i in v]

    def integer_rows(self, key: str, n: int, default: Any = _MISSING) -> list[list[int]]:
        """A list (possibly empty) of lists of ``n`` integers each."""
        v = self._get(key, default)
        ok = isinstance(v, list) and all(
            isinstance(r, list) and len(r) == n and all(isinstance(x, int) and not isinstance(x, bool) for x in r)
            for r in v)
        if not ok:
            raise self.fail(key, f"must be a list of lists of {n} integers, got {v!r}")
        return [[int(x) for x in r] for r in v]

    def vectors(self, key: str, n: int, count: int, default: Any = _MISSING) -> np.ndarray:
        """``count`` lists of ``n`` finite numbers each, as an array (count, n)."""
        v = self._get(key, default)
        ok = isinstance(v, list) and len(v) == count and all(
            isinstance(p, list) and len(p) == n and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in p)
            for p in v)
        if not ok:
            raise self.fail(key, f"must be {count} lists of {n} numbers, got {v!r}")
        a = np.asarray(v, dtype=float).reshape(count, n)
        if not np.all(np.isfinite(a)):
            raise self.fail(key, "must be finite")
        return a

    def string(self, key: str, default: Any = _MISSING, choices: tuple[str, ...] | None = None) -> str:
        v = self._get(key, default)
        if not isinstance(v, str):
            raise self.fail(key, f"must be a string, got {v!r}")
        if choices is not None and v not in choices:
            raise self.fail(key, f"is '{v}', expected one of {', '.join(choices)}")
        return v

    def boolean(self, key: str, default: Any = _MISSING) -> bool:
        v = self._get(key, default)
        if not isinstance(v, bool):
            raise self.fail(key, f"must be true or false, got {v!r}")
        return v

    def table(self, key: str, default: Any = _MISSING) -> "Fields":
        v = self._get(key, default)
        if not isinstance(v, dict):
            raise self.fail(key, "must be a table")
        return Fields(v, self.path, f"{self.prefix}{key}.")

    def tables(self, key: str) -> list["Fields"]:
        """An array of tables (``[[key]]``); at least one is required."""
        v = self._get(key, _MISSING)
        if not isinstance(v, list) or not v or not all(isinstance(x, dict) for x in v):
            raise self.fail(key, "must be one or more tables ([[" + self.name(key) + "]])")
        return [Fields(x, self.path, f"{self.prefix}{key}[{i}].") for i, x in enumerate(v)]

    def done(self) -> None:
        """Refuse any field that no getter read."""
        extra = sorted(set(self.doc) - self._used)
        if extra:
            known = ", ".join(sorted(self._used)) or "none"
            raise self.fail(extra[0], f"is not a known field (known here: {known})")
