"""Point clouds in the turntable frame: the container, filtering, normals, merging.

All positions are in the turntable frame, in mm: origin where the rotation axis meets the table
surface, z up along the axis, so the scanned object stands on the plane z = 0. Every function takes
numpy arrays (or a :class:`PointCloud` of them) and returns new ones; nothing is changed in place.

Typical use, after triangulation::

    cloud = filter_scan(cloud, lower_limit_mm=0.5, roi_radius_mm=120, roi_height_mm=200)
    cloud = estimate_normals(cloud)          # local PCA, oriented away from the turntable axis
"""

from __future__ import annotations

import os
from dataclasses import dataclass, fields, replace

import numpy as np
from scipy.spatial import cKDTree

from calib.errors import FabScanError

__all__ = [
    "PointCloud",
    "merge_clouds",
    "lower_limit_mask",
    "remove_below",
    "profile_steps",
    "profile_tangents",
    "table_points_mask",
    "unsupported_mask",
    "cylinder_roi_mask",
    "crop_cylinder",
    "statistical_outlier_mask",
    "remove_statistical_outliers",
    "pca_normals",
    "orient_normals_turntable",
    "estimate_normals",
    "filter_scan",
    "median_spacing",
    "SurfaceScatter",
    "surface_scatter",
]

_CHUNK = 100_000  # points per k-NN/PCA batch: bounds the (chunk, k, 3) neighbour arrays to ~40 MB


