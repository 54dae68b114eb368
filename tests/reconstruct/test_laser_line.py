"""Laser-line extraction against synthetic stripes with known centres, and one real Ciclop frame."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from reconstruct.laser_line import (
    RECONSTRUCT_DIM_EXTEND,
    RECONSTRUCT_DIM_RATIO,
    LaserLineInputError,
    estimate_noise_sigma,
    extract_laser_line,
    extract_stripe,
    fit_stripe_centres,
    laser_candidates,
    laser_channel_pair,
    synthetic_stripe_pair,
)

REPO = Path(__file__).parents[2]
sys.path.insert(0, str(REPO))
from bench.horus_baseline import horus_laser_line  # noqa: E402

CICLOP = REPO / ".." / "shared" / "data" / "ciclop" / "laser_segmentation_object"
H, W = 240, 320


def random_track(rng: np.random.Generator, height: int = H, width: int = W) -> np.ndarray:
    """A slightly slanted, slightly curved stripe with a random sub-pixel offset, (height,) px."""
    t = (np.arange(height) - height / 2) / height
    return (
        width / 2 + rng.uniform(-40, 40) + rng.uniform(-0.1, 0.1) * height * t
        + rng.uniform(-15, 15) * t * t
    )


def errors(sigma: float, frames: int, rng: np.random.Generator, **noise: float) -> tuple[np.ndarray, np.ndarray]:
    """Errors (px) of ours and of Horus, every row of several random frames (peak 60..250 DN)."""
    ours, horus = [], []
    for _ in range(frames):
        x0 = random_track(rng)
        laser, background = synthetic_stripe_pair(
            x0, W, sigma=sigma, peak=rng.uniform(60, 250, H), rng=rng, **noise
        )
        # Rows' peaks drawn independently over 60..250 DN: a neighbour 2-4x brighter is no shadow's
        # edge here, so the dim-row rule is off (it drops rows, it does not move any centre).
        line = extract_laser_line(laser, background, dim_ratio=0)
        assert len(line) == H, "a row with a clear stripe was lost"
        ours.append(line.cols - x0[line.rows])
        rows, cols = horus_laser_line(laser, background)
        horus.append(cols - x0[rows])
    return np.concatenate(ours), np.concatenate(horus)


def rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e * e)))


# Realistic webcam noise: read noise 1 DN, photon noise variance 0.05 DN per DN of signal
# (~5000 e- full well), scene 30 DN +- 8 DN of texture; both frames 8-bit.
REALISTIC = dict(read_noise=1.0, shot_gain=0.05)
# Per-row Cramer-Rao bound under REALISTIC for peaks 60..250 DN is ~0.026/0.037/0.046 px at
# sigma 1/2/3, so 0.05 px is only a little above what any estimator can do.


@pytest.mark.parametrize("sigma", [1.0, 2.0, 3.0])
def test_bias_and_rms_on_gaussian_stripes(sigma: float) -> None:
    e, _ = errors(sigma, 3, np.random.default_rng(int(sigma * 10)), **REALISTIC)
    assert abs(e.mean()) < 0.02
    assert rms(e) < 0.05


@pytest.mark.parametrize("sigma", [1.0, 2.0, 3.0])
def test_no_pixel_locking_and_horus_is_five_times_worse(sigma: float) -> None:
    # Low noise (read 0.5 DN, no photon noise): what is left is the estimator's own systematic
    # error. Horus's threshold-to-zero centroid locks to pixels; ours must be >= 5x better.
    rng = np.random.default_rng(100 + int(sigma))
    e, eh = errors(sigma, 2, rng, read_noise=0.5, shot_gain=0.0)
    assert rms(e) < 0.02
    assert rms(eh) > 5.0 * rms(e), f"ours {rms(e):.4f} px, Horus {rms(eh):.4f} px"


@pytest.mark.parametrize("sigma", [1.0, 2.0, 3.0])
def test_single_peak_path_bias_and_rms(sigma: float) -> None:
    # The fast path (candidates=1): banded difference, cut fit window, adaptive 2nd iteration.
    rng = np.random.default_rng(50 + int(sigma))
    es = []
    for _ in range(3):
        x0 = random_track(rng)
        laser, background = synthetic_stripe_pair(
            x0, W, sigma=sigma, peak=rng.uniform(60, 250, H), rng=rng, **REALISTIC
        )
        line = extract_laser_line(laser, background, candidates=1, dim_ratio=0)  # see errors()
        assert len(line) == H
        es.append(line.cols - x0[line.rows])
    e = np.concatenate(es)
    assert abs(e.mean()) < 0.02
    assert rms(e) < 0.05


# The bench's noise settings: "low" is REALISTIC; "high" has 2 DN read noise and 10x the photon noise.
BENCH_NOISE = {"low": REALISTIC, "high": dict(read_noise=2.0, shot_gain=0.5)}


@pytest.mark.parametrize("noise", ["low", "high"])
@pytest.mark.parametrize("sigma", [1.0, 2.0, 3.0])
def test_centre_sigma_matches_the_observed_error(sigma: float, noise: str) -> None:
    # centre_sigma is each 3D point's stripe noise downstream, so error / centre_sigma must have an
    # RMS of ~1 over all rows (1440 rows: the RMS itself is known to ~2 %). With photon noise the
    # variance is highest on the stripe's flanks, where the centre is decided: the plain recipe (the
    # row's residual mean square times (J^T J)^-1_mu,mu) reads 1.19-1.28 here, and fails.
    rng = np.random.default_rng(200 + int(10 * sigma) + len(noise))
    z, found = [], 0
    for _ in range(6):
        x0 = random_track(rng)
        laser, background = synthetic_stripe_pair(
            x0, W, sigma=sigma, peak=rng.uniform(60, 250, H), rng=rng, **BENCH_NOISE[noise]
        )
        line = extract_laser_line(laser, background, dim_ratio=0)  # independent peaks: see errors()
        found += len(line)
        assert np.all(np.isfinite(line.centre_sigma)) and np.all(line.centre_sigma > 0)
        z.append((line.cols - x0[line.rows]) / line.centre_sigma)
    assert found >= 6 * H - 3
    ratio = rms(np.concatenate(z))
    assert 0.85 <= ratio <= 1.2, f"RMS of error / centre_sigma = {ratio:.3f}"


def test_centre_sigma_in_candidates_and_both_paths() -> None:
    rng = np.random.default_rng(21)
    x0 = random_track(rng)
    laser, background = synthetic_stripe_pair(x0, W, sigma=2.0, peak=150.0, rng=rng, **REALISTIC)
    cand = laser_candidates(laser, background)
    assert np.all(np.isfinite(cand.centre_sigma[cand.valid]))
    assert np.all(np.isnan(cand.centre_sigma[~cand.valid]))
    slow, fast = extract_laser_line(laser, background), extract_laser_line(laser, background, candidates=1)
    np.testing.assert_array_equal(slow.rows, fast.rows)
    np.testing.assert_allclose(slow.centre_sigma, fast.centre_sigma, rtol=1e-6)
    np.testing.assert_allclose(slow.centre_sigma, cand.centre_sigma[slow.rows, 0], rtol=1e-12)
    # A brighter stripe is located better (sigma ~ noise / peak).
    dim = extract_laser_line(*synthetic_stripe_pair(x0, W, sigma=2.0, peak=60.0, rng=rng, **REALISTIC))
    assert np.median(dim.centre_sigma) > 1.5 * np.median(slow.centre_sigma)


def test_colour_bands_give_the_grey_result(monkeypatch: pytest.MonkeyPatch) -> None:
    # Colour frames are differenced in bands; with bands of 7 rows (the last one short) the result
    # must be exactly that of the laser channel given as a grey frame, with and without a mask.
    import reconstruct.laser_line as ll

    monkeypatch.setattr(ll, "_BAND_BYTES", W * 3 * 7)
    rng = np.random.default_rng(12)
    x0 = random_track(rng)
    laser, background = synthetic_stripe_pair(x0, W, sigma=2.0, peak=rng.uniform(60, 400, H), rng=rng)
    grey_l, grey_b = np.ascontiguousarray(laser[:, :, 2]), np.ascontiguousarray(background[:, :, 2])
    mask = np.zeros((H, W), bool)
    mask[30:200, 20:300] = True
    for kw in ({}, {"mask": mask}):
        a = extract_laser_line(laser, background, candidates=1, dim_ratio=0, **kw)  # see errors()
        b = extract_laser_line(grey_l, grey_b, candidates=1, dim_ratio=0, **kw)
        np.testing.assert_array_equal(a.rows, b.rows)
        np.testing.assert_allclose(a.cols, b.cols, rtol=0, atol=1e-9)
        assert a.noise_sigma == b.noise_sigma
    assert len(a) == 170


def test_horus_is_worse_under_realistic_noise_at_sigma_1() -> None:
    e, eh = errors(1.0, 2, np.random.default_rng(7), **REALISTIC)
    assert rms(eh) > 3.0 * rms(e)


def test_horus_sgf_baseline_smooths_each_run_and_not_across_gaps() -> None:
    # Horus's default scanning refinement (SGF): a Gaussian of sigma 2 rows along each run of rows.
    rng = np.random.default_rng(8)
    x0 = W / 2 + 0.3 + 0.05 * (np.arange(H) - H / 2)  # straight, slanted: smoothing keeps it
    peak = rng.uniform(60, 250, H)
    peak[200:212] = 0.0  # a gap: two runs (the 5x5 blur spreads their ends by 2 rows)
    laser, background = synthetic_stripe_pair(x0, W, sigma=2.0, peak=peak, rng=rng, **REALISTIC)
    rows, raw = horus_laser_line(laser, background)
    rows_s, smooth = horus_laser_line(laser, background, refinement="sgf")
    np.testing.assert_array_equal(rows, rows_s)
    assert not np.isin(np.arange(202, 210), rows).any()
    inner = (np.abs(rows - 206) > 14) & (rows > 12) & (rows < H - 12)  # away from the runs' ends
    # Pooling ~7 rows: the noise falls (its pixel locking, which changes slowly along the slanted
    # stripe, much less), and a straight line passes unchanged: 0.085 -> 0.051 px here.
    assert rms(smooth[inner] - x0[rows[inner]]) < 0.7 * rms(raw[inner] - x0[rows[inner]])
    # The two runs are filtered apart: the rows just before the gap see only their own run.
    last = np.flatnonzero(rows < 200)[-1]
    assert abs(smooth[last] - x0[rows[last]]) < 0.2
    with pytest.raises(ValueError, match="refinement"):
        horus_laser_line(laser, background, refinement="ransac")


def test_stripe_at_the_image_border_keeps_rows_and_centre() -> None:
    rng = np.random.default_rng(3)
    for centre in (0.3, W - 1.4):
        x0 = np.full(H, centre)
        laser, background = synthetic_stripe_pair(x0, W, sigma=1.5, peak=150.0, rng=rng, **REALISTIC)
        line = extract_laser_line(laser, background)
        assert line.rows[0] == 0 and line.rows[-1] == H - 1
        assert len(line) == H
        e = line.cols - centre
        assert abs(e.mean()) < 0.05 and rms(e) < 0.1


def test_reflection_loses_to_the_stripe_and_both_are_candidates() -> None:
    rng = np.random.default_rng(4)
    x0 = random_track(rng)
    laser, background = synthetic_stripe_pair(x0, W, sigma=1.5, peak=150.0, rng=rng, **REALISTIC)
    # A weak reflection 40 px to the right over the whole frame, brighter than the stripe in 4 rows.
    glint = np.full(H, 60.0)
    glint[100:104] = 230.0
    refl, _ = synthetic_stripe_pair(
        x0 + 40, W, sigma=1.5, peak=glint, background_level=0, texture=0, read_noise=0,
        shot_gain=0, rng=rng,
    )
    laser = cv2.add(laser, refl)
    line = extract_laser_line(laser, background)
    assert len(line) == H
    assert np.max(np.abs(line.cols - x0)) < 0.3
    cand = laser_candidates(laser, background, k=2)
    assert cand.valid.all()
    found = np.sort(cand.cols, axis=1) - np.stack([x0, x0 + 40], axis=1)
    assert np.max(np.abs(found)) < 0.3
    assert np.all(cand.cols[100:104, 0] > x0[100:104] + 30), "brightest candidate is the glint"
    # The fast single-peak path follows the glint there, so it must drop those rows, not keep them.
    fast = extract_laser_line(laser, background, candidates=1)
    assert np.max(np.abs(fast.cols - x0[fast.rows])) < 0.3


def test_isolated_speckle_is_dropped() -> None:
    rng = np.random.default_rng(5)
    x0 = np.full(H, np.nan)
    x0[50:200] = 150.3
    laser, background = synthetic_stripe_pair(x0, W, sigma=1.5, peak=120.0, rng=rng, **REALISTIC)
    laser[10:12, 40:43, 2] = 250  # a 2-row speck far from the stripe
    line = extract_laser_line(laser, background)
    assert line.rows.min() == 50 and line.rows.max() == 199 and len(line) == 150


def test_dim_end_rows_of_a_run_are_dropped() -> None:
    # A stripe ending at an object's edge: the last row is lit over a fifth of the pixel only.
    rng = np.random.default_rng(13)
    x0 = np.full(H, np.nan)
    x0[50:200] = 150.3
    peak = np.full(H, 150.0)
    peak[[50, 199]] = 30.0
    laser, background = synthetic_stripe_pair(x0, W, sigma=1.5, peak=peak, rng=rng, **REALISTIC)
    line = extract_laser_line(laser, background)
    assert line.rows.min() == 51 and line.rows.max() == 198 and len(line) == 148
    fast = extract_laser_line(laser, background, candidates=1)
    assert fast.rows.min() == 51 and fast.rows.max() == 198
    everything = extract_laser_line(laser, background, min_run=1)
    assert everything.rows.min() == 50 and everything.rows.max() == 199


def test_rows_dimmed_by_a_laser_shadow_are_dropped() -> None:
    # A laser shadow's penumbra (simulated bunny: an ear between the laser and the head): only one
    # flank of the sheet reaches the surface, so the row's stripe is dim and centred ~1 px off the
    # plane's line, while looking Gaussian. Rows 120-131 mid-run, and the run's last rows fading in.
    rng = np.random.default_rng(17)
    x0 = np.full(H, np.nan)
    x0[40:200] = 150.3 + 0.05 * np.arange(160)
    peak = np.linspace(160.0, 110.0, H)  # a slow fall along the stripe (distance, incidence) is kept
    seen = x0.copy()
    seen[120:132] += 1.2
    peak[120:132] = 45.0
    seen[190:200] += np.linspace(0.4, 1.5, 10)
    peak[190:200] = np.linspace(55.0, 15.0, 10)
    laser, background = synthetic_stripe_pair(seen, W, sigma=1.5, peak=peak, rng=rng, **REALISTIC)
    shadowed = np.r_[120:132, 190:200]
    for candidates in (3, 1):
        line = extract_laser_line(laser, background, candidates=candidates, dim_ratio=RECONSTRUCT_DIM_RATIO)
        assert not np.isin(shadowed, line.rows).any()
        assert np.setdiff1d(np.r_[40:190], np.r_[120:132]).size == np.isin(line.rows, np.r_[40:190]).sum()
        assert np.max(np.abs(line.cols - x0[line.rows])) < 0.3
        kept = extract_laser_line(laser, background, candidates=candidates, dim_ratio=0)
        assert np.isin(shadowed, kept.rows).sum() >= 19  # without the rule the shifted rows stay
        assert np.max(np.abs(kept.cols - x0[kept.rows])) > 1.0


def test_a_dimmed_rows_fading_neighbours_go_with_it() -> None:
    # The penumbra's shoulder: rows 116-119 and 132-135 at 0.57 of the stripe nearby, still
    # 0.5 px off, beside the rows below half (120-131); rows 60-67 equally dim but with no row below
    # half (a darker patch of the surface, centred on the plane) stay.
    rng = np.random.default_rng(23)
    x0 = np.full(H, np.nan)
    x0[40:200] = 150.3 + 0.05 * np.arange(160)
    peak = np.full(H, 150.0)
    seen = x0.copy()
    seen[120:132] += 1.2
    peak[120:132] = 45.0
    shoulder = np.r_[116:120, 132:136]
    seen[shoulder] += 0.5
    peak[shoulder] = 85.0
    peak[60:68] = 85.0
    laser, background = synthetic_stripe_pair(seen, W, sigma=1.5, peak=peak, rng=rng, **REALISTIC)
    for candidates in (3, 1):
        hard = extract_laser_line(laser, background, candidates=candidates, dim_ratio=RECONSTRUCT_DIM_RATIO)
        assert np.isin(shoulder, hard.rows).all() and not np.isin(np.r_[120:132], hard.rows).any()
        line = extract_laser_line(
            laser, background, candidates=candidates, dim_ratio=RECONSTRUCT_DIM_RATIO,
            dim_extend=RECONSTRUCT_DIM_EXTEND,
        )
        np.testing.assert_array_equal(line.rows, np.setdiff1d(np.r_[40:200], np.r_[116:136]))
        assert np.max(np.abs(line.cols - x0[line.rows])) < 0.3
        flagged = extract_laser_line(
            laser, background, candidates=candidates, dim_ratio=RECONSTRUCT_DIM_RATIO,
            dim_extend=RECONSTRUCT_DIM_EXTEND, flag_dimmed=True,
        )  # reconstruct's way: the rows kept and marked (meshed, not written)
        everything = extract_laser_line(laser, background, candidates=candidates)
        np.testing.assert_array_equal(flagged.rows, everything.rows)
        np.testing.assert_array_equal(flagged.rows[~flagged.dimmed], line.rows)
        assert not everything.dimmed.any()
    with pytest.raises(LaserLineInputError, match="dim_extend must be below 1"):
        extract_laser_line(laser, background, dim_ratio=0.5, dim_extend=1.2)
    with pytest.raises(LaserLineInputError, match="dim_extend must be a positive number"):
        extract_laser_line(laser, background, dim_ratio=0.5, dim_extend=float("nan"))


def test_saturated_plateau_gives_its_centre() -> None:
    rng = np.random.default_rng(6)
    x0 = random_track(rng)
    laser, background = synthetic_stripe_pair(x0, W, sigma=2.0, peak=600.0, rng=rng, **REALISTIC)
    lc, _ = laser_channel_pair(laser, background)
    assert (lc == 255).sum(axis=1).min() >= 3, "the stripe must be clipped to a plateau"
    line = extract_laser_line(laser, background)
    assert len(line) == H and line.saturated.all()
    assert np.max(np.abs(line.cols - x0)) < 0.1


def test_no_stripe_no_detection() -> None:
    rng = np.random.default_rng(8)
    for noise in (REALISTIC, dict(read_noise=2.0, shot_gain=0.5)):
        laser, background = synthetic_stripe_pair(np.full(H, np.nan), W, rng=rng, texture=20, **noise)
        line = extract_laser_line(laser, background)
        assert len(line) == 0 or line.confidence.max() < 0.05
        assert not laser_candidates(laser, background).valid.any()


def test_noise_estimate_matches_the_simulated_noise() -> None:
    rng = np.random.default_rng(9)
    laser, background = synthetic_stripe_pair(
        random_track(rng), W, read_noise=2.0, shot_gain=0.0, rng=rng
    )
    lc, bc = laser_channel_pair(laser, background)
    assert estimate_noise_sigma(lc, bc) == pytest.approx(2.0 * np.sqrt(2.0), rel=0.1)


def test_mask_restricts_the_search() -> None:
    rng = np.random.default_rng(10)
    x0 = random_track(rng)
    laser, background = synthetic_stripe_pair(x0, W, sigma=1.5, peak=150.0, rng=rng, **REALISTIC)
    mask = np.zeros((H, W), bool)
    mask[60:180, :] = True
    line = extract_laser_line(laser, background, mask=mask)
    assert line.rows.min() == 60 and line.rows.max() == 179
    assert np.max(np.abs(line.cols - x0[line.rows])) < 0.3


def test_grey_frames() -> None:
    rng = np.random.default_rng(11)
    x0 = random_track(rng)
    laser, background = synthetic_stripe_pair(x0, W, sigma=2.0, peak=150.0, colour=False, rng=rng)
    line = extract_laser_line(laser, background)
    assert len(line) == H and rms(line.cols - x0) < 0.05


@pytest.mark.parametrize(
    ("laser", "background", "kwargs", "words"),
    [
        (np.zeros((10, 12, 3), np.uint8), np.zeros((10, 13, 3), np.uint8), {}, "differs"),
        (np.zeros((10, 12), np.float32), np.zeros((10, 12), np.float32), {}, "uint8"),
        (np.zeros((10, 12), np.uint8), np.zeros((10, 12), np.uint8), {"channel": 2}, "grey"),
        (np.zeros((10, 12, 3), np.uint8), np.zeros((10, 12, 3), np.uint8), {"channel": 3}, "out of range"),
        (np.zeros((10, 12, 3), np.uint8), np.zeros((10, 12, 3), np.uint8), {"mask": np.ones((10, 11), bool)}, "mask"),
        (np.zeros((10, 12, 3), np.uint8), np.zeros((10, 12, 3), np.uint8), {"mask": np.ones((10, 12))}, "bool"),
        (np.zeros((10, 12, 2), np.uint8), np.zeros((10, 12, 2), np.uint8), {}, "shape"),
        ([[0]], np.zeros((10, 12), np.uint8), {}, "numpy"),
    ],
)
def test_bad_inputs_raise_one_line_value_error(laser, background, kwargs, words) -> None:
    for call in (extract_laser_line, laser_candidates):
        with pytest.raises(ValueError, match=words) as info:
            call(laser, background, **kwargs)
        assert "\n" not in str(info.value)
    assert issubclass(LaserLineInputError, ValueError)


def test_fit_stripe_centres_at_given_peaks_and_its_bad_inputs() -> None:
    rng = np.random.default_rng(12)
    x0 = random_track(rng)
    laser, background = synthetic_stripe_pair(
        x0, W, sigma=1.5, peak=120.0, colour=False, rng=rng, read_noise=0.0, shot_gain=0.0
    )
    rows = np.arange(0, H, 7)
    col, peak, width, ok, sat = fit_stripe_centres(laser, background, rows, np.rint(x0[rows]).astype(int))
    assert ok.all() and not sat.any()
    assert np.max(np.abs(col - x0[rows])) < 0.02  # 8-bit quantisation only
    assert np.all(np.abs(width - 1.5) < 0.2) and np.all(np.abs(peak - 120.0) < 25.0)
    cases = [
        (laser, background, rows, np.full(rows.size, W), "cols must be integers in 0.."),
        (laser, background, rows - 1, np.rint(x0[rows]).astype(int), "rows must be integers"),
        (laser, background, rows, x0[rows], "cols must be integers"),
        (laser, background, rows, rows[:-1], "one length"),
        (np.dstack([laser] * 3), np.dstack([background] * 3), rows, rows, "one channel"),
        (laser, background[:, :-1], rows, rows, "differs"),
    ]
    for lc, bc, rr, cc, words in cases:
        with pytest.raises(LaserLineInputError, match=words) as info:
            fit_stripe_centres(lc, bc, rr, cc)
        assert "\n" not in str(info.value)


def test_real_ciclop_frame() -> None:
    if not CICLOP.is_dir():
        pytest.skip(f"real data absent: {CICLOP.resolve()} (see DESIGN.md, Real data)")
    laser = cv2.imread(str(CICLOP / "laser.png"))
    background = cv2.imread(str(CICLOP / "laser_background.png"))
    # red channel, as stored (960 wide, 1280 tall); the extractor's default finds every row
    line = extract_laser_line(laser, background)
    rows, cols = line.rows, line.cols
    # Looked at: the stripe crosses the bust from row ~51 (top of the helmet) to ~1123 (its base,
    # where it meets the turntable), always between columns 500 and 600; below the base the laser
    # also lights the white rim of the turntable (rows ~1225..1279, column ~778), a real surface.
    # Everything else (wall, table, cube, the blue motor) is background.
    on_object = (rows <= 1130)
    obj_rows = rows[on_object]
    assert obj_rows.min() >= 45 and obj_rows.min() <= 55
    assert obj_rows.max() >= 1115
    assert np.all(np.diff(obj_rows) == 1), "the stripe on the object is one continuous run of rows"
    assert np.all((cols[on_object] > 495) & (cols[on_object] < 605))
    rest = ~on_object
    assert np.all((rows[rest] >= 1215) & (np.abs(cols[rest] - 778) < 8)), "points in the background"
    # With reconstruct's dim-row rule: the rows 2-4x dimmer than the stripe within 10 rows go, 30 of the 1072
    # on the bust (the helmet's brim rows ~238-267 and ~525-532, where the stripe slides sideways over
    # a surface turning away from the laser, and the last rows at the base), nothing else changes.
    default = extract_laser_line(laser, background, dim_ratio=RECONSTRUCT_DIM_RATIO)
    assert np.isin(default.rows, rows).all()
    np.testing.assert_array_equal(default.cols, cols[np.isin(rows, default.rows)])
    assert 0 < np.setdiff1d(obj_rows, default.rows).size <= 40
    extended = extract_laser_line(
        laser, background, dim_ratio=RECONSTRUCT_DIM_RATIO, dim_extend=RECONSTRUCT_DIM_EXTEND
    )
    assert np.isin(extended.rows, default.rows).all()  # their fading neighbours too: 40 rows in all
    assert np.setdiff1d(obj_rows, default.rows).size < np.setdiff1d(obj_rows, extended.rows).size <= 45


# ---------------------------------------------------------------- laser colour and laser-on-only frames


@pytest.mark.parametrize("colour,channel", [("red", 2), ("green", 1), ("blue", 0)])
def test_colour_lasers_on_their_own_channel(colour: str, channel: int) -> None:
    """A green or blue stripe is measured on its channel as well as a red one is on red, with or without
    a laser-off frame; without one the result says its background was estimated."""
    rng = np.random.default_rng(7)
    x0 = random_track(rng, 480, 640)
    laser, background = synthetic_stripe_pair(x0, 640, sigma=1.8, peak=120.0, rng=rng, stripe_channel=channel,
                                              leak=0.1, texture=8.0, background_level=80.0)
    paired = extract_laser_line(laser, background, colour=colour, dim_ratio=0)
    alone = extract_laser_line(laser, None, colour=colour, dim_ratio=0)
    for line, limit in ((paired, 0.06), (alone, 0.11)):
        err = line.cols - x0[line.rows]
        assert len(line) >= 475 and float(np.sqrt(np.mean(err**2))) < limit, (colour, line.background)
        assert abs(float(np.mean(err))) < 0.02
    assert paired.background == "laser-off frame" and alone.background.startswith("estimated")
    # the channel index and the colour name are the same thing
    by_index = extract_laser_line(laser, background, channel=channel, dim_ratio=0)
    assert np.array_equal(by_index.cols, paired.cols)


def test_laser_on_only_takes_no_chessboard_gap_for_the_stripe() -> None:
    """A green stripe across a chessboard in a laser-on frame alone: the white squares narrow to nothing
    at every corner (ridges of any width along a row), yet no row's stripe lands on them, because they are
    as bright in every channel; and the centres are as good as with a laser-off frame."""
    h, w, sq = 480, 640, 40
    yy, xx = np.mgrid[0:h, 0:w]
    th = np.radians(8)
    u = (xx - 100) * np.cos(th) + (yy - 60) * np.sin(th)
    v = -(xx - 100) * np.sin(th) + (yy - 60) * np.cos(th)
    white = (np.floor(u / sq) + np.floor(v / sq)) % 2 == 0
    on_board = (u > 0) & (u < 9 * sq) & (v > 0) & (v < 7 * sq)
    albedo = cv2.GaussianBlur(np.where(on_board, np.where(white, 0.85, 0.08), 0.4).astype(np.float32), (0, 0), 0.8)
    x0 = 300 + 0.15 * np.arange(h)
    from scipy.special import erf

    c = np.arange(w)[None, :]
    stripe = (erf((c + 0.5 - x0[:, None]) / (1.5 * np.sqrt(2))) - erf((c - 0.5 - x0[:, None]) / (1.5 * np.sqrt(2)))) / 2
    rng = np.random.default_rng(0)
    scene = np.repeat((albedo * 180 + 10)[:, :, None], 3, axis=2)
    lit = scene.copy()
    lit[:, :, 1] += albedo * stripe * 600 + 30 * stripe
    lit[:, :, [0, 2]] += (albedo * stripe * 60)[:, :, None]
    laser = np.clip(lit + rng.normal(0, 2, lit.shape), 0, 255).astype(np.uint8)
    off = np.clip(scene + rng.normal(0, 2, scene.shape), 0, 255).astype(np.uint8)
    alone = extract_laser_line(laser, None, colour="green", dim_ratio=0)
    paired = extract_laser_line(laser, off, colour="green", dim_ratio=0)
    for line in (alone, paired):
        err = np.abs(line.cols - x0[line.rows])
        assert len(line) >= 470
        assert (err > 1.0).sum() <= 10  # rows where the stripe crosses a square's edge inside its profile
    assert np.median(np.abs(alone.cols - x0[alone.rows])) < 1.3 * np.median(np.abs(paired.cols - x0[paired.rows]))
    extra = laser_candidates(laser, None, colour="green", k=3).valid.sum(axis=1) - 1
    assert extra.mean() < 0.05  # nothing else in the rows looks like a stripe
    # on the grey green channel alone (no other channels to tell white from green) the gaps compete, and
    # lose: rows whose flanks show a step beside or under the stripe are dropped, not measured
    grey = extract_laser_line(np.ascontiguousarray(laser[:, :, 1]), None, dim_ratio=0)
    assert len(grey) >= 250 and (np.abs(grey.cols - x0[grey.rows]) > 1.0).sum() <= 2


def test_flank_background_follows_a_slope_and_leaves_the_stripe() -> None:
    from reconstruct.stripe_background import flank_background

    cols = np.arange(200, dtype=np.float64)
    slope = 40.0 + 0.8 * cols
    stripe = 90.0 * np.exp(-0.5 * ((cols - 101.3) / 1.6) ** 2)
    img = np.tile(slope + stripe, (3, 1))
    under, rms, climb = flank_background(img, np.array([0, 1, 2]), np.array([101, 101, 101]), np.array([101.3] * 3), 5.8, 12)
    assert np.all(rms < 0.05)  # a line through the flanks
    assert np.allclose(under, slope[89:114][None, :], atol=0.01)  # the slope (the Gaussian tail beyond 3.6 sigma: 0.1 DN)
    edge, _, _ = flank_background(img, np.array([0]), np.array([3]), np.array([3.0]), 5.8, 12)
    assert np.isnan(edge).all()  # no flank on the left: no estimate


def test_detect_laser_colour() -> None:
    from reconstruct.laser_line import detect_laser_colour

    rng = np.random.default_rng(3)
    x0 = random_track(rng, 240, 320)
    for channel, name in ((0, "blue"), (1, "green"), (2, "red")):
        laser, background = synthetic_stripe_pair(x0, 320, peak=100.0, rng=rng, stripe_channel=channel, leak=0.1)
        assert detect_laser_colour(laser)[0] == name
        assert detect_laser_colour(laser, background)[0] == name
    assert detect_laser_colour(laser[:, :, 2])[0] is None  # a grey frame has no colour
    flat = np.full((240, 320, 3), 60, np.uint8)
    assert detect_laser_colour(flat)[0] is None  # no stripe


@pytest.mark.parametrize("kwargs,words", [
    ({"colour": "purple"}, "laser colour 'purple'"),
    ({"channel": 3}, "channel 3 is out of range"),
])
def test_bad_colour_inputs(kwargs, words) -> None:
    laser, _ = synthetic_stripe_pair(np.full(40, 50.0), 100, rng=np.random.default_rng(0))
    with pytest.raises(LaserLineInputError, match=words) as e:
        extract_laser_line(laser, None, **kwargs)
    assert "\n" not in str(e.value)


# ---------------------------------------------------------------- stripes in every direction


def _polyline_frame(points: np.ndarray, shape: tuple[int, int], sigma: float, peak: np.ndarray | float,
                    rng: np.random.Generator, noise: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A grey laser/background pair: a Gaussian line of ``sigma`` px along the polyline ``points`` (K,2)
    (u, v), peak per segment; read noise ``noise`` DN on a flat background of 20 DN."""
    h, w = shape
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.zeros((h, w))
    peaks = np.broadcast_to(np.asarray(peak, dtype=np.float64), (len(points) - 1,))
    for (a, b), pk in zip(zip(points[:-1], points[1:]), peaks):
        ab = b - a
        t = np.clip(((uu - a[0]) * ab[0] + (vv - a[1]) * ab[1]) / (ab @ ab), 0, 1)
        d2 = (uu - a[0] - t * ab[0]) ** 2 + (vv - a[1] - t * ab[1]) ** 2
        img = np.maximum(img, pk * np.exp(-0.5 * d2 / sigma**2))
    laser = np.clip(np.rint(20 + img + rng.normal(0, noise, (h, w))), 0, 255).astype(np.uint8)
    background = np.clip(np.rint(20 + rng.normal(0, noise, (h, w))), 0, 255).astype(np.uint8)
    return laser, background


