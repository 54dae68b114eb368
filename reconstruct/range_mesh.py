"""Meshing a turntable scan on its own range grid: measured vertices stay measured points.

Frame and units: the turntable frame at step 0, mm (origin where the rotation axis meets the table
surface, z up the axis; the object stands on the plane ``table_z_mm``).

A turntable line-laser scan is structured. Each laser frame gives *profiles*: the stripe's points in
order (a frame's stripe may come in several pieces, ``PointCloud.segment``: one measured per image row,
another, e.g. a top cap seen at a grazing angle, per image column; each in its stored order). Frames of one laser at one laser position and consecutive turntable
steps are neighbouring columns of one *range grid* (per laser and laser step: turntable step x position
along the profile); a scan of a whole turn wraps, the last step neighbouring the first. Range scanners
have meshed that grid directly since Turk & Levoy's zippering; an implicit surface (Poisson) is kept for
where the scan saw nothing (``--mesher poisson`` for the whole surface).

:func:`mesh_range_grid` does, in order (docs/meshing.md has the reasons and the measurements):

1. **columns**: each point's grid (laser, laser step) and column (its frame's turntable step in a turn);
2. **one layer where the scan measured twice**: frames a whole turn apart are merged row by row; points
   of another grid, or of the same grid turned the other way round (:func:`_grid_orientation`: a top cap
   through the axis is crossed twice by every profile), that lie on the same surface are merged by
   1/sigma² weights into the better measurement (the grid turned the right way, then the smaller sigma),
   which keeps its place; the others are dropped;
3. **profiles split into runs** where neighbouring samples must not be joined: where the grid turns over,
   more than ``MAX_MISSING`` samples missing (a laser shadow, a dark patch), a chord within
   ``DEPTH_EDGE_DEG`` of the camera's ray (a depth edge), more than ``ALONG_SPACINGS`` local spacings
   apart, a fold (``FOLD_COS``), or a spike (``SPIKE_SIGMAS``);
4. **ladders** between the overlapping runs of neighbouring columns (points within ``ACROSS_GAPS`` grid
   spacings: the stripe gap, step angle x distance from the axis, or the row spacing where larger), each
   step advancing the run that lags (nearest neighbours), else the shorter diagonal; a triangle is kept
   only when its rungs are within those limits, it faces the way its points' normals do (``NORMAL_COS``)
   and the camera does not see it edge-on (``GRAZING_COS``): no triangle bridges a depth step;
5. **clean-up**: faces on edges claimed more than twice (or twice in one direction) and around pinched
   vertices go; pieces whose rims run side by side are zipped by a ladder between the rims; the largest
   piece is kept (the area left out is reported);
6. **holes closed inside their rims** (:func:`close_holes`): a patch triangulated in the rim's own plane
   (gpytoolbox's CDT of its projection), the plane itself where the rim is planar (within 2 sigma), else
   the membrane (harmonic) over the rim, faired (thin plate holding the ring of mesh around the rim)
   where the rim clearly curves; a rim no plane sees simply is laid out on a circle (``disk``); never
   below the table. The bottom is one such hole: closed at the object's measured lowest rim, on the table
   plane only where that rim lies on it, never by extruding the side down to the table (``reconstruct``
   ends the profiles on the rims this takes for the object's edges, :func:`edge_rim_points`, at the row
   where their stripe's light falls to half, a point fractional in both image coordinates:
   :func:`reconstruct.laser_line.stripe_ends`, and meshes again, so those rims lie on the edge of the lit
   surface);
7. ``smooth``: optionally, each measured vertex moves along its normal towards its neighbours by at most
   its own sigma (off by default: it shrinks curved surfaces more than it removes noise);
8. the result is checked (:func:`reconstruct.mesh.check_mesh`) and returned with its measured and filled
   areas; per-vertex colours are the points' colours (a patch vertex takes its nearest rim vertex's).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numba as nb
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from calib.errors import FabScanError
from reconstruct.mesh import MeshCheck, check_mesh
from reconstruct.pointcloud import PointCloud

__all__ = [
    "RangeMesh",
    "GridColumns",
    "grid_columns",
    "mesh_range_grid",
    "close_holes",
    "boundary_loops",
    "edge_rim_points",
]

MIN_POINTS = 100
MAX_MISSING = 3
"""Samples (image rows, or columns for a column-wise segment) that may be missing between two joined
neighbours of a profile; more is a gap (a laser shadow, a dark or unlit patch)."""
DEPTH_EDGE_DEG = 10.0
"""A profile's chord within this angle of the camera's ray is a depth edge: the surface would be seen at
more than 80 degrees from its normal, where the two samples are rather on two surfaces, one behind the other."""
ACROSS_GAPS = 4.0
"""Neighbouring columns' points are joined when within this many local grid spacings (the stripe gap,
step angle x distance from the axis, or the row spacing if larger) plus 3 sigma."""
ALONG_SPACINGS = 4.0
"""A profile's neighbours are split when farther apart than this many of the grid's median row spacings
(per sample step), whatever their direction."""
FOLD_COS = -0.3
"""A profile is split between neighbours whose normals are more than ~107 degrees apart (a fold: the
profile runs onto the back of a thin sheet); a sharp 90-degree edge stays joined."""
NORMAL_COS = 0.3
"""A triangle is kept only when its normal is within ~72 degrees of each of its points' normals (a sharp
90-degree edge meets its triangles at ~45 degrees; a triangle bridging a depth step is near 90)."""
GRAZING_COS = 0.1
"""A triangle the camera would see within ~6 degrees of edge-on is dropped (a bridge over a depth step)."""
SLIVER_RATIO = 0.2
"""A triangle no longer than two grid spacings whose smallest height is below this share of its longest
edge is a sliver between neighbouring samples: its normal says nothing, so the normal and edge-on tests
leave it alone (its edges are still limited)."""
OVERLAP_SIGMAS = 3.0
"""Points of other columns within this many sigma along the normal (and the grid spacing across) are the
same surface, measured twice."""
FAIR_SHARE = 0.02
"""A patch is faired (thin plate continuing the surface round its rim) only where its rim departs from its
plane by more than this share of its size (RMS over the largest distance from its centre): a rim that
is nearly flat, like the edge of a cap or a base, is an edge of the object, not a curve to continue."""
MAX_PATCH_TRIANGLES = 20_000
"""A hole's patch has interior vertices at about the rim's spacing, but no more than this many triangles."""
PLANAR_SIGMAS = 2.0
"""A hole's rim is planar when its points' RMS distance from their plane is within this many sigma."""


# ---------------------------------------------------------------- the grid


@dataclass(frozen=True)
class GridColumns:
    """Where each point sits in the scan's range grids.

    grid:     (N,) int, the point's range grid (one per laser and laser step), 0..n_grids-1.
    column:   (N,) int, its column in that grid (0..columns[grid]-1, by turntable step within a turn).
    columns:  (G,) int, columns per grid; wraps: (G,) bool, the last column neighbours the first (a whole
              turn); step_rad: (G,) float, the grid's typical step angle, rad; keys: (G,2) int, the grid's
              (laser, laser step).
    """

    grid: np.ndarray
    column: np.ndarray
    columns: np.ndarray
    wraps: np.ndarray
    step_rad: np.ndarray
    keys: np.ndarray


def grid_columns(point_frame: np.ndarray, point_laser: np.ndarray, frame_turntable_step: np.ndarray,
                 steps_per_revolution: int, frame_laser_step: np.ndarray | None = None) -> GridColumns:
    """Each point's range grid (laser, laser step) and column (turntable step within a turn).

    point_frame, point_laser: (N,) int, the capture frame and laser of each point; frame_turntable_step:
    (F,) int microsteps of every capture frame; frame_laser_step: (F,) int, or None for a fixed laser.
    A grid wraps when its steps cover the whole turn (the gap from the last step round to the first is at
    most 1.5 typical steps). Steps a whole turn apart fall into one column.
    """
    fr = np.asarray(point_frame, dtype=np.int64)
    las = np.asarray(point_laser, dtype=np.int64)
    fts = np.asarray(frame_turntable_step, dtype=np.int64)
    fls = np.zeros_like(fts) if frame_laser_step is None else np.asarray(frame_laser_step, dtype=np.int64)
    spr = int(steps_per_revolution)
    if spr <= 0:
        raise FabScanError(f"steps per revolution must be positive, got {spr}")
    lk = las * (int(np.abs(fls).max(initial=0)) * 2 + 1) + fls[fr]  # one int key per (laser, laser step)
    uk, first, grid = np.unique(lk, return_index=True, return_inverse=True)
    keys = np.c_[las[first], fls[fr][first]]
    grid = grid.reshape(-1)
    step = np.mod(fts[fr], spr)
    column = np.empty(len(fr), np.int64)
    n_cols, wraps, step_rad = [], [], []
    for g in range(len(keys)):
        m = grid == g
        uniq, inv = np.unique(step[m], return_inverse=True)
        column[m] = inv.reshape(-1)
        n_cols.append(len(uniq))
        if len(uniq) < 2:
            wraps.append(False)
            step_rad.append(2 * math.pi / spr)
            continue
        typical = float(np.median(np.diff(uniq)))
        wraps.append(bool(spr - (uniq[-1] - uniq[0]) <= 1.5 * typical and len(uniq) > 2))
        step_rad.append(2 * math.pi * typical / spr)
    return GridColumns(grid, column, np.array(n_cols, np.int64), np.array(wraps, bool),
                       np.array(step_rad, float), keys.astype(np.int64))


# ---------------------------------------------------------------- compiled inner loops


@nb.njit(cache=True)
def _zipper(a: np.ndarray, b: np.ndarray, P: np.ndarray, i0: int, i1: int, j0: int, j1: int,
            near_a: np.ndarray, near_b: np.ndarray, out: np.ndarray, n: int) -> int:  # pragma: no cover - compiled
    """Greedy ladder between runs a[i0..i1] and b[j0..j1] (vertex indices into P): from the rung
    (a[i0], b[j0]) to (a[i1], b[j1]). Each step advances the run whose next point belongs at or behind
    the other's current point (near_a[i]: the index in b nearest to a[i], near_b[j]: in a nearest to b[j],
    -1 unknown), else the one giving the shorter new diagonal; so a stray point in one run does not hold
    the other back. Writes triangles (a_i, a_i+1, b_j) / (a_i, b_j+1, b_j) into out from row n; returns
    the new row count."""
    i, j = i0, j0
    while i < i1 or j < j1:
        if i == i1:
            adv_a = False
        elif j == j1:
            adv_a = True
        elif near_b[j + 1] >= 0 and near_b[j + 1] <= i and not (near_a[i + 1] >= 0 and near_a[i + 1] <= j):
            adv_a = False
        elif near_a[i + 1] >= 0 and near_a[i + 1] <= j and not (near_b[j + 1] >= 0 and near_b[j + 1] <= i):
            adv_a = True
        else:
            pa = P[a[i + 1]]
            pb = P[b[j]]
            da = (pa[0] - pb[0]) ** 2 + (pa[1] - pb[1]) ** 2 + (pa[2] - pb[2]) ** 2
            pa = P[a[i]]
            pb = P[b[j + 1]]
            db = (pa[0] - pb[0]) ** 2 + (pa[1] - pb[1]) ** 2 + (pa[2] - pb[2]) ** 2
            adv_a = da <= db
        if adv_a:
            out[n, 0] = a[i]
            out[n, 1] = a[i + 1]
            out[n, 2] = b[j]
            i += 1
        else:
            out[n, 0] = a[i]
            out[n, 1] = b[j + 1]
            out[n, 2] = b[j]
            j += 1
        n += 1
    return n


@nb.njit(cache=True)
def _segments_cross(Q: np.ndarray) -> bool:  # pragma: no cover - compiled
    """Whether a closed 2-D polygon (K,2) crosses itself (non-adjacent edges intersect)."""
    k = Q.shape[0]
    for i in range(k):
        ax, ay = Q[i, 0], Q[i, 1]
        bx, by = Q[(i + 1) % k, 0], Q[(i + 1) % k, 1]
        minx, maxx = min(ax, bx), max(ax, bx)
        miny, maxy = min(ay, by), max(ay, by)
        for j in range(i + 2, k):
            if i == 0 and j == k - 1:
                continue
            cx, cy = Q[j, 0], Q[j, 1]
            dx, dy = Q[(j + 1) % k, 0], Q[(j + 1) % k, 1]
            if max(cx, dx) < minx or min(cx, dx) > maxx or max(cy, dy) < miny or min(cy, dy) > maxy:
                continue
            d1 = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
            d2 = (bx - ax) * (dy - ay) - (by - ay) * (dx - ax)
            d3 = (dx - cx) * (ay - cy) - (dy - cy) * (ax - cx)
            d4 = (dx - cx) * (by - cy) - (dy - cy) * (bx - cx)
            if ((d1 > 0) != (d2 > 0)) and ((d3 > 0) != (d4 > 0)) and d1 != 0 and d2 != 0 and d3 != 0 and d4 != 0:
                return True
            if d1 == 0 and d2 == 0:  # collinear overlapping edges
                return True
    return False


# ---------------------------------------------------------------- the result


@dataclass(frozen=True)
class RangeMesh:
    """A meshed range grid: vertices (V,3) float64 mm and faces (F,3) int64 (turntable frame), wound
    outward, and what is known about them.

    check:       :class:`reconstruct.mesh.MeshCheck` of the closed mesh (None: ``measured_only``).
    point_index: (V,) int, the cloud point each vertex is (-1 for a vertex a hole patch added).
    filled:      (F,) bool, the face belongs to a hole patch (not measured).
    colors:      (V,3) uint8 RGB per vertex, or None (the cloud had no colours).
    measured_area_mm2, filled_area_mm2: area of the measured and of the patched faces.
    dropped_area_mm2: measured area left out because it was not connected to the main piece.
    holes:       one dict per closed hole (rim vertices, area, planar, patch kind, on the table, ...), the
                 largest first.
    counts:      how many points and triangles each stage kept or dropped; seconds: per stage.
    """

    vertices: np.ndarray
    faces: np.ndarray
    check: MeshCheck | None
    point_index: np.ndarray
    filled: np.ndarray
    colors: np.ndarray | None
    measured_area_mm2: float
    filled_area_mm2: float
    dropped_area_mm2: float
    holes: list[dict]
    counts: dict[str, int]
    seconds: dict[str, float] = field(default_factory=dict)

    @property
    def filled_fraction(self) -> float:
        """Share of the mesh's area that no measurement covers (the hole patches)."""
        total = self.measured_area_mm2 + self.filled_area_mm2
        return self.filled_area_mm2 / total if total > 0 else 0.0

    @property
    def bottom(self) -> dict | None:
        """The hole closed as the bottom (the lowest large rim), or None."""
        for h in self.holes:
            if h.get("bottom"):
                return h
        return None


