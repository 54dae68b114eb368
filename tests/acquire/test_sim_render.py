"""The renderer against its own ground truth: laser geometry, shadows, board corners, noise seeds."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from acquire.sim.device import SimScanner
from acquire.sim.objects import surface_distance
from acquire.sim.render import NOTHING, OBJECT, TABLE, Renderer, SimState
from acquire.sim.scene import hand_board_pose, load_scene
from calib.camera_model import project, unproject

REPO = Path(__file__).resolve().parents[2]
CONE = REPO / "datasets" / "scenes" / "cone.toml"
STEPS = (0, 400, 1100)  # turntable steps (of 3200) the geometry tests look at


def _clean(scene):
    """The same scene with an ideal sensor: no noise, speckle or blur (geometry only)."""
    s = scene.sensor
    s.read_noise_dn = s.shot_noise_gain = s.speckle = s.blur_px = 0.0
    return scene


@pytest.fixture(scope="module")
def cone_full():
    return Renderer(load_scene(CONE))


@pytest.fixture(scope="module")
def cone_clean():
    return Renderer(_clean(load_scene(CONE)))


def _laser_difference(r: Renderer, step: int, seed: int = 5) -> np.ndarray:
    """Red channel of (laser frame - background frame), float, at turntable ``step``."""
    st = SimState(turntable_step=step, laser_steps=(0,), lasers_on=(True,), light=0)
    la = r.render(st, np.random.default_rng([seed, 1]))
    st.lasers_on = (False,)
    bg = r.render(st, np.random.default_rng([seed, 2]))
    return la[:, :, 2].astype(float) - bg[:, :, 2].astype(float)


def _row_peaks(diff: np.ndarray, refine: str | None):
    """Per row: the brightest pixel's column (optionally refined to sub-pixel) where it is bright."""
    rows = np.arange(diff.shape[0])
    cols = diff.argmax(axis=1)
    ok = diff[rows, cols] > 20
    rows, cols = rows[ok], cols[ok]
    x = cols.astype(float)
    w = diff.shape[1]
    if refine == "gauss3":  # a Gaussian through the peak and its two neighbours
        lo, mid, hi = (np.log(np.maximum(diff[rows, np.clip(cols + k, 0, w - 1)], 0.5)) for k in (-1, 0, 1))
        den = lo - 2 * mid + hi
        x = x + np.clip(np.where(np.abs(den) > 1e-9, 0.5 * (lo - hi) / den, 0.0), -0.5, 0.5)
    elif refine == "centroid":  # centre of mass over +-4 px
        ks = np.arange(-4, 5)
        v = np.maximum(diff[rows[:, None], np.clip(cols[:, None] + ks, 0, w - 1)], 0.0)
        x = x + (v * ks).sum(axis=1) / v.sum(axis=1)
    return np.stack([x, rows.astype(float)], axis=1)


def _surface_error(r: Renderer, step: int, pixels: np.ndarray) -> np.ndarray:
    """Distances (mm) to the true cone of the true-camera rays of ``pixels`` cut by the true laser plane.

    Only points on the object are kept (above the table, within its radius): that is what a
    reconstruction keeps too.
    """
    sc = r.scene
    v = unproject(sc.camera, pixels)
    plane = sc.lasers[0].laser.plane_at_step(0)
    p = v * (plane[3] / (v @ plane[:3]))[:, None]
    p_table = sc.turntable.camera_to_object(p, step)
    R, t = sc.object.T_table_obj
    q = (p_table - t) @ R
    keep = (p_table[:, 2] > 1.0) & (np.hypot(q[:, 0], q[:, 1]) < 45.0) & (q[:, 2] < 81.0)
    assert keep.sum() > 300
    return surface_distance(sc.object.object, q[keep])


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def test_laser_geometry_is_exact(cone_clean):
    """Ideal sensor: the stripe's peak, triangulated with the true rig, is on the true cone."""
    diffs = {s: _laser_difference(cone_clean, s) for s in STEPS}
    err = np.concatenate([_surface_error(cone_clean, s, _row_peaks(diffs[s], "gauss3")) for s in STEPS])
    assert _rms(err) < 0.02  # measured 0.004 mm
    # the brightest pixel itself is only pixel-accurate: 1 px = 0.21 mm at 300 mm
    raw = np.concatenate([_surface_error(cone_clean, s, _row_peaks(diffs[s], None)) for s in STEPS])
    assert 0.03 < _rms(raw) < 0.15  # measured 0.10 mm


def test_laser_geometry_with_noise(cone_full):
    """Default sensor (blur, shot/read noise, speckle): the stripe's centre stays on the surface."""
    err = np.concatenate([_surface_error(cone_full, s, _row_peaks(_laser_difference(cone_full, s), "centroid"))
                          for s in STEPS])
    assert _rms(err) < 0.05  # measured 0.038 mm


def test_renderer_hit_points_are_on_the_surface(cone_full):
    r = cone_full
    st = SimState(turntable_step=400)
    g = r.geometry(st)
    obj = np.flatnonzero(g.kind == OBJECT)
    p = r.rays[obj] * g.depth[obj, None]
    R, t = r.scene.object.T_table_obj
    q = (r.scene.turntable.camera_to_object(p, 400) - t) @ R
    assert surface_distance(r.scene.object.object, q).max() < 1e-3
    table = np.flatnonzero(g.kind == TABLE)
    pt = r.scene.turntable.camera_to_object(r.rays[table] * g.depth[table, None], 400)
    assert np.abs(pt[:, 2]).max() < 1e-6


