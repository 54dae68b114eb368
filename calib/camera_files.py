"""``calibrate camera`` as a library call: inputs on disk → camera model, report and plots."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from calib.boards import BoardSpec, board_from_dict
from calib.camera_calibration import CameraCalibration, calibrate_mrcal, calibrate_opencv
from calib.camera_report import CameraReport, build_report, write_opencv_yaml, write_plots
from calib.detect import DetectorOptions, detect_images
from calib.errors import FabScanError
from calib.camera_model import check_cameramodel
from calib.fileformat import Publication, check_output_path, locked_folders

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"}


@dataclass
class CameraCalibrationRun:
    """What :func:`calibrate_camera_files` produced."""

    calibration: CameraCalibration
    report: CameraReport
    written: list[Path]


def resolve_inputs(inputs: Sequence[Path | str], board: BoardSpec | None) -> tuple[list[Path], BoardSpec]:
    """Image paths from files, folders of images, or capture directories (their ``board`` frames).

    The board comes from ``board`` or, if None, from the capture's ``board`` entry.
    """
    paths: list[Path] = []
    capture_board = None
    for item in inputs:
        p = Path(item)
        if p.is_dir() and (p / "capture.json").is_file():
            from calib.capture import read_capture

            cap = read_capture(p)
            frames = cap.frames_with_role("board")
            if not frames:
                raise FabScanError(f"{p}: capture has no board frames")
            paths += [cap.path / f.file for f in frames]
            if cap.board is not None:
                capture_board = board_from_dict(cap.board)
        elif p.is_dir():
            found = sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
            if not found:
                raise FabScanError(f"{p}: folder holds no images")
            paths += found
        elif p.exists():
            paths.append(p)
        else:
            raise FabScanError(f"{p}: no such file or folder")
    if board is None:
        if capture_board is None:
            raise FabScanError("no --board given and no capture to take it from (e.g. --board chessboard:9x6:30mm)")
        board = capture_board
    return paths, board


def calibrate_camera_files(
    inputs: Sequence[Path | str],
    board: BoardSpec | None,
    output: Path,
    solver: str = "mrcal",
    lensmodel: str = "LENSMODEL_OPENCV5",
    detector: DetectorOptions | None = None,
    reject_sigma: float = 4.0,
    outlier_rejection: bool = True,
    opencv_yaml: Path | None = None,
    report_dir: Path | None = None,
    plots: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> CameraCalibrationRun:
    """Detect the board in every input image, solve, and write the model and its report.

    Writes ``output`` (mrcal ``.cameramodel`` with optimization inputs), next to it
    ``<stem>.detections.json`` (the detection cache), and in ``report_dir`` (default: the
    output's folder) ``camera-report.json`` and the PNG plots; ``opencv_yaml`` if given.
    """
    output = check_output_path(output)
    if output.suffix != ".cameramodel":
        raise FabScanError(f"-o {output}: a camera model's name must end in .cameramodel")
    paths, board = resolve_inputs(inputs, board)
    if solver not in ("mrcal", "opencv"):
        raise FabScanError(f"--solver must be mrcal or opencv, not {solver}")
    rdir = Path(report_dir) if report_dir is not None else output.parent
    yaml_dir = None if opencv_yaml is None else check_output_path(opencv_yaml).parent
    cache = output.with_name(output.stem + ".detections.json")
    with locked_folders(output.parent, rdir, yaml_dir, what="calibrate camera"):
        dets = detect_images(paths, board, detector, cache_file=cache, progress=progress)
        if solver == "mrcal":
            cal = calibrate_mrcal(dets, board, lensmodel, outlier_rejection=outlier_rejection)
        else:
            cal = calibrate_opencv(dets, board, lensmodel, reject_sigma=reject_sigma if outlier_rejection else 0.0)
        missing = [d.path for d in dets if not d.found]
        report = build_report(cal)
        if missing:
            report.warnings.insert(0, f"no board found in {len(missing)} of {len(dets)} images: " + ", ".join(Path(m).name for m in missing[:8]) + (" ..." if len(missing) > 8 else ""))
            report.summary["images_without_board"] = missing
        report.summary["board"] = board.to_dict()
        report.summary["detector"] = (detector or DetectorOptions()).__dict__
        check_cameramodel(cal.model, output)
        # the model, its report and plots as one: a run killed at any moment leaves the old set or the new
        with Publication(output.parent) as pub:
            cal.model.write(str(pub.temp(output)), note=f"fabscan calibrate camera: {solver}, {cal.lensmodel}, "
                            f"RMS {cal.rms_per_point:.4f} px per point, {len(cal.image_paths)} images")
            written = [output, cache]
            rpath = rdir / "camera-report.json"
            pub.json(rpath, report.to_dict())
            written.append(rpath)
            if plots:
                written += write_plots(cal, report, rdir, target=pub.temp)
            if opencv_yaml is not None:
                write_opencv_yaml(cal.model, Path(opencv_yaml))
                written.append(Path(opencv_yaml))
    return CameraCalibrationRun(cal, report, written)


def format_report(run: CameraCalibrationRun) -> str:
    """The printed report: a plain-text table a user reads after the solve."""
    s = run.report.summary
    lines = [
        f"camera calibration: {s['solver']} solver, {s['lensmodel']}, {s['image_size'][0]}x{s['image_size'][1]} px, "
        f"{s['images_used']} images, {s['points']} points ({s['points_rejected']} rejected)",
        f"RMS reprojection error: {s['rms_px_per_point']:.4f} px per point (|e|), "
        f"{s['rms_px_per_axis']:.4f} px per axis",
        "",
        f"{'parameter':<10}{'value':>16}{'1-sigma':>14}",
    ]
    for n, v in s["intrinsics"].items():
        sg = s["intrinsics_sigma"].get(n, float("nan"))
        lines.append(f"{n:<10}{v:>16.6g}{sg:>14.3g}")
    pu = s["projection_uncertainty_px"]
    if "error" not in pu["worst_direction_1sigma"]:
        lines.append("")
        lines.append(f"projection uncertainty at {pu['distance_mm']:.0f} mm (worst direction, 1-sigma):")
        lines.append("  " + ", ".join(f"{k} {v:.3f} px" for k, v in pu["worst_direction_1sigma"].items()))
    lines.append("")
    lines.append(f"{'image':<40}{'points':>8}{'rejected':>10}{'RMS px':>10}")
    for r in run.report.per_image:
        lines.append(f"{Path(r['image']).name:<40}{r['points']:>8}{r['rejected']:>10}{r['rms_px']:>10.3f}")
    for r in run.report.rejected:
        lines.append(f"rejected: {Path(r['image']).name} point {r['point']} at "
                     f"({r['observed_px'][0]:.1f}, {r['observed_px'][1]:.1f}), error {r['error_px']:.2f} px")
    lines.append(f"coverage: {s['coverage_fraction']:.0%} of the image cells hold points")
    for w in run.report.warnings:
        lines.append(f"warning: {w}")
    lines.append("wrote: " + ", ".join(str(p) for p in run.written))
    return "\n".join(lines)


