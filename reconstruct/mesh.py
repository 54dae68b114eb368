"""Watertight meshes from turntable scans, and the check every mesh passes before it is written.

Frame and units: the turntable frame, mm (origin where the rotation axis meets the table surface, z up
the axis; the object stands on the plane z = 0).

How a scan becomes a closed solid (chosen by measurement, see docs/meshing.md and bench/bench_mesh.py):

1. the normals are turned towards the camera that saw each point (`viewpoints`, when the caller knows
   them): a point was seen, so its outward side faces that camera. Orienting away from the turntable
   axis is wrong wherever a surface faces the axis (the inside of the bunny's ears, 10 % of its points),
   and Poisson then makes handles and webs there;
2. screened Poisson reconstruction (gpytoolbox's binding of Kazhdan's PoissonRecon, Neumann boundary,
   a light screening weight 0.25) of the oriented points. It is closed and manifold, but a turntable
   never sees the underside and often not the top, so the surface balloons over those openings (+70 %
   volume on a cone); the light screening keeps the surface over unseen patches flatter (the bunny's
   ear insides and crotch);
3. the largest body is kept (Poisson makes small islands out of noise);
4. it is clipped with exact plane trims (manifold3d) to the height range the scanner saw: at the table
   plane when the object stands on it (the bottom cap is the turntable plate), and at the highest
   scanned point (a flat cap where the top was unseen; a no-op where it was seen);
5. the result is checked by :func:`check_mesh` (trimesh's watertight and winding tests, an edge count
   for non-manifold edges, Euler number and genus, signed volume, bodies) and the check is returned.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from calib.errors import FabScanError
from reconstruct.pointcloud import PointCloud, estimate_normals, median_spacing

__all__ = [
    "MeshCheck",
    "ScanMesh",
    "check_mesh",
    "poisson_depth_for",
    "poisson_reconstruct",
    "largest_body",
    "camera_viewpoints",
    "orient_normals_to_viewpoints",
    "clip_to_height",
    "weld_close_vertices",
    "scanned_top_mm",
    "mesh_turntable_scan",
    "points_to_mesh_distance",
]

MIN_POINTS = 100  # below this Poisson has nothing to fit
WELD_MM = 1e-4  # PoissonRecon leaves vertex clusters ~1e-5 mm apart; float32 at 100 mm resolves ~8e-6 mm
SCREENING_WEIGHT = 0.25  # bench/bench_mesh.py: 10 -> 0.25 takes the bunny from 0.30 to 0.17 mm; solids < 0.03


@dataclass(frozen=True)
class MeshCheck:
    """What is known about a triangle mesh's topology and orientation.

    watertight:          every edge is shared by exactly two faces (trimesh ``is_watertight``).
    winding_consistent:  neighbouring faces are wound the same way (trimesh ``is_winding_consistent``).
    manifold:            no edge is shared by more than two faces (and the mesh converts to a manifold3d
                         Manifold without error when it is also watertight).
    nonmanifold_edges:   edges shared by three or more faces.
    boundary_edges:      edges used by one face only (hole rims).
    euler_number:        V - E + F over the referenced vertices.
    genus:               total genus of the closed surface, (2·bodies - χ)/2; None if the mesh is not closed.
    expected_genus:      the genus the object should have (0 for a solid without handles).
    volume_mm3:          signed enclosed volume, mm³ (positive when the faces wind outward).
    n_bodies:            connected pieces (by shared vertices).
    n_faces, n_vertices: sizes.
    float32_coincident:  referenced vertices that become one when rounded to float32, as STL, PLY and
                         OBJ readers see them (a reader then merges them and the file is not manifold).
    """

    watertight: bool
    winding_consistent: bool
    manifold: bool
    nonmanifold_edges: int
    boundary_edges: int
    euler_number: int
    genus: int | None
    expected_genus: int
    volume_mm3: float
    n_bodies: int
    n_faces: int
    n_vertices: int
    float32_coincident: int = 0

    @property
    def ok(self) -> bool:
        """A single closed, manifold, consistently wound, outward-facing body of the expected genus."""
        return not self.problems()

    def problems(self) -> list[str]:
        """Each failed requirement, in plain words (empty when the mesh is fit to write)."""
        out = []
        if self.n_faces == 0:
            return ["the mesh has no faces"]
        if not self.watertight:
            out.append(f"not watertight ({self.boundary_edges} boundary edges)")
        if not self.manifold:
            out.append(f"not manifold ({self.nonmanifold_edges} edges shared by more than two faces)")
        if not self.winding_consistent:
            out.append("face winding is inconsistent")
        if self.n_bodies != 1:
            out.append(f"{self.n_bodies} separate bodies")
        if self.genus is not None and self.genus != self.expected_genus:
            out.append(f"genus {self.genus}, expected {self.expected_genus}")
        if self.float32_coincident:
            out.append(f"{self.float32_coincident} vertices coincide at float32 precision (as files store them)")
        if self.watertight and self.volume_mm3 <= 0:
            out.append(f"volume {self.volume_mm3:.1f} mm³ is not positive (faces wound inward)")
        return out

    def summary(self) -> str:
        """One line: OK or the problems, then the numbers."""
        head = "mesh OK" if self.ok else "mesh NOT OK: " + "; ".join(self.problems())
        return (f"{head} — watertight={self.watertight} winding_consistent={self.winding_consistent} "
                f"manifold={self.manifold} boundary_edges={self.boundary_edges} "
                f"nonmanifold_edges={self.nonmanifold_edges} euler={self.euler_number} genus={self.genus} "
                f"bodies={self.n_bodies} volume={self.volume_mm3:.1f} mm³ faces={self.n_faces}")


def _signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def check_mesh(vertices: np.ndarray, faces: np.ndarray, expected_genus: int = 0) -> MeshCheck:
    """Check a triangle mesh for being a closed, manifold, consistently wound solid.

    vertices: (V,3) float, mm (any frame); faces: (F,3) int indices into vertices.
    manifold3d's own acceptance is not enough on its own (it has passed meshes with non-manifold
    edges), so the edges are counted here and trimesh's watertight and winding tests are required too.
    """
    import trimesh

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if f.ndim != 2 or (f.size and f.shape[1] != 3) or v.ndim != 2 or v.shape[1] != 3:
        raise FabScanError(f"a mesh needs (V,3) vertices and (F,3) faces, got {v.shape} and {f.shape}")
    if len(f) == 0:
        return MeshCheck(False, False, False, 0, 0, 0, None, expected_genus, 0.0, 0, 0, len(v))
    if f.min() < 0 or f.max() >= len(v):
        raise FabScanError("mesh faces refer to vertices that do not exist")

    edges = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges[:, 0] * len(v) + edges[:, 1], return_counts=True)  # one int key per edge
    boundary = int((counts == 1).sum())
    nonmanifold = int((counts > 2).sum())
    used = np.unique(f)
    euler = int(len(used) - len(counts) + len(f))

    # bodies: connected components of the vertex graph, over referenced vertices only
    e = edges
    graph = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(v), len(v)))
    _, labels = connected_components(graph, directed=False)
    n_bodies = int(len(np.unique(labels[used])))

    tm = trimesh.Trimesh(vertices=v, faces=f, process=False, validate=False)
    watertight = bool(tm.is_watertight) and boundary == 0 and nonmanifold == 0
    winding = bool(tm.is_winding_consistent)
    manifold = nonmanifold == 0
    if manifold and watertight:
        import manifold3d

        manifold = _manifold(v, f).status() == manifold3d.Error.NoError
    closed = watertight and manifold
    genus = (2 * n_bodies - euler) // 2 if closed else None
    f32 = np.ascontiguousarray((v[used] + 0.0).astype(np.float32)).view(np.dtype((np.void, 12))).ravel()
    coincident = int(len(used) - len(np.unique(f32)))  # equal float32 triples, compared as bytes
    return MeshCheck(watertight=watertight, winding_consistent=winding, manifold=manifold,
                     nonmanifold_edges=nonmanifold, boundary_edges=boundary, euler_number=euler,
                     genus=genus, expected_genus=expected_genus, volume_mm3=_signed_volume(v, f),
                     n_bodies=n_bodies, n_faces=len(f), n_vertices=len(used), float32_coincident=coincident)


# ---------------------------------------------------------------- building blocks


def points_to_mesh_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) exact distance (mm) from each point (N,3) to a triangle mesh (vertices (V,3), faces (F,3)),
    through libigl's AABB tree (gpytoolbox ``squared_distance``)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import gpytoolbox

    p = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    if len(p) == 0:
        return np.zeros(0)
    d2, _, _ = gpytoolbox.squared_distance(p, np.asarray(vertices, dtype=np.float64),
                                           np.asarray(faces, dtype=np.int32), use_cpp=True)
    return np.sqrt(np.maximum(np.asarray(d2, dtype=np.float64).reshape(-1), 0.0))


def poisson_depth_for(positions: np.ndarray, sigma_mm: float | None = None, *, cells_per_spacing: float = 0.75,
                      min_depth: int = 6, max_depth: int = 9) -> int:
    """Octree depth for screened Poisson so that a cell is about `cells_per_spacing` median point
    spacings (and not finer than 1.5 x the point noise `sigma_mm`), at most `max_depth`. positions (N,3) mm.

    Measured with the light screening (bench/bench_mesh.py): the simulated bunny (61k points) and cones
    (170k-450k) get depth 9, the ridged cylinder and the blob 8; at this screening 9 is more accurate than
    8 on the bunny and the cones. Depth 10 is at most a little better, at 1.3-17x the time and up to
    600 MB, hence the cap.
    """
    p = np.asarray(positions, dtype=np.float64)
    extent = 1.1 * float(np.ptp(p, axis=0).max())  # PoissonRecon's default box is 1.1 x the bounding cube
    cell = cells_per_spacing * median_spacing(p)
    if sigma_mm is not None and sigma_mm > 0:
        cell = max(cell, 1.5 * sigma_mm)
    depth = int(np.floor(np.log2(extent / cell)))
    return int(np.clip(depth, min_depth, max_depth))


def poisson_reconstruct(positions: np.ndarray, normals: np.ndarray, depth: int = 9,
                        screening_weight: float = SCREENING_WEIGHT) -> tuple[np.ndarray, np.ndarray]:
    """Screened Poisson surface (gpytoolbox, Neumann boundary) of oriented points.

    positions (N,3) mm, normals (N,3) outward unit vectors; returns vertices (V,3) float64 mm in the same
    frame and faces (F,3) int64. The surface is closed but balloons where the scan has no points.
    """
    import warnings

    with warnings.catch_warnings():  # gpytoolbox imports deprecated numpy/scipy names at import time
        warnings.simplefilter("ignore", DeprecationWarning)
        import gpytoolbox

    v, f = gpytoolbox.point_cloud_to_mesh(np.asarray(positions, dtype=np.float64),
                                          np.asarray(normals, dtype=np.float64), method="PSR",
                                          psr_screening_weight=float(screening_weight), psr_depth=int(depth),
                                          psr_outer_boundary_type="Neumann")
    return np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)


def camera_viewpoints(turntable, turntable_steps: np.ndarray) -> np.ndarray:
    """The camera's centre in the turntable frame (at step 0), mm, for each turntable step.

    turntable: a :class:`calib.rig.Turntable`; turntable_steps: (N,) int microsteps (the step each point's
    frame was taken at). Returns (N,3) float64: the turntable turns, so in the object's frame the camera
    circles the axis. Computed once per distinct step.
    """
    steps = np.asarray(turntable_steps).reshape(-1)
    uniq, inv = np.unique(steps, return_inverse=True)
    centres = np.array([turntable.camera_to_object(np.zeros(3), int(s)) for s in uniq]).reshape(-1, 3)
    return centres[inv]


def orient_normals_to_viewpoints(positions: np.ndarray, normals: np.ndarray,
                                 viewpoints: np.ndarray) -> tuple[np.ndarray, int]:
    """Normals flipped to face the camera that saw each point: n · (c − p) > 0.

    positions, normals, viewpoints: (N,3), one frame, mm (normals unit). A seen point's outward side faces
    its camera, whatever way the surface faces the turntable axis. Returns the (N,3) normals and how many
    were flipped.
    """
    n = np.array(normals, dtype=np.float64)
    p = np.asarray(positions, dtype=np.float64)
    c = np.asarray(viewpoints, dtype=np.float64)
    if c.shape != p.shape or n.shape != p.shape:
        raise FabScanError(f"viewpoints {c.shape} and normals {n.shape} must match the points {p.shape}")
    flip = np.einsum("ij,ij->i", n, c - p) < 0
    n[flip] *= -1.0
    return n, int(flip.sum())


def largest_body(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The connected piece (by shared vertices) with the most faces, vertices re-indexed; (V,3), (F,3)."""
    v = np.asarray(vertices)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return v[:0], f
    e = f[:, [0, 1, 1, 2]].reshape(-1, 2)
    graph = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(v), len(v)))
    _, labels = connected_components(graph, directed=False)
    face_label = labels[f[:, 0]]
    keep = face_label == np.bincount(face_label).argmax()
    f = f[keep]
    used, f_new = np.unique(f, return_inverse=True)
    return v[used], f_new.reshape(-1, 3)


