"""Captures with the simulated scanner: every kind, its truth/, resuming, and the command."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from acquire.capture import read_capture
from acquire.cli import main as acquire_main
from acquire.device import Scanner
from acquire.sequences import plan_capture, preset_options, run_capture
from acquire.sim import SimScanner, simulate_capture
from acquire.sim.truth import read_board_poses
from calib.boards import board_from_dict
from calib.errors import FabScanError
from calib.rig import read_rig

REPO = Path(__file__).resolve().parents[2]
CONE = REPO / "datasets" / "scenes" / "cone.toml"
TWO = REPO / "datasets" / "scenes" / "cone-two-lasers.toml"
QUICK = {"scan_positions": 6, "board_poses": 3, "laser_calibration_degrees": [-20.0, 20.0],
         "turntable_positions": 5}


def test_sim_scanner_implements_the_interface():
    dev = SimScanner(CONE, preset="small")
    assert isinstance(dev, Scanner)
    img = dev.grab()
    assert img.dtype == np.uint8 and img.shape == (480, 640, 3)
    with pytest.raises(FabScanError, match="light level"):
        dev.set_light(300)
    with pytest.raises(FabScanError, match="no laser 3"):
        dev.set_laser(True, 3)


@pytest.mark.parametrize("kind", ["scan", "camera-calibration", "laser-calibration", "turntable-calibration"])
def test_every_kind_with_truth(tmp_path, kind):
    out = tmp_path / kind
    s = simulate_capture(kind, out, scene=CONE, preset="small", seed=1, **QUICK)
    cap = read_capture(out)
    assert cap.kind == kind and cap.image_size == (640, 480)
    assert s.frames_taken == s.frames_total == len(cap.frames)
    roles = [f.role for f in cap.frames]
    rig = read_rig(out / "truth" / "rig.json")
    assert rig.load_camera().imagersize().tolist() == [640, 480]
    obj = json.loads((out / "truth" / "object.json").read_text())
    assert obj["object"]["type"] == "truncated_cone" and (out / "truth" / "object.ply").is_file()
    assert not list((out / "frames").glob("*.json"))  # truth stays out of frames/
    if kind == "scan":
        assert roles.count("background") == roles.count("laser") == roles.count("texture") == 6
        assert len(list(cap.laser_pairs())) == 6
        assert sorted({f.turntable_step for f in cap.frames}) == [round(k * 3200 / 6) for k in range(6)]
        assert cap.board is None
    else:
        assert board_from_dict(cap.board) == board_from_dict({"type": "chessboard", "inner_corners": [9, 6],
                                                              "square_mm": 15.0})
        poses = read_board_poses(out)
        boards = [f for f in cap.frames if f.role == "board"]
        assert {f.file for f in boards} <= set(poses)  # every frame with the board in view has its pose
        assert set(poses) <= {f.file for f in cap.frames}
    if kind == "laser-calibration":
        # board + background + laser at each turntable step and each laser step (a stepper laser)
        assert roles.count("board") == 2 and roles.count("laser") == 2 * 3
        assert {f.laser_step for f in cap.frames if f.role == "laser"} == {-66, 0, 66}
        assert len(list(cap.laser_pairs())) == 6
    if kind == "turntable-calibration":
        steps = [f.turntable_step for f in cap.frames]
        assert steps == [-800, -400, 0, 400, 800]  # 180 degrees about the start


def test_two_lasers_scan(tmp_path):
    cap_dir = tmp_path / "two"
    simulate_capture("scan", cap_dir, scene=TWO, preset="small", scan_positions=2, texture=False)
    cap = read_capture(cap_dir)
    assert [(f.role, f.laser) for f in cap.frames[:3]] == [("background", None), ("laser", 0), ("laser", 1)]
    assert [las["id"] for las in cap.lasers] == [0, 1]
    # laser and background frames keep only the red channel (a grey PNG), what reconstruct reads
    assert all(cap.image(f).ndim == 2 for f in cap.frames)
    # each laser's frame shows its own line: different places in the image
    a, b = (cap.image(f).astype(int) - cap.image(cap.frames[0]) for f in cap.frames[1:3])
    assert abs(int(np.argmax(a.sum(axis=0))) - int(np.argmax(b.sum(axis=0)))) > 20


def test_laser_frames_channel_or_colour(tmp_path):
    """A scan stores its laser and background frames as the red channel, pixel for pixel the colour
    frame's; texture frames stay in colour; --laser-frames colour keeps everything in colour."""
    red, colour = tmp_path / "red", tmp_path / "colour"
    opts = dict(scene=CONE, preset="small", seed=2, scan_positions=2)
    simulate_capture("scan", red, **opts)
    simulate_capture("scan", colour, laser_frames="colour", **opts)
    a, b = read_capture(red), read_capture(colour)
    for fa, fb in zip(a.frames, b.frames):
        ia, ib = a.image(fa), b.image(fb)
        assert ib.ndim == 3
        if fa.role == "texture":
            np.testing.assert_array_equal(ia, ib)
        else:
            assert ia.ndim == 2
            np.testing.assert_array_equal(ia, ib[:, :, 2])
    assert sum((red / f.file).stat().st_size for f in a.frames if f.role != "texture") < 0.5 * sum(
        (colour / f.file).stat().st_size for f in b.frames if f.role != "texture")
    with pytest.raises(FabScanError, match="laser frames 'purple' is not one of blue, green, red, colour"):
        simulate_capture("scan", tmp_path / "bad", laser_frames="purple", **opts)
    assert not (tmp_path / "bad").exists()
    # a hand-edited capture.json is refused on resume with the same message, nothing taken
    doc = json.loads((red / "capture.json").read_text())
    doc["sequence"]["laser_frames"] = "purple"
    (red / "capture.json").write_text(json.dumps(doc))
    n = len(doc["frames"])
    with pytest.raises(FabScanError, match="laser frames 'purple' is not one of"):
        simulate_capture("scan", red, resume=True, **opts)
    assert len(read_capture(red).frames) == n


