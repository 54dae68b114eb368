"""Simulator speed: frames/s for the bunny scene at 1280x960, and each capture kind's time (small preset).

    uv run python bench/bench_sim.py [--frames 12] [--no-captures]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from acquire.sim import simulate_capture
from acquire.sim.render import Renderer, SimState
from acquire.sim.scene import load_scene

REPO = Path(__file__).resolve().parents[1]
KINDS = ("scan", "camera-calibration", "laser-calibration", "turntable-calibration")


def bench_frames(scene_path: Path, steps: int) -> None:
    t0 = time.perf_counter()
    scene = load_scene(scene_path)
    r = Renderer(scene)
    setup = time.perf_counter() - t0
    w, h = scene.image_size
    print(f"{scene.name} {w}x{h}: setup (lens rays, BVH) {setup:.2f} s")
    rng = np.random.default_rng(0)
    first, per_step, all_frames = [], [], []
    for k in range(steps):
        st = SimState(turntable_step=37 * k + 1, laser_steps=(0,), lasers_on=(False,), light=0)
        t = time.perf_counter()
        r.render(st, rng)  # background: pays for the geometry pass
        t1 = time.perf_counter()
        st.lasers_on = (True,)
        r.render(st, rng)
        st.lasers_on, st.light = (False,), 200
        r.render(st, rng)
        t2 = time.perf_counter()
        first.append(t1 - t)
        per_step.append(t2 - t)
        all_frames.append((t2 - t) / 3)
    print(f"  first frame of a turntable step (geometry + shading): {np.median(first):.3f} s median")
    print(f"  background + laser + texture per step: {np.median(per_step):.3f} s median")
    print(f"  => {1.0 / np.median(all_frames):.1f} frames/s ({np.median(all_frames):.3f} s/frame)")


def bench_captures() -> None:
    tmp = Path(tempfile.mkdtemp(prefix="bench_sim_"))
    try:
        for kind in KINDS:
            t = time.perf_counter()
            s = simulate_capture(kind, tmp / kind, preset="small")
            dt = time.perf_counter() - t
            print(f"  {kind:22s} {s.frames_total:4d} frames  {dt:6.1f} s  ({s.frames_total / dt:.1f} frames/s)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=8, help="turntable steps to time (3 frames each)")
    p.add_argument("--no-captures", action="store_true")
    a = p.parse_args()
    bunny = REPO / "datasets" / "scenes" / "bunny.toml"
    bench_frames(bunny, a.frames)
    if not a.no_captures:
        print("small preset captures (cone scene), including PNG writing and truth/:")
        bench_captures()


if __name__ == "__main__":
    main()
