"""What a simulated scan could have seen: the true surface against the camera and the laser, per step.

For samples of the true surface (above z = 3 mm, as bench_reconstruct measures the mesh) and every
laser frame of a simulated scan capture, a sample counts as *on the sheet* when it is within 0.6 mm of
that frame's laser plane, *visible* when nothing of the true mesh lies between it and the camera, and
*lit* when nothing lies between it and the laser's source (ray casts with trimesh/embree, turntable
frame at the frame's step). A sample is *scanned* when a reconstructed point lies within 1 mm of it.
Prints the shares, and for the samples that were lit and visible at some step but not scanned, the
best (over the steps) of min(cos to the camera, cos to the laser) against the scanned ones': what
the scanner misses although it could see it is what it sees only at grazing angles.

Run: ``uv run python bench/bench_coverage.py CAPTURE POINTS.ply [--samples 30000]``; e.g. the
cached bunny of bench/bench_reconstruct.py and ``reconstruct`` points of it (true rig).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import gpytoolbox as gp  # noqa: E402
import trimesh  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from acquire.capture import read_capture  # noqa: E402
from acquire.sim.scene import load_scene  # noqa: E402
from calib.rig import read_rig  # noqa: E402

SHEET_MM = 0.6  # a sample this close to a frame's plane is on the sheet (1.5 sheet sigmas)
SEEN_MM = 1.0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("capture")
    ap.add_argument("points")
    ap.add_argument("--samples", type=int, default=30000)
    ap.add_argument("--z-min", type=float, default=3.0)
    a = ap.parse_args()
    cap = read_capture(a.capture)
    truth = Path(a.capture) / "truth"
    rig = read_rig(truth / "rig.json")
    scene = load_scene(cap.device["scene"], preset=cap.device.get("preset", "full"))
    tt = rig.turntable
    mesh = trimesh.load(truth / "object.ply", process=False)
    S, _ = trimesh.sample.sample_surface(mesh, a.samples, seed=0)
    S = S[S[:, 2] > a.z_min]
    _, face, _ = gp.squared_distance(S, mesh.vertices.astype(float), F=mesh.faces.astype(np.int32),
                                     use_cpp=True, use_aabb=True)
    normal = mesh.face_normals[face]
    points = np.asarray(trimesh.load(a.points).vertices, float)
    scanned = cKDTree(points).query(S, distance_upper_bound=SEEN_MM)[0] < SEEN_MM
    rays = trimesh.ray.ray_pyembree.RayMeshIntersector(mesh)

    def unblocked(p: np.ndarray, origin: np.ndarray) -> np.ndarray:
        d = origin - p
        d /= np.linalg.norm(d, axis=1)[:, None]
        return ~rays.intersects_any(p + 5e-3 * d, d)

    visible = np.zeros(len(S), bool)
    lit = np.zeros(len(S), bool)
    both = np.zeros(len(S), bool)
    best = np.zeros(len(S))  # over the steps where lit and visible: min(cos camera, cos laser)
    for lf, _ in cap.laser_pairs():
        k = lf.turntable_step
        src = scene.lasers[[s.laser.id for s in scene.lasers].index(lf.laser)]
        plane = rig.laser(lf.laser).plane_at_step(lf.laser_step)  # camera frame, n.x = d
        n, d = plane[:3], plane[3]
        u = np.cross(n, [1.0, 0.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(n, u)
        Q = tt.camera_to_object(np.array([d * n, d * n + 100 * u, d * n + 100 * v]), k)
        no = np.cross(Q[1] - Q[0], Q[2] - Q[0])
        no /= np.linalg.norm(no)
        idx = np.flatnonzero(np.abs((S - Q[0]) @ no) < SHEET_MM)
        if idx.size == 0:
            continue
        cam = tt.camera_to_object(np.zeros((1, 3)), k)[0]
        source = tt.camera_to_object(src.source_at_step(lf.laser_step)[None], k)[0]
        cv, lv = unblocked(S[idx], cam), unblocked(S[idx], source)
        visible[idx] |= cv
        lit[idx] |= lv
        ok = cv & lv
        both[idx] |= ok
        to_c = cam - S[idx]
        to_l = source - S[idx]
        cc = np.abs(np.einsum("ij,ij->i", to_c / np.linalg.norm(to_c, axis=1)[:, None], normal[idx]))
        cl = np.abs(np.einsum("ij,ij->i", to_l / np.linalg.norm(to_l, axis=1)[:, None], normal[idx]))
        best[idx] = np.maximum(best[idx], np.where(ok, np.minimum(cc, cl), 0.0))
    n = len(S)
    miss = ~scanned
    print(f"{Path(a.capture).name}: {n} samples of the true surface above z = {a.z_min} mm, {len(points)} points")
    print(f"scanned (a point within {SEEN_MM} mm): {scanned.mean():.1%}; never scanned: {miss.mean():.1%}, of the surface:")
    print(f"  lit and visible at some step:        {np.mean(miss & both):.1%}")
    print(f"  visible on the sheet, never also lit: {np.mean(miss & visible & ~both):.1%}")
    print(f"  lit, never visible:                   {np.mean(miss & lit & ~visible):.1%}")
    print(f"  neither:                              {np.mean(miss & ~lit & ~visible):.1%}")
    for name, g in (("never scanned, lit and visible", miss & both), ("scanned", scanned & both)):
        if g.any():
            q = np.percentile(best[g], [10, 50, 90])
            print(f"{name}: best min(cos camera, cos laser) 10/50/90 % = {q[0]:.2f} / {q[1]:.2f} / {q[2]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
