"""`fabscan demo --quick`: the whole pipeline on the simulated scanner, checked against truth."""

from __future__ import annotations

import json

import trimesh

from fabscan.cli import main as fabscan_main


def test_quick_demo_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = fabscan_main(["demo", "--quick", "-o", str(out)])
    printed = capsys.readouterr().out
    assert rc == 0
    for stage in ("calibrate camera", "calibrate laser", "calibrate turntable", "reconstruct", "accuracy of the points"):
        assert f"== {stage}" in printed
    rig = json.loads((out / "calibration" / "rig.json").read_text())
    assert rig["format"] == "fabscan.rig/1" and rig["turntable"] is not None and rig["lasers"]
    assert "plane_cov" in rig["uncertainty"]["lasers"]["0"]
    # the reconstructed cone against its nominal dimensions (40 / 20 / 80 mm)
    acc = json.loads((out / "accuracy-points" / "accuracy.json").read_text())
    dims = {d["name"]: d for d in acc["dimensions"]}
    assert abs(dims["bottom_radius_mm"]["fitted"] - 40.0) < 0.1
    assert abs(dims["top_radius_mm"]["fitted"] - 20.0) < 0.1
    # the camera looks down on the table, so the top cap gets points and the height is measured
    assert acc["fit"]["top_seen"] and not dims["height_mm"]["note"]
    assert abs(dims["height_mm"]["fitted"] - 80.0) < 0.1
    assert acc["truth"]["points_to_truth"]["rms_mm"] < 0.1
    assert (out / "accuracy-points" / "accuracy.html").stat().st_size > 10_000
    mesh = trimesh.load(out / "reconstruction" / "mesh.stl")
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
