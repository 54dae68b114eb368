"""Laser-line extraction: sub-pixel stripe centres from a laser-on / laser-off frame pair.

The stripe of a line laser is roughly vertical in the image, so it crosses each image row
once. For every row this module finds where, to a fraction of a pixel:

1. background subtraction in the laser's colour channel (saturating, uint8) over the whole image
   (a colour pair in bands that stay in the cache);
2. detection: the pixels above ``noise_k`` times a robust estimate of the noise of the difference
   image (or a user minimum) that are the maximum of their row within +-4 px: the candidate peaks
   (usually one per row), strongest first;
3. a sub-pixel fit at those peaks only (compiled, :mod:`reconstruct.stripe_fit`): a weighted log-parabola (Guo's Gaussian fit) over the top of
   the peak as a start, refined by Gauss-Newton least squares of a Gaussian
   ``A exp(-(c - mu)^2 / (2 sigma^2))`` on the signed (not clipped) difference. There is no
   threshold-to-zero inside the fit, so the centre is unbiased for Gaussian-like stripes; samples
   clipped at 255 in the laser frame and samples outside the image are left out of the fit, so
   saturated stripes give the centre of the plateau and stripes cut by the image border keep their
   true centre;
4. the centre's 1-sigma (``centre_sigma``) from the same fit: the variance of the least-squares
   centre under the frame's noise model (background noise plus photon noise that grows with the
   stripe, its gain fitted to the residuals of all rows), scaled up for a row whose own residuals
   say it fits worse than that;
5. continuity: a candidate is kept when it follows the stripe of the neighbouring rows; short
   isolated runs of rows (speckle) are dropped, and a reflection that outshines the stripe in a few
   rows loses to the candidate that continues the stripe.

Conventions: positions are columns in pixels, pixel-centre convention (column index ``c`` is the
centre of pixel ``c``, so the left edge of the image is at -0.5); rows are integer row indices of
the image as given; intensities are digital numbers (DN) of the chosen 8-bit channel, background
subtracted. Everything works on numpy arrays and has no hidden state.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.ndimage import maximum_filter1d, median_filter

from calib.errors import FabScanError

SATURATED_DN = 255
"""Value of a clipped pixel in an 8-bit frame."""

_MIN_NOISE_SIGMA = 0.5
"""Floor of the noise estimate (DN): 8-bit quantisation of two frames alone gives ~0.41 DN."""


class LaserLineInputError(FabScanError, ValueError):
    """Frames, mask or parameters that the extraction cannot use; the message is one line."""


@dataclass(frozen=True)
class LaserLine:
    """The stripe centre in each image row where one was found (one point per row at most).

    All arrays have shape (N,), rows ascending.

    rows:       int64 row index of the image.
    cols:       float64 sub-pixel column of the stripe centre, px, pixel-centre convention.
    peak:       float64 fitted amplitude of the background-subtracted stripe, DN (for a stripe
                clipped at 255 this is the amplitude of the fitted Gaussian, above the plateau).
    width:      float64 Gaussian sigma of the stripe across the row, px.
    confidence: float64 in [0, 1]: signal to noise, goodness of the fit, continuity with neighbours.
    saturated:  bool, the laser frame is clipped at 255 at the stripe centre.
    noise_sigma: robust noise of the difference image, DN, as used for the detection threshold.
    threshold:  the detection threshold on the peak, DN.
    centre_sigma: float64 1-sigma uncertainty of ``cols`` from the row's Gaussian fit, px: the
                residual mean square of the fit (RSS / (n - 3) over the n samples it used, floored at
                noise_sigma^2) times the centre-centre element of (J^T J)^-1 at the solution. It is
                the stripe-centre noise of the row's 3D point (random error only: it does not know
                of a stripe shape that is not Gaussian beyond what the residual shows, nor of speckle
                that moves the whole profile).
    dimmed:     bool, the row is one that ``dim_ratio`` / ``dim_extend`` would drop, kept because
                ``flag_dimmed`` was asked (all False otherwise); None when built by hand.
    background: what the stripe was measured against: :data:`BACKGROUND_FRAME` (a laser-off frame) or
                :data:`BACKGROUND_ESTIMATED` (none given: the per-row estimate of :func:`prepare_pair`).
    segment:    int64, the piece of stripe each row belongs to (0, 1, ... in row order): consecutive
                rows linked within ``max_jump``, cut where the stripe turns (:func:`_split_at_kinks`);
                all 0 with ``min_run`` 1; None when built by hand.
    """

    rows: np.ndarray
    cols: np.ndarray
    peak: np.ndarray
    width: np.ndarray
    confidence: np.ndarray
    saturated: np.ndarray
    noise_sigma: float
    threshold: float
    centre_sigma: np.ndarray
    dimmed: np.ndarray | None = None
    background: str = "laser-off frame"
    segment: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.rows.size)

    def cols_per_row(self, height: int) -> np.ndarray:
        """Columns as a dense (height,) float64 array indexed by row, NaN where no stripe."""
        out = np.full(height, np.nan)
        out[self.rows] = self.cols
        return out


@dataclass(frozen=True)
class LaserCandidates:
    """Up to K stripe candidates in every row, strongest first.

    Arrays of shape (H, K); where a row has fewer than K candidates the missing ones have
    ``valid`` False, NaN in the float arrays and confidence 0.

    cols:       float64 sub-pixel column, px, pixel-centre convention.
    peak:       float64 fitted amplitude of the background-subtracted stripe, DN.
    width:      float64 Gaussian sigma across the row, px.
    confidence: float64 in [0, 1] from signal to noise and the fit (no continuity term).
    saturated:  bool, the laser frame is clipped at the candidate's centre.
    valid:      bool, the candidate exists.
    noise_sigma, threshold: as in :class:`LaserLine`.
    centre_sigma: float64 1-sigma uncertainty of ``cols``, px, as in :class:`LaserLine`.
    """

    cols: np.ndarray
    peak: np.ndarray
    width: np.ndarray
    confidence: np.ndarray
    saturated: np.ndarray
    valid: np.ndarray
    noise_sigma: float
    threshold: float
    centre_sigma: np.ndarray

    @property
    def rows(self) -> np.ndarray:
        """(H,) int64 row index of each row of the arrays."""
        return np.arange(self.cols.shape[0], dtype=np.int64)


# ----------------------------------------------------------------------------------------------
# inputs


def _check_frame(name: str, image: object) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise LaserLineInputError(f"{name} frame must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise LaserLineInputError(f"{name} frame must be uint8, got {image.dtype}")
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (1, 3, 4))):
        raise LaserLineInputError(
            f"{name} frame must be grey (H,W) or colour (H,W,3), got shape {image.shape}"
        )
    if image.shape[0] < 1 or image.shape[1] < 3:
        raise LaserLineInputError(f"{name} frame is too small: shape {image.shape}")
    return image


def laser_channel_pair(
    laser: np.ndarray, background: np.ndarray, channel: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The laser's channel of a laser-on frame and of its background (laser-off) frame.

    laser, background: uint8 arrays of the same shape, grey (H,W) or BGR (H,W,3).
    channel: index of the laser's colour channel in a colour frame (0 blue, 1 green, 2 red, the
        default); for a grey frame only None or 0 is allowed (the image itself).
    Returns two (H,W) uint8 arrays (views into the inputs, possibly strided).
    Raises LaserLineInputError (a ValueError) on wrong dtype, shapes or channel.
    """
    laser = _check_frame("laser", laser)
    background = _check_frame("background", background)
    if laser.shape != background.shape:
        raise LaserLineInputError(
            f"laser frame shape {laser.shape} differs from background frame shape {background.shape}"
        )
    if channel is not None and (isinstance(channel, bool) or not isinstance(channel, (int, np.integer))):
        raise LaserLineInputError(f"channel must be an integer, got {channel!r}")
    if laser.ndim == 2 or laser.shape[2] == 1:
        if channel not in (None, 0):
            raise LaserLineInputError(f"channel {channel} is out of range for a grey image (only 0)")
        if laser.ndim == 3:
            return laser[:, :, 0], background[:, :, 0]
        return laser, background
    n = laser.shape[2]
    c = 2 if channel is None else int(channel)
    if not 0 <= c < n:
        raise LaserLineInputError(f"channel {c} is out of range for a {n}-channel image (0..{n - 1})")
    return laser[:, :, c], background[:, :, c]


def _difference(laser: np.ndarray, background: np.ndarray, channel: int | None) -> np.ndarray:
    """Saturating laser - background in the laser's channel, (H,W) uint8, contiguous."""
    if laser.ndim == 3 and laser.shape[2] > 1:
        # Subtracting all channels then extracting one is cheaper than two extractions.
        c = 2 if channel is None else int(channel)
        return cv2.extractChannel(cv2.subtract(laser, background), c)
    lc, bc = laser_channel_pair(laser, background, channel)
    return cv2.subtract(np.ascontiguousarray(lc), np.ascontiguousarray(bc))


LASER_CHANNELS = {"blue": 0, "green": 1, "red": 2, "white": None}
"""BGR channel of each laser colour (white: the frame's luminance); the same names as
:data:`calib.rig.LASER_COLOURS`."""

BACKGROUND_FRAME = "laser-off frame"
BACKGROUND_ESTIMATED = "estimated per row from the laser frame"


def colour_channel(colour: str | None, channel: int | None = None) -> int | None:
    """The BGR channel index for a laser ``colour`` (red 2, green 1, blue 0; white None = luminance).

    ``channel``, when given, wins (the low-level option). None and None: red (2), the default."""
    if channel is not None:
        return channel
    if colour is None:
        return 2
    name = str(colour).strip().lower()
    if name not in LASER_CHANNELS:
        raise LaserLineInputError(f"laser colour '{colour}' is not one of {', '.join(LASER_CHANNELS)}")
    return LASER_CHANNELS[name]


def _luminance(image: np.ndarray) -> np.ndarray:
    """(H,W) uint8 luminance of a BGR(A) frame (a white laser's signal); a grey frame as it is."""
    if image.ndim == 2:
        return image
    if image.shape[2] == 1:
        return image[:, :, 0]
    return cv2.cvtColor(np.ascontiguousarray(image[:, :, :3]), cv2.COLOR_BGR2GRAY)


def laser_signal(image: np.ndarray, colour: str | None = None, *, contrast: bool = False) -> np.ndarray:
    """The (H,W) uint8 image a laser of ``colour`` is extracted on, from one frame.

    image: uint8 grey (H,W) or BGR (H,W,3). A grey frame is its own signal. A colour frame gives the
    laser's BGR channel (red, green, blue) or the luminance (white). With ``contrast`` (a colour laser
    on a colour frame, used where there is no laser-off frame): that channel minus the mean of the other
    two, saturating at 0 — white and grey surfaces (a chessboard's white squares, the room's light) then
    read ~0, and only light of the laser's colour stands out.
    """
    image = _check_frame("laser", image)
    if image.ndim == 2 or image.shape[2] == 1:
        return image if image.ndim == 2 else image[:, :, 0]
    c = colour_channel(colour)
    if c is None:
        return _luminance(image)
    own = image[:, :, c]
    if not contrast:
        return np.ascontiguousarray(own)
    o1, o2 = (image[:, :, i] for i in range(3) if i != c)
    return cv2.subtract(np.ascontiguousarray(own), cv2.addWeighted(o1, 0.5, o2, 0.5, 0.0))


