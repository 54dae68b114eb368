"""``calibrate laser`` and ``calibrate turntable`` as library calls: captures on disk → ``rig.json``.

Reads a capture directory (``fabscan.capture/1``), detects the board in its board frames, finds
the laser stripes on the board in its laser/background pairs, runs the solvers of
:mod:`calib.laser` and :mod:`calib.turntable`, and writes or updates the rig file with the
results, their covariances and a report (JSON and PNG).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import mrcal
import numpy as np

from calib.capture import Capture, read_capture
from calib.boards import BoardSpec, board_from_dict
from calib.camera_model import check_image_size, read_cameramodel
from calib.detect import DetectorOptions, detect_board
from calib.errors import FabScanError
from calib.fileformat import Publication
from calib.laser import LaserCalibration, LaserView, Stripe, calibrate_laser
from calib.pose import board_pose
from calib.rig import Rig, _jsonable, read_rig, write_rig
from calib.turntable import BoardObservation, TurntableCalibration, calibrate_turntable


@dataclass
class BoardFrame:
    """A detected board in one capture frame."""

    turntable_step: int
    laser_step: int
    file: str
    pixels: np.ndarray
    ids: np.ndarray


def _open(capture_dir: Path | str, kind: str, camera: Path | str) -> tuple[Capture, mrcal.cameramodel, BoardSpec]:
    cap = read_capture(capture_dir)
    if cap.kind != kind:
        raise FabScanError(f"{cap.path}: is a {cap.kind} capture; `calibrate {kind.split('-')[0]}` needs a {kind} capture")
    model = read_cameramodel(camera)
    check_image_size(model, cap.image_size, str(cap.path))
    if cap.board is None:
        raise FabScanError(f"{cap.path}: capture.json has no 'board' entry")
    return cap, model, board_from_dict(cap.board)


def detect_board_frames(
    cap: Capture, board: BoardSpec, detector: DetectorOptions | None = None,
    progress: Callable[[int, int], None] | None = None, cache_file: Path | None = None,
) -> tuple[list[BoardFrame], list[str]]:
    """Board detections in the capture's ``board`` frames; and the files where none was found.

    With ``cache_file`` the detections are read from and added to that detection cache
    (``fabscan.detections/1``, as ``calibrate camera`` keeps it).
    """
    from concurrent.futures import ThreadPoolExecutor

    frames = cap.frames_with_role("board")
    if not frames:
        raise FabScanError(f"{cap.path}: capture has no board frames")
    opt = detector or DetectorOptions(detector="classic")
    if cache_file is not None:
        from calib.detect import detect_images

        dets = detect_images([cap.path / f.file for f in frames], board, opt, cache_file=cache_file, workers=2,
                             progress=progress)
        found = [BoardFrame(f.turntable_step, f.laser_step, f.file, d.points, d.ids) for f, d in zip(frames, dets) if d.found]
        return found, [f.file for f, d in zip(frames, dets) if not d.found]

    def work(f):
        img = cap.image(f)
        grey = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        return detect_board(grey, board, opt, f.file)

    found, missing = [], []
    with ThreadPoolExecutor(max_workers=2) as pool:
        for i, (f, d) in enumerate(zip(frames, pool.map(work, frames))):
            if d.found:
                found.append(BoardFrame(f.turntable_step, f.laser_step, f.file, d.points, d.ids))
            else:
                missing.append(f.file)
            if progress:
                progress(i + 1, len(frames))
    return found, missing


def detect_marker_frames(cap: Capture, board: BoardSpec,
                         model: mrcal.cameramodel) -> tuple[list[BoardFrame], list[str]]:
    """The markers of a marker target in the capture's ``board`` frames, their sides fitted through the
    camera's lens (:func:`calib.markers.detect_markers`); and the files where none was found."""
    from concurrent.futures import ThreadPoolExecutor

    from calib.markers import detect_markers

    frames = cap.frames_with_role("board")
    if not frames:
        raise FabScanError(f"{cap.path}: capture has no board frames")

    def work(f):
        img = cap.image(f)
        grey = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        return detect_markers(grey, board, f.file, model=model)

    found, missing = [], []
    with ThreadPoolExecutor(max_workers=2) as pool:
        for f, d in zip(frames, pool.map(work, frames)):
            if d.found:
                found.append(BoardFrame(f.turntable_step, f.laser_step, f.file, d.points, d.ids))
            else:
                missing.append(f.file)
    return found, missing


