"""Propagating the camera calibration's uncertainty into a later least-squares solve."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def camera_covariance_contribution(
    J: np.ndarray,
    residuals_for: Callable[[np.ndarray], np.ndarray],
    intrinsics: np.ndarray,
    intrinsics_cov: np.ndarray,
) -> np.ndarray:
    """Covariance (n,n) that the camera intrinsics' uncertainty adds to a solve's parameters.

    ``J`` (m,n) is the solve's (weighted) Jacobian at its optimum x*; ``residuals_for(intr)`` the
    same weighted residuals (m,) at x* computed with other intrinsics. To first order the optimum
    moves by ``dx/dθ = −(JᵀJ)⁻¹ Jᵀ ∂r/∂θ`` when the intrinsics θ change, so the intrinsics'
    covariance Σθ adds ``(dx/dθ) Σθ (dx/dθ)ᵀ`` (the camera's errors are independent of this solve's
    data). Intrinsics with zero variance (held fixed) are skipped.
    """
    theta = np.asarray(intrinsics, float)
    C = np.asarray(intrinsics_cov, float)
    idx = [i for i in range(len(theta)) if C[i, i] > 0]
    if not idx:
        return np.zeros((J.shape[1], J.shape[1]))
    r0 = residuals_for(theta)
    Jt = np.empty((len(r0), len(idx)))
    for j, i in enumerate(idx):
        h = 1e-3 * np.sqrt(C[i, i])  # a fraction of the parameter's own uncertainty
        tp = theta.copy()
        tp[i] += h
        Jt[:, j] = (residuals_for(tp) - r0) / h
    dx = -np.linalg.solve(J.T @ J, J.T @ Jt)
    return dx @ C[np.ix_(idx, idx)] @ dx.T


def cluster_score_outer(contributions: np.ndarray, cluster: np.ndarray) -> tuple[np.ndarray, int]:
    """The "meat" of a cluster-robust (sandwich) covariance: ``sum_g s_g s_g^T`` with ``s_g`` the sum of the
    rows of ``contributions`` (m, n) — each residual's ``J_i^T w_i r_i`` — over the residuals of cluster g,
    ``cluster`` (m,) a label per residual; and the number of clusters G (for the small-sample factor
    ``G / (G - 1)`` the callers apply). Residuals of one cluster may be correlated in any way, those of
    different clusters not."""
    labels, inverse = np.unique(cluster, return_inverse=True)
    scores = np.zeros((len(labels), contributions.shape[1]))
    np.add.at(scores, inverse.reshape(-1), contributions)
    return scores.T @ scores, len(labels)
