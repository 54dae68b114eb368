"""Chessboard corner accuracy against simulated truth: SB, SB refined by cornerSubPix, classic.

Makes (once, cached under /tmp) a simulated camera-calibration capture, projects the true board
poses through the true camera, and prints each detector's corner error (RMS, px) and what the
calibration made from its corners recovers (principal point error, px).

Run: ``uv run python bench/bench_corners.py [--preset small|full]``
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import mrcal
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from acquire.capture import read_capture  # noqa: E402
from calib.boards import board_from_dict  # noqa: E402
from calib.camera_calibration import calibrate_mrcal  # noqa: E402
from calib.camera_model import read_cameramodel  # noqa: E402
from calib.detect import DetectorOptions, detect_board  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="full", choices=("small", "full"))
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args()
    from acquire.sim import simulate_capture

    cap_dir = Path(f"/tmp/fabscan-bench/corners-{args.preset}-{args.seed}")
    if not (cap_dir / "capture.json").exists():
        simulate_capture("camera-calibration", cap_dir, preset=args.preset, seed=args.seed, overwrite=True)
    cap = read_capture(cap_dir)
    board = board_from_dict(cap.board)
    model = read_cameramodel(cap_dir / "truth" / "camera.cameramodel")
    poses = json.loads((cap_dir / "truth" / "board_poses.json").read_text())["frames"]
    obj = board.object_points()
    truth_intr = model.intrinsics()[1]
    images = []
    for f in cap.frames_with_role("board"):
        img = cap.image(f)
        grey = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        p = poses[f.file]
        q = mrcal.project(obj @ np.array(p["R"]).T + np.array(p["t"]), *model.intrinsics())
        images.append((f.file, grey, q))
    w, h = cap.image_size
    print(f"{len(images)} simulated views at {w}x{h}; corner error against the true projections")
    print(f"{'detector':<26}{'found':>7}{'RMS px':>9}{'bias px':>9}{'|dcx|,|dcy| px':>16}{'|dfx| px':>10}")
    for name, opt in [
        ("SB", DetectorOptions("sb", refine=False)),
        ("SB + cornerSubPix 3", DetectorOptions("sb", refine=True, subpix_window=3)),
        ("SB + cornerSubPix 5", DetectorOptions("sb", refine=True, subpix_window=5)),
        ("SB + cornerSubPix 11", DetectorOptions("sb", refine=True, subpix_window=11)),
        ("default (auto)", DetectorOptions()),
        ("classic + cornerSubPix 5", DetectorOptions("classic", subpix_window=5)),
        ("classic + cornerSubPix 11", DetectorOptions("classic", subpix_window=11)),
    ]:
        errs, dets = [], []
        for file, grey, q in images:
            d = detect_board(grey, board, opt, file)
            if not d.found:
                continue
            e = d.points - q[d.ids]
            if np.sqrt(np.mean(np.sum(e**2, 1))) > 3:  # a flipped (180°) labelling of the symmetric board
                e = d.points[::-1] - q[d.ids]
            errs.append(e)
            dets.append(d)
        e = np.concatenate(errs)
        rms = np.sqrt(np.mean(np.sum(e**2, axis=1)))
        bias = np.linalg.norm(e.mean(axis=0))
        cal = calibrate_mrcal(dets, board)
        dc = np.abs(cal.intrinsics[2:4] - truth_intr[2:4])
        df = abs(cal.intrinsics[0] - truth_intr[0])
        print(f"{name:<26}{len(dets):>7}{rms:>9.3f}{bias:>9.3f}{dc[0]:>8.2f},{dc[1]:<7.2f}{df:>10.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
