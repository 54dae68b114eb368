"""How far a scan is from its reference object, and how far the calibration said it would be.

A scan of a reference object (``datasets/objects/*.toml``: a truncated cone, a cylinder or a
sphere) is measured the way the FabScan thesis measured its cone with a caliper, but by fitting:

- :func:`fit_truncated_cone`, :func:`fit_cylinder`, :func:`fit_sphere`: the solid fitted to the
  points by nonlinear least squares with a robust loss (scipy ``least_squares``), then polished by
  plain least squares on the inliers, whose Jacobian gives the covariance and the 1-sigma of every
  dimension. Distances are exact: in the (radius, axial height) half-plane of a solid of revolution,
  the distance to its profile (bottom cap, slanted side, top cap).
- :func:`accuracy_report`: fitted versus nominal dimensions (1-sigma, within tolerance), deviation
  of the points from the fitted surface and from the nominal surface at the fitted pose, coverage
  of the surface; with simulated truth the error against the true surface (points and mesh), and
  the calibration's *honesty*: the RMS of observed error over predicted sigma (1 when the rig's
  uncertainty is right).
- :func:`load_scan`, :func:`load_truth`: the inputs (PLY/PCD/PTS points with an optional per-point
  ``sigma``, STL/OBJ/PLY meshes; a simulated capture's ``truth/``).

Frames and units: everything is in the turntable frame, mm (z up along the rotation axis, the
table surface at z = 0). A solid's *object frame* is that of :mod:`acquire.sim.objects`: z up
along its axis, its base on z = 0, the axis on the z axis (sphere: centre at z = radius);
``x_table = R x_obj + t``. A fitted solid of revolution *rests on the table*: its axis is tilted by
two small angles (a rotation vector ``(a, b, 0)``), its base centre is at ``(x0, y0)`` and the lowest
point of its base rim touches z = 0 (the simulator places objects the same way).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from calib.objects import ReferenceObject, load_object, mesh_distance
from calib.errors import FabScanError, FormatError

__all__ = [
    "FIT_TYPES",
    "Solid",
    "ShapeFit",
    "ConeFit",
    "CylinderFit",
    "SphereFit",
    "fit_truncated_cone",
    "fit_cylinder",
    "fit_sphere",
    "fit_reference",
    "DimensionCheck",
    "DeviationStats",
    "Coverage",
    "TruthComparison",
    "Honesty",
    "HonestyPart",
    "MeshMetrics",
    "AccuracyReport",
    "ScanInput",
    "Truth",
    "load_scan",
    "load_truth",
    "load_reference",
    "accuracy_report",
    "choose_reference",
    "deviation_stats",
    "robust_sigma",
    "nominal_volume_mm3",
    "Verdict",
    "VerdictRow",
    "accuracy_verdict",
]

FIT_TYPES = ("truncated_cone", "cylinder", "sphere")
MIN_POINTS = 100
MIN_CAP_POINTS = 20  # fewer points on a cap than this: the cap counts as unseen
MESH_SAMPLES = 60_000  # surface samples of a mesh input
_P_NAMES = ("x0_mm", "y0_mm", "tilt_a_rad", "tilt_b_rad", "bottom_radius_mm", "slope", "height_mm")


def robust_sigma(x: np.ndarray) -> float:
    """1.4826 x the median absolute deviation from the median (the sigma of the Gaussian part)."""
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return float("nan")
    return float(1.4826 * np.median(np.abs(x - np.median(x))))


def _rotation_from_tilt(a: float, b: float) -> np.ndarray:
    """Rotation (3,3) by the rotation vector (a, b, 0) rad (Rodrigues): the object's z axis tilted."""
    w = np.array([a, b, 0.0])
    th = float(np.linalg.norm(w))
    if th < 1e-15:
        return np.eye(3)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * (K @ K)


def _segment_distance(x: np.ndarray, y: np.ndarray, a: tuple[float, float], b: tuple[float, float]) -> np.ndarray:
    """Distance (N,) from points (x, y) to the segment a-b in a plane."""
    ax, ay = a
    dx, dy = b[0] - ax, b[1] - ay
    L2 = dx * dx + dy * dy
    if L2 <= 0:
        return np.hypot(x - ax, y - ay)
    s = np.clip(((x - ax) * dx + (y - ay) * dy) / L2, 0.0, 1.0)
    return np.hypot(x - ax - s * dx, y - ay - s * dy)


PARTS = ("bottom", "side", "top")


def _profile_distance(r: np.ndarray, s: np.ndarray, rb: float, rt: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance (N,) mm from points at radius ``r`` and axial height ``s`` (object frame) to a
    solid of revolution with radii ``rb``/``rt`` and height ``h`` (negative inside), and the part (N,)
    nearest each point: 0 bottom cap, 1 side, 2 top cap."""
    d = np.stack([
        _segment_distance(r, s, (0.0, 0.0), (rb, 0.0)),
        _segment_distance(r, s, (rb, 0.0), (rt, h)),
        _segment_distance(r, s, (0.0, h), (rt, h)) if rt > 0 else np.full_like(r, np.inf),
    ])
    part = np.argmin(d, axis=0)
    dmin = np.take_along_axis(d, part[None], axis=0)[0]
    with np.errstate(divide="ignore", invalid="ignore"):
        inside = (s >= 0) & (s <= h) & (r <= rb + (rt - rb) * s / h)
    return np.where(inside, -dmin, dmin), part


@dataclass(frozen=True)
class Solid:
    """A reference solid placed in the turntable frame.

    type: ``truncated_cone``, ``cylinder`` or ``sphere``.
    dims: mm; ``bottom_radius_mm``, ``top_radius_mm``, ``height_mm`` (cone), ``radius_mm``,
          ``height_mm`` (cylinder), ``radius_mm`` (sphere).
    R, t: the pose, ``x_table = R x_obj + t`` (mm), object frame as in :mod:`acquire.sim.objects`.
    """

    type: str
    dims: dict[str, float]
    R: np.ndarray
    t: np.ndarray

    @property
    def radii_height(self) -> tuple[float, float, float]:
        """(bottom radius, top radius, height), mm, of a solid of revolution (a sphere: (r, r, 2r))."""
        d = self.dims
        if self.type == "truncated_cone":
            return d["bottom_radius_mm"], d["top_radius_mm"], d["height_mm"]
        if self.type == "cylinder":
            return d["radius_mm"], d["radius_mm"], d["height_mm"]
        return d["radius_mm"], d["radius_mm"], 2 * d["radius_mm"]

    @property
    def axis(self) -> np.ndarray:
        """The object's z axis in the turntable frame (3,), unit."""
        return self.R[:, 2].copy()

    def to_object(self, points: np.ndarray) -> np.ndarray:
        """Points (N,3) from the turntable frame into the object frame (mm)."""
        return (np.asarray(points, float) - self.t) @ self.R

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (N,) mm from points (N,3, turntable frame) to the surface; negative inside."""
        return self.signed_distance_and_part(points)[0]

    def signed_distance_and_part(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance (N,) mm, and the nearest part (N,): 0 bottom, 1 side, 2 top (sphere: all 1)."""
        q = self.to_object(points)
        if self.type == "sphere":
            r = self.dims["radius_mm"]
            return np.linalg.norm(q - [0.0, 0.0, r], axis=1) - r, np.ones(len(q), int)
        rb, rt, h = self.radii_height
        return _profile_distance(np.hypot(q[:, 0], q[:, 1]), q[:, 2], rb, rt, h)

    def surface_coords(self, points: np.ndarray) -> dict[str, np.ndarray]:
        """Where points lie on the solid (object frame): ``azimuth`` (rad, -pi..pi about the axis),
        ``s`` (axial height, mm), ``r`` (distance from the axis, mm); for a sphere also ``polar`` (rad
        from the top, 0..pi) and ``rho`` (distance from the centre, mm)."""
        q = self.to_object(points)
        out = {"azimuth": np.arctan2(q[:, 1], q[:, 0]), "s": q[:, 2], "r": np.hypot(q[:, 0], q[:, 1])}
        if self.type == "sphere":
            c = q - [0.0, 0.0, self.dims["radius_mm"]]
            rho = np.linalg.norm(c, axis=1)
            out["rho"] = rho
            out["polar"] = np.arccos(np.clip(c[:, 2] / np.maximum(rho, 1e-12), -1, 1))
        return out

    def area_mm2(self) -> dict[str, float]:
        """Surface area per part, mm²."""
        if self.type == "sphere":
            return {"surface": 4 * math.pi * self.dims["radius_mm"] ** 2}
        rb, rt, h = self.radii_height
        return {"bottom": math.pi * rb**2, "side": math.pi * (rb + rt) * math.hypot(h, rb - rt),
                "top": math.pi * rt**2}


def nominal_volume_mm3(obj: ReferenceObject) -> float:
    """The reference object's volume (mm³) from its nominal dimensions."""
    p = obj.params
    if obj.type == "truncated_cone":
        rb, rt, h = p["bottom_radius_mm"], p["top_radius_mm"], p["height_mm"]
        return math.pi * h / 3 * (rb * rb + rb * rt + rt * rt)
    if obj.type == "cylinder":
        return math.pi * p["radius_mm"] ** 2 * p["height_mm"]
    if obj.type == "sphere":
        return 4 / 3 * math.pi * p["radius_mm"] ** 3
    raise FabScanError(f"reference type '{obj.type}' has no nominal volume")


# ---------------------------------------------------------------- fits


@dataclass
class ShapeFit:
    """A solid fitted to points (turntable frame, mm).

    solid:         the fitted :class:`Solid` (dims and pose).
    dims, sigma:   fitted dimensions and their 1-sigma (mm; ``tilt_deg``, ``tilt_azimuth_deg`` in degrees),
                   keyed like the reference's fields (``bottom_radius_mm``, ...) plus the placement
                   (``x0_mm``, ``y0_mm`` the base centre, ``tilt_deg``; sphere ``centre_*_mm``).
    params, covariance: the free parameters of the final solve (names, values) and their covariance.
    residuals:     (N,) signed distance mm of every input point from the fitted surface.
    part:          (N,) nearest part, 0 bottom cap, 1 side, 2 top cap.
    inliers:       (N,) bool, points used by the final (plain least-squares) solve.
    robust_sigma_mm: 1.4826 MAD of the residuals, mm.
    top_seen:      points lie on the top cap, so ``height_mm`` is measured; else it is the highest
                   side point's axial height, a lower bound (``height_is_lower_bound``).
    notes:         plain-words remarks about the fit (unseen caps, extrapolations).
    """

    solid: Solid
    dims: dict[str, float]
    sigma: dict[str, float]
    params: dict[str, float]
    covariance: np.ndarray
    residuals: np.ndarray
    part: np.ndarray
    inliers: np.ndarray
    robust_sigma_mm: float
    loss: str
    top_seen: bool = True
    height_is_lower_bound: bool = False
    notes: list[str] = field(default_factory=list)

    @property
    def type(self) -> str:
        return self.solid.type

    @property
    def rms_mm(self) -> float:
        """RMS residual of the inliers, mm."""
        r = self.residuals[self.inliers]
        return float(np.sqrt(np.mean(r * r))) if r.size else float("nan")


class ConeFit(ShapeFit):
    """A fitted truncated cone (see :class:`ShapeFit`)."""

    @property
    def bottom_radius_mm(self) -> float:
        return self.dims["bottom_radius_mm"]

    @property
    def top_radius_mm(self) -> float:
        return self.dims["top_radius_mm"]

    @property
    def height_mm(self) -> float:
        return self.dims["height_mm"]


class CylinderFit(ShapeFit):
    """A fitted cylinder (see :class:`ShapeFit`)."""

    @property
    def radius_mm(self) -> float:
        return self.dims["radius_mm"]

    @property
    def height_mm(self) -> float:
        return self.dims["height_mm"]


class SphereFit(ShapeFit):
    """A fitted sphere (see :class:`ShapeFit`)."""

    @property
    def radius_mm(self) -> float:
        return self.dims["radius_mm"]

    @property
    def centre_mm(self) -> np.ndarray:
        return np.array([self.dims["centre_x_mm"], self.dims["centre_y_mm"], self.dims["centre_z_mm"]])


def _check_points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise FabScanError(f"points must be an (N,3) array in mm, got shape {p.shape}")
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) < MIN_POINTS:
        raise FabScanError(f"only {len(p)} points; fitting a reference object needs at least {MIN_POINTS}")
    return p


