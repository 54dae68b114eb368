"""Laser-line extraction: sub-pixel stripe centres from a laser-on / laser-off frame pair.

The stripe of a line laser is roughly vertical in the image, so it crosses each image row
once. For every row this module finds where, to a fraction of a pixel:

1. background subtraction in the laser's colour channel (saturating, uint8) over the whole image;
2. the integer peak of each row (``argmax``), or the top-K local maxima of each row;
3. a sub-pixel fit at those peaks only: a weighted log-parabola (Guo's Gaussian fit) as a start,
   refined by Gauss-Newton least squares of a Gaussian ``A exp(-(c - mu)^2 / (2 sigma^2))`` on the
   signed (not clipped) difference. There is no threshold-to-zero inside the fit, so the centre is
   unbiased for Gaussian-like stripes; samples clipped at 255 in the laser frame and samples outside
   the image are left out of the fit, so saturated stripes give the centre of the plateau and stripes
   cut by the image border keep their true centre;
4. detection: a row has a stripe when its peak exceeds ``noise_k`` times a robust estimate of the
   noise of the difference image (or a user minimum);
5. continuity: a candidate is kept when it follows the stripe of the neighbouring rows; short
   isolated runs of rows (speckle) are dropped, and a reflection that outshines the stripe in a few
   rows loses to the candidate that continues the stripe.

Conventions: positions are columns in pixels, pixel-centre convention (column index ``c`` is the
centre of pixel ``c``, so the left edge of the image is at -0.5); rows are integer row indices of
the image as given; intensities are digital numbers (DN) of the chosen 8-bit channel, background
subtracted. Everything works on numpy arrays and has no hidden state.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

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
    """

    rows: np.ndarray
    cols: np.ndarray
    peak: np.ndarray
    width: np.ndarray
    confidence: np.ndarray
    saturated: np.ndarray
    noise_sigma: float
    threshold: float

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
    """

    cols: np.ndarray
    peak: np.ndarray
    width: np.ndarray
    confidence: np.ndarray
    saturated: np.ndarray
    valid: np.ndarray
    noise_sigma: float
    threshold: float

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


_BAND_BYTES = 1 << 20
"""Colour frames are differenced in bands of about this many bytes, each band's peaks found while it
is in cache (a whole-frame BGR difference is ~3.7 MB at 1280x960)."""


def _row_peaks(
    laser: np.ndarray, background: np.ndarray, channel: int | None, mask: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """(H,) column of the first maximum of each row of the difference and its value (uint8 DN).

    The same as ``_difference(...).argmax(axis=1)`` (with the mask applied), but a colour frame is
    processed band by band so the 3-channel difference never leaves the cache.
    """
    if not (laser.ndim == 3 and laser.shape[2] > 1) or not (
        laser.flags.c_contiguous and background.flags.c_contiguous
    ):
        diff = _difference(laser, background, channel)
        if mask is not None:
            diff = np.where(mask, diff, np.uint8(0))
        c0 = diff.argmax(axis=1)
        return c0, diff[np.arange(diff.shape[0]), c0]
    h, w, n = laser.shape
    c = 2 if channel is None else int(channel)
    band = max(1, min(h, _BAND_BYTES // max(1, w * n)))
    c0 = np.empty(h, np.intp)
    top = np.empty(h, np.uint8)
    tmp = np.empty((band, w, n), np.uint8)
    ch = np.empty((band, w), np.uint8)
    for y0 in range(0, h, band):
        y1 = min(h, y0 + band)
        t, d = tmp[: y1 - y0], ch[: y1 - y0]
        cv2.subtract(laser[y0:y1], background[y0:y1], dst=t)
        cv2.extractChannel(t, c, dst=d)
        if mask is not None:
            d = np.where(mask[y0:y1], d, np.uint8(0))
        am = d.argmax(axis=1)
        c0[y0:y1] = am
        top[y0:y1] = d[np.arange(y1 - y0), am]
    return c0, top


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
    hist = np.bincount(neg.reshape(-1), minlength=256).astype(np.float64)
    if hist.sum() == 0:
        return _MIN_NOISE_SIGMA
    v2 = np.arange(256, dtype=np.float64) ** 2
    sigma = float(np.sqrt(2.0 * (hist @ v2) / hist.sum()))
    if sigma > 0:
        clipped = np.minimum(v2, (5.0 * sigma) ** 2)
        sigma = float(np.sqrt(2.0 * (hist @ clipped) / hist.sum()))
    return max(sigma, _MIN_NOISE_SIGMA)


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
    iterations: at most this many Gauss-Newton iterations after the closed-form start (1 is nearly as
        good, 2 is safe); a row whose step moved its centre by less than 0.05 px stops there.
    Returns (col, peak, width, ok, saturated), each (N,): sub-pixel column (px, pixel-centre
    convention), Gaussian amplitude (DN), Gaussian sigma (px), whether the fit converged to a
    plausible stripe, and whether the laser frame is clipped at the centre.
    """
    fit = _fit(laser_channel, background_channel, np.asarray(rows), np.asarray(cols), half_window, iterations)
    return fit.cols, fit.peak, fit.width, fit.ok, fit.saturated