EDGE_FLANK_RMS = 3.0
EDGE_FLANK_PEAK = 0.1
EDGE_CLIMB_PEAK = 0.3
"""Without a laser-off frame a candidate whose flanks scatter about their line by more than EDGE_FLANK_RMS
noise sigmas and EDGE_FLANK_PEAK of its peak stands on a step of the scene (an object's rim against the
dark behind it: the flanks of a step of h scatter by ~h/2) and is dropped: a line across the step is no
background, and the centre would follow the step (by ~h/A of the stripe's width). A step right under the
stripe leaves two flat flanks at different levels, which a line joins: the background's climb across the
stripe over EDGE_CLIMB_PEAK of the peak (and EDGE_FLANK_RMS sigmas) drops the candidate too."""


def background_window_px(half_window: int) -> int:
    """Width (px, odd) of the flat first estimate of a laser-on-only frame's background: the fit's
    window, 2*half_window + 1 (a stripe narrower than that is removed, broader structure kept)."""
    return 2 * max(2, int(half_window)) + 1


def temporal_background(frames: list[np.ndarray]) -> np.ndarray:
    """Per-pixel median of several laser frames of one static scene whose stripe moves between them
    (a stepper laser swept across a board that stands still): a laser-off frame where at each pixel
    the stripe is present in fewer than half of the frames. frames: same-shape uint8 arrays; returns
    uint8 of that shape. Raises LaserLineInputError for fewer than 3 frames or mismatched shapes."""
    if len(frames) < 3:
        raise LaserLineInputError(f"a temporal background needs at least 3 frames, got {len(frames)}")
    shape = frames[0].shape
    if any(f.shape != shape or f.dtype != np.uint8 for f in frames):
        raise LaserLineInputError("a temporal background needs uint8 frames of one shape")
    return np.median(np.stack(frames), axis=0).round().astype(np.uint8)


@dataclass
class _Pair:
    """What the extraction works on (see :func:`prepare_pair`)."""

    laser: np.ndarray
    background: np.ndarray
    channel: int | None
    noise_sigma: float | None  # None: measured from the pair
    kind: str  # BACKGROUND_FRAME or BACKGROUND_ESTIMATED
    refine: object = None  # (rows, cols) -> background refined around those candidates, or None


