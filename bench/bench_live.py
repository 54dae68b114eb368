"""A live scan at the camera's pace: how soon after the last frame the points are ready, and the memory.

A capture made once by the simulator is replayed into :class:`reconstruct.live.LiveReconstruction` at the
pace of a real camera (default 30 frames/s): each frame is read from disk (what the camera would deliver) and
handed over at its time, as ``acquire scan --rig`` does while it writes the capture. Prints the time from the
last frame to the points file (and to the whole result, mesh included), whether the workers kept up (the
largest lag of the feed behind its schedule), and the process's peak memory.

Run: ``uv run python bench/bench_live.py [--fps 30] [--capture DIR] [--rig RIG] [--mesh]`` (default capture: the
400-step 1280x960 cone of bench/bench_reconstruct.py, cached under $FABSCAN_BENCH_CACHE; default rig its true one).
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--capture", type=Path, default=None)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--mesh", action="store_true", help="also mesh (the points are published first)")
    ap.add_argument("--rig", type=Path, default=None,
                    help="rig file (default: the capture's truth/rig.json, which has no uncertainty block: no "
                         "per-point sigma and no surface-scatter stage; a calibrated rig of the same scene has both)")
    a = ap.parse_args()
    from acquire.capture import read_capture, read_image
    from reconstruct.live import LiveReconstruction
    from reconstruct.scan import ReconstructOptions

    if a.capture is None:
        from bench_reconstruct import capture

        a.capture = capture("cone-full-400")
    cap = read_capture(a.capture)
    rig = a.rig or a.capture / "truth" / "rig.json"
    out = Path(os.environ.get("FABSCAN_BENCH_CACHE", "/tmp/fabscan-bench")) / "out" / "live"
    opts = ReconstructOptions(workers=a.workers, mesh=a.mesh, progress=False)
    live = LiveReconstruction(a.capture, rig, out, opts)
    period = 1.0 / a.fps
    t0 = time.perf_counter()
    lag = 0.0
    for i, f in enumerate(cap.frames):
        img = read_image(cap.path / f.file)  # what the camera hands over
        due = t0 + i * period
        now = time.perf_counter()
        if now < due:
            time.sleep(due - now)
        else:
            lag = max(lag, now - due)
        live.add(f, img)
    t_last = time.perf_counter()
    res = live.finish()
    t_end = time.perf_counter()
    s = res.report["seconds"]
    # finish: the last unit and the capture's checks, then reconstruct's own stages from its start
    after_points = (t_end - t_last - s["total"]) + s["points_ready"]
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}; {len(cap.frames)} frames "
          f"{cap.image_size[0]}x{cap.image_size[1]} at {a.fps:.0f} fps ({len(cap.frames) * period:.1f} s of camera)")
    print(f"workers kept up: largest lag behind the camera {lag:.2f} s")
    print(f"points ready {after_points:.2f} s after the last frame "
          f"(filters {s['filter']:.2f}, table {s['table']:.2f}, normals {s['normals']:.2f}, "
          f"surface scatter {s.get('surface_scatter', 0.0):.2f}, write {s['write_points']:.2f} s); "
          f"{len(res.cloud):,} points; whole result {t_end - t_last:.2f} s after it"
          + (f" (mesh {s.get('mesh', 0.0):.2f} s)" if a.mesh else ""))
    print(f"peak memory {peak:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
