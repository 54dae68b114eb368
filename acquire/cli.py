"""``acquire``: take a scan or a calibration capture with the simulated or the real scanner.

    acquire scan --device sim --scene datasets/scenes/cone.toml -o CAPTURE
    acquire scan --device serial:/dev/ttyACM0 --camera 0 --resolution normal -o CAPTURE
    acquire scan --device serial -o CAPTURE          # the first FabScan found
    acquire camera-calibration --preset small -o CAPTURE
    acquire laser-calibration | turntable-calibration ... -o CAPTURE
    acquire scan -o CAPTURE --resume        # continue an interrupted capture (same device)
    acquire import SRC -o CAPTURE --laser-files 'laser_{step}.png' ...   # another scanner's frames
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from calib.cli_args import ArgumentParser, integer, number
from calib.errors import FabScanError, one_line
from calib.validate import MAX_STEPS_PER_REVOLUTION

KINDS = ("scan", "camera-calibration", "laser-calibration", "turntable-calibration")
RESOLUTION_NAMES = ("lowest", "low", "normal", "high", "higher", "overkill")


def _int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got '{text}'") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one laser position")
    if any(abs(v) > 12800 for v in values):
        raise argparse.ArgumentTypeError(f"laser positions must lie within -12800..12800 microsteps, got '{text}'")
    return values


def _device(text: str) -> str:
    if text in ("sim", "serial") or text.startswith("serial:"):
        return text
    raise argparse.ArgumentTypeError(f"expected sim, serial or serial:PORT, got '{text}'")


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 1280x960, got '{text}'") from None
    if not (1 <= w <= 16384 and 1 <= h <= 16384):
        raise argparse.ArgumentTypeError(f"a camera image is 1..16384 px a side, got '{text}'")
    return w, h


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="acquire", description="Take FabScan captures (scan or calibration).")
    sub = p.add_subparsers(dest="kind", required=True, metavar="KIND")
    for kind in KINDS:
        s = sub.add_parser(kind, help=f"take a {kind} capture")
        s.add_argument("-o", "--output", required=True, help="capture directory to write")
        s.add_argument("--device", default=None, type=_device, metavar="sim|serial[:PORT]",
                       help="scanner: sim (default), serial (the first FabScan found) or serial:PORT; "
                            "on --resume the capture's own kind of device")
        s.add_argument("--resume", action="store_true", help="continue an interrupted capture in --output")
        s.add_argument("--overwrite", action="store_true", help="replace a capture already in --output")
        g = s.add_argument_group("simulator (--device sim)")
        g.add_argument("--scene", default=None, help="simulated scene file (default: datasets/scenes/cone.toml)")
        g.add_argument("--preset", default="full", choices=("full", "small"),
                       help="full: scene resolution and full sequences; small: half resolution, short sequences")
        g.add_argument("--seed", type=integer(0, 2**32 - 1), default=0, help="noise seed of the simulator (default 0)")
        h = s.add_argument_group("real scanner (--device serial)")
        h.add_argument("--camera", default=None, metavar="N|PATH",
                       help="camera index or device path (/dev/video2) or video file (default 0)")
        h.add_argument("--size", type=_size, default=None, metavar="WxH",
                       help="camera resolution to ask for (default 1280x960; on resume the capture's)")
        h.add_argument("--exposure", type=number(positive=True), default=None,
                       help="fixed exposure in the driver's units (V4L2: 100 us); default: the automatic "
                            "exposure's value once settled, then locked")
        h.add_argument("--focus", type=number(minimum=0.0), default=None, help="fixed focus (driver units); autofocus is off")
        h.add_argument("--step-rate", type=integer(1, 100_000), default=2000, help="top step rate, microsteps/s (default 2000)")
        h.add_argument("--acceleration", type=integer(0, 10_000_000), default=10000,
                       help="acceleration, microsteps/s^2, 0 for none (default 10000)")
        h.add_argument("--fixed-laser", action="store_true", help="the laser has no stepper")
        h.add_argument("--board", default=None,
                       help="calibration board, e.g. chessboard:9x6:15mm (calibration kinds)")
        if kind == "scan":
            r = s.add_mutually_exclusive_group()
            r.add_argument("--resolution", choices=RESOLUTION_NAMES, default=None,
                           help="turntable step: lowest 18, low 9, normal 4.5, high 2.25, higher 1.125, "
                                "overkill 0.1125 degrees")
            r.add_argument("--steps", type=integer(1, MAX_STEPS_PER_REVOLUTION), default=None,
                           help="turntable positions per revolution (full: 400, small: 60)")
            s.add_argument("--degrees", type=number(positive=True, maximum=360.0), default=None,
                           help="scan only this many degrees of the revolution (default 360)")
            s.add_argument("--laser-steps", type=_int_list, default=None,
                           help="positions of a movable laser while scanning, e.g. -100,0,100 (default 0); "
                                "swept forward and back at alternate turntable positions")
            s.add_argument("--no-texture", action="store_true", help="take no texture frames")
            s.add_argument("--rig", type=Path, default=None,
                           help="reconstruct while scanning with this rig (points ready when the last frame is); "
                                "into --reconstruct")
            s.add_argument("--reconstruct", type=Path, default=None, metavar="DIR",
                           help="where the live reconstruction writes (default: OUTPUT-reconstruction)")
            s.add_argument("--laser-frames", choices=("laser", "red", "green", "blue", "colour"), default=None,
                           help="keep laser and background frames as this channel only (default: the laser's "
                                "colour, the one reconstruct reads, a third of the bytes) or in colour")
        if kind in ("scan", "laser-calibration"):
            s.add_argument("--no-background", action="store_true",
                           help="take no laser-off frames (as scanners without them do; the readers then "
                                "estimate the background)")
        if kind == "camera-calibration":
            s.add_argument("--poses", type=integer(1, 1000), default=None, help="board poses (full: 30, small: 24)")
        elif kind == "turntable-calibration":
            s.add_argument("--steps", type=integer(1, MAX_STEPS_PER_REVOLUTION), default=None,
                           help="turntable positions over 180 degrees (full: 73, small: 37); with markers on the "
                                "turntable, over the full turn (full: 72, small: 36)")
    _add_import(sub)
    return p


def _add_import(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser(
        "import", help="make a capture from another scanner's folder of frames (docs/import.md)",
        description="Turn a folder of frames into a capture directory. Each frame's role and state come from "
                    "file-name patterns ({step} {angle} {index} {laser} {laser_step} {laser_angle} {pose} fields, * "
                    "wildcards, or re:REGEX with those named groups), matched against the path relative to SRC, "
                    "and/or a sidecar CSV or TOML file (one row per file). Everything is checked before "
                    "anything is written.")
    s.add_argument("source", type=Path, metavar="SRC", help="folder of image files (searched recursively)")
    s.add_argument("-o", "--output", required=True, type=Path, help="capture directory to write")
    s.add_argument("--kind", dest="capture_kind", choices=KINDS, default="scan", help="capture kind (default scan)")
    for role in ("laser", "background", "texture", "board"):
        s.add_argument(f"--{role}-files", action="append", default=[], metavar="PATTERN",
                       help=f"file-name pattern of the {role} frames (repeatable)")
    s.add_argument("--sidecar", type=Path, metavar="FILE",
                   help="CSV or TOML file: file, role and state columns, one row per frame")
    s.add_argument("--steps-per-revolution", type=integer(1, MAX_STEPS_PER_REVOLUTION), default=3200, metavar="N",
                   help="turntable microsteps per revolution: angles become steps (default 3200)")
    s.add_argument("--laser-steps-per-revolution", type=integer(1, MAX_STEPS_PER_REVOLUTION), default=None,
                   metavar="N",
                   help="the same for a laser on a stepper (default: the turntable's)")
    s.add_argument("--laser-colour", action="append", default=None, metavar="COLOUR|ID=COLOUR",
                   help="red (default), green, blue or white, for every laser or one (0=green); repeatable")
    s.add_argument("--laser-id", type=integer(0, 1000), default=0, metavar="ID",
                   help="laser id of laser frames whose names carry no {laser}")
    s.add_argument("--index-degrees", default=None, metavar="DEG",
                   help="the table's turn per frame number, for patterns with {index} (e.g. 1.125)")
    s.add_argument("--board", default=None, metavar="SPEC",
                   help="board or target, e.g. chessboard:9x6:15mm (calibration kinds)")
    s.add_argument("--board-base-mm", type=number(-1000.0, 1000.0), default=None, metavar="MM",
                   help="height of the board's lowest row of points above the table (mm)")
    s.add_argument("--board-from-laser", action="store_true",
                   help="a pose without a board frame uses its laser frame as its board frame")
    s.add_argument("--no-colour-check", action="store_true",
                   help="do not check the declared laser colour against the laser frames")
    s.add_argument("--overwrite", action="store_true", help="replace a capture already in --output")


class Progress:
    """A one-line progress bar on a terminal: frames, the turntable's angle, frames/s and time left."""

    def __init__(self, kind: str, stream=None, width: int = 24) -> None:
        self.kind = kind
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self.angle: float | None = None
        self.t0 = time.monotonic()
        self.first: int | None = None
        self.shown = False
        self.points = None  # a callable: points so far of a live reconstruction

    def frame(self, turntable_step: int, steps_per_revolution: int) -> None:
        self.angle = 360.0 * turntable_step / steps_per_revolution

    def line(self, done: int, total: int, now: float | None = None) -> str:
        now = time.monotonic() if now is None else now
        if self.first is None:
            self.first = done - 1  # frames already there when this run began
        taken, elapsed = done - self.first, now - self.t0
        filled = int(self.width * done / total) if total else self.width
        text = f"{self.kind} [{'#' * filled}{'.' * (self.width - filled)}] {done}/{total} frames"
        if self.angle is not None:
            text += f"  {self.angle:7.2f} deg"
        if taken > 0 and elapsed > 0:
            left = (total - done) * elapsed / taken
            text += f"  {taken / elapsed:.1f} fr/s  left {int(left) // 60}:{int(left) % 60:02d}"
        if self.points is not None:
            text += f"  {self.points():,} points"
        return text

    def __call__(self, done: int, total: int) -> None:
        if self.stream.isatty():
            print("\r" + self.line(done, total), end="", file=self.stream, flush=True)
            self.shown = True

    def end(self) -> None:
        if self.shown:
            print(file=self.stream)
            self.shown = False


