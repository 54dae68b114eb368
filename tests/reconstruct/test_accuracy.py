"""Accuracy reports: fits against synthetic truth, honest sigmas, robust loss, truth and honesty,
the report files and the command's errors."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import trimesh

from acquire.sim.objects import load_object
from calib.errors import FabScanError
from reconstruct.accuracy import (
    _rotation_from_tilt,
    ScanInput,
    accuracy_report,
    choose_reference,
    fit_cylinder,
    fit_sphere,
    fit_truncated_cone,
    load_scan,
    load_truth,
    Truth,
    truth_report,
)
from reconstruct.accuracy_cli import main as accuracy_main
from reconstruct.accuracy_report import format_report, write_report
from reconstruct.export import write_ply_points
from reconstruct.pointcloud import PointCloud

REPO = Path(__file__).resolve().parents[2]
OBJECTS = REPO / "datasets" / "objects"
LARGE = OBJECTS / "cone-thesis-large.toml"
SMALL = OBJECTS / "cone-thesis-small.toml"


def _pose(off=(3.0, 0.0), tilt_deg=1.0, tilt_az_deg=30.0, rb=40.0):
    """Object-to-table pose of a solid tilted towards ``tilt_az_deg``, its base rim resting on z = 0."""
    th, ta = math.radians(tilt_deg), math.radians(tilt_az_deg)
    R = _rotation_from_tilt(-th * math.sin(ta), th * math.cos(ta))
    return R, np.array([off[0], off[1], rb * math.sin(th)])


def revolved_points(rng, n=10_000, rb=40.0, rt=20.0, h=80.0, noise=0.05, top_frac=0.0, top_extent=1.0,
                    az_range=2 * np.pi, **pose):
    """Points on a truncated cone (rt == rb: a cylinder) with Gaussian noise along the normal (mm),
    turntable frame; a fraction ``top_frac`` on the top cap within ``top_extent`` of its radius."""
    ns = int(n * (1 - top_frac))
    nt = n - ns
    s = rng.uniform(0, h, ns)
    az = rng.uniform(0, az_range, ns)
    r = rb + (rt - rb) * s / h
    q = np.column_stack([r * np.cos(az), r * np.sin(az), s])
    nrm = np.column_stack([h * np.cos(az), h * np.sin(az), np.full(ns, rb - rt)])
    q += nrm / np.linalg.norm(nrm, axis=1)[:, None] * rng.normal(0, noise, ns)[:, None]
    rr = rt * top_extent * np.sqrt(rng.uniform(0, 1, nt))
    a2 = rng.uniform(0, 2 * np.pi, nt)
    q = np.vstack([q, np.column_stack([rr * np.cos(a2), rr * np.sin(a2), h + rng.normal(0, noise, nt)])])
    R, t = _pose(rb=rb, **pose)
    return q @ R.T + t, R


def sphere_points(rng, n=10_000, r=30.0, centre=(2.0, -3.0), noise=0.05, min_elev_deg=-40.0):
    """Points on the part of a resting sphere above elevation ``min_elev_deg`` (seen from above)."""
    u = rng.uniform(math.sin(math.radians(min_elev_deg)), 1.0, n)
    az = rng.uniform(0, 2 * np.pi, n)
    d = np.column_stack([np.sqrt(1 - u * u) * np.cos(az), np.sqrt(1 - u * u) * np.sin(az), u])
    c = np.array([centre[0], centre[1], r])
    return c + d * (r + rng.normal(0, noise, n))[:, None]


def test_cone_fit_recovers_dimensions_within_0_01_mm():
    rng = np.random.default_rng(1)
    pts, R = revolved_points(rng, top_frac=0.1, top_extent=0.7)  # off-centre 3 mm, tilted 1 deg
    fit = fit_truncated_cone(pts, load_object(LARGE))
    assert fit.top_seen and not fit.height_is_lower_bound
    assert fit.bottom_radius_mm == pytest.approx(40.0, abs=0.01)
    assert fit.top_radius_mm == pytest.approx(20.0, abs=0.01)
    assert fit.height_mm == pytest.approx(80.0, abs=0.01)
    axis_err = math.degrees(math.acos(min(1.0, float(fit.solid.axis @ R[:, 2]))))
    assert axis_err < 0.05
    assert fit.dims["tilt_deg"] == pytest.approx(1.0, abs=0.05)
    assert (fit.dims["x0_mm"], fit.dims["y0_mm"]) == pytest.approx((3.0, 0.0), abs=0.01)
    assert fit.robust_sigma_mm == pytest.approx(0.05, rel=0.05)
    # the test can fail: a cone 0.02 mm larger is seen as such
    fit2 = fit_truncated_cone(revolved_points(np.random.default_rng(1), rb=40.02, top_frac=0.1, top_extent=0.7)[0])
    assert abs(fit2.bottom_radius_mm - 40.0) > 0.01


def test_cone_fit_with_caps_unseen_reports_a_lower_bound_height():
    rng = np.random.default_rng(2)
    pts, R = revolved_points(rng, rb=30.0, rt=15.0, h=50.0, tilt_az_deg=200.0, az_range=np.radians(250))
    fit = fit_truncated_cone(pts, load_object(SMALL))
    assert not fit.top_seen and fit.height_is_lower_bound
    assert fit.bottom_radius_mm == pytest.approx(30.0, abs=0.01)
    assert fit.top_radius_mm == pytest.approx(15.0, abs=0.01)  # along the side to the nominal height
    assert 49.5 < fit.height_mm < 50.05
    assert math.degrees(math.acos(min(1.0, float(fit.solid.axis @ R[:, 2])))) < 0.05
    assert any("lower bound" in n for n in fit.notes)


def test_cylinder_and_sphere_fits():
    rng = np.random.default_rng(3)
    pts, R = revolved_points(rng, rb=30.0, rt=30.0, h=70.0, top_frac=0.15, tilt_deg=1.0, off=(-2.0, 4.0))
    cyl = fit_cylinder(pts, load_object(OBJECTS / "cylinder.toml"))
    assert cyl.radius_mm == pytest.approx(30.0, abs=0.01)
    assert cyl.height_mm == pytest.approx(70.0, abs=0.01)
    assert math.degrees(math.acos(min(1.0, float(cyl.solid.axis @ R[:, 2])))) < 0.05
    sph = fit_sphere(sphere_points(rng), load_object(OBJECTS / "sphere.toml"))
    assert sph.radius_mm == pytest.approx(30.0, abs=0.01)
    assert sph.centre_mm == pytest.approx([2.0, -3.0, 30.0], abs=0.01)
    assert sph.dims["gap_below_mm"] == pytest.approx(0.0, abs=0.02)


def test_one_sigma_matches_the_scatter_over_seeds():
    ref = load_object(LARGE)
    truth = np.array([40.0, 20.0, 80.0, 3.0])
    names = ["bottom_radius_mm", "top_radius_mm", "height_mm", "x0_mm"]
    fitted, reported = [], []
    for seed in range(24):
        pts, _ = revolved_points(np.random.default_rng(100 + seed), n=2000, top_frac=0.1, top_extent=0.8)
        fit = fit_truncated_cone(pts, ref)
        fitted.append([fit.dims[n] for n in names])
        reported.append([fit.sigma[n] for n in names])
    fitted, reported = np.array(fitted), np.array(reported)
    # the fitted radius' scatter over the seeds against its reported sigma
    ratio = np.std(fitted[:, 0], ddof=1) / reported[:, 0].mean()
    assert 0.7 < ratio < 1.3, ratio
    # pooled over four quantities, the errors against the truth in units of their sigma (96 values: +-15%)
    z = (fitted - truth) / reported
    rms_z = float(np.sqrt(np.mean(z * z)))
    assert 0.85 < rms_z < 1.15, (rms_z, np.sqrt(np.mean(z * z, axis=0)))
    # and the check can fail: a sigma off by a third is caught
    assert not 0.85 < rms_z * 1.33 < 1.15 and not 0.85 < rms_z / 1.33 < 1.15


def test_gross_outliers_do_not_move_the_robust_fit():
    rng = np.random.default_rng(4)
    pts, R = revolved_points(rng, top_frac=0.1, top_extent=0.7)
    n_out = int(0.02 * len(pts))
    pick = rng.choice(len(pts), n_out, replace=False)
    radial = pts[pick] - [3.0, 0.0, 0.0]
    radial[:, 2] = 0
    radial /= np.linalg.norm(radial, axis=1)[:, None]
    pts[pick] += radial * rng.uniform(5.0, 30.0, n_out)[:, None]  # e.g. fixtures, reflections: all outside
    ref = load_object(LARGE)
    robust = fit_truncated_cone(pts, ref)
    plain = fit_truncated_cone(pts, ref, loss="linear")
    tol = ref.tolerance_mm
    assert abs(robust.bottom_radius_mm - 40.0) < 0.01 and abs(robust.top_radius_mm - 20.0) < 0.01
    assert (~robust.inliers).sum() >= n_out * 0.95
    # plain least squares is dragged out of tolerance: the tolerance check would fail without the robust loss
    assert max(abs(plain.bottom_radius_mm - 40.0), abs(plain.top_radius_mm - 20.0)) > tol


def test_report_files_json_and_html(tmp_path):
    rng = np.random.default_rng(5)
    pts, _ = revolved_points(rng, n=8000, top_frac=0.1, top_extent=0.7)
    rep = accuracy_report(pts, LARGE, sigma=np.full(len(pts), 0.05))
    assert rep.within_tolerance is True
    assert rep.deviation_fitted.rms_mm == pytest.approx(0.05, rel=0.1)
    assert rep.deviation_nominal.p95_mm < 0.12
    assert rep.coverage.fractions["side"] > 0.95 and rep.coverage.fractions["bottom"] < 0.1
    assert rep.honesty is not None and rep.honesty.rms_ratio == pytest.approx(1.0, abs=0.1)
    paths = write_report(rep, tmp_path / "out")
    doc = json.loads(paths["json"].read_text())
    assert doc["format"] == "fabscan.accuracy/1"
    dims = {d["name"]: d for d in doc["dimensions"]}
    assert dims["bottom_radius_mm"]["within_tolerance"] is True
    assert dims["height_mm"]["fitted"] == pytest.approx(80.0, abs=0.02)
    assert doc["coverage"]["fractions"]["visible"] > 0.8
    page = paths["html"].read_text()
    images = re.findall(r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'", page)
    assert len(images) >= 5
    assert all(__import__("base64").b64decode(i)[:8] == b"\x89PNG\r\n\x1a\n" for i in images)
    assert "http://" not in page and "https://" not in page  # self-contained
    text = format_report(rep)
    assert "bottom_radius_mm" in text and "within tolerance" in text


@pytest.fixture(scope="module")
def truth_dir(tmp_path_factory) -> Path:
    """A simulated capture's truth/ (the cone scene: 6, -4 mm off-centre, tilted 1.2 deg)."""
    from acquire.sim.scene import load_scene
    from acquire.sim.truth import write_static_truth

    scene = load_scene(REPO / "datasets" / "scenes" / "cone.toml", preset="small")
    return write_static_truth(tmp_path_factory.mktemp("sim") / "cap", scene)


