"""The virtual FabScan: a simulated scanner with ground truth, driven like the real one.

- :mod:`acquire.sim.scene` reads a scene (``datasets/scenes/*.toml``): the true rig, board, object.
- :mod:`acquire.sim.render` renders a scanner state per pixel of the distorted camera.
- :mod:`acquire.sim.device` is the :class:`acquire.device.Scanner` over them.
- :mod:`acquire.sim.truth` writes ``truth/`` beside a capture.

:func:`simulate_capture` is what ``acquire KIND --device sim`` calls.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from acquire.capture import Frame
from acquire.sequences import CaptureSummary, Shot, preset_options, run_capture
from acquire.sim.device import SimScanner
from acquire.sim.scene import DEFAULT_SCENE, Scene, load_scene
from acquire.sim.truth import BoardPoseLog, TurntableLog, write_static_truth

__all__ = ["SimScanner", "Scene", "load_scene", "simulate_capture", "DEFAULT_SCENE"]


def simulate_capture(
    kind: str,
    out: Path | str,
    scene: Path | str | None = None,
    preset: str = "full",
    seed: int = 0,
    resume: bool = False,
    overwrite: bool = False,
    progress: Callable[[int, int], None] | None = None,
    stop_after: int | None = None,
    on_image: Callable[[Frame, Any], None] | None = None,
    **options: Any,
) -> CaptureSummary:
    """Make a capture of ``kind`` with the simulated scanner, and its ``truth/``.

    ``scene`` is a scene file (default :data:`DEFAULT_SCENE`); ``preset`` ``full`` or
    ``small`` sets the image size and the sequence's defaults; ``on_image(frame, image)`` gets every frame
    recorded with its image as stored (a live reconstruction); ``options`` override
    :class:`acquire.sequences.SequenceOptions` fields (None values are ignored). On
    ``resume`` the capture's own preset, seed and scene are used.
    """
    out = Path(out)
    if resume and (out / "capture.json").is_file():
        from acquire.capture import read_capture

        dev = read_capture(out).device
        scene = dev.get("scene", scene)
        preset = dev.get("preset", preset)
        seed = int(dev.get("seed", seed))
    device = SimScanner(scene, seed=seed, preset=preset)
    if not resume and (overwrite or not (out / "capture.json").exists()):
        for name in ("board_poses.json", "turntable.json"):  # left by an earlier capture in this directory
            (out / "truth" / name).unlink(missing_ok=True)
    opts = preset_options(preset, **options)
    started: list[tuple[BoardPoseLog, TurntableLog]] = []

    def on_frame(frame: Frame, shot: Shot) -> None:
        if not started:  # the capture directory exists once the first frame is in
            write_static_truth(out, device.scene)
            started.append((BoardPoseLog(out, device.scene), TurntableLog(out, device.scene)))
        where = "hand" if isinstance(shot.board, int) else ("turntable" if shot.board else "none")
        started[0][0].record(frame, device.board_pose(), where)
        started[0][1].record(frame.turntable_step)

    # a turntable with markers printed on it is its own turntable-calibration target
    board = device.marker_spec if kind == "turntable-calibration" and device.marker_spec is not None else device.board_spec
    summary = run_capture(
        kind, device, out, opts, board=board, resume=resume, overwrite=overwrite,
        on_frame=on_frame, progress=progress, stop_after=stop_after, on_image=on_image,
    )
    if not started:
        write_static_truth(out, device.scene)
        BoardPoseLog(out, device.scene)
    device.close()
    return summary