def off_edge(albedo: np.ndarray, rows: np.ndarray, cols: np.ndarray, width: np.ndarray, max_contrast: float = 0.35) -> np.ndarray:
    """Bool (M,): stripe points whose profile lies on one shade of the board.

    ``albedo`` (H,W) is the board frame (lit, laser off). A stripe centre measured across a
    black/white square edge is pulled towards the white side (by up to its width); points whose
    window ``col ± 2.5·width`` spans an albedo contrast ``(max − min)/max`` above ``max_contrast``
    are dropped.
    """
    a = cv2.GaussianBlur(albedo.astype(np.float32), (0, 0), 0.7)
    h, w = a.shape
    half = np.clip(np.ceil(2.5 * np.nan_to_num(width, nan=2.0)), 2, 15).astype(int)
    keep = np.zeros(len(rows), bool)
    for i, (r, c, hw) in enumerate(zip(rows, cols, half)):
        c0, c1 = max(int(round(c)) - hw, 0), min(int(round(c)) + hw + 1, w)
        seg = a[int(r), c0:c1]
        if seg.size:
            keep[i] = (seg.max() - seg.min()) <= max_contrast * max(seg.max(), 1e-6)
    return keep


def board_region_mask(model: mrcal.cameramodel, rt_cam_board: np.ndarray, board: BoardSpec,
                      size: tuple[int, int], border_squares: float = 0.7) -> np.ndarray:
    """Bool mask (H,W) of the board's image: its point grid grown by ``border_squares`` squares."""
    wn, hn = board.grid_size
    s = board.square_mm
    b = border_squares * s
    outline = np.array([[-b, -b, 0], [(wn - 1) * s + b, -b, 0], [(wn - 1) * s + b, (hn - 1) * s + b, 0], [-b, (hn - 1) * s + b, 0]])
    # sample the edges so the mask follows the lens distortion
    edge = np.concatenate([np.linspace(outline[i], outline[(i + 1) % 4], 20, endpoint=False) for i in range(4)])
    q = mrcal.project(mrcal.transform_point_rt(rt_cam_board, edge), *model.intrinsics())
    mask = np.zeros((size[1], size[0]), np.uint8)
    cv2.fillPoly(mask, [np.round(q).astype(np.int32)], 1)
    return mask.astype(bool)


@dataclass
class LaserRun:
    rig: Rig
    calibrations: dict[int, LaserCalibration]
    report: dict[str, Any]
    written: list[Path] = field(default_factory=list)


