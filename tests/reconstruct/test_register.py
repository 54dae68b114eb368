"""Registration of two poses of one object: accuracy against a known transform, honesty of the predicted
error, and the refusals (ambiguous symmetric object, no overlap). Synthetic clouds: fast."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import trimesh

from calib.rig import rotation_about_axis
from reconstruct.pointcloud import PointCloud
from reconstruct.register import (RegistrationOptions, point_displacement_rms, predicted_displacement_rms,
                                  register_clouds, rotation_angle_deg, transform_cloud)

SIGMA = 0.05


def asymmetric_object() -> trimesh.Trimesh:
    """A 60 x 40 x 30 mm block with a sphere on one corner and a post on another (no symmetry), z >= 0."""
    import manifold3d as m3

    body = m3.Manifold.cube([60, 40, 30]).translate([-30, -20, 0])
    ball = m3.Manifold.sphere(12, 48).translate([22, 12, 30])
    post = m3.Manifold.cylinder(25, 6, 6, 32).translate([-20, -10, 30])
    mesh = (body + ball + post).to_mesh()
    return trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts), process=False)


def cylinder_object() -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=25, height=50, sections=128)
    m.apply_translation([0, 0, 25])
    return m


def scan(mesh: trimesh.Trimesh, R: np.ndarray, n: int, rng: np.random.Generator, *, keep=None,
         sigma: float = SIGMA) -> tuple[PointCloud, np.ndarray, np.ndarray]:
    """Surface samples of ``mesh`` turned by R and set on z = 0, without the underside (a turntable never
    sees it), noise ``sigma`` along the normal. Returns the cloud and the object-to-scan (R, t)."""
    p, fi = trimesh.sample.sample_surface(mesh, 3 * n, seed=int(rng.integers(1 << 30)))
    nrm = mesh.face_normals[fi] @ R.T
    p = p @ R.T
    t = np.array([0.0, 0.0, -p[:, 2].min()]) + np.r_[rng.normal(0, 5, 2), 0]
    p = p + t
    ok = nrm[:, 2] > -0.2 if keep is None else keep(p, nrm)
    p, nrm = p[ok][:n], nrm[ok][:n]
    p = p + rng.normal(0, sigma, (len(p), 1)) * nrm
    s = np.full(len(p), sigma)
    return PointCloud(p, normals=nrm, sigma=s, sigma_noise=s), R, t


def _true(Rt, tt, Rs, ts):
    R = Rt @ Rs.T
    return R, tt - R @ ts


def test_registers_a_turned_over_object_without_a_guess():
    rng = np.random.default_rng(1)
    obj = asymmetric_object()
    a, Ra, ta = scan(obj, np.eye(3), 20_000, rng)
    Rb0 = rotation_about_axis(np.array([1.0, 0.3, 0.0]), math.radians(100)) @ rotation_about_axis(
        np.array([0, 0, 1.0]), 0.7)
    b, Rb, tb = scan(obj, Rb0, 20_000, rng)
    reg = register_clouds(a, b, RegistrationOptions(hypotheses=64))
    R, t = _true(Ra, ta, Rb, tb)
    v = np.asarray(obj.vertices) @ Rb.T + tb
    err = point_displacement_rms(reg.R_target_source, reg.t_target_source, R, t, v)
    assert reg.trusted, reg.problems
    assert err < 0.02
    assert rotation_angle_deg(reg.R_target_source @ R.T) < 0.02
    assert 0.2 < reg.overlap < 0.95
    assert 0.7 < reg.fit_ratio < 1.4  # the σ given are the noise's
    pred = predicted_displacement_rms(reg.covariance, reg.centre_mm, v @ R.T + t)
    assert 0.0 < pred < 0.02
    json.dumps(reg.to_dict())  # JSON-ready


def test_ranking_on_a_subsample_then_finishing_on_all_points():
    """The candidates ranked on 3000 of 20000 points; the chosen finished on all: as accurate, and its pairs
    are all the points' (not the subsample's)."""
    rng = np.random.default_rng(4)
    obj = asymmetric_object()
    a, Ra, ta = scan(obj, np.eye(3), 20_000, rng)
    b, Rb, tb = scan(obj, rotation_about_axis(np.array([0.2, 1.0, 0.0]), math.radians(80)), 20_000, rng)
    reg = register_clouds(a, b, RegistrationOptions(hypotheses=48, rank_points=3000))
    R, t = _true(Ra, ta, Rb, tb)
    v = np.asarray(obj.vertices) @ Rb.T + tb
    assert reg.trusted, reg.problems
    assert point_displacement_rms(reg.R_target_source, reg.t_target_source, R, t, v) < 0.02
    assert reg.pairs > 5000 and "finish" in reg.seconds


def test_points_with_a_near_zero_sigma_do_not_take_over():
    """5 % of the points claim σ 1e-9 mm (``sigma_noise`` is the noise along the normal: 0 where the stripe
    noise runs along the surface): a pair of two such points would weigh 1e15 times the others, but its
    residual is then thousands of σ and the robust cut leaves it out; the fit stays within 0.02 mm and
    its fit ratio about 1."""
    rng = np.random.default_rng(5)
    obj = asymmetric_object()
    a, Ra, ta = scan(obj, np.eye(3), 15_000, rng)
    b, Rb, tb = scan(obj, rotation_about_axis(np.array([1.0, 0.0, 0.0]), math.radians(100)), 15_000, rng)
    for c in (a, b):
        c.sigma_noise[rng.random(len(c)) < 0.05] = 1e-9
    R, t = _true(Ra, ta, Rb, tb)
    v = np.asarray(obj.vertices) @ Rb.T + tb
    reg = register_clouds(a, b, RegistrationOptions(hypotheses=48))
    assert reg.trusted, reg.problems
    assert point_displacement_rms(reg.R_target_source, reg.t_target_source, R, t, v) < 0.02
    assert 0.7 < reg.fit_ratio < 1.6


@pytest.mark.slow
def test_predicted_error_is_honest_over_seeds():
    """Observed error against the predicted one over 10 noise draws and poses (white noise): about 1."""
    obj = asymmetric_object()
    obs, pred = [], []
    for seed in range(10):
        rng = np.random.default_rng(100 + seed)
        a, Ra, ta = scan(obj, np.eye(3), 6_000, rng, sigma=0.1)
        Rb0 = rotation_about_axis(rng.normal(size=3), math.radians(rng.uniform(60, 150)))
        b, Rb, tb = scan(obj, Rb0, 6_000, rng, sigma=0.1)
        reg = register_clouds(a, b, RegistrationOptions(hypotheses=48, seed=seed))
        if not reg.trusted:  # the block is nearly symmetric from some views: refused as ambiguous, rightly
            assert "ambiguous" in reg.problems[0]
            continue
        R, t = _true(Ra, ta, Rb, tb)
        v = np.asarray(obj.vertices) @ Rb.T + tb
        obs.append(point_displacement_rms(reg.R_target_source, reg.t_target_source, R, t, v))
        pred.append(predicted_displacement_rms(reg.covariance, reg.centre_mm, v @ R.T + t))
    assert len(obs) >= 6
    ratio = math.sqrt(np.mean(np.square(obs)) / np.mean(np.square(pred)))
    assert 0.6 < ratio < 1.6, (ratio, obs, pred)


def test_wrong_transform_is_far_from_the_truth():
    """The error measure can fail: a transform 0.1° off moves the object's points by more than 0.02 mm."""
    v = np.asarray(asymmetric_object().vertices)
    R = rotation_about_axis(np.array([0, 1.0, 0]), math.radians(0.1))
    assert point_displacement_rms(R, np.zeros(3), np.eye(3), np.zeros(3), v) > 0.02


