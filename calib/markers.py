"""Square fiducial markers (ArUco, AprilTag) on the turntable: the target spec, its layout file, detection.

A marker target is a set of markers of one OpenCV dictionary (``DICT_4X4_50``, ``DICT_APRILTAG_36h11``,
...) and one size, lying on the turntable (printed on it, or on paper stuck to it). Its points are the
markers' outer corners — the corners of the black square, ``marker_mm`` across — with point id
``4·marker_id + corner``, corners in OpenCV's order (top-left, top-right, bottom-right, bottom-left of
the marker as printed). In each marker's own frame (:func:`calib.turntable.marker_square`) the centre
is the origin, x points to the right and y down the printed marker, z into it.

The layout (where each marker lies) may be given (a layout file, ``fabscan.marker-layout/1``, or the
capture's ``board.layout``) or left to ``calibrate turntable`` to fit. See ``docs/formats.md``.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import cv2
import mrcal
import numpy as np

from calib.boards import BoardSpec
from calib.detect import Detection
from calib.errors import FabScanError, FormatError

LAYOUT_FORMAT = "fabscan.marker-layout"

_SPEC = re.compile(r"^markers:(?P<dict>DICT_\w+):(?P<size>[0-9.]+)(mm)?(:(?P<ids>[0-9,\- ]+))?$")


def marker_dictionary(name: str) -> cv2.aruco.Dictionary:
    """OpenCV's predefined dictionary ``name`` (e.g. ``DICT_4X4_50``, ``DICT_APRILTAG_36h11``)."""
    if not isinstance(name, str) or not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
        raise FabScanError(f"unknown marker dictionary '{name}' (e.g. DICT_4X4_50, DICT_5X5_100, DICT_APRILTAG_36h11)")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def dictionary_size(name: str) -> int:
    """How many markers the dictionary holds."""
    return int(marker_dictionary(name).bytesList.shape[0])


def make_markers(dictionary: str, marker_mm: float, ids: Any = None,
                 layout: dict[int, np.ndarray] | None = None) -> BoardSpec:
    """A validated marker target (:class:`calib.boards.BoardSpec` of type ``markers``)."""
    size = dictionary_size(dictionary)
    try:
        marker_mm = float(marker_mm)
    except (TypeError, ValueError):
        raise FabScanError(f"the marker size must be a number of mm, got {marker_mm!r}") from None
    if not (math.isfinite(marker_mm) and marker_mm > 0):
        raise FabScanError(f"the marker size must be positive, got {marker_mm:g}")
    if ids is not None:
        try:
            ids = tuple(sorted({int(i) for i in ids}))
        except (TypeError, ValueError):
            raise FabScanError(f"marker ids must be integers, got {ids!r}") from None
        bad = [i for i in ids if not 0 <= i < size]
        if bad or not ids:
            raise FabScanError(f"marker ids {bad or '(none)'} are not in {dictionary} (ids 0 to {size - 1})")
    lay = None
    if layout:
        bad = [i for i in layout if not 0 <= int(i) < size or (ids is not None and int(i) not in ids)]
        if bad:
            raise FabScanError(f"the marker layout names ids {bad} that are not in the target")
        lay = []
        for i in sorted(int(k) for k in layout):
            c = np.asarray(layout[i], float).reshape(4, 3)
            if not np.all(np.isfinite(c)):
                raise FabScanError(f"the marker layout's corners of id {i} are not finite")
            sides = np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)
            if np.max(np.abs(sides - marker_mm)) > 0.05 * marker_mm:
                raise FabScanError(f"marker {i} of the layout is {np.mean(sides):.2f} mm across, not the target's "
                                   f"{marker_mm:g} mm")
            lay.append((i, tuple(float(v) for v in c.ravel())))
        lay = tuple(lay)
    return BoardSpec("markers", 0, 0, marker_mm, marker_mm, dictionary, ids, lay)


def _ids(text: str) -> list[int]:
    out: list[int] = []
    for part in text.replace(" ", "").split(","):
        if not part:
            continue
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi) + 1)) if hi else [int(lo)]
    return out


def parse_markers(spec: str) -> BoardSpec:
    """Parse ``markers:DICT:SIZEmm[:IDS]``, e.g. ``markers:DICT_4X4_50:20mm`` or
    ``markers:DICT_APRILTAG_36h11:30mm:0-3`` (IDS: the markers that belong to the target)."""
    m = _SPEC.match(spec.strip())
    if not m:
        raise FabScanError(f"cannot read marker target '{spec}': expected markers:DICT:SIZEmm[:IDS], "
                           "e.g. markers:DICT_4X4_50:20mm or markers:DICT_APRILTAG_36h11:30mm:0-3")
    return make_markers(m["dict"], float(m["size"]), _ids(m["ids"]) if m["ids"] else None)


