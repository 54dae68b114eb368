"""Per-step turntable angle corrections from a scan's own points: a stepper that missed steps, found and undone.

A real turntable's stepper can lose steps (a stall, a snag): from then on the table lags the angle the
capture records, and every later stripe is put on the object at the wrong azimuth. Within one scan the
loss shows where the same surface is seen twice at different turntable steps: with two laser sheets
(two lasers, or a stepper laser at two laser steps) each piece of surface is crossed by sheet A at step i
and by sheet B at some other step j, and a turn about the turntable axis between the two sheets' clouds
there measures ``δ_j − δ_i``; over a full turn the last steps' surface meets the first steps' too (the
closure). With a single sheet each piece of surface is seen at one step only: only the closure's total
could be measured, not where the steps were lost, so :func:`estimate_angle_corrections` refuses.

Model (``δ_k``, rad, the true minus the commanded table angle at the scan's k-th turntable step,
right-handed about the turntable axis, ``δ_0 = 0``): piecewise constant with jumps, since a lost step
shifts every later frame by the same angle; plus, per sheet but the first, a turn (``sheet_offset``, what a
laser plane's calibration error looks like) and a standoff along the normal (mm), so that neither passes for
a jump. Solve:

1. per sheet, PCA normals of its own cloud; each point of sheet a is paired with the nearest point of
   every other sheet b (within a few point spacings and stripe gaps, normals within 45°);
2. symmetric point-to-plane residuals (the pair's mean normal), linear in the corrections (a turn ``-δ`` of a point ``p`` about z moves it by
   ``-δ ẑ×p``);
3. jumps chosen greedily (the step whose jump lowers the weighted χ² most), each kept while its size is
   beyond ``z_threshold`` of its σ (a Bonferroni bound for the scan's number of candidate steps at
   ``false_jump_rate``); Huber-weighted, re-paired with the corrections applied, a few rounds;
4. covariance: a clustered sandwich (the residuals' score summed per cube of ``cluster_mm`` and stripe,
   what neighbouring points share counting once, as in :mod:`reconstruct.register`), at least the
   white-noise one scaled by the reduced χ².

Frames and units: positions (N,3) in the turntable frame (mm, z along the axis), as triangulated with
the commanded angles; angles in the results in degrees (rad inside). :func:`apply_angle_corrections`
turns each point by ``-δ`` of its step (the same as triangulating it with the corrected angle).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.sparse import csr_matrix
from scipy.spatial import cKDTree
from scipy.stats import norm

from calib.errors import FabScanError
from calib.uncertainty import cluster_score_outer

__all__ = ["AngleJump", "AngleRefinement", "estimate_angle_corrections", "apply_angle_corrections",
           "ONE_SHEET_MESSAGE"]

ONE_SHEET_MESSAGE = (
    "--refine-angles needs two laser sheets (two lasers, or a stepper laser at two laser steps): with one, "
    "each piece of surface is seen at one turntable step only, so only the whole turn's total loss (the gap "
    "between the last and the first stripe) could be measured, not where the steps were lost; nothing corrected")

METHOD = ("piecewise-constant table angle (jumps at lost steps) and one turn per laser sheet, from point-to-plane "
          "residuals between the sheets' clouds (nearest point of the other sheet, its PCA normal), jumps chosen "
          "greedily by chi-square and kept beyond a Bonferroni z threshold, Huber-weighted Gauss-Newton, "
          "clustered-sandwich covariance")


@dataclass
class AngleJump:
    """A change of the table's angle error at a turntable step (a loss of steps just before it).

    ``step``: the first commanded turntable step (microsteps) it applies to; ``index``: that step's place in
    the scan's steps; ``correction_deg`` / ``sigma_deg``: the change and its 1-σ (degrees, true minus
    commanded, right-handed about the axis); ``microsteps``: the change in microsteps (not rounded)."""

    step: int
    index: int
    correction_deg: float
    sigma_deg: float
    microsteps: float

    def to_dict(self) -> dict[str, Any]:
        return {"step": self.step, "index": self.index, "correction_deg": self.correction_deg,
                "sigma_deg": self.sigma_deg, "microsteps": self.microsteps}


@dataclass
class AngleRefinement:
    """What :func:`estimate_angle_corrections` found.

    ``steps`` (K,) the scan's commanded turntable steps, ascending; ``correction_deg`` / ``sigma_deg`` (K,)
    each step's correction (true minus commanded table angle) and its 1-σ, degrees (0 and 0 at the first
    step, the reference); ``jumps`` the detected losses; ``sheet_offset_deg`` / ``_sigma_deg``: each sheet's
    turn against the first one (sheet label → degrees); ``strongest_rejected``: the best jump candidate
    left out (its step, size, σ and z), or None; ``z_threshold``: the |jump|/σ a jump needed; ``pairs``:
    point pairs used in the last round; ``rms_mm``: their residual RMS; ``rounds``: re-pairing rounds."""

    steps: np.ndarray
    correction_deg: np.ndarray
    sigma_deg: np.ndarray
    jumps: list[AngleJump]
    sheet_offset_deg: dict[int, float]
    sheet_offset_sigma_deg: dict[int, float]
    sheet_standoff_mm: dict[int, float]
    sheet_standoff_sigma_mm: dict[int, float]
    strongest_rejected: dict[str, float] | None
    z_threshold: float
    pairs: int
    rms_mm: float
    rounds: int
    steps_per_revolution: int
    method: str = METHOD
    notes: list[str] = field(default_factory=list)

    def correction_rad_at(self, point_steps: np.ndarray) -> np.ndarray:
        """(N,) correction (rad) of points at commanded turntable steps ``point_steps`` (N,) int."""
        k = np.searchsorted(self.steps, point_steps)
        if np.any(k >= len(self.steps)) or np.any(self.steps[np.minimum(k, len(self.steps) - 1)] != point_steps):
            raise FabScanError("a point's turntable step is not one of the refined steps")
        return np.radians(self.correction_deg[k])

    def summary(self) -> str:
        """One line for the terminal."""
        if not self.jumps:
            rej = self.strongest_rejected
            extra = "" if rej is None else (f" (strongest candidate {rej['correction_deg']:+.4f} ± "
                                            f"{rej['sigma_deg']:.4f}° at step {int(rej['step'])}, below "
                                            f"{self.z_threshold:.1f} σ)")
            return f"refine-angles: no lost steps found in {len(self.steps)} steps{extra}"
        parts = ", ".join(f"step {j.step}: {j.correction_deg:+.4f} ± {j.sigma_deg:.4f}° ({j.microsteps:+.2f} "
                          f"microsteps)" for j in self.jumps)
        return (f"refine-angles: {len(self.jumps)} jump{'s' if len(self.jumps) > 1 else ''} — {parts}; "
                f"last step {self.correction_deg[-1]:+.4f} ± {self.sigma_deg[-1]:.4f}°")

    def to_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "angle": "correction = true - commanded table angle, degrees, right-handed about the rig's turntable "
                     "axis; the first step is the reference (0); points turned by -correction about the axis",
            "jumps": [j.to_dict() for j in self.jumps],
            "steps": self.steps.tolist(),
            "correction_deg": self.correction_deg.tolist(),
            "sigma_deg": self.sigma_deg.tolist(),
            "sheet_offset_deg": {str(k): v for k, v in self.sheet_offset_deg.items()},
            "sheet_offset_sigma_deg": {str(k): v for k, v in self.sheet_offset_sigma_deg.items()},
            "sheet_standoff_mm": {str(k): v for k, v in self.sheet_standoff_mm.items()},
            "sheet_standoff_sigma_mm": {str(k): v for k, v in self.sheet_standoff_sigma_mm.items()},
            "strongest_rejected": self.strongest_rejected,
            "z_threshold": self.z_threshold,
            "pairs": self.pairs, "rms_mm": self.rms_mm, "rounds": self.rounds,
            "steps_per_revolution": self.steps_per_revolution,
            "notes": self.notes,
        }


def apply_angle_corrections(positions: np.ndarray, correction_rad: np.ndarray) -> np.ndarray:
    """Points (N,3) in the turntable frame (mm) turned by ``-correction_rad`` (N,) about z: where they are
    when triangulated with the table's true angle (commanded + correction) instead of the commanded one."""
    p = np.asarray(positions, dtype=float)
    c, s = np.cos(-correction_rad), np.sin(-correction_rad)
    out = p.copy()
    out[:, 0] = c * p[:, 0] - s * p[:, 1]
    out[:, 1] = s * p[:, 0] + c * p[:, 1]
    return out


