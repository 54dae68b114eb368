"""What the page's buttons run: the calibration steps, a scan, an accuracy report — each the same library
calls as the commands (``acquire``, ``calibrate camera|laser|turntable``, ``reconstruct``, ``reconstruct
accuracy``), run as a :class:`fabscan.serve.jobs.Job` on the one device.

Calibration step ``camera``: a camera-calibration capture into ``captures/camera`` and
:func:`calib.camera_files.calibrate_camera_files`; ``laser``: a laser-calibration capture and
:func:`calib.rig_files.calibrate_laser_capture`; ``turntable``: a turntable-calibration capture (the board on the
table, or the table's own markers) and :func:`calib.rig_files.calibrate_turntable_capture`. All write into
``calibration/`` (``camera.cameramodel``, ``rig.json``, the reports and plots). A scan takes a scan capture while
:class:`reconstruct.live.LiveFeeder` reconstructs it (the page shows the cloud as it grows), then finishes the
reconstruction (mesh included) and, on the simulator, measures the points against the scene's truth.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from calib.errors import FabScanError
from fabscan.serve.device import ServeDevice
from fabscan.serve.jobs import Cancelled, Job, JobRunner
from fabscan.serve.workfolder import WorkFolder

STEPS = ("camera", "laser", "turntable")
KIND_OF_STEP = {"camera": "camera-calibration", "laser": "laser-calibration", "turntable": "turntable-calibration"}
REPORT_OF_STEP = {"camera": "camera-report.json", "laser": "laser-report.json", "turntable": "turntable-report.json"}
PLOTS_OF_STEP = {"camera": ("camera-residuals.png", "camera-coverage.png", "camera-uncertainty.png"),
                 "laser": ("laser-report.png",), "turntable": ("turntable-report.png",)}
INSTRUCTIONS = {
    "camera": {"sim": "The simulated user holds the board in front of the camera in new poses; nothing to do.",
               "serial": "Hold the board still in front of the camera, each time in a new place and at a new tilt "
                         "(fill the corners of the image too); press Ready for each pose."},
    "laser": {"sim": "The board stands on the turntable; the table turns it through the laser.",
              "serial": "Stand the board on the turntable facing the camera (take any object off the table), "
                        "then press Ready. The table turns it through the laser."},
    "turntable": {"sim": "The board on the turntable (or the table's own markers) is seen over half a turn.",
                  "serial": "Leave the board standing on the turntable facing the camera (or, for a marker "
                            "turntable, clear the table), then press Ready."},
}
RESOLUTIONS = ("lowest", "low", "normal", "high", "higher")


class Flows:
    """The jobs of one ``fabscan serve``: its work folder, device and job runner."""

    def __init__(self, work: WorkFolder, device: ServeDevice, runner: JobRunner) -> None:
        self.work, self.device, self.runner = work, device, runner
        device.prompt = self._prompt

    def _prompt(self, message: str) -> None:
        job = self.runner.current
        if job is None:
            raise FabScanError(f"the scanner needs the user, but no job is running: {message}")
        self.device.wait_for_user(lambda: job.ask(message))

    # ---------------------------------------------------------------- device captures
    def _capture(self, job: Job, kind: str, out: Path, on_image=None, **options: Any) -> None:
        """One capture of ``kind`` into ``out`` (replacing an earlier one) with the device, frame progress on
        the job, frames to the preview and to ``on_image``."""
        dev = self.device
        job.stage(f"taking the {kind} capture", None)

        def image_hook(frame, image) -> None:
            dev.show_job_frame(image, f"{kind}: {frame.role} frame, turntable step {frame.turntable_step}")
            if on_image is not None:
                on_image(frame, image)

        dev.begin_job()
        try:
            if dev.kind == "sim":
                from acquire.sim import simulate_capture

                simulate_capture(kind, out, scene=dev.scene, preset=dev.preset, seed=dev.seed, overwrite=True,
                                 progress=job.progress, on_image=image_hook, **options)
            else:
                from acquire.sequences import preset_options, run_capture

                scanner = dev.open()
                board = dev.board
                if kind != "scan" and board is None:
                    raise FabScanError("a calibration capture needs the board: give it on the Calibrate page "
                                       "(e.g. chessboard:9x6:15mm) or start with --board")
                run_capture(kind, scanner, out, preset_options("full", **options), board=board,
                            overwrite=True, progress=job.progress, on_image=image_hook)
        finally:
            dev.end_job()
            if dev.kind == "serial" and dev.scanner is not None:
                try:  # the capture leaves laser and light off: back to what the preview had
                    dev.settings(laser=dev.laser_on, light=dev.light)
                except FabScanError:
                    pass

    # ---------------------------------------------------------------- calibration
    def calibrate(self, step: str, board: str | None = None) -> Job:
        """Start calibration step ``step`` (camera, laser, turntable); :class:`Busy` if a job is running."""
        if step not in STEPS:
            raise FabScanError(f"calibration step '{step}' is not one of {', '.join(STEPS)}")
        if board:
            self.device.set_board(board)
        if step != "camera" and not self.work.camera_model.is_file():
            raise FabScanError("calibrate the camera first: the laser and turntable steps need its model")
        if step == "turntable" and not self._has_lasers():
            raise FabScanError("calibrate the laser first: the turntable step adds to its rig.json")
        return self.runner.submit(f"calibrate-{step}", f"calibrate {step}", lambda job: self._calibrate(job, step))

    def _has_lasers(self) -> bool:
        if not self.work.rig.is_file():
            return False
        from calib.rig import read_rig

        return bool(read_rig(self.work.rig).lasers)

    def _calibrate(self, job: Job, step: str) -> dict[str, Any]:
        work = self.work
        cap = work.capture(step)
        self._capture(job, KIND_OF_STEP[step], cap)
        job.checkpoint()
        work.calibration.mkdir(parents=True, exist_ok=True)
        if step == "camera":
            from calib.camera_files import calibrate_camera_files

            job.stage("detecting the board and solving the camera", None)
            calibrate_camera_files([cap], None, work.camera_model, progress=job.progress)
        elif step == "laser":
            from calib.rig_files import calibrate_laser_capture

            job.stage("finding the stripes and solving the laser plane", None)
            calibrate_laser_capture(cap, work.camera_model, work.rig, progress=job.progress)
        else:
            from calib.rig_files import calibrate_turntable_capture

            job.stage("solving the turntable axis", None)
            calibrate_turntable_capture(cap, work.camera_model, work.rig)
        return {"step": step, "calibration": self.calibration_status()[step]}

    def calibration_status(self) -> dict[str, Any]:
        """Each step: done or not (the camera model, the rig's lasers, its turntable), when, its report's
        figures, warnings, plots (work-folder paths) and instructions; ``ready`` when a scan can be taken."""
        out: dict[str, Any] = {}
        times: dict[str, float | None] = {}
        rig = None
        if self.work.rig.is_file():
            from calib.rig import read_rig

            try:
                rig = read_rig(self.work.rig)
            except FabScanError:
                rig = None
        have = {"camera": self.work.camera_model.is_file(), "laser": rig is not None and bool(rig.lasers),
                "turntable": rig is not None and rig.turntable is not None}
        for step in STEPS:
            rep_path = self.work.calibration / REPORT_OF_STEP[step]
            rep = _read(rep_path) if have[step] else None
            done = have[step]
            source = self.work.camera_model if step == "camera" else self.work.rig
            times[step] = (rep_path if rep is not None else source).stat().st_mtime if done else None
            d: dict[str, Any] = {"done": done, "instructions": INSTRUCTIONS[step][self.device.kind],
                                 "figures": {}, "warnings": [], "plots": [], "stale": False,
                                 "when": time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(times[step]))
                                 if done else None}
            if rep is not None:
                d["figures"], d["warnings"] = _figures(step, rep)
                d["figures"].update(self._truth_errors(step))
                d["plots"] = [self.work.relative(self.work.calibration / p) for p in PLOTS_OF_STEP[step]
                              if (self.work.calibration / p).is_file()]
            elif done:
                d["figures"] = {"source": "imported (no report: see calibration/rig.json)"}
            out[step] = d
        cam = times["camera"]
        for step in ("laser", "turntable"):
            if out[step]["done"] and cam is not None and times[step] is not None and times[step] < cam - 1.0:
                out[step]["stale"] = True
                out[step]["warnings"] = ["solved with an earlier camera model: run this step again"] + out[step]["warnings"]
        out["ready"] = all(out[s]["done"] and not out[s]["stale"] for s in STEPS)
        return out

    def _truth_errors(self, step: str) -> dict[str, str]:
        """The simulator's truth against the calibration, where the capture has one."""
        truth = self.work.capture(step) / "truth" / "rig.json"
        if not truth.is_file():
            return {}
        try:
            from calib.rig import read_rig
            from fabscan.pipeline import rig_errors

            if step == "camera":
                from calib.camera_model import read_cameramodel

                est = read_cameramodel(self.work.camera_model).intrinsics()[1]
                tru = read_rig(truth).load_camera().intrinsics()[1]
                return {"error against the truth: fx, fy, cx, cy":
                        ", ".join(f"{e - t:+.2f}" for e, t in zip(est[:4], tru[:4])) + " px"}
            errs = rig_errors(read_rig(self.work.rig), read_rig(truth))
        except (FabScanError, OSError, ValueError):
            return {}
        if step == "laser":
            return {f"error against the truth: {k.replace('_', ' ')}": f"{v:.4f}" for k, v in errs.items()
                    if k.startswith("laser")}
        return {f"error against the truth: {k.replace('_', ' ')}": f"{v:.4f}" for k, v in errs.items()
                if k.startswith("turntable")}

    # ---------------------------------------------------------------- scans
    def scan(self, resolution: str | None = None, positions: int | None = None, label: str | None = None,
             reference: str | None = None) -> Job:
        """Start a scan (``resolution`` a named one, or ``positions`` per turn); :class:`Busy` if a job runs."""
        if not self.calibration_status()["ready"]:
            raise FabScanError("calibrate the camera, the laser and the turntable first (the Calibrate page's "
                               "three steps)")
        if resolution is not None and positions is not None:
            raise FabScanError("give a resolution or a number of positions, not both")
        if resolution is not None:
            from acquire.sequences import resolution_positions

            positions = resolution_positions(resolution)
        if positions is not None and not 2 <= int(positions) <= 3200:
            raise FabScanError(f"a scan takes 2 to 3200 turntable positions, not {positions}")
        ref_path = self.reference_path(reference) if reference else None
        name = self.work.new_scan_name(label)
        return self.runner.submit("scan", f"scan {name}", lambda job: self._scan(job, name, positions, ref_path))

    def _scan(self, job: Job, name: str, positions: int | None, reference: Path | None) -> dict[str, Any]:
        from reconstruct.live import LiveFeeder
        from reconstruct.scan import ReconstructOptions

        work = self.work
        d = work.scan_dir(name)
        cap, rec = d / "capture", d / "reconstruction"
        status = self.device.status()
        work.write_scan_note(name, started=time.strftime("%Y-%m-%dT%H:%M:%S"), state="scanning",
                             positions=positions, device={k: status.get(k) for k in ("kind", "name", "camera", "port")},
                             rig=work.relative(work.rig))
        feed = LiveFeeder(cap, work.rig, rec, ReconstructOptions(progress=False))
        job.live = feed
        job.result = {"scan": name}
        try:
            self._capture(job, "scan", cap, on_image=feed, **({"scan_positions": positions} if positions else {}))
        except BaseException as e:
            if feed.reconstruction is not None:
                feed.reconstruction.abort()
            work.write_scan_note(name, state="cancelled" if isinstance(e, Cancelled) else "failed",
                                 error=None if isinstance(e, Cancelled) else str(e).splitlines()[0] if str(e) else None)
            raise
        if feed.reconstruction is None:
            raise FabScanError("the scan took no frame")
        job.stage("reconstructing: table, filters, normals and the mesh", None)
        try:
            res = feed.reconstruction.finish()
        except FabScanError as e:  # the capture is kept, and the points if they were written before the failure
            work.write_scan_note(name, state="failed", error=str(e).splitlines()[0] if str(e) else None,
                                 finished=time.strftime("%Y-%m-%dT%H:%M:%S"))
            raise
        work.write_scan_note(name, state="done", finished=time.strftime("%Y-%m-%dT%H:%M:%S"))
        job.note(f"{len(res.cloud):,} points; mesh: {res.report['mesh'].get('summary', 'none')}")
        truth = cap / "truth"
        if reference is not None or truth.is_dir():
            job.stage("measuring the accuracy", None)
            try:
                self._accuracy(name, reference)
            except FabScanError as e:  # the scan is fine: say why it was not measured
                job.note(f"accuracy not measured: {e}")
        job.live = None
        return {"scan": name, "summary": work.scan_summary(name)}

    def accuracy(self, name: str, reference: str) -> Job:
        """Measure scan ``name`` against ``reference`` (a reference object's name) as a job."""
        ref = self.reference_path(reference)
        d = self.work.scan_dir(name)
        if not (d / "reconstruction" / "points.ply").is_file():
            raise FabScanError(f"scan '{name}' has no points to measure")
        return self.runner.submit("accuracy", f"accuracy of {name}", lambda job: self._accuracy_job(job, name, ref))

    def _accuracy_job(self, job: Job, name: str, ref: Path) -> dict[str, Any]:
        job.stage("fitting the reference and measuring", None)
        self._accuracy(name, ref)
        return {"scan": name, "summary": self.work.scan_summary(name)}

    def _accuracy(self, name: str, reference: Path | None) -> None:
        from reconstruct.accuracy import accuracy_report, load_scan, load_truth, truth_report
        from reconstruct.accuracy_report import write_report

        d = self.work.scan_dir(name)
        truth_dir = d / "capture" / "truth"
        truth = load_truth(truth_dir) if truth_dir.is_dir() else None
        scan = load_scan(d / "reconstruction" / "points.ply")
        out = d / "accuracy"
        if reference is None and truth is not None and not truth.analytic:
            from calib.fileformat import write_json_atomic

            out.mkdir(parents=True, exist_ok=True)
            write_json_atomic(out / "truth-report.json", truth_report(scan, truth).to_dict())
            return
        write_report(accuracy_report(scan, reference if reference is not None else truth.object, truth=truth), out)

    def references(self) -> list[dict[str, str]]:
        """Reference objects to measure against: the repository's ``datasets/objects`` and uploaded ones."""
        rows = []
        for folder, where in ((_datasets_objects(), "datasets"), (self.work.uploads, "uploaded")):
            if folder is not None and folder.is_dir():
                for p in sorted(folder.glob("*.toml")):
                    rows.append({"name": p.stem if where == "datasets" else f"uploaded:{p.stem}", "source": where})
        return rows

    def reference_path(self, name: str) -> Path:
        """The ``.toml`` of reference ``name`` (see :meth:`references`); a one-line error for any other."""
        from fabscan.serve.workfolder import NAME_RE

        uploaded = name.startswith("uploaded:")
        stem = name.partition(":")[2] if uploaded else name
        folder = self.work.uploads if uploaded else _datasets_objects()
        if not NAME_RE.match(stem) or folder is None or not (folder / f"{stem}.toml").is_file():
            raise FabScanError(f"there is no reference object '{name[:80]}' (see the list on the Results page)")
        return folder / f"{stem}.toml"


def _datasets_objects() -> Path | None:
    p = Path(__file__).resolve().parents[2] / "datasets" / "objects"
    return p if p.is_dir() else None


def _read(path: Path) -> dict[str, Any] | None:
    import json

    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _f(v: Any, fmt: str) -> str:
    try:
        return format(float(v), fmt)
    except (TypeError, ValueError):
        return "n/a"


def _figures(step: str, rep: dict[str, Any]) -> tuple[dict[str, str], list[str]]:
    """A report's figures in words (name → text) and its warnings."""
    if step == "camera":
        s = rep.get("summary", {})
        intr, sig = s.get("intrinsics", {}), s.get("intrinsics_sigma", {})
        figs = {"RMS reprojection error": f"{_f(s.get('rms_px_per_point'), '.3f')} px per point "
                                          f"({_f(s.get('rms_px_per_axis'), '.3f')} px per axis)",
                "images": f"{s.get('images_used')} used, {s.get('points')} points, "
                          f"{s.get('points_rejected')} rejected",
                "lens model": str(s.get("lensmodel"))}
        for k in ("fx", "fy", "cx", "cy"):
            if k in intr:
                figs[k] = f"{_f(intr[k], '.2f')} ± {_f(sig.get(k), '.2f')} px"
        worst = (s.get("projection_uncertainty_px") or {}).get("worst_direction_1sigma") or {}
        if worst and "error" not in worst:
            figs["projection uncertainty (1σ)"] = ", ".join(f"{k} {_f(v, '.3f')}" for k, v in worst.items()) + " px"
        if "coverage_fraction" in s:
            figs["coverage"] = f"{_f(100 * s['coverage_fraction'], '.0f')} % of the image cells"
        return figs, list(rep.get("warnings", []))
    if step == "laser":
        figs, warns = {}, []
        for lid, lr in sorted(rep.get("lasers", {}).items()):
            figs[f"laser {lid} plane normal (1σ)"] = f"± {_f(lr.get('normal_sigma_deg'), '.4f')}°"
            figs[f"laser {lid} plane distance (1σ)"] = f"± {_f(lr.get('distance_sigma_mm'), '.3f')} mm"
            if lr.get("axis_sigma_deg") is not None:
                figs[f"laser {lid} stepper axis (1σ)"] = f"± {_f(lr.get('axis_sigma_deg'), '.4f')}°"
            figs[f"laser {lid} residuals"] = (f"stripe {_f(lr.get('laser_rms_px'), '.3f')} px, corners "
                                              f"{_f(lr.get('corner_rms_px'), '.3f')} px, plane "
                                              f"{_f(lr.get('plane_rms_mm'), '.4f')} mm")
            figs[f"laser {lid} views"] = (f"{lr.get('views_used')} used, {lr.get('views_rejected')} left out "
                                          f"({lr.get('colour')} laser)")
            warns += [f"laser {lid}: {w}" for w in lr.get("warnings", [])]
        return figs, warns
    table = rep.get("table") or {}
    figs = {"axis (1σ)": f"± {_f(rep.get('axis_sigma_deg'), '.4f')}°",
            "axis point (1σ)": f"± {_f(rep.get('point_sigma_mm'), '.3f')} mm",
            "reprojection RMS": f"{_f(rep.get('rms_px'), '.3f')} px over {len(rep.get('frames', []))} poses "
                                f"spanning {_f(rep.get('angle_span_deg'), '.0f')}°",
            "step scale": f"{_f(rep.get('step_scale'), '.5f')} ± {_f(rep.get('step_scale_sigma'), '.5f')}",
            "direction": str(rep.get("direction")),
            "table surface": f"{table.get('source')}"
                             + (f" ± {_f(table.get('height_sigma_mm'), '.3f')} mm"
                                if table.get("height_sigma_mm") is not None else "")}
    return figs, list(rep.get("warnings", []))


def cloud_arrays(path: Path, max_points: int) -> tuple[np.ndarray, np.ndarray | None]:
    """Positions (N,3) float32 mm and colours (N,3) uint8 RGB or None of a points file, at most
    ``max_points`` (evenly thinned)."""
    import trimesh

    pc = trimesh.load(path, process=False)
    pos = np.asarray(getattr(pc, "vertices", np.empty((0, 3))), np.float32)
    col = getattr(pc, "colors", None)
    col = None if col is None or len(col) != len(pos) else np.asarray(col)[:, :3].astype(np.uint8)
    if len(pos) > max_points:
        pick = np.linspace(0, len(pos) - 1, max_points).astype(np.intp)
        pos, col = pos[pick], None if col is None else col[pick]
    return pos, col


def mesh_arrays(mesh_path: Path, points_path: Path | None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Vertices (V,3) float32 mm, faces (F,3) uint32 and vertex colours (V,3) uint8 (each vertex the colour
    of the nearest scanned point; None without coloured points) of a mesh file."""
    import trimesh
    from scipy.spatial import cKDTree

    m = trimesh.load(mesh_path, process=False, force="mesh")
    v = np.asarray(m.vertices, np.float32)
    f = np.asarray(m.faces, np.uint32)
    col = None
    if points_path is not None and points_path.is_file():
        pos, pc = cloud_arrays(points_path, 400_000)
        if pc is not None and len(pos):
            _, idx = cKDTree(pos).query(v, k=1, workers=1)
            col = pc[idx]
    return v, f, col
