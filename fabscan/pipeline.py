"""The whole pipeline on the simulated FabScan: captures, calibrations, scan, reconstruction.

Every stage is the same library call its command makes, and every result is scored against the
simulator's truth as it goes, so the demo shows both how to run the toolkit and how far each
stage is from the truth.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calib.errors import FabScanError
from calib.rig import Rig, read_rig


@dataclass
class StageResult:
    """One stage: its name, seconds, the files it wrote, and figures to print (name → text)."""

    name: str
    seconds: float
    outputs: list[Path]
    figures: dict[str, str] = field(default_factory=dict)
    text: str = ""


def rig_errors(est: Rig, truth: Rig) -> dict[str, float]:
    """Errors of an estimated rig against the truth (degrees and mm, camera frame).

    Laser planes: normal angle and the plane's offset where the object stands (at the true
    turntable point); stepper axes: direction angle; turntable: axis angle, and the axis point's
    distance from the true axis (across it) and along it (the table surface height).
    """
    out: dict[str, float] = {}
    c = truth.turntable.point if truth.turntable is not None else np.zeros(3)
    for las in est.lasers:
        t = truth.laser(las.id)
        q = t.plane if t.plane[:3] @ las.plane[:3] > 0 else -t.plane
        out[f"laser{las.id}_normal_deg"] = math.degrees(math.acos(min(1.0, abs(las.plane[:3] @ q[:3]))))
        out[f"laser{las.id}_offset_mm"] = abs((las.plane[:3] @ c - las.plane[3]) - (q[:3] @ c - q[3]))
        if las.axis is not None and t.axis is not None:
            # the axis within the laser plane (its tilt out of the plane is unobservable in a small sweep)
            n = las.plane[:3]
            ta = t.axis.direction - (t.axis.direction @ n) * n
            out[f"laser{las.id}_axis_deg"] = math.degrees(
                math.acos(min(1.0, abs(las.axis.direction @ ta) / np.linalg.norm(ta))))
    if est.turntable is not None and truth.turntable is not None:
        a, ta = est.turntable.axis, truth.turntable.axis
        out["turntable_axis_deg"] = math.degrees(math.acos(min(1.0, a @ ta)))
        d = est.turntable.point - truth.turntable.point
        out["turntable_point_across_mm"] = float(np.linalg.norm(d - (d @ ta) * ta))
        out["turntable_point_along_mm"] = float(abs(d @ ta))
    return out


def run_demo(
    out_dir: Path | str,
    quick: bool = False,
    scene: Path | str | None = None,
    seed: int = 0,
    report: Callable[[StageResult], None] | None = None,
) -> list[StageResult]:
    """Run every stage on the built-in simulated scanner into ``out_dir``; returns the stages.

    ``quick`` uses the simulator's small preset (640x480, short sequences); the default is the
    full 1280x960 scanner. ``report`` is called after each stage (e.g. to print it).
    """
    from acquire.sim import simulate_capture
    from calib.camera_files import calibrate_camera_files
    from calib.rig_files import calibrate_laser_capture, calibrate_turntable_capture

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    preset = "small" if quick else "full"
    cap_dir, cal_dir = out / "captures", out / "calibration"
    stages: list[StageResult] = []

    pending: list[StageResult] = []

    def stage(name: str, fn: Callable[[], tuple]) -> None:
        t0 = time.perf_counter()
        outputs, figures, *text = fn()  # (outputs, figures) or (outputs, figures, text)
        st = StageResult(name, time.perf_counter() - t0, outputs, figures, text[0] if text else "")
        stages.append(st)
        if report and name != "accuracy of the points":
            report(st)
        elif report:
            pending.append(st)

    def capture(kind: str, name: str, **opts: Any):
        def fn():
            s = simulate_capture(kind, cap_dir / name, scene=scene, preset=preset, seed=seed, overwrite=True, **opts)
            return [cap_dir / name], {"frames": str(getattr(s, "frames_total", "")) or "done"}
        return fn

    stage("acquire camera-calibration (simulated)", capture("camera-calibration", "camera"))

    camera_path = cal_dir / "camera.cameramodel"

    def camera():
        run = calibrate_camera_files([cap_dir / "camera"], None, camera_path)
        truth = read_rig(cap_dir / "camera" / "truth" / "rig.json").load_camera()
        est, tr = run.calibration.intrinsics, truth.intrinsics()[1]
        sig = run.calibration.intrinsics_sigma
        figs = {
            "RMS": f"{run.calibration.rms_per_point:.3f} px per point",
            "fx, fy, cx, cy error": ", ".join(f"{e - t:+.2f}" for e, t in zip(est[:4], tr[:4])) + " px",
            "within 2 sigma": f"{int(np.sum(np.abs(est - tr) < 2 * sig))} of {len(est)} intrinsics",
        }
        return run.written[:3], figs

    stage("calibrate camera", camera)
    stage("acquire laser-calibration (simulated)", capture("laser-calibration", "laser"))
    rig_path = cal_dir / "rig.json"

    def laser():
        run = calibrate_laser_capture(cap_dir / "laser", camera_path, rig_path)
        errs = rig_errors(run.rig, read_rig(cap_dir / "laser" / "truth" / "rig.json"))
        figs = {}
        for lid, c in run.calibrations.items():
            figs[f"laser {lid} normal"] = f"error {errs[f'laser{lid}_normal_deg']:.4f}° (1σ {c.normal_sigma_deg:.4f}°)"
            figs[f"laser {lid} plane at the object"] = f"error {errs[f'laser{lid}_offset_mm']:.4f} mm"
            if f"laser{lid}_axis_deg" in errs:
                figs[f"laser {lid} axis (in its plane)"] = f"error {errs[f'laser{lid}_axis_deg']:.4f}° (1σ {c.axis_sigma_deg:.4f}°)"
        return run.written, figs

    stage("calibrate laser", laser)
    # the full demo keeps within minutes: 37 turntable poses over 180° and 200 scan positions
    # (the simulator's full preset takes 73 and 400)
    full = {} if quick else {"turntable_positions": 37}
    stage("acquire turntable-calibration (simulated)", capture("turntable-calibration", "turntable", **full))

    def turntable():
        run = calibrate_turntable_capture(cap_dir / "turntable", camera_path, rig_path)
        errs = rig_errors(run.rig, read_rig(cap_dir / "turntable" / "truth" / "rig.json"))
        c = run.calibration
        figs = {
            "axis": f"error {errs['turntable_axis_deg']:.4f}° (1σ {c.axis_sigma_deg:.4f}°)",
            "axis point": f"error {errs['turntable_point_across_mm']:.3f} mm across, "
                          f"{errs['turntable_point_along_mm']:.3f} mm along (1σ {c.point_sigma_mm:.3f} mm)",
            "steps per revolution": f"fits {c.turntable.steps_per_revolution / c.step_scale:.1f}",
        }
        return run.written, figs

    stage("calibrate turntable", turntable)
    from acquire.sim.scene import load_scene

    placed = load_scene(scene, preset).object
    what = placed.object.name or placed.object.type if placed is not None else "empty table"
    stage(f"acquire scan (simulated {what})", capture("scan", "scan", **({} if quick else {"scan_positions": 200})))
    recon_dir = out / "reconstruction"
    recon: dict[str, Any] = {}

    def reconstruct():
        from reconstruct.scan import ReconstructOptions, reconstruct_capture

        res = reconstruct_capture(cap_dir / "scan", rig_path, recon_dir, ReconstructOptions(progress=False))
        recon["report"] = res.report
        figs = {"points": f"{len(res.cloud)} (coloured, with per-point sigma)" if res.cloud.sigma is not None
                else f"{len(res.cloud)}"}
        figs.update(_mesh_figures(res))
        outs = [res.points_path] + ([res.mesh_path] if res.mesh_path else []) + [res.report_path]
        return outs, figs

    stage("reconstruct", reconstruct)
    reports: dict[str, Any] = {}
    measured: dict[str, Any] = {}  # the AccuracyReport or TruthReport of each input, for the verdict

    def accuracy(kind: str):
        def fn():
            from reconstruct.accuracy import accuracy_report, load_scan, load_truth
            from reconstruct.accuracy_report import write_report

            truth = load_truth(cap_dir / "scan" / "truth")
            src = recon_dir / ("points.ply" if kind == "points" else "mesh.stl")
            if kind == "mesh" and not src.is_file():
                raise FabScanError(f"{src}: no mesh was written (the reconstruction's mesh failed its check: "
                                   f"{recon_dir / 'reconstruct-report.json'} says why)")
            if not truth.analytic:  # a mesh object (the bunny): no fit, the truth alone
                return _truth_only(load_scan(src), truth, out / f"accuracy-{kind}", kind, reports, measured)
            rep = accuracy_report(load_scan(src), truth.object, truth=truth)
            paths = write_report(rep, out / f"accuracy-{kind}")
            reports[kind] = rep
            measured[kind] = rep
            figs = {}
            for dc in rep.dimensions:
                if dc.nominal is not None and dc.name.endswith("_mm"):
                    figs[dc.name] = f"{dc.fitted:.3f} ± {dc.sigma:.3f} (nominal {dc.nominal:.3f}, error {dc.error:+.3f})"
            if rep.truth is not None:
                figs["against the true surface"] = (f"RMS {rep.truth.points.rms_mm:.3f} mm, mean {rep.truth.points.mean_mm:+.3f} mm, "
                                                    f"Hausdorff {rep.truth.hausdorff_points_mm:.3f} mm")
            if rep.honesty is not None:
                h = rep.honesty
                figs["observed / predicted error"] = (
                    f"{h.rms_error_ratio:.2f} (RMS {h.observed_rms_mm:.4f} mm observed, {h.predicted_rms_mm:.4f} mm "
                    f"predicted; 1 = honest); RMS(error/σ) {h.rms_ratio:.2f}, robust {h.robust_ratio:.2f}, "
                    f"{h.within_2sigma:.0%} within 2 sigma")
                for part in (rep.honesty.per_point, rep.honesty.shared):
                    if part is not None:
                        figs[f"observed / predicted, {part.part} part"] = (
                            f"{part.ratio:.2f} ({part.observed_rms_mm:.4f} mm observed, {part.predicted_rms_mm:.4f} mm predicted)")
            return list(paths.values()), figs
        return fn

    stage("accuracy of the mesh", accuracy("mesh"))
    stage("accuracy of the points", accuracy("points"))
    from reconstruct.accuracy_report import format_report

    pts_report = reports["points"]
    stages[-1].text = pts_report if isinstance(pts_report, str) else format_report(pts_report)
    if report:
        for st in pending:
            report(st)
    stage("verdict: points and mesh", lambda: _verdict({"points": measured["points"], "mesh": measured["mesh"]},
                                                       recon.get("report"), out / "verdict.json"))
    return stages


def _mesh_figures(res: Any) -> dict[str, str]:
    """The reconstruct stage's mesh figures: its check, which mesher, measured and filled area."""
    if res.mesh is None:
        return {}
    m = res.report["mesh"]
    figs = {"mesh": m["summary"] + ("" if res.mesh_path else " (not written)")}
    if m.get("fallback"):
        figs["mesher"] = m["fallback"]
    if m.get("measured_area_mm2") is not None:
        figs["mesh area"] = (f"{m['measured_area_mm2']:.0f} mm² measured, {m['filled_area_mm2']:.0f} mm² filled "
                             f"({100 * m['filled_share']:.1f} %: {m['holes']['count']} holes and caps closed)")
        b = m.get("bottom")
        if b is not None:
            lo, hi = b["rim_z_range_mm"]
            figs["mesh bottom"] = (f"closed at the lowest measured rim, {lo:+.2f} to {hi:+.2f} mm from the table"
                                   + (", on the table plane" if m.get("bottom_closed_on_table") else ""))
    return figs