def test_symmetric_object_is_refused_as_ambiguous():
    rng = np.random.default_rng(2)
    cyl = cylinder_object()
    a, _, _ = scan(cyl, np.eye(3), 8_000, rng)
    b, _, _ = scan(cyl, rotation_about_axis(np.array([0, 0, 1.0]), 1.0), 8_000, rng)
    reg = register_clouds(a, b, RegistrationOptions(hypotheses=32))
    assert not reg.trusted
    assert "ambiguous" in reg.problems[0]


def test_no_overlap_is_refused():
    rng = np.random.default_rng(3)
    obj = asymmetric_object()
    # the ball's cap in one scan, the post in the other (each scan's own placement on the table is random)
    ball = lambda p, n: np.linalg.norm(p - (p.min(0) + [52, 32, 30]), axis=1) < 13  # noqa: E731
    post = lambda p, n: (np.linalg.norm(p[:, :2] - (p.min(0)[:2] + [10, 10]), axis=1) < 7) & (p[:, 2] > 31)  # noqa: E731
    a, _, _ = scan(obj, np.eye(3), 4_000, rng, keep=ball)
    b, _, _ = scan(obj, np.eye(3), 4_000, rng, keep=post)
    reg = register_clouds(a, b, RegistrationOptions(hypotheses=32))
    assert not reg.trusted
    assert any(("does not overlap" in p) or ("does not fit" in p) or ("ambiguous" in p) for p in reg.problems)


