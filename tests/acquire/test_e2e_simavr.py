"""``acquire`` end to end against the firmware in simavr.

The command drives the real firmware (``fabscan.elf`` in the simavr harness, on its pty) through
the serial driver; the camera is the virtual scanner, rendering the state the firmware's *pins*
show: the turntable and laser positions are the STEP pulses the harness counted (``tt_pos``,
``ls_pos``), the laser and the light are their pins (the light's PWM duty from ``light_high_us``).
Nothing comes from the host's own step bookkeeping, so a lost or an extra step would show as a
frame whose image does not match its recorded step.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "firmware"))
from fabscan_harness import Harness, build_firmware  # noqa: E402
from test_hardware import SimulatedCameraSource, image_key  # noqa: E402

from acquire import camera as camera_module  # noqa: E402
from acquire.capture import read_capture  # noqa: E402
from acquire.cli import main as acquire_main  # noqa: E402
from acquire.device import LaserInfo  # noqa: E402
from acquire.sequences import plan_capture, preset_options  # noqa: E402
from acquire.sim import SimScanner  # noqa: E402
from acquire.sim.objects import load_object, surface_distance  # noqa: E402
from acquire.sim.truth import write_static_truth  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
CONE = REPO / "datasets" / "scenes" / "cone.toml"


@pytest.fixture(scope="module")
def firmware_build() -> Path:
    return build_firmware()


class FirmwarePins:
    """The physical scanner as the firmware's pins leave it, over one or more harness sessions.

    A restarted firmware counts from 0 again while the motors stay where they were: the position
    is the last session's end plus the running harness's count. ``kill_at_read`` kills the
    harness (SIGKILL) right after that camera read, as a pulled USB cable would.
    """

    def __init__(self, harness: Harness) -> None:
        self.harness = harness
        self.base_tt = self.base_ls = 0
        self.last = (0, 0, False, 0)
        self.reads = 0
        self.kill_at_read: int | None = None
        self._previous: dict | None = None

    def attach(self, harness: Harness) -> None:
        self.base_tt, self.base_ls = self.last[0], self.last[1]
        self.harness = harness
        self._previous = None

    def __call__(self) -> tuple[int, int, bool, int]:
        self.reads += 1
        if self.harness.process.poll() is None:
            b = self.harness.status()
            if self._previous is not None and b["light_edges"] == self._previous["light_edges"]:
                light = 255 * int(b["light"])  # steadily on or off since the last look
            else:  # switched, or a PWM: measure its duty over a dozen periods of its 976 Hz
                a = b
                time.sleep(0.012)
                b = self.harness.status()
                duty = (b["light_high_us"] - a["light_high_us"]) / max(1.0, b["sim_us"] - a["sim_us"])
                light = 255 * int(b["light"]) if b["light_edges"] == a["light_edges"] else min(255, round(256 * duty))
            self._previous = b
            self.last = (self.base_tt + int(b["tt_pos"]), self.base_ls + int(b["ls_pos"]), bool(b["laser"]), light)
        # a dead harness: the motors and the laser stay as they were
        if self.kill_at_read is not None and self.reads >= self.kill_at_read:
            self.kill_at_read = None
            self.harness.kill()
        return self.last


def open_camera_as(monkeypatch, source) -> None:
    """``acquire --camera 0`` opens ``source`` (the virtual scanner over the firmware's pins)."""
    def open_video_capture(src):
        assert src == 0  # --camera 0
        source.opened = True
        return source

    monkeypatch.setattr(camera_module, "open_video_capture", open_video_capture)


@pytest.fixture
def rig(firmware_build, monkeypatch):
    """A harness, the pins it drives and the camera over them; ``acquire --camera 0`` opens that camera."""
    started: list[Harness] = []

    def start() -> Harness:
        h = Harness(firmware_build)
        started.append(h)
        return h

    pins = FirmwarePins(start())
    source = SimulatedCameraSource(SimScanner(CONE, preset="small"), pins)
    open_camera_as(monkeypatch, source)
    yield pins, source, start
    for h in started:
        h.stop()


def command(pty: str, out: Path, *extra: str) -> list[str]:
    return ["scan", "--device", f"serial:{pty}", "--camera", "0", "--size", "640x480", "--preset", "small",
            "--steps", "8", "--step-rate", "10000", "--acceleration", "0", "-o", str(out), *extra]


def check_frames_show_their_steps(cap, source) -> None:
    """Every frame's image is the render of the pins' state, and that state is the frame's record."""
    for f in cap.frames:
        tt, ls, laser, light = source.rendered[image_key(cap.image(f))]
        assert (tt, ls, laser) == (f.turntable_step, f.laser_step, f.role == "laser"), f.file
        assert (light > 150) == (f.role == "texture"), f.file


def test_scan_against_the_firmware(rig, tmp_path, capsys):
    pins, source, _ = rig
    out = tmp_path / "scan"
    t0 = time.monotonic()
    assert acquire_main(command(pins.harness.pty, out, "--laser-steps=-24,0,24")) == 0
    seconds = time.monotonic() - t0
    cap = read_capture(out)
    assert cap.kind == "scan" and cap.image_size == (640, 480) and len(cap.frames) == 8 * 7
    assert capsys.readouterr().out.startswith(f"scan: 56 frames taken, 56 in {out}")
    check_frames_show_their_steps(cap, source)
    # the plan, to the frame: 8 positions 400 steps apart, the laser sweeping back and forth
    plan = plan_capture("scan", [LaserInfo(0, 3200, True)], 3200,
                        preset_options("small", scan_positions=8, laser_steps=[-24, 0, 24]))
    assert all(p.matches(f) for p, f in zip(plan, cap.frames))
    s = pins.harness.status()
    assert s["tt_pos"] == 7 * 400 and s["tt_steps"] == 7 * 400  # no step back, none extra
    assert s["ls_steps"] == 24 + 8 * 48 and s["ls_pos"] == -24  # swept forward, back, ..., back
    assert (s["laser"], s["tt_enable"], s["ls_enable"]) == (0, 1, 1)  # closed: laser off, motors free
    dev = cap.device
    assert dev["name"] == "fabscan-serial" and dev["firmware"] == "fabscan-firmware 1.0"
    assert dev["step_rate"] == 10000 and "autofocus (asked 0, got 1)" in dev["camera_refused"]
    print(f"\n56 frames against simavr in {seconds:.1f} s: {56 / seconds:.1f} frames/s")

    # reconstruct takes the capture, with the rig the virtual scanner was built from
    reconstruct_cli = pytest.importorskip("reconstruct.cli")
    write_static_truth(tmp_path / "rig", source.sim.scene)
    rec = tmp_path / "rec"
    code = reconstruct_cli.main([str(out), "--rig", str(tmp_path / "rig" / "truth" / "rig.json"), "-o", str(rec),
                                 "--no-mesh", "--quiet"])
    assert code in (0, None)
    # and the points lie on the true cone: the frames were taken where their steps say
    doc = json.loads((tmp_path / "rig" / "truth" / "object.json").read_text())
    obj = load_object(doc["object"]["source"])
    R, t = np.array(doc["R_table_object"]), np.array(doc["t_table_object"])
    p = np.asarray(trimesh.load(rec / "points.ply").vertices, dtype=float)
    rms = float(np.sqrt(np.mean(surface_distance(obj, (p - t) @ R) ** 2)))
    assert len(p) > 2000 and rms < 0.1, (len(p), rms)


def test_killed_firmware_then_resume_against_a_restarted_one(rig, tmp_path, capsys):
    pins, source, start = rig
    out = tmp_path / "scan"
    first_pty = pins.harness.pty
    pins.kill_at_read = 40  # a dozen frames in (3 reads a frame)
    assert acquire_main(command(first_pty, out, "--laser-steps=-24,24")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"acquire: error: lost the FabScan on {first_pty}")
    partial = read_capture(out)
    n = len(partial.frames)
    assert 5 < n < 40
    assert f"the {n} frames so far are kept: continue with acquire scan -o {out} --resume" in err
    check_frames_show_their_steps(partial, source)

    # a fresh firmware (its counters at 0), the table where the first left it
    pins.attach(start())
    assert acquire_main(command(pins.harness.pty, out, "--laser-steps=-24,24", "--resume")) == 0
    assert f"(resumed after {n})" in capsys.readouterr().out
    cap = read_capture(out)
    plan = plan_capture("scan", [LaserInfo(0, 3200, True)], 3200,
                        preset_options("small", scan_positions=8, laser_steps=[-24, 24]))
    assert len(cap.frames) == len(plan) == 8 * 5
    assert all(p.matches(f) for p, f in zip(plan, cap.frames))  # none lost, none twice
    assert [f.file for f in cap.frames] == [f"frames/{i:06d}.png" for i in range(len(plan))]
    assert sorted(p.name for p in (out / "frames").iterdir()) == [f"{i:06d}.png" for i in range(len(plan))]
    check_frames_show_their_steps(cap, source)
    last = partial.frames[-1]
    sessions = cap.extra["sessions"]
    assert [s["first_frame"] for s in sessions] == [0, n]
    assert sessions[1]["turntable_step"] == last.turntable_step and sessions[1]["device"]["port"] == pins.harness.pty
    # the second firmware counted only its own steps: the capture's end minus where it took over
    assert pins.harness.status()["tt_pos"] == 7 * 400 - last.turntable_step