def _fit(
    lc: np.ndarray, bc: np.ndarray, rows: np.ndarray, c0: np.ndarray, half_window: int, iterations: int
) -> _Fit:
    h, w = lc.shape
    r = max(2, int(half_window))
    k = np.arange(-r, r + 1, dtype=np.int32)
    c0 = c0.astype(np.int32)
    rows = rows.astype(np.int32)
    idx = c0[:, None] + k[None, :]
    if rows.size and int(c0.min()) >= r and int(c0.max()) < w - r:
        inside = np.ones(idx.shape, bool)  # no window crosses the border (the usual case)
    else:
        inside = (idx >= 0) & (idx < w)
        np.clip(idx, 0, w - 1, out=idx)
    lflat, lrs, lcs, loff = _flat_view(lc)
    bflat, brs, bcs, boff = _flat_view(bc)
    lidx = (rows * lrs)[:, None] + idx * lcs
    ls = np.take(lflat, lidx + loff if loff else lidx)
    if (brs, bcs) == (lrs, lcs):  # the same layout: one index array serves both frames
        bs = np.take(bflat, lidx + boff if boff else lidx)
    else:
        bs = np.take(bflat, (rows * brs + boff)[:, None] + idx * bcs)
    y = ls.astype(np.float32)
    y -= bs
    sat = ls == SATURATED_DN
    sat &= inside
    usable = ~sat
    usable &= inside

    # Start, where the stripe is whole and unclipped: log-parabola through the 3 samples around the
    # peak (exact for a sampled Gaussian).
    ym, y0, yp = (np.maximum(y[:, r + j], 0.5) for j in (-1, 0, 1))
    lm, l0, lp = np.log(ym), np.log(y0), np.log(yp)
    curv = lm - 2.0 * l0 + lp
    simple = (curv < -1e-3) & usable[:, r - 1] & usable[:, r] & usable[:, r + 1]
    curv_s = np.where(simple, curv, -1.0)
    mu = np.where(simple, np.clip(0.5 * (lm - lp) / curv_s, -1.0, 1.0), 0.0).astype(np.float32)
    sig = np.sqrt(-1.0 / curv_s).astype(np.float32)
    amp = np.exp(l0 - 0.25 * (lm - lp) * mu).astype(np.float32)
    # Wide stripes: least-squares log-parabola over 5 samples, far less noisy than 3.
    ymm, ypp = np.maximum(y[:, r - 2], 0.5), np.maximum(y[:, r + 2], 0.5)
    wide = simple & usable[:, r - 2] & usable[:, r + 2] & (np.minimum(ymm, ypp) > 0.3 * y0)
    if wide.any():
        lmm, lpp = np.log(ymm), np.log(ypp)
        b5 = (2.0 * (lpp - lmm) + (lp - lm)) / 10.0
        c5 = (2.0 * (lmm + lpp) - (lm + lp) - 2.0 * l0) / 14.0
        a5 = (-3.0 * (lmm + lpp) + 12.0 * (lm + lp) + 17.0 * l0) / 35.0
        wide &= c5 < -1e-4
        c5 = np.where(wide, c5, -1.0)
        mu5 = np.clip(-b5 / (2.0 * c5), -1.5, 1.5)
        mu = np.where(wide, mu5, mu).astype(np.float32)
        sig = np.where(wide, np.sqrt(-0.5 / c5), sig).astype(np.float32)
        amp = np.where(wide, np.exp(a5 - b5 * b5 / (4.0 * c5)), amp).astype(np.float32)
    hard = np.nonzero(~simple)[0]
    if hard.size:
        # Clipped plateau, cut by the border, or flat top: Guo's weighted log-parabola over the
        # connected top of the peak (> 20 % of it), weights y^2, saturated samples left out.
        mu_h, sig_h, amp_h = _guo_start(y[hard], sat[hard], inside[hard], usable[hard], r)
        mu[hard], sig[hard], amp[hard] = mu_h, sig_h, amp_h
    np.clip(mu, -r + 1.0, r - 1.0, out=mu)
    np.clip(sig, 0.4, float(r), out=sig)
    np.clip(amp, 1.0, 8.0 * SATURATED_DN, out=amp)

    # Gauss-Newton least squares of A exp(-(u-mu)^2/(2 s^2)) on the signed difference over
    # +-3 sigma (+1 px): unbiased, and near the Cramer-Rao bound under white noise. The samples
    # beyond that never enter the fit, so the window is cut to the rows' reach.
    mu, sig, amp, rms, nfit = _gauss_newton_windows(y, usable, mu, sig, amp, r, iterations)

    col = c0.astype(np.float64) + mu
    # A stripe wider than the window (scattering skirts on plaster) is kept: its centre is sound.
    ok = np.isfinite(col) & (nfit >= 3)
    centre = np.clip(np.rint(col).astype(np.int32), 0, w - 1)
    saturated = np.take(lflat, rows * lrs + loff + centre * lcs) == SATURATED_DN
    return _Fit(col, amp.astype(np.float64), sig.astype(np.float64), rms.astype(np.float64), saturated, ok)


