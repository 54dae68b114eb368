"""`calibrate laser` on simulated captures of other kinds of scanner: a green laser without laser-off
frames, laser-on images as the only images of the board, a hand-held board grouped by ``pose``, the
board's margin; the board model's edge filter; bad input; the sigma against the scatter of subsets."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from acquire.capture import read_capture
from calib.boards import board_from_dict
from calib.camera_model import read_cameramodel
from calib.cli import main as calibrate_main
from calib.errors import FabScanError
from calib.rig import read_rig
from calib.rig_files import board_coordinates, board_outline, calibrate_laser_capture, laser_observations

REPO = Path(__file__).resolve().parents[2]
ANGLES = [-40.0, -30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0, 40.0]  # 9 board poses on the turntable


def scene_with(tmp: Path, **laser_keys: str) -> Path:
    """The default scene with keys added to its laser, written to ``tmp`` (its object path made absolute)."""
    text = (REPO / "datasets" / "scenes" / "cone.toml").read_text()
    text = text.replace('file = "../objects/cone.toml"', f'file = "{REPO / "datasets" / "objects" / "cone.toml"}"')
    extra = "".join(f'{k} = "{v}"\n' for k, v in laser_keys.items())
    text = text.replace("[[lasers]]\nid = 0\n", "[[lasers]]\nid = 0\n" + extra, 1)
    path = tmp / "scene.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    """A red capture with laser-off frames and a green laser-on-only one, 9 board poses each."""
    from acquire.sim import simulate_capture

    root = tmp_path_factory.mktemp("lasercap")
    simulate_capture("laser-calibration", root / "red", preset="small", seed=3, laser_calibration_degrees=ANGLES)
    simulate_capture("laser-calibration", root / "green", scene=scene_with(root, colour="green"), preset="small",
                     seed=4, laser_calibration_degrees=ANGLES, background_frames=False)
    return root


def plane_errors(rig_path: Path, truth_dir: Path) -> tuple[float, float]:
    """The laser plane's normal error (deg) and offset error where the object stands (mm)."""
    las, truth = read_rig(rig_path).laser(0), read_rig(truth_dir / "rig.json")
    p, q = las.plane, truth.laser(0).plane
    q = q if p[:3] @ q[:3] > 0 else -q
    c = truth.turntable.point
    return math.degrees(math.acos(min(1.0, abs(p[:3] @ q[:3])))), abs((p[:3] @ c - p[3]) - (q[:3] @ c - q[3]))


def rewrite(src: Path, dst: Path, edit) -> Path:
    """A copy of capture ``src`` whose capture.json frames ``edit(doc)`` has changed (frames and truth shared)."""
    shutil.copytree(src, dst)
    doc = json.loads((dst / "capture.json").read_text())
    edit(doc)
    (dst / "capture.json").write_text(json.dumps(doc))
    return dst


def test_green_laser_without_laser_off_frames(captures, tmp_path):
    cap = captures / "green"
    assert read_capture(cap).laser_colour(0) == "green"
    assert not read_capture(cap).frames_with_role("background")
    run = calibrate_laser_capture(cap, cap / "truth" / "camera.cameramodel", tmp_path / "rig.json")
    assert read_rig(tmp_path / "rig.json").laser(0).colour == "green"
    rep = run.report["lasers"]["0"]
    assert set(rep["backgrounds"]) == {"estimated per row from the laser frame"}
    assert any("no laser-off frame" in w for w in rep["warnings"])
    normal_err, offset_err = plane_errors(tmp_path / "rig.json", cap / "truth")
    print(f"green, laser-on only: normal {normal_err:.4f} deg, offset {offset_err:.4f} mm")
    assert normal_err < 0.05 and offset_err < 0.05
    # read in the red channel (the old behaviour) the green stripe is not there
    with pytest.raises(FabScanError, match=r"no laser stripe found on the board .*\(looked for red\)"):
        calibrate_laser_capture(cap, cap / "truth" / "camera.cameramodel", tmp_path / "r2.json", laser_colour="red")