@dataclass(frozen=True)
class PointCloud:
    """Points with per-point attributes, in the turntable frame.

    positions: (N,3) float64, mm, turntable frame.
    normals:   (N,3) float64 unit vectors (outward), or None.
    colors:    (N,3) uint8 RGB, or None.
    sigma:     (N,) float64, mm, each point's position standard deviation, or None.
    frame:     (N,) int64, index of the capture frame the point came from, or None.
    laser:     (N,) int64, id of the laser whose line made the point, or None.
    pixel:     (N,2) float64, image coordinates (u, v) of the laser-line sample, px, or None.
    covariance: (N,3,3) float64, mm², each point's position covariance (turntable frame), or None.
                Kept in memory only (no file format here carries it).
    noise:     (N,3) float64, mm, turntable frame: the per-point (independent) part of ``covariance``
               as a vector (its covariance is ``noise noiseᵀ``), or None. In memory only.
    sigma_noise: (N,) float64, mm, the per-point part of ``sigma`` (the rest is shared by all points of
               one calibration: laser plane, turntable axis), or None.
    dimmed:    (N,) bool, the point comes from a stripe row dimmed by a laser shadow's penumbra (centred
               up to the sheet's sigma off the plane: meshed, not written as a point), or None. In memory
               only.
    segment:   (N,) int64, the piece of its frame's stripe the point belongs to (numbered per frame: with
               ``frame``, a piece is the points of one frame with one segment), or None. A piece's points
               are consecutive and in order along it (rows for pieces measured per row, columns for pieces
               measured per column: see :func:`reconstruct.laser_line.extract_stripe`). In memory only.
    """

    positions: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    sigma: np.ndarray | None = None
    frame: np.ndarray | None = None
    laser: np.ndarray | None = None
    pixel: np.ndarray | None = None
    covariance: np.ndarray | None = None
    noise: np.ndarray | None = None
    sigma_noise: np.ndarray | None = None
    dimmed: np.ndarray | None = None
    segment: np.ndarray | None = None

    def __post_init__(self) -> None:
        p = np.asarray(self.positions, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise FabScanError(f"point positions must be an (N,3) array, got shape {p.shape}")
        object.__setattr__(self, "positions", p)
        n = len(p)
        spec = {"normals": (np.float64, (n, 3)), "colors": (np.uint8, (n, 3)), "sigma": (np.float64, (n,)),
                "frame": (np.int64, (n,)), "laser": (np.int64, (n,)), "pixel": (np.float64, (n, 2)),
                "covariance": (np.float64, (n, 3, 3)), "noise": (np.float64, (n, 3)),
                "sigma_noise": (np.float64, (n,)), "dimmed": (np.bool_, (n,)), "segment": (np.int64, (n,))}
        for name, (dtype, shape) in spec.items():
            value = getattr(self, name)
            if value is None:
                continue
            if name == "colors":
                value = np.asarray(value)
                if value.dtype != np.uint8:
                    if np.issubdtype(value.dtype, np.floating) and value.size and value.max() <= 1.0:
                        value = np.round(value * 255.0)
                    value = np.clip(value, 0, 255).astype(np.uint8)
            else:
                value = np.asarray(value, dtype=dtype)
            if value.shape != shape:
                raise FabScanError(f"point {name} must have shape {shape}, got {value.shape}")
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return len(self.positions)

    def attributes(self) -> dict[str, np.ndarray]:
        """The per-point arrays that are present, by field name (positions first)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}

    def select(self, index: np.ndarray) -> PointCloud:
        """The points picked by a boolean mask (N,) or an integer index array, with all their attributes."""
        index = np.asarray(index)
        return PointCloud(**{k: v[index] for k, v in self.attributes().items()})

    def with_normals(self, normals: np.ndarray) -> PointCloud:
        """The same points with `normals` (N,3) replaced."""
        return replace(self, normals=normals)


def merge_clouds(clouds: list[PointCloud]) -> PointCloud:
    """Concatenate clouds (all in the same frame). An attribute is kept only if every cloud has it."""
    clouds = [c for c in clouds]
    if not clouds:
        raise FabScanError("no point clouds to merge")
    names = [f.name for f in fields(PointCloud)]
    merged = {}
    for name in names:
        values = [getattr(c, name) for c in clouds]
        if all(v is not None for v in values):
            merged[name] = np.concatenate(values, axis=0)
    return PointCloud(**merged)


# ---------------------------------------------------------------- filtering: table, ROI, outliers


def lower_limit_mask(positions: np.ndarray, lower_limit_mm: float = 0.5) -> np.ndarray:
    """(N,) bool, True for points at or above the lower limit: z >= lower_limit_mm (turntable frame, mm).

    The table surface is z = 0; the limit sits a little above it (FabScan's "Lower Limit") so that the
    laser line on the plate and everything below it (the plate's edge, the floor) is dropped.
    """
    return np.asarray(positions, dtype=np.float64)[:, 2] >= lower_limit_mm


def remove_below(cloud: PointCloud, lower_limit_mm: float = 0.5) -> PointCloud:
    """The cloud without the table surface and everything below `lower_limit_mm` (mm above the table)."""
    return cloud.select(lower_limit_mask(cloud.positions, lower_limit_mm))


def profile_steps(positions: np.ndarray, frame: np.ndarray, segment: np.ndarray | None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(N,3) unit directions from each point to the next and to the previous point of its stripe profile
    in 3D (NaN at a piece's ends). positions (N,3) mm (any frame); frame, segment (N,): a piece's points
    consecutive and in order along it, as :func:`reconstruct.scan.triangulate_capture` gives them (segment
    None: one piece per frame)."""
    p = np.asarray(positions, dtype=np.float64)
    n = len(p)
    if n < 2:
        return np.full((n, 3), np.nan), np.full((n, 3), np.nan)
    key = np.asarray(frame, dtype=np.int64) * (1 << 20) + (0 if segment is None else np.asarray(segment, np.int64))
    same = key[1:] == key[:-1]
    step = np.where(same[:, None], p[1:] - p[:-1], np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        step = step / np.linalg.norm(step, axis=1)[:, None]
    fwd = np.vstack([step, np.full((1, 3), np.nan)])
    bwd = np.vstack([np.full((1, 3), np.nan), -step])
    return fwd, bwd


def profile_tangents(positions: np.ndarray, frame: np.ndarray, segment: np.ndarray | None) -> np.ndarray:
    """(N,3) unit tangents of each point's stripe profile in 3D: the direction from the point before it
    to the point after it in the same piece of the same frame (one-sided at a piece's ends; NaN for a piece
    of one point); see :func:`profile_steps` for the arguments."""
    fwd, bwd = profile_steps(positions, frame, segment)
    t = np.where(np.isnan(fwd), 0.0, fwd) - np.where(np.isnan(bwd), 0.0, bwd)
    norm = np.linalg.norm(t, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = t / norm[:, None]
    out[~(norm > 0)] = np.nan
    return out


TABLE_MAX_SLOPE = 0.5
"""A low point is the table's own stripe where its profile runs within 30 degrees of horizontal (|t_z| <= 0.5):
the stripe on the plate is flat, an object's side rising from the plate is steep."""

RISE_MM = 2.0
"""... and when its stretch of stripe (between points of the table's flat stripe) reaches this far above
``lower_limit_mm``."""

BELOW_TABLE_MM = 0.3
"""Points this far below the table plane are under it (the plate's edge, the floor): dropped whatever their
profile."""


def table_points_mask(positions: np.ndarray, frame: np.ndarray, segment: np.ndarray | None,
                      lower_limit_mm: float = 0.5, below_mm: float = BELOW_TABLE_MM,
                      max_slope: float = TABLE_MAX_SLOPE) -> np.ndarray:
    """(N,) bool, True for the table's own stripe and what is under it, in the turntable frame (mm, z = 0
    the table): points below ``-below_mm``, and points below ``lower_limit_mm`` whose stripe profile runs flat
    towards either neighbour (:func:`profile_steps`, |t_z| <= ``max_slope``; a missing neighbour counts as
    flat) or
    whose stretch of stripe between flat points never rises :data:`RISE_MM` above ``lower_limit_mm`` (the
    plate's rim).

    A plain height cut (:func:`lower_limit_mask`) also takes an object's lowest ``lower_limit_mm``, where
    its side stands on the plate: that stripe rises steeply from the table's, and is kept here.
    """
    p = np.asarray(positions, dtype=np.float64)
    z = p[:, 2]
    low = z < lower_limit_mm
    out = z < -below_mm
    if low.any():
        # flat where the stripe runs flat towards either neighbour: the table's stripe, and the corner where
        # it meets an object (a centre there mixes both; an object's side rises on both sides of a point)
        fwd, bwd = profile_steps(p, frame, segment)
        flat = ~(np.abs(fwd[:, 2]) > max_slope) | ~(np.abs(bwd[:, 2]) > max_slope)  # NaN counts as flat
        # a steep low point belongs to an object when its stretch of stripe rises from there onto it
        # without crossing the table's flat stripe (the plate's own rim, steep too, only falls away below
        # the table, on the far side of the table's stripe)
        table = low & flat
        key = np.asarray(frame, dtype=np.int64) * (1 << 20) + (0 if segment is None else np.asarray(segment, np.int64))
        start = np.ones(len(p), bool)
        start[1:] = (key[1:] != key[:-1]) | (table[1:] != table[:-1])
        stretch = np.cumsum(start) - 1
        top = np.full(int(stretch[-1]) + 1, -np.inf)
        np.maximum.at(top, stretch, z)
        rises = top[stretch] >= lower_limit_mm + RISE_MM
        out |= low & (flat | ~rises)
    return out


SUPPORT_GAPS = 2.5
"""A point needs another frame's point within this many stripe gaps (step angle x its distance from the
axis): the neighbouring stripes, or the next but one where a stripe is missing."""

SUPPORT_STEPS = 2
"""... from the frames this many turntable positions on either side (any laser)."""


def unsupported_mask(positions: np.ndarray, frame: np.ndarray, frame_step: np.ndarray, steps_per_revolution: int,
                     *, min_radius_mm: float = 0.5) -> np.ndarray:
    """(N,) bool, True for points that no neighbouring frame confirms: outliers of a turntable scan.

    positions (N,3) mm in the turntable frame; frame (N,) the frame of each point; frame_step (F,) each
    frame's turntable step (microsteps), indexed by ``frame``. A point on the surface is seen again, a step
    later, on the next stripe; a reflection, a mixed pixel at a depth edge, speckle, are not. A point is
    unsupported when no point of the frames up to :data:`SUPPORT_STEPS` turntable positions away (either
    side, wrapping over a full turn) lies within ``max(SUPPORT_GAPS x gap, 4 x spacing, min_radius_mm)``,
    gap = the scan's median step angle x the point's distance from the axis, spacing its frame's median
    spacing along the stripe. Unlike a statistical rule on neighbour distances, a sparse but confirmed
    part of the surface (a cap seen at a grazing angle, the edges) is kept. A scan at one turntable
    position cannot confirm anything: all False.
    """
    from scipy.spatial import cKDTree

    p = np.asarray(positions, dtype=np.float64)
    fr = np.asarray(frame, dtype=np.int64)
    steps = np.asarray(frame_step, dtype=np.int64)[fr]
    uniq = np.unique(steps)
    out = np.zeros(len(p), bool)
    if len(uniq) < 2 or len(p) == 0:
        return out
    spr = int(steps_per_revolution)
    gaps = np.diff(uniq)
    angle = 2.0 * np.pi * float(np.median(gaps)) / spr
    full_turn = (uniq[-1] - uniq[0]) + np.median(gaps) >= spr - 0.5
    pos_of = np.searchsorted(uniq, steps)  # each point's position in the step order
    order = np.argsort(pos_of, kind="stable")
    starts = np.searchsorted(pos_of[order], np.arange(len(uniq) + 1))
    members = [order[starts[i]:starts[i + 1]] for i in range(len(uniq))]
    trees = [cKDTree(p[m]) if len(m) else None for m in members]
    rho = np.hypot(p[:, 0], p[:, 1])
    spacing = np.zeros(len(p))
    for i, m in enumerate(members):
        if len(m) >= 2:
            d, _ = trees[i].query(p[m], k=2)
            spacing[m] = np.median(d[:, 1])
    radius = np.maximum.reduce([SUPPORT_GAPS * angle * rho, 4.0 * spacing, np.full(len(p), min_radius_mm)])
    supported = np.zeros(len(p), bool)
    n = len(uniq)
    for i, m in enumerate(members):
        if not len(m):
            continue
        for off in range(-SUPPORT_STEPS, SUPPORT_STEPS + 1):
            j = i + off
            if off == 0:
                continue
            if full_turn:
                j %= n
            elif not 0 <= j < n:
                continue
            if trees[j] is None:
                continue
            todo = m[~supported[m]]
            if not len(todo):
                break
            d, _ = trees[j].query(p[todo], distance_upper_bound=float(radius[todo].max()))
            supported[todo[d <= radius[todo]]] = True
    return ~supported


def cylinder_roi_mask(positions: np.ndarray, radius_mm: float, height_mm: float,
                      z_min_mm: float = -np.inf) -> np.ndarray:
    """(N,) bool, True inside the region-of-interest cylinder about the turntable axis.

    Inside means distance to the z axis <= radius_mm and z_min_mm <= z <= height_mm (turntable frame, mm).
    """
    if radius_mm <= 0 or height_mm <= 0:
        raise FabScanError(f"ROI cylinder needs a positive radius and height, got {radius_mm} and {height_mm} mm")
    p = np.asarray(positions, dtype=np.float64)
    r2 = p[:, 0] ** 2 + p[:, 1] ** 2
    return (r2 <= radius_mm**2) & (p[:, 2] <= height_mm) & (p[:, 2] >= z_min_mm)


def crop_cylinder(cloud: PointCloud, radius_mm: float, height_mm: float) -> PointCloud:
    """The points inside the ROI cylinder of `radius_mm` about the axis, from the table up to `height_mm`."""
    return cloud.select(cylinder_roi_mask(cloud.positions, radius_mm, height_mm))


def statistical_outlier_mask(positions: np.ndarray, k: int = 16, std_ratio: float = 2.0,
                             workers: int = -1) -> np.ndarray:
    """(N,) bool, True for inliers: points whose mean distance to their k nearest neighbours is at most
    mean + std_ratio * std of that distance over the cloud (PCL's StatisticalOutlierRemoval).

    positions: (N,3) mm, any frame. Clouds with k or fewer points are returned all-inlier.
    """
    p = np.asarray(positions, dtype=np.float64)
    if len(p) <= k:
        return np.ones(len(p), dtype=bool)
    tree = cKDTree(p)
    mean_d = np.empty(len(p))
    for s in range(0, len(p), _CHUNK):
        d, _ = tree.query(p[s:s + _CHUNK], k=k + 1, workers=workers)
        mean_d[s:s + _CHUNK] = d[:, 1:].mean(axis=1)  # column 0 is the point itself
    return mean_d <= mean_d.mean() + std_ratio * mean_d.std()


def remove_statistical_outliers(cloud: PointCloud, k: int = 16, std_ratio: float = 2.0) -> PointCloud:
    """The cloud without statistical outliers (see :func:`statistical_outlier_mask`)."""
    return cloud.select(statistical_outlier_mask(cloud.positions, k, std_ratio))


def filter_scan(cloud: PointCloud, *, lower_limit_mm: float = 0.5, roi_radius_mm: float | None = None,
                roi_height_mm: float | None = None, outlier_k: int = 16,
                outlier_std_ratio: float | None = 2.0) -> PointCloud:
    """The usual clean-up of a turntable scan: lower limit, ROI cylinder, then statistical outliers.

    The ROI is applied when `roi_radius_mm` is given (height defaults to unlimited); outlier removal is
    skipped when `outlier_std_ratio` is None. Raises FabScanError when nothing is left.
    """
    keep = lower_limit_mask(cloud.positions, lower_limit_mm)
    if roi_radius_mm is not None:
        keep &= cylinder_roi_mask(cloud.positions, roi_radius_mm, roi_height_mm or np.inf)
    out = cloud.select(keep)
    if outlier_std_ratio is not None and len(out):
        out = out.select(statistical_outlier_mask(out.positions, outlier_k, outlier_std_ratio))
    if len(out) == 0:
        raise FabScanError("no points left after filtering — nothing to mesh")
    return out


# ---------------------------------------------------------------- normals


def median_spacing(positions: np.ndarray, sample: int = 20_000, seed: int = 0, tree: cKDTree | None = None) -> float:
    """Median distance (mm) from a point to its nearest neighbour, estimated on a random subset. ``tree``: a
    cKDTree of ``positions`` already built (reused, not built again)."""
    p = np.asarray(positions, dtype=np.float64)
    if len(p) < 2:
        raise FabScanError("need at least two points to measure the point spacing")
    tree = cKDTree(p) if tree is None else tree
    idx = np.random.default_rng(seed).choice(len(p), size=min(sample, len(p)), replace=False)
    d, _ = tree.query(p[idx], k=2)
    return float(np.median(d[:, 1]))


def _knn(positions: np.ndarray, k: int, workers: int) -> np.ndarray:
    tree = cKDTree(positions)
    idx = np.empty((len(positions), k), dtype=np.int64)
    for s in range(0, len(positions), _CHUNK):
        _, idx[s:s + _CHUNK] = tree.query(positions[s:s + _CHUNK], k=k, workers=workers)
    return idx


def pca_normals(positions: np.ndarray, k: int = 16, workers: int = -1,
                neighbours: np.ndarray | None = None) -> np.ndarray:
    """(N,3) unit normals by local PCA: the smallest-eigenvalue eigenvector of each point's k-NN covariance.

    positions: (N,3) mm. The sign of each normal is arbitrary (see :func:`orient_normals_turntable`).
    `neighbours` (N,k) int may pass a precomputed k-NN index (the point itself included).
    """
    p = np.asarray(positions, dtype=np.float64)
    if len(p) < 3:
        raise FabScanError("need at least three points to estimate normals")
    k = int(min(k, len(p)))
    from reconstruct.normals_kernel import pca_normals_from_neighbours

    idx = _knn(p, k, workers) if neighbours is None else neighbours
    return pca_normals_from_neighbours(p, idx)  # compiled: no (N,k,3) gather, no batched eigh


def orient_normals_turntable(positions: np.ndarray, normals: np.ndarray, *, axis_radius_mm: float = 2.0,
                             min_radial_cos: float = 0.25, neighbours: np.ndarray | None = None,
                             vote_rounds: int = 3) -> np.ndarray:
    """(N,3) normals flipped to point out of the object, for a scan in the turntable frame (mm).

    A turntable scanner sees every surface from outside, roughly horizontally, so a normal is flipped to
    point away from the rotation axis (z) along the horizontal radial direction. Where that is ambiguous
    (points within `axis_radius_mm` of the axis, or normals nearly perpendicular to the radial direction,
    |cos| < `min_radial_cos`, as on tops and undersides) the direction from the cloud's centroid decides,
    then `vote_rounds` rounds of a vote among the k nearest neighbours (if `neighbours` (N,k) is given)
    make those agree with their surroundings.
    """
    p = np.asarray(positions, dtype=np.float64)
    n = np.array(normals, dtype=np.float64, copy=True)
    radial = np.c_[p[:, 0], p[:, 1], np.zeros(len(p))]
    r = np.linalg.norm(radial, axis=1)
    cos_radial = np.einsum("ij,ij->i", n, radial) / np.maximum(r, 1e-12)
    confident = (r > axis_radius_mm) & (np.abs(cos_radial) >= min_radial_cos)
    flip = np.where(confident, cos_radial < 0, np.einsum("ij,ij->i", n, p - p.mean(axis=0)) < 0)
    n[flip] *= -1.0
    ambiguous = np.flatnonzero(~confident)
    if neighbours is not None and len(ambiguous):
        nb = neighbours[ambiguous]
        for _ in range(vote_rounds):
            votes = np.einsum("ij,ikj->i", n[ambiguous], n[nb])  # sum of cosines with the neighbours
            wrong = votes < 0
            if not wrong.any():
                break
            n[ambiguous[wrong]] *= -1.0
    return n


def estimate_normals(cloud: PointCloud, k: int = 16, *, axis_radius_mm: float = 2.0,
                     workers: int = -1, tree: cKDTree | None = None) -> PointCloud:
    """The cloud with normals from local PCA over k neighbours, oriented outward for a turntable scan
    (away from the z axis; see :func:`orient_normals_turntable`). Positions in the turntable frame, mm.
    ``tree``: a cKDTree of the cloud's positions already built (reused)."""
    p = cloud.positions
    if len(p) < 3:
        raise FabScanError("no points left after filtering — nothing to mesh")
    k = int(min(k, len(p)))
    idx, n = _knn_pca(p, k, workers, tree=tree)
    n = orient_normals_turntable(p, n, axis_radius_mm=axis_radius_mm, neighbours=idx)
    return cloud.with_normals(n)


def _knn_pca(p: np.ndarray, k: int, workers: int, chunk: int = 16_384,
             tree: cKDTree | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The k-NN index (N,k) and PCA normals (N,3) of ``p``, chunk by chunk on ``workers`` threads (-1: every
    core), each chunk's query and compiled PCA in one thread (both release the GIL), so that both cores work
    through both. The same result as :func:`_knn` then :func:`pca_normals`."""
    from concurrent.futures import ThreadPoolExecutor

    from reconstruct.normals_kernel import pca_normals_from_neighbours

    p = np.ascontiguousarray(p, dtype=np.float64)
    tree = cKDTree(p) if tree is None else tree
    idx = np.empty((len(p), k), dtype=np.int64)
    normals = np.empty_like(p)

    def one(s: int) -> None:
        e = min(s + chunk, len(p))
        _, idx[s:e] = tree.query(p[s:e], k=k, workers=1)
        normals[s:e] = pca_normals_from_neighbours(p, idx[s:e])

    threads = (os.cpu_count() or 1) if workers is None or workers < 1 else workers
    starts = range(0, len(p), chunk)
    if threads == 1 or len(p) <= chunk:
        for s in starts:
            one(s)
    else:
        with ThreadPoolExecutor(threads) as ex:
            list(ex.map(one, starts))
    return idx, normals


# ---------------------------------------------------------------- scatter about the surface

CHI2_1_MEDIAN = 0.45493642311957283
"""Median of a chi-square variable with one degree of freedom."""

_SCATTER_CHUNK = 2048  # sample points per work unit of surface_scatter


@dataclass(frozen=True)
class SurfaceScatter:
    """What a scan's points say of their own error along the surface normal, beyond their sigmas.

    sigma_mm: the scan-wide extra 1-sigma (mm) that makes each point's residual from the local surface
        of the other frames' points honest (median of the residual squared over its predicted variance
        = the chi-square median); 0 when the sigmas already explain the residuals.
    points: points whose local fit entered the estimate; radius_mm (the median over the points),
        neighbours: the neighbourhood.
    median_ratio: that median ratio with the sigmas alone (CHI2_1_MEDIAN if they were honest; NaN
        when too few points could be fitted).
    """

    sigma_mm: float
    points: int
    radius_mm: float
    neighbours: int
    median_ratio: float


def surface_scatter(positions: np.ndarray, sigma: np.ndarray, frame: np.ndarray, *, radius_mm: float | np.ndarray,
                    neighbours: int = 128, sample: int = 20_000, min_neighbours: int = 12,
                    where: np.ndarray | None = None, seed: int = 0) -> SurfaceScatter:
    """The extra per-point error along the normal (1-sigma, mm) that a scan's points show among themselves.

    positions: (N,3) mm; sigma: (N,) each point's own (not shared) 1-sigma along its normal, mm, e.g. the
    stripe-centre noise; frame: (N,) the frame each point came from; radius_mm: the neighbourhood's
    radius, one for all or (N,) one per point (a turntable scan's stripes are farther apart the farther
    a point is from the axis); where: optional (N,) bool, the points to estimate at (all of them are
    neighbours).

    For up to ``sample`` points: a quadric height field z = a + b x + c y + d x^2 + e x y + f y^2, in the
    local PCA frame, is fitted to the nearest ``neighbours`` points within ``radius_mm`` that come from
    *other* frames (a turntable scan's neighbouring stripes: errors shared along one stripe do not hide
    themselves), and the point's residual r from it is compared with what the sigmas predict,
    var(r) = sigma_i^2 + s^2 + (mean neighbour sigma^2 + s^2) h, h the fit's leverage at the point. The
    extra s solves median(r^2 / var(r)) = CHI2_1_MEDIAN (robust to outliers and to the few points where a
    quadric cannot follow the surface); fits with fewer than ``min_neighbours`` points or h >= 1 are left
    out. An error shared by a whole stripe is found too but read up to ~1.5x high (the neighbours'
    errors then come in a few stripes, not one per point). What it cannot see is an error shared by
    neighbouring frames (the calibration's, a bias that follows the geometry). Raises FabScanError on
    mismatched shapes or a radius that is not positive.
    """
    p = np.asarray(positions, dtype=np.float64)
    s_pt = np.asarray(sigma, dtype=np.float64)
    fr = np.asarray(frame)
    sel = np.ones(len(p), bool) if where is None else np.asarray(where, dtype=bool)
    if p.ndim != 2 or p.shape[1] != 3 or s_pt.shape != (len(p),) or fr.shape != (len(p),) or sel.shape != (len(p),):
        raise FabScanError(f"surface_scatter needs (N,3) positions and (N,) sigma, frame and where, got "
                           f"{p.shape}, {s_pt.shape}, {fr.shape}, {sel.shape}")
    rad = np.broadcast_to(np.asarray(radius_mm, dtype=np.float64), (len(p),))
    if not np.all(rad > 0):
        raise FabScanError("radius_mm must be positive (a number or one per point)")
    k = max(int(min(neighbours, len(p) - 1)), 0)
    cand = np.flatnonzero(sel)
    r_med = float(np.median(rad[cand])) if cand.size else 0.0
    if k < min_neighbours or len(cand) < 100:
        return SurfaceScatter(0.0, 0, r_med, k, float("nan"))
    tree = cKDTree(p)
    rng = np.random.default_rng(seed)
    pick = np.sort(rng.choice(cand, size=min(sample, len(cand)), replace=False))
    chunks = [pick[s:s + _SCATTER_CHUNK] for s in range(0, len(pick), _SCATTER_CHUNK)]

    def one(i: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        # one chunk's query and fits in one thread (batched matmuls release the GIL): both cores work
        dist, idx = tree.query(p[i], k=k + 1, workers=1)
        dist, idx = dist[:, 1:], idx[:, 1:]
        w = ((fr[idx] != fr[i][:, None]) & (dist <= rad[i][:, None])).astype(np.float64)
        n_w = w.sum(axis=1)
        q = p[idx] - p[i][:, None, :]
        m = np.einsum("nk,nki->ni", w, q) / np.maximum(n_w, 1.0)[:, None]
        c = q - m[:, None, :]
        _, vec = np.linalg.eigh(np.matmul((c * w[:, :, None]).transpose(0, 2, 1), c))
        x, y, z = (np.einsum("nki,ni->nk", q, vec[:, :, j]) for j in (1, 2, 0))
        X = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=-1)
        Xw = (X * w[:, :, None]).transpose(0, 2, 1)
        A = np.matmul(Xw, X) + 1e-12 * np.eye(6)
        b = np.matmul(Xw, z[:, :, None])[:, :, 0]
        with np.errstate(all="ignore"):
            A_inv = np.linalg.inv(A)
        return (-np.einsum("nj,nj->n", A_inv[:, 0, :], b),  # the point (at 0) minus the fit there
                A_inv[:, 0, 0], np.einsum("nk,nk->n", w, s_pt[idx] ** 2) / np.maximum(n_w, 1.0), n_w)

    threads = min(os.cpu_count() or 1, len(chunks))
    if threads <= 1:
        parts = [one(i) for i in chunks]
    else:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(threads) as ex:
            parts = list(ex.map(one, chunks))
    res, lev, s_nb, count = zip(*parts)
    r, h, v_nb, n_w = (np.concatenate(a) for a in (res, lev, s_nb, count))
    v_pt = s_pt[pick] ** 2
    ok = (n_w >= min_neighbours) & np.isfinite(r) & np.isfinite(h) & (h > 0) & (h < 1.0)
    if ok.sum() < 100:
        return SurfaceScatter(0.0, int(ok.sum()), r_med, k, float("nan"))
    r2, h, v_nb, v_pt = r[ok] ** 2, h[ok], v_nb[ok], v_pt[ok]

    def ratio(extra2: float) -> float:
        return float(np.median(r2 / np.maximum(v_pt + extra2 + (v_nb + extra2) * h, 1e-30)))

    before = ratio(0.0)
    extra = 0.0
    if before > CHI2_1_MEDIAN:
        lo, hi = 0.0, float(np.sqrt(np.median(r2) / CHI2_1_MEDIAN)) + 1e-9
        for _ in range(50):  # ratio() falls as the extra grows
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ratio(mid * mid) > CHI2_1_MEDIAN else (lo, mid)
        extra = 0.5 * (lo + hi)
    return SurfaceScatter(extra, int(ok.sum()), r_med, k, before)
