"""Shared rules for the toolkit's files: versioned JSON (``format`` key), checked image reading, atomic
writes, results of several files published together, and a lock on every folder a command writes.

- :func:`write_json_atomic`, :func:`write_bytes_atomic` and :func:`atomic_output` (for writers that take a
  file name: OpenCV, mrcal, matplotlib, trimesh) write a temporary file in the target's folder, fsync it,
  rename it over the target and fsync the folder: a reader sees the old file or the whole new one.
- :class:`Publication` publishes several files as one: each is written to a temporary file first, then a
  journal naming them all is written, then they are renamed into place and the journal removed. A run killed
  before the journal is complete leaves the old files; one killed after it is completed (rolled forward) by
  the next reader or writer of the folder (:func:`recover_folder`).
- :class:`FolderLock` (``fcntl.flock`` on ``<folder>/.fabscan.lock``) keeps a second run out of a folder a
  run is writing, naming the first run's PID; under it, the temporary files and folders that killed runs
  left are removed (:func:`clean_stale`).
- Every ``OSError`` of these writers becomes one line, ``cannot write <file>: <reason>`` (:class:`OutputError`).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from calib.errors import FabScanError, FormatError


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




class OutputError(FabScanError):
    """A file or folder that cannot be written (a full disk, a read-only filesystem, a path that is a folder
    or whose parent is a file, no permission); its message is ``cannot write <path>: <reason>``."""


def os_reason(e: OSError) -> str:
    """An OSError's reason in words (its strerror, without the path)."""
    return e.strerror or str(e) or type(e).__name__


def cannot_write(path: Path | str, e: OSError) -> OutputError:
    """The one-line error for an OSError writing ``path``."""
    return OutputError(f"cannot write {path}: {os_reason(e)}")


# ---------------------------------------------------------------- images

def read_image(path: Path | str, flags: int | None = None):  # -> np.ndarray
    """Decode an image file as OpenCV's ``imread(path, flags)`` would (BGR channel order; default
    IMREAD_UNCHANGED); a missing, unreadable, truncated or undecodable file is a one-line
    :class:`FormatError` naming it. A PNG read unchanged is decoded by imagecodecs (twice as fast).

    A PNG must end with its IEND chunk and a JPEG with its end-of-image marker: OpenCV decodes a truncated
    file of either into an image whose missing part is grey (and prints a warning), which would pass for a
    frame without a board or a stripe."""
    import cv2
    import numpy as np

    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise FormatError(f"{path}: no such image file") from None
    except IsADirectoryError:
        raise FormatError(f"{path}: is a folder, not an image") from None
    except OSError as e:
        raise FormatError(f"{path}: cannot read ({os_reason(e)})") from None
    if not data:
        raise FormatError(f"{path}: is empty (0 bytes), not an image")
    if data.startswith(b"\x89PNG") and b"IEND" not in data[-16:]:
        raise FormatError(f"{path}: truncated PNG ({len(data)} bytes, no end chunk): the file was cut short")
    if data.startswith(b"\xff\xd8") and b"\xff\xd9" not in data[-64:]:
        raise FormatError(f"{path}: truncated JPEG ({len(data)} bytes, no end marker): the file was cut short")
    flags = cv2.IMREAD_UNCHANGED if flags is None else flags
    if flags == cv2.IMREAD_UNCHANGED and data.startswith(b"\x89PNG"):
        # imagecodecs (zlib-ng and libpng's filters, without OpenCV's copies): half the time of cv2.imread on
        # 1280x960 frames, grey or colour (bench/bench_reconstruct.py); its RGB(A) turned to BGR(A)
        try:
            import imagecodecs

            img = imagecodecs.png_decode(data)
        except Exception:  # not a PNG imagecodecs reads: OpenCV decides
            img = None
        if img is not None:
            if img.ndim == 3 and img.shape[2] in (3, 4):  # cvtColor: 10x faster than numpy's fancy index
                img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR if img.shape[2] == 3 else cv2.COLOR_RGBA2BGRA)
            elif img.ndim == 3 and img.shape[2] == 1:
                img = img[:, :, 0]
            return img
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None:
        raise FormatError(f"{path}: not a readable image")
    return img