def markers_from_dict(d: dict[str, Any]) -> BoardSpec:
    """A marker target from its ``capture.json`` ``board`` entry (see :meth:`BoardSpec.to_dict`)."""
    try:
        layout = None
        if d.get("layout"):
            layout = {int(e["id"]): np.asarray(e["corners_mm"], float).reshape(4, 3) for e in d["layout"]}
        return make_markers(d["dictionary"], d["marker_mm"], d.get("ids"), layout)
    except (KeyError, TypeError, ValueError) as e:
        raise FabScanError(f"marker board entry {d!r} is incomplete ({e})") from None


def flat_marker_corners(centre_mm: np.ndarray, angle_deg: float, marker_mm: float, z_mm: float = 0.0) -> np.ndarray:
    """Corners (4,3) mm of a marker lying face up on a surface at height ``z_mm`` (z up), its centre at
    ``centre_mm`` (x, y), turned by ``angle_deg`` about z (0: the printed marker's x along the frame's x,
    its y along the frame's −y, as seen from above)."""
    from calib.turntable import marker_square

    c, s = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.diag([1.0, -1.0, -1.0])
    return marker_square(marker_mm) @ R.T + np.array([centre_mm[0], centre_mm[1], z_mm])


def read_marker_layout(path: Path | str, marker_mm: float) -> dict[int, np.ndarray]:
    """A marker layout file (``fabscan.marker-layout/1``, JSON or TOML): marker id -> corners (4,3) mm.

    Each entry of ``markers`` is ``{"id": 3, "corners_mm": [[x, y, z] x 4]}`` (OpenCV's corner order) or,
    for a marker lying flat, ``{"id": 3, "centre_mm": [x, y], "angle_deg": 0, "z_mm": 0}``
    (:func:`flat_marker_corners`). ``marker_mm`` in the file, if there, must agree with the target's.
    """
    from calib.fileformat import check_format, read_text

    path = Path(path)
    text = read_text(path)
    try:
        if path.suffix.lower() == ".toml":
            import tomllib

            doc = tomllib.loads(text)
        else:
            doc = json.loads(text)
    except ValueError as e:
        raise FormatError(f"{path}: not a valid marker layout file ({e})") from None
    if not isinstance(doc, dict):
        raise FormatError(f"{path}: a marker layout must be an object with 'format' and 'markers'")
    check_format(doc, path, LAYOUT_FORMAT, 1)
    from calib.validate import check_number, check_vector, show

    if "marker_mm" in doc:
        size = check_number(doc["marker_mm"], path, "marker_mm", positive=True)
        if abs(size - marker_mm) > 1e-6 * marker_mm:
            raise FormatError(f"{path}: its markers are {doc['marker_mm']} mm, the target's {marker_mm:g} mm")
    entries = doc.get("markers")
    if not isinstance(entries, list) or not entries:
        raise FormatError(f"{path}: has no 'markers' list")
    out: dict[int, np.ndarray] = {}
    for k, e in enumerate(entries):
        where = f"markers[{k}]"
        if not isinstance(e, dict) or "id" not in e or not ("corners_mm" in e or "centre_mm" in e):
            raise FormatError(f"{path}: {where} = {show(e)}: needs 'id' and 'corners_mm' (4 x [x, y, z]) or "
                              "'centre_mm' ([x, y]) with 'angle_deg'")
        mid = e["id"]
        if isinstance(mid, bool) or not isinstance(mid, int) or mid < 0:
            raise FormatError(f"{path}: {where}.id = {show(mid)}: must be an integer >= 0")
        if "corners_mm" in e:
            rows = e["corners_mm"]
            if not isinstance(rows, list) or len(rows) != 4:
                raise FormatError(f"{path}: {where}.corners_mm = {show(rows)}: must be 4 corners [x, y, z]")
            c = np.array([check_vector(r, 3, path, f"{where}.corners_mm[{i}]") for i, r in enumerate(rows)])
        else:
            centre = check_vector(e["centre_mm"], 2, path, f"{where}.centre_mm")
            angle = check_number(e.get("angle_deg", 0.0), path, f"{where}.angle_deg")
            z = check_number(e.get("z_mm", 0.0), path, f"{where}.z_mm")
            c = flat_marker_corners(centre, angle, marker_mm, z)
        if mid in out:
            raise FormatError(f"{path}: marker id {mid} is listed twice")
        out[mid] = c
    return out


