"""Shared fixtures: where the real reference data lives (skip cleanly when it is absent)."""

from __future__ import annotations

import os
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("FABSCAN_SHARED_DATA", REPO.parent / "shared" / "data"))


def shared_data_path(*parts: str) -> Path:
    """A path under ../shared/data, or skip the test with a message naming what is missing."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real reference data not present: {p} (see ../shared/data/README.md)")
    return p


@pytest.fixture
def shared_data():
    return shared_data_path

import sys

sys.path.insert(0, str(Path(__file__).parent / "calib"))  # synthetic_rig helpers


@contextmanager
def _folder_held(path: Path, command: str):
    """Another process holds ``path``'s FolderLock (as ``command``) while the block runs; yields its PID."""
    holder = subprocess.Popen([sys.executable, "-c", (
        "import time; from calib.fileformat import FolderLock\n"
        f"with FolderLock({str(path)!r}, {command!r}):\n    print('held', flush=True); time.sleep(60)")],
        stdout=subprocess.PIPE, cwd=REPO)
    try:
        assert holder.stdout.readline().strip() == b"held"
        yield holder.pid
    finally:
        holder.kill()
        holder.wait()


@pytest.fixture
def folder_held():
    """``with folder_held(path, "reconstruct") as pid:`` — a second process holds the folder's lock."""
    return _folder_held