def _sequence_options(args: argparse.Namespace) -> dict:
    if args.kind == "scan":
        from acquire.sequences import resolution_positions

        positions = resolution_positions(args.resolution) if args.resolution else args.steps
        return {"scan_positions": positions, "scan_degrees": args.degrees, "laser_steps": args.laser_steps,
                "texture": False if args.no_texture else None,
                "laser_frames": args.laser_frames, "background_frames": False if args.no_background else None}
    if args.kind == "camera-calibration":
        return {"board_poses": args.poses}
    if args.kind == "turntable-calibration":
        return {"turntable_positions": args.steps, "marker_positions": args.steps}
    return {"background_frames": False if args.no_background else None}


def _which_device(args: argparse.Namespace) -> str:
    """The device to use: as given; on resume by default the one the capture was taken with."""
    stored = None
    if args.resume and (Path(args.output) / "capture.json").is_file():
        from acquire.capture import read_capture

        stored = read_capture(args.output).device.get("name")
    if args.device is None:
        return "serial" if stored == "fabscan-serial" else "sim"
    if stored is not None and (stored == "fabscan-sim") != (args.device == "sim"):
        raise FabScanError(f"{args.output}: was taken with {stored}; resume it with the same kind of device")
    return args.device


def _import(args: argparse.Namespace) -> int:
    from acquire.importer import import_frames

    patterns = {role: getattr(args, f"{role}_files") for role in ("laser", "background", "texture", "board")}
    summary = import_frames(
        args.source, args.output, kind=args.capture_kind, patterns={k: v for k, v in patterns.items() if v},
        sidecar=args.sidecar, steps_per_revolution=args.steps_per_revolution,
        laser_steps_per_revolution=args.laser_steps_per_revolution, laser_colours=args.laser_colour,
        laser_id=args.laser_id, index_degrees=args.index_degrees, board=args.board, board_base_mm=args.board_base_mm,
        board_from_laser=args.board_from_laser, check_colour=not args.no_colour_check, overwrite=args.overwrite)
    print("\n".join(summary.lines()))
    return 0