def test_shadowed_and_occluded_regions_have_no_laser(cone_full):
    r = cone_full
    sc = r.scene
    n_shadowed = n_hidden = 0
    for step in STEPS:
        st = SimState(turntable_step=step, laser_steps=(0,), lasers_on=(True,), light=0)
        details: dict = {}
        r.radiance(st, np.random.default_rng(0), details)
        d = details[0]
        diff = _laser_difference(r, step)
        sig = sc.lasers[0].thickness_mm
        h, w = diff.shape
        # pixels the sheet reaches (lit, unshadowed, facing the laser), grown by the blur
        lit = np.zeros(h * w, bool)
        lit[d["pixels"][(~d["shadowed"]) & (d["cos"] > 0) & (np.abs(d["distance"]) < 3.5 * sig)]] = True
        lit = cv2.dilate(lit.reshape(h, w).astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
        assert (diff[~lit] > 25).sum() == 0  # no laser light anywhere else
        # in the sheet but shadowed: dark (noise only)
        shadowed = np.zeros(h * w, bool)
        shadowed[d["pixels"][d["shadowed"] & (np.abs(d["distance"]) < sig)]] = True
        shadowed = shadowed.reshape(h, w) & ~lit
        n_shadowed += shadowed.sum()
        if shadowed.any():
            assert diff[shadowed].mean() < 1.0 and diff[shadowed].max() < 20
        # occlusion toward the camera, computed independently: the laser line on the table
        # behind the cone, where the camera's ray meets the cone first
        plane = sc.lasers[0].laser.plane_at_step(0)
        R_ct, t_ct = sc.turntable.T_cam_table()
        n_t = R_ct.T @ plane[:3]
        d_t = plane[3] - plane[:3] @ t_ct
        direction = np.cross(n_t, [0.0, 0.0, 1.0])  # the plane's line on the table z = 0
        direction /= np.linalg.norm(direction)
        foot = n_t * d_t / (n_t[:2] @ n_t[:2])
        foot[2] = 0.0
        line = foot + np.linspace(-95, 95, 400)[:, None] * direction
        line = line[np.hypot(line[:, 0], line[:, 1]) < sc.table_radius_mm - 1]
        p_cam = sc.turntable.object_to_camera(line, step)
        px = np.rint(project(sc.camera, p_cam)).astype(int)
        inside = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
        idx = px[inside, 1] * w + px[inside, 0]
        g = r.geometry(st)
        hidden = g.kind[idx] == OBJECT
        hidden &= g.depth[idx] < np.linalg.norm(p_cam[inside], axis=1) - 5.0
        hidden &= ~lit.ravel()[idx]
        n_hidden += hidden.sum()
        if hidden.any():
            assert diff.ravel()[idx[hidden]].max() < 20
    assert n_shadowed > 60, "the cone should shadow part of the laser line on the table"
    assert n_hidden > 10, "part of the table's laser line should be hidden behind the cone"


def test_same_seed_same_bytes_other_seed_other_noise():
    scene = load_scene(CONE, "small")
    a, b, c = (SimScanner(scene, seed=s) for s in (7, 7, 8))
    frames = []
    for dev in (a, b, c):
        dev.turn_table(123)
        dev.set_laser(True)
        dev.set_light(40)
        frames.append(dev.grab())
    assert frames[0].tobytes() == frames[1].tobytes()
    differs = np.mean(frames[0] != frames[2])
    assert differs > 0.3  # noise everywhere ...
    assert abs(frames[0].astype(float).mean() - frames[2].astype(float).mean()) < 0.05  # ... and only noise


def test_board_corners_match_truth_on_the_turntable():
    """Detected chessboard corners (OpenCV) vs the true board corners through the true camera."""
    dev = SimScanner(CONE, seed=3)
    spec = dev.board_spec
    P = spec.object_points()
    dev.mount_board()
    dev.set_light(200)
    errors = []
    pos = 0
    for deg in (-50, 0, 45):
        step = int(round(deg / 360 * dev.turntable_steps_per_revolution))
        dev.turn_table(step - pos)
        pos = step
        img = cv2.cvtColor(dev.grab(), cv2.COLOR_BGR2GRAY)
        ok, c = cv2.findChessboardCorners(img, (spec.cols, spec.rows))
        assert ok, f"board not found at {deg} deg"
        c = cv2.cornerSubPix(img, c, (5, 5), (-1, -1),
                             (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)).reshape(-1, 2)
        R, t = dev.board_pose()
        truth = project(dev.scene.camera, P @ R.T + t)
        if _rms(c[::-1] - truth) < _rms(c - truth):  # OpenCV may start from the other end
            c = c[::-1]
        errors.append(c - truth)
    e = np.concatenate(errors)
    assert _rms(np.linalg.norm(e, axis=1)) < 0.1  # measured ~0.06 px
    assert np.abs(e.mean(axis=0)).max() < 0.03  # no bias


def test_hand_poses_keep_the_board_in_view():
    scene = load_scene(CONE, "small")
    w, h = scene.image_size
    u0, u1, v0, v1 = scene.board.extent
    outline = np.array([[u0, v0, 0], [u1, v0, 0], [u1, v1, 0], [u0, v1, 0]])
    corners = []
    for i in range(24):
        R, t = hand_board_pose(scene, i, seed=0)
        px = project(scene.camera, outline @ R.T + t)
        assert np.all((px >= 0) & (px < [w, h]))
        assert R[:, 2] @ [0, 0, 1.0] > 0.5  # facing the camera
        corners.append(project(scene.camera, scene.board.spec.object_points() @ R.T + t))
    corners = np.concatenate(corners)
    # the corners reach out over the image (the lens's distortion shows there)
    assert np.ptp(corners[:, 0]) > 0.75 * w and np.ptp(corners[:, 1]) > 0.68 * h