# ---------------------------------------------------------------- atomic files

def default_file_mode() -> int:
    """The mode an ordinary new file gets under the process's umask (mkstemp's files are 0600)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


TEMP_MARK = ".fabscan-tmp"
"""Every temporary file a writer here makes has this in its name (what :func:`clean_stale` removes)."""


def _temp_path(path: Path) -> Path:
    """A new temporary file beside ``path`` (same folder, so that the rename is atomic), ending in its
    suffix (writers that pick a format by the name need it)."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f"{TEMP_MARK}{path.suffix}", dir=path.parent)
    except OSError as e:
        raise cannot_write(path, e) from None
    os.close(fd)
    return Path(tmp)


def fsync_path(path: Path | str) -> None:
    """fsync a file or a folder (a folder: so that a rename in it survives a power cut)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError:
        if not os.path.isdir(path):  # some filesystems refuse to fsync a folder; a file must fsync
            raise
    finally:
        os.close(fd)


def check_output_path(path: Path | str) -> Path:
    """Refuse, in one line, a file target that is a folder or lies under a file."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"cannot write {path}: is a folder")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputError(f"cannot write {path}: {parent} is a file, not a folder")
            break
    return path


def make_folder(path: Path | str) -> Path:
    """``mkdir -p`` with the one-line :class:`OutputError` on failure."""
    path = Path(path)
    for parent in [path, *path.parents]:
        if parent.exists():
            if not parent.is_dir():
                raise OutputError(f"cannot write {path}: {parent} is a file, not a folder")
            break
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise cannot_write(path, e) from None
    return path


@contextlib.contextmanager
def atomic_output(path: Path | str) -> Iterator[Path]:
    """``with atomic_output(p) as tmp: writer(tmp)``: the writer writes a temporary file in ``p``'s folder,
    which is fsynced and renamed over ``p`` when the block ends; on any error it is removed and ``p`` is
    untouched. OSErrors become :class:`OutputError` naming ``p``."""
    path = check_output_path(path)
    make_folder(path.parent)
    tmp = _temp_path(path)
    try:
        yield tmp
        if not tmp.is_file() or tmp.stat().st_size == 0:
            raise OutputError(f"cannot write {path}: the writer wrote nothing")
        fsync_path(tmp)
        os.chmod(tmp, default_file_mode())
        os.replace(tmp, path)
        fsync_path(path.parent)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise cannot_write(path, e) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: Path | str, data: bytes) -> None:
    """Write ``data`` so that a reader sees the old file or the whole new one, never a part."""
    with atomic_output(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)


def json_text(doc: Any) -> str:
    """A document as the toolkit writes JSON (indented, a final newline)."""
    return json.dumps(doc, indent=2) + "\n"


def write_json_atomic(path: Path | str, doc: Any) -> None:
    """Write JSON so that a reader sees either the old file or the whole new one, never a part."""
    write_bytes_atomic(path, json_text(doc).encode())


def save_figure_atomic(fig: Any, path: Path | str, **kw: Any) -> Path:
    """``fig.savefig`` (matplotlib) through :func:`atomic_output`."""
    with atomic_output(path) as tmp:
        fig.savefig(tmp, **kw)
    return Path(path)


# ---------------------------------------------------------------- several files as one

JOURNAL = ".fabscan-journal.json"
JOURNAL_FORMAT = "fabscan.journal/1"