def test_truth_errors_and_calibration_honesty(truth_dir):
    truth = load_truth(truth_dir)
    assert truth.analytic
    rng = np.random.default_rng(6)
    mesh = truth.mesh
    pts, face = trimesh.sample.sample_surface(mesh, 15_000, seed=1)
    side = (pts[:, 2] > 1.0) & (np.abs(mesh.face_normals[face][:, 2]) < 0.9)  # the side only, as a scan sees it
    pts, nrm = np.asarray(pts)[side], mesh.face_normals[face][side]
    err = rng.normal(0, 0.05, len(pts))
    pts = pts + nrm * err[:, None] + np.array([0.0, 0.0, 0.0])
    rep = accuracy_report(pts, OBJECTS / "cone.toml", sigma=np.full(len(pts), 0.05), truth=truth)
    t = rep.truth
    assert t is not None and t.signed
    assert t.points.rms_mm == pytest.approx(0.05, rel=0.05)
    assert abs(t.points.mean_mm) < 0.005
    assert t.hausdorff_points_mm == pytest.approx(np.abs(err).max(), abs=0.002)
    assert rep.honesty.against == "truth"
    assert rep.honesty.rms_ratio == pytest.approx(1.0, abs=0.05)
    assert rep.honesty.rms_error_ratio == pytest.approx(1.0, abs=0.05)
    assert rep.honesty.predicted_rms_mm == pytest.approx(0.05)
    assert rep.honesty.within_2sigma == pytest.approx(0.954, abs=0.01)
    # an over-confident calibration (predicts half the error) is caught
    over = accuracy_report(pts, OBJECTS / "cone.toml", sigma=np.full(len(pts), 0.025), truth=truth)
    assert over.honesty.rms_ratio == pytest.approx(2.0, abs=0.1)
    assert over.honesty.rms_error_ratio == pytest.approx(2.0, abs=0.1)
    # the fit finds the scene's placement (6, -4 mm in the scene's world frame; the truth's base centre)
    assert np.hypot(rep.fit.dims["x0_mm"], rep.fit.dims["y0_mm"]) == pytest.approx(np.hypot(6.0, 4.0), abs=0.01)
    assert (rep.fit.dims["x0_mm"], rep.fit.dims["y0_mm"]) == pytest.approx(truth.t[:2], abs=0.01)
    assert rep.fit.dims["tilt_deg"] == pytest.approx(1.2, abs=0.02)