# ---------------------------------------------------------------- helpers


def _face_normals(P: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (F,3) and areas (F,) of triangles."""
    c = np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]])
    a = np.linalg.norm(c, axis=1)
    return c / np.maximum(a, 1e-300)[:, None], 0.5 * a


def _area(P: np.ndarray, F: np.ndarray) -> float:
    return float(_face_normals(P, F)[1].sum()) if len(F) else 0.0


def _edges(F: np.ndarray) -> np.ndarray:
    """Directed edges (3F,2) of faces, face f's edges at rows 3f..3f+2."""
    return F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)


def _key(e: np.ndarray, n: int) -> np.ndarray:
    return e[:, 0].astype(np.int64) * n + e[:, 1]


def _remove_nonmanifold(F: np.ndarray, n_vertices: int, quality: np.ndarray) -> np.ndarray:
    """Faces so that every edge has at most two faces, used once in each direction: where more claim an
    edge, the ones with the lower ``quality`` (F,) go. Returns a bool mask over F."""
    keep = np.ones(len(F), bool)
    for _ in range(10):
        idx = np.flatnonzero(keep)
        e = _edges(F[idx])
        fid = np.repeat(idx, 3)
        k = _key(e, n_vertices)
        ku = _key(np.sort(e, axis=1), n_vertices)
        # the edges in conflict, found by plain sorts; only their faces are ranked by quality
        ks = np.sort(k)
        dk = ks[1:][ks[1:] == ks[:-1]]
        kus = np.sort(ku)
        over = kus[2:][kus[2:] == kus[:-2]]
        if len(dk) == 0 and len(over) == 0:
            break
        bad = []
        if len(dk):
            hit = np.flatnonzero(_member(k, np.unique(dk)))
            order = hit[np.lexsort((-quality[fid[hit]], k[hit]))]
            ko = k[order]
            bad.append(fid[order][np.r_[False, ko[1:] == ko[:-1]]])  # all but the best per directed edge
        if len(over):
            hit = np.flatnonzero(_member(ku, np.unique(over)))
            order = hit[np.lexsort((-quality[fid[hit]], ku[hit]))]
            ko = ku[order]
            starts = np.r_[0, np.flatnonzero(ko[1:] != ko[:-1]) + 1]
            rank = np.arange(len(ko)) - np.repeat(starts, np.diff(np.r_[starts, len(ko)]))
            bad.append(fid[order][rank >= 2])  # all but the best two per undirected edge
        keep[np.unique(np.concatenate(bad))] = False
    return keep


def _boundary_halfedges(F: np.ndarray, n_vertices: int) -> np.ndarray:
    """Directed edges (B,2) of an edge-manifold F that no other face shares: the rims of holes, face on
    their left. (Sorted undirected keys: an edge seen once is a rim edge.)"""
    e = _edges(F)
    k = _key(np.sort(e, axis=1), n_vertices)
    order = np.argsort(k, kind="stable")
    ks = k[order]
    single = np.ones(len(ks), bool)
    dup = ks[1:] == ks[:-1]
    single[1:] &= ~dup
    single[:-1] &= ~dup
    return e[order[single]]


def _remove_pinches(F: np.ndarray, n_vertices: int) -> np.ndarray:
    """Mask over F without the faces around pinched vertices (where two holes or two fans touch: more than
    one rim leaves the vertex), repeated until none is left."""
    keep = np.ones(len(F), bool)
    for _ in range(20):
        b = _boundary_halfedges(F[keep], n_vertices)
        out_deg = np.bincount(b[:, 0], minlength=n_vertices)
        pinched = np.flatnonzero(out_deg > 1)
        if len(pinched) == 0:
            break
        touch = np.isin(F, pinched).any(axis=1) & keep
        keep &= ~touch
    return keep


def _largest_piece(F: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, float]:
    """Mask over F of the connected piece (faces sharing edges) with the largest area; and the area of the rest."""
    if len(F) == 0:
        return np.zeros(0, bool), 0.0
    e = np.sort(_edges(F), axis=1)
    k = _key(e, len(P))
    fid = np.repeat(np.arange(len(F)), 3)
    order = np.argsort(k, kind="stable")
    ks = k[order]
    same = np.flatnonzero(ks[1:] == ks[:-1])
    a, b = fid[order][same], fid[order][same + 1]
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(len(F), len(F)))
    _, labels = connected_components(graph, directed=False)
    area = _face_normals(P, F)[1]
    per = np.bincount(labels, weights=area)
    best = int(np.argmax(per))
    return labels == best, float(per.sum() - per[best])


def boundary_loops(faces: np.ndarray, n_vertices: int) -> list[np.ndarray]:
    """The boundary loops of an edge-manifold mesh without pinched vertices, each (K,) vertex indices in
    the order the mesh's rim runs (faces on the left). faces (F,3)."""
    b = _boundary_halfedges(np.asarray(faces, np.int64), n_vertices)
    if len(b) == 0:
        return []
    nxt = np.full(n_vertices, -1, np.int64)
    nxt[b[:, 0]] = b[:, 1]
    seen = np.zeros(n_vertices, bool)
    loops = []
    for start in b[:, 0]:
        if seen[start]:
            continue
        loop = []
        v = start
        while v >= 0 and not seen[v]:
            seen[v] = True
            loop.append(v)
            v = nxt[v]
        if v == start and len(loop) >= 3:
            loops.append(np.array(loop, np.int64))
    return loops


