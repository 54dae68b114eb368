"""``reconstruct merge``: poses registered, merged, meshed and reported; every bad input one line, nothing
written. Fast tests on synthetic reconstruct outputs; a slow end-to-end one on the simulated bunny."""

from __future__ import annotations

import json
import math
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
