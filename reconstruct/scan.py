"""The reconstruction of a scan capture: frames → stripe → points → filtered cloud → mesh → files.

:func:`reconstruct_capture` is what the ``reconstruct`` command runs; :func:`triangulate_capture` is the
streaming stage alone (a library user can stop there and get a :class:`PointCloud`).

Streaming: the capture is split into one work unit per turntable step (its laser/background pairs, and
the texture frame nearest that step). Workers (a thread pool by default: cv2's PNG decoder and the
extractor's numpy work release the GIL; ``parallel="process"`` uses a process pool) decode a unit's
frames, extract the stripe, triangulate and colour it, and return only the points; no image outlives its
unit, so memory stays at a few frames per worker whatever the length of the scan.

All points are in the turntable frame at step 0, mm (origin where the axis meets the table, z up).
Output files are written into a temporary folder inside ``out_dir`` and published with journalled renames
(:class:`calib.fileformat.Publication`): the points as soon as they are ready (an earlier run's report and
mesh removed with them), then the mesh and the report as one, the report last; the report names this run's
files with their sizes and SHA-256, and a folder without one holds an unfinished run. On any failure the
temporary folder is removed, so nothing half-written is left behind. Workers stop on any error and on Ctrl-C
before it goes on (:func:`ordered_map`).
"""

from __future__ import annotations

import math
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from calib.capture import Capture, Frame, read_capture
from calib.camera_model import check_image_size, project
from calib.errors import FabScanError, FormatError
from calib.fileformat import (FolderLock, OutputError, Publication, cannot_write, folder_in_use,
                              write_json_atomic)
from calib.rig import DEFAULT_LASER_COLOUR, Rig, laser_colour_name, read_rig
from reconstruct.laser_line import (BACKGROUND_ESTIMATED, END_HALF_ROWS, RECONSTRUCT_DIM_EXTEND, RECONSTRUCT_DIM_RATIO,
                                   extract_stripe, stripe_ends)
from reconstruct.pointcloud import (PointCloud, SurfaceScatter, cylinder_roi_mask, estimate_normals,
                                    lower_limit_mask, median_spacing, merge_clouds, statistical_outlier_mask,
                                    surface_scatter, table_points_mask, unsupported_mask)
from reconstruct.triangulate import DEFAULT_MIN_COS, Triangulator, worst_sigma

__all__ = [
    "POINT_FORMATS",
    "MESH_FORMATS",
    "REPORT_FORMAT",
    "ReconstructOptions",
    "ReconstructResult",
    "ScanInput",
    "open_scan",
    "triangulate_capture",
    "filter_cloud",
    "reconstruct_capture",
]

REPORT_FORMAT = "fabscan.reconstruct-report/1"
from reconstruct.formats import MESH_FORMATS, MESHERS, POINT_FORMATS  # noqa: E402  (re-exported)

DROPPED_SHARE = 0.02
"""When the range grid leaves more than this share of the measured surface out (pieces it cannot join),
screened Poisson is made too, and the mesh closer to the measured points (99th percentile) is used."""
DEFAULT_ROI_RADIUS_MM = 100.0  # the FabScan turntable's radius


@dataclass
class ReconstructOptions:
    """What :func:`reconstruct_capture` does; the defaults are the ``reconstruct`` command's.

    point_format: ``ply`` (binary), ``ply-ascii``, ``pcd`` or ``pts``; mesh / mesh_format: ``stl``,
    ``stl-ascii``, ``obj`` (with vertex colours) or ``ply`` (binary, with vertex colours); positive_octant:
    move the mesh to x, y, z >= 1 mm (STL's rule). mesher: ``range`` (the scan's own range grid,
    :func:`reconstruct.range_mesh.mesh_range_grid`; screened Poisson if its mesh fails the check) or
    ``poisson`` (screened Poisson, :func:`reconstruct.mesh.mesh_turntable_scan`, at ``mesh_depth``).
    lower_limit_mm / table_cut: the table's own stripe goes: with ``profile`` (default) the points below
    lower_limit_mm (default 1 mm) where their stripe runs flat (an object's side rising from the plate
    stays), with ``height`` every point below it (default 0.5 mm, FabScan's) (see :func:`filter_cloud`);
    roi_radius_mm / roi_height_mm: the region-of-interest cylinder about the axis (radius: the rig's
    turntable radius if it states one, else 100 mm; height: unlimited); outlier_rule: ``support`` (points no
    neighbouring turntable position confirms) or ``statistical`` (outlier_k / outlier_std_ratio, PCL's);
    outlier_std_ratio None: no outlier removal. workers: parallel workers (default: CPU count);
    parallel: ``thread`` or ``process``. colour: sample the nearest texture frame. sigma: per-point
    standard deviation where the rig has uncertainty. surface_scatter: add to it the scan-wide extra
    scatter its points show about the surface of their neighbouring stripes (:func:`scatter_about_surface`).
    min_cos: rays with ``|n·r|`` below it are dropped.
    extract: keyword arguments of :func:`reconstruct.laser_line.extract_stripe` (default: drop rows
    dimmed by a laser shadow, ``dim_ratio`` :data:`reconstruct.laser_line.RECONSTRUCT_DIM_RATIO`, and
    their dim neighbours, ``dim_extend`` :data:`reconstruct.laser_line.RECONSTRUCT_DIM_EXTEND`, from the
    points file; ``flag_dimmed`` keeps them for the mesh, which they help close).
    stripe_ends: the range-grid mesh continues the runs of stripe rows that end on the rims it takes for the
    object's edges (its bottom, a cap's edge: :func:`reconstruct.range_mesh.edge_rim_points`) to where their
    light falls to half the surface's (:func:`reconstruct.laser_line.stripe_ends`, :func:`_with_stripe_ends`),
    and is made again with them: the bottom is closed on the edge, not on the last lit rows' centres half a
    row inside it. The points file is the same either way.
    progress: a rich progress bar on stderr (None: only when stderr is a terminal).
    table_from: where the table surface (z = 0) comes from: ``auto`` (the rig's, unless it is a guess:
    then the scan's own table stripe, :mod:`reconstruct.table`), ``scan`` or ``rig``.
    overwrite: write into an output folder that holds other files than an earlier result.
    refine_angles: estimate per-step turntable angle corrections from the overlap of the laser sheets'
    clouds (a stepper that lost steps, :mod:`reconstruct.refine_angles`) and turn the points by them before
    they are written; the report's ``refine_angles`` block holds them. Needs two laser sheets.
    laser_colour: the lasers' colour (``red``, ``green``, ``blue`` or ``white``) for every laser, over what
    the capture says (``lasers[].colour``), else the rig, else red. It picks the signal colour frames are
    extracted on; grey frames are their own signal.
    """

    point_format: str = "ply"
    mesh: bool = True
    mesh_format: str = "stl"
    positive_octant: bool = False
    lower_limit_mm: float | None = None
    table_cut: str = "profile"
    roi_radius_mm: float | None = None
    roi_height_mm: float | None = None
    outlier_k: int = 16
    outlier_std_ratio: float | None = 2.0
    outlier_rule: str = "support"
    workers: int | None = None
    parallel: str = "thread"
    colour: bool = True
    sigma: bool = True
    surface_scatter: bool = True
    min_cos: float = DEFAULT_MIN_COS
    mesh_depth: int | None = None
    mesher: str = "range"
    extract: dict[str, Any] = field(
        default_factory=lambda: {
            "dim_ratio": RECONSTRUCT_DIM_RATIO, "dim_extend": RECONSTRUCT_DIM_EXTEND, "flag_dimmed": True
        }
    )
    stripe_ends: bool = True
    progress: bool | None = None
    laser_colour: str | None = None
    table_from: str = "auto"
    overwrite: bool = False
    refine_angles: bool = False

    def check(self) -> None:
        """Refuse options that make no sense, in one line."""
        if self.point_format not in POINT_FORMATS:
            raise FabScanError(f"point format '{self.point_format}' is not one of {', '.join(POINT_FORMATS)}")
        if self.mesh_format not in MESH_FORMATS:
            raise FabScanError(f"mesh format '{self.mesh_format}' is not one of {', '.join(MESH_FORMATS)}")
        if self.mesher not in MESHERS:
            raise FabScanError(f"mesher '{self.mesher}' is not one of {', '.join(MESHERS)}")
        if self.parallel not in ("thread", "process"):
            raise FabScanError(f"parallel must be 'thread' or 'process', not '{self.parallel}'")
        if self.workers is not None and not 1 <= self.workers <= 256:
            raise FabScanError(f"--workers must be 1 to 256, got {self.workers}")
        if self.mesh_depth is not None and not 4 <= self.mesh_depth <= 14:
            raise FabScanError(f"--mesh-depth must be 4 to 14 (an octree of 2^depth cells a side), got {self.mesh_depth}")
        if self.outlier_std_ratio is not None and not (math.isfinite(self.outlier_std_ratio)
                                                       and self.outlier_std_ratio > 0):
            raise FabScanError(f"--outlier-std must be a positive number, got {self.outlier_std_ratio}")
        if not (self.outlier_k >= 1):
            raise FabScanError(f"outlier_k must be at least 1, got {self.outlier_k}")
        if self.roi_radius_mm is not None and not math.isfinite(self.roi_radius_mm):
            raise FabScanError(f"the ROI radius must be finite, got {self.roi_radius_mm} mm")
        if self.roi_height_mm is not None and math.isnan(self.roi_height_mm):
            raise FabScanError("the ROI height must be a number of mm")
        if self.roi_radius_mm is not None and not self.roi_radius_mm > 0:
            raise FabScanError(f"the ROI radius must be positive, got {self.roi_radius_mm} mm")
        if self.roi_height_mm is not None and not self.roi_height_mm > 0:
            raise FabScanError(f"the ROI height must be positive, got {self.roi_height_mm} mm")
        if self.lower_limit_mm is not None and not math.isfinite(self.lower_limit_mm):
            raise FabScanError("the lower limit must be a finite height in mm")
        if self.table_cut not in ("profile", "height"):
            raise FabScanError(f"table cut must be 'profile' or 'height', not '{self.table_cut}'")
        if self.outlier_rule not in ("support", "statistical"):
            raise FabScanError(f"outlier rule must be 'support' or 'statistical', not '{self.outlier_rule}'")
        if self.laser_colour is not None:
            laser_colour_name(self.laser_colour, "--laser-colour")
        if self.table_from not in ("auto", "scan", "rig"):
            raise FabScanError(f"table-from must be 'auto', 'scan' or 'rig', not '{self.table_from}'")


