"""Round trips of every output format through an independent reader (trimesh, numpy)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import trimesh

from calib.errors import FabScanError
from reconstruct import export
from reconstruct.export import read_pcd, write_mesh, write_point_cloud
from reconstruct.pointcloud import PointCloud

F32 = 1e-4  # mm: PLY/PCD store float32 positions (~4e-6 mm resolution at 60 mm)


@pytest.fixture(scope="module")
def cloud():
    rng = np.random.default_rng(4)
    n = 2000
    p = rng.uniform([-40, -40, 0.5], [40, 40, 60], (n, 3))
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return PointCloud(p, normals=nrm, colors=rng.integers(0, 256, (n, 3), dtype=np.uint8),
                      sigma=rng.uniform(0.01, 0.3, n), sigma_noise=rng.uniform(0.005, 0.01, n), frame=rng.integers(0, 800, n), laser=rng.integers(0, 2, n),
                      pixel=rng.uniform(0, 1280, (n, 2)))


@pytest.mark.parametrize("ascii", [False, True])
def test_ply_points_round_trip_through_trimesh(tmp_path, cloud, ascii):
    path = write_point_cloud(tmp_path / "points.ply", cloud, ascii=ascii)
    head = path.read_bytes()[:400]
    assert (b"format ascii" in head) == ascii and (b"binary_little_endian" in head) != ascii
    assert b"element face" not in head
    loaded = trimesh.load(path)
    assert isinstance(loaded, trimesh.PointCloud)
    np.testing.assert_allclose(loaded.vertices, cloud.positions, atol=F32)
    np.testing.assert_array_equal(loaded.colors[:, :3], cloud.colors)
    data = loaded.metadata["_ply_raw"]["vertex"]["data"]
    raw = {k: np.asarray(data[k]).ravel() for k in ("sigma", "sigma_noise", "nx", "ny", "nz", "frame", "laser", "pixel_u", "pixel_v")}
    np.testing.assert_allclose(raw["sigma"], cloud.sigma, rtol=1e-6)
    np.testing.assert_allclose(raw["sigma_noise"], cloud.sigma_noise, rtol=1e-5)  # ASCII keeps ~7 digits
    np.testing.assert_allclose(np.c_[raw["nx"], raw["ny"], raw["nz"]], cloud.normals, atol=1e-6)
    np.testing.assert_array_equal(raw["frame"], cloud.frame)
    np.testing.assert_array_equal(raw["laser"], cloud.laser)
    np.testing.assert_allclose(np.c_[raw["pixel_u"], raw["pixel_v"]], cloud.pixel, atol=1e-3)


@pytest.mark.parametrize("ascii", [False, True])
def test_pcd_round_trip(tmp_path, cloud, ascii):
    path = write_point_cloud(tmp_path / "points.pcd", cloud, ascii=ascii)
    text = path.read_bytes()
    assert text.startswith(b"# .PCD v0.7") and (b"DATA ascii" in text) == ascii
    got = read_pcd(path)
    np.testing.assert_allclose(np.c_[got["x"], got["y"], got["z"]], cloud.positions, atol=F32)
    np.testing.assert_array_equal(got["colors"], cloud.colors)
    np.testing.assert_allclose(got["sigma"], cloud.sigma, rtol=1e-6)
    np.testing.assert_allclose(got["sigma_noise"], cloud.sigma_noise, rtol=1e-6)
    np.testing.assert_allclose(np.c_[got["normal_x"], got["normal_y"], got["normal_z"]], cloud.normals, atol=1e-6)
    np.testing.assert_array_equal(got["frame"], cloud.frame)


def test_pcd_binary_layout_read_with_numpy(tmp_path, cloud):
    """An independent parse: the header says the layout, numpy reads the records after DATA."""
    path = write_point_cloud(tmp_path / "points.pcd", cloud)
    raw = path.read_bytes()
    head, body = raw.split(b"DATA binary\n", 1)
    fields = dict(line.split(" ", 1) for line in head.decode().splitlines() if not line.startswith("#"))
    names = fields["FIELDS"].split()
    assert names[:3] == ["x", "y", "z"] and int(fields["POINTS"]) == len(cloud)
    types = {"F": "<f4", "I": "<i4"}
    rec = np.frombuffer(body, dtype=[(n, types[t]) for n, t in zip(names, fields["TYPE"].split())])
    np.testing.assert_allclose(rec["z"], cloud.positions[:, 2], atol=F32)
    rgb = rec["rgb"].view(np.uint32)
    np.testing.assert_array_equal((rgb >> 16) & 255, cloud.colors[:, 0])


@pytest.mark.parametrize("leica", [False, True])
def test_pts_round_trip_with_numpy(tmp_path, cloud, leica):
    path = write_point_cloud(tmp_path / "points.pts", cloud, leica_intensity=leica)
    lines = path.read_text().splitlines()
    assert int(lines[0]) == len(cloud) and len(lines) == len(cloud) + 1
    table = np.loadtxt(path, skiprows=1)
    assert table.shape == (len(cloud), 7 if leica else 6)
    np.testing.assert_allclose(table[:, :3], cloud.positions, atol=1e-6)
    np.testing.assert_array_equal(table[:, -3:].astype(np.uint8), cloud.colors)
    if leica:
        assert table[:, 3].min() >= -2048 and table[:, 3].max() <= 2047
    plain = write_point_cloud(tmp_path / "xyz.pts", PointCloud(cloud.positions))
    assert np.loadtxt(plain, skiprows=1).shape == (len(cloud), 3)


@pytest.fixture(scope="module")
def solid():
    s = trimesh.creation.icosphere(4, radius=25.0)
    return s.vertices + [0.0, 0.0, 25.0], s.faces


@pytest.mark.parametrize("name,ascii", [("m.stl", False), ("m.stl", True), ("m.obj", False), ("m.ply", False),
                                        ("m.ply", True)])
def test_mesh_round_trip_through_trimesh(tmp_path, solid, name, ascii):
    v, f = solid
    res = write_mesh(tmp_path / name, v, f, ascii=ascii)
    assert res.check.ok and np.all(res.offset_mm == 0)
    if name.endswith(".stl"):
        assert res.path.read_bytes()[:5] == b"solid" if ascii else len(res.path.read_bytes()) == 84 + 50 * len(f)
    loaded = trimesh.load(res.path, force="mesh")
    assert loaded.is_watertight and loaded.is_winding_consistent
    assert len(loaded.faces) == len(f)
    assert loaded.volume == pytest.approx(res.check.volume_mm3, rel=1e-5)
    np.testing.assert_allclose(np.sort(loaded.vertices, axis=0), np.sort(v, axis=0), atol=F32)


def test_positive_octant_for_stl(tmp_path, solid):
    v, f = solid
    res = write_mesh(tmp_path / "m.stl", v, f, positive_octant=True, margin_mm=1.0)
    loaded = trimesh.load(res.path)
    np.testing.assert_allclose(loaded.bounds[0], [1.0, 1.0, 1.0], atol=F32)
    np.testing.assert_allclose(res.offset_mm, 1.0 - v.min(axis=0))


def test_open_mesh_is_refused_and_nothing_written(tmp_path, solid):
    v, f = solid
    with pytest.raises(FabScanError, match="not watertight"):
        write_mesh(tmp_path / "holey.stl", v, f[3:])
    assert list(tmp_path.iterdir()) == []
    res = write_mesh(tmp_path / "holey.stl", v, f[3:], require_closed=False)
    assert not res.check.watertight and res.path.exists()


def test_atomic_write_leaves_old_file_on_failure(tmp_path, cloud, monkeypatch):
    target = tmp_path / "points.ply"
    target.write_bytes(b"old")

    def boom(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(FabScanError, match="No space left"):
        write_point_cloud(target, cloud)
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["points.ply"]       # no temp file left behind


def test_user_errors(tmp_path, cloud):
    with pytest.raises(FabScanError, match="unknown format"):
        write_point_cloud(tmp_path / "points.xyzzy", cloud)
    with pytest.raises(FabScanError, match="does not exist"):
        write_point_cloud(tmp_path / "nope" / "points.ply", cloud)
    with pytest.raises(FabScanError, match="empty"):
        write_point_cloud(tmp_path / "e.ply", PointCloud(np.zeros((0, 3))))
    assert export.MESH_FORMATS == ("stl", "obj", "ply") and Path(tmp_path).is_dir()
