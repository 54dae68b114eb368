"""``reconstruct accuracy``: a scan against its reference object (thin: parse, call the library, print).

    reconstruct accuracy POINTS_OR_MESH --reference datasets/objects/cone-thesis-large.toml
                         [--mesh MESH] [--truth CAPTURE/truth | --truth-mesh object.ply --truth-object object.json]
                         [-o OUT_DIR] [--loss soft_l1|huber|cauchy|linear] [--no-html]

Several ``--reference`` files (``cone-*.toml``) pick the one that fits best. Writes ``accuracy.json``
and ``accuracy.html`` into OUT_DIR (default: the input's folder) and prints the tables. With ``--mesh``
the mesh is measured too (``OUT_DIR/mesh/accuracy.json``), and points and mesh are printed side by side
with one verdict (``OUT_DIR/verdict.json``). Called by ``reconstruct.cli`` with the arguments after
``accuracy``.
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
    p.add_argument("--mesh", type=Path, help="also measure this mesh (STL, OBJ, PLY) and judge points and mesh "
                   "side by side (its reconstruct-report.json, if beside it, gives its measured and filled area)")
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

    from reconstruct.accuracy import (accuracy_report, accuracy_verdict, choose_reference, load_reference, load_scan,
                                      load_truth)
    from reconstruct.accuracy_report import format_report, format_verdict, write_report, write_verdict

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
    mesh_report = None
    if args.mesh is not None:
        mesh_report = accuracy_report(load_scan(args.mesh), chosen, truth=truth, loss=args.loss)
    out = args.output_dir or args.input.resolve().parent
    paths = list(write_report(report, out, html_report=not args.no_html).values())
    verdict = None
    if mesh_report is not None:
        paths += list(write_report(mesh_report, Path(out) / "mesh", html_report=not args.no_html).values())
        verdict = accuracy_verdict({report.scan.kind if report.scan.kind != "mesh" else "input": report,
                                    "mesh": mesh_report}, mesh_area=_mesh_area(args.mesh))
        paths.append(write_verdict(verdict, Path(out) / "verdict.json"))
    if args.json:
        doc = report.to_dict()
        if verdict is not None:
            doc = {"points": doc, "mesh": mesh_report.to_dict(), "verdict": verdict.to_dict()}
        print(json.dumps(doc, indent=2))
    else:
        print(format_report(report))
        if verdict is not None:
            print()
            print(format_verdict(verdict))
        print("wrote " + ", ".join(str(p) for p in paths))
    return 0


def _mesh_area(mesh: Path) -> dict[str, float] | None:
    """The mesh's measured and filled area from the reconstruct-report.json beside it, if it names it."""
    import json

    rep = mesh.resolve().parent / "reconstruct-report.json"
    try:
        m = json.loads(rep.read_text()).get("mesh") or {}
    except (OSError, ValueError):
        return None
    if m.get("file") != mesh.name or m.get("measured_area_mm2") is None:
        return None
    return {"measured_mm2": float(m["measured_area_mm2"]), "filled_mm2": float(m["filled_area_mm2"])}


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
