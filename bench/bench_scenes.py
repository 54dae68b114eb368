"""A matrix of simulated scenes unlike the default one: accuracy and coverage of caps and of the bottom.

Every scene is the default FabScan (``datasets/scenes/cone.toml``) with one or two things changed — the
camera's elevation over the top cap (grazing to 45 degrees), the image size (640x480 or 1280x960), the
object's and the table's albedo and colour, the laser's angle to the camera, height and colour, the sheet's
thickness (the stripe's width), the object's shape and tilt — scanned with a *fixed* laser (no stepper),
reconstructed with the **true** rig, and scored against the truth:

- ``dims``: the largest error of the fitted cone's bottom radius, top radius and height (mm);
- ``rms``: the points' RMS distance from the true surface (mm);
- ``cap``: of the (frame, true top-cap sample) pairs where the sample lies on that frame's laser sheet
  (within 0.3 mm of the plane) and is lit and seen (ray casts on the true mesh), the share with a point
  *of that frame* within 1 mm: the lit and visible cap that was measured;
- ``cap*``: the same, only where the stripe's expected peak is 10 noise sigmas or more (``FAIR_SNR``);
- ``low``: the same for the side's lowest 2 mm (0.1 < height < 2 mm above the base);
- ``top``/``bottom``: the highest and lowest point's height above the base against the truth (mm).

Targets (issue 13): dims within 0.05 mm at 1280x960 and 0.1 mm at 640x480, cap >= 90 %, low kept.
Scenes are written and simulated once under $FABSCAN_BENCH_CACHE/scenes (default /tmp/fabscan-bench).

Run: ``uv run python bench/bench_scenes.py [--quick] [--only NAME ...] [--steps N] [--list]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
CACHE = Path(os.environ.get("FABSCAN_BENCH_CACHE", "/tmp/fabscan-bench")) / "scenes"
BASE = REPO / "datasets" / "scenes" / "cone.toml"
SHEET_MM = 0.3
SEEN_MM = 1.0
FAIR_SNR = 10.0
"""``cap*``: only where the stripe's expected peak (the simulator's radiometry, before blur and speckle) is at
least this many noise sigmas of a laser - background difference: a sheet grazing a cap at 4 degrees lights it
at 7 % (cos of the incidence), at the noise on a dark or coloured object."""

# name: (changes to the base scene, preset). Changes: cap_view_deg (camera elevation over the cap's
# centre), laser_deg (laser's angle from the camera about the axis), laser_height_mm, thickness_mm,
# colour (laser), object_albedo, table_albedo, cone (bottom, top, height mm), tilt_deg, steps.
SCENES: dict[str, tuple[dict[str, Any], str]] = {
    "base-640": ({}, "small"),
    "base-1280": ({}, "full"),
    "grazing-5-640": ({"cap_view_deg": 5.0}, "small"),
    "grazing-5-1280": ({"cap_view_deg": 5.0}, "full"),
    "grazing-10-640": ({"cap_view_deg": 10.0}, "small"),
    "view-30-640": ({"cap_view_deg": 30.0}, "small"),
    "view-45-640": ({"cap_view_deg": 45.0}, "small"),
    "view-45-1280": ({"cap_view_deg": 45.0}, "full"),
    "renderer-like-640": ({"cone": (40.0, 25.0, 70.0), "tilt_deg": 0.0, "cap_view_deg": 12.0}, "small"),
    "renderer-like-1280": ({"cone": (40.0, 25.0, 70.0), "tilt_deg": 0.0, "cap_view_deg": 12.0}, "full"),
    "laser-15-640": ({"laser_deg": 15.0}, "small"),
    "laser-45-640": ({"laser_deg": 45.0}, "small"),
    "laser-high-640": ({"laser_height_mm": 200.0}, "small"),
    "laser-low-640": ({"laser_height_mm": 40.0}, "small"),
    "thin-sheet-640": ({"thickness_mm": 0.15}, "small"),
    "thick-sheet-640": ({"thickness_mm": 1.0}, "small"),
    "dark-object-640": ({"object_albedo": (0.12, 0.12, 0.12)}, "small"),
    "white-table-640": ({"table_albedo": (0.85, 0.85, 0.85)}, "small"),
    "black-table-640": ({"table_albedo": (0.04, 0.04, 0.04)}, "small"),
    "blue-object-red-laser-640": ({"object_albedo": (0.15, 0.3, 0.8)}, "small"),
    "green-laser-640": ({"colour": "green"}, "small"),
    "green-laser-grazing-1280": ({"colour": "green", "cap_view_deg": 6.0}, "full"),
    "cylinder-grazing-640": ({"cone": (30.0, 30.0, 60.0), "cap_view_deg": 8.0}, "small"),
}
QUICK = ["base-640", "grazing-5-640", "view-45-640", "renderer-like-640", "laser-45-640", "thick-sheet-640",
         "black-table-640", "green-laser-640"]


def _toml(doc: dict[str, Any]) -> str:
    """A scene document as TOML (tables, arrays of tables, numbers, strings, booleans, lists)."""
    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(float(v)) if isinstance(v, float) else str(v)

    lines = [f"{k} = {value(v)}" for k, v in doc.items() if not isinstance(v, (dict, list)) or
             (isinstance(v, list) and not (v and isinstance(v[0], dict)))]
    for k, v in doc.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"] + [f"{kk} = {value(vv)}" for kk, vv in v.items()]
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for t in v:
                lines += ["", f"[[{k}]]"] + [f"{kk} = {value(vv)}" for kk, vv in t.items()]
    return "\n".join(lines) + "\n"


def make_scene(name: str, changes: dict[str, Any]) -> Path:
    """Write scene ``name`` (the base scene with ``changes``, a fixed laser) and its object; its path."""
    doc = tomllib.loads(BASE.read_text())
    folder = CACHE / name
    folder.mkdir(parents=True, exist_ok=True)
    obj = tomllib.loads((BASE.parent / doc["object"]["file"]).read_text())
    if "cone" in changes:
        b, t, h = changes["cone"]
        obj.update(bottom_radius_mm=b, top_radius_mm=t, height_mm=h)
    if "object_albedo" in changes:
        obj["albedo"] = list(changes["object_albedo"])
    (folder / "object.toml").write_text(_toml(obj))
    doc["name"] = name
    doc["object"]["file"] = str(folder / "object.toml")
    if "tilt_deg" in changes:
        doc["object"]["tilt_deg"] = changes["tilt_deg"]
    height = float(obj["height_mm"])
    cam = doc["camera"]
    dist = math.hypot(cam["position_mm"][0], cam["position_mm"][1])
    if "cap_view_deg" in changes:  # the camera's line of sight to the cap's centre, above the cap's plane
        z = height + dist * math.tan(math.radians(changes["cap_view_deg"]))
        cam["position_mm"] = [cam["position_mm"][0], cam["position_mm"][1], z]
        cam["look_at_mm"] = [0.0, 0.0, 0.5 * height]
    laser = doc["lasers"][0]
    for k in ("stepper", "axis_offset_mm", "axis_direction"):
        laser.pop(k, None)
    laser["stepper"] = False
    if "laser_deg" in changes or "laser_height_mm" in changes:
        x, y, z = laser["position_mm"]
        r = math.hypot(x, y)
        phi = math.atan2(x, -y)
        if "laser_deg" in changes:
            phi = math.radians(changes["laser_deg"])
        z = changes.get("laser_height_mm", z)
        laser["position_mm"] = [r * math.sin(phi), -r * math.cos(phi), z]
    laser["aim_mm"] = [0.0, 0.0, 0.5 * height]
    if "thickness_mm" in changes:
        laser["thickness_mm"] = changes["thickness_mm"]
    if "colour" in changes:
        laser["colour"] = changes["colour"]
    if "table_albedo" in changes:
        doc["turntable"]["albedo"] = list(changes["table_albedo"])
    path = folder / "scene.toml"
    path.write_text(_toml(doc))
    return path


def simulated(name: str, steps: int) -> Path:
    from acquire.sim import simulate_capture

    changes, preset = SCENES[name]
    scene = make_scene(name, changes)
    out = CACHE / name / f"scan-{steps}"
    if not (out / ".complete").exists():
        simulate_capture("scan", out, scene=scene, preset=preset, seed=1, scan_positions=steps, texture=False,
                         overwrite=True)
        (out / ".complete").write_text("ok\n")
    return out


def coverage(capture: Path, cloud, samples: int = 40000) -> dict[str, float]:
    """The lit-and-visible shares of the top cap and of the lowest 2 mm measured (see the module)."""
    import trimesh

    from acquire.capture import read_capture
    from acquire.sim.scene import load_scene
    from calib.rig import read_rig

    cap = read_capture(capture)
    truth = capture / "truth"
    rig = read_rig(truth / "rig.json")
    scene = load_scene(cap.device["scene"], preset=cap.device.get("preset", "full"))
    doc = json.loads((truth / "object.json").read_text())
    R, t = np.array(doc["R_table_object"]), np.array(doc["t_table_object"])
    height = float(doc["object"]["height_mm"])
    mesh = trimesh.load(truth / "object.ply", process=False)
    S, face = trimesh.sample.sample_surface(mesh, samples, seed=0)
    normal = mesh.face_normals[face]
    z_obj = (S - t) @ R[:, 2]
    n_up = normal @ R[:, 2]
    groups = {"cap": (z_obj > height - 0.05) & (n_up > 0.9), "low": (z_obj > 0.1) & (z_obj < 2.0) & (np.abs(n_up) < 0.9)}
    rays = trimesh.ray.ray_pyembree.RayMeshIntersector(mesh)
    tt = rig.turntable
    from scipy.spatial import cKDTree

    frames = np.asarray(cloud.frame)
    pos = cloud.positions
    counts = {g: [0, 0] for g in groups}
    for lf, _ in cap.laser_pairs(require_background=False):
        k = lf.turntable_step
        fi = next(i for i, f in enumerate(cap.frames) if f.file == lf.file and f.role == "laser")
        plane = rig.laser(lf.laser).plane_at_step(lf.laser_step)
        n, d = plane[:3], plane[3]
        u = np.cross(n, [1.0, 0.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(n, u)
        Q = tt.camera_to_object(np.array([d * n, d * n + 100 * u, d * n + 100 * v]), k)
        no = np.cross(Q[1] - Q[0], Q[2] - Q[0])
        no /= np.linalg.norm(no)
        cam = tt.camera_to_object(np.zeros((1, 3)), k)[0]
        src = scene.lasers[[s.laser.id for s in scene.lasers].index(lf.laser)]
        source = tt.camera_to_object(src.source_at_step(lf.laser_step)[None], k)[0]
        mine = pos[frames == fi]
        tree = cKDTree(mine) if len(mine) else None
        for g, sel in groups.items():
            idx = np.flatnonzero(sel & (np.abs((S - Q[0]) @ no) < SHEET_MM))
            if idx.size == 0:
                continue
            ok = np.ones(idx.size, bool)
            for origin in (cam, source):
                dvec = origin - S[idx]
                dvec /= np.linalg.norm(dvec, axis=1)[:, None]
                cos = np.einsum("ij,ij->i", dvec, normal[idx])
                ok &= (cos > 0.02) & ~rays.intersects_any(S[idx] + 5e-3 * dvec, dvec)
            # the stripe's expected peak there (the simulator's radiometry, before blur and speckle) against
            # the noise of a laser - background difference
            to_src = source - S[idx]
            dist = np.linalg.norm(to_src, axis=1)
            cos_i = np.maximum(0.0, np.einsum("ij,ij->i", to_src / dist[:, None], normal[idx]))
            band = int(np.argmax(src.colour_rgb))
            albedo = scene.object.albedo[band] if scene.object is not None else 0.8
            peak = 255.0 * scene.sensor.exposure * albedo * src.power * cos_i * (300.0 / dist) * src.colour_rgb[band]
            ambient = 255.0 * scene.sensor.exposure * scene.sensor.ambient * albedo
            noise = math.sqrt(2.0 * (scene.sensor.read_noise_dn**2 + scene.sensor.shot_noise_gain * ambient))
            bright = peak >= FAIR_SNR * noise
            for name, sel_ok in ((g, ok), (g + "_fair", ok & bright)):
                j = idx[sel_ok]
                counts.setdefault(name, [0, 0])
                counts[name][1] += j.size
                if j.size and tree is not None:
                    counts[name][0] += int((tree.query(S[j], distance_upper_bound=SEEN_MM)[0] < SEEN_MM).sum())
    return {g: (c[0] / c[1] if c[1] else float("nan")) for g, c in counts.items()} | \
        {f"{g}_pairs": c[1] for g, c in counts.items()}


def score(name: str, steps: int) -> dict[str, Any]:
    from acquire.sim.objects import load_object, surface_distance
    from reconstruct.accuracy import fit_reference
    from reconstruct.scan import ReconstructOptions, reconstruct_capture

    cap = simulated(name, steps)
    t0 = time.perf_counter()
    res = reconstruct_capture(cap, cap / "truth" / "rig.json", CACHE / name / "out",
                              ReconstructOptions(mesh=False, progress=False))
    seconds = time.perf_counter() - t0
    doc = json.loads((cap / "truth" / "object.json").read_text())
    obj = load_object(doc["object"]["source"])
    R, t = np.array(doc["R_table_object"]), np.array(doc["t_table_object"])
    p = res.cloud.positions
    local = (p - t) @ R
    d = surface_distance(obj, local)
    fit = fit_reference(p, obj)
    P = obj.params
    errs = {"bottom": fit.bottom_radius_mm - P["bottom_radius_mm"], "top": fit.top_radius_mm - P["top_radius_mm"],
            "height": fit.height_mm - P["height_mm"]}
    cov = coverage(cap, res.cloud)
    return {"name": name, "points": len(p), "rms": float(np.sqrt(np.mean(d**2))), "errs": errs,
            "dims": max(abs(v) for v in errs.values()), "top": float(local[:, 2].max() - P["height_mm"]),
            "bottom": float(local[:, 2].min()), "seconds": seconds, **cov,
            "counts": {k: res.report["counts"][k] for k in ("below_lower_limit", "outliers", "dimmed_mesh_only")}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help=f"only {', '.join(QUICK)}")
    ap.add_argument("--only", nargs="+", help="these scenes")
    ap.add_argument("--steps", type=int, default=90, help="turntable positions per revolution (default 90)")
    ap.add_argument("--list", action="store_true")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    a = ap.parse_args()
    if a.list:
        for k, (c, p) in SCENES.items():
            print(f"{k:28s} {p:6s} {c}")
        return 0
    names = a.only or (QUICK if a.quick else list(SCENES))
    unknown = [n for n in names if n not in SCENES]
    if unknown:
        print(f"bench_scenes: unknown scene {unknown[0]} (--list)", file=sys.stderr)
        return 2
    rows = []
    print(f"{'scene':28s} {'points':>7s} {'rms':>6s} {'dims':>6s} {'d_bot':>6s} {'d_top':>6s} {'d_h':>6s} "
          f"{'cap':>5s} {'cap*':>5s} {'low':>5s} {'top':>6s} {'bottom':>6s}  target")
    for name in names:
        r = score(name, a.steps)
        rows.append(r)
        lim = 0.05 if SCENES[name][1] == "full" else 0.1
        ok = r["dims"] <= lim and (not np.isfinite(r["cap_fair"]) or r["cap_fair"] >= 0.9)
        e = r["errs"]
        print(f"{name:28s} {r['points']:7d} {r['rms']:6.3f} {r['dims']:6.3f} {e['bottom']:+6.3f} {e['top']:+6.3f} "
              f"{e['height']:+6.3f} {r['cap']:5.0%} {r['cap_fair']:5.0%} {r['low']:5.0%} {r['top']:+6.2f} "
              f"{r['bottom']:6.2f}  {'ok' if ok else 'MISSED'} (dims {lim} mm, cap* 90 %; cap* pairs "
              f"{r['cap_fair_pairs']} of {r['cap_pairs']})", flush=True)
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
