"""Registration of two scans of one object taken in different poses: no clicks, no nominal angles.

Frames: each scan is in its own turntable frame (mm, z up the axis, the object resting on z = 0). The
result is the rigid transform from the source scan's frame to the target's, ``x_target = R x_source + t``
(``R_target_source``, ``t_target_source``).

How (chosen by measurement, see docs/multipose.md and bench/bench_multipose.py):

1. **global step, a search over orientations**: both clouds are thinned on a coarse voxel grid (the
   bounding-box diagonal / 35); from each of ``hypotheses`` rotations (uniform over SO(3), fixed seed) with the
   centroids laid on each other, small_gicp's GICP runs twice (correspondences within 3, then 1.5 voxels).
   No turntable angle or pose hint is used: the object may have been turned over any way. The distinct
   end points (two are the same when the source points move less than two voxels RMS between them) are
   ranked by the share of source points that found a partner.
2. **fine step** for the best few: small_gicp's GICP on a fine grid (``fine_voxel_mm``: twice the point
   spacing, at least a third of the coarse voxel), then a point-to-plane Gauss-Newton (nearest target
   point, its normal) over at most ``rank_points`` of the source points, which ranks them; the best one's
   Gauss-Newton is then finished over all points. Each pair is weighted by its σ along the normal
   (``1 / (σ_source² + σ_target²)`` of the points' ``sigma_noise``, or their ``sigma``), with pairs farther than the coarse voxel (at least 3 point spacings: a sparse
   scan's stripes lie several mm apart), normals more than 45° apart, or residuals beyond 4 robust σ left
   out. small_gicp has no per-point weights, hence this last step here (it is also where the covariance
   comes from).
3. **covariance** of the transform: the Gauss-Newton normal matrix's inverse with the residuals
   clustered in cubes of ``cluster_mm`` (a sandwich: what neighbouring points share — the surface between
   samples, a stripe's error — counts once per cube, not once per point), at least the white-noise one
   scaled by the residuals' reduced χ². Parameters: a small rotation vector (rad, target frame) about the
   source points' centroid ``centre_mm`` (target frame), then a translation there (mm).
4. **checks**: the overlap (share of source points with a partner within ``OVERLAP_SIGMAS`` of their
   σ: an absolute gate, so that a loose wrong fit scores low), the fit ratio (RMS of the
   residuals over their σ), the second-best distinct orientation's overlap against the best's
   (``ambiguity_ratio``: a symmetric object fits in several; :data:`RIVAL_CANDIDATES` more search results
   get a short point-to-plane fit to find such a rival; one within :data:`NEAR_RIVAL_RATIO` is a warning), the
   rotation's σ (a surface of revolution leaves one rotation free). Any failed check is a ``problem``: the
   registration is not to be trusted. Where the first fine fits are weak (too little overlap, residuals far
   above σ), :data:`ESCALATE_CANDIDATES` more search results get the fine step first.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from calib.errors import FabScanError
from calib.uncertainty import cluster_score_outer
from reconstruct.pointcloud import PointCloud, median_spacing

OVERLAP_SIGMAS = 3.0  # a source point is on the target's surface when its residual is within this many σ
ESCALATE_CANDIDATES = 9  # more search results refined when the first ones' best fit is weak
RIVAL_CANDIDATES = 12  # further search results checked, cheaply, for a rival orientation
RIVAL_POINTS = 3000  # source points of that check
NEAR_RIVAL_RATIO = 0.8  # a rival with this share of the best's overlap (below ambiguity_ratio) is warned of

__all__ = [
    "RegistrationOptions",
    "Registration",
    "register_clouds",
    "transform_cloud",
    "point_displacement_rms",
    "predicted_displacement_rms",
    "rotation_angle_deg",
]


@dataclass(frozen=True)
class RegistrationOptions:
    """How :func:`register_clouds` searches and when it refuses.

    coarse_voxel_mm: the global search's grid (None: the larger cloud's bounding-box diagonal / 35).
    hypotheses: starting rotations of the search (uniform over SO(3), ``seed``).
    fine_voxel_mm: small_gicp's fine grid (None: twice the target's median point spacing, at least 0.3 mm and
    a third of the coarse voxel).
    refine_candidates: how many of the best distinct search results get the fine step.
    rank_points: the fine step ranks the candidates on at most this many source points (a fixed subsample);
    the chosen one is finished on all.
    min_overlap: the least share of source points that must lie on the target's surface.
    ambiguity_ratio: a second distinct orientation whose overlap is at least this share of the best's
    makes the registration ambiguous.
    max_rotation_sigma_deg / max_translation_sigma_mm: a larger 1-σ (worst direction) is ambiguous.
    max_fit_ratio: residual RMS over the pairs' σ above this: the scans do not fit each other.
    cluster_mm: cube side for the clustered covariance.
    threads: small_gicp's threads (1: on a busy 2-core machine two threads were 3-8x slower).
    """

    coarse_voxel_mm: float | None = None
    hypotheses: int = 128
    seed: int = 0
    fine_voxel_mm: float | None = None
    refine_candidates: int = 3
    rank_points: int = 20_000
    min_overlap: float = 0.15
    ambiguity_ratio: float = 0.9
    max_rotation_sigma_deg: float = 0.5
    max_translation_sigma_mm: float = 0.5
    max_fit_ratio: float = 4.0
    cluster_mm: float = 10.0
    threads: int = 1

    def check(self) -> None:
        """Refuse options that make no sense, in one line."""
        if self.hypotheses < 1:
            raise FabScanError(f"hypotheses must be at least 1, got {self.hypotheses}")
        for name in ("coarse_voxel_mm", "fine_voxel_mm"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise FabScanError(f"{name} must be positive, got {v}")
        if not 0 <= self.min_overlap < 1:
            raise FabScanError(f"min_overlap must be in [0, 1), got {self.min_overlap}")
        if not 0 < self.ambiguity_ratio <= 1:
            raise FabScanError(f"ambiguity_ratio must be in (0, 1], got {self.ambiguity_ratio}")
        if self.rank_points < 100:
            raise FabScanError(f"rank_points must be at least 100, got {self.rank_points}")
        if not self.cluster_mm > 0:
            raise FabScanError(f"cluster_mm must be positive, got {self.cluster_mm}")


@dataclass
class Registration:
    """Where the source scan lies in the target's frame, how well that is known, and whether to trust it.

    R_target_source (3,3), t_target_source (3,) mm: ``x_target = R x_source + t``.
    covariance (6,6): of a small correction ``(rotation vector rad, translation mm)`` applied after the
    transform, the rotation about ``centre_mm`` (3,) (target frame) and the translation of that centre;
    ``covariance_kind`` says how it was estimated.
    overlap: share of the source points with an accepted partner on the target; pairs: how many pairs.
    rms_mm: RMS of the point-to-plane residuals; sigma_rms_mm: RMS of the pairs' σ; fit_ratio: RMS of
    residual/σ (about 1 when the σ are honest and the scans fit).
    sigma_rotation_deg / sigma_translation_mm: the worst direction's 1-σ.
    predicted_rms_mm: the RMS displacement over the source points that the covariance predicts.
    candidates: the distinct search results (overlap, rotation from the chosen one in degrees), best first.
    problems: why the registration cannot be trusted (empty: it can); warnings: what a user should know.
    """

    R_target_source: np.ndarray
    t_target_source: np.ndarray
    covariance: np.ndarray
    covariance_kind: str
    centre_mm: np.ndarray
    overlap: float
    pairs: int
    rms_mm: float
    sigma_rms_mm: float
    fit_ratio: float
    sigma_rotation_deg: float
    sigma_translation_mm: float
    predicted_rms_mm: float
    candidates: list[dict[str, float]]
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    sigma_source: str = "sigma_noise"

    @property
    def trusted(self) -> bool:
        return not self.problems

    @property
    def T_target_source(self) -> np.ndarray:
        """The 4x4 homogeneous transform."""
        T = np.eye(4)
        T[:3, :3] = self.R_target_source
        T[:3, 3] = self.t_target_source
        return T

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready summary (mm, degrees where a key says ``_deg``)."""
        return {
            "R_target_source": self.R_target_source.tolist(),
            "t_target_source": self.t_target_source.tolist(),
            "covariance": self.covariance.tolist(),
            "covariance_kind": self.covariance_kind,
            "covariance_parameters": "rotation vector (rad, target frame) about centre_mm, then translation of "
                                     "centre_mm (mm); a correction applied after the transform",
            "centre_mm": self.centre_mm.tolist(),
            "overlap": self.overlap,
            "pairs": self.pairs,
            "rms_mm": self.rms_mm,
            "sigma_rms_mm": self.sigma_rms_mm,
            "fit_ratio": self.fit_ratio,
            "sigma_source": self.sigma_source,
            "sigma_rotation_deg": self.sigma_rotation_deg,
            "sigma_translation_mm": self.sigma_translation_mm,
            "predicted_rms_mm": self.predicted_rms_mm,
            "rotation_deg": rotation_angle_deg(self.R_target_source),
            "candidates": self.candidates,
            "trusted": self.trusted,
            "problems": self.problems,
            "warnings": self.warnings,
            "seconds": self.seconds,
        }


