"""The installed environment is the one the toolkit needs."""

from __future__ import annotations

import importlib.metadata as md
import shutil
import sys


def test_cv2_is_the_contrib_build():
    import cv2

    assert hasattr(cv2, "aruco") and hasattr(cv2.aruco, "CharucoDetector")
    assert hasattr(cv2, "ximgproc")
    names = {d.metadata["Name"].lower() for d in md.distributions()}
    assert "opencv-contrib-python-headless" in names
    # mrcal's declared opencv-python-headless would overwrite the contrib build's cv2
    assert "opencv-python-headless" not in names
    assert "pyfltk" not in names


def test_python_and_commands():
    assert sys.version_info >= (3, 12)
    import mrcal  # noqa: F401  (wheels only exist for CPython >= 3.12)

    bindir = __import__("pathlib").Path(sys.executable).parent
    for cmd in ("calibrate", "acquire", "reconstruct", "fabscan"):
        assert (bindir / cmd).exists() or shutil.which(cmd), cmd