def layout_document(corners: dict[int, np.ndarray], board: BoardSpec, frame: str) -> dict[str, Any]:
    """A ``fabscan.marker-layout/1`` document for ``corners`` (id -> (4,3) mm) in ``frame`` (words)."""
    return {
        "format": f"{LAYOUT_FORMAT}/1",
        "dictionary": board.dictionary,
        "marker_mm": board.marker_mm,
        "frame": frame,
        "markers": [{"id": int(i), "corners_mm": np.asarray(c).tolist()} for i, c in sorted(corners.items())],
    }


def marker_cells(dictionary: str, marker_id: int) -> np.ndarray:
    """The printed marker as cells (n,n) uint8, 1 white and 0 black, its one-cell black border included."""
    d = marker_dictionary(dictionary)
    n = int(d.markerSize) + 2
    img = cv2.aruco.generateImageMarker(d, int(marker_id), n, borderBits=1)
    return (img > 127).astype(np.uint8)


REFINEMENTS = {"edges": cv2.aruco.CORNER_REFINE_CONTOUR, "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
               "contour": cv2.aruco.CORNER_REFINE_CONTOUR, "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
               "none": cv2.aruco.CORNER_REFINE_NONE}
"""Corner refinements: ``edges`` (the default: OpenCV's contour refinement, then :func:`refine_corners_by_edges`)
or one of OpenCV's own. On rendered 640x480 markers (30 mm, 270-390 mm away, seen 25-36 degrees from the
table; 148 markers of a full turn) the corners' error against the truth is, RMS per axis:
edges 0.04 px (max 0.16), OpenCV's subpix 0.32 / 0.20 px (max 2.6), contour 0.66 / 0.55, none 0.68 / 0.61,
apriltag 0.46 (a +0.45 px offset in x and y)."""


def refine_corners_by_edges(grey: np.ndarray, corners: np.ndarray, cells: int, samples: int = 24,
                            passes: int = 3, model: mrcal.cameramodel | None = None) -> np.ndarray | None:
    """A marker's outer corners (4,2) px, as the intersections of its four sides, each fitted to sub-pixel
    edge points; or None where a side shows no clear edge.

    A corner where a black square meets its white margin is an L-corner: saddle-point refiners
    (cornerSubPix) pull it along the diagonal by a blur- and perspective-dependent amount, 0.2-0.3 px
    on rendered 640x480 markers. A straight edge under a symmetric blur keeps its place, so along each
    side the image is sampled across the edge (bilinear, 0.2 px apart, no further than ~0.4 of a
    cell so that the marker's inner cells stay out of reach), the edge is put where the profile
    crosses halfway between its black and its white end (a derivative's peak is no good on bilinear
    samples: the derivative is flat over each pixel), and a line is fitted to those points (total
    least squares); ``passes`` times, each pass sampling about the last one's sides (the
    detector's corners may be off by more than the sampling reaches). ``cells`` is the marker's width in
    cells, border included.

    With the camera ``model`` the sides are fitted as straight lines where they are straight: in the
    undistorted (normalised) image, the corners projected back through the lens. Without it a side
    curved by the lens is fitted by its chord: on the simulated C270-like lens (k1 = 0.07) that tilted
    the turntable axis fitted from a full turn by 0.0014° at either image size.
    """
    c0 = np.asarray(corners, float).reshape(4, 2)
    img = grey.astype(np.float32)
    lens = None if model is None else model.intrinsics()
    c = c0
    for _ in range(passes):
        c = _edge_pass(img, c, cells, samples, lens)
        if c is None or np.max(np.linalg.norm(c - c0, axis=1)) > 3.0:  # far from the detection: not to be trusted
            return None
    return c


