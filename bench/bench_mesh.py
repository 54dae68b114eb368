"""Meshing bench: the range-grid mesher (default) against screened Poisson, on simulated scans, measured
against the simulator's truth.

Scans (simulated once and cached under $FABSCAN_BENCH_CACHE, default /tmp/fabscan-bench, as in
bench/bench_reconstruct.py; minutes each the first time): the tilted cone at 400 steps (``cone400``),
the Stanford bunny (``bunny``) and the fandisk (``fandisk``) at 200 steps, all 1280x960. Each is
reconstructed once with its true rig (truth/rig.json) into the cloud `reconstruct` meshes (filtered,
normals turned to their cameras, the dimmed rows of a laser shadow's penumbra kept); then each mesher
runs on it in its own fresh process (spawn), so its time and peak memory (peak resident set above the
resident set once the cloud is loaded) are its own. 2 shared cores.

Time: wall seconds, and the process's CPU seconds (threads summed; on a shared machine the wall time
includes waiting for a core). Figures, all in mm against the true surface (truth/object.ply, turntable frame), 60 000 area samples:
- ``RMS``/``mean``/``P95``: mesh samples to the truth (unsigned), the whole surface;
- ``Haus.``: Hausdorff distance, both ways (60 000 samples of each surface);
- ``seen``: the share of the mesh's area within 1 mm of a measured point and ``seen mean`` there (what
  the scan saw; the rest is what one pose cannot see);
- ``filled``: the share of the mesh's area the mesher reports as filled (patches; Poisson: unknown);
- cone: the dimensions fitted to the mesh (reconstruct.accuracy, nominal 40 / 20 / 80), their largest
  error, and the mean over the mesh's measured part against the true cone;
- fandisk: ``rounded``, how far from a seen sharp edge of the truth (dihedral > 30 degrees) the mesh
  still departs from it by more than twice its own typical error elsewhere (the width of the rounding),
  against two stripe gaps (step angle x median distance of the points from the axis).

Run: ``uv run python bench/bench_mesh.py [--objects cone400,bunny,fandisk] [--meshers range,poisson]``.
The bunny and the fandisk need ../shared/data (or $FABSCAN_SHARED_DATA) for their meshes.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

import trimesh  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

import bench_reconstruct  # noqa: E402

SCANS = {"cone400": "cone-full-400", "bunny": "bunny-full-200", "fandisk": "fandisk-full-200"}
bench_reconstruct.CAPTURES.setdefault(
    "fandisk-full-200", dict(scene=REPO / "datasets" / "scenes" / "fandisk.toml", scan_positions=200, texture=False))
SAMPLES = 60_000
SEEN_MM = 1.0
EDGE_DEG = 30.0


def _scene_with_data(scene: Path) -> Path:
    """The scene, or a copy of it and its object whose mesh path points at $FABSCAN_SHARED_DATA (or
    ../shared/data) when the relative path of the checkout does not resolve (a git worktree)."""
    import tomllib

    doc = tomllib.loads(scene.read_text())
    obj_path = (scene.parent / doc["object"]["file"]).resolve()
    obj = tomllib.loads(obj_path.read_text())
    if obj.get("type") != "mesh" or (obj_path.parent / obj["path"]).exists():
        return scene
    shared = Path(os.environ.get("FABSCAN_SHARED_DATA", REPO.parent / "shared" / "data"))
    mesh = shared / "meshes" / Path(obj["path"]).name
    if not mesh.exists():
        raise SystemExit(f"{scene.name}: its mesh {obj['path']} is not there; set FABSCAN_SHARED_DATA")
    out = bench_reconstruct.CACHE / "scenes"
    (out / "objects").mkdir(parents=True, exist_ok=True)
    (out / "scenes").mkdir(parents=True, exist_ok=True)
    (out / "objects" / obj_path.name).write_text(
        "\n".join(f'path = "{mesh}"' if ln.startswith("path") else ln for ln in obj_path.read_text().splitlines()))
    text = scene.read_text().replace(doc["object"]["file"], f"../objects/{obj_path.name}")
    (out / "scenes" / scene.name).write_text(text)
    return out / "scenes" / scene.name


# ---------------------------------------------------------------- meshers, each in its own process


def _status(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key):
            return int(line.split()[1])  # kB
    return 0


def _mesh_child(conn, mesher: str, cloud, steps, laser_steps, spr, cams) -> None:
    import gpytoolbox  # noqa: F401  (imported before the baseline, like the libraries above)

    from reconstruct.mesh import mesh_turntable_scan
    from reconstruct.range_mesh import mesh_range_grid

    base = _status("VmRSS:")
    t = time.perf_counter()
    cpu = time.process_time()
    try:
        if mesher == "range":
            m = mesh_range_grid(cloud, steps, spr, frame_laser_step=laser_steps, camera_centres=cams)
            extra = {"measured": m.measured_area_mm2, "filled": m.filled_area_mm2, "filled_faces": m.filled,
                     "holes": len(m.holes), "seconds": m.seconds}
        else:
            m = mesh_turntable_scan(cloud)
            extra = {"measured": None, "filled": None, "filled_faces": None, "holes": None, "seconds": m.seconds}
        out = (m.vertices, m.faces, m.check, extra, None)
    except Exception as e:  # a failed mesher is a row of the table, not the end of the bench
        out = (None, None, None, None, f"{type(e).__name__}: {e}")
    dt = time.perf_counter() - t
    out[3]["cpu_s"] = time.process_time() - cpu if out[3] is not None else float("nan")
    conn.send(out + (dt, (_status("VmHWM:") - base) / 1024.0))
    conn.close()


def run_mesher(mesher: str, *args):
    ctx = mp.get_context("spawn")
    a, b = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_mesh_child, args=(b, mesher, *args))
    proc.start()
    b.close()
    try:
        out = a.recv()
    except EOFError:
        out = (None, None, None, None, f"child process died (exit code {proc.exitcode})", float("nan"), float("nan"))
    proc.join()
    return out


# ---------------------------------------------------------------- measuring


def _sharp_edge_points(truth: trimesh.Trimesh, step_mm: float = 0.1) -> np.ndarray:
    """Points every ``step_mm`` along the truth's sharp edges (faces meeting at more than EDGE_DEG)."""
    sharp = truth.face_adjacency_angles > math.radians(EDGE_DEG)
    e = truth.face_adjacency_edges[sharp]
    a, b = truth.vertices[e[:, 0]], truth.vertices[e[:, 1]]
    n = np.maximum(np.ceil(np.linalg.norm(b - a, axis=1) / step_mm).astype(int), 1)
    t = np.concatenate([np.arange(k) / k for k in n])
    idx = np.repeat(np.arange(len(e)), n)
    return a[idx] + t[:, None] * (b - a)[idx]