@dataclass
class ReconstructResult:
    """What :func:`reconstruct_capture` produced: the files (final paths), the clouds and the report.

    ``cloud`` is what the points file holds; ``meshed_cloud`` what the mesher got (the same points, those of
    stripe rows dimmed by a laser shadow and the stripe's sub-row ends on the edges' rims, both flagged in its
    ``dimmed``)."""

    points_path: Path
    mesh_path: Path | None
    report_path: Path
    cloud: PointCloud
    mesh: Any | None  # reconstruct.mesh.ScanMesh
    report: dict[str, Any]
    meshed_cloud: PointCloud | None = None

    @property
    def mesh_ok(self) -> bool:
        return self.mesh is None or self.mesh.check.ok


# ---------------------------------------------------------------- inputs


@dataclass
class ScanInput:
    """A scan capture and the rig to reconstruct it with, checked against each other.

    ``pairs``: (laser frame, its background frame or None for a laser-on-only frame); ``colours``: each
    laser's colour (see :func:`laser_colours`); ``notes``: what the reader decided that a user should know
    (an estimated background, a colour that capture and rig disagree on)."""

    capture: Capture
    rig: Rig
    rig_path: Path
    pairs: list[tuple[Frame, Frame | None]]
    textures: list[Frame]
    frame_index: dict[str, int]
    colours: dict[int, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def laser_colours(capture: Capture, rig: Rig, override: str | None = None) -> tuple[dict[int, str], list[str]]:
    """Each of the capture's lasers' colour, and notes: ``override`` for all, else what the capture says
    (``lasers[].colour``), else the rig's, else red. A capture and rig that name different colours are
    noted (the capture's wins: it describes these frames)."""
    ids = sorted({int(m.get("id", 0)) for m in capture.lasers} | {las.id for las in rig.lasers})
    out, notes = {}, []
    for lid in ids:
        stated = next((m.get("colour") for m in capture.lasers if int(m.get("id", 0)) == lid), None)
        rig_colour = next((las.colour for las in rig.lasers if las.id == lid), None)
        if override is not None:
            out[lid] = laser_colour_name(override, "--laser-colour")
        elif stated is not None:
            out[lid] = capture.laser_colour(lid)
            if rig_colour is not None and rig_colour != out[lid]:
                notes.append(f"laser {lid}: the capture says {out[lid]}, the rig {rig_colour}; extracting on {out[lid]}")
        else:
            out[lid] = rig_colour or DEFAULT_LASER_COLOUR
    return out, notes


def open_scan(capture_dir: Path | str, rig_path: Path | str, laser_colour: str | None = None) -> ScanInput:
    """Read and cross-check a scan capture and a rig; every problem is a one-line FabScanError.

    Refused: a missing or unreadable capture or rig, a capture that is not a scan (a calibration
    capture), no laser frames at all, a rig without one of the capture's lasers, a camera model for
    another image size than the capture's. Laser frames without a background frame are laser-on only:
    their background is estimated (:func:`reconstruct.laser_line.prepare_pair`), and ``notes`` says so.
    """
    capture = read_capture(capture_dir)
    if capture.kind != "scan":
        raise FormatError(f"{capture.path}: is a {capture.kind} capture, not a scan (use `calibrate` for it)")
    rig_path = Path(rig_path)
    if not rig_path.is_file():
        raise FormatError(f"{rig_path}: no such rig file")
    rig = read_rig(rig_path)
    pairs = list(capture.laser_pairs(require_background=False))
    if not pairs:
        raise FormatError(f"{capture.path}: has no laser frames — nothing to reconstruct")
    for lid in sorted({f.laser for f, _ in pairs if f.laser is not None}):
        try:
            rig.laser(lid)
        except FormatError as e:
            raise FormatError(f"{rig_path}: {e} but {capture.path} was scanned with laser {lid}") from None
    if any(f.laser is None for f, _ in pairs):
        raise FormatError(f"{capture.path}: a laser frame does not say which laser was on")
    try:
        turntable = rig.require_turntable()
    except FormatError as e:
        raise FormatError(f"{rig_path}: {e}") from None
    cjson = capture.path / "capture.json"
    if turntable.steps_per_revolution != capture.turntable_steps_per_revolution:
        raise FormatError(f"{cjson} says turntable.steps_per_revolution = {capture.turntable_steps_per_revolution}, "
                          f"{rig_path} says {turntable.steps_per_revolution}: the capture's steps are the scanner's "
                          "microsteps, the rig's must count the same (calibrate with this scanner's setting)")
    for meta in capture.lasers:
        lid, spr = int(meta.get("id", 0)), meta.get("steps_per_revolution")
        las = next((x for x in rig.lasers if x.id == lid), None)
        moved = any(f.laser == lid and f.laser_step != 0 for f, _ in pairs)
        if las is not None and spr is not None and moved and las.axis is not None and int(spr) != las.steps_per_revolution:
            raise FormatError(f"{cjson} says lasers[id {lid}].steps_per_revolution = {spr}, {rig_path} says "
                              f"{las.steps_per_revolution}: they must agree")
    capture.check_files(("laser", "background", "texture"))
    model = rig.load_camera()
    check_image_size(model, capture.image_size, f"{capture.path}")
    index: dict[str, int] = {}
    for i, f in enumerate(capture.frames):  # a file listed under several roles: its laser record
        if f.file not in index or f.role == "laser":
            index[f.file] = i
    colours, notes = laser_colours(capture, rig, laser_colour)
    unpaired = sum(bf is None for _, bf in pairs)
    if unpaired:
        notes.append(f"{unpaired} of {len(pairs)} laser frames have no laser-off frame: their background is "
                     f"{BACKGROUND_ESTIMATED} (the laser's channel against the other two on colour frames)")
    return ScanInput(capture, rig, rig_path, pairs, capture.frames_with_role("texture"), index, colours, notes)


# ---------------------------------------------------------------- streaming triangulation


@dataclass(frozen=True)
class _Unit:
    turntable_step: int
    pairs: tuple[tuple[Frame, Frame | None], ...]
    texture: Frame | None
    images: dict[str, np.ndarray] | None = field(default=None, compare=False)  # by file: frames in memory (live)


@dataclass
class _UnitResult:
    turntable_step: int
    frames: int
    stripe_pixels: int
    dropped_degenerate: int
    positions: np.ndarray
    pixel: np.ndarray
    frame: np.ndarray
    laser: np.ndarray
    colors: np.ndarray | None
    seconds: dict[str, float]
    covariance: np.ndarray | None = None
    noise: np.ndarray | None = None
    dimmed: np.ndarray | None = None
    estimated_background: int = 0  # laser frames extracted against an estimated background
    segment: np.ndarray | None = None
    ends: dict[str, np.ndarray] | None = None  # the stripe's sub-row ends (:func:`_end_points`), mesh only


def _units(scan: ScanInput, colour: bool) -> list[_Unit]:
    """One unit per turntable step (in capture order), with the texture frame nearest that step."""
    spr = scan.rig.turntable.steps_per_revolution
    by_step: dict[int, list[tuple[Frame, Frame | None]]] = {}
    for lf, bf in scan.pairs:
        by_step.setdefault(lf.turntable_step, []).append((lf, bf))
    tex_steps = np.array([t.turntable_step for t in scan.textures], dtype=np.int64)
    units = []
    for step, pairs in by_step.items():
        tex = None
        if colour and len(tex_steps):
            gap = np.abs(tex_steps - step) % spr
            gap = np.minimum(gap, spr - gap)  # steps a full turn apart see the same side
            tex = scan.textures[int(np.argmin(gap))]
        units.append(_Unit(step, tuple(pairs), tex))
    return units


def _sample_rgb(image: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear RGB (N,3) uint8 of a BGR or grey image at pixels (N,2) ``(u, v)``; and the in-image mask."""
    h, w = image.shape[:2]
    u, v = uv[:, 0], uv[:, 1]
    inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    u = np.clip(np.nan_to_num(u), 0, w - 1)
    v = np.clip(np.nan_to_num(v), 0, h - 1)
    u0 = np.minimum(np.floor(u).astype(np.intp), w - 2)
    v0 = np.minimum(np.floor(v).astype(np.intp), h - 2)
    fu, fv = (u - u0)[:, None], (v - v0)[:, None]
    img = image if image.ndim == 3 else image[:, :, None]
    img = img[:, :, :3]
    c = ((1 - fu) * (1 - fv) * img[v0, u0] + fu * (1 - fv) * img[v0, u0 + 1]
         + (1 - fu) * fv * img[v0 + 1, u0] + fu * fv * img[v0 + 1, u0 + 1])
    c = np.clip(np.round(c), 0, 255).astype(np.uint8)
    if c.shape[1] == 1:
        c = np.repeat(c, 3, axis=1)
    else:
        c = c[:, ::-1]  # BGR → RGB
    return c, inside


class _Worker:
    """Processes work units; one per process (process pool) or shared by threads."""

    def __init__(self, capture: Capture, rig: Rig, frame_index: dict[str, int], options: ReconstructOptions,
                 colours: dict[int, str] | None = None):
        self.capture = capture
        self.triangulator = Triangulator(rig, min_cos=options.min_cos, with_sigma=options.sigma)
        self.frame_index = frame_index
        self.extract = dict(options.extract)
        self.colours = colours or {}
        self.ends = options.stripe_ends and options.mesh and options.mesher == "range"

    def __call__(self, unit: _Unit) -> _UnitResult:
        sec = {"decode": 0.0, "extract": 0.0, "triangulate": 0.0, "colour": 0.0}
        tri = self.triangulator
        backgrounds: dict[str, np.ndarray] = {}
        pos, pix, frm, las, covs, noi, dim, seg = [], [], [], [], [], [], [], []
        ends: list[dict[str, np.ndarray]] = []
        pixels_in = dropped = estimated = 0
        def image(f: Frame) -> np.ndarray:
            held = None if unit.images is None else unit.images.get(f.file)
            return held if held is not None else self.capture.image(f)

        for lf, bf in unit.pairs:
            t0 = time.perf_counter()
            if bf is not None and bf.file not in backgrounds:
                backgrounds[bf.file] = image(bf)
            laser_img = image(lf)
            t1 = time.perf_counter()
            colour = self.colours.get(int(lf.laser), DEFAULT_LASER_COLOUR)
            line = extract_stripe(laser_img, None if bf is None else backgrounds[bf.file], colour=colour,
                                  **self.extract)
            estimated += bf is None
            se = stripe_ends(laser_img, None if bf is None else backgrounds[bf.file], line, colour=colour) \
                if self.ends and len(line) else None
            del laser_img
            t2 = time.perf_counter()
            px = line.pixels
            # each centre's own uncertainty is the point's stripe noise (wide, slanted or dim stripes are
            # noisier than the calibration's average, stripe_sigma_px), in the direction it was fitted
            tp = tri.triangulate(px, lf.laser, lf.laser_step, lf.turntable_step, column_sigma_px=line.centre_sigma,
                                 error_directions=line.error_directions if line.along_column.any() else None)
            if se is not None and len(se):
                end = _end_points(tri, se, line, tp, lf, self.frame_index[lf.file])
                if end is not None:
                    ends.append(end)
            t3 = time.perf_counter()
            sec["decode"] += t1 - t0
            sec["extract"] += t2 - t1
            sec["triangulate"] += t3 - t2
            pixels_in += len(px)
            dropped += len(px) - len(tp)
            pos.append(tp.positions)
            pix.append(tp.pixel)
            covs.append(tp.covariance)
            noi.append(tp.noise)
            dim.append(line.dimmed[tp.kept])
            seg.append(line.segment[tp.kept])
            frm.append(np.full(len(tp), self.frame_index[lf.file], dtype=np.int64))
            las.append(np.full(len(tp), lf.laser, dtype=np.int64))
        backgrounds.clear()
        positions = np.concatenate(pos) if pos else np.empty((0, 3))
        pixel = np.concatenate(pix) if pix else np.empty((0, 2))
        covariance = np.concatenate(covs) if covs and all(c is not None for c in covs) else None
        noise = np.concatenate(noi) if noi and all(c is not None for c in noi) else None
        colors = None
        if unit.texture is not None and len(positions):
            t0 = time.perf_counter()
            tex = image(unit.texture)
            if unit.texture.turntable_step == unit.turntable_step:
                uv = pixel  # the same table position: the same pixel sees the same point
            else:
                cam = tri.rig.turntable.object_to_camera(positions, unit.texture.turntable_step)
                uv = project(tri.model, cam)
            colors, _ = _sample_rgb(tex, uv)
            sec["decode"] += time.perf_counter() - t0
        return _UnitResult(unit.turntable_step, len(unit.pairs), pixels_in, dropped, positions, pixel,
                           np.concatenate(frm) if frm else np.empty(0, np.int64),
                           np.concatenate(las) if las else np.empty(0, np.int64), colors, sec, covariance, noise,
                           np.concatenate(dim) if dim else np.empty(0, bool), estimated,
                           np.concatenate(seg) if seg else np.empty(0, np.int64),
                           {k: np.concatenate([e[k] for e in ends]) for k in ends[0]} if ends else None)


_PROCESS_WORKER: _Worker | None = None


def _process_init(capture_dir: str, rig_path: str, frame_index: dict[str, int], options: ReconstructOptions,
                  colours: dict[int, str]) -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it stops the pool
    global _PROCESS_WORKER
    _PROCESS_WORKER = _Worker(read_capture(capture_dir), read_rig(rig_path), frame_index, options, colours)


def _process_unit(unit: _Unit) -> _UnitResult:
    assert _PROCESS_WORKER is not None
    return _PROCESS_WORKER(unit)


def ordered_map(fn: Any, items: list[Any], executor: Any, ahead: int) -> Iterator[Any]:
    """``fn`` over ``items`` on ``executor`` (a ``concurrent.futures`` executor), results in order, at most
    ``ahead`` submitted and not yet consumed (memory stays bounded).

    On any error — a work item's, the consumer's, Ctrl-C — the items not yet started are cancelled and
    those running are waited for before the error goes on: no worker outlives the call (a thread still
    inside OpenCV or numba when the interpreter exits aborts the process with "terminate called without an
    active exception")."""
    from collections import deque

    pending: deque = deque()
    it = iter(items)
    try:
        for item in it:
            pending.append(executor.submit(fn, item))
            if len(pending) >= ahead:
                break
        while pending:
            result = pending.popleft().result()
            nxt = next(it, _END)
            if nxt is not _END:
                pending.append(executor.submit(fn, nxt))
            yield result
    finally:
        for f in pending:
            f.cancel()
        executor.shutdown(wait=True, cancel_futures=True)


_END = object()


def _map_units(scan: ScanInput, units: list[_Unit], options: ReconstructOptions) -> Iterator[_UnitResult]:
    workers = options.workers or os.cpu_count() or 1
    import reconstruct.stripe_fit  # noqa: F401  the compiled fit, built or loaded once, before any fork
    if workers == 1:
        worker = _Worker(scan.capture, scan.rig, scan.frame_index, options, scan.colours)
        yield from map(worker, units)
        return
    if options.parallel == "process":
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        ctx = mp.get_context("fork" if sys.platform.startswith("linux") else "spawn")
        pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_process_init,
                                   initargs=(str(scan.capture.path), str(scan.rig_path), scan.frame_index, options,
                                             scan.colours))
        yield from ordered_map(_process_unit, units, pool, 2 * workers)
        return
    from concurrent.futures import ThreadPoolExecutor

    worker = _Worker(scan.capture, scan.rig, scan.frame_index, options, scan.colours)
    pool = ThreadPoolExecutor(workers, thread_name_prefix="reconstruct")
    yield from ordered_map(worker, units, pool, 2 * workers)


class _Progress:
    """A rich progress bar on stderr (frames, points so far, time left), or nothing."""

    def __init__(self, enabled: bool | None):
        self.enabled = sys.stderr.isatty() if enabled is None else bool(enabled)
        self._p = None

    def __enter__(self) -> "_Progress":
        if self.enabled:
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                                       TimeRemainingColumn)

            self._p = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                               TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TextColumn("left"),
                               TimeRemainingColumn(), console=Console(stderr=True), transient=False)
            self._p.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._p is not None:
            self._p.__exit__(*exc)

    def task(self, description: str, total: float | None, info: str = "") -> Any:
        return None if self._p is None else self._p.add_task(description, total=total, info=info)

    def update(self, task: Any, advance: float = 0, info: str | None = None, **kw: Any) -> None:
        if self._p is not None and task is not None:
            fields = {} if info is None else {"info": info}
            self._p.update(task, advance=advance, **fields, **kw)


