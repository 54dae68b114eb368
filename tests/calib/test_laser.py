"""Laser plane(s) and the stepper axis against synthetic truth; real Ciclop laser data."""

from __future__ import annotations

import json
import math

import cv2
import mrcal
import numpy as np
import pytest

from calib.errors import FabScanError
from calib.laser import LaserView, Stripe, calibrate_laser, fit_plane, stripe_points
from calib.pose import board_plane

from synthetic_rig import BOARD, LARGE_BOARD, board_on_table, board_points_cam, camera, fixed_laser, stepper_laser, turntable


def stripe_on_board(model, tt, rt_tb, step, plane, n=200, board=BOARD):
    """Pixels of the laser line on the board (within its point grid) at turntable ``step``."""
    X = board_points_cam(tt, rt_tb, step, board)
    origin, ex, ey = X[0], X[1] - X[0], X[board.cols] - X[0]
    ex /= np.linalg.norm(ex); ey /= np.linalg.norm(ey)
    w, h = (board.cols - 1) * board.square_mm, (board.rows - 1) * board.square_mm
    # points origin + s ex + t ey on the plane: n·(o + s ex + t ey) = d → solve s for each t
    ts = np.linspace(0, h, n)
    ne, nf = plane[:3] @ ex, plane[:3] @ ey
    s = (plane[3] - plane[:3] @ origin - ts * nf) / ne
    ok = (s >= 0) & (s <= w)
    P = origin + s[ok, None] * ex + ts[ok, None] * ey
    return mrcal.project(P, *model.intrinsics()), X


def observations(seed, laser, laser_steps=(0,), tt_steps=np.arange(-622, 623, 44), corner_noise=0.2, laser_noise=0.1,
                 stripe_points=200, board=BOARD):
    """One LaserView per turntable step: the board's corners and a stripe per laser step."""
    model, tt, rt_tb = camera(), turntable(), board_on_table(10.0, board=board)
    rng = np.random.default_rng(seed)
    views = []
    for s in tt_steps:
        X = board_points_cam(tt, rt_tb, int(s), board)
        q_c = mrcal.project(X, *model.intrinsics())
        stripes = []
        for ls in laser_steps:
            q_l, _ = stripe_on_board(model, tt, rt_tb, int(s), laser.plane_at_step(ls), stripe_points, board)
            if len(q_l) >= 10:
                stripes.append(Stripe(int(ls), q_l + rng.normal(0, laser_noise, q_l.shape)))
        if stripes:
            views.append(LaserView(q_c + rng.normal(0, corner_noise, q_c.shape), np.arange(board.n_points), stripes, int(s)))
    return model, views


def aligned(plane, ref):
    """``plane`` with its sign flipped if needed so that its normal agrees with ``ref``'s."""
    return plane if plane[:3] @ ref[:3] >= 0 else -plane


def normal_angle_deg(a, b):
    return math.degrees(math.acos(np.clip(abs(a[:3] @ b[:3]), -1, 1)))


def offset_error_at(plane, truth, point):
    """How far the fitted plane is from the true one at ``point`` (mm, along the normal)."""
    return abs((plane[:3] @ point - plane[3]) - (truth[:3] @ point - truth[3]))


def test_fixed_laser_plane_within_targets():
    truth = fixed_laser()
    model, obs = observations(1, truth)
    assert len(obs) >= 20
    cal = calibrate_laser(model, BOARD.object_points(), obs)
    p = cal.laser.plane
    assert normal_angle_deg(p, truth.plane) < 0.05
    # the plane's position where the object is (the turntable centre); d itself, measured at the
    # camera 300 mm away, carries the normal's error times that lever arm
    assert offset_error_at(p, truth.plane, turntable().point) < 0.05
    assert normal_angle_deg(p, truth.plane) < 3 * cal.normal_sigma_deg
    assert abs(p[3] - truth.plane[3]) < 3 * cal.distance_sigma_mm
    assert cal.plane_rms_mm < 0.05
    # only the stripe's component across the line is observable: its noise is the 0.1 px put in
    assert abs(cal.laser_rms_px - 0.1) < 0.01
    assert abs(cal.corner_rms_px - 0.2 * math.sqrt(2)) < 0.02