def rounding_width(samples: np.ndarray, dist: np.ndarray, seen: np.ndarray, edges: np.ndarray,
                   points: np.ndarray) -> float:
    """How far (mm) from a seen sharp edge the mesh departs from the truth by more than twice its median
    error away from the edges (+0.02 mm): the largest 0.25 mm band of edge distance whose median error
    exceeds that, up to 10 mm (0 when none does)."""
    seen_edges = edges[cKDTree(points).query(edges, distance_upper_bound=SEEN_MM)[0] < SEEN_MM]
    if len(seen_edges) == 0:
        return float("nan")
    d_edge = cKDTree(seen_edges).query(samples[seen])[0]
    err = dist[seen]
    base = float(np.median(err[d_edge > 5.0])) if np.any(d_edge > 5.0) else float(np.median(err))
    limit = 2 * base + 0.02
    width = 0.0
    for lo in np.arange(0.0, 10.0, 0.25):
        band = (d_edge >= lo) & (d_edge < lo + 0.25)
        if band.sum() >= 20 and np.median(err[band]) > limit:
            width = lo + 0.25
    return width


def measure(name: str, cap: Path, v: np.ndarray, f: np.ndarray, filled: np.ndarray | None, cloud_pts: np.ndarray,
            truth: trimesh.Trimesh) -> dict:
    from acquire.sim.objects import mesh_distance

    tm = trimesh.Trimesh(v, f, process=False)
    s, fi = trimesh.sample.sample_surface(tm, SAMPLES, seed=3)
    d = mesh_distance(truth, s)
    ts, _ = trimesh.sample.sample_surface(truth, SAMPLES, seed=4)
    back = mesh_distance(tm, ts)
    seen = cKDTree(cloud_pts).query(s, distance_upper_bound=SEEN_MM)[0] < SEEN_MM
    out = {"mean": d.mean(), "rms": float(np.sqrt(np.mean(d * d))), "p95": float(np.percentile(d, 95)),
           "haus": float(max(d.max(), back.max())), "seen": float(seen.mean()), "seen_mean": float(d[seen].mean()),
           "measured_mean": float(d[~filled[fi]].mean()) if filled is not None else float("nan")}
    if name == "cone400":
        import tempfile

        from reconstruct.accuracy import accuracy_report, load_scan, load_truth

        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "mesh.ply"
            tm.export(str(path))
            rep = accuracy_report(load_scan(path), REPO / "datasets" / "objects" / "cone.toml",
                                  truth=load_truth(cap / "truth"))
        errs = {dc.name: dc.error for dc in rep.dimensions if dc.error is not None and dc.name.endswith("_mm")}
        out["dims"] = errs
    if name == "fandisk":
        out["rounded"] = rounding_width(s, d, seen, _sharp_edge_points(truth), cloud_pts)
    return out