def check_arguments(args: argparse.Namespace) -> None:
    """Refuse, before any device is opened or any file is created, what cannot be done: resuming a capture
    that is not there, or with other sequence options than it was begun with (they are the capture's
    own); replacing a capture, or a frames folder that is not one, without --overwrite; writing into a file."""
    out = Path(args.output)
    if args.resume and args.overwrite:
        raise FabScanError("--resume continues the capture in -o and --overwrite replaces it: give one of them")
    if out.exists() and not out.is_dir():
        raise FabScanError(f"cannot write {out}: is a file, not a folder")
    has = (out / "capture.json").is_file()
    if args.resume:
        if not has:
            raise FabScanError(f"{out}: there is no capture to resume (no capture.json); leave out --resume to "
                               "start one")
        from acquire.capture import read_capture
        from acquire.sequences import preset_options

        cap = read_capture(out)
        if cap.kind != args.kind:
            raise FabScanError(f"{out}: holds a {cap.kind} capture, not a {args.kind} capture")
        stored = cap.extra.get("sequence") or {}
        given = {k: v for k, v in _sequence_options(args).items() if v is not None}
        if "turntable_positions" in given and stored.get("turntable_target") == "markers":
            given.pop("turntable_positions")
        elif "marker_positions" in given:
            given.pop("marker_positions")
        wanted = preset_options(str(cap.device.get("preset", "full")) if cap.device.get("preset") in ("full", "small")
                                else "full", **given).to_dict()
        for key in given:
            if key in stored and stored[key] != wanted[key]:
                raise FabScanError(f"{out}: --resume continues the capture with its own options ({key} "
                                   f"{stored[key]}); drop the option, or start a new capture with --overwrite")
        given_opts = set(getattr(args, "argv", []) or [])
        for opt, key in (("--scene", "scene"), ("--seed", "seed"), ("--preset", "preset")):
            value, stored_value = getattr(args, key, None), cap.device.get(key)
            if opt not in given_opts or stored_value is None or value is None:
                continue
            same = str(value) == str(stored_value) or (
                key == "scene" and Path(str(value)).resolve() == Path(str(stored_value)).resolve())
            if not same:
                raise FabScanError(f"{out}: --resume continues the capture with its own {key} ({stored_value}); "
                                   f"drop {opt}")
        return
    if has and not args.overwrite:
        raise FabScanError(f"{out}: already holds a capture: continue it with --resume, replace it with "
                           "--overwrite, or give another -o")
    frames = out / "frames"
    if not has and not args.overwrite and frames.is_dir() and any(frames.iterdir()):
        raise FabScanError(f"{out}: holds a frames folder but no capture.json: not a capture, so not replaced; give "
                           "another -o, or --overwrite to replace its frames")