def triangulate_capture(scan: ScanInput, options: ReconstructOptions | None = None,
                        progress: _Progress | None = None) -> tuple[PointCloud, dict[str, Any]]:
    """All points of a scan, unfiltered: turntable frame at step 0, mm, with frame, laser, pixel, sigma
    (worst direction, where the rig has uncertainty) and colours (where there are texture frames).

    Frames are decoded, extracted and dropped one work unit (turntable step) at a time, in parallel.
    Returns the cloud and the stage's counts and times. Raises FabScanError when no laser line was found.
    """
    cloud, stats = _triangulate_all(scan, options or ReconstructOptions(), progress)
    if cloud.covariance is not None:
        cloud = replace(cloud, sigma=worst_sigma(cloud.covariance))
    return cloud, stats


def _triangulate_all(scan: ScanInput, options: ReconstructOptions, progress: _Progress | None
                     ) -> tuple[PointCloud, dict[str, Any]]:
    """:func:`triangulate_capture` without the worst-direction sigma (the points keep their covariance;
    `reconstruct` takes the sigma along the normal from it once the normals are known)."""
    units = _units(scan, options.colour)
    chunks: list[_UnitResult] = []
    points = 0
    t0 = time.perf_counter()
    own = progress is None
    progress = progress or _Progress(options.progress)
    with progress if own else _nullcontext():
        task = progress.task("triangulate", len(scan.pairs), "0 points")
        results = _map_units(scan, units, options)
        try:  # an error in the loop stops the workers now, not when its traceback is freed
            for res in results:
                chunks.append(res)
                points += len(res.positions)
                progress.update(task, advance=res.frames, info=f"{points:,} points")
        finally:
            results.close()
    return collect_units(scan, chunks, len(units), time.perf_counter() - t0)


def collect_units(scan: ScanInput, chunks: list[_UnitResult], n_units: int, wall: float
                  ) -> tuple[PointCloud, dict[str, Any]]:
    """The raw cloud and the stage's counts from the work units' results (in turntable-step order), as
    :func:`triangulate_capture` makes them; ``wall`` the stage's seconds. Raises FabScanError when no
    laser line was found."""
    n_frames = sum(c.frames for c in chunks)
    counts = {"laser_frames": n_frames, "turntable_steps": n_units, "stripe_pixels": 0,
              "dropped_degenerate": 0, "triangulated": 0, "estimated_background": 0}
    seconds = {"decode": 0.0, "extract": 0.0, "triangulate": 0.0}
    for res in chunks:
        counts["stripe_pixels"] += res.stripe_pixels
        counts["dropped_degenerate"] += res.dropped_degenerate
        counts["estimated_background"] += res.estimated_background
        counts["triangulated"] += len(res.positions)
        for k in seconds:
            seconds[k] += res.seconds.get(k, 0.0)
    if counts["triangulated"] == 0 and counts["stripe_pixels"] > 0:
        raise FabScanError(f"{scan.rig_path}: the stripe was found ({counts['stripe_pixels']:,} pixels in {n_frames} "
                           "laser frames) but no camera ray meets a laser plane in front of the camera: the rig's "
                           "laser plane is wrong (calibrate the laser again)")
    if counts["triangulated"] == 0:
        raise FabScanError(f"{scan.capture.path}: no laser line found in any of its {n_frames} laser frames "
                           f"({_colour_hint(scan)}laser off, or nothing on the table?)")
    chunks = [c for c in chunks if len(c.positions)]
    colours = all(c.colors is not None for c in chunks)
    cloud = merge_clouds([PointCloud(c.positions, colors=c.colors if colours else None,
                                     frame=c.frame, laser=c.laser, pixel=c.pixel, covariance=c.covariance,
                                     noise=c.noise, dimmed=c.dimmed, segment=c.segment)
                          for c in chunks])
    per_laser = {str(int(i)): int(n) for i, n in zip(*np.unique(cloud.laser, return_counts=True))}
    ends = [c.ends for c in chunks if c.ends is not None]
    counts["stripe_ends"] = sum(len(e["positions"]) for e in ends)
    stats = {"counts": {**counts, "per_laser": per_laser, "with_colour": len(cloud) if colours else 0,
                        "texture_frames": len(scan.textures)},
             "seconds": {"triangulate_wall": wall, **{f"{k}_cpu": v for k, v in seconds.items()}},
             # in memory only (popped by `reconstruct` before its report): the stripe's ends, for the mesh
             "stripe_ends": {k: np.concatenate([e[k] for e in ends]) for k in ends[0]} if ends else None}
    return cloud, stats


