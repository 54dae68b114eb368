"""Writing point clouds (PLY, PCD, PTS) and meshes (STL, OBJ, PLY), atomically.

Coordinates are written as given: the turntable frame in mm (the object stands on z = 0 at the origin),
unless a mesh is moved into the all-positive octant for STL (`positive_octant=True`). Every file is
written to a temporary file in the target's folder and renamed over the target, so a crash or a full
disk never leaves a half-written file under the final name.

Formats and who writes them:
- PLY (binary little-endian by default, or ASCII): trimesh's PLY exporter. Point clouds carry x y z,
  nx ny nz, red green blue alpha, and the extra per-point properties ``sigma`` (mm), ``frame``, ``laser``,
  ``pixel_u``, ``pixel_v`` when present. Positions are float32 (as PLY tools expect; ~1e-5 mm at 200 mm).
- PCD (PCL's format v0.7, binary or ASCII): no installed library writes it, so :func:`write_pcd` is a small
  writer here, with :func:`read_pcd` to read it back. Fields x y z, normal_x normal_y normal_z, rgb (PCL's
  packed 0x00RRGGBB in a float32), sigma, frame, laser.
- PTS (Leica's text format, as the FabScan thesis exports it): a first line with the point count, then
  ``x y z`` or ``x y z r g b`` per line (the thesis' two layouts; CloudCompare reads both), or with
  ``leica_intensity=True`` Leica's full ``x y z intensity r g b`` (intensity -2048..2047 from the grey
  value of the colour). Written with numpy's ``savetxt``.
- STL (binary by default, or ASCII), OBJ, PLY meshes: trimesh's exporters, after :func:`check_mesh`.
"""

from __future__ import annotations

import io
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calib.errors import FabScanError
from calib.fileformat import default_file_mode
from reconstruct.mesh import MeshCheck, check_mesh
from reconstruct.pointcloud import PointCloud

__all__ = [
    "atomic_write_bytes",
    "write_point_cloud",
    "write_ply_points",
    "write_pcd",
    "read_pcd",
    "write_pts",
    "MeshWrite",
    "write_mesh",
]

