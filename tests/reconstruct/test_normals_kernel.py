"""The compiled PCA normals against LAPACK's eigh, and their degenerate neighbourhoods."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from reconstruct.normals_kernel import pca_normals_from_neighbours


def _lapack(p: np.ndarray, idx: np.ndarray) -> np.ndarray:
    nb = p[idx] - p[idx].mean(axis=1, keepdims=True)
    return np.linalg.eigh(np.matmul(nb.transpose(0, 2, 1), nb))[1][:, :, 0]


def test_matches_lapack_on_noisy_curved_surfaces() -> None:
    rng = np.random.default_rng(4)
    # a cone side, a sphere cap and a saddle, 0.02 mm noise on mm-scale neighbourhoods, far from the origin
    u, v = rng.uniform(0, 2 * np.pi, 6000), rng.uniform(0, 80, 6000)
    cone = np.column_stack([(40 - v / 4) * np.cos(u), (40 - v / 4) * np.sin(u), v])
    th, ph = rng.uniform(0, 2 * np.pi, 6000), rng.uniform(0, 1.2, 6000)
    sphere = 30 * np.column_stack([np.sin(ph) * np.cos(th), np.sin(ph) * np.sin(th), np.cos(ph)]) + [200, 0, 50]
    x, y = rng.uniform(-20, 20, (2, 6000))
    saddle = np.column_stack([x, y, (x * x - y * y) / 40]) + [-300, 100, 0]
    p = np.vstack([cone, sphere, saddle]) + rng.normal(0, 0.02, (18000, 3))
    _, idx = cKDTree(p).query(p, k=17)
    got, want = pca_normals_from_neighbours(p, idx), _lapack(p, idx)
    assert np.allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-12)
    angle = np.arccos(np.clip(np.abs(np.einsum("ni,ni->n", got, want)), 0.0, 1.0))
    assert angle.max() < 1e-6  # radians; the sign is free


def test_exact_plane_gives_its_normal() -> None:
    rng = np.random.default_rng(1)
    n = np.array([1.0, 2.0, -2.0]) / 3.0
    a = np.cross(n, [1.0, 0.0, 0.0]); a /= np.linalg.norm(a)
    b = np.cross(n, a)
    p = rng.uniform(-5, 5, (500, 1)) * a + rng.uniform(-5, 5, (500, 1)) * b + [10.0, -3.0, 7.0]
    _, idx = cKDTree(p).query(p, k=12)
    got = pca_normals_from_neighbours(p, idx)
    assert np.abs(np.abs(got @ n) - 1.0).max() < 1e-9


def test_degenerate_neighbourhoods_give_unit_vectors() -> None:
    line = np.column_stack([np.linspace(0, 10, 20), np.zeros(20), np.zeros(20)])
    same = np.ones((20, 3))
    for p in (line, same):
        idx = np.tile(np.arange(20), (20, 1))
        got = pca_normals_from_neighbours(p, idx)
        assert np.allclose(np.linalg.norm(got, axis=1), 1.0)
    got = pca_normals_from_neighbours(line, np.tile(np.arange(20), (3, 1)))
    assert np.abs(got[:, 0]).max() < 1e-12  # orthogonal to the line


def test_bad_inputs() -> None:
    p = np.zeros((5, 3))
    with pytest.raises(ValueError, match="outside"):
        pca_normals_from_neighbours(p, np.array([[0, 5]]))
    with pytest.raises(ValueError, match="need"):
        pca_normals_from_neighbours(p[:, :2], np.array([[0, 1]]))
