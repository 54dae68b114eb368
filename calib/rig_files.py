"""``calibrate laser`` and ``calibrate turntable`` as library calls: captures on disk → ``rig.json``.

Reads a capture directory (``fabscan.capture/1``), detects the board in its board frames, finds
the laser stripes on the board in its laser/background pairs, runs the solvers of
:mod:`calib.laser` and :mod:`calib.turntable`, and writes or updates the rig file with the
results, their covariances and a report (JSON and PNG).
"""

from __future__ import annotations

import math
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


DEFAULT_BOARD_MARGIN_MM = 0.0
"""The white margin (mm) assumed around a board's outermost squares when neither the capture
(``board.margin_mm``) nor ``--board-margin-mm`` gives it: none, so a stripe is never taken from beyond
the board's printed squares on a board whose margin is unknown."""


def board_outline(board: BoardSpec, margin_mm: float = 0.0) -> tuple[float, float, float, float]:
    """``(u0, u1, v0, v1)`` mm: the printed board in its own frame, one square (pitch) beyond the
    outermost points on every side, plus a white margin of ``margin_mm``."""
    wn, hn = board.grid_size
    s, m = board.square_mm, float(margin_mm)
    return -s - m, wn * s + m, -s - m, hn * s + m


def board_region_mask(model: mrcal.cameramodel, rt_cam_board: np.ndarray, board: BoardSpec,
                      size: tuple[int, int], margin_mm: float = 0.0) -> np.ndarray:
    """Bool mask (H,W) of the board's image: its printed outline (:func:`board_outline`) at pose
    ``rt_cam_board``, through the lens (the outline's edges are sampled so the mask follows the
    distortion)."""
    u0, u1, v0, v1 = board_outline(board, margin_mm)
    outline = np.array([[u0, v0, 0], [u1, v0, 0], [u1, v1, 0], [u0, v1, 0]], float)
    edge = np.concatenate([np.linspace(outline[i], outline[(i + 1) % 4], 20, endpoint=False) for i in range(4)])
    q = mrcal.project(mrcal.transform_point_rt(rt_cam_board, edge), *model.intrinsics())
    mask = np.zeros((size[1], size[0]), np.uint8)
    cv2.fillPoly(mask, [np.round(q).astype(np.int32)], 1)
    return mask.astype(bool)


