"""Ray-plane triangulation of laser-line pixels, into the turntable frame, with per-point uncertainty.

A stripe pixel ``(u, v)`` is back-projected through the full lens model (mrcal ``unproject``) to a unit
ray ``r`` in the camera frame; the 3D point is where that ray meets the laser plane ``n·x = d`` of the
frame's laser step::

    X = r · d / (n·r)                                    (camera frame, mm)

then it is taken into the turntable frame at step 0 by undoing the frame's turntable rotation
(:meth:`calib.rig.Turntable.camera_to_object`), so every point lands on the object where it was seen.
Rays within ``asin(min_cos)`` of parallel to the plane (``|n·r| < min_cos``), or meeting it behind the
camera, are dropped, never turned into far-away points.

Uncertainty (first order). Every point's covariance has two parts, kept apart because they behave
differently over a scan:

- **shared** (one draw per calibration, the same for every point of a laser step or table step):
  the laser plane, ``J_n = -X rᵀ / (n·r)``, ``J_d = r / (n·r)`` against the plane's 4x4 covariance over
  ``(nx, ny, nz, d)`` (``uncertainty.lasers[id].plane_cov``; for a laser on a stepper carried to the
  frame's laser step through :meth:`calib.rig.Laser.plane_at_step`, numerically, with the axis direction
  and point covariances when the rig has them); and the turntable axis (``uncertainty.turntable``
  ``point_cov`` and ``axis_cov``), through the camera → turntable transform by central differences —
  it moves a point differently at every table angle and moves the turntable frame itself;
- **per point** (independent from row to row): the stripe centre's noise across the stripe, ``σ_u``
  px per row when the extractor gives it (:attr:`reconstruct.laser_line.LaserLine.centre_sigma`), else
  the rig's ``stripe_sigma_px``; ``dX/du = (d/(n·r)) (I - r nᵀ/(n·r)) · dr/du`` with ``dr/du`` by central
  differences through mrcal. A column error moves the point along one line, so this part is a vector
  ``σ_u dX/du`` (mm), covariance its outer product.

Each point's ``sigma`` is the **worst-direction** standard deviation, ``sqrt(λ_max(C))`` of the total
3x3 covariance ``C`` (mm). Not included: the camera's own projection uncertainty (the plane
covariance used is the one *given* the camera model, see docs/formats.md).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from calib.camera_model import unproject
from calib.errors import FormatError
from calib.pose import intersect_rays_plane
from calib.rig import Laser, LaserAxis, Rig, Turntable, rotation_about_axis

__all__ = [
    "DEFAULT_MIN_COS",
    "pixel_rays",
    "ray_column_derivative",
    "pixel_rays_and_column_derivative",
    "triangulate_rays",
    "plane_covariance_at_step",
    "point_covariance",
    "column_noise_vectors",
    "turntable_covariance",
    "turntable_jacobian_parts",
    "worst_sigma",
    "TriangulatedPoints",
    "Triangulator",
]

DEFAULT_MIN_COS = 0.05
"""Smallest ``|n·r|`` kept: a ray within ~2.9° of the laser plane gives a point too sensitive to trust."""

_DU_PX = 0.05  # column step of the numerical ray derivative, px


def pixel_rays(model, pixels: np.ndarray) -> np.ndarray:
    """Unit rays (N,3) in the camera frame for stripe pixels (N,2) ``(u, v)`` px, lens distortion undone."""
    return unproject(model, np.asarray(pixels, dtype=np.float64).reshape(-1, 2))


def pixel_rays_and_column_derivative(model, pixels: np.ndarray, du_px: float = _DU_PX,
                                     directions: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Unit rays (N,3) of pixels (N,2) and ``dr/du`` (N,3) per px, how each ray turns when its column
    moves, by central differences of ``du_px`` (mrcal's analytic gradient, ``get_gradients``, is a
    Python loop: 5x slower here). ``directions`` (N,2) unit image directions: the derivative along each
    of them instead of along u (a stripe centre fitted along a column moves in v)."""
    p = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    step = np.array([du_px, 0.0]) if directions is None else du_px * np.asarray(directions, dtype=np.float64)
    r3 = pixel_rays(model, np.concatenate([p, p + step, p - step]))
    n = len(p)
    return r3[:n], (r3[n:2 * n] - r3[2 * n:]) / (2.0 * du_px)