def _circle_fit(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """Algebraic (Kåsa) circle fit: centre (cx, cy) and radius, mm."""
    A = np.column_stack([2 * x, 2 * y, np.ones_like(x)])
    sol, *_ = np.linalg.lstsq(A, x * x + y * y, rcond=None)
    cx, cy, c = sol
    return float(cx), float(cy), float(math.sqrt(max(c + cx * cx + cy * cy, 0.0)))


def _initial_revolved(p: np.ndarray, slices: int = 10) -> tuple[float, float, float, float, float, float]:
    """Start for a solid of revolution standing near upright: (x0, y0, a, b, rb, slope) from circle
    fits to horizontal slices of the lower 85% of the points' height range."""
    z = p[:, 2]
    lo, hi = np.percentile(z, 1), np.percentile(z, 99)
    edges = np.linspace(lo + 0.02 * (hi - lo), lo + 0.85 * (hi - lo), slices + 1)
    zc, cs, rs = [], [], []
    for z0, z1 in zip(edges[:-1], edges[1:]):
        m = (z >= z0) & (z < z1)
        if m.sum() < 10:
            continue
        cx, cy, r = _circle_fit(p[m, 0], p[m, 1])
        zc.append(np.mean(z[m])), cs.append((cx, cy)), rs.append(r)
    if len(zc) < 2:
        cx, cy, r = _circle_fit(p[:, 0], p[:, 1])
        return cx, cy, 0.0, 0.0, r, 0.0
    zc, cs, rs = np.array(zc), np.array(cs), np.array(rs)
    # centre(z) = c0 + z * (ux, uy) / uz; radius(z) = rb + slope z
    A = np.column_stack([np.ones_like(zc), zc])
    (cx0, dx), *_ = np.linalg.lstsq(A, cs[:, 0], rcond=None)
    (cy0, dy), *_ = np.linalg.lstsq(A, cs[:, 1], rcond=None)
    (rb, slope), *_ = np.linalg.lstsq(A, rs, rcond=None)
    u = np.array([dx, dy, 1.0]) / math.sqrt(dx * dx + dy * dy + 1)
    th = math.acos(min(1.0, u[2]))
    n = math.hypot(u[0], u[1])
    a, b = (-u[1] / n * th, u[0] / n * th) if n > 1e-12 else (0.0, 0.0)
    if abs(th) > math.radians(20):  # a wild start: assume upright
        a = b = 0.0
    return float(cx0), float(cy0), a, b, float(rb), float(slope)


def _side_top(s: np.ndarray, min_per_bin: int = 20) -> float:
    """Where the side's points end (mm along the axis): above the highest axial bin still holding 90 % of
    the median count per bin, by as much as the points above it make at that density. A rim blurred upward
    by the scanner (stripe on the edge) and lone stray points do not raise it, as the highest point would;
    a rim whose last row is lost does not lower it by a bin."""
    lo, hi = float(np.min(s)), float(np.max(s))
    if hi - lo <= 0 or len(s) < 2 * min_per_bin:
        return hi
    w = max(0.25, min_per_bin * (hi - lo) / len(s))
    edges = np.arange(lo, hi + w, w)
    counts, _ = np.histogram(s, bins=edges)
    full = np.nonzero(counts >= 0.5 * np.median(counts[counts > 0]))[0]
    if not full.size:
        return hi
    k = int(full[-1])
    # the density just below the top (the 3 mm under the last full bin, its last two bins left out; the
    # density along the axis changes with the radius, so not the whole side's)
    n = max(3, int(round(3.0 / w)))
    below = counts[max(0, k - 1 - n):max(0, k - 1)]
    plateau = float(np.median(below)) if below.size else float(counts[k])
    if plateau <= 0:
        return float(min(edges[k + 1], hi))
    # the end of a density that is uniform there lies as far above the last bin still at the plateau as the
    # points above that bin would fill at it: the step's edge to a fraction of a bin; a rim blurred by the
    # optics (which moves points, not their number) leaves it where it is; strays 2 mm above do not count
    at = np.nonzero(counts[: k + 1] >= 0.9 * plateau)[0]
    base = float(edges[int(at[-1]) + 1]) if at.size else float(edges[k + 1])
    above = np.count_nonzero((s >= base) & (s <= base + 2.0))
    return float(min(base + w * above / plateau, hi))


def _revolved_solid(theta: np.ndarray, kind: str) -> Solid:
    x0, y0, a, b, rb, k, h = theta
    R = _rotation_from_tilt(a, b)
    tilt = math.hypot(a, b)
    t = np.array([x0, y0, rb * math.sin(tilt)])  # the base rim's lowest point on z = 0
    if kind == "cylinder":
        return Solid("cylinder", {"radius_mm": rb, "height_mm": h}, R, t)
    return Solid("truncated_cone", {"bottom_radius_mm": rb, "top_radius_mm": rb + k * h, "height_mm": h}, R, t)


def _solve(fun, x0: np.ndarray, loss: str, f_scale: float) -> np.ndarray:
    res = least_squares(fun, x0, loss=loss, f_scale=f_scale, x_scale="jac", method="trf",
                        jac="2-point", max_nfev=200 * (len(x0) + 1))
    return res.x


def _covariance(fun, x: np.ndarray, n_free: int) -> tuple[np.ndarray, np.ndarray]:
    """Plain least-squares solve from ``x``; returns (x, covariance) with the residual variance."""
    res = least_squares(fun, x, loss="linear", x_scale="jac", method="trf", jac="3-point",
                        max_nfev=100 * (len(x) + 1))
    J, r = res.jac, res.fun
    dof = max(len(r) - n_free, 1)
    s2 = float(r @ r) / dof
    try:
        cov = np.linalg.inv(J.T @ J) * s2
    except np.linalg.LinAlgError:
        cov = np.linalg.pinv(J.T @ J) * s2
    return res.x, cov


def _fit_revolved(points: np.ndarray, kind: str, nominal: ReferenceObject | None, loss: str,
                  f_scale_mm: float | None, inlier_k: float) -> ShapeFit:
    p = _check_points(points)
    x0, y0, a, b, rb0, k0 = _initial_revolved(p)
    if kind == "cylinder":
        k0 = 0.0
    if nominal is not None and nominal.type == kind:
        h0 = nominal.params["height_mm"]
        rb_nom = nominal.params.get("bottom_radius_mm", nominal.params.get("radius_mm"))
        if not 0.5 * rb_nom < rb0 < 1.5 * rb_nom:  # a poor start (few slices); trust the nominal
            rb0 = rb_nom
            k0 = 0.0 if kind == "cylinder" else (nominal.params["top_radius_mm"] - rb_nom) / h0
    else:
        h0 = float(np.percentile(p[:, 2], 99.5))
    theta = np.array([x0, y0, a, b, rb0, k0, max(h0, 1.0)])
    free = [0, 1, 2, 3, 4, 6] if kind == "cylinder" else [0, 1, 2, 3, 4, 5, 6]

    def make_fun(idx: list[int], base: np.ndarray, pts: np.ndarray):
        def fun(x: np.ndarray) -> np.ndarray:
            th = base.copy()
            th[idx] = x
            return _revolved_solid(th, kind).signed_distance(pts)
        return fun

    # robust solve: a wide loss scale first (the start may be mm off), then one from the residuals
    fs = f_scale_mm if f_scale_mm is not None else 1.0
    theta[free] = _solve(make_fun(free, theta, p), theta[free], loss, fs)
    sig = robust_sigma(_revolved_solid(theta, kind).signed_distance(p))
    if f_scale_mm is None and loss != "linear":
        fs = max(1.5 * sig, 1e-4)
        theta[free] = _solve(make_fun(free, theta, p), theta[free], loss, fs)
    solid = _revolved_solid(theta, kind)
    d, part = solid.signed_distance_and_part(p)
    sig = robust_sigma(d)
    band = max(inlier_k * sig, 1e-6)
    notes: list[str] = []
    # on the cap proper, not side points that overshoot the rim by their noise
    rim_margin = max(2 * band, 0.5)
    on_cap = (part == 2) & (np.abs(d) < band) & (solid.surface_coords(p)["r"] < solid.radii_height[1] - rim_margin)
    top_seen = int(on_cap.sum()) >= MIN_CAP_POINTS
    if not top_seen:
        # the height is then not measured: fix it at the highest side point (a lower bound)
        side = (part == 1) & (np.abs(d) < band)
        q = solid.to_object(p[side] if side.any() else p)
        theta[6] = _side_top(q[:, 2])
        free = [i for i in free if i != 6]
        notes.append("top cap unseen: height is where the side's points end, a lower bound")
    # polish: plain least squares on the inliers, for the estimate and its covariance
    inl = np.abs(_revolved_solid(theta, kind).signed_distance(p)) < band if loss != "linear" else np.ones(len(p), bool)
    if inl.sum() < len(free) + 10:
        raise FabScanError(f"the points do not fit a {kind.replace('_', ' ')}: only {int(inl.sum())} of "
                           f"{len(p)} lie near the fitted surface")
    if loss != "linear":
        theta[free], cov_free = _covariance(make_fun(free, theta, p[inl]), theta[free], len(free))
    else:
        _, cov_free = _covariance(make_fun(free, theta, p), theta[free], len(free))
    cov = np.zeros((7, 7))
    cov[np.ix_(free, free)] = cov_free
    solid = _revolved_solid(theta, kind)
    d, part = solid.signed_distance_and_part(p)

    x0, y0, a, b, rb, k, h = theta
    tilt = math.hypot(a, b)

    def sd(grad: np.ndarray) -> float:
        return float(math.sqrt(max(grad @ cov @ grad, 0.0)))

    e = np.eye(7)
    u = solid.axis
    dims = {"x0_mm": x0, "y0_mm": y0, "tilt_deg": math.degrees(tilt),
            "tilt_azimuth_deg": math.degrees(math.atan2(u[1], u[0])) % 360.0}
    g_tilt = np.array([0, 0, a / tilt, b / tilt, 0, 0, 0]) if tilt > 1e-12 else np.zeros(7)
    s_tilt = sd(g_tilt) if tilt > 1e-12 else math.sqrt(max(cov[2, 2], cov[3, 3]))
    sigma = {"x0_mm": sd(e[0]), "y0_mm": sd(e[1]), "tilt_deg": math.degrees(s_tilt),
             "tilt_azimuth_deg": math.degrees(s_tilt / tilt) if tilt > 3 * s_tilt else 180.0}
    if kind == "cylinder":
        dims["radius_mm"], sigma["radius_mm"] = rb, sd(e[4])
        cls: type[ShapeFit] = CylinderFit
    else:
        dims["bottom_radius_mm"], sigma["bottom_radius_mm"] = rb, sd(e[4])
        h_top = h
        if not top_seen and nominal is not None and nominal.type == kind:
            h_top = nominal.params["height_mm"]
            notes.append(f"top radius extrapolated along the side to the nominal height {h_top:g} mm")
        dims["top_radius_mm"] = rb + k * h_top
        sigma["top_radius_mm"] = sd(np.array([0, 0, 0, 0, 1, h_top, k]))  # h's row is 0 when h is fixed
        dims["half_angle_deg"] = math.degrees(math.atan(-k))
        sigma["half_angle_deg"] = math.degrees(sd(e[5]) / (1 + k * k))
        solid = Solid("truncated_cone", {"bottom_radius_mm": rb, "top_radius_mm": rb + k * h, "height_mm": h},
                      solid.R, solid.t)
        cls = ConeFit
    dims["height_mm"], sigma["height_mm"] = h, (sd(e[6]) if top_seen else float("nan"))
    names = [_P_NAMES[i] for i in free]
    return cls(solid=solid, dims={k_: float(v) for k_, v in dims.items()}, sigma=sigma,
               params=dict(zip(names, theta[free].tolist())), covariance=cov[np.ix_(free, free)],
               residuals=d, part=part, inliers=inl, robust_sigma_mm=robust_sigma(d[inl]), loss=loss,
               top_seen=top_seen, height_is_lower_bound=not top_seen, notes=notes)


def fit_truncated_cone(points: np.ndarray, nominal: ReferenceObject | None = None, *, loss: str = "soft_l1",
                       f_scale_mm: float | None = None, inlier_k: float = 4.0) -> ConeFit:
    """Fit a truncated cone resting on the table to points (N,3), turntable frame, mm.

    The cone: base centre ``(x0, y0)``, axis tilted by the rotation vector ``(a, b, 0)``, base rim's
    lowest point on z = 0, bottom radius, side slope ``dr/ds`` and height (mm). Robust ``loss``
    (``soft_l1``, ``huber``, ``cauchy``, or ``linear`` for plain least squares) with scale
    ``f_scale_mm`` (default: 1.5 x the robust sigma of the residuals), then plain least squares on the
    points within ``inlier_k`` robust sigmas for the estimate and the covariance (scaled by the residual
    variance). If the top cap holds fewer than 20 points, the height is the highest side point's (a lower
    bound) and the top radius is given at ``nominal``'s height when there is one.
    """
    return _fit_revolved(points, "truncated_cone", nominal, loss, f_scale_mm, inlier_k)  # type: ignore[return-value]


def fit_cylinder(points: np.ndarray, nominal: ReferenceObject | None = None, *, loss: str = "soft_l1",
                 f_scale_mm: float | None = None, inlier_k: float = 4.0) -> CylinderFit:
    """Fit a cylinder resting on the table (axis, radius, height; mm) to points (N,3), turntable frame;
    as :func:`fit_truncated_cone` with the side's slope held at zero."""
    return _fit_revolved(points, "cylinder", nominal, loss, f_scale_mm, inlier_k)  # type: ignore[return-value]


def fit_sphere(points: np.ndarray, nominal: ReferenceObject | None = None, *, loss: str = "soft_l1",
               f_scale_mm: float | None = None, inlier_k: float = 4.0) -> SphereFit:
    """Fit a sphere (centre, radius; mm) to points (N,3), turntable frame, mm (robust, then polished by
    plain least squares on the inliers for the covariance, as :func:`fit_truncated_cone`). ``nominal``
    is not needed; the centre is free (a sphere resting on the table has ``centre_z = radius``)."""
    p = _check_points(points)
    A = np.column_stack([2 * p, np.ones(len(p))])
    sol, *_ = np.linalg.lstsq(A, (p * p).sum(axis=1), rcond=None)
    c0 = sol[:3]
    r0 = math.sqrt(max(sol[3] + c0 @ c0, 1e-6))
    if nominal is not None and nominal.type == "sphere" and not 0.5 < r0 / nominal.params["radius_mm"] < 2:
        r0 = nominal.params["radius_mm"]

    def make_fun(pts: np.ndarray):
        return lambda x: np.linalg.norm(pts - x[:3], axis=1) - x[3]

    x = np.array([*c0, r0])
    fs = f_scale_mm if f_scale_mm is not None else 1.0
    x = _solve(make_fun(p), x, loss, fs)
    if f_scale_mm is None and loss != "linear":
        x = _solve(make_fun(p), x, loss, max(1.5 * robust_sigma(make_fun(p)(x)), 1e-4))
    d = make_fun(p)(x)
    band = max(inlier_k * robust_sigma(d), 1e-6)
    inl = np.abs(d) < band if loss != "linear" else np.ones(len(p), bool)
    if inl.sum() < 14:
        raise FabScanError(f"the points do not fit a sphere: only {int(inl.sum())} of {len(p)} lie near the fitted surface")
    if loss != "linear":
        x, cov = _covariance(make_fun(p[inl]), x, 4)
    else:
        _, cov = _covariance(make_fun(p), x, 4)
    d = make_fun(p)(x)
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    solid = Solid("sphere", {"radius_mm": float(x[3])}, np.eye(3), x[:3] - [0.0, 0.0, x[3]])
    dims = {"centre_x_mm": x[0], "centre_y_mm": x[1], "centre_z_mm": x[2], "radius_mm": x[3],
            "gap_below_mm": x[2] - x[3]}
    g = np.array([0, 0, 1.0, -1.0])
    sigma = {"centre_x_mm": sd[0], "centre_y_mm": sd[1], "centre_z_mm": sd[2], "radius_mm": sd[3],
             "gap_below_mm": math.sqrt(max(g @ cov @ g, 0.0))}
    return SphereFit(solid=solid, dims={k: float(v) for k, v in dims.items()},
                     sigma={k: float(v) for k, v in sigma.items()},
                     params={"cx_mm": x[0], "cy_mm": x[1], "cz_mm": x[2], "radius_mm": x[3]}, covariance=cov,
                     residuals=d, part=np.ones(len(p), int), inliers=inl, robust_sigma_mm=robust_sigma(d[inl]),
                     loss=loss)


def fit_reference(points: np.ndarray, reference: ReferenceObject, *, loss: str = "soft_l1") -> ShapeFit:
    """The fit the reference's ``type`` calls for (truncated cone, cylinder, sphere)."""
    if reference.type == "truncated_cone":
        return fit_truncated_cone(points, reference, loss=loss)
    if reference.type == "cylinder":
        return fit_cylinder(points, reference, loss=loss)
    if reference.type == "sphere":
        return fit_sphere(points, reference, loss=loss)
    where = f"{reference.path}: " if reference.path else ""
    raise FabScanError(f"{where}reference type '{reference.type}' has no fit (accuracy reports measure "
                       f"{', '.join(FIT_TYPES)})")


# ---------------------------------------------------------------- report pieces


@dataclass(frozen=True)
class DimensionCheck:
    """One dimension: fitted against nominal (mm, or degrees for angles)."""

    name: str
    nominal: float | None
    fitted: float
    sigma: float
    tolerance: float | None
    note: str = ""

    @property
    def error(self) -> float | None:
        return None if self.nominal is None else self.fitted - self.nominal

    @property
    def within_tolerance(self) -> bool | None:
        if self.nominal is None or self.tolerance is None:
            return None
        return bool(abs(self.fitted - self.nominal) <= self.tolerance)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "nominal": self.nominal, "fitted": self.fitted,
                "sigma": _finite_or_none(self.sigma), "error": self.error, "tolerance": self.tolerance,
                "within_tolerance": self.within_tolerance, "note": self.note}