def test_honesty_checks_the_per_point_and_shared_parts_apart(truth_dir):
    """Points with independent noise (0.04 mm) and one shared error (the whole surface 0.03 mm out, as a
    laser-plane offset does): each part of the prediction is checked against its own observed part."""
    truth = load_truth(truth_dir)
    rng = np.random.default_rng(8)
    mesh = truth.mesh
    pts, face = trimesh.sample.sample_surface(mesh, 20_000, seed=2)
    side = (pts[:, 2] > 1.0) & (np.abs(mesh.face_normals[face][:, 2]) < 0.9)
    pts, nrm = np.asarray(pts)[side], mesh.face_normals[face][side]
    noise, shared = 0.04, 0.03
    pts = pts + nrm * (rng.normal(0, noise, len(pts)) + shared)[:, None]
    sig_n = np.full(len(pts), noise)
    sig = np.hypot(sig_n, shared)
    scan = ScanInput(pts, sig, sigma_noise=sig_n)
    h = accuracy_report(scan, OBJECTS / "cone.toml", truth=truth).honesty
    assert h.per_point.ratio == pytest.approx(1.0, abs=0.05)
    assert h.per_point.observed_rms_mm == pytest.approx(noise, rel=0.05)
    assert h.shared.observed_rms_mm == pytest.approx(shared, abs=0.003)
    assert h.shared.predicted_rms_mm == pytest.approx(shared, rel=1e-6)
    assert h.shared.ratio == pytest.approx(1.0, abs=0.1)
    d = h.to_dict()
    assert d["per_point"]["part"] == "per point" and d["shared"]["part"] == "shared"
    # a per-point part predicted at half its size is caught, the shared part's check is unchanged
    h2 = accuracy_report(ScanInput(pts, np.hypot(sig_n / 2, shared), sigma_noise=sig_n / 2), OBJECTS / "cone.toml",
                         truth=truth).honesty
    assert h2.per_point.ratio == pytest.approx(2.0, abs=0.1)
    assert h2.shared.ratio == pytest.approx(1.0, abs=0.1)