def test_too_few_points_is_one_line():
    from calib.errors import FabScanError

    a = PointCloud(np.random.default_rng(0).normal(size=(20, 3)))
    with pytest.raises(FabScanError, match="too few to register"):
        register_clouds(a, a)


def test_transform_cloud_moves_normals_too():
    c = PointCloud(np.array([[1.0, 0, 0]]), normals=np.array([[1.0, 0, 0]]))
    R = rotation_about_axis(np.array([0, 0, 1.0]), math.pi / 2)
    m = transform_cloud(c, R, np.array([0, 0, 5.0]))
    assert np.allclose(m.positions, [[0, 1, 5]]) and np.allclose(m.normals, [[0, 1, 0]])


def _real_half_views(points_mm: np.ndarray, rng: np.random.Generator):
    """Two views of a real scan that overlap in part: the points on either side of a vertical cut (each keeps
    70 % of the object along a random horizontal direction, 40 % shared), split between the views so that no
    point is in both; the second turned over by 60-180 degrees about a random axis and moved. Returns the
    views (with PCA normals, no σ) and the true source-to-target transform."""
    from reconstruct.pointcloud import estimate_normals

    u = rng.normal(size=2)
    u /= np.linalg.norm(u)
    s = points_mm[:, :2] @ u
    lo, hi = np.quantile(s, [0.3, 0.7])
    half = rng.random(len(points_mm)) < 0.5
    a, b = points_mm[(s < hi) & half], points_mm[(s > lo) & ~half]
    R = rotation_about_axis(rng.normal(size=3), math.radians(rng.uniform(60, 180)))
    t = rng.normal(0, 30, 3)
    A = estimate_normals(PointCloud(a))
    B = estimate_normals(PointCloud(b @ R.T + t))
    return A, B, R.T, -R.T @ t


@pytest.mark.parametrize("name", ["blueDuck", "smallDuck"])
def test_real_fabscan100_half_views_register_without_a_guess(name, shared_data):
    """Real, noisy FabScan100 scans (no σ): two half-views turned over against each other register without
    a guess, or are refused — never trusted and wrong. Measured over 8 draws each of three ducks: 22 of 24
    trusted, within 0.04-0.52 degrees and 0.03-0.30 mm over the source's points (0.11-1.13 degrees and
    0.05-0.48 mm with the one-sided point-to-plane residual); the 2 refused were wrong poses (129-131 degrees
    off). Without refining more search results when the first fits are weak, 3 of 5 duckHQ views were
    refused: a wrong orientation overlapped more on the coarse grid than the right one."""
    from reconstruct.export import read_pcd

    d = read_pcd(shared_data("fabscan100", "scans", f"{name}.pcd"))
    p = 10.0 * np.column_stack([d["x"], -d["z"], d["y"]]).astype(float)  # cm, y up -> mm, z up
    rng = np.random.default_rng(0)
    trusted = 0
    for _ in range(5):
        A, B, R, t = _real_half_views(p, rng)
        reg = register_clouds(A, B)
        if not reg.trusted:
            continue
        trusted += 1
        assert rotation_angle_deg(reg.R_target_source @ R.T) < 1.0
        assert point_displacement_rms(reg.R_target_source, reg.t_target_source, R, t, B.positions) < 0.45
    assert trusted >= 4


@pytest.mark.parametrize("name", ["cup", "UHU"])
def test_real_fabscan100_surfaces_of_revolution_are_refused_or_warned(name, shared_data):
    """A real cup and a glue stick (surfaces of revolution; the cup's handle too small to fix it): never merged
    silently — refused as ambiguous, or trusted with a warning that another orientation fits nearly as well.
    Measured: all five cup draws refused (with the one-sided point-to-plane residual one was trusted 170.6
    degrees off, its right orientation overlapping 0.40 against the wrong one's 0.47, then with the warning);
    the glue stick's: four trusted within 0.19-0.69 degrees with the warning (its rotation about its axis is
    what the data leave loose), one refused."""
    from reconstruct.export import read_pcd

    d = read_pcd(shared_data("fabscan100", "scans", f"{name}.pcd"))
    p = 10.0 * np.column_stack([d["x"], -d["z"], d["y"]]).astype(float)
    rng = np.random.default_rng(0)
    for _ in range(5 if name == "cup" else 2):
        A, B, R, t = _real_half_views(p, rng)
        reg = register_clouds(A, B)
        if reg.trusted:
            assert any("nearly as well" in w for w in reg.warnings), (rotation_angle_deg(reg.R_target_source @ R.T),
                                                                       reg.warnings)
        else:
            assert "ambiguous" in reg.problems[0]