@dataclass(frozen=True)
class DeviationStats:
    """Signed distances of points from a surface, mm: n, mean (signed), RMS, mean |d|, 95th
    percentile and max of |d|; RMS over the inliers (|d - median| < 5 robust sigma) and how many
    points were not inliers."""

    n: int
    mean_mm: float
    rms_mm: float
    mean_abs_mm: float
    p95_mm: float
    max_mm: float
    robust_sigma_mm: float
    rms_inliers_mm: float
    n_outliers: int

    def to_dict(self) -> dict[str, Any]:
        return _fields_dict(self)


def deviation_stats(d: np.ndarray) -> DeviationStats:
    """:class:`DeviationStats` of signed (or unsigned) distances ``d`` (N,), mm."""
    d = np.asarray(d, dtype=float)
    if d.size == 0:
        nan = float("nan")
        return DeviationStats(0, nan, nan, nan, nan, nan, nan, nan, 0)
    a = np.abs(d)
    s = robust_sigma(d)
    inl = np.abs(d - np.median(d)) <= max(5 * s, 1e-9)
    return DeviationStats(int(d.size), float(d.mean()), float(np.sqrt(np.mean(d * d))), float(a.mean()),
                          float(np.percentile(a, 95)), float(a.max()), s,
                          float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("nan"), int((~inl).sum()))


