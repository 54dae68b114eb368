"""``calibrate``: the calibration stage's command (thin: parse, call the library, print)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from calib.cli_args import ArgumentParser, integer, number
from calib.errors import load_modules, run_user_command
from calib.validate import MAX_STEPS_PER_REVOLUTION


def _add_camera(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "camera",
        help="camera intrinsics from board images (mrcal or OpenCV)",
        description="Solve camera intrinsics from images of a calibration board and write an mrcal .cameramodel.",
    )
    p.add_argument("inputs", nargs="+", type=Path, help="images, folders of images, or camera-calibration capture directories")
    p.add_argument("--board", help="board, e.g. chessboard:9x6:30mm, circles:4x11:20mm, acircles:4x11:20mm, "
                   "charuco:7x5:30mm:22mm:DICT_4X4_50 (default: from the capture)")
    p.add_argument("-o", "--output", type=Path, required=True, help="camera model to write (.cameramodel)")
    p.add_argument("--solver", choices=("mrcal", "opencv"), default="mrcal")
    p.add_argument("--lensmodel", default="opencv5", help="opencv4, opencv5 (default), opencv8 or splined")
    p.add_argument("--detector", choices=("auto", "sb", "classic"), default="auto",
                   help="chessboard detector: SB with classic fallback (auto), SB only, classic only")
    p.add_argument("--no-refine", action="store_true", help="do not refine SB corners with cornerSubPix")
    p.add_argument("--subpix-window", type=integer(1, 100), default=None,
                   help="cornerSubPix half window (px; default image width / 120: 5 at 640 px, 11 at 1280 px)")
    p.add_argument("--subpix-iters", type=integer(1, 10000), default=30)
    p.add_argument("--subpix-eps", type=number(positive=True), default=0.01)
    p.add_argument("--reject-sigma", type=number(minimum=0.0), default=4.0,
                   help="opencv solver: drop points beyond K times the per-axis RMS and re-solve (0: off)")
    p.add_argument("--no-outlier-rejection", action="store_true")
    p.add_argument("--opencv-yaml", type=Path, help="also write OpenCV/ROS YAML intrinsics")
    p.add_argument("--report-dir", type=Path, help="where camera-report.json and the plots go (default: next to -o)")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_camera)


def _run_camera(args: argparse.Namespace) -> int:
    from calib.boards import parse_board
    from calib.camera_calibration import lensmodel_name
    from calib.camera_files import calibrate_camera_files, format_report
    from calib.detect import DetectorOptions

    board = parse_board(args.board) if args.board else None
    det = DetectorOptions(args.detector, not args.no_refine, args.subpix_window, args.subpix_iters, args.subpix_eps)
    with _progress(args.quiet, "detecting boards") as progress:
        run = calibrate_camera_files(
            args.inputs, board, args.output, solver=args.solver, lensmodel=lensmodel_name(args.lensmodel),
            detector=det, reject_sigma=args.reject_sigma, outlier_rejection=not args.no_outlier_rejection,
            opencv_yaml=args.opencv_yaml, report_dir=args.report_dir, plots=not args.no_plots, progress=progress,
        )
    print(format_report(run))
    return 0


class _progress:
    """A rich progress bar on stderr, as a ``progress(done, total)`` callback."""

    def __init__(self, quiet: bool, what: str) -> None:
        self.quiet, self.what, self.bar, self.task = quiet or not sys.stderr.isatty(), what, None, None

    def __enter__(self):
        if self.quiet:
            return None
        from rich.progress import Progress

        self.bar = Progress(transient=True)
        self.bar.__enter__()
        self.task = self.bar.add_task(self.what, total=None)
        return self

    def __call__(self, done: int, total: int) -> None:
        self.bar.update(self.task, completed=done, total=total)

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.__exit__(*exc)


def _check_inputs(camera: Path, rig: Path) -> None:
    """Read the camera model and the rig a calibration updates before any work: a broken one is refused
    at once, not after the solve."""
    from calib.camera_model import read_cameramodel
    from calib.fileformat import check_output_path
    from calib.rig import read_rig

    read_cameramodel(camera)
    check_output_path(rig)
    if rig.exists():
        read_rig(rig)


def _add_laser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "laser",
        help="laser plane(s) and the laser's stepper axis from a laser-calibration capture",
        description="Solve every laser's plane (and a stepper laser's axis) by least squares and write rig.json.",
    )
    p.add_argument("capture", type=Path, help="a laser-calibration capture directory")
    p.add_argument("--camera", type=Path, required=True, help="camera model (.cameramodel) from `calibrate camera`")
    p.add_argument("-o", "--output", type=Path, required=True, help="rig file to write or update (rig.json)")
    p.add_argument("--fit-step-scale", action="store_true",
                   help="also fit the laser motor's step angle (detects a wrong microstepping setting)")
    p.add_argument("--laser-colour", choices=("red", "green", "blue", "white"),
                   help="the lasers' colour (default: the capture's lasers[].colour, else red); stored in the rig")
    p.add_argument("--board-margin-mm", type=number(minimum=0.0, maximum=1000.0),
                   help="white margin of the printed board beyond its outer squares, where the stripe is also "
                        "measured (default: the capture's board.margin_mm, else 0)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_run_laser)


def _run_laser(args: argparse.Namespace) -> int:
    from calib.fileformat import FolderLock
    from calib.rig_files import calibrate_laser_capture

    _check_inputs(args.camera, args.output)
    with FolderLock(args.output.parent, "calibrate laser"), _progress(args.quiet, "finding the stripes") as progress:
        run = calibrate_laser_capture(args.capture, args.camera, args.output, fit_step_scale=args.fit_step_scale,
                                      progress=progress, laser_colour=args.laser_colour,
                                      board_margin_mm=args.board_margin_mm)
    for lid, c in sorted(run.calibrations.items()):
        _print_laser(lid, c.laser, c.normal_sigma_deg, c.distance_sigma_mm,
                     c.axis_sigma_deg if c.laser.axis is not None else None, f", step scale {c.step_scale:.4f}")
        lr = run.report["lasers"][str(lid)]
        bg = ", ".join(f"{n} against a {k}" if k == "laser-off frame" else f"{n} {k}"
                       for k, n in lr["backgrounds"].items())
        print(f"  {c.laser.colour} laser; {lr['views_used']} board poses used, {lr['views_rejected']} left out; "
              f"stripes: {bg}; sigma {c.covariance_kind}")
        print(f"  residuals: stripe {c.laser_rms_px:.3f} px across the line, corners {c.corner_rms_px:.3f} px, "
              f"points {c.plane_rms_mm:.4f} mm from the plane; {c.rejected_points.get('stripe_pixels', 0)} stripe "
              f"pixels rejected")
        for w in c.warnings:
            print(f"  warning: {w}")
    print("wrote: " + ", ".join(str(p) for p in run.written))
    return 0


def _print_laser(lid: int, laser, normal_sigma_deg: float, distance_sigma_mm: float,
                 axis_sigma_deg: float | None, axis_extra: str = "") -> None:
    """One laser's plane (camera frame, mm) with its 1-sigma, and its stepper axis if it has a sigma."""
    n, d = laser.plane[:3], laser.plane[3]
    print(f"laser {lid}: plane n = ({n[0]:.5f}, {n[1]:.5f}, {n[2]:.5f}) ± {normal_sigma_deg:.4f}°, "
          f"d = {d:.3f} ± {distance_sigma_mm:.3f} mm")
    if laser.axis is not None and axis_sigma_deg is not None:
        a, pt = laser.axis.direction, laser.axis.point
        print(f"  axis through ({pt[0]:.2f}, {pt[1]:.2f}, {pt[2]:.2f}) mm, direction ({a[0]:.5f}, {a[1]:.5f}, "
              f"{a[2]:.5f}) ± {axis_sigma_deg:.4f}°{axis_extra}")


