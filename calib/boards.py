"""Calibration boards: their specification and their points in the board frame (mm).

The board frame has its origin at the first detected point (first inner corner for a
chessboard and ChArUco board, first circle for a grid), x along
a row, y along a column, z into the board (so a board facing the camera has z pointing away
from it), as OpenCV detects them.

A ``markers`` target is a set of square ArUco or AprilTag markers (one dictionary, one size) on the
turntable, for ``calibrate turntable`` only: it has no point grid. Its points are the markers'
corners, point id ``4·marker_id + corner`` (OpenCV's corner order); with a known ``layout`` they have
coordinates in the layout's frame, else their layout is fitted (see :mod:`calib.markers`).
"""

from __future__ import annotations

import math

import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from calib.errors import FabScanError

BOARD_TYPES = ("chessboard", "circles", "acircles", "charuco", "markers")


@dataclass(frozen=True)
class BoardSpec:
    """A board: ``type``, its grid (``cols`` x ``rows`` points), pitch in mm, and ChArUco extras.

    - chessboard: ``cols`` x ``rows`` inner corners, ``square_mm`` their pitch.
    - circles: symmetric grid of ``cols`` x ``rows`` circles, ``square_mm`` centre pitch.
    - acircles: OpenCV's asymmetric grid, ``cols`` x ``rows`` as OpenCV counts them, ``square_mm``
      the distance between neighbouring circles in a row divided by 2 (OpenCV's convention).
    - charuco: ``cols`` x ``rows`` squares, ``square_mm``, ``marker_mm`` and an ArUco ``dictionary``.
    - markers: ArUco/AprilTag markers of ``dictionary``, each ``marker_mm`` across its black square
      (``square_mm`` the same, ``cols = rows = 0``); ``ids`` the markers that belong to the target
      (None: any the dictionary has), ``layout`` their corners if known: ``(id, 12 numbers)`` per
      marker, its 4 corners (x, y, z mm) in the layout's frame, in OpenCV's corner order.
    """

    type: str
    cols: int
    rows: int
    square_mm: float
    marker_mm: float | None = None
    dictionary: str | None = None
    ids: tuple[int, ...] | None = None
    layout: tuple[tuple[int, tuple[float, ...]], ...] | None = None

    @property
    def is_markers(self) -> bool:
        return self.type == "markers"

    @property
    def label(self) -> str:
        if self.is_markers:
            return f"{self.dictionary} markers ({self.marker_mm:g} mm)"
        return f"{self.cols}x{self.rows} {self.type}"

    def marker_corners(self) -> dict[int, np.ndarray]:
        """A known layout's corners (4,3) mm per marker id (empty: the layout is not known)."""
        return {i: np.asarray(c, float).reshape(4, 3) for i, c in (self.layout or ())}

    @property
    def grid_size(self) -> tuple[int, int]:
        """``(width_n, height_n)`` of the regular grid of pitch ``square_mm`` that holds every point.

        A chessboard or symmetric circle grid fills its grid; an asymmetric circle grid uses
        every other node of a ``2*cols`` x ``rows`` grid; ChArUco has ``(cols-1)`` x ``(rows-1)``
        inner corners. This is the layout mrcal's board model needs (missing nodes get weight -1).
        """
        if self.is_markers:
            raise FabScanError(f"a marker target ({self.label}) has no point grid: it serves `calibrate turntable` "
                               "only; calibrate the camera and the lasers with a board")
        if self.type == "charuco":
            return self.cols - 1, self.rows - 1
        if self.type == "acircles":
            return 2 * self.cols, self.rows
        return self.cols, self.rows

    def grid_indices(self) -> np.ndarray:
        """Flat grid index (N,) of each board point, in the order the detector returns them."""
        wn, _ = self.grid_size
        if self.type == "acircles":
            j, i = np.mgrid[0 : self.rows, 0 : self.cols]
            return (j * wn + 2 * i + j % 2).ravel()
        _, hn = self.grid_size
        return np.arange(wn * hn)

    def object_points(self) -> np.ndarray:
        """Board points (N,3) in mm in the board frame (z = 0), in the order the detector returns them.

        Markers with a known layout: row ``4·id + corner`` holds that corner (NaN for ids not in it)."""
        if self.is_markers and self.layout:
            corners = self.marker_corners()
            out = np.full((4 * (max(corners) + 1), 3), np.nan)
            for i, c in corners.items():
                out[4 * i: 4 * i + 4] = c
            return out
        wn, _ = self.grid_size
        g = self.grid_indices()
        xy = np.stack([g % wn, g // wn], axis=1) * self.square_mm
        return np.column_stack([xy, np.zeros(len(xy))]).astype(float)

    @property
    def n_points(self) -> int:
        if self.is_markers:
            return len(self.object_points()) if self.layout else 0
        return len(self.grid_indices())

    def to_dict(self) -> dict[str, Any]:
        """The ``board`` entry of ``capture.json``."""
        if self.is_markers:
            m: dict[str, Any] = {"type": "markers", "dictionary": self.dictionary, "marker_mm": self.marker_mm}
            if self.ids is not None:
                m["ids"] = list(self.ids)
            if self.layout:
                m["layout"] = [{"id": i, "corners_mm": np.asarray(c).reshape(4, 3).tolist()} for i, c in self.layout]
            return m
        d: dict[str, Any] = {"type": self.type, "square_mm": self.square_mm}
        if self.type == "chessboard":
            d["inner_corners"] = [self.cols, self.rows]
        elif self.type == "charuco":
            d["squares"] = [self.cols, self.rows]
            d["marker_mm"] = self.marker_mm
            d["dictionary"] = self.dictionary
        else:
            d["circles"] = [self.cols, self.rows]
        return d


def board_from_dict(d: dict[str, Any]) -> BoardSpec:
    """The inverse of :meth:`BoardSpec.to_dict` (the ``board`` entry of ``capture.json``)."""
    if isinstance(d, dict) and d.get("type") == "markers":
        from calib.markers import markers_from_dict

        return markers_from_dict(d)
    try:
        t = d["type"]
        key = {"chessboard": "inner_corners", "charuco": "squares"}.get(t, "circles")
        cols, rows = d[key]
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (cols, rows)):
            raise ValueError(f"{key} must be two integers, got {d[key]!r}")
        square = d["square_mm"]
        if isinstance(square, bool) or not isinstance(square, (int, float)):
            raise ValueError(f"square_mm must be a number, got {square!r}")
        return _make(t, cols, rows, float(square), d.get("marker_mm"), d.get("dictionary"))
    except (KeyError, TypeError, ValueError, OverflowError) as e:
        raise FabScanError(f"board entry {d!r} is incomplete or wrong ({e})") from None


def _make(t: str, cols: int, rows: int, square: float, marker: Any, dictionary: Any) -> BoardSpec:
    if t == "markers":
        raise FabScanError("a marker target is written markers:DICT:SIZEmm, e.g. markers:DICT_4X4_50:20mm")
    if t not in BOARD_TYPES:
        raise FabScanError(f"board type '{t}' is not one of {', '.join(BOARD_TYPES)}")
    if cols < 2 or rows < 2:
        raise FabScanError(f"a {t} needs at least 2x2 points, got {cols}x{rows}")
    if cols > 1000 or rows > 1000:
        raise FabScanError(f"a {t} has at most 1000x1000 points, got {cols}x{rows}")
    if not (square > 0 and math.isfinite(square)):
        raise FabScanError(f"board square size must be a positive number of mm, got {square}")
    if t == "charuco":
        if (marker is None or isinstance(marker, bool) or not isinstance(marker, (int, float, str))
                or not 0 < float(marker) < square):
            raise FabScanError("a charuco board needs a marker size smaller than its square size")
        import cv2

        dictionary = dictionary or "DICT_4X4_50"
        if not hasattr(cv2.aruco, dictionary):
            raise FabScanError(f"unknown ArUco dictionary '{dictionary}' (e.g. DICT_4X4_50, DICT_5X5_100)")
        return BoardSpec(t, cols, rows, square, float(marker), dictionary)
    return BoardSpec(t, cols, rows, square)


_SPEC = re.compile(
    r"^(?P<type>[a-z]+):(?P<cols>\d+)x(?P<rows>\d+):(?P<sq>[0-9.]+)(mm)?"
    r"(:(?P<marker>[0-9.]+)(mm)?)?(:(?P<dict>DICT_\w+))?$"
)


def parse_board(spec: str) -> BoardSpec:
    """Parse a board option such as ``chessboard:9x6:30mm``, ``acircles:4x11:20mm`` or
    ``charuco:7x5:30mm:22mm:DICT_4X4_50`` (ChArUco counts squares, the others points); or a marker
    target ``markers:DICT_4X4_50:20mm[:IDS]`` (IDS e.g. ``0,1,2,3`` or ``0-3``; see
    :func:`calib.markers.parse_markers`)."""
    if spec.strip().startswith("markers"):
        from calib.markers import parse_markers

        return parse_markers(spec)
    m = _SPEC.match(spec.strip())
    if not m:
        raise FabScanError(
            f"cannot read board '{spec}': expected TYPE:COLSxROWS:SIZEmm, e.g. chessboard:9x6:30mm, "
            "circles:4x11:20mm, charuco:7x5:30mm:22mm:DICT_4X4_50, or markers:DICT_4X4_50:20mm"
        )
    return _make(
        m["type"], int(m["cols"]), int(m["rows"]), float(m["sq"]), m["marker"], m["dict"]
    )
