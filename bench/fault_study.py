"""Issue 15's study, as one command: bad inputs and faults in every command, each judged by what a user sees.

    uv run python bench/fault_study.py                 # this tree
    uv run python bench/fault_study.py --tree /tmp/old # another checkout's code (before/after tables)
    uv run python bench/fault_study.py --only reconstruct

Each case runs the real command in a child process (with PYTHONPATH at the tree) and is judged:
``ok`` — a non-zero exit (or exit 0 where the case expects success), exactly one line on stderr, no
traceback, and the files already there unchanged byte for byte; otherwise what went wrong (``exit 134``,
``traceback``, ``3 lines``, ``exit 0 on bad input``, ``changed rig.json``, ``still running after 30 s``...).
It prints one line per case and the counts; docs/faults.md holds the table of a run before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


@dataclass
class Case:
    group: str
    name: str
    setup: Callable[["World", Path], list[str]]  # -> the command line (the setup prepares files in the folder)
    protect: Callable[["World", Path], list[Path]] = lambda w, d: []
    expect_ok: bool = False  # a correct exit 0 is the right outcome
    check: Callable[["World", Path], str | None] | None = None  # extra judgement: a problem, or None
    signal_after: float | None = None  # SIGINT the process group after this many seconds
    signal_on: str | None = None  # ... or as soon as this glob (in the case's folder) matches: the run is at work
    timeout: float = 60.0


@dataclass
class World:
    tree: Path
    root: Path
    env: dict = field(default_factory=dict)

    @property
    def scan(self) -> Path:
        return self.root / "scan"

    @property
    def rig(self) -> Path:
        return self.root / "scan" / "truth" / "rig.json"

    @property
    def camera(self) -> Path:
        return self.root / "scan" / "truth" / "camera.cameramodel"

    @property
    def result(self) -> Path:
        return self.root / "result"

    @property
    def turntable(self) -> Path:
        return self.root / "turntable"

    @property
    def laser(self) -> Path:
        return self.root / "laser"

    def cmd(self, name: str) -> list[str]:
        mod = {"acquire": "acquire.cli", "calibrate": "calib.cli", "reconstruct": "reconstruct.cli",
               "fabscan": "fabscan.cli"}[name]
        return [sys.executable, "-c", f"import sys; from {mod} import main; sys.exit(main())"]


def run(world: World, argv: list[str], timeout: float = 600, signal_after: float | None = None,
        signal_on: tuple[Path, str] | None = None) -> tuple[int | None, str, float]:
    """(exit status, -signal, or None when still running at ``timeout``; stderr; seconds). SIGINT after
    ``signal_after`` s, or (``signal_on``: folder, glob) as soon as the glob matches in the folder."""
    t0 = time.monotonic()
    p = subprocess.Popen(world.cmd(argv[0]) + argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         env=world.env, cwd=world.tree, start_new_session=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        if signal_on is not None:
            folder, pattern = signal_on
            while p.poll() is None and time.monotonic() - t0 < (signal_after or timeout):
                if any(folder.glob(pattern)):
                    os.killpg(p.pid, signal.SIGINT)
                    break
                time.sleep(0.02)
        elif signal_after is not None:
            try:
                p.wait(signal_after)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=timeout)
        return p.returncode, err.decode(errors="replace"), time.monotonic() - t0
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        _, err = p.communicate()
        return None, err.decode(errors="replace"), time.monotonic() - t0


def snapshot(paths: list[Path]) -> dict[str, bytes]:
    out = {}
    for r in paths:
        if r.is_file():
            out[str(r)] = r.read_bytes()
        elif r.is_dir():
            for p in sorted(r.rglob("*")):
                if p.is_file() and p.name != ".fabscan.lock":
                    out[str(p)] = p.read_bytes()
    return out


def judge(case: Case, rc: int | None, err: str, before: dict, after: dict, extra: str | None) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    problems = []
    if rc is None:
        problems.append(f"still running after {case.timeout:.0f} s")
    elif rc < 0 or rc > 128 and rc != 130:
        problems.append(f"exit {rc if rc > 0 else 128 - rc}")
    elif rc == 0 and not case.expect_ok:
        problems.append("exit 0 on bad input")
    elif rc != 0 and case.expect_ok:
        problems.append(f"exit {rc}")
    if "Traceback" in err:
        problems.append("traceback")
    elif rc is not None and not (case.expect_ok and rc == 0) and len(lines) != 1:
        problems.append(f"{len(lines)} lines on stderr")
    changed = sorted({Path(k).name for k in before if before[k] != after.get(k)})
    if changed:
        problems.append("changed or lost " + ", ".join(changed[:3]))
    if extra:
        problems.append(extra)
    return "ok" if not problems else "; ".join(problems)


# ---------------------------------------------------------------- the world

def make_world(tree: Path, root: Path, only: set[str]) -> World:
    env = dict(os.environ, PYTHONPATH=str(tree), PYTHONDONTWRITEBYTECODE="1")
    w = World(tree, root, env)
    steps = [("scan", ["acquire", "scan", "--preset", "small", "--steps", "6", "-o", str(w.scan)])]
    if only & {"calibrate", "data"}:
        steps += [("turntable", ["acquire", "turntable-calibration", "--preset", "small", "--steps", "12", "-o",
                                 str(w.turntable)]),
                  ("laser", ["acquire", "laser-calibration", "--preset", "small", "-o", str(w.laser)])]
    for name, argv in steps:
        rc, err, _ = run(w, argv)
        if rc != 0:
            sys.exit(f"could not make the {name} capture: {err}")
    rc, err, _ = run(w, ["reconstruct", str(w.scan), "--rig", str(w.rig), "-o", str(w.result), "--no-mesh",
                         "--quiet"])
    if rc != 0:
        sys.exit(f"could not reconstruct: {err}")
    return w


def copy_capture(src: Path, dst: Path, edit=None) -> Path:
    shutil.copytree(src, dst)
    if edit is not None:
        doc = json.loads((dst / "capture.json").read_text())
        edit(doc)
        (dst / "capture.json").write_text(json.dumps(doc))
    return dst


def copy_rig(w: World, d: Path, edit=None) -> Path:
    (d / "rig").mkdir()
    shutil.copy(w.camera, d / "rig" / "camera.cameramodel")
    doc = json.loads(w.rig.read_text())
    if edit is not None:
        edit(doc)
    (d / "rig" / "rig.json").write_text(json.dumps(doc))
    return d / "rig" / "rig.json"


def first(doc, role):
    return next(f for f in doc["frames"] if f["role"] == role)


def mount(where: Path, options: str) -> bool:
    where.mkdir(parents=True, exist_ok=True)
    return os.geteuid() == 0 and subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)],
                                                capture_output=True).returncode == 0


def fill(path: Path) -> None:
    try:
        with open(path, "wb", buffering=0) as f:
            while True:
                f.write(b"x" * 4096)
    except OSError:
        pass


# ---------------------------------------------------------------- the cases

def cases() -> list[Case]:
    out: list[Case] = []

    def recon_capture(name, edit):
        def setup(w, d):
            cap = copy_capture(w.scan, d / "cap", edit)
            return ["reconstruct", str(cap), "--rig", str(w.rig), "-o", str(d / "out"), "--quiet"]
        out.append(Case("reconstruct", name, setup))

    def recon_rig(name, edit):
        def setup(w, d):
            return ["reconstruct", str(w.scan), "--rig", str(copy_rig(w, d, edit)), "-o", str(w.result), "--quiet"]
        out.append(Case("reconstruct", name, setup, lambda w, d: [w.result]))

    def recon_frame(name, fault, workers=None):
        def setup(w, d):
            cap = copy_capture(w.scan, d / "cap")
            doc = json.loads((cap / "capture.json").read_text())
            fault(cap / first(doc, "laser")["file"])
            return ["reconstruct", str(cap), "--rig", str(w.rig), "-o", str(w.result), "--quiet"] + (
                ["--workers", str(workers)] if workers else [])
        out.append(Case("reconstruct", name, setup, lambda w, d: [w.result]))

    def half(p):
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])

    def tiny_png(p):
        import cv2
        import numpy as np

        cv2.imwrite(str(p), np.zeros((10, 10), np.uint8))

    # 1. workers
    recon_frame("truncated frame (threads)", half)
    recon_frame("truncated frame, 4 workers", half, 4)
    recon_frame("missing frame", lambda p: p.unlink())
    recon_frame("empty frame", lambda p: p.write_bytes(b""))
    recon_frame("wrong-size frame", tiny_png)
    recon_frame("frame not an image", lambda p: p.write_bytes(b"hello"))
    out.append(Case("reconstruct", "Ctrl-C during the run (threads)", lambda w, d: [
        "reconstruct", str(w.scan), "--rig", str(w.rig), "-o", str(d / "out"), "--quiet", "--workers", "3"],
        signal_on="out/.reconstruct-*.part", signal_after=60,
        check=lambda w, d: "left " + ", ".join(p.name for p in (d / "out").iterdir())
        if (d / "out").is_dir() and any((d / "out").iterdir()) else None))
    out.append(Case("reconstruct", "Ctrl-C during the run (processes)", lambda w, d: [
        "reconstruct", str(w.scan), "--rig", str(w.rig), "-o", str(d / "out"), "--quiet", "--workers", "3",
        "--parallel", "process"], signal_on="out/.reconstruct-*.part", signal_after=60))
    # 3. numbers in capture.json
    recon_capture("capture steps_per_revolution 0", lambda d: d["turntable"].update(steps_per_revolution=0))
    recon_capture("capture steps_per_revolution -3200", lambda d: d["turntable"].update(steps_per_revolution=-3200))
    recon_capture('capture steps_per_revolution "3200 steps"',
                  lambda d: d["turntable"].update(steps_per_revolution="3200 steps"))
    recon_capture("capture steps_per_revolution 6400 (rig 3200)",
                  lambda d: d["turntable"].update(steps_per_revolution=6400))
    recon_capture("capture turntable_step NaN", lambda d: first(d, "laser").update(turntable_step=float("nan")))
    recon_capture("capture turntable_step infinity", lambda d: first(d, "laser").update(turntable_step=float("inf")))
    recon_capture('capture turntable_step "ten"', lambda d: first(d, "laser").update(turntable_step="ten"))
    recon_capture("capture laser_step 1e300", lambda d: first(d, "laser").update(laser_step=1e300))
    recon_capture("capture image_size [0, 480]", lambda d: d.update(image_size=[0, 480]))
    recon_capture("capture image_size strings", lambda d: d.update(image_size=["640", "480"]))
    recon_capture("capture frames null", lambda d: d.update(frames=None))
    recon_capture("capture frame file ../x", lambda d: first(d, "laser").update(file="../../x.png"))
    recon_capture("capture laser id 7 (not listed)", lambda d: first(d, "laser").update(laser=7))
    recon_capture("capture laser colour purple", lambda d: d["lasers"][0].update(colour="purple"))
    recon_capture("capture corrupt JSON", lambda d: d.clear())
    # rig.json
    recon_rig("rig zero laser normal", lambda d: d["lasers"][0].update(plane=[0, 0, 0, 100]))
    recon_rig("rig laser plane through the camera centre",
              lambda d: d["lasers"][0].update(plane=d["lasers"][0]["plane"][:3] + [0.0]))
    recon_rig("rig laser plane behind the camera",
              lambda d: d["lasers"][0].update(plane=d["lasers"][0]["plane"][:3] + [-5000.0]))
    recon_rig("rig zero turntable axis", lambda d: d["turntable"].update(axis=[0, 0, 0]))
    recon_rig("rig NaN turntable point", lambda d: d["turntable"].update(point=[0, float("nan"), 0]))
    recon_rig("rig camera null", lambda d: d.update(camera=None))
    recon_rig("rig camera file missing", lambda d: d.update(camera="nope.cameramodel"))
    recon_rig("rig turntable null", lambda d: d.update(turntable=None))
    recon_rig("rig steps_per_revolution 0", lambda d: d["turntable"].update(steps_per_revolution=0))
    recon_rig('rig steps_per_revolution "3200 steps"', lambda d: d["turntable"].update(steps_per_revolution="3200 steps"))
    recon_rig("rig direction 0", lambda d: d["turntable"].update(direction=0))
    recon_rig("rig lasers not a list", lambda d: d.update(lasers={"0": 1}))
    recon_rig("rig plane_cov 2x2", lambda d: d.setdefault("uncertainty", {}).update(lasers={"0": {"plane_cov": [[1, 0], [0, 1]]}}))
    # options and outputs
    for name, extra in (("--workers 0", ["--workers", "0"]), ("--workers 100000", ["--workers", "100000"]),
                        ("--mesh-depth 40", ["--mesh-depth", "40"]), ("--roi-radius nan", ["--roi-radius", "nan"]),
                        ("--outlier-std -1", ["--outlier-std", "-1"]), ("--lower-limit inf", ["--lower-limit", "inf"])):
        out.append(Case("reconstruct", name, lambda w, d, extra=extra: ["reconstruct", str(w.scan), "--rig", str(w.rig),
                                                                          "-o", str(w.result), "--quiet"] + extra,
                        lambda w, d: [w.result]))

    def out_file(w, d):
        (d / "f").write_text("mine")
        return ["reconstruct", str(w.scan), "--rig", str(w.rig), "-o", str(d / "f"), "--quiet"]
    out.append(Case("reconstruct", "-o is a file", out_file, lambda w, d: [d / "f"]))

    def out_under_file(w, d):
        (d / "f").write_text("mine")
        return ["reconstruct", str(w.scan), "--rig", str(w.rig), "-o", str(d / "f" / "out"), "--quiet"]
    out.append(Case("reconstruct", "-o under a file", out_under_file, lambda w, d: [d / "f"]))

    def foreign_points(w, d):
        (d / "out").mkdir()
        (d / "out" / "points.ply").write_text("someone else's")
        return ["reconstruct", str(w.scan), "--rig", str(w.rig), "-o", str(d / "out"), "--quiet", "--no-mesh"]
    out.append(Case("reconstruct", "-o holds a points.ply it did not write", foreign_points, lambda w, d: [d / "out"]))

    def ro(w, d):
        if not mount(d / "ro", "size=64k,ro"):
            return []
        return ["reconstruct", str(w.scan), "--rig", str(w.rig), "-o", str(d / "ro" / "out"), "--quiet"]
    out.append(Case("reconstruct", "read-only filesystem", ro))

    def full(w, d):
        size = sum(p.stat().st_size for p in w.result.iterdir() if p.is_file())
        if not mount(d / "disk", f"size={size // 1024 + 24}k"):
            return []
        shutil.copytree(w.result, d / "disk" / "result")
        return ["reconstruct", str(w.scan), "--rig", str(w.rig), "-o", str(d / "disk" / "result"), "--quiet",
                "--no-mesh", "--format", "ply-ascii"]
    out.append(Case("reconstruct", "full disk over an earlier result", full, lambda w, d: [d / "disk" / "result"]))

    def stale_part(w, d):
        shutil.copytree(w.result, d / "out")
        (d / "out" / ".reconstruct-killed.part").mkdir()
        (d / "out" / ".reconstruct-killed.part" / "points.ply").write_text("half")
        return ["reconstruct", str(w.scan), "--rig", str(w.rig), "-o", str(d / "out"), "--quiet", "--no-mesh"]
    out.append(Case("reconstruct", "stale .reconstruct-*.part of a killed run", stale_part, expect_ok=True,
                    check=lambda w, d: "the stale .part folder is still there"
                    if (d / "out" / ".reconstruct-killed.part").exists() else None))

    def race(w, d):
        shutil.copytree(w.result, d / "out")
        first_run = subprocess.Popen(w.cmd("reconstruct") + [str(w.scan), "--rig", str(w.rig), "-o", str(d / "out"),
                                                            "--quiet"], env=w.env, cwd=w.tree,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        (d / "first.pid").write_text(str(first_run.pid))
        t0 = time.monotonic()  # until the first run is at work in the folder (its part folder is there: a lock
        # file alone may be the copied result's, left by a run that ended)
        while time.monotonic() - t0 < 30 and first_run.poll() is None and not any((d / "out").glob(".reconstruct-*.part")):
            time.sleep(0.05)
        return ["reconstruct", str(w.scan), "--rig", str(w.rig), "-o", str(d / "out"), "--quiet", "--no-mesh"]
    out.append(Case("reconstruct", "second run into a folder a run is writing", race))

    # 2/4. calibrate
    def cam(name, argv, prep=None, protect=None):
        def setup(w, d):
            if prep:
                prep(w, d)
            return ["calibrate", "camera"] + [a.format(d=d, scan=w.scan, camera=w.camera) for a in argv]
        out.append(Case("calibrate", name, setup, protect or (lambda w, d: [])))

    def frames_dir(w, d):
        (d / "imgs").mkdir()
        for i, f in enumerate(sorted((w.scan / "frames").glob("*.png"))[:3]):
            shutil.copy(f, d / "imgs" / f"{i}.png")

    def truncated_jpeg(w, d):
        import cv2
        import numpy as np

        frames_dir(w, d)
        ok, data = cv2.imencode(".jpg", np.full((480, 640), 128, np.uint8))
        (d / "imgs" / "9.jpg").write_bytes(data.tobytes()[:300])

    cam("camera: -o is a folder", ["{d}/imgs", "--board", "chessboard:9x6:15mm", "-o", "{d}"], frames_dir)
    cam("camera: -o under a file", ["{d}/imgs", "--board", "chessboard:9x6:15mm", "-o", "{d}/f/c.cameramodel"],
        lambda w, d: (frames_dir(w, d), (d / "f").write_text("x")))
    cam("camera: truncated JPEG", ["{d}/imgs", "--board", "chessboard:9x6:15mm", "-o", "{d}/c.cameramodel"],
        truncated_jpeg)
    cam("camera: --subpix-window 0", ["{d}/imgs", "--board", "chessboard:9x6:15mm", "-o", "{d}/c.cameramodel",
                                      "--subpix-window", "0"], frames_dir)
    cam("camera: --reject-sigma nan", ["{d}/imgs", "--board", "chessboard:9x6:15mm", "-o", "{d}/c.cameramodel",
                                       "--reject-sigma", "nan", "--solver", "opencv"], frames_dir)
    cam("camera: board 9x6 without size", ["{d}/imgs", "--board", "chessboard:9x6", "-o", "{d}/c.cameramodel"],
        frames_dir)

    def tt(name, extra, protect_rig=True, expect_ok=False):
        def setup(w, d):
            shutil.copy(w.rig, d / "rig.json")
            shutil.copy(w.camera, d / "camera.cameramodel")
            return ["calibrate", "turntable", str(w.turntable), "--camera", str(w.camera), "--rig",
                    str(d / "rig.json")] + extra
        out.append(Case("calibrate", name, setup, (lambda w, d: [d / "rig.json"]) if protect_rig else (lambda w, d: []),
                        expect_ok=expect_ok))
    tt("turntable: --board-base-mm nan", ["--board-base-mm", "nan"])
    tt("turntable: --board-base-mm inf", ["--board-base-mm", "inf"])
    tt("turntable: --board-base-mm 1e9", ["--board-base-mm", "1e9"])

    def tt_rig(name, rig_text):
        def setup(w, d):
            (d / "rig.json").write_text(rig_text)
            return ["calibrate", "turntable", str(w.turntable), "--camera", str(w.camera), "--rig", str(d / "rig.json")]
        out.append(Case("calibrate", name, setup, lambda w, d: [d / "rig.json"], timeout=120))
    tt_rig("turntable: existing rig is corrupt", "{")
    tt_rig("turntable: existing rig's laser plane zero", json.dumps({"format": "fabscan.rig/1", "camera": "c.cameramodel",
                                                                    "turntable": None, "lasers": [{"id": 0, "plane": [0, 0, 0, 0]}]}))

    def laser(name, argv, prep=None):
        def setup(w, d):
            if prep:
                prep(w, d)
            return ["calibrate", "laser"] + [a.format(d=d, scan=w.scan, laser=w.laser, camera=w.camera) for a in argv]
        out.append(Case("calibrate", name, setup))
    laser("laser: a scan capture", ["{scan}", "--camera", "{camera}", "-o", "{d}/rig.json"])
    laser("laser: camera model is text", ["{laser}", "--camera", "{d}/c.cameramodel", "-o", "{d}/rig.json"],
          lambda w, d: (d / "c.cameramodel").write_text("hello"))
    laser("laser: -o is a folder", ["{laser}", "--camera", "{camera}", "-o", "{d}"])

    def laser_full(w, d):
        if not mount(d / "disk", "size=32k"):
            return []
        fill(d / "disk" / "filler")
        return ["calibrate", "laser", str(w.laser), "--camera", str(w.camera), "-o", str(d / "disk" / "rig.json")]
    out.append(Case("calibrate", "laser: full disk", laser_full, timeout=120))

    def cam_full(w, d):
        if not mount(d / "disk", "size=64k"):
            return []
        (d / "disk" / "camera.cameramodel").write_text("an earlier model " * 50)
        fill(d / "disk" / "filler")
        return ["calibrate", "camera", str(w.laser), "-o", str(d / "disk" / "camera.cameramodel"), "--no-plots",
                "--solver", "opencv"]
    out.append(Case("calibrate", "camera: full disk over an earlier model", cam_full,
                    lambda w, d: [d / "disk" / "camera.cameramodel"], timeout=120))
    out.append(Case("calibrate", "import: --steps-per-revolution 0", lambda w, d: [
        "calibrate", "import", "--horus", str(d / "h.json"), "-o", str(d / "rig.json"), "--steps-per-revolution", "0"]))
    out.append(Case("calibrate", "import: no such file", lambda w, d: [
        "calibrate", "import", "--horus", str(d / "h.json"), "-o", str(d / "rig.json")]))

    # acquire
    def acq(name, argv, prep=None, protect=None, gone=None, timeout=30.0, expect_ok=False, check=None):
        def setup(w, d):
            if prep:
                prep(w, d)
            return ["acquire"] + [a.format(d=d, scan=w.scan) for a in argv]

        def check_gone(w, d):
            if gone and (d / gone).exists():
                return f"left {gone}/ behind"
            return check(w, d) if check else None
        out.append(Case("acquire", name, setup, protect or (lambda w, d: []), expect_ok=expect_ok,
                        check=check_gone, timeout=timeout))
    acq("scan --degrees 1e12", ["scan", "--preset", "small", "--degrees", "1e12", "-o", "{d}/c"], gone="c")
    acq("scan --degrees -90", ["scan", "--preset", "small", "--degrees", "-90", "-o", "{d}/c"], gone="c")
    acq("scan --degrees 0", ["scan", "--preset", "small", "--degrees", "0", "-o", "{d}/c"], gone="c")
    acq("scan --steps 100000", ["scan", "--preset", "small", "--steps", "100000", "-o", "{d}/c"], gone="c")
    acq("scan --steps -5", ["scan", "--preset", "small", "--steps", "-5", "-o", "{d}/c"], gone="c")
    acq("scan --laser-steps 1,x", ["scan", "--laser-steps", "1,x", "-o", "{d}/c"], gone="c")
    acq("camera-calibration --poses 0", ["camera-calibration", "--preset", "small", "--poses", "0", "-o", "{d}/c"],
        gone="c")
    acq("scan --size 0x0 (serial)", ["scan", "--device", "serial:/dev/ttyNOPE", "--size", "0x0", "-o", "{d}/c"], gone="c")
    acq("scan --device serial:/dev/ttyNOPE", ["scan", "--device", "serial:/dev/ttyNOPE", "-o", "{d}/c"], gone="c")
    acq("serial failure, then the same command again", ["scan", "--device", "serial:/dev/ttyNOPE", "-o", "{d}/c"],
        prep=lambda w, d: run(w, ["acquire", "scan", "--device", "serial:/dev/ttyNOPE", "-o", str(d / "c")]),
        gone="c")
    acq("--resume with no capture", ["scan", "--resume", "-o", "{d}/c"], gone="c")
    acq("--resume --steps 80", ["scan", "--resume", "--steps", "80", "-o", "{d}/c"],
        prep=lambda w, d: shutil.copytree(w.scan, d / "c"), protect=lambda w, d: [d / "c"])
    acq("--resume --overwrite", ["scan", "--resume", "--overwrite", "-o", "{d}/c"],
        prep=lambda w, d: shutil.copytree(w.scan, d / "c"), protect=lambda w, d: [d / "c"])
    acq("a capture is there (no --overwrite)", ["scan", "--preset", "small", "-o", "{d}/c"],
        prep=lambda w, d: shutil.copytree(w.scan, d / "c"), protect=lambda w, d: [d / "c"])
    acq("-o is a file", ["scan", "--preset", "small", "-o", "{d}/f"], prep=lambda w, d: (d / "f").write_text("x"),
        protect=lambda w, d: [d / "f"])
    acq("--scene missing", ["scan", "--scene", "{d}/nope.toml", "-o", "{d}/c"], gone="c")
    acq("--scene not TOML", ["scan", "--scene", "{d}/s.toml", "-o", "{d}/c"],
        prep=lambda w, d: (d / "s.toml").write_text("[[["), gone="c")

    def deleted_frame(w, d):
        shutil.copytree(w.scan, d / "c")
        doc = json.loads((d / "c" / "capture.json").read_text())
        (d / "c" / doc["frames"][3]["file"]).unlink()
    acq("--resume after a frame was deleted", ["scan", "--resume", "-o", "{d}/c"], prep=deleted_frame, expect_ok=True,
        check=lambda w, d: None if (d / "c" / json.loads((d / "c" / "capture.json").read_text())["frames"][3]["file"]
                                    ).is_file() else "the deleted frame is still missing")

    def read_only_acq(w, d):
        if not mount(d / "ro", "size=64k,ro"):
            return
    acq("read-only filesystem", ["scan", "--preset", "small", "--steps", "2", "-o", "{d}/ro/c"], prep=read_only_acq)

    # fabscan
    def fab(name, argv, prep=None, protect=None, gone=None, timeout=40.0):
        def setup(w, d):
            if prep:
                prep(w, d)
            return ["fabscan"] + [a.format(d=d, scan=w.scan, result=w.result) for a in argv]
        out.append(Case("data", name, setup, protect or (lambda w, d: []),
                        check=(lambda w, d: f"left {gone}/ behind" if (d / gone).exists() else None) if gone else None,
                        timeout=timeout))

    def real_scan(w, d):
        (d / "mine").mkdir()
        shutil.copytree(w.scan, d / "mine" / "captures" / "scan")
        shutil.copy(w.rig, d / "mine" / "rig.json")
    fab("demo -o over a real scan and its rig", ["demo", "--quick", "-o", "{d}/mine"], real_scan,
        lambda w, d: [d / "mine"])
    fab("scan --reference malformed", ["scan", "--preset", "small", "-o", "{d}/o", "--reference", "{d}/ref.toml"],
        lambda w, d: (d / "ref.toml").write_text('format = "fabscan.object/1"\ntype = "cylinder"\nradius_mm = "wide"\n'),
        gone="o")
    fab("scan --device serial:/dev/ttyNOPE", ["scan", "--device", "serial:/dev/ttyNOPE", "--board",
                                              "chessboard:9x6:15mm", "-o", "{d}/o"], gone="o")
    fab("scan --calibration folder without files", ["scan", "-o", "{d}/o", "--calibration", "{d}"], gone="o")
    fab("scan --resolution ultra", ["scan", "-o", "{d}/o", "--resolution", "ultra"], gone="o")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", type=Path, default=REPO, help="the checkout whose code runs (default: this one)")
    ap.add_argument("--only", action="append", default=None,
                    help="groups to run: reconstruct, calibrate, acquire, data (repeatable)")
    ap.add_argument("--json", type=Path, help="also write the verdicts here")
    args = ap.parse_args(argv)
    groups = set(args.only or ["reconstruct", "calibrate", "acquire", "data"])
    root = Path(tempfile.mkdtemp(prefix="fault-study-"))
    mounts = []
    try:
        world = make_world(args.tree.resolve(), root / "world", groups)
        verdicts = {}
        for i, case in enumerate(c for c in cases() if c.group in groups):
            d = root / f"case{i:03d}"
            d.mkdir()
            argv = case.setup(world, d)
            mounts += [p for p in d.iterdir() if p.is_dir() and os.path.ismount(p)]
            if not argv:
                verdicts[f"{case.group}: {case.name}"] = "skipped (cannot mount a tmpfs here)"
                print(f"{case.group:<12} {case.name:<50} skipped", flush=True)
                continue
            protected = case.protect(world, d)
            before = snapshot(protected)
            rc, err, secs = run(world, argv, case.timeout, case.signal_after,
                                (d, case.signal_on) if case.signal_on else None)
            if (d / "first.pid").exists():
                try:
                    os.waitpid(int((d / "first.pid").read_text()), 0)
                except ChildProcessError:
                    pass
            after = snapshot(protected)
            extra = case.check(world, d) if case.check else None
            verdict = judge(case, rc, err, before, after, extra)
            verdicts[f"{case.group}: {case.name}"] = verdict
            first_line = next((ln for ln in err.splitlines() if ln.strip()), "")[:110]
            print(f"{case.group:<12} {case.name:<50} {verdict:<36} | {first_line}", flush=True)
        ok = sum(v == "ok" for v in verdicts.values())
        skipped = sum(v.startswith("skipped") for v in verdicts.values())
        print(f"\n{ok} of {len(verdicts) - skipped} cases ok ({skipped} skipped): "
              f"{len(verdicts) - skipped - ok} with a problem")
        if args.json:
            args.json.write_text(json.dumps(verdicts, indent=1))
    finally:
        for m in mounts:
            subprocess.run(["umount", "-l", str(m)], capture_output=True)
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
