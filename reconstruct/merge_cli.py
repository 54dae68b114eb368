"""``reconstruct merge``: scans of one object in several poses → one registered, merged mesh (thin)."""

from __future__ import annotations

import argparse
from pathlib import Path

from calib.cli_args import ArgumentParser, integer, number
from calib.errors import load_modules, run_user_command

PROG = "reconstruct merge"


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog=PROG,
        description="Register scans of one object in several poses (upright, on its side, upside down...) into "
                    "the first pose's turntable frame with no clicks, merge and mesh them. Each POSE is a "
                    "`reconstruct` output folder, or a scan capture with --rig.")
    p.add_argument("poses", type=Path, nargs="+", metavar="POSE", help="reconstruct output folders (or captures)")
    p.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    p.add_argument("--rig", type=Path, default=None, help="rig file: reconstruct the POSEs that are scan captures")
    p.add_argument("--mesh", action=argparse.BooleanOptionalAction, default=True, help="mesh the union (default on)")
    p.add_argument("--mesh-format", choices=("ply", "stl", "obj"), default="ply",
                   help="mesh format (default binary PLY with vertex colours)")
    p.add_argument("--mesh-depth", type=integer(4, 12), default=None,
                   help="Poisson octree depth (default: from the spacing)")
    p.add_argument("--hypotheses", type=integer(1, 100_000), default=128,
                   help="starting orientations of the global search (default 128)")
    p.add_argument("--min-overlap", type=number(0.0, 0.99), default=0.15, metavar="FRACTION",
                   help="least share of a pose's points on the others' surface (default 0.15)")
    p.add_argument("--seed", type=integer(0, 2**32 - 1), default=0, help="seed of the search's orientations")
    p.add_argument("--overwrite", action="store_true",
                   help="replace result files (points.ply, mesh.ply, ...) in -o that no earlier merge wrote")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)

    def body() -> int:
        load_modules("reconstruct.merge", "reconstruct.register", "reconstruct.mesh", "small_gicp", "trimesh")
        from reconstruct.merge import MergeOptions, merge_scans
        from reconstruct.register import RegistrationOptions

        options = MergeOptions(RegistrationOptions(hypotheses=args.hypotheses, min_overlap=args.min_overlap,
                                                   seed=args.seed),
                               mesh=args.mesh, mesh_format=args.mesh_format, mesh_depth=args.mesh_depth,
                               overwrite=args.overwrite)
        result = merge_scans(args.poses, args.output, options, rig=args.rig)
        print(summary(result))
        return 0

    return run_user_command(PROG, body, interrupted="interrupted (nothing written)")


def summary(result) -> str:
    """A few lines for the terminal: per pose its transform's size, overlap, fit and σ; the files."""
    r = result.report
    lines = []
    for e in r["poses"]:
        reg = e["registration"]
        if isinstance(reg, str):
            lines.append(f"{e['name']}: reference, {e['points']:,} points")
            continue
        lines.append(f"{e['name']}: {e['points']:,} points, turned {reg['rotation_deg']:.2f}°, overlap "
                     f"{100 * reg['overlap']:.0f} %, residual RMS {reg['rms_mm']:.3f} mm = {reg['fit_ratio']:.2f} σ, "
                     f"1-σ {reg['sigma_rotation_deg']:.4f}° / {reg['sigma_translation_mm']:.4f} mm "
                     f"(predicted error {reg['predicted_rms_mm']:.4f} mm RMS over its points)")
    for w in r["warnings"]:
        lines.append(f"warning: {w}")
    lines.append(f"points: {result.points_path} — {r['points']['count']:,} points")
    m = r["mesh"]
    if m.get("file"):
        lines.append(f"mesh: {result.mesh_path} — {m['summary']}{', coloured' if m.get('coloured') else ''}")
    lines.append(f"report: {result.report_path} — {r['seconds']['total']:.1f} s")
    return "\n".join(lines)
