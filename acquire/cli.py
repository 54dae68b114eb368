"""``acquire``: take a scan or a calibration capture with the simulated (or, later, the real) scanner.

    acquire scan --device sim --scene datasets/scenes/cone.toml -o CAPTURE
    acquire camera-calibration --preset small -o CAPTURE
    acquire laser-calibration | turntable-calibration ... -o CAPTURE
    acquire scan -o CAPTURE --resume        # continue an interrupted capture
"""

from __future__ import annotations

import argparse
import sys

from calib.errors import FabScanError

KINDS = ("scan", "camera-calibration", "laser-calibration", "turntable-calibration")


def _int_list(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got '{text}'") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="acquire", description="Take FabScan captures (scan or calibration).")
    sub = p.add_subparsers(dest="kind", required=True, metavar="KIND")
    for kind in KINDS:
        s = sub.add_parser(kind, help=f"take a {kind} capture")
        s.add_argument("-o", "--output", required=True, help="capture directory to write")
        s.add_argument("--device", default="sim", choices=("sim", "serial"), help="scanner (default: sim)")
        s.add_argument("--scene", default=None, help="simulated scene file (default: datasets/scenes/cone.toml)")
        s.add_argument("--preset", default="full", choices=("full", "small"),
                       help="full: scene resolution and full sequences; small: half resolution, short sequences")
        s.add_argument("--seed", type=int, default=0, help="noise seed of the simulator (default 0)")
        s.add_argument("--resume", action="store_true", help="continue an interrupted capture in --output")
        s.add_argument("--overwrite", action="store_true", help="replace a capture already in --output")
        if kind == "scan":
            s.add_argument("--steps", type=int, default=None,
                           help="turntable positions per revolution (full: 400, small: 60)")
            s.add_argument("--laser-steps", type=_int_list, default=None,
                           help="positions of a movable laser while scanning, e.g. -100,0,100 (default 0)")
            s.add_argument("--no-texture", action="store_true", help="take no texture frames")
        elif kind == "camera-calibration":
            s.add_argument("--poses", type=int, default=None, help="board poses (full: 30, small: 24)")
        elif kind == "turntable-calibration":
            s.add_argument("--steps", type=int, default=None,
                           help="turntable positions over 180 degrees (full: 73, small: 37)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    options = {}
    if args.kind == "scan":
        options = {"scan_positions": args.steps, "laser_steps": args.laser_steps,
                   "texture": False if args.no_texture else None}
    elif args.kind == "camera-calibration":
        options = {"board_poses": args.poses}
    elif args.kind == "turntable-calibration":
        options = {"turntable_positions": args.steps}
    try:
        if args.device != "sim":
            raise FabScanError("the serial scanner is not supported by acquire yet; use --device sim")
        from acquire.sim import simulate_capture

        def progress(done: int, total: int) -> None:
            if sys.stderr.isatty():
                print(f"\r{args.kind}: frame {done}/{total}", end="", file=sys.stderr, flush=True)

        summary = simulate_capture(
            args.kind, args.output, scene=args.scene, preset=args.preset, seed=args.seed,
            resume=args.resume, overwrite=args.overwrite, progress=progress, **options,
        )
    except FabScanError as e:
        print(f"acquire: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\nacquire: interrupted; continue with: acquire {args.kind} -o {args.output} --resume",
              file=sys.stderr)
        return 130
    if sys.stderr.isatty():
        print(file=sys.stderr)
    resumed = f" (resumed after {summary.resumed_from})" if summary.resumed_from else ""
    print(f"{summary.kind}: {summary.frames_taken} frames taken{resumed}, {summary.frames_total} in "
          f"{summary.path} ({summary.seconds:.1f} s); ground truth in {summary.path / 'truth'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