def _colour_hint(scan: ScanInput) -> str:
    """'the stripe is red, not green: use --laser-colour red; ' when a colour laser frame says so, else ''."""
    from reconstruct.laser_line import detect_laser_colour

    lf, bf = scan.pairs[len(scan.pairs) // 2]
    try:
        img = scan.capture.image(lf)
        seen, _ = detect_laser_colour(img, None if bf is None else scan.capture.image(bf))
    except FabScanError:
        return ""
    wanted = scan.colours.get(int(lf.laser), DEFAULT_LASER_COLOUR)
    if seen is not None and seen != wanted:
        return f"the stripe looks {seen}, not {wanted}: try --laser-colour {seen}; "
    return ""


class _nullcontext:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: Any) -> None:
        return None


# ---------------------------------------------------------------- filtering


PROFILE_LOWER_LIMIT_MM = 1.0
"""The default ``lower_limit_mm`` of the profile table cut: a flat stretch of stripe below it is the table's
(its points scatter by 0.1 mm, and by 0.5 mm where the stripe crosses the edge of a print on the plate, a
marker's); an object's side, which rises, is kept below it."""

HEIGHT_LOWER_LIMIT_MM = 0.5
"""The default ``lower_limit_mm`` of the plain height cut (FabScan's)."""


def filter_cloud(cloud: PointCloud, options: ReconstructOptions, rig: Rig | None = None,
                 frame_steps: np.ndarray | None = None) -> tuple[PointCloud, dict[str, Any]]:
    """The table, the ROI cylinder, outliers (in that order), with how many each dropped.

    The table (``options.table_cut``): ``profile`` (default) drops the table's own stripe — points below
    ``lower_limit_mm`` where their stripe runs flat, and everything 0.3 mm under the table
    (:func:`reconstruct.pointcloud.table_points_mask`) — and keeps an object's side down to the plate;
    ``height`` drops everything below ``lower_limit_mm`` (FabScan's "lower limit"). Outliers
    (``options.outlier_rule``): ``support`` (default, needs ``frame_steps``, each capture frame's turntable
    step) drops points that no neighbouring turntable position confirms
    (:func:`reconstruct.pointcloud.unsupported_mask`); ``statistical`` is PCL's rule on the mean distance to
    ``outlier_k`` neighbours (``outlier_std_ratio`` std above the mean); ``outlier_std_ratio`` None: none.
    Positions in the turntable frame, mm. Raises FabScanError when nothing is left.
    """
    radius = options.roi_radius_mm
    if radius is None:
        radius = float((getattr(rig, "provenance", None) or {}).get("turntable_radius_mm", DEFAULT_ROI_RADIUS_MM))
    height = options.roi_height_mm
    profile = options.table_cut == "profile" and cloud.frame is not None
    limit = options.lower_limit_mm
    if limit is None:
        limit = PROFILE_LOWER_LIMIT_MM if profile else HEIGHT_LOWER_LIMIT_MM
    if profile:
        keep = ~table_points_mask(cloud.positions, cloud.frame, cloud.segment, limit)
    else:
        keep = lower_limit_mask(cloud.positions, limit)
    n_low = int((~keep).sum())
    roi = cylinder_roi_mask(cloud.positions, radius, height or np.inf)
    n_roi = int((keep & ~roi).sum())
    out = cloud.select(keep & roi)
    n_out = 0
    rule = options.outlier_rule
    if rule == "support" and (frame_steps is None or out.frame is None or rig is None or rig.turntable is None):
        rule = "statistical"  # nothing to tell neighbouring turntable positions by
    if options.outlier_std_ratio is not None and len(out):
        if rule == "support":
            inl = ~unsupported_mask(out.positions, out.frame, frame_steps, rig.turntable.steps_per_revolution)
        else:
            k, ratio = options.outlier_k, options.outlier_std_ratio
            dim = out.dimmed
            if dim is None or not dim.any() or dim.all():
                inl = statistical_outlier_mask(out.positions, k, ratio)
            else:
                # the points file's points judged among themselves, as if the dimmed rows were not there;
                # the dimmed ones (mesh only) among all
                inl = np.empty(len(out), bool)
                inl[~dim] = statistical_outlier_mask(out.positions[~dim], k, ratio)
                inl[dim] = statistical_outlier_mask(out.positions, k, ratio)[dim]
        n_out = int((~inl).sum())
        out = out.select(inl)
    filters = {"lower_limit_mm": limit, "table_cut": "profile" if profile else "height",
               "roi_radius_mm": radius, "roi_height_mm": height,
               "outlier_rule": None if options.outlier_std_ratio is None else rule,
               "outlier_k": options.outlier_k if options.outlier_std_ratio is not None and rule == "statistical"
               else None,
               "outlier_std_ratio": options.outlier_std_ratio if rule == "statistical" else None}
    counts = {"below_lower_limit": n_low, "outside_roi": n_roi, "outliers": n_out, "kept": len(out)}
    if len(out) == 0:
        raise FabScanError(f"no points left after filtering ({n_low} on or under the table below "
                           f"{limit} mm, {n_roi} outside the ROI of radius {radius} mm)")
    return out, {"filters": filters, "counts": counts}


# ---------------------------------------------------------------- the table


TABLE_SOURCES_GUESSED = ("lowest board row",)
"""The rig's ``uncertainty.turntable.table_source`` values that mean its table height is a guess (a turntable
calibration without the board's base height), which the scan's own table stripe then replaces."""


def _place_table(cloud: PointCloud, scan: ScanInput, options: ReconstructOptions) -> tuple[PointCloud, dict[str, Any]]:
    """The scan's table plane (:func:`reconstruct.table.estimate_table_plane`) against the rig's, and the cloud
    moved along the axis onto the scan's plane where ``options.table_from`` says so (``auto``: when the rig's
    table height is a guess, :data:`TABLE_SOURCES_GUESSED`; ``scan``: always; ``rig``: never)."""
    from reconstruct.table import estimate_table_plane

    tu = (scan.rig.uncertainty or {}).get("turntable") or {}
    source = tu.get("table_source")
    rig_sigma = tu.get("table_height_sigma_mm")
    radius = float((scan.rig.provenance or {}).get("turntable_radius_mm", DEFAULT_ROI_RADIUS_MM)) \
        if options.roi_radius_mm is None else float(options.roi_radius_mm)
    plane = estimate_table_plane(cloud, radius)
    info: dict[str, Any] = {"rig_source": source, "rig_height_sigma_mm": rig_sigma,
                            "scan": None if plane is None else plane.to_dict(), "used": "rig", "shift_mm": 0.0,
                            "warnings": []}
    if plane is None:
        if options.table_from == "scan":
            raise FabScanError(f"{scan.capture.path}: no stripe on the table found to place it by (--table-from scan)")
        if source in TABLE_SOURCES_GUESSED:
            info["warnings"].append("the rig's table height is a guess (calibrated without the board's base height) "
                                    "and the scan shows no table stripe to correct it")
        return cloud, info
    use = options.table_from == "scan" or (options.table_from == "auto" and source in TABLE_SOURCES_GUESSED)
    sigma = math.hypot(plane.sigma_mm, float(rig_sigma or 0.0))
    if not use and abs(plane.height_mm) > max(3.0 * sigma, 0.05):
        info["warnings"].append(
            f"the scan's table stripe lies {plane.height_mm:+.2f} mm from the rig's table surface (3 sigma "
            f"{3.0 * sigma:.2f} mm{'' if rig_sigma is not None else ', the rig states none'}): check the board's "
            "base height, or use --table-from scan")
    if use:
        info.update(used="scan", shift_mm=-plane.height_mm)
        p = cloud.positions.copy()
        p[:, 2] -= plane.height_mm
        cloud = replace(cloud, positions=p)
    return cloud, info


# ---------------------------------------------------------------- the whole run


def _summary_stats(x: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(x)), "mean": float(np.mean(x)), "p95": float(np.percentile(x, 95)),
            "max": float(np.max(x))}


def step_angle_rad(scan: ScanInput) -> float | None:
    """The scan's typical turntable step (rad, the median between the steps scanned); None for a scan at a
    single turntable step."""
    steps = np.unique([f.turntable_step for f, _ in scan.pairs])
    if len(steps) < 2:
        return None
    return 2.0 * math.pi * float(np.median(np.diff(steps))) / scan.rig.turntable.steps_per_revolution


def stripe_gap_mm(cloud: PointCloud, scan: ScanInput) -> float | None:
    """Typical distance (mm) between the stripes of neighbouring turntable steps: the step angle times the
    median distance of the points from the axis. None for a scan at a single turntable step."""
    angle = step_angle_rad(scan)
    if angle is None or len(cloud) == 0:
        return None
    return angle * float(np.median(np.hypot(cloud.positions[:, 0], cloud.positions[:, 1])))


SCATTER_GAPS = 3.0
"""The surface-scatter neighbourhood reaches this many stripe gaps (step angle x distance from the axis),
the nearest stripes on each side up to the third: wide enough that a quadric is fixed by other frames'
points, narrow enough to follow the surface (docs/reconstruct.md, "Surface scatter")."""

