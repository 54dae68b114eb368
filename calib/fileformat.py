"""Shared rules for the toolkit's versioned JSON files (``format`` key, atomic writes)."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

from calib.errors import FormatError


def check_format(doc: Any, path: Path | str, name: str, major: int) -> None:
    """Refuse a document whose ``format`` is not ``name/major[.minor]``.

    ``doc`` is the parsed JSON; ``path`` is only used in the message.
    """
    if not isinstance(doc, dict) or "format" not in doc:
        raise FormatError(f"{path}: not a {name} file (no 'format' key)")
    fmt = str(doc["format"])
    kind, _, version = fmt.partition("/")
    if kind != name:
        raise FormatError(f"{path}: is a '{fmt}' file, expected {name}/{major}")
    try:
        got_major = int(version.split(".")[0])
    except ValueError:
        raise FormatError(f"{path}: unreadable version in format '{fmt}'") from None
    if got_major != major:
        raise FormatError(
            f"{path}: {name} version {version} is not supported (this toolkit reads {name}/{major})"
        )


def read_text(path: Path | str) -> str:
    """A text file's contents; a missing or unreadable file is a one-line :class:`FormatError`."""
    path = Path(path)
    try:
        return path.read_text()
    except FileNotFoundError:
        raise FormatError(f"{path}: no such file") from None
    except OSError as e:
        raise FormatError(f"{path}: cannot read ({e.strerror})") from None


def read_json(path: Path | str) -> Any:
    """Read a JSON file, turning a missing or corrupt file into a one-line :class:`FormatError`."""
    path = Path(path)
    text = read_text(path)
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise FormatError(f"{path}: not valid JSON (line {e.lineno}: {e.msg})") from None


def default_file_mode() -> int:
    """The mode an ordinary new file gets under the process's umask (mkstemp's files are 0600)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def write_json_atomic(path: Path | str, doc: Any) -> None:
    """Write JSON so that a reader sees either the old file or the whole new one, never a part."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(doc, f, indent=2)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, default_file_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