def weld_close_vertices(vertices: np.ndarray, faces: np.ndarray,
                        tol_mm: float = WELD_MM) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices closer than `tol_mm` into their mean and drop the faces that collapse.

    vertices (V,3) mm, faces (F,3). A file stores float32 positions, and a reader that merges equal
    positions would otherwise join two such vertices and make the mesh non-manifold. Faces that become
    identical (a collapsed sliver pocket) are removed in pairs. Returns (V',3) float64 and (F',3) int64;
    the caller checks the result (:func:`check_mesh`).
    """
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    pairs = cKDTree(v).query_pairs(tol_mm, output_type="ndarray")
    if len(pairs) == 0:
        return v, f
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(v), len(v)))
    n, labels = connected_components(graph, directed=False)
    count = np.bincount(labels, minlength=n).astype(np.float64)
    v = np.stack([np.bincount(labels, weights=v[:, i], minlength=n) for i in range(3)], axis=1) / count[:, None]
    f = labels[f]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    _, inverse, counts = np.unique(np.sort(f, axis=1), axis=0, return_inverse=True, return_counts=True)
    f = f[counts[inverse.reshape(-1)] == 1]
    used, f = np.unique(f, return_inverse=True)
    return v[used], f.reshape(-1, 3)


def _manifold(vertices: np.ndarray, faces: np.ndarray):
    import manifold3d

    # nanobind wants writable C-contiguous arrays of exactly these dtypes
    return manifold3d.Manifold(manifold3d.Mesh64(vert_properties=np.array(vertices, dtype=np.float64, order="C"),
                                                 tri_verts=np.array(faces, dtype=np.uint64, order="C")))


def _to_manifold(vertices: np.ndarray, faces: np.ndarray):
    import manifold3d

    m = _manifold(vertices, faces)
    if m.status() != manifold3d.Error.NoError:
        raise FabScanError(f"the surface is not a closed manifold ({m.status().name}); cannot clip it")
    return m


def clip_to_height(vertices: np.ndarray, faces: np.ndarray, z_bottom_mm: float | None,
                   z_top_mm: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Cut a closed manifold mesh to z_bottom_mm <= z <= z_top_mm with flat caps (exact plane trims).

    vertices (V,3) mm in the turntable frame, faces (F,3); either bound may be None (no cut there).
    Returns the largest closed piece left, vertices (V,3) float64 mm, faces (F,3) int64.
    """
    m = _to_manifold(vertices, faces)
    if z_bottom_mm is not None:
        m = m.trim_by_plane((0.0, 0.0, 1.0), float(z_bottom_mm))       # keeps z >= z_bottom
    if z_top_mm is not None:
        m = m.trim_by_plane((0.0, 0.0, -1.0), -float(z_top_mm))        # keeps z <= z_top
    parts = m.decompose()
    if not parts:
        raise FabScanError("nothing of the surface is left inside the scanned height range")
    m = max(parts, key=lambda p: p.volume())
    mesh = m.to_mesh64()
    return np.array(mesh.vert_properties[:, :3], dtype=np.float64), np.array(mesh.tri_verts, dtype=np.int64)