def test_fixed_laser_spread_matches_prediction():
    """Over 40 seeds the plane errors scatter as the reported covariance says (within 25%; the
    sampling error of an RMS over 40 draws is about 11%)."""
    truth = fixed_laser()
    errs, preds = [], []
    for seed in range(40):
        model, obs = observations(500 + seed, truth, tt_steps=np.arange(-622, 623, 88))
        cal = calibrate_laser(model, BOARD.object_points(), obs)
        p = cal.laser.plane
        errs.append(aligned(p, truth.plane) - truth.plane)
        preds.append(np.diag(cal.covariance["plane"]))
    errs, preds = np.array(errs), np.array(preds)
    # the distance d and the best-determined normal components
    for i in (0, 2, 3):
        ratio = np.sqrt(np.mean(errs[:, i] ** 2)) / np.sqrt(np.mean(preds[:, i]))
        assert 0.75 < ratio < 1.25, (i, ratio)


def test_stepper_laser_axis_and_plane():
    """A laser sweeping ±17° about an axis 280 mm from the board; a 180x120 mm board (a small one
    leaves the axis' tilt within the plane uncertain to about 0.3°, and the solve says so)."""
    truth = stepper_laser()
    model, obs = observations(2, truth, laser_steps=(-150, -75, 0, 75, 150), tt_steps=np.arange(-622, 623, 88),
                              stripe_points=100, board=LARGE_BOARD)
    cal = calibrate_laser(model, LARGE_BOARD.object_points(), obs, stepper=True, steps_per_revolution=3200)
    assert normal_angle_deg(cal.laser.plane, truth.plane) < 0.05
    assert offset_error_at(aligned(cal.laser.plane, truth.plane), truth.plane, turntable().point) < 0.05
    ax = cal.laser.axis
    axis_err = math.degrees(math.acos(abs(ax.direction @ truth.axis.direction)))
    assert axis_err < 0.1 and axis_err < 3 * cal.axis_sigma_deg
    # the axis line passes through the true axis point (distance perpendicular to the axis)
    d = ax.point - truth.axis.point
    assert np.linalg.norm(d - (d @ truth.axis.direction) * truth.axis.direction) < 0.5
    # planes at other steps follow
    for s in (-60, 60):
        assert normal_angle_deg(cal.laser.plane_at_step(s), truth.plane_at_step(s)) < 0.05


def test_stepper_laser_wrong_microstepping_warns():
    truth = stepper_laser()
    truth.steps_per_revolution = 1600  # the laser motor really turns twice as far per step
    model, obs = observations(3, truth, laser_steps=(-40, 0, 40), tt_steps=np.arange(-622, 623, 88), stripe_points=100,
                              board=LARGE_BOARD)
    cal = calibrate_laser(model, LARGE_BOARD.object_points(), obs, stepper=True, steps_per_revolution=3200,
                          fit_step_scale=True)
    assert abs(cal.step_scale - 2.0) < 0.02
    assert any("1600 steps per revolution" in w for w in cal.warnings)


def test_bad_input():
    truth = fixed_laser()
    model, obs = observations(4, truth)
    with pytest.raises(FabScanError, match="only 2 usable board poses"):
        calibrate_laser(model, BOARD.object_points(), obs[:2])
    # laser absent: no stripe pixels anywhere
    empty = [LaserView(o.board_pixels, o.board_ids, [Stripe(0, np.zeros((0, 2)))]) for o in obs]
    with pytest.raises(FabScanError, match="with a laser stripe on them"):
        calibrate_laser(model, BOARD.object_points(), empty)
    # all poses parallel: the same board pose repeated
    same = [obs[3]] * 5
    with pytest.raises(FabScanError, match="nearly parallel"):
        calibrate_laser(model, BOARD.object_points(), same)
    with pytest.raises(FabScanError, match="2 or more laser steps"):
        calibrate_laser(model, BOARD.object_points(), obs, stepper=True)


