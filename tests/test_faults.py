"""The CLI fault suite: bad inputs and faults in every command, each ending in one clear line.

Every case asserts the exit code, exactly one line on stderr (no traceback, no library warning), words of
that line, and that the files already there — a capture, a rig, a camera model, an earlier result — are
unchanged byte for byte. The cases are those of issue 15's study that a test can make (docs/faults.md
lists them all, with what they did before and do now). Commands run in this process (their `main`), so the
suite stays within about two minutes; the kill tests below run commands in child processes.
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------- the world the cases break


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A small simulated scan, its true rig and camera model, and a reconstruction of it."""
    from acquire.sim import simulate_capture
    from reconstruct.scan import ReconstructOptions, reconstruct_capture

    d = tmp_path_factory.mktemp("world")
    simulate_capture("scan", d / "scan", preset="small", scan_positions=6)
    rig = d / "scan" / "truth" / "rig.json"
    reconstruct_capture(d / "scan", rig, d / "result", ReconstructOptions(mesh=False, workers=2, progress=False))
    return {"dir": d, "scan": d / "scan", "rig": rig, "camera": d / "scan" / "truth" / "camera.cameramodel",
            "result": d / "result"}


def snapshot(*roots: Path) -> dict[Path, bytes]:
    """Every file under ``roots`` (or the file itself) and its bytes."""
    out = {}
    for r in roots:
        r = Path(r)
        if r.is_file():
            out[r] = r.read_bytes()
        elif r.is_dir():
            for p in sorted(r.rglob("*")):
                if p.is_file() and p.name != ".fabscan.lock":  # a killed run's lock file: no output
                    out[p] = p.read_bytes()
    return out


def run_main(cmd: str, argv: list[str]) -> int:
    from acquire.cli import main as acquire_main
    from calib.cli import main as calibrate_main
    from fabscan.cli import main as fabscan_main
    from reconstruct.cli import main as reconstruct_main

    main = {"acquire": acquire_main, "calibrate": calibrate_main, "reconstruct": reconstruct_main,
            "fabscan": fabscan_main}[cmd]
    try:
        return int(main(argv))
    except SystemExit as e:  # argparse's usage errors
        return int(e.code)


def expect_one_line(capfd, rc: int, want_rc: int, words: str) -> str:
    out, err = capfd.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err, err
    assert len(lines) == 1, f"stderr has {len(lines)} lines:\n{err}"
    assert rc == want_rc, f"exit {rc}, wanted {want_rc}: {err}"
    assert words in lines[0], lines[0]
    return lines[0]


def copy_capture(src: Path, dst: Path, edit=None) -> Path:
    shutil.copytree(src, dst)
    if edit is not None:
        doc = json.loads((dst / "capture.json").read_text())
        edit(doc)
        (dst / "capture.json").write_text(json.dumps(doc))
    return dst


def copy_rig(world, dst: Path, edit=None) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copy(world["camera"], dst / "camera.cameramodel")
    doc = json.loads(world["rig"].read_text())
    if edit is not None:
        edit(doc)
    (dst / "rig.json").write_text(json.dumps(doc))
    return dst / "rig.json"


def first(doc, role):
    return next(f for f in doc["frames"] if f["role"] == role)


# ---------------------------------------------------------------- reconstruct