@dataclass
class Coverage:
    """Which parts of the surface got points: per part, the fraction of its area whose bins hold at
    least one point near the surface (within ``band_mm``). Side bins: ``side_bins`` (axial x azimuth);
    caps: equal-area rings x azimuth sectors; sphere: equal-area polar bands x azimuth.

    fractions: part -> covered fraction of that part's area (0..1); ``visible`` is all but the bottom
               cap (which stands on the table); ``total`` is the whole surface.
    grid:      part -> (rows, cols) bool occupancy (side: rows along the axis from the bottom).
    """

    fractions: dict[str, float]
    areas_mm2: dict[str, float]
    grid: dict[str, np.ndarray]
    band_mm: float
    azimuth_bins: int

    def to_dict(self) -> dict[str, Any]:
        return {"fractions": self.fractions, "areas_mm2": self.areas_mm2, "band_mm": self.band_mm,
                "bins": {k: list(v.shape) for k, v in self.grid.items()}, "azimuth_bins": self.azimuth_bins}


def surface_coverage(solid: Solid, points: np.ndarray, band_mm: float, *, bin_mm: float = 5.0,
                     azimuth_bins: int = 36) -> Coverage:
    """Fraction of the solid's area holding points (N,3, turntable frame) within ``band_mm`` of it."""
    d, part = solid.signed_distance_and_part(points)
    near = np.abs(d) <= band_mm
    c = solid.surface_coords(points)
    az = np.clip(((c["azimuth"] + math.pi) / (2 * math.pi) * azimuth_bins).astype(int), 0, azimuth_bins - 1)
    areas = solid.area_mm2()
    grid: dict[str, np.ndarray] = {}
    fr: dict[str, float] = {}
    if solid.type == "sphere":
        r = solid.dims["radius_mm"]
        nb = max(4, round(math.pi * r / bin_mm))
        u = (1 - np.cos(c["polar"])) / 2  # equal-area bands
        row = np.clip((u * nb).astype(int), 0, nb - 1)
        g = np.zeros((nb, azimuth_bins), bool)
        g[row[near], az[near]] = True
        grid["surface"] = g
        fr["surface"] = float(g.mean())
        # bands facing the table (the lowest eighth) cannot be seen by the camera above it
        vis = g[: max(1, int(nb * 7 / 8))]
        fr["visible"] = float(vis.mean())
        fr["total"] = fr["surface"]
        return Coverage(fr, areas, grid, band_mm, azimuth_bins)
    rb, rt, h = solid.radii_height
    slant = math.hypot(h, rb - rt)
    ns = max(4, round(slant / bin_mm))
    m = near & (part == 1)
    row = np.clip((c["s"][m] / h * ns).astype(int), 0, ns - 1)
    g = np.zeros((ns, azimuth_bins), bool)
    g[row, az[m]] = True
    grid["side"] = g
    r_mid = rb + (rt - rb) * (np.arange(ns) + 0.5) / ns  # bin area grows with the radius
    fr["side"] = float((g * r_mid[:, None]).sum() / (r_mid.sum() * azimuth_bins))
    for name, pid, rc in (("bottom", 0, rb), ("top", 2, rt)):
        if rc <= 0:
            continue
        nr = max(1, round(rc / bin_mm))
        mm = near & (part == pid)
        ring = np.clip(((c["r"][mm] / rc) ** 2 * nr).astype(int), 0, nr - 1)  # equal-area rings
        gc = np.zeros((nr, azimuth_bins), bool)
        gc[ring, az[mm]] = True
        grid[name] = gc
        fr[name] = float(gc.mean())
    vis_area = areas["side"] + areas.get("top", 0.0)
    fr["visible"] = (fr["side"] * areas["side"] + fr.get("top", 0.0) * areas["top"]) / vis_area
    fr["total"] = (fr["visible"] * vis_area + fr.get("bottom", 0.0) * areas["bottom"]) / sum(areas.values())
    return Coverage(fr, areas, grid, band_mm, azimuth_bins)