class Publication:
    """Several files published together: all of them or none are the new ones.

    ::

        with Publication(folder) as pub:
            write_points(pub.temp(folder / "points.ply"), ...)
            pub.json(folder / "report.json", doc)
            pub.remove(folder / "mesh.stl")   # an old file that must not pass for the new result's
        # here every file is in place

    Files are written to temporary files beside their targets; at the end of the block they are fsynced,
    the journal ``<folder>/.fabscan-journal.json`` naming every rename and removal is written, they are
    done, and the journal is removed. Killed before the journal is complete: the old files stay (the
    temporary ones go with :func:`clean_stale`); killed after: :func:`recover_folder` completes it. An
    error in the block removes the temporary files and leaves the old ones."""

    def __init__(self, folder: Path | str) -> None:
        self.folder = Path(folder)
        self.renames: list[tuple[Path, Path]] = []
        self.removals: list[Path] = []

    def __enter__(self) -> "Publication":
        make_folder(self.folder)
        recover_folder(self.folder)
        return self

    def temp(self, final: Path | str) -> Path:
        """A temporary file (in ``final``'s folder) to write ``final``'s new contents into."""
        final = check_output_path(final)
        make_folder(final.parent)
        tmp = _temp_path(final)
        self.renames.append((tmp, final))
        return tmp

    def add(self, ready: Path | str, final: Path | str) -> None:
        """Publish ``ready``, a complete file already written on ``final``'s filesystem, as ``final``."""
        self.renames.append((Path(ready), check_output_path(final)))

    def json(self, final: Path | str, doc: Any) -> Path:
        tmp = self.temp(final)
        try:
            tmp.write_text(json_text(doc))
        except OSError as e:
            raise cannot_write(final, e) from None
        return Path(final)

    def remove(self, final: Path | str) -> None:
        self.removals.append(Path(final))

    def commit(self) -> None:
        journal = self.folder / JOURNAL
        try:
            for tmp, final in self.renames:
                if not tmp.is_file() or tmp.stat().st_size == 0:
                    raise OutputError(f"cannot write {final}: the writer wrote nothing")
                fsync_path(tmp)
                os.chmod(tmp, default_file_mode())
        except OSError as e:
            raise cannot_write(self.folder, e) from None
        doc = {"format": JOURNAL_FORMAT, "pid": os.getpid(),
               "renames": [[str(t.resolve()), str(f.resolve())] for t, f in self.renames],
               "removals": [str(p.resolve()) for p in self.removals]}
        write_json_atomic(journal, doc)
        try:
            _roll_forward(journal, doc)
        except OSError as e:
            raise cannot_write(self.folder, e) from None
        self.renames.clear()

    def discard(self) -> None:
        for tmp, _ in self.renames:
            tmp.unlink(missing_ok=True)
        self.renames.clear()

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            try:
                self.commit()
            except BaseException:
                self.discard()
                raise
        else:
            self.discard()


def _roll_forward(journal: Path, doc: dict[str, Any]) -> None:
    folders = set()
    for tmp, final in doc.get("renames", []):
        if os.path.exists(tmp):
            os.replace(tmp, final)
        folders.add(os.path.dirname(final))
    for p in doc.get("removals", []):
        Path(p).unlink(missing_ok=True)
        folders.add(os.path.dirname(p))
    for d in folders:
        if os.path.isdir(d):
            fsync_path(d)
    journal.unlink(missing_ok=True)
    fsync_path(journal.parent)


