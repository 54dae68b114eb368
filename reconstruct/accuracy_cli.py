"""``reconstruct accuracy``: a scan against its reference object (thin: parse, call the library, print).

    reconstruct accuracy POINTS_OR_MESH --reference datasets/objects/cone-thesis-large.toml
                         [--truth CAPTURE/truth | --truth-mesh object.ply --truth-object object.json]
                         [-o OUT_DIR] [--loss soft_l1|huber|cauchy|linear] [--no-html]

Several ``--reference`` files (``cone-*.toml``) pick the one that fits best. Writes ``accuracy.json``
and ``accuracy.html`` into OUT_DIR (default: the input's folder) and prints the tables. Called by
``reconstruct.cli`` with the arguments after ``accuracy``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from calib.errors import run_user_command

PROG = "reconstruct accuracy"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG, description="Measure a scan (points or mesh, turntable frame, mm) against a reference "
        "object: fitted vs nominal dimensions, deviation, coverage, error against the truth, calibration honesty.")
    p.add_argument("input", type=Path, help="points (PLY with optional sigma, PCD, PTS, XYZ) or a mesh (STL, OBJ, PLY)")
    p.add_argument("--reference", "-r", type=Path, nargs="+", required=True,
                   help="reference object(s), datasets/objects/*.toml; several: the best-fitting one is used")
    p.add_argument("--truth", type=Path, help="a simulated capture's truth folder (CAPTURE/truth, or CAPTURE)")
    p.add_argument("--truth-mesh", type=Path, help="the true mesh (truth/object.ply), turntable frame")
    p.add_argument("--truth-object", type=Path, help="the true object and pose (truth/object.json)")
    p.add_argument("-o", "--output-dir", type=Path, help="where accuracy.json and accuracy.html go (default: the input's folder)")
    p.add_argument("--loss", choices=("soft_l1", "huber", "cauchy", "linear"), default="soft_l1",
                   help="robust loss of the fit (linear: plain least squares); default soft_l1")
    p.add_argument("--no-html", action="store_true", help="write only accuracy.json")
    p.add_argument("--json", action="store_true", help="print the JSON instead of the tables")
    return p


def run(args: argparse.Namespace) -> int:
    import json

    from reconstruct.accuracy import accuracy_report, choose_reference, load_reference, load_scan, load_truth
    from reconstruct.accuracy_report import format_report, write_report

    refs = [load_reference(r) for r in args.reference]
    scan = load_scan(args.input)
    truth = None
    if args.truth or args.truth_mesh or args.truth_object:
        truth = load_truth(args.truth, mesh_path=args.truth_mesh, object_path=args.truth_object)
    chosen = refs[0]
    if len(refs) > 1:
        chosen, scores = choose_reference(scan.points, refs, loss=args.loss)
        print("references: " + ", ".join(f"{r.path.name if r.path else r.name} {s:.3f} mm" for r, s in scores)
              + f" -> {chosen.path.name if chosen.path else chosen.name}", file=sys.stderr)
    report = accuracy_report(scan, chosen, truth=truth, loss=args.loss)
    out = args.output_dir or args.input.resolve().parent
    paths = write_report(report, out, html_report=not args.no_html)
    if args.json:
        print(json.dumps(report.to_dict(), indent=2))
    else:
        print(format_report(report))
        print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run ``reconstruct accuracy`` with ``argv`` (the arguments after ``accuracy``); returns the exit
    status: 0 done, 2 a user error (printed as one line), 130 interrupted."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # argparse has printed the usage line; a dispatcher gets the status back
        return int(e.code) if isinstance(e.code, int) else 2
    return run_user_command(PROG, lambda: run(args))


if __name__ == "__main__":
    sys.exit(main())