def run_acquire(args: argparse.Namespace, progress: "Progress | None" = None) -> tuple[str, "object", "object"]:
    """Take the capture ``args`` describe: ``(device, summary, live)`` (``live``: the live reconstruction's
    feeder, or None). A user error is a FabScanError whose message ends with how to continue, when the
    frames taken so far are kept (and where the points so far are, for a live reconstruction)."""
    options = _sequence_options(args)
    progress = progress or Progress(args.kind)
    # a capture already there and not ours to continue is not this run's to offer resuming
    args.writes = args.resume or args.overwrite or not (Path(args.output) / "capture.json").exists()
    check_arguments(args)
    live = None
    if args.kind == "scan" and (getattr(args, "rig", None) is not None or getattr(args, "reconstruct", None) is not None):
        if args.rig is None:
            raise FabScanError("--reconstruct needs the rig to reconstruct with: give --rig rig.json")
        from reconstruct.live import LiveFeeder
        from reconstruct.scan import ReconstructOptions

        out_dir = args.reconstruct or Path(f"{str(args.output).rstrip('/')}-reconstruction")
        live = LiveFeeder(args.output, args.rig, out_dir, ReconstructOptions(progress=False))
        progress.points = lambda: live.points
    try:
        device = _which_device(args)
        if device == "sim":
            from acquire.sim import simulate_capture

            summary = simulate_capture(
                args.kind, args.output, scene=args.scene, preset=args.preset, seed=args.seed,
                resume=args.resume, overwrite=args.overwrite, progress=progress, on_image=live, **options,
            )
        else:
            summary = _hardware(args, device, options, progress, live)
    except FabScanError as e:
        progress.end()
        raise FabScanError(f"{one_line(e)}{_kept(args)}{_partial(live)}") from None
    except OSError as e:
        progress.end()
        from calib.errors import describe_os_error

        raise FabScanError(f"{describe_os_error(e)}{_kept(args)}{_partial(live)}") from None
    except KeyboardInterrupt:
        progress.end()
        args.partial = _partial(live)
        raise
    except BaseException:
        progress.end()
        raise
    progress.end()
    return device, summary, live


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt:  # while parsing or loading, before the command's edge is set up
        print("acquire: interrupted", file=sys.stderr)
        return 130