def _sheet_normals(p: np.ndarray, k: int) -> np.ndarray:
    """PCA normals of one sheet's cloud (mm, turntable frame), facing away from the axis."""
    from reconstruct.pointcloud import orient_normals_turntable, pca_normals

    return orient_normals_turntable(p, pca_normals(p, min(k, len(p)), workers=2))


def _pairs(pos: np.ndarray, sheet_idx: np.ndarray, sheets: int, normals: np.ndarray, trees: list[cKDTree],
           members: list[np.ndarray], max_d: float) -> tuple[np.ndarray, np.ndarray]:
    """Every point of each sheet with the nearest point of each other sheet (normals within 45°): the
    (point, partner) index arrays over ``pos``."""
    a_all, b_all = [], []
    for a in range(sheets):
        ia = members[a]
        for b in range(sheets):
            if a == b:
                continue
            d, j = trees[b].query(pos[ia], k=1, distance_upper_bound=max_d, workers=2)
            ok = np.isfinite(d)
            ib = members[b][j[ok]]
            ia_ok = ia[ok]
            agree = np.abs(np.einsum("ij,ij->i", normals[ia_ok], normals[ib])) > math.cos(math.radians(45.0))
            a_all.append(ia_ok[agree])
            b_all.append(ib[agree])
    return np.concatenate(a_all), np.concatenate(b_all)


