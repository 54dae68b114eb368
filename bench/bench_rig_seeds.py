"""Honesty of the laser and turntable uncertainties on rendered simulated captures, over seeds.

For each seed: simulate (small preset) a laser- and a turntable-calibration capture, solve them with
the true camera, and record each error against the truth with its reported 1σ. Prints, per
quantity, the observed RMS error against the RMS predicted sigma (1 = honest) and how many errors
fall within 3σ.

Each seed also moves the views a little (the turntable sweep's span by up to ±12°, the laser
calibration's board angles by up to ±3°). Without that every seed sees the same corners at the same
sub-pixel phases, and the detector's phase-dependent error (~0.05 px RMS per corner, deterministic:
the seeds' mean error per corner is 0.050 px against 0.007 px from the image noise) is the same draw
in every seed, so 20 seeds test one draw of it: the turntable axis came out -0.004° off in all of them.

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
from calib.rig_joint import refine_rig  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=20)
    args = ap.parse_args()
    from acquire.sim import simulate_capture

    from acquire.sequences import preset_options

    base = preset_options("small")
    rows: dict[str, list[tuple[float, float]]] = {}
    chi2: dict[str, list[float]] = {}
    for seed in range(args.seeds):
        root = Path(f"/tmp/fabscan-bench/seeds-moved/{seed}")
        rng = np.random.default_rng(1000 + seed)
        moved = {
            "laser-calibration": {"laser_calibration_degrees":
                                  [float(d) + rng.uniform(-3.0, 3.0) for d in base.laser_calibration_degrees]},
            "turntable-calibration": {"turntable_degrees": base.turntable_degrees + rng.uniform(-12.0, 12.0)},
        }
        for kind, name in (("laser-calibration", "laser"), ("turntable-calibration", "turntable")):
            if not (root / name / "capture.json").exists():
                simulate_capture(kind, root / name, preset="small", seed=seed, overwrite=True, **moved[kind])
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
        d = d - (d @ tt.axis) * tt.axis
        rows.setdefault("turntable point across (mm)", []).append((float(np.linalg.norm(d)), tc.point_sigma_mm))
        _chi2(chi2, "separate solves", tc.turntable, tt, tc.covariance["axis"], tc.covariance["point"])
        # the joint refinement (`calibrate rig`, intrinsics held: the true camera) seeded by them
        joint = refine_rig(None, root / "laser", root / "turntable", cam, rig_path,
                           output=root / "rig-joint.json", fix_intrinsics=True).rig
        u = joint.uncertainty["turntable"]
        _chi2(chi2, "calibrate rig", joint.turntable, tt, np.array(u["axis_cov_with_camera"]),
              np.array(u["point_cov_with_camera"]))
        print(f"seed {seed} done", file=sys.stderr)
    print(f"{args.seeds} seeds, small preset, true camera")
    print(f"{'quantity':<30}{'RMS error':>11}{'RMS sigma':>11}{'ratio':>7}{'within 3σ':>11}")
    for name, v in rows.items():
        e, s = np.array(v).T
        # angles and distances across the axis are magnitudes of 2-D errors: their 1-sigma is the
        # largest direction's, so the honest ratio there is about sqrt(2)·(a bit less than 1)
        print(f"{name:<30}{np.sqrt(np.mean(e**2)):>11.4f}{np.sqrt(np.mean(s**2)):>11.4f}"
              f"{np.sqrt(np.mean(e**2)) / np.sqrt(np.mean(s**2)):>7.2f}{int(np.sum(np.abs(e) < 3 * s)):>6}/{len(e)}")
    for name, v in chi2.items():
        v = np.array(v)
        # honest: mean 2 (a 20-seed mean scatters by about +-0.45), 95 % below 5.99
        print(f"{name}: mean chi^2 {v.mean():.2f} (2 dof: 2 if honest), {int(np.sum(v < 5.99))}/{len(v)} below 5.99 (95 %)")
    return 0


def _chi2(out: dict[str, list[float]], solve: str, est, truth, cov_axis: np.ndarray, cov_point: np.ndarray) -> None:
    """The turntable's axis and point errors (across the axis) against their full covariances: chi^2
    with 2 dof each, appended to ``out`` under the solve's name."""
    da = est.axis - truth.axis
    d = est.point - truth.point
    d = d - (d @ truth.axis) * truth.axis
    out.setdefault(f"{solve}, turntable axis", []).append(float(da @ np.linalg.pinv(cov_axis, 1e-9) @ da))
    out.setdefault(f"{solve}, turntable point across", []).append(float(d @ np.linalg.pinv(cov_point, 1e-9) @ d))


if __name__ == "__main__":
    sys.exit(main())
