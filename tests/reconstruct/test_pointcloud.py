"""Point-cloud filtering and normals against synthetic truth (turntable frame, mm)."""

from __future__ import annotations

import numpy as np
import pytest

from calib.errors import FabScanError
from reconstruct.pointcloud import (
    PointCloud, crop_cylinder, estimate_normals, filter_scan, merge_clouds, orient_normals_turntable,
    pca_normals, remove_below, statistical_outlier_mask, surface_scatter)

R, H, SIGMA = 30.0, 70.0, 0.05


def cylinder_side(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Noisy points on the side of a cylinder (radius R, height H) standing at the origin, true normals."""
    th = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(0, H, n)
    nrm = np.c_[np.cos(th), np.sin(th), np.zeros(n)]
    return np.c_[R * nrm[:, :2], z] + rng.normal(0, SIGMA, (n, 1)) * nrm, nrm


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(5)
    obj, nrm = cylinder_side(60_000, rng)
    table = np.c_[rng.uniform(-100, 100, (8000, 2)), rng.normal(0, SIGMA, 8000)]     # the plate, z ≈ 0
    below = np.c_[rng.uniform(-100, 100, (500, 2)), rng.uniform(-30, -1, 500)]       # floor, plate edge
    stray = rng.uniform([-60, -60, 5], [60, 60, 90], (400, 3))                       # specular glints
    stray = stray[np.abs(np.hypot(stray[:, 0], stray[:, 1]) - R) > 3]                # truly off the object
    pts = np.r_[obj, table, below, stray]
    label = np.r_[np.zeros(len(obj)), np.ones(len(table)), np.full(len(below), 2), np.full(len(stray), 3)]
    colors = (rng.random((len(pts), 3)) * 255).astype(np.uint8)
    cloud = PointCloud(pts, colors=colors, sigma=np.full(len(pts), SIGMA), frame=np.arange(len(pts)) % 800,
                       laser=np.arange(len(pts)) % 2, pixel=rng.random((len(pts), 2)) * 1000)
    return cloud, label, nrm


def test_lower_limit_drops_table_and_below(scene):
    cloud, label, _ = scene
    out = remove_below(cloud, 0.5)
    kept = label[np.flatnonzero(cloud.positions[:, 2] >= 0.5)]
    assert np.all(out.positions[:, 2] >= 0.5)
    assert not np.any(np.isin(kept, (1, 2)))                      # no table or floor point survives
    obj_kept = (kept == 0).sum() / (label == 0).sum()
    assert obj_kept == pytest.approx(1 - 0.5 / H, abs=0.005)        # only the object's lowest 0.5 mm goes


def test_filter_scan_counts_against_truth(scene):
    cloud, label, _ = scene
    keep_idx = np.arange(len(cloud))
    tagged = PointCloud(cloud.positions, frame=keep_idx)             # carry the index through the filter
    out = filter_scan(tagged, lower_limit_mm=0.5, roi_radius_mm=80, roi_height_mm=100)
    lab = label[out.frame]
    n_obj_above = ((label == 0) & (cloud.positions[:, 2] >= 0.5)).sum()
    assert (lab == 1).sum() == 0 and (lab == 2).sum() == 0
    assert (lab == 3).sum() <= 0.05 * (label == 3).sum()             # >= 95 % of the strays removed
    assert (lab == 0).sum() >= 0.98 * n_obj_above                    # >= 98 % of the object kept


def test_statistical_outliers_flags_isolated_points():
    rng = np.random.default_rng(1)
    obj, _ = cylinder_side(20_000, rng)
    far = rng.uniform(-200, 200, (50, 3)) + [0, 0, 300]
    inl = statistical_outlier_mask(np.r_[obj, far], k=16, std_ratio=2.0)
    assert not inl[len(obj):].any()
    assert inl[:len(obj)].mean() > 0.97


def test_roi_cylinder(scene):
    cloud, _, _ = scene
    out = crop_cylinder(cloud, 50.0, 60.0)
    r = np.hypot(out.positions[:, 0], out.positions[:, 1])
    assert r.max() <= 50.0 and out.positions[:, 2].max() <= 60.0
    inside = (np.hypot(cloud.positions[:, 0], cloud.positions[:, 1]) <= 50) & (cloud.positions[:, 2] <= 60)
    assert len(out) == inside.sum()
    with pytest.raises(FabScanError):
        crop_cylinder(cloud, -1.0, 60.0)


def test_attributes_follow_selection(scene):
    cloud, _, _ = scene
    out = remove_below(cloud, 0.5)
    idx = np.flatnonzero(cloud.positions[:, 2] >= 0.5)
    np.testing.assert_array_equal(out.colors, cloud.colors[idx])
    np.testing.assert_array_equal(out.pixel, cloud.pixel[idx])
    np.testing.assert_array_equal(out.laser, cloud.laser[idx])


def test_normals_pca_and_outward_orientation():
    rng = np.random.default_rng(2)
    pts, true_n = cylinder_side(40_000, rng)
    # a flat top disc (normals +z) and points near the axis, where the radial direction says nothing
    r = np.sqrt(rng.random(8000)) * (R - 1)
    a = rng.uniform(0, 2 * np.pi, 8000)
    top = np.c_[r * np.cos(a), r * np.sin(a), np.full(8000, H) + rng.normal(0, SIGMA, 8000)]
    cloud = PointCloud(np.r_[pts, top])
    out = estimate_normals(cloud, k=16)
    truth = np.r_[true_n, np.tile([0, 0, 1.0], (8000, 1))]
    cos = np.einsum("ij,ij->i", out.normals, truth)
    assert np.allclose(np.linalg.norm(out.normals, axis=1), 1.0)
    assert (cos > 0).mean() > 0.995                       # oriented outward, tops included
    assert np.median(np.degrees(np.arccos(np.clip(cos, -1, 1)))) < 5.0
    # unoriented PCA normals are right up to sign; orientation then fixes the sign
    raw = pca_normals(cloud.positions, k=16)
    assert np.median(np.abs(np.einsum("ij,ij->i", raw, truth))) > 0.99
    flipped = orient_normals_turntable(cloud.positions, -raw)
    assert (np.einsum("ij,ij->i", flipped, truth)[: len(pts)] > 0).mean() > 0.999


def test_merge_keeps_common_attributes(scene):
    cloud, _, _ = scene
    a = cloud.select(np.arange(100))
    b = PointCloud(cloud.positions[100:150], colors=cloud.colors[100:150])
    m = merge_clouds([a, b])
    assert len(m) == 150 and m.colors is not None and m.sigma is None
    np.testing.assert_array_equal(m.positions, cloud.positions[:150])


def test_user_errors_are_one_line():
    with pytest.raises(FabScanError, match="nothing to mesh"):
        filter_scan(PointCloud(np.zeros((10, 3))), lower_limit_mm=0.5)
    with pytest.raises(FabScanError, match="shape"):
        PointCloud(np.zeros((10, 2)))
    with pytest.raises(FabScanError, match="sigma"):
        PointCloud(np.zeros((10, 3)), sigma=np.zeros(9))


STEP = np.deg2rad(1.8)  # a 200-step scan


def stripe_scan(shape: str, rng: np.random.Generator, extra: float, per_frame: float = 0.0
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A turntable scan of a cylinder (radius R) or a sphere (radius 20 mm): one stripe of points 0.1 mm
    apart per step, each point's own sigma 0.01-0.03 mm, moved along its normal by that noise, an extra
    per-point scatter and an offset shared by the whole stripe. Returns positions, sigma, frame, radius."""
    pos, sig, frame = [], [], []
    for k in range(200):
        th = k * STEP
        if shape == "cylinder":
            z = np.arange(5.0, 45.0, 0.1)
            nrm = np.c_[np.full_like(z, np.cos(th)), np.full_like(z, np.sin(th)), np.zeros_like(z)]
            p = np.c_[R * nrm[:, :2], z]
        else:
            phi = np.arange(0.2, np.pi - 0.2, 0.1 / 20.0)
            nrm = np.c_[np.sin(phi) * np.cos(th), np.sin(phi) * np.sin(th), np.cos(phi)]
            p = 20.0 * nrm + [0.0, 0.0, 25.0]
        s = rng.uniform(0.01, 0.03, len(p))
        e = rng.normal(0.0, 1.0, len(p)) * np.sqrt(s**2 + extra**2) + rng.normal(0.0, per_frame + 1e-12)
        pos.append(p + e[:, None] * nrm)
        sig.append(s)
        frame.append(np.full(len(p), k))
    pos, sig, frame = np.concatenate(pos), np.concatenate(sig), np.concatenate(frame)
    radius = np.maximum(3.0 * STEP * np.hypot(pos[:, 0], pos[:, 1]), 1.0)
    return pos, sig, frame, radius


@pytest.mark.parametrize("shape", ["cylinder", "sphere"])
def test_surface_scatter_finds_the_extra_error_and_no_more(shape: str) -> None:
    rng = np.random.default_rng(5)
    # An offset shared by a stripe is found too, but read high (up to ~1.5x): the neighbours' offsets it
    # is compared with come in a few stripes, not one per point, so their mean varies more than h says.
    for extra, per_frame, lo, hi in ((0.0, 0.0, 0.0, 0.005), (0.02, 0.0, 0.017, 0.023), (0.0, 0.02, 0.018, 0.035)):
        pos, sig, frame, radius = stripe_scan(shape, rng, extra, per_frame)
        ss = surface_scatter(pos, sig, frame, radius_mm=radius, sample=6000)
        assert ss.points > 5000
        # the sigmas alone: honest (median chi-square ratio ~0.455) only without the extra error
        assert lo <= ss.sigma_mm <= hi, (shape, extra, per_frame, ss)
        if extra == per_frame == 0.0:
            assert ss.median_ratio == pytest.approx(0.455, abs=0.05)


def test_surface_scatter_where_and_bad_inputs() -> None:
    pos, sig, frame, radius = stripe_scan("cylinder", np.random.default_rng(6), 0.02)
    none = surface_scatter(pos, sig, frame, radius_mm=radius, where=np.zeros(len(pos), bool))
    assert none.sigma_mm == 0.0 and none.points == 0 and np.isnan(none.median_ratio)
    one = surface_scatter(pos[:5], sig[:5], frame[:5], radius_mm=1.0)
    assert one.sigma_mm == 0.0 and np.isnan(one.median_ratio)
    with pytest.raises(FabScanError, match="needs .N,3. positions"):
        surface_scatter(pos[:, :2], sig, frame, radius_mm=1.0)
    with pytest.raises(FabScanError, match="needs"):
        surface_scatter(pos, sig[:-1], frame, radius_mm=1.0)
    with pytest.raises(FabScanError, match="radius_mm must be positive"):
        surface_scatter(pos, sig, frame, radius_mm=0.0)


# ---------------------------------------------------------------- the table's stripe, and support from neighbouring steps


def _stripe_scan(steps: int = 60, radius: float = 30.0, height: float = 40.0, spr: int = 3200):
    """A synthetic turntable scan of a cylinder standing on the table: per step, one frame whose stripe
    runs along the table (flat, z = 0, from r = 95 to the cylinder), up the side (steep) and over the top
    cap; plus the plate's rim (z 0 to -5 at r = 100). Points in order along each piece; returns positions,
    frame, segment, frame_steps."""
    pos, frame, seg = [], [], []
    for k in range(steps):
        th = 2 * np.pi * k / steps
        c, s = np.cos(th), np.sin(th)
        table = np.column_stack([np.linspace(95, radius + 0.05, 200), np.zeros(200), np.zeros(200)])
        side = np.column_stack([np.full(300, radius), np.zeros(300), np.linspace(0.0, height, 300)])
        cap = np.column_stack([np.linspace(radius, 0, 60), np.zeros(60), np.full(60, height)])
        rim = np.column_stack([np.full(20, 100.0), np.zeros(20), np.linspace(0.0, -5.0, 20)])
        for j, piece in enumerate((rim, table, side, cap)):
            p = piece.copy()
            p[:, :2] = piece[:, :2] @ np.array([[c, s], [-s, c]])
            pos.append(p)
            frame.append(np.full(len(p), k))
            seg.append(np.full(len(p), j))
    steps_of = np.array([int(round(k * spr / steps)) for k in range(steps)])
    return np.concatenate(pos), np.concatenate(frame), np.concatenate(seg), steps_of


def test_table_cut_keeps_the_side_down_to_the_plate() -> None:
    from reconstruct.pointcloud import lower_limit_mask, table_points_mask

    p, frame, seg, _ = _stripe_scan(steps=4)
    table = table_points_mask(p, frame, seg, lower_limit_mm=0.5)
    assert table[seg == 1].all()                      # the table's own stripe
    assert table[seg == 0].all()                      # the plate's rim, under the table
    side = seg == 2
    assert not table[side & (p[:, 2] > 0.2)].any()    # the side, all the way down to the plate
    assert table[side].sum() <= 4                     # but its corner point with the plate, one per frame
    assert not table[seg == 3].any()
    assert (~lower_limit_mask(p, 0.5))[side].sum() > 0  # which the plain height cut takes
    # the plate's rim in one piece with the table's stripe (no kink between them): still the table's,
    # while the side in one piece with the table stays the object's
    merged = np.where(seg == 0, 1, np.where(seg == 2, 1, seg))
    again = table_points_mask(p, frame, merged, lower_limit_mm=0.5)
    assert again[seg == 0].all() and again[seg == 1].all() and not again[side & (p[:, 2] > 0.2)].any()
    # a point with no profile (alone in its piece) is judged flat
    lone = table_points_mask(np.array([[50.0, 0, 0.2]]), np.array([0]), np.array([0]))
    assert lone.all()


def test_unsupported_points_are_outliers_and_a_sparse_cap_is_not() -> None:
    from reconstruct.pointcloud import statistical_outlier_mask, unsupported_mask

    p, frame, seg, steps_of = _stripe_scan()
    keep = seg >= 2
    p, frame = p[keep], frame[keep]
    spr = 3200
    stray = np.array([[0.0, 45.0, 20.0], [10.0, -10.0, 70.0]])  # a reflection in frame 7, a speck in frame 30
    p = np.vstack([p, stray])
    frame = np.concatenate([frame, [7, 30]])
    out = unsupported_mask(p, frame, steps_of, spr)
    assert out[-2:].all() and out[:-2].sum() == 0
    # PCL's statistical rule takes the sparse cap's points too (they are 5x farther apart than the side's)
    stat = ~statistical_outlier_mask(p, 16, 2.0)
    cap = np.concatenate([seg[keep] == 3, [False, False]])
    assert stat[cap].sum() > 0
    # one turntable position: nothing to confirm with
    one = frame == 0
    assert not unsupported_mask(p[one], frame[one], steps_of, spr).any()
