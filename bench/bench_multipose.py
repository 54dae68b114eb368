"""Several poses of one object: registration against the simulated truth, the merged mesh, honesty, speed.

Run: uv run python bench/bench_multipose.py [--preset small|full] [--steps N] [--seeds N] [--skip-seeds]

The Stanford bunny (../shared/data/meshes; the bench stops with a message without it) is scanned by the
simulator in three poses — upright, on its back (turned 90° about the object's x axis), on its side
(90° about y) — with the true rig plus an uncertainty block (so that every point has a σ), reconstructed,
and merged with ``reconstruct merge``'s library (:func:`reconstruct.merge.merge_scans`). Printed:

- per pose: the registration's error against the truth (the true object-to-turntable transforms of the
  captures' ``truth/object.json``): RMS over the object's true vertices (mm) and the rotation's angle,
  with the overlap, the fit ratio and the σ it predicts;
- the 2-pose (upright + back) and 3-pose merged meshes: mean distance from the true surface to the mesh
  (the whole surface, 200k samples) and from the mesh to the true surface, the Hausdorff distance both
  ways, watertight, genus; the share of the true surface within 1 mm of a merged point;
- over ``--seeds`` seeds (the back pose's yaw and place on the table changed per seed, so that the views
  differ, and the sensor noise): observed vs predicted registration error, their ratio (honest: 1; the
  target is within x1.5);
- speed: registration + merge of 2 x 200k points (the true surfaces sampled, noise 0.05 mm, each pose
  without its underside), and the mesh of their union, on this machine.

Captures are cached under $FABSCAN_BENCH_CACHE (default /tmp/fabscan-bench)/multipose, never in the repository.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
CACHE = Path(os.environ.get("FABSCAN_BENCH_CACHE", "/tmp/fabscan-bench")) / "multipose"
SHARED = Path(os.environ.get("FABSCAN_SHARED_DATA", REPO.parent / "shared" / "data"))
if not SHARED.is_dir():
    SHARED = Path("/work/shared/data")
BUNNY_MESH = SHARED / "meshes" / "stanford-bunny.obj"
POSES = {"upright": ([1.0, 0.0, 0.0], 0.0), "back": ([1.0, 0.0, 0.0], -90.0), "side": ([0.0, 1.0, 0.0], 90.0),
         "upside": ([1.0, 0.0, 0.0], 180.0)}


def scene_file(name: str, axis, deg: float, yaw: float = 30.0, offset=(3.0, 2.0), base: Path | None = None) -> Path:
    """A bunny scene (datasets/scenes/bunny.toml's scanner) with the object in a pose; written to the cache."""
    base = base or CACHE
    base.mkdir(parents=True, exist_ok=True)
    obj = base / "bunny-object.toml"
    obj.write_text('format = "fabscan.object/1"\nname = "stanford bunny"\ntype = "mesh"\n'
                   f'path = "{BUNNY_MESH}"\nscale = 520.0\nup = "+y"\nalbedo = [0.80, 0.70, 0.55]\n')
    text = (REPO / "datasets" / "scenes" / "bunny.toml").read_text()
    head = text[: text.index("[object]")]
    body = (f'[object]\nfile = "{obj}"\noffset_mm = [{offset[0]}, {offset[1]}]\nyaw_deg = {yaw}\n'
            f"pose_axis = [{axis[0]}, {axis[1]}, {axis[2]}]\npose_deg = {deg}\n")
    path = base / f"scene-{name}.toml"
    path.write_text(head + body)
    return path


def uncertain_rig(capture: Path) -> Path:
    """The capture's true rig with a laser uncertainty block (plane covariance, stripe noise 0.1 px)."""
    from calib.rig import read_rig, write_rig

    path = capture / "truth" / "rig-uncertain.json"
    if path.is_file():
        return path
    rig = read_rig(capture / "truth" / "rig.json")
    n = rig.lasers[0].plane[:3]
    T = np.linalg.svd(np.eye(3) - np.outer(n, n))[0][:, :2]
    B = np.zeros((4, 3))
    B[:3, :2] = T * 2e-4
    B[3, 2] = 0.03
    rig.uncertainty = {"lasers": {str(las.id): {"plane_cov": (B @ B.T).tolist(), "axis_direction_cov": None,
                                                "axis_point_cov": (np.eye(3) * 0.05**2).tolist(),
                                                "stripe_sigma_px": 0.1} for las in rig.lasers}}
    write_rig(path, rig)
    return path


def scanned(name: str, scene: Path, preset: str, steps: int, seed: int, rig: Path | None = None) -> Path:
    """The cached reconstruct output of a simulated scan (captured and reconstructed when missing)."""
    from acquire.sim import simulate_capture
    from reconstruct.scan import ReconstructOptions, reconstruct_capture

    cap = CACHE / f"cap-{name}"
    rec = CACHE / f"rec-{name}"
    if not (cap / ".complete").is_file():
        simulate_capture("scan", cap, scene=scene, preset=preset, seed=seed, scan_positions=steps, overwrite=True)
        (cap / ".complete").write_text("")
    if not (rec / "reconstruct-report.json").is_file():
        reconstruct_capture(cap, rig or uncertain_rig(cap), rec, ReconstructOptions(mesh=False, progress=False))
    return rec


def truth_T(capture: Path) -> tuple[np.ndarray, np.ndarray]:
    doc = json.loads((capture / "truth" / "object.json").read_text())
    return np.array(doc["R_table_object"]), np.array(doc["t_table_object"])


def true_transform(cap_target: Path, cap_source: Path) -> tuple[np.ndarray, np.ndarray]:
    """x_target = R x_source + t from the two captures' object poses."""
    Rt, tt = truth_T(cap_target)
    Rs, ts = truth_T(cap_source)
    R = Rt @ Rs.T
    return R, tt - R @ ts


def truth_vertices(capture: Path) -> np.ndarray:
    import trimesh

    return np.asarray(trimesh.load(str(capture / "truth" / "object.ply"), process=False).vertices)


_FRAME_ERRORS: dict[str, tuple[np.ndarray, np.ndarray]] = {}


def frame_error(capture: Path, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rigid motion ``x_true = C x`` (R 3x3, t mm) that lays a scan's reconstructed points (its turntable
    frame) best on its own true surface (truth/object.ply): point-to-plane Gauss-Newton over the points within
    0.5 mm. What of the reconstruction's error looks like a motion of the whole scan (a rig error, an
    extraction bias shared by every stripe): no registration of two scans can see it, the truth does."""
    import gpytoolbox
    import trimesh

    from reconstruct.register import _exp_so3

    key = str(capture)
    if key in _FRAME_ERRORS:
        return _FRAME_ERRORS[key]
    truth = trimesh.load(str(capture / "truth" / "object.ply"), process=False)
    V = np.asarray(truth.vertices, float)
    F = np.asarray(truth.faces, np.int32)
    R, t = np.eye(3), np.zeros(3)
    for _ in range(8):
        x = np.ascontiguousarray(points @ R.T + t)
        _, fi, bc = gpytoolbox.squared_distance(x, V, F, use_cpp=True)
        fi = np.asarray(fi).reshape(-1)
        q = np.einsum("ij,ijk->ik", bc, V[F[fi]])
        n = truth.face_normals[fi]
        r = np.einsum("ij,ij->i", x - q, n)
        ok = np.abs(r) < 0.5
        c = x[ok].mean(axis=0)
        J = np.hstack([np.cross(x[ok] - c, n[ok]), n[ok]])
        d = -np.linalg.lstsq(J, r[ok], rcond=None)[0]
        dR = _exp_so3(d[:3])
        R, t = dR @ R, dR @ (t - c) + c + d[3:]
    _FRAME_ERRORS[key] = (R, t)
    return R, t


def registration_error(reg, cap_target: Path, cap_source: Path, target_points: np.ndarray | None = None,
                       source_points: np.ndarray | None = None) -> dict[str, float]:
    """The registration against the truth (``rms_mm``, ``deg``: RMS over the source's true vertices) and, given
    the two scans' points, against the scans' own frames (``own_mm``, ``own_deg``: the truth with each scan's
    :func:`frame_error` applied, ``x_target = C_t⁻¹ T C_s x_source``: what a registration of these two scans
    can reach), each scan's frame error (``frame_*_mm``), and the error the registration predicts."""
    from reconstruct.register import point_displacement_rms, predicted_displacement_rms, rotation_angle_deg

    R, t = true_transform(cap_target, cap_source)
    v = truth_vertices(cap_source)
    out = {"rms_mm": point_displacement_rms(reg.R_target_source, reg.t_target_source, R, t, v),
           "deg": rotation_angle_deg(reg.R_target_source @ R.T),
           "pred_mm": predicted_displacement_rms(reg.covariance, reg.centre_mm, v @ R.T + t)}
    if target_points is not None and source_points is not None:
        Ra, ta = frame_error(cap_target, target_points)
        Rb, tb = frame_error(cap_source, source_points)
        Ro = Ra.T @ R @ Rb
        to = Ra.T @ (R @ tb + t - ta)
        vt = truth_vertices(cap_target)
        out.update({"own_mm": point_displacement_rms(reg.R_target_source, reg.t_target_source, Ro, to, v),
                    "own_deg": rotation_angle_deg(reg.R_target_source @ Ro.T),
                    "frame_target_mm": point_displacement_rms(Ra, ta, np.eye(3), np.zeros(3), vt),
                    "frame_target_deg": rotation_angle_deg(Ra),
                    "frame_source_mm": point_displacement_rms(Rb, tb, np.eye(3), np.zeros(3), v),
                    "frame_source_deg": rotation_angle_deg(Rb)})
    return out


def surface_distances(vertices, faces, cap_ref: Path, points: np.ndarray) -> dict[str, float]:
    """Mesh against the true surface of the reference pose (mm), and the true surface's coverage by points."""
    import trimesh
    from scipy.spatial import cKDTree

    truth = trimesh.load(str(cap_ref / "truth" / "object.ply"), process=False)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    ts, tf = trimesh.sample.sample_surface(truth, 200_000, seed=1)
    ms, mf = trimesh.sample.sample_surface(mesh, 200_000, seed=2)
    tn, mn = truth.face_normals[tf], mesh.face_normals[mf]

    def to(q, pts, nrm):
        d, i = cKDTree(pts).query(q, k=1, workers=-1)
        plane = np.abs(np.einsum("ij,ij->i", q - pts[i], nrm[i]))
        return np.where(d < 0.5, plane, d)  # point-to-plane near a sample, else the distance itself

    t2m = to(ts, ms, mn)
    m2t = to(ms, ts, tn)
    d_pts, _ = cKDTree(points).query(ts, k=1, workers=-1)
    seen = d_pts <= 1.0
    # the truth is open: holes in the bunny's base, which a watertight mesh closes; a mesh sample over one
    # is as far from the truth as from the hole's rim
    rim = hole_rims(truth)
    d_rim = cKDTree(rim).query(ms, k=1, workers=-1)[0] if len(rim) else np.full(len(ms), np.inf)
    over_hole = d_rim <= m2t + 0.5
    return {"truth_to_mesh_mean": float(t2m.mean()), "mesh_to_truth_mean": float(m2t.mean()),
            "hausdorff_truth_to_mesh": float(t2m.max()), "hausdorff_mesh_to_truth": float(m2t.max()),
            "p99_truth_to_mesh": float(np.percentile(t2m, 99)),
            "covered_1mm": float(np.mean(seen)),
            "seen_mean": float(t2m[seen].mean()), "seen_max": float(t2m[seen].max()),
            "unseen_mean": float(t2m[~seen].mean()) if (~seen).any() else 0.0,
            "mesh_to_truth_max_off_holes": float(m2t[~over_hole].max()),
            "mesh_over_holes_share": float(np.mean(over_hole & (m2t > 0.5)))}


def hole_rims(mesh) -> np.ndarray:
    """The vertices (M,3) on the open boundary of a mesh (edges of one face): the rims of its holes."""
    e, count = np.unique(mesh.edges_sorted, axis=0, return_counts=True)
    return np.asarray(mesh.vertices)[np.unique(e[count == 1])]


def holes(mesh) -> list[float]:
    """The open holes of a mesh: each one's largest extent (mm), largest first."""
    import networkx as nx

    e, count = np.unique(mesh.edges_sorted, axis=0, return_counts=True)
    g = nx.Graph()
    g.add_edges_from(e[count == 1].tolist())
    v = np.asarray(mesh.vertices)
    return sorted((float(np.ptp(v[list(c)], axis=0).max()) for c in nx.connected_components(g)), reverse=True)


def scannable(caps: list[Path], ref: Path, samples: int = 30_000, sheet_mm: float = 0.6) -> dict[str, float]:
    """What the scanner could have seen at all, over several poses (ray casts against the true mesh, embree):
    a sample of the true surface (reference pose's frame) counts when, at some laser frame of some pose, it
    lies within ``sheet_mm`` of the laser plane, above the 1 mm lower limit, with nothing of the object between
    it and the camera nor between it and the laser. Returns the shares, also at min(cos to the camera, cos to
    the laser) above 0.2 and 0.3 (grazing light and view are lost by any extractor). An upper bound of the
    coverage whatever the reconstruction does; with few steps the sheet misses samples between its
    positions far from the axis (an underestimate there)."""
    import trimesh

    from acquire.capture import read_capture
    from acquire.sim.scene import load_scene
    from calib.rig import read_rig

    truth_ref = trimesh.load(str(ref / "truth" / "object.ply"), process=False)
    S_ref, fi = trimesh.sample.sample_surface(truth_ref, samples, seed=0)
    N_ref = truth_ref.face_normals[fi]
    best = np.zeros(len(S_ref))
    for capd in caps:
        cap = read_capture(capd)
        rig = read_rig(capd / "truth" / "rig.json")
        scene = load_scene(cap.device["scene"], preset=cap.device.get("preset", "full"))
        tt = rig.turntable
        R, t = true_transform(ref, capd)
        S = (S_ref - t) @ R  # the samples in this pose's turntable frame
        normal = N_ref @ R
        rays = trimesh.ray.ray_pyembree.RayMeshIntersector(trimesh.load(capd / "truth" / "object.ply", process=False))

        def unblocked(p: np.ndarray, origin: np.ndarray) -> np.ndarray:
            d = origin - p
            d /= np.linalg.norm(d, axis=1)[:, None]
            return ~rays.intersects_any(p + 5e-3 * d, d)

        for lf, _ in cap.laser_pairs():
            k = lf.turntable_step
            src = scene.lasers[[x.laser.id for x in scene.lasers].index(lf.laser)]
            plane = rig.laser(lf.laser).plane_at_step(lf.laser_step)
            n, d = plane[:3], plane[3]
            u = np.cross(n, [1.0, 0.0, 0.0])
            u /= np.linalg.norm(u)
            v = np.cross(n, u)
            Q = tt.camera_to_object(np.array([d * n, d * n + 100 * u, d * n + 100 * v]), k)
            no = np.cross(Q[1] - Q[0], Q[2] - Q[0])
            no /= np.linalg.norm(no)
            idx = np.flatnonzero((np.abs((S - Q[0]) @ no) < sheet_mm) & (S[:, 2] > 1.0))
            if idx.size == 0:
                continue
            cam = tt.camera_to_object(np.zeros((1, 3)), k)[0]
            source = tt.camera_to_object(src.source_at_step(lf.laser_step)[None], k)[0]
            ok = unblocked(S[idx], cam) & unblocked(S[idx], source)
            to_c, to_l = cam - S[idx], source - S[idx]
            cc = np.abs(np.einsum("ij,ij->i", to_c / np.linalg.norm(to_c, axis=1)[:, None], normal[idx]))
            cl = np.abs(np.einsum("ij,ij->i", to_l / np.linalg.norm(to_l, axis=1)[:, None], normal[idx]))
            best[idx] = np.maximum(best[idx], np.where(ok, np.maximum(np.minimum(cc, cl), 1e-6), 0.0))
    return {"any": float(np.mean(best > 0)), "cos_0.2": float(np.mean(best > 0.2)),
            "cos_0.3": float(np.mean(best > 0.3))}


def bench_poses(preset: str, steps: int) -> None:
    import trimesh

    from reconstruct.merge import MergeOptions, merge_scans, read_points

    recs, caps, points = {}, {}, {}
    for name, (axis, deg) in POSES.items():
        t = time.perf_counter()
        key = f"{name}-{preset}-{steps}"
        recs[name] = scanned(key, scene_file(key, axis, deg), preset, steps, seed=0)
        caps[name] = CACHE / f"cap-{key}"
        points[name] = read_points(recs[name] / "points.ply").positions
        R, t_ = frame_error(caps[name], points[name])
        from reconstruct.register import point_displacement_rms, rotation_angle_deg

        fe = point_displacement_rms(R, t_, np.eye(3), np.zeros(3), truth_vertices(caps[name]))
        print(f"  {name:8s} {len(points[name]):8,} points ({time.perf_counter() - t:.0f} s to scan/reconstruct or "
              f"read); its own frame error (its points rigidly fitted to its true surface) {fe:.4f} mm RMS over the "
              f"object, {rotation_angle_deg(R):.4f}°")
    truth = trimesh.load(str(caps["upright"] / "truth" / "object.ply"), process=False)
    h = holes(truth)
    print(f"  the true bunny is open: {len(h)} holes in its base, {', '.join(f'{x:.1f}' for x in h)} mm across "
          "(a watertight mesh closes them)")
    for label, names in (("2 poses (upright + back)", ["upright", "back"]),
                         ("3 poses (upright + back + side)", ["upright", "back", "side"]),
                         ("3 poses (upright + side + upside down)", ["upright", "side", "upside"])):
        out = CACHE / f"merged-{'-'.join(names)}-{preset}-{steps}"
        t = time.perf_counter()
        res = merge_scans([recs[n] for n in names], out, MergeOptions())
        dt = time.perf_counter() - t
        print(f"\n{label}: merge {dt:.1f} s (register {res.report['seconds']['register']:.1f} s, mesh "
              f"{res.report['seconds'].get('mesh', 0):.1f} s), {len(res.cloud):,} points")
        for n, reg in zip(names[1:], res.registrations[1:]):
            e = registration_error(reg, caps[names[0]], caps[n], points[names[0]], points[n])
            print(f"  {n:8s} registration error {e['rms_mm']:.4f} mm RMS over the object, {e['deg']:.4f}° "
                  f"(targets 0.05 mm, 0.05°); against the scans' own frames {e['own_mm']:.4f} mm, {e['own_deg']:.4f}°; "
                  f"predicted {e['pred_mm']:.4f} mm; overlap {100 * reg.overlap:.0f} %, fit ratio {reg.fit_ratio:.2f}, "
                  f"1-σ {reg.sigma_rotation_deg:.4f}°")
        s = surface_distances(res.mesh.vertices, res.mesh.faces, caps[names[0]], res.cloud.positions)
        c = res.mesh.check
        print(f"  mesh: true surface -> mesh mean {s['truth_to_mesh_mean']:.4f} mm (target 0.08), 99 % "
              f"{s['p99_truth_to_mesh']:.3f} mm, max {s['hausdorff_truth_to_mesh']:.3f} mm; mesh -> true surface mean "
              f"{s['mesh_to_truth_mean']:.4f} mm, max {s['hausdorff_mesh_to_truth']:.3f} mm (Hausdorff target 0.5), "
              f"{s['mesh_to_truth_max_off_holes']:.3f} mm away from the truth's holes "
              f"({100 * s['mesh_over_holes_share']:.2f} % of the mesh closes them); watertight {c.watertight}, "
              f"genus {c.genus}")
        print(f"  the true surface within 1 mm of a merged point: {100 * s['covered_1mm']:.2f} % (3-pose target 99 %); "
              f"true surface -> mesh mean there {s['seen_mean']:.4f} mm (max {s['seen_max']:.3f}), on the rest "
              f"{s['unseen_mean']:.3f} mm")
        sc = scannable([caps[n] for n in names], caps[names[0]])
        print(f"  what the scanner could see at all in these poses (ray casts, see scannable()): {100 * sc['any']:.2f} % "
              f"of the surface; at min(cos camera, cos laser) > 0.2 {100 * sc['cos_0.2']:.2f} %, > 0.3 "
              f"{100 * sc['cos_0.3']:.2f} %")


def bench_seeds(preset: str, steps: int, seeds: int) -> None:
    from reconstruct.merge import MergeOptions, read_pose, register_poses

    rows = []
    for seed in range(seeds):
        yaw = 30.0 + 37.0 * seed
        off = (3.0 + (seed % 3) - 1.0, 2.0 - (seed % 2))
        k_up = f"upright-s{seed}-{preset}-{steps}"
        k_back = f"back-s{seed}-{preset}-{steps}"
        up = scanned(k_up, scene_file(k_up, *POSES["upright"], yaw=yaw * 0.5, offset=off), preset, steps, seed=seed)
        back = scanned(k_back, scene_file(k_back, *POSES["back"], yaw=yaw, offset=off[::-1]), preset, steps,
                       seed=seed + 100)
        poses = [read_pose(up), read_pose(back)]
        regs = register_poses(poses, MergeOptions().registration)
        e = registration_error(regs[1], CACHE / f"cap-{k_up}", CACHE / f"cap-{k_back}", poses[0].cloud.positions,
                               poses[1].cloud.positions)
        rows.append(e)
        print(f"  seed {seed:2d}: error {e['rms_mm']:.4f} mm / {e['deg']:.4f}° (against the scans' own frames "
              f"{e['own_mm']:.4f} mm / {e['own_deg']:.4f}°; frame errors {e['frame_target_mm']:.4f}, "
              f"{e['frame_source_mm']:.4f} mm), predicted {e['pred_mm']:.4f} mm, ratio {e['rms_mm'] / e['pred_mm']:.2f} "
              f"({e['own_mm'] / e['pred_mm']:.2f})")

    def rms(key: str) -> float:
        return float(np.sqrt(np.mean([r[key] ** 2 for r in rows])))

    print(f"  over {seeds} seeds: RMS predicted {rms('pred_mm'):.4f} mm; observed against the truth {rms('rms_mm'):.4f} mm, "
          f"ratio {rms('rms_mm') / rms('pred_mm'):.2f}; against the scans' own frames {rms('own_mm'):.4f} mm, ratio "
          f"{rms('own_mm') / rms('pred_mm'):.2f} (target within x1.5: 0.67..1.5); the scans' frame errors RMS "
          f"{np.sqrt(np.mean([r['frame_target_mm'] ** 2 + r['frame_source_mm'] ** 2 for r in rows]) / 2):.4f} mm; "
          f"max error {max(r['rms_mm'] for r in rows):.4f} mm, {max(r['deg'] for r in rows):.4f}°")


def bench_speed(n: int = 200_000) -> None:
    """2 x n points from the true bunny surface in two poses (each without its underside), noise 0.05 mm."""
    import trimesh

    from reconstruct.merge import PoseScan, merge_poses, register_poses
    from reconstruct.mesh import mesh_turntable_scan
    from reconstruct.pointcloud import PointCloud
    from reconstruct.register import point_displacement_rms, rotation_angle_deg

    from acquire.sim.objects import load_object, object_mesh

    mesh = object_mesh(load_object(scene_file("speed", [1, 0, 0], 0).parent / "bunny-object.toml"))
    rng = np.random.default_rng(5)
    clouds, truths = [], []
    for axis, deg in (POSES["upright"], POSES["back"]):
        from calib.rig import rotation_about_axis

        R = rotation_about_axis(np.array(axis, float), np.radians(deg))
        p, fi = trimesh.sample.sample_surface(mesh, int(n * 1.6), seed=int(rng.integers(1 << 30)))
        nrm = mesh.face_normals[fi] @ R.T
        p = p @ R.T
        p[:, 2] -= p[:, 2].min()
        keep = nrm[:, 2] > -0.3  # the underside is not seen
        p, nrm = p[keep][:n], nrm[keep][:n]
        p = p + rng.normal(0, 0.05, (len(p), 1)) * nrm
        clouds.append(PointCloud(p, normals=nrm, sigma=np.full(len(p), 0.05), sigma_noise=np.full(len(p), 0.05)))
        truths.append(R)
    poses = [PoseScan(f"pose{i}", c, "x", Path(".")) for i, c in enumerate(clouds)]
    t = time.perf_counter()
    regs = register_poses(poses)
    t_reg = time.perf_counter() - t
    t = time.perf_counter()
    merged = merge_poses(poses, regs)
    t_merge = time.perf_counter() - t
    t = time.perf_counter()
    m = mesh_turntable_scan(merged)
    t_mesh = time.perf_counter() - t
    R_true = truths[0] @ truths[1].T
    reg = regs[1]
    print(f"  2 x {n:,} points: register {t_reg:.1f} s ({reg.seconds}) + merge {t_merge:.2f} s = "
          f"{t_reg + t_merge:.1f} s (target 10 s); mesh of the union {t_mesh:.1f} s ({m.check.summary()[:40]}); "
          f"rotation error {rotation_angle_deg(reg.R_target_source @ R_true.T):.4f}°")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", choices=("small", "full"), default="small")
    ap.add_argument("--steps", type=int, default=200, help="turntable positions per pose (default 200)")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--seed-steps", type=int, default=90, help="turntable positions per pose in the seed runs")
    ap.add_argument("--skip-seeds", action="store_true")
    ap.add_argument("--skip-speed", action="store_true")
    args = ap.parse_args()
    if not BUNNY_MESH.is_file():
        print(f"bench_multipose: the bunny mesh is not here: {BUNNY_MESH} (see ../shared/data/README.md)")
        return 1
    print(f"poses of the Stanford bunny, {args.preset} preset, {args.steps} steps (cache {CACHE})")
    bench_poses(args.preset, args.steps)
    if not args.skip_seeds:
        print(f"\nhonesty: upright + back over {args.seeds} seeds ({args.preset}, {args.seed_steps} steps)")
        bench_seeds(args.preset, args.seed_steps, args.seeds)
    if not args.skip_speed:
        print("\nspeed")
        bench_speed()
    print("\nno real multi-view data with a published alignment is in ../shared/data: the real-data target is "
          "not measured here")
    return 0


if __name__ == "__main__":
    sys.exit(main())