def ray_column_derivative(model, pixels: np.ndarray) -> np.ndarray:
    """``dr/du`` (N,3), per px: how the unit ray of pixels (N,2) turns when the column ``u`` moves."""
    return pixel_rays_and_column_derivative(model, pixels)[1]


def triangulate_rays(rays: np.ndarray, plane: np.ndarray,
                     min_cos: float = DEFAULT_MIN_COS) -> tuple[np.ndarray, np.ndarray]:
    """Points (N,3) mm where camera rays (N,3) meet ``plane`` (4,) ``(n, d)``; and the valid mask (N,).

    Rays nearly parallel to the plane (``|n·r| <= min_cos |r|``) or meeting it behind the camera are
    invalid; their points are NaN.
    """
    return intersect_rays_plane(np.asarray(rays, dtype=np.float64).reshape(-1, 3),
                                np.asarray(plane, dtype=np.float64), min_cos)


def _plane_of(params: np.ndarray, steps_per_revolution: int, step: int) -> np.ndarray:
    """The plane at ``step`` of a stepper laser given as 10 numbers: plane (4), axis point (3), direction (3)."""
    las = Laser(0, params[:4], LaserAxis(params[4:7], params[7:10]), steps_per_revolution)
    return las.plane_at_step(step)


def plane_covariance_at_step(laser: Laser, uncertainty: dict | None, step: int) -> np.ndarray | None:
    """Covariance (4,4) of ``laser.plane_at_step(step)`` over ``(nx, ny, nz, d)``, camera frame (mm).

    ``uncertainty`` is the rig's ``uncertainty.lasers[id]`` block (or None). Its ``plane_cov`` is the
    step-0 plane's; for a stepper laser it is carried to ``step`` through the rotation about the axis
    (Jacobian by central differences), adding ``axis_direction_cov`` and ``axis_point_cov`` if present.
    Returns None when the rig has no plane covariance for this laser.
    """
    if not uncertainty or uncertainty.get("plane_cov") is None:
        return None
    try:
        P = np.asarray(uncertainty["plane_cov"], dtype=np.float64).reshape(4, 4)
    except (TypeError, ValueError):
        raise FormatError(f"laser {laser.id}: uncertainty plane_cov must be a 4x4 matrix") from None
    if laser.axis is None or step == 0:
        return P
    x0 = np.concatenate([laser.plane, laser.axis.point, laser.axis.direction])
    C = np.zeros((10, 10))
    C[:4, :4] = P
    for key, sl in (("axis_point_cov", slice(4, 7)), ("axis_direction_cov", slice(7, 10))):
        if uncertainty.get(key) is not None:
            C[sl, sl] = np.asarray(uncertainty[key], dtype=np.float64).reshape(3, 3)
    J = np.empty((4, 10))
    for i in range(10):
        h = 1e-6 * max(1.0, abs(x0[i]))
        xp, xm = x0.copy(), x0.copy()
        xp[i] += h
        xm[i] -= h
        J[:, i] = (_plane_of(xp, laser.steps_per_revolution, step)
                   - _plane_of(xm, laser.steps_per_revolution, step)) / (2.0 * h)
    return J @ C @ J.T