def scanned_top_mm(z: np.ndarray, window_mm: float = 0.25) -> float:
    """Height (mm) where the scan's points end at the top, robust to noise: the highest z at which the
    density of points along z is still half its value 1.5-3 mm below the top (the middle of the noisy step).
    The highest point alone sits ~3 noise sigmas above the true rim. z: (N,) mm."""
    z = np.sort(np.asarray(z, dtype=np.float64))
    z_max = z[-1]
    plateau = np.count_nonzero((z > z_max - 3.0) & (z <= z_max - 1.5)) / 1.5      # points per mm
    band = z[z > z_max - 3.0]
    if plateau * 2 * window_mm < 20:   # too few points to see a density: keep the highest point
        return float(z_max)
    counts = np.searchsorted(band, band + window_mm) - np.searchsorted(band, band - window_mm)
    dense = np.flatnonzero(counts >= 0.5 * plateau * 2 * window_mm)
    return float(band[dense[-1]]) if len(dense) else float(z_max)


# ---------------------------------------------------------------- the whole step


@dataclass(frozen=True)
class ScanMesh:
    """A meshed scan: vertices (V,3) float64 mm and faces (F,3) int64 in the turntable frame, its
    :class:`MeshCheck`, and how it was made (Poisson depth, the clip heights in mm, seconds per step)."""

    vertices: np.ndarray
    faces: np.ndarray
    check: MeshCheck
    depth: int
    z_bottom_mm: float | None
    z_top_mm: float | None
    seconds: dict[str, float] = field(default_factory=dict)
    normals_flipped: int = 0  # normals turned to face their camera (0 without viewpoints)


