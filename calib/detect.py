"""Board detection in images: chessboards, circle grids, ChArUco boards and marker targets (OpenCV detects).

A :class:`Detection` holds the image coordinates (px, centre-of-pixel convention) of the
board points found in one image, and their indices into :meth:`BoardSpec.object_points`.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from calib.boards import BoardSpec
from calib.errors import FabScanError

DETECTORS = ("auto", "sb", "classic")


@dataclass(frozen=True)
class DetectorOptions:
    """How to find chessboard corners.

    ``detector``: ``auto`` (findChessboardCornersSB, then the classic detector if SB fails),
    ``sb`` or ``classic`` (as accurate as SB after cornerSubPix on simulated truth and about 20
    times faster at 1280x960 when it finds the board; the rig captures' many frames use it). ``refine``: run cornerSubPix after SB too (the classic detector
    always does). ``subpix_window`` is cornerSubPix's half window (px; None: image width / 120,
    i.e. 5 at 640 px and 11 at 1280 px, which measured best on simulated truth, see
    bench/bench_corners.py); ``subpix_iters`` and ``subpix_eps`` its stop criteria.
    """

    detector: str = "auto"
    refine: bool = True
    subpix_window: int | None = None
    subpix_iters: int = 30
    subpix_eps: float = 0.01

    def key(self) -> str:
        return f"{self.detector}:{int(self.refine)}:{self.subpix_window}:{self.subpix_iters}:{self.subpix_eps}"


@dataclass
class Detection:
    """Board points found in one image: ``points`` (N,2) px and ``ids`` (N,) into the board's points."""

    path: str
    image_size: tuple[int, int]
    points: np.ndarray
    ids: np.ndarray
    method: str = ""
    error: str | None = None
    extra: dict = field(default_factory=dict)

    @property
    def found(self) -> bool:
        return self.error is None and len(self.ids) > 0

    def to_dict(self) -> dict:
        return {
            "path": self.path,
            "image_size": list(self.image_size),
            "points": self.points.tolist(),
            "ids": self.ids.tolist(),
            "method": self.method,
            "error": self.error,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Detection":
        return cls(
            path=d["path"],
            image_size=tuple(d["image_size"]),
            points=np.asarray(d["points"], float).reshape(-1, 2),
            ids=np.asarray(d["ids"], int).reshape(-1),
            method=d.get("method", ""),
            error=d.get("error"),
        )


def read_grey(path: Path | str) -> np.ndarray:
    """Read an image as 8-bit grey; an unreadable or non-image file is a one-line :class:`FabScanError`."""
    p = Path(path)
    if not p.is_file():
        raise FabScanError(f"{p}: no such image file")
    from calib.fileformat import read_image

    return read_image(p, cv2.IMREAD_GRAYSCALE)


def subpix_window(opt: DetectorOptions, width: int) -> int:
    """cornerSubPix half window (px) for an image ``width`` px wide."""
    if opt.subpix_window is not None:
        return int(opt.subpix_window)
    return int(np.clip(round(width / 120), 3, 15))


def _subpix(grey: np.ndarray, pts: np.ndarray, opt: DetectorOptions) -> np.ndarray:
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, opt.subpix_iters, opt.subpix_eps)
    w = subpix_window(opt, grey.shape[1])
    return cv2.cornerSubPix(grey, pts.astype(np.float32).reshape(-1, 1, 2), (w, w), (-1, -1), crit)


def detect_chessboard(grey: np.ndarray, board: BoardSpec, opt: DetectorOptions) -> tuple[np.ndarray | None, str]:
    """Inner corners (N,2) of a ``cols`` x ``rows`` chessboard, or None; and the method used."""
    size = (board.cols, board.rows)
    if opt.detector in ("auto", "sb"):
        # histogram normalisation helps low-contrast views but loses dark ones: try both
        for flags in (cv2.CALIB_CB_ACCURACY, cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE):
            ok, pts = cv2.findChessboardCornersSB(grey, size, flags=flags)
            if ok:
                break
        if ok:
            if opt.refine:
                return _subpix(grey, pts, opt).reshape(-1, 2), "sb+subpix"
            return pts.reshape(-1, 2), "sb"
        if opt.detector == "sb":
            return None, "sb"
    # after SB failed, FAST_CHECK spares the classic detector seconds on a view without the board;
    # --detector classic keeps OpenCV's default flags (its own test procedure)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    if opt.detector == "auto":
        flags |= cv2.CALIB_CB_FAST_CHECK
    ok, pts = cv2.findChessboardCorners(grey, size, flags=flags)
    if not ok:
        return None, "classic"
    return _subpix(grey, pts, opt).reshape(-1, 2), "classic+subpix"


def detect_circles(grey: np.ndarray, board: BoardSpec) -> np.ndarray | None:
    """Circle centres (N,2) of a symmetric or asymmetric circle grid, or None."""
    flags = cv2.CALIB_CB_ASYMMETRIC_GRID if board.type == "acircles" else cv2.CALIB_CB_SYMMETRIC_GRID
    ok, pts = cv2.findCirclesGrid(grey, (board.cols, board.rows), flags=flags)
    if not ok:
        # dark circles on light paper are the default; also try light on dark
        ok, pts = cv2.findCirclesGrid(255 - grey, (board.cols, board.rows), flags=flags)
    return pts.reshape(-1, 2) if ok else None


def charuco_board(board: BoardSpec) -> cv2.aruco.CharucoBoard:
    """The OpenCV ChArUco board object for ``board`` (for detection and for printing)."""
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary))
    return cv2.aruco.CharucoBoard((board.cols, board.rows), board.square_mm, board.marker_mm, dictionary)