def column_noise_vectors(rays: np.ndarray, points_cam: np.ndarray, plane: np.ndarray, ray_du: np.ndarray,
                         column_sigma_px: float | np.ndarray) -> np.ndarray:
    """Per-point noise vectors (N,3) mm, camera frame: ``σ_u · dX/du``, how far a 1-sigma error of the
    stripe column moves each ray-plane point (along the line where the plane meets the pixel's row).

    rays (N,3) unit camera rays, points_cam (N,3) their points, plane (4,) ``(n, d)``, ray_du (N,3)
    ``dr/du`` per px, column_sigma_px the column's 1-sigma (px), a scalar or (N,).
    """
    r = np.asarray(rays, dtype=np.float64)
    n, d = plane[:3], float(plane[3])
    nr = r @ n
    dr = np.asarray(ray_du, dtype=np.float64)
    # (d/(n·r)) (dr - r (n·dr)/(n·r)): the ray's own scale drops out
    dX = (d / nr)[:, None] * (dr - r * ((dr @ n) / nr)[:, None])
    s = np.broadcast_to(np.asarray(column_sigma_px, dtype=np.float64), (len(r),))
    return s[:, None] * dX


def point_covariance(rays: np.ndarray, points_cam: np.ndarray, plane: np.ndarray,
                     plane_cov: np.ndarray | None, ray_du: np.ndarray | None,
                     column_sigma_px: float | np.ndarray | None) -> np.ndarray:
    """First-order covariance (N,3,3), mm², of ray-plane points from the plane's and the column's noise.

    rays (N,3) unit camera rays, points_cam (N,3) their points ``X = r d/(n·r)`` (camera frame, mm),
    plane (4,) ``(n, d)``, plane_cov (4,4) or None, ray_du (N,3) ``dr/du`` per px or None,
    column_sigma_px the stripe centre's noise across the stripe (px; scalar or (N,)) or None.
    """
    r = np.asarray(rays, dtype=np.float64)
    X = np.asarray(points_cam, dtype=np.float64)
    n = plane[:3]
    nr = r @ n                                           # (N,)
    C = np.zeros((len(r), 3, 3))
    if plane_cov is not None:
        J = np.empty((len(r), 3, 4))
        J[:, :, :3] = -X[:, :, None] * r[:, None, :] / nr[:, None, None]
        J[:, :, 3] = r / nr[:, None]
        C += J @ plane_cov @ J.transpose(0, 2, 1)
    if ray_du is not None and column_sigma_px is not None and np.any(np.asarray(column_sigma_px) > 0):
        v = column_noise_vectors(r, X, plane, ray_du, column_sigma_px)
        C += v[:, :, None] * v[:, None, :]
    return C


def turntable_jacobian_parts(turntable: Turntable) -> tuple[np.ndarray, np.ndarray]:
    """How the camera → turntable transform at step 0, ``x_obj = M x + c``, moves with the turntable's
    6 numbers (axis point, axis direction; camera frame): ``dM`` (6,3,3) and ``dc`` (6,3), by central
    differences. At step s the transform is turned by a rotation that does not depend on them, so its
    derivatives are these turned the same way."""
    probe = np.vstack([np.zeros((1, 3)), np.eye(3)])
    dM = np.empty((6, 3, 3))
    dc = np.empty((6, 3))
    for i in range(6):
        h = 1e-4 if i < 3 else 1e-7
        out = []
        for sgn in (1.0, -1.0):
            pt, ax = turntable.point.copy(), turntable.axis.copy()
            (pt if i < 3 else ax)[i % 3] += sgn * h
            out.append(replace(turntable, point=pt, axis=ax).camera_to_object(probe, 0))
        d = (out[0] - out[1]) / (2.0 * h)  # rows: c, then M's columns plus c
        dc[i] = d[0]
        dM[i] = (d[1:] - d[0]).T
    return dM, dc