def test_laser_on_images_as_the_only_board_images(captures, tmp_path):
    """No laser-off image at all: each laser-on image (the board lit, the stripe on it) is also listed as
    the board frame of its pose. The stripe's square edges come from the board model, not the image."""
    src = captures / "red"
    cap = read_capture(src)
    board = {f.turntable_step: cap.image(f) for f in cap.frames_with_role("board")}
    bg = {(f.turntable_step, f.laser_step): cap.image(f) for f in cap.frames_with_role("background")}
    dst = tmp_path / "lit"
    shutil.copytree(src, dst)
    frames = []
    for f in cap.frames_with_role("laser"):
        lit = cv2.add(board[f.turntable_step], cv2.subtract(cap.image(f), bg[(f.turntable_step, f.laser_step)]))
        cv2.imwrite(str(dst / f.file), lit)
        frames += [dict(f.to_dict(), role="board", laser=None, laser_on=True), f.to_dict()]
    doc = json.loads((dst / "capture.json").read_text())
    doc["frames"] = frames
    (dst / "capture.json").write_text(json.dumps(doc))
    run = calibrate_laser_capture(dst, dst / "truth" / "camera.cameramodel", tmp_path / "rig.json")
    rep = run.report["lasers"]["0"]
    assert set(rep["backgrounds"]) == {"estimated per row from the laser frame"}
    assert rep["views_used"] >= 7
    normal_err, offset_err = plane_errors(tmp_path / "rig.json", dst / "truth")
    print(f"laser-on board images only: normal {normal_err:.4f} deg, offset {offset_err:.4f} mm")
    assert normal_err < 0.05 and offset_err < 0.05


def test_hand_held_board_grouped_by_pose(captures, tmp_path):
    """The same frames with their board poses given by ``pose`` and no turntable steps: the same views."""
    src = captures / "red"
    steps = sorted({f["turntable_step"] for f in json.loads((src / "capture.json").read_text())["frames"]})

    def by_pose(doc):
        for f in doc["frames"]:
            f["pose"] = steps.index(f["turntable_step"])
            f["turntable_step"] = 0

    dst = rewrite(src, tmp_path / "hand", by_pose)
    model = read_cameramodel(src / "truth" / "camera.cameramodel")
    a = laser_observations(read_capture(src), model, board_from_dict(read_capture(src).board)).views[0]
    b = laser_observations(read_capture(dst), model, board_from_dict(read_capture(dst).board)).views[0]
    assert [v.pose for v in b] == [steps.index(v.turntable_step) for v in a]
    assert all(v.turntable_step == 0 for v in b)
    for va, vb in zip(a, b):
        assert [s.laser_step for s in va.stripes] == [s.laser_step for s in vb.stripes]
        assert np.array_equal(va.board_pixels, vb.board_pixels)
    run = calibrate_laser_capture(dst, src / "truth" / "camera.cameramodel", tmp_path / "rig.json")
    ref = calibrate_laser_capture(src, src / "truth" / "camera.cameramodel", tmp_path / "ref.json")
    assert np.allclose(run.rig.laser(0).plane, ref.rig.laser(0).plane, atol=1e-9)
    assert [v["pose"] for v in run.report["lasers"]["0"]["per_view"]] == [v.pose for v in b]


def test_hand_held_laser_capture_refused_by_the_joint_solve(captures, tmp_path):
    from calib.rig_joint import refine_rig

    src = captures / "red"
    dst = rewrite(src, tmp_path / "hand", lambda doc: [f.update(pose=0) for f in doc["frames"]])
    cam = src / "truth" / "camera.cameramodel"
    with pytest.raises(FabScanError, match="hand-held"):
        refine_rig(None, dst, tmp_path / "no-turntable-capture", cam, tmp_path / "rig.json", fix_intrinsics=True)