def _edge_pass(img: np.ndarray, c: np.ndarray, cells: int, samples: int, lens=None) -> np.ndarray | None:
    lines = []
    for i in range(4):
        p0, p1 = c[i], c[(i + 1) % 4]
        d = p1 - p0
        length = np.linalg.norm(d)
        if length < 4:
            return None
        d /= length
        nrm = np.array([d[1], -d[0]])
        # the cell size across this side: the neighbouring sides' lengths over the cells
        across = 0.5 * (np.linalg.norm(c[(i + 2) % 4] - p1) + np.linalg.norm(c[(i + 3) % 4] - p0)) / cells
        reach = float(np.clip(0.42 * across, 1.2, 6.0))
        offs = np.arange(-reach, reach + 1e-9, 0.2)
        t = np.linspace(0.15, 0.85, samples)
        base = p0 + np.outer(t * length, d)  # (S,2)
        pts = base[:, None, :] + offs[None, :, None] * nrm  # (S,O,2)
        prof = cv2.remap(img, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
        # the edge where the profile crosses halfway between the black (inside) and the white (outside:
        # the normal points out of the marker, OpenCV's corners going clockwise in the image)
        q = max(2, len(offs) // 5)
        dark, bright = prof[:, :q].mean(axis=1), prof[:, -q:].mean(axis=1)
        level = 0.5 * (dark + bright)
        above = prof >= level[:, None]
        cross = above[:, 1:] & ~above[:, :-1]  # (S, O-1): rising through the level between j and j+1
        centre = len(offs) // 2
        dist = np.where(cross, np.abs(np.arange(len(offs) - 1) + 0.5 - centre), np.inf)
        j = np.argmin(dist, axis=1)
        rows = np.arange(len(j))
        lo_v, hi_v = prof[rows, j], prof[rows, j + 1]
        frac = (level - lo_v) / np.where(hi_v > lo_v, hi_v - lo_v, 1.0)
        contrast = bright - dark
        strong = np.isfinite(dist[rows, j]) & (contrast > 0.3 * np.max(contrast)) & (contrast > 8)
        if strong.sum() < max(4, samples // 3):
            return None
        edge = base + ((offs[j] + np.clip(frac, 0, 1) * (offs[1] - offs[0]))[:, None]) * nrm
        edge = edge[strong]
        if lens is not None:
            v = mrcal.unproject(edge, *lens)
            edge = v[:, :2] / v[:, 2:3]
        m = edge.mean(axis=0)
        _, _, vt = np.linalg.svd(edge - m)
        lines.append((m, vt[0]))  # a point on the side and its direction
    out = np.empty((4, 2))
    for i in range(4):
        (m0, u0), (m1, u1) = lines[(i - 1) % 4], lines[i]  # corner i joins side i-1 and side i
        A = np.column_stack([u0, -u1])
        if abs(np.linalg.det(A)) < 1e-6:
            return None
        s_, _ = np.linalg.solve(A, m1 - m0)
        out[i] = m0 + s_ * u0
    if lens is not None:
        out = mrcal.project(np.column_stack([out, np.ones(4)]), *lens)
    return out


def detect_markers(grey: np.ndarray, board: BoardSpec, path: str = "", refine: str = "edges",
                   model: mrcal.cameramodel | None = None) -> Detection:
    """The target's markers in a grey image (H,W) uint8: corners (4N,2) px (centre-of-pixel convention)
    with point ids ``4·id + corner``; markers not in the target's ``ids`` (or layout) are left out, and so
    is any id seen twice in one image (two prints of one id cannot be told apart). None found: a
    Detection with ``error``. ``refine``: the corner refinement (:data:`REFINEMENTS`); with the camera
    ``model`` the ``edges`` refinement fits the sides in the undistorted image (see
    :func:`refine_corners_by_edges`)."""
    size = (grey.shape[1], grey.shape[0])
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = REFINEMENTS[refine]
    if refine == "subpix":
        params.cornerRefinementWinSize = max(3, int(round(grey.shape[1] / 240)))
        params.cornerRefinementMaxIterations = 50
        params.cornerRefinementMinAccuracy = 0.01
    dictionary = marker_dictionary(board.dictionary)
    cells = int(dictionary.markerSize) + 2
    detector = cv2.aruco.ArucoDetector(dictionary, params)
    corners, ids, _ = detector.detectMarkers(grey)
    allowed = set(board.ids) if board.ids is not None else None
    if board.layout:
        allowed = set(board.marker_corners()) if allowed is None else allowed & set(board.marker_corners())
    pts, pids = [], []
    if ids is not None:
        ids = ids.ravel().astype(int)
        uniq, counts = np.unique(ids, return_counts=True)
        twice = set(uniq[counts > 1].tolist())
        for c, i in sorted(zip(corners, ids), key=lambda ci: ci[1]):
            if i in twice or (allowed is not None and i not in allowed):
                continue
            c = np.asarray(c, float).reshape(4, 2)
            if refine == "edges":
                # a marker whose sides show no clear edge (no white margin, a shadow) keeps OpenCV's corners
                refined = refine_corners_by_edges(grey, c, cells, model=model)
                c = c if refined is None else refined
            pts.append(c)
            pids.append(4 * i + np.arange(4))
    if not pts:
        return Detection(path, size, np.zeros((0, 2)), np.zeros(0, int), f"aruco+{refine}", f"no {board.label} found")
    return Detection(path, size, np.concatenate(pts), np.concatenate(pids), f"aruco+{refine}")