# ---------------------------------------------------------------- hole patches


def _plane(X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centroid (3,), unit normal (3,) and in-plane basis (2,3) of the best-fitting plane of points X."""
    c = X.mean(axis=0)
    _, _, vt = np.linalg.svd(X - c, full_matrices=False)
    return c, vt[2], vt[:2]


def _harmonic(V2: np.ndarray, F2: np.ndarray, fixed: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Values (n,k) at the free vertices of a 2-D triangulation that make them harmonic (cotangent
    Laplacian of the flat patch), the first ``len(fixed)`` vertices held at ``values``."""
    import warnings

    from scipy.sparse.linalg import spsolve

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import gpytoolbox

    n = len(V2)
    k = len(fixed)
    L = gpytoolbox.cotangent_laplacian(np.c_[V2, np.zeros(n)], F2).tocsr()
    free = np.arange(k, n)
    A = L[free][:, free]
    B = L[free][:, np.arange(k)]
    rhs = -(B @ values)
    sol = spsolve(A.tocsc(), rhs)
    return np.asarray(sol).reshape(len(free), -1)


def _patch(X: np.ndarray, sigma: float, spacing: float, table_z: float | None,
           ) -> tuple[np.ndarray, np.ndarray, dict]:
    """A patch closing the hole whose rim is X (K,3), in the order the mesh's rim runs.

    Returns the new interior vertices (M,3), the patch's faces (T,3) indexing [rim 0..K-1, then the new
    vertices], and a description. The faces run against the rim (so they join the mesh consistently).
    """
    K = len(X)
    rim = X[::-1]  # the patch walks the rim the other way
    info: dict = {"rim_vertices": K}
    if K == 3:
        info.update(kind="triangle", planar=True)
        return np.zeros((0, 3)), np.array([[2, 1, 0]], np.int64), info
    if K == 4:  # two triangles over the shorter diagonal, against the rim
        info.update(kind="quad", planar=True)
        if np.linalg.norm(X[0] - X[2]) <= np.linalg.norm(X[1] - X[3]):
            return np.zeros((0, 3)), np.array([[2, 1, 0], [0, 3, 2]], np.int64), info
        return np.zeros((0, 3)), np.array([[3, 2, 1], [1, 0, 3]], np.int64), info
    c, n, basis = _plane(rim)
    dist = (rim - c) @ n
    rms = float(np.sqrt(np.mean(dist**2)))
    planar = rms <= PLANAR_SIGMAS * max(sigma, 1e-6)
    info.update(rim_rms_from_plane_mm=rms, planar=bool(planar))
    tries = [basis]
    if abs(n[2]) > 0.5:  # a bottom or a top: the horizontal projection is the natural one too
        tries.append(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    for bs in tries:
        Q = (rim - c) @ bs.T
        signed = 0.5 * np.sum(Q[:, 0] * np.roll(Q[:, 1], -1) - np.roll(Q[:, 0], -1) * Q[:, 1])
        if signed < 0:
            bs = bs[::-1].copy()
            Q = Q[:, ::-1].copy()
        if len(np.unique(np.round(Q / 1e-9), axis=0)) < K or _segments_cross(np.ascontiguousarray(Q)):
            continue
        try:
            V2, F2 = _cdt(Q, spacing * (2.0 if planar else 1.0))
        except Exception:  # CDT refuses a degenerate polygon: try the next projection or the fan
            continue
        M = len(V2) - K
        if M == 0:
            inner = np.zeros((0, 3))
        elif planar:
            # the rim's own plane: the interior lies in it (reached along this projection's direction)
            inner = c + V2[K:, :1] * bs[0] + V2[K:, 1:2] * bs[1]
            d = np.cross(bs[0], bs[1])
            inner -= (((inner - c) @ n) / (d @ n))[:, None] * d
        else:
            inner = _harmonic(V2, F2, np.arange(K), rim)
        if table_z is not None and len(inner):
            inner[:, 2] = np.maximum(inner[:, 2], table_z)
        F = F2.astype(np.int64)
        F = np.where(F < K, K - 1 - F, F)  # rim indices back to the mesh's rim order
        info.update(kind="plane" if planar else "membrane", interior_vertices=int(M))
        return inner, F, info
    # no simple projection: the rim laid out on a circle by its arc length (always a simple polygon), a
    # triangulation of that disk, and the membrane over it in 3-D
    seg = np.linalg.norm(np.diff(np.r_[rim, rim[:1]], axis=0), axis=1)
    u = 2 * math.pi * np.r_[0.0, np.cumsum(seg)[:-1]] / max(seg.sum(), 1e-12)
    Q = (seg.sum() / (2 * math.pi)) * np.c_[np.cos(u), np.sin(u)]
    try:
        V2, F2 = _cdt(Q, spacing)
    except Exception:  # even a circle failed (coincident rim points): a fan from the rim's centroid
        info.update(kind="fan", interior_vertices=1)
        F = np.c_[np.arange(K), np.full(K, K), np.roll(np.arange(K), -1)]  # (k, centre, k+1): against the rim
        return X.mean(axis=0, keepdims=True), F.astype(np.int64), info
    inner = _harmonic(V2, F2, np.arange(K), rim) if len(V2) > K else np.zeros((0, 3))
    if table_z is not None and len(inner):
        inner[:, 2] = np.maximum(inner[:, 2], table_z)
    F = np.where(F2 < K, K - 1 - F2, F2).astype(np.int64)
    info.update(kind="disk", interior_vertices=int(len(V2) - K))
    return inner, F, info


def _cdt(Q: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Constrained Delaunay triangulation (gpytoolbox's CDT) of a simple CCW polygon (K,2), interior
    vertices at about ``spacing``, the boundary kept as given (first K output vertices)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import gpytoolbox

    K = len(Q)
    E = np.c_[np.arange(K), np.roll(np.arange(K), -1)]
    area = abs(0.5 * np.sum(Q[:, 0] * np.roll(Q[:, 1], -1) - np.roll(Q[:, 0], -1) * Q[:, 1]))
    a = max(0.5 * spacing**2, area / MAX_PATCH_TRIANGLES)
    V2, F2 = gpytoolbox.triangulate_polygon(Q, E, a=a, steiner=False)
    V2 = np.asarray(V2, float)
    F2 = np.asarray(F2, np.int64)
    if len(V2) < K or not np.allclose(V2[:K], Q):
        raise FabScanError("the hole's triangulation moved its rim")
    return V2, F2


def _fair(V: np.ndarray, F: np.ndarray, loop: np.ndarray, inner: np.ndarray, pf: np.ndarray) -> np.ndarray | None:
    """The patch's interior vertices (M,3) that minimise the thin-plate (biharmonic) energy of the patch
    together with the ring of mesh faces around its rim, the rim and that ring held: the patch leaves
    the rim along the surrounding surface instead of flat across it. None when the solve fails or
    strays (a vertex farther from the rim's centroid than the rim's own extent)."""
    import warnings

    from scipy.sparse import diags
    from scipy.sparse.linalg import spsolve

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import gpytoolbox

    K, M = len(loop), len(inner)
    touch = np.isin(F, loop).any(axis=1)
    ring_f = F[touch]
    ring_v = np.setdiff1d(np.unique(ring_f), loop)
    local = np.full(len(V), -1, np.int64)
    local[loop] = np.arange(K)
    local[ring_v] = K + M + np.arange(len(ring_v))
    X = np.concatenate([V[loop], inner, V[ring_v]])
    Fc = np.concatenate([pf, local[ring_f]])
    try:
        L = gpytoolbox.cotangent_laplacian(X, Fc).tocsr()
        mass = gpytoolbox.massmatrix(X, Fc, type="voronoi").diagonal()
        Q = (L.T @ diags(1.0 / np.maximum(mass, 1e-12)) @ L).tocsr()
        free = np.arange(K, K + M)
        fixed = np.r_[np.arange(K), np.arange(K + M, len(X))]
        sol = spsolve(Q[free][:, free].tocsc(), -(Q[free][:, fixed] @ X[fixed]))
    except Exception:  # a degenerate ring: keep the membrane
        return None
    sol = np.asarray(sol).reshape(M, 3)
    c = V[loop].mean(axis=0)
    extent = float(np.linalg.norm(V[loop] - c, axis=1).max())
    if not np.all(np.isfinite(sol)) or np.linalg.norm(sol - c, axis=1).max() > 1.5 * extent:
        return None
    return sol


def _split_repeated_diagonals(X: np.ndarray, inner: np.ndarray, pf: np.ndarray, loop: np.ndarray,
                              existing: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A patch's diagonals between two rim vertices that the mesh already joins by an edge (outside the
    hole: a chord of the rim) are split at their midpoints, so that no edge gets a third face.
    X (K,3) rim, inner (M,3) patch vertices, pf (T,3) patch faces in local indices (rim first)."""
    K = len(X)
    e = _edges(pf)
    rim = (e < K).all(axis=1)
    if not rim.any():
        return inner, pf
    gap = np.abs(e[:, 0] - e[:, 1])
    diag = rim & (gap != 1) & (gap != K - 1)
    if not diag.any():
        return inner, pf
    g = loop[e[diag]]
    k = _key(np.sort(g, axis=1), 1 << 31)
    at = np.minimum(np.searchsorted(existing, k), max(len(existing) - 1, 0))
    hit = (existing[at] == k) if len(existing) else np.zeros(len(k), bool)  # existing is sorted
    if not hit.any():
        return inner, pf
    todo = {tuple(sorted(t)) for t in e[diag][hit].tolist()}
    F = pf.copy()
    pts = [inner]
    m = K + len(inner)
    for a, b in todo:
        has = ((F == a) | (F == b)).sum(axis=1) == 2
        rows = np.flatnonzero(has)
        add = []
        for r in rows:  # the two faces on the diagonal: each split in two at the midpoint
            f = F[r]
            k = next(k for k in range(3) if {f[k], f[(k + 1) % 3]} == {a, b})
            u, v, w = f[k], f[(k + 1) % 3], f[(k + 2) % 3]
            F[r] = (u, m, w)
            add.append((m, v, w))
        F = np.r_[F, np.array(add, np.int64).reshape(-1, 3)]
        pts.append(0.5 * (X[a] + X[b])[None])
        m += 1
    return np.concatenate(pts).reshape(-1, 3), F


def close_holes(vertices: np.ndarray, faces: np.ndarray, *, sigma: np.ndarray | float = 0.0,
                colors: np.ndarray | None = None, table_z_mm: float | None = None,
                bottom_loop: int | None = None, fair: bool = True) -> tuple[np.ndarray, np.ndarray,
                                                                            np.ndarray | None, np.ndarray,
                                                                            list[dict]]:
    """Close every hole of an open, edge-manifold, consistently wound mesh with a patch inside its rim.

    vertices (V,3) mm, faces (F,3); sigma: (V,) or one 1-sigma (mm) of the vertices, which decides
    whether a rim is planar; colors (V,3) uint8 or None (patch vertices get their rim's colours,
    interpolated); table_z_mm: no patch vertex goes below this height (None: no limit). bottom_loop: the
    index (in :func:`boundary_loops` order) of the rim closed as the bottom, flagged in its description.
    fair: a patch over a curved rim (FAIR_SHARE) is faired (:func:`_fair`: the thin-plate surface that
    continues the mesh around the rim smoothly) instead of left a membrane.
    Returns vertices, faces (the patches' appended), colours, a (F',) bool mask of the patch faces, and
    one description per hole.
    """
    V = np.asarray(vertices, float)
    F = np.asarray(faces, np.int64)
    s = np.broadcast_to(np.asarray(sigma, float), (len(V),))
    loops = boundary_loops(F, len(V))
    newV, newF, newC, holes = [], [], [], []
    n = len(V)
    existing = np.unique(_key(np.sort(_edges(F), axis=1), 1 << 31)) if len(F) else np.zeros(0, np.int64)
    for li, loop in enumerate(loops):
        X = V[loop]
        seg = np.linalg.norm(np.diff(np.r_[X, X[:1]], axis=0), axis=1)
        spacing = float(np.median(seg))
        inner, pf, info = _patch(X, float(np.median(s[loop])), spacing, table_z_mm)
        inner, pf = _split_repeated_diagonals(X, inner, pf, loop, existing)
        extent = float(np.linalg.norm(X - X.mean(axis=0), axis=1).max())
        curved = info.get("rim_rms_from_plane_mm", 0.0) > FAIR_SHARE * extent
        if fair and curved and info["kind"] in ("membrane", "disk") and len(inner):
            faired = _fair(V, F, loop, inner, pf)
            if faired is not None:
                inner = faired
                if table_z_mm is not None:
                    inner[:, 2] = np.maximum(inner[:, 2], table_z_mm)
                info["kind"] += "+fair"
        idx = np.r_[loop, np.arange(n, n + len(inner))]
        newV.append(inner)
        newF.append(idx[pf])
        if colors is not None:
            if len(inner):
                # each new vertex takes the colour of the rim vertex nearest to it
                _, j = cKDTree(X).query(inner)
                newC.append(np.asarray(colors)[loop][j])
            else:
                newC.append(np.zeros((0, 3), np.uint8))
        info["area_mm2"] = _area(np.concatenate([X, inner]), pf) if len(pf) else 0.0
        info["perimeter_mm"] = float(seg.sum())
        info["z_range_mm"] = [float(X[:, 2].min()), float(X[:, 2].max())]
        if table_z_mm is not None:
            info["on_table_share"] = float(np.mean(X[:, 2] - table_z_mm <= 2 * np.maximum(s[loop], 1e-6)))
        info["bottom"] = li == bottom_loop
        holes.append(info)
        n += len(inner)
    Vo = np.concatenate([V, *newV]) if newV else V
    Fo = np.concatenate([F, *newF]) if newF else F
    filled = np.r_[np.zeros(len(F), bool), np.ones(len(Fo) - len(F), bool)]
    Co = None
    if colors is not None:
        Co = np.concatenate([np.asarray(colors, np.uint8), *newC]) if newC else np.asarray(colors, np.uint8)
    order = np.argsort([-h["area_mm2"] for h in holes], kind="stable")
    return Vo, Fo, Co, filled, [holes[i] for i in order]


# ---------------------------------------------------------------- the whole mesher


def _profile_order(cloud: PointCloud, cols: GridColumns, segment: np.ndarray | None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Point indices sorted into profiles (grid, column, frame, segment, then along the profile), and the
    start of each point's profile in that order (bool (N,): the first point of a profile). With
    ``segment`` the cloud stores each piece's points consecutively and in order along it (as
    :attr:`PointCloud.segment` says): that order is kept; without it a frame is one profile, ordered by
    image row."""
    if segment is None:
        segment = np.zeros(len(cloud), np.int64)
        along = cloud.pixel[:, 1]
    else:
        along = np.arange(len(cloud), dtype=float)
    order = np.lexsort((along, segment, cloud.frame, cols.column, cols.grid))
    g, c, f, s = cols.grid[order], cols.column[order], cloud.frame[order], segment[order]
    first = np.r_[True, (g[1:] != g[:-1]) | (c[1:] != c[:-1]) | (f[1:] != f[:-1]) | (s[1:] != s[:-1])]
    return order, first


def mesh_range_grid(cloud: PointCloud, frame_turntable_step: np.ndarray, steps_per_revolution: int, *,
                    frame_laser_step: np.ndarray | None = None, camera_centres: np.ndarray | None = None,
                    table_z_mm: float | None = 0.0, expected_genus: int = 0, merge_overlap: bool = True,
                    zip_pieces: bool = True, smooth: bool = False, measured_only: bool = False) -> RangeMesh:
    """A closed, manifold, outward-wound mesh of a turntable scan, meshed on its own range grid.

    cloud: the scan's points in the turntable frame, mm, with ``frame``, ``laser``, ``pixel`` and
    ``normals`` (turned towards the camera that saw each point), optional ``sigma`` (1-sigma along the
    normal, mm), ``colors`` and ``segment`` (N,) int (the pieces of a frame's stripe, each piece's points
    stored consecutively and in order along it, :attr:`PointCloud.segment`; absent: a frame is one
    profile, ordered by image row).
    frame_turntable_step (F,) int: the turntable step of every capture frame (``cloud.frame`` indexes it);
    frame_laser_step (F,) int or None; camera_centres (F,3) mm: the camera's centre in the turntable frame
    at each frame (:func:`reconstruct.mesh.camera_viewpoints`), for the depth-edge and edge-on tests (None:
    they are skipped); table_z_mm: the table plane's height (patches never go below it; None: no table).
    Steps are described in the module docstring. Returns a :class:`RangeMesh`; its ``check`` says
    whether the mesh is fit to write. Raises FabScanError when the cloud lacks the grid's attributes or
    is too small. ``measured_only``: stop once the measured surface is meshed — no hole closed, no check
    (``check`` None, ``filled`` all False): its rims, e.g. for :func:`edge_rim_points`, at about half the cost.
    """
    t_all = time.perf_counter()
    seconds: dict[str, float] = {}
    counts: dict[str, int] = {}
    if len(cloud) < MIN_POINTS:
        raise FabScanError(f"only {len(cloud)} points — too few to mesh (need {MIN_POINTS})")
    for name in ("frame", "laser", "pixel", "normals"):
        if getattr(cloud, name) is None:
            raise FabScanError(f"the range-grid mesher needs each point's {name} (use --mesher poisson for a "
                               "bare point cloud)")
    P0 = cloud.positions
    Nrm = cloud.normals
    N = len(P0)
    sigma = cloud.sigma if cloud.sigma is not None else np.full(N, 0.02)
    stored = getattr(cloud, "segment", None)
    segment = np.zeros(N, np.int64) if stored is None else np.asarray(stored, np.int64)
    fts = np.asarray(frame_turntable_step, np.int64)
    if cloud.frame.max() >= len(fts):
        raise FabScanError(f"a point's frame {int(cloud.frame.max())} is not among the {len(fts)} frames given")
    cam = None if camera_centres is None else np.asarray(camera_centres, float)

    t = time.perf_counter()
    cols = grid_columns(cloud.frame, cloud.laser, fts, steps_per_revolution, frame_laser_step)
    order, first = _profile_order(cloud, cols, stored)
    rho = np.hypot(P0[:, 0], P0[:, 1])
    # the grid's spacing along the profiles (per sample step), for the limits
    Ps = P0[order]
    same = ~first[1:]
    d_along = np.linalg.norm(Ps[1:] - Ps[:-1], axis=1)
    uv = cloud.pixel[order]
    # samples between neighbours, counted along the piece's integer image coordinate (rows for a piece
    # measured per row, columns for one measured per column)
    d_uv = np.abs(uv[1:] - uv[:-1])
    whole = np.abs(d_uv - np.round(d_uv)) < 1e-6
    samp = np.maximum(np.max(np.where(whole, np.round(d_uv), 0.0), axis=1), 1.0)
    # a stripe's sub-row end (reconstruct.laser_line.stripe_ends: fractional in both coordinates) is as many
    # samples from its neighbour as the larger coordinate step, rounded up
    neither = ~whole.any(axis=1)
    samp[neither] = np.maximum(np.ceil(d_uv[neither].max(axis=1) - 1e-6), 1.0)
    per_sample = d_along[same] / samp[same]
    row_spacing = float(np.median(per_sample)) if per_sample.size else 0.1
    # each point's spacing along its profile: the median over a few neighbouring samples (a surface seen
    # at a grazing angle, like a top cap, is sampled more coarsely than the side)
    local = _local_spacing(np.where(same, d_along / samp, np.nan), first)
    s_loc = np.empty(N)
    s_loc[order] = np.maximum(np.nan_to_num(local, nan=row_spacing), 0.25 * row_spacing)
    gap = cols.step_rad[cols.grid] * rho
    scale = np.maximum(gap, s_loc)  # (N,) the local grid spacing, mm
    seconds["grid"] = time.perf_counter() - t

    # ---- overlap: the same surface measured by other columns or grids
    t = time.perf_counter()
    P = P0.copy()
    alive = np.ones(N, bool)
    alive, P, merged = _merge_repeated_frames(P0, sigma, cloud.frame, segment, cloud.pixel[:, 1], cols)
    counts["repeated_frame_points_merged"] = int(merged)
    orient = _grid_orientation(P, Nrm, order, first, cols)
    if merge_overlap:
        alive2, P, merged = _merge_overlap(P, Nrm, sigma, cols, cloud.frame, scale, orient)
        counts["overlap_dropped"] = int((alive & ~alive2).sum())
        counts["overlap_merged"] = int(merged)
        alive &= alive2
    seconds["overlap"] = time.perf_counter() - t

    # ---- profiles into runs
    t = time.perf_counter()
    spike = _spikes(P0, order, first, sigma, s_loc)
    counts["spikes_dropped"] = int((spike & alive).sum())
    alive &= ~spike
    brk = first.copy()
    nxt_ok = np.zeros(N, bool)  # in sorted order: may join point k to k+1
    a_i, b_i = order[:-1], order[1:]
    ok = same & (samp <= MAX_MISSING + 1)
    ok &= orient[a_i] * orient[b_i] >= 0  # where the grid turns over, its two sides get their own ladders
    ok &= d_along <= ALONG_SPACINGS * np.minimum(s_loc[a_i], s_loc[b_i]) * samp
    ok &= np.einsum("ij,ij->i", Nrm[a_i], Nrm[b_i]) > FOLD_COS  # a sharp edge is fine, a fold is not
    if cam is not None:
        chord = P0[b_i] - P0[a_i]
        ray = P0[a_i] - cam[cloud.frame[a_i]]
        cosang = np.abs(np.einsum("ij,ij->i", chord, ray)) / np.maximum(
            np.linalg.norm(chord, axis=1) * np.linalg.norm(ray, axis=1), 1e-300)
        ok &= cosang < math.cos(math.radians(DEPTH_EDGE_DEG))
    nxt_ok[:-1] = ok
    # drop points merged away: a run continues over them only if the neighbours still qualify
    alive_s = alive[order]
    # compact the sorted order to live points, recomputing joins across removed ones conservatively
    keep_pos = np.flatnonzero(alive_s)
    join = np.zeros(len(keep_pos), bool)
    if len(keep_pos) > 1:
        # joined when every step between two consecutive live points was joinable
        cum = np.cumsum(np.r_[0, ~nxt_ok[:-1]])
        join[:-1] = (cum[keep_pos[1:]] - cum[keep_pos[:-1]]) == 0
        join[:-1] &= (keep_pos[1:] - keep_pos[:-1]) <= MAX_MISSING + 1
    sorted_live = order[keep_pos]
    run_start = np.r_[True, ~join[:-1]]
    run_id = np.cumsum(run_start) - 1
    run_len = np.bincount(run_id)
    in_run = run_len[run_id] >= 2
    sorted_live, run_id = sorted_live[in_run], run_id[in_run]
    _, run_id = np.unique(run_id, return_inverse=True)
    run_id = run_id.reshape(-1)
    run_bounds = np.r_[0, np.flatnonzero(np.diff(run_id)) + 1, len(run_id)]
    counts["runs"] = len(run_bounds) - 1
    counts["points_in_runs"] = len(sorted_live)
    seconds["runs"] = time.perf_counter() - t

    # ---- zipper neighbouring columns
    t = time.perf_counter()
    faces, strip = _zip_columns(P, sorted_live, run_id, run_bounds, cols, sigma, scale)
    counts["candidate_triangles"] = len(faces)
    seconds["zipper"] = time.perf_counter() - t

    # ---- triangle tests
    t = time.perf_counter()
    if len(faces) == 0:
        raise FabScanError("the range grid gave no triangles (are the frames of neighbouring turntable steps?)")
    fn, area = _face_normals(P, faces)
    vn = Nrm[faces]                                    # (F,3,3)
    cos_v = np.einsum("fj,fkj->fk", fn, vn)
    # each ladder (one run zipped to one run) is wound the way most of its triangles' points' normals
    # face: the ladder's own winding is consistent, and a surface a grid sees from the other side (the
    # inside of a cup, seen across the axis) gets its own runs and ladders
    flip_strip = np.bincount(strip, weights=np.sign(cos_v.sum(axis=1)) * area) < 0
    flip = flip_strip[strip]
    faces[flip] = faces[flip][:, ::-1]
    fn[flip] *= -1
    cos_v[flip] *= -1
    # a sliver's normal is noise (two neighbouring profiles nearly on top of each other, as near the axis
    # on a top cap): the normal tests judge only triangles whose smallest height is a fair share of
    # their longest edge and above the points' noise
    e = _edges(faces)
    elen = np.linalg.norm(P[e[:, 0]] - P[e[:, 1]], axis=1).reshape(-1, 3)
    height = 2.0 * area / np.maximum(elen.max(axis=1), 1e-300)
    small = elen.max(axis=1) <= 2.0 * scale[faces].max(axis=1)  # a sliver between neighbouring samples
    shaped = ((height >= SLIVER_RATIO * elen.max(axis=1)) & (height >= OVERLAP_SIGMAS * sigma[faces].max(axis=1))) | ~small
    good = (np.all(cos_v >= NORMAL_COS, axis=1) | ~shaped) & (area > 0)
    counts["dropped_normals"] = int((~good).sum())
    lim = ACROSS_GAPS * scale + OVERLAP_SIGMAS * sigma
    elim = np.maximum(lim[e[:, 0]], lim[e[:, 1]]).reshape(-1, 3)
    rung = (cols.column[e[:, 0]] != cols.column[e[:, 1]]).reshape(-1, 3)  # profile edges passed already
    long_ = np.any(rung & (elen > elim), axis=1)
    counts["dropped_long"] = int((good & long_).sum())
    good &= ~long_
    if cam is not None:
        view = cam[cloud.frame[faces]] - P[faces]      # (F,3,3)
        view /= np.maximum(np.linalg.norm(view, axis=2, keepdims=True), 1e-300)
        graze = (np.abs(np.einsum("fj,fj->f", fn, view.mean(axis=1))) < GRAZING_COS) & shaped
        counts["dropped_grazing"] = int((good & graze).sum())
        good &= ~graze
    faces = faces[good]
    quality = -elen[good].max(axis=1)
    seconds["triangle_tests"] = time.perf_counter() - t

    # ---- clean-up: manifold edges, no pinches, the largest piece
    t = time.perf_counter()
    keep = _remove_nonmanifold(faces, N, quality)
    counts["dropped_nonmanifold"] = int((~keep).sum())
    faces = faces[keep]
    keep = _remove_pinches(faces, N)
    counts["dropped_pinched"] = int((~keep).sum())
    faces = faces[keep]
    if zip_pieces:
        faces, n_zip = _zip_pieces(faces, P, Nrm, sigma, scale)
        counts["zipped_triangles"] = n_zip
    keep, dropped_area = _largest_piece(faces, P)
    counts["dropped_pieces_triangles"] = int((~keep).sum())
    faces = faces[keep]
    # the largest piece can be pinched where removed pieces touched it
    keep = _remove_pinches(faces, N)
    faces = faces[keep]
    used, faces = np.unique(faces, return_inverse=True)
    faces = faces.reshape(-1, 3)
    V = P[used]
    counts["measured_triangles"] = len(faces)
    counts["measured_vertices"] = len(used)
    measured_area = _area(V, faces)
    seconds["cleanup"] = time.perf_counter() - t

    if smooth:
        t = time.perf_counter()
        V = _smooth_along_normal(V, faces, Nrm[used], sigma[used])
        seconds["smooth"] = time.perf_counter() - t

    if measured_only:
        seconds["total"] = time.perf_counter() - t_all
        return RangeMesh(V, faces, None, used.astype(np.int64), np.zeros(len(faces), bool), None, measured_area,
                         0.0, dropped_area, [], counts, seconds)

    # ---- close the holes
    t = time.perf_counter()
    loops = boundary_loops(faces, len(V))
    bottom = _bottom_loop(loops, V)
    colors = None if cloud.colors is None else cloud.colors[used]
    Vc, Fc, Cc, filled, holes = close_holes(V, faces, sigma=sigma[used], colors=colors, table_z_mm=table_z_mm,
                                            bottom_loop=bottom)
    counts["holes"] = len(holes)
    seconds["holes"] = time.perf_counter() - t

    # ---- winding outward, check
    t = time.perf_counter()
    check = check_mesh(Vc, Fc, expected_genus)
    if check.watertight and check.volume_mm3 < 0:
        Fc = Fc[:, ::-1].copy()
        check = check_mesh(Vc, Fc, expected_genus)
    seconds["check"] = time.perf_counter() - t
    if zip_pieces and check.genus is not None and check.genus != expected_genus:
        # a handle: most likely a zip across a gap that is really there; mesh again without zipping
        again = mesh_range_grid(cloud, frame_turntable_step, steps_per_revolution, frame_laser_step=frame_laser_step,
                                camera_centres=camera_centres, table_z_mm=table_z_mm, expected_genus=expected_genus,
                                merge_overlap=merge_overlap, zip_pieces=False, smooth=smooth)
        if again.check.ok:
            again.counts["zip_undone_for_genus"] = int(check.genus)
            return again
    point_index = np.r_[used, np.full(len(Vc) - len(used), -1)]
    seconds["total"] = time.perf_counter() - t_all
    return RangeMesh(Vc, Fc, check, point_index.astype(np.int64), filled, Cc, measured_area,
                     _area(Vc, Fc[filled]), dropped_area, holes, counts, seconds)


SPIKE_SIGMAS = 6.0
"""A profile point farther than this many sigma (and 3/4 of the chord) from the chord of its two
neighbours is a stray sample (a mis-extracted row), not surface."""


def _spikes(P: np.ndarray, order: np.ndarray, first: np.ndarray, sigma: np.ndarray, s_loc: np.ndarray) -> np.ndarray:
    """(N,) bool: profile points that stick out of their profile (see SPIKE_SIGMAS)."""
    N = len(P)
    out = np.zeros(N, bool)
    if N < 3:
        return out
    last = np.r_[first[1:], True]
    inner = np.flatnonzero(~first & ~last)
    a, k, b = order[inner - 1], order[inner], order[inner + 1]
    chord = P[b] - P[a]
    c = np.linalg.norm(chord, axis=1)
    u = chord / np.maximum(c, 1e-12)[:, None]
    r = P[k] - P[a]
    h = np.linalg.norm(r - np.einsum("ij,ij->i", r, u)[:, None] * u, axis=1)
    out[k] = (h > SPIKE_SIGMAS * sigma[k]) & (h > 0.75 * c) & (h > s_loc[k])
    return out


def _local_spacing(step: np.ndarray, first: np.ndarray, half: int = 4) -> np.ndarray:
    """(N,) in profile order: the median of the per-sample spacings (step (N-1,), NaN across profiles) over
    ``half`` steps either side of each point, within its profile."""
    n = len(first)
    x = np.full(n + 2 * half, np.nan)
    x[half:half + n - 1] = step
    # a point's steps: those to its neighbours within the window; NaN marks a profile boundary
    win = np.lib.stride_tricks.sliding_window_view(x, 2 * half)[: n]
    pid = np.cumsum(first)
    p = np.full(n + 2 * half, -1)
    p[half:half + n] = pid
    pw = np.lib.stride_tricks.sliding_window_view(p, 2 * half + 1)[: n]
    # step k (between points k and k+1) belongs to the window of point i when both ends share its profile
    same = (pw[:, :-1] == pid[:, None]) & (pw[:, 1:] == pid[:, None])
    vals = np.where(same, win, np.nan)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.nanmedian(vals, axis=1)


def _piece_labels(F: np.ndarray, n_vertices: int) -> np.ndarray:
    """(V,) the connected piece (by shared edges of F) of every vertex, -1 for unused ones."""
    lab = np.full(n_vertices, -1, np.int64)
    if len(F) == 0:
        return lab
    e = np.sort(_edges(F), axis=1)
    k = _key(e, n_vertices)
    fid = np.repeat(np.arange(len(F)), 3)
    order = np.argsort(k, kind="stable")
    ks = k[order]
    same = np.flatnonzero(ks[1:] == ks[:-1])
    graph = coo_matrix((np.ones(len(same)), (fid[order][same], fid[order][same + 1])), shape=(len(F), len(F)))
    _, flab = connected_components(graph, directed=False)
    lab[F.reshape(-1)] = np.repeat(flab, 3)
    return lab


def _zip_pieces(F: np.ndarray, P: np.ndarray, Nrm: np.ndarray, sigma: np.ndarray, scale: np.ndarray,
                rounds: int = 2) -> tuple[np.ndarray, int]:
    """Join pieces whose rims run side by side (a crack the ladders left, e.g. where one laser's or one
    grid's part meets another's, or where a depth test split a surface a little too eagerly): stretches of
    rim of one piece whose vertices each have a rim vertex of another piece within the ladders' rung limit
    (normals not facing apart: a sharp edge between a side and a cap may be zipped) are joined by a
    ladder, as Turk & Levoy zipper range meshes.
    The new triangles pass the ladders' tests; the clean-up makes the result edge-manifold again.
    Returns the faces and how many triangles were added."""
    lim = ACROSS_GAPS * scale + OVERLAP_SIGMAS * sigma
    min_vertices = MIN_ZIP_VERTICES
    added = 0
    n = len(P)
    genus = None
    for _ in range(rounds):
        lab = _piece_labels(F, n)
        sizes = np.bincount(lab[lab >= 0]) if (lab >= 0).any() else np.zeros(0, np.int64)
        if (sizes >= min_vertices).sum() < 2:  # one piece (and crumbs): nothing to zip
            break
        big = sizes >= min_vertices
        # a crack runs along rims of some length; a small hole's rim (a few vertices) is patched instead
        loops = [L for L in boundary_loops(F, n) if len(L) >= MIN_ZIP_LOOP]
        if len(loops) < 2:
            break
        bverts = np.concatenate(loops)
        loop_of = np.concatenate([np.full(len(L), i) for i, L in enumerate(loops)])
        pos_of = np.concatenate([np.arange(len(L)) for L in loops])
        tree = cKDTree(P[bverts])
        new = []
        done_pairs = set()
        # each ladder joins two pieces not yet joined this round (a forest): a second bridge between
        # two pieces would make a handle
        root = {int(p): int(p) for p in np.unique(lab[bverts])}

        def find(x: int) -> int:
            while root[x] != x:
                root[x] = root[root[x]]
                x = root[x]
            return x

        largest = int(np.argmax(sizes))
        for li, L in enumerate(loops):
            if lab[L[0]] == largest or not big[lab[L[0]]]:
                continue  # every join has a smaller side: look from there
            d, j = tree.query(P[L], k=8, distance_upper_bound=float(lim[L].max()))
            match = np.full(len(L), -1)
            for c in range(d.shape[1]):
                jj = np.minimum(j[:, c], len(bverts) - 1)
                ok = np.isfinite(d[:, c]) & (match < 0) & (d[:, c] <= np.minimum(lim[L], lim[bverts[jj]]))
                ok &= (lab[bverts[jj]] != lab[L]) & big[lab[bverts[jj]]] & big[lab[L]]
                ok &= np.einsum("ij,ij->i", Nrm[L], Nrm[bverts[jj]]) > FOLD_COS  # a sharp edge may be zipped
                match[ok] = jj[ok]
            if (match >= 0).sum() < 3:
                continue
            # stretches of consecutive matched rim vertices, all matched into one other loop
            other = np.where(match >= 0, loop_of[np.maximum(match, 0)], -1)
            for lj in np.unique(other[other >= 0]):
                pair = (min(li, lj), max(li, lj))
                if pair in done_pairs:
                    continue
                sel = other == lj
                if sel.sum() < 3:
                    continue
                # the stretch of this rim that faces the other: the shortest arc holding its matches,
                # if they fill at least a third of it (gaps between matches are bridged by the ladder)
                Lb = loops[lj]
                run = _cyclic_arc(np.flatnonzero(sel), len(L))
                if run is None:  # the whole rim faces the other: a ring, opened at its first vertex
                    run = np.arange(len(L))
                if sel.sum() * 3 < len(run):
                    continue
                arc_b = _cyclic_arc(np.unique(pos_of[match[sel]]), len(Lb))
                if arc_b is None:  # walk the whole other rim back from where the ring's start faces it
                    arc_b = (int(pos_of[match[run[0]]]) - np.arange(len(Lb))[::-1]) % len(Lb) \
                        if match[run[0]] >= 0 else np.arange(len(Lb))
                if len(arc_b) > 3 * len(run) + 10 or len(arc_b) < 2:
                    continue
                A = L[run]
                B = Lb[arc_b[::-1]]  # the other rim runs the opposite way
                out = np.empty((len(A) + len(B) + 2, 3), np.int64)
                m = _zipper(A, B, P, 0, len(A) - 1, 0, len(B) - 1, np.full(len(A), -1), np.full(len(B), -1), out, 0)
                new.append((out[:m, ::-1], int(lab[L[0]]), int(lab[Lb[0]])))  # against both rims
                done_pairs.add(pair)
        if not new:
            break
        # ladders one at a time, longest first: a triangle that reuses a directed edge or would give an
        # edge a third face goes; what is left of a ladder must be one strip (two would be two bridges:
        # a handle), joining two pieces not yet joined (a forest)
        new.sort(key=lambda x: -len(x[0]))
        ek = np.sort(_key(_edges(F), n))                       # the mesh's directed edges
        uk = np.sort(_key(np.sort(_edges(F), axis=1), n))      # and undirected ones, with repeats
        used_d: set[int] = set()                               # the accepted ladders' own edges
        count_u: dict[int, int] = {}
        accepted = []
        for T, pa, pb in new:
            T = T[_zip_triangles_ok(T, P, Nrm, scale, lim)]
            if len(T) == 0 or find(pa) == find(pb):
                continue
            de = _key(_edges(T), n)
            ue = _key(np.sort(_edges(T), axis=1), n)
            in_mesh = np.searchsorted(uk, ue, side="right") - np.searchsorted(uk, ue, side="left")
            ok = ~_member(de, ek).reshape(-1, 3).any(axis=1)
            extra = np.array([count_u.get(k, 0) for k in ue.tolist()])
            ok &= ~((in_mesh + extra) >= 2).reshape(-1, 3).any(axis=1)
            ok &= ~np.array([k in used_d for k in de.tolist()], bool).reshape(-1, 3).any(axis=1)
            T = _largest_strip(T[ok], n)
            if len(T) == 0:
                continue
            for k in _key(_edges(T), n).tolist():
                used_d.add(k)
            for k in _key(np.sort(_edges(T), axis=1), n).tolist():
                count_u[k] = count_u.get(k, 0) + 1
            accepted.append(T)
            root[find(pa)] = find(pb)
        if not accepted:
            break
        T = np.concatenate(accepted)
        F2 = np.concatenate([F, T])
        F2 = F2[_remove_nonmanifold(F2, n, np.r_[np.ones(len(F)), np.zeros(len(T))])]
        F2 = F2[_remove_pinches(F2, n)]
        if genus is None:
            genus = _genus_sum(F, n)
        genus2 = _genus_sum(F2, n)
        if genus2 > genus:  # the clean-up made a handle after all: undo the round
            break
        added += len(F2) - len(F)
        F, genus = F2, genus2
    return F, max(added, 0)


def _zip_triangles_ok(T: np.ndarray, P: np.ndarray, Nrm: np.ndarray, scale: np.ndarray, lim: np.ndarray) -> np.ndarray:
    """(T,) bool: zipping triangles within the rung limits that face their points' mean normal, none of
    them the other way (a crack at a sharp edge, a side meeting a cap, faces between the two); slivers
    between neighbouring samples by their edges only."""
    fn, area = _face_normals(P, T)
    e = _edges(T)
    elen = np.linalg.norm(P[e[:, 0]] - P[e[:, 1]], axis=1).reshape(-1, 3)
    good = (area > 0) & np.all(elen <= np.maximum(lim[e[:, 0]], lim[e[:, 1]]).reshape(-1, 3), axis=1)
    cos_v = np.einsum("fj,fkj->fk", fn, Nrm[T])
    mean_n = Nrm[T].sum(axis=1)
    cos_m = np.einsum("fj,fj->f", fn, mean_n) / np.maximum(np.linalg.norm(mean_n, axis=1), 1e-300)
    small = elen.max(axis=1) <= 2.0 * scale[T].max(axis=1)
    sliver = small & (2.0 * area / np.maximum(elen.max(axis=1), 1e-300) < SLIVER_RATIO * elen.max(axis=1))
    return good & (((cos_m >= NORMAL_COS) & np.all(cos_v >= FOLD_COS, axis=1)) | sliver)


def _largest_strip(T: np.ndarray, n_vertices: int) -> np.ndarray:
    """The largest edge-connected part of a ladder's triangles T (K,3)."""
    if len(T) <= 1:
        return T
    lab = _piece_labels(T, n_vertices)
    flab = lab[T[:, 0]]
    return T[flab == np.bincount(flab).argmax()]


def _n_unique(a: np.ndarray) -> int:
    """How many distinct values an int array holds (a sort: faster here than numpy's hashing unique)."""
    if len(a) == 0:
        return 0
    s = np.sort(a, axis=None)
    return int(1 + np.count_nonzero(s[1:] != s[:-1]))


def _genus_sum(F: np.ndarray, n_vertices: int) -> float:
    """Sum of the genera of an edge-manifold mesh's pieces (with boundary): (2·pieces − χ − loops) / 2."""
    used = np.zeros(n_vertices, bool)
    used[F.reshape(-1)] = True
    edges = _n_unique(_key(np.sort(_edges(F), axis=1), n_vertices))
    chi = int(used.sum()) - edges + len(F)
    pieces = _n_unique(_piece_labels(F, n_vertices)[used])
    return (2 * pieces - chi - len(boundary_loops(F, n_vertices))) / 2


MIN_ZIP_VERTICES = 30
"""Pieces with fewer vertices are crumbs: not worth zipping (they are dropped with the other small pieces)."""
MIN_ZIP_LOOP = 12
"""Rims shorter than this (vertices) are small holes, patched, not cracks to zip."""



def _member(keys: np.ndarray, sorted_keys: np.ndarray) -> np.ndarray:
    """(K,) bool: which of ``keys`` are in the sorted array ``sorted_keys``."""
    if len(sorted_keys) == 0:
        return np.zeros(len(keys), bool)
    at = np.minimum(np.searchsorted(sorted_keys, keys), len(sorted_keys) - 1)
    return sorted_keys[at] == keys


def _cyclic_arc(idx: np.ndarray, n: int) -> np.ndarray | None:
    """The shortest run of consecutive indices of a cyclic sequence of length n that holds all of ``idx``
    (sorted, unique), in order; None when that is the whole cycle."""
    if len(idx) == 0:
        return None
    gaps = np.diff(np.r_[idx, idx[0] + n])  # from each index to the next, round the cycle
    k = int(np.argmax(gaps))  # the arc starts after the largest gap
    start = int(idx[(k + 1) % len(idx)])
    length = n - int(gaps[k]) + 1
    if gaps[k] <= 1:
        return None
    return (start + np.arange(length)) % n


def _cyclic_run(sel: np.ndarray, start: int) -> np.ndarray:
    """Indices of the run of True in the cyclic bool array ``sel`` that begins at ``start``."""
    n = len(sel)
    out = []
    k = start
    while sel[k % n] and len(out) < n:
        out.append(k % n)
        k += 1
    return np.array(out, np.int64)


EDGE_RIM_VERTICES = 16
"""A rim of fewer measured vertices than this is a gap between a few samples, not an edge of the object
(:func:`edge_rim_points`)."""


def edge_rim_points(mesh: RangeMesh) -> np.ndarray:
    """(K,) int, the cloud's points (``point_index``) on the rims of ``mesh``'s measured surface that the mesher
    takes for edges of the object: the bottom's rim (:func:`_bottom_loop`), and every rim of at least
    :data:`EDGE_RIM_VERTICES` vertices that is nearly flat (RMS from its plane within :data:`FAIR_SHARE` of its
    size: the edge of a cap or a base, which :func:`close_holes` closes unfaired). A hole in a surface that goes
    on — a laser shadow, a part the camera did not see — has a rim that curves with the surface (faired): not
    an edge. ``reconstruct`` continues the stripe to its end (:func:`reconstruct.laser_line.stripe_ends`) at
    these rims only."""
    F = mesh.faces[~mesh.filled]
    V = mesh.vertices
    loops = boundary_loops(F, len(V))
    bottom = _bottom_loop(loops, V)
    out = []
    for i, loop in enumerate(loops):
        X = V[loop]
        if i != bottom:
            if len(loop) < EDGE_RIM_VERTICES:
                continue
            c, n, _ = _plane(X)
            rms = float(np.sqrt(np.mean(((X - c) @ n) ** 2)))
            if rms > FAIR_SHARE * float(np.linalg.norm(X - X.mean(axis=0), axis=1).max()):
                continue
        out.append(mesh.point_index[loop])
    idx = np.concatenate(out) if out else np.zeros(0, np.int64)
    return np.unique(idx[idx >= 0]).astype(np.int64)


def _bottom_loop(loops: list[np.ndarray], V: np.ndarray) -> int | None:
    """Index of the rim that closes the bottom: of the rims around the axis (their horizontal projection
    encloses the most area), the lowest; None when there is no such rim."""
    best, best_z = None, math.inf
    if not loops:
        return None
    areas = []
    for loop in loops:
        X = V[loop]
        areas.append(abs(0.5 * np.sum(X[:, 0] * np.roll(X[:, 1], -1) - np.roll(X[:, 0], -1) * X[:, 1])))
    big = max(areas)
    for i, loop in enumerate(loops):
        if areas[i] < 0.25 * big:
            continue
        z = float(np.median(V[loop, 2]))
        if z < best_z:
            best, best_z = i, z
    return best


def _zip_columns(P: np.ndarray, pts: np.ndarray, run_id: np.ndarray, bounds: np.ndarray, cols: GridColumns,
                 sigma: np.ndarray, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Candidate triangles between the runs of neighbouring columns of every grid, and each one's strip
    (column pair) id. pts: point indices in run order; run_id: each one's run; bounds: run starts (R+1,)."""
    r_first = pts[bounds[:-1]]
    r_grid = cols.grid[r_first]
    r_col = cols.column[r_first]
    lim = ACROSS_GAPS * scale + OVERLAP_SIGMAS * sigma
    out = np.empty((2 * len(pts) + 16, 3), np.int64)
    n = 0
    strips = []
    strip_id = 0
    # the runs of each (grid, column)
    key = r_grid * (int(cols.columns.max()) + 1) + r_col
    runs_of: dict[int, np.ndarray] = {}
    order = np.argsort(key, kind="stable")
    ks = key[order]
    starts = np.r_[0, np.flatnonzero(ks[1:] != ks[:-1]) + 1, len(ks)]
    for a, b in zip(starts[:-1], starts[1:]):
        runs_of[int(ks[a])] = order[a:b]
    width = int(cols.columns.max()) + 1
    for g in range(len(cols.columns)):
        C = int(cols.columns[g])
        pairs = [(c, c + 1) for c in range(C - 1)] + ([(C - 1, 0)] if cols.wraps[g] else [])
        for ca, cb in pairs:
            ra = runs_of.get(g * width + ca)
            rb = runs_of.get(g * width + cb)
            if ra is None or rb is None:
                continue
            ia = np.concatenate([np.arange(bounds[r], bounds[r + 1]) for r in ra])  # positions in pts
            ib = np.concatenate([np.arange(bounds[r], bounds[r + 1]) for r in rb])
            pa, pb = P[pts[ia]], P[pts[ib]]
            d_ab, j_ab = cKDTree(pb).query(pa)
            d_ba, j_ba = cKDTree(pa).query(pb)
            ok_a = d_ab <= lim[pts[ia]]
            ok_b = d_ba <= lim[pts[ib]]
            run_a, run_b = run_id[ia], run_id[ib]
            # which run pairs overlap, and over which stretch of each
            pa_pair = np.c_[run_a[ok_a], run_b[j_ab[ok_a]]]
            pb_pair = np.c_[run_a[j_ba[ok_b]], run_b[ok_b]]
            if len(pa_pair) == 0 or len(pb_pair) == 0:
                continue
            pos_a, pos_b = ia[ok_a], ib[ok_b]
            for (x, y) in {tuple(p) for p in pa_pair.tolist()} & {tuple(p) for p in pb_pair.tolist()}:
                sa = pos_a[(pa_pair[:, 0] == x) & (pa_pair[:, 1] == y)]
                sb = pos_b[(pb_pair[:, 0] == x) & (pb_pair[:, 1] == y)]
                if len(sa) + len(sb) < 3:
                    continue
                A = pts[bounds[x]:bounds[x + 1]]
                B = pts[bounds[y]:bounds[y + 1]]
                i0, i1 = int(sa.min() - bounds[x]), int(sa.max() - bounds[x])
                j0, j1 = int(sb.min() - bounds[y]), int(sb.max() - bounds[y])
                # each point's nearest in the other run (local index; -1 where it lies in another run)
                la = np.arange(bounds[x], bounds[x + 1]) - ia[0]
                lb = np.arange(bounds[y], bounds[y + 1]) - ib[0]
                na = ib[j_ab[_pos(ia, bounds[x], bounds[x + 1])]] - bounds[y]
                nb_ = ia[j_ba[_pos(ib, bounds[y], bounds[y + 1])]] - bounds[x]
                na = np.where((na >= 0) & (na < len(B)), na, -1)
                nb_ = np.where((nb_ >= 0) & (nb_ < len(A)), nb_, -1)
                del la, lb
                if np.dot(P[A[-1]] - P[A[0]], P[B[-1]] - P[B[0]]) < 0:  # runs stored the other way round
                    B = B[::-1].copy()
                    j0, j1 = len(B) - 1 - j1, len(B) - 1 - j0
                    na = np.where(na >= 0, len(B) - 1 - na, -1)
                    nb_ = nb_[::-1].copy()
                need = (i1 - i0) + (j1 - j0)
                if n + need >= len(out):
                    out = np.concatenate([out, np.empty((max(need, len(out)), 3), np.int64)])
                n0 = n
                n = _zipper(A, B, P, i0, i1, j0, j1, na, nb_, out, n)
                strips.append(np.full(n - n0, strip_id, np.int64))
                strip_id += 1
    faces = out[:n].copy()
    strip = np.concatenate(strips) if strips else np.zeros(0, np.int64)
    return faces, strip


def _grid_orientation(P: np.ndarray, Nrm: np.ndarray, order: np.ndarray, first: np.ndarray,
                      cols: GridColumns) -> np.ndarray:
    """(N,) +1 where the grid runs the same way round its points' normals as most of its grid, -1 where it
    runs the other way (a surface the profiles cross twice, like a top cap through the axis: one half of
    each profile is turned inside out in the grid), 0 where it cannot tell.

    The grid's local frame: along the profile (its neighbours), and across it the direction the turntable
    moves a point (z x p, horizontal and tangential)."""
    N = len(P)
    Ps = P[order]
    last = np.r_[first[1:], True]
    nxt = np.where(last, np.arange(N), np.arange(N) + 1)
    prv = np.where(first, np.arange(N), np.arange(N) - 1)
    t_along = np.empty((N, 3))
    t_along[order] = Ps[nxt] - Ps[prv]
    t_tan = np.c_[-P[:, 1], P[:, 0], np.zeros(N)]
    c = np.einsum("ij,ij->i", np.cross(t_along, t_tan), Nrm)
    size = np.linalg.norm(t_along, axis=1) * np.linalg.norm(t_tan, axis=1)
    s = np.where(np.abs(c) > 0.2 * size, np.sign(c), 0.0)
    major = np.sign(np.bincount(cols.grid, weights=s, minlength=len(cols.columns)))
    major[major == 0] = 1.0
    return (s * major[cols.grid]).astype(np.int64)


def _pos(positions: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """Where the sorted positions lo..hi-1 (a run's) sit in the sorted array ``positions``."""
    return np.searchsorted(positions, np.arange(lo, hi))


def _merge_overlap(P: np.ndarray, Nrm: np.ndarray, sigma: np.ndarray, cols: GridColumns, frame: np.ndarray,
                   scale: np.ndarray, orient: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """One layer where the scan measured a surface twice, merged by 1/sigma² weights.

    Twice means: by another grid (another laser or laser step), or by the same grid turned the other way
    round (``orient`` from :func:`_grid_orientation`: a top cap through the axis is crossed by every
    profile, and each point of it is seen again half a turn later, in the other half of a profile).
    Two points measure the same surface when within the local grid spacing across and OVERLAP_SIGMAS
    along the normal, normals within 60 degrees. The better one (its grid turned the right way, then the
    smaller sigma, then the lower index) keeps its place in the grid, moved along its normal to the
    weighted mean of the surface the others measured there; the others are dropped. Points of a grid
    turned the wrong way are dropped wherever a better one covers them.
    Returns (N,) alive mask, the moved positions (N,3) and how many points were moved."""
    N = len(P)
    tree = cKDTree(P)
    radius = float(np.percentile(scale, 90))
    pairs = tree.query_pairs(radius, output_type="ndarray")
    if len(pairs) == 0:
        return np.ones(N, bool), P.copy(), 0
    i, j = pairs[:, 0], pairs[:, 1]
    gi, gj = cols.grid[i], cols.grid[j]
    other = (gi != gj) | ((orient[i] != orient[j]) & (np.minimum(orient[i], orient[j]) < 0))
    i, j = i[other], j[other]
    d = P[j] - P[i]
    s2 = sigma[i] ** 2 + sigma[j] ** 2
    along = np.abs(np.einsum("ij,ij->i", d, Nrm[i]))
    across = np.linalg.norm(d - np.einsum("ij,ij->i", d, Nrm[i])[:, None] * Nrm[i], axis=1)
    near = np.minimum(scale[i], scale[j])
    # covered: the other point lies on this one's surface within the grid spacing (the noise of a
    # grazing stripe can exceed the sigma); merged: also within the sigmas along the normal
    cover = (across <= near) & (along <= np.maximum(OVERLAP_SIGMAS * np.sqrt(s2), 0.5 * near))
    cover &= np.einsum("ij,ij->i", Nrm[i], Nrm[j]) > 0.5
    merge = cover & (along <= OVERLAP_SIGMAS * np.sqrt(s2))
    i, j, merge = i[cover], j[cover], merge[cover]
    if len(i) == 0:
        return np.ones(N, bool), P.copy(), 0
    better_i = (orient[i] > orient[j]) | ((orient[i] == orient[j]) & (
        (sigma[i] < sigma[j]) | ((sigma[i] == sigma[j]) & (i < j))))
    owner = np.where(better_i, i, j)
    loser = np.where(better_i, j, i)
    alive = np.ones(N, bool)
    alive[loser] = False
    ok = alive[owner] & merge  # an owner that lost elsewhere moves nothing
    owner, loser = owner[ok], loser[ok]
    w_l = 1.0 / np.maximum(sigma[loser], 1e-6) ** 2
    off = np.einsum("ij,ij->i", P[loser] - P[owner], Nrm[owner])
    sw = np.bincount(owner, weights=w_l, minlength=N)
    swo = np.bincount(owner, weights=w_l * off, minlength=N)
    cnt = np.bincount(owner, minlength=N)
    moved = np.flatnonzero(cnt > 0)
    mean_off = swo[moved] / sw[moved]
    # neighbours on one surface, not repeats of one point: their mean counts as one measurement of
    # their typical sigma
    w_other = sw[moved] / cnt[moved]
    w_own = 1.0 / np.maximum(sigma[moved], 1e-6) ** 2
    Pm = P.copy()
    Pm[moved] += (mean_off * w_other / (w_own + w_other))[:, None] * Nrm[moved]
    return alive, Pm, len(moved)


def _merge_repeated_frames(P: np.ndarray, sigma: np.ndarray, frame: np.ndarray, segment: np.ndarray,
                           row: np.ndarray, cols: GridColumns) -> tuple[np.ndarray, np.ndarray, int]:
    """Frames that fall into one column (steps a whole turn apart, or repeated): the frame with the most
    points stays; the others' points measured per image row are merged, by 1/sigma² weights, into its
    point of the same piece on the same row (the same ray: the same surface point), and all are dropped. Returns the alive mask, the positions
    and how many points were merged."""
    N = len(P)
    key = cols.grid * (int(cols.columns.max()) + 1) + cols.column
    per_col = {}
    for k, f in set(zip(key.tolist(), frame.tolist())):
        per_col.setdefault(k, []).append(f)
    alive = np.ones(N, bool)
    Pm = P.copy()
    merged = 0
    counts = np.bincount(frame)
    for k, frames in per_col.items():
        if len(frames) < 2:
            continue
        frames.sort(key=lambda f: (-counts[f], f))
        per_row = np.abs(row - np.round(row)) < 1e-6  # pieces measured per image row
        keep = np.flatnonzero((frame == frames[0]) & per_row)
        rows = {(int(sg), int(r)): int(i) for sg, r, i in zip(segment[keep], np.round(row[keep]).astype(int), keep)}
        acc_w = {i: 1.0 / max(sigma[i], 1e-6) ** 2 for i in keep}
        acc_p = {i: P[i] * acc_w[i] for i in keep}
        for f in frames[1:]:
            for i in np.flatnonzero(frame == f):
                alive[i] = False
                target = rows.get((int(segment[i]), int(round(row[i])))) if per_row[i] else None
                if target is not None:
                    w = 1.0 / max(sigma[i], 1e-6) ** 2
                    acc_w[target] += w
                    acc_p[target] = acc_p[target] + w * P[i]
                    merged += 1
        for i in keep:
            Pm[i] = acc_p[i] / acc_w[i]
    return alive, Pm, merged


def _smooth_along_normal(V: np.ndarray, F: np.ndarray, Nrm: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Each vertex moved along its normal towards the mean of its mesh neighbours, by at most its sigma."""
    e = np.sort(_edges(F), axis=1)
    e = np.unique(e, axis=0)
    n = len(V)
    A = coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)).tocsr()
    deg = np.asarray(A.sum(axis=1)).reshape(-1)
    mean = (A @ V) / np.maximum(deg, 1)[:, None]
    off = np.einsum("ij,ij->i", mean - V, Nrm)
    off = np.clip(off, -sigma, sigma)
    off[deg == 0] = 0.0
    return V + off[:, None] * Nrm