POINT_FORMATS = ("ply", "pcd", "pts")
MESH_FORMATS = ("stl", "obj", "ply")


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write `data` to `path` through a temporary file in the same folder, fsynced, then renamed over it."""
    path = Path(path)
    if not path.parent.is_dir():
        raise FabScanError(f"cannot write {path}: folder {path.parent} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, default_file_mode())
        os.replace(tmp, path)
    except OSError as e:
        Path(tmp).unlink(missing_ok=True)
        raise FabScanError(f"cannot write {path}: {e.strerror or e}") from e
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _format_of(path: Path, fmt: str | None, allowed: tuple[str, ...]) -> str:
    fmt = (fmt or path.suffix.lstrip(".")).lower()
    if fmt not in allowed:
        raise FabScanError(f"cannot write {path.name}: unknown format '{fmt}' (use one of {', '.join(allowed)})")
    return fmt


def _require_points(cloud: PointCloud) -> None:
    if len(cloud) == 0:
        raise FabScanError("no points to write — the point cloud is empty")


# ---------------------------------------------------------------- point clouds


def write_point_cloud(path: str | Path, cloud: PointCloud, *, fmt: str | None = None, ascii: bool = False,
                      leica_intensity: bool = False) -> Path:
    """Write a point cloud (turntable frame, mm); the format comes from `fmt` or the suffix (.ply .pcd .pts).

    PLY and PCD are binary unless `ascii`; PTS is always text (`leica_intensity` adds Leica's column).
    """
    path = Path(path)
    fmt = _format_of(path, fmt, POINT_FORMATS)
    if fmt == "ply":
        return write_ply_points(path, cloud, ascii=ascii)
    if fmt == "pcd":
        return write_pcd(path, cloud, ascii=ascii)
    return write_pts(path, cloud, leica_intensity=leica_intensity)


def write_ply_points(path: str | Path, cloud: PointCloud, *, ascii: bool = False) -> Path:
    """PLY point cloud with positions, normals, colours and per-point sigma/frame/laser/pixel, via trimesh."""
    import trimesh
    from trimesh.exchange.ply import export_ply

    _require_points(cloud)
    # A trimesh PointCloud has no faces element (a Trimesh with zero faces breaks trimesh's ASCII writer);
    # the exporter reads normals and extra properties from these two attributes when they exist.
    pc = trimesh.PointCloud(cloud.positions, colors=cloud.colors)
    attrs: dict[str, np.ndarray] = {}
    if cloud.sigma is not None:
        attrs["sigma"] = cloud.sigma.astype(np.float32)
    if cloud.sigma_noise is not None:
        attrs["sigma_noise"] = cloud.sigma_noise.astype(np.float32)
    if cloud.frame is not None:
        attrs["frame"] = cloud.frame.astype(np.int32)
    if cloud.laser is not None:
        attrs["laser"] = cloud.laser.astype(np.int32)
    if cloud.pixel is not None:
        attrs["pixel_u"] = cloud.pixel[:, 0].astype(np.float32)
        attrs["pixel_v"] = cloud.pixel[:, 1].astype(np.float32)
    pc.vertex_attributes = attrs
    if cloud.normals is not None:
        pc.vertex_normals = cloud.normals
    data = export_ply(pc, encoding="ascii" if ascii else "binary", vertex_normal=cloud.normals is not None)
    return atomic_write_bytes(path, data)


def _pcd_fields(cloud: PointCloud) -> list[tuple[str, np.dtype, np.ndarray]]:
    cols = [("x", np.float32, cloud.positions[:, 0]), ("y", np.float32, cloud.positions[:, 1]),
            ("z", np.float32, cloud.positions[:, 2])]
    if cloud.normals is not None:
        cols += [(f"normal_{a}", np.float32, cloud.normals[:, i]) for i, a in enumerate("xyz")]
    if cloud.colors is not None:
        c = cloud.colors.astype(np.uint32)
        packed = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]
        cols.append(("rgb", np.float32, packed.view(np.float32)))  # PCL's packed colour, bits in a float
    if cloud.sigma is not None:
        cols.append(("sigma", np.float32, cloud.sigma))
    if cloud.sigma_noise is not None:
        cols.append(("sigma_noise", np.float32, cloud.sigma_noise))
    if cloud.frame is not None:
        cols.append(("frame", np.int32, cloud.frame))
    if cloud.laser is not None:
        cols.append(("laser", np.int32, cloud.laser))
    return cols


def write_pcd(path: str | Path, cloud: PointCloud, *, ascii: bool = False) -> Path:
    """PCD v0.7 (PCL), binary or ASCII, one record per point (WIDTH = N, HEIGHT = 1), turntable frame, mm.

    Written here because no installed library writes PCD; :func:`read_pcd` reads it back.
    """
    _require_points(cloud)
    cols = _pcd_fields(cloud)
    n = len(cloud)
    type_char = {np.dtype(np.float32): "F", np.dtype(np.int32): "I"}
    header = "\n".join([
        "# .PCD v0.7 - Point Cloud Data file format",
        "VERSION 0.7",
        "FIELDS " + " ".join(c[0] for c in cols),
        "SIZE " + " ".join("4" for _ in cols),
        "TYPE " + " ".join(type_char[np.dtype(c[1])] for c in cols),
        "COUNT " + " ".join("1" for _ in cols),
        f"WIDTH {n}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {n}",
        f"DATA {'ascii' if ascii else 'binary'}", ""])
    rec = np.empty(n, dtype=[(name, "<f4" if dt is np.float32 else "<i4") for name, dt, _ in cols])
    for name, dt, values in cols:
        rec[name] = values.astype(dt) if values.dtype != np.float32 or dt is not np.float32 else values
    if ascii:
        body = io.StringIO()
        # %.9g round-trips every float32, including PCL's packed colours (which are denormal floats)
        np.savetxt(body, rec, fmt=["%.9g" if dt is np.float32 else "%d" for _, dt, _ in cols])
        data = header.encode("ascii") + body.getvalue().encode("ascii")
    else:
        data = header.encode("ascii") + rec.tobytes()
    return atomic_write_bytes(path, data)


def read_pcd(path: str | Path) -> dict[str, np.ndarray]:
    """Read a PCD file's fields (ASCII or binary, not binary_compressed) into arrays keyed by field name,
    plus ``colors`` (N,3) uint8 unpacked from a packed ``rgb`` field."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise FabScanError(f"cannot read {path}: {e.strerror or e}") from e
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise FabScanError(f"{path}: not a PCD file (no DATA line)")
        line = raw[pos:end].decode("ascii", "replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    try:
        names, sizes, types = header["FIELDS"], [int(s) for s in header["SIZE"]], header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(names))]
        n = int(header["POINTS"][0])
    except (KeyError, ValueError, IndexError) as e:
        raise FabScanError(f"{path}: malformed PCD header ({e})") from e
    kinds = {"F": "f", "I": "i", "U": "u"}
    dtype = np.dtype([(nm, f"<{kinds[t]}{s}", (c,) if c > 1 else ()) for nm, s, t, c in zip(names, sizes, types, counts)])
    mode = header["DATA"][0].lower()
    if mode == "binary":
        rec = np.frombuffer(raw, dtype=dtype, count=n, offset=pos)
    elif mode == "ascii":
        table = np.loadtxt(io.BytesIO(raw[pos:]), dtype=np.float64, ndmin=2)
        rec = np.empty(n, dtype=dtype)
        col = 0
        for nm, t, c in zip(names, types, counts):
            vals = table[:, col:col + c].squeeze(axis=1) if c == 1 else table[:, col:col + c]
            rec[nm] = vals.astype(np.float32).astype(rec.dtype[nm].base) if t == "F" else vals.astype(np.int64)
            col += c
    else:
        raise FabScanError(f"{path}: PCD data mode '{mode}' is not supported (ascii or binary only)")
    out = {nm: np.array(rec[nm]) for nm in names}
    if "rgb" in out:
        packed = out["rgb"].astype(np.float32).view(np.uint32) if out["rgb"].dtype.kind == "f" else out["rgb"].astype(np.uint32)
        out["colors"] = np.c_[(packed >> 16) & 255, (packed >> 8) & 255, packed & 255].astype(np.uint8)
    return out


