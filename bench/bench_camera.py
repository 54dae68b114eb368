"""Camera calibration speed on the two real image sets: detection per image, and each solve.

Run: ``uv run python bench/bench_camera.py`` (needs ../shared/data; prints a table).
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from calib.boards import parse_board  # noqa: E402
from calib.camera_calibration import calibrate_mrcal, calibrate_opencv  # noqa: E402
from calib.detect import DetectorOptions, detect_board, read_grey  # noqa: E402

DATA = REPO.parent / "shared" / "data"


def bench_set(name: str, paths: list[Path], board_spec: str, transform=None) -> None:
    board = parse_board(board_spec)
    imgs = [read_grey(p) for p in paths]
    if transform:
        imgs = [transform(i) for i in imgs]
    h, w = imgs[0].shape
    for opt in (DetectorOptions("sb", True), DetectorOptions("sb", False), DetectorOptions("classic")):
        cv2.setNumThreads(1)
        t = time.perf_counter()
        dets = [detect_board(i, board, opt, str(p)) for i, p in zip(imgs, paths)]
        dt = (time.perf_counter() - t) / len(imgs)
        cv2.setNumThreads(-1)
        found = sum(d.found for d in dets)
        line = f"{name:<22}{w}x{h:<6}{opt.detector + ('+subpix' if opt.refine or opt.detector == 'classic' else ''):<16}" \
               f"{dt * 1000:>9.1f} ms/img {found:>3}/{len(imgs)} found"
        if opt.detector == "classic":
            for solver, fn in (("mrcal", calibrate_mrcal), ("opencv", calibrate_opencv)):
                t = time.perf_counter()
                cal = fn(dets, board)
                line += f"   {solver} solve {time.perf_counter() - t:6.2f} s (RMS {cal.rms_per_point:.4f} px)"
        print(line)


def main() -> int:
    if not DATA.is_dir():
        print(f"skipped: {DATA} not present")
        return 0
    print("detection single-threaded, decoding excluded; solves on all cores")
    bench_set("opencv-left-9x6", sorted((DATA / "opencv-left-9x6").glob("left*.jpg")), "chessboard:9x6:30mm")
    bench_set("ciclop (landscape)", sorted((DATA / "ciclop" / "camera_calibration").glob("frame*.jpg")),
              "chessboard:11x6:13mm", transform=lambda i: cv2.flip(cv2.transpose(i), 1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