def bench_scan(name: str, meshers: list[str]) -> None:
    from calib.rig import read_rig
    from reconstruct.mesh import camera_viewpoints
    from reconstruct.scan import ReconstructOptions, open_scan, reconstruct_capture, stripe_gap_mm

    spec = bench_reconstruct.CAPTURES[SCANS[name]]
    spec["scene"] = _scene_with_data(Path(spec["scene"]))
    cap = bench_reconstruct.capture(SCANS[name])
    rig = cap / "truth" / "rig.json"
    t = time.perf_counter()
    res = reconstruct_capture(cap, rig, bench_reconstruct.CACHE / "out" / f"{name}-points",
                              ReconstructOptions(mesh=False, progress=False, workers=os.cpu_count() or 1))
    t_points = time.perf_counter() - t
    cloud = res.meshed_cloud
    scan = open_scan(cap, rig)
    frames = scan.capture.frames
    steps = np.array([f.turntable_step for f in frames], np.int64)
    laser_steps = np.array([f.laser_step or 0 for f in frames], np.int64)
    spr = read_rig(rig).turntable.steps_per_revolution
    cams = camera_viewpoints(read_rig(rig).turntable, steps)
    truth = trimesh.load(cap / "truth" / "object.ply", process=False)
    doc = json.loads((cap / "truth" / "object.json").read_text())
    assert doc["frame"].startswith("turntable frame"), doc["frame"]
    from acquire.sim.objects import mesh_distance

    dp = mesh_distance(truth, cloud.positions)
    gap = stripe_gap_mm(cloud, scan)
    print(f"{name}: {len(cloud):,} points ({len(res.cloud):,} in points.ply) from {cap.name} in {t_points:.0f} s; "
          f"points RMS {np.sqrt(np.mean(dp**2)):.4f} mm, mean {dp.mean():.4f} mm; stripe gap {gap:.2f} mm")
    for mesher in meshers:
        v, f, chk, extra, err, dt, peak = run_mesher(mesher, cloud, steps, laser_steps, spr, cams)
        if err:
            print(f"  {mesher:<8} failed after {dt:.1f} s: {err}")
            continue
        r = measure(name, cap, v, f, extra["filled_faces"], cloud.positions, truth)
        filled = "—" if extra["filled"] is None else f"{100 * extra['filled'] / (extra['filled'] + extra['measured']):.1f}%"
        line = (f"  {mesher:<8} {dt:6.2f} s (CPU {extra['cpu_s']:.2f} s) {peak:6.0f} MB  "
                f"{'OK' if chk.ok else 'NOT OK'} genus {chk.genus}  "
                f"RMS {r['rms']:.4f} mean {r['mean']:.4f} P95 {r['p95']:.3f} "
                f"Haus. {r['haus']:.3f}  seen {100 * r['seen']:.0f}% mean {r['seen_mean']:.4f}  filled {filled}")
        if not math.isnan(r["measured_mean"]):
            line += f"  measured part mean {r['measured_mean']:.4f}"
        if "dims" in r:
            line += "  dims " + ", ".join(f"{k[:-3]} {e:+.3f}" for k, e in r["dims"].items())
        if "rounded" in r:
            line += f"  rounded {r['rounded']:.2f} mm (2 gaps {2 * gap:.2f})"
        print(line, flush=True)
        if mesher == "range" and extra["seconds"]:
            print("           range mesher stages (s): " + ", ".join(f"{k} {v:.2f}" for k, v in extra["seconds"].items()))
        if not chk.ok:
            print(f"           {chk.summary()}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", default="cone400,bunny,fandisk", help="comma-separated: " + ", ".join(SCANS))
    ap.add_argument("--meshers", default="range,poisson", help="comma-separated: range, poisson")
    args = ap.parse_args()
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} (shared); cache "
          f"{bench_reconstruct.CACHE}")
    for name in args.objects.split(","):
        if name not in SCANS:
            raise SystemExit(f"unknown object '{name}' (one of {', '.join(SCANS)})")
        bench_scan(name, args.meshers.split(","))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
