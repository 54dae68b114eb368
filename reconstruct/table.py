"""The table surface, from the laser's own stripe on the table in a scan's frames.

Every scan frame shows the laser crossing the turntable's plate beside the object: a flat stripe that lies
on the table plane. Triangulated with the rig, those points say where the table really is in the rig's
turntable frame — what a turntable calibration without the board's base height (``base_mm``) can only
guess (it then puts the table at the board's lowest row of corners, tens of mm too high) and what a
base height measured with a ruler gets to a fraction of a mm. :func:`estimate_table_plane` finds that
plane; ``reconstruct`` reports it beside the rig's, uses it when the rig's table height is a guess, and
warns when the two disagree by more than 3 sigma (``docs/reconstruct.md``, "The table").

Frame and units: the rig's turntable frame at step 0, mm (z along the axis, up).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from reconstruct.pointcloud import PointCloud, profile_tangents

__all__ = ["TablePlane", "estimate_table_plane", "FLAT_SLOPE"]

FLAT_SLOPE = 0.15
"""A point is on a flat stretch of stripe where its profile's tangent rises less than this (8.6 degrees)."""

BIN_MM = 0.25
MIN_POINTS = 50


@dataclass(frozen=True)
class TablePlane:
    """The table's plane as a scan's stripe shows it, in the rig's turntable frame (mm).

    height_mm: the plane's height on the axis (z at x = y = 0): 0 if the rig's table is right.
    normal: (3,) unit normal, up; tilt_deg its angle to the axis (a plate not square to its shaft).
    points: stripe points on it; frames: how many frames they came from; rms_mm: their scatter about the
    plane; sigma_mm: 1-sigma of ``height_mm`` (the scatter over the square root of the frames: the points
    of one frame share its errors); radius_mm: the radius up to which the stripe covers the table (90th
    percentile).
    """

    height_mm: float
    normal: np.ndarray
    tilt_deg: float
    points: int
    frames: int
    rms_mm: float
    sigma_mm: float
    radius_mm: float

    def to_dict(self) -> dict:
        return {"height_mm": self.height_mm, "normal": [float(v) for v in self.normal], "tilt_deg": self.tilt_deg,
                "points": self.points, "frames": self.frames, "rms_mm": self.rms_mm, "sigma_mm": self.sigma_mm,
                "radius_mm": self.radius_mm}


def estimate_table_plane(cloud: PointCloud, radius_mm: float = 100.0) -> TablePlane | None:
    """The table's plane from a scan's stripe points, or None when the scan shows no table.

    cloud: the scan's triangulated points (turntable frame, mm) with ``frame`` and ``segment`` (the order
    along each piece of stripe, as :func:`reconstruct.scan.triangulate_capture` gives them), before any
    filter; radius_mm: only points this close to the axis (the plate's radius: beyond it lies the floor).

    The points whose stripe runs flat (:data:`FLAT_SLOPE`) are binned by height; the table is the lowest
    height holding at least 5 % of them (and :data:`MIN_POINTS`) whose stripe reaches out at least 70 % as
    far from the axis as any flat stripe does (a cap or a ledge of the object lies nearer the axis than
    the table around it). A plane is then fitted to the points within 1 mm of that height, twice, the
    second time without those beyond 3 robust sigmas.
    """
    if cloud.frame is None or len(cloud) < MIN_POINTS:
        return None
    p = cloud.positions
    r = np.hypot(p[:, 0], p[:, 1])
    t = profile_tangents(p, cloud.frame, cloud.segment)
    flat = (np.abs(t[:, 2]) < FLAT_SLOPE) & (r <= radius_mm)
    if flat.sum() < MIN_POINTS:
        return None
    z, rf = p[flat, 2], r[flat]
    reach = float(np.percentile(rf, 90))
    lo = math.floor(z.min() / BIN_MM)
    idx = np.floor(z / BIN_MM).astype(np.int64) - lo
    counts = np.bincount(idx)
    # a level: a bin and its two neighbours (the stripe's noise spreads a plane over a few bins)
    level = np.convolve(counts, np.ones(3), mode="same")
    need = max(MIN_POINTS, 0.05 * flat.sum())
    table_bin = None
    for b in np.flatnonzero(level >= need):
        if b > 0 and level[b - 1] >= level[b]:
            continue  # not the top of its level
        if b + 1 < len(level) and level[b + 1] > level[b]:
            continue
        near = np.abs(idx - b) <= 1
        if np.percentile(rf[near], 90) >= 0.7 * reach:
            table_bin = b
            break
    if table_bin is None:
        return None
    z0 = (table_bin + lo + 0.5) * BIN_MM
    sel = np.flatnonzero(flat)[np.abs(z - z0) <= 1.0]
    keep = np.ones(len(sel), bool)
    for _ in range(2):
        q = p[sel[keep]]
        c = q.mean(axis=0)
        n = np.linalg.svd(q - c, full_matrices=False)[2][2]
        n = n if n[2] > 0 else -n
        dist = (p[sel] - c) @ n
        s = 1.4826 * np.median(np.abs(dist[keep])) + 1e-9
        keep = np.abs(dist) <= 3.0 * s
    q = p[sel[keep]]
    c = q.mean(axis=0)
    n = np.linalg.svd(q - c, full_matrices=False)[2][2]
    n = n if n[2] > 0 else -n
    if n[2] < math.cos(math.radians(15.0)):
        return None  # no horizontal plane: not a table
    dist = (q - c) @ n
    height = float(c[2] + (n[0] * c[0] + n[1] * c[1]) / n[2])  # where the plane meets the axis
    frames = int(len(np.unique(cloud.frame[sel[keep]])))
    rms = float(np.sqrt(np.mean(dist**2)))
    return TablePlane(height, n, float(math.degrees(math.acos(min(1.0, n[2])))), int(keep.sum()), frames, rms,
                      rms / math.sqrt(max(frames, 1)), float(np.percentile(np.hypot(q[:, 0], q[:, 1]), 90)))
