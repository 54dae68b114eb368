"""``fabscan``: the pipeline driver (thin: parse, call the library, print)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from calib.errors import FabScanError


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="fabscan", description="Run the FabScan toolkit's stages end to end.")
    sub = parser.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="the whole pipeline on the built-in simulated scanner, scored against its truth")
    d.add_argument("-o", "--output", type=Path, default=Path("fabscan-demo"), help="folder for everything it writes")
    d.add_argument("--quick", action="store_true", help="the small 640x480 simulator preset (about a minute)")
    d.add_argument("--scene", type=Path, help="a simulated scene (default: datasets/scenes/cone.toml)")
    d.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    try:
        from fabscan.pipeline import format_stage, run_demo

        stages = run_demo(args.output, quick=args.quick, scene=args.scene, seed=args.seed,
                          report=lambda st: print(format_stage(st), flush=True))
        print(f"demo finished in {sum(s.seconds for s in stages):.0f} s; everything is in {args.output}")
        return 0
    except FabScanError as e:
        print(f"fabscan {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"fabscan {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
