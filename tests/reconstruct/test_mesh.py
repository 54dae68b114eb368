"""Meshing of synthetic turntable scans against the true solids, and the mesh checker (turntable frame, mm)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from calib.errors import FabScanError
from reconstruct.mesh import (check_mesh, clip_to_height, largest_body, mesh_turntable_scan,
                              orient_normals_to_viewpoints, poisson_depth_for, weld_close_vertices)
from reconstruct.pointcloud import PointCloud, estimate_normals, filter_scan

R0, R1, H = 40.0, 20.0, 60.0                                 # truncated cone, stands at the origin
CONE_VOLUME = np.pi * H / 3 * (R0**2 + R0 * R1 + R1**2)      # 175 929 mm³
RC, HC = 30.0, 70.0                                          # cylinder


def cone_side(n: int, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Area-uniform noisy points on the cone's side only (caps unseen), noise along the true normal."""
    a = R1 - R0
    t = (-R0 + np.sqrt(R0**2 + rng.random(n) * (2 * R0 * a + a * a))) / a   # inverse CDF, density ∝ r
    th = rng.uniform(0, 2 * np.pi, n)
    s = np.hypot(H, R0 - R1)
    nrm = np.c_[H / s * np.cos(th), H / s * np.sin(th), np.full(n, (R0 - R1) / s)]
    r = R0 + a * t
    return np.c_[r * np.cos(th), r * np.sin(th), t * H] + rng.normal(0, sigma, (n, 1)) * nrm


def cylinder_side(n: int, sigma: float, rng: np.random.Generator) -> np.ndarray:
    th = rng.uniform(0, 2 * np.pi, n)
    rr = RC + rng.normal(0, sigma, n)
    return np.c_[rr * np.cos(th), rr * np.sin(th), rng.uniform(0, HC, n)]


def distance_to_solid_of_revolution(q: np.ndarray, profile: list[tuple[float, float]]) -> np.ndarray:
    """Distance (mm) from points q (N,3) to the surface of revolution of a closed (r, z) polyline."""
    x = np.c_[np.hypot(q[:, 0], q[:, 1]), q[:, 2]]
    best = np.full(len(q), np.inf)
    for a, b in zip(profile[:-1], profile[1:]):
        a, b = np.asarray(a, float), np.asarray(b, float)
        d = b - a
        t = np.clip((x - a) @ d / (d @ d), 0, 1)
        best = np.minimum(best, np.linalg.norm(x - (a + t[:, None] * d), axis=1))
    return best


CONE_PROFILE = [(0, 0), (R0, 0), (R1, H), (0, H)]
CYL_PROFILE = [(0, 0), (RC, 0), (RC, HC), (0, HC)]


def scan(points: np.ndarray, rng: np.random.Generator, sigma: float) -> PointCloud:
    """A raw scan: object points plus the table and a few strays, then the standard filter and normals."""
    table = np.c_[rng.uniform(-90, 90, (4000, 2)), rng.normal(0, sigma, 4000)]
    stray = rng.uniform([-70, -70, 2], [70, 70, 90], (150, 3))
    cloud = PointCloud(np.r_[points, table, stray], sigma=np.full(len(points) + 4150, sigma))
    return estimate_normals(filter_scan(cloud, lower_limit_mm=0.5, roi_radius_mm=100, roi_height_mm=150))


@pytest.fixture(scope="module")
def cone_mesh():
    rng = np.random.default_rng(11)
    return mesh_turntable_scan(scan(cone_side(80_000, 0.1, rng), rng, 0.1))


@pytest.fixture(scope="module")
def cylinder_mesh():
    rng = np.random.default_rng(12)
    return mesh_turntable_scan(scan(cylinder_side(60_000, 0.05, rng), rng, 0.05))


def surface_error(m, profile) -> np.ndarray:
    q, _ = trimesh.sample.sample_surface(trimesh.Trimesh(m.vertices, m.faces, process=False), 100_000, seed=1)
    return distance_to_solid_of_revolution(q, profile)