SCATTER_MAX_RADIUS_MM = 3.0
"""Points whose neighbourhood would be wider than this are not used: over more than a few mm a quadric
no longer follows a surface as curved as the bunny's, and the misfit would pass for scatter."""

SCATTER_MIN_SHARE = 0.5
"""No estimate when fewer than this share of the points qualify (a coarse scan: stripes more than
~1 mm apart; what is left near the axis would not stand for the rest)."""


def scatter_about_surface(cloud: PointCloud, scan: ScanInput) -> SurfaceScatter | None:
    """:func:`reconstruct.pointcloud.surface_scatter` of a scan's points (their own sigma: the stripe
    noise, ``sigma_noise``), each point's neighbourhood SCATTER_GAPS stripe gaps at its distance from the
    axis (at least 10 point spacings), estimated at the points where that is at most
    SCATTER_MAX_RADIUS_MM; None without per-point sigmas, frames or turntable steps; sigma_mm 0 and
    median_ratio NaN (not estimated) when fewer than SCATTER_MIN_SHARE of the points or 100 qualify."""
    angle = step_angle_rad(scan)
    if angle is None or cloud.sigma_noise is None or cloud.frame is None or len(cloud) < 100:
        return None
    rho = np.hypot(cloud.positions[:, 0], cloud.positions[:, 1])
    radius = np.maximum(SCATTER_GAPS * angle * rho, 10.0 * median_spacing(cloud.positions))
    where = radius <= SCATTER_MAX_RADIUS_MM
    if where.mean() < SCATTER_MIN_SHARE:
        return SurfaceScatter(0.0, 0, float(np.median(radius)), 0, float("nan"))
    return surface_scatter(cloud.positions, cloud.sigma_noise, cloud.frame, radius_mm=radius, where=where)


def normal_neighbours(cloud: PointCloud, scan: ScanInput, tree=None) -> int:
    """Neighbours for PCA normals on a stripe scan: enough to reach the stripes on both sides.

    A turntable scan is dense along each stripe and sparse across (one stripe per step); 16 nearest
    neighbours on a coarse scan all lie on one stripe, a line, whose PCA normal is arbitrary. A ball
    reaching the neighbouring stripes holds ~3 stripes x 2·gap/spacing points.
    """
    gap = stripe_gap_mm(cloud, scan)
    if gap is None or len(cloud) < 3:
        return 16
    along = median_spacing(cloud.positions, tree=tree)
    return int(np.clip(np.ceil(6.0 * gap / max(along, 1e-6)) + 4, 16, 64))


def _mesh_depths(cloud: PointCloud, options: ReconstructOptions) -> list[int]:
    """Poisson depths to try in turn: the user's, or the mesh module's choice from the point spacing and
    then one and two coarser (a coarser octree closes handles that noise or gaps open)."""
    from reconstruct.mesh import poisson_depth_for

    if options.mesh_depth is not None:
        return [int(options.mesh_depth)]
    sigma = float(np.median(cloud.sigma)) if cloud.sigma is not None else None
    depth = poisson_depth_for(cloud.positions, sigma)
    return [d for d in (depth, depth - 1, depth - 2) if d >= 5] or [5]


def _poisson(cloud: PointCloud, options: ReconstructOptions) -> tuple[Any, list[dict[str, Any]]]:
    """Screened Poisson at the chosen depths in turn until a mesh passes its check; the last mesh and
    the attempts."""
    from reconstruct.mesh import mesh_turntable_scan

    attempts = []
    mesh = None
    for depth in _mesh_depths(cloud, options):
        mesh = mesh_turntable_scan(cloud, depth=depth)  # normals already face their cameras
        attempts.append({"mesher": "poisson", "depth": mesh.depth, "ok": mesh.check.ok,
                         "problems": mesh.check.problems()})
        if mesh.check.ok:
            break
    return mesh, attempts


def _with_edge_ends(scan: ScanInput, meshed: PointCloud, ends: dict[str, np.ndarray]
                    ) -> tuple[PointCloud | None, dict[str, int]]:
    """The meshed cloud with the stripe's ends at the rims its measured surface takes for the object's edges
    (:func:`reconstruct.range_mesh.edge_rim_points` of the range grid's measured surface, holes not closed:
    :func:`_with_stripe_ends`), and the counts; None when no end joins it or the grid cannot be meshed."""
    from reconstruct.range_mesh import edge_rim_points, mesh_range_grid

    steps, laser_steps, cams = _grid_frames(scan)
    try:
        measured = mesh_range_grid(meshed, steps, scan.rig.turntable.steps_per_revolution, frame_laser_step=laser_steps,
                                   camera_centres=cams, table_z_mm=0.0, measured_only=True)
    except FabScanError:
        return None, {"stripe_ends_meshed": 0, "stripe_end_rows_replaced": 0}
    rim = np.zeros(len(meshed), bool)
    rim[edge_rim_points(measured)] = True
    with_ends, counts = _with_stripe_ends(meshed, ends, rim)
    return (with_ends if counts["stripe_ends_meshed"] else None), counts


def _grid_frames(scan: ScanInput) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the range-grid mesher needs of the capture's frames: each frame's turntable step and laser step
    (int) and the camera's centre in the turntable frame at it (F,3) mm."""
    from reconstruct.mesh import camera_viewpoints

    frames = scan.capture.frames
    steps = np.array([f.turntable_step for f in frames], dtype=np.int64)
    laser_steps = np.array([f.laser_step or 0 for f in frames], dtype=np.int64)
    return steps, laser_steps, camera_viewpoints(scan.rig.turntable, steps)


def _mesh(scan: ScanInput, cloud: PointCloud, options: ReconstructOptions) -> tuple[Any, dict[str, Any]]:
    """The mesh of the meshed cloud by ``options.mesher`` (the range grid falls back to Poisson when its
    mesh fails the check), and its part of the report."""
    from reconstruct.range_mesh import mesh_range_grid

    attempts: list[dict[str, Any]] = []
    info: dict[str, Any] = {"mesher": options.mesher}
    mesh = None
    if options.mesher == "range":
        steps, laser_steps, cams = _grid_frames(scan)
        try:
            mesh = mesh_range_grid(cloud, steps, scan.rig.turntable.steps_per_revolution,
                                   frame_laser_step=laser_steps, camera_centres=cams, table_z_mm=0.0)
            attempts.append({"mesher": "range", "ok": mesh.check.ok, "problems": mesh.check.problems()})
        except FabScanError as e:
            attempts.append({"mesher": "range", "ok": False, "problems": [str(e)]})
        if mesh is not None and mesh.check.ok:
            info.update(_range_mesh_info(mesh))
        else:
            mesh = None
    used = "range" if mesh is not None else "poisson"
    if mesh is not None and mesh.dropped_area_mm2 > DROPPED_SHARE * mesh.measured_area_mm2:
        # the grid left measured surface out (a piece it could not join: an ear across an unseen gap); the
        # mesh that keeps closer to the measured points is used
        alt, more = _poisson(cloud, options)
        attempts += more
        if alt.check.ok:
            from reconstruct.mesh import points_to_mesh_distance

            d_range = float(np.percentile(points_to_mesh_distance(cloud.positions, mesh.vertices, mesh.faces), 99))
            d_alt = float(np.percentile(points_to_mesh_distance(cloud.positions, alt.vertices, alt.faces), 99))
            share = mesh.dropped_area_mm2 / max(mesh.measured_area_mm2 + mesh.dropped_area_mm2, 1e-9)
            info["compared"] = {"dropped_share": share, "points_p99_to_range_mm": d_range,
                                "points_p99_to_poisson_mm": d_alt}
            if d_alt < d_range:
                info["fallback"] = (f"the range grid left {100 * share:.1f} % of the measured surface out in pieces "
                                    f"it could not join ({mesh.dropped_area_mm2:.0f} mm²): 1 % of the points lie "
                                    f"more than {d_range:.2f} mm from it, {d_alt:.2f} mm from screened Poisson's "
                                    f"mesh: Poisson instead")
                mesh, used = alt, "poisson"
    if mesh is None:
        mesh, more = _poisson(cloud, options)
        attempts += more
        if options.mesher == "range":
            info["fallback"] = "the range-grid mesh failed its check: screened Poisson instead"
    if used == "poisson":
        rejected = {k: info.pop(k) for k in ("filled_share", "dropped_area_mm2", "counts", "measured_area_mm2",
                                             "filled_area_mm2", "bottom", "holes") if k in info}
        if rejected:
            info["range_mesh"] = rejected  # what the range grid gave, for the record
        info.update({"depth": mesh.depth, "z_bottom_mm": mesh.z_bottom_mm, "z_top_mm": mesh.z_top_mm,
                     "bottom_closed_on_table": mesh.z_bottom_mm == 0.0, "seconds_by_step": mesh.seconds,
                     "measured_area_mm2": None, "filled_area_mm2": None, "bottom": None, "holes": None})
    check = mesh.check
    info.update({"used": used, "attempts": attempts, "check": asdict(check), "ok": check.ok,
                 "problems": check.problems(), "summary": check.summary()})
    return mesh, info


def _range_mesh_info(mesh: Any) -> dict[str, Any]:
    """The report's account of a range-grid mesh: measured and filled area, the bottom, the holes."""
    bottom = mesh.bottom
    holes = mesh.holes
    total = mesh.measured_area_mm2 + mesh.filled_area_mm2
    return {
        "depth": None,
        "measured_area_mm2": mesh.measured_area_mm2, "filled_area_mm2": mesh.filled_area_mm2,
        "filled_share": mesh.filled_area_mm2 / total if total else 0.0,
        "dropped_area_mm2": mesh.dropped_area_mm2,
        "z_bottom_mm": None if bottom is None else bottom["z_range_mm"][0],
        "z_top_mm": float(mesh.vertices[:, 2].max()),
        "bottom": None if bottom is None else {
            "kind": bottom["kind"], "rim_z_range_mm": bottom["z_range_mm"], "area_mm2": bottom["area_mm2"],
            "on_table_share": bottom.get("on_table_share"), "planar": bottom["planar"]},
        "bottom_closed_on_table": bool(bottom is not None and bottom.get("on_table_share", 0.0) >= 1.0),
        "holes": {"count": len(holes), "largest_mm2": [h["area_mm2"] for h in holes[:5]],
                  "kinds": {k: sum(h["kind"] == k for h in holes) for k in {h["kind"] for h in holes}}},
        "counts": mesh.counts, "seconds_by_step": mesh.seconds,
    }