def turntable_covariance(turntable: Turntable, points_cam: np.ndarray, step: int | float,
                         point_cov: np.ndarray | None, axis_cov: np.ndarray | None,
                         parts: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Covariance (N,3,3) mm², turntable frame, of ``turntable.camera_to_object(points_cam, step)`` from
    the turntable's own uncertainty: ``point_cov`` (3,3) mm² of its axis point and ``axis_cov`` (3,3) of
    its unit axis (camera frame), either None. First order, through :func:`turntable_jacobian_parts`
    (pass ``parts`` to reuse them); the axis is renormalised, so its covariance's radial part drops out."""
    X = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    C6 = np.zeros((6, 6))
    if point_cov is not None:
        C6[:3, :3] = np.asarray(point_cov, dtype=np.float64).reshape(3, 3)
    if axis_cov is not None:
        C6[3:, 3:] = np.asarray(axis_cov, dtype=np.float64).reshape(3, 3)
    dM, dc = parts if parts is not None else turntable_jacobian_parts(turntable)
    Rz = rotation_about_axis(np.array([0.0, 0.0, 1.0]), -turntable.angle(step))
    J0 = np.einsum("iab,nb->nai", dM, X) + dc.T[None]  # (N, 3, 6) at step 0
    J = np.einsum("ab,nbi->nai", Rz, J0)
    return J @ C6 @ J.transpose(0, 2, 1)


def worst_sigma(cov: np.ndarray) -> np.ndarray:
    """Worst-direction standard deviation (N,) = sqrt of the largest eigenvalue of covariances (N,3,3)."""
    w = np.linalg.eigvalsh(np.asarray(cov, dtype=np.float64))
    return np.sqrt(np.maximum(w[:, -1], 0.0))


@dataclass(frozen=True)
class TriangulatedPoints:
    """The points of one laser frame that survived triangulation.

    positions: (M,3) float64 mm, turntable frame at step 0 (the object's frame).
    points_cam: (M,3) float64 mm, camera frame at the frame's turntable step.
    pixel: (M,2) float64 ``(u, v)`` px of the stripe samples (pixel-centre convention).
    kept: (N,) bool over the input pixels: which ones gave a point.
    covariance: (M,3,3) float64 mm², each point's total covariance in the turntable frame (the frame of
    ``positions``), or None without uncertainty.
    noise: (M,3) float64 mm, turntable frame, the per-point (independent) part of ``covariance`` as a
    vector ``σ_u dX/du`` (its covariance is ``noise noiseᵀ``; the rest of ``covariance`` is shared by
    the points of one calibration), or None without stripe noise.
    """

    positions: np.ndarray
    points_cam: np.ndarray
    pixel: np.ndarray
    kept: np.ndarray
    covariance: np.ndarray | None = None
    noise: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.positions)

    @cached_property
    def sigma(self) -> np.ndarray | None:
        """(M,) float64 mm worst-direction standard deviation (:func:`worst_sigma` of ``covariance``), or
        None without uncertainty; computed when first asked for (``reconstruct`` wants the sigma along
        the normal instead, from the covariance)."""
        return None if self.covariance is None else worst_sigma(self.covariance)