def _add_turntable(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "turntable",
        help="the turntable's axis from a turntable-calibration capture",
        description="Solve the turntable axis, the board's pose on it and the rotation sign from all corners "
                    "of all frames, and write them into rig.json.",
    )
    p.add_argument("capture", type=Path, help="a turntable-calibration capture directory")
    p.add_argument("--camera", type=Path, required=True, help="camera model (.cameramodel)")
    p.add_argument("--rig", type=Path, required=True, help="rig file to update (created if absent)")
    p.add_argument("--board-base-mm", type=number(-1000.0, 1000.0),
                   help="height of the board's lowest row of corners above the table (default: from the capture); "
                        "for markers, their height above the table surface (default 0: printed on it)")
    p.add_argument("--marker-layout", type=Path,
                   help="markers' layout file (fabscan.marker-layout/1, e.g. a turntable-markers.json written "
                        "before); default: the capture's, or fitted")
    p.add_argument("--no-step-scale", action="store_true", help="do not fit the step angle (no microstepping check)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_run_turntable)


def _run_turntable(args: argparse.Namespace) -> int:
    from calib.fileformat import FolderLock
    from calib.rig_files import calibrate_turntable_capture

    _check_inputs(args.camera, args.rig)
    with FolderLock(args.rig.parent, "calibrate turntable"):  # the rig is read, updated and written
        run = calibrate_turntable_capture(args.capture, args.camera, args.rig, base_mm=args.board_base_mm,
                                          fit_step_scale=not args.no_step_scale, marker_layout=args.marker_layout)
    c = run.calibration
    a, pt = c.turntable.axis, c.turntable.point
    print(f"turntable: axis ({a[0]:.5f}, {a[1]:.5f}, {a[2]:.5f}) ± {c.axis_sigma_deg:.4f}°, through "
          f"({pt[0]:.2f}, {pt[1]:.2f}, {pt[2]:.2f}) ± {c.point_sigma_mm:.3f} mm, direction {c.turntable.direction:+d}")
    print(f"  step scale {c.step_scale:.5f} ± {c.step_scale_sigma:.5f}; reprojection RMS {c.rms_px:.3f} px over "
          f"{len(c.frame_rms_px)} poses spanning {c.angle_span_deg:.0f}°, {c.rejected} outlier corners rejected")
    print(f"  noise {c.pixel_sigma:.3f} px per axis, {c.fit_ratio:.2f} times that of free per-view poses")
    sigma = "" if c.table_sigma_mm is None else f" ± {c.table_sigma_mm:.3f} mm"
    if c.table_source == "markers":
        print(f"  table surface: the markers' plane at the axis{sigma} (tilt {c.table_tilt_deg:.3f}° from "
              f"the axis' normal, corners {c.table_plane_rms_mm:.3f} mm RMS from it), {len(c.marker_corners)} markers")
    else:
        print(f"  table surface: {c.table_source}{sigma}")
    for w in c.warnings:
        print(f"  warning: {w}")
    print("wrote: " + ", ".join(str(p) for p in run.written))
    return 0


def _add_rig(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "rig",
        help="joint refinement of camera, lasers and turntable over all three calibration captures",
        description="Refine the camera intrinsics (optionally fixed), every board pose, the laser planes and their "
                    "axes and the turntable in one least-squares problem over the camera-, laser- and "
                    "turntable-calibration captures, with outlier rejection; write rig.json with the joint "
                    "covariances (and the refined camera model next to it).",
    )
    p.add_argument("--camera-capture", type=Path, help="the camera-calibration capture (needed unless --fix-intrinsics)")
    p.add_argument("--laser-capture", type=Path, required=True, help="the laser-calibration capture")
    p.add_argument("--turntable-capture", type=Path, required=True, help="the turntable-calibration capture")
    p.add_argument("--camera", type=Path, required=True, help="camera model (.cameramodel) from `calibrate camera`")
    p.add_argument("--rig", type=Path, required=True, help="rig file from `calibrate laser` and `calibrate turntable` (the seed)")
    p.add_argument("-o", "--output", type=Path, help="rig file to write (default: overwrite --rig)")
    p.add_argument("--camera-output", type=Path,
                   help="refined camera model to write (default: camera-refined.cameramodel next to the rig)")
    p.add_argument("--fix-intrinsics", action="store_true", help="hold the camera intrinsics fixed")
    p.add_argument("--reject-sigma", type=number(positive=True), default=4.0,
                   help="reject observations beyond K sigmas of their group's noise and re-solve (default 4)")
    p.add_argument("--detection-cache", type=Path,
                   help="board detection cache to read and extend (default: <output stem>.detections.json; "
                        "the camera model's own cache saves detecting its frames again)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_run_rig)


def _run_rig(args: argparse.Namespace) -> int:
    from calib.fileformat import locked_folders
    from calib.rig_joint import refine_rig

    with locked_folders((args.output or args.rig).parent, args.camera_output and args.camera_output.parent,
                        what="calibrate rig"):
        res = refine_rig(args.camera_capture, args.laser_capture, args.turntable_capture, args.camera, args.rig,
                         output=args.output, fix_intrinsics=args.fix_intrinsics, reject_k=args.reject_sigma,
                         camera_output=args.camera_output, detection_cache=args.detection_cache)
    rig, unc = res.rig, res.rig.uncertainty
    tt, tu = rig.turntable, unc["turntable"]
    a, pt = tt.axis, tt.point
    print(f"turntable: axis ({a[0]:.5f}, {a[1]:.5f}, {a[2]:.5f}) ± {tu['axis_sigma_deg']:.4f}°, through "
          f"({pt[0]:.2f}, {pt[1]:.2f}, {pt[2]:.2f}) ± {tu['point_sigma_mm']:.3f} mm, direction {tt.direction:+d}")
    for las in rig.lasers:
        lu = unc["lasers"].get(str(las.id), {})
        _print_laser(las.id, las, lu.get("normal_sigma_deg", float("nan")), lu.get("distance_sigma_mm", float("nan")),
                     lu.get("axis_sigma_deg") if las.axis is not None else None)
    if res.fixed_intrinsics:
        print("camera: intrinsics held fixed")
    else:
        import numpy as np

        sig = np.sqrt(np.clip(np.diag(res.intrinsics_cov), 0, None))
        intr = res.model.intrinsics()[1]
        print(f"camera: {res.model.intrinsics()[0]} refined: " + ", ".join(
            f"{n} {v:.3f} ± {s:.3f}" for n, v, s in zip(("fx", "fy", "cx", "cy"), intr[:4], sig[:4])))
    for g in res.sigma_px:
        print(f"  {g.replace('_', ' '):<12} noise {res.sigma_px[g]:.4f} px, {res.points[g]} points, "
              f"{res.rejected[g]} rejected")
    for w in res.warnings:
        print(f"  warning: {w}")
    print("wrote: " + ", ".join(str(p) for p in res.written))
    return 0


def _add_import(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "import",
        help="rig.json and a camera model from Horus/Ciclop's or FabScanPi's calibration",
        description="Convert another program's calibration (camera matrix and distortion, laser planes, platform "
                    "pose) into this toolkit's rig file and an mrcal camera model (docs/import.md).",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--horus", type=Path, metavar="FILE", help="Horus's calibration.json (or settings.json)")
    src.add_argument("--fabscanpi", type=Path, metavar="FILE", help="FabScanPi's *.config.json")
    p.add_argument("-o", "--output", type=Path, required=True, help="rig file to write (rig.json)")
    p.add_argument("--camera-output", type=Path, metavar="FILE",
                   help="camera model to write (default camera.cameramodel beside -o)")
    p.add_argument("--steps-per-revolution", type=integer(1, MAX_STEPS_PER_REVOLUTION), default=None, metavar="N",
                   help="turntable microsteps per revolution (Horus: 3200 by default; FabScanPi: its turntable.steps)")
    p.add_argument("--laser-colour", default=None, metavar="COLOUR",
                   help="red, green, blue or white (default: the file's, else red)")
    p.add_argument("--image-size", type=_image_size, default=None, metavar="WxH",
                   help="size of the frames the intrinsics are for (default: from the file, rotated as it says)")
    p.add_argument("--turntable-direction", type=int, choices=(1, -1), default=None,
                   help="override the rotation sign (default: the source program's convention)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing rig file and camera model")
    p.set_defaults(func=_run_import)


def _image_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
        return w, h
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 960x1280, got '{text}'") from None


def _run_import(args: argparse.Namespace) -> int:
    from calib.calibration_import import import_calibration, write_imported_calibration
    from calib.fileformat import locked_folders

    cal = import_calibration(args.horus, args.fabscanpi, image_size=args.image_size,
                             laser_colour=args.laser_colour, steps_per_revolution=args.steps_per_revolution,
                             direction=args.turntable_direction)
    lens, intr = cal.model.intrinsics()
    w, h = cal.model.imagersize()
    print(f"camera: {lens}, {w}x{h} px, fx {intr[0]:.3f}, fy {intr[1]:.3f}, cx {intr[2]:.3f}, cy {intr[3]:.3f}, "
          f"distortion {', '.join(f'{v:.6g}' for v in intr[4:])}")
    for las in cal.rig.lasers:
        n, d = las.plane[:3], las.plane[3]
        print(f"laser {las.id} ({las.colour}): plane n = ({n[0]:.5f}, {n[1]:.5f}, {n[2]:.5f}), d = {d:.3f} mm")
    tt = cal.rig.turntable
    if tt is not None:
        a, pt = tt.axis, tt.point
        print(f"turntable: axis ({a[0]:.5f}, {a[1]:.5f}, {a[2]:.5f}) through ({pt[0]:.2f}, {pt[1]:.2f}, "
              f"{pt[2]:.2f}) mm on the table, direction {tt.direction:+d}, {tt.steps_per_revolution} steps per revolution")
    for n in cal.notes:
        print(f"  note: {n}")
    with locked_folders(args.output.parent, args.camera_output and args.camera_output.parent,
                        what="calibrate import"):
        written = write_imported_calibration(cal, args.output, args.camera_output, overwrite=args.overwrite)
    print("wrote: " + ", ".join(str(p) for p in written))
    return 0


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt:  # while parsing or loading, before the command's edge is set up
        print("calibrate: interrupted", file=sys.stderr)
        return 130


def _main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="calibrate", description="Calibrate the parts of a turntable laser scanner.")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_camera(sub)
    _add_laser(sub)
    _add_turntable(sub)
    _add_rig(sub)
    _add_import(sub)
    args = parser.parse_args(argv)
    modules = {"camera": ("calib.camera_files", "matplotlib.pyplot"), "laser": ("calib.rig_files", "matplotlib.pyplot"),
               "turntable": ("calib.rig_files", "matplotlib.pyplot"), "rig": ("calib.rig_joint",),
               "import": ("calib.calibration_import",)}.get(args.command, ())

    def body() -> int:
        load_modules(*modules)  # Ctrl-C held back while they load (calib.errors.load_modules)
        return args.func(args)

    return run_user_command(f"calibrate {args.command}", body)


if __name__ == "__main__":
    sys.exit(main())