# ---------------------------------------------------------------- small helpers


def rotation_angle_deg(R: np.ndarray) -> float:
    """The angle (degrees) of a rotation matrix (3,3)."""
    c = (np.trace(np.asarray(R)) - 1.0) / 2.0
    return float(np.degrees(math.acos(min(1.0, max(-1.0, c)))))


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _exp_so3(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    K = _skew(w)
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + math.sin(th) / th * K + (1 - math.cos(th)) / th**2 * (K @ K)


def transform_cloud(cloud: PointCloud, R: np.ndarray, t: np.ndarray) -> PointCloud:
    """The cloud moved by ``x' = R x + t`` (mm): positions and normals; the other attributes as they are."""
    from dataclasses import replace

    R = np.asarray(R, float)
    t = np.asarray(t, float)
    return replace(cloud, positions=cloud.positions @ R.T + t,
                   normals=None if cloud.normals is None else cloud.normals @ R.T,
                   covariance=None if cloud.covariance is None else R @ cloud.covariance @ R.T,
                   noise=None if cloud.noise is None else cloud.noise @ R.T)


def point_displacement_rms(R1: np.ndarray, t1: np.ndarray, R2: np.ndarray, t2: np.ndarray,
                           points: np.ndarray) -> float:
    """RMS over ``points`` (N,3) mm of the distance between where two rigid transforms put them (mm)."""
    p = np.asarray(points, float)
    d = p @ (np.asarray(R1) - np.asarray(R2)).T + (np.asarray(t1) - np.asarray(t2))
    return float(np.sqrt(np.mean(np.einsum("ij,ij->i", d, d))))


def predicted_displacement_rms(covariance: np.ndarray, centre_mm: np.ndarray, points: np.ndarray) -> float:
    """RMS displacement (mm) over ``points`` (N,3, in the target frame) that a registration covariance
    (6,6: rotation about ``centre_mm``, translation; see :class:`Registration`) predicts:
    ``sqrt(mean_i trace(J_i C J_iᵀ))`` with ``J_i = [-[p_i - c]×, I]``."""
    C = np.asarray(covariance, float)
    q = np.asarray(points, float) - np.asarray(centre_mm, float)
    Crr, Crt, Ctt = C[:3, :3], C[:3, 3:], C[3:, 3:]
    # trace([q]x Crr [q]xᵀ) = |q|² tr(Crr) - qᵀ Crr q ; cross term: -2 tr([q]x Crt)
    qq = np.einsum("ij,ij->i", q, q)
    rr = qq * np.trace(Crr) - np.einsum("ij,jk,ik->i", q, Crr, q)
    A = Crt - Crt.T  # tr([q]x M) = q · (M_zy - M_yz, M_xz - M_zx, M_yx - M_xy)
    cross = 2.0 * (q[:, 0] * A[2, 1] + q[:, 1] * A[0, 2] + q[:, 2] * A[1, 0])
    return float(np.sqrt(max(0.0, float(np.mean(rr + cross + np.trace(Ctt))))))


# ---------------------------------------------------------------- the global search


def _require(cloud: PointCloud, name: str) -> None:
    if len(cloud) < 50:
        raise FabScanError(f"{name}: only {len(cloud)} points — too few to register (need 50)")
    if not np.all(np.isfinite(cloud.positions)):
        raise FabScanError(f"{name}: holds points that are not finite numbers")


def _search(target: np.ndarray, source: np.ndarray, voxel: float, options: RegistrationOptions
            ) -> list[tuple[float, np.ndarray]]:
    """The distinct results of coarse GICP from ``options.hypotheses`` rotations: (overlap, T 4x4), best first."""
    import small_gicp
    from scipy.spatial.transform import Rotation

    tgt, tree = small_gicp.preprocess_points(target, voxel, num_neighbors=10, num_threads=options.threads)
    src, _ = small_gicp.preprocess_points(source, voxel, num_neighbors=10, num_threads=options.threads)
    ps = src.points()[:, :3]
    if len(ps) < 10 or tgt.size() < 10:
        raise FabScanError(f"the scans are too small for a {voxel:.1f} mm search grid (set a finer one)")
    ct = target.mean(axis=0)
    cs = source.mean(axis=0)
    rotations = Rotation.random(options.hypotheses, random_state=options.seed).as_matrix()
    rotations[0] = np.eye(3)  # the scans as they lie is one of the hypotheses
    found: list[tuple[float, np.ndarray]] = []
    for R in rotations:
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = ct - R @ cs
        r = small_gicp.align(tgt, src, tree, T, registration_type="GICP", max_correspondence_distance=3 * voxel,
                             max_iterations=15, num_threads=options.threads)
        r = small_gicp.align(tgt, src, tree, r.T_target_source, registration_type="GICP",
                             max_correspondence_distance=1.5 * voxel, max_iterations=15, num_threads=options.threads)
        found.append((r.num_inliers / len(ps), np.array(r.T_target_source)))
    found.sort(key=lambda x: -x[0])
    distinct: list[tuple[float, np.ndarray]] = []
    for score, T in found:
        if all(point_displacement_rms(T[:3, :3], T[:3, 3], U[:3, :3], U[:3, 3], ps) > 2 * voxel for _, U in distinct):
            distinct.append((score, T))
    return distinct


# ---------------------------------------------------------------- the fine step


def _sigmas(cloud: PointCloud) -> tuple[np.ndarray | None, str]:
    if cloud.sigma_noise is not None:
        return cloud.sigma_noise, "sigma_noise"
    if cloud.sigma is not None:
        return cloud.sigma, "sigma"
    return None, "none"


@dataclass
class _Fit:
    R: np.ndarray
    t: np.ndarray
    H: np.ndarray
    meat: np.ndarray
    chi2: float
    n: int
    overlap: float
    rms: float
    sigma_rms: float
    centre: np.ndarray


def _point_to_plane(target: PointCloud, tree: cKDTree, source: PointCloud, R: np.ndarray, t: np.ndarray,
                    max_d: float, spacing: float, cluster_mm: float, iterations: int = 6) -> _Fit:
    """σ-weighted point-to-plane Gauss-Newton from (R, t), with the normal matrix and the clustered meat;
    pairs up to ``max_d`` mm apart (a turntable scan's stripes lie a stripe gap apart: the nearest target
    point of a source point between two stripes is that far, its tangent plane still the surface)."""
    s_t, _ = _sigmas(target)
    s_s, _ = _sigmas(source)
    no_sigma_mm = 0.25 * spacing  # without σ: a quarter of the point spacing for every pair
    nt_all = target.normals
    ps0 = source.positions
    ns0 = source.normals
    scale = None  # robust σ of the residuals in units of the pairs' σ
    for it in range(iterations + 1):
        p = ps0 @ R.T + t
        d, j = tree.query(p, k=1, distance_upper_bound=max_d, workers=2)
        ok = np.isfinite(d)
        idx = np.flatnonzero(ok)
        j = j[ok]
        q = target.positions[j]
        n = nt_all[j]
        x = p[idx]
        if ns0 is not None:
            ns = ns0[idx] @ R.T
            agree = np.einsum("ij,ij->i", ns, n) > math.cos(math.radians(45.0))
            idx, j, q, n, x, ns = idx[agree], j[agree], q[agree], n[agree], x[agree], ns[agree]
            # the symmetric objective (Rusinkiewicz 2019): the residual along the mean of the two normals is
            # exact to second order for points on a curved surface, where the target's tangent plane at its
            # nearest point is off by curvature x lateral distance^2 / 2 between a sparse scan's stripes (90
            # steps, the bunny: observed/predicted error 1.99 -> 1.44 over 10 seeds, error 0.057 -> 0.034 mm)
            n = n + ns
            n /= np.linalg.norm(n, axis=1, keepdims=True)
        r = np.einsum("ij,ij->i", x - q, n)
        if s_t is not None and s_s is not None:
            sig = np.sqrt(s_t[j] ** 2 + s_s[idx] ** 2)
        else:
            sig = np.full(len(r), no_sigma_mm)
        z = r / sig
        med = float(np.median(np.abs(z))) if len(z) else 0.0
        scale = max(1.4826 * med, 1e-9)
        keep = np.abs(z) <= 4.0 * max(scale, 1.0)
        on_surface = int(np.count_nonzero(np.abs(z) <= OVERLAP_SIGMAS))  # overlap: an absolute gate, so that
        idx, q, n, x, r, sig = idx[keep], q[keep], n[keep], x[keep], r[keep], sig[keep]  # a loose fit scores low
        if len(r) < 10:
            raise FabScanError("the scans have fewer than 10 point pairs after alignment — no overlap")
        c = x.mean(axis=0)
        J = np.hstack([np.cross(x - c, n), n])  # d r / d (rotation about c, translation)
        w = 1.0 / sig**2
        H = (J * w[:, None]).T @ J
        g = J.T @ (w * r)
        if it == iterations:
            break
        try:
            delta = -np.linalg.solve(H + 1e-12 * np.eye(6) * np.trace(H), g)
        except np.linalg.LinAlgError:
            break
        dR = _exp_so3(delta[:3])
        # x' = dR (x - c) + c + dt, applied to R x0 + t
        R = dR @ R
        t = dR @ (t - c) + c + delta[3:]
    # clustered meat: residuals summed per cube, so that what neighbours share counts once
    _, cell = np.unique(np.floor(x / cluster_mm).astype(np.int64), axis=0, return_inverse=True)
    meat, G = cluster_score_outer(J * (w * r)[:, None], cell.reshape(-1))
    meat = meat * (G / max(G - 1, 1))  # the usual small-sample factor of a clustered sandwich
    chi2 = float(np.sum(w * r**2))
    return _Fit(R, t, H, meat, chi2, len(r), on_surface / len(ps0), float(np.sqrt(np.mean(r**2))),
                float(np.sqrt(np.mean(sig**2))), c)


def _fine(target: PointCloud, tree: cKDTree, source: PointCloud, T: np.ndarray, spacing: float,
          voxel_fine: float, voxel_coarse: float, options: RegistrationOptions, tgt_sg, tgt_tree, src_sg) -> _Fit:
    """GICP on the fine grid from a search result, then the point-to-plane step over ``source`` (the
    ranking subsample)."""
    import small_gicp

    r = small_gicp.align(tgt_sg, src_sg, tgt_tree, T, registration_type="GICP",
                         max_correspondence_distance=max(1.5 * voxel_coarse, 4 * voxel_fine), max_iterations=30,
                         num_threads=options.threads)
    r = small_gicp.align(tgt_sg, src_sg, tgt_tree, r.T_target_source, registration_type="GICP",
                         max_correspondence_distance=2 * voxel_fine, max_iterations=30, num_threads=options.threads)
    T = np.array(r.T_target_source)
    return _point_to_plane(target, tree, source, T[:3, :3], T[:3, 3], max(3.0 * spacing, voxel_coarse),
                           spacing, options.cluster_mm)


def _rivals(target: PointCloud, tree: cKDTree, ranking: PointCloud, chosen: _Fit,
            candidates: list[tuple[float, np.ndarray]], spacing: float, max_d: float, apart: float,
            options: RegistrationOptions) -> list[_Fit]:
    """Search results that, after a point-to-plane fit on :data:`RIVAL_POINTS` of the ranking points, lie
    more than ``apart`` mm (RMS over those points) from ``chosen`` and overlap the target about as well: their
    overlap is returned scaled to the ranking points' (chosen's overlap there over its overlap on the
    subsample), so that they compare with the other fits."""
    if not candidates:
        return []
    n = min(RIVAL_POINTS, len(ranking))
    sub = ranking.select(np.sort(np.random.default_rng(options.seed + 1).choice(len(ranking), n, replace=False)))
    try:
        base = _point_to_plane(target, tree, sub, chosen.R, chosen.t, max_d, spacing, options.cluster_mm,
                               iterations=0).overlap
    except FabScanError:
        return []
    if base <= 0:
        return []
    out = []
    for _, T in candidates:
        try:
            f = _point_to_plane(target, tree, sub, T[:3, :3], T[:3, 3], max_d, spacing, options.cluster_mm,
                                iterations=8)
        except FabScanError:
            continue
        if point_displacement_rms(f.R, f.t, chosen.R, chosen.t, sub.positions) > apart:
            out.append(replace(f, overlap=f.overlap * chosen.overlap / base))
    return out


def _normals_or_estimate(cloud: PointCloud) -> PointCloud:
    if cloud.normals is not None:
        return cloud
    from reconstruct.pointcloud import pca_normals

    return cloud.with_normals(pca_normals(cloud.positions, 16))


def register_clouds(target: PointCloud, source: PointCloud, options: RegistrationOptions | None = None, *,
                    target_name: str = "target", source_name: str = "source") -> Registration:
    """Register ``source`` onto ``target`` (each in its own turntable frame, mm) with no initial guess.

    Both clouds should carry normals (their sign is not used) and per-point σ (``sigma_noise`` or
    ``sigma``, mm along the normal; without them every pair's σ is a quarter of the point spacing).
    Returns a :class:`Registration` whose ``problems`` list why it cannot be trusted (empty when it can);
    it raises FabScanError (one line) only for clouds it cannot work on (too few points, not finite).
    See the module's docstring for the method.
    """
    options = options or RegistrationOptions()
    options.check()
    _require(target, target_name)
    _require(source, source_name)
    import small_gicp

    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    target = _normals_or_estimate(target)
    source = _normals_or_estimate(source)
    diag = max(float(np.linalg.norm(np.ptp(c.positions, axis=0))) for c in (target, source))
    voxel = options.coarse_voxel_mm or max(diag / 35.0, 0.5)
    spacing = median_spacing(target.positions)
    fine = options.fine_voxel_mm or max(2.0 * spacing, 0.3, voxel / 3.0)
    distinct = _search(target.positions, source.positions, voxel, options)
    seconds["search"] = time.perf_counter() - t0

    t1 = time.perf_counter()
    tree = cKDTree(target.positions)
    tgt_sg, tgt_tree = small_gicp.preprocess_points(target.positions, fine, num_neighbors=10, num_threads=options.threads)
    src_sg, _ = small_gicp.preprocess_points(source.positions, fine, num_neighbors=10, num_threads=options.threads)
    ranking = source
    if len(source) > options.rank_points:  # a fixed subsample ranks the candidates; the chosen is finished on all
        keep = np.sort(np.random.default_rng(options.seed).choice(len(source), options.rank_points, replace=False))
        ranking = source.select(keep)
    fits: list[_Fit] = []

    def refine(candidates: list[tuple[float, np.ndarray]]) -> None:
        for _, T in candidates:
            try:
                fits.append(_fine(target, tree, ranking, T, spacing, fine, voxel, options, tgt_sg, tgt_tree, src_sg))
            except FabScanError:
                continue

    n0 = max(1, options.refine_candidates)
    refine(distinct[:n0])
    tried = n0
    # Where the scans overlap in part, a wrong orientation can lay more of the source near the target on the
    # coarse grid than the right one (a real duck's two half-views: the right one ranked 3rd-5th). When the
    # best fine fit is weak — too little overlap, residuals far above the σ — the next candidates get the
    # fine step too before anything is chosen (a hard case pays for it, an easy one does not).
    if fits and len(distinct) > n0:
        top = max(fits, key=lambda f: f.overlap)
        if top.overlap < 2 * options.min_overlap or top.rms > options.max_fit_ratio * top.sigma_rms:
            refine(distinct[n0:n0 + ESCALATE_CANDIDATES])
            tried += ESCALATE_CANDIDATES
    seconds["fine"] = time.perf_counter() - t1
    if not fits:
        return _no_overlap(source_name, target_name, distinct, seconds)
    fits.sort(key=lambda f: -f.overlap)
    # distinct fine results (the fine step may bring two search results together)
    others = [f for f in fits[1:] if point_displacement_rms(f.R, f.t, fits[0].R, fits[0].t, ranking.positions) > 2 * fine]
    # rivals the fine step did not see: the next search results, each given a short point-to-plane fit on a
    # small subsample, count when they settle elsewhere and fit about as well (a symmetric object's other
    # orientations, where the first ones all settled on one: a real cup's half-views 170° off were trusted)
    others += _rivals(target, tree, ranking, fits[0], distinct[tried:tried + RIVAL_CANDIDATES], spacing,
                      max(3.0 * spacing, voxel), 2 * fine, options)
    best = fits[0]
    if ranking is not source:
        t2 = time.perf_counter()
        try:
            best = _point_to_plane(target, tree, source, best.R, best.t, max(3.0 * spacing, voxel), spacing,
                                   options.cluster_mm, iterations=3)
        except FabScanError:
            return _no_overlap(source_name, target_name, distinct, seconds)
        seconds["finish"] = time.perf_counter() - t2
    sid, s_kind = _sigmas(source)
    tid, t_kind = _sigmas(target)
    sigma_kind = s_kind if s_kind == t_kind else f"{t_kind} / {s_kind}"

    Hinv = np.linalg.pinv(best.H)
    dof = max(best.n - 6, 1)
    white = Hinv * max(1.0, best.chi2 / dof)
    clustered = Hinv @ best.meat @ Hinv
    cov, kind = _larger(clustered, white)
    ev_r = np.linalg.eigvalsh(cov[:3, :3])
    ev_t = np.linalg.eigvalsh(cov[3:, 3:])
    s_rot = float(np.degrees(math.sqrt(max(ev_r[-1], 0.0))))
    s_tr = float(math.sqrt(max(ev_t[-1], 0.0)))
    moved = source.positions @ best.R.T + best.t
    pred = predicted_displacement_rms(cov, best.centre, moved)
    fit_ratio = float(math.sqrt(best.chi2 / max(best.n, 1)))
    candidates = [{"overlap": round(fits[0].overlap, 4), "rotation_from_chosen_deg": 0.0}]  # on the ranking points
    for f in others:
        candidates.append({"overlap": round(f.overlap, 4),
                           "rotation_from_chosen_deg": round(rotation_angle_deg(f.R @ best.R.T), 3)})
    problems: list[str] = []
    warnings: list[str] = []
    pct = f"{100 * best.overlap:.0f} %"
    if best.overlap < options.min_overlap:
        problems.append(f"{source_name} does not overlap {target_name}: at the best alignment found only {pct} of its "
                        f"points lie on {target_name}'s surface (at least {100 * options.min_overlap:.0f} % needed)")
    rivals = [f for f in others if f.overlap >= options.ambiguity_ratio * fits[0].overlap]  # on the same points
    if rivals and not problems:
        f = rivals[0]
        problems.append(f"{source_name} fits {target_name} ambiguously: {len(rivals) + 1} different orientations fit "
                        f"about equally ({100 * fits[0].overlap:.0f} % and {100 * f.overlap:.0f} % overlap, "
                        f"{rotation_angle_deg(f.R @ best.R.T):.0f}° apart) — a symmetric object? scan it in a pose "
                        "or with a mark that breaks the symmetry")
    if not problems and (s_rot > options.max_rotation_sigma_deg or s_tr > options.max_translation_sigma_mm):
        problems.append(f"{source_name} fits {target_name} ambiguously: the fit leaves the pose free along one "
                        f"direction (1-σ {s_rot:.2f}° / {s_tr:.2f} mm; a surface of revolution, a plane?)")
    if not problems and fit_ratio > options.max_fit_ratio:
        problems.append(f"{source_name} does not fit {target_name}: the residuals are {fit_ratio:.1f} times the points' "
                        f"σ (RMS {best.rms:.3f} mm) — another object, or a scan that changed shape?")
    near = [f for f in others if f.overlap >= NEAR_RIVAL_RATIO * fits[0].overlap]
    if not problems and near:
        f = max(near, key=lambda g: g.overlap)
        warnings.append(f"another orientation of {source_name}, {rotation_angle_deg(f.R @ best.R.T):.0f}° from the "
                        f"chosen one, fits {target_name} nearly as well ({100 * f.overlap:.0f} % against "
                        f"{100 * fits[0].overlap:.0f} % overlap): check the merged result — a symmetric object?")
    if not problems and best.overlap < 2 * options.min_overlap:
        warnings.append(f"{source_name} overlaps {target_name} by only {pct}: check the merged result")
    if not problems and fit_ratio > 2.0:
        warnings.append(f"the residuals are {fit_ratio:.1f} times the points' σ: the covariance is scaled by them")
    if sid is None or tid is None:
        warnings.append("the points carry no σ: every pair weighed alike, σ a quarter of the point spacing")
    seconds["total"] = time.perf_counter() - t0
    return Registration(best.R, best.t, cov, kind, best.centre, best.overlap, best.n, best.rms, best.sigma_rms,
                        fit_ratio, s_rot, s_tr, pred, candidates, problems, warnings, seconds, sigma_kind)


def _larger(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, str]:
    """Per direction the larger of two covariances (the larger eigenvalues of ``b^-1/2 a b^-1/2``, at least 1)."""
    w, V = np.linalg.eigh(b)
    w = np.maximum(w, 1e-30)
    S = V @ np.diag(1 / np.sqrt(w)) @ V.T
    m, U = np.linalg.eigh(S @ a @ S)
    if np.all(m <= 1.0):
        return b, "white, scaled by the residuals' reduced chi-square (at least 1)"
    Sinv = V @ np.diag(np.sqrt(w)) @ V.T
    out = Sinv @ U @ np.diag(np.maximum(m, 1.0)) @ U.T @ Sinv
    return 0.5 * (out + out.T), "clustered in cubes, at least the white one"


def _no_overlap(source_name: str, target_name: str, distinct: list, seconds: dict[str, float]) -> Registration:
    nan3 = np.full(3, np.nan)
    best = distinct[0][0] if distinct else 0.0
    return Registration(np.eye(3), np.zeros(3), np.full((6, 6), np.nan), "none", nan3, 0.0, 0, math.nan, math.nan,
                        math.nan, math.nan, math.nan, math.nan,
                        [{"overlap": round(float(s), 4), "rotation_from_chosen_deg": math.nan} for s, _ in distinct[:3]],
                        [f"{source_name} does not overlap {target_name}: no alignment found leaves 10 point pairs on "
                         f"its surface (coarse search best {100 * best:.0f} %)"], [], seconds)