def estimate_angle_corrections(
    positions: np.ndarray,
    point_steps: np.ndarray,
    sheet: np.ndarray,
    steps_per_revolution: int,
    *,
    false_jump_rate: float = 1e-3,
    cluster_mm: float = 5.0,
    rounds: int = 8,
    normal_neighbours: int = 24,
) -> AngleRefinement:
    """Per-step table angle corrections of one scan from the overlap of its laser sheets' clouds.

    positions: (N,3) mm, turntable frame (z along the calibrated axis), triangulated with the commanded
    angles (the table and outliers removed: object points only). point_steps: (N,) int, each point's
    commanded turntable step (microsteps). sheet: (N,) int, which laser sheet made it (a laser id, or a
    label per laser and laser step). steps_per_revolution: the turntable's microsteps per turn (for
    ``microsteps`` in the result). false_jump_rate: the chance, over the whole scan, of taking noise for a
    jump (sets the z threshold, Bonferroni over the candidate steps). cluster_mm: cube side of the
    clustered covariance. rounds: re-pairing rounds at most. normal_neighbours: k of the PCA normals (at
    least enough to reach a sheet's neighbouring stripes).

    Returns an :class:`AngleRefinement` (degrees). Raises FabScanError (one line) with one sheet
    (:data:`ONE_SHEET_MESSAGE`), fewer than three turntable steps, or no overlap between the sheets.
    """
    p0 = np.asarray(positions, dtype=float)
    point_steps = np.asarray(point_steps, dtype=np.int64)
    sheet = np.asarray(sheet, dtype=np.int64)
    if p0.ndim != 2 or p0.shape[1] != 3 or len(point_steps) != len(p0) or len(sheet) != len(p0):
        raise FabScanError("positions (N,3), point_steps (N,) and sheet (N,) must describe the same points")
    labels, sheet_idx = np.unique(sheet, return_inverse=True)
    S = len(labels)
    if S < 2:
        raise FabScanError(ONE_SHEET_MESSAGE)
    steps, step_idx = np.unique(point_steps, return_inverse=True)
    K = len(steps)
    if K < 3:
        raise FabScanError(f"--refine-angles needs a scan at three turntable steps or more, got {K}")
    members = [np.flatnonzero(sheet_idx == s) for s in range(S)]
    if min(len(m) for m in members) < 10:
        raise FabScanError("--refine-angles: a laser sheet has fewer than 10 points")

    # how far a partner may be: the other sheet's stripes lie a stripe gap apart
    from reconstruct.pointcloud import median_spacing

    spacing = median_spacing(p0)
    rho = np.hypot(p0[:, 0], p0[:, 1])
    gap = float(np.median(np.diff(steps))) * 2.0 * math.pi / steps_per_revolution * float(np.median(rho))
    max_d = max(3.0 * spacing, 0.75 * gap)
    k_normals = int(np.clip(np.ceil(6.0 * gap / max(spacing, 1e-6)) + 4, normal_neighbours, 64))

    n_cand = K - 1
    z_threshold = float(norm.isf(false_jump_rate / (2.0 * n_cand)))
    nu = K - 1 + 2 * (S - 1)  # unknowns: δ_1..δ_{K-1}, the turns of sheets 1..S-1, their standoffs
    delta = np.zeros(K)
    offset = np.zeros(S)
    standoff = np.zeros(S)
    jumps_at: list[int] = []
    notes: list[str] = []
    used_rounds = 0
    cov_theta = None
    rejected = None
    for rnd in range(rounds):
        used_rounds = rnd + 1
        p = apply_angle_corrections(p0, delta[step_idx] + offset[sheet_idx])
        normals = np.empty_like(p)
        trees = []
        for s in range(S):
            normals[members[s]] = _sheet_normals(p[members[s]], k_normals)
            trees.append(cKDTree(p[members[s]]))
        ia, ib = _pairs(p, sheet_idx, S, normals, trees, members, max_d)
        if len(ia) < 50:
            raise FabScanError(f"--refine-angles: the laser sheets' clouds barely overlap ({len(ia)} point pairs); "
                               "nothing to measure the angles by")
        # symmetric point-to-plane (the two points' mean normal): exact for two points of one sphere, so
        # the surface's curvature between a stripe and the other sheet's nearest stripe leaves no bias
        nb_ = normals[ib]
        na_ = normals[ia] * np.sign(np.einsum("ij,ij->i", normals[ia], nb_))[:, None]
        n = na_ + nb_
        n /= np.linalg.norm(n, axis=1)[:, None]
        r0 = np.einsum("ij,ij->i", p[ia] - p[ib], n)
        g_a = n[:, 1] * p[ia, 0] - n[:, 0] * p[ia, 1]  # n · (ẑ × p): mm per rad of turn
        g_b = n[:, 1] * p[ib, 0] - n[:, 0] * p[ib, 1]
        o = np.einsum("ij,ij->i", n, nb_)  # the mean normal against the outward one (±1)
        # r(u) = r0 - g_a (Δδ_i + Δc_a) + g_b (Δδ_j + Δc_b) - o (e_a - e_b), with e a sheet's standoff (mm,
        # outward: a laser whose stripe centres sit off the others', its plane's offset): δ_0 = c_0 = e_0 = 0
        i, j = step_idx[ia], step_idx[ib]
        sa, sb = sheet_idx[ia], sheet_idx[ib]
        P = len(r0)
        rows = np.repeat(np.arange(P), 6)
        e0 = K - 1 + S - 1
        cols = np.stack([i - 1, j - 1, K - 1 + sa - 1, K - 1 + sb - 1, e0 + sa - 1, e0 + sb - 1], axis=1).ravel()
        vals = np.stack([-g_a, g_b, -g_a, g_b, -o, o], axis=1).ravel()
        ok = (np.stack([i > 0, j > 0, sa > 0, sb > 0, sa > 0, sb > 0], axis=1)).ravel()
        X = csr_matrix((vals[ok], (rows[ok], cols[ok])), shape=(P, nu))
        u_cur = np.concatenate([delta[1:], offset[1:], standoff[1:]])
        u_lin = np.concatenate([delta[1:], offset[1:], np.zeros(S - 1)])  # the turns are applied to p, not e
        cluster = _clusters(p[ia], cluster_mm, sa, i)
        res = r0 + X @ (u_cur - u_lin)  # the current model's residuals
        for irls in range(IRLS_PASSES):
            # Huber weights on the model's residuals; the 4-σ cut once a model was fitted to these pairs (the
            # first residuals still hold the losses not yet found)
            w = _robust_weights(res, cut=rnd > 0 or irls > 0)
            Xw = X.multiply(w[:, None]).tocsr()
            N = (X.T @ Xw).toarray()
            b_tot = -(Xw.T @ r0) + N @ u_lin  # the system in the total corrections (linearised here)
            jumps_at, theta, cov_theta, M, rejected = _select_jumps(N, b_tot, X, w, r0, u_lin, cluster, K, S,
                                                                    z_threshold)
            u_new = M @ theta
            res = r0 + X @ (u_new - u_lin)
        change = np.max(np.abs(u_new - u_cur)) if len(u_cur) else 0.0
        delta = np.concatenate([[0.0], u_new[:K - 1]])
        offset = np.concatenate([[0.0], u_new[K - 1:K - 1 + S - 1]])
        standoff = np.concatenate([[0.0], u_new[K - 1 + S - 1:]])
        if change < math.radians(1e-4) and rnd > 0:
            break
    # final residuals and covariance of the per-step corrections
    res = r0 + X @ (u_new - u_lin)
    cov_u = M @ cov_theta @ M.T
    sig_u = np.sqrt(np.maximum(np.diag(cov_u), 0.0))
    sig_delta = np.concatenate([[0.0], sig_u[:K - 1]])
    sig_off = np.concatenate([[0.0], sig_u[K - 1:K - 1 + S - 1]])
    sig_e = np.concatenate([[0.0], sig_u[K - 1 + S - 1:]])
    jumps = []
    for m, s in enumerate(jumps_at):
        jumps.append(AngleJump(int(steps[s]), int(s), math.degrees(theta[m]), math.degrees(math.sqrt(cov_theta[m, m])),
                               theta[m] / (2.0 * math.pi) * steps_per_revolution))
    order = np.argsort([j.index for j in jumps])
    jumps = [jumps[o] for o in order]
    if rejected is not None:
        rejected = {"step": int(steps[rejected[0]]), "index": int(rejected[0]),
                    "correction_deg": math.degrees(rejected[1]), "sigma_deg": math.degrees(rejected[2]),
                    "z": float(abs(rejected[1]) / max(rejected[2], 1e-300))}
    live = np.asarray(w > 0)
    return AngleRefinement(
        steps=steps.astype(np.int64), correction_deg=np.degrees(delta), sigma_deg=np.degrees(sig_delta),
        jumps=jumps,
        sheet_offset_deg={int(labels[s]): math.degrees(offset[s]) for s in range(1, S)},
        sheet_offset_sigma_deg={int(labels[s]): math.degrees(sig_off[s]) for s in range(1, S)},
        sheet_standoff_mm={int(labels[s]): float(standoff[s]) for s in range(1, S)},
        sheet_standoff_sigma_mm={int(labels[s]): float(sig_e[s]) for s in range(1, S)},
        strongest_rejected=rejected, z_threshold=z_threshold, pairs=int(live.sum()),
        rms_mm=float(np.sqrt(np.mean(res[live] ** 2))), rounds=used_rounds,
        steps_per_revolution=int(steps_per_revolution), notes=notes)