def write_pts(path: str | Path, cloud: PointCloud, *, leica_intensity: bool = False) -> Path:
    """PTS text: a count line, then ``x y z`` (no colours) or ``x y z r g b`` per point, mm, turntable frame;
    with `leica_intensity` Leica's ``x y z intensity r g b`` (intensity = grey value scaled to -2048..2047)."""
    _require_points(cloud)
    p = cloud.positions
    fmt = ["%.6f"] * 3
    table: list[np.ndarray] = [p]
    if leica_intensity:
        c = cloud.colors if cloud.colors is not None else np.full((len(p), 3), 255, np.uint8)
        grey = c.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
        table += [np.round(grey / 255.0 * 4095.0 - 2048.0)[:, None], c]
        fmt += ["%d"] * 4
    elif cloud.colors is not None:
        table.append(cloud.colors)
        fmt += ["%d"] * 3
    body = io.StringIO()
    np.savetxt(body, np.column_stack([t.astype(np.float64) for t in table]), fmt=fmt, header=str(len(p)),
               comments="")
    return atomic_write_bytes(path, body.getvalue().encode("ascii"))


# ---------------------------------------------------------------- meshes


@dataclass(frozen=True)
class MeshWrite:
    """What :func:`write_mesh` wrote: the file, its format, the mesh check, and the offset (3,) mm that
    was added to every vertex (zero unless moved into the positive octant)."""

    path: Path
    fmt: str
    check: MeshCheck
    offset_mm: np.ndarray
    colours: bool = False  # per-vertex colours were written (PLY, OBJ)


def write_mesh(path: str | Path, vertices: np.ndarray, faces: np.ndarray, *, fmt: str | None = None,
               ascii: bool = False, positive_octant: bool = False, margin_mm: float = 1.0,
               require_closed: bool = True, expected_genus: int = 0,
               vertex_colors: np.ndarray | None = None, check: MeshCheck | None = None) -> MeshWrite:
    """Check a mesh and write it as STL (binary, or ASCII with `ascii`), OBJ or PLY, via trimesh.

    vertices (V,3) mm in the turntable frame, faces (F,3) int, wound outward. The format comes from `fmt`
    or the suffix. With `positive_octant` the mesh is moved so that its lowest corner sits at
    (`margin_mm`, `margin_mm`, `margin_mm`), as the STL specification asks (all coordinates positive).
    vertex_colors: (V,3) uint8 RGB per vertex, written by PLY (red green blue alpha per vertex) and OBJ
    (``v x y z r g b``, 0..1); STL has no colours. Unless `require_closed` is False, a mesh that fails
    :func:`check_mesh` is not written: FabScanError. ``check``: the caller's :func:`check_mesh` of these
    very arrays, to save checking twice (the mesh is checked again when it is moved into the positive
    octant: float32 may merge vertices there that it kept apart at the origin).
    """
    import trimesh

    path = Path(path)
    fmt = _format_of(path, fmt, MESH_FORMATS)
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if check is None or positive_octant or check.n_faces != len(f) or check.expected_genus != expected_genus:
        check = check_mesh(v + (margin_mm - v.min(axis=0) if positive_octant and len(v) else 0.0), f, expected_genus)
    if require_closed and not check.ok:
        raise FabScanError(f"refusing to write {path.name}: " + "; ".join(check.problems()))
    offset = np.zeros(3)
    if positive_octant and len(v):
        offset = margin_mm - v.min(axis=0)
        v = v + offset
    mesh = trimesh.Trimesh(vertices=v, faces=f, process=False, validate=False)
    colours = vertex_colors is not None and fmt in ("ply", "obj")
    if colours:
        c = np.asarray(vertex_colors)
        if c.shape != (len(v), 3):
            raise FabScanError(f"vertex colours must be ({len(v)}, 3), got {c.shape}")
        mesh.visual.vertex_colors = np.c_[c.astype(np.uint8), np.full(len(v), 255, np.uint8)]
    file_type = {"stl": "stl_ascii" if ascii else "stl", "obj": "obj", "ply": "ply"}[fmt]
    kwargs = {"encoding": "ascii" if ascii else "binary"} if fmt == "ply" else {}
    if fmt == "obj":
        kwargs = {"include_color": colours, "include_normals": False, "include_texture": False}
    data = mesh.export(file_type=file_type, **kwargs)
    if isinstance(data, str):
        data = data.encode("utf-8")
    atomic_write_bytes(path, data)
    return MeshWrite(path, fmt, check, offset, colours)