def _verdict(measured: dict[str, Any], recon_report: dict[str, Any] | None, path: Path
             ) -> tuple[list[Path], dict[str, str], str]:
    """The final stage: points and mesh side by side (the stage's text) and the verdict, in ``path``."""
    from reconstruct.accuracy import accuracy_verdict
    from reconstruct.accuracy_report import format_verdict, write_verdict

    area = None
    m = (recon_report or {}).get("mesh") or {}
    if m.get("measured_area_mm2") is not None:
        area = {"measured_mm2": m["measured_area_mm2"], "filled_mm2": m["filled_area_mm2"]}
    v = accuracy_verdict(measured, mesh_area=area)
    write_verdict(v, path)
    return [path], {"verdict": v.summary()}, format_verdict(v)


def _truth_only(scan: Any, truth: Any, folder: Path, kind: str, reports: dict[str, Any],
                measured: dict[str, Any]) -> tuple[list[Path], dict[str, str]]:
    """The demo's accuracy stage for an object with no fit (a mesh): the error against the truth and the
    sigmas' honesty, into ``folder/truth-report.json``; its figures, and a text for the points."""
    from calib.fileformat import write_json_atomic
    from reconstruct.accuracy import truth_report

    rep = truth_report(scan, truth)
    measured[kind] = rep
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "truth-report.json"
    write_json_atomic(path, rep.to_dict())
    t = rep.truth
    figs = {"against the true surface": f"RMS {t.points.rms_mm:.3f} mm, mean {t.points.mean_mm:.3f} mm, "
                                        f"Hausdorff {t.hausdorff_points_mm:.3f} mm (unsigned: a mesh object)"}
    if t.truth_to_mesh is not None:
        figs["true surface to the mesh"] = f"mean {t.truth_to_mesh.mean_mm:.3f} mm, RMS {t.truth_to_mesh.rms_mm:.3f} mm"
    if rep.honesty is not None:
        h = rep.honesty
        figs["observed / predicted error"] = (f"{h.rms_error_ratio:.2f} (RMS {h.observed_rms_mm:.4f} mm observed, "
                                              f"{h.predicted_rms_mm:.4f} mm predicted; 1 = honest)")
    reports[kind] = "\n".join(["no dimensions to fit (a mesh object): measured against the simulator's truth"]
                              + [f"{k}: {v}" for k, v in figs.items()])
    return [path], figs


