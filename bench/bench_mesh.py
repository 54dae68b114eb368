"""Meshing bench: watertight meshes of noisy turntable scans, measured against the true solids.

Three objects stand on the table (turntable frame, mm): the truncated cone (R 40 → 20, h 60), a ridged
cylinder (R 30 ± 2, 12 ridges, h 70) and a blob (a star-shaped body cut flat at z = 0 and z = 60). The
scanner sees only their sides: ~450k points, Gaussian noise sigma 0.1 mm along the normal, nothing
below the lower limit (0.5 mm), plus table points and scattered outliers that the filter must remove.
Each method runs in its own fresh process (spawn) so its peak memory (peak resident set above the
resident set once the libraries and the points are loaded) is its own.

Two simulated scans follow (``bunny`` and ``cone400``): the cached captures of bench/bench_reconstruct.py
($FABSCAN_BENCH_CACHE/bunny-full-200, 200 steps, and cone-full-400, 400 steps, 1280x960; simulated there
if missing), reconstructed once with their true rigs (truth/rig.json) into points (filtered, PCA normals
away from the axis: ~61k and ~170k points, with the dimmed rows reconstruct meshes), and meshed by the methods below with and without the camera
viewpoints. Distances are to the true mesh (truth/object.ply, turntable frame) over mesh samples above
z = 3 mm (the bottom cap is the table plane, where the bunny's underside and the tilted cone's base are
not), Hausdorff both ways over that band; "seen mean" is the mean over mesh samples within 1 mm of a
scanned point, and "seen" that share of the area. The bunny's true mesh has five small holes in its
underside, so its volume (the reference of "vol err") is approximate.

Run: ``uv run python bench/bench_mesh.py [--points 450000] [--objects cone,ridged,blob,bunny,cone400] [--quick]``
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

import manifold3d  # noqa: E402
import trimesh  # noqa: E402

from reconstruct.mesh import (  # noqa: E402
    check_mesh, clip_to_height, largest_body, mesh_turntable_scan, poisson_depth_for, poisson_reconstruct)
from reconstruct.pointcloud import PointCloud, estimate_normals, filter_scan  # noqa: E402

SIGMA = 0.1
LOWER_LIMIT = 0.5


# ---------------------------------------------------------------- true solids (fine meshes)


def _mesh_of(m: manifold3d.Manifold) -> trimesh.Trimesh:
    out = m.to_mesh64()
    return trimesh.Trimesh(np.array(out.vert_properties[:, :3]), np.array(out.tri_verts, dtype=np.int64),
                           process=False)


def truth_cone() -> trimesh.Trimesh:
    return _mesh_of(manifold3d.Manifold.cylinder(60.0, 40.0, 20.0, circular_segments=1440))


def truth_ridged() -> trimesh.Trimesh:
    t = np.linspace(0, 2 * np.pi, 2880, endpoint=False)
    r = 30.0 + 2.0 * np.cos(12 * t)
    return _mesh_of(manifold3d.CrossSection([np.c_[r * np.cos(t), r * np.sin(t)]]).extrude(70.0))


def truth_blob() -> trimesh.Trimesh:
    s = trimesh.creation.icosphere(subdivisions=7)
    d = s.vertices
    th, ph = np.arccos(np.clip(d[:, 2], -1, 1)), np.arctan2(d[:, 1], d[:, 0])
    r = 35.0 * (1 + 0.12 * np.sin(3 * ph) * np.sin(th) ** 2 + 0.10 * np.cos(2 * th) + 0.05 * np.cos(5 * ph) * np.sin(th))
    v = d * r[:, None] + [0.0, 0.0, 28.0]
    m = manifold3d.Manifold(manifold3d.Mesh64(vert_properties=np.array(v, order="C"),
                                              tri_verts=np.array(s.faces, dtype=np.uint64, order="C")))
    return _mesh_of(m.trim_by_plane((0, 0, 1), 0.0).trim_by_plane((0, 0, -1), -60.0))


OBJECTS: dict[str, Callable[[], trimesh.Trimesh]] = {"cone": truth_cone, "ridged": truth_ridged, "blob": truth_blob}


def scan_of(truth: trimesh.Trimesh, n: int, rng: np.random.Generator) -> PointCloud:
    """Noisy points on the sides of `truth` (caps unseen), plus table points and outliers (mm)."""
    fn = truth.face_normals
    z = truth.triangles_center[:, 2]
    side = ~((np.abs(fn[:, 2]) > 0.999) & ((z < 1e-6) | (z > truth.bounds[1, 2] - 1e-6)))
    lateral = trimesh.Trimesh(truth.vertices, truth.faces[side], process=False)
    p, fi = trimesh.sample.sample_surface(lateral, n, seed=int(rng.integers(1 << 31)))
    p = p + rng.normal(0.0, SIGMA, (n, 1)) * lateral.face_normals[fi]
    p = p[p[:, 2] >= 0.0]
    table = np.c_[rng.uniform(-90, 90, (n // 20, 2)), rng.normal(0.0, SIGMA, n // 20)]
    stray = rng.uniform([-70, -70, 1], [70, 70, 80], (n // 500, 3))
    pts = np.r_[p, table, stray]
    return PointCloud(pts, sigma=np.full(len(pts), SIGMA))


def truth_samples(truth: trimesh.Trimesh, n: int = 1_000_000) -> tuple[cKDTree, np.ndarray, np.ndarray]:
    p, fi = trimesh.sample.sample_surface(truth, n, seed=7)
    return cKDTree(p), p, truth.face_normals[fi]


HAUSDORFF_CAP = 25.0  # mm: beyond this a k-d tree query is slow (many equidistant samples) and says little


def point_to_surface(q: np.ndarray, tree: cKDTree, pts: np.ndarray, nrm: np.ndarray) -> np.ndarray:
    """Distance (mm) from q to a densely sampled surface: point-to-plane at the nearest sample; points
    farther than HAUSDORFF_CAP from every sample get the cap (a lower bound)."""
    dist, i = tree.query(q, k=1, workers=-1, distance_upper_bound=HAUSDORFF_CAP)
    far = ~np.isfinite(dist)
    i[far] = 0
    d = np.abs(np.einsum("ij,ij->i", q - pts[i], nrm[i]))
    d[far] = HAUSDORFF_CAP
    return d


# ---------------------------------------------------------------- methods


def _psr(cloud, depth, boundary="Neumann"):
    import gpytoolbox

    v, f = gpytoolbox.point_cloud_to_mesh(cloud.positions, cloud.normals, psr_depth=depth,
                                          psr_screening_weight=10.0, psr_outer_boundary_type=boundary)
    return np.asarray(v), np.asarray(f, dtype=np.int64)


def m_psr_raw(cloud, depth, viewpoints=None):
    return _psr(cloud, depth)


def m_psr_dirichlet_clip(cloud, depth, viewpoints=None):
    v, f = largest_body(*_psr(cloud, depth, "Dirichlet"))
    return clip_to_height(v, f, 0.0, cloud.positions[:, 2].max())


def m_psr_table_points_clip(cloud, depth, viewpoints=None):
    """Rig knowledge the other way: add synthetic points (normal -z) on the table inside the footprint."""
    from scipy import ndimage

    p = cloud.positions
    band = p[p[:, 2] < p[:, 2].min() + 1.0, :2]
    cell = 1.0
    lo = band.min(0) - 3
    ij = np.floor((band - lo) / cell).astype(int)
    mask = np.zeros(ij.max(0) + 4, bool)
    mask[ij[:, 0], ij[:, 1]] = True
    mask = ndimage.binary_fill_holes(ndimage.binary_closing(mask, iterations=2))
    sp = 0.2
    gx, gy = np.meshgrid(np.arange(lo[0], lo[0] + mask.shape[0], sp), np.arange(lo[1], lo[1] + mask.shape[1], sp),
                         indexing="ij")
    g = np.c_[gx.ravel(), gy.ravel()]
    inside = mask[tuple(np.clip(((g - lo) // cell).astype(int), 0, np.array(mask.shape) - 1).T)]
    g = g[inside]
    d, _ = cKDTree(band).query(g)
    g = g[d > 2 * sp]
    cap = PointCloud(np.r_[p, np.c_[g, np.zeros(len(g))]],
                     normals=np.r_[cloud.normals, np.tile([0.0, 0.0, -1.0], (len(g), 1))])
    v, f = largest_body(*_psr(cap, depth))
    return clip_to_height(v, f, 0.0, p[:, 2].max())


def m_ours(cloud, depth, viewpoints=None, screening=None):
    kw = {} if screening is None else {"screening_weight": screening}
    m = mesh_turntable_scan(cloud, depth=depth, viewpoints=viewpoints, **kw)
    return m.vertices, m.faces


def m_previous(cloud, depth, viewpoints=None):
    """The default before the viewpoints: normals as estimated (away from the axis), screening 10."""
    return m_ours(cloud, depth, None, 10.0)


def m_camera_s10(cloud, depth, viewpoints=None):
    return m_ours(cloud, depth, viewpoints, 10.0)


def m_camera_s1(cloud, depth, viewpoints=None):
    return m_ours(cloud, depth, viewpoints, 1.0)


def m_axis_s025(cloud, depth, viewpoints=None):
    return m_ours(cloud, depth, None, 0.25)


# (label, method, depth; None = auto); the scans run SCAN_METHODS, the solids METHODS
METHODS = [
    ("gpytoolbox PSR d9, raw", m_psr_raw, 9),
    ("PSR d9 Dirichlet + clip", m_psr_dirichlet_clip, 9),
    ("PSR d9 + table points + clip", m_psr_table_points_clip, 9),
    ("previous: PSR d8 s10 + clip", m_previous, 8),
    ("PSR d9 s10 + clip", m_previous, 9),
    ("PSR d9 s1 + clip", m_camera_s1, 9),
    ("ours: PSR d8 s0.25 + clip", m_ours, 8),
    ("ours: PSR d10 s0.25 + clip", m_ours, 10),
    ("ours: auto depth (default)", m_ours, None),
]
SCAN_METHODS = [
    ("previous: axis normals d8 s10", m_previous, 8),
    ("axis normals d9 s10", m_previous, 9),
    ("axis normals d9 s0.25", m_axis_s025, 9),
    ("camera normals d8 s10", m_camera_s10, 8),
    ("camera normals d9 s10", m_camera_s10, 9),
    ("camera normals d9 s1", m_camera_s1, 9),
    ("ours: camera d8 s0.25", m_ours, 8),
    ("ours: camera d10 s0.25", m_ours, 10),
    ("ours: auto depth (default)", m_ours, None),
]


# ---------------------------------------------------------------- measuring


def _status(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key):
            return int(line.split()[1])  # kB
    return 0


def _run_child(conn, fn, cloud, depth, viewpoints):
    import gpytoolbox  # noqa: F401  (imported before the baseline, like the libraries above)

    base = _status("VmRSS:")
    t = time.perf_counter()
    try:
        v, f = fn(cloud, depth, viewpoints)
        err = None
    except Exception as e:  # a failed method is a row of the table, not the end of the bench
        v, f, err = None, None, f"{type(e).__name__}: {e}"
    dt = time.perf_counter() - t
    conn.send((v, f, dt, (_status("VmHWM:") - base) / 1024.0, err))
    conn.close()


def run_method(fn, cloud, depth, viewpoints=None):
    ctx = mp.get_context("spawn")  # a fresh interpreter: no freed-but-resident heap of the parent to reuse
    a, b = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_run_child, args=(b, fn, cloud, depth, viewpoints))
    proc.start()
    b.close()  # so that recv() fails instead of waiting forever if the child dies
    try:
        out = a.recv()
    except EOFError:
        out = (None, None, float("nan"), float("nan"), f"child process died (exit code {proc.exitcode})")
    proc.join()
    if out[4] and "died" in out[4]:
        out = out[:4] + (f"child process died (exit code {proc.exitcode})",)
    return out


def measure(v, f, truth_volume, tsamp, truth_pts_for_h, z_min=None):
    """Check, volume error %, and mesh-to-truth distances (mm; over mesh samples above `z_min` if given)."""
    chk = check_mesh(v, f)
    tm = trimesh.Trimesh(v, f, process=False)
    q, _ = trimesh.sample.sample_surface(tm, 100_000, seed=3)
    if z_min is not None:
        q = q[q[:, 2] > z_min]
    d = point_to_surface(q, *tsamp)
    # Hausdorff: also from the truth to the mesh (the mesh sampled densely, point-to-plane)
    mp_, fi = trimesh.sample.sample_surface(tm, 400_000, seed=4)
    back = point_to_surface(truth_pts_for_h, cKDTree(mp_), mp_, tm.face_normals[fi])
    return chk, {"vol": 100.0 * (chk.volume_mm3 / truth_volume - 1.0), "mean": d.mean(),
                 "rms": np.sqrt((d**2).mean()), "haus": max(d.max(), back.max())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=450_000)
    ap.add_argument("--objects", default="cone,ridged,blob,bunny,cone400")
    ap.add_argument("--quick", action="store_true", help="only the default method")
    args = ap.parse_args()
    methods = [m for m in METHODS if m[2] is None] if args.quick else METHODS
    rng = np.random.default_rng(2024)
    head = (f"{'object':<7} {'method':<32} {'time s':>7} {'peak MB':>8} {'watert.':>7} {'winding':>7} "
            f"{'bnd.edges':>9} {'bodies':>6} {'genus':>5} {'vol err %':>9} {'mean mm':>8} {'RMS mm':>7} {'Haus. mm':>8}"
            f" {'seen':>5} {'seen mean':>9}")
    print(head)
    print("-" * len(head))
    for name in args.objects.split(","):
        if name in SCANS:
            bench_scan(name, [m for m in SCAN_METHODS if m[2] is None] if args.quick else SCAN_METHODS)
            continue
        truth = OBJECTS[name]()
        raw = scan_of(truth, args.points, rng)
        t = time.perf_counter()
        cloud = filter_scan(raw, lower_limit_mm=LOWER_LIMIT, roi_radius_mm=100, roi_height_mm=150)
        t_filter = time.perf_counter() - t
        t = time.perf_counter()
        cloud = estimate_normals(cloud)
        t_normals = time.perf_counter() - t
        tsamp = truth_samples(truth)
        hpts = tsamp[1][:: max(1, len(tsamp[1]) // 100_000)]
        print(f"{name:<7} {len(raw)} raw points -> {len(cloud)} after filtering ({t_filter:.1f} s), "
              f"normals {t_normals:.1f} s; auto depth {poisson_depth_for(cloud.positions, SIGMA)}; "
              f"true volume {truth.volume:.0f} mm³")
        for label, fn, depth in methods:
            v, f, dt, peak, err = run_method(fn, cloud, depth)
            if err:
                print(f"{name:<7} {label:<32} {dt:7.2f} {peak:8.0f}  failed: {err}")
                continue
            chk, s = measure(v, f, truth.volume, tsamp, hpts)
            _row(name, label, dt, peak, chk, s)
    return 0


def _row(name, label, dt, peak, chk, s, tail=""):
    print(f"{name:<7} {label:<32} {dt:7.2f} {peak:8.0f} {chk.watertight!s:>7} {chk.winding_consistent!s:>7} "
          f"{chk.boundary_edges:>9} {chk.n_bodies:>6} {chk.genus!s:>5} {s['vol']:>+9.2f} {s['mean']:>8.3f} "
          f"{s['rms']:>7.3f} {('>=' if s['haus'] >= HAUSDORFF_CAP else '') + format(s['haus'], '.2f'):>8}{tail}",
          flush=True)


SCANS = {"bunny": "bunny-full-200", "cone400": "cone-full-400"}


def bench_scan(name: str, methods) -> None:
    """A simulated scan (bench_reconstruct's cached capture): points from the pipeline with the true rig,
    meshed by each method; distances over the mesh above the table band."""
    import json
    import os

    from bench_reconstruct import CACHE, capture

    from calib.rig import read_rig
    from reconstruct.mesh import camera_viewpoints
    from reconstruct.scan import ReconstructOptions, open_scan, reconstruct_capture

    cap = capture(SCANS[name])
    rig = cap / "truth" / "rig.json"
    out = CACHE / "out" / f"{name}-points"
    t = time.perf_counter()
    res = reconstruct_capture(cap, rig, out, ReconstructOptions(mesh=False, progress=False,
                                                                workers=os.cpu_count() or 1))
    t_points = time.perf_counter() - t
    cloud = res.meshed_cloud  # what reconstruct meshes (the points file leaves out the dimmed rows)
    steps = np.array([f.turntable_step for f in open_scan(cap, rig).capture.frames])
    viewpoints = camera_viewpoints(read_rig(rig).turntable, steps[cloud.frame])
    truth = trimesh.load(cap / "truth" / "object.ply", process=False)   # turntable frame, mm
    doc = json.loads((cap / "truth" / "object.json").read_text())
    assert doc["frame"].startswith("turntable frame"), doc["frame"]
    band = 3.0                                    # mm: above the table, as bench_reconstruct measures
    p, fi = trimesh.sample.sample_surface(truth, 1_000_000, seed=7)
    tsamp = (cKDTree(p), p, truth.face_normals[fi])
    hpts = p[p[:, 2] > band][::10]
    seen_tree = cKDTree(cloud.positions)
    print(f"{name:<7} {len(cloud)} points from {cap.name} ({t_points:.1f} s, points only), "
          f"auto depth {poisson_depth_for(cloud.positions)}; true volume ~{abs(truth.volume):.0f} mm³; "
          f"distances over mesh samples above z = {band} mm; last columns: seen share, seen mean mm")
    for label, fn, depth in methods:
        v, f, dt, peak, err = run_method(fn, cloud, depth, viewpoints)
        if err:
            print(f"{name:<7} {label:<32} {dt:7.2f} {peak:8.0f}  failed: {err}")
            continue
        chk, s = measure(v, f, abs(truth.volume), tsamp, hpts, z_min=band)
        q, _ = trimesh.sample.sample_surface(trimesh.Trimesh(v, f, process=False), 100_000, seed=3)
        q = q[q[:, 2] > band]
        seen = seen_tree.query(q, distance_upper_bound=1.0)[0] < 1.0
        d_seen = point_to_surface(q[seen], *tsamp)
        _row(name, label, dt, peak, chk, s, f" {seen.mean():>5.2f} {d_seen.mean():>9.3f}")


if __name__ == "__main__":
    raise SystemExit(main())
