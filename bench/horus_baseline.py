"""The Horus (BQ Ciclop) laser segmentation, as the baseline our extraction is measured against.

Horus (horus/engine/algorithms/laser_segmentation.py) computes, for a laser-on frame minus its
background: the red channel, threshold-to-zero at ``threshold``, a ``blur`` x ``blur`` box blur,
threshold-to-zero again, a mask of +-``window`` columns around each row's argmax, and the per-row
centroid (weights = the thresholded, blurred values, positions = column indices). The published
Ciclop object parameters are threshold 30, blur 5, window 9. Horus builds the window mask with a
Python loop over rows (and a negative slice start wraps around near the left border); here the mask
is vectorised and clamped at the border, which gives the same result away from the border and is
faster, so the frame rate comparison does not favour us. Used only by the bench and the tests.
"""

from __future__ import annotations

import cv2
import numpy as np


def horus_laser_line(
    laser: np.ndarray,
    background: np.ndarray,
    *,
    channel: int = 2,
    threshold: int = 30,
    blur: int = 5,
    window: int = 9,
) -> tuple[np.ndarray, np.ndarray]:
    """Horus's stripe centres of a laser / background frame pair.

    laser, background: uint8, BGR (H,W,3) or grey (H,W), same shape.
    channel: colour channel of the laser in a colour frame (2 = red in BGR).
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
    return rows.astype(np.int64), u