def mesh_turntable_scan(cloud: PointCloud, *, depth: int | None = None,
                        screening_weight: float = SCREENING_WEIGHT, viewpoints: np.ndarray | None = None,
                        table_z_mm: float = 0.0, stand_tolerance_mm: float = 3.0, clip_bottom: bool = True,
                        clip_top: bool = True, expected_genus: int = 0) -> ScanMesh:
    """A single closed, manifold, outward-wound mesh of a turntable scan.

    cloud: points in the turntable frame, mm, ideally filtered (:func:`reconstruct.pointcloud.filter_scan`);
    normals are estimated (PCA, oriented away from the axis) when the cloud has none.
    depth: Poisson octree depth; None picks it from the point spacing (:func:`poisson_depth_for`).
    viewpoints: (N,3) mm, turntable frame: the camera centre each point was seen from
    (:func:`camera_viewpoints`); the normals are turned to face it before Poisson. Without it the
    normals are used as they are (oriented away from the axis), which fails on surfaces facing the axis.
    The bottom is cut at the table plane `table_z_mm` when the lowest point is within `stand_tolerance_mm`
    of it (the object stands on the plate), else at the lowest point; the top is cut at the highest point
    (`clip_top`, at :func:`scanned_top_mm`, robust to noise), which closes an unseen top with a flat cap and
    leaves a scanned top as it was.
    Returns a :class:`ScanMesh`; its `check` says whether the mesh is fit to write (it does not raise on a
    failed check, the writer refuses). Raises FabScanError for an empty or too small cloud.
    """
    seconds: dict[str, float] = {}
    if len(cloud) == 0:
        raise FabScanError("no points left after filtering — nothing to mesh")
    if len(cloud) < MIN_POINTS:
        raise FabScanError(f"only {len(cloud)} points left after filtering — too few to mesh (need {MIN_POINTS})")
    t = time.perf_counter()
    if cloud.normals is None:
        cloud = estimate_normals(cloud)
        seconds["normals"] = time.perf_counter() - t
    p = cloud.positions
    normals = cloud.normals
    flipped = 0
    if viewpoints is not None:
        normals, flipped = orient_normals_to_viewpoints(p, normals, viewpoints)
    if depth is None:
        sigma = float(np.median(cloud.sigma)) if cloud.sigma is not None else None
        depth = poisson_depth_for(p, sigma)

    t = time.perf_counter()
    v, f = poisson_reconstruct(p, normals, depth, screening_weight)
    seconds["poisson"] = time.perf_counter() - t
    if len(f) == 0:
        raise FabScanError("the surface reconstruction returned no surface — are the normals oriented?")
    t = time.perf_counter()
    v, f = largest_body(v, f)
    z_lo = float(p[:, 2].min())
    z_bottom = (table_z_mm if z_lo - table_z_mm <= stand_tolerance_mm else z_lo) if clip_bottom else None
    z_top = scanned_top_mm(p[:, 2]) if clip_top else None
    if z_bottom is not None or z_top is not None:
        v, f = clip_to_height(v, f, z_bottom, z_top)
    v, f = weld_close_vertices(v, f)
    seconds["clip"] = time.perf_counter() - t
    t = time.perf_counter()
    check = check_mesh(v, f, expected_genus)
    seconds["check"] = time.perf_counter() - t
    return ScanMesh(v, f, check, int(depth), z_bottom, z_top, seconds, flipped)