def test_cone_mesh_is_a_single_closed_solid(cone_mesh):
    c = cone_mesh.check
    assert c.ok, c.summary()
    assert c.watertight and c.winding_consistent and c.manifold
    assert c.genus == 0 and c.euler_number == 2 and c.n_bodies == 1 and c.boundary_edges == 0
    tm = trimesh.Trimesh(cone_mesh.vertices, cone_mesh.faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent and tm.is_volume


def test_cone_mesh_volume_and_distance(cone_mesh):
    assert cone_mesh.check.volume_mm3 == pytest.approx(CONE_VOLUME, rel=0.01)
    d = surface_error(cone_mesh, CONE_PROFILE)
    assert d.mean() < 0.1 and np.sqrt((d**2).mean()) < 0.1
    # the bottom sits on the table and the unseen top is capped flat at the scanned height
    assert cone_mesh.z_bottom_mm == 0.0
    assert cone_mesh.vertices[:, 2].min() == pytest.approx(0.0, abs=1e-9)
    assert cone_mesh.vertices[:, 2].max() == pytest.approx(H, abs=0.5)


def test_cylinder_mesh(cylinder_mesh):
    c = cylinder_mesh.check
    assert c.ok, c.summary()
    assert c.volume_mm3 == pytest.approx(np.pi * RC**2 * HC, rel=0.01)
    d = surface_error(cylinder_mesh, CYL_PROFILE)
    assert d.mean() < 0.1


def test_unclipped_poisson_balloons(cone_mesh):
    """Why the clip exists: without it the unseen caps balloon (the tolerance test fails on that answer)."""
    rng = np.random.default_rng(13)
    cloud = scan(cone_side(30_000, 0.1, rng), rng, 0.1)
    raw = mesh_turntable_scan(cloud, clip_bottom=False, clip_top=False)
    assert raw.check.volume_mm3 > 1.2 * CONE_VOLUME


def test_checker_catches_a_hole(cone_mesh):
    f = cone_mesh.faces[5:]                               # punch a hole: drop five faces
    c = check_mesh(cone_mesh.vertices, f)
    assert not c.watertight and not c.ok and c.boundary_edges > 0 and c.genus is None
    assert "not watertight" in c.summary()


def test_checker_catches_a_nonmanifold_edge():
    box = trimesh.creation.box((10, 10, 10))
    v, f = box.vertices, box.faces
    # a fin: an extra triangle on an existing edge, so that edge is shared by three faces
    a, b = f[0, 0], f[0, 1]
    v2 = np.r_[v, [[20.0, 20.0, 20.0]]]
    f2 = np.r_[f, [[b, a, len(v)]]]
    c = check_mesh(v2, f2)
    assert c.nonmanifold_edges == 1 and not c.manifold and not c.ok
    # two closed boxes touching along an edge (not sharing vertices): closed, but two bodies
    shifted = box.vertices + [10.0, 10.0, 0.0]
    c2 = check_mesh(np.r_[v, shifted], np.r_[f, f + len(v)])
    assert c2.n_bodies == 2 and not c2.ok


def test_checker_catches_inverted_and_wrong_genus():
    box = trimesh.creation.box((10, 10, 10))
    inv = check_mesh(box.vertices, box.faces[:, ::-1])
    assert inv.watertight and inv.volume_mm3 < 0 and not inv.ok
    torus = trimesh.creation.torus(20, 5)
    t = check_mesh(torus.vertices, torus.faces)
    assert t.genus == 1 and not t.ok and check_mesh(torus.vertices, torus.faces, expected_genus=1).ok
    flipped = box.faces.copy()
    flipped[0] = flipped[0, ::-1]
    assert not check_mesh(box.vertices, flipped).winding_consistent


def test_largest_body_and_clip():
    a = trimesh.creation.icosphere(3, radius=10)
    b = trimesh.creation.icosphere(2, radius=1)
    v = np.r_[a.vertices, b.vertices + 30]
    f = np.r_[a.faces, b.faces + len(a.vertices)]
    v1, f1 = largest_body(v, f)
    assert len(f1) == len(a.faces) and check_mesh(v1, f1).ok
    v2, f2 = clip_to_height(v1, f1, -5.0, 5.0)
    c = check_mesh(v2, f2)
    assert c.ok and v2[:, 2].min() == pytest.approx(-5) and v2[:, 2].max() == pytest.approx(5)


def test_depth_follows_spacing():
    rng = np.random.default_rng(3)
    sparse = cone_side(10_000, 0.1, rng)
    dense = cone_side(160_000, 0.1, rng)
    assert poisson_depth_for(dense) > poisson_depth_for(sparse)
    assert poisson_depth_for(dense, sigma_mm=1.0) < poisson_depth_for(dense)   # noise floors the cell size


def test_user_errors():
    with pytest.raises(FabScanError, match="nothing to mesh"):
        mesh_turntable_scan(PointCloud(np.zeros((0, 3))))
    with pytest.raises(FabScanError, match="too few"):
        mesh_turntable_scan(PointCloud(np.random.default_rng(0).random((20, 3))))


@pytest.mark.slow
def test_450k_points_mesh_in_under_30_s():
    import time

    rng = np.random.default_rng(21)
    cloud = scan(cone_side(450_000, 0.1, rng), rng, 0.1)
    t = time.perf_counter()
    m = mesh_turntable_scan(cloud)
    assert time.perf_counter() - t < 30.0
    assert m.check.ok and m.check.volume_mm3 == pytest.approx(CONE_VOLUME, rel=0.005)
    assert surface_error(m, CONE_PROFILE).mean() < 0.05


def test_scanned_top_is_robust_to_noise():
    from reconstruct.mesh import scanned_top_mm

    rng = np.random.default_rng(8)
    z = rng.uniform(0, 60, 100_000) + rng.normal(0, 0.3, 100_000)
    assert z.max() > 60.5                              # the highest point is ~2 sigma too high
    assert scanned_top_mm(z) == pytest.approx(60.0, abs=0.1)


def off_axis_ring_scan(rng: np.random.Generator, n: int = 60_000, sigma: float = 0.05):
    """A thick ring (tube radius 8 around a circle of radius 14, centre 30 mm off the axis, lying flat
    at z = 8): half its surface faces the turntable axis or down. Returns positions, true normals and,
    for each point, a camera centre that sees it (300 mm away along the normal, tilted at random)."""
    t = trimesh.creation.torus(14.0, 8.0, major_sections=96, minor_sections=48)
    t.apply_translation([30.0, 0.0, 8.0])
    p, fi = trimesh.sample.sample_surface(t, n, seed=int(rng.integers(1 << 31)))
    nrm = t.face_normals[fi]
    tilt = rng.normal(0.0, 0.3, (n, 3))
    view = nrm + tilt - np.einsum("ij,ij->i", tilt, nrm)[:, None] * nrm
    view /= np.linalg.norm(view, axis=1)[:, None]
    return p + rng.normal(0, sigma, (n, 1)) * nrm, nrm, p + 300.0 * view, t


def test_normals_face_the_camera_that_saw_them():
    rng = np.random.default_rng(31)
    p, nrm, cams, _ = off_axis_ring_scan(rng, 20_000)
    axis_rule = estimate_normals(PointCloud(p)).normals           # away from the turntable axis
    assert np.mean(np.einsum("ij,ij->i", axis_rule, nrm) < 0) > 0.2    # wrong on the faces towards the axis
    n, flipped = orient_normals_to_viewpoints(p, axis_rule, cams)
    assert flipped > 0.2 * len(p) and np.mean(np.einsum("ij,ij->i", n, nrm) < 0) < 0.005
    with pytest.raises(FabScanError, match="must match"):
        orient_normals_to_viewpoints(p, axis_rule, cams[:10])


def test_viewpoints_make_a_surface_facing_the_axis_mesh_right():
    """A genus-1 object off the axis: with normals away from the axis Poisson makes a wrong surface
    (the check or the volume says so); with the cameras' viewpoints it is the right solid of genus 1."""
    rng = np.random.default_rng(32)
    p, _, cams, truth = off_axis_ring_scan(rng)
    cloud = estimate_normals(PointCloud(p, sigma=np.full(len(p), 0.05)))
    kw = dict(clip_bottom=False, clip_top=False, expected_genus=1)
    bad = mesh_turntable_scan(cloud, **kw)
    assert not bad.check.ok or abs(bad.check.volume_mm3 / truth.volume - 1) > 0.05
    good = mesh_turntable_scan(cloud, viewpoints=cams, **kw)
    assert good.check.ok, good.check.summary()
    assert good.check.genus == 1 and good.normals_flipped > 0.2 * len(p)
    assert good.check.volume_mm3 == pytest.approx(truth.volume, rel=0.01)
    assert not check_mesh(good.vertices, good.faces).ok          # the expected genus is part of the check


def test_float32_coincident_vertices_are_caught_and_welded():
    s = trimesh.creation.icosphere(3, radius=40.0)
    v = s.vertices.copy()
    a, b = s.edges_unique[0]
    v[a] = v[a].astype(np.float32)
    v[b] = v[a] * (1 + 1e-9)                           # distinct in float64, one vertex in a float32 file
    c = check_mesh(v, s.faces)
    assert c.watertight and c.float32_coincident == 1 and not c.ok
    assert "float32" in c.summary()
    v2, f2 = weld_close_vertices(v, s.faces)
    c2 = check_mesh(v2, f2)
    assert c2.ok, c2.summary()
    assert len(v2) == len(v) - 1 and len(f2) == len(s.faces) - 2    # one edge collapsed, its two faces gone