def _recon_cases():
    def cap_edit(edit, words):
        def make(world, tmp):
            cap = copy_capture(world["scan"], tmp / "cap", edit)
            return ["reconstruct", [str(cap), "--rig", str(world["rig"]), "-o", str(world["result"]), "--quiet"],
                    [cap, world["result"]], 2, words]
        return make

    def rig_edit(edit, words):
        def make(world, tmp):
            rig = copy_rig(world, tmp / "rig", edit)
            return ["reconstruct", [str(world["scan"]), "--rig", str(rig), "-o", str(world["result"]), "--quiet"],
                    [rig.parent, world["result"]], 2, words]
        return make

    def frame_fault(fault, words):
        def make(world, tmp):
            cap = copy_capture(world["scan"], tmp / "cap")
            doc = json.loads((cap / "capture.json").read_text())
            fault(cap / first(doc, "laser")["file"])
            return ["reconstruct", [str(cap), "--rig", str(world["rig"]), "-o", str(world["result"]), "--quiet",
                                    "--workers", "3"], [world["result"]], 2, words]
        return make

    def opts(extra, words):
        def make(world, tmp):
            return ["reconstruct", [str(world["scan"]), "--rig", str(world["rig"]), "-o", str(world["result"])]
                    + extra, [world["result"]], 2, words]
        return make

    def truncate(p: Path):
        p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2])

    def wrong_size(p: Path):
        import cv2

        cv2.imwrite(str(p), np.zeros((10, 10), np.uint8))

    return {
        "capture spr 0": cap_edit(lambda d: d["turntable"].update(steps_per_revolution=0),
                                  "turntable.steps_per_revolution = 0"),
        "capture spr negative": cap_edit(lambda d: d["turntable"].update(steps_per_revolution=-3200), "-3200"),
        "capture spr string": cap_edit(lambda d: d["turntable"].update(steps_per_revolution="3200 steps"),
                                       '"3200 steps"'),
        "capture step NaN": cap_edit(lambda d: first(d, "laser").update(turntable_step=float("nan")),
                                     "turntable_step = nan"),
        "capture step huge": cap_edit(lambda d: first(d, "laser").update(turntable_step=1e300), "turntable_step"),
        "capture image size 0": cap_edit(lambda d: d.update(image_size=[0, 480]), "image_size[0] = 0"),
        "capture frames not a list": cap_edit(lambda d: d.update(frames={"a": 1}), "frames"),
        "capture kind calibration": cap_edit(lambda d: d.update(kind="laser-calibration"), "not a scan"),
        "capture future version": cap_edit(lambda d: d.update(format="fabscan.capture/2"), "version 2"),
        "capture laser frame without laser": cap_edit(lambda d: first(d, "laser").update(laser=None),
                                                      "must say which laser"),
        "capture frame outside": cap_edit(lambda d: first(d, "laser").update(file="../../x.png"), "inside"),
        "capture frame missing": cap_edit(lambda d: first(d, "laser").update(file="frames/nope.png"),
                                          "missing or empty"),
        "capture spr disagrees with rig": cap_edit(lambda d: d["turntable"].update(steps_per_revolution=6400),
                                                   "must count the same"),
        "rig zero axis": rig_edit(lambda d: d["turntable"].update(axis=[0, 0, 0]), "zero vector"),
        "rig zero normal": rig_edit(lambda d: d["lasers"][0].update(plane=[0, 0, 0, 100]), "zero vector"),
        "rig plane through camera": rig_edit(lambda d: d["lasers"][0].update(plane=d["lasers"][0]["plane"][:3] + [0.0]),
                                             "passes through the camera centre"),
        "rig camera null": rig_edit(lambda d: d.update(camera=None), "camera = null"),
        "rig turntable null": rig_edit(lambda d: d.update(turntable=None), "calibrate turntable"),
        "rig spr 0": rig_edit(lambda d: d["turntable"].update(steps_per_revolution=0), "steps_per_revolution = 0"),
        "rig spr string": rig_edit(lambda d: d["turntable"].update(steps_per_revolution="3200 steps"),
                                   '"3200 steps"'),
        "rig point inf": rig_edit(lambda d: d["turntable"].update(point=[0, float("inf"), 0]), "finite"),
        "rig no laser 0": rig_edit(lambda d: d["lasers"][0].update(id=5), "no laser 0"),
        "rig covariance wrong": rig_edit(lambda d: d.setdefault("uncertainty", {}).update(
            lasers={"0": {"plane_cov": [[1, 2], [3, 4]]}}), "4x4"),
        "rig laser plane misses": rig_edit(lambda d: d["lasers"][0].update(
            plane=[-x for x in d["lasers"][0]["plane"][:3]] + [-d["lasers"][0]["plane"][3] + 5000.0]),
            "laser plane is wrong"),
        "frame truncated": frame_fault(truncate, "truncated PNG"),
        "frame empty": frame_fault(lambda p: p.write_bytes(b""), "missing or empty"),
        "frame wrong size": frame_fault(wrong_size, "is 10x10 px"),
        "frame not an image": frame_fault(lambda p: p.write_bytes(b"\x89PNG\r\n\x1a\n" + b"x" * 100), "PNG"),
        "workers 0": opts(["--workers", "0"], "argument --workers: must be at least 1"),
        "workers huge": opts(["--workers", "100000"], "argument --workers: must be at most 256"),
        "mesh depth 99": opts(["--mesh-depth", "99"], "--mesh-depth"),
        "roi radius nan": opts(["--roi-radius", "nan"], "argument --roi-radius: expected a finite number"),
        "outlier std negative": opts(["--outlier-std", "-1"], "--outlier-std"),
        "bad format choice": opts(["--format", "xyz"], "invalid choice"),
    }


