"""The Horus (BQ Ciclop) laser segmentation, as the baseline our extraction is measured against.

Horus (horus/engine/algorithms/laser_segmentation.py) computes, for a laser-on frame minus its
background: the red channel, threshold-to-zero at ``threshold``, a ``blur`` x ``blur`` box blur,
threshold-to-zero again, a mask of +-``window`` columns around each row's argmax, and the per-row
centroid (weights = the thresholded, blurred values, positions = column indices). The published
Ciclop object parameters are threshold 30, blur 5, window 9. Horus builds the window mask with a
Python loop over rows (and a negative slice start wraps around near the left border); here the mask
is vectorised and clamped at the border, which gives the same result away from the border and is
faster, so the frame rate comparison does not favour us.

Horus's scanning profile then refines the centres by default (``refinement_scanning = 'SGF'``, its
"segmented Gaussian filter"): each run of consecutive rows with a detection is smoothed along the rows
by ``scipy.ndimage.gaussian_filter(u, sigma=2.0)`` (mode 'reflect'). ``refinement="sgf"`` adds that
step; the default, ``None``, is the threshold-blur-centroid segmentation the issue names as the
baseline. Used only by the bench and the tests.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d

SGF_SIGMA_ROWS = 2.0
"""Horus's SGF: the Gaussian's sigma along the rows (``_sgf`` in laser_segmentation.py)."""


def horus_laser_line(
    laser: np.ndarray,
    background: np.ndarray,
    *,
    channel: int = 2,
    threshold: int = 30,
    blur: int = 5,
    window: int = 9,
    refinement: str | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Horus's stripe centres of a laser / background frame pair.

    laser, background: uint8, BGR (H,W,3) or grey (H,W), same shape.
    channel: colour channel of the laser in a colour frame (2 = red in BGR).
    refinement: None (the segmentation alone) or "sgf" (Horus's default refinement when scanning: a
        Gaussian filter of sigma 2 rows along each run of consecutive detected rows).
    Returns (rows, cols): (N,) int64 rows with a detection and (N,) float64 columns in px
    (pixel-centre convention, as Horus's weight matrix of column indices).
    """
    diff = cv2.subtract(laser, background)
    if diff.ndim == 3:
        diff = cv2.extractChannel(diff, channel)
    img = cv2.threshold(diff, threshold, 255, cv2.THRESH_TOZERO)[1]
    if blur:
        img = cv2.blur(img, (blur, blur))
        img = cv2.threshold(img, threshold, 255, cv2.THRESH_TOZERO)[1]
    h, w = img.shape
    peak = img.argmax(axis=1)
    cols = np.arange(w)[None, :]
    in_window = np.abs(cols - peak[:, None]) <= window
    weights = np.where(in_window, img, 0).astype(np.float64)
    s = weights.sum(axis=1)
    rows = np.nonzero(s > 0)[0]
    u = (weights[rows] * cols).sum(axis=1) / s[rows]
    if refinement == "sgf":
        u = _sgf(rows, u)
    elif refinement is not None:
        raise ValueError(f"refinement must be None or 'sgf', got {refinement!r}")
    return rows.astype(np.int64), u


def _sgf(rows: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Horus's segmented Gaussian filter: u smoothed along each run of consecutive rows (mode
    'reflect', sigma SGF_SIGMA_ROWS); a run of one row is left as it is, as scipy does."""
    if u.size < 2:
        return u
    out = np.empty_like(u)
    starts = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1] + 1])
    for a, b in zip(starts, np.r_[starts[1:], rows.size]):
        out[a:b] = gaussian_filter1d(u[a:b], SGF_SIGMA_ROWS, mode="reflect")
    return out