def test_mesh_input_and_cli(tmp_path, truth_dir, capsys):
    truth = load_truth(truth_dir.parent)  # the capture folder works too
    # a scanned mesh 0.1 mm too large in radius, coarser than the truth, in the truth's pose
    prof = ([(r, 80.0) for r in np.linspace(0, 20.1, 11)] + [(20.1 + 20 * k / 40, 80 - 2 * k) for k in range(1, 41)]
            + [(r, 0.0) for r in np.linspace(40.1, 0, 21)[1:]])
    m = trimesh.creation.revolve(np.array(prof), sections=360)
    if m.volume < 0:
        m.invert()
    m.vertices = np.asarray(m.vertices) @ truth.R.T + truth.t
    stl = tmp_path / "scan.stl"
    m.export(str(stl))
    scan = load_scan(stl, mesh_samples=20_000)
    assert scan.kind == "mesh"
    rep = accuracy_report(scan, OBJECTS / "cone.toml", truth=truth, truth_samples=20_000)
    assert rep.mesh is not None and rep.mesh.watertight
    assert rep.mesh.volume_error_percent == pytest.approx(100 * (m.volume / (math.pi * 80 / 3 * 2800) - 1), abs=0.01)
    assert rep.fit.dims["bottom_radius_mm"] == pytest.approx(40.1, abs=0.01)
    assert rep.truth.hausdorff_mesh_mm == pytest.approx(0.1 * math.cos(math.atan(20 / 80)), abs=0.01)
    # the command: PLY points with sigma, truth folder, several references (the best one is picked)
    rng = np.random.default_rng(7)
    pts, _ = revolved_points(rng, n=6000, rb=30.0, rt=15.0, h=50.0, top_frac=0.1, top_extent=0.6)
    ply = tmp_path / "points.ply"
    write_ply_points(ply, PointCloud(pts, sigma=np.full(len(pts), 0.05)))
    code = accuracy_main([str(ply), "--reference", str(LARGE), str(SMALL), "-o", str(tmp_path / "rep"), "--no-html"])
    out = capsys.readouterr()
    assert code == 0, out.err
    assert "cone-thesis-small.toml" in out.err.splitlines()[-1]
    assert "thesis truncated cone, small" in out.out and "honesty" in out.out
    doc = json.loads((tmp_path / "rep" / "accuracy.json").read_text())
    assert doc["input"]["has_sigma"] and doc["reference"]["name"] == "thesis truncated cone, small"
    assert not (tmp_path / "rep" / "accuracy.html").exists()


