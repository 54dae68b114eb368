"""The per-row Gaussian fit of the laser stripe, compiled (numba): Guo's start and Gauss-Newton.

:func:`fit_rows` is the inner loop of :mod:`reconstruct.laser_line`: for every candidate peak (a row and
the integer column of a local maximum of the background-subtracted laser channel) it fits
``A exp(-(u - mu)^2 / (2 s^2))`` to the signed difference across the row, u in px from the peak's
column. Each row is independent and ~20 samples wide, so it is a scalar loop over rows and samples,
compiled once (numba, cached beside this file) instead of numpy calls over (window, rows) arrays,
whose per-call overhead was most of the cost at ~1000 rows a frame.

Steps, per row (all sums over samples of the window; u = -r .. r):

1. the window ``y = laser - background`` (float), a sample *usable* when it is inside the image and
   the laser frame is not clipped at 255 there;
2. Guo's start: a parabola fitted to log y with weights y^2 over the *connected top* of the peak (the
   run of samples above 20 % of the peak's sample through it, clipped samples part of the run but not
   of the fit): exact for a sampled Gaussian, whole, clipped or cut by the image's border. A degenerate
   parabola (fewer than 3 samples, no maximum) gives the run's centroid and extent instead. Clamped:
   |mu| <= r - 1, 0.4 <= s <= r, 1 <= A <= 8 x 255;
3. one Gauss-Newton step of (A, mu, s) over the usable samples within 3 s + 1 px of mu, on the same
   window of +-rw px for all rows (rw: the largest |mu| + 3 s + 1 over the rows, 3 <= rw <= r). The
   Jacobian (g, (A/s^2) g d, (A/s^3) g d^2), g the Gaussian and d = u - mu, spans the same space as
   g (1, u, u^2), so the normal equations are the Hankel matrix of sum g^2 u^k (k = 0..4) and the
   right side sum g res u^k (k = 0..2); the step follows by the change of basis
   g (c0 + c1 u + c2 u^2) = g (c0' + c1' d + c2' d^2), c1' = c1 + 2 mu c2, c2' = c2:
   dA = c0', dmu = c1' s^2/A (clamped to +-1 px), ds = c2' s^3/A (clamped to -s/2 .. s);
4. the variance parts of the centre at that step (see :func:`fit_rows`);
5. up to ``iterations - 1`` more Newton steps of the centre alone while it moves by >= 0.05 px
   (~0.5 % of the rows; amplitude and width are nearly uncorrelated with it).

Compiled on import (nogil) for one signature (any 2-D uint8 layout: a grey frame or a strided channel of a
colour frame), cached in ``__pycache__``; the first call in a fresh checkout takes a few seconds.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

SATURATED_DN = 255
CONVERGED_PX = 0.05
"""A row whose step moved the centre by less than this (px) takes no further Newton step."""

_TOP_FRACTION = 0.2
"""Guo's start fits the run of samples above this fraction of the peak's sample."""


@nb.njit(cache=True, inline="always")
def _solve3(a11, a12, a13, a22, a23, a33, b1, b2, b3):  # pragma: no cover - compiled
    """The symmetric 3x3 system A x = b by A = L D L^T: x (0 where A is not positive definite), ok
    and the six elements of A^-1 (11 12 13 22 23 33; inf / nan where singular)."""
    i1 = 1.0 / a11 if a11 != 0.0 else math.inf
    l21 = a12 * i1
    l31 = a13 * i1
    d2 = a22 - l21 * a12
    i2 = 1.0 / d2 if d2 != 0.0 else math.inf
    l32 = (a23 - l31 * a12) * i2
    d3 = a33 - l31 * a13 - l32 * l32 * d2
    inv33 = 1.0 / d3 if d3 != 0.0 else math.inf
    ok = a11 > 0 and d2 > 0 and d3 > 0
    z2 = b2 - l21 * b1
    x3 = (b3 - l31 * b1 - l32 * z2) * inv33
    x2 = z2 * i2 - l32 * x3
    x1 = b1 * i1 - l21 * x2 - l31 * x3
    inv23 = -l32 * inv33
    inv22 = i2 - l32 * inv23
    m31 = l21 * l32 - l31  # the third row of L^-1 is (l21 l32 - l31, -l32, 1)
    inv13 = m31 * inv33
    inv12 = -l21 * i2 - inv13 * l32
    inv11 = i1 + l21 * l21 * i2 + m31 * inv13
    if not ok:
        x1 = x2 = x3 = 0.0
    return x1, x2, x3, ok, inv11, inv12, inv13, inv22, inv23, inv33


@nb.njit(cache=True, inline="always")
def _accumulate(acc, k, w, u):  # pragma: no cover - compiled
    """acc[j] += w u^j for j < k (the power sums of the normal equations)."""
    p = w
    for j in range(k):
        acc[j] += p
        p *= u


@nb.njit("(u1[:, :], u1[:, :], i8[::1], i8[::1], i8, i8)", cache=True, nogil=True)
def fit_rows(lc, bc, rows, c0, r, iterations):  # pragma: no cover - compiled
    """Fit the stripe at each of N peaks; see the module's docstring for the steps.

    lc, bc: (H, W) uint8, the laser's channel of the laser-on and the background frame (any strides).
    rows, c0: (N,) int64, the peaks' rows and integer columns (0 <= c0 < W).
    r: half width of the window (px, >= 2); iterations: >= 1 (see the module's docstring).
    Returns (mu, sig, amp, rms, nfit, parts, saturated):
      mu: (N,) centre relative to c0, px; sig: (N,) Gaussian sigma, px; amp: (N,) amplitude, DN;
      rms: (N,) RMS residual at the start of the Gauss-Newton step, DN; nfit: (N,) samples in it;
      parts: (5, N), per row: the variance of mu per unit of background noise variance and per unit
        of photon gain (inf where the normal equations are singular), the residual sum of squares after
        the step, and its expectation per unit of each. The noise variance of a sample is
        v0 + gain x the model's value; the unweighted least squares then has
        Cov(c) = G^-1 (v0 G + gain Q) G^-1, G the Hankel matrix of sum g^2 u^k, Q that of
        q_k = A sum g^3 u^k; c1' = e.c with e = (0, 1, 2 mu), so var(c1') = v0 e.a + gain a.Q.a,
        a = G^-1 e, var(mu) = var(c1') (s^2/A)^2, and E[RSS] = v0 (n - 3) + gain (sum of the model
        - tr(G^-1 Q));
      saturated: (N,) bool, the laser frame is 255 at the fitted centre's pixel.
    """
    n = rows.size
    w = lc.shape[1]
    kw = 2 * r + 1
    y = np.empty((n, kw))
    usable = np.empty((n, kw), np.bool_)
    mu = np.empty(n)
    sig = np.empty(n)
    amp = np.empty(n)
    top = np.empty(kw, np.bool_)
    sw, tw = np.empty(5), np.empty(3)  # Guo's power sums
    hank, rhs, cub = np.empty(5), np.empty(3), np.empty(5)  # Gauss-Newton: sums of g^2, g res, A g^3
    for i in range(n):
        row = rows[i]
        for j in range(kw):
            c = min(max(c0[i] - r + j, 0), w - 1)
            v = lc[row, c]
            y[i, j] = float(v) - float(bc[row, c])
            usable[i, j] = v != SATURATED_DN and 0 <= c0[i] - r + j < w
        # Guo's start over the connected top of the peak.
        level = _TOP_FRACTION * y[i, r]
        for j in range(kw):
            top[j] = (y[i, j] > level or not usable[i, j]) and 0 <= c0[i] - r + j < w
        for j in range(r + 1, kw):
            top[j] = top[j] and top[j - 1]
        for j in range(r - 1, -1, -1):
            top[j] = top[j] and top[j + 1]
        sw[:] = 0.0
        tw[:] = 0.0
        count = run = run_first = 0.0
        for j in range(kw):
            if not top[j]:
                continue
            u = float(j - r)
            run += 1.0
            run_first += u
            yy = y[i, j]
            if usable[i, j] and yy > 0.0:
                count += 1.0
                wt = yy * yy
                _accumulate(sw, 5, wt, u)
                _accumulate(tw, 3, wt * math.log(max(yy, 0.5)), u)
        a, b, c2, ok = _solve3(sw[0], sw[1], sw[2], sw[2], sw[3], sw[4], tw[0], tw[1], tw[2])[:4]
        if ok and c2 < 0.0 and count >= 3.0:
            m = -b / (2.0 * c2)
            s = math.sqrt(-0.5 / c2)
            amp_i = math.exp(min(a - b * b / (4.0 * c2), 50.0))
        else:  # a plateau with < 3 samples beside it, or no maximum: the run's centroid and extent
            m = run_first / max(run, 1.0)
            s = max(run / 2.355, 0.7)
            amp_i = max(y[i, r], 1.0)
        mu[i] = min(max(m, -r + 1.0), r - 1.0)
        sig[i] = min(max(s, 0.4), float(r))
        amp[i] = min(max(amp_i, 1.0), 8.0 * SATURATED_DN)

    # One window for all rows: what the widest row's fit reaches.
    rw = r
    if n:
        need = 0.0
        for i in range(n):
            need = max(need, abs(mu[i]) + 3.0 * sig[i])
        rw = min(max(int(math.ceil(need + 1.0)), 3), r)

    rms = np.empty(n)
    nfit = np.empty(n)
    parts = np.empty((5, n))
    saturated = np.empty(n, np.bool_)
    for i in range(n):
        m, s, amp_i = mu[i], sig[i], amp[i]
        reach2 = (3.0 * s + 1.0) ** 2
        k = -0.5 / (s * s)
        hank[:] = 0.0
        rhs[:] = 0.0
        cub[:] = 0.0
        nf = rss = gsum = 0.0
        for j in range(r - rw, r + rw + 1):
            u = float(j - r)
            e = (u - m) * (u - m)
            if e > reach2 or not usable[i, j]:
                continue
            g = math.exp(e * k)
            res = y[i, j] - g * amp_i
            nf += 1.0
            rss += res * res
            gsum += g
            _accumulate(hank, 5, g * g, u)
            _accumulate(rhs, 3, g * res, u)
            _accumulate(cub, 5, g * g * g * amp_i, u)
        g0, g1, g2, g3, g4 = hank[0], hank[1], hank[2], hank[3], hank[4]
        r0, r1, r2 = rhs[0], rhs[1], rhs[2]
        q0, q1, q2, q3, q4 = cub[0], cub[1], cub[2], cub[3], cub[4]
        k0, k1, k2, ok, i00, i01, i02, i11, i12, i22 = _solve3(g0, g1, g2, g2, g3, g4, r0, r1, r2)
        scale = s * s / amp_i
        mc2 = m * k2
        dm = min(max((k1 + 2.0 * mc2) * scale, -1.0), 1.0)
        ds = min(max(k2 * scale * s, -0.5 * s), s)
        da = k0 + m * (k1 + mc2)
        if ok:
            a_0 = i01 + 2.0 * m * i02
            a_1 = i11 + 2.0 * m * i12
            a_2 = i12 + 2.0 * m * i22
            sc2 = scale * scale
            parts[0, i] = (a_1 + 2.0 * m * a_2) * sc2
            parts[1, i] = sc2 * (
                a_0 * (a_0 * q0 + 2.0 * (a_1 * q1 + a_2 * q2)) + a_1 * (a_1 * q2 + 2.0 * a_2 * q3)
                + a_2 * a_2 * q4
            )
        else:
            parts[0, i] = math.inf
            parts[1, i] = math.inf
        parts[2, i] = rss - k0 * r0 - k1 * r1 - k2 * r2
        parts[3, i] = nf - 3.0
        parts[4, i] = amp_i * gsum - (
            i00 * q0 + 2.0 * i01 * q1 + (2.0 * i02 + i11) * q2 + 2.0 * i12 * q3 + i22 * q4
        )
        rms[i] = math.sqrt(rss / max(nf, 1.0))
        nfit[i] = nf
        moving = abs(dm) >= CONVERGED_PX
        m = min(max(m + dm, -r + 0.5), r - 0.5)
        s = min(max(s + ds, 0.4), float(r))
        amp_i = min(max(amp_i + da, 1.0), 8.0 * SATURATED_DN)
        reach2 = (3.0 * s + 1.0) ** 2
        k = -0.5 / (s * s)
        done = 1
        while moving and done < iterations:  # Newton steps of the centre alone
            done += 1
            num = den = 0.0
            for j in range(r - rw, r + rw + 1):
                d = float(j - r) - m
                d2 = d * d
                if d2 > reach2 or not usable[i, j]:
                    continue
                model = math.exp(d2 * k) * amp_i
                slope = model * d  # d model / d mu, times s^2
                num += (y[i, j] - model) * slope
                den += slope * slope
            step = min(max(num / max(den, 1e-30) * s * s, -1.0), 1.0)
            m = min(max(m + step, -r + 0.5), r - 0.5)
            moving = abs(step) >= CONVERGED_PX
        mu[i], sig[i], amp[i] = m, s, amp_i
        at = min(max(c0[i] + int(np.rint(m)), 0), w - 1)
        saturated[i] = lc[rows[i], at] == SATURATED_DN
    return mu, sig, amp, rms, nfit, parts, saturated
