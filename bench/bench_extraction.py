"""Laser-line extraction: frame rate and accuracy, ours against the Horus baseline.

Run: uv run python bench/bench_extraction.py [--quick]

Speed: 1280x960 frame pairs, one core (cv2.setNumThreads(1), single-threaded numpy), decoding
excluded, per mode of :func:`reconstruct.laser_line.extract_laser_line`.
Accuracy: synthetic 640x480 stripes, pixel-integrated Gaussian profile, sigma 1/2/3 px, peak uniform
60..250 DN per row, scene 30 DN +- 8 DN texture, random sub-pixel offset, slanted (+-0.1 px/row)
and curved; noise "low" = read 1 DN + photon variance 0.05 x signal, "high" = read 2 DN + photon
variance 0.5 x signal (both frames, 8-bit). Errors against the true centre of every row.
"bias" = mean error, "rms" = RMS error, "lock" = RMS over 10 sub-pixel phase bins of the mean error
(pixel locking), "crb" = per-row Cramer-Rao bound of an unbiased estimator for these stripes,
"err/csig" = RMS over the rows of error / centre_sigma (1 = the reported per-row sigma is honest).
Horus is measured as the segmentation alone (threshold, blur, centroid: the baseline the issue names)
and with the refinement its scanning profile applies by default (SGF, bench/horus_baseline.py), which
pools ~7 rows along the stripe; a last table shows what that pooling costs at the stripe's steps.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

sys.path.insert(0, str(Path(__file__).parents[1]))
from bench.horus_baseline import horus_laser_line  # noqa: E402
from reconstruct.laser_line import extract_laser_line, synthetic_stripe_pair  # noqa: E402

NOISE = {"low": dict(read_noise=1.0, shot_gain=0.05), "high": dict(read_noise=2.0, shot_gain=0.5)}
BACKGROUND_DN = 30.0


def track(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    t = (np.arange(h) - h / 2) / h
    return w / 2 + rng.uniform(-60, 60) + rng.uniform(-0.1, 0.1) * h * t + rng.uniform(-20, 20) * t * t


def frames_per_second(fn, laser: np.ndarray, background: np.ndarray, seconds: float) -> float:
    fn(laser, background)
    best = np.inf
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        t0 = time.perf_counter()
        for _ in range(10):
            fn(laser, background)
        best = min(best, (time.perf_counter() - t0) / 10)
    return 1.0 / best


def crb_px(sigma: float, peaks: np.ndarray, read: float, gain: float) -> float:
    """RMS over rows of the Cramer-Rao bound for the centre of a sampled Gaussian in white noise."""
    var_noise = 2 * read**2 + gain * (2 * BACKGROUND_DN + peaks) + 2 / 12  # two frames + quantisation
    return float(np.sqrt(np.mean(var_noise / peaks**2 * 2 * sigma / np.sqrt(np.pi))))


def accuracy(sigma: float, noise: dict, frames: int, rng: np.random.Generator) -> dict:
    h, w = 480, 640
    ours, horus, sgf, phase, peaks, z = [], [], [], [], [], []
    for _ in range(frames):
        x0 = track(rng, h, w)
        pk = rng.uniform(60, 250, h)
        laser, background = synthetic_stripe_pair(x0, w, sigma=sigma, peak=pk, rng=rng, **noise)
        line = extract_laser_line(laser, background)
        ours.append(line.cols - x0[line.rows])
        z.append(ours[-1] / line.centre_sigma)
        phase.append((x0[line.rows] + 0.5) % 1.0)
        peaks.append(pk)
        rows, cols = horus_laser_line(laser, background)
        horus.append((cols - x0[rows], (x0[rows] + 0.5) % 1.0))
        rows, cols = horus_laser_line(laser, background, refinement="sgf")
        sgf.append(cols - x0[rows])
    e, ph = np.concatenate(ours), np.concatenate(phase)
    eh = np.concatenate([a for a, _ in horus])
    phh = np.concatenate([b for _, b in horus])

    def lock(err: np.ndarray, p: np.ndarray) -> float:
        bins = np.minimum((p * 10).astype(int), 9)
        means = np.bincount(bins, err, 10) / np.maximum(np.bincount(bins, None, 10), 1)
        return float(np.sqrt(np.mean(means**2)))

    rms = lambda x: float(np.sqrt(np.mean(x * x)))  # noqa: E731
    return {
        "ours": (float(e.mean()), rms(e), lock(e, ph), e.size),
        "horus": (float(eh.mean()), rms(eh), lock(eh, phh), eh.size),
        "sgf": rms(np.concatenate(sgf)),
        "crb": crb_px(sigma, np.concatenate(peaks), noise["read_noise"], noise["shot_gain"]),
        "z": rms(np.concatenate(z)),
        "rows": frames * h,
    }


STEP_PX = 3.0
STEP_EVERY = 40


def steps(sigma: float, noise: dict, frames: int, rng: np.random.Generator) -> dict:
    """Errors near steps of the stripe: every STEP_EVERY rows the stripe jumps by +-STEP_PX px (an
    object's depth edge: both sides lit, the rows contiguous). RMS error over the rows within 6 rows
    of a step, over the others, and the rows near a step off by more than 0.25 px."""
    h, w = 480, 640
    near_rows = np.zeros(h, bool)
    jumps = np.arange(STEP_EVERY, h, STEP_EVERY)
    for j in jumps:
        near_rows[max(0, j - 6): j + 6] = True
    out = {"ours": [], "horus": [], "sgf": []}
    for _ in range(frames):
        x0 = track(rng, h, w) + STEP_PX * (np.searchsorted(jumps, np.arange(h), side="right") % 2)
        laser, background = synthetic_stripe_pair(x0, w, sigma=sigma, peak=rng.uniform(60, 250, h), rng=rng, **noise)
        line = extract_laser_line(laser, background)
        out["ours"].append((line.rows, line.cols - x0[line.rows]))
        for key, ref in (("horus", None), ("sgf", "sgf")):
            rows, cols = horus_laser_line(laser, background, refinement=ref)
            out[key].append((rows, cols - x0[rows]))
    res = {}
    for key, parts in out.items():
        rows = np.concatenate([r for r, _ in parts])
        err = np.concatenate([e for _, e in parts])
        near = near_rows[rows]
        res[key] = (float(np.sqrt(np.mean(err[near] ** 2))), float(np.sqrt(np.mean(err[~near] ** 2))),
                    float(np.mean(np.abs(err[near]) > 0.25)))
    return res


def main() -> None:
    quick = "--quick" in sys.argv
    cv2.setNumThreads(1)
    console = Console(width=160)
    rng = np.random.default_rng(2024)

    h, w = 960, 1280
    x0 = track(rng, h, w)
    pk = rng.uniform(60, 250, h)
    laser, background = synthetic_stripe_pair(x0, w, sigma=2.0, peak=pk, rng=rng, **NOISE["low"])
    grey_l, grey_b = np.ascontiguousarray(laser[:, :, 2]), np.ascontiguousarray(background[:, :, 2])
    secs = 0.5 if quick else 2.0
    modes = [
        ("ours, single peak (candidates=1)", lambda a, b: extract_laser_line(a, b, candidates=1)),
        ("ours, single peak, 1 GN iteration", lambda a, b: extract_laser_line(a, b, candidates=1, iterations=1)),
        ("ours, 3 candidates + continuity (default)", lambda a, b: extract_laser_line(a, b)),
        ("Horus (vectorised window mask)", horus_laser_line),
        ("Horus + SGF (its default when scanning)", lambda a, b: horus_laser_line(a, b, refinement="sgf")),
    ]
    speed = Table(title="Speed: 1280x960 frame pair, one core, decoding excluded; "
                  f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} (shared)")
    speed.add_column("mode")
    speed.add_column("BGR frames/s", justify="right")
    speed.add_column("ms", justify="right")
    speed.add_column("grey frames/s", justify="right")
    for name, fn in modes:
        f_bgr = frames_per_second(fn, laser, background, secs)
        f_grey = frames_per_second(fn, grey_l, grey_b, secs)
        speed.add_row(name, f"{f_bgr:.0f}", f"{1e3 / f_bgr:.2f}", f"{f_grey:.0f}")
    console.print(speed)

    acc = Table(title="Accuracy (px) on synthetic stripes, 640x480, every row; default mode vs Horus")
    for col in ("noise", "sigma", "~crb", "ours bias", "ours rms", "ours lock", "err/csig",
                "Horus bias", "Horus rms", "Horus lock", "rms ratio", "Horus/crb", "+SGF rms", "ratio"):
        acc.add_column(col, justify="right")
    frames = 2 if quick else 6
    for noise_name, noise in NOISE.items():
        for sigma in (1.0, 2.0, 3.0):
            r = accuracy(sigma, noise, frames, rng)
            o, hz = r["ours"], r["horus"]
            acc.add_row(
                noise_name, f"{sigma:.0f}", f"{r['crb']:.4f}",
                f"{o[0]:+.4f}", f"{o[1]:.4f}", f"{o[2]:.4f}", f"{r['z']:.3f}",
                f"{hz[0]:+.4f}", f"{hz[1]:.4f}", f"{hz[2]:.4f}", f"{hz[1] / o[1]:.1f}x", f"{hz[1] / r['crb']:.1f}x",
                f"{r['sgf']:.4f}", f"{r['sgf'] / o[1]:.1f}x",
            )
    console.print(acc)

    st = Table(title=f"Near steps of the stripe ({STEP_PX:.0f} px every {STEP_EVERY} rows: depth edges), "
               "low noise, sigma 2 px: RMS px within 6 rows of a step / elsewhere, share of those rows off by > 0.25 px")
    for col in ("method", "near rms", "elsewhere rms", "near > 0.25 px"):
        st.add_column(col, justify="right")
    r = steps(2.0, NOISE["low"], frames, rng)
    for key, name in (("ours", "ours (default)"), ("horus", "Horus"), ("sgf", "Horus + SGF")):
        st.add_row(name, f"{r[key][0]:.4f}", f"{r[key][1]:.4f}", f"{100 * r[key][2]:.1f} %")
    console.print(st)
    console.print(
        "noise low: read 1 DN, photon variance 0.05*signal; high: read 2 DN, 0.5*signal; "
        f"scene {BACKGROUND_DN:.0f} DN; peak 60..250 DN; {frames} frames x 480 rows per cell. "
        "Horus blurs 5x5 (pools 5 rows), ours fits each row alone; ~crb is the per-row bound (approx.); "
        "Horus/crb is about the largest rms ratio an unbiased per-row estimator can reach (the bound is approximate: ours dips below it). "
        "+SGF: Horus with the refinement its scanning profile applies by default (a Gaussian of sigma 2 rows along each run)."
    )


if __name__ == "__main__":
    main()
