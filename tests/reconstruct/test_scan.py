"""The reconstruction of a simulated scan: accuracy against the true cone, outputs, bad inputs.

One small simulated cone scan (60 steps, 640x480, with texture) is made once per session.
"""

from __future__ import annotations

import json
import shutil
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import trimesh

from acquire.sim import simulate_capture
from acquire.sim.objects import load_object, surface_distance
from calib.camera_model import pinhole_model
from calib.rig import read_rig, write_rig
from reconstruct import cli
from calib.errors import FabScanError
from reconstruct.pointcloud import PointCloud
from reconstruct.scan import (ReconstructOptions, _dimmed_on_surface, _without_dimmed, filter_cloud,
                             reconstruct_capture)


@pytest.fixture(scope="session")
def cone_capture(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("scan") / "cone"
    simulate_capture("scan", out, preset="small", seed=3, scan_positions=60)
    return out


@pytest.fixture(scope="session")
def rig_with_uncertainty(cone_capture) -> Path:
    """The true rig plus an uncertainty block (plane covariance, stripe noise)."""
    rig = read_rig(cone_capture / "truth" / "rig.json")
    n = rig.lasers[0].plane[:3]
    T = np.linalg.svd(np.eye(3) - np.outer(n, n))[0][:, :2]
    B = np.zeros((4, 3))
    B[:3, :2] = T * 2e-4
    B[3, 2] = 0.03
    rig.uncertainty = {"lasers": {"0": {"plane_cov": (B @ B.T).tolist(), "axis_direction_cov": None,
                                        "axis_point_cov": (np.eye(3) * 0.05**2).tolist(),
                                        "stripe_sigma_px": 0.1}}}
    path = cone_capture / "truth" / "rig-uncertain.json"
    write_rig(path, rig)
    return path


@pytest.fixture(scope="session")
def cone_result(cone_capture, rig_with_uncertainty, tmp_path_factory):
    out = tmp_path_factory.mktemp("out") / "cone"
    return reconstruct_capture(cone_capture, rig_with_uncertainty, out, ReconstructOptions(workers=2))


def _truth(capture: Path):
    doc = json.loads((capture / "truth" / "object.json").read_text())
    obj = load_object(doc["object"]["source"])
    R, t = np.array(doc["R_table_object"]), np.array(doc["t_table_object"])
    return obj, R, t


def test_points_on_the_true_cone(cone_capture, cone_result):
    obj, R, t = _truth(cone_capture)
    pts = trimesh.load(cone_result.points_path)  # independent reader
    p = np.asarray(pts.vertices, dtype=float)
    d = surface_distance(obj, (p - t) @ R)
    rms = float(np.sqrt(np.mean(d**2)))
    assert len(p) > 5000
    assert rms < 0.06, rms  # with the top cap, lit at 4 degrees (0.1 mm RMS there)
    local = (p - t) @ R
    side = (local[:, 2] > 2.0) & (local[:, 2] < obj.params["height_mm"] - 2.0)
    assert float(np.sqrt(np.mean(d[side] ** 2))) < 0.04  # where the sheet meets the surface squarely
    # the table's own stripe is gone, the cone's side is kept down to the plate
    assert p[:, 2].min() >= -0.3 and d[p[:, 2] < 0.5].max() < 0.35 and (p[:, 2] < 0.5).sum() >= 10
    assert (local[:, 2] > obj.params["height_mm"] - 0.5).sum() > 300  # the top cap, lit at 4 degrees
    assert np.hypot(p[:, 0], p[:, 1]).max() <= 100.0
    raw = pts.metadata["_ply_raw"]["vertex"]["data"]
    colours = np.c_[raw["red"], raw["green"], raw["blue"]]
    assert colours.std() > 0 and colours.mean() > 30  # sampled from the texture frames, not a constant
    sigma = np.asarray(raw["sigma"])
    assert np.all(np.isfinite(sigma)) and np.all(sigma > 0) and np.median(sigma) < 0.2
    normals = np.c_[raw["nx"], raw["ny"], raw["nz"]]
    radial = np.c_[p[:, :2], np.zeros(len(p))]
    assert np.mean(np.einsum("ij,ij->i", normals[side], radial[side]) > 0) > 0.98  # outward
    assert np.mean(normals[local[:, 2] > obj.params["height_mm"] - 0.3, 2] > 0.5) > 0.9  # the cap's face up
    rep = json.loads(cone_result.report_path.read_text())
    assert rep["format"] == "fabscan.reconstruct-report/1"
    assert rep["points"]["count"] == len(p) and rep["counts"]["below_lower_limit"] > 0
    assert rep["counts"]["kept"] == len(p) and rep["counts"]["dimmed_mesh_only"] >= 0
    meshed = cone_result.meshed_cloud  # the points file's points, the dimmed rows' ones and the stripe's ends
    c = rep["counts"]
    mesh_only = c["dimmed_mesh_only"] + c["stripe_ends_meshed"] - c["stripe_end_rows_replaced"]
    assert len(meshed) == len(p) + mesh_only == len(p) + int(meshed.dimmed.sum())
    assert cone_result.cloud.dimmed is None
    assert {"triangulate_wall", "filter", "normals", "mesh", "total"} <= set(rep["seconds"])
    # 60 steps: stripes ~3 mm apart, too far for the surface scatter; said so, nothing added
    sc = rep["sigma"]["surface_scatter"]
    assert sc["estimated"] is False and sc["sigma_mm"] == 0.0 and sc["median_ratio"] is None
    assert np.all(np.asarray(raw["sigma_noise"]) <= sigma + 1e-9)


def test_sigma_absent_without_uncertainty(cone_capture, tmp_path):
    res = reconstruct_capture(cone_capture, cone_capture / "truth" / "rig.json", tmp_path / "o",
                              ReconstructOptions(mesh=False, workers=2, colour=False))
    assert res.cloud.sigma is None and res.cloud.colors is None
    assert res.report["sigma"] is None and res.mesh_path is None
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == ["points.ply", "reconstruct-report.json"]


def test_watertight_mesh_of_the_right_volume(cone_capture, cone_result):
    import manifold3d

    obj, R, t = _truth(cone_capture)
    m = trimesh.load(cone_result.mesh_path)
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0
    rep = cone_result.report["mesh"]
    assert rep["ok"] and rep["used"] == "range" and rep["measured_area_mm2"] > 2 * rep["filled_area_mm2"]
    # the range mesher closes the bottom at the lowest measured rim, not on the table plane under it
    lo, hi = rep["bottom"]["rim_z_range_mm"]
    assert abs(m.bounds[0, 2] - lo) < 1e-6 and not rep["bottom_closed_on_table"]
    # so its volume is the cone's above that rim (the tilted cone's true mesh cut at the rim's height)
    true = trimesh.load(cone_capture / "truth" / "object.ply", process=False)
    cut = manifold3d.Manifold(manifold3d.Mesh64(vert_properties=np.array(true.vertices, order="C"),
                                                tri_verts=np.array(true.faces, dtype=np.uint64, order="C")))
    above = cut.trim_by_plane((0.0, 0.0, 1.0), 0.5 * (lo + hi)).volume()
    assert abs(m.volume / above - 1.0) < 0.01, m.volume / above
    s, _ = trimesh.sample.sample_surface(m, 20000, seed=0)
    side = s[:, 2] > hi + 0.5  # above the bottom patch
    assert np.mean(surface_distance(obj, (s[side] - t) @ R)) < 0.05  # 6 degrees between stripes


def test_dimmed_rows_are_meshed_not_written():
    # A cylinder's points, one in ten from a stripe row dimmed by a laser shadow (0.3 mm off), and a few
    # stray points: the points file's points are filtered as if the dimmed ones were not there, and the
    # dimmed ones, kept for the mesh, are not written.
    rng = np.random.default_rng(5)
    n = 6000
    a, z = rng.uniform(0.0, 2.0 * np.pi, n), rng.uniform(1.0, 40.0, n)
    p = np.c_[30.0 * np.cos(a), 30.0 * np.sin(a), z]
    dim = rng.random(n) < 0.1
    p[dim, :2] *= 30.3 / 30.0
    p[:6] += rng.normal(0.0, 8.0, (6, 3))
    dim[:6] = False
    opts = ReconstructOptions()
    out, stats = filter_cloud(PointCloud(p, dimmed=dim), opts)
    alone, _ = filter_cloud(PointCloud(p[~dim]), opts)
    np.testing.assert_array_equal(out.positions[~out.dimmed], alone.positions)
    assert out.dimmed.sum() >= 0.9 * dim.sum() and stats["counts"]["outliers"] >= 6
    written = _without_dimmed(out)
    assert written.dimmed is None and len(written) == len(alone)
    with pytest.raises(FabScanError, match="dimmed by a laser shadow"):
        _without_dimmed(PointCloud(p[:10], dimmed=np.ones(10, bool)))


def test_dimmed_rows_off_the_surface_are_not_meshed():
    # A cylinder (r 30 mm, sigma 0.02 mm) whose dimmed rows are half within 2 sigma of it (a shadow's
    # penumbra: meshed) and half 1 mm inside it (the sheet running off an edge mixes the stripe with what
    # lies beyond): only the first half goes to the mesher; without sigma the kept points' own scatter
    # decides the same way.
    rng = np.random.default_rng(7)
    n = 8000
    a, z = rng.uniform(0.0, 2.0 * np.pi, n), rng.uniform(1.0, 40.0, n)
    r = 30.0 + rng.normal(0.0, 0.02, n)
    dim = rng.random(n) < 0.1
    near = dim & (rng.random(n) < 0.5)
    far = dim & ~near
    r[near] += rng.uniform(-0.04, 0.04, near.sum())
    r[far] -= 1.0
    p = np.c_[r * np.cos(a), r * np.sin(a), z]
    normals = np.c_[np.cos(a), np.sin(a), np.zeros(n)]
    for sigma in (np.full(n, 0.02), None):
        keep = _dimmed_on_surface(PointCloud(p, normals=normals, sigma=sigma, dimmed=dim))
        assert keep[~dim].all()
        assert keep[near].mean() > 0.97 and not keep[far].any()
    # nothing dimmed, or no normals: everything is meshed
    assert _dimmed_on_surface(PointCloud(p, normals=normals)).all()
    assert _dimmed_on_surface(PointCloud(p, dimmed=dim)).all()


@pytest.mark.parametrize("fmt", ["ply-ascii", "pcd", "pts"])
def test_point_formats_round_trip(cone_capture, cone_result, tmp_path, fmt):
    rc = cli.main([str(cone_capture), "--rig", str(cone_capture / "truth" / "rig-uncertain.json"),
                   "-o", str(tmp_path), "--format", fmt, "--no-mesh", "--quiet", "--workers", "2"])
    assert rc == 0
    ref = cone_result.cloud
    name = {"ply-ascii": "points.ply", "pcd": "points.pcd", "pts": "points.pts"}[fmt]
    path = tmp_path / name
    if fmt == "ply-ascii":
        assert path.read_bytes().startswith(b"ply\nformat ascii")
        p = np.asarray(trimesh.load(path).vertices)
    elif fmt == "pcd":
        text = path.read_bytes()
        head, _, body = text.partition(b"DATA binary\n")
        fields = dict(line.split(" ", 1) for line in head.decode().strip().splitlines() if not line.startswith("#"))
        names, sizes = fields["FIELDS"].split(), [int(x) for x in fields["SIZE"].split()]
        types_ = fields["TYPE"].split()
        dt = np.dtype([(nm, {"F": "<f", "I": "<i", "U": "<u"}[ty] + str(sz)) for nm, sz, ty in zip(names, sizes, types_)])
        rec = np.frombuffer(body, dtype=dt, count=int(fields["POINTS"]))
        p = np.c_[rec["x"], rec["y"], rec["z"]].astype(float)
        np.testing.assert_allclose(rec["sigma"], ref.sigma, rtol=1e-6)
    else:
        lines = path.read_text().splitlines()
        assert int(lines[0]) == len(lines) - 1
        table = np.loadtxt(lines[1:])
        p = table[:, :3]
        np.testing.assert_array_equal(table[:, 3:6].astype(np.uint8), ref.colors)
    np.testing.assert_allclose(p, ref.positions, atol=1e-4)


@pytest.mark.parametrize("fmt", ["stl-ascii", "obj"])
def test_mesh_formats_round_trip(cone_capture, cone_result, tmp_path, fmt):
    rc = cli.main([str(cone_capture), "--rig", str(cone_capture / "truth" / "rig.json"), "-o", str(tmp_path),
                   "--mesh-format", fmt, "--positive-octant", "--quiet", "--no-colour"])
    assert rc == 0
    path = tmp_path / ("mesh.stl" if fmt == "stl-ascii" else "mesh.obj")
    if fmt == "stl-ascii":
        assert path.read_bytes().lstrip().startswith(b"solid")
    m = trimesh.load(path, process=True)
    assert m.is_watertight and m.volume > 0
    assert m.bounds[0].min() > 0.5  # moved into the positive octant
    rep = json.loads((tmp_path / "reconstruct-report.json").read_text())
    np.testing.assert_allclose(m.bounds[0], 1.0, atol=1e-4)
    assert np.asarray(rep["mesh"]["offset_mm"])[:2].min() > 0  # x, y: the object spans the axis


# ---------------------------------------------------------------- bad input


def _copy_capture(src: Path, dst: Path, edit) -> Path:
    """A capture sharing ``src``'s frames (symlinked) with an edited capture.json."""
    dst.mkdir(parents=True)
    (dst / "frames").symlink_to(src / "frames")
    doc = json.loads((src / "capture.json").read_text())
    edit(doc)
    (dst / "capture.json").write_text(json.dumps(doc))
    return dst


def _run_bad(capsys, capture: Path, rig: Path, out: Path) -> str:
    rc = cli.main([str(capture), "--rig", str(rig), "-o", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and err.startswith("reconstruct: error: "), err
    assert not out.exists() or not any(out.iterdir()), list(out.iterdir())
    return err


def test_laser_on_only_capture(cone_capture, tmp_path):
    """Without laser-off frames the background is estimated; the cone stays on its true surface."""
    def drop(doc):
        doc["frames"] = [f for f in doc["frames"] if f["role"] != "background"]
    cap = _copy_capture(cone_capture, tmp_path / "cap", drop)
    res = reconstruct_capture(cap, cone_capture / "truth" / "rig.json", tmp_path / "out",
                              ReconstructOptions(workers=2, mesh=False))
    ext = res.report["extraction"]
    assert ext["estimated_background_frames"] == res.report["counts"]["laser_frames"] == 60
    assert "estimated" in ext["background"] and any("no laser-off frame" in n for n in ext["notes"])
    obj, R, t = _truth(cone_capture)
    d = surface_distance(obj, (res.cloud.positions - t) @ R)
    assert len(d) > 5000 and float(np.sqrt(np.mean(d**2))) < 0.06  # with laser-off frames: 0.048


def test_green_laser_without_backgrounds(tmp_path):
    """A green laser, colour frames and no laser-off frames: extracted on the green channel against the
    other two (the capture says green), within the accuracy of the red default; red is wrong and says so."""
    scene = Path(__file__).resolve().parents[2] / "datasets" / "scenes" / "cone.toml"
    text = scene.read_text().replace('file = "../objects/cone.toml"', f'file = "{scene.parent.parent / "objects" / "cone.toml"}"')
    text = text.replace("[[lasers]]\nid = 0\n", '[[lasers]]\nid = 0\ncolour = "green"\n')
    assert 'colour = "green"' in text
    (tmp_path / "green.toml").write_text(text)
    cap = tmp_path / "cap"
    simulate_capture("scan", cap, scene=tmp_path / "green.toml", preset="small", seed=5, scan_positions=30,
                     laser_frames="colour", background_frames=False, texture=False)
    doc = json.loads((cap / "capture.json").read_text())
    assert doc["lasers"][0]["colour"] == "green" and {f["role"] for f in doc["frames"]} == {"laser"}
    rig = cap / "truth" / "rig.json"
    assert read_rig(rig).lasers[0].colour == "green"
    res = reconstruct_capture(cap, rig, tmp_path / "out", ReconstructOptions(workers=2, mesh=False))
    assert res.report["extraction"]["laser_colours"] == {"0": "green"}
    obj, R, t = _truth(cap)
    d = surface_distance(obj, (res.cloud.positions - t) @ R)
    assert len(d) > 2500 and float(np.sqrt(np.mean(d**2))) < 0.075  # with laser-off frames: 0.047
    # the red channel holds only the laser's leak and the scene: far fewer points, or none
    try:
        red = reconstruct_capture(cap, rig, tmp_path / "red", ReconstructOptions(workers=2, mesh=False,
                                                                                 laser_colour="red"))
        assert len(red.cloud) < 0.5 * len(res.cloud)
    except FabScanError as e:
        assert "looks green" in str(e)


def test_bad_laser_colour_option(cone_capture, tmp_path):
    with pytest.raises(FabScanError, match="--laser-colour: colour 'purple'"):
        reconstruct_capture(cone_capture, cone_capture / "truth" / "rig.json", tmp_path / "out",
                            ReconstructOptions(laser_colour="purple"))


def test_bad_camera_size(cone_capture, tmp_path, capsys):
    rig = read_rig(cone_capture / "truth" / "rig.json")
    pinhole_model(500.0, 500.0, 160.0, 120.0, (320, 240)).write(str(tmp_path / "small.cameramodel"))
    rig.camera = tmp_path / "small.cameramodel"
    write_rig(tmp_path / "rig.json", rig)
    err = _run_bad(capsys, cone_capture, tmp_path / "rig.json", tmp_path / "out")
    assert "640x480" in err and "320x240" in err


def test_bad_no_laser_found(cone_capture, tmp_path, capsys):
    def blank(doc):
        bg = {(f["turntable_step"], f["laser_step"]): f["file"] for f in doc["frames"] if f["role"] == "background"}
        for f in doc["frames"]:
            if f["role"] == "laser":
                f["file"] = bg[(f["turntable_step"], f["laser_step"])]
    cap = _copy_capture(cone_capture, tmp_path / "cap", blank)
    # the output folder already exists with a file of its own: it must survive, and nothing be added
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    rc = cli.main([str(cap), "--rig", str(cone_capture / "truth" / "rig.json"), "-o", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "no laser line found" in err and len(err.splitlines()) == 1
    assert [p.name for p in out.iterdir()] == ["notes.txt"]


def test_bad_calibration_capture(cone_capture, tmp_path, capsys):
    cap = _copy_capture(cone_capture, tmp_path / "cap", lambda d: d.update(kind="laser-calibration"))
    assert "not a scan" in _run_bad(capsys, cap, cone_capture / "truth" / "rig.json", tmp_path / "out")


def test_bad_missing_rig(cone_capture, tmp_path, capsys):
    assert "no such rig file" in _run_bad(capsys, cone_capture, tmp_path / "nope.json", tmp_path / "out")


def test_bad_rig_without_the_laser(cone_capture, tmp_path, capsys):
    rig = read_rig(cone_capture / "truth" / "rig.json")
    rig.lasers[0].id = 5
    write_rig(tmp_path / "rig.json", rig)
    err = _run_bad(capsys, cone_capture, tmp_path / "rig.json", tmp_path / "out")
    assert "no laser 0" in err


def test_accuracy_dispatch(monkeypatch, capsys):
    fake = types.ModuleType("reconstruct.accuracy_cli")
    fake.main = lambda argv: 7 if argv == ["x", "--y"] else 0
    monkeypatch.setitem(sys.modules, "reconstruct.accuracy_cli", fake)
    import reconstruct

    # once the real module was imported (by another test) the package attribute wins over sys.modules
    monkeypatch.setattr(reconstruct, "accuracy_cli", fake, raising=False)
    assert cli.main(["accuracy", "x", "--y"]) == 7


def test_accuracy_missing_module(monkeypatch, capsys):
    import builtins

    real_import = builtins.__import__

    def no_accuracy(name, globals=None, locals=None, fromlist=(), level=0):
        if name == "reconstruct" and fromlist and "accuracy_cli" in fromlist:
            raise ModuleNotFoundError("No module named 'reconstruct.accuracy_cli'", name="reconstruct.accuracy_cli")
        return real_import(name, globals, locals, fromlist, level)

    monkeypatch.delitem(sys.modules, "reconstruct.accuracy_cli", raising=False)
    monkeypatch.setattr(builtins, "__import__", no_accuracy)
    assert cli.main(["accuracy"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("reconstruct accuracy: error:")


def test_no_temporaries_left(cone_result):
    assert not [p for p in cone_result.points_path.parent.iterdir() if p.name.startswith(".")]
    shutil.rmtree(cone_result.points_path.parent / "nothing", ignore_errors=True)


def test_surface_scatter_is_added_to_both_sigmas(cone_capture, rig_with_uncertainty, tmp_path, monkeypatch):
    import reconstruct.scan as scan_mod
    from reconstruct.pointcloud import SurfaceScatter

    # The 60-step scan is too coarse for the estimate; let it through to test the wiring.
    monkeypatch.setattr(scan_mod, "SCATTER_MAX_RADIUS_MM", 50.0)
    opts = dict(mesh=False, workers=2, colour=False)
    off = reconstruct_capture(cone_capture, rig_with_uncertainty, tmp_path / "off",
                              ReconstructOptions(surface_scatter=False, **opts))
    real = reconstruct_capture(cone_capture, rig_with_uncertainty, tmp_path / "real", ReconstructOptions(**opts))
    assert off.report["sigma"]["surface_scatter"] is None
    sc = real.report["sigma"]["surface_scatter"]
    assert sc["estimated"] and sc["points"] > 1000
    # the simulated cone's residuals are what its sigmas say (median ratio that of a chi-square within its
    # spread): next to nothing added
    assert abs(sc["median_ratio"] / 0.45494 - 1.0) < 0.1 and sc["sigma_mm"] < 0.005
    np.testing.assert_allclose(real.cloud.sigma, off.cloud.sigma, atol=0.005)

    fixed = SurfaceScatter(0.01, 5000, 2.0, 128, 0.9)
    monkeypatch.setattr(scan_mod, "surface_scatter", lambda *a, **k: fixed)
    on = reconstruct_capture(cone_capture, rig_with_uncertainty, tmp_path / "on", ReconstructOptions(**opts))
    assert on.report["sigma"]["surface_scatter"]["sigma_mm"] == 0.01
    np.testing.assert_allclose(on.cloud.sigma**2, off.cloud.sigma**2 + 1e-4, rtol=1e-9)
    np.testing.assert_allclose(on.cloud.sigma_noise**2, off.cloud.sigma_noise**2 + 1e-4, rtol=1e-9)
    np.testing.assert_array_equal(on.cloud.positions, off.cloud.positions)
    assert "surface scatter 0.010 mm included" in cli.summary(on)


def test_table_from_the_scan_when_the_rig_guessed_it(cone_capture, tmp_path):
    """A turntable calibrated without the board's base height puts the table at the board's lowest corners
    (here 5 mm too high): the scan's own stripe on the table puts it back within 0.1 mm, and the cone's
    lowest 5 mm survive; with a measured base height the rig is kept and the disagreement is a warning."""
    rig = read_rig(cone_capture / "truth" / "rig.json")
    rig.turntable.point = rig.turntable.point + 5.0 * rig.turntable.axis
    rig.uncertainty = {"turntable": {"table_source": "lowest board row"}}
    write_rig(tmp_path / "guessed.json", rig)
    res = reconstruct_capture(cone_capture, tmp_path / "guessed.json", tmp_path / "out",
                              ReconstructOptions(workers=2, mesh=False))
    table = res.report["table"]
    assert table["used"] == "scan" and abs(table["shift_mm"] - 5.0) < 0.1
    assert abs(table["scan"]["height_mm"] + 5.0) < 0.1 and table["scan"]["tilt_deg"] < 0.1
    obj, R, t = _truth(cone_capture)
    d = surface_distance(obj, (res.cloud.positions - t) @ R)  # moved back into the true turntable frame
    assert float(np.sqrt(np.mean(d**2))) < 0.1 and res.cloud.positions[:, 2].min() < 1.0
    rig.uncertainty = {"turntable": {"table_source": "base_mm", "table_height_sigma_mm": 0.05}}
    write_rig(tmp_path / "measured.json", rig)
    kept = reconstruct_capture(cone_capture, tmp_path / "measured.json", tmp_path / "out2",
                               ReconstructOptions(workers=2, mesh=False))
    assert kept.report["table"]["used"] == "rig" and kept.report["table"]["shift_mm"] == 0.0
    assert any("lies -5.0" in w for w in kept.report["table"]["warnings"])
    assert "warning: the scan's table stripe lies -5.0" in cli.summary(kept)
    # the truth: the scan agrees with it, nothing to say
    true = reconstruct_capture(cone_capture, cone_capture / "truth" / "rig.json", tmp_path / "out3",
                               ReconstructOptions(workers=2, mesh=False))
    assert abs(true.report["table"]["scan"]["height_mm"]) < 0.1 and not true.report["table"]["warnings"]


def test_stripe_ends_join_their_pieces_for_the_mesh_only():
    # Two frames' profiles down a wall x = 10 mm (rows 10..20, z = 30 - row), the last two rows dimmed (the
    # sheet running off the wall's foot); each frame's end at row 20.4. The end goes right after row 20 of its
    # piece (past the dimmed row 20 when it is there), the dimmed rows past it go, the end takes its anchor's
    # normal and sigma and is mesh only; an end off the anchor's tangent plane, or whose anchor is gone, does not.
    from reconstruct.scan import _with_stripe_ends

    rows = np.arange(10, 23)
    p, frame, seg, pix, dim = [], [], [], [], []
    for f in (0, 1):
        y = 5.0 * f
        p.append(np.c_[np.full(rows.size, 10.0), np.full(rows.size, y), 30.0 - rows])
        frame.append(np.full(rows.size, f))
        seg.append(np.zeros(rows.size, int))
        pix.append(np.c_[100.0 + 0.1 * rows, rows])
        dim.append(rows >= 21)
    cloud = PointCloud(np.concatenate(p), normals=np.tile([1.0, 0.0, 0.0], (26, 1)), sigma=np.full(26, 0.02),
                       frame=np.concatenate(frame), laser=np.zeros(26, int), pixel=np.concatenate(pix).astype(float),
                       dimmed=np.concatenate(dim), segment=np.concatenate(seg))
    ends = {"positions": np.array([[10.0, 0.0, 9.6], [10.0, 5.0, 9.6], [11.0, 5.0, 9.6]]),
            "pixel": np.array([[102.04, 20.4], [102.04, 20.4], [102.04, 20.4]]), "frame": np.array([0, 1, 1]),
            "laser": np.zeros(3, int), "segment": np.zeros(3, int), "anchor_v": np.array([20, 20, 20]),
            "outward": np.array([1, 1, 1])}
    out, counts = _with_stripe_ends(cloud, ends)
    assert counts == {"stripe_ends_meshed": 2, "stripe_end_rows_replaced": 4}
    assert len(out) == 26 - 4 + 2
    for f in (0, 1):
        m = out.frame == f
        np.testing.assert_allclose(out.pixel[m, 1], [*range(10, 21), 20.4])  # in order along the piece
        assert out.dimmed[m].tolist() == [False] * 11 + [True]
        np.testing.assert_allclose(out.positions[m][-1], [10.0, 5.0 * f, 9.6])
        np.testing.assert_allclose(out.normals[m][-1], [1.0, 0.0, 0.0])
    # without the anchor (filtered out), nothing is added
    gone = cloud.select(~((cloud.frame == 0) & (cloud.pixel[:, 1] == 20)))
    out, counts = _with_stripe_ends(gone, {k: v[:1] for k, v in ends.items()})
    assert counts["stripe_ends_meshed"] == 0 and len(out) == len(gone)


def test_stripe_ends_bring_the_mesh_bottom_to_the_true_base(cone_capture, cone_result, rig_with_uncertainty, tmp_path):
    # The range mesh's bottom rim (its measured vertices on the rim of the measured surface, near the base)
    # lies on the true base with the stripe's sub-row ends; without them it lies up to a row spacing (0.44 mm
    # at 640x480) above it where it is the last lit rows, and 0.2-0.7 mm below and inside it where dimmed rows
    # mixing the base's stripe with the table's passed the dimmed-row gate (the ends replace those).
    # The points are the same either way.
    obj, R, t = _truth(cone_capture)
    without = reconstruct_capture(cone_capture, rig_with_uncertainty, tmp_path / "without",
                                  ReconstructOptions(workers=2, stripe_ends=False))
    np.testing.assert_array_equal(without.cloud.positions, cone_result.cloud.positions)
    assert (tmp_path / "without" / "points.ply").read_bytes() == cone_result.points_path.read_bytes()
    assert cone_result.report["counts"]["stripe_ends_meshed"] > 40  # most of the 60 profiles at the base
    assert "stripe_ends_meshed" not in without.report["counts"]

    def rim_height(mesh) -> tuple[float, float]:
        F = mesh.faces[~mesh.filled]
        e = np.sort(np.r_[F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]], axis=1)
        u, n = np.unique(e, axis=0, return_counts=True)
        rim = np.unique(u[n == 1])
        z = ((mesh.vertices[rim] - t) @ R)[:, 2]  # height above the true base, object frame
        z = z[z < 4.0]
        return float(np.sqrt(np.mean(z**2))), float(np.median(np.abs(z)))  # RMS, median |height|

    before, after = rim_height(without.mesh), rim_height(cone_result.mesh)
    assert before[0] > 0.3 and after[0] < 0.5 * before[0], (before, after)
    assert before[1] > 0.2 and after[1] < 0.08, (before, after)