def laser_views(
    cap: Capture, model: mrcal.cameramodel, board: BoardSpec, progress: Callable[[int, int], None] | None = None,
    cache_file: Path | None = None,
) -> tuple[dict[int, list[LaserView]], list[str]]:
    """The board detections and laser stripes of a laser-calibration capture, per laser id.

    Each laser's views are the board frames (one per turntable step) with the stripes found on
    the board in the laser/background pairs at that step; and the board frames without a board.
    """
    from reconstruct.laser_line import extract_laser_line

    boards, missing = detect_board_frames(cap, board, cache_file=cache_file)
    obj = board.object_points()
    poses = {}
    board_file = {}
    for bf in boards:
        rt, rms = board_pose(model, obj[bf.ids], bf.pixels)
        poses[bf.turntable_step] = (bf, rt)
        board_file[bf.turntable_step] = bf.file
    if not poses:
        raise FabScanError(f"{cap.path}: no {board.label} found in any of its {len(missing)} board frames")
    stripes: dict[int, dict[int, list[Stripe]]] = {}
    pairs = list(cap.laser_pairs())
    if not pairs:
        raise FabScanError(f"{cap.path}: capture has no laser/background frame pairs")
    for i, (lf, bg) in enumerate(pairs):
        if lf.turntable_step not in poses:
            continue
        bf, rt = poses[lf.turntable_step]
        mask = board_region_mask(model, rt, board, cap.image_size)
        line = extract_laser_line(cap.image(lf), cap.image(bg), mask=mask)
        if len(line.rows) == 0:
            continue
        shade = cv2.imread(str(cap.path / board_file[lf.turntable_step]), cv2.IMREAD_GRAYSCALE)
        keep = off_edge(shade, line.rows, line.cols, line.width)
        if keep.sum() < 5:
            continue
        q = np.column_stack([line.cols[keep], line.rows[keep].astype(float)])
        stripes.setdefault(int(lf.laser), {}).setdefault(lf.turntable_step, []).append(Stripe(int(lf.laser_step), q))
        if progress:
            progress(i + 1, len(pairs))
    if not stripes:
        raise FabScanError(f"{cap.path}: no laser stripe found on the board in any laser frame — is the laser on and aimed at the board?")
    views = {
        lid: [LaserView(poses[tt][0].pixels, poses[tt][0].ids, st, tt, poses[tt][0].file) for tt, st in sorted(by_tt.items())]
        for lid, by_tt in sorted(stripes.items())
    }
    return views, missing


