"""Another scanner's folder of frames, end to end, with no code of the user's: a colour webcam, a green laser,
no laser-off frames anywhere, ArUco markers on the turntable instead of a board, plain numbered files.

The simulated marker turntable (``datasets/scenes/cone-markers.toml``) takes the captures; only their image
files are kept, renamed as another scanner would name them, and everything else (capture.json, truth) is
thrown away. Then, as a user would: ``acquire import`` for each folder, ``calibrate camera``, ``calibrate
laser``, ``calibrate turntable``, ``reconstruct``; the cone comes out within 0.1 mm in every dimension
(seen: bottom radius -0.019, top radius -0.036, height +0.001 mm).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from acquire import cli as acquire_cli
from acquire.sim import simulate_capture
from calib import cli as calibrate_cli
from reconstruct import cli as reconstruct_cli

REPO = Path(__file__).resolve().parents[2]
SCENE = REPO / "datasets" / "scenes" / "cone-markers.toml"


def _export(capture: Path, folder: Path, name) -> int:
    """Copy the capture's frames into ``folder`` as ``name(frame)`` (None: leave it out); the count."""
    doc = json.loads((capture / "capture.json").read_text())
    folder.mkdir(parents=True)
    n = 0
    for f in doc["frames"]:
        new = name(f)
        if new is None:
            continue
        shutil.copyfile(capture / f["file"], folder / new)
        n += 1
    return n


def _run(main, argv: list[str], capsys) -> str:
    rc = main(argv)
    out = capsys.readouterr()
    assert rc == 0, out.err
    return out.out


@pytest.mark.slow
def test_a_colour_laser_on_only_marker_scanner_end_to_end(tmp_path, capsys):
    sim = tmp_path / "sim"
    kw = dict(scene=SCENE, preset="small", seed=2)
    simulate_capture("camera-calibration", sim / "camera", board_poses=16, **kw)
    simulate_capture("laser-calibration", sim / "laser", background_frames=False, **kw)
    simulate_capture("turntable-calibration", sim / "turntable", **kw)
    simulate_capture("scan", sim / "scan", scan_positions=90, texture=False, background_frames=False,
                     laser_frames="colour", **kw)
    spr = json.loads((sim / "scan" / "capture.json").read_text())["turntable"]["steps_per_revolution"]
    deg = lambda f: f"{360.0 * f['turntable_step'] / spr:.4f}"  # noqa: E731
    raw = tmp_path / "their-scanner"
    assert _export(sim / "camera", raw / "camera", lambda f: f"calib_{f['file'][7:13]}.png") == 16
    # laser on the board, no laser-off board image: each pose's laser frame is also its board frame
    assert _export(sim / "laser", raw / "laser",
                   lambda f: f"pose{f['turntable_step']}_ls{f['laser_step']}.png" if f["role"] == "laser" else None) > 0
    assert _export(sim / "turntable", raw / "table", lambda f: f"table_{deg(f)}.png") > 0
    assert _export(sim / "scan", raw / "scan", lambda f: f"scan_{deg(f)}.png") == 90
    shutil.rmtree(sim)  # nothing of ours is left: no capture.json, no truth

    cap = tmp_path / "cap"
    board = "chessboard:9x6:15mm"
    _run(acquire_cli.main, ["import", str(raw / "camera"), "-o", str(cap / "camera"), "--kind", "camera-calibration",
                            "--board-files", "calib_*.png", "--board", board], capsys)
    _run(acquire_cli.main, ["import", str(raw / "laser"), "-o", str(cap / "laser"), "--kind", "laser-calibration",
                            "--laser-files", "pose{pose}_ls{laser_step}.png", "--board-from-laser",
                            "--board", board, "--laser-colour", "green"], capsys)
    _run(acquire_cli.main, ["import", str(raw / "table"), "-o", str(cap / "table"), "--kind", "turntable-calibration",
                            "--board-files", "table_{angle}.png", "--board", "markers:DICT_4X4_50:30mm"], capsys)
    _run(acquire_cli.main, ["import", str(raw / "scan"), "-o", str(cap / "scan"), "--kind", "scan",
                            "--laser-files", "scan_{angle}.png", "--laser-colour", "green"], capsys)
    out = tmp_path / "out"
    _run(calibrate_cli.main, ["camera", str(cap / "camera"), "-o", str(out / "camera.cameramodel"), "--no-plots",
                              "--quiet"], capsys)
    _run(calibrate_cli.main, ["laser", str(cap / "laser"), "--camera", str(out / "camera.cameramodel"),
                              "-o", str(out / "rig.json"), "--quiet"], capsys)
    _run(calibrate_cli.main, ["turntable", str(cap / "table"), "--camera", str(out / "camera.cameramodel"),
                              "--rig", str(out / "rig.json"), "--quiet"], capsys)
    _run(reconstruct_cli.main, [str(cap / "scan"), "--rig", str(out / "rig.json"), "-o", str(out / "scan"),
                                "--no-mesh", "--quiet"], capsys)
    rep = json.loads((out / "scan" / "reconstruct-report.json").read_text())
    assert rep["extraction"]["laser_colours"] == {"0": "green"}
    assert rep["extraction"]["estimated_background_frames"] == 90
    from reconstruct.accuracy import fit_reference
    from acquire.sim.objects import load_object
    import trimesh

    pts = np.asarray(trimesh.load(out / "scan" / "points.ply").vertices)
    cone = load_object(REPO / "datasets" / "objects" / "cone.toml")
    fit = fit_reference(pts, cone)
    for name in ("bottom_radius_mm", "top_radius_mm", "height_mm"):
        assert abs(fit.dims[name] - cone.params[name]) < 0.1, (name, fit.dims[name])  # seen: 0.019/0.036/0.001
