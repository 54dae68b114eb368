"""``reconstruct``: a scan capture and a rig → points, mesh and a report (thin: parse, call, print).

``reconstruct CAPTURE --rig rig.json -o OUT/`` runs :func:`reconstruct.scan.reconstruct_capture`;
``reconstruct accuracy ...`` hands over to :mod:`reconstruct.accuracy_cli`, ``reconstruct merge ...`` to
:mod:`reconstruct.merge_cli`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from calib.cli_args import ArgumentParser, integer, number
from calib.errors import load_modules, run_user_command

PROG = "reconstruct"


def _parser() -> argparse.ArgumentParser:
    from reconstruct.formats import MESH_FORMATS, MESHERS, POINT_FORMATS

    p = ArgumentParser(
        prog=PROG,
        description="Reconstruct a turntable laser scan: points (turntable frame, mm), a watertight mesh and "
                    "reconstruct-report.json. `reconstruct accuracy ...` compares a result with a reference.",
    )
    p.add_argument("capture", type=Path, help="scan capture directory (fabscan.capture/1, kind scan)")
    p.add_argument("--rig", type=Path, required=True, help="rig file (fabscan.rig/1)")
    p.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    p.add_argument("--format", choices=tuple(POINT_FORMATS), default="ply",
                   help="point cloud format (default: binary PLY with normals, colours and sigma)")
    p.add_argument("--mesh", action=argparse.BooleanOptionalAction, default=True, help="mesh the points (default on)")
    p.add_argument("--mesh-format", choices=tuple(MESH_FORMATS), default="stl", help="mesh format (default binary STL)")
    p.add_argument("--mesher", choices=MESHERS, default="range",
                   help="range: the scan's own range grid, measured vertices kept, holes closed inside their rims "
                        "(default); poisson: screened Poisson clipped to the scanned height (docs/meshing.md)")
    p.add_argument("--mesh-depth", type=integer(4, 14), default=None,
                   help="Poisson octree depth (--mesher poisson; default: from the point spacing)")
    p.add_argument("--positive-octant", action="store_true", help="move the mesh to x, y, z >= 1 mm (STL rule)")
    p.add_argument("--lower-limit", type=number(-1000.0, 1000.0), default=None, metavar="MM",
                   help="the table's stripe below this height goes (default 1 mm with --table-cut profile, where "
                        "an object's side is kept below it; 0.5 mm with --table-cut height)")
    p.add_argument("--roi-radius", type=number(positive=True), default=None, metavar="MM",
                   help="region-of-interest cylinder radius about the axis (default 100 mm)")
    p.add_argument("--roi-height", type=number(positive=True), default=None, metavar="MM", help="ROI height (default unlimited)")
    p.add_argument("--table-cut", choices=("profile", "height"), default="profile",
                   help="how the table's stripe goes: 'profile' (default) drops the points below --lower-limit "
                        "where the stripe runs flat and keeps an object's side down to the plate; 'height' drops "
                        "everything below it")
    p.add_argument("--table-from", choices=("auto", "scan", "rig"), default="auto",
                   help="where the table surface comes from: the rig's, unless it is a guess (auto, default), or "
                        "the scan's own stripe on the table (scan), or the rig's always (rig)")
    p.add_argument("--no-outliers", action="store_true", help="skip outlier removal")
    p.add_argument("--outlier-std", type=number(positive=True), default=None,
                   help="PCL's statistical outlier removal at this many std devs instead of the default rule "
                        "(points that no neighbouring turntable position confirms)")
    p.add_argument("--no-colour", action="store_true", help="do not colour points from texture frames")
    p.add_argument("--no-sigma", action="store_true", help="no per-point standard deviation")
    p.add_argument("--no-surface-scatter", action="store_true",
                   help="leave out of the sigma the extra scatter the points show about their neighbouring "
                        "stripes' surface (docs/reconstruct.md)")
    p.add_argument("--workers", type=integer(1, 256), default=None, metavar="N", help="parallel workers (default: CPU count)")
    p.add_argument("--parallel", choices=("thread", "process"), default="thread", help="worker kind (default thread)")
    p.add_argument("--laser-colour", choices=("red", "green", "blue", "white"), default=None,
                   help="the lasers' colour, the signal colour frames are extracted on (default: what the "
                        "capture says, else the rig, else red)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace result files (points.ply, mesh.stl, ...) in -o that no earlier reconstruct run wrote")
    p.add_argument("--refine-angles", action="store_true",
                   help="estimate per-step turntable angle corrections (a stepper that lost steps) from the overlap "
                        "of two lasers' clouds and apply them before the points are written (docs/refine-angles.md)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _accuracy(argv: list[str]) -> int:
    try:
        from reconstruct import accuracy_cli
    except ModuleNotFoundError as e:
        if e.name != "reconstruct.accuracy_cli":
            raise
        print(f"{PROG} accuracy: error: the accuracy report is not available (reconstruct/accuracy_cli.py is missing)",
              file=sys.stderr)
        return 2
    return int(accuracy_cli.main(argv) or 0)


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt:  # while the modules load, before the command's edge is set up
        print(f"{PROG}: interrupted (nothing written)", file=sys.stderr)
        return 130


def _main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "accuracy":
        return _accuracy(argv[1:])
    if argv and argv[0] == "merge":  # several poses of one object: reconstruct/merge_cli.py
        from reconstruct import merge_cli

        return int(merge_cli.main(argv[1:]) or 0)
    args = _parser().parse_args(argv)

    def body() -> int:
        _check_paths(args)  # before the modules load (a second or two): a wrong path is said at once
        load_modules("reconstruct.scan", "reconstruct.stripe_fit", "reconstruct.export",
                     *(("reconstruct.mesh", "trimesh") if args.mesh else ()))
        return _reconstruct(args)

    return run_user_command(PROG, body, interrupted="interrupted (nothing written)")


def _check_paths(args: argparse.Namespace) -> None:
    """The capture folder, its capture.json and the rig file exist (the loaders check the rest)."""
    from calib.errors import FormatError

    cap = Path(args.capture)
    if not cap.is_dir():
        raise FormatError(f"{cap}: no such capture directory")
    if not (cap / "capture.json").is_file():
        raise FormatError(f"{cap / 'capture.json'}: no such file")
    if not Path(args.rig).is_file():
        raise FormatError(f"{args.rig}: no such rig file")


def _reconstruct(args: argparse.Namespace) -> int:
    from reconstruct.scan import ReconstructOptions, reconstruct_capture

    options = ReconstructOptions(
        point_format=args.format, mesh=args.mesh, mesh_format=args.mesh_format, mesh_depth=args.mesh_depth,
        mesher=args.mesher,
        positive_octant=args.positive_octant, lower_limit_mm=args.lower_limit, roi_radius_mm=args.roi_radius,
        roi_height_mm=args.roi_height, table_cut=args.table_cut, table_from=args.table_from,
        outlier_std_ratio=None if args.no_outliers else (args.outlier_std or 2.0),
        outlier_rule="statistical" if args.outlier_std is not None else "support",
        colour=not args.no_colour, sigma=not args.no_sigma, surface_scatter=not args.no_surface_scatter,
        workers=args.workers, parallel=args.parallel, laser_colour=args.laser_colour,
        progress=False if args.quiet else None, overwrite=args.overwrite, refine_angles=args.refine_angles,
    )

    result = reconstruct_capture(args.capture, args.rig, args.output, options)
    print(summary(result))
    if not result.mesh_ok:
        print(f"{PROG}: error: the mesh failed its check and was not written: "
              + "; ".join(result.mesh.check.problems()), file=sys.stderr)
        return 1
    return 0


def summary(result) -> str:
    """A few lines on what was written (for the terminal)."""
    r = result.report
    c = r["counts"]
    s = r["seconds"]
    lines = [
        f"points: {result.points_path} — {r['points']['count']:,} points from {c['laser_frames']} laser frames "
        f"({c['triangulated']:,} triangulated, {c['below_lower_limit']:,} below the lower limit, "
        f"{c['outside_roi']:,} outside the ROI, {c['outliers']:,} outliers, "
        f"{c.get('dimmed_mesh_only', 0):,} in a laser shadow's penumbra (meshed only), "
        f"{c.get('dimmed_off_surface', 0):,} dimmed rows off the surface, "
        f"{c.get('stripe_ends_meshed', 0):,} stripe ends (meshed only); "
        f"colours {'yes' if r['points']['colours'] else 'no'}, sigma {'yes' if r['points']['sigma'] else 'no'})",
    ]
    if r.get("refine_angles"):
        lines.append(r["refine_angles"]["summary"])
    for note in r.get("extraction", {}).get("notes", []):
        lines.append(f"note: {note}")
    tb = r.get("table") or {}
    if tb.get("scan"):
        sc = tb["scan"]
        lines.append(f"table: the scan's stripe on it at {sc['height_mm']:+.3f} ± {sc['sigma_mm']:.3f} mm from the "
                     f"rig's table surface, tilt {sc['tilt_deg']:.2f}°; "
                     + (f"used (moved {tb['shift_mm']:+.3f} mm)" if tb["used"] == "scan" else "the rig's kept"))
    for w in tb.get("warnings", []):
        lines.append(f"warning: {w}")
    if r["sigma"]:
        sc = r["sigma"].get("surface_scatter")
        extra = f"; surface scatter {sc['sigma_mm']:.3f} mm included" if sc and sc["sigma_mm"] > 0 else ""
        lines.append(f"sigma: median {r['sigma']['median']:.3f} mm, 95% {r['sigma']['p95']:.3f} mm "
                     f"(along the normal){extra}")
    m = r["mesh"]
    if m.get("requested"):
        where = f"{result.mesh_path}" if result.mesh_path else "not written"
        lines.append(f"mesh: {where} — {m['summary']}")
        if m.get("fallback"):
            lines.append(f"mesh: {m['fallback']}")
        if m.get("measured_area_mm2") is not None:
            lines.append(f"mesh: {m['measured_area_mm2']:.0f} mm² measured, {m['filled_area_mm2']:.0f} mm² filled "
                         f"({100 * m['filled_share']:.1f} %, {m['holes']['count']} holes closed)")
            b = m.get("bottom")
            if b is not None:
                lo, hi = b["rim_z_range_mm"]
                lines.append(f"mesh: bottom closed at the measured rim, {lo:+.2f} to {hi:+.2f} mm from the table"
                             + (" (on the table plane)" if m.get("bottom_closed_on_table") else ""))
        elif m.get("bottom_closed_on_table"):
            lines.append("mesh: bottom closed on the table plane (z = 0)")
    lines.append(f"report: {result.report_path} — {s['total']:.1f} s (triangulate {s['triangulate_wall']:.1f} s"
                 + (f", mesh {s['mesh']:.1f} s" if "mesh" in s else "") + ")")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