_CONVERGED_PX = 0.05
"""A row whose Gauss-Newton step moved the centre by less than this (px) skips further iterations."""


def _gauss_newton_windows(
    y: np.ndarray, usable: np.ndarray, mu: np.ndarray, sig: np.ndarray, amp: np.ndarray, r: int,
    iterations: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Newton on the window the rows need, at most +-r; returns mu, sig, amp, rms, nfit.

    A row's fit uses the samples within 3 sigma + 1 px of its centre, i.e. up to |mu| + 3 sigma + 1 px
    from the peak at the start values; the largest of that over the rows is the window of the whole
    frame (one pass, no per-row split; a sigma that grows during the fit loses only the far tail). A
    frame of narrow stripes, the usual case, is fitted on +-9 px instead of +-12 at sigma 2.
    """
    if mu.size == 0:
        return _gauss_newton(y, usable, mu, sig, amp, r, r, iterations)
    need = float(np.max(np.abs(mu) + 3.0 * sig)) + 1.0
    rw = min(max(int(np.ceil(need)), 3), r)
    cols = slice(r - rw, r + rw + 1)
    return _gauss_newton(y[:, cols], usable[:, cols], mu, sig, amp, rw, r, iterations)


def _gauss_newton(
    y: np.ndarray, usable: np.ndarray, mu: np.ndarray, sig: np.ndarray, amp: np.ndarray, rw: int,
    r: int, iterations: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Up to ``iterations`` Gauss-Newton steps on (N, 2rw+1) windows; converged rows stop early."""
    dot = _rowdot
    u = np.arange(-rw, rw + 1, dtype=np.float32)[None, :]
    usable_f = usable.astype(np.float32)
    ones = np.ones(2 * rw + 1, np.float32)
    n = mu.size
    rms = np.zeros(n, np.float32)
    nfit = np.zeros(n, np.float32)
    active = None  # None: all rows
    for _ in range(max(1, int(iterations))):
        if active is None:
            yv, uf, m0, s0, a0 = y, usable_f, mu, sig, amp
        else:
            yv, uf, m0, s0, a0 = y[active], usable_f[active], mu[active], sig[active], amp[active]
        d = u - m0[:, None]
        d2 = d * d
        inv_s2 = 1.0 / (s0 * s0)
        reach = 3.0 * s0 + 1.0
        fw = uf * (d2 <= (reach * reach)[:, None])
        g = np.exp(d2 * (-0.5 * inv_s2)[:, None])
        g *= fw
        m = g * a0[:, None]
        res = yv * fw
        res -= m
        jm = m * d
        jm *= inv_s2[:, None]
        js = jm * d
        js *= (1.0 / s0)[:, None]
        da, dm, ds, det3 = _solve3_sym(
            dot(g, g), dot(g, jm), dot(g, js), dot(jm, jm), dot(jm, js), dot(js, js),
            dot(g, res), dot(jm, res), dot(js, res),
        )
        step_ok = det3 > 0
        nf = fw @ ones
        rms_a = np.sqrt(dot(res, res) / np.maximum(nf, 1.0))
        step_m = np.where(step_ok, np.clip(dm, -1.0, 1.0), 0.0)
        m1 = np.clip(m0 + step_m, -r + 0.5, r - 0.5)
        s1 = np.clip(s0 + np.where(step_ok, np.clip(ds, -0.5 * s0, s0), 0.0), 0.4, float(r))
        a1 = np.clip(a0 + np.where(step_ok, da, 0.0), 1.0, 8.0 * SATURATED_DN)
        if active is None:
            mu, sig, amp = m1.astype(np.float32), s1.astype(np.float32), a1.astype(np.float32)
            rms, nfit = rms_a.astype(np.float32), nf
            moving = np.abs(step_m) >= _CONVERGED_PX
            active = np.nonzero(moving)[0]
        else:
            mu[active], sig[active], amp[active] = m1, s1, a1
            rms[active], nfit[active] = rms_a, nf
            active = active[np.abs(step_m) >= _CONVERGED_PX]
        if active.size == 0:
            break
    return mu, sig, amp, rms, nfit


def _rowdot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of two (N,K) arrays (einsum fuses the product and the sum)."""
    return np.einsum("nk,nk->n", a, b)


def _flat_view(channel: np.ndarray) -> tuple[np.ndarray, int, int, int]:
    """A 1-D base array and the row stride, column stride and offset of a channel view, in elements."""
    base = channel
    while isinstance(base.base, np.ndarray):
        base = base.base
    if (
        base.dtype == np.uint8 and base.flags.c_contiguous
        and channel.strides[0] >= 0 and channel.strides[1] >= 0
    ):
        offset = channel.__array_interface__["data"][0] - base.__array_interface__["data"][0]
        if 0 <= offset < base.size:
            return base.reshape(-1), channel.strides[0], channel.strides[1], int(offset)
    flat = np.ascontiguousarray(channel)
    return flat.reshape(-1), flat.shape[1], 1, 0


def _guo_start(
    y: np.ndarray, sat: np.ndarray, inside: np.ndarray, usable: np.ndarray, r: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Start values (mu, sigma, amplitude) from a weighted log-parabola; exact without noise."""
    k = np.arange(-r, r + 1, dtype=np.float64)[None, :]
    centre_y = y[:, r]
    top = ((y > 0.2 * centre_y[:, None]) | sat) & inside
    right = np.cumprod(top[:, r:], axis=1, dtype=np.uint8).astype(bool)
    left = np.cumprod(top[:, r::-1], axis=1, dtype=np.uint8).astype(bool)[:, ::-1]
    connected = np.concatenate([left[:, :-1], right], axis=1)
    region = connected & usable & (y > 0)
    yl = np.where(region, y, 1.0).astype(np.float64)
    wt = np.where(region, yl * yl, 0.0)
    lny = np.log(yl)
    powers = k[0][:, None] ** np.arange(5)[None, :]  # (K,5): 1, k, k^2, k^3, k^4
    s0, s1, s2, s3, s4 = (wt @ powers).T  # the weighted moments in one product
    t0, t1, t2 = ((wt * lny) @ powers[:, :3]).T
    a, b, c, det = _solve3_sym(s0, s1, s2, s2, s3, s4, t0, t1, t2)
    good = (det > 0) & (c < 0) & (np.count_nonzero(region, axis=1) >= 3)
    c_safe = np.where(good, c, -0.5)
    mu = np.where(good, -b / (2.0 * c_safe), 0.0)
    sig = np.sqrt(-0.5 / c_safe)
    amp = np.exp(np.clip(a - b * b / (4.0 * c_safe), -50, 50))
    # Degenerate log-parabola: centroid and extent of the connected top.
    n_top = np.maximum(np.count_nonzero(connected, axis=1), 1)
    centroid = (connected @ k[0]) / n_top
    mu = np.where(good, mu, centroid)
    sig = np.where(good, sig, np.maximum(n_top / 2.355, 0.7))
    amp = np.where(good, amp, np.maximum(centre_y, 1.0))
    return mu, sig, amp


def _solve3_sym(
    a11: np.ndarray, a12: np.ndarray, a13: np.ndarray, a22: np.ndarray, a23: np.ndarray,
    a33: np.ndarray, b1: np.ndarray, b2: np.ndarray, b3: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Solve many symmetric 3x3 systems at once (Cramer); returns x1, x2, x3, det (zeros if singular)."""
    c11 = a22 * a33 - a23 * a23
    c12 = a13 * a23 - a12 * a33
    c13 = a12 * a23 - a13 * a22
    c22 = a11 * a33 - a13 * a13
    c23 = a12 * a13 - a11 * a23
    c33 = a11 * a22 - a12 * a12
    det = a11 * c11 + a12 * c12 + a13 * c13
    inv = np.where(det != 0, 1.0 / np.where(det != 0, det, 1.0), 0.0)
    x1 = (c11 * b1 + c12 * b2 + c13 * b3) * inv
    x2 = (c12 * b1 + c22 * b2 + c23 * b3) * inv
    x3 = (c13 * b1 + c23 * b2 + c33 * b3) * inv
    return x1, x2, x3, det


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
    background: np.ndarray,
    *,
    channel: int | None = None,
    k: int = 3,
    mask: np.ndarray | None = None,
    min_peak: float | None = None,
    noise_k: float = 6.0,
    min_separation: int = 4,
    half_window: int = 12,
    iterations: int = 2,
) -> LaserCandidates:
    """The K strongest stripe candidates in each row of a laser / background frame pair.

    laser, background: uint8, grey (H,W) or BGR (H,W,3), same shape; background is laser off.
    channel: the laser's colour channel in a colour frame (default 2, red in BGR); grey: None or 0.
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
    k = int(k)
    lc, bc = laser_channel_pair(laser, background, channel)
    h, w = lc.shape
    mask = _check_mask(mask, (h, w))
    noise_k = _check_positive("noise_k", noise_k)
    if min_peak is not None:
        min_peak = _check_positive("min_peak", min_peak, allow_zero=True)
    sep = max(1, int(min_separation))
    diff = _difference(laser, background, channel)
    if mask is not None:
        diff = np.where(mask, diff, np.uint8(0))
    sigma = estimate_noise_sigma(lc, bc)
    thr = _threshold(sigma, noise_k, min_peak)

    rr, cc = _local_maxima(diff, sep, thr)
    vals = diff[rr, cc]
    order = np.lexsort((-vals.astype(np.int32), rr))
    rr, cc = rr[order], cc[order]
    first = np.searchsorted(rr, rr, side="left")
    rank = np.arange(rr.size) - first
    keep = rank < k + 2  # slack for duplicates on one plateau
    rr, cc = rr[keep], cc[keep]

    out_cols = np.full((h, k), np.nan)
    out_peak = np.full((h, k), np.nan)
    out_width = np.full((h, k), np.nan)
    out_conf = np.zeros((h, k))
    out_sat = np.zeros((h, k), bool)
    out_valid = np.zeros((h, k), bool)
    if rr.size:
        fit = _fit(lc, bc, rr, cc, half_window, iterations)
        conf = _confidence(fit, thr, sigma)
        good = fit.ok & (fit.peak > 0.5 * thr)
        rr2 = rr[good]
        cols, peak, width = fit.cols[good], fit.peak[good], fit.width[good]
        conf, sat = conf[good], fit.saturated[good]
        order = np.lexsort((-peak, rr2))
        rr2, cols, peak, width, conf, sat = (a[order] for a in (rr2, cols, peak, width, conf, sat))
        # Greedy duplicate removal within a row, strongest first: k+2 passes over candidates, not rows.
        first = np.searchsorted(rr2, rr2, side="left")
        rank = np.arange(rr2.size) - first
        alive = np.ones(rr2.size, bool)
        for j in range(1, int(rank.max(initial=0)) + 1):
            at_j = np.nonzero(rank == j)[0]
            for i in range(1, j + 1):
                prev = at_j - i
                dup = alive[prev] & (np.abs(cols[at_j] - cols[prev]) < sep)
                alive[at_j[dup]] = False
        rr2, cols, peak, width, conf, sat = (a[alive] for a in (rr2, cols, peak, width, conf, sat))
        first = np.searchsorted(rr2, rr2, side="left")
        rank = np.arange(rr2.size) - first
        sel = rank < k
        rr2, rank = rr2[sel], rank[sel]
        out_cols[rr2, rank] = cols[sel]
        out_peak[rr2, rank] = peak[sel]
        out_width[rr2, rank] = width[sel]
        out_conf[rr2, rank] = conf[sel]
        out_sat[rr2, rank] = sat[sel]
        out_valid[rr2, rank] = True
    return LaserCandidates(out_cols, out_peak, out_width, out_conf, out_sat, out_valid, sigma, thr)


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


def extract_laser_line(
    laser: np.ndarray,
    background: np.ndarray,
    *,
    channel: int | None = None,
    mask: np.ndarray | None = None,
    min_peak: float | None = None,
    noise_k: float = 6.0,
    candidates: int = 3,
    track_rows: int = 10,
    max_jump: float | None = None,
    min_run: int = 5,
    half_window: int = 12,
    iterations: int = 2,
) -> LaserLine:
    """The sub-pixel centre of the laser stripe in every row that the stripe crosses.

    laser, background: uint8, grey (H,W) or BGR (H,W,3), same shape; background is laser off.
    channel: the laser's colour channel in a colour frame (default 2, red in BGR); grey: None or 0.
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
    min_run: runs of fewer consecutive rows than this are dropped as speckle (1 keeps everything).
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
    if int(candidates) == 1:
        return _single_peak(
            laser, background, channel, mask, min_peak, noise_k, int(min_run), max_jump,
            half_window, iterations,
        )
    cand = laser_candidates(
        laser, background, channel=channel, k=int(candidates), mask=mask, min_peak=min_peak,
        noise_k=noise_k, half_window=half_window, iterations=iterations,
    )
    h = cand.cols.shape[0]
    strongest = cand.cols[:, 0]
    detected = cand.valid[:, 0]
    if not detected.any():
        return _empty(cand.noise_sigma, cand.threshold)
    jump = max_jump if max_jump is not None else 3.0 + 2.0 * float(np.nanmedian(cand.width[:, 0]))
    reference = _track_reference(strongest, detected, int(track_rows))
    near = cand.valid & (np.abs(cand.cols - reference[:, None]) <= jump)
    has_near = near.any(axis=1)
    pick = np.where(has_near, np.argmax(near, axis=1), 0)
    ar = np.arange(h)
    cols = cand.cols[ar, pick]
    conf = cand.confidence[ar, pick] * np.where(has_near, 1.0, 0.5)
    line_rows = ar[detected]
    return _finish(
        line_rows, cols[detected], cand.peak[ar, pick][detected], cand.width[ar, pick][detected],
        conf[detected], cand.saturated[ar, pick][detected], cand.noise_sigma, cand.threshold,
        int(min_run), jump,
    )


def _single_peak(
    laser: np.ndarray, background: np.ndarray, channel: int | None, mask: np.ndarray | None,
    min_peak: float | None, noise_k: float, min_run: int, max_jump: float | None,
    half_window: int, iterations: int,
) -> LaserLine:
    lc, bc = laser_channel_pair(laser, background, channel)
    h, w = lc.shape
    mask = _check_mask(mask, (h, w))
    noise_k = _check_positive("noise_k", noise_k)
    if min_peak is not None:
        min_peak = _check_positive("min_peak", min_peak, allow_zero=True)
    c0, top = _row_peaks(laser, background, channel, mask)
    sigma = estimate_noise_sigma(lc, bc, _noise_row_step(h, w))
    thr = _threshold(sigma, noise_k, min_peak)
    rows = np.nonzero(top > thr)[0]
    if rows.size == 0:
        return _empty(sigma, thr)
    fit = _fit(lc, bc, rows, c0[rows], half_window, iterations)
    conf = _confidence(fit, thr, sigma)
    good = fit.ok & (fit.peak > 0.5 * thr)
    jump = max_jump if max_jump is not None else 3.0 + 2.0 * _median(fit.width[good]) if good.any() else 3.0
    return _finish(
        rows[good], fit.cols[good], fit.peak[good], fit.width[good], conf[good],
        fit.saturated[good], sigma, thr, min_run, jump,
    )


def _track_reference(cols: np.ndarray, detected: np.ndarray, half: int) -> np.ndarray:
    """(H,) expected stripe column: running median over +-half rows of the interpolated track."""
    h = cols.size
    rows = np.arange(h)
    filled = np.interp(rows, rows[detected], cols[detected])
    if half < 1 or h < 3:
        return filled
    padded = np.pad(filled, half, mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1)
    return np.median(windows, axis=1)


def _finish(
    rows: np.ndarray, cols: np.ndarray, peak: np.ndarray, width: np.ndarray, conf: np.ndarray,
    saturated: np.ndarray, sigma: float, thr: float, min_run: int, jump: float,
) -> LaserLine:
    """Drop runs of consecutive rows shorter than min_run (speckle) and the dim end rows of each run
    (see :func:`_dim_run_ends`), then pack the result. min_run 1 keeps everything."""
    if min_run > 1 and rows.size:
        linked = (np.diff(rows) == 1) & (np.abs(np.diff(cols)) <= jump)
        run_id = np.concatenate([[0], np.cumsum(~linked)])
        keep = np.bincount(run_id)[run_id] >= min_run
        keep &= ~_dim_run_ends(run_id, peak)
        rows, cols, peak, width, conf, saturated = (
            a[keep] for a in (rows, cols, peak, width, conf, saturated)
        )
    return LaserLine(
        rows.astype(np.int64), cols.astype(np.float64), peak.astype(np.float64),
        width.astype(np.float64), np.clip(conf, 0.0, 1.0).astype(np.float64),
        saturated.astype(bool), float(sigma), float(thr),
    )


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


def _median(x: np.ndarray) -> float:
    """np.median of a non-empty 1-D array, without its per-call overhead (~10x faster on a few values)."""
    n = x.size
    lo, hi = (n - 1) // 2, n // 2
    part = np.partition(x, (lo, hi)) if n > 1 else x
    return 0.5 * (float(part[lo]) + float(part[hi]))


def _empty(sigma: float, thr: float) -> LaserLine:
    z = np.zeros(0)
    return LaserLine(np.zeros(0, np.int64), z, z, z, z, np.zeros(0, bool), float(sigma), float(thr))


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
    colour: BGR frames with the stripe in red (channel 2) and the texture in all channels; else grey.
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
    lit[:, :, nch - 1] += stripe

    def expose(signal: np.ndarray) -> np.ndarray:
        noisy = signal + rng.standard_normal(signal.shape) * np.sqrt(read_noise**2 + shot_gain * signal)
        return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)

    laser, background = expose(lit), expose(scene)
    if not colour:
        return laser[:, :, 0], background[:, :, 0]
    return laser, background
