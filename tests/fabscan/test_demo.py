"""`fabscan demo --quick`: the whole pipeline on the simulated scanner, checked against truth."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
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
    # the final table: points and mesh side by side, and a verdict that fails an out-of-tolerance mesh
    assert "== verdict: points and mesh" in printed and printed.rstrip().splitlines()[-2].startswith(("PASSED", "FAILED"))
    verdict = json.loads((out / "verdict.json").read_text())
    macc = json.loads((out / "accuracy-mesh" / "accuracy.json").read_text())
    mesh_in = macc["within_tolerance"] and macc["deviation_from_nominal"]["p95_mm"] <= 0.2
    assert verdict["ok"] == {"points": True, "mesh": mesh_in}
    assert verdict["passed"] is mesh_in and ("FAILED: the mesh" in printed) is (not mesh_in)
    assert verdict["mesh_area"]["measured_mm2"] > 2 * verdict["mesh_area"]["filled_mm2"]
    rec = json.loads((out / "reconstruction" / "reconstruct-report.json").read_text())
    assert rec["mesh"]["used"] == "range" and rec["mesh"]["ok"]


def test_quick_demo_of_a_mesh_object_measures_against_the_truth(tmp_path, capsys):
    # The bunny has no dimensions to fit: the accuracy stages measure against the simulator's truth.
    repo = Path(__file__).resolve().parents[2]
    mesh = repo.parent / "shared" / "data" / "meshes" / "stanford-bunny.obj"  # datasets/objects/bunny.toml's path
    if not mesh.is_file():
        pytest.skip(f"real reference data not present: {mesh} (see ../shared/data/README.md)")
    out = tmp_path / "bunny"
    scene = repo / "datasets" / "scenes" / "bunny.toml"
    rc = fabscan_main(["demo", "--quick", "--scene", str(scene), "-o", str(out)])
    printed = capsys.readouterr().out
    assert rc == 0 and "== acquire scan (simulated stanford bunny)" in printed
    assert "no dimensions to fit (a mesh object)" in printed
    rep = json.loads((out / "accuracy-points" / "truth-report.json").read_text())
    assert rep["format"] == "fabscan.truth-report/1" and rep["points"] > 5000
    assert rep["truth"]["points_to_truth"]["rms_mm"] < 0.1  # 60 steps, 640x480: ~0.06 mm
    assert 0.7 < rep["honesty"]["rms_error_ratio"] < 1.6
    mesh_rep = json.loads((out / "accuracy-mesh" / "truth-report.json").read_text())
    assert mesh_rep["truth"]["truth_to_mesh"]["mean_mm"] < 1.0