IRLS_PASSES = 3
"""Reweighting passes per pairing round."""


def _robust_weights(res: np.ndarray, cut: bool) -> np.ndarray:
    """(P,) Huber weights (k = 1.345 robust σ) over the robust variance; 0 beyond 4 robust σ if ``cut``."""
    scale = max(1.4826 * float(np.median(np.abs(res - np.median(res)))), 1e-9)
    a = np.abs(res) / (1.345 * scale)
    w = np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1e-12)) / scale**2
    if cut:
        w = w * (np.abs(res) <= 4.0 * scale)
    return w


def _clusters(x: np.ndarray, cube_mm: float, sheet_idx: np.ndarray, step_idx: np.ndarray) -> np.ndarray:
    """(P,) cluster label of each pair: its point's cube, sheet and step (a stripe's piece in a cube)."""
    key = np.column_stack([np.floor(x / cube_mm).astype(np.int64), sheet_idx, step_idx])
    _, inv = np.unique(key, axis=0, return_inverse=True)
    return inv.reshape(-1)


def _model_matrix(jumps_at: list[int], K: int, S: int) -> np.ndarray:
    """(K-1+2(S-1), m) model of the unknowns: a step function per jump (δ_k for k >= the jump), the sheets'
    turns and standoffs as they are."""
    m = len(jumps_at) + 2 * (S - 1)
    M = np.zeros((K - 1 + 2 * (S - 1), m))
    for c, s in enumerate(jumps_at):
        M[s - 1:K - 1, c] = 1.0
    for s in range(2 * (S - 1)):
        M[K - 1 + s, len(jumps_at) + s] = 1.0
    return M


