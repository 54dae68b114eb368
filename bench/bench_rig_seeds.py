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

``--markers [--preset full]``: the marker turntable instead (``datasets/scenes/cone-markers.toml``, a full
turn of the bare marker table, its layout fitted, no base offset): per seed the axis, the axis point
across the axis and the table surface's height (along it, from the markers) against the truth and
their reported covariances (χ²), each seed's views moved by turning a little less than the full turn
(340-360°). Only the turntable is solved.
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
    ap.add_argument("--markers", action="store_true", help="the marker turntable (see the module's docstring)")
    ap.add_argument("--preset", default="small", choices=("small", "full"), help="--markers: the image size")
    args = ap.parse_args()
    if args.markers:
        return markers_main(args.seeds, args.preset)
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


def markers_main(seeds: int, preset: str = "small") -> int:
    import time

    from acquire.sim import simulate_capture

    scene = REPO / "datasets" / "scenes" / "cone-markers.toml"
    chi_axis, chi_point, z_err, z_sig, rows = [], [], [], [], []
    t_solve = []
    for seed in range(seeds):
        root = Path(f"/tmp/fabscan-bench/markers{'' if preset == 'small' else '-' + preset}/{seed}")
        rng = np.random.default_rng(2000 + seed)
        degrees = 360.0 - rng.uniform(0.0, 20.0)
        if not (root / "tt" / "capture.json").exists():
            simulate_capture("turntable-calibration", root / "tt", scene=scene, preset=preset, seed=seed,
                             overwrite=True, marker_degrees=degrees, marker_positions=36)
        cam = root / "tt" / "truth" / "camera.cameramodel"
        rig_path = root / "rig.json"
        rig_path.unlink(missing_ok=True)
        t0 = time.monotonic()
        run = calibrate_turntable_capture(root / "tt", cam, rig_path)
        t_solve.append(time.monotonic() - t0)
        c, tt = run.calibration, read_rig(root / "tt" / "truth" / "rig.json").turntable
        da = c.turntable.axis - tt.axis
        d = c.turntable.point - tt.point
        dz = float(d @ tt.axis)
        d = d - dz * tt.axis
        chi_axis.append(float(da @ np.linalg.pinv(c.covariance["axis"], 1e-9) @ da))
        chi_point.append(float(d @ np.linalg.pinv(c.covariance["point"], 1e-9) @ d))
        z_err.append(dz)
        z_sig.append(c.table_sigma_mm)
        rows.append((math.degrees(math.acos(min(1.0, c.turntable.axis @ tt.axis))), c.axis_sigma_deg,
                     float(np.linalg.norm(d)), c.point_sigma_mm, c.rms_px, c.fit_ratio, len(c.warnings)))
        print(f"seed {seed}: axis {rows[-1][0]:.4f}° (σ {c.axis_sigma_deg:.4f}), point across {rows[-1][2]:.4f} mm "
              f"(σ {c.point_sigma_mm:.4f}), table {dz:+.4f} mm (σ {c.table_sigma_mm:.4f}), RMS {c.rms_px:.3f} px, "
              f"fit ratio {c.fit_ratio:.2f}, {len(c.warnings)} warnings", file=sys.stderr)
    r = np.array(rows)
    z_err, z_sig = np.array(z_err), np.array(z_sig)
    size = "640x480" if preset == "small" else "1280x960"
    print(f"{seeds} seeds, marker turntable (cone-markers.toml), {preset} preset {size}, full turn of 36 views, "
          "layout fitted, true camera")
    print(f"axis: RMS error {np.sqrt(np.mean(r[:, 0] ** 2)):.4f}° against RMS σ {np.sqrt(np.mean(r[:, 1] ** 2)):.4f}° "
          f"(largest direction); mean χ² {np.mean(chi_axis):.2f} (2 dof: 2 if honest, ±{2 / math.sqrt(seeds):.2f}), "
          f"{int(np.sum(np.array(chi_axis) < 5.99))}/{seeds} below 5.99")
    print(f"point across the axis: RMS error {np.sqrt(np.mean(r[:, 2] ** 2)):.4f} mm against RMS σ "
          f"{np.sqrt(np.mean(r[:, 3] ** 2)):.4f} mm; mean χ² {np.mean(chi_point):.2f}, "
          f"{int(np.sum(np.array(chi_point) < 5.99))}/{seeds} below 5.99")
    print(f"table surface height (from the markers, no base offset): mean error {np.mean(z_err):+.4f} mm, RMS "
          f"{np.sqrt(np.mean(z_err ** 2)):.4f} mm, max |error| {np.max(np.abs(z_err)):.4f} mm "
          f"({int(np.sum(np.abs(z_err) < 0.1))}/{seeds} within 0.1 mm); RMS σ {np.sqrt(np.mean(z_sig ** 2)):.4f} mm, "
          f"mean χ² {np.mean((z_err / z_sig) ** 2):.2f} (1 dof: 1 if honest)")
    print(f"reprojection RMS {np.mean(r[:, 4]):.3f} px, fit ratio {np.mean(r[:, 5]):.2f} (mean), "
          f"{int(np.sum(r[:, 6]))} warnings in all; solve {np.mean(t_solve):.1f} s per capture (detection included)")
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
