"""``fabscan``: the pipeline driver (thin: parse, call the library, print)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from calib.cli_args import ArgumentParser, integer
from calib.errors import FabScanError, run_user_command

RUN_FILE = "fabscan-run.json"
"""Written first into a folder `fabscan demo` or `fabscan scan` works in: what made it (``fabscan.run/1``)."""


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt:  # while parsing or loading, before the command's edge is set up
        print("fabscan: interrupted", file=sys.stderr)
        return 130


def _main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="fabscan", description="Run the FabScan toolkit's stages end to end.")
    sub = parser.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="the whole pipeline on the built-in simulated scanner, scored against its truth")
    d.add_argument("-o", "--output", type=Path, default=Path("fabscan-demo"), help="folder for everything it writes")
    d.add_argument("--quick", action="store_true", help="the small 640x480 simulator preset (about a minute)")
    d.add_argument("--scene", type=Path, help="a simulated scene (default: datasets/scenes/cone.toml)")
    d.add_argument("--seed", type=integer(0, 2**32 - 1), default=0)
    d.add_argument("--overwrite", action="store_true",
                   help="replace what is in -o although no earlier `fabscan demo` wrote it")
    sc = sub.add_parser("scan", help="calibrate (or reuse a calibration), scan, reconstruct and measure with a scanner",
                        description="Run every stage with a real scanner (--device serial[:PORT]) or the simulator. "
                        "Device options are those of `acquire`.")
    sc.add_argument("-o", "--output", type=Path, required=True, help="folder for captures, calibration and results")
    sc.add_argument("--device", default="sim", help="serial[:PORT] for the FabScan, or sim (default)")
    sc.add_argument("--calibration", type=Path, help="reuse camera.cameramodel and rig.json from this folder")
    sc.add_argument("--reference", type=Path, help="a datasets/objects/*.toml to measure the scan against")
    sc.add_argument("--board", help="calibration board, e.g. chessboard:9x6:15mm (real scanner)")
    sc.add_argument("--camera", help="camera index or device path (real scanner)")
    sc.add_argument("--size", metavar="WxH", help="camera image size, e.g. 1280x960 (real scanner)")
    sc.add_argument("--resolution", help="scan resolution: lowest, low, normal, high, higher, overkill")
    sc.add_argument("--scene", help="simulated scene (with --device sim)")
    sc.add_argument("--preset", default="full", choices=("full", "small"), help="simulator preset")
    sc.add_argument("--overwrite", action="store_true",
                    help="work in -o although no earlier `fabscan scan` wrote it (its captures are continued)")
    _add_serve(sub)
    args = parser.parse_args(argv)
    if args.command == "serve":
        return run_user_command("fabscan serve", lambda: _serve(args))
    return run_user_command(f"fabscan {args.command}", lambda: _run(args))


def check_output(out: Path, command: str, overwrite: bool) -> None:
    """Refuse an output folder that holds anything an earlier ``fabscan <command>`` did not write (a real
    scan, its rig: this command would replace them), unless ``overwrite``; or that is a file."""
    import json

    if out.exists() and not out.is_dir():
        raise FabScanError(f"cannot write {out}: is a file, not a folder")
    if not out.is_dir() or overwrite:
        return
    others = [q.name for q in out.iterdir() if not q.name.startswith(".")]
    if not others:
        return
    try:
        made_by = json.loads((out / RUN_FILE).read_text()).get("command")
    except (OSError, ValueError, AttributeError):
        made_by = None
    if made_by == command:
        return
    what = f"a `fabscan {made_by}`" if made_by else "files no `fabscan " + command + "` wrote"
    raise FabScanError(f"{out}: holds {what} ({', '.join(sorted(others)[:3])}{', ...' if len(others) > 3 else ''}); "
                       f"give another -o, or --overwrite to let fabscan {command} replace them")


def _check_scan_inputs(args: argparse.Namespace) -> None:
    """What `fabscan scan` can check before any device moves: the reference object, the calibration, the
    resolution."""
    if args.reference is not None:
        from reconstruct.accuracy import load_reference

        load_reference(args.reference)
    if args.calibration is not None:
        from calib.camera_model import read_cameramodel
        from calib.rig import read_rig

        cal = Path(args.calibration)
        for name in ("camera.cameramodel", "rig.json"):
            if not (cal / name).is_file():
                raise FabScanError(f"{cal}: holds no {name} (a calibration folder from an earlier fabscan run)")
        rig = read_rig(cal / "rig.json")
        read_cameramodel(cal / "camera.cameramodel")
        if rig.turntable is None:
            raise FabScanError(f"{cal / 'rig.json'}: has no turntable calibration yet — run `calibrate turntable` first")
        if not rig.lasers:
            raise FabScanError(f"{cal / 'rig.json'}: has no laser calibration yet — run `calibrate laser` first")
    if args.resolution is not None:
        from acquire.sequences import resolution_positions

        resolution_positions(args.resolution)
    if args.scene is not None and args.device == "sim":
        from acquire.sim.scene import load_scene

        load_scene(args.scene, args.preset)
def _add_serve(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("serve", help="the scanner in a browser: preview, calibration wizard, scan, results",
                       description="Start a local web server for the scanner (docs/serve.md) and print its address.")
    s.add_argument("--device", default="sim", help="sim (default), serial (the first FabScan found) or serial:PORT")
    s.add_argument("--camera", help="camera index or device path (real scanner; default 0)")
    s.add_argument("--port", type=integer(1, 65535), default=8000, help="port to listen on (default 8000)")
    s.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1, this machine only); any other needs the token printed")
    s.add_argument("--workdir", type=Path, default=Path("fabscan-work"),
                   help="folder for captures, calibration and scans (default ./fabscan-work)")
    s.add_argument("--board", help="calibration board of a real scanner, e.g. chessboard:9x6:15mm")
    s.add_argument("--size", metavar="WxH", help="camera resolution of a real scanner (default 1280x960)")
    s.add_argument("--scene", type=Path, help="simulated scene (with --device sim; default the cone)")
    s.add_argument("--preset", default="full", choices=("full", "small"), help="simulator preset (default full)")
    s.add_argument("--seed", type=integer(0, 2**32 - 1), default=0, help="simulator noise seed")


def _serve(args: argparse.Namespace) -> int:
    if not (args.device in ("sim", "serial") or args.device.startswith("serial:")):
        raise FabScanError(f"--device must be sim, serial or serial:PORT, not '{args.device}'")
    if not 0 < args.port < 65536:
        raise FabScanError(f"--port must be 1 to 65535, not {args.port}")
    size = None
    if args.size:
        try:
            size = tuple(int(v) for v in args.size.lower().split("x"))
            assert len(size) == 2 and min(size) > 0
        except (ValueError, AssertionError):
            raise FabScanError(f"--size must be WIDTHxHEIGHT, e.g. 1280x960, not '{args.size}'") from None
    from fabscan.serve.app import ServeConfig
    from fabscan.serve.server import serve

    serve(ServeConfig(workdir=args.workdir, device=args.device, camera=args.camera, host=args.host, port=args.port,
                      scene=args.scene, preset=args.preset, seed=args.seed, board=args.board, size=size))
    return 0


def _run(args: argparse.Namespace) -> int:
    from calib.fileformat import FolderLock, write_json_atomic

    out = Path(args.output)
    if args.command == "scan":
        _check_scan_inputs(args)
    elif args.scene is not None:
        from acquire.sim.scene import load_scene

        load_scene(args.scene, "small" if args.quick else "full")
    check_output(out, args.command, args.overwrite)
    made = not out.exists()
    with FolderLock(out, f"fabscan {args.command}"):
        check_output(out, args.command, args.overwrite)
        write_json_atomic(out / RUN_FILE, {"format": "fabscan.run/1", "command": args.command})
        try:
            return _stages(args)
        except BaseException:
            if made:
                _remove_if_nothing_made(out)
            raise


def _remove_if_nothing_made(out: Path) -> None:
    """A run that failed before writing anything: remove the folder it made (its run file, empty folders)."""
    import os

    files = [Path(d) / f for d, _, fs in os.walk(out) for f in fs if f not in (RUN_FILE, ".fabscan.lock")]
    if files:
        return
    for d, dirs, fs in sorted(os.walk(out), key=lambda t: -len(Path(t[0]).parts)):
        for f in fs:
            if f == RUN_FILE:
                (Path(d) / f).unlink(missing_ok=True)
        if Path(d) != out:
            try:
                Path(d).rmdir()
            except OSError:
                pass


def _stages(args: argparse.Namespace) -> int:
    from fabscan.pipeline import format_stage, run_demo, run_scan

    show = lambda st: print(format_stage(st), flush=True)  # noqa: E731
    if args.command == "demo":
        stages = run_demo(args.output, quick=args.quick, scene=args.scene, seed=args.seed, report=show)
        print(f"demo finished in {sum(s.seconds for s in stages):.0f} s; everything is in {args.output}")
        return 0
    stages = run_scan(args.output, _acquirer(args), calibration=args.calibration, reference=args.reference,
                      report=show)
    print(f"scan finished in {sum(s.seconds for s in stages):.0f} s; everything is in {args.output}")
    return 0


def _acquirer(args: argparse.Namespace):
    """``capture(kind, directory)`` running the `acquire` stage with this command's device options."""
    from acquire.cli import build_parser, run_acquire

    def capture(kind: str, directory: Path) -> None:
        argv = [kind, "-o", str(directory), "--device", args.device]
        if directory.joinpath("capture.json").exists():
            argv.append("--resume")  # an interrupted earlier run: continue it
        if args.device == "sim":
            argv += ["--preset", args.preset] + (["--scene", args.scene] if args.scene else [])
        else:
            argv += (["--camera", args.camera] if args.camera else []) + (["--board", args.board] if args.board else [])
            argv += ["--size", args.size] if args.size else []
        if kind == "scan" and args.resolution:
            argv += ["--resolution", args.resolution]
        parsed = build_parser().parse_args(argv)
        parsed.argv = argv
        try:
            run_acquire(parsed)
        except FabScanError as e:
            raise FabScanError(f"acquire {kind}: {e}" + (" (run the same fabscan command again to continue)"
                                                          if "--resume" in str(e) else "")) from None

    return capture


if __name__ == "__main__":
    sys.exit(main())