def _main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    from calib.errors import run_user_command

    if args.kind == "import":
        return run_user_command("acquire import", lambda: _import(args))

    def body() -> int:
        try:
            from calib.errors import load_modules

            load_modules("acquire.sequences", *(("acquire.sim",) if args.device in (None, "sim") else ()),
                         *(("reconstruct.live", "reconstruct.scan") if getattr(args, "rig", None) else ()))
            device, summary, live = run_acquire(args)
        except KeyboardInterrupt:
            print(f"acquire: interrupted{_kept(args) or '; nothing was written'}{getattr(args, 'partial', '')}",
                  file=sys.stderr)
            return 130
        resumed = f" (resumed after {summary.resumed_from})" if summary.resumed_from else ""
        truth = f"; ground truth in {summary.path / 'truth'}" if device == "sim" else ""
        print(f"{summary.kind}: {summary.frames_taken} frames taken{resumed}, {summary.frames_total} in "
              f"{summary.path} ({summary.seconds:.1f} s){truth}")
        if live is not None and live.reconstruction is not None:
            from reconstruct.cli import summary as reconstruct_summary

            t = time.perf_counter()
            res = live.reconstruction.finish()
            print(f"live reconstruction: finished {time.perf_counter() - t:.1f} s after the last frame")
            print(reconstruct_summary(res))
            return 0 if res.mesh_ok else 1
        return 0

    return run_user_command("acquire", body)


def _partial(live) -> str:
    """'; the points so far are in DIR (partial)' after a failed live scan, once they are written."""
    if live is None or live.reconstruction is None:
        return ""
    try:
        res = live.reconstruction.finish_partial()
    except FabScanError:
        return ""
    return "" if res is None else f"; the {len(res.cloud):,} points so far are in {res.points_path.parent} (partial)"


def _kept(args: argparse.Namespace) -> str:
    """The resume hint after an error, if this run left a capture with frames on disk."""
    if not args.writes:
        return ""
    try:
        from acquire.capture import read_capture

        n = len(read_capture(args.output).frames)
    except (FabScanError, OSError):
        return ""
    if not n:
        return ""
    return f"; the {n} frames so far are kept: continue with acquire {args.kind} -o {args.output} --resume"


def _hardware(args: argparse.Namespace, device: str, options: dict, progress: Progress, on_image=None):
    from acquire.hardware import hardware_capture
    from acquire.sequences import preset_options
    from calib.boards import parse_board

    port = device.partition(":")[2] or None
    if args.kind != "scan" and args.board is None and not args.resume:
        raise FabScanError(f"a {args.kind} capture needs the board: give --board, e.g. chessboard:9x6:15mm")
    board = parse_board(args.board) if args.board else None
    opts = preset_options(args.preset, **options)

    def on_frame(frame, shot) -> None:
        progress.frame(frame.turntable_step, 3200)

    scanner_options = {"exposure": args.exposure, "focus": args.focus, "step_rate": args.step_rate,
                       "acceleration": args.acceleration or None, "laser_movable": not args.fixed_laser}
    if args.size is not None:
        scanner_options["size"] = args.size
    return hardware_capture(args.kind, args.output, port, args.camera, opts, board=board, resume=args.resume,
                            overwrite=args.overwrite, progress=progress, on_frame=on_frame, on_image=on_image,
                            **scanner_options)


if __name__ == "__main__":
    sys.exit(main())
