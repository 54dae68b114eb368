"""Laser and turntable calibration: solve times and errors on simulated captures.

Simulates (once, cached under /tmp/fabscan-bench) the laser- and turntable-calibration captures of
the default scene, solves them with the true camera model, and prints the time of each stage and
the errors against the truth.

Run: ``uv run python bench/bench_rig.py [--preset small|full]``
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from calib.rig import read_rig  # noqa: E402
from calib.rig_files import calibrate_laser_capture, calibrate_turntable_capture  # noqa: E402
from fabscan.pipeline import rig_errors  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="small", choices=("small", "full"))
    args = ap.parse_args()
    from acquire.sim import simulate_capture

    root = Path(f"/tmp/fabscan-bench/rig-{args.preset}")
    for kind, name in (("laser-calibration", "laser"), ("turntable-calibration", "turntable")):
        if not (root / name / "capture.json").exists():
            simulate_capture(kind, root / name, preset=args.preset, overwrite=True)
    cam = root / "laser" / "truth" / "camera.cameramodel"
    rig_path = root / "out" / "rig.json"
    rig_path.unlink(missing_ok=True)
    t = time.perf_counter()
    lrun = calibrate_laser_capture(root / "laser", cam, rig_path)
    t_laser = time.perf_counter() - t
    t = time.perf_counter()
    trun = calibrate_turntable_capture(root / "turntable", cam, rig_path)
    t_tt = time.perf_counter() - t
    errs = rig_errors(trun.rig, read_rig(root / "laser" / "truth" / "rig.json"))
    n_views = sum(len(c.per_observation) for c in lrun.calibrations.values())
    print(f"preset {args.preset}, true camera; times include detection and stripe extraction")
    print(f"calibrate laser      {t_laser:6.1f} s  ({n_views} board poses)")
    print(f"calibrate turntable  {t_tt:6.1f} s  ({len(trun.calibration.frame_rms_px)} board poses)")
    for k, v in errs.items():
        print(f"  {k:<28}{v:10.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