def prepare_pair(
    laser: np.ndarray, background: np.ndarray | None, colour: str | None = None, channel: int | None = None,
    half_window: int = 12,
) -> _Pair:
    """The frame pair the extraction works on, for a laser of ``colour`` (or BGR ``channel``).

    With a laser-off ``background`` the pair is used as it is (a colour pair keeps its fast banded
    difference on the laser's channel; a white laser gives the luminance of both).

    Without one (None, a laser-on-only frame) the laser's channel is kept as the "laser" frame and its
    background is estimated: on a colour frame of a red, green or blue laser as the mean of the other two
    channels plus a smooth correction — the per-row opening of the channel contrast (channel minus that
    mean) — so that white and grey surfaces (a chessboard's white squares, the room's light), which
    are as bright in every channel, cancel whatever their shape; on a grey frame (or for a white laser)
    as the per-row opening of the signal itself. The opening is flat (min/max over
    :func:`background_window_px`) for finding candidates; under each candidate the sub-pixel fit then
    sees the background interpolated across the stripe from its flanks
    (:func:`reconstruct.stripe_background.flank_background`, which takes nothing of the stripe and follows
    a slope exactly); a candidate whose flanks no line joins (a step of the scene under it) is dropped.
    Candidates of one row are ranked by sharpness, not brightness (broad hills of the scene pass a flat
    opening's threshold too). The noise sigma is measured on the frame alone, from
    neighbouring pixels of ``laser - background`` along rows.
    """
    laser = _check_frame("laser", laser)
    c = colour_channel(colour, channel)
    colour_frame = laser.ndim == 3 and laser.shape[2] > 1
    if background is not None:
        background = _check_frame("background", background)
        if c is None and colour_frame:  # white: luminance of both
            if background.shape != laser.shape:
                raise LaserLineInputError(
                    f"laser frame shape {laser.shape} differs from background frame shape {background.shape}")
            return _Pair(_luminance(laser), _luminance(background), None, None, BACKGROUND_FRAME)
        return _Pair(laser, background, c if colour_frame else channel, None, BACKGROUND_FRAME)
    if colour_frame and c is not None:
        if not 0 <= int(c) < min(3, laser.shape[2]):
            raise LaserLineInputError(f"channel {c} is out of range for a {laser.shape[2]}-channel image")
        own = np.ascontiguousarray(laser[:, :, c])
        o1, o2 = (laser[:, :, i] for i in range(3) if i != c)
        predicted = cv2.addWeighted(o1, 0.5, o2, 0.5, 0.0, dtype=cv2.CV_32F)
    else:
        if not colour_frame and channel not in (None, 0):
            raise LaserLineInputError(f"channel {channel} is out of range for a grey image (only 0)")
        own = np.ascontiguousarray(_luminance(laser) if colour_frame else (laser if laser.ndim == 2 else laser[:, :, 0]))
        predicted = np.zeros(own.shape, np.float32)
    contrast = own.astype(np.float32) - predicted
    w = background_window_px(half_window)
    flat = cv2.morphologyEx(contrast, cv2.MORPH_OPEN, np.ones((1, w), np.uint8))
    bg = np.clip(np.rint(predicted + flat), 0, 255).astype(np.uint8)
    h, width = own.shape
    step = _noise_row_step(h, width)
    d = own[::step].astype(np.float32) - bg[::step]
    neg = np.clip(d[:, :-1] - d[:, 1:], 0, 255).astype(np.uint8)  # symmetric: the negative half is noise
    sigma = max(_noise_sigma_of(neg) / np.sqrt(2.0), _MIN_NOISE_SIGMA)

    def refine(rows: np.ndarray, cols: np.ndarray, centres: np.ndarray, stripe_sigma: float, peaks: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        from reconstruct.stripe_background import flank_background

        out = flat.astype(np.float64)
        hw = max(2, int(half_window))
        under, rms, climb = flank_background(contrast, rows, cols, centres, 3.0 * stripe_sigma + 1.0, hw)
        cc = cols[:, None] + np.arange(-hw, hw + 1)[None, :]
        ok = np.isfinite(under)
        rr = np.broadcast_to(rows[:, None], cc.shape)
        out[rr[ok], cc[ok]] = under[ok]
        # flanks that no line joins (a step of the scene under the stripe): its centre cannot be told
        on_edge = ~(rms <= np.maximum(EDGE_FLANK_RMS * sigma, EDGE_FLANK_PEAK * peaks))
        on_edge |= ~(climb <= np.maximum(EDGE_FLANK_RMS * sigma, EDGE_CLIMB_PEAK * peaks))
        return np.clip(np.rint(predicted + out), 0, 255).astype(np.uint8), on_edge

    return _Pair(own, bg, None, sigma, BACKGROUND_ESTIMATED, refine)


def detect_laser_colour(laser: np.ndarray, background: np.ndarray | None = None) -> tuple[str | None, dict[str, float]]:
    """Which colour a colour frame's laser stripe is: the channel whose stripe-like signal is strongest.

    laser (and its background, if any): BGR uint8 frames. For each of blue, green and red, the sum of
    the 99.9th-percentile row maxima of the channel's stripe signal (the contrast against the other
    channels, minus its per-row background) is compared. Returns (the colour, or None for a grey frame
    or when no channel stands out by 1.5x over the next, i.e. a white laser or no stripe) and the
    scores. Used to tell a user that the named colour is absent from the frames.
    """
    laser = _check_frame("laser", laser)
    if laser.ndim == 2 or laser.shape[2] == 1:
        return None, {}
    scores = {}
    for name in ("blue", "green", "red"):
        sig = laser_signal(laser, name, contrast=True)
        if background is not None:
            sig = cv2.subtract(sig, laser_signal(background, name, contrast=True))
        top = cv2.subtract(sig, cv2.morphologyEx(sig, cv2.MORPH_OPEN, np.ones((1, 25), np.uint8)))
        scores[name] = float(np.percentile(top.max(axis=1), 90))
    ranked = sorted(scores, key=scores.get, reverse=True)
    best, second = scores[ranked[0]], scores[ranked[1]]
    if best < 8.0 or best < 1.5 * max(second, 1e-9):
        return None, scores
    return ranked[0], scores


_BAND_BYTES = 1 << 18
"""Colour frames are differenced in bands of about this many bytes, each band thresholded while it is
in the cache (a whole-frame BGR difference is ~3.7 MB at 1280x960; 256 kB bands measured fastest)."""


def _noise_row_step(h: int, w: int) -> int:
    """Row subsampling of the noise estimate: every 16th row, or fewer rows for ~40k pixels."""
    return max(16, int(round(h * w / 40000)))


def _check_mask(mask: np.ndarray | None, shape: tuple[int, int]) -> np.ndarray | None:
    if mask is None:
        return None
    if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_:
        raise LaserLineInputError("mask must be a bool numpy array")
    if mask.shape != shape:
        raise LaserLineInputError(f"mask shape {mask.shape} differs from the frame's {shape}")
    return mask


def _check_positive(name: str, value: float, allow_zero: bool = False) -> float:
    value = float(value)
    if not np.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise LaserLineInputError(f"{name} must be a positive number, got {value}")
    return value


# ----------------------------------------------------------------------------------------------
# noise and detection threshold


def estimate_noise_sigma(
    laser_channel: np.ndarray, background_channel: np.ndarray, row_step: int = 16
) -> float:
    """Robust standard deviation (DN) of the difference laser - background where no laser is.

    laser_channel, background_channel: (H,W) uint8, one channel of the two frames.
    row_step: use every row_step-th row (the estimate needs ~1e5 pixels, not a whole frame).

    The laser only adds light, so the negative half of the signed difference is pure noise; its
    RMS, clipped at 5 sigma in a second pass so that changes of the scene do not dominate, gives
    sigma (for zero-mean symmetric noise, E[min(d,0)^2] = sigma^2 / 2). A MAD would read 0 on
    8-bit data with sigma ~ 1 DN, which this does not. Floored at 0.5 DN (quantisation).
    """
    step = max(1, int(row_step))
    neg = cv2.subtract(
        np.ascontiguousarray(background_channel[::step]), np.ascontiguousarray(laser_channel[::step])
    )
    return _noise_sigma_of(neg)


def _frame_noise_sigma(laser: np.ndarray, background: np.ndarray, channel: int | None) -> float:
    """:func:`estimate_noise_sigma` of the laser's channel on the rows of :func:`_noise_row_step`; a
    colour pair's sampled rows are differenced whole (contiguous), then the channel is taken."""
    h, w = laser.shape[:2]
    step = _noise_row_step(h, w)
    if laser.ndim == 3 and laser.shape[2] > 1:
        c = 2 if channel is None else int(channel)
        neg = cv2.subtract(np.ascontiguousarray(background[::step]), np.ascontiguousarray(laser[::step]))
        return _noise_sigma_of(cv2.extractChannel(neg, c))
    lc, bc = laser_channel_pair(laser, background, channel)
    return estimate_noise_sigma(lc, bc, step)


def _noise_sigma_of(neg: np.ndarray) -> float:
    """The noise sigma (DN) from a uint8 sample of the saturating background - laser difference."""
    neg = np.ascontiguousarray(neg)
    if neg.size == 0:
        return _MIN_NOISE_SIGMA
    sigma = np.sqrt(2.0 * cv2.norm(neg, cv2.NORM_L2SQR) / neg.size)
    clip = 5.0 * sigma
    if sigma > 0 and cv2.minMaxLoc(neg)[1] > clip:
        # Changes of the scene: values beyond 5 sigma count as 5 sigma (second pass; in OpenCV, not a BLAS
        # dot product, whose threads cost milliseconds on a busy machine).
        v = cv2.min(neg.astype(np.float32), float(clip))
        sigma = np.sqrt(2.0 * cv2.norm(v, cv2.NORM_L2SQR) / neg.size)
    return max(float(sigma), _MIN_NOISE_SIGMA)


def _threshold(noise_sigma: float, noise_k: float, min_peak: float | None) -> float:
    t = noise_k * noise_sigma
    if min_peak is not None:
        t = max(t, min_peak)
    return float(t)


# ----------------------------------------------------------------------------------------------
# sub-pixel fit at given integer peaks


@dataclass(frozen=True)
class _Fit:
    cols: np.ndarray  # (N,) float64
    peak: np.ndarray
    width: np.ndarray
    rms: np.ndarray  # RMS residual of the fit, DN
    saturated: np.ndarray
    ok: np.ndarray
    centre_sigma: np.ndarray  # 1-sigma of cols from the fit, px


def fit_stripe_centres(
    laser_channel: np.ndarray,
    background_channel: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    half_window: int = 12,
    iterations: int = 2,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sub-pixel Gaussian fit of the stripe across the row at given integer peaks.

    laser_channel, background_channel: (H,W) uint8, the laser's channel of both frames.
    rows, cols: (N,) integer row and column of a local maximum of the difference (a peak).
    half_window: the fit looks at columns cols-half_window .. cols+half_window (px); it must
        cover a saturated plateau and 3 sigma of flank.
    iterations: 1: one Gauss-Newton step of centre, width and amplitude from Guo's start; n > 1: up
        to n - 1 more Newton steps of the centre for the rows whose step moved it by 0.05 px or more
        (~0.5 % of the rows; the others' next step is far below their noise).
    Returns (col, peak, width, ok, saturated), each (N,): sub-pixel column (px, pixel-centre
    convention), Gaussian amplitude (DN), Gaussian sigma (px), whether the fit converged to a
    plausible stripe, and whether the laser frame is clipped at the centre.
    Raises LaserLineInputError (a ValueError) on frames that are not one (H,W) uint8 channel each, or
    peaks that are not integers inside the frame.
    """
    lc, bc = laser_channel_pair(laser_channel, background_channel)
    if laser_channel.ndim != 2:
        raise LaserLineInputError(f"fit_stripe_centres takes one channel (H,W), got shape {laser_channel.shape}")
    rows, cols = np.asarray(rows), np.asarray(cols)
    if rows.shape != cols.shape or rows.ndim != 1:
        raise LaserLineInputError(f"rows and cols must be (N,) arrays of one length, got {rows.shape} and {cols.shape}")
    for name, v, n in (("rows", rows, lc.shape[0]), ("cols", cols, lc.shape[1])):
        if v.size and (v.dtype.kind not in "iu" or int(v.min()) < 0 or int(v.max()) >= n):
            raise LaserLineInputError(f"{name} must be integers in 0..{n - 1}")
    fit = _fit(lc, bc, rows, cols, half_window, iterations)
    return fit.cols, fit.peak, fit.width, fit.ok, fit.saturated


def _fit(
    lc: np.ndarray, bc: np.ndarray, rows: np.ndarray, c0: np.ndarray, half_window: int, iterations: int,
    noise_sigma: float = _MIN_NOISE_SIGMA,
) -> _Fit:
    """The fit of :func:`fit_stripe_centres` (:func:`reconstruct.stripe_fit.fit_rows`, compiled), and
    each centre's 1-sigma from its variance parts and the frame's noise (:func:`_centre_variance`)."""
    from reconstruct.stripe_fit import fit_rows  # compiled (or loaded from its cache) on first use

    rows = np.ascontiguousarray(rows, dtype=np.int64)
    c0 = np.ascontiguousarray(c0, dtype=np.int64)
    mu, sig, amp, rms, nfit, parts, saturated = fit_rows(
        lc, bc, rows, c0, max(2, int(half_window)), max(1, int(iterations))
    )
    col = c0 + mu
    # A stripe wider than the window (scattering skirts on plaster) is kept: its centre is sound.
    ok = np.isfinite(col) & (nfit >= 3)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # degenerate rows: not ok
        var_mu = _centre_variance(parts, float(noise_sigma) ** 2)
    return _Fit(col, amp, sig, rms, saturated, ok, np.sqrt(var_mu))


_PRIOR_DOF = 10.0
"""Weight (in degrees of freedom) of the frame's noise model against one row's own residuals."""


def _centre_variance(parts: np.ndarray, noise_var: float) -> np.ndarray:
    """(N,) variance of each row's centre, px^2, from the (5, N) parts of :func:`_gauss_newton`.

    The noise of a sample is noise_var (the background's, measured) + gain x the stripe's value
    (photon noise); the gain is what makes the rows' residuals what they are, pooled over the frame
    (least squares over all rows, >= 0). A row whose residuals exceed what that model expects
    (a stripe that is not Gaussian, speckle) has its variance scaled up by their ratio, shrunk toward
    1 with _PRIOR_DOF degrees of freedom (a row's own ~6-20 alone would make sigma too noisy to
    divide by, and the ratio of error to sigma too wide); it never falls below what the background
    noise alone gives.
    """
    p1, p2, rss, e1, e2 = parts
    use = np.isfinite(p1) & (e1 > 0) & (e2 > 0)
    if not use.all():
        if not use.any():
            return p1 * noise_var
        rss, e1, e2 = rss[use], e1[use], e2[use]
    gain = max((float(rss.sum()) - noise_var * float(e1.sum())) / float(e2.sum()), 0.0)
    p1, p2, rss, e1, e2 = parts
    expected = noise_var * e1 + gain * np.maximum(e2, 0.0)  # E[RSS] of the row under the model
    dof = np.maximum(e1, 0.0)
    ratio = (dof * (rss / np.maximum(expected, 1e-12)) + _PRIOR_DOF) / (dof + _PRIOR_DOF)
    floor = noise_var * p1  # the background noise alone
    return np.maximum((floor + gain * p2) * ratio, floor)


def _clamp(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """x clipped to [lo, hi] in place (np.clip's checks cost more than the work on ~1000 values)."""
    return np.minimum(np.maximum(x, lo, out=x), hi, out=x)


def _confidence(fit: _Fit, threshold: float, noise_sigma: float) -> np.ndarray:
    """Confidence in [0,1] from the signal over the threshold and the normalised fit residual."""
    snr = np.clip((fit.peak - threshold) / max(threshold, 1e-9), 0.0, 1.0)
    # Residual relative to the expected noise (read noise + shot noise grows with the signal).
    expected = noise_sigma + 0.1 * np.sqrt(np.maximum(fit.peak, 0.0)) * np.sqrt(noise_sigma)
    shape = 1.0 / (1.0 + (fit.rms / (3.0 * expected)) ** 2)
    return np.where(fit.ok, snr * shape, 0.0)


# ----------------------------------------------------------------------------------------------
# public extraction


def laser_candidates(
    laser: np.ndarray,
    background: np.ndarray | None,
    *,
    channel: int | None = None,
    colour: str | None = None,
    k: int = 3,
    mask: np.ndarray | None = None,
    min_peak: float | None = None,
    noise_k: float = 6.0,
    min_separation: int = 4,
    half_window: int = 12,
    iterations: int = 2,
) -> LaserCandidates:
    """The K strongest stripe candidates in each row of a laser / background frame pair.

    laser, background: uint8, grey (H,W) or BGR (H,W,3), same shape; background is laser off, or
        None (laser-on only: estimated, see :func:`prepare_pair`).
    channel: the laser's colour channel in a colour frame (default 2, red in BGR); grey: None or 0.
    colour: the laser's colour, ``red``, ``green``, ``blue`` or ``white`` (instead of ``channel``).
    k: number of candidates kept per row (>= 1).
    mask: optional (H,W) bool, True where a stripe may be (e.g. the calibration board region);
        a peak must lie in the mask, its fit may use pixels next to it.
    min_peak: optional user minimum of a candidate's peak (DN) on top of the noise threshold.
    noise_k: the detection threshold is noise_k times the robust noise sigma of the difference.
    min_separation: candidates of one row are at least this far apart (px), fewer are duplicates.
    half_window, iterations: as in :func:`fit_stripe_centres`.
    Returns LaserCandidates with (H,k) arrays, strongest candidate (by fitted peak) first.
    """
    if int(k) < 1:
        raise LaserLineInputError(f"k must be at least 1, got {k}")
    pair = prepare_pair(laser, background, colour, channel, half_window)
    h = pair.laser.shape[0]
    ranked = _ranked_candidates(
        pair.laser, pair.background, pair.channel, int(k), mask, min_peak, noise_k, min_separation, half_window,
        iterations, pair.noise_sigma, pair.refine,
    )
    return _candidate_table(h, int(k), ranked)


@dataclass(frozen=True)
class _Ranked:
    """Candidates as flat (M,) arrays, rows ascending and strongest first within a row."""

    rows: np.ndarray
    rank: np.ndarray  # 0 = the strongest candidate of its row
    cols: np.ndarray
    peak: np.ndarray
    width: np.ndarray
    centre_sigma: np.ndarray
    confidence: np.ndarray
    saturated: np.ndarray
    multi: bool  # some row has more than one candidate
    noise_sigma: float
    threshold: float


def _ranked_candidates(
    laser: np.ndarray, background: np.ndarray, channel: int | None, k: int, mask: np.ndarray | None,
    min_peak: float | None, noise_k: float, min_separation: int, half_window: int, iterations: int,
    noise_sigma: float | None = None, refine: object = None,
) -> _Ranked:
    lc, bc = laser_channel_pair(laser, background, channel)
    h, w = lc.shape
    mask = _check_mask(mask, (h, w))
    noise_k = _check_positive("noise_k", noise_k)
    if min_peak is not None:
        min_peak = _check_positive("min_peak", min_peak, allow_zero=True)
    sep = max(1, int(min_separation))
    sigma = _frame_noise_sigma(laser, background, channel) if noise_sigma is None else float(noise_sigma)
    thr = _threshold(sigma, noise_k, min_peak)
    rr, cc, vals = _candidate_pixels(laser, background, channel, mask, thr, sep)
    # Rows ascending; a row with several candidates (rare: reflections, a second surface) ranks them.
    multi = rr.size > 1 and bool(np.any(rr[1:] == rr[:-1]))
    if multi and refine is not None:
        # Without a laser-off frame broad texture hills pass the threshold too; a stripe is sharp: rank
        # by the second difference at +-3 px (2 A (1 - exp(-9 / 2 s^2)) for a Gaussian: a 1-3 px stripe
        # scores most of its peak, a hill of sigma 8 px a tenth of it).
        d = lc.astype(np.int16) - bc.astype(np.int16)
        wmax = lc.shape[1] - 1
        sharp = 2 * d[rr, cc] - d[rr, np.maximum(cc - 3, 0)] - d[rr, np.minimum(cc + 3, wmax)]
        vals = np.clip(sharp, 0, 255).astype(np.uint8)
    if multi:
        order = np.argsort(rr * 256 + (255 - vals.astype(np.intp)), kind="stable")
        rr, cc = rr[order], cc[order]
        rank = np.arange(rr.size) - np.searchsorted(rr, rr, side="left")
        keep = rank < k + 2  # slack for duplicates on one plateau
        rr, cc = rr[keep], cc[keep]
    if rr.size == 0:
        z = np.zeros(0)
        return _Ranked(rr, rr, z, z, z, z, z, np.zeros(0, bool), False, sigma, thr)
    if refine is not None:
        # an estimated background, refined where the fit will look: interpolated across the stripe from
        # its flanks, the stripe's extent from a first fit on the flat estimate
        first = _fit(lc, bc, rr, cc, half_window, 1, sigma)
        amp = np.where(np.isfinite(first.peak), np.maximum(first.peak, thr), thr)
        wid = np.where(np.isfinite(first.width), np.clip(first.width, 0.5, half_window / 2.0), half_window / 2.0)
        # the stripe's width is the optics' and the sheet's, nearly one across the frame: the median of
        # the sharpest candidates' (one per row), so that a stripe merged with a texture hill next to it
        # still gets the gap of a stripe
        sharpness = amp * -np.expm1(-4.5 / wid**2)
        best = np.zeros(int(rr.max()) + 1 if rr.size else 0)
        np.maximum.at(best, rr, sharpness)
        top = sharpness >= best[rr]
        stripe_width = _median(wid[top]) if top.any() else 2.0
        centre = np.where(np.isfinite(first.cols), first.cols, cc)
        bc, on_edge = refine(rr, cc, centre, stripe_width, amp)
    fit = _fit(lc, bc, rr, cc, half_window, iterations, sigma)
    conf = _confidence(fit, thr, sigma)
    good = fit.ok & (fit.peak > 0.5 * thr)
    if refine is not None:
        good &= ~on_edge
    fields = [fit.cols, fit.peak, fit.width, fit.centre_sigma, conf, fit.saturated]
    if not good.all():
        rr = rr[good]
        fields = [a[good] for a in fields]
    rank = np.zeros(rr.size, np.intp)
    if multi:
        # Strongest (fitted peak) first; greedy duplicate removal within a row: k+2 passes over
        # candidates, not rows.
        key = fields[1]
        if refine is not None:  # sharpest first (see above), from the fit
            key = 2.0 * key * -np.expm1(-4.5 / np.maximum(fields[2], 0.3) ** 2)
        order = np.argsort(rr * 4096.0 + (2048.0 - np.minimum(key, 2047.0)), kind="stable")
        rr = rr[order]
        fields = [a[order] for a in fields]
        cols = fields[0]
        rank = np.arange(rr.size) - np.searchsorted(rr, rr, side="left")
        alive = np.ones(rr.size, bool)
        for j in range(1, int(rank.max(initial=0)) + 1):
            at_j = np.flatnonzero(rank == j)
            for i in range(1, j + 1):
                prev = at_j - i
                dup = alive[prev] & (np.abs(cols[at_j] - cols[prev]) < sep)
                alive[at_j[dup]] = False
        rr = rr[alive]
        rank = np.arange(rr.size) - np.searchsorted(rr, rr, side="left")
        sel = rank < k
        rr, rank = rr[sel], rank[sel]
        fields = [a[alive][sel] for a in fields]
        multi = bool(np.any(rank > 0))
    return _Ranked(rr, rank, *fields, multi, sigma, thr)


def _candidate_table(h: int, k: int, ranked: _Ranked) -> LaserCandidates:
    """The (H, k) arrays of :class:`LaserCandidates` from the flat ranked candidates."""
    cols, peak, width, csig = np.full((4, h, k), np.nan)
    conf = np.zeros((h, k))
    sat = np.zeros((h, k), bool)
    valid = np.zeros((h, k), bool)
    at = (ranked.rows, ranked.rank)
    cols[at], peak[at], width[at], csig[at] = ranked.cols, ranked.peak, ranked.width, ranked.centre_sigma
    conf[at], sat[at], valid[at] = ranked.confidence, ranked.saturated, True
    return LaserCandidates(cols, peak, width, conf, sat, valid, ranked.noise_sigma, ranked.threshold, csig)


_DENSE_FRACTION = 1 / 16
"""When more than this fraction of the pixels is above the threshold (a change of the scene's lighting,
not a stripe) the local maxima are found on the whole frame (:func:`_local_maxima`) instead of per pixel."""


def _candidate_pixels(
    laser: np.ndarray, background: np.ndarray, channel: int | None, mask: np.ndarray | None,
    thr: float, sep: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row, column and value (uint8 DN) of the pixels of the difference that are above thr and the
    maximum of their row within +-sep, of a flat top the first pixel only; rows ascending.

    A pixel is kept when it is brighter than each of the sep pixels to its left and at least as bright
    as each of the sep to its right. Only the pixels above the threshold (a few per row across a
    stripe) are tested, each against its neighbours one offset at a time, so the work follows the
    stripe, not the frame.
    """
    diff, above = _difference_banded(laser, background, channel, mask, float(np.floor(thr)))
    h, w = diff.shape
    pts = cv2.findNonZero(above)
    if pts is None:
        return np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0, np.uint8)
    if pts.shape[0] > _DENSE_FRACTION * h * w:
        rr, cc = _local_maxima(diff, sep, thr)
        return rr, cc, diff[rr, cc]
    pts = pts.reshape(-1, 2)
    col = pts[:, 0].astype(np.intp)
    pad = 0
    if int(col.min()) < sep or int(col.max()) >= w - sep:
        # Near the image's edge a neighbour beyond it (or in the next row) must not count: pad with 0.
        pad = sep
        diff = cv2.copyMakeBorder(diff, 0, 0, pad, pad, cv2.BORDER_CONSTANT, value=0)
        w += 2 * pad
        col += pad
    flat = diff.reshape(-1)
    pos = pts[:, 1].astype(np.intp) * w + col
    value = flat[pos]
    for j in range(1, sep + 1):
        keep = value > flat[pos - j]
        keep &= value >= flat[pos + j]
        pos, value = pos[keep], value[keep]
    rows = pos // w
    return rows, pos - rows * w - pad, value


def _difference_banded(
    laser: np.ndarray, background: np.ndarray, channel: int | None, mask: np.ndarray | None, level: float,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_difference` (zero outside the mask) and its binary image ``> level`` (uint8 0/255); a
    colour pair in bands of ~_BAND_BYTES, each thresholded while it is in the cache."""
    if not (laser.ndim == 3 and laser.shape[2] > 1) or not (
        laser.flags.c_contiguous and background.flags.c_contiguous
    ):
        diff = _difference(laser, background, channel)
        if mask is not None:
            diff = np.where(mask, diff, np.uint8(0))
        return diff, cv2.threshold(diff, level, 255, cv2.THRESH_BINARY)[1]
    h, w, n = laser.shape
    c = 2 if channel is None else int(channel)
    band = max(1, min(h, _BAND_BYTES // max(1, w * n)))
    diff = np.empty((h, w), np.uint8)
    above = np.empty((h, w), np.uint8)
    tmp = np.empty((band, w, n), np.uint8)
    for y0 in range(0, h, band):
        y1 = min(h, y0 + band)
        t = tmp[: y1 - y0]
        d = diff[y0:y1]
        cv2.subtract(laser[y0:y1], background[y0:y1], dst=t)
        cv2.extractChannel(t, c, dst=d)
        if mask is not None:
            d[~mask[y0:y1]] = 0
        cv2.threshold(d, level, 255, cv2.THRESH_BINARY, dst=above[y0:y1])
    return diff, above


def _local_maxima(diff: np.ndarray, sep: int, thr: float) -> tuple[np.ndarray, np.ndarray]:
    """Row and column (row-major order) of the pixels that are the maximum of their row within +-sep
    and above thr; of a run of equal maxima (a flat top) only the first pixel.

    All in uint8 masks with OpenCV (compare, threshold, findNonZero): ~3x faster than numpy's boolean
    arrays and ``nonzero`` on a full frame. ``src > thr`` on integers is ``src > floor(thr)``, which is
    what cv2.threshold does for 8-bit images.
    """
    diff = np.ascontiguousarray(diff)
    dil = cv2.dilate(diff, np.ones((1, 2 * sep + 1), np.uint8))
    is_max = cv2.compare(diff, dil, cv2.CMP_EQ)
    _, above = cv2.threshold(diff, float(np.floor(thr)), 255, cv2.THRESH_BINARY)
    cv2.bitwise_and(is_max, above, dst=is_max)
    if is_max.shape[1] > 1:
        not_prev = cv2.bitwise_not(is_max[:, :-1])
        is_max[:, 1:] = cv2.bitwise_and(is_max[:, 1:], not_prev)
    pts = cv2.findNonZero(is_max)
    if pts is None:
        return np.zeros(0, np.intp), np.zeros(0, np.intp)
    pts = pts.reshape(-1, 2)
    return pts[:, 1].astype(np.intp), pts[:, 0].astype(np.intp)


RECONSTRUCT_DIM_RATIO = 0.5
"""The ``dim_ratio`` `reconstruct` extracts with: rows dimmer than half their run's brightest within
``DIM_ROWS`` rows are not triangulated (simulated bunny, true rig: 0.085 -> 0.054 mm RMS; docs/reconstruct.md)."""

RECONSTRUCT_DIM_EXTEND = 0.65
"""The ``dim_extend`` `reconstruct` extracts with: a dimmed row's neighbours in its run go with it while
they stay below 0.65 of the brightest nearby (the penumbra's shoulder; simulated bunny, true rig:
0.054 -> 0.048 mm RMS, 5 % fewer points; docs/reconstruct.md). Chosen on that scene."""


def extract_laser_line(
    laser: np.ndarray,
    background: np.ndarray | None,
    *,
    channel: int | None = None,
    colour: str | None = None,
    mask: np.ndarray | None = None,
    min_peak: float | None = None,
    noise_k: float = 6.0,
    candidates: int = 3,
    track_rows: int = 10,
    max_jump: float | None = None,
    min_run: int = 5,
    dim_ratio: float = 0.0,
    dim_extend: float | None = None,
    flag_dimmed: bool = False,
    half_window: int = 12,
    iterations: int = 2,
) -> LaserLine:
    """The sub-pixel centre of the laser stripe in every row that the stripe crosses.

    laser, background: uint8, grey (H,W) or BGR (H,W,3), same shape; background is laser off, or
        None for a laser-on-only frame: the stripe is then measured against a per-row estimate of the
        background on the laser's signal (on a colour frame, its channel against the other two; see
        :func:`prepare_pair`), and ``background`` of the result says so.
    channel: the laser's colour channel in a colour frame (default 2, red in BGR); grey: None or 0.
    colour: the laser's colour, ``red``, ``green``, ``blue`` or ``white`` (instead of ``channel``; a
        white laser is extracted on the luminance). A grey frame is its own signal whatever the colour.
    mask: optional (H,W) bool, True where the stripe may be (e.g. the calibration board region).
    min_peak: optional user minimum of the stripe's peak (DN) on top of the noise threshold.
    noise_k: the detection threshold is noise_k times the robust noise sigma of the difference
        image (see :func:`estimate_noise_sigma`); a row without stripe gives no point.
    candidates: candidates per row considered by the continuity filter; 1 is the fast single-peak
        path (brightest peak of each row, only short runs dropped).
    track_rows: the stripe's expected column in a row is the median over +-track_rows rows of the
        strongest candidates; a brighter reflection over fewer rows than that is out-voted.
    max_jump: largest column change (px) between neighbouring rows of one run of the stripe;
        default 3 px + 2 median stripe sigmas.
    min_run: runs of fewer rows than this are dropped as speckle (1 keeps everything); a run goes on over
        up to RUN_GAP rows without a candidate where it continues within max_jump per row.
    dim_ratio: with min_run > 1, a row whose peak is below this fraction of the brightest row of its
        run within +-DIM_ROWS rows is dropped (a stripe cut by a laser shadow's edge or dimmed toward
        the laser's terminator, centred off the plane; see :func:`_dimmed_rows`); 0 (the default: the
        stripe is found in every row it crosses) keeps them. `reconstruct` drops them
        (:data:`RECONSTRUCT_DIM_RATIO`) before triangulating.
    dim_extend: with dim_ratio > 0, the rows next to a dropped one in its run are dropped too while
        their peak stays below this fraction of the same reference (hysteresis: a penumbra fades over
        a few rows, and its shoulder above dim_ratio is still off the plane); None or <= dim_ratio:
        no extension. `reconstruct` uses :data:`RECONSTRUCT_DIM_EXTEND`.
    flag_dimmed: keep the rows that dim_ratio / dim_extend would drop and mark them in ``dimmed``
        (`reconstruct` meshes them but leaves them out of the points file).
    half_window, iterations: as in :func:`fit_stripe_centres`.
    Returns a LaserLine (positions in px, pixel-centre convention, rows of the input image).
    Raises LaserLineInputError (a ValueError) on unusable input.
    """
    if int(candidates) < 1:
        raise LaserLineInputError(f"candidates must be at least 1, got {candidates}")
    if int(min_run) < 1:
        raise LaserLineInputError(f"min_run must be at least 1, got {min_run}")
    if max_jump is not None:
        max_jump = _check_positive("max_jump", max_jump)
    dim_ratio = _check_positive("dim_ratio", dim_ratio, allow_zero=True)
    if dim_extend is not None:
        dim_extend = _check_positive("dim_extend", dim_extend, allow_zero=True)
        if dim_extend >= 1.0:
            raise LaserLineInputError(f"dim_extend must be below 1 (a fraction of the peak nearby), got {dim_extend}")
    dim = (dim_ratio, dim_ratio if dim_extend is None else max(dim_ratio, dim_extend), bool(flag_dimmed))
    pair = prepare_pair(laser, background, colour, channel, half_window)
    kind = pair.kind
    if int(candidates) == 1:
        line = _single_peak(
            pair.laser, pair.background, pair.channel, mask, min_peak, noise_k, int(min_run), max_jump,
            half_window, iterations, dim, pair.noise_sigma, pair.refine,
        )
        return line if kind == BACKGROUND_FRAME else replace(line, background=kind)
    h = pair.laser.shape[0]
    ranked = _ranked_candidates(
        pair.laser, pair.background, pair.channel, int(candidates), mask, min_peak, noise_k, 4, half_window,
        iterations, pair.noise_sigma, pair.refine,
    )
    first = ranked.rank == 0
    line_rows = ranked.rows[first]
    if line_rows.size == 0:
        return replace(_empty(ranked.noise_sigma, ranked.threshold), background=kind)
    jump = max_jump if max_jump is not None else 3.0 + 2.0 * _median(ranked.width[first])
    detected = np.zeros(h, bool)
    detected[line_rows] = True
    strongest = np.zeros(h)
    strongest[line_rows] = ranked.cols[first]
    reference = _track_reference(strongest, detected, int(track_rows))[line_rows]
    fields = (
        ranked.cols, ranked.peak, ranked.width, ranked.confidence, ranked.saturated, ranked.centre_sigma
    )
    if ranked.multi:
        # The first candidate near the expected column (strongest first), else the strongest.
        cand = _candidate_table(h, int(candidates), ranked)
        near = cand.valid[line_rows] & (np.abs(cand.cols[line_rows] - reference[:, None]) <= jump)
        has_near = near.any(axis=1)
        pick = np.where(has_near, np.argmax(near, axis=1), 0)
        table = (cand.cols, cand.peak, cand.width, cand.confidence, cand.saturated, cand.centre_sigma)
        cols, peak, width, conf, sat, csig = (a[line_rows, pick] for a in table)
    else:  # one candidate per row (the usual case): nothing to choose
        cols, peak, width, conf, sat, csig = fields
        has_near = np.abs(cols - reference) <= jump
    conf = conf * np.where(has_near, 1.0, 0.5)
    flux = _row_flux(pair.laser, pair.background, pair.channel, line_rows, cols) if dim[0] > 0 else None
    line = _finish(
        line_rows, cols, peak, width, conf, sat, csig, ranked.noise_sigma, ranked.threshold,
        int(min_run), jump, dim, flux,
    )
    return line if kind == BACKGROUND_FRAME else replace(line, background=kind)


@dataclass(frozen=True)
class StripePoints:
    """The stripe's centres in a frame, in any direction: per row where the stripe is steep in the image,
    per column where it is shallow (a top cap seen at a grazing angle, the table).

    All arrays (N,). u, v: float64 pixel coordinates of the centre (pixel-centre convention). along_column:
    bool, False when the centre was fitted across a row (u measured, v the integer row), True when fitted
    along a column (v measured, u the integer column). centre_sigma: 1-sigma of the measured coordinate,
    px. peak, width (px, across the fit's direction), confidence, saturated, dimmed: as in
    :class:`LaserLine`. segment: int64, the piece of stripe each point belongs to (row pieces first, then
    column pieces); a piece's points are in order along it. noise_sigma, threshold, background: as in
    :class:`LaserLine` (of the row pass).
    """

    u: np.ndarray
    v: np.ndarray
    along_column: np.ndarray
    centre_sigma: np.ndarray
    peak: np.ndarray
    width: np.ndarray
    confidence: np.ndarray
    saturated: np.ndarray
    dimmed: np.ndarray
    segment: np.ndarray
    noise_sigma: float
    threshold: float
    background: str

    def __len__(self) -> int:
        return int(self.u.size)

    @property
    def pixels(self) -> np.ndarray:
        """(N,2) float64 ``(u, v)``."""
        return np.column_stack([self.u, self.v])

    @property
    def error_directions(self) -> np.ndarray:
        """(N,2) unit image direction of each centre's error: (1, 0) for a row fit, (0, 1) for a column fit."""
        d = np.zeros((len(self), 2))
        d[~self.along_column, 0] = 1.0
        d[self.along_column, 1] = 1.0
        return d


COLUMN_SMOOTH_PX = 5
"""The column pass sees the frames averaged over this many columns along the row (along a shallow stripe)."""

GREY_ALONE_PEAK = 2.0
"""On a grey laser-on-only frame the column pass keeps a point only when its fitted peak is this many
detection thresholds (see :func:`extract_stripe`)."""

SHALLOW_SLOPE = 1.0
"""A stripe point is measured along the row where the stripe's slope in the image is at most this (px of
column per row: steeper than 45 degrees), along the column where it is shallower."""


def _piece_slopes(pos: np.ndarray, along: np.ndarray, piece: np.ndarray) -> np.ndarray:
    """(N,) |d pos / d along| within each piece (central differences, one-sided at the ends; 0 for a piece
    of one point). pos, along: (N,) float; piece: (N,) non-decreasing ids, points in order in a piece."""
    n = pos.size
    out = np.zeros(n)
    if n < 2:
        return out
    same_next = piece[1:] == piece[:-1]
    d = np.where(same_next, (pos[1:] - pos[:-1]) / np.maximum(np.abs(along[1:] - along[:-1]), 1.0), np.nan)
    fwd = np.concatenate([d, [np.nan]])
    bwd = np.concatenate([[np.nan], d])
    both = np.nanmean(np.vstack([fwd, bwd]), axis=0) if n else out
    return np.abs(np.nan_to_num(both, nan=0.0))


ANCHOR_PEAK = 0.25
"""A piece of the column pass that no chain of pieces joins to the row pass's stripe is kept only when its
peak is at least this fraction of the row pass's (median): light of the sheet reflected off the object onto
itself, dim and apart, is no surface the sheet lit (see :func:`_anchored`). On the simulated bunny the column
pass's 301 points were 0.43 mm RMS off the surface, such reflections; joined ones only: 209, 0.22 mm."""


def _anchored(ru: np.ndarray, rv: np.ndarray, rpeak: np.ndarray, cu: np.ndarray, cv: np.ndarray,
              cpeak: np.ndarray, cseg: np.ndarray, keep: np.ndarray, reach: float) -> np.ndarray:
    """(N,) bool for the column pass's points: False for those of a piece (among ``keep``) that is neither
    joined to the row pass's points (an end within ``reach`` px), nor to a joined piece, transitively, nor
    at least :data:`ANCHOR_PEAK` of the row pass's median peak. The sheet is one surface: every piece of it
    that the camera sees meets the rest at a corner (a cap meets the side at its rim) unless a shadow or an
    occlusion cuts it — and such a piece is as bright as the rest."""
    from scipy.spatial import cKDTree

    out = keep.copy()
    ids = np.unique(cseg[keep])
    if ids.size == 0:
        return out
    ends = {}
    for s in ids:
        idx = np.flatnonzero(keep & (cseg == s))
        ends[s] = np.array([[cu[idx[0]], cv[idx[0]]], [cu[idx[-1]], cv[idx[-1]]]])
    row_tree = cKDTree(np.column_stack([ru, rv]))
    joined = {s for s in ids if np.isfinite(row_tree.query(ends[s], distance_upper_bound=reach)[0]).any()}
    grew = True
    while grew:  # pieces joined to joined pieces
        grew = False
        if not joined:
            break
        pts = np.concatenate([np.column_stack([cu[keep & (cseg == s)], cv[keep & (cseg == s)]]) for s in joined])
        tree = cKDTree(pts)
        for s in ids:
            if s not in joined and np.isfinite(tree.query(ends[s], distance_upper_bound=reach)[0]).any():
                joined.add(s)
                grew = True
    bright = ANCHOR_PEAK * _median(rpeak)
    for s in ids:
        if s not in joined:
            m = keep & (cseg == s)
            if _median(cpeak[m]) < bright:
                out[m] = False
    return out


def extract_stripe(
    laser: np.ndarray,
    background: np.ndarray | None,
    *,
    columns: bool = True,
    mask: np.ndarray | None = None,
    **kwargs,
) -> StripePoints:
    """The stripe's sub-pixel centres in every direction: :func:`extract_laser_line` per row, and again
    per column (on the transposed frames) where the stripe runs shallower than 45 degrees.

    A line laser's stripe crosses each row once only where it is steep in the image. Where it is shallow —
    the top cap of an object seen from a little above, the table, a ledge — a row's profile is the stripe
    smeared along itself (its width grows as 1 / sin of its angle) and the row pass loses it, or keeps a
    few wide, biased rows. There the centre is fitted along each column instead, across the stripe again.
    Points of the row pass whose piece runs at a slope over :data:`SHALLOW_SLOPE` px/row are replaced by the
    column pass's points where it runs under 1 row/px (and column points within 1.5 px of a kept row point
    are dropped as the same light). ``columns=False``: the row pass alone. laser, background, mask and the
    keyword arguments: as in :func:`extract_laser_line`. Returns a :class:`StripePoints`.
    """
    row = extract_laser_line(laser, background, mask=mask, **kwargs)
    seg_r = row.segment if row.segment is not None else np.zeros(len(row), np.int64)
    slope_r = _piece_slopes(row.cols, row.rows.astype(np.float64), seg_r)
    keep_r = slope_r <= SHALLOW_SLOPE if columns else np.ones(len(row), bool)
    parts = [(row.cols[keep_r], row.rows[keep_r].astype(np.float64), np.zeros(int(keep_r.sum()), bool),
              row.centre_sigma[keep_r], row.peak[keep_r], row.width[keep_r], row.confidence[keep_r],
              row.saturated[keep_r], row.dimmed[keep_r], seg_r[keep_r])]
    if columns:
        # along the stripe (the rows of a shallow stripe) a 5 px box lifts a dim stripe's signal to noise
        # by 2.2x without moving its centre across (the box is symmetric about the centre column)
        k = (COLUMN_SMOOTH_PX, 1)
        lc, bc, kw_c = _check_frame("laser", laser), background, {}
        if background is not None and lc.ndim == 3 and lc.shape[2] > 1:
            # a colour pair: only the laser's signal goes on (a third of the pixels to smooth and turn)
            pair = prepare_pair(lc, background, kwargs.get("colour"), kwargs.get("channel"))
            lc, bc = laser_channel_pair(pair.laser, pair.background, pair.channel)
            kw_c = {"colour": None, "channel": None}
        lt = cv2.transpose(cv2.blur(np.ascontiguousarray(lc), k))
        bt = None if bc is None else cv2.transpose(cv2.blur(np.ascontiguousarray(bc), k))
        # the column pass looks where the row pass found no steep stripe (a steep stripe crossing a column is
        # a plateau along it: many candidates, no centre), which also keeps its cost to the shallow parts
        h, w = laser.shape[:2]
        free = np.ones((h, w), bool) if mask is None else _check_mask(mask, (h, w)).copy()
        if keep_r.any():
            reach = int(np.ceil(3.0 + 2.0 * _median(row.width[keep_r])))
            rr = np.repeat(row.rows[keep_r], 2 * reach + 1)
            cc = (np.rint(row.cols[keep_r]).astype(np.intp)[:, None] + np.arange(-reach, reach + 1)).ravel()
            inside = (cc >= 0) & (cc < w)
            free[rr[inside], cc[inside]] = False
        mt = np.ascontiguousarray(free.T)
        # the box makes runs of its own width out of single specks of noise: the run a piece needs grows by it
        kw = {**kwargs, **kw_c}
        kw["min_run"] = int(kwargs.get("min_run", 5)) + COLUMN_SMOOTH_PX - 1
        col = extract_laser_line(lt, bt, mask=mt, **kw)
        if len(col):
            seg_c = col.segment if col.segment is not None else np.zeros(len(col), np.int64)
            slope_c = _piece_slopes(col.cols, col.rows.astype(np.float64), seg_c)
            keep_c = slope_c < SHALLOW_SLOPE
            # a piece of the column pass counts where it is shallow as a whole (a steep stripe crossing a
            # column is a long plateau along it, whose fits are no centres), and its points only where
            # their profile is as narrow as a stripe's
            shallow = np.bincount(seg_c, weights=keep_c, minlength=int(seg_c.max()) + 1) \
                >= 0.5 * np.bincount(seg_c, minlength=int(seg_c.max()) + 1)
            keep_c &= shallow[seg_c]
            if keep_c.any():
                keep_c &= col.width <= 2.5 * _median(col.width[keep_c])
                # a profile narrower than half the stripe's (the row pass's median width: the optics' and
                # the sheet's) is a speck of noise the box smoothed, not the sheet; and the fitted peak
                # must reach the detection threshold itself (a dim stripe's noise-lifted pixels pass it)
                if len(row):
                    keep_c &= col.width >= 0.5 * _median(row.width)
                # without a laser-off frame and without other channels to tell the laser's light from the
                # scene's, a dim shallow stripe cannot be told from the shading it lies on (a cap's rim under
                # the room's light): only a stripe well above the noise is kept there
                grey_alone = background is None and (laser.ndim == 2 or laser.shape[2] == 1)
                keep_c &= col.peak >= col.threshold * (GREY_ALONE_PEAK if grey_alone else 1.0)
            if keep_c.any() and keep_r.any():
                from scipy.spatial import cKDTree

                # the same light seen by both passes (where the stripe turns through 45 degrees, and the
                # corner where a steep stripe meets a shallow one) is the row pass's
                reach = 3.0 + 2.0 * _median(row.width[keep_r])
                near = cKDTree(np.column_stack([row.cols[keep_r], row.rows[keep_r]])).query(
                    np.column_stack([col.rows[keep_c], col.cols[keep_c]]), distance_upper_bound=reach)[0]
                keep_c[np.flatnonzero(keep_c)[np.isfinite(near)]] = False
            if keep_c.any():
                # what the gates leave of a piece is a piece only when it is still a run: a few columns
                # left over where a stripe crosses a print's edge are no surface
                left = np.bincount(seg_c[keep_c], minlength=int(seg_c.max()) + 1)
                keep_c &= left[seg_c] >= kw["min_run"]
            if keep_c.any() and keep_r.any():
                keep_c &= _anchored(row.cols[keep_r], row.rows[keep_r].astype(np.float64), row.peak[keep_r],
                                    col.rows, col.cols, col.peak, seg_c, keep_c, 4.0 * reach)
            if keep_c.any():
                first = int(seg_r.max()) + 1 if seg_r.size else 0
                parts.append((col.rows[keep_c].astype(np.float64), col.cols[keep_c], np.ones(int(keep_c.sum()), bool),
                              col.centre_sigma[keep_c], col.peak[keep_c], col.width[keep_c], col.confidence[keep_c],
                              col.saturated[keep_c], col.dimmed[keep_c], seg_c[keep_c] + first))
    u, v, along, csig, peak, width, conf, sat, dim, seg = (np.concatenate(a) for a in zip(*parts))
    if seg.size:  # pieces renumbered 0, 1, ... in order
        _, seg = np.unique(seg, return_inverse=True)
    return StripePoints(u, v, along, csig, peak, width, conf, sat, dim.astype(bool), seg.astype(np.int64),
                        row.noise_sigma, row.threshold, row.background)


def _single_peak(
    laser: np.ndarray, background: np.ndarray, channel: int | None, mask: np.ndarray | None,
    min_peak: float | None, noise_k: float, min_run: int, max_jump: float | None,
    half_window: int, iterations: int, dim: tuple[float, float, bool] = (0.0, 0.0, False),
    noise_sigma: float | None = None, refine: object = None,
) -> LaserLine:
    """The strongest candidate of each row, no continuity vote; runs shorter than min_run dropped."""
    ranked = _ranked_candidates(
        laser, background, channel, 1, mask, min_peak, noise_k, 4, half_window, iterations, noise_sigma, refine
    )
    if ranked.rows.size == 0:
        return _empty(ranked.noise_sigma, ranked.threshold)
    jump = max_jump if max_jump is not None else 3.0 + 2.0 * _median(ranked.width)
    flux = _row_flux(laser, background, channel, ranked.rows, ranked.cols) if dim[0] > 0 else None
    return _finish(
        ranked.rows, ranked.cols, ranked.peak, ranked.width, ranked.confidence, ranked.saturated,
        ranked.centre_sigma, ranked.noise_sigma, ranked.threshold, min_run, jump, dim, flux,
    )


FLUX_HALF_PX = 2


def _row_flux(laser: np.ndarray, background: np.ndarray, channel: int | None, rows: np.ndarray,
              cols: np.ndarray, half: int = FLUX_HALF_PX) -> np.ndarray:
    """(N,) the stripe's light in each row: the sum of laser - background over the ``half`` pixels on
    either side of its centre (DN px). Unlike the fitted peak of a stripe narrower than a pixel, which swings
    by 1.6x with where the centre falls in the pixel, it is what a shadow takes away."""
    lc, bc = laser_channel_pair(laser, background, channel)
    h, w = lc.shape
    off = np.arange(-int(half), int(half) + 1)
    c = np.clip(np.rint(np.nan_to_num(cols)).astype(np.intp)[:, None] + off[None, :], 0, w - 1)
    r = np.asarray(rows, dtype=np.intp)[:, None]
    return (lc[r, c].astype(np.float64) - bc[r, c]).sum(axis=1)


END_ROWS = 6
""":func:`stripe_ends` takes the surface's light (and the stripe's line) from this many rows inward of a run's end."""

END_SHARP = 0.75
"""... and estimates an end only where the row inside the last more-than-half-lit row holds at least this share of
the surface's light: the light falls from the surface's to below half within two rows (an edge of the lit
surface seen through the optics' blur; a blur of 1 row sigma still passes) rather than fading over many rows (a
surface turning away from the camera or the laser, where a point extrapolated along the image would leave it)."""

END_HALF_ROWS = 1
"""Rows past a run's last undimmed row that may still hold half the surface's light or more (a dimmed row that
is on the surface for the most part: at an edge blurred by up to 0.7 row, only the row within a quarter row of
it lies between half and the dimming rule's 0.65); more is light that fades, or goes on: no end there."""

END_CENTRE_WIDTHS = 1.0
"""The light of the row where it falls below half must be the stripe's own: its centroid within this many stripe
widths (sigma, px; at least 1 px) of the stripe's line. Light of another surface's stripe there (a depth step the
stripe jumps at, an occluding surface's own stripe) makes no end estimate."""


END_CENTRE_LIGHT = 0.1
"""... where that row holds at least this share of the surface's light (below it, noise has no centre, and the
light it adds moves the end by no more than a tenth of a row)."""


@dataclass(frozen=True)
class StripeEnds:
    """Sub-row ends of the row pass's runs of stripe (:func:`stripe_ends`). All arrays (M,).

    u, v:      float64, px, pixel-centre convention: the end on the stripe's line, ``v`` the (fractional) row where
               the stripe's light falls to half the surface's (the edge of the lit surface in the image).
    anchor_v:  int64, the run's outermost undimmed row at that end (the point the end continues).
    segment:   int64, the piece of stripe (as :attr:`StripePoints.segment`).
    outward:   int64, +1: the end lies past the run's last (highest) row, -1: before its first.
    light:     float64, the surface's light near the end (DN px, :func:`_row_flux` over ``half`` px each side).
    centre_sigma: float64, px, the anchor row's column sigma (the end's column is the line through the run's
               last rows, about as uncertain).
    """

    u: np.ndarray
    v: np.ndarray
    anchor_v: np.ndarray
    segment: np.ndarray
    outward: np.ndarray
    light: np.ndarray
    centre_sigma: np.ndarray

    def __len__(self) -> int:
        return int(self.u.size)

    @property
    def pixels(self) -> np.ndarray:
        """(M,2) float64 ``(u, v)``."""
        return np.column_stack([self.u, self.v])


def stripe_ends(laser: np.ndarray, background: np.ndarray | None, stripe: StripePoints, *,
                colour: str | None = None, channel: int | None = None, half_window: int = 12) -> StripeEnds:
    """Where the stripe's runs of rows end, to a fraction of a row: the row where its light falls to half
    the surface's.

    A run of the row pass ends where the sheet runs off its surface (an object's base, a cap's rim) or the
    surface leaves the camera's view. Its last lit row's centre lies anywhere within the last row spacing
    before the edge (on average half a row inside it), so a mesh closed at the last rows is short by as
    much. The image says more: the stripe's light in each row (:func:`_row_flux`, at the line fitted through
    the run's last :data:`END_ROWS` undimmed rows, over 2.5 stripe sigmas each side and at least
    FLUX_HALF_PX) is the surface's, ``A`` (their median), times the share of the row the lit surface covers,
    blurred. For any blur symmetric about the edge the share is one half at the edge, so the edge is where
    the light crosses ``A/2``, linearly between the last row at or above it (``r_a``, its light taken at most
    ``A``) and the first below (``r_b``)::

        v_end = r_a + outward * (min(f_a, A) - A/2) / (min(f_a, A) - f_b)

    (exact for a sharp edge and pixels that integrate the light; for a Gaussian blur of sigma 0.7 row it is
    within 0.03 row of the edge). An end is estimated only where the light does fall: no more than
    :data:`END_HALF_ROWS` row past the last undimmed row holds half of it or more, the row inside ``r_a``
    holds at least :data:`END_SHARP` of it, the row past ``r_b`` stays below half, and the light in ``r_b``
    is centred on the stripe's line (:data:`END_CENTRE_WIDTHS`). A run whose light fades (a surface seen or
    lit at a grazing angle) or whose end row holds another surface's stripe gets none, and so does one where
    the stripe goes on within a jump of its line in the two rows past the fall (light over ``half`` plus
    3 + 2 stripe sigmas each side above half the surface's: a stripe that bends or steps aside at a fold).

    The image cannot tell an edge of the object from the edge of a laser shadow or the contour where the
    surface leaves the camera's view: there the last rows' light comes from one flank of the sheet, and the
    rows and the end lie off the surface by up to the sheet's thickness. `reconstruct` uses the ends only at
    the rims its first mesh takes for the object's edges (:func:`reconstruct.range_mesh.edge_rim_points`).

    laser, background, colour, channel, half_window: as in :func:`extract_laser_line`; stripe: what
    :func:`extract_stripe` found in those frames. Only pieces measured per row, of at least END_ROWS undimmed
    rows, are looked at. Returns a :class:`StripeEnds` (image coordinates, px, pixel-centre convention).
    """
    pair = prepare_pair(laser, background, colour, channel, half_window)
    lc, bc = laser_channel_pair(pair.laser, pair.background, pair.channel)
    h, w = lc.shape
    out: list[tuple[float, ...]] = []
    rowp = ~stripe.along_column
    for seg in np.unique(stripe.segment[rowp]):
        idx = np.flatnonzero(rowp & (stripe.segment == seg))
        v_all = np.rint(stripe.v[idx]).astype(np.int64)
        # runs of consecutive rows (a gap is no part of the surface)
        cut = np.flatnonzero(np.diff(v_all) != 1) + 1
        for run in np.split(np.arange(idx.size), cut):
            lit = run[~stripe.dimmed[idx[run]]]
            if lit.size < END_ROWS:
                continue
            for outward in (1, -1):
                inner = lit[-END_ROWS:] if outward == 1 else lit[:END_ROWS]
                j = int(inner[-1] if outward == 1 else inner[0])
                ii = idx[inner]
                a, b = np.polyfit(stripe.v[ii], stripe.u[ii], 1)
                width = float(np.median(stripe.width[ii]))
                half = max(FLUX_HALF_PX, int(np.ceil(2.5 * width)))
                r_j = int(v_all[j])
                rows = r_j + outward * np.arange(-END_ROWS, END_HALF_ROWS + 4)
                if rows.min() < 0 or rows.max() >= h:
                    continue
                line = a * rows + b
                if line.min() < half or line.max() > w - 1 - half:
                    continue
                f = _row_flux(lc, bc, None, rows, line, half)
                at = {int(r): k for k, r in enumerate(rows)}
                surface = [f[at[int(r)]] for r in v_all[inner] if int(r) != r_j and int(r) in at]
                if len(surface) < 3:
                    continue
                A = _median(np.array(surface))
                if not A > 0:
                    continue
                k = at[r_j]
                while f[k] < 0.5 * A and k > at[r_j] - END_HALF_ROWS:  # the last undimmed row is less than half lit
                    k -= 1
                steps = 0
                while f[k + 1] >= 0.5 * A and steps < END_HALF_ROWS:
                    k += 1
                    steps += 1
                if f[k + 1] >= 0.5 * A or f[k + 2] >= 0.5 * A or f[k - 1] < END_SHARP * A:
                    continue
                # past the fall no stripe goes on within a jump of the line (a stripe that bends or steps aside
                # at a fold or a small depth step leaves the line's window too, but it is no end)
                wide = half + int(np.ceil(3.0 + 2.0 * width))
                if line.min() < wide or line.max() > w - 1 - wide:
                    continue
                if (_row_flux(lc, bc, None, rows[k + 2:k + 4], line[k + 2:k + 4], wide) >= 0.5 * A).any():
                    continue
                # the light where it falls is the stripe's own (centroid near the line), not another stripe's
                # (judged where there is light to judge: END_CENTRE_LIGHT of the surface's or more)
                r_b = int(rows[k + 1])
                c0 = int(np.rint(line[k + 1]))
                prof = lc[r_b, c0 - half:c0 + half + 1].astype(np.float64) - bc[r_b, c0 - half:c0 + half + 1]
                prof = np.maximum(prof, 0.0)
                if f[k + 1] >= END_CENTRE_LIGHT * A and prof.sum() > 0:
                    centroid = float((prof * np.arange(c0 - half, c0 + half + 1)).sum() / prof.sum())
                    if abs(centroid - line[k + 1]) > max(1.0, END_CENTRE_WIDTHS * width):
                        continue
                fa, fb = min(float(f[k]), A), float(f[k + 1])
                v_end = float(rows[k]) + outward * (fa - 0.5 * A) / (fa - fb)
                out.append((a * v_end + b, v_end, float(r_j), float(stripe.segment[idx[j]]), float(outward), A,
                            float(stripe.centre_sigma[idx[j]])))
    arr = np.array(out, dtype=np.float64).reshape(-1, 7)
    return StripeEnds(arr[:, 0], arr[:, 1], arr[:, 2].astype(np.int64), arr[:, 3].astype(np.int64),
                      arr[:, 4].astype(np.int64), arr[:, 5], arr[:, 6])


def _track_reference(cols: np.ndarray, detected: np.ndarray, half: int) -> np.ndarray:
    """(H,) expected stripe column: running median over +-half rows of the interpolated track."""
    h = cols.size
    if detected.all():
        filled = cols
    else:
        rows = np.arange(h)
        filled = np.interp(rows, rows[detected], cols[detected])
    if half < 1 or h < 3:
        return filled
    return median_filter(filled, size=2 * half + 1, mode="nearest")


def _finish(
    rows: np.ndarray, cols: np.ndarray, peak: np.ndarray, width: np.ndarray, conf: np.ndarray,
    saturated: np.ndarray, centre_sigma: np.ndarray, sigma: float, thr: float, min_run: int,
    jump: float, dim: tuple[float, float, bool] = (0.0, 0.0, False), flux: np.ndarray | None = None,
) -> LaserLine:
    """Drop runs of consecutive rows shorter than min_run (speckle), the dim end rows of each run
    (see :func:`_dim_run_ends`) and the rows much dimmer than their run nearby (see
    :func:`_dimmed_rows`, when dim = (dim_ratio, dim_extend, flag_dimmed) has dim_ratio > 0; kept and
    marked instead with flag_dimmed), then pack the result. min_run 1 keeps everything."""
    dimmed = None
    piece = None
    if min_run > 1 and rows.size:
        # a run goes on over up to RUN_GAP rows without a candidate (a dim stripe flickering about the
        # threshold) where it continues within the jump per row
        gap = rows[1:] - rows[:-1]
        linked = (gap >= 1) & (gap <= 1 + RUN_GAP)
        linked &= np.abs(cols[1:] - cols[:-1]) <= jump * gap
        run_id = np.zeros(rows.size, np.intp)
        np.cumsum(~linked, out=run_id[1:])
        keep = np.bincount(run_id)[run_id] >= min_run
        # the dimming rules judge a row against its own piece of surface: a run is cut where the
        # stripe turns (the side of a cone into its top cap, an object into the table), since a
        # surface lit at a grazing angle is dim by nature, not in a shadow's penumbra
        piece = _split_at_kinks(run_id, rows, cols)
        keep &= ~_dim_run_ends(run_id, peak)  # the ends of the stripe, not of a piece: a kink is no edge
        if dim[0] > 0:
            # a shadow takes light away: judged by each row's light (:func:`_row_flux`), not its fitted peak
            light = peak if flux is None else np.maximum(flux, 0.0)
            ref = _median(light) / max(_median(peak), 1e-9)  # the light of a peak at the threshold
            dimmed = _dimmed_rows(piece, light, dim[0], dim[1], DIM_MIN_REFERENCE * thr * ref)
            if not dim[2]:
                keep &= ~dimmed
                dimmed = None
        if not keep.all():
            rows, cols, peak, width, conf, saturated, centre_sigma, piece = (
                a[keep] for a in (rows, cols, peak, width, conf, saturated, centre_sigma, piece)
            )
            if dimmed is not None:
                dimmed = dimmed[keep]
    cols, peak, width, centre_sigma = (
        np.asarray(a, dtype=np.float64) for a in (cols, peak, width, centre_sigma)
    )
    if piece is None:
        piece = np.zeros(rows.size, np.intp)
    elif piece.size:
        piece = np.concatenate([[0], np.cumsum(piece[1:] != piece[:-1])])  # 0, 1, ... after the drops
    return LaserLine(
        np.asarray(rows, dtype=np.int64), cols, peak, width,
        _clamp(np.array(conf, dtype=np.float64), 0.0, 1.0), np.asarray(saturated, dtype=bool),
        float(sigma), float(thr), centre_sigma,
        np.zeros(rows.size, bool) if dimmed is None else dimmed,
        segment=np.asarray(piece, dtype=np.int64),
    )


RUN_GAP = 2
"""Rows without a candidate that a run of the stripe may skip (see :func:`_finish`)."""

KINK_SLOPE = 1.2
"""A run of the stripe is cut where its slope (px of column per row, over 3 rows on each side) changes by
more than this: where the sheet passes from one surface to another (a cone's side onto its top cap: 0.1 to
2 px/row; an object onto the table). Noise moves a 3-row slope by ~0.1 px/row on a 0.2 px stripe. At 0.6 the
bunny's curved stripe was cut into pieces too short for the dimming rule to see a shadow's penumbra by (its
points 0.048 -> 0.062 mm RMS); at 1.2 it is as before and the cone's cap keeps its coverage."""

KINK_ROWS = 3


def _split_at_kinks(run_id: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """(N,) piece ids: ``run_id``'s runs (consecutive rows, non-decreasing ids) cut where the stripe's
    slope changes by more than :data:`KINK_SLOPE` (the strongest change within +-KINK_ROWS rows; the
    corner row stays with the piece before it)."""
    n = run_id.size
    k = KINK_ROWS
    if n < 2 * k + 1:
        return run_id.copy()
    c = cols.astype(np.float64)
    r = rows.astype(np.float64)
    i = np.arange(k, n - k)
    same = (run_id[i - k] == run_id[i]) & (run_id[i + k] == run_id[i])
    before = (c[i] - c[i - k]) / np.maximum(r[i] - r[i - k], 1.0)
    after = (c[i + k] - c[i]) / np.maximum(r[i + k] - r[i], 1.0)
    change = np.where(same, np.abs(after - before), 0.0)
    full = np.zeros(n)
    full[i] = change
    strongest = maximum_filter1d(full, 2 * k + 1, mode="constant")
    cut = (full > KINK_SLOPE) & (full >= strongest)
    # one cut per corner: the first of equal maxima
    cut[1:] &= ~cut[:-1]
    start = np.zeros(n, bool)
    start[1:] = (run_id[1:] != run_id[:-1]) | cut[:-1]
    return np.cumsum(start)


EDGE_PEAK_RATIO = 0.3
"""A run's first or last row is dropped when its peak is below this fraction of the median peak of the
next rows inward (up to 5)."""


def _dim_run_ends(run_id: np.ndarray, peak: np.ndarray) -> np.ndarray:
    """(N,) bool: the first / last row of a run (of >= 4 rows) that is much dimmer than the rows inward.

    Where a stripe ends at an object's edge (the top rim of a cone, an occluding contour across the
    stripe) the last row is lit over part of the pixel only (or only by the blur of the optics): its
    peak is a fraction of its neighbours' and the light comes from the side of the pixel toward the
    run, so the pixel row overstates the point's extent by up to half a pixel (on the full-preset cone
    ~0.2-0.4 mm above the true rim). Such a row gives ~20 % of the neighbours' peak; a row of a whole
    stripe, even on a textured surface, rarely falls below 30 %.
    """
    out = np.zeros(run_id.size, bool)
    if run_id.size < 4:
        return out
    starts = np.concatenate([[0], np.nonzero(np.diff(run_id))[0] + 1])
    ends = np.concatenate([starts[1:], [run_id.size]])
    for a, b in zip(starts.tolist(), ends.tolist()):
        if b - a < 4:
            continue
        m = min(5, b - a - 1)
        if peak[a] < EDGE_PEAK_RATIO * _median(peak[a + 1 : a + 1 + m]):
            out[a] = True
        if peak[b - 1] < EDGE_PEAK_RATIO * _median(peak[b - 1 - m : b - 1]):
            out[b - 1] = True
    return out


DIM_ROWS = 10
"""The reference of :func:`_dimmed_rows` is the brightest row of the same run within this many rows."""


DIM_MIN_REFERENCE = 4.0
"""The dimming rule needs the brightest row nearby at this many detection thresholds or more: a stripe that is
dim all along (a surface lit at a grazing angle, a dark one) varies from row to row by its noise and speckle,
not by a shadow's edge."""


def _dimmed_rows(run_id: np.ndarray, peak: np.ndarray, ratio: float, extend: float | None = None,
                 min_reference: float = 0.0) -> np.ndarray:
    """(N,) bool: rows whose peak is below ``ratio`` times the brightest peak of their run within
    +-DIM_ROWS rows, and (extend > ratio) the unbroken stretches of rows below ``extend`` times it
    that hold such a row (hysteresis, as in Canny's edge thresholds).

    The stripe dims along a run where the sheet reaches the surface only in part: in the penumbra of
    a laser shadow (an ear between the laser and the head lets only one flank of the 0.4 mm thick
    sheet through) or toward the laser's terminator (the irradiance falls to 0 across the sheet's
    footprint). There the profile across the row is the sheet's Gaussian cut or weighted on one
    side, still Gaussian-looking after the optics' blur (its fit residual is not larger), but centred
    up to a sheet sigma off the plane: on the simulated bunny such rows are ~6 % of the points and
    half of those > 0.2 mm off the surface. On a textured object a dark patch within DIM_ROWS rows
    of a bright one (albedo ratio < ``ratio``) loses its rows too.
    The penumbra fades over a few rows, so a hard ratio leaves its shoulder: on the simulated bunny the
    rows that extending to 0.65 adds (5 % of the points) are 0.117 mm RMS (median 0.038) off the
    surface against 0.048 (0.023) for the rest; a dim patch with no row below ``ratio`` (texture, the
    cone's slanted top cap) is kept, where a global ratio of 0.65 would drop it (docs/reconstruct.md).
    run_id: (N,) run index of each row, non-decreasing; peak: (N,) fitted amplitude, DN; min_reference:
    no row is dimmed whose reference is below this (DN; :data:`DIM_MIN_REFERENCE` thresholds).
    """
    n = run_id.size
    if n == 0:
        return np.zeros(0, bool)
    # Runs laid out with DIM_ROWS empty slots between them, so that one running maximum serves all.
    at = np.arange(n) + run_id * DIM_ROWS
    spread = np.zeros(int(at[-1]) + 1)
    spread[at] = peak
    ref = maximum_filter1d(spread, 2 * DIM_ROWS + 1, mode="constant")[at]
    dim = (peak < ratio * ref) & (ref >= min_reference)
    if extend is None or extend <= ratio or not dim.any():
        return dim
    low = peak < extend * ref  # holds every dim row
    start = low.copy()  # the first row of each stretch of low rows within a run
    start[1:] &= ~(low[:-1] & (run_id[1:] == run_id[:-1]))
    stretch = np.maximum(np.cumsum(start) - 1, 0)
    has_dim = np.zeros(int(stretch[-1]) + 1, bool)
    has_dim[stretch[dim]] = True
    return low & has_dim[stretch]


def _median(x: np.ndarray) -> float:
    """np.median of a non-empty 1-D array, without its per-call overhead (~10x faster on a few values)."""
    n = x.size
    lo, hi = (n - 1) // 2, n // 2
    part = np.partition(x, (lo, hi)) if n > 1 else x
    return 0.5 * (float(part[lo]) + float(part[hi]))


def _empty(sigma: float, thr: float) -> LaserLine:
    z = np.zeros(0)
    return LaserLine(
        np.zeros(0, np.int64), z, z, z, z, np.zeros(0, bool), float(sigma), float(thr), z, np.zeros(0, bool),
        segment=np.zeros(0, np.int64),
    )


# ----------------------------------------------------------------------------------------------
# synthetic frames (tests, benchmarks, the simulator's sanity checks)


def synthetic_stripe_pair(
    centre_cols: np.ndarray,
    width: int,
    *,
    sigma: float | np.ndarray = 2.0,
    peak: float | np.ndarray = 150.0,
    background_level: float = 30.0,
    texture: float = 8.0,
    read_noise: float = 1.0,
    shot_gain: float = 0.05,
    colour: bool = True,
    rng: np.random.Generator | None = None,
    stripe_channel: int = 2,
    leak: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """A laser-on / laser-off frame pair with a Gaussian stripe at known sub-pixel columns.

    centre_cols: (H,) true stripe centre of each row, px, pixel-centre convention; NaN = no stripe.
    width: image width W, px.
    sigma, peak: stripe Gaussian sigma (px) and amplitude (DN), scalars or (H,) per row. Each pixel
        integrates the Gaussian over its area (the value at a pixel centred on the stripe is a
        little below ``peak`` for small sigma).
    background_level, texture: mean (DN) and amplitude (DN) of a smooth random scene texture,
        identical in both frames.
    read_noise: Gaussian read noise sigma, DN, independent in each frame.
    shot_gain: photon noise, variance = shot_gain * signal (DN per electron), in each frame.
    colour: BGR frames with the stripe in ``stripe_channel`` (2: red; 1 green, 0 blue) and the texture
        in all channels, the other channels getting ``leak`` times the stripe (a laser's light seen through
        the camera's other colour filters); else grey.
    Both frames are rounded and clipped to 0..255 (8-bit quantisation and saturation).
    Returns (laser, background), uint8 (H,W,3) or (H,W).
    """
    rng = np.random.default_rng() if rng is None else rng
    centre_cols = np.asarray(centre_cols, dtype=np.float64)
    h = centre_cols.size
    sig = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (h,))[:, None]
    amp = np.broadcast_to(np.asarray(peak, dtype=np.float64), (h,))[:, None]
    c = np.arange(width, dtype=np.float64)[None, :]
    x0 = np.nan_to_num(centre_cols, nan=-1e9)[:, None]
    from scipy.special import erf

    s2 = sig * np.sqrt(2.0)
    stripe = amp * sig * np.sqrt(np.pi / 2.0) * (erf((c + 0.5 - x0) / s2) - erf((c - 0.5 - x0) / s2))
    nch = 3 if colour else 1
    small = rng.standard_normal((max(2, h // 16), max(2, width // 16), nch))
    tex = cv2.resize(small.astype(np.float32), (width, h), interpolation=cv2.INTER_CUBIC)
    tex = tex.reshape(h, width, nch).astype(np.float64)
    scene = np.clip(background_level + texture * tex, 0.0, None)
    lit = scene.copy()
    if colour:
        for ch in range(3):
            lit[:, :, ch] += stripe * (1.0 if ch == stripe_channel else leak)
    else:
        lit[:, :, 0] += stripe

    def expose(signal: np.ndarray) -> np.ndarray:
        noisy = signal + rng.standard_normal(signal.shape) * np.sqrt(read_noise**2 + shot_gain * signal)
        return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)

    laser, background = expose(lit), expose(scene)
    if not colour:
        return laser[:, :, 0], background[:, :, 0]
    return laser, background