def recover_folder(folder: Path | str) -> bool:
    """Complete a publication that a killed run left half done in ``folder`` (True if there was one).

    Safe to call at any time: the journal (written atomically) exists only from the moment every new file
    is complete until its last rename."""
    journal = Path(folder) / JOURNAL
    if not journal.is_file():
        return False
    try:
        doc = json.loads(journal.read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(doc, dict) or doc.get("format") != JOURNAL_FORMAT:
        return False
    try:
        _roll_forward(journal, doc)
    except OSError as e:
        raise cannot_write(folder, e) from None
    return True


_STALE = re.compile(r"^\..*(" + re.escape(TEMP_MARK) + r"|\.tmp)(\.\w+)?$")
_STALE_DIRS = re.compile(r"^\.(reconstruct|fabscan)-.*\.part$")


def clean_stale(folder: Path | str) -> list[Path]:
    """Remove the temporary files and ``.*.part`` folders that killed runs left directly in ``folder``;
    call it only under the folder's :class:`FolderLock` (every writer here takes it). Returns them."""
    folder = Path(folder)
    gone: list[Path] = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return gone
    for e in entries:
        if e.name == JOURNAL:
            continue
        try:
            if e.is_dir(follow_symlinks=False) and _STALE_DIRS.match(e.name):
                shutil.rmtree(e.path, ignore_errors=True)
                gone.append(Path(e.path))
            elif e.is_file(follow_symlinks=False) and _STALE.match(e.name):
                os.unlink(e.path)
                gone.append(Path(e.path))
        except OSError:
            pass
    return gone


# ---------------------------------------------------------------- folder locks

LOCK_NAME = ".fabscan.lock"
_HELD: dict[str, list[int]] = {}  # resolved folder -> [fd, depth]: this process's locks (re-entered: nested)


class FolderLock:
    """An exclusive lock on a folder a command writes (``fcntl.flock`` on ``<folder>/.fabscan.lock``).

    A second run is refused with one line naming the first's PID and command; the lock goes with its
    process (a killed run holds none; its lock file, left behind, is taken over), and the lock file is
    removed when the run ends. The holder taking it again (a pipeline running a stage into a folder
    it holds) just nests. On taking it, a publication left half done is completed and stale temporary
    files are removed (:func:`recover_folder`, :func:`clean_stale`)."""

    def __init__(self, folder: Path | str, what: str = "") -> None:
        self.folder = Path(folder)
        self.what = what or _command_name()

    def __enter__(self) -> "FolderLock":
        self.created = not self.folder.exists()
        make_folder(self.folder)
        key = str(self.folder.resolve())
        if key in _HELD:
            _HELD[key][1] += 1
            return self
        path = self.folder / LOCK_NAME
        while True:
            try:
                fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as e:
                raise cannot_write(path, e) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                try:
                    holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "pid unknown"
                except OSError:
                    holder = "pid unknown"
                os.close(fd)
                raise FabScanError(f"{self.folder}: in use by another run ({holder}); wait for it to end, or "
                                   "give another output folder") from None
            except OSError as e:  # a filesystem without locks
                os.close(fd)
                raise cannot_write(path, e) from None
            try:  # the file a holder removed on its way out is not the lock any more: take the new one
                if os.fstat(fd).st_ino == os.stat(path).st_ino:
                    break
            except FileNotFoundError:
                pass
            os.close(fd)
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"pid {os.getpid()}, {self.what}, since {time.strftime('%H:%M:%S')}".encode(), 0)
        except OSError:
            pass  # the lock holds without its note
        _HELD[key] = [fd, 1]
        try:
            recover_folder(self.folder)
            clean_stale(self.folder)
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc: Any) -> None:
        key = str(self.folder.resolve())
        held = _HELD.get(key)
        if held is None:
            return
        held[1] -= 1
        if held[1] == 0:
            del _HELD[key]
            try:  # removed while still held (a newcomer checks that the file it locked is still there)
                os.unlink(self.folder / LOCK_NAME)
                if getattr(self, "created", False) and not os.listdir(self.folder):
                    os.rmdir(self.folder)  # a folder made for a run that wrote nothing: gone
            except OSError:
                pass
            os.close(held[0])


def folder_in_use(folder: Path | str) -> str | None:
    """The note of the run (in another process) that holds ``folder``'s :class:`FolderLock` ("pid 123,
    reconstruct, since 10:02:03"), or None when nobody holds it. Reads the lock without taking it for more
    than a moment; a folder this process holds is not "in use"."""
    folder = Path(folder)
    path = folder / LOCK_NAME
    if not path.is_file() or str(folder.resolve()) in _HELD:
        return None
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return os.pread(fd, 200, 0).decode(errors="replace").strip() or "pid unknown"
        except OSError:
            return None
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def _command_name() -> str:
    import sys

    argv = sys.argv or ["python"]
    return " ".join([Path(argv[0]).name, *argv[1:2]])


@contextlib.contextmanager
def locked_folders(*folders: Path | str | None, what: str = "") -> Iterator[None]:
    """:class:`FolderLock` on each distinct folder (None skipped), in a fixed order."""
    keys = sorted({str(Path(f).resolve()): Path(f) for f in folders if f is not None}.items())
    with contextlib.ExitStack() as stack:
        for _, f in keys:
            stack.enter_context(FolderLock(f, what))
        yield
