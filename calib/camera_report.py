"""The camera calibration report: figures, plain-words warnings, JSON and PNG plots."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mrcal
import numpy as np

from calib.camera_calibration import CameraCalibration, projection_sigma

COVERAGE_GRID = (8, 6)  # cells across, down


@dataclass
class CameraReport:
    """Figures a user checks after a camera calibration (all px unless named otherwise)."""

    summary: dict[str, Any]
    per_image: list[dict[str, Any]]
    rejected: list[dict[str, Any]]
    coverage: np.ndarray  # (rows, cols) count of observed points per image cell
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": "fabscan.camera-report/1",
            "summary": self.summary,
            "per_image": self.per_image,
            "rejected": self.rejected,
            "coverage": {"grid_cells_x_y": list(COVERAGE_GRID), "counts": self.coverage.tolist()},
            "warnings": self.warnings,
        }


def _param_names(lensmodel: str, n: int) -> list[str]:
    names = ["fx", "fy", "cx", "cy"]
    if lensmodel.startswith("LENSMODEL_OPENCV"):
        names += ["k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"][: n - 4]
    else:
        names += [f"d{i}" for i in range(n - 4)]
    return names[:n]


def coverage_counts(cal: CameraCalibration) -> np.ndarray:
    """Observed inlier points per image cell, (rows, cols) of :data:`COVERAGE_GRID`."""
    w, h = cal.model.imagersize()
    gx, gy = COVERAGE_GRID
    q = cal.observed[cal.inlier]
    ix = np.clip((q[:, 0] / w * gx).astype(int), 0, gx - 1)
    iy = np.clip((q[:, 1] / h * gy).astype(int), 0, gy - 1)
    counts = np.zeros((gy, gx), int)
    np.add.at(counts, (iy, ix), 1)
    return counts


def build_report(cal: CameraCalibration, distance_mm: float | None = None) -> CameraReport:
    """Summarise a calibration: RMS, per-image RMS, rejected points, intrinsics ± 1σ, projection
    uncertainty at the centre and corners (at ``distance_mm``, default: the median board
    distance), coverage, and warnings."""
    lensmodel, intr = cal.model.intrinsics()
    w, h = (int(v) for v in cal.model.imagersize())
    names = _param_names(lensmodel, len(intr))
    if distance_mm is None:
        distance_mm = float(np.median(np.linalg.norm(cal.rt_cam_board[:, 3:], axis=1)))
    probe = {
        "centre": ((w - 1) / 2, (h - 1) / 2),
        "top-left": (0.0, 0.0),
        "top-right": (w - 1.0, 0.0),
        "bottom-left": (0.0, h - 1.0),
        "bottom-right": (w - 1.0, h - 1.0),
    }
    try:
        sig = projection_sigma(cal.model, np.array(list(probe.values())), distance_mm)
        proj = {k: float(s) for k, s in zip(probe, sig)}
    except Exception as e:  # mrcal cannot propagate (e.g. a model without optimization inputs)
        proj = {"error": str(e).splitlines()[0]}
    per_rms = cal.per_image_rms()
    per_image = []
    for i, path in enumerate(cal.image_paths):
        m = cal.image_index == i
        per_image.append(
            {
                "image": path,
                "points": int(m.sum()),
                "rejected": int((m & ~cal.inlier).sum()),
                "rms_px": float(per_rms[i]),
                "distance_mm": float(np.linalg.norm(cal.rt_cam_board[i, 3:])),
            }
        )
    rejected = [
        {
            "image": cal.image_paths[int(cal.image_index[j])],
            "point": int(cal.point_id[j]),
            "observed_px": cal.observed[j].tolist(),
            "error_px": float(np.linalg.norm(cal.residuals[j])),
        }
        for j in np.flatnonzero(~cal.inlier)
    ]
    cov = coverage_counts(cal)
    warnings = []
    frac = float(np.mean(cov > 0))
    corners = [cov[0, 0], cov[0, -1], cov[-1, 0], cov[-1, -1]]
    if frac < 0.6:
        warnings.append(
            f"poor coverage: only {frac:.0%} of the image holds board points — move the board into the empty "
            "parts of the image (see the coverage plot); the lens model is extrapolated there"
        )
    elif sum(c == 0 for c in corners) >= 2:
        warnings.append("the image corners hold no board points: distortion there is extrapolated")
    med = float(np.nanmedian(per_rms))
    for rec in per_image:
        if rec["rms_px"] > max(2.5 * med, med + 0.3):
            warnings.append(
                f"{rec['image']} is an outlier image: RMS {rec['rms_px']:.2f} px against a median of {med:.2f} px "
                "(motion blur, a bent board or a bad detection) — consider removing it"
            )
    if len(cal.image_paths) < 10:
        warnings.append(f"only {len(cal.image_paths)} usable images: 10-20 at varied tilts give a reliable model")
    if cal.inlier.size and (~cal.inlier).mean() > 0.05:
        warnings.append(f"{(~cal.inlier).mean():.0%} of the points were rejected as outliers")
    summary = {
        "solver": cal.solver,
        "lensmodel": lensmodel,
        "image_size": [w, h],
        "images_used": len(cal.image_paths),
        "points": int(cal.inlier.size),
        "points_rejected": int((~cal.inlier).sum()),
        "rms_px_per_point": cal.rms_per_point,
        "rms_px_per_axis": cal.rms_per_axis,
        "rms_definition": "per_point: sqrt(mean(|e|^2)) over inlier points (OpenCV's RMS); "
        "per_axis: sqrt(mean(e_x^2, e_y^2)) = per_point/sqrt(2) (mrcal's RMS)",
        "pixel_noise_sigma_px": cal.pixel_sigma,
        "intrinsics": {n: float(v) for n, v in zip(names, intr)},
        "intrinsics_sigma": {n: float(s) for n, s in zip(names, cal.intrinsics_sigma)},
        "projection_uncertainty_px": {"distance_mm": distance_mm, "worst_direction_1sigma": proj},
        "coverage_fraction": frac,
        "notes": cal.notes,
    }
    return CameraReport(summary, per_image, rejected, cov, warnings)


def write_plots(cal: CameraCalibration, report: CameraReport, out_dir: Path, stem: str = "camera",
                target: Any = None) -> list[Path]:
    """Write residual-vector, coverage and uncertainty PNG plots (headless); returns their paths.

    ``target(path)``, if given, is the file to write each plot's ``path`` into (a publication's temporary
    file, :class:`calib.fileformat.Publication`); by default each is written atomically in place."""
    from calib.fileformat import save_figure_atomic

    def save(fig: Any, path: Path) -> None:
        if target is None:
            save_figure_atomic(fig, path, dpi=90)
        else:
            fig.savefig(target(path), dpi=90, format="png")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    w, h = (int(v) for v in cal.model.imagersize())
    paths = []

    fig, ax = plt.subplots(figsize=(8, 6))
    q, e = cal.observed, cal.residuals
    scale = 0.1 * w / max(np.percentile(np.linalg.norm(e[cal.inlier], axis=1), 95), 1e-6)
    ax.quiver(q[cal.inlier, 0], q[cal.inlier, 1], e[cal.inlier, 0] * scale, e[cal.inlier, 1] * scale,
              angles="xy", scale_units="xy", scale=1, width=0.002, color="tab:blue")
    if (~cal.inlier).any():
        ax.scatter(q[~cal.inlier, 0], q[~cal.inlier, 1], marker="x", color="red", label="rejected")
        ax.legend(loc="upper right")
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_aspect("equal")
    ax.set_title(f"residuals (projected − observed, ×{scale:.0f}); RMS {cal.rms_per_point:.3f} px per point")
    paths.append(out_dir / f"{stem}-residuals.png")
    save(fig, paths[-1])
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 6))
    im = ax.imshow(report.coverage, extent=(0, w, h, 0), cmap="viridis", interpolation="nearest")
    ax.scatter(q[:, 0], q[:, 1], s=1, color="white", alpha=0.4)
    fig.colorbar(im, ax=ax, label="points per cell")
    ax.set_title(f"coverage: {report.summary['coverage_fraction']:.0%} of cells hold points")
    paths.append(out_dir / f"{stem}-coverage.png")
    save(fig, paths[-1])
    plt.close(fig)

    try:
        gx, gy = 32, 24
        xs, ys = np.meshgrid(np.linspace(0, w - 1, gx), np.linspace(0, h - 1, gy))
        d = report.summary["projection_uncertainty_px"]["distance_mm"]
        sig = projection_sigma(cal.model, np.stack([xs, ys], axis=-1), d)
        fig, ax = plt.subplots(figsize=(8, 6))
        cs = ax.contourf(xs, ys, sig, levels=12, cmap="magma_r")
        ax.set_ylim(h - 1, 0)
        ax.set_aspect("equal")
        fig.colorbar(cs, ax=ax, label="projection uncertainty, worst direction 1σ (px)")
        ax.set_title(f"projection uncertainty at {d:.0f} mm")
        paths.append(out_dir / f"{stem}-uncertainty.png")
        save(fig, paths[-1])
        plt.close(fig)
    except Exception:  # pragma: no cover - mrcal cannot propagate for this model
        pass
    return paths


def write_opencv_yaml(model: mrcal.cameramodel, path: Path) -> None:
    """Write the intrinsics as OpenCV/ROS ``camera_info``-style YAML (OpenCV lens models only)."""
    import cv2

    from calib.errors import FabScanError

    lensmodel, intr = model.intrinsics()
    if not (lensmodel.startswith("LENSMODEL_OPENCV") or lensmodel == "LENSMODEL_PINHOLE"):
        raise FabScanError(f"--opencv-yaml needs an OpenCV lens model, not {lensmodel}")
    w, h = (int(v) for v in model.imagersize())
    K = np.array([[intr[0], 0, intr[2]], [0, intr[1], intr[3]], [0, 0, 1]])
    from calib.fileformat import atomic_output

    with atomic_output(path) as tmp:
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", w)
        fs.write("image_height", h)
        fs.write("camera_matrix", K)
        fs.write("distortion_model", "plumb_bob" if len(intr) <= 9 else "rational_polynomial")
        fs.write("distortion_coefficients", np.asarray(intr[4:], float).reshape(1, -1))
        fs.release()
