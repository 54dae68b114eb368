"""PCA normals from k-nearest-neighbour lists, compiled (numba): no (N, k, 3) gather, no batched LAPACK call.

:func:`pca_normals_from_neighbours` gives, for each point, the eigenvector of the smallest eigenvalue of its
neighbours' scatter matrix ``sum_k (x_k - m)(x_k - m)^T`` (``m`` their mean) — what
``np.linalg.eigh`` of that matrix gives, up to sign — from the neighbour indices directly: the mean and the
centred sums in two passes over the neighbours, the smallest eigenvalue in closed form (the trigonometric
solution of the characteristic cubic on the matrix scaled to unit size), its eigenvector as the largest cross
product of two rows of ``A - λ I``. On a scan's cloud the normals agree with LAPACK's within 1e-7 rad wherever the
smallest eigenvalue is separated from the next (a surface); where it is not (a line of points, an isotropic
blob) any unit vector in the degenerate space is as right, and one of them is returned. Units are those of
the positions; the normals are unit vectors in the same frame. Compiled once, cached beside this file.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

__all__ = ["pca_normals_from_neighbours"]


@nb.njit(cache=True, inline="always")
def _smallest_eigvec(a00, a01, a02, a11, a12, a22):  # pragma: no cover - compiled
    """Unit eigenvector of the smallest eigenvalue of the symmetric 3x3 matrix [[a00 a01 a02] [. a11 a12]
    [. . a22]]; (0, 0, 1) for the zero matrix or a multiple of the identity."""
    s = max(abs(a00), abs(a01), abs(a02), abs(a11), abs(a12), abs(a22))
    if not s > 0.0:
        return 0.0, 0.0, 1.0
    a00 /= s
    a01 /= s
    a02 /= s
    a11 /= s
    a12 /= s
    a22 /= s
    q = (a00 + a11 + a22) / 3.0
    b00 = a00 - q
    b11 = a11 - q
    b22 = a22 - q
    off = a01 * a01 + a02 * a02 + a12 * a12
    p2 = (b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * off) / 6.0
    if not p2 > 0.0:
        return 0.0, 0.0, 1.0
    p = math.sqrt(p2)
    det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02))
    r = det / (2.0 * p2 * p)
    r = min(1.0, max(-1.0, r))
    phi = math.acos(r) / 3.0
    lam = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)  # the smallest of q + 2p cos(phi + 2πj/3)
    r0x, r0y, r0z = a00 - lam, a01, a02
    r1x, r1y, r1z = a01, a11 - lam, a12
    r2x, r2y, r2z = a02, a12, a22 - lam
    # the eigenvector is orthogonal to every row: the largest cross product of two rows is the best-conditioned
    c0x, c0y, c0z = r0y * r1z - r0z * r1y, r0z * r1x - r0x * r1z, r0x * r1y - r0y * r1x
    c1x, c1y, c1z = r0y * r2z - r0z * r2y, r0z * r2x - r0x * r2z, r0x * r2y - r0y * r2x
    c2x, c2y, c2z = r1y * r2z - r1z * r2y, r1z * r2x - r1x * r2z, r1x * r2y - r1y * r2x
    n0 = c0x * c0x + c0y * c0y + c0z * c0z
    n1 = c1x * c1x + c1y * c1y + c1z * c1z
    n2 = c2x * c2x + c2y * c2y + c2z * c2z
    if n0 >= n1 and n0 >= n2:
        vx, vy, vz, nn = c0x, c0y, c0z, n0
    elif n1 >= n2:
        vx, vy, vz, nn = c1x, c1y, c1z, n1
    else:
        vx, vy, vz, nn = c2x, c2y, c2z, n2
    if not nn > 0.0:  # two smallest equal (a line of points): any vector orthogonal to the largest row
        if abs(r0x) + abs(r0y) + abs(r0z) > 0.0:
            ux, uy, uz = r0x, r0y, r0z
        elif abs(r1x) + abs(r1y) + abs(r1z) > 0.0:
            ux, uy, uz = r1x, r1y, r1z
        else:
            ux, uy, uz = r2x, r2y, r2z
        if abs(ux) < 0.9:
            vx, vy, vz = 0.0, uz, -uy  # u x (1, 0, 0)
        else:
            vx, vy, vz = -uz, 0.0, ux  # u x (0, 1, 0)
        nn = vx * vx + vy * vy + vz * vz
        if not nn > 0.0:
            return 0.0, 0.0, 1.0
    inv = 1.0 / math.sqrt(nn)
    return vx * inv, vy * inv, vz * inv


@nb.njit("(f8[:, ::1], i8[:, ::1], f8[:, ::1])", cache=True, nogil=True)
def _normals(p, idx, out):  # pragma: no cover - compiled
    n, k = idx.shape
    for i in range(n):
        mx = 0.0
        my = 0.0
        mz = 0.0
        for j in range(k):
            q = idx[i, j]
            mx += p[q, 0]
            my += p[q, 1]
            mz += p[q, 2]
        mx /= k
        my /= k
        mz /= k
        a00 = a01 = a02 = a11 = a12 = a22 = 0.0
        for j in range(k):
            q = idx[i, j]
            dx = p[q, 0] - mx
            dy = p[q, 1] - my
            dz = p[q, 2] - mz
            a00 += dx * dx
            a01 += dx * dy
            a02 += dx * dz
            a11 += dy * dy
            a12 += dy * dz
            a22 += dz * dz
        out[i, 0], out[i, 1], out[i, 2] = _smallest_eigvec(a00, a01, a02, a11, a12, a22)


def pca_normals_from_neighbours(positions: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """Unit PCA normals (N,3) of ``positions`` (M,3) over each row of ``neighbours`` (N,k) (indices into
    ``positions``; row i the neighbourhood of the i-th normal). Releases the GIL: call it on chunks from
    several threads. Signs are arbitrary (orient them afterwards)."""
    p = np.ascontiguousarray(positions, dtype=np.float64)
    idx = np.ascontiguousarray(neighbours, dtype=np.int64)
    if p.ndim != 2 or p.shape[1] != 3 or idx.ndim != 2 or idx.shape[1] < 1:
        raise ValueError(f"need (M,3) positions and (N,k) neighbours, got {p.shape} and {idx.shape}")
    if idx.size and (idx.min() < 0 or idx.max() >= len(p)):
        raise ValueError("neighbour indices outside the positions")
    out = np.empty((len(idx), 3), dtype=np.float64)
    _normals(p, idx, out)
    return out