def reconstruct_capture(capture_dir: Path | str, rig_path: Path | str, out_dir: Path | str,
                        options: ReconstructOptions | None = None,
                        triangulated: tuple[PointCloud, dict[str, Any]] | None = None) -> ReconstructResult:
    """Reconstruct a scan capture with a rig into ``out_dir``: points, mesh and ``reconstruct-report.json``.

    Files (mm, turntable frame; see :data:`POINT_FORMATS`, :data:`MESH_FORMATS`): ``points.ply`` (or
    ``.pcd``/``.pts``), ``mesh.stl`` (or ``.obj``; moved into the positive octant if asked, the offset is
    in the report) and the report. The mesh is written only when its check passes; otherwise the points
    and the report are written, the report says why, and ``result.mesh_ok`` is False.
    Raises FabScanError (one line) on bad input or an empty result, leaving no partial files.

    ``out_dir`` is locked for the run (a second run into it is refused, naming this one's PID); result files
    in it that are not an earlier result are not replaced (without ``options.overwrite``). The files are made in a hidden
    ``.reconstruct-*.part`` folder in it and published as one (:class:`calib.fileformat.Publication`):
    a run killed at any moment leaves the earlier result or the new one, never a mix; the report lists the
    result's files with their sizes and SHA-256 (:func:`check_result`).
    ``triangulated``: the raw cloud and its stage's stats when they were made already (a live scan,
    :mod:`reconstruct.live`); the capture is then not decoded again.
    """
    options = options or ReconstructOptions()
    options.check()
    t_start = time.perf_counter()
    seconds: dict[str, float] = {}
    t = time.perf_counter()
    scan = open_scan(capture_dir, rig_path, options.laser_colour)
    seconds["open"] = time.perf_counter() - t
    out_dir = Path(out_dir)
    check_output_folder(out_dir, options.overwrite)
    created = not out_dir.exists()
    try:
        with FolderLock(out_dir, "reconstruct"):
            check_output_folder(out_dir, options.overwrite)  # again: under the lock, stale parts removed
            tmp = Path(tempfile.mkdtemp(prefix=".reconstruct-", suffix=".part", dir=out_dir))
            try:
                return _run(scan, out_dir, tmp, options, seconds, t_start, triangulated)
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
    except OSError as e:
        raise cannot_write(out_dir, e) from None
    except BaseException:
        if created and not (out_dir / REPORT_NAME).exists():
            shutil.rmtree(out_dir, ignore_errors=True)  # the folder this run made, with nothing in it
        raise


REPORT_NAME = "reconstruct-report.json"
UNFINISHED_NAME = ".reconstruct-unfinished"
"""Published with the points and removed with the report: the points beside it are a run's of
``reconstruct`` that has not finished (or was killed before its report), so the next run replaces them."""
RESULT_NAMES = sorted({n for n, _ in POINT_FORMATS.values()} | {n for n, _ in MESH_FORMATS.values()} | {REPORT_NAME})
"""The files a result consists of; a new result replaces or removes all of them."""


def check_output_folder(out_dir: Path, overwrite: bool = False) -> None:
    """Refuse an output folder that is a file, or whose result files (points.ply, mesh.stl, ...) are not an
    earlier result of `reconstruct` (no report: they are not reconstruct's to replace) unless ``overwrite``;
    one line each. Other files in the folder are left alone."""
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputError(f"cannot write {out_dir}: is a file, not a folder")
    for parent in out_dir.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputError(f"cannot write {out_dir}: {parent} is a file, not a folder")
            break
    holder = folder_in_use(out_dir) if out_dir.is_dir() else None
    if holder is not None:  # its half-published files are not a foreign result
        raise FabScanError(f"{out_dir}: in use by another run ({holder}); wait for it to end, or give another "
                           "output folder")
    if not out_dir.is_dir() or overwrite or (out_dir / REPORT_NAME).is_file() or (out_dir / UNFINISHED_NAME).is_file():
        return
    theirs = [n for n in RESULT_NAMES if (out_dir / n).exists()]
    if theirs:
        raise FabScanError(f"{out_dir}: holds {', '.join(theirs)} but no {REPORT_NAME}: not a result of reconstruct, "
                           "so not replaced; give another folder, or --overwrite to replace them")


def _publish(tmp: Path, out_dir: Path, names: list[str], keep: list[str] = ()) -> None:
    """Move the result files ``names`` from ``tmp`` into ``out_dir`` as one (:class:`Publication`), and remove
    every other result file (but ``keep``, this run's already published), so that no file of an earlier run
    passes for this run's."""
    with Publication(out_dir) as pub:
        for name in names:
            pub.add(tmp / name, out_dir / name)
        for name in RESULT_NAMES + [UNFINISHED_NAME]:
            if name not in names and name not in keep and (out_dir / name).exists():
                pub.remove(out_dir / name)


