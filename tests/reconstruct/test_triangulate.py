"""Ray-plane triangulation: hand-computable cases, degenerate rays, the turntable rotation, Ciclop's
worked example, and the first-order uncertainty against Monte Carlo."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from calib.camera_model import pinhole_model, project
from calib.rig import Laser, LaserAxis, Rig, Turntable, rotation_about_axis
from reconstruct.triangulate import (Triangulator, column_noise_vectors, plane_covariance_at_step,
                                     point_covariance, pixel_rays, ray_column_derivative, triangulate_rays,
                                     turntable_covariance, worst_sigma)

SHARED = Path(__file__).parents[2].parent / "shared" / "data"


def _rig(plane, turntable=None, uncertainty=None, axis=None) -> Rig:
    tt = turntable or Turntable(point=[0.0, 50.0, 300.0], axis=[0.0, -1.0, 0.0])
    return Rig(camera=Path("unused.cameramodel"), turntable=tt, lasers=[Laser(0, plane, axis)],
               uncertainty=uncertainty or {})


def test_pinhole_hand_cases():
    model = pinhole_model(1000.0, 1000.0, 320.0, 240.0, (640, 480))
    # plane z = 500: pixel (420, 240) sees (0.1, 0, 1) * 500
    pts, ok = triangulate_rays(pixel_rays(model, [[420.0, 240.0], [320.0, 140.0]]), np.array([0, 0, 1, 500.0]))
    assert ok.all()
    np.testing.assert_allclose(pts, [[50.0, 0.0, 500.0], [0.0, -50.0, 500.0]], atol=1e-9)
    # plane x + z = 400 (n = (1,0,1)/√2, d = 400/√2): the centre ray meets it at z = 400,
    # pixel (520, 240) → ray (0.2, 0, 1): 1.2 z = 400
    n = np.array([1.0, 0.0, 1.0]) / math.sqrt(2.0)
    pts, ok = triangulate_rays(pixel_rays(model, [[320.0, 240.0], [520.0, 240.0]]),
                               np.r_[n, 400.0 / math.sqrt(2.0)])
    np.testing.assert_allclose(pts, [[0.0, 0.0, 400.0], [400.0 / 6.0, 0.0, 400.0 / 1.2]], atol=1e-9)


def test_degenerate_rays_are_dropped_not_far():
    model = pinhole_model(1000.0, 1000.0, 320.0, 240.0, (640, 480))
    plane = np.array([1.0, 0.0, 0.0, 10.0])  # x = 10: the optical axis is parallel to it
    px = np.array([[320.0, 240.0], [320.3, 100.0], [420.0, 240.0], [220.0, 240.0]])
    pts, ok = triangulate_rays(pixel_rays(model, px), plane)
    # centre ray parallel, a ray 0.3 px off nearly parallel (would be 33 m away), a ray meeting it
    # behind the camera (x < 0 side): all dropped; the one at +100 px meets it at z = 100
    assert ok.tolist() == [False, False, True, False]
    assert np.isnan(pts[~ok]).all()
    np.testing.assert_allclose(pts[2], [10.0, 0.0, 100.0], atol=1e-9)
    tri = Triangulator(_rig(plane), model)
    out = tri.triangulate(px, 0, 0, 0)
    assert len(out) == 1 and out.kept.tolist() == [False, False, True, False]
    assert np.isfinite(out.positions).all()


@pytest.mark.parametrize("direction", [1, -1])
def test_turntable_rotation_maps_back(direction):
    """A point fixed on the object, seen at several steps, triangulates to the same object point."""
    model = pinhole_model(1400.0, 1400.0, 640.0, 480.0, (1280, 960))
    tt = Turntable(point=[0.5, 51.4, 303.0], axis=[-0.01, -0.989, -0.149], steps_per_revolution=3200,
                   direction=direction)
    p_obj = np.array([[20.0, -5.0, 30.0], [-12.0, 18.0, 60.0]])
    for step in (0, 137, 800, -1100, 2900):
        p_cam = tt.object_to_camera(p_obj, step)
        # a plane through both camera points, not containing the camera centre
        n = np.cross(p_cam[1] - p_cam[0], [0.0, 1.0, 0.3])
        n /= np.linalg.norm(n)
        plane = np.r_[n, n @ p_cam[0]]
        tri = Triangulator(_rig(plane, tt), model)
        out = tri.triangulate(project(model, p_cam), 0, 0, step)
        np.testing.assert_allclose(out.points_cam, p_cam, atol=1e-6)
        np.testing.assert_allclose(out.positions, p_obj, atol=1e-6)
        # and the step's rotation is the right-handed turn about the axis: seen at step s, the point
        # sits where the step-0 point turned by direction·2π·s/spr lies
        R, t = tt.T_cam_table()
        turned = rotation_about_axis(tt.axis, tt.angle(step)) @ (tt.object_to_camera(p_obj[0], 0) - t) + t
        np.testing.assert_allclose(p_cam[0], turned, atol=1e-9)


def test_ciclop_worked_example():
    """Ciclop's notebook 6: pixel → camera point → world point at the table angle, to 0.01 mm.

    Conventions derived from the published numbers: ``Xc = R_world Xw + t_world`` (the world, i.e. the
    turntable frame, seen from the camera), ``Xw_theta = R_worldᵀ (Xc - t_world)`` and
    ``Xw = Rz(theta) Xw_theta``: undoing a table turned by -theta right-handed about the up axis.
    """
    path = SHARED / "ciclop" / "reference" / "published_values.json"
    if not path.is_file():
        pytest.skip(f"real reference data not present: {path}")
    ex = json.loads(path.read_text())["worked_example_notebook_6"]
    K = ex["K"]
    model = pinhole_model(K["fx"], K["fy"], K["cx"], K["cy"], (960, 1280))
    plane = np.r_[ex["laser_plane"]["n"], ex["laser_plane"]["d_mm"]]
    R_world, t_world = np.array(ex["R_world"], float), np.array(ex["t_world_mm"], float)
    spr = 360_000
    step = -ex["theta_deg"] / 360.0 * spr  # our table angle is -theta
    tt = Turntable(point=t_world, axis=R_world[:, 2], steps_per_revolution=spr, direction=1)
    tri = Triangulator(_rig(plane, tt), model)
    out = tri.triangulate(np.array([ex["uv"]]), 0, 0, step)
    np.testing.assert_allclose(out.points_cam[0], ex["Xc_mm"], atol=0.01)
    # our turntable frame's x axis is the camera's x projected on the table; Ciclop's is another
    # horizontal direction: the two differ by a fixed turn about z
    R_ours, _ = tt.T_cam_table()
    C = R_world.T @ R_ours
    np.testing.assert_allclose(C[2], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(C @ tt.camera_to_object(out.points_cam[0], 0), ex["Xw_theta_mm"], atol=0.01)
    np.testing.assert_allclose(C @ out.positions[0], ex["Xw_mm"], atol=0.01)
    # the tolerance can fail: the opposite rotation sign misses by tens of mm
    wrong = Triangulator(_rig(plane, Turntable(t_world, R_world[:, 2], spr, -1)), model)
    assert np.linalg.norm(C @ wrong.triangulate(np.array([ex["uv"]]), 0, 0, step).positions[0]
                          - ex["Xw_mm"]) > 10.0


def _spd(rng, n, scale):
    A = rng.normal(size=(n, n)) * scale
    return A @ A.T


def test_point_sigma_matches_monte_carlo():
    """First-order sigma from the plane covariance and the column noise vs the spread of re-triangulations."""
    rng = np.random.default_rng(1)
    model = pinhole_model(1400.0, 1400.0, 640.0, 480.0, (1280, 960), np.array([0.07, -0.2, 0.0, 0.0, 0.1]))
    n = np.array([0.87, -0.075, 0.486])
    n /= np.linalg.norm(n)
    plane = np.r_[n, 143.6]
    # a plane covariance: tangent normal noise (1e-3 rad) and distance noise (0.05 mm), correlated
    T = np.linalg.svd(np.eye(3) - np.outer(n, n))[0][:, :2]
    B = np.zeros((4, 3))
    B[:3, :2] = T * 2e-4
    B[3, 2] = 0.02
    B[3, 0] = 0.01
    P = B @ B.T
    s_px = 0.15
    px = np.array([[900.0, 300.0], [700.0, 600.0], [1100.0, 900.0]])
    rays = pixel_rays(model, px)
    X, ok = triangulate_rays(rays, plane)
    assert ok.all()
    du = ray_column_derivative(model, px)
    m = 6000
    for use_plane, use_px in ((True, True), (True, False), (False, True)):
        cov = point_covariance(rays, X, plane, P if use_plane else None, du if use_px else None, s_px)
        sig = worst_sigma(cov)
        q = plane + (rng.normal(size=(m, 3)) @ B.T if use_plane else np.zeros((m, 4)))
        q = q / np.linalg.norm(q[:, :3], axis=1, keepdims=True)
        pp = px[None] + (np.stack([rng.normal(size=(m, len(px))) * s_px, np.zeros((m, len(px)))], -1)
                         if use_px else 0.0)
        pp = np.broadcast_to(pp, (m, len(px), 2))
        r = pixel_rays(model, pp.reshape(-1, 2)).reshape(m, len(px), 3)
        samples = r * (q[:, None, 3] / np.einsum("mjk,mk->mj", r, q[:, :3]))[..., None]
        for j in range(len(px)):
            emp = np.cov(samples[:, j].T)
            np.testing.assert_allclose(worst_sigma(emp[None])[0], sig[j], rtol=0.08)
            np.testing.assert_allclose(emp, cov[j], atol=0.1 * sig[j] ** 2)


def test_stepper_plane_covariance_matches_monte_carlo():
    rng = np.random.default_rng(2)
    n = np.array([0.87, -0.075, 0.486])
    n /= np.linalg.norm(n)
    laser = Laser(0, np.r_[n, 143.6], LaserAxis([146.5, -12.4, 32.0], [-0.01, -0.99, -0.13]), 3200)
    T = np.linalg.svd(np.eye(3) - np.outer(n, n))[0][:, :2]
    B = np.zeros((4, 3))
    B[:3, :2] = T * 2e-3
    B[3, 2] = 0.05
    unc = {"plane_cov": (B @ B.T).tolist(), "axis_point_cov": (np.eye(3) * 0.2**2).tolist(),
           "axis_direction_cov": None}
    assert np.allclose(plane_covariance_at_step(laser, unc, 0), B @ B.T)
    C = plane_covariance_at_step(laser, unc, 100)
    samples = []
    for _ in range(3000):
        q = laser.plane + B @ rng.normal(size=3)
        a = laser.axis.point + rng.normal(size=3) * 0.2
        samples.append(Laser(0, q, LaserAxis(a, laser.axis.direction), 3200).plane_at_step(100))
    emp = np.cov(np.array(samples).T)
    np.testing.assert_allclose(np.sqrt(np.diag(emp)), np.sqrt(np.diag(C)), rtol=0.1, atol=1e-6)
    # the axis point matters at step 100 (it moves d), so the step-0 covariance alone would be too small
    assert C[3, 3] > 1.5 * (B @ B.T)[3, 3]


def test_triangulator_sigma_only_with_uncertainty():
    model = pinhole_model(1000.0, 1000.0, 320.0, 240.0, (640, 480))
    plane = np.array([0.0, 0.0, 1.0, 500.0])
    px = np.array([[400.0, 200.0]])
    assert Triangulator(_rig(plane), model).triangulate(px, 0, 0, 0).sigma is None
    unc = {"lasers": {"0": {"plane_cov": (np.diag([0, 0, 0, 0.1**2])).tolist(), "stripe_sigma_px": 0.0}}}
    s = Triangulator(_rig(plane, uncertainty=unc), model).triangulate(px, 0, 0, 0).sigma
    ray = np.array([0.08, -0.04, 1.0])
    np.testing.assert_allclose(s, 0.1 * np.linalg.norm(ray), rtol=1e-9)  # X = r·d, d ± 0.1 mm
    assert Triangulator(_rig(plane, uncertainty=unc), model, with_sigma=False).triangulate(px, 0, 0, 0).sigma is None


def test_point_covariance_turns_into_the_turntable_frame():
    """The object-frame covariance is the camera-frame one turned with the points: same eigenvalues,
    and its direction of largest spread is the camera-frame one mapped through the same rotation."""
    model = pinhole_model(1000.0, 1000.0, 320.0, 240.0, (640, 480))
    plane = np.array([0.0, 0.0, 1.0, 500.0])
    px = np.array([[400.0, 200.0], [250.0, 300.0]])
    tt = Turntable(point=[0.0, 50.0, 300.0], axis=[0.1, -1.0, 0.05])
    unc = {"lasers": {"0": {"plane_cov": (np.diag([0, 0, 0, 0.1**2])).tolist(), "stripe_sigma_px": 0.0}}}
    tri = Triangulator(_rig(plane, tt, uncertainty=unc), model)
    step = 437
    tp = tri.triangulate(px, 0, 0, step)
    C = tp.covariance
    assert C.shape == (2, 3, 3)
    np.testing.assert_allclose(np.sqrt(np.linalg.eigvalsh(C)[:, -1]), tp.sigma, rtol=1e-9)
    # the camera-frame spread is along the ray (d only): in the object frame along the turned ray
    rays = pixel_rays(model, px)
    turned = tt.camera_to_object(tp.points_cam + rays, step) - tp.positions
    for k in range(2):
        w, v = np.linalg.eigh(C[k])
        assert abs(abs(v[:, -1] @ turned[k]) / np.linalg.norm(turned[k]) - 1) < 1e-9


def test_turntable_covariance_matches_monte_carlo():
    """The turntable axis' point and direction covariances carried into object-frame points, against
    re-transforming the same camera-frame points with sampled turntables (axis renormalised)."""
    rng = np.random.default_rng(4)
    tt = Turntable(point=[0.5, 51.4, 303.0], axis=[-0.0104, -0.9888, -0.1490])
    X = np.array([[30.0, 10.0, 290.0], [-20.0, -40.0, 310.0], [5.0, 0.0, 260.0]])
    Bp = rng.normal(size=(3, 3)) * 0.05
    Ba = rng.normal(size=(3, 3)) * 2e-4
    Pc, Ac = Bp @ Bp.T, Ba @ Ba.T
    for step in (0, 1130):
        C = turntable_covariance(tt, X, step, Pc, Ac)
        samples = []
        for _ in range(4000):
            t2 = Turntable(tt.point + Bp @ rng.normal(size=3), tt.axis + Ba @ rng.normal(size=3),
                           tt.steps_per_revolution, tt.direction)
            samples.append(t2.camera_to_object(X, step))
        samples = np.array(samples)
        for j in range(len(X)):
            emp = np.cov(samples[:, j].T)
            np.testing.assert_allclose(np.sqrt(np.diag(emp)), np.sqrt(np.diag(C[j])), rtol=0.1)
    # no covariance given, none added
    assert np.allclose(turntable_covariance(tt, X, 5, None, None), 0.0)


def test_triangulator_keeps_the_per_point_part_apart():
    """Total covariance = shared (plane + turntable) + the per-point noise vector's outer product; a
    per-pixel column sigma replaces the rig's stripe_sigma_px and scales the noise vector."""
    model = pinhole_model(1000.0, 1000.0, 320.0, 240.0, (640, 480))
    n = np.array([0.8, 0.0, 0.6])
    plane = np.r_[n, 300.0]
    px = np.array([[400.0, 200.0], [300.0, 300.0], [350.0, 100.0]])
    tt = Turntable(point=[0.0, 50.0, 300.0], axis=[0.1, -1.0, 0.05])
    unc = {"lasers": {"0": {"plane_cov": np.diag([0, 0, 0, 0.02**2]).tolist(), "stripe_sigma_px": 0.1}},
           "turntable": {"point_cov": (np.eye(3) * 0.01**2).tolist(), "axis_cov": (np.eye(3) * 1e-8).tolist()}}
    tri = Triangulator(_rig(plane, tt, uncertainty=unc), model)
    a = tri.triangulate(px, 0, 0, 300)
    b = tri.triangulate(px, 0, 0, 300, column_sigma_px=np.array([0.1, 0.2, 0.05]))
    np.testing.assert_allclose(np.linalg.norm(b.noise, axis=1) / np.linalg.norm(a.noise, axis=1), [1, 2, 0.5],
                               rtol=1e-9)
    shared_a = a.covariance - a.noise[:, :, None] * a.noise[:, None, :]
    shared_b = b.covariance - b.noise[:, :, None] * b.noise[:, None, :]
    np.testing.assert_allclose(shared_a, shared_b, atol=1e-15)
    # the shared part is the plane's plus the turntable's, turned into the object frame
    rays = pixel_rays(model, px)
    c0 = tt.camera_to_object(np.zeros((1, 3)), 300)
    L = (tt.camera_to_object(np.eye(3), 300) - c0).T
    plane_part = L @ point_covariance(rays, a.points_cam, plane, np.diag([0, 0, 0, 0.02**2]), None, None) @ L.T
    tt_part = turntable_covariance(tt, a.points_cam, 300, np.eye(3) * 0.01**2, np.eye(3) * 1e-8)
    np.testing.assert_allclose(shared_a, plane_part + tt_part, atol=1e-12)
    # the noise vector is sigma_u dX/du, turned the same way
    du = ray_column_derivative(model, px)
    np.testing.assert_allclose(b.noise, column_noise_vectors(rays, b.points_cam, plane, du, [0.1, 0.2, 0.05]) @ L.T,
                               atol=1e-12)
    with pytest.raises(ValueError, match="column_sigma_px has 2 values for 3 pixels"):
        tri.triangulate(px, 0, 0, 300, column_sigma_px=np.array([0.1, 0.2]))