def _distance_to_polyline(p: np.ndarray, points: np.ndarray) -> np.ndarray:
    best = np.full(len(p), np.inf)
    for a, b in zip(points[:-1], points[1:]):
        ab = b - a
        t = np.clip(((p - a) @ ab) / (ab @ ab), 0, 1)
        best = np.minimum(best, np.linalg.norm(p - a - t[:, None] * ab, axis=1))
    return best


def test_a_shallow_stripe_is_measured_along_columns() -> None:
    """A cone's side (steep) turning into its top cap seen from a little above (shallow, and 10x dimmer): the
    row pass alone keeps a few wide, biased rows of the cap; extract_stripe measures the cap along columns,
    and every centre lies on the true line."""
    rng = np.random.default_rng(11)
    line = np.array([[300.0, 420.0], [290.0, 160.0], [200.0, 130.0]])  # side: 26 rows/px; cap: 0.33 rows/px
    laser, background = _polyline_frame(line, (480, 640), 1.2, np.array([150.0, 15.0]), rng)
    rows_only = extract_laser_line(laser, background, dim_ratio=RECONSTRUCT_DIM_RATIO, dim_extend=RECONSTRUCT_DIM_EXTEND,
                                   flag_dimmed=True)
    both = extract_stripe(laser, background, dim_ratio=RECONSTRUCT_DIM_RATIO, dim_extend=RECONSTRUCT_DIM_EXTEND,
                          flag_dimmed=True)
    cap = both.along_column
    assert cap.sum() >= 75 and np.all(both.u[cap] < 292)  # the cap's 90 columns, from the corner on
    err = _distance_to_polyline(both.pixels, line)
    # away from the corner and the ends (where a row or column sees two arms, or a line's round end)
    clear = np.min(np.linalg.norm(both.pixels[:, None, :] - line[None, :, :], axis=2), axis=1) > 4.0
    assert (~clear).sum() <= 12
    assert float(np.sqrt(np.mean(err[cap & clear] ** 2))) < 0.12
    assert float(np.sqrt(np.mean(err[~cap & clear] ** 2))) < 0.06
    assert err.max() < 1.5
    assert not both.dimmed[cap].any()  # a dim surface is no shadow's penumbra
    # per row the cap is ~3 px long in each row and few of its rows come out at all
    cap_rows = rows_only.rows < 158
    assert cap_rows.sum() < 0.5 * cap.sum()
    assert len(np.unique(both.segment[cap])) <= 2 and not set(both.segment[cap]) & set(both.segment[~cap])
    # the error of a column fit is in v
    assert np.array_equal(both.error_directions[cap], np.tile([0.0, 1.0], (int(cap.sum()), 1)))