def test_resume_loses_and_repeats_nothing(tmp_path):
    full, part = tmp_path / "full", tmp_path / "part"
    opts = dict(scene=CONE, preset="small", seed=4, scan_positions=4)
    simulate_capture("scan", full, **opts)
    seen = []

    def valid_after_each_frame(done, total):
        cap = read_capture(part)  # capture.json is valid after every frame
        assert len(cap.frames) == done
        seen.append(done)

    first = simulate_capture("scan", part, stop_after=5, progress=valid_after_each_frame, **opts)
    assert first.frames_taken == 5 and seen == [1, 2, 3, 4, 5]
    (part / "frames" / "000005.png").write_bytes(b"half-written")  # a frame the interruption left behind
    second = simulate_capture("scan", part, resume=True, progress=valid_after_each_frame)
    assert second.resumed_from == 5 and second.frames_total == 12
    a, b = read_capture(full), read_capture(part)
    assert [f.to_dict() for f in a.frames] == [f.to_dict() for f in b.frames]
    for f in a.frames:  # resumed frames are the frames an uninterrupted capture takes, to the byte
        assert (full / f.file).read_bytes() == (part / f.file).read_bytes()
    assert simulate_capture("scan", part, resume=True).frames_taken == 0


def test_resume_refuses_another_kind_and_create_refuses_overwrite(tmp_path):
    out = tmp_path / "c"
    simulate_capture("turntable-calibration", out, scene=CONE, preset="small", turntable_positions=2)
    with pytest.raises(FabScanError, match="not a scan capture"):
        simulate_capture("scan", out, resume=True)
    with pytest.raises(FabScanError, match="already holds a capture"):
        simulate_capture("turntable-calibration", out, scene=CONE, preset="small")


def test_sequences_drive_any_scanner():
    """The sequence only uses the Scanner interface: a recording fake sees relative moves."""

    class Fake:
        image_size = (8, 6)
        turntable_steps_per_revolution = 3200
        lasers = SimScanner(CONE, preset="small").lasers

        def __init__(self):
            self.calls = []

        def __getattr__(self, name):
            def record(*a):
                self.calls.append((name, *a))
                return np.zeros((6, 8), np.uint8) if name == "grab" else ({} if name == "info" else None)
            return record

    import tempfile

    fake = Fake()
    with tempfile.TemporaryDirectory() as d:
        run_capture("laser-calibration", fake, Path(d) / "c", preset_options("small", laser_calibration_degrees=[-10.0, 10.0]),
                    board=board_from_dict({"type": "chessboard", "inner_corners": [9, 6], "square_mm": 15.0}))
    moves = [c for c in fake.calls if c[0] in ("turn_table", "turn_laser")]
    assert moves[0] == ("turn_table", -89) and ("turn_table", 178) in moves
    assert ("mount_board",) in fake.calls and fake.calls[-1] == ("set_laser", False, 0)  # lasers off at the end
    plan = plan_capture("scan", fake.lasers, 3200, preset_options("small"))
    assert len(plan) == 60 * 3


def test_acquire_command(tmp_path, capsys):
    out = tmp_path / "cap"
    assert acquire_main(["scan", "--preset", "small", "--steps", "3", "--no-texture", "-o", str(out)]) == 0
    assert "scan: 6 frames taken" in capsys.readouterr().out
    assert acquire_main(["scan", "--preset", "small", "-o", str(out)]) == 2
    assert capsys.readouterr().err.strip().endswith("continue it with --resume, replace it with --overwrite, or give another -o")
    assert acquire_main(["scan", "-o", str(out), "--resume"]) == 0
    assert "0 frames taken (resumed after 6)" in capsys.readouterr().out


def test_camera_calibration_recovers_the_true_intrinsics(tmp_path):
    """A simulated camera-calibration capture (24 poses) through the real `calibrate camera`."""
    calib_cli = pytest.importorskip("calib.cli")
    out = tmp_path / "cc"
    simulate_capture("camera-calibration", out, scene=CONE, preset="small", seed=0)
    code = calib_cli.main(["camera", str(out), "-o", str(tmp_path / "cam.cameramodel"), "--no-plots", "--quiet"])
    assert code in (0, None)
    report = json.loads((tmp_path / "camera-report.json").read_text())["summary"]
    truth = read_rig(out / "truth" / "rig.json").load_camera().intrinsics()[1]
    names = ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"]
    for name, true in zip(names, truth):
        est, sigma = report["intrinsics"][name], report["intrinsics_sigma"][name]
        assert abs(est - true) < 2 * sigma, f"{name}: {est:.6g} vs true {true:.6g} (2-sigma {2 * sigma:.3g})"
    assert report["rms_px_per_point"] < 0.1