def test_ciclop_laser_point_cloud_plane(shared_data):
    """A robust plane fit of Ciclop's laser-pc.ply reproduces the published right-laser plane."""
    import trimesh

    path = shared_data("ciclop", "laser-pc.ply")
    ref = json.loads((path.parent / "reference" / "published_values.json").read_text())["laser_plane_from_laser-pc.ply_notebook_4.4"]
    pts = np.asarray(trimesh.load(path, process=False).vertices, float)
    n_ref = np.array(ref["svd_fit"]["normal"])
    # robust: 5% gross outliers (a reflection: a patch of points 3 mm off the plane) do not move it
    rng = np.random.default_rng(0)
    patch = pts[pts[:, 1] > np.percentile(pts[:, 1], 90)]
    bad = patch[rng.choice(len(patch), len(pts) // 20)] + 3.0 * n_ref + rng.normal(0, 0.3, (len(pts) // 20, 3))
    for cloud in (pts, np.vstack([pts, bad])):
        plane, inl = fit_plane(cloud)
        assert normal_angle_deg(plane, n_ref) < 0.1
        assert abs(plane[3] - ref["svd_fit"]["distance_mm"]) < 0.2
    # and the test can fail: a plain SVD fit of the polluted cloud is off by more than 0.1°
    c = np.vstack([pts, bad])
    n_plain = np.linalg.svd(c - c.mean(axis=0))[2][2]
    assert normal_angle_deg(n_plain, n_ref) > 0.1


def test_ciclop_laser_in_pattern_lies_on_plane(shared_data):
    """The right laser on the board of pattern.png, triangulated on the board plane, lies within 1 mm
    of the published plane (both in the as-stored portrait camera frame)."""
    from calib.boards import parse_board
    from calib.camera_model import pinhole_model
    from calib.detect import DetectorOptions, detect_board
    from calib.pose import board_pose
    from reconstruct.laser_line import extract_laser_line

    folder = shared_data("ciclop", "laser_in_pattern")
    ref = json.loads((folder.parent / "reference" / "published_values.json").read_text())
    cam = ref["camera_calibration_notebook_4.2"]
    # the published intrinsics are for the landscape frame; turn them back to the stored portrait frame:
    # landscape (u', v') = (H-1-v, u) for stored (u, v), H = 1280 rows stored
    K = np.array(cam["camera_matrix"])
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    k1, k2, p1, p2, k3 = cam["dist_coeffs_k1_k2_p1_p2_k3"]
    model = pinhole_model(fy, fx, cy, 1279 - cx, (960, 1280), [k1, k2, -p2, p1, k3])
    board = parse_board("chessboard:11x6:13mm")
    grey = cv2.imread(str(folder / "pattern.png"), cv2.IMREAD_GRAYSCALE)
    det = detect_board(grey, board, DetectorOptions())
    assert det.found
    rt, rms = board_pose(model, board.object_points()[det.ids], det.points)
    assert rms < 1.0
    laser = cv2.imread(str(folder / "laser-0-255-255-8-x.png"))
    bg = cv2.imread(str(folder / "laser-background-0-255-255-8-x.png"))
    hull = cv2.convexHull(det.points.astype(np.float32)).reshape(-1, 2)
    mask = np.zeros(grey.shape, np.uint8)
    cv2.fillConvexPoly(mask, hull.astype(np.int32), 1)
    # both lasers are on in this frame; the right-hand laser's stripe is the one in the image's right half
    mask[:, : grey.shape[1] // 2] = 0
    line = extract_laser_line(laser, bg, mask=mask.astype(bool))
    q = np.column_stack([line.cols, line.rows.astype(float)])
    assert len(q) > 100
    P = stripe_points(model, rt, q)
    pl = ref["laser_plane_from_laser-pc.ply_notebook_4.4"]["svd_fit"]
    n = np.array(pl["normal"])
    dist = P @ n - pl["distance_mm"]
    # the stripe in this image is the right laser: its points are near the published plane
    print(f"Ciclop right laser on the board: median |distance| from the published plane {np.median(np.abs(dist)):.3f} mm over {len(dist)} points")
    assert np.median(np.abs(dist)) < 1.0, np.median(np.abs(dist))
    assert np.mean(np.abs(dist) < 1.0) > 0.9


def test_stripes_on_one_line_are_refused():
    """A board face through the turntable axis, and a laser plane through the axis: every stripe is
    the same line, which leaves the plane free to turn about it."""
    import synthetic_rig

    model, tt = camera(), turntable()
    rt_tb = synthetic_rig.board_on_table(10.0, toward_camera_mm=0.0)
    # the laser plane holding the turntable axis
    a, p = tt.axis, tt.point
    n = np.cross(a, [1.0, 0.0, 0.0])
    n /= np.linalg.norm(n)
    n = np.cross(a, n)
    n /= np.linalg.norm(n)
    plane = np.concatenate([n, [n @ p]])
    rng = np.random.default_rng(0)
    views = []
    for s in np.arange(-400, 401, 100):
        q_l, X = stripe_on_board(model, tt, rt_tb, int(s), plane)
        if len(q_l) >= 10:
            q_c = mrcal.project(X, *model.intrinsics())
            views.append(LaserView(q_c + rng.normal(0, 0.2, q_c.shape), np.arange(BOARD.n_points),
                                   [Stripe(0, q_l + rng.normal(0, 0.1, q_l.shape))], int(s)))
    assert len(views) >= 5
    with pytest.raises(FabScanError, match="lie on one line"):
        calibrate_laser(model, BOARD.object_points(), views)


def test_jacobian_is_exact():
    """The solve's analytic sparse Jacobian against central differences of its residuals, for a fixed
    laser and a stepper laser with the step scale and the axis out of the plane free."""
    from calib import laser as L
    from calib.pose import board_pose

    for stepper in (False, True):
        truth = stepper_laser() if stepper else fixed_laser()
        board = LARGE_BOARD if stepper else BOARD
        model, obs = observations(2, truth, laser_steps=(-150, 0, 150) if stepper else (0,),
                                  tt_steps=np.arange(-622, 623, 311), stripe_points=40, board=board)
        obj = board.object_points()
        lm = L._LaserModel(truth.plane, stepper, not stepper, stepper, truth.axis.direction if stepper else None,
                           truth.axis.point if stepper else None, 1.0, 3200)
        prob = L._Problem(model, obj, obs, lm)
        rng = np.random.default_rng(0)
        x = np.concatenate([lm.x0 + 1e-3 * rng.normal(size=lm.size)]
                           + [board_pose(model, obj[v.board_ids], v.board_pixels)[0] for v in obs])
        J = prob.residuals(x, jacobian=True)[1].toarray()
        Jn = np.empty_like(J)
        for i in range(len(x)):
            h = 1e-6 * max(1.0, abs(x[i]))
            xp, xm = x.copy(), x.copy()
            xp[i] += h
            xm[i] -= h
            Jn[:, i] = (prob.residuals(xp)[0] - prob.residuals(xm)[0]) / (2 * h)
        scale = np.abs(Jn).max(axis=0) + 1e-9
        assert np.max(np.abs(J - Jn) / scale) < 1e-5, stepper  # the differences' own error
        assert np.count_nonzero(J) < 0.5 * J.size  # and sparse: a view's rows touch its own pose only


def with_view_errors(views, rng, sigma_px):
    """The views with each view's stripes moved by one random offset across the line (x), the same
    for all its pixels: an error a view's pixels share (its speckle, its pose, the print)."""
    out = []
    for v in views:
        dx = rng.normal(0, sigma_px)
        out.append(LaserView(v.board_pixels, v.board_ids, [Stripe(s.laser_step, s.pixels + [dx, 0.0]) for s in v.stripes],
                             v.turntable_step))
    return out


def test_sigma_counts_errors_a_view_shares():
    """Stripe errors shared by a view's pixels (0.3 px per view on top of 0.1 px per pixel): over 24
    seeds the plane scatters as the covariance clustered by view says (within 30 %), while the white
    one, which takes the pixels as independent, is about twice too small."""
    truth = fixed_laser()
    errs, clustered, white, reported, kinds = [], [], [], [], set()
    for seed in range(24):
        model, obs = observations(900 + seed, truth, tt_steps=np.arange(-622, 623, 104))
        obs = with_view_errors(obs, np.random.default_rng(seed), 0.3)
        cal = calibrate_laser(model, BOARD.object_points(), obs, camera_uncertainty=False)
        kinds.add(cal.covariance_kind)
        point = turntable().point
        g = np.concatenate([point, [-1.0]])  # the plane's offset where the object stands
        errs.append(g @ (aligned(cal.laser.plane, truth.plane) - truth.plane))
        clustered.append(g @ cal.covariance["plane_given_camera_clustered"] @ g)
        reported.append(g @ cal.covariance["plane_given_camera"] @ g)
        white.append(g @ cal.covariance["plane_given_camera_white"] @ g)
    assert kinds == {"clustered by view, at least white"}
    rms = math.sqrt(np.mean(np.square(errs)))
    print(f"offset scatter over the clustered sigma {rms / math.sqrt(np.mean(clustered)):.2f}, "
          f"over the white one {rms / math.sqrt(np.mean(white)):.2f}")
    assert 0.7 < rms / math.sqrt(np.mean(clustered)) < 1.3, rms / math.sqrt(np.mean(clustered))
    assert rms / math.sqrt(np.mean(white)) > 1.8, rms / math.sqrt(np.mean(white))
    # what the rig gets: the larger of the two in every direction
    assert 0.7 < rms / math.sqrt(np.mean(reported)) < 1.3, rms / math.sqrt(np.mean(reported))


def test_a_bad_view_is_left_out_and_junk_pixels_rejected():
    """One view's stripe 4 px off (a reflection, a stripe on the wrong surface), and 8 % of every
    view's stripe pixels thrown 2-6 px off: the view is left out and named, the pixels rejected, and
    the plane stays within the targets."""
    truth = fixed_laser()
    model, obs = observations(5, truth)
    rng = np.random.default_rng(5)
    bad = []
    for k, v in enumerate(obs):
        stripes = []
        for s in v.stripes:
            q = s.pixels.copy()
            junk = rng.random(len(q)) < 0.08
            q[junk, 0] += rng.choice([-1, 1], junk.sum()) * rng.uniform(2, 6, junk.sum())
            if k == 7:
                q[:, 0] += 4.0
            stripes.append(Stripe(s.laser_step, q))
        bad.append(LaserView(v.board_pixels, v.board_ids, stripes, v.turntable_step, f"view{k}"))
    cal = calibrate_laser(model, BOARD.object_points(), bad)
    left_out = [p["name"] for p in cal.per_observation if "rejected" in p]
    assert left_out == ["view7"]
    n_pix = sum(len(s.pixels) for v in bad for s in v.stripes) - len(bad[7].stripes[0].pixels)
    assert 0.06 * n_pix < cal.rejected_points["stripe_pixels"] < 0.12 * n_pix
    assert any("left out" in w for w in cal.warnings)
    assert normal_angle_deg(cal.laser.plane, truth.plane) < 0.05
    assert offset_error_at(cal.laser.plane, truth.plane, turntable().point) < 0.05
    assert abs(cal.laser_rms_px - 0.1) < 0.02
    # and without rejection the same data is visibly worse
    raw = calibrate_laser(model, BOARD.object_points(), bad, reject_k=0)
    assert raw.laser_rms_px > 2 * cal.laser_rms_px


def test_stripes_that_fit_no_plane_fail_in_plain_words():
    """Stripes that are not the laser's (here: scattered 10 px either way): a one-line error, not a plane."""
    truth = fixed_laser()
    model, obs = observations(6, truth)
    rng = np.random.default_rng(6)
    junk = [LaserView(v.board_pixels, v.board_ids,
                      [Stripe(s.laser_step, s.pixels + np.column_stack([rng.normal(0, 10, len(s.pixels)),
                                                                        np.zeros(len(s.pixels))])) for s in v.stripes],
                      v.turntable_step) for v in obs]
    with pytest.raises(FabScanError, match="do not fit one plane"):
        calibrate_laser(model, BOARD.object_points(), junk)


def test_iteration_limit_is_reported():
    truth = fixed_laser()
    model, obs = observations(7, truth)
    cal = calibrate_laser(model, BOARD.object_points(), obs, max_iterations=1)
    assert not cal.converged
    assert any("iteration limit" in w for w in cal.warnings)
    assert calibrate_laser(model, BOARD.object_points(), obs).converged