def test_runs_are_cut_where_the_stripe_turns() -> None:
    from reconstruct.laser_line import _split_at_kinks

    rows = np.arange(40)
    cols = np.where(rows < 20, 100 + 0.1 * rows, 102 + 2.0 * (rows - 20))
    piece = _split_at_kinks(np.zeros(40, np.intp), rows, cols)
    assert np.array_equal(np.unique(piece), [0, 1]) and piece[19] == 0 and piece[21] == 1
    smooth = 100 + 0.002 * (rows - 20) ** 2 * 10  # a curving stripe (slope changes by 0.04 px/row each row)
    assert np.unique(_split_at_kinks(np.zeros(40, np.intp), rows, smooth)).size == 1


def _ending_stripe(rng: np.random.Generator, top: float, bottom: float, blur: float, colour: bool = False,
                   fade_rows: int = 0, peak: float = 150.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A frame pair whose stripe lights the image from row ``top`` to row ``bottom`` (fractional rows, pixel-centre
    convention): each row's light is the share of the row the lit surface covers, blurred along the stripe by a
    Gaussian of ``blur`` rows (0: sharp); ``fade_rows`` > 0 makes the bottom end a linear fade over that many
    rows instead. Returns the pair and the true centre column of each row."""
    h = 240
    y = np.arange(h)[:, None] + (np.arange(64)[None, :] + 0.5) / 64 - 0.5  # 64 sub-rows per pixel row
    if blur > 0:
        from scipy.special import ndtr

        cover = (ndtr((y - top) / blur) * ndtr((bottom - y) / blur)).mean(axis=1)
    else:
        cover = ((y > top) & (y < bottom)).mean(axis=1)
    if fade_rows:
        cover = cover * np.clip((bottom - np.arange(h)) / fade_rows, 0.0, 1.0)
    x0 = 150.0 + 0.3 * np.arange(h) + rng.uniform(-0.5, 0.5)
    x0[cover < 1e-4] = np.nan
    laser, background = synthetic_stripe_pair(x0, 320, sigma=1.2, peak=peak * cover, rng=rng, colour=colour,
                                              **REALISTIC)
    return laser, background, x0


@pytest.mark.parametrize("blur", [0.0, 0.7, 1.0])
def test_stripe_ends_at_the_half_light_row(blur: float) -> None:
    """A stripe whose lit surface ends at known sub-row positions at both ends: the end is estimated within a
    fifth of a row (RMS under 0.1 row over 40 frames), where the last lit row's centre is on average half a row
    inside the edge."""
    from reconstruct.laser_line import stripe_ends

    rng = np.random.default_rng(21)
    err, last = [], []
    for _ in range(40):
        top, bottom = 40.0 + rng.uniform(0.0, 1.0), 190.0 + rng.uniform(0.0, 1.0)
        laser, background, x0 = _ending_stripe(rng, top, bottom, blur)
        line = extract_stripe(laser, background, dim_ratio=RECONSTRUCT_DIM_RATIO, dim_extend=RECONSTRUCT_DIM_EXTEND,
                              flag_dimmed=True)
        ends = stripe_ends(laser, background, line)
        assert len(ends) == 2 and sorted(ends.outward.tolist()) == [-1, 1]
        for o, edge in ((1, bottom), (-1, top)):
            k = int(np.flatnonzero(ends.outward == o)[0])
            err.append(o * (ends.v[k] - edge))
            last.append(o * (ends.anchor_v[k] - edge))
            # on the stripe's line
            assert abs(ends.u[k] - (150.0 + 0.3 * ends.v[k] + (x0[100] - 150.0 - 30.0))) < 0.3
    err, last = np.array(err), np.array(last)
    assert np.abs(err).max() < 0.2, np.abs(err).max()
    assert rms(err) < 0.1 and abs(err.mean()) < 0.05, (rms(err), err.mean())
    assert last.mean() < -0.3 and rms(last) > 3 * rms(err)  # the last lit row: short by half a row


def test_stripe_ends_on_a_colour_frame_and_an_estimated_background() -> None:
    from reconstruct.laser_line import stripe_ends

    rng = np.random.default_rng(22)
    laser, background, x0 = _ending_stripe(rng, 40.3, 190.6, 0.7, colour=True)
    for bg in (background, None):
        line = extract_stripe(laser, bg, colour="red", dim_ratio=RECONSTRUCT_DIM_RATIO,
                              dim_extend=RECONSTRUCT_DIM_EXTEND, flag_dimmed=True)
        ends = stripe_ends(laser, bg, line, colour="red")
        # the stripe's two ends (without a laser-off frame a speck of the scene's texture may come out too)
        on = np.abs(ends.u - (x0[100] + 0.3 * (ends.v - 100))) < 1.0
        assert on.sum() == 2
        assert np.abs(np.sort(ends.v[on]) - [40.3, 190.6]).max() < 0.2


def test_no_stripe_end_where_the_light_fades_or_the_image_ends() -> None:
    """A stripe fading over 12 rows (a surface turning away from the camera: a point past the last row would
    leave it) gets no end there, nor does one cut by the image's border; its sharp end does."""
    from reconstruct.laser_line import stripe_ends

    rng = np.random.default_rng(23)
    laser, background, _ = _ending_stripe(rng, 40.4, 200.0, 0.7, fade_rows=12)
    line = extract_stripe(laser, background, dim_ratio=RECONSTRUCT_DIM_RATIO, dim_extend=RECONSTRUCT_DIM_EXTEND,
                          flag_dimmed=True)
    ends = stripe_ends(laser, background, line)
    assert ends.outward.tolist() == [-1] and abs(ends.v[0] - 40.4) < 0.2
    laser, background, _ = _ending_stripe(rng, -5.0, 400.0, 0.7)  # through the whole frame
    line = extract_stripe(laser, background)
    assert len(stripe_ends(laser, background, line)) == 0