def board_coordinates(model: mrcal.cameramodel, rt_cam_board: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Board-frame ``(u, v)`` (..., 2) mm where the rays of ``pixels`` (..., 2) meet the board plane at
    pose ``rt_cam_board``; NaN where a ray misses it."""
    from calib.pose import board_plane, intersect_rays_plane, rt_to_Rt

    q = np.asarray(pixels, float)
    rays = mrcal.unproject(q.reshape(-1, 2), *model.intrinsics(), normalize=True)
    X, _ = intersect_rays_plane(rays, board_plane(rt_cam_board))
    R, t = rt_to_Rt(rt_cam_board)
    return ((X - t) @ R)[:, :2].reshape(q.shape)


SHADE_MARGIN, SHADE_OFF_BOARD, SHADE_PATTERN = -1, -2, -3


def board_shade(board: BoardSpec, uv: np.ndarray, margin_mm: float = 0.0) -> np.ndarray:
    """A label (...,) per board-frame point ``uv`` (..., 2) mm saying which uniformly printed patch
    it lies on: a square's index (chessboard, ChArUco), the white ground between a circle grid's
    circles (0), :data:`SHADE_MARGIN` for the white margin, :data:`SHADE_OFF_BOARD` beyond the board
    or NaN, :data:`SHADE_PATTERN` inside a ChArUco marker or a circle (never one shade).

    Circles are taken as discs of 0.3 times the distance between neighbouring centres (the board
    spec does not give their size; OpenCV's patterns use 0.25).
    """
    u, v = uv[..., 0], uv[..., 1]
    s = board.square_mm
    u0, u1, v0, v1 = board_outline(board, margin_mm)
    wn, hn = board.grid_size
    inside = (u >= u0) & (u <= u1) & (v >= v0) & (v <= v1)  # NaN compares False
    squares = (u >= -s) & (u <= wn * s) & (v >= -s) & (v <= hn * s)
    label = np.where(inside, SHADE_MARGIN, SHADE_OFF_BOARD)
    with np.errstate(invalid="ignore"):
        iu = np.floor(np.nan_to_num(u) / s).astype(int) + 1
        iv = np.floor(np.nan_to_num(v) / s).astype(int) + 1
    if board.type in ("chessboard", "charuco"):
        label = np.where(squares, iv * (wn + 2) + iu, label)
        if board.type == "charuco":
            du = np.abs(np.nan_to_num(u) - (iu - 0.5) * s)
            dv = np.abs(np.nan_to_num(v) - (iv - 0.5) * s)
            half = 0.5 * float(board.marker_mm)
            label = np.where(squares & (du < half) & (dv < half), SHADE_PATTERN, label)
    else:
        from scipy.spatial import cKDTree

        spacing = s * (math.sqrt(2) if board.type == "acircles" else 1.0)
        dist, _ = cKDTree(board.object_points()[:, :2]).query(np.nan_to_num(uv.reshape(-1, 2), nan=1e9))
        label = np.where(squares, 0, label)
        label = np.where(squares & (dist.reshape(u.shape) < 0.3 * spacing), SHADE_PATTERN, label)
    return label


def on_one_shade(model: mrcal.cameramodel, rt_cam_board: np.ndarray, board: BoardSpec, rows: np.ndarray,
                 cols: np.ndarray, width: np.ndarray, margin_mm: float = 0.0) -> np.ndarray:
    """Bool (M,): stripe centres (``rows``, sub-pixel ``cols``) whose profile window along the row,
    ``col ± 2.5·width`` px (2 to 15 px), lies on the board and on one printed shade of it, from the
    board model at pose ``rt_cam_board`` (:func:`board_shade`).

    A stripe centre measured across a black/white edge is pulled towards the white side (by up to
    its width), and one at the board's edge by the background; this needs no laser-off image of the
    board, so it works on laser-on-only captures (where the board frame may be the laser frame).
    """
    half = np.clip(np.ceil(2.5 * np.nan_to_num(np.asarray(width, float), nan=2.0)), 2, 15).astype(int)
    if not len(half):
        return np.zeros(0, bool)
    n = 2 * half + 1
    start = np.concatenate([[0], np.cumsum(n)[:-1]])
    point = np.repeat(np.arange(len(half)), n)
    offs = np.arange(n.sum()) - start[point] - half[point]  # -h..h for each point
    q = np.column_stack([np.asarray(cols, float)[point] + offs, np.asarray(rows, float)[point]])
    labels = board_shade(board, board_coordinates(model, rt_cam_board, q), margin_mm)
    centre = labels[start + half]
    same = np.minimum.reduceat((labels == centre[point]).astype(np.int8), start).astype(bool)
    return same & (centre != SHADE_OFF_BOARD) & (centre != SHADE_PATTERN)


@dataclass
class BoardStripe:
    """The laser stripe found on a board in one laser frame: centre pixels (M,2) px (x, y) kept;
    ``noise_px`` the median of the extractor's centre sigma; ``found``: rows the extractor gave in
    the board's outline; ``background``: what the stripe was measured against (the extractor's
    ``LaserLine.background``)."""

    pixels: np.ndarray
    noise_px: float | None
    found: int
    background: str


def board_stripe(laser: np.ndarray, background: np.ndarray | None, colour: str, model: mrcal.cameramodel,
                 rt_cam_board: np.ndarray, board: BoardSpec, margin_mm: float = 0.0) -> BoardStripe:
    """The laser stripe on the board in one laser frame (uint8 grey or BGR, with its laser-off
    ``background`` frame or None for a laser-on-only frame), the laser of ``colour``: searched
    within the board's printed outline (:func:`board_region_mask`), then kept where it lies on one
    shade of the board (:func:`on_one_shade`)."""
    from reconstruct.laser_line import extract_laser_line

    h, w = laser.shape[:2]
    mask = board_region_mask(model, rt_cam_board, board, (w, h), margin_mm)
    line = extract_laser_line(laser, background, colour=colour, mask=mask)
    if len(line.rows) == 0:
        return BoardStripe(np.zeros((0, 2)), None, 0, line.background)
    keep = on_one_shade(model, rt_cam_board, board, line.rows, line.cols, line.width, margin_mm)
    q = np.column_stack([line.cols[keep], line.rows[keep].astype(float)])
    noise = float(np.median(line.centre_sigma[keep])) if keep.any() else None
    return BoardStripe(q, noise, len(line.rows), line.background)


@dataclass
class LaserObservations:
    """What :func:`laser_observations` found: ``views`` per laser id; ``missing``: board frames
    without a board; ``backgrounds``: per laser, how many stripes were measured against each kind
    of background; ``colours``: each laser's colour as extracted; ``margin_mm``: the board margin
    used; ``without_board``: laser frames whose pose has no detected board."""

    views: dict[int, list[LaserView]]
    missing: list[str]
    backgrounds: dict[int, dict[str, int]]
    colours: dict[int, str]
    margin_mm: float
    without_board: list[str]


@dataclass
class LaserRun:
    rig: Rig
    calibrations: dict[int, LaserCalibration]
    report: dict[str, Any]
    written: list[Path] = field(default_factory=list)


def laser_observations(
    cap: Capture, model: mrcal.cameramodel, board: BoardSpec, progress: Callable[[int, int], None] | None = None,
    cache_file: Path | None = None, laser_colour: str | None = None, margin_mm: float | None = None,
) -> LaserObservations:
    """The board detections and laser stripes of a laser-calibration capture, per laser id.

    A view is a board pose: the frames sharing a ``pose`` (a hand-held board) or else a turntable
    step (``Frame.pose_key``), its board from the pose's first board frame with a detection, its
    stripes from the pose's laser frames — against their laser-off partners, or, where a laser
    frame has none, against the background the extractor estimates. ``laser_colour`` overrides
    the capture's ``lasers[].colour`` for every laser; ``margin_mm`` the capture's
    ``board.margin_mm`` (else :data:`DEFAULT_BOARD_MARGIN_MM`).
    """
    from calib.rig import laser_colour_name

    if margin_mm is None:
        margin_mm = (cap.board or {}).get("margin_mm", DEFAULT_BOARD_MARGIN_MM)
    try:
        margin_mm = float(margin_mm)
    except (TypeError, ValueError):
        raise FabScanError(f"{cap.path}: board margin '{margin_mm}' is not a number of mm") from None
    if not margin_mm >= 0:
        raise FabScanError(f"{cap.path}: the board margin must be 0 mm or more, got {margin_mm:g}")
    override = None if laser_colour is None else laser_colour_name(laser_colour, "--laser-colour")
    boards, missing = detect_board_frames(cap, board, cache_file=cache_file)
    key_of = {f.file: f.pose_key for f in cap.frames_with_role("board")}
    obj = board.object_points()
    poses: dict[tuple[str, int], tuple[BoardFrame, np.ndarray]] = {}
    for bf in boards:
        key = key_of[bf.file]
        if key not in poses or len(bf.ids) > len(poses[key][0].ids):
            poses[key] = (bf, board_pose(model, obj[bf.ids], bf.pixels)[0])
    if not poses:
        raise FabScanError(f"{cap.path}: no {board.label} found in any of its {len(missing)} board frames")
    pairs = list(cap.laser_pairs(require_background=False))
    if not pairs:
        raise FabScanError(f"{cap.path}: capture has no laser frames")
    colours = {int(lf.laser): override or cap.laser_colour(lf.laser) for lf, _ in pairs if lf.laser is not None}
    stripes: dict[int, dict[tuple[str, int], list[Stripe]]] = {}
    backgrounds: dict[int, dict[str, int]] = {}
    without_board = []
    for i, (lf, bg) in enumerate(pairs):
        if progress:
            progress(i + 1, len(pairs))
        if lf.laser is None:
            continue
        if lf.pose_key not in poses:
            without_board.append(lf.file)
            continue
        bf, rt = poses[lf.pose_key]
        lid = int(lf.laser)
        found = board_stripe(cap.image(lf), None if bg is None else cap.image(bg), colours[lid], model, rt, board,
                             margin_mm)
        if len(found.pixels) < 5:
            continue
        counts = backgrounds.setdefault(lid, {})
        counts[found.background] = counts.get(found.background, 0) + 1
        stripe = Stripe(int(lf.laser_step), found.pixels, found.noise_px)
        stripes.setdefault(lid, {}).setdefault(lf.pose_key, []).append(stripe)
    if without_board and len(without_board) == sum(lf.laser is not None for lf, _ in pairs):
        lf = next(f for f, _ in pairs if f.file == without_board[0])
        where = f"pose {lf.pose}" if lf.pose is not None else f"turntable step {lf.turntable_step}"
        raise FabScanError(f"{cap.path}: no laser frame shares its board pose with a detected board (e.g. {lf.file} at "
                           f"{where}); a laser frame's board is the board frame with the same pose or turntable step")
    if not stripes:
        named = ", ".join(sorted(set(colours.values())))
        raise FabScanError(f"{cap.path}: no laser stripe found on the board in any laser frame (looked for {named}) — "
                           "is the laser on and aimed at the board, and is its colour right (--laser-colour)?")
    views = {
        lid: [LaserView(poses[key][0].pixels, poses[key][0].ids, st, poses[key][0].turntable_step, poses[key][0].file,
                        key[1] if key[0] == "pose" else None)
              for key, st in sorted(by_pose.items())]
        for lid, by_pose in sorted(stripes.items())
    }
    return LaserObservations(views, missing, backgrounds, colours, margin_mm, without_board)


def laser_views(
    cap: Capture, model: mrcal.cameramodel, board: BoardSpec, progress: Callable[[int, int], None] | None = None,
    cache_file: Path | None = None,
) -> tuple[dict[int, list[LaserView]], list[str]]:
    """The views of :func:`laser_observations` per laser id, and the board frames without a board."""
    obs = laser_observations(cap, model, board, progress, cache_file)
    return obs.views, obs.missing


def calibrate_laser_capture(
    capture_dir: Path | str,
    camera: Path | str,
    output: Path | str,
    fit_step_scale: bool = False,
    progress: Callable[[int, int], None] | None = None,
    laser_colour: str | None = None,
    board_margin_mm: float | None = None,
) -> LaserRun:
    """Solve every laser of a ``laser-calibration`` capture and write ``output`` (``fabscan.rig/1``).

    A laser whose frames span more than one laser step is solved as a stepper laser (plane at
    step 0 and its axis); otherwise as a fixed plane. If ``output`` exists, its lasers are replaced
    and its turntable kept. ``laser_colour`` (``red``, ``green``, ``blue``, ``white``) overrides the
    capture's colours and is stored with each laser; ``board_margin_mm`` the capture's
    ``board.margin_mm`` (see :func:`laser_observations`). Writes ``laser-report.json`` and
    ``laser-report.png`` next to ``output``.
    """
    cap, model, board = _open(capture_dir, "laser-calibration", camera)
    obj = board.object_points()
    obs = laser_observations(cap, model, board, progress, laser_colour=laser_colour, margin_mm=board_margin_mm)
    lasers_meta = {int(l_["id"]): l_ for l_ in cap.lasers} or {0: {"id": 0, "steps_per_revolution": 3200}}
    cals: dict[int, LaserCalibration] = {}
    for lid, views in sorted(obs.views.items()):
        meta = lasers_meta.get(lid, {"steps_per_revolution": 3200})
        n_steps = len({s.laser_step for v in views for s in v.stripes})
        stepper = n_steps > 1  # a laser seen at one step only is solved as a fixed plane
        try:
            cals[lid] = calibrate_laser(model, obj, views, stepper=stepper,
                                        steps_per_revolution=int(meta.get("steps_per_revolution", 3200)),
                                        fit_step_scale=fit_step_scale and stepper, laser_id=lid, colour=obs.colours[lid])
        except FabScanError as e:
            if not str(e).startswith("only "):
                raise
            raise FabScanError(f"{cap.path}: laser {lid}: {e} (looked for a {obs.colours[lid]} stripe: is that the "
                               "laser's colour? --laser-colour)") from None
        estimated = sum(n for kind, n in obs.backgrounds.get(lid, {}).items() if kind != "laser-off frame")
        if estimated:
            cals[lid].warnings.append(f"{estimated} of {sum(obs.backgrounds[lid].values())} stripes had no laser-off "
                                      "frame: measured against a background estimated from the laser frame")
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
            "covariance_kind": c.covariance_kind,
        }
        for lid, c in cals.items()
    }
    rig.uncertainty = unc
    prov = dict(rig.provenance)
    prov.setdefault("tool", "fabscan calibrate")
    prov["laser"] = {"capture": str(Path(capture_dir).resolve()), "board_frames_without_board": obs.missing,
                     "board_margin_mm": obs.margin_mm, "backgrounds": {str(k): v for k, v in obs.backgrounds.items()}}
    rig.provenance = prov
    report = {
        "format": "fabscan.laser-report/1",
        "lasers": {
            str(lid): {
                "colour": c.laser.colour,
                "plane": c.laser.plane, "axis": None if c.laser.axis is None else
                {"point": c.laser.axis.point, "direction": c.laser.axis.direction},
                "normal_sigma_deg": c.normal_sigma_deg, "distance_sigma_mm": c.distance_sigma_mm,
                "axis_sigma_deg": c.axis_sigma_deg, "step_scale": c.step_scale,
                "covariance_kind": c.covariance_kind,
                "plane_rms_mm": c.plane_rms_mm, "laser_rms_px": c.laser_rms_px, "corner_rms_px": c.corner_rms_px,
                "stripe_noise_px": c.stripe_noise_px, "rejected_points": c.rejected_points,
                "views_used": sum("rejected" not in v for v in c.per_observation),
                "views_rejected": sum("rejected" in v for v in c.per_observation),
                "solver": {"iterations": c.iterations, "converged": c.converged},
                "backgrounds": obs.backgrounds.get(lid, {}),
                "per_view": c.per_observation, "warnings": c.warnings,
            }
            for lid, c in cals.items()
        },
        "board_margin_mm": obs.margin_mm,
        "board_frames_without_board": obs.missing,
        "laser_frames_without_board": obs.without_board,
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
        res = [v.get("plane_rms_mm", np.nan) for v in c.per_observation]
        axes[1].plot(res, "o-", label=f"laser {lid}")
        out = [i for i, v in enumerate(c.per_observation) if "rejected" in v]
        if out:
            axes[1].plot(out, np.zeros(len(out)), "rx", label=f"laser {lid}: left out")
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
