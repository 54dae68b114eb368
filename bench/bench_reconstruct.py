"""Reconstruction: speed and peak memory of a 400-step scan, and accuracy against the simulated truth.

Run: uv run python bench/bench_reconstruct.py [--skip-accuracy] [--workers N] [--two-lasers] [--colour]

First, colour frames as a webcam gives them (800 BGR PNGs, the simulator's colour mode with its noise): ours
against the Horus method (threshold, blur, centroid; one thread, as Horus runs) on the same frames in the
same run, with the ratio and both clouds' RMS from the true cone (``--colour``: only that).

Captures are simulated once and cached under $FABSCAN_BENCH_CACHE (default /tmp/fabscan-bench), never in
the repository: the cone at the full preset, 400 steps, no texture (800 PNG frames, 1280x960; minutes to
make), and the bunny at 200 steps. Each reconstruction runs in its own process (``--child``); its peak
memory is that process's maxrss plus its own children's (a process pool), from resource.getrusage.
Points time = the streaming stage (decode + extract + triangulate, all frames); meshing = filter +
normals + Poisson + clip + check. Accuracy: points' RMS distance to the true surface (analytic cone,
the bunny's mesh), the mesh's mean distance (20k surface samples above 3 mm: the bottom cap is the
table plane, where the tilted cone's base is not), watertightness, volume against the true volume.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
CACHE = Path(os.environ.get("FABSCAN_BENCH_CACHE", "/tmp/fabscan-bench"))
CAPTURES = {
    "cone-full-400": dict(scene=REPO / "datasets" / "scenes" / "cone.toml", scan_positions=400, texture=False),
    "cone-full-400-colour": dict(scene=REPO / "datasets" / "scenes" / "cone.toml", scan_positions=400, texture=False,
                                 laser_frames="colour"),
    "bunny-full-200": dict(scene=REPO / "datasets" / "scenes" / "bunny.toml", scan_positions=200, texture=False),
    "bunny-two-lasers-200": dict(scene=REPO / "datasets" / "scenes" / "bunny-two-lasers.toml", scan_positions=200,
                                 texture=False),
}


def capture(name: str) -> Path:
    """The cached capture, simulated (or resumed) if missing or incomplete."""
    from acquire.sim import simulate_capture

    out = CACHE / name
    done = out / ".complete"
    if not done.exists():
        opts = dict(CAPTURES[name])
        print(f"simulating {name} into {out} (minutes) ...", flush=True)
        t = time.perf_counter()
        simulate_capture("scan", out, scene=opts.pop("scene"), preset="full", seed=0,
                         resume=(out / "capture.json").exists(), **opts)
        done.write_text(f"{time.perf_counter() - t:.0f} s\n")
    return out


def child(cap: str, rig: str, out: str, parallel: str, workers: int, mesh: bool) -> None:
    from reconstruct.scan import ReconstructOptions, reconstruct_capture

    opts = ReconstructOptions(parallel=parallel, workers=workers, mesh=mesh, progress=False)
    t = time.perf_counter()
    res = reconstruct_capture(cap, rig, out, opts)
    wall = time.perf_counter() - t
    self_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    print(json.dumps({"wall": wall, "seconds": res.report["seconds"], "counts": res.report["counts"],
                      "mesh": res.report["mesh"], "maxrss_mb": (self_kb + kids_kb) / 1024.0,
                      "points": str(res.points_path), "mesh_path": str(res.mesh_path)}))


def horus_child(cap: str, rig: str) -> None:
    """The Horus method on the same frames, one thread as Horus runs it: cv2.imread of every laser and
    background frame, its threshold-blur-centroid segmentation (bench/horus_baseline.py), and the same
    ray-plane triangulation as ours (no sigma); prints its wall time and points (turntable frame) as JSON."""
    import cv2

    from acquire.capture import read_capture
    from calib.rig import read_rig
    from horus_baseline import horus_laser_line
    from reconstruct.triangulate import Triangulator

    cv2.setNumThreads(1)
    capture = read_capture(cap)
    tri = Triangulator(read_rig(rig), with_sigma=False)
    t = time.perf_counter()
    pts = []
    for lf, bf in capture.laser_pairs():
        laser = cv2.imread(str(capture.path / lf.file), cv2.IMREAD_UNCHANGED)
        background = cv2.imread(str(capture.path / bf.file), cv2.IMREAD_UNCHANGED)
        rows, cols = horus_laser_line(laser, background)
        pts.append(tri.triangulate(np.c_[cols, rows.astype(float)], lf.laser, lf.laser_step, lf.turntable_step).positions)
    wall = time.perf_counter() - t
    p = np.concatenate(pts)
    p = p[p[:, 2] >= 0.5]  # Horus's lower limit
    out = Path(rig).parent.parent / "horus-points.npy"
    np.save(out, p)
    print(json.dumps({"wall": wall, "points": str(out), "count": len(p)}))


def run_child(cap: Path, rig: Path, out: Path, parallel: str, workers: int, mesh: bool = True) -> dict:
    cmd = [sys.executable, __file__, "--child", str(cap), str(rig), str(out), parallel, str(workers),
           "1" if mesh else "0"]
    t = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"child failed: {p.stderr.strip()[-2000:]}")
    r = json.loads(p.stdout.strip().splitlines()[-1])
    r["process_wall"] = time.perf_counter() - t
    return r


def decode_floor(cap: Path, workers: int, sample: int = 40) -> dict:
    """PNG decoding alone: ms per frame on one thread (cv2.imread, IMREAD_UNCHANGED as the scan reads), and
    the floor it puts under the points stage: frames x ms / workers (perfect scaling, nothing else done)."""
    import cv2

    cv2.setNumThreads(1)
    files = sorted((cap / "frames").glob("*.png"))
    pick = files[:: max(1, len(files) // sample)][:sample]
    for f in pick[:2]:
        cv2.imread(str(f), cv2.IMREAD_UNCHANGED)  # warm the page cache
    t = time.perf_counter()
    for f in pick:
        cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
    ms = (time.perf_counter() - t) / len(pick) * 1e3
    return {"frames": len(files), "ms_per_frame": ms, "floor_s": len(files) * ms / 1e3 / workers}


def accuracy(cap: Path, r: dict) -> dict:
    import trimesh

    from acquire.sim.objects import load_object, object_mesh, surface_distance

    doc = json.loads((cap / "truth" / "object.json").read_text())
    obj = load_object(doc["object"]["source"])
    R, t = np.array(doc["R_table_object"]), np.array(doc["t_table_object"])
    omesh = None if obj.type != "mesh" else object_mesh(obj)
    p = np.asarray(trimesh.load(r["points"]).vertices, dtype=float)
    d = surface_distance(obj, (p - t) @ R, omesh)
    out = {"points": len(p), "rms": float(np.sqrt(np.mean(d**2))), "median": float(np.median(d)),
           "p99": float(np.percentile(d, 99))}
    if r["mesh_path"] not in (None, "None"):
        m = trimesh.load(r["mesh_path"])
        s, _ = trimesh.sample.sample_surface(m, 20000, seed=0)
        s = s[s[:, 2] > 3.0]
        dm = surface_distance(obj, (s - t) @ R, omesh)
        true_vol = trimesh.load(cap / "truth" / "object.ply").volume
        out.update({"mesh_mean": float(dm.mean()), "mesh_p95": float(np.percentile(dm, 95)),
                    "watertight": bool(m.is_watertight), "volume_err": float(m.volume / true_vol - 1.0),
                    "mesh_ok": r["mesh"].get("ok")})
    return out


def colour_vs_horus(console, workers: int) -> None:
    """Points from 800 colour frames as a webcam gives them (the simulator's BGR frames with its noise),
    ours (``workers`` threads, no mesh) against the Horus method (one thread) in the same run, and both
    against the true cone."""
    from acquire.sim.objects import load_object, surface_distance

    cap = capture("cone-full-400-colour")
    rig = cap / "truth" / "rig.json"
    ours = run_child(cap, rig, CACHE / "out" / "colour", "thread", workers, mesh=False)
    p = subprocess.run([sys.executable, __file__, "--horus-child", str(cap), str(rig)], capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"horus child failed: {p.stderr.strip()[-2000:]}")
    horus = json.loads(p.stdout.strip().splitlines()[-1])
    doc = json.loads((cap / "truth" / "object.json").read_text())
    obj = load_object(doc["object"]["source"])
    R, t = np.array(doc["R_table_object"]), np.array(doc["t_table_object"])
    import trimesh

    ours_p = np.asarray(trimesh.load(ours["points"]).vertices, dtype=float)
    rms = {name: float(np.sqrt(np.mean(surface_distance(obj, (q - t) @ R) ** 2)))
           for name, q in (("ours", ours_p), ("horus", np.load(horus["points"])))}
    ws = ours["seconds"]["triangulate_wall"]
    console.print(f"800 colour frames 1280x960 (BGR PNG, {sum(f.stat().st_size for f in (cap / 'frames').glob('*.png')) / 1e9:.2f} GB): "
                  f"ours {ws:.1f} s for the points ({workers} threads; {ours['wall']:.1f} s the whole run without "
                  f"mesh), {ours['counts']['kept']:,} points, {rms['ours']:.4f} mm RMS from the true cone; the Horus "
                  f"method {horus['wall']:.1f} s (one thread), {horus['count']:,} points, {rms['horus']:.4f} mm RMS: "
                  f"ours {horus['wall'] / ws:.2f}x as fast")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--child", nargs=6, metavar=("CAP", "RIG", "OUT", "PARALLEL", "WORKERS", "MESH"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--skip-accuracy", action="store_true")
    ap.add_argument("--two-lasers", action="store_true",
                    help="also the bunny with a second laser (datasets/scenes/bunny-two-lasers.toml; minutes to simulate)")
    ap.add_argument("--horus-child", nargs=2, metavar=("CAP", "RIG"), help=argparse.SUPPRESS)
    ap.add_argument("--colour", action="store_true",
                    help="only the colour webcam-like frames: ours against the Horus method on the same 800 BGR PNGs")
    args = ap.parse_args()
    if args.child:
        c = args.child
        child(c[0], c[1], c[2], c[3], int(c[4]), c[5] == "1")
        return
    if args.horus_child:
        horus_child(*args.horus_child)
        return
    from rich.console import Console
    from rich.table import Table

    console = Console(width=150)
    console.print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} (shared)")
    colour_vs_horus(console, args.workers)
    if args.colour:
        return
    cone = capture("cone-full-400")
    rig = cone / "truth" / "rig.json"
    runs = {}
    tab = Table(title="400-step 1280x960 scan (800 PNG frames), true rig")
    for col in ("run", "points s", "frames/s", "decode+extract+tri CPU s", "meshing s", "total s",
                "peak MB", "points"):
        tab.add_column(col, justify="right")
    for parallel, workers in (("thread", args.workers), ("process", args.workers), ("thread", 1)):
        key = f"{parallel} x{workers}"
        r = run_child(cone, rig, CACHE / "out" / key.replace(" ", ""), parallel, workers)
        runs[key] = r
        s = r["seconds"]
        cpu = s["decode_cpu"] + s["extract_cpu"] + s["triangulate_cpu"]
        meshing = s["filter"] + s["normals"] + s.get("mesh", 0.0)
        tab.add_row(key, f"{s['triangulate_wall']:.1f}", f"{r['counts']['laser_frames'] * 2 / s['triangulate_wall']:.0f}",
                    f"{cpu:.1f}", f"{meshing:.1f}", f"{s['total']:.1f}", f"{r['maxrss_mb']:.0f}",
                    f"{r['counts']['kept']:,}")
    console.print(tab)
    floor = decode_floor(cone, args.workers)
    console.print(f"PNG decoding alone (one thread, load average {os.getloadavg()[0]:.1f}): "
                  f"{floor['ms_per_frame']:.1f} ms per frame -> {floor['frames']} frames x "
                  f"{floor['ms_per_frame']:.1f} ms / {args.workers} cores = {floor['floor_s']:.1f} s, "
                  "the floor of the points stage with perfect scaling and no extraction.")
    console.print("frames/s counts every decoded PNG (a laser and a background frame per step); CPU s is the "
                  "sum over workers of wall time inside decode/extract/triangulate (it includes waiting for a "
                  "core on a shared machine).")
    if args.skip_accuracy:
        return
    acc = Table(title="accuracy against the simulated truth (true rig)")
    for col in ("scan", "points", "points RMS mm", "median", "p99", "mesh mean mm", "mesh p95", "watertight",
                "mesh check", "volume err"):
        acc.add_column(col, justify="right")
    best = min(runs.values(), key=lambda r: r["seconds"]["triangulate_wall"])
    rows = [("cone 400 steps", cone, best)]
    bunny = capture("bunny-full-200")
    rows.append(("bunny 200 steps", bunny, run_child(bunny, bunny / "truth" / "rig.json", CACHE / "out" / "bunny",
                                                      "thread", args.workers)))
    if args.two_lasers:
        two = capture("bunny-two-lasers-200")
        rows.append(("bunny, two lasers", two, run_child(two, two / "truth" / "rig.json", CACHE / "out" / "bunny2",
                                                         "thread", args.workers)))
    for name, cap, r in rows:
        a = accuracy(cap, r)
        acc.add_row(name, f"{a['points']:,}", f"{a['rms']:.4f}", f"{a['median']:.4f}", f"{a['p99']:.3f}",
                    f"{a.get('mesh_mean', float('nan')):.4f}", f"{a.get('mesh_p95', float('nan')):.3f}",
                    str(a.get("watertight")), "OK" if a.get("mesh_ok") else "FAILED", f"{a.get('volume_err', 0):+.2%}")
    console.print(acc)


if __name__ == "__main__":
    main()
