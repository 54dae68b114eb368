"""Laser calibration: views against seconds, plane error against the predicted sigma, and the scatter
between disjoint subsets of views against their predicted sigmas, on simulated captures.

For each view count N it simulates (once, cached under /tmp/fabscan-bench) a laser-calibration
capture of the default scene with the board on the turntable at N angles over -50..50 degrees and
the stepper laser at 3 steps, then with the true camera model:

- times finding the boards and stripes, and the solve;
- prints the plane's errors against the truth (the normal's angle, the offset where the object
  stands) beside the predicted 1-sigma (given the camera, as `reconstruct` uses it);
- splits the views into K disjoint subsets (interleaved, then in blocks of turntable angle), solves
  each, and prints the scatter of the K planes over their own predicted covariances,
  ``sqrt(chi2 / dof)`` (Mahalanobis over the normal's tilts about two axes and the offset, dof =
  3 (K - 1)): 1 when the sigma is honest, the target is within x1.5; for the covariance the solve
  reports (the larger in every direction of the clustered and the white one), the white
  ``(JᵀJ)⁻¹σ²`` and the one clustered by view.

Run: ``uv run python bench/bench_laser_calibration.py [--views 25,50,125] [--subsets 4] [--preset small]``
(125 angles, 104 views: 875 frames to render the first time, one to two minutes).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from acquire.capture import read_capture  # noqa: E402
from calib.boards import board_from_dict  # noqa: E402
from calib.camera_model import read_cameramodel  # noqa: E402
from calib.laser import calibrate_laser  # noqa: E402
from calib.rig import read_rig  # noqa: E402
from calib.rig_files import laser_observations  # noqa: E402


def capture(n: int, preset: str, seed: int, background: bool) -> Path:
    from acquire.sim import simulate_capture

    root = Path(f"/tmp/fabscan-bench/laser-{preset}-{n}-s{seed}{'' if background else '-nobg'}")
    if not (root / "capture.json").exists():
        simulate_capture("laser-calibration", root, preset=preset, seed=seed, overwrite=True,
                         laser_calibration_degrees=[float(d) for d in np.linspace(-50, 50, n)],
                         background_frames=background)
    return root


def plane_quantities(plane: np.ndarray, cov: np.ndarray, ref: np.ndarray, point: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The plane's tilts (rad) about two axes across the reference normal and its offset (mm) at
    ``point``; and their covariance (3,3), from ``cov`` (4,4) of (n, d)."""
    n = ref[:3]
    e1 = np.cross(n, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    p = plane if plane[:3] @ n > 0 else -plane
    G = np.array([np.concatenate([e1, [0.0]]), np.concatenate([e2, [0.0]]), np.concatenate([point, [-1.0]])])
    return G @ p, G @ cov @ G.T


def scatter_ratio(values: list[np.ndarray], covs: list[np.ndarray]) -> float:
    """``sqrt(chi2 / dof)`` of K estimates (q) of the same quantities, each with its covariance (q,q),
    about their covariance-weighted mean (Mahalanobis, so correlated quantities count once):
    1 when each estimate's covariance describes its scatter; dof = q (K - 1)."""
    infos = [np.linalg.inv(c) for c in covs]
    mean = np.linalg.solve(sum(infos), sum(i @ v for i, v in zip(infos, values)))
    chi2 = sum(float((v - mean) @ i @ (v - mean)) for v, i in zip(values, infos))
    return math.sqrt(chi2 / (len(values[0]) * (len(values) - 1)))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", default="25,50,125", help="board angles per capture, comma-separated")
    ap.add_argument("--subsets", type=int, default=4)
    ap.add_argument("--preset", default="small", choices=("small", "full"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-background", action="store_true", help="laser-on-only captures (no laser-off frames)")
    args = ap.parse_args()
    print(f"preset {args.preset}, default scene (stepper laser, 3 steps), true camera; "
          f"{'laser-on-only frames' if args.no_background else 'laser-off frames'}")
    print(f"{'angles':>6} {'views':>5} {'find s':>7} {'solve s':>7} {'normal err':>10} {'sigma':>7} "
          f"{'offset err':>10} {'sigma':>7}   {'K':>2} scatter/sigma: interleaved (white, clustered), "
          "blocks (white, clustered)")
    for n in [int(v) for v in args.views.split(",")]:
        root = capture(n, args.preset, args.seed, not args.no_background)
        cap = read_capture(root)
        model = read_cameramodel(root / "truth" / "camera.cameramodel")
        truth = read_rig(root / "truth" / "rig.json")
        board = board_from_dict(cap.board)
        t = time.perf_counter()
        obs = laser_observations(cap, model, board)
        t_find = time.perf_counter() - t
        views = obs.views[0]
        stepper = len({s.laser_step for v in views for s in v.stripes}) > 1
        t = time.perf_counter()
        cal = calibrate_laser(model, board.object_points(), views, stepper=stepper, camera_uncertainty=False)
        t_solve = time.perf_counter() - t
        ref = truth.laser(0).plane
        point = truth.turntable.point
        q, C = plane_quantities(cal.laser.plane, cal.covariance["plane_given_camera"], ref, point)
        qt, _ = plane_quantities(ref, np.zeros((4, 4)), ref, point)
        normal_err = math.degrees(math.hypot(q[0] - qt[0], q[1] - qt[1]))
        normal_sig = math.degrees(math.sqrt(max(np.linalg.eigvalsh(C[:2, :2]).max(), 0)))
        used = [v for v, p in zip(views, cal.per_observation) if "rejected" not in p]
        K = args.subsets
        ratios = []
        for split in ("interleaved", "blocks"):
            vals, covs, covs_w, covs_c = [], [], [], []
            for i in range(K):
                sub = used[i::K] if split == "interleaved" else used[i * len(used) // K : (i + 1) * len(used) // K]
                c = calibrate_laser(model, board.object_points(), sub, stepper=stepper, camera_uncertainty=False)
                v, cc = plane_quantities(c.laser.plane, c.covariance["plane_given_camera"], ref, point)
                _, cw = plane_quantities(c.laser.plane, c.covariance["plane_given_camera_white"], ref, point)
                _, cc2 = plane_quantities(c.laser.plane, c.covariance["plane_given_camera_clustered"], ref, point)
                vals.append(v)
                covs.append(cc)
                covs_w.append(cw)
                covs_c.append(cc2)
            ratios += [scatter_ratio(vals, covs), scatter_ratio(vals, covs_w), scatter_ratio(vals, covs_c)]
        print(f"{n:>6} {len(views):>5} {t_find:>7.1f} {t_solve:>7.2f} {normal_err:>9.4f}° {normal_sig:>6.4f}° "
              f"{abs(q[2] - qt[2]):>8.4f}mm {math.sqrt(C[2, 2]):>5.4f}mm   {K:>2} " + " ".join(f"{r:>6.2f}" for r in ratios))
    return 0


if __name__ == "__main__":
    sys.exit(main())
