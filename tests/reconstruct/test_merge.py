"""``reconstruct merge``: poses registered, merged, meshed and reported; every bad input one line, nothing
written. Fast tests on synthetic reconstruct outputs; a slow end-to-end one on the simulated bunny."""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from calib.errors import FabScanError
from calib.rig import read_rig, rotation_about_axis, write_rig
from calib.rig_identity import rig_sha256
from reconstruct import cli
from reconstruct.export import write_ply_points
from reconstruct.merge import MergeOptions, merge_scans, read_points
from reconstruct.register import RegistrationOptions

sys.path.insert(0, str(Path(__file__).parent))
from test_register import asymmetric_object, cylinder_object, scan  # noqa: E402

FAST = MergeOptions(RegistrationOptions(hypotheses=32), mesh_depth=7)


def pose_dir(path: Path, cloud, sha: str = "a" * 64) -> Path:
    """A reconstruct output folder: points.ply and a report naming the rig's fingerprint."""
    path.mkdir(parents=True)
    write_ply_points(path / "points.ply", cloud)
    (path / "reconstruct-report.json").write_text(json.dumps(
        {"format": "fabscan.reconstruct-report/1", "rig": "/nowhere/rig.json", "rig_sha256": sha,
         "points": {"file": "points.ply"}}))
    return path


@pytest.fixture(scope="module")
def two_poses(tmp_path_factory):
    rng = np.random.default_rng(7)
    obj = asymmetric_object()
    a, _, _ = scan(obj, np.eye(3), 15_000, rng)
    b, _, _ = scan(obj, rotation_about_axis(np.array([1.0, 0, 0]), math.radians(95)), 15_000, rng)
    base = tmp_path_factory.mktemp("poses")
    return pose_dir(base / "upright", a), pose_dir(base / "side", b)


def test_merge_writes_points_mesh_and_report(two_poses, tmp_path):
    out = tmp_path / "out"
    res = merge_scans(list(two_poses), out, FAST)
    assert (out / "points.ply").is_file() and (out / "mesh.ply").is_file() and (out / "merge-report.json").is_file()
    rep = json.loads((out / "merge-report.json").read_text())
    assert rep["format"] == "fabscan.merge-report/1"
    reg = rep["poses"][1]["registration"]
    assert reg["trusted"] and reg["overlap"] > 0.2 and abs(reg["rotation_deg"] - 95) < 1.0
    assert rep["mesh"]["ok"] and res.mesh.check.genus == 0
    merged = read_points(out / "points.ply")
    assert len(merged) == len(read_points(two_poses[0] / "points.ply")) + len(read_points(two_poses[1] / "points.ply"))