def file_digests(folder: Path, names: list[str]) -> dict[str, dict[str, Any]]:
    """``{name: {"bytes": n, "sha256": hex}}`` of files in ``folder`` (the report's manifest of its result)."""
    import hashlib

    out = {}
    for name in names:
        h = hashlib.sha256()
        with open(folder / name, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        out[name] = {"bytes": (folder / name).stat().st_size, "sha256": h.hexdigest()}
    return out


def check_result(out_dir: Path | str) -> dict[str, Any]:
    """The report of the result in ``out_dir`` after checking that every file it lists is there with its
    size and digest (a FormatError in one line otherwise): what a reader of a result relies on."""
    from calib.fileformat import read_json, recover_folder

    out_dir = Path(out_dir)
    recover_folder(out_dir)
    report = read_json(out_dir / REPORT_NAME)
    files = report.get("files") if isinstance(report, dict) else None
    if not isinstance(files, dict):
        raise FormatError(f"{out_dir / REPORT_NAME}: lists no result files")
    got = file_digests(out_dir, [n for n in files if (out_dir / n).is_file()])
    for name, want in files.items():
        if got.get(name) != want:
            raise FormatError(f"{out_dir / name}: is not the file {REPORT_NAME} lists (missing, changed or cut "
                              "short)")
    return report


def _rig_sha256(rig: Rig) -> str:
    """The rig's geometry fingerprint (:func:`calib.rig_identity.rig_sha256`), for ``reconstruct merge``."""
    from calib.rig_identity import rig_sha256

    return rig_sha256(rig)


END_STEP_RATIO = 2.0
"""A stripe end (:func:`reconstruct.laser_line.stripe_ends`) is kept only when its step from the run's last
undimmed row's point is at most this many times that row fraction of the run's own spacing per row (the median
over its last rows, mm): where the surface turns away from the camera the same fraction of a row reaches far
along the plane, off the surface."""


def _end_points(tri: Triangulator, se: Any, line: Any, tp: Any, lf: Frame, frame_index: int
                ) -> dict[str, np.ndarray] | None:
    """The stripe ends ``se`` (:class:`reconstruct.laser_line.StripeEnds` of ``line``, a
    :class:`reconstruct.laser_line.StripePoints`) as points: the end pixel's ray meets the frame's laser
    plane (turntable frame, mm); kept where the step from the anchor row's point is within
    :data:`END_STEP_RATIO` of the run's spacing per row (``tp``: ``line``'s triangulated points). Returns
    arrays positions (M,3), pixel (M,2), frame, laser, segment, anchor_v, outward (M,), or None."""
    te = tri.triangulate(se.pixels, lf.laser, lf.laser_step, lf.turntable_step, column_sigma_px=se.centre_sigma)
    if not len(te):
        return None
    k = np.flatnonzero(te.kept)
    kept_idx = np.flatnonzero(tp.kept)  # line index of each triangulated point
    rowp = ~line.along_column[kept_idx]
    v = np.rint(line.v[kept_idx]).astype(np.int64)
    sg = line.segment[kept_idx]
    ok = np.zeros(len(k), bool)
    for n, i in enumerate(k):
        m = rowp & (sg == se.segment[i])
        rows, P = v[m], tp.positions[m]
        a = np.flatnonzero(rows == se.anchor_v[i])
        near = np.flatnonzero((se.outward[i] * (se.anchor_v[i] - rows) >= 0)
                              & (se.outward[i] * (se.anchor_v[i] - rows) <= 6))
        if a.size != 1 or near.size < 3:
            continue
        o = np.argsort(rows[near])
        rr, pp = rows[near][o], P[near][o]
        per_row = np.linalg.norm(np.diff(pp, axis=0), axis=1) / np.maximum(np.diff(rr), 1)
        step = np.linalg.norm(te.positions[n] - P[a[0]])
        ok[n] = step <= END_STEP_RATIO * abs(se.v[i] - se.anchor_v[i]) * float(np.median(per_row))
    if not ok.any():
        return None
    k = k[ok]
    return {"positions": te.positions[ok], "pixel": se.pixels[k], "frame": np.full(len(k), frame_index, np.int64),
            "laser": np.full(len(k), int(lf.laser), np.int64), "segment": se.segment[k].astype(np.int64),
            "anchor_v": se.anchor_v[k].astype(np.int64), "outward": se.outward[k].astype(np.int64)}


def _with_stripe_ends(cloud: PointCloud, ends: dict[str, np.ndarray], anchors: np.ndarray | None = None
                      ) -> tuple[PointCloud, dict[str, int]]:
    """The mesh's points with runs of stripe rows continued to their ends (:func:`_end_points`), so that the
    range grid's rims (the bottom, a cap's rim) lie at the edges of the lit surface instead of up to a row
    spacing inside them.

    An end joins its piece right past the outermost of its points inside the end (in the piece's stored order),
    when its anchor (the run's last undimmed row) is among ``cloud``'s points (and, when ``anchors``, (N,) bool over
    them, is given, the run ends on such a point: the anchor, or a dimmed row of its piece past it; `reconstruct`
    passes the points on the rims the first mesh takes for the object's edges,
    :func:`reconstruct.range_mesh.edge_rim_points`; where a surface goes on past a laser shadow's edge or out of
    the camera's view, the stripe's last rows and its end lie off the surface by up to the sheet's thickness) and
    it lies on the anchor's tangent plane (within :data:`DIMMED_MESH_SIGMAS` of its sigma plus
    :data:`DIMMED_MESH_SLOPE` times the step); it takes the anchor's normal, sigma and colour and is mesh only
    (``dimmed``). The dimmed rows of its piece past the end (less than half lit: light of the surface and of
    what lies beyond) go. ``cloud``: the points the mesher gets, with frame, segment, pixel and normals (else it
    is returned unchanged). Positions mm, turntable frame. Returns the cloud and counts
    (``stripe_ends_meshed``, ``stripe_end_rows_replaced``).
    """
    counts = {"stripe_ends_meshed": 0, "stripe_end_rows_replaced": 0}
    if cloud.frame is None or cloud.segment is None or cloud.pixel is None or cloud.normals is None \
            or not len(ends["positions"]):
        return cloud, counts
    v = cloud.pixel[:, 1]
    row_point = np.abs(v - np.rint(v)) < 1e-6

    def key(frame: np.ndarray, segment: np.ndarray, row: np.ndarray) -> np.ndarray:
        return (np.asarray(frame, np.int64) << 40) | (np.asarray(segment, np.int64) << 20) | (np.asarray(row, np.int64) + 1024)

    idx = np.flatnonzero(row_point)
    keys = key(cloud.frame[idx], cloud.segment[idx], np.rint(v[idx]).astype(np.int64))
    o = np.argsort(keys)
    keys, idx = keys[o], idx[o]

    def find(k: np.ndarray) -> np.ndarray:
        at = np.minimum(np.searchsorted(keys, k), len(keys) - 1)
        return np.where(keys[at] == k, idx[at], -1)

    fr, sg, out_, ve = ends["frame"], ends["segment"], ends["outward"], ends["pixel"][:, 1]
    a = find(key(fr, sg, ends["anchor_v"]))
    good = a >= 0
    d = ends["positions"] - cloud.positions[np.maximum(a, 0)]
    s = cloud.sigma[np.maximum(a, 0)] if cloud.sigma is not None else np.zeros(len(a))
    off = np.abs(np.einsum("ij,ij->i", d, cloud.normals[np.maximum(a, 0)]))
    good &= off <= DIMMED_MESH_SIGMAS * s + DIMMED_MESH_SLOPE * np.linalg.norm(d, axis=1)
    drop = np.zeros(len(cloud), bool)
    place = np.full(len(a), -1.0)
    rim = None if anchors is None else np.asarray(anchors, bool)
    for i in np.flatnonzero(good):
        o = int(out_[i])
        inside, past = int(a[i]), []
        # the piece's rows from its anchor out to the fall zone past the end: inside the end, or past it
        for r in range(int(ends["anchor_v"][i]) + o, int(ve[i]) + o * (END_HALF_ROWS + 3), o):
            j = int(find(key(fr[i:i + 1], sg[i:i + 1], np.array([r])))[0])
            if j < 0:
                continue
            if o * (r - ve[i]) < 0:
                inside = j
            elif cloud.dimmed is not None and cloud.dimmed[j]:
                past.append(j)
        if rim is not None and not (rim[a[i]] or rim[inside] or rim[past].any()):
            continue  # the run does not end on an edge's rim
        drop[past] = True
        place[i] = inside + 0.5 * o
    good &= place >= 0
    if not good.any():
        return cloud, counts
    g = np.flatnonzero(good)
    anchor = a[g]
    extra: dict[str, np.ndarray] = {}
    for name, value in cloud.attributes().items():
        extra[name] = value[anchor]
    extra["positions"] = ends["positions"][g]
    extra["pixel"] = ends["pixel"][g]
    if "dimmed" in extra:
        extra["dimmed"] = np.ones(len(g), bool)
    merged = merge_clouds([cloud, PointCloud(**extra)])
    order = np.argsort(np.r_[np.arange(len(cloud), dtype=float), place[g]], kind="stable")
    keep = np.r_[~drop, np.ones(len(g), bool)][order]
    counts.update(stripe_ends_meshed=len(g), stripe_end_rows_replaced=int(drop.sum()))
    return merged.select(order[keep]), counts


DIMMED_MESH_SIGMAS = 4.0
"""A dimmed row's point is meshed only when it lies on the surface of the kept points: within this many
of their sigma (median over its 8 nearest kept points) of their tangent planes (median distance), plus
:data:`DIMMED_MESH_SLOPE` times its distance from them."""
DIMMED_MESH_SLOPE = 0.1
"""The surface may bend away from the kept points' tangent planes by this slope (5.7 degrees) between them
and a dimmed point (a shadow's penumbra on a curved surface lies millimetres from the nearest kept point)."""


def _dimmed_on_surface(cloud: PointCloud, k: int = 8) -> np.ndarray:
    """(N,) bool: the points to mesh — every kept (not dimmed) point, and each dimmed one that lies on
    the kept points' surface (:data:`DIMMED_MESH_SIGMAS`).

    A dimmed row's centre sits up to the sheet's sigma off its plane (a shadow's penumbra): close enough
    to fill a laser shadow in the mesh. Where the sheet runs off an edge — a base above the table, a
    cap's rim — the dimmed rows mix the object's stripe with what lies beyond, and their points lie
    millimetres off the object (the demo's tilted cone: 200 of its 317 dimmed points are 0.3-1.5 mm
    from the truth, at the base and the top rim, 8-90 sigma off the kept surface; they made the rim the
    bottom was closed at, the mesh 0.21 mm RMS from the truth). Those are left out; the gate keeps 6,009
    of the simulated bunny's 7,177 (those it leaves out: 0.09 mm median from the truth, its seen part's
    mesh the same), and the cone's mesh comes to 0.036 mm RMS (points 0.029). Positions mm, normals
    unit (turntable frame); without normals every dimmed point is kept.
    """
    keep = np.ones(len(cloud), bool)
    if cloud.dimmed is None or not cloud.dimmed.any() or cloud.normals is None:
        return keep
    d = cloud.dimmed
    kept = ~d
    if kept.sum() < k:
        return kept
    from scipy.spatial import cKDTree

    P = cloud.positions
    tree = cKDTree(P[kept])
    _, j = tree.query(P[d], k=k)
    q = P[kept][j]
    nq = cloud.normals[kept][j]
    off = np.median(np.abs(np.einsum("nkj,nkj->nk", P[d][:, None, :] - q, nq)), axis=1)
    if cloud.sigma is not None:
        s = np.median(cloud.sigma[kept][j], axis=1)
    else:  # the kept points' own scatter about their neighbours' tangent planes
        m = np.flatnonzero(kept)[:: max(1, int(kept.sum()) // 5000)]
        _, jj = tree.query(P[m], k=k + 1)
        jj = jj[:, 1:]
        o = np.abs(np.einsum("nkj,nkj->nk", P[m][:, None, :] - P[kept][jj], cloud.normals[kept][jj]))
        s = np.full(len(off), 1.4826 * float(np.median(o)))
    dist = np.median(np.linalg.norm(P[d][:, None, :] - q, axis=2), axis=1)
    keep[np.flatnonzero(d)] = off <= DIMMED_MESH_SIGMAS * np.maximum(s, 1e-6) + DIMMED_MESH_SLOPE * dist
    return keep


def _without_dimmed(cloud: PointCloud) -> PointCloud:
    """The points that are not from dimmed stripe rows (``dimmed`` dropped). Raises FabScanError when no
    point is left."""
    if cloud.dimmed is None or not cloud.dimmed.any():
        return replace(cloud, dimmed=None)
    out = replace(cloud.select(~cloud.dimmed), dimmed=None)
    if len(out) == 0:
        raise FabScanError(f"no points left: all {len(cloud)} come from stripe rows dimmed by a laser shadow "
                           "(extract with dim_ratio 0 to keep them)")
    return out


def refine_cloud_angles(cloud: PointCloud, scan: ScanInput, ends: dict[str, np.ndarray] | None = None
                        ) -> tuple[PointCloud, dict[str, Any]]:
    """The cloud turned, step by step, by the turntable angle corrections its laser sheets' overlap shows
    (:func:`reconstruct.refine_angles.estimate_angle_corrections`, on the points not from dimmed rows), and
    the report's ``refine_angles`` block. A sheet is one laser at one laser step. ``ends``: the stripe's
    sub-row ends (:func:`_end_points`, ``positions`` and ``frame``), turned in place by the same corrections.
    Raises FabScanError (one line) with a single sheet."""
    from reconstruct.refine_angles import apply_angle_corrections, estimate_angle_corrections

    frames = scan.capture.frames
    frame_step = np.array([f.turntable_step for f in frames], dtype=np.int64)
    frame_sheet = np.array([[f.laser if f.laser is not None else -1, f.laser_step or 0] for f in frames],
                           dtype=np.int64)
    sheets, sheet_of_frame = np.unique(frame_sheet, axis=0, return_inverse=True)
    sheet_of_frame = sheet_of_frame.reshape(-1)
    steps = frame_step[cloud.frame]
    sheet = sheet_of_frame[cloud.frame]
    use = np.ones(len(cloud), bool) if cloud.dimmed is None else ~cloud.dimmed
    ref = estimate_angle_corrections(cloud.positions[use], steps[use], sheet[use],
                                     scan.rig.turntable.steps_per_revolution)
    info = ref.to_dict()
    info["sheets"] = {str(i): f"laser {int(lid)} at laser step {int(ls)}" for i, (lid, ls) in enumerate(sheets)
                      if i in set(np.unique(sheet[use]).tolist())}
    info["summary"] = ref.summary()
    positions = apply_angle_corrections(cloud.positions, ref.correction_rad_at(steps))
    if ends is not None and len(ends["positions"]):
        ends["positions"] = apply_angle_corrections(ends["positions"],
                                                    ref.correction_rad_at(frame_step[ends["frame"]]))
    return replace(cloud, positions=positions), info


def _run(scan: ScanInput, out_dir: Path, tmp: Path, options: ReconstructOptions, seconds: dict[str, float],
         t_start: float, triangulated: tuple[PointCloud, dict[str, Any]] | None = None) -> ReconstructResult:
    from reconstruct.export import write_mesh, write_point_cloud
    from reconstruct.mesh import camera_viewpoints, orient_normals_to_viewpoints

    with _Progress(options.progress) as progress:
        raw, stats = triangulated if triangulated is not None else _triangulate_all(scan, options, progress)
        ends = stats.pop("stripe_ends", None)
        seconds.update(stats["seconds"])
        counts = dict(stats["counts"])
        t = time.perf_counter()
        raw, table_info = _place_table(raw, scan, options)
        if ends is not None and table_info.get("shift_mm"):
            ends["positions"] = ends["positions"] + np.array([0.0, 0.0, table_info["shift_mm"]])
        seconds["table"] = time.perf_counter() - t

        t = time.perf_counter()
        task = progress.task("filter", None, f"{len(raw):,} points")
        cloud, fstats = filter_cloud(raw, options, scan.rig,
                                     np.array([f.turntable_step for f in scan.capture.frames], dtype=np.int64))
        del raw
        counts.update(fstats["counts"])
        seconds["filter"] = time.perf_counter() - t
        progress.update(task, total=1, completed=1)

        if len(cloud) < 3:
            raise FabScanError(f"{scan.capture.path}: only {len(cloud)} points left after filtering "
                               f"({_colour_hint(scan)}nothing on the table?)")
        refine_info = None
        if options.refine_angles:
            t = time.perf_counter()
            task = progress.task("refine angles", None, f"{len(cloud):,} points")
            cloud, refine_info = refine_cloud_angles(cloud, scan, ends)
            seconds["refine_angles"] = time.perf_counter() - t
            progress.update(task, total=1, completed=1)
        t = time.perf_counter()
        task = progress.task("normals", None, f"{len(cloud):,} points")
        from scipy.spatial import cKDTree

        tree = cKDTree(np.ascontiguousarray(cloud.positions, dtype=np.float64))  # one tree for both
        k_normals = normal_neighbours(cloud, scan, tree)
        cloud = estimate_normals(cloud, k=k_normals, tree=tree)
        del tree
        viewpoints = None if cloud.frame is None else camera_viewpoints(  # the camera that saw each point
            scan.rig.turntable, np.array([f.turntable_step for f in scan.capture.frames])[cloud.frame])
        flipped = 0
        if viewpoints is not None:  # outward = towards the camera that saw it, also where a surface faces the axis
            normals, flipped = orient_normals_to_viewpoints(cloud.positions, cloud.normals, viewpoints)
            cloud = replace(cloud, normals=normals)
        if cloud.covariance is not None and cloud.normals is not None:
            # each point's sigma along its surface normal: the direction an error moves the surface
            n = cloud.normals
            s_n = np.sqrt(np.maximum(np.einsum("ni,nij,nj->n", n, cloud.covariance, n), 0.0))
            s_noise = None if cloud.noise is None else np.abs(np.einsum("ni,ni->n", n, cloud.noise))
            cloud = replace(cloud, sigma=s_n, sigma_noise=s_noise, covariance=None, noise=None)
        seconds["normals"] = time.perf_counter() - t
        progress.update(task, total=1, completed=1)

        # Rows dimmed by a laser shadow's penumbra sit up to the sheet's sigma off the plane: not points
        # to measure with, but closer to the surface than what the mesher would guess where they are.
        # Which of them the mesher gets is decided once the points are out (a live scan's points first).
        with_dimmed, cloud = cloud, _without_dimmed(cloud)
        counts["kept"] = len(cloud)
        scatter = None
        if options.surface_scatter and cloud.sigma is not None:
            t = time.perf_counter()
            scatter = scatter_about_surface(cloud, scan)
            if scatter is not None and scatter.sigma_mm > 0:  # a per-point error: both sigmas get it
                s2 = scatter.sigma_mm**2
                cloud = replace(cloud, sigma=np.sqrt(cloud.sigma**2 + s2),
                                sigma_noise=np.sqrt(cloud.sigma_noise**2 + s2))
            seconds["surface_scatter"] = time.perf_counter() - t

        fmt_name, ascii_pts = POINT_FORMATS[options.point_format]
        t = time.perf_counter()
        write_point_cloud(tmp / fmt_name, cloud, ascii=ascii_pts)
        # the points are published before the mesh is made (a live scan's are ready at once), with the earlier
        # run's report and other result files removed, so that the report, written last, names this run's files
        (tmp / UNFINISHED_NAME).write_text("the points of a reconstruct run that has not written its report\n")
        _publish(tmp, out_dir, [fmt_name, UNFINISHED_NAME])
        points_path = out_dir / fmt_name
        seconds["write_points"] = time.perf_counter() - t
        seconds["points_ready"] = time.perf_counter() - t_start

        on_surface = _dimmed_on_surface(with_dimmed)
        meshed = with_dimmed if on_surface.all() else with_dimmed.select(on_surface)
        del with_dimmed
        counts["dimmed_off_surface"] = int((~on_surface).sum())
        counts["dimmed_mesh_only"] = len(meshed) - len(cloud)

        mesh = None
        mesh_info: dict[str, Any] = {"requested": options.mesh}
        mesh_name = None
        if options.mesh:
            t = time.perf_counter()
            task = progress.task("mesh", None, "range grid" if options.mesher == "range" else "screened Poisson")
            with_ends = None
            if ends is not None and options.mesher == "range":
                # the rims the measured surface's mesh takes for the object's edges (its bottom, a cap's edge)
                # continued to where the stripe's light ends, then the mesh made with them
                with_ends, end_counts = _with_edge_ends(scan, meshed, ends)
                counts.update(end_counts)
            if with_ends is not None:
                mesh, mesh_info = _mesh(scan, with_ends, options)
                if mesh_info.get("used") == "range" and mesh.check.ok:
                    meshed = with_ends
                else:
                    counts["stripe_ends_meshed"] = 0
                    why = "the mesh with the stripe's ends " + ("failed its check" if not mesh.check.ok else
                                                                    f"was not the range grid's ({mesh_info.get('used')})")
                    mesh, mesh_info = _mesh(scan, meshed, options)
                    mesh_info["stripe_ends_undone"] = why
            else:
                mesh, mesh_info = _mesh(scan, meshed, options)
            mesh_info.update({"requested": True, "normals_flipped_to_camera": flipped, "written": False})
            seconds["mesh"] = time.perf_counter() - t
            progress.update(task, total=1, completed=1)
            if mesh.check.ok:
                mesh_name, ascii_mesh = MESH_FORMATS[options.mesh_format]
                t = time.perf_counter()
                w = write_mesh(tmp / mesh_name, mesh.vertices, mesh.faces, ascii=ascii_mesh,
                               positive_octant=options.positive_octant, vertex_colors=getattr(mesh, "colors", None),
                               check=mesh.check)
                seconds["write_mesh"] = time.perf_counter() - t
                mesh_info.update({"written": True, "file": mesh_name, "format": options.mesh_format,
                                  "offset_mm": w.offset_mm.tolist(), "colours": w.colours,
                                  "frame": "turntable frame + offset_mm" if options.positive_octant
                                  else "turntable frame"})

    seconds["total"] = time.perf_counter() - t_start
    report = {
        "format": REPORT_FORMAT,
        "capture": str(scan.capture.path.resolve()),
        "rig": str(scan.rig_path.resolve()),
        "rig_sha256": _rig_sha256(scan.rig),
        "frame": "turntable frame at step 0, mm (origin on the table on the axis, z up)",
        "points": {"file": fmt_name, "format": options.point_format, "count": len(cloud),
                   "colours": cloud.colors is not None, "sigma": cloud.sigma is not None},
        "counts": counts,
        "filters": fstats["filters"],
        "normals": {"method": "PCA, oriented towards the camera that saw each point (away from the turntable "
                               "axis without frames)", "neighbours": k_normals, "flipped_to_camera": flipped},
        "sigma": None if cloud.sigma is None else {
            "kind": "1-sigma along the estimated surface normal, mm (sqrt(nᵀ C n) of the point covariance C: "
                    "laser plane and turntable axis covariances, shared by all points, and the stripe "
                    "centre's noise, per point; first order)",
            **_summary_stats(cloud.sigma),
            "per_point": None if cloud.sigma_noise is None else {
                "kind": "the per-point part alone (stripe centre noise and the surface scatter), mm: "
                        "sigma_noise",
                **_summary_stats(cloud.sigma_noise)},
            "surface_scatter": None if scatter is None else {
                "kind": "scan-wide extra 1-sigma along the normal, mm, added in quadrature to sigma and "
                        "sigma_noise (a per-point error): what makes the points' residuals from a quadric "
                        "through the other frames' points within the neighbourhood honest (median "
                        "chi-square); 0 when the sigmas explain them; not estimated on a coarse scan "
                        "(stripes too far apart)",
                **asdict(scatter), "estimated": bool(np.isfinite(scatter.median_ratio)),
                "median_ratio": float(scatter.median_ratio) if np.isfinite(scatter.median_ratio) else None}},
        "table": table_info,
        "extraction": {"laser_colours": {str(k): v for k, v in scan.colours.items()},
                       "background": BACKGROUND_ESTIMATED if counts.get("estimated_background")
                       else "laser-off frames",
                       "estimated_background_frames": counts.get("estimated_background", 0),
                       "notes": scan.notes},
        "mesh": mesh_info,
        "refine_angles": refine_info,
        "workers": options.workers or os.cpu_count() or 1,
        "parallel": options.parallel,
        "seconds": seconds,
    }
    names = [REPORT_NAME] + ([mesh_name] if mesh_name is not None else [])
    report["files"] = file_digests(out_dir, [fmt_name])  # the report is the result's manifest: what belongs to it
    report["files"].update(file_digests(tmp, names[1:]))
    write_json_atomic(tmp / REPORT_NAME, report)
    _publish(tmp, out_dir, names, keep=[fmt_name])
    mesh_path = None if mesh_name is None else out_dir / mesh_name
    return ReconstructResult(points_path, mesh_path, out_dir / REPORT_NAME, cloud, mesh, report, meshed)