def test_stripe_on_the_board_margin(captures, tmp_path):
    """The scene's board has a 12 mm white margin: given it, the stripe is also measured there, the
    points lie beyond the squares, and the plane is as good."""
    src = captures / "red"
    model = read_cameramodel(src / "truth" / "camera.cameramodel")
    cap = read_capture(src)
    board = board_from_dict(cap.board)
    margin = json.loads((src / "truth" / "board_poses.json").read_text()).get("margin_mm") or 12.0
    plain = laser_observations(cap, model, board)
    wide = laser_observations(cap, model, board, margin_mm=margin)
    assert plain.margin_mm == 0.0 and wide.margin_mm == margin
    n_plain = sum(len(s.pixels) for v in plain.views[0] for s in v.stripes)
    n_wide = sum(len(s.pixels) for v in wide.views[0] for s in v.stripes)
    # points beyond the printed squares, within the margin
    from calib.pose import board_pose

    u0, u1, v0, v1 = board_outline(board, 0.0)
    beyond = 0
    for v in wide.views[0]:
        rt, _ = board_pose(model, board.object_points()[v.board_ids], v.board_pixels)
        for s in v.stripes:
            uv = board_coordinates(model, rt, s.pixels)
            beyond += int(np.sum((uv[:, 1] < v0) | (uv[:, 1] > v1) | (uv[:, 0] < u0) | (uv[:, 0] > u1)))
    print(f"stripe pixels: {n_plain} without the margin, {n_wide} with it ({beyond} on the margin)")
    assert beyond > 0.1 * n_plain and n_wide > n_plain + 0.5 * beyond
    rc = calibrate_main(["laser", str(src), "--camera", str(src / "truth" / "camera.cameramodel"), "-o",
                         str(tmp_path / "rig.json"), "--board-margin-mm", str(margin), "--quiet"])
    assert rc == 0
    normal_err, offset_err = plane_errors(tmp_path / "rig.json", src / "truth")
    assert normal_err < 0.05 and offset_err < 0.05


def test_board_model_drops_the_centres_an_edge_pulls(captures):
    """Stripe centres measured across a printed black/white edge are pulled off the laser's line; the
    board model's filter keeps the others: the kept centres lie on the true line within 0.1 px RMS,
    the dropped ones far worse."""
    from calib import laser as L
    from calib.pose import board_plane
    from calib.rig_files import board_region_mask, on_one_shade
    from reconstruct.laser_line import extract_laser_line
    import mrcal

    src = captures / "red"
    cap = read_capture(src)
    model = read_cameramodel(src / "truth" / "camera.cameramodel")
    board = board_from_dict(cap.board)
    truth = read_rig(src / "truth" / "rig.json").laser(0)
    poses = json.loads((src / "truth" / "board_poses.json").read_text())["frames"]
    true_rt = {}
    for f in cap.frames_with_role("board"):
        p = poses[f.file]
        true_rt[f.turntable_step] = np.concatenate([cv2.Rodrigues(np.array(p["R"]))[0].ravel(), p["t"]])
    bgs = {(f.turntable_step, f.laser_step): f for f in cap.frames_with_role("background")}
    kept, dropped = [], []
    for f in cap.frames_with_role("laser"):
        rt = true_rt[f.turntable_step]
        mask = board_region_mask(model, rt, board, cap.image_size)
        line = extract_laser_line(cap.image(f), cap.image(bgs[(f.turntable_step, f.laser_step)]), mask=mask)
        if len(line) < 5:
            continue
        q = np.column_stack([line.cols, line.rows.astype(float)])
        rays = mrcal.unproject(q, *model.intrinsics(), normalize=True)
        r = L.stripe_line_residual(*model.intrinsics(), truth.plane_at_step(f.laser_step), board_plane(rt), rays, q)
        ok = on_one_shade(model, rt, board, line.rows, line.cols, line.width)
        kept.append(r[ok])
        dropped.append(r[~ok])
    kept, dropped = np.concatenate(kept), np.concatenate(dropped)
    rms_kept, rms_dropped = math.sqrt(np.mean(kept**2)), math.sqrt(np.mean(dropped**2))
    print(f"against the true line: kept {len(kept)} at {rms_kept:.3f} px RMS, dropped {len(dropped)} at {rms_dropped:.3f}")
    assert rms_kept < 0.1 and rms_dropped > 2 * rms_kept and len(dropped) > 0.05 * len(kept)


def run_cli(args, capsys):
    try:
        rc = calibrate_main(args)
    except SystemExit as e:  # a usage error, from the argument parser
        rc = e.code
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    return rc, lines