def test_cli_merge_prints_a_summary(two_poses, tmp_path, capsys):
    rc = cli.main(["merge", str(two_poses[0]), str(two_poses[1]), "-o", str(tmp_path / "o"), "--no-mesh",
                   "--hypotheses", "32"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "overlap" in out and "side" in out and not (tmp_path / "o" / "mesh.ply").exists()


def _refused(capsys, argv, match: str, out: Path) -> None:
    rc = cli.main(["merge", *map(str, argv), "-o", str(out), "--hypotheses", "32"])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and match in err, err
    assert not out.exists()  # nothing written


def test_different_rigs_are_refused(two_poses, tmp_path, capsys):
    other = tmp_path / "other"
    shutil.copytree(two_poses[1], other)
    rep = json.loads((other / "reconstruct-report.json").read_text())
    rep["rig_sha256"] = "b" * 64
    (other / "reconstruct-report.json").write_text(json.dumps(rep))
    _refused(capsys, [two_poses[0], other], "another rig", tmp_path / "out")


def test_missing_pose_is_refused(two_poses, tmp_path, capsys):
    _refused(capsys, [two_poses[0], tmp_path / "nope"], "no such file or folder", tmp_path / "out")


def test_empty_points_file_is_refused(two_poses, tmp_path, capsys):
    bad = tmp_path / "empty"
    shutil.copytree(two_poses[1], bad)
    (bad / "points.ply").write_bytes(b"")
    _refused(capsys, [two_poses[0], bad], "is empty", tmp_path / "out")


def test_missing_points_file_is_refused(two_poses, tmp_path, capsys):
    bad = tmp_path / "gone"
    shutil.copytree(two_poses[1], bad)
    (bad / "points.ply").unlink()
    _refused(capsys, [two_poses[0], bad], "no such points file", tmp_path / "out")


def test_folder_without_report_is_refused(two_poses, tmp_path, capsys):
    bad = tmp_path / "bare"
    bad.mkdir()
    _refused(capsys, [two_poses[0], bad], "holds no reconstruct-report.json", tmp_path / "out")


def test_capture_without_rig_is_refused(two_poses, tmp_path, capsys):
    cap = tmp_path / "capture"
    cap.mkdir()
    (cap / "capture.json").write_text("{}")
    _refused(capsys, [two_poses[0], cap], "give --rig", tmp_path / "out")


def test_one_pose_is_refused(two_poses, tmp_path):
    with pytest.raises(FabScanError, match="at least two poses"):
        merge_scans([two_poses[0]], tmp_path / "out")


def test_symmetric_object_is_refused(tmp_path, capsys):
    rng = np.random.default_rng(8)
    cyl = cylinder_object()
    a, _, _ = scan(cyl, np.eye(3), 6_000, rng)
    b, _, _ = scan(cyl, rotation_about_axis(np.array([0, 0, 1.0]), 2.0), 6_000, rng)
    _refused(capsys, [pose_dir(tmp_path / "p1", a), pose_dir(tmp_path / "p2", b)], "ambiguous", tmp_path / "out")


def test_no_overlap_is_refused(tmp_path, capsys):
    rng = np.random.default_rng(9)
    obj = asymmetric_object()
    ball = lambda p, n: np.linalg.norm(p - (p.min(0) + [52, 32, 30]), axis=1) < 13  # noqa: E731
    post = lambda p, n: (np.linalg.norm(p[:, :2] - (p.min(0)[:2] + [10, 10]), axis=1) < 7) & (p[:, 2] > 31)  # noqa: E731
    a, _, _ = scan(obj, np.eye(3), 4_000, rng, keep=ball)
    b, _, _ = scan(obj, np.eye(3), 4_000, rng, keep=post)
    rc = cli.main(["merge", str(pose_dir(tmp_path / "p1", a)), str(pose_dir(tmp_path / "p2", b)), "-o",
                   str(tmp_path / "out"), "--hypotheses", "32"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "nothing merged" in err, err
    assert not (tmp_path / "out").exists()


def _digest(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_report_is_the_manifest_and_a_new_result_replaces_the_old(two_poses, tmp_path):
    out = tmp_path / "out"
    merge_scans(list(two_poses), out, FAST)
    rep = json.loads((out / "merge-report.json").read_text())
    assert set(rep["files"]) == {"points.ply", "mesh.ply"}
    for name, f in rep["files"].items():
        assert f["sha256"] == _digest(out / name) and f["bytes"] == (out / name).stat().st_size
    # a second run into the same folder (an earlier merge: no --overwrite needed) with an STL mesh
    merge_scans(list(two_poses), out, MergeOptions(FAST.registration, mesh_format="stl", mesh_depth=7))
    assert (out / "mesh.stl").is_file() and not (out / "mesh.ply").exists()  # no file of the old result left
    rep = json.loads((out / "merge-report.json").read_text())
    assert set(rep["files"]) == {"points.ply", "mesh.stl"}
    assert sorted(p.name for p in out.iterdir()) == ["merge-report.json", "mesh.stl", "points.ply"]  # no lock, no temp


def test_foreign_result_files_are_kept_without_overwrite(two_poses, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "points.ply").write_text("someone else's")
    rc = cli.main(["merge", str(two_poses[0]), str(two_poses[1]), "-o", str(out), "--hypotheses", "32", "--no-mesh"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "--overwrite" in err, err
    assert (out / "points.ply").read_text() == "someone else's" and sorted(os.listdir(out)) == ["points.ply"]
    rc = cli.main(["merge", str(two_poses[0]), str(two_poses[1]), "-o", str(out), "--hypotheses", "32", "--no-mesh",
                   "--overwrite"])
    assert rc == 0 and len(read_points(out / "points.ply")) > 1000


def test_a_reconstruct_result_or_a_pose_as_output_is_refused(two_poses, tmp_path, capsys):
    before = {p.name: _digest(p) for p in two_poses[1].iterdir()}
    for out, words in ((two_poses[1], "give another output folder"),  # a pose as output
                       (two_poses[1].parent, "holds) the pose")):  # the folder that holds the poses
        rc = cli.main(["merge", str(two_poses[0]), str(two_poses[1]), "-o", str(out), "--hypotheses", "32"])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and len(err.splitlines()) == 1 and words in err, err
    assert {p.name: _digest(p) for p in two_poses[1].iterdir()} == before
    assert sorted(p.name for p in two_poses[1].parent.iterdir()) == sorted(p.name for p in two_poses)


def test_output_that_is_a_file_is_refused(two_poses, tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("mine")
    for out, words in ((f, "is a file"), (f / "sub", "is a file, not a folder")):
        rc = cli.main(["merge", str(two_poses[0]), str(two_poses[1]), "-o", str(out), "--hypotheses", "32"])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and len(err.splitlines()) == 1 and words in err, err
    assert f.read_text() == "mine"


def test_second_run_is_refused_naming_the_first(two_poses, tmp_path, capsys, folder_held):
    out = tmp_path / "out"
    merge_scans(list(two_poses), out, MergeOptions(FAST.registration, mesh=False))
    before = {p.name: _digest(p) for p in out.iterdir()}
    with folder_held(out, "reconstruct merge") as pid:
        rc = cli.main(["merge", str(two_poses[0]), str(two_poses[1]), "-o", str(out), "--hypotheses", "32"])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and len(err.splitlines()) == 1 and "in use by another run" in err, err
        assert f"pid {pid}" in err
        assert {p.name: _digest(p) for p in out.iterdir() if p.name != ".fabscan.lock"} == before


def test_a_pose_whose_points_changed_after_reconstruct_is_refused(two_poses, tmp_path, capsys):
    """A report with a manifest (reconstruct's since the reliable work): a points file that is not the one it
    lists is refused by reconstruct's own check."""
    bad = tmp_path / "changed"
    shutil.copytree(two_poses[1], bad)
    rep = json.loads((bad / "reconstruct-report.json").read_text())
    rep["files"] = {"points.ply": {"bytes": (bad / "points.ply").stat().st_size, "sha256": _digest(bad / "points.ply")}}
    (bad / "reconstruct-report.json").write_text(json.dumps(rep))
    merge_scans([two_poses[0], bad], tmp_path / "fine", MergeOptions(FAST.registration, mesh=False))  # as listed
    with open(bad / "points.ply", "r+b") as f:  # one byte of a coordinate changed
        f.seek(-5, 2)
        b = f.read(1)
        f.seek(-5, 2)
        f.write(bytes([b[0] ^ 1]))
    _refused(capsys, [two_poses[0], bad], "is not the file reconstruct-report.json lists", tmp_path / "out")


def test_bad_report_values_are_one_line(two_poses, tmp_path, capsys):
    for key, value, words in (("format", "fabscan.reconstruct-report/9", "version 9"),
                              ("format", "fabscan.rig/1", "expected fabscan.reconstruct-report/1"),
                              ("rig_sha256", "xyz", "must be 64 hexadecimal digits"),
                              ("points", {"file": "../upright/points.ply"}, "must be a file name in its folder")):
        bad = tmp_path / f"bad-{key}-{len(words)}"
        shutil.copytree(two_poses[1], bad)
        rep = json.loads((bad / "reconstruct-report.json").read_text())
        rep[key] = value
        (bad / "reconstruct-report.json").write_text(json.dumps(rep))
        _refused(capsys, [two_poses[0], bad], words, tmp_path / "out")
    (tmp_path / "torn").mkdir()
    shutil.copy(two_poses[1] / "points.ply", tmp_path / "torn" / "points.ply")
    (tmp_path / "torn" / "reconstruct-report.json").write_text('{"format": ')
    _refused(capsys, [two_poses[0], tmp_path / "torn"], "not valid JSON", tmp_path / "out")


@pytest.mark.parametrize("opt,value", [("--hypotheses", "0"), ("--min-overlap", "nan"), ("--min-overlap", "1"),
                                       ("--mesh-depth", "30"), ("--seed", "-1")])
def test_bad_numbers_are_one_line_before_anything(two_poses, tmp_path, capsys, opt, value):
    with pytest.raises(SystemExit) as e:
        cli.main(["merge", str(two_poses[0]), str(two_poses[1]), "-o", str(tmp_path / "out"), opt, value])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and len(err.splitlines()) == 1 and opt in err, err
    assert not (tmp_path / "out").exists()


def test_rig_fingerprint_ignores_paths_and_uncertainty_not_geometry(tmp_path):
    from calib.camera_model import pinhole_model
    from calib.rig import Laser, Rig, Turntable

    cam = tmp_path / "camera.cameramodel"
    pinhole_model(1400.0, 1400.0, 640.0, 480.0, (1280, 960)).write(str(cam))
    rig = Rig(cam, Turntable(np.zeros(3), np.array([0, -1.0, 0])), [Laser(0, np.array([0.85, 0, 0.52, 159.5]))])
    write_rig(tmp_path / "a.json", rig)
    (tmp_path / "copy").mkdir()
    shutil.copy(cam, tmp_path / "copy" / "camera.cameramodel")
    rig.uncertainty = {"lasers": {"0": {"stripe_sigma_px": 0.2}}}
    write_rig(tmp_path / "copy" / "b.json", Rig(tmp_path / "copy" / "camera.cameramodel", rig.turntable, rig.lasers,
                                                rig.uncertainty))
    a = rig_sha256(read_rig(tmp_path / "a.json"))
    assert a == rig_sha256(read_rig(tmp_path / "copy" / "b.json"))
    rig.lasers[0].plane = np.array([0.85, 0, 0.52, 159.6])
    write_rig(tmp_path / "c.json", rig)
    assert rig_sha256(read_rig(tmp_path / "c.json")) != a


# ---------------------------------------------------------------- simulator poses, end to end


def test_scene_pose_turns_the_object_over_and_rests_it_on_the_table(tmp_path):
    from acquire.sim.objects import object_mesh
    from acquire.sim.scene import load_scene

    repo = Path(__file__).resolve().parents[2]
    text = (repo / "datasets" / "scenes" / "cylinder.toml").read_text()
    obj_file = (repo / "datasets" / "objects" / "cylinder.toml").resolve()
    head = text[: text.index("[object]")]
    (tmp_path / "s.toml").write_text(head + f'[object]\nfile = "{obj_file}"\nyaw_deg = 0\n'
                                     "pose_axis = [1, 0, 0]\npose_deg = 90\n")
    scene = load_scene(tmp_path / "s.toml", preset="small")
    R, t = scene.object.T_table_obj
    assert abs(R[2, 2]) < 1e-9  # the cylinder's axis lies flat: the object is on its side
    v = np.asarray(object_mesh(scene.object.object).vertices) @ R.T + t
    assert abs(v[:, 2].min()) < 1e-9  # lowest point on the table plane
    assert scene.object.placement["pose_deg"] == 90
    (tmp_path / "z.toml").write_text(head + f'[object]\nfile = "{obj_file}"\npose_axis = [0, 0, 0]\npose_deg = 9\n')
    with pytest.raises(FabScanError, match="pose_axis"):
        load_scene(tmp_path / "z.toml")


def test_captures_with_a_rig_are_reconstructed_and_a_refusal_leaves_nothing(tmp_path, capsys):
    """Two simulated scan captures of the cylinder (upright, on its side) given with --rig: each is
    reconstructed in the run's hidden folder; a cylinder fits itself turned about its axis, so the merge is
    refused as ambiguous, and neither the merge nor the poses' reconstructions are left behind."""
    from acquire.sim import simulate_capture

    repo = Path(__file__).resolve().parents[2]
    text = (repo / "datasets" / "scenes" / "cylinder.toml").read_text()
    head = text[: text.index("[object]")]
    obj_file = (repo / "datasets" / "objects" / "cylinder.toml").resolve()
    caps = []
    for name, deg in (("upright", 0), ("side", 90)):
        (tmp_path / f"{name}.toml").write_text(head + f'[object]\nfile = "{obj_file}"\npose_axis = [1, 0, 0]\n'
                                               f"pose_deg = {deg}\n")
        simulate_capture("scan", tmp_path / name, scene=tmp_path / f"{name}.toml", preset="small", seed=3,
                         scan_positions=24)
        caps.append(tmp_path / name)
    out = tmp_path / "out"
    rc = cli.main(["merge", str(caps[0]), str(caps[1]), "--rig", str(caps[0] / "truth" / "rig.json"), "-o", str(out),
                   "--hypotheses", "32"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "ambiguous" in err, err
    assert not out.exists()
    assert sorted(p.name for p in caps[1].iterdir()) == ["capture.json", "frames", "truth"]  # the capture untouched


@pytest.mark.slow
def test_simulated_bunny_in_two_poses_end_to_end(tmp_path, shared_data):
    """The simulated bunny upright and on its back, reconstructed with the true rig, merged by the command:
    the registration within 0.1 mm / 0.1° of the truth, the mesh watertight."""
    mesh = shared_data("meshes", "stanford-bunny.obj")
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
    import bench_multipose as bm

    from acquire.sim import simulate_capture
    from reconstruct.scan import ReconstructOptions, reconstruct_capture

    bm.BUNNY_MESH = mesh
    recs, caps = [], []
    for name, (axis, deg) in (("upright", bm.POSES["upright"]), ("back", bm.POSES["back"])):
        scene = bm.scene_file(name, axis, deg, base=tmp_path)
        cap = tmp_path / f"cap-{name}"
        simulate_capture("scan", cap, scene=scene, preset="small", seed=1, scan_positions=90)
        rec = tmp_path / f"rec-{name}"
        reconstruct_capture(cap, bm.uncertain_rig(caps[0] if caps else cap), rec,
                            ReconstructOptions(mesh=False, progress=False, workers=2))
        recs.append(rec)
        caps.append(cap)
    rc = cli.main(["merge", str(recs[0]), str(recs[1]), "-o", str(tmp_path / "merged")])
    assert rc == 0
    rep = json.loads((tmp_path / "merged" / "merge-report.json").read_text())
    assert rep["mesh"]["ok"]
    from reconstruct.merge import read_pose, register_poses

    reg = register_poses([read_pose(recs[0]), read_pose(recs[1])])[1]
    e = bm.registration_error(reg, caps[0], caps[1])
    assert e["rms_mm"] < 0.1 and e["deg"] < 0.1, e