def format_stage(st: StageResult) -> str:
    """A stage as printed: name and time, its figures, where its outputs are."""
    lines = [f"== {st.name} ({st.seconds:.1f} s)"]
    lines += [f"   {k}: {v}" for k, v in st.figures.items()]
    if st.outputs:
        lines.append("   wrote: " + ", ".join(str(p) for p in st.outputs))
    if st.text:
        lines.append(st.text)
    return "\n".join(lines)


def run_scan(
    out_dir: Path | str,
    capture: Callable[[str, Path], None],
    calibration: Path | str | None = None,
    reference: Path | str | None = None,
    report: Callable[[StageResult], None] | None = None,
) -> list[StageResult]:
    """Scan with a scanner: calibrate it (or reuse ``calibration``), scan, reconstruct, measure.

    ``capture(kind, directory)`` takes one capture of ``kind`` into ``directory`` with the scanner
    (the real one over serial or the simulator: the caller decides). ``calibration`` is a folder
    holding ``camera.cameramodel`` and ``rig.json`` from an earlier run; without it the three
    calibration captures are taken and solved first. ``reference``: a ``datasets/objects/*.toml``
    to measure the result against (the scan's ``truth/`` is used too when the simulator made it).
    """
    from calib.camera_files import calibrate_camera_files
    from calib.rig_files import calibrate_laser_capture, calibrate_turntable_capture

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cap_dir = out / "captures"
    stages: list[StageResult] = []

    def stage(name: str, fn: Callable[[], tuple]) -> None:
        t0 = time.perf_counter()
        outputs, figures, *text = fn()  # (outputs, figures) or (outputs, figures, text)
        st = StageResult(name, time.perf_counter() - t0, outputs, figures, text[0] if text else "")
        stages.append(st)
        if report:
            report(st)

    def take(kind: str, name: str):
        def fn():
            capture(kind, cap_dir / name)
            return [cap_dir / name], {}
        return fn

    if calibration is not None:
        cal = Path(calibration)
        camera_path, rig_path = cal / "camera.cameramodel", cal / "rig.json"
        for pth in (camera_path, rig_path):
            if not pth.is_file():
                raise FabScanError(f"{cal}: holds no {pth.name} (a calibration folder from an earlier fabscan run)")
        rig = read_rig(rig_path)
        rig.require_turntable()
        if not rig.lasers:
            raise FabScanError(f"{rig_path}: has no laser calibration yet — run `calibrate laser` first")
    else:
        cal = out / "calibration"
        camera_path, rig_path = cal / "camera.cameramodel", cal / "rig.json"
        stage("acquire camera-calibration", take("camera-calibration", "camera"))

        def camera():
            run = calibrate_camera_files([cap_dir / "camera"], None, camera_path)
            figs = {"RMS": f"{run.calibration.rms_per_point:.3f} px per point"}
            figs.update({f"warning {i + 1}": w for i, w in enumerate(run.report.warnings)})
            return run.written[:3], figs

        stage("calibrate camera", camera)
        stage("acquire laser-calibration", take("laser-calibration", "laser"))

        def laser():
            run = calibrate_laser_capture(cap_dir / "laser", camera_path, rig_path)
            return run.written, {f"laser {lid}": f"normal 1σ {c.normal_sigma_deg:.4f}°, d 1σ {c.distance_sigma_mm:.3f} mm"
                                 for lid, c in run.calibrations.items()}

        stage("calibrate laser", laser)
        stage("acquire turntable-calibration", take("turntable-calibration", "turntable"))

        def turntable():
            run = calibrate_turntable_capture(cap_dir / "turntable", camera_path, rig_path)
            c = run.calibration
            return run.written, {"axis": f"1σ {c.axis_sigma_deg:.4f}°, point 1σ {c.point_sigma_mm:.3f} mm",
                                 **{f"warning {i + 1}": w for i, w in enumerate(c.warnings)}}

        stage("calibrate turntable", turntable)

    stage("acquire scan", take("scan", "scan"))
    recon_dir = out / "reconstruction"

    recon: dict[str, Any] = {}

    def reconstruct():
        from reconstruct.scan import ReconstructOptions, reconstruct_capture

        res = reconstruct_capture(cap_dir / "scan", rig_path, recon_dir, ReconstructOptions(progress=False))
        recon["report"], recon["mesh_path"] = res.report, res.mesh_path
        figs = {"points": str(len(res.cloud))}
        figs.update(_mesh_figures(res))
        return [res.points_path] + ([res.mesh_path] if res.mesh_path else []) + [res.report_path], figs

    stage("reconstruct", reconstruct)
    if reference is not None:
        def accuracy():
            from reconstruct.accuracy import accuracy_report, load_scan, load_truth
            from reconstruct.accuracy_report import format_report, write_report

            truth_dir = cap_dir / "scan" / "truth"
            truth = load_truth(truth_dir) if truth_dir.is_dir() else None
            measured = {"points": accuracy_report(load_scan(recon_dir / "points.ply"), reference, truth=truth)}
            paths = list(write_report(measured["points"], out / "accuracy").values())
            if recon.get("mesh_path") is not None:
                measured["mesh"] = accuracy_report(load_scan(recon["mesh_path"]), reference, truth=truth)
                paths += list(write_report(measured["mesh"], out / "accuracy-mesh").values())
            vpaths, figs, text = _verdict(measured, recon.get("report"), out / "verdict.json")
            return paths + vpaths, figs, format_report(measured["points"]) + "\n\n" + text

        stage("accuracy", accuracy)
    return stages