RECON = _recon_cases()


@pytest.mark.parametrize("case", list(RECON))
def test_reconstruct_fault(case, world, tmp_path, capfd):
    cmd, argv, protected, want_rc, words = RECON[case](world, tmp_path)
    before = snapshot(*protected)
    rc = run_main(cmd, argv)
    expect_one_line(capfd, rc, want_rc, words)
    assert snapshot(*protected) == before


def test_reconstruct_output_is_a_file_or_under_one(world, tmp_path, capfd):
    f = tmp_path / "file"
    f.write_text("mine")
    for out, words in ((f, "is a file"), (f / "sub", "is a file, not a folder")):
        rc = run_main("reconstruct", [str(world["scan"]), "--rig", str(world["rig"]), "-o", str(out), "--quiet"])
        expect_one_line(capfd, rc, 2, words)
    assert f.read_text() == "mine"


def test_reconstruct_refuses_result_files_it_did_not_write(world, tmp_path, capfd):
    out = tmp_path / "out"
    out.mkdir()
    (out / "points.ply").write_text("someone else's")
    rc = run_main("reconstruct", [str(world["scan"]), "--rig", str(world["rig"]), "-o", str(out), "--quiet"])
    expect_one_line(capfd, rc, 2, "--overwrite")
    assert (out / "points.ply").read_text() == "someone else's"


def test_reconstruct_second_run_is_refused_naming_the_first(world, tmp_path, capfd, folder_held):
    out = world["result"]
    with folder_held(out, "reconstruct") as pid:
        before = snapshot(out)
        rc = run_main("reconstruct", [str(world["scan"]), "--rig", str(world["rig"]), "-o", str(out), "--quiet"])
        line = expect_one_line(capfd, rc, 2, "in use by another run")
        assert f"pid {pid}" in line
        assert snapshot(out) == before


def test_reconstruct_second_run_into_a_half_published_folder_names_the_first(world, tmp_path, capfd, folder_held):
    # The first run has published its points, not yet its report: the second is told the folder is in use
    # (not that its files are someone else's, to be replaced with --overwrite).
    out = tmp_path / "out"
    out.mkdir()
    (out / "points.ply").write_text("the first run's points")
    with folder_held(out, "reconstruct") as pid:
        rc = run_main("reconstruct", [str(world["scan"]), "--rig", str(world["rig"]), "-o", str(out), "--quiet"])
        line = expect_one_line(capfd, rc, 2, "in use by another run")
        assert f"pid {pid}" in line and "--overwrite" not in line
        assert (out / "points.ply").read_text() == "the first run's points"


# ---------------------------------------------------------------- full disk, read-only filesystem

def _mount_tmpfs(where: Path, options: str) -> bool:
    where.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)], capture_output=True)
    return r.returncode == 0


def fill(path: Path) -> None:
    """Fill the disk ``path`` is on."""
    try:
        with open(path, "wb", buffering=0) as f:
            while True:
                f.write(b"x" * 1024)
    except OSError:
        pass


@pytest.fixture
def small_disk(tmp_path):
    """A tiny tmpfs (a disk that fills), or skip where mounting is not allowed."""
    mounted = []

    def make(size_kb: int, ro: bool = False) -> Path:
        where = tmp_path / f"disk{len(mounted)}"
        if not _mount_tmpfs(where, f"size={size_kb}k" + (",ro" if ro else "")):
            pytest.skip("cannot mount a tmpfs here (needs root): the full-disk and read-only cases are skipped")
        mounted.append(where)
        return where

    yield make
    for m in mounted:
        subprocess.run(["umount", "-l", str(m)], capture_output=True)


