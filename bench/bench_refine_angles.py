"""Bench: --refine-angles on simulated two-laser scans with missed steps, scored against the truth.

    uv run python bench/bench_refine_angles.py [--scenes cone-two-lasers bunny-two-lasers] [--preset small]
        [--steps 60] [--missed "[[700, 2], [1650, 1], [2400, 3]]"] [--seed 3]

Per scene: a simulated scan (the scene with ``turntable.missed_steps``), its points with the true rig, the
corrections estimated; printed: per injected loss the true and estimated change of angle, its σ and the
error; the worst per-step error; the same estimate once the true corrections are applied (what is left is
the method's own error: spurious jumps, the sheets' turn); the points' RMS distance to the true surface
(truth/object.ply) before and after the correction, and with the true correction.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _scene_copy(name: str, missed: str, tmp: Path) -> Path:
    """The scene with absolute object paths (a mesh object's data folder from FABSCAN_SHARED_DATA or
    ../shared/data) and the missed steps."""
    text = (REPO / "datasets" / "scenes" / f"{name}.toml").read_text()
    obj_rel = re.search(r'^file = "(.*)"', text, flags=re.M).group(1)
    obj = (REPO / "datasets" / "scenes" / obj_rel).resolve()
    otext = obj.read_text()
    m = re.search(r'^path = "(.*)"', otext, flags=re.M)
    if m and not (obj.parent / m.group(1)).exists():
        shared = Path(os.environ.get("FABSCAN_SHARED_DATA", "")) if os.environ.get("FABSCAN_SHARED_DATA") else None
        for root in [shared] + [p / "shared" / "data" for p in REPO.parents]:
            if root is not None and (root / "meshes" / Path(m.group(1)).name).exists():
                otext = otext.replace(m.group(0), f'path = "{root / "meshes" / Path(m.group(1)).name}"')
                break
    (tmp / obj.name).write_text(otext)
    text = text.replace(f'file = "{obj_rel}"', f'file = "{tmp / obj.name}"')
    text = text.replace("[turntable]\n", f"[turntable]\nmissed_steps = {missed}\n", 1)
    path = tmp / f"{name}.toml"
    path.write_text(text)
    return path


def _rms_to_truth(points: np.ndarray, capture: Path) -> float:
    import trimesh

    from reconstruct.mesh import points_to_mesh_distance

    mesh = trimesh.load(capture / "truth" / "object.ply")
    d = points_to_mesh_distance(points, np.asarray(mesh.vertices), np.asarray(mesh.faces))
    return float(np.sqrt(np.mean(d**2)))


def bench(name: str, args: argparse.Namespace, tmp: Path) -> None:
    from acquire.sim import simulate_capture
    from acquire.sim.truth import read_turntable_truth
    from reconstruct.refine_angles import apply_angle_corrections
    from reconstruct.scan import (ReconstructOptions, _place_table, _triangulate_all, filter_cloud, open_scan,
                                  refine_cloud_angles)

    cap = tmp / f"cap-{name}"
    t0 = time.perf_counter()
    simulate_capture("scan", cap, scene=_scene_copy(name, args.missed, tmp), preset=args.preset, seed=args.seed,
                     scan_positions=args.steps, texture=False)
    t_sim = time.perf_counter() - t0
    scan = open_scan(cap, cap / "truth" / "rig.json")
    opts = ReconstructOptions(workers=2, progress=False)
    raw, _ = _triangulate_all(scan, opts, None)
    raw, _ = _place_table(raw, scan, opts)
    frame_step = np.array([f.turntable_step for f in scan.capture.frames])
    cloud, _ = filter_cloud(raw, opts, scan.rig, frame_step)
    t0 = time.perf_counter()
    fixed, info = refine_cloud_angles(cloud, scan)
    t_ref = time.perf_counter() - t0
    spr = scan.rig.turntable.steps_per_revolution
    truth = read_turntable_truth(cap)
    steps = np.array(info["steps"])
    want = np.array([(truth[s] - s) * 360.0 / spr for s in steps])
    got = np.array(info["correction_deg"])
    sig = np.array(info["sigma_deg"])
    print(f"\n== {name}, preset {args.preset}, {args.steps} steps, missed {args.missed}: {len(cloud):,} points "
          f"(simulated in {t_sim:.0f} s, refined in {t_ref:.1f} s)")
    print(f"   {info['summary']}")
    print("   injected loss                 true Δ°    estimated Δ° at that step    σ°       error°")
    for at, count in json.loads(args.missed):
        k = int(np.searchsorted(steps, at))
        if k >= len(steps):
            continue
        d_true = want[k] - (want[k - 1] if k else 0.0)
        d_est = got[k] - (got[k - 1] if k else 0.0)
        s = float(np.hypot(sig[k], sig[k - 1] if k else 0.0))
        print(f"   {count} microsteps at step {at:5d} (frame {steps[k]:5d})  {d_true:+.4f}    {d_est:+.4f}"
              f"                   {s:.4f}   {d_est - d_true:+.4f}")
    err = got - want
    worst = int(np.argmax(np.abs(err)))
    print(f"   per-step angle error: max {np.abs(err).max():.4f}° (step {steps[worst]}), RMS "
          f"{np.sqrt(np.mean(err**2)):.4f}°; within 0.02°: {int(np.sum(np.abs(err) < 0.02))} of {len(steps)} steps")
    print(f"   sheets' turn against the first: {info['sheet_offset_deg']} ± {info['sheet_offset_sigma_deg']} deg; "
          f"standoff {info['sheet_standoff_mm']} mm; pair residual RMS {info['rms_mm']:.4f} mm, {info['pairs']:,} pairs")
    # the method's own error: the estimate once the true corrections are applied
    k_of = np.searchsorted(steps, frame_step[cloud.frame])
    true_rad = np.radians(want[k_of])
    right = cloud.__class__(**{**cloud.attributes(), "positions": apply_angle_corrections(cloud.positions, true_rad)})
    _, info_true = refine_cloud_angles(right, scan)
    print(f"   with the true corrections applied first: {info_true['summary']}")
    print(f"   points' RMS to the true surface: commanded angles {_rms_to_truth(cloud.positions, cap):.4f} mm, "
          f"refined {_rms_to_truth(fixed.positions, cap):.4f} mm, true angles {_rms_to_truth(right.positions, cap):.4f} mm")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", nargs="+", default=["cone-two-lasers", "bunny-two-lasers"])
    p.add_argument("--preset", default="small", choices=("small", "full"))
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--missed", default="[[700, 2], [1650, 1], [2400, 3]]")
    p.add_argument("--seed", type=int, default=3)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.scenes:
            bench(name, args, Path(tmp))


if __name__ == "__main__":
    main()