def calibrate_laser_capture(
    capture_dir: Path | str,
    camera: Path | str,
    output: Path | str,
    fit_step_scale: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> LaserRun:
    """Solve every laser of a ``laser-calibration`` capture and write ``output`` (``fabscan.rig/1``).

    A laser whose frames span more than one laser step (or that the capture marks ``movable``) is
    solved as a stepper laser (plane at step 0 and its axis); otherwise as a fixed plane. If
    ``output`` exists, its lasers are replaced and its turntable kept.
    """
    cap, model, board = _open(capture_dir, "laser-calibration", camera)
    obj = board.object_points()
    views_by_laser, missing = laser_views(cap, model, board, progress)
    lasers_meta = {int(l_["id"]): l_ for l_ in cap.lasers} or {0: {"id": 0, "steps_per_revolution": 3200}}
    cals: dict[int, LaserCalibration] = {}
    for lid, views in sorted(views_by_laser.items()):
        meta = lasers_meta.get(lid, {"steps_per_revolution": 3200})
        n_steps = len({s.laser_step for v in views for s in v.stripes})
        stepper = n_steps > 1  # a laser seen at one step only is solved as a fixed plane
        cals[lid] = calibrate_laser(model, obj, views, stepper=stepper,
                                    steps_per_revolution=int(meta.get("steps_per_revolution", 3200)),
                                    fit_step_scale=fit_step_scale and stepper, laser_id=lid)
    output = Path(output)
    if output.exists():
        rig = read_rig(output)
        rig.camera = Path(camera).resolve()
    else:
        rig = Rig(camera=Path(camera).resolve(), turntable=None, lasers=[])
    rig.lasers = [c.laser for _, c in sorted(cals.items())]
    unc = dict(rig.uncertainty)
    unc["lasers"] = {
        str(lid): {
            "plane_cov": c.covariance["plane_given_camera"],
            "plane_cov_with_camera": c.covariance["plane"],
            "axis_direction_cov": c.covariance.get("axis_direction"),
            "axis_point_cov": c.covariance.get("axis_point"),
            "normal_sigma_deg": c.normal_sigma_deg,
            "distance_sigma_mm": c.distance_sigma_mm,
            "axis_sigma_deg": c.axis_sigma_deg,
            "stripe_sigma_px": c.laser_rms_px,
        }
        for lid, c in cals.items()
    }
    rig.uncertainty = unc
    prov = dict(rig.provenance)
    prov.setdefault("tool", "fabscan calibrate")
    prov["laser"] = {"capture": str(Path(capture_dir).resolve()), "board_frames_without_board": missing}
    rig.provenance = prov
    report = {
        "format": "fabscan.laser-report/1",
        "lasers": {
            str(lid): {
                "plane": c.laser.plane, "axis": None if c.laser.axis is None else
                {"point": c.laser.axis.point, "direction": c.laser.axis.direction},
                "normal_sigma_deg": c.normal_sigma_deg, "distance_sigma_mm": c.distance_sigma_mm,
                "axis_sigma_deg": c.axis_sigma_deg, "step_scale": c.step_scale,
                "plane_rms_mm": c.plane_rms_mm, "laser_rms_px": c.laser_rms_px, "corner_rms_px": c.corner_rms_px,
                "per_view": c.per_observation, "warnings": c.warnings,
            }
            for lid, c in cals.items()
        },
        "board_frames_without_board": missing,
    }
    rpath = output.with_name("laser-report.json")
    with Publication(output.parent) as pub:  # rig, report and plot as one (docs/formats.md, "Atomicity")
        write_rig(pub.temp(output), rig)
        pub.json(rpath, _jsonable(report))
        _plot_laser(cals, pub.temp(output.with_name("laser-report.png")))
    written = [output, rpath, output.with_name("laser-report.png")]
    return LaserRun(rig, cals, report, written)


@dataclass
class TurntableRun:
    rig: Rig
    calibration: TurntableCalibration
    report: dict[str, Any]
    written: list[Path] = field(default_factory=list)


def calibrate_turntable_capture(
    capture_dir: Path | str,
    camera: Path | str,
    rig_path: Path | str,
    base_mm: float | None = None,
    fit_step_scale: bool = True,
    marker_layout: Path | str | None = None,
) -> TurntableRun:
    """Solve the turntable axis from a ``turntable-calibration`` capture and write it into ``rig_path``.

    The capture's target is a board standing on the table or markers on the table (``board.type`` =
    ``markers``). For a board, ``base_mm`` (default: the capture's ``board.base_mm``) is the height of
    its lowest row of points above the table surface. Markers give the table surface themselves (their
    plane at the axis; ``base_mm``, default 0, is how far above the table surface they lie); their
    layout is the capture's ``board.layout``, or the ``marker_layout`` file (``fabscan.marker-layout/1``),
    or else fitted, and is written next to the report (``turntable-markers.json``, turntable frame), so
    that it can be given next time. If ``rig_path`` does not exist, a rig without lasers is written.
    Nothing is written when the target is not found or the solve fails.
    """
    from calib.turntable import calibrate_turntable_markers

    cap, model, board = _open(capture_dir, "turntable-calibration", camera)
    if marker_layout is not None:
        if not board.is_markers:
            raise FabScanError(f"{cap.path}: its target is a {board.label}, not markers: "
                               "a marker layout does not apply")
        from calib.markers import make_markers, read_marker_layout

        layout = read_marker_layout(marker_layout, board.marker_mm)
        board = make_markers(board.dictionary, board.marker_mm, board.ids, layout)
    boards, missing = detect_marker_frames(cap, board, model) if board.is_markers else detect_board_frames(cap, board)
    if board.is_markers and not boards:
        raise FabScanError(f"{cap.path}: no {board.label} found in any of its {len(missing)} board frames; "
                           "nothing written")
    if base_mm is None:
        base_mm = (cap.board or {}).get("base_mm")
    obs = [BoardObservation(b.turntable_step, b.pixels, b.ids, b.file) for b in boards]
    spr = cap.turntable_steps_per_revolution
    if board.is_markers and board.layout:
        cal = calibrate_turntable(model, board.object_points(), obs, spr, base_mm=base_mm,
                                  fit_step_scale=fit_step_scale, markers=True)
    elif board.is_markers:
        cal = calibrate_turntable_markers(model, obs, board.marker_mm, spr, base_mm=base_mm,
                                          fit_step_scale=fit_step_scale)
    else:
        cal = calibrate_turntable(model, board.object_points(), obs, spr, base_mm=base_mm,
                                  fit_step_scale=fit_step_scale)
    rig_path = Path(rig_path)
    rig = read_rig(rig_path) if rig_path.exists() else Rig(camera=Path(camera).resolve(), turntable=None, lasers=[])
    rig.turntable = cal.turntable
    unc = dict(rig.uncertainty)
    unc["turntable"] = {
        "axis_cov": cal.covariance["axis_given_camera"], "point_cov": cal.covariance["point_given_camera"],
        "axis_cov_with_camera": cal.covariance["axis"], "point_cov_with_camera": cal.covariance["point"],
        "step_scale_sigma": cal.step_scale_sigma, "axis_sigma_deg": cal.axis_sigma_deg,
        "point_sigma_mm": cal.point_sigma_mm, "pixel_sigma_px": cal.pixel_sigma,
        "covariance_kind": cal.covariance_kind,
        "table_source": cal.table_source, "table_height_sigma_mm": cal.table_sigma_mm,
    }
    rig.uncertainty = unc
    prov = dict(rig.provenance)
    prov.setdefault("tool", "fabscan calibrate")
    prov["turntable"] = {"capture": str(Path(capture_dir).resolve()), "board_frames_without_board": missing,
                         "rms_px": cal.rms_px, "step_scale": cal.step_scale, "target": board.to_dict(),
                         "fit_ratio": cal.fit_ratio}
    rig.provenance = prov
    report = {
        "format": "fabscan.turntable-report/1",
        "target": board.to_dict(),
        "axis": cal.turntable.axis, "point": cal.turntable.point, "direction": cal.turntable.direction,
        "axis_sigma_deg": cal.axis_sigma_deg, "point_sigma_mm": cal.point_sigma_mm,
        "step_scale": cal.step_scale, "step_scale_sigma": cal.step_scale_sigma,
        "rms_px": cal.rms_px, "pixel_sigma_px": cal.pixel_sigma, "angle_span_deg": cal.angle_span_deg,
        "noise_free_poses_px": cal.noise_px, "fit_ratio": cal.fit_ratio,
        "table": {"source": cal.table_source, "height_sigma_mm": cal.table_sigma_mm, "base_mm": base_mm,
                  "markers_tilt_deg": cal.table_tilt_deg, "markers_plane_rms_mm": cal.table_plane_rms_mm},
        "corners_rejected": cal.rejected, "covariance_kind": cal.covariance_kind,
        "frames": [{"file": o.name, "turntable_step": o.turntable_step, "rms_px": float(r)} for o, r in zip(obs, cal.frame_rms_px)],
        "board_frames_without_board": missing, "warnings": cal.warnings,
    }
    rpath = rig_path.with_name("turntable-report.json")
    written = [rig_path, rpath]
    with Publication(rig_path.parent) as pub:  # rig, reports, layout and plot as one (docs/formats.md)
        if board.is_markers:
            from calib.markers import layout_document

            report["markers"] = {str(k): v for k, v in cal.marker_corners.items()}
            lpath = rig_path.with_name("turntable-markers.json")
            pub.json(lpath, layout_document(
                cal.marker_corners, board, "turntable frame at step 0 of the rig written with it (calib.rig."
                "Turntable.T_cam_table), mm; the table surface is z = 0"))
            written.append(lpath)
        write_rig(pub.temp(rig_path), rig)
        pub.json(rpath, _jsonable(report))
        _plot_turntable(cal, obs, model, board, pub.temp(rig_path.with_name("turntable-report.png")))
    png = rig_path.with_name("turntable-report.png")
    return TurntableRun(rig, cal, report, written + [png])


def _plot_turntable(cal: TurntableCalibration, obs: list[BoardObservation], model: mrcal.cameramodel,
                    board: BoardSpec, path: Path) -> Path:
    """Board origins seen at each step, in the fitted turntable frame (they should lie on one
    circle about the axis at one height), and the reprojection RMS per frame; for markers, their
    fitted corners on the table (top view) instead of the board origins."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4.5))
    th = np.linspace(0, 2 * np.pi, 200)
    steps = [o.turntable_step for o in obs]
    if board.is_markers:
        for mid, c in sorted(cal.marker_corners.items()):
            loop = np.vstack([c, c[:1]])
            axes[0].plot(loop[:, 0], loop[:, 1], "-")
            axes[0].plot(c[0, 0], c[0, 1], "k.", ms=4)
            axes[0].annotate(str(mid), c.mean(axis=0)[:2], ha="center", va="center")
        allc = np.concatenate(list(cal.marker_corners.values()))
        r = np.hypot(allc[:, 0], allc[:, 1]).max()
        axes[0].plot(r * np.cos(th), r * np.sin(th), "k--", lw=0.7)
        axes[0].set_title("markers on the table, turntable frame (top view)")
        heights = [float(np.mean(c[:, 2])) for _, c in sorted(cal.marker_corners.items())]
        axes[1].bar([str(k) for k in sorted(cal.marker_corners)], heights)
        axes[1].set_xlabel("marker id")
        axes[1].set_ylabel("height above the table surface (mm)")
        axes[1].set_title(f"markers' plane: tilt {cal.table_tilt_deg:.3f}°")
    else:
        obj = board.object_points()
        pts = []
        for o in obs:
            rt, _ = board_pose(model, obj[o.ids], o.pixels)
            pts.append(cal.turntable.camera_to_object(rt[3:], 0))  # the origin where it was seen, table frame
        P = np.array(pts)
        r = np.hypot(P[:, 0], P[:, 1])
        axes[0].scatter(P[:, 0], P[:, 1], c=steps, s=14, cmap="viridis")
        axes[0].plot(np.mean(r) * np.cos(th), np.mean(r) * np.sin(th), "k--", lw=0.7)
        axes[0].set_title("board origin per frame, table frame (top view)")
        axes[1].plot(steps, r - np.mean(r), "o", ms=3, label="radius − mean")
        axes[1].plot(steps, P[:, 2] - np.mean(P[:, 2]), "s", ms=3, label="height − mean")
        axes[1].set_xlabel("turntable step")
        axes[1].set_ylabel("mm")
        axes[1].set_title("circle fit: per-frame deviations")
        axes[1].legend()
    axes[0].plot(0, 0, "r+")
    axes[0].set_aspect("equal")
    axes[0].set_xlabel("x (mm)")
    axes[0].set_ylabel("y (mm)")
    axes[2].plot(steps, cal.frame_rms_px, "o-", ms=3)
    axes[2].set_xlabel("turntable step")
    axes[2].set_ylabel("RMS reprojection error (px)")
    axes[2].set_title(f"all frames: {cal.rms_px:.3f} px")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def _plot_laser(cals: dict[int, LaserCalibration], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for lid, c in cals.items():
        P = np.concatenate(c.points_cam)
        axes[0].scatter(P[:, 0], P[:, 2], s=1, label=f"laser {lid}")
        res = [v["plane_rms_mm"] for v in c.per_observation]
        axes[1].plot(res, "o-", label=f"laser {lid}")
    axes[0].set_xlabel("x (mm, camera)")
    axes[0].set_ylabel("z (mm, camera)")
    axes[0].set_title("laser points on the boards (top view)")
    axes[0].legend()
    axes[1].set_xlabel("board pose")
    axes[1].set_ylabel("RMS distance from the plane (mm)")
    axes[1].set_title("plane-fit residuals per board pose")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path