def test_reconstruct_on_a_full_disk_keeps_the_earlier_result(world, small_disk, capfd):
    size = sum(p.stat().st_size for p in world["result"].iterdir() if p.is_file())
    disk = small_disk(size // 1024 + 24)  # room for one result, not for a second beside it
    shutil.copytree(world["result"], disk / "result")
    before = snapshot(disk / "result")
    rc = run_main("reconstruct", [str(world["scan"]), "--rig", str(world["rig"]), "-o", str(disk / "result"),
                                  "--quiet", "--no-mesh", "--format", "ply-ascii"])
    expect_one_line(capfd, rc, 2, "No space left on device")
    assert snapshot(disk / "result") == before
    assert not [p for p in (disk / "result").iterdir() if p.name.startswith(".")]


def test_read_only_filesystem(world, small_disk, capfd):
    disk = small_disk(64, ro=True)
    rc = run_main("reconstruct", [str(world["scan"]), "--rig", str(world["rig"]), "-o", str(disk / "out"),
                                  "--quiet"])
    expect_one_line(capfd, rc, 2, "Read-only file system")
    rc = run_main("acquire", ["scan", "--preset", "small", "--steps", "2", "-o", str(disk / "cap")])
    expect_one_line(capfd, rc, 2, "Read-only file system")


def test_calibrate_camera_on_a_full_disk_keeps_the_model(world, small_disk, capfd, tmp_path):
    disk = small_disk(16)
    model = disk / "camera.cameramodel"
    model.write_bytes(b"not replaced" * 100)
    fill(disk / "filler")
    from acquire.sim import simulate_capture

    cap = simulate_capture("camera-calibration", tmp_path / "cam", preset="small", board_poses=10)
    before = snapshot(model)
    rc = run_main("calibrate", ["camera", str(cap.path), "-o", str(model), "--no-plots", "--quiet",
                                "--solver", "opencv"])
    expect_one_line(capfd, rc, 2, "cannot write")
    assert snapshot(model) == before


# ---------------------------------------------------------------- calibrate

@pytest.fixture(scope="module")
def calib_world(world):
    """A calibration folder (rig + camera model as `calibrate` would leave them) and a few board images."""
    d = world["dir"] / "cal"
    d.mkdir(exist_ok=True)
    shutil.copy(world["camera"], d / "camera.cameramodel")
    shutil.copy(world["rig"], d / "rig.json")
    imgs = world["dir"] / "imgs"
    imgs.mkdir(exist_ok=True)
    frames = sorted((world["scan"] / "frames").glob("*.png"))[:3]
    for i, f in enumerate(frames):
        shutil.copy(f, imgs / f"{i}.png")
    return {"cal": d, "rig": d / "rig.json", "camera": d / "camera.cameramodel", "imgs": imgs}


def _calib_cases():
    def camera(argv, words, prep=None, rc=2):
        def make(world, cw, tmp):
            if prep is not None:
                prep(world, cw, tmp)
            return ["calibrate", ["camera"] + [a.format(tmp=tmp, **{k: str(v) for k, v in {**world, **cw}.items()})
                                             for a in argv], [cw["cal"], cw["imgs"]], rc, words]
        return make

    def other(sub, argv, words, prep=None, rc=2):
        def make(world, cw, tmp):
            if prep is not None:
                prep(world, cw, tmp)
            return ["calibrate", [sub] + [a.format(tmp=tmp, **{k: str(v) for k, v in {**world, **cw}.items()})
                                          for a in argv], [cw["cal"], world["scan"]], rc, words]
        return make

    def truncated_jpeg(world, cw, tmp):
        import cv2

        (tmp / "j").mkdir()
        ok, data = cv2.imencode(".jpg", np.full((48, 64), 128, np.uint8))
        (tmp / "j" / "a.jpg").write_bytes(data.tobytes()[:200])

    def corrupt_model(world, cw, tmp):
        (tmp / "bad.cameramodel").write_text("{ 'lensmodel': 'LENSMODEL_PINHOLE', 'intrinsics': [")

    def nan_model(world, cw, tmp):
        text = cw["camera"].read_text()
        import re

        m = re.search(r"'intrinsics': \[\s*([-0-9.e]+)", text)
        (tmp / "nan.cameramodel").write_text(text[:m.start(1)] + "1e400" + text[m.end(1):])

    def small_model(world, cw, tmp):
        from calib.camera_model import pinhole_model

        pinhole_model(500, 500, 100, 80, (200, 160)).write(str(tmp / "small.cameramodel"))

    def file_as_parent(world, cw, tmp):
        (tmp / "f").write_text("x")

    def bad_layout(world, cw, tmp):
        (tmp / "layout.json").write_text(json.dumps({"format": "fabscan.marker-layout/1", "markers": [
            {"id": 0, "corners_mm": [[0, 0, 0], [1, 0, "x"], [1, 1, 0], [0, 1, 0]]}]}))

    return {
        "camera: -o is a folder": camera(["{imgs}", "--board", "chessboard:9x6:15mm", "-o", "{cal}"], "is a folder"),
        "camera: -o under a file": camera(["{imgs}", "--board", "chessboard:9x6:15mm", "-o", "{tmp}/f/c.cameramodel"],
                                          "is a file, not a folder", file_as_parent),
        "camera: -o not .cameramodel": camera(["{imgs}", "--board", "chessboard:9x6:15mm", "-o", "{tmp}/c.txt"],
                                              ".cameramodel"),
        "camera: no input": camera(["{tmp}/nope", "--board", "chessboard:9x6:15mm", "-o", "{tmp}/c.cameramodel"],
                                   "no such file or folder"),
        "camera: bad board": camera(["{imgs}", "--board", "chessboard:9x6", "-o", "{tmp}/c.cameramodel"], "board"),
        "camera: subpix window 0": camera(["{imgs}", "--board", "chessboard:9x6:15mm", "-o", "{tmp}/c.cameramodel",
                                           "--subpix-window", "0"], "must be at least 1"),
        "camera: subpix eps nan": camera(["{imgs}", "--board", "chessboard:9x6:15mm", "-o", "{tmp}/c.cameramodel",
                                          "--subpix-eps", "nan"], "finite"),
        "camera: truncated JPEG": camera(["{tmp}/j", "--board", "chessboard:9x6:15mm", "-o", "{tmp}/c.cameramodel"],
                                         "truncated JPEG", truncated_jpeg),
        "camera: no board in images": camera(["{imgs}", "--board", "chessboard:9x6:15mm", "-o",
                                              "{tmp}/c.cameramodel"], "board"),
        "laser: scan capture": other("laser", ["{scan}", "--camera", "{camera}", "-o", "{tmp}/rig.json"],
                                     "laser-calibration capture"),
        "laser: corrupt camera model": other("laser", ["{scan}", "--camera", "{tmp}/bad.cameramodel", "-o",
                                                       "{tmp}/rig.json"], "bad.cameramodel", corrupt_model),
        "laser: existing rig corrupt": other("laser", ["{scan}", "--camera", "{camera}", "-o", "{tmp}/rig.json"],
                                             "not valid JSON", lambda w, c, t: (t / "rig.json").write_text("{")),
        "turntable: base nan": other("turntable", ["{scan}", "--camera", "{camera}", "--rig", "{rig}",
                                                   "--board-base-mm", "nan"], "finite"),
        "turntable: base inf": other("turntable", ["{scan}", "--camera", "{camera}", "--rig", "{rig}",
                                                   "--board-base-mm", "inf"], "finite"),
        "turntable: base huge": other("turntable", ["{scan}", "--camera", "{camera}", "--rig", "{rig}",
                                                    "--board-base-mm", "1e9"], "at most 1000"),
        "turntable: NaN camera model": other("turntable", ["{scan}", "--camera", "{tmp}/nan.cameramodel", "--rig",
                                                           "{rig}"], "intrinsics", nan_model),
        "turntable: camera of another size": other("turntable", ["{scan}", "--camera", "{tmp}/small.cameramodel",
                                                                 "--rig", "{rig}"], "turntable-calibration", small_model),
        "turntable: bad marker layout": other("turntable", ["{scan}", "--camera", "{camera}", "--rig", "{rig}",
                                                            "--marker-layout", "{tmp}/layout.json"],
                                              "turntable-calibration", bad_layout),
        "rig: reject sigma 0": other("rig", ["--laser-capture", "{scan}", "--turntable-capture", "{scan}",
                                             "--camera", "{camera}", "--rig", "{rig}", "--reject-sigma", "0"],
                                     "must be positive"),
        "import: steps 0": other("import", ["--horus", "{tmp}/h.json", "-o", "{tmp}/rig.json",
                                            "--steps-per-revolution", "0"], "must be at least 1"),
        "import: no file": other("import", ["--horus", "{tmp}/h.json", "-o", "{tmp}/rig.json"], "h.json"),
        "import: would replace": other("import", ["--horus", str(REPO / "tests" / "data" / "nope.json"), "-o",
                                                  "{rig}"], "nope.json"),
    }


CALIB = _calib_cases()


@pytest.mark.parametrize("case", list(CALIB))
def test_calibrate_fault(case, world, calib_world, tmp_path, capfd):
    cmd, argv, protected, want_rc, words = CALIB[case](world, calib_world, tmp_path)
    before = snapshot(*protected)
    rc = run_main(cmd, argv)
    expect_one_line(capfd, rc, want_rc, words)
    assert snapshot(*protected) == before


# ---------------------------------------------------------------- acquire and fabscan

def _acquire_cases():
    def case(argv, words, prep=None, rc=2, gone=None):
        def make(world, tmp):
            if prep is not None:
                prep(world, tmp)
            return ["acquire", [a.format(tmp=tmp, scan=world["scan"], result=world["result"]) for a in argv],
                    [world["scan"], world["result"]], rc, words, gone and Path(gone.format(tmp=tmp))]
        return make

    return {
        "degrees 1e12": case(["scan", "--degrees", "1e12", "-o", "{tmp}/c"], "at most 360", gone="{tmp}/c"),
        "degrees -90": case(["scan", "--degrees", "-90", "-o", "{tmp}/c"], "must be positive", gone="{tmp}/c"),
        "degrees nan": case(["scan", "--degrees", "nan", "-o", "{tmp}/c"], "finite", gone="{tmp}/c"),
        "steps 100000": case(["scan", "--preset", "small", "--steps", "100000", "-o", "{tmp}/c"],
                             "more turntable positions", gone="{tmp}/c"),
        "steps 0": case(["scan", "--steps", "0", "-o", "{tmp}/c"], "at least 1", gone="{tmp}/c"),
        "poses 0": case(["camera-calibration", "--poses", "0", "-o", "{tmp}/c"], "at least 1", gone="{tmp}/c"),
        "laser steps junk": case(["scan", "--laser-steps", "a,b", "-o", "{tmp}/c"], "integers", gone="{tmp}/c"),
        "size 0x0": case(["scan", "--size", "0x0", "-o", "{tmp}/c"], "1..16384", gone="{tmp}/c"),
        "bad device": case(["scan", "--device", "usb", "-o", "{tmp}/c"], "sim, serial", gone="{tmp}/c"),
        "serial port missing": case(["scan", "--device", "serial:/dev/ttyNOPE", "-o", "{tmp}/c"], "/dev/ttyNOPE",
                                    gone="{tmp}/c"),
        "scene missing": case(["scan", "--scene", "{tmp}/nope.toml", "-o", "{tmp}/c"], "nope.toml", gone="{tmp}/c"),
        "resume nothing": case(["scan", "--resume", "-o", "{tmp}/c"], "no capture to resume", gone="{tmp}/c"),
        "resume other steps": case(["scan", "--resume", "--steps", "80", "-o", "{scan}"], "its own options"),
        "resume other seed": case(["scan", "--resume", "--seed", "5", "-o", "{scan}"], "its own seed"),
        "resume and overwrite": case(["scan", "--resume", "--overwrite", "-o", "{scan}"], "give one of them"),
        "capture exists": case(["scan", "-o", "{scan}"], "--overwrite"),
        "output is a file": case(["scan", "-o", "{tmp}/f"], "is a file", lambda w, t: (t / "f").write_text("x")),
        "resume calibration kind": case(["laser-calibration", "--resume", "-o", "{scan}"], "not a laser-calibration"),
    }


ACQUIRE = _acquire_cases()


@pytest.mark.parametrize("case", list(ACQUIRE))
def test_acquire_fault(case, world, tmp_path, capfd):
    cmd, argv, protected, want_rc, words, gone = ACQUIRE[case](world, tmp_path)
    before = snapshot(*protected)
    rc = run_main(cmd, argv)
    expect_one_line(capfd, rc, want_rc, words)
    assert snapshot(*protected) == before
    if gone is not None:
        assert not gone.exists(), f"{gone} was left behind"


def test_resume_retakes_a_deleted_frame(world, tmp_path, capfd):
    cap = copy_capture(world["scan"], tmp_path / "cap")
    doc = json.loads((cap / "capture.json").read_text())
    victim = cap / doc["frames"][4]["file"]
    want = victim.read_bytes()
    victim.unlink()
    rc = run_main("acquire", ["scan", "--resume", "-o", str(cap)])
    out, err = capfd.readouterr()
    assert rc == 0, err
    assert f"frames taken (resumed after 4)" in out
    assert victim.read_bytes() == want  # the simulator is deterministic: the same frame again


def _fabscan_cases():
    def bad_ref(world, tmp):
        (tmp / "ref.toml").write_text('format = "fabscan.object/1"\ntype = "truncated_cone"\nheight_mm = "tall"\n')

    return {
        "demo over a capture": (["demo", "--quick", "-o", "{scan}"], "--overwrite", None, None),
        "demo over a reconstruction": (["demo", "--quick", "-o", "{result}"], "--overwrite", None, None),
        "scan bad reference": (["scan", "--preset", "small", "-o", "{tmp}/o", "--reference", "{tmp}/ref.toml"],
                               "ref.toml", bad_ref, "{tmp}/o"),
        "scan no scanner": (["scan", "--device", "serial:/dev/ttyNOPE", "--board", "chessboard:9x6:15mm", "-o",
                             "{tmp}/o"], "/dev/ttyNOPE", None, "{tmp}/o"),
        "scan calibration missing": (["scan", "-o", "{tmp}/o", "--calibration", "{tmp}"], "holds no", None, "{tmp}/o"),
        "scan bad resolution": (["scan", "-o", "{tmp}/o", "--resolution", "ultra"], "resolution", None, "{tmp}/o"),
    }


FABSCAN = _fabscan_cases()


@pytest.mark.parametrize("case", list(FABSCAN))
def test_fabscan_fault(case, world, tmp_path, capfd):
    argv, words, prep, gone = FABSCAN[case]
    if prep is not None:
        prep(world, tmp_path)
    argv = [a.format(tmp=tmp_path, scan=world["scan"], result=world["result"]) for a in argv]
    before = snapshot(world["scan"], world["result"])
    rc = run_main("fabscan", argv)
    expect_one_line(capfd, rc, 2, words)
    assert snapshot(world["scan"], world["result"]) == before
    if gone is not None:
        assert not Path(gone.format(tmp=tmp_path)).exists()


# ---------------------------------------------------------------- killed at random moments

class ForkServer:
    """tests/fault_server.py: runs a command in a forked child; the test may SIGKILL it after ``delay`` s."""

    def __init__(self) -> None:
        env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.p = subprocess.Popen([sys.executable, str(REPO / "tests" / "fault_server.py")], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, text=True, env=env, cwd=REPO)

    def run(self, cmd: str, argv: list[str], delay: float | None = None) -> tuple[int, bool, float]:
        """(exit status or -signal, whether it was killed, seconds it ran)."""
        t0 = time.monotonic()
        self.p.stdin.write(json.dumps({"cmd": cmd, "argv": argv}) + "\n")
        self.p.stdin.flush()
        pid = json.loads(self.p.stdout.readline())["pid"]
        killed = False
        if delay is not None:
            time.sleep(delay)
            try:
                os.kill(pid, signal.SIGKILL)
                killed = True
            except ProcessLookupError:
                pass
        status = json.loads(self.p.stdout.readline())["status"]
        took = time.monotonic() - t0
        if os.WIFSIGNALED(status):
            return -os.WTERMSIG(status), killed, took
        return os.WEXITSTATUS(status), False, took

    def close(self) -> None:
        self.p.stdin.close()
        self.p.wait(timeout=30)


@pytest.fixture(scope="module")
def fork_server():
    s = ForkServer()
    yield s
    s.close()


def _delays(rng: np.random.Generator, n: int, full: float) -> list[float]:
    """Half of them anywhere in the run, half about its end, where the files are published."""
    return [float(rng.uniform(0, full)) if i % 2 else float(rng.uniform(0.7 * full, 1.0 * full))
            for i in range(n)]


def _no_leftovers(folder: Path) -> None:
    left = [p.name for p in folder.iterdir() if p.name.startswith(".") and p.name != ".fabscan.lock"]
    assert not left, f"left behind in {folder}: {left}"


def kill_reconstruct(world, tmp_path, fork_server, n: int, seed: int) -> dict[str, int]:
    from calib.fileformat import recover_folder
    from reconstruct.accuracy import load_scan
    from reconstruct.scan import RESULT_NAMES, check_result

    out = tmp_path / "out"
    tmp_path.mkdir(parents=True, exist_ok=True)
    base = [str(world["scan"]), "--rig", str(world["rig"]), "-o", str(out), "--quiet", "--no-mesh", "--workers", "2"]
    for _ in range(2):  # the second run's time is a run's time (the first one warms the caches)
        rc, _, full = fork_server.run("reconstruct", base + ["--lower-limit", "1"])
        assert rc == 0
    rng = np.random.default_rng(seed)
    seen = {"killed": 0, "finished": 0, "old": 0, "new": 0, "unfinished": 0}
    for i, delay in enumerate(_delays(rng, n, full)):
        limit = ["--lower-limit", "2" if i % 2 == 0 else "1"]
        want_new = 2.0 if i % 2 == 0 else 1.0
        rc, killed, _ = fork_server.run("reconstruct", base + limit, delay)
        assert killed or rc == 0, f"run {i} ended with {rc}"
        seen["killed" if killed else "finished"] += 1
        recover_folder(out)  # what every reader does first: completes a publication the kill interrupted
        names = {p.name for p in out.iterdir() if p.name in RESULT_NAMES}
        if "reconstruct-report.json" not in names:
            # killed between publishing the points and the report: an unfinished run, its points whole
            assert names == {"points.ply"}, names
            assert len(load_scan(out / "points.ply").points) > 100
            seen["unfinished"] += 1
            continue
        report = check_result(out)  # every file the report lists, whole and the one it names
        got = report["filters"]["lower_limit_mm"]
        seen["new" if got == want_new else "old"] += 1
        assert names == {"points.ply", "reconstruct-report.json"}
    rc, _, _ = fork_server.run("reconstruct", base + ["--lower-limit", "1"])
    assert rc == 0
    check_result(out)
    _no_leftovers(out)
    return seen


@pytest.fixture(scope="module")
def laser_captures(world):
    """A small simulated laser-calibration capture, and a copy without one pose's stripes (another result)."""
    from acquire.sim import simulate_capture

    a = world["dir"] / "laser-a"
    if not a.exists():
        simulate_capture("laser-calibration", a, preset="small")
    b = world["dir"] / "laser-b"
    if not b.exists():
        def drop(doc):
            steps = sorted({f["turntable_step"] for f in doc["frames"]})
            doc["frames"] = [f for f in doc["frames"] if not (f["role"] == "laser" and f["turntable_step"] == steps[0])]
        copy_capture(a, b, drop)
    return a, b


def kill_calibrate(world, laser_captures, tmp_path, fork_server, n: int, seed: int) -> dict[str, int]:
    from calib.fileformat import read_image
    from calib.rig import read_rig

    out = tmp_path / "cal"
    out.mkdir(parents=True)
    shutil.copy(world["camera"], out / "camera.cameramodel")

    def argv(cap):
        return ["laser", str(cap), "--camera", str(out / "camera.cameramodel"), "-o", str(out / "rig.json")]

    for _ in range(2):
        rc, _, full = fork_server.run("calibrate", argv(laser_captures[0]))
        assert rc == 0
    rng = np.random.default_rng(seed)
    seen = {"killed": 0, "finished": 0}
    for i, delay in enumerate(_delays(rng, n, full)):
        rc, killed, _ = fork_server.run("calibrate", argv(laser_captures[i % 2]), delay)
        assert killed or rc == 0, f"run {i} ended with {rc}"
        seen["killed" if killed else "finished"] += 1
        rig = read_rig(out / "rig.json")  # completes a publication the kill interrupted
        report = json.loads((out / "laser-report.json").read_text())
        for las in rig.lasers:  # the report and the rig are of one run
            assert np.allclose(report["lasers"][str(las.id)]["plane"], las.plane, atol=1e-12, rtol=0)
        read_image(out / "laser-report.png")
    rc, _, _ = fork_server.run("calibrate", argv(laser_captures[0]))  # the next run removes a killed one's files
    assert rc == 0
    _no_leftovers(out)
    return seen


@pytest.fixture(scope="module")
def tiny_scan(world):
    """A scan of three turntable positions: a run short enough to be killed many times."""
    from acquire.sim import simulate_capture

    d = world["dir"] / "tiny"
    if not d.exists():
        simulate_capture("scan", d, preset="small", scan_positions=3)
    return {**world, "scan": d}


def test_kill_reconstruct_at_random_moments(tiny_scan, tmp_path, fork_server):
    seen = kill_reconstruct(tiny_scan, tmp_path, fork_server, n=8, seed=1)
    assert seen["killed"] >= 3 and seen["old"] + seen["new"] + seen["unfinished"] == 8


def test_kill_calibrate_at_random_moments(world, laser_captures, tmp_path, fork_server):
    seen = kill_calibrate(world, laser_captures, tmp_path, fork_server, n=4, seed=2)
    assert seen["killed"] >= 2


@pytest.mark.slow
def test_kill_reconstruct_and_calibrate_many_times(tiny_scan, laser_captures, tmp_path, fork_server):
    a = kill_reconstruct(tiny_scan, tmp_path / "r", fork_server, n=60, seed=11)
    b = kill_calibrate(tiny_scan, laser_captures, tmp_path / "c", fork_server, n=50, seed=12)
    print(f"reconstruct: {a}; calibrate laser: {b}")
    assert a["killed"] + b["killed"] >= 50, (a, b)