def _fit(N: np.ndarray, b: np.ndarray, M: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    H = M.T @ N @ M
    rhs = M.T @ b
    H_reg = H + 1e-12 * np.trace(H) * np.eye(len(H)) / max(len(H), 1)
    theta = np.linalg.solve(H_reg, rhs)
    return theta, H_reg, float(theta @ rhs)


def _sandwich(H: np.ndarray, X: Any, w: np.ndarray, r: np.ndarray, M: np.ndarray, cluster: np.ndarray
              ) -> np.ndarray:
    """Covariance of θ: the clustered sandwich, at least the white-noise one scaled by the reduced χ²."""
    Hinv = np.linalg.inv(H)
    Xm = X @ M  # (P, m): d r / d θ (up to sign)
    meat, G = cluster_score_outer(Xm * (w * r)[:, None], cluster)
    meat = meat * (G / max(G - 1, 1))
    live = w > 0
    dof = max(int(live.sum()) - M.shape[1], 1)
    chi2_red = float(np.sum(w * r**2)) / dof
    cov = Hinv @ meat @ Hinv
    white = Hinv * chi2_red
    return _at_least(cov, white)


def _at_least(cov: np.ndarray, white: np.ndarray) -> np.ndarray:
    """``cov`` scaled up, parameter by parameter, until no σ is below the white-noise one's."""
    s = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    f = np.maximum(1.0, np.sqrt(np.diag(white)) / s)
    return cov * np.outer(f, f)


def _select_jumps(N: np.ndarray, b: np.ndarray, X: Any, w: np.ndarray, r0: np.ndarray, u_cur: np.ndarray,
                  cluster: np.ndarray, K: int, S: int, z_threshold: float
                  ) -> tuple[list[int], np.ndarray, np.ndarray, np.ndarray, tuple[int, float, float] | None]:
    """Greedy jumps: add the step whose jump lowers χ² most while its |jump|/σ passes ``z_threshold``."""
    jumps: list[int] = []
    M = _model_matrix(jumps, K, S)
    theta, H, _ = _fit(N, b, M) if M.shape[1] else (np.zeros(0), np.zeros((0, 0)), 0.0)
    cov = _sandwich(H, X, w, r0 + X @ (M @ theta - u_cur), M, cluster) if M.shape[1] else np.zeros((0, 0))
    rejected = None
    while len(jumps) < K - 1:
        best = None
        for s in range(1, K):
            if s in jumps:
                continue
            cand = sorted(jumps + [s])
            Mc = _model_matrix(cand, K, S)
            th, Hc, red = _fit(N, b, Mc)
            if best is None or red > best[0]:
                best = (red, s, cand, Mc, th, Hc)
        _, s, cand, Mc, th, Hc = best
        cv = _sandwich(Hc, X, w, r0 + X @ (Mc @ th - u_cur), Mc, cluster)
        m = cand.index(s)
        size, sig = float(th[m]), float(math.sqrt(max(cv[m, m], 0.0)))
        if not abs(size) > z_threshold * sig:
            rejected = (s, size, sig)
            break
        jumps, M, theta, cov = cand, Mc, th, cv
        jumps = _relocate(N, b, jumps, K, S)  # greedy picks can straddle two true losses: move each to its best
        M = _model_matrix(jumps, K, S)
        theta, H, _ = _fit(N, b, M)
        cov = _sandwich(H, X, w, r0 + X @ (M @ theta - u_cur), M, cluster)
    return jumps, theta, cov, M, rejected


def _relocate(N: np.ndarray, b: np.ndarray, jumps: list[int], K: int, S: int) -> list[int]:
    """Each jump moved, the others held, to the step where the χ² is lowest, until none moves."""
    jumps = sorted(jumps)
    for _ in range(2 * len(jumps) + 2):
        moved = False
        for m in range(len(jumps)):
            others = jumps[:m] + jumps[m + 1:]
            best = (_fit(N, b, _model_matrix(jumps, K, S))[2], jumps[m])
            for s in range(1, K):
                if s in others or s == jumps[m]:
                    continue
                red = _fit(N, b, _model_matrix(sorted(others + [s]), K, S))[2]
                if red > best[0] * (1 + 1e-12) + 1e-300:
                    best = (red, s)
            if best[1] != jumps[m]:
                jumps = sorted(others + [best[1]])
                moved = True
        if not moved:
            break
    return jumps