def detect_charuco(grey: np.ndarray, board: BoardSpec, min_corners: int = 6) -> tuple[np.ndarray, np.ndarray] | None:
    """ChArUco inner corners (N,2) and their ids (N,); partial boards allowed (>= ``min_corners``)."""
    detector = cv2.aruco.CharucoDetector(charuco_board(board))
    corners, ids, _, _ = detector.detectBoard(grey)
    if ids is None or len(ids) < min_corners:
        return None
    return corners.reshape(-1, 2).astype(float), ids.reshape(-1).astype(int)


def canonical_order(points: np.ndarray) -> np.ndarray:
    """The grid's points (N,2) labelled from the corner nearest the image's top-left.

    A chessboard or symmetric circle grid looks the same turned by 180°, and detectors label it
    from either end; reversing the list is that turn. A fixed choice keeps one physical corner the
    origin across frames (needed when one board pose is shared by many frames, on the turntable).
    """
    if points[0].sum() > points[-1].sum():
        return points[::-1].copy()
    return points


def detect_board(grey: np.ndarray, board: BoardSpec, opt: DetectorOptions | None = None, path: str = "") -> Detection:
    """Find ``board`` in a grey image (H,W) uint8; a miss is a Detection with ``error`` set."""
    opt = opt or DetectorOptions()
    size = (grey.shape[1], grey.shape[0])
    if board.is_markers:
        from calib.markers import detect_markers

        return detect_markers(grey, board, path)
    all_ids = np.arange(board.n_points)
    if board.type == "chessboard":
        pts, method = detect_chessboard(grey, board, opt)
        if pts is None:
            return Detection(path, size, np.zeros((0, 2)), np.zeros(0, int), method, f"no {board.label} found")
        return Detection(path, size, canonical_order(pts.astype(float)), all_ids, method)
    if board.type in ("circles", "acircles"):
        pts = detect_circles(grey, board)
        if pts is None:
            return Detection(path, size, np.zeros((0, 2)), np.zeros(0, int), "circles", f"no {board.label} found")
        if board.type == "circles":
            pts = canonical_order(pts.astype(float))
        return Detection(path, size, pts.astype(float), all_ids, "circles")
    res = detect_charuco(grey, board)
    if res is None:
        return Detection(path, size, np.zeros((0, 2)), np.zeros(0, int), "charuco", f"no {board.label} found")
    return Detection(path, size, res[0], res[1], "charuco")


def _cache_key(path: Path, board: BoardSpec, opt: DetectorOptions) -> str:
    st = path.stat()
    h = hashlib.sha1(f"{path.resolve()}|{st.st_size}|{st.st_mtime_ns}|{board}|{opt.key()}".encode())
    return h.hexdigest()


def detect_images(
    paths: Sequence[Path | str],
    board: BoardSpec,
    opt: DetectorOptions | None = None,
    cache_file: Path | None = None,
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    transform: Callable[[np.ndarray], np.ndarray] | None = None,
) -> list[Detection]:
    """Detect ``board`` in every image, in parallel threads (OpenCV releases the GIL).

    Detections are cached in ``cache_file`` (JSON, keyed by file, size, mtime, board and
    options), so a re-run with other solver options does not detect again. An unreadable
    image raises :class:`FabScanError`; an image without the board gives a Detection with
    ``error``. ``progress(done, total)`` is called after each image. ``transform`` (e.g. a
    rotation) is applied to each grey image before detection; it disables the cache.
    """
    opt = opt or DetectorOptions()
    paths = [Path(p) for p in paths]
    cache: dict[str, dict] = {}
    if cache_file is not None and transform is None and Path(cache_file).is_file():
        try:
            cache = json.loads(Path(cache_file).read_text()).get("detections", {})
        except (json.JSONDecodeError, OSError, AttributeError, UnicodeDecodeError):
            cache = {}  # a cache is only a shortcut: a damaged one is detected anew
        if not isinstance(cache, dict):
            cache = {}
    for p in paths:  # fail fast on a missing file, before any work
        if not p.is_file():
            raise FabScanError(f"{p}: no such image file")
    keys = [_cache_key(p, board, opt) for p in paths]

    def work(i: int) -> Detection:
        if transform is None and keys[i] in cache:
            try:
                return Detection.from_dict(cache[keys[i]])
            except (KeyError, TypeError, ValueError, AttributeError):
                pass  # a damaged entry: detect again
        grey = read_grey(paths[i])
        if transform is not None:
            grey = transform(grey)
        return detect_board(grey, board, opt, str(paths[i]))

    results: list[Detection | None] = [None] * len(paths)
    n_workers = workers or min(len(paths), os.cpu_count() or 1) or 1
    with ThreadPoolExecutor(max_workers=n_workers) as pool:
        futures = {pool.submit(work, i): i for i in range(len(paths))}
        done = 0
        try:
            for fut in futures:
                results[futures[fut]] = fut.result()
                done += 1
                if progress:
                    progress(done, len(paths))
        except BaseException:  # an unreadable image, Ctrl-C: the images not yet started are not
            for fut in futures:
                fut.cancel()
            raise
    dets = [r for r in results if r is not None]
    if cache_file is not None and transform is None:
        cache.update({k: d.to_dict() for k, d in zip(keys, dets)})
        from calib.fileformat import write_bytes_atomic

        write_bytes_atomic(cache_file, json.dumps({"format": "fabscan.detections/1", "detections": cache}).encode())
    return dets
