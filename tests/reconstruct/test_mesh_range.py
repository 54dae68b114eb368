"""The range-grid mesher on synthetic turntable grids with known geometry (turntable frame, mm).

A synthetic scan is a grid of profiles: column c is the turntable step c * STEP (a whole turn of
COLUMNS steps), row k a sample down the profile (its image row, v = k). Each point carries its frame,
laser, pixel, the true outward normal and a sigma, as `reconstruct` gives them; the camera for column c
sits 300 mm from the axis in the profile's direction, 100 mm up.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from calib.errors import FabScanError
from reconstruct.mesh import check_mesh
from reconstruct.pointcloud import PointCloud
from reconstruct.range_mesh import boundary_loops, close_holes, grid_columns, mesh_range_grid

SPR = 3200
COLUMNS = 200
STEP = SPR // COLUMNS


def grid_scan(surface, rows: int, *, columns: int = COLUMNS, keep=None, sigma: float = 0.02,
              noise: float = 0.0, seed: int = 0):
    """A synthetic range grid: ``surface(phi, k)`` gives (point (3,), outward normal (3,)) of row k on the
    profile at azimuth phi. ``keep(c, k)`` drops samples (False). Returns the cloud, the frames' steps and
    the camera centres (one frame per column)."""
    rng = np.random.default_rng(seed)
    pos, nrm, frame, pix = [], [], [], []
    for c in range(columns):
        phi = -2 * math.pi * c / columns  # the table turns +; the stripe moves the other way over the object
        for k in range(rows):
            if keep is not None and not keep(c, k):
                continue
            p, n = surface(phi, k)
            pos.append(np.asarray(p, float) + noise * rng.normal() * np.asarray(n, float))
            nrm.append(n)
            frame.append(c)
            pix.append((100.0 + 0.01 * k, float(k)))
    pos, nrm = np.array(pos), np.array(nrm, float)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    cloud = PointCloud(pos, normals=nrm, sigma=np.full(len(pos), sigma), frame=np.array(frame),
                       laser=np.zeros(len(pos), np.int64), pixel=np.array(pix))
    steps = np.arange(columns) * STEP
    phis = -2 * np.pi * np.arange(columns) / columns
    cams = np.c_[300 * np.cos(phis), 300 * np.sin(phis), np.full(columns, 100.0)]
    return cloud, steps, cams


def cylinder(radius: float = 30.0, z0: float = 1.0, z1: float = 60.0, rows: int = 120):
    def f(phi, k):
        z = z1 - (z1 - z0) * k / (rows - 1)
        return (radius * math.cos(phi), radius * math.sin(phi), z), (math.cos(phi), math.sin(phi), 0.0)
    return f


def cone(r0: float = 40.0, r1: float = 20.0, h: float = 80.0, z0: float = 1.0, rows: int = 160):
    s = math.hypot(h, r0 - r1)

    def f(phi, k):
        z = h - (h - z0) * k / (rows - 1)
        r = r0 + (r1 - r0) * z / h
        return (r * math.cos(phi), r * math.sin(phi), z), (h / s * math.cos(phi), h / s * math.sin(phi), (r0 - r1) / s)
    return f


def measured_faces(m):
    return m.faces[~m.filled]


def test_grid_columns_wrap_and_keys():
    frame = np.array([0, 1, 2, 3, 3])
    laser = np.array([0, 0, 0, 0, 1])
    cols = grid_columns(frame, laser, np.array([0, 800, 1600, 2400]), SPR)
    assert cols.keys.tolist() == [[0, 0], [1, 0]]
    assert cols.column.tolist() == [0, 1, 2, 3, 0] and cols.wraps.tolist() == [True, False]
    assert cols.step_rad[0] == pytest.approx(math.pi / 2)
    half = grid_columns(frame, laser, np.array([0, 400, 800, 1200]), SPR)  # 135 degrees: no wrap
    assert not half.wraps[0]


def test_cone_grid_meshes_with_every_measured_vertex_on_its_point():
    cloud, steps, cams = grid_scan(cone(), 160, noise=0.02)
    m = mesh_range_grid(cloud, steps, SPR, camera_centres=cams)
    assert m.check.ok, m.check.summary()
    assert m.check.genus == 0 and m.check.n_bodies == 1
    measured = m.point_index >= 0
    np.testing.assert_array_equal(m.vertices[measured], cloud.positions[m.point_index[measured]])
    assert measured.sum() == len(cloud)  # every point is a vertex
    # the measured area is the side's (between z = 1 and 80), the filled area the two caps
    r = lambda z: 40.0 - 20.0 * z / 80.0  # noqa: E731
    side = math.pi * (r(1.0) + r(80.0)) * math.hypot(79.0, r(1.0) - r(80.0))
    assert m.measured_area_mm2 == pytest.approx(side, rel=2e-3)
    caps = math.pi * (r(1.0) ** 2 + r(80.0) ** 2)
    assert m.filled_area_mm2 == pytest.approx(caps, rel=2e-3)
    assert len(m.holes) == 2 and all(h["kind"] == "plane" for h in m.holes)
    # the mesh is the cone within the noise, caps included
    s, _ = trimesh.sample.sample_surface(trimesh.Trimesh(m.vertices, m.faces, process=False), 20000, seed=1)
    rr = np.hypot(s[:, 0], s[:, 1])
    on_side = np.abs(rr - r(s[:, 2])) < 0.2
    assert np.sqrt(np.mean((rr[on_side] - r(s[on_side, 2])) ** 2)) < 0.03
    cap = ~on_side
    assert cap.mean() == pytest.approx(caps / (caps + side), abs=0.02)
    assert np.all(np.abs(s[cap, 2] - np.where(s[cap, 2] > 40, 80.0, 1.0)) < 0.1)  # flat, at the rims


def test_cylinder_grid_keeps_measured_points_and_colours():
    cloud, steps, cams = grid_scan(cylinder(), 120)
    rgb = np.tile(np.array([[200, 100, 50]], np.uint8), (len(cloud), 1))
    cloud = PointCloud(cloud.positions, normals=cloud.normals, sigma=cloud.sigma, frame=cloud.frame,
                       laser=cloud.laser, pixel=cloud.pixel, colors=rgb)
    m = mesh_range_grid(cloud, steps, SPR, camera_centres=cams)
    assert m.check.ok, m.check.summary()
    assert m.colors is not None and m.colors.shape == (len(m.vertices), 3)
    assert np.all(m.colors == [200, 100, 50])  # patches take their rim's colours
    measured = m.point_index >= 0
    np.testing.assert_array_equal(m.vertices[measured], cloud.positions[m.point_index[measured]])
    assert m.check.volume_mm3 == pytest.approx(math.pi * 30.0**2 * 59.0, rel=2e-3)


def test_a_depth_step_gives_no_bridging_triangle():
    # A cylinder of radius 30 with a block 6 mm proud over 40 degrees between z = 30 and 45: its top face
    # is on the profiles, its lower face (a depth step along the profiles) and its side walls (depth steps
    # across the columns, seen edge-on) are not.
    rows = 160
    path = [(30.0, 60.0), (30.0, 45.0), (36.0, 45.0), (36.0, 30.0)]
    seg = np.array([15.0, 6.0, 15.0])
    total = seg.sum() + 29.0  # and 30 -> 1 on the cylinder after the step

    def block(phi, k):
        a = math.degrees(-phi) % 360.0
        t = total * k / (rows - 1)
        if not 100.0 <= a <= 140.0:
            r, z, n = 30.0, 60.0 - 59.0 * k / (rows - 1), (1.0, 0.0)
        elif t < seg.sum():
            i = int(np.searchsorted(np.cumsum(seg), t, side="right"))
            u = (t - np.r_[0, np.cumsum(seg)][i]) / seg[i]
            (r0, z0), (r1, z1) = path[i], path[i + 1]
            r, z = r0 + u * (r1 - r0), z0 + u * (z1 - z0)
            n = {0: (1.0, 0.0), 1: (0.0, 1.0), 2: (1.0, 0.0)}[i]
        else:
            r, z, n = 30.0, 30.0 - (t - seg.sum()), (1.0, 0.0)
        return ((r * math.cos(phi), r * math.sin(phi), z),
                (n[0] * math.cos(phi), n[0] * math.sin(phi), n[1]))

    cloud, steps, cams = grid_scan(block, rows)
    m = mesh_range_grid(cloud, steps, SPR, camera_centres=cams)
    assert m.check.ok, m.check.summary()
    f = measured_faces(m)
    rho = np.hypot(m.vertices[:, 0], m.vertices[:, 1])
    on_block = rho[f] > 30.5
    # the cylinder meets the block only along the block's top face (z = 45); anything else joining the
    # two spans a side wall or the lower face
    below_top = (rho[f] <= 30.5) & (m.vertices[f][:, :, 2] < 44.5)
    bridging = on_block.any(axis=1) & below_top.any(axis=1)
    assert not bridging.any(), f"{bridging.sum()} measured triangles bridge the 6 mm depth step"
    front = (rho[f] > 35.9).all(axis=1)
    assert front.sum() > 300 and (rho[f] < 30.1).all(axis=1).sum() > 10000  # the block and the cylinder
    assert m.check.n_bodies == 1  # one solid: the unseen walls are patched


def test_a_hole_is_closed_watertight_inside_its_rim():
    # no samples in columns 50-59, rows 40-59: a hole about 9 x 10 mm in the side of the cylinder
    hole = lambda c, k: not (50 <= c < 60 and 40 <= k < 60)  # noqa: E731
    cloud, steps, cams = grid_scan(cylinder(), 120, keep=hole)
    m = mesh_range_grid(cloud, steps, SPR, camera_centres=cams)
    assert m.check.ok, m.check.summary()
    side = [h for h in m.holes if not h["bottom"] and h["z_range_mm"][1] < 59.0]
    assert len(side) == 1 and side[0]["kind"].startswith("membrane")
    new = m.vertices[m.point_index < 0]
    az = np.degrees(-np.arctan2(new[:, 1], new[:, 0])) % 360
    inside = new[(new[:, 2] > 2.0) & (new[:, 2] < 59.0)]
    a_in = az[(new[:, 2] > 2.0) & (new[:, 2] < 59.0)]
    assert len(inside) > 0
    # within the rim's azimuths and heights, and on the cylinder: the faired patch continues the surface
    # round the rim (a flat membrane would sag 0.3 mm inside it)
    assert side[0]["kind"] == "membrane+fair"
    assert a_in.min() >= 49 * 1.8 - 1e-6 and a_in.max() <= 60 * 1.8 + 1e-6
    z_rim = (60.0 - 59.0 * np.array([60, 39]) / 119)
    assert inside[:, 2].min() >= z_rim[0] - 1e-6 and inside[:, 2].max() <= z_rim[1] + 1e-6
    rho = np.hypot(inside[:, 0], inside[:, 1])
    assert np.abs(rho - 30.0).max() < 0.05


def test_bottom_of_a_tilted_object_follows_its_rim():
    # A cylinder tilted 3 degrees, standing on the table on the low side of its base: measured down to
    # its base. The bottom is its tilted base, not the table plane under it.
    tilt = math.radians(3.0)
    Rt = np.array([[math.cos(tilt), 0, math.sin(tilt)], [0, 1, 0], [-math.sin(tilt), 0, math.cos(tilt)]])
    lift = 30.0 * math.sin(tilt)
    up = cylinder(30.0, 0.0, 60.0, 120)

    def tilted(phi, k):
        p, n = up(phi, k)
        return Rt @ np.asarray(p) + [0.0, 0.0, lift], Rt @ np.asarray(n)

    cloud, steps, cams = grid_scan(tilted, 120)
    m = mesh_range_grid(cloud, steps, SPR, camera_centres=cams, table_z_mm=0.0)
    assert m.check.ok, m.check.summary()
    b = m.bottom
    assert b is not None and b["kind"] == "plane" and b["planar"]
    assert b["z_range_mm"][0] == pytest.approx(0.0, abs=1e-6) and b["z_range_mm"][1] == pytest.approx(2 * lift, abs=1e-6)
    assert 0.0 < b["on_table_share"] < 0.2  # only the low side of the rim lies on the table
    # every bottom face lies in the tilted base plane, none on z = 0 away from the contact
    n_base = Rt @ np.array([0.0, 0.0, 1.0])
    bottom_faces = m.faces[m.filled & (m.vertices[m.faces][:, :, 2].max(axis=1) < 2 * lift + 0.01)]
    d = (m.vertices[bottom_faces.reshape(-1)] - [0.0, 0.0, lift]) @ n_base
    assert np.abs(d).max() < 1e-6
    true_volume = math.pi * 30.0**2 * 60.0
    assert m.check.volume_mm3 == pytest.approx(true_volume, rel=1e-3)


def test_close_holes_of_an_open_box():
    box = trimesh.creation.box(extents=(10, 20, 30))
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    top = np.all(v[f][:, :, 2] > 14.9, axis=1)
    V, F, C, filled, holes = close_holes(v, f[~top], table_z_mm=-15.0)
    chk = check_mesh(V, F)
    assert chk.ok, chk.summary()
    assert filled.sum() >= 2 and holes[0]["kind"] == "quad" and holes[0]["area_mm2"] == pytest.approx(200.0)
    assert boundary_loops(F, len(V)) == []


def test_bad_input_is_one_clear_error():
    cloud, steps, cams = grid_scan(cylinder(rows=10), 10, columns=20)
    with pytest.raises(FabScanError, match="needs each point's frame"):
        mesh_range_grid(PointCloud(cloud.positions, normals=cloud.normals), steps, SPR)
    with pytest.raises(FabScanError, match="too few to mesh"):
        mesh_range_grid(cloud.select(np.arange(50)), steps, SPR)
    with pytest.raises(FabScanError, match="not among the"):
        mesh_range_grid(cloud, steps[:5], SPR)


def test_mesh_files_carry_vertex_colours(tmp_path):
    from reconstruct.export import write_mesh

    box = trimesh.creation.box(extents=(10, 20, 30))
    rgb = (np.arange(len(box.vertices) * 3).reshape(-1, 3) * 7 % 256).astype(np.uint8)
    for name in ("mesh.ply", "mesh.obj", "mesh.stl"):
        w = write_mesh(tmp_path / name, box.vertices, box.faces, vertex_colors=rgb)
        assert w.colours is (name != "mesh.stl")
    back = trimesh.load(tmp_path / "mesh.ply", process=False)
    np.testing.assert_array_equal(np.asarray(back.visual.vertex_colors)[:, :3], rgb)
    obj = trimesh.load(tmp_path / "mesh.obj", process=False)
    np.testing.assert_allclose(np.asarray(obj.visual.vertex_colors)[:, :3], rgb, atol=1)
    with pytest.raises(FabScanError, match="vertex colours must be"):
        write_mesh(tmp_path / "bad.ply", box.vertices, box.faces, vertex_colors=rgb[:3])


def test_mesher_option_is_checked():
    from reconstruct.scan import ReconstructOptions

    with pytest.raises(FabScanError, match="mesher 'marching' is not one of range, poisson"):
        ReconstructOptions(mesher="marching").check()


def test_reconstruct_falls_back_to_poisson_when_the_range_mesh_fails(tmp_path, monkeypatch):
    from acquire.sim import simulate_capture
    from reconstruct import range_mesh
    from reconstruct.scan import ReconstructOptions, reconstruct_capture

    cap = tmp_path / "cap"
    simulate_capture("scan", cap, preset="small", seed=1, scan_positions=24)

    def broken(*a, **k):
        raise FabScanError("the range grid gave no triangles")

    monkeypatch.setattr(range_mesh, "mesh_range_grid", broken)
    res = reconstruct_capture(cap, cap / "truth" / "rig.json", tmp_path / "out",
                              ReconstructOptions(workers=2, colour=False))
    m = res.report["mesh"]
    assert m["mesher"] == "range" and m["used"] == "poisson" and "Poisson instead" in m["fallback"]
    assert m["attempts"][0] == {"mesher": "range", "ok": False, "problems": ["the range grid gave no triangles"]}
    assert m["ok"] and res.mesh_path is not None


def test_profiles_of_several_segments_mesh_a_top_cap():
    # Each frame gives two profiles: the side by image row (segment 0) and the top cap as a second
    # segment, extracted along image columns (integer u, sub-pixel v), stored from the rim inwards.
    # The cap is meshed from its own profiles, not patched.
    side, steps, cams = grid_scan(cylinder(30.0, 1.0, 60.0, 120), 120)
    pos, nrm, frame, pix = [], [], [], []
    for c in range(COLUMNS):
        phi = -2 * math.pi * c / COLUMNS
        for k in range(58):  # r from 29 to 0.5 mm, every 0.5 mm
            r = 29.0 - 0.5 * k
            pos.append((r * math.cos(phi), r * math.sin(phi), 60.0))
            nrm.append((0.0, 0.0, 1.0))
            frame.append(c)
            pix.append((300.0 + k, 50.0 + 0.3 * k))
    n_side = len(side)
    cloud = PointCloud(np.r_[side.positions, pos], normals=np.r_[side.normals, nrm],
                       sigma=np.full(n_side + len(pos), 0.02), frame=np.r_[side.frame, frame],
                       laser=np.zeros(n_side + len(pos), np.int64), pixel=np.r_[side.pixel, pix])
    object.__setattr__(cloud, "segment", np.r_[np.zeros(n_side, np.int64), np.ones(len(pos), np.int64)])
    cams = cams + [0.0, 0.0, 100.0]  # looking down on the cap at ~25 degrees, as a FabScan camera does
    m = mesh_range_grid(cloud, steps, SPR, camera_centres=cams)
    assert m.check.ok, m.check.summary()
    f = m.faces[~m.filled]
    on_cap = (np.abs(m.vertices[f][:, :, 2] - 60.0) < 1e-9).all(axis=1)
    cap_area = float(np.sum(0.5 * np.linalg.norm(np.cross(*(m.vertices[f[on_cap]][:, 1:] - m.vertices[f[on_cap]][:, :1]).transpose(1, 0, 2)), axis=1)))
    assert cap_area > 0.95 * math.pi * (29.0**2 - 0.5**2)  # the cap's measured ring, as measured
    assert m.filled_area_mm2 < math.pi * 30.0**2 + 0.1 * math.pi * 30.0**2  # the bottom, and the rim gaps


def test_measured_only_is_the_full_mesh_before_its_holes_are_closed():
    from reconstruct.range_mesh import edge_rim_points

    cloud, steps, cams = grid_scan(cone(), 160, noise=0.02)
    full = mesh_range_grid(cloud, steps, SPR, camera_centres=cams)
    part = mesh_range_grid(cloud, steps, SPR, camera_centres=cams, measured_only=True)
    assert part.check is None and not part.filled.any() and not part.holes
    assert part.measured_area_mm2 == pytest.approx(full.measured_area_mm2, rel=1e-12)
    # the same measured triangles, on the same cloud points
    got = np.sort(part.point_index[part.faces], axis=1)
    want = np.sort(full.point_index[measured_faces(full)], axis=1)
    assert sorted(map(tuple, got.tolist())) == sorted(map(tuple, want.tolist()))
    # and the same edge rims (the cone's base and top rims)
    np.testing.assert_array_equal(edge_rim_points(part), edge_rim_points(full))
    assert len(edge_rim_points(part)) >= 2 * 64
