"""Live reconstruction: the points of a scan made while it is taken are the offline ones, a resumed scan
too, and a frame that cannot be read stops the scan in one line with the points so far kept."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from acquire import cli as acquire_cli
from acquire.sim import simulate_capture
from calib.errors import FabScanError
from reconstruct.live import LiveFeeder
from reconstruct.scan import ReconstructOptions, reconstruct_capture

OPTS = dict(workers=2, mesh=False, progress=False)


@pytest.fixture(scope="module")
def rig(tmp_path_factory) -> Path:
    """The default scene's true rig (any capture's truth holds it)."""
    out = tmp_path_factory.mktemp("rig") / "cap"
    simulate_capture("scan", out, preset="small", scan_positions=2, texture=False)
    return out / "truth" / "rig.json"


def _same_points(a, b) -> None:
    assert len(a.cloud) == len(b.cloud) > 1000
    np.testing.assert_array_equal(a.cloud.positions, b.cloud.positions)
    np.testing.assert_array_equal(a.cloud.frame, b.cloud.frame)
    np.testing.assert_array_equal(a.cloud.colors, b.cloud.colors)


def test_live_gives_the_offline_points(rig, tmp_path):
    feed = LiveFeeder(tmp_path / "cap", rig, tmp_path / "live", ReconstructOptions(**OPTS))
    simulate_capture("scan", tmp_path / "cap", preset="small", seed=4, scan_positions=20, on_image=feed)
    assert feed.points > 1000  # triangulated while the capture ran
    so_far, colours = feed.reconstruction.points_so_far(max_points=500)
    assert len(so_far) == 500 and colours.shape == (500, 3)
    live = feed.reconstruction.finish()
    offline = reconstruct_capture(tmp_path / "cap", rig, tmp_path / "offline", ReconstructOptions(**OPTS))
    _same_points(live, offline)
    assert live.report["counts"]["live"] is True and live.report["counts"]["partial"] is False
    assert (tmp_path / "live" / "points.ply").read_bytes() == (tmp_path / "offline" / "points.ply").read_bytes()


def test_a_resumed_live_scan_reads_the_earlier_frames(rig, tmp_path):
    cap = tmp_path / "cap"
    simulate_capture("scan", cap, preset="small", seed=4, scan_positions=20, stop_after=25)
    feed = LiveFeeder(cap, rig, tmp_path / "live", ReconstructOptions(**OPTS))
    simulate_capture("scan", cap, preset="small", seed=4, scan_positions=20, resume=True, on_image=feed)
    live = feed.reconstruction.finish()
    offline = reconstruct_capture(cap, rig, tmp_path / "offline", ReconstructOptions(**OPTS))
    _same_points(live, offline)


def test_an_unreadable_frame_stops_the_scan_and_keeps_the_points(rig, tmp_path, capsys):
    cap = tmp_path / "cap"
    assert acquire_cli.main(["scan", "--device", "sim", "--preset", "small", "--steps", "20", "-o", str(cap)]) == 0
    doc = json.loads((cap / "capture.json").read_text())
    # the capture is resumed for its last positions: an earlier frame is broken on disk
    broken = cap / doc["frames"][10]["file"]
    broken.write_bytes(b"not a png")
    doc["frames"] = doc["frames"][:45]
    (cap / "capture.json").write_text(json.dumps(doc))
    capsys.readouterr()
    rc = acquire_cli.main(["scan", "--device", "sim", "-o", str(cap), "--resume", "--rig", str(rig),
                           "--reconstruct", str(tmp_path / "live")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert broken.name in err and "--resume" in err and "(partial)" in err, err
    report = json.loads((tmp_path / "live" / "reconstruct-report.json").read_text())
    assert report["counts"]["partial"] is True and report["counts"]["kept"] > 100
    # the capture is still valid and resumable once the frame is mended
    from acquire.capture import read_capture

    assert len(read_capture(cap).frames) >= 45


def test_reconstruct_without_a_rig_is_refused(tmp_path, capsys):
    rc = acquire_cli.main(["scan", "--device", "sim", "--preset", "small", "-o", str(tmp_path / "cap"),
                           "--reconstruct", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "--rig" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "cap").exists()


def test_live_refuses_process_workers(rig, tmp_path):
    simulate_capture("scan", tmp_path / "cap", preset="small", scan_positions=2, texture=False)
    from reconstruct.live import LiveReconstruction

    with pytest.raises(FabScanError, match="threads"):
        LiveReconstruction(tmp_path / "cap", rig, tmp_path / "out", ReconstructOptions(parallel="process"))