class Triangulator:
    """Stripe pixels → turntable-frame points for one rig (camera model loaded once).

    ``rig`` a :class:`calib.rig.Rig`; ``model`` its mrcal camera model (loaded from the rig if None);
    ``min_cos`` the smallest ``|n·r|`` kept; ``with_sigma`` False skips the uncertainty even where the rig
    has it. The plane and its covariance are computed once per (laser, laser step).
    """

    def __init__(self, rig: Rig, model=None, *, min_cos: float = DEFAULT_MIN_COS, with_sigma: bool = True):
        self.rig = rig
        self.model = model if model is not None else rig.load_camera()
        self.min_cos = float(min_cos)
        self.with_sigma = bool(with_sigma)
        self._planes: dict[tuple[int, int], tuple[np.ndarray, np.ndarray | None, float | None]] = {}
        tt = (rig.uncertainty or {}).get("turntable") or {} if self.with_sigma else {}
        self._tt_cov = (tt.get("point_cov"), tt.get("axis_cov"))
        if all(c is None for c in self._tt_cov):
            self._tt_cov = None
        self._tt_parts = None if self._tt_cov is None else turntable_jacobian_parts(rig.turntable)

    def laser_uncertainty(self, laser_id: int) -> dict | None:
        """The rig's ``uncertainty.lasers[id]`` block, or None."""
        lasers = (self.rig.uncertainty or {}).get("lasers") or {}
        return lasers.get(str(laser_id)) or lasers.get(laser_id)

    def has_sigma(self, laser_id: int) -> bool:
        """Whether points of this laser get a sigma (the rig has its plane covariance or stripe noise)."""
        u = self.laser_uncertainty(laser_id)
        return self.with_sigma and bool(u) and (u.get("plane_cov") is not None
                                                or bool(u.get("stripe_sigma_px")))

    def plane(self, laser_id: int, laser_step: int) -> tuple[np.ndarray, np.ndarray | None, float | None]:
        """``(plane (4,), plane covariance (4,4) or None, stripe sigma px or None)`` at a laser step."""
        key = (int(laser_id), int(laser_step))
        if key not in self._planes:
            laser = self.rig.laser(laser_id)
            unc = self.laser_uncertainty(laser_id) if self.with_sigma else None
            cov = plane_covariance_at_step(laser, unc, laser_step) if unc else None
            s_px = float(unc["stripe_sigma_px"]) if unc and unc.get("stripe_sigma_px") else None
            self._planes[key] = (laser.plane_at_step(laser_step), cov, s_px)
        return self._planes[key]

    def triangulate(self, pixels: np.ndarray, laser_id: int, laser_step: int, turntable_step: int,
                    column_sigma_px: np.ndarray | None = None,
                    error_directions: np.ndarray | None = None) -> TriangulatedPoints:
        """Points of stripe pixels (N,2) ``(u, v)`` seen with laser ``laser_id`` at ``laser_step`` and the
        table at ``turntable_step``: turntable frame at step 0, mm (see :class:`TriangulatedPoints`).

        ``column_sigma_px`` (N,) the 1-sigma of each pixel's measured coordinate (the extractor's
        ``centre_sigma``): the column, or along ``error_directions`` (N,2) unit image directions where
        given (a centre fitted along an image column is uncertain in v); without it the rig's
        ``stripe_sigma_px`` is used for every pixel. Points get a sigma only where the rig carries
        uncertainty (of this laser or of the turntable).
        """
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        plane, cov, s_rig = self.plane(laser_id, laser_step)
        want_sigma = self.with_sigma and not (cov is None and not s_rig and self._tt_cov is None)
        if error_directions is not None and np.shape(error_directions) != px.shape:
            raise ValueError(f"error_directions has shape {np.shape(error_directions)} for {len(px)} pixels")
        if want_sigma:
            rays, ray_du = pixel_rays_and_column_derivative(self.model, px, directions=error_directions)
        else:
            rays, ray_du = pixel_rays(self.model, px), None
        pts, valid = triangulate_rays(rays, plane, self.min_cos)
        pts, rays, pxk = pts[valid], rays[valid], px[valid]
        turntable = self.rig.turntable
        obj = turntable.camera_to_object(pts, turntable_step)
        if not want_sigma:
            # a rig without uncertainty: a sigma from the stripe alone would pass for the whole error
            return TriangulatedPoints(obj, pts, pxk, valid)
        s_px = None
        if column_sigma_px is not None:
            s_px = np.asarray(column_sigma_px, dtype=np.float64).reshape(-1)
            if len(s_px) != len(px):
                raise ValueError(f"column_sigma_px has {len(s_px)} values for {len(px)} pixels")
            s_px = s_px[valid]
        elif s_rig:
            s_px = s_rig
        # the covariance turns with the points: L, the linear part of camera → object frame
        c0 = turntable.camera_to_object(np.zeros((1, 3)), turntable_step)
        L = (turntable.camera_to_object(np.eye(3), turntable_step) - c0).T
        cov_obj = (np.zeros((len(pts), 3, 3)) if cov is None
                   else L @ point_covariance(rays, pts, plane, cov, None, None) @ L.T)
        noise = None
        if s_px is not None:
            noise = column_noise_vectors(rays, pts, plane, ray_du[valid], s_px) @ L.T
            cov_obj = cov_obj + noise[:, :, None] * noise[:, None, :]
        if self._tt_cov is not None:
            cov_obj = cov_obj + turntable_covariance(turntable, pts, turntable_step, *self._tt_cov, parts=self._tt_parts)
        return TriangulatedPoints(obj, pts, pxk, valid, cov_obj, noise)