def test_choose_reference_picks_the_right_cone():
    pts, _ = revolved_points(np.random.default_rng(8), n=4000)
    best, scores = choose_reference(pts, [SMALL, LARGE])
    assert best.path == LARGE.resolve()
    assert scores[0][1] > 10 * scores[1][1]


def test_bad_inputs_end_in_one_line(tmp_path, capsys):
    ply = tmp_path / "points.ply"
    pts, _ = revolved_points(np.random.default_rng(9), n=3000)
    write_ply_points(ply, PointCloud(pts))
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"")
    bad_type = tmp_path / "pyramid.toml"
    bad_type.write_text('format = "fabscan.object/1"\ntype = "pyramid"\n')
    far = tmp_path / "far.ply"
    write_ply_points(far, PointCloud(pts + [500.0, 0.0, 300.0]))
    few = tmp_path / "few.ply"
    write_ply_points(few, PointCloud(pts[:20]))
    cases = [
        ([str(empty), "--reference", str(LARGE)], "is empty"),
        ([str(ply), "--reference", str(bad_type)], "type is 'pyramid'"),
        ([str(ply), "--reference", str(tmp_path / "missing.toml")], "no such file"),
        ([str(far), "--reference", str(LARGE)], "far from any object"),
        ([str(few), "--reference", str(LARGE)], "at least 100"),
        ([str(ply), "--reference", str(OBJECTS / "sphere.toml")], "do not look like sphere"),
        ([str(tmp_path / "nothing.ply"), "--reference", str(LARGE)], "no such file"),
    ]
    for argv, what in cases:
        code = accuracy_main(argv + ["-o", str(tmp_path / "out")])
        err = capsys.readouterr().err.strip()
        assert code == 2, (argv, err)
        assert len(err.splitlines()) == 1 and err.startswith("reconstruct accuracy: error: "), err
        assert what in err, err
    assert not (tmp_path / "out" / "accuracy.json").exists()
    with pytest.raises(FabScanError, match="far from any object"):
        accuracy_report(pts + [500.0, 0.0, 300.0], LARGE)
    with pytest.raises(FabScanError, match="no fit"):
        accuracy_report(pts, load_object(OBJECTS / "cone.toml").__class__("mesh", {}, name="m"))


def test_reference_objects_carry_tolerances(tmp_path):
    for name in ("cone-thesis-large", "cone-thesis-small", "cylinder", "sphere", "cone"):
        obj = load_object(OBJECTS / f"{name}.toml")
        assert obj.tolerance_mm is not None and obj.tolerance_mm > 0
        assert obj.to_dict()["tolerance_mm"] == obj.tolerance_mm
    assert load_object(OBJECTS / "cone.toml").params["bottom_radius_mm"] == 40.0  # the scenes' cone is unchanged
    p = tmp_path / "c.toml"
    p.write_text('format = "fabscan.object/1"\ntype = "sphere"\nradius_mm = 10\ntolerance_mm = -1\n')
    with pytest.raises(FabScanError, match="tolerance_mm must be at least 0"):
        load_object(p)


def test_truth_report_of_a_mesh_object():
    # No fit for a mesh (the bunny): the error against the true mesh and the honesty of the sigmas.
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=30.0)
    truth = Truth(None, np.eye(3), np.zeros(3), sphere)
    rng = np.random.default_rng(4)
    p, face = trimesh.sample.sample_surface(sphere, 5000, seed=1)
    p = p + sphere.face_normals[face] * rng.normal(0.0, 0.05, (len(p), 1))
    rep = truth_report(ScanInput(p, np.full(len(p), 0.05)), truth)
    assert not truth.analytic and not rep.truth.signed
    assert abs(rep.truth.points.rms_mm - 0.05) < 0.005
    assert 0.9 < rep.honesty.rms_error_ratio < 1.1
    assert rep.to_dict()["format"] == "fabscan.truth-report/1"
    with pytest.raises(FabScanError, match="an accuracy report needs at least"):
        truth_report(ScanInput(p[:3]), truth)


