"""Honesty of the laser and turntable uncertainties on rendered simulated captures, over seeds.

For each seed: simulate (small preset) a laser- and a turntable-calibration capture, solve them with
the true camera, and record each error against the truth with its reported 1σ. Prints, per
quantity, the observed RMS error against the RMS predicted sigma (1 = honest) and how many errors
fall within 3σ.

Run: ``uv run python bench/bench_rig_seeds.py [--seeds 20]`` (a few minutes; captures cached in /tmp).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from calib.rig import read_rig  # noqa: E402
from calib.rig_files import calibrate_laser_capture, calibrate_turntable_capture  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=20)
    args = ap.parse_args()
    from acquire.sim import simulate_capture

    rows: dict[str, list[tuple[float, float]]] = {}
    for seed in range(args.seeds):
        root = Path(f"/tmp/fabscan-bench/seeds/{seed}")
        for kind, name in (("laser-calibration", "laser"), ("turntable-calibration", "turntable")):
            if not (root / name / "capture.json").exists():
                simulate_capture(kind, root / name, preset="small", seed=seed, overwrite=True)
        cam = root / "laser" / "truth" / "camera.cameramodel"
        rig_path = root / "rig.json"
        rig_path.unlink(missing_ok=True)
        lrun = calibrate_laser_capture(root / "laser", cam, rig_path)
        trun = calibrate_turntable_capture(root / "turntable", cam, rig_path)
        truth = read_rig(root / "laser" / "truth" / "rig.json")
        c = lrun.calibrations[0]
        p, t = c.laser.plane, truth.laser(0).plane
        t = t if t[:3] @ p[:3] > 0 else -t
        ang = math.degrees(math.acos(min(1.0, abs(p[:3] @ t[:3]))))
        rows.setdefault("laser normal (deg)", []).append((ang, c.normal_sigma_deg))
        rows.setdefault("laser d (mm)", []).append((p[3] - t[3], c.distance_sigma_mm))
        tc, tt = trun.calibration, truth.turntable
        rows.setdefault("turntable axis (deg)", []).append(
            (math.degrees(math.acos(min(1.0, tc.turntable.axis @ tt.axis))), tc.axis_sigma_deg))
        d = tc.turntable.point - tt.point
        rows.setdefault("turntable point across (mm)", []).append(
            (float(np.linalg.norm(d - (d @ tt.axis) * tt.axis)), tc.point_sigma_mm))
        print(f"seed {seed} done", file=sys.stderr)
    print(f"{args.seeds} seeds, small preset, true camera")
    print(f"{'quantity':<30}{'RMS error':>11}{'RMS sigma':>11}{'ratio':>7}{'within 3σ':>11}")
    for name, v in rows.items():
        e, s = np.array(v).T
        # angles and distances across the axis are magnitudes of 2-D errors: their 1-sigma is the
        # largest direction's, so the honest ratio there is about sqrt(2)·(a bit less than 1)
        print(f"{name:<30}{np.sqrt(np.mean(e**2)):>11.4f}{np.sqrt(np.mean(s**2)):>11.4f}"
              f"{np.sqrt(np.mean(e**2)) / np.sqrt(np.mean(s**2)):>7.2f}{int(np.sum(np.abs(e) < 3 * s)):>6}/{len(e)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