@dataclass
class Truth:
    """The true object of a simulated capture (turntable frame at step 0, mm).

    object: the reference definition (None if only a mesh is known); R, t: its pose,
    ``x_table = R x_obj + t``; mesh: the true mesh in the turntable frame (or None).
    """

    object: ReferenceObject | None
    R: np.ndarray
    t: np.ndarray
    mesh: Any = None  # trimesh.Trimesh
    source: str = ""

    @property
    def analytic(self) -> bool:
        return self.object is not None and self.object.type in FIT_TYPES

    def solid(self) -> Solid | None:
        """The true analytic solid, or None for a mesh object."""
        if not self.analytic:
            return None
        o = self.object
        assert o is not None
        dims = {k: float(o.params[k]) for k in ("bottom_radius_mm", "top_radius_mm", "height_mm", "radius_mm")
                if k in o.params}
        return Solid(o.type, dims, self.R, self.t)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance (N,) mm from points (N,3, turntable frame) to the true surface: signed (outside
        positive) for an analytic object, unsigned against the mesh otherwise."""
        s = self.solid()
        if s is not None:
            return s.signed_distance(points)
        if self.mesh is None:
            raise FabScanError("the truth holds neither an analytic object nor a mesh")
        return mesh_distance(self.mesh, np.asarray(points, float))

    def surface_samples(self, n: int, seed: int = 0) -> np.ndarray:
        """Points (n,3) spread evenly over the true surface, turntable frame, mm."""
        import trimesh

        mesh = self.mesh
        if mesh is None:
            from calib.objects import object_mesh

            assert self.object is not None
            mesh = object_mesh(self.object)
            mesh = trimesh.Trimesh(np.asarray(mesh.vertices) @ self.R.T + self.t, mesh.faces, process=False)
        pts, _ = trimesh.sample.sample_surface_even(mesh, n, seed=seed) if hasattr(trimesh.sample, "sample_surface_even") else (None, None)
        if pts is None or len(pts) < n // 2:
            pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
        return np.asarray(pts, float)


@dataclass(frozen=True)
class TruthComparison:
    """Error against the true surface (mm).

    points:        points -> true surface (signed for analytic truth): mean is the bias, ``max_mm``
                   the points' (directed) Hausdorff distance.
    mesh_to_truth, truth_to_mesh: for a mesh input, both directions (surface samples); the mesh's
                   Hausdorff distance is the larger max.
    """

    points: DeviationStats
    signed: bool
    mesh_to_truth: DeviationStats | None = None
    truth_to_mesh: DeviationStats | None = None

    @property
    def hausdorff_points_mm(self) -> float:
        return self.points.max_mm

    @property
    def hausdorff_mesh_mm(self) -> float | None:
        if self.mesh_to_truth is None or self.truth_to_mesh is None:
            return None
        return max(self.mesh_to_truth.max_mm, self.truth_to_mesh.max_mm)

    def to_dict(self) -> dict[str, Any]:
        return {"points_to_truth": self.points.to_dict(), "signed": self.signed,
                "hausdorff_points_mm": _finite_or_none(self.hausdorff_points_mm),
                "mesh_to_truth": self.mesh_to_truth.to_dict() if self.mesh_to_truth else None,
                "truth_to_mesh": self.truth_to_mesh.to_dict() if self.truth_to_mesh else None,
                "hausdorff_mesh_mm": self.hausdorff_mesh_mm}


@dataclass(frozen=True)
class HonestyPart:
    """One part of the predicted sigma checked on its own.

    part: ``per point`` (the stripe centre's noise, independent from point to point) against the
          scatter of the points about the fitted surface; or ``shared`` (laser plane and turntable axis:
          one draw per calibration, the same for all points) against the systematic error, the true
          surface's distance from the fitted one at each point (needs the truth).
    observed_rms_mm, predicted_rms_mm: RMS of the observed error and of the predicted sigma (mm).
    ratio: RMS(observed / predicted) per point; 1 when that part of the prediction is right. For the
          shared part a single scan is a single draw of a few calibration parameters, so its ratio
          scatters widely from scan to scan (like sqrt(chi² / k) with k ~ 5-10 degrees of freedom: 0.3-1.7
          at 95%); only many calibrations test it (bench/bench_rig_seeds.py).
    """

    part: str
    n: int
    observed_rms_mm: float
    predicted_rms_mm: float
    ratio: float

    def to_dict(self) -> dict[str, Any]:
        return _fields_dict(self)


@dataclass(frozen=True)
class Honesty:
    """The rig's predicted per-point sigma against the observed error.

    against:   ``truth`` (error to the true surface) or ``fitted surface`` (deviation from the fit:
               systematic errors that the fit absorbs are then not seen).
    rms_ratio: RMS(error / sigma) over all points: 1 when the predicted uncertainty is right, above 1
               when the calibration is over-confident.
    robust_ratio: 1.4826 MAD(error / sigma): the same, blind to gross outliers.
    within_2sigma: fraction of points with |error| < 2 sigma (0.954 for honest Gaussian sigmas).
    predicted_rms_mm, observed_rms_mm: RMS of the predicted sigmas and of the observed errors (mm), and
    rms_error_ratio their ratio: how the scan's error compares with the error it was predicted to have
    (RMS(error/sigma) weighs each point by its own sigma, so a few points with a too-small sigma
    dominate it; this ratio does not).
    per_point, shared: the two parts of sigma checked apart (:class:`HonestyPart`), when the points
               carry their per-point part (``sigma_noise``); ``shared`` needs the truth.
    Sigma is taken as the standard deviation of the point along the surface normal.
    """

    against: str
    n: int
    rms_ratio: float
    robust_ratio: float
    within_2sigma: float
    median_sigma_mm: float
    observed_rms_mm: float
    predicted_rms_mm: float = float("nan")
    rms_error_ratio: float = float("nan")
    per_point: HonestyPart | None = None
    shared: HonestyPart | None = None

    def to_dict(self) -> dict[str, Any]:
        d = _fields_dict(self, skip=("per_point", "shared"))
        return d | {"within_2sigma_expected": 0.9545,
                    "per_point": self.per_point.to_dict() if self.per_point else None,
                    "shared": self.shared.to_dict() if self.shared else None}


def _part(name: str, observed: np.ndarray, predicted: np.ndarray) -> HonestyPart | None:
    ok = np.isfinite(observed) & np.isfinite(predicted) & (predicted > 0)
    o, p = observed[ok], predicted[ok]
    if o.size == 0:
        return None
    return HonestyPart(name, int(o.size), float(np.sqrt(np.mean(o * o))), float(np.sqrt(np.mean(p * p))),
                       float(np.sqrt(np.mean((o / p) ** 2))))


def honesty(error_mm: np.ndarray, sigma_mm: np.ndarray, against: str, *,
            residual_mm: np.ndarray | None = None, sigma_noise_mm: np.ndarray | None = None,
            inliers: np.ndarray | None = None) -> Honesty:
    """:class:`Honesty` of per-point sigmas (N,) mm against errors (N,) mm.

    With ``sigma_noise_mm`` (N,) (the per-point part of sigma) and ``residual_mm`` (N,) (each point's
    signed deviation from the fitted surface) the two parts are checked apart: the per-point part
    against the residuals (over ``inliers`` (N,) bool of the fit, if given), and — when ``against`` is
    ``truth`` — the shared part ``sqrt(sigma² - sigma_noise²)`` against ``error - residual``, the
    systematic error that moves the fitted surface off the true one.
    """
    e = np.asarray(error_mm, float)
    s = np.asarray(sigma_mm, float)
    ok = np.isfinite(e) & np.isfinite(s) & (s > 0)
    if not ok.any():
        raise FabScanError("no point has a positive, finite sigma")
    per_point = shared = None
    if sigma_noise_mm is not None and residual_mm is not None:
        sn = np.asarray(sigma_noise_mm, float)
        r = np.asarray(residual_mm, float)
        inl = ok if inliers is None else ok & np.asarray(inliers, bool)
        per_point = _part("per point", r[inl], sn[inl])
        if against == "truth":
            shared = _part("shared", (e - r)[ok], np.sqrt(np.maximum(s * s - sn * sn, 0.0))[ok])
    e, s = e[ok], s[ok]
    z = e / s
    return Honesty(against, int(e.size), float(np.sqrt(np.mean(z * z))), robust_sigma(z) if against == "truth"
                   else float(1.4826 * np.median(np.abs(z))), float(np.mean(np.abs(z) < 2)),
                   float(np.median(s)), float(np.sqrt(np.mean(e * e))), float(np.sqrt(np.mean(s * s))),
                   float(np.sqrt(np.mean(e * e) / np.mean(s * s))), per_point, shared)


@dataclass(frozen=True)
class MeshMetrics:
    """A mesh input: closed or not, its volume against the nominal volume (mm³)."""

    watertight: bool
    n_faces: int
    volume_mm3: float
    nominal_volume_mm3: float
    check: str

    @property
    def volume_error_percent(self) -> float:
        return 100.0 * (self.volume_mm3 - self.nominal_volume_mm3) / self.nominal_volume_mm3

    def to_dict(self) -> dict[str, Any]:
        return {"watertight": self.watertight, "n_faces": self.n_faces, "volume_mm3": self.volume_mm3,
                "nominal_volume_mm3": self.nominal_volume_mm3, "volume_error_percent": self.volume_error_percent,
                "check": self.check}


@dataclass
class ScanInput:
    """What was measured: points (N,3) in the turntable frame (mm), optional per-point ``sigma`` (N,)
    mm, and for a mesh input the mesh (``kind`` "mesh"; the points are then samples of its surface)."""

    points: np.ndarray
    sigma: np.ndarray | None = None
    mesh: Any = None  # trimesh.Trimesh
    kind: str = "points"
    path: Path | None = None
    sigma_noise: np.ndarray | None = None  # (N,) mm, the per-point part of sigma (stripe noise)


@dataclass
class AccuracyReport:
    """Everything the accuracy report says (see :func:`accuracy_report`); ``to_dict`` for the JSON.

    The arrays (``points``, ``deviation_fitted``, ...) are kept for the plots, not written to JSON.
    """

    reference: ReferenceObject
    scan: ScanInput
    fit: ShapeFit
    nominal_solid: Solid
    dimensions: list[DimensionCheck]
    deviation_fitted: DeviationStats
    deviation_nominal: DeviationStats
    coverage: Coverage
    truth: TruthComparison | None = None
    honesty: Honesty | None = None
    mesh: MeshMetrics | None = None
    warnings: list[str] = field(default_factory=list)
    residual_nominal: np.ndarray | None = None
    truth_error: np.ndarray | None = None

    @property
    def within_tolerance(self) -> bool | None:
        """Every dimension with a nominal and a tolerance is within it (None: no tolerance known)."""
        flags = [d.within_tolerance for d in self.dimensions if d.within_tolerance is not None]
        return all(flags) if flags else None

    def to_dict(self) -> dict[str, Any]:
        ref = self.reference
        f = self.fit
        d: dict[str, Any] = {
            "format": "fabscan.accuracy/1",
            "frame": "turntable frame, mm (z up along the rotation axis, table at z = 0)",
            "input": {"path": str(self.scan.path) if self.scan.path else None, "kind": self.scan.kind,
                      "n_points": int(len(self.scan.points)), "has_sigma": self.scan.sigma is not None},
            "reference": {"name": ref.name, "type": ref.type, "source": str(ref.path) if ref.path else None,
                          "nominal": {k: v for k, v in ref.params.items() if isinstance(v, (int, float))},
                          "tolerance_mm": ref.tolerance_mm},
            "within_tolerance": self.within_tolerance,
            "fit": {"type": f.type, "loss": f.loss, "dims": f.dims, "sigma": {k: _finite_or_none(v) for k, v in f.sigma.items()},
                    "n_inliers": int(f.inliers.sum()), "robust_sigma_mm": f.robust_sigma_mm,
                    "top_seen": f.top_seen, "height_is_lower_bound": f.height_is_lower_bound, "notes": f.notes,
                    "pose": {"R_table_object": f.solid.R.tolist(), "t_table_object": f.solid.t.tolist()}},
            "dimensions": [c.to_dict() for c in self.dimensions],
            "deviation_from_fitted": self.deviation_fitted.to_dict(),
            "deviation_from_nominal": self.deviation_nominal.to_dict(),
            "coverage": self.coverage.to_dict(),
            "truth": self.truth.to_dict() if self.truth else None,
            "honesty": self.honesty.to_dict() if self.honesty else None,
            "mesh": self.mesh.to_dict() if self.mesh else None,
            "warnings": self.warnings,
        }
        return _jsonable(d)


def _finite_or_none(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def _fields_dict(obj: Any, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """A dataclass's fields for JSON, non-finite floats as None."""
    return {k: (_finite_or_none(v) if isinstance(v, float) else v) for k, v in obj.__dict__.items() if k not in skip}


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return _finite_or_none(float(x))
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    return x


# ---------------------------------------------------------------- inputs


def load_reference(path: Path | str | ReferenceObject) -> ReferenceObject:
    """A reference object from its ``.toml`` (errors name the file and field); it must be fittable."""
    obj = path if isinstance(path, ReferenceObject) else load_object(path)
    if obj.type not in FIT_TYPES:
        raise FabScanError(f"{obj.path}: reference type '{obj.type}' has no fit (accuracy reports measure "
                           f"{', '.join(FIT_TYPES)})")
    return obj


def load_scan(path: Path | str, *, mesh_samples: int = MESH_SAMPLES, seed: int = 0) -> ScanInput:
    """Read what was scanned, turntable frame, mm: a point cloud (PLY binary/ASCII with optional
    ``sigma``; PCD; PTS/XYZ text) or a mesh (STL, OBJ, PLY with faces: ``mesh_samples`` points are
    sampled evenly over its surface)."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise FormatError(f"{path}: is empty")
    ext = path.suffix.lower()
    if ext == ".pcd":
        from reconstruct.export import read_pcd

        try:
            f = read_pcd(path)
        except FabScanError:
            raise
        except Exception as e:
            raise FormatError(f"{path}: not a readable PCD file ({type(e).__name__}: {e})") from None
        pts = np.column_stack([f["x"], f["y"], f["z"]]).astype(float)
        return ScanInput(pts, f.get("sigma"), None, "points", path, f.get("sigma_noise"))
    if ext in (".pts", ".xyz", ".txt"):
        try:
            a = np.loadtxt(path, ndmin=2, skiprows=1 if ext == ".pts" else 0)
        except Exception as e:
            raise FormatError(f"{path}: not a readable point list ({type(e).__name__}: {e})") from None
        if a.shape[1] < 3:
            raise FormatError(f"{path}: needs x y z per line")
        return ScanInput(a[:, :3].astype(float), None, None, "points", path)
    if ext not in (".ply", ".stl", ".obj", ".off"):
        raise FormatError(f"{path}: unknown file type '{ext}' (PLY, PCD, PTS, XYZ points or STL, OBJ, PLY meshes)")
    try:
        geom = trimesh.load(str(path), process=False)
    except Exception as e:  # trimesh raises many kinds on a bad file
        raise FormatError(f"{path}: not a readable {ext[1:].upper()} file ({type(e).__name__}: {e})") from None
    if isinstance(geom, trimesh.Scene):
        geom = geom.to_geometry() if hasattr(geom, "to_geometry") else geom.dump(concatenate=True)
    if isinstance(geom, trimesh.Trimesh) and len(geom.faces) > 0:
        geom.merge_vertices()  # STL stores every triangle's corners apart
        pts, _ = trimesh.sample.sample_surface(geom, mesh_samples, seed=seed)
        return ScanInput(np.asarray(pts, float), None, geom, "mesh", path)
    verts = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))), float)
    sigma = sigma_noise = None
    raw = getattr(geom, "metadata", {}).get("_ply_raw")
    if raw is not None and "vertex" in raw:
        data = raw["vertex"]["data"]
        if data.dtype.names and "sigma" in data.dtype.names:
            sigma = np.asarray(data["sigma"], float).reshape(-1)
        if data.dtype.names and "sigma_noise" in data.dtype.names:
            sigma_noise = np.asarray(data["sigma_noise"], float).reshape(-1)
    if len(verts) == 0:
        raise FormatError(f"{path}: holds no points")
    return ScanInput(verts, sigma, None, "points", path, sigma_noise)


def load_truth(truth_dir: Path | str | None = None, *, mesh_path: Path | str | None = None,
               object_path: Path | str | None = None) -> Truth:
    """A simulated capture's truth: ``truth_dir`` (``CAPTURE/truth`` or the capture itself) with
    ``object.json`` and ``object.ply``, or the two files given one by one (either may be missing)."""
    import trimesh

    from calib.fileformat import check_format, read_json

    if truth_dir is not None:
        tdir = Path(truth_dir)
        if (tdir / "truth").is_dir():
            tdir = tdir / "truth"
        if not tdir.is_dir():
            raise FormatError(f"{tdir}: no such folder")
        object_path = object_path or (tdir / "object.json" if (tdir / "object.json").is_file() else None)
        mesh_path = mesh_path or (tdir / "object.ply" if (tdir / "object.ply").is_file() else None)
        if object_path is None and mesh_path is None:
            raise FormatError(f"{tdir}: holds neither object.json nor object.ply")
    obj, R, t = None, np.eye(3), np.zeros(3)
    if object_path is not None:
        doc = read_json(object_path)
        check_format(doc, object_path, "fabscan.truth-object", 1)
        try:
            o = dict(doc["object"])
            R = np.asarray(doc["R_table_object"], float).reshape(3, 3)
            t = np.asarray(doc["t_table_object"], float).reshape(3)
            typ = o.pop("type")
            name = o.pop("name", "")
            albedo = np.asarray(o.pop("albedo", [0.8, 0.78, 0.72]), float)
            src = o.pop("source", None)
            tol = o.pop("tolerance_mm", None)
        except (KeyError, TypeError, ValueError) as e:
            raise FormatError(f"{object_path}: malformed truth object ({type(e).__name__}: {e})") from None
        obj = ReferenceObject(typ, o, albedo, name, Path(src) if src else None, tol)
    mesh = None
    if mesh_path is not None:
        if not Path(mesh_path).is_file():
            raise FormatError(f"{mesh_path}: no such file")
        try:
            mesh = trimesh.load(str(mesh_path), force="mesh", process=False)
        except Exception as e:
            raise FormatError(f"{mesh_path}: not a readable mesh ({type(e).__name__}: {e})") from None
    return Truth(obj, R, t, mesh, str(object_path or mesh_path))


# ---------------------------------------------------------------- the report


def _placement_check(p: np.ndarray, ref: ReferenceObject) -> None:
    """Refuse points that are nowhere near an object standing on the turntable."""
    size = max(v for k, v in ref.params.items() if k.endswith("_mm"))
    height = ref.params.get("height_mm", 2 * ref.params.get("radius_mm", size))
    rho = np.hypot(p[:, 0], p[:, 1])
    near = (rho < size + 100.0) & (p[:, 2] > -20.0) & (p[:, 2] < height + 60.0)
    if near.mean() < 0.5:
        c = np.median(p, axis=0)
        raise FabScanError(
            f"the points are far from any object on the turntable: only {100 * near.mean():.0f}% lie within "
            f"{size + 100:.0f} mm of the axis and 0..{height + 60:.0f} mm above the table (median point "
            f"{c[0]:.0f}, {c[1]:.0f}, {c[2]:.0f} mm); are they in the turntable frame, in mm?")


def _dimension_checks(fit: ShapeFit, ref: ReferenceObject) -> list[DimensionCheck]:
    tol = ref.tolerance_mm
    out = []
    names = {"truncated_cone": ("bottom_radius_mm", "top_radius_mm", "height_mm"),
             "cylinder": ("radius_mm", "height_mm"), "sphere": ("radius_mm",)}[ref.type]
    for n in names:
        note = ""
        nom = ref.params.get(n)
        if n == "height_mm" and fit.height_is_lower_bound:
            note = "lower bound (top cap unseen)"
        if n == "top_radius_mm" and not fit.top_seen:
            note = "extrapolated to the nominal height"
        out.append(DimensionCheck(n, nom, fit.dims[n], fit.sigma[n], None if "lower bound" in note else tol, note))
    if ref.type == "truncated_cone":
        rb, rt, h = (ref.params[k] for k in ("bottom_radius_mm", "top_radius_mm", "height_mm"))
        out.append(DimensionCheck("half_angle_deg", math.degrees(math.atan((rb - rt) / h)), fit.dims["half_angle_deg"],
                                  fit.sigma["half_angle_deg"], None))
    if ref.type == "sphere":
        out.append(DimensionCheck("gap_below_mm", 0.0, fit.dims["gap_below_mm"], fit.sigma["gap_below_mm"], None,
                                  "centre height minus radius: 0 for a sphere resting on the table"))
    else:
        out.append(DimensionCheck("tilt_deg", None, fit.dims["tilt_deg"], fit.sigma["tilt_deg"], None, "axis tilt"))
        out.append(DimensionCheck("x0_mm", None, fit.dims["x0_mm"], fit.sigma["x0_mm"], None, "base centre"))
        out.append(DimensionCheck("y0_mm", None, fit.dims["y0_mm"], fit.sigma["y0_mm"], None, "base centre"))
    return out


def nominal_at_fitted_pose(fit: ShapeFit, ref: ReferenceObject) -> Solid:
    """The nominal solid placed where the fit found the object (same axis; resting on the table)."""
    dims = {k: float(v) for k, v in ref.params.items() if k in ("bottom_radius_mm", "top_radius_mm", "height_mm", "radius_mm")}
    s = fit.solid
    if ref.type == "sphere":
        c = s.t + [0.0, 0.0, s.dims["radius_mm"]]
        return Solid("sphere", dims, np.eye(3), c - [0.0, 0.0, dims["radius_mm"]])
    rb = dims.get("bottom_radius_mm", dims.get("radius_mm"))
    tilt = math.acos(min(1.0, float(s.R[2, 2])))
    return Solid(ref.type, dims, s.R, np.array([s.t[0], s.t[1], rb * math.sin(tilt)]))


def accuracy_report(points: np.ndarray | ScanInput, reference: ReferenceObject | Path | str,
                    sigma: np.ndarray | None = None, truth: Truth | None = None, *, loss: str = "soft_l1",
                    truth_samples: int = 60_000) -> AccuracyReport:
    """Measure a scan against a reference object.

    points:    (N,3) turntable frame, mm, or a :class:`ScanInput` (from :func:`load_scan`, which may
               carry a mesh and per-point sigmas).
    reference: the reference object (or its ``.toml``): truncated cone, cylinder or sphere.
    sigma:     (N,) predicted per-point standard deviation, mm (overrides the ScanInput's).
    truth:     the true object (:func:`load_truth`) for a simulated capture.
    Returns an :class:`AccuracyReport`. Raises :class:`FabScanError` (one line) on empty input, an
    unfittable reference type, or points that are not near an object on the turntable.
    """
    ref = load_reference(reference)
    scan = points if isinstance(points, ScanInput) else ScanInput(np.asarray(points, float))
    if sigma is not None:
        scan.sigma = np.asarray(sigma, float).reshape(-1)
    pts = np.asarray(scan.points, float)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise FabScanError(f"points must be an (N,3) array in mm, got shape {pts.shape}")
    keep = np.all(np.isfinite(pts), axis=1)
    warnings: list[str] = []
    if not keep.all():
        warnings.append(f"{int((~keep).sum())} points with non-finite coordinates ignored")
    if scan.sigma is not None and len(scan.sigma) != len(pts):
        raise FabScanError(f"{len(scan.sigma)} sigmas for {len(pts)} points")
    if scan.sigma_noise is not None and len(scan.sigma_noise) != len(pts):
        raise FabScanError(f"{len(scan.sigma_noise)} per-point sigmas for {len(pts)} points")
    pts = pts[keep]
    sig = scan.sigma[keep] if scan.sigma is not None else None
    sig_n = scan.sigma_noise[keep] if scan.sigma_noise is not None and sig is not None else None
    scan = ScanInput(pts, sig, scan.mesh, scan.kind, scan.path, sig_n)
    where = f"{scan.path}: " if scan.path else ""
    if len(pts) < MIN_POINTS:
        raise FabScanError(f"{where}holds {len(pts)} points; an accuracy report needs at least {MIN_POINTS}")
    try:
        _placement_check(pts, ref)
        fit = fit_reference(pts, ref, loss=loss)
    except FabScanError as e:
        raise FabScanError(f"{where}{e}") from None
    size = max(v for k, v in ref.params.items() if k.endswith("radius_mm"))
    if fit.robust_sigma_mm > max(1.0, 0.02 * size):
        raise FabScanError(f"{where}the points do not look like {ref.name or ref.type}: they scatter "
                           f"{fit.robust_sigma_mm:.2f} mm (robust sigma) about the best-fitting "
                           f"{ref.type.replace('_', ' ')}")
    band = max(5 * fit.robust_sigma_mm, 0.05)
    inlier_frac = float(np.mean(np.abs(fit.residuals) <= max(band, 1.0)))
    if inlier_frac < 0.5:
        raise FabScanError(f"{where}the points do not look like {ref.name or ref.type}: only {100 * inlier_frac:.0f}% "
                           f"lie within {max(band, 1.0):.2f} mm of the fitted {ref.type.replace('_', ' ')}")
    dims = _dimension_checks(fit, ref)
    for c in dims:
        if c.nominal and c.name.endswith("radius_mm") and abs(c.error or 0) > 0.5 * c.nominal:
            raise FabScanError(f"{where}the points do not look like {ref.name or ref.type}: fitted {c.name} "
                               f"{c.fitted:.1f} mm against nominal {c.nominal:g} mm")
    nominal = nominal_at_fitted_pose(fit, ref)
    d_nom = nominal.signed_distance(pts)
    if fit.height_is_lower_bound:
        warnings.append("the top cap got no points: the height is a lower bound and the top radius extrapolated")
    if fit.inliers.mean() < 0.9:
        warnings.append(f"{100 * (1 - fit.inliers.mean()):.1f}% of the points are outliers (beyond 4 robust sigma)")
    coverage = surface_coverage(fit.solid, pts, band)
    if coverage.fractions["visible"] < 0.5:
        warnings.append(f"only {100 * coverage.fractions['visible']:.0f}% of the visible surface got points")

    truth_cmp, truth_err, hon = None, None, None
    if truth is not None:
        truth_cmp, truth_err = _compare_with_truth(pts, scan.mesh, truth, truth_samples)
    if sig is not None:
        split = dict(residual_mm=fit.residuals, sigma_noise_mm=sig_n, inliers=fit.inliers)
        if truth_err is not None:
            hon = honesty(truth_err, sig, "truth", **split)
        else:
            hon = honesty(fit.residuals, sig, "fitted surface", **split)
    mesh_metrics = None
    if scan.mesh is not None:
        from reconstruct.mesh import check_mesh

        chk = check_mesh(np.asarray(scan.mesh.vertices), np.asarray(scan.mesh.faces))
        mesh_metrics = MeshMetrics(chk.watertight, chk.n_faces, chk.volume_mm3, nominal_volume_mm3(ref), chk.summary())
        if not chk.watertight:
            warnings.append("the mesh is not watertight: its volume means little")
    return AccuracyReport(ref, scan, fit, nominal, dims, deviation_stats(fit.residuals), deviation_stats(d_nom),
                          coverage, truth_cmp, hon, mesh_metrics, warnings, d_nom, truth_err)


@dataclass(frozen=True)
class TruthReport:
    """A scan against a simulated capture's truth alone, for an object with no fit (a mesh: the bunny).

    truth: the error against the true surface (points; both directions for a mesh input); honesty: the
    points' sigmas against it (the total only: without a fitted surface the per-point and shared parts
    cannot be told apart), or None without sigmas.
    """

    scan: ScanInput
    truth: TruthComparison
    honesty: Honesty | None

    def to_dict(self) -> dict[str, Any]:
        return {"format": "fabscan.truth-report/1", "input": str(self.scan.path or ""), "kind": self.scan.kind,
                "points": int(len(self.scan.points)), "truth": self.truth.to_dict(),
                "honesty": None if self.honesty is None else self.honesty.to_dict()}


def truth_report(scan: ScanInput, truth: Truth, *, truth_samples: int = 60_000) -> TruthReport:
    """Error of a scan (points or a mesh's surface samples, turntable frame, mm) against the true surface
    of a simulated capture, and the honesty of its sigmas; for any object, fittable or not. Raises
    FabScanError (one line) on too few finite points."""
    pts = np.asarray(scan.points, float)
    keep = np.all(np.isfinite(pts), axis=1)
    where = f"{scan.path}: " if scan.path else ""
    if keep.sum() < MIN_POINTS:
        raise FabScanError(f"{where}holds {int(keep.sum())} points; an accuracy report needs at least {MIN_POINTS}")
    cmp, err = _compare_with_truth(pts[keep], scan.mesh, truth, truth_samples)
    hon = None
    if scan.sigma is not None:
        hon = honesty(err, np.asarray(scan.sigma, float)[keep], "truth")
    return TruthReport(scan, cmp, hon)


def _compare_with_truth(pts: np.ndarray, mesh: Any, truth: Truth, truth_samples: int
                        ) -> tuple[TruthComparison, np.ndarray]:
    """Points (N,3) (a mesh's surface samples when ``mesh`` is given) against the true surface; for a
    mesh also the true surface's samples against it. Returns the comparison and the (N,) errors, mm."""
    err = truth.distance(pts)
    mt = tm = None
    if mesh is not None:
        mt = deviation_stats(err)
        tm = deviation_stats(mesh_distance(mesh, truth.surface_samples(truth_samples)))
    return TruthComparison(deviation_stats(err), truth.analytic, mt, tm), err


def choose_reference(points: np.ndarray, references: list[ReferenceObject | Path | str], *,
                     loss: str = "soft_l1") -> tuple[ReferenceObject, list[tuple[ReferenceObject, float]]]:
    """Of several candidate references (e.g. ``cone-*.toml``), the one whose nominal surface, placed at
    the fitted pose, lies closest to the points (smallest robust sigma of the deviation plus its
    median's size). Returns (best, [(reference, score mm)]) in the given order; score inf when a
    candidate does not fit at all."""
    refs = [load_reference(r) for r in references]
    if not refs:
        raise FabScanError("no reference object given")
    pts = _check_points(points)
    scores = []
    for ref in refs:
        try:
            _placement_check(pts, ref)
            fit = fit_reference(pts, ref, loss=loss)
            d = nominal_at_fitted_pose(fit, ref).signed_distance(pts)
            scores.append((ref, robust_sigma(d) + abs(float(np.median(d)))))
        except FabScanError:
            scores.append((ref, float("inf")))
    best = min(scores, key=lambda rs: rs[1])
    if not math.isfinite(best[1]):
        raise FabScanError("the points fit none of the references: " + ", ".join(str(r.path or r.name) for r in refs))
    return best[0], scores


# ---------------------------------------------------------------- points and mesh side by side

VERDICT_FORMAT = "fabscan.verdict/1"


@dataclass(frozen=True)
class VerdictRow:
    """One line of the side-by-side table: a dimension (mm or degrees) or a surface figure (mm), with its
    nominal and tolerance, and for each measured input (``points``, ``mesh``) the value, its error and
    whether it is within the tolerance (None: not judged)."""

    name: str
    nominal: float | None
    tolerance: float | None
    values: dict[str, float | None]
    errors: dict[str, float | None]
    within: dict[str, bool | None]
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        return _jsonable(self.__dict__)


@dataclass(frozen=True)
class Verdict:
    """Points and mesh measured against one reference, side by side, and one verdict in plain words.

    inputs:  the measured inputs in order (``points``, ``mesh``), and what each is (the file).
    rows:    the fitted dimensions, then ``surface_p95_mm`` (95th percentile of the distance to the
             nominal surface at the fitted pose, judged against the tolerance: the form, which a fit of
             the dimensions alone can miss), then the distances to the simulated truth when known
             (RMS, mean, Hausdorff; not judged).
    ok:      per input, True when every judged row is within tolerance, False when one is not, None when
             nothing is judged (no tolerance stated, or a mesh object measured against the truth only).
    reasons: per input, the rows out of tolerance in plain words.
    mesh_area: the mesh's measured and filled (unmeasured) area, mm², when known (from the reconstruction).
    """

    reference: str
    tolerance_mm: float | None
    inputs: dict[str, str]
    rows: list[VerdictRow]
    ok: dict[str, bool | None]
    reasons: dict[str, list[str]]
    mesh_area: dict[str, float] | None = None

    @property
    def passed(self) -> bool | None:
        """False when any input is out of tolerance, True when all judged inputs are within it."""
        flags = [v for v in self.ok.values() if v is not None]
        if not flags:
            return None
        return all(flags)

    def summary(self) -> str:
        """The verdict in one line of plain words."""
        bad = [k for k, v in self.ok.items() if v is False]
        good = [k for k, v in self.ok.items() if v is True]
        if self.passed is None:
            return f"no verdict: {self.reference} states no tolerance (measured against the truth only)" \
                if self.tolerance_mm is None else "no verdict: nothing to judge"

        def they(names: list[str]) -> str:
            verb = "is" if len(names) == 1 and names[0] != "points" else "are"
            return "the " + " and the ".join(names) + " " + verb

        if not bad:
            return f"PASSED: {they(good)} within the {self.tolerance_mm:g} mm tolerance"
        why = "; ".join(f"{k}: {', '.join(self.reasons[k])}" for k in bad)
        also = f" ({they(good)} within it)" if good else ""
        return f"FAILED: {they(bad)} out of the {self.tolerance_mm:g} mm tolerance{also} — {why}"

    def to_dict(self) -> dict[str, Any]:
        return _jsonable({"format": VERDICT_FORMAT, "reference": self.reference, "tolerance_mm": self.tolerance_mm,
                          "inputs": self.inputs, "passed": self.passed, "ok": self.ok, "reasons": self.reasons,
                          "summary": self.summary(), "rows": [r.to_dict() for r in self.rows],
                          "mesh_area": self.mesh_area})


def _truth_rows(reports: dict[str, Any]) -> list[VerdictRow]:
    rows = []
    for name, get in (("truth_rms_mm", lambda s: s.rms_mm), ("truth_mean_mm", lambda s: s.mean_mm)):
        vals = {}
        for k, rep in reports.items():
            t = getattr(rep, "truth", None)
            if t is None:
                vals[k] = None
                continue
            vals[k] = get(t.mesh_to_truth if t.mesh_to_truth is not None else t.points)
        if any(v is not None for v in vals.values()):
            rows.append(VerdictRow(name, None, None, vals, dict.fromkeys(vals), dict.fromkeys(vals),
                                   "to the simulated true surface (mesh: its surface samples)"))
    vals = {}
    for k, rep in reports.items():
        t = getattr(rep, "truth", None)
        vals[k] = None if t is None else (t.hausdorff_mesh_mm if t.hausdorff_mesh_mm is not None
                                          else t.hausdorff_points_mm)
    if any(v is not None for v in vals.values()):
        rows.append(VerdictRow("truth_hausdorff_mm", None, None, vals, dict.fromkeys(vals), dict.fromkeys(vals),
                               "points: to the truth; mesh: both ways"))
    return rows


def accuracy_verdict(reports: dict[str, Any], *, mesh_area: dict[str, float] | None = None) -> Verdict:
    """Points and mesh side by side: ``reports`` maps an input's name (``points``, ``mesh``) to its
    :class:`AccuracyReport` (a fitted reference) or :class:`TruthReport` (a mesh object: the truth only).
    Every dimension with a nominal and a tolerance is judged for each input, and so is the surface's
    95th-percentile distance to the nominal at the fitted pose. ``mesh_area``: the mesh's
    ``measured_mm2`` and ``filled_mm2`` (the reconstruction report has them). Raises FabScanError when
    the fitted reports are against different references."""
    if not reports:
        raise FabScanError("no accuracy report to judge")
    fitted = {k: r for k, r in reports.items() if isinstance(r, AccuracyReport)}
    refs = {(r.reference.name, r.reference.type) for r in fitted.values()}
    if len(refs) > 1:
        raise FabScanError("the points and the mesh were measured against different references")
    inputs = {k: str(r.scan.path or r.scan.kind) for k, r in reports.items()}
    rows: list[VerdictRow] = []
    reasons: dict[str, list[str]] = {k: [] for k in reports}
    tol = None
    ref_name = "the reference"
    if fitted:
        first = next(iter(fitted.values()))
        ref_name = first.reference.name or first.reference.type
        tol = first.reference.tolerance_mm
        for i, d in enumerate(first.dimensions):
            vals, errs, within = {}, {}, {}
            for k, r in reports.items():
                dc = r.dimensions[i] if k in fitted else None
                vals[k] = None if dc is None else dc.fitted
                errs[k] = None if dc is None else dc.error
                within[k] = None if dc is None else dc.within_tolerance
                if within[k] is False:
                    reasons[k].append(f"{dc.name} {dc.fitted:.3f} is {dc.error:+.3f} off the nominal {dc.nominal:g}")
            notes = {r.dimensions[i].note for r in fitted.values() if r.dimensions[i].note}
            rows.append(VerdictRow(d.name, d.nominal, d.tolerance, vals, errs, within, "; ".join(sorted(notes))))
        vals, within = {}, {}
        for k, r in reports.items():
            vals[k] = r.deviation_nominal.p95_mm if k in fitted else None
            within[k] = None if vals[k] is None or tol is None else bool(vals[k] <= tol)
            if within[k] is False:
                reasons[k].append(f"5 % of its surface lies more than {vals[k]:.3f} mm from the nominal shape")
        rows.append(VerdictRow("surface_p95_mm", 0.0, tol, vals, dict(vals), within,
                               "95th percentile of |distance| to the nominal at the fitted pose"))
    else:
        ref_name = "the true object"
    rows += _truth_rows(reports)
    ok: dict[str, bool | None] = {}
    for k in reports:
        judged = [r.within[k] for r in rows if r.within.get(k) is not None]
        ok[k] = None if not judged else all(judged)
    return Verdict(ref_name, tol, inputs, rows, ok, reasons, mesh_area)