def _cone_mesh(height: float, R: np.ndarray, t: np.ndarray, rb: float = 40.0, rt: float = 20.0) -> trimesh.Trimesh:
    prof = ([(r, height) for r in np.linspace(0, rt, 11)] + [(rt + (rb - rt) * k / 40, height * (1 - k / 40))
                                                              for k in range(1, 41)]
            + [(r, 0.0) for r in np.linspace(rb, 0, 21)[1:]])
    m = trimesh.creation.revolve(np.array(prof), sections=360)
    if m.volume < 0:
        m.invert()
    m.vertices = np.asarray(m.vertices) @ R.T + t
    return m


def test_verdict_fails_a_mesh_out_of_tolerance(tmp_path, capsys):
    # The points are the cone; the mesh is 0.85 mm too tall (as the Poisson mesh of the demo's tilted cone
    # was): the verdict must fail it in plain words, and pass the points.
    from reconstruct.accuracy import accuracy_verdict
    from reconstruct.accuracy_report import format_verdict

    rng = np.random.default_rng(21)
    pts, R = revolved_points(rng, n=8000, top_frac=0.15, top_extent=0.9, noise=0.03)
    t = _pose()[1]
    points = accuracy_report(pts, OBJECTS / "cone.toml")
    stl = tmp_path / "mesh.stl"
    _cone_mesh(80.85, R, t).export(str(stl))
    mesh = accuracy_report(load_scan(stl, mesh_samples=20_000), OBJECTS / "cone.toml")
    assert points.within_tolerance and not mesh.within_tolerance
    v = accuracy_verdict({"points": points, "mesh": mesh}, mesh_area={"measured_mm2": 900.0, "filled_mm2": 100.0})
    assert v.ok == {"points": True, "mesh": False} and v.passed is False
    assert any("height_mm" in r and "+0.8" in r for r in v.reasons["mesh"]), v.reasons
    text = format_verdict(v)
    assert "FAILED: the mesh is out of the 0.2 mm tolerance (the points are within it)" in text
    assert "900 mm² measured, 100 mm² filled (10.0 %" in text
    rows = {r.name: r for r in v.rows}
    assert rows["height_mm"].within == {"points": True, "mesh": False}
    assert rows["surface_p95_mm"].within["points"] is True
    doc = v.to_dict()
    assert doc["format"] == "fabscan.verdict/1" and doc["passed"] is False and doc["ok"]["mesh"] is False
    # the same mesh at the right height passes
    good = tmp_path / "good.stl"
    _cone_mesh(80.0, R, t).export(str(good))
    v2 = accuracy_verdict({"points": points, "mesh": accuracy_report(load_scan(good, mesh_samples=20_000),
                                                                      OBJECTS / "cone.toml")})
    assert v2.passed is True and v2.summary().startswith("PASSED: the points and the mesh are within")
    # the command: points and mesh side by side, verdict.json
    ply = tmp_path / "points.ply"
    write_ply_points(ply, PointCloud(pts))
    code = accuracy_main([str(ply), "--mesh", str(stl), "--reference", str(OBJECTS / "cone.toml"), "-o",
                          str(tmp_path / "rep"), "--no-html"])
    out = capsys.readouterr().out
    assert code == 0 and "FAILED: the mesh is out of the 0.2 mm tolerance" in out
    assert json.loads((tmp_path / "rep" / "verdict.json").read_text())["ok"] == {"points": True, "mesh": False}
    assert (tmp_path / "rep" / "mesh" / "accuracy.json").is_file()


def test_verdict_of_a_mesh_object_is_not_judged():
    from reconstruct.accuracy import TruthComparison, TruthReport, accuracy_verdict, deviation_stats

    d = deviation_stats(np.array([0.01, -0.02, 0.03]))
    pts = TruthReport(ScanInput(np.zeros((3, 3))), TruthComparison(d, False), None)
    mesh = TruthReport(ScanInput(np.zeros((3, 3)), kind="mesh"), TruthComparison(d, False, d, d), None)
    v = accuracy_verdict({"points": pts, "mesh": mesh})
    assert v.passed is None and v.ok == {"points": None, "mesh": None}
    assert "no verdict" in v.summary() and {r.name for r in v.rows} >= {"truth_rms_mm", "truth_hausdorff_mm"}
