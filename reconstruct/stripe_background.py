"""A laser frame's background without a laser-off frame, under each stripe candidate.

Without a laser-off partner the stripe has to be told from the scene in the laser frame alone.
:func:`reconstruct.laser_line.prepare_pair` finds candidates against a flat per-row opening (a min/max
filter wider than the stripe), which is cheap but cuts the tops of smooth hills of the scene and bends
under the stripe; for the sub-pixel fit the background under each candidate is then interpolated across
the stripe from its two flanks (:func:`flank_background`): nothing of the stripe is taken with it, and a
background that slopes is followed exactly, so a gradient of the scene does not pull the centre.

Chosen by measurement (a simulated green-laser cone scan without laser-off frames, 30 steps at 640x480,
true rig; points against the true surface, RMS mm; the same scan with laser-off frames: 0.038): a line
through 8 px flanks 0.049, a parabola through 8 px 0.055, through 16 px 0.051; a parabolic opening (rolling
ball) whose curvature follows each stripe 0.052-0.076 as it removes less or more of the stripe. On synthetic
stripes over a strong random colour texture (each channel independent, 20 DN) the opening did better (its
curvature follows the texture beside the stripe, which the flanks then hold); real objects' texture is
mostly in all channels at once, which the channel contrast of ``prepare_pair`` already removes.
"""

from __future__ import annotations

import numpy as np


def flank_background(image: np.ndarray, rows: np.ndarray, cols: np.ndarray, centres: np.ndarray, half_gap: float,
                     half_window: int, flank_px: int = 6, degree: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The background under each stripe candidate, interpolated across the stripe from its two flanks.

    image: (H,W) float signal, DN; rows, cols: (N,) int, each candidate's row and the integer column its
    fit window is centred on; centres: (N,) float, the stripe's centre (px, a first fit); half_gap:
    samples within this many px of the centre are the stripe (3 stripe sigmas + 1 px) and left out;
    the flanks are the ``flank_px`` samples beyond that on each side (what lies farther from the stripe,
    such as a step of the scene, does not matter to it). A
    polynomial of ``degree`` (a line or a parabola: slopes and smooth curvature) is fitted to the flanks
    of each row by least squares and evaluated over the fit window ``cols +- half_window``. Nothing of
    the stripe is taken away with the background (unlike an opening), and a background that is a
    polynomial of that degree is followed exactly. A row whose flanks hold fewer than ``degree + 3``
    samples on either side gets NaN.
    Returns (N, 2 half_window + 1) float64: the background at columns ``cols - half_window ..
    cols + half_window`` (NaN outside the image); (N,) float64 the RMS of the flanks about their
    polynomial (DN): large where the background is no such polynomial across the stripe (a step of the
    scene's shading beside it); and (N,) float64 how much the polynomial climbs across the stripe's gap
    (DN): a step of the scene right under the stripe, which no flank can tell from a slope, reads as a
    steep climb.
    """
    img = np.asarray(image, dtype=np.float64)
    h, w = img.shape
    r = np.asarray(rows, dtype=np.int64)
    c = np.asarray(cols, dtype=np.int64)
    mu = np.asarray(centres, dtype=np.float64)
    reach = int(half_window) + int(flank_px)
    off = np.arange(-reach, reach + 1)
    col = c[:, None] + off[None, :]
    inside = (col >= 0) & (col < w)
    vals = img[r[:, None], np.clip(col, 0, w - 1)]
    u = (col - c[:, None]).astype(np.float64)  # px from the window's centre
    dist = col - mu[:, None]
    left = inside & (dist < -half_gap) & (dist >= -half_gap - flank_px)
    right = inside & (dist > half_gap) & (dist <= half_gap + flank_px)
    use = left | right
    X = np.stack([u**j for j in range(degree + 1)], axis=-1) / np.maximum(reach, 1) ** np.arange(degree + 1)
    Wt = use.astype(np.float64)
    A = np.einsum("nk,nki,nkj->nij", Wt, X, X) + 1e-9 * np.eye(degree + 1)
    b = np.einsum("nk,nki,nk->ni", Wt, X, vals)
    with np.errstate(all="ignore"):
        coef = np.linalg.solve(A, b[..., None])[..., 0]
    hw = int(half_window)
    inner = slice(reach - hw, reach + hw + 1)
    out = np.einsum("nki,ni->nk", X[:, inner, :], coef)
    ok = (left.sum(axis=1) >= degree + 3) & (right.sum(axis=1) >= degree + 3)
    out[~ok] = np.nan
    out[~inside[:, inner]] = np.nan
    fitted = np.einsum("nki,ni->nk", X, coef)
    n_use = np.maximum(use.sum(axis=1) - (degree + 1), 1)
    rms = np.sqrt(np.einsum("nk,nk->n", Wt, (vals - fitted) ** 2) / n_use)
    # how far the background climbs across the stripe's gap (a step under it reads as a steep line)
    at = np.column_stack([mu - c - half_gap, mu - c + half_gap])
    ends = np.stack([np.polynomial.polynomial.polyval(at[:, j] / max(reach, 1), coef.T, tensor=False)
                     for j in (0, 1)], axis=1)
    climb = np.abs(ends[:, 1] - ends[:, 0])
    return out, rms, climb