def test_bad_input(captures, tmp_path, capsys):
    src = captures / "red"
    cam = str(src / "truth" / "camera.cameramodel")
    out = tmp_path / "rig.json"
    rc, lines = run_cli(["laser", str(src), "--camera", cam, "-o", str(out), "--board-margin-mm", "-3"], capsys)
    assert rc == 2 and len(lines) == 1 and "--board-margin-mm: must be at least 0, got -3" in lines[0]
    rc, lines = run_cli(["laser", str(src), "--camera", cam, "-o", str(out), "--laser-colour", "blue"], capsys)
    # no stripe at all, or the red laser's leak into blue on too few poses: either way the line names the colour
    assert rc == 2 and len(lines) == 1 and ("(looked for blue)" in lines[0] or "looked for a blue stripe" in lines[0])
    purple = rewrite(src, tmp_path / "purple", lambda doc: doc["lasers"][0].update(colour="purple"))
    rc, lines = run_cli(["laser", str(purple), "--camera", cam, "-o", str(out)], capsys)
    assert rc == 2 and len(lines) == 1 and "colour 'purple' is not one of" in lines[0]
    posed = rewrite(src, tmp_path / "posed", lambda doc: [f.update(pose=7) for f in doc["frames"] if f["role"] == "laser"])
    rc, lines = run_cli(["laser", str(posed), "--camera", cam, "-o", str(out)], capsys)
    assert rc == 2 and len(lines) == 1 and "no laser frame shares its board pose with a detected board" in lines[0]
    assert not out.exists()


@pytest.mark.slow
def test_sigma_matches_the_scatter_of_view_subsets(tmp_path):
    """48 board poses split into 4 disjoint subsets (interleaved, then in blocks of turntable angle):
    the planes of the subsets scatter as their predicted sigmas say, within x1.5 (pooled over both
    splits, the normal's two tilts and the offset where the object stands)."""
    import sys

    sys.path.insert(0, str(REPO / "bench"))
    from bench_laser_calibration import plane_quantities, scatter_ratio

    from acquire.sim import simulate_capture
    from calib.laser import calibrate_laser

    simulate_capture("laser-calibration", tmp_path / "cap", preset="small", seed=11,
                     laser_calibration_degrees=[float(d) for d in np.linspace(-50, 50, 56)])
    cap = read_capture(tmp_path / "cap")
    model = read_cameramodel(tmp_path / "cap" / "truth" / "camera.cameramodel")
    truth = read_rig(tmp_path / "cap" / "truth" / "rig.json")
    board = board_from_dict(cap.board)
    views = laser_observations(cap, model, board).views[0]
    assert len(views) >= 44
    ref, point = truth.laser(0).plane, truth.turntable.point
    chi2 = []
    for split in ("interleaved", "blocks"):
        vals, covs = [], []
        for i in range(4):
            sub = views[i::4] if split == "interleaved" else views[i * len(views) // 4 : (i + 1) * len(views) // 4]
            c = calibrate_laser(model, board.object_points(), sub, stepper=True, camera_uncertainty=False)
            assert c.covariance_kind == "clustered by view, at least white"
            v, cc = plane_quantities(c.laser.plane, c.covariance["plane_given_camera"], ref, point)
            vals.append(v)
            covs.append(cc)
        chi2.append(scatter_ratio(vals, covs) ** 2)
    ratio = math.sqrt(np.mean(chi2))
    print(f"scatter of the subsets' planes over their predicted sigmas: {ratio:.2f}")
    assert 1 / 1.5 < ratio < 1.5


def test_board_shade_labels():
    """Which printed patch a board-frame point lies on: squares, margin, off the board, pattern."""
    from calib.boards import parse_board
    from calib.rig_files import SHADE_MARGIN, SHADE_OFF_BOARD, SHADE_PATTERN, board_shade

    chess = parse_board("chessboard:9x6:15mm")
    uv = np.array([[1.0, 1.0], [14.0, 14.0], [16.0, 1.0], [-14.0, -14.0], [-16.0, 0.0], [-16.0, 0.0], [np.nan, 1.0]])
    lab = board_shade(chess, uv, margin_mm=0.0)
    assert lab[0] == lab[1] != lab[2]  # one square, then its neighbour across the edge at u = 15
    assert lab[3] >= 0 and lab[4] == SHADE_OFF_BOARD and lab[6] == SHADE_OFF_BOARD  # the outer squares end at -15
    assert board_shade(chess, uv[4:5], margin_mm=5.0)[0] == SHADE_MARGIN
    charuco = parse_board("charuco:7x5:30mm:22mm:DICT_4X4_50")
    assert list(board_shade(charuco, np.array([[15.0, 15.0], [2.0, 2.0]]))) == [SHADE_PATTERN, board_shade(charuco, np.array([[28.0, 28.0]]))[0]]
    circles = parse_board("circles:4x5:20mm")
    assert list(board_shade(circles, np.array([[1.0, 1.0], [10.0, 10.0]]))) == [SHADE_PATTERN, 0]
