"""Scans of one object in several poses → one registered, merged, meshed object (``reconstruct merge``).

Each pose is a ``reconstruct`` result (its points file and ``reconstruct-report.json``), or a scan
capture that is reconstructed first with a given rig. Every pose is registered into the first pose's
turntable frame (mm, z up, the object resting on z = 0 as it stood in the first pose) with
:func:`reconstruct.register.register_clouds`: each against the union of the poses registered so far, a
pose that overlaps none of them yet being tried again after the others. The points are merged, meshed
(screened Poisson, :func:`reconstruct.mesh.mesh_turntable_scan`: a union of poses is no single range
grid) and coloured from the nearest point.

Refused with one line and nothing written: a missing input, an empty or unreadable points file, poses
reconstructed with different rigs (``rig_sha256`` of their reports, :func:`calib.rig_identity.rig_sha256`),
a pose that overlaps no other, an ambiguous fit (a symmetric object), a pose that does not fit.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calib.errors import FabScanError, FormatError
from calib.fileformat import (FolderLock, OutputError, Publication, cannot_write, check_format, make_folder,
                              read_json, write_json_atomic)
from reconstruct.pointcloud import PointCloud, merge_clouds
from reconstruct.register import Registration, RegistrationOptions, register_clouds, transform_cloud

__all__ = [
    "MERGE_REPORT_FORMAT",
    "MergeOptions",
    "PoseScan",
    "MergeResult",
    "read_points",
    "read_pose",
    "register_poses",
    "merge_poses",
    "merge_scans",
]

MERGE_REPORT_FORMAT = "fabscan.merge-report/1"
MERGE_MESH_FORMATS = {"ply": "mesh.ply", "stl": "mesh.stl", "obj": "mesh.obj"}
REPORT_NAME = "reconstruct-report.json"


@dataclass
class MergeOptions:
    """What :func:`merge_scans` does. registration: :class:`RegistrationOptions`; mesh: mesh the union;
    mesh_format: ``ply`` (binary, vertex colours), ``stl`` or ``obj``; mesh_depth: Poisson depth (None:
    from the point spacing, then one and two coarser until the mesh passes its check); overwrite: replace
    result files in the output folder that no earlier merge wrote."""

    registration: RegistrationOptions = field(default_factory=RegistrationOptions)
    mesh: bool = True
    mesh_format: str = "ply"
    mesh_depth: int | None = None
    overwrite: bool = False

    def check(self) -> None:
        """Refuse options that make no sense, in one line."""
        self.registration.check()
        if self.mesh_format not in MERGE_MESH_FORMATS:
            raise FabScanError(f"mesh format '{self.mesh_format}' is not one of {', '.join(MERGE_MESH_FORMATS)}")
        if self.mesh_depth is not None and not 4 <= self.mesh_depth <= 12:
            raise FabScanError(f"the Poisson depth must be 4..12, got {self.mesh_depth}")


@dataclass
class PoseScan:
    """One pose: a name for messages, its cloud (its own turntable frame, mm), the rig fingerprint, where
    it came from."""

    name: str
    cloud: PointCloud
    rig_sha256: str
    points_path: Path
    report_path: Path | None = None


# ---------------------------------------------------------------- reading


def read_points(path: Path | str) -> PointCloud:
    """A points file ``reconstruct`` wrote (PLY, binary or ASCII): positions, normals, colours, ``sigma``
    and ``sigma_noise`` when present (turntable frame, mm). One-line FormatError for a missing, empty,
    unreadable or pointless file."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path}: no such points file")
    if path.stat().st_size == 0:
        raise FormatError(f"{path}: is empty")
    if path.suffix.lower() != ".ply":
        raise FormatError(f"{path}: merge reads PLY points (reconstruct --format ply), not '{path.suffix}'")
    try:
        geom = trimesh.load(str(path), process=False)
    except Exception as e:  # trimesh raises many kinds on a bad file
        raise FormatError(f"{path}: not a readable PLY file ({type(e).__name__}: {e})") from None
    raw = getattr(geom, "metadata", {}).get("_ply_raw") or {}
    data = raw.get("vertex", {}).get("data") if "vertex" in raw else None
    if data is None or not data.dtype.names or len(data) == 0:
        raise FormatError(f"{path}: holds no points")
    names = data.dtype.names

    def col(*keys: str) -> np.ndarray | None:
        if all(k in names for k in keys):
            return np.column_stack([np.asarray(data[k], float).reshape(-1) for k in keys])
        return None

    pos = col("x", "y", "z")
    if pos is None:
        raise FormatError(f"{path}: has no x y z")
    normals = col("nx", "ny", "nz")
    if normals is not None:
        ln = np.linalg.norm(normals, axis=1, keepdims=True)
        normals = np.where(ln > 0, normals / np.maximum(ln, 1e-12), 0.0)
    colours = col("red", "green", "blue")
    sig = col("sigma")
    sig_n = col("sigma_noise")
    return PointCloud(pos, normals=normals, colors=None if colours is None else colours.astype(np.uint8),
                      sigma=None if sig is None else sig[:, 0], sigma_noise=None if sig_n is None else sig_n[:, 0])


def read_pose(path: Path | str, name: str | None = None) -> PoseScan:
    """A pose from a ``reconstruct`` output folder (or its points file): the points and the rig fingerprint
    its report records (computed from the rig the report names when the report predates ``rig_sha256``)."""
    path = Path(path)
    if not path.exists():
        raise FormatError(f"{path}: no such file or folder")
    if path.is_dir():
        report_path = path / REPORT_NAME
        if not report_path.is_file():
            raise FormatError(f"{path}: holds no {REPORT_NAME} (is it a reconstruct output folder? a capture needs --rig)")
    else:
        report_path = path.parent / REPORT_NAME
        if not report_path.is_file():
            raise FormatError(f"{path}: no {REPORT_NAME} beside it, so which rig made it is unknown")
    report = read_json(report_path)
    check_format(report, report_path, "fabscan.reconstruct-report", 1)
    listed = (report.get("points") or {}).get("file", "points.ply") if isinstance(report.get("points"), dict) \
        else "points.ply"
    if not isinstance(listed, str) or not listed or Path(listed).name != listed:
        raise FormatError(f"{report_path}: points.file = {listed!r}: must be a file name in its folder")
    points_path = path if path.is_file() else path / listed
    if not points_path.is_file():
        raise FormatError(f"{points_path}: no such points file")
    if points_path.stat().st_size == 0:
        raise FormatError(f"{points_path}: is empty")
    if "files" in report:  # the report is its result's manifest (reconstruct since the reliable work)
        from reconstruct.scan import check_result

        check_result(report_path.parent)
    cloud = read_points(points_path)
    sha = report.get("rig_sha256")
    if sha is not None and not (isinstance(sha, str) and len(sha) == 64
                                and all(c in "0123456789abcdef" for c in sha)):
        raise FormatError(f"{report_path}: rig_sha256 = {str(sha)[:70]!r}: must be 64 hexadecimal digits")
    if not sha:
        rig_file = Path(str(report.get("rig", "")))
        if not rig_file.is_file():
            raise FormatError(f"{report_path}: records no rig_sha256 and its rig {rig_file} is gone: "
                              "cannot tell which rig made it (reconstruct it again)")
        from calib.rig import read_rig
        from calib.rig_identity import rig_sha256

        sha = rig_sha256(read_rig(rig_file))
    return PoseScan(name or (path.name if path.is_dir() else path.parent.name), cloud, str(sha), points_path,
                    report_path)


def check_same_rig(poses: list[PoseScan]) -> None:
    """FabScanError (one line) when the poses were reconstructed with different rigs."""
    first = poses[0]
    for p in poses[1:]:
        if p.rig_sha256 != first.rig_sha256:
            raise FabScanError(f"{p.name} was reconstructed with another rig than {first.name} (rig_sha256 "
                               f"{p.rig_sha256[:12]}… against {first.rig_sha256[:12]}…): poses must share one "
                               "calibration")


# ---------------------------------------------------------------- registering and merging


def register_poses(poses: list[PoseScan], options: RegistrationOptions | None = None
                   ) -> list[Registration | None]:
    """Register every pose into the first's frame: ``result[k]`` maps pose k's frame to pose 0's
    (``result[0]`` is None). Each is registered against the union of those placed so far; one that cannot
    be placed yet is tried again once the others are. Raises FabScanError (one line) with the first
    problem of a pose that cannot be placed at all."""
    if len(poses) < 2:
        raise FabScanError("merge needs at least two poses")
    options = options or RegistrationOptions()
    placed: dict[int, PointCloud] = {0: poses[0].cloud}
    results: list[Registration | None] = [None] * len(poses)
    pending = list(range(1, len(poses)))
    while pending:
        failed: dict[int, Registration] = {}
        progress = False
        for k in list(pending):
            names = " + ".join(poses[i].name for i in sorted(placed))
            target = merge_clouds([placed[i] for i in sorted(placed)])
            reg = register_clouds(target, poses[k].cloud, options, target_name=names, source_name=poses[k].name)
            if reg.trusted:
                results[k] = reg
                placed[k] = transform_cloud(poses[k].cloud, reg.R_target_source, reg.t_target_source)
                pending.remove(k)
                progress = True
            else:
                failed[k] = reg
        if not progress:
            k = pending[0]
            raise FabScanError(failed[k].problems[0] + " — nothing merged")
    return results


def merge_poses(poses: list[PoseScan], registrations: list[Registration | None]) -> PointCloud:
    """The union of the poses' points in the first pose's frame (positions, normals, colours and σ where
    every pose has them)."""
    clouds = []
    for p, reg in zip(poses, registrations):
        c = PointCloud(p.cloud.positions, normals=p.cloud.normals, colors=p.cloud.colors, sigma=p.cloud.sigma,
                       sigma_noise=p.cloud.sigma_noise)
        if reg is not None:
            c = transform_cloud(c, reg.R_target_source, reg.t_target_source)
        clouds.append(c)
    return merge_clouds(clouds)


@dataclass
class MergeResult:
    """What :func:`merge_scans` wrote (final paths), the merged cloud, the mesh and the report."""

    points_path: Path
    mesh_path: Path | None
    report_path: Path
    cloud: PointCloud
    registrations: list[Registration | None]
    mesh: Any | None
    report: dict[str, Any]


def _mesh(cloud: PointCloud, options: MergeOptions):
    from reconstruct.mesh import mesh_turntable_scan, poisson_depth_for

    if options.mesh_depth is not None:
        depths = [options.mesh_depth]
    else:
        sigma = float(np.median(cloud.sigma)) if cloud.sigma is not None else None
        d = poisson_depth_for(cloud.positions, sigma)
        depths = [x for x in (d, d - 1, d - 2) if x >= 5] or [5]
    attempts = []
    mesh = None
    for depth in depths:
        mesh = mesh_turntable_scan(cloud, depth=depth)  # the first pose stands on the table: its bottom is z = 0
        attempts.append({"depth": mesh.depth, "ok": mesh.check.ok, "problems": mesh.check.problems()})
        if mesh.check.ok:
            break
    return mesh, attempts


def _write_mesh(path: Path, fmt: str, vertices: np.ndarray, faces: np.ndarray, cloud: PointCloud) -> bool:
    """Write the mesh; PLY gets vertex colours from the nearest merged point. Returns whether coloured."""
    import trimesh
    from scipy.spatial import cKDTree

    from reconstruct.export import atomic_write_bytes

    colours = None
    if cloud.colors is not None and fmt in ("ply", "obj"):
        _, j = cKDTree(cloud.positions).query(vertices, k=1, workers=-1)
        colours = np.column_stack([cloud.colors[j], np.full(len(j), 255, np.uint8)])
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, vertex_colors=colours, process=False, validate=False)
    data = mesh.export(file_type=fmt, **({"encoding": "binary"} if fmt == "ply" else {}))
    atomic_write_bytes(path, data.encode("utf-8") if isinstance(data, str) else data)
    return colours is not None


def merge_scans(inputs: list[Path | str], out_dir: Path | str, options: MergeOptions | None = None, *,
                rig: Path | str | None = None, names: list[str] | None = None) -> MergeResult:
    """Register, merge and mesh scans of one object in several poses into ``out_dir``.

    inputs: ``reconstruct`` output folders (or their points files), or scan captures when ``rig`` is given
    (each is reconstructed first, without a mesh; its result is kept in ``out_dir/poses/NAME``).
    Writes ``points.ply`` (the union, first pose's turntable frame, mm), the mesh (``mesh.ply`` with
    vertex colours by default) and ``merge-report.json`` (:data:`MERGE_REPORT_FORMAT`, the result's
    manifest: its files with their sizes and SHA-256). Raises FabScanError (one line) on bad input or a
    registration that cannot be trusted, writing nothing.

    As ``reconstruct`` does (:func:`reconstruct.scan.reconstruct_capture`): ``out_dir`` is locked for the run
    (:class:`calib.fileformat.FolderLock`; a second run into it is refused naming this one), result files in
    it that no earlier merge wrote are not replaced without ``options.overwrite``, a folder holding a
    ``reconstruct`` result is refused (its report would no longer name its files), and the files are made in
    a hidden ``.fabscan-merge-*.part`` folder in it and published as one (:class:`calib.fileformat.Publication`):
    a run killed at any moment leaves the earlier result or the new one, never a mix.
    """
    options = options or MergeOptions()
    options.check()
    t0 = time.perf_counter()
    seconds: dict[str, float] = {}
    inputs = [Path(p) for p in inputs]
    if len(inputs) < 2:
        raise FabScanError("merge needs at least two poses")
    for p in inputs:
        if not p.exists():
            raise FormatError(f"{p}: no such file or folder")
    names = names or _names(inputs)
    out_dir = Path(out_dir)
    for p in inputs:
        if out_dir.resolve() in (p.resolve(), *p.resolve().parents):
            raise FabScanError(f"{out_dir}: is (or holds) the pose {p}: give another output folder")
    check_merge_output_folder(out_dir, options.overwrite)
    captures = [p.is_dir() and (p / "capture.json").is_file() for p in inputs]
    if any(captures) and rig is None:
        p = inputs[captures.index(True)]
        raise FabScanError(f"{p}: is a scan capture: give --rig to reconstruct it, or merge its reconstruct output")
    # the poses that are already reconstructed are read (and refused) before anything is made
    poses: list[PoseScan | None] = [None if c else read_pose(p, n) for p, n, c in zip(inputs, names, captures)]
    if not any(captures):
        check_same_rig([p for p in poses if p is not None])
    created = not out_dir.exists()
    try:
        with FolderLock(out_dir, "reconstruct merge"):
            check_merge_output_folder(out_dir, options.overwrite)  # again: under the lock
            staging = Path(tempfile.mkdtemp(prefix=".fabscan-merge-", suffix=".part", dir=out_dir))
            try:
                return _merge(inputs, names, poses, out_dir, staging, options, rig, seconds, t0)
            finally:
                shutil.rmtree(staging, ignore_errors=True)
    except OSError as e:
        raise cannot_write(out_dir, e) from None
    except BaseException:
        if created and out_dir.is_dir() and not (out_dir / MERGE_REPORT_NAME).exists():
            shutil.rmtree(out_dir, ignore_errors=True)  # the folder this run made, with nothing in it
        raise


MERGE_REPORT_NAME = "merge-report.json"
MERGE_RESULT_NAMES = sorted({"points.ply", MERGE_REPORT_NAME, *MERGE_MESH_FORMATS.values()})
"""The files a merge result consists of (and its ``poses/`` folder); a new result replaces or removes them."""


def check_merge_output_folder(out_dir: Path, overwrite: bool = False) -> None:
    """Refuse, in one line, an output folder that is a file or lies under one, one that holds a
    ``reconstruct`` result, or one whose merge result files no earlier merge wrote (no merge report) unless
    ``overwrite``. Other files in the folder are left alone."""
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputError(f"cannot write {out_dir}: is a file, not a folder")
    for parent in out_dir.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputError(f"cannot write {out_dir}: {parent} is a file, not a folder")
            break
    if not out_dir.is_dir():
        return
    if (out_dir / REPORT_NAME).is_file():
        raise FabScanError(f"{out_dir}: holds a reconstruct result ({REPORT_NAME}), which the merged points would "
                           "replace: give another output folder")
    if overwrite or (out_dir / MERGE_REPORT_NAME).is_file():
        return
    theirs = [n for n in MERGE_RESULT_NAMES if (out_dir / n).exists()] + (["poses/"] if (out_dir / "poses").exists()
                                                                         else [])
    if theirs:
        raise FabScanError(f"{out_dir}: holds {', '.join(theirs)} but no {MERGE_REPORT_NAME}: not a result of "
                           "reconstruct merge, so not replaced; give another folder, or --overwrite to replace them")


def _merge(inputs: list[Path], names: list[str], poses: list[PoseScan | None], out_dir: Path, staging: Path,
           options: MergeOptions, rig: Path | str | None, seconds: dict[str, float], t0: float) -> MergeResult:
    from reconstruct.export import write_ply_points
    from reconstruct.mesh import check_mesh
    from reconstruct.scan import file_digests

    for i, (p, name) in enumerate(zip(inputs, names)):
        if poses[i] is None:
            poses[i] = _reconstruct_pose(p, Path(rig), staging / "poses" / name, name)  # type: ignore[arg-type]
    done: list[PoseScan] = [p for p in poses if p is not None]
    seconds["read"] = time.perf_counter() - t0
    check_same_rig(done)
    t = time.perf_counter()
    regs = register_poses(done, options.registration)
    seconds["register"] = time.perf_counter() - t
    t = time.perf_counter()
    merged = merge_poses(done, regs)
    seconds["merge"] = time.perf_counter() - t
    mesh, attempts, mesh_info = None, [], {"requested": options.mesh}
    if options.mesh:
        t = time.perf_counter()
        mesh, attempts = _mesh(merged, options)
        seconds["mesh"] = time.perf_counter() - t
        if not mesh.check.ok:
            raise FabScanError("the merged mesh failed its check: " + "; ".join(mesh.check.problems())
                               + " — nothing written (try --mesh-depth)")
    write_ply_points(staging / "points.ply", merged)
    mesh_name = None
    if mesh is not None:
        mesh_name = MERGE_MESH_FORMATS[options.mesh_format]
        check = check_mesh(mesh.vertices, mesh.faces)
        coloured = _write_mesh(staging / mesh_name, options.mesh_format, mesh.vertices, mesh.faces, merged)
        mesh_info.update({"file": mesh_name, "format": options.mesh_format, "summary": check.summary(),
                          "ok": check.ok, "depth": mesh.depth, "attempts": attempts, "coloured": coloured,
                          "z_bottom_mm": mesh.z_bottom_mm, "z_top_mm": mesh.z_top_mm,
                          "mesher": "screened Poisson (a union of poses is not one range grid)"})
    seconds["total"] = time.perf_counter() - t0
    report = _report(done, regs, merged, mesh_info, seconds, inputs)
    files = ["points.ply"] + ([mesh_name] if mesh_name else [])
    pose_files = sorted(str(f.relative_to(staging)) for f in (staging / "poses").rglob("*")
                        if f.is_file() and not f.name.startswith(".")) if (staging / "poses").is_dir() else []
    report["files"] = file_digests(staging, files + pose_files)  # the report is the result's manifest
    write_json_atomic(staging / MERGE_REPORT_NAME, report)
    # publish: every file at once, the report among them; an earlier result's other files removed
    old_poses = sorted(str(f.relative_to(out_dir)) for f in (out_dir / "poses").rglob("*")
                       if f.is_file()) if (out_dir / "poses").is_dir() else []
    for rel in pose_files:
        make_folder((out_dir / rel).parent)
    with Publication(out_dir) as pub:
        for rel in files + pose_files + [MERGE_REPORT_NAME]:
            pub.add(staging / rel, out_dir / rel)
        for name in MERGE_RESULT_NAMES:
            if name not in files and name != MERGE_REPORT_NAME and (out_dir / name).exists():
                pub.remove(out_dir / name)
        for rel in old_poses:
            if rel not in pose_files:
                pub.remove(out_dir / rel)
    for d in sorted((out_dir / "poses").rglob("*"), reverse=True) if (out_dir / "poses").is_dir() else []:
        if d.is_dir() and not any(d.iterdir()):
            d.rmdir()  # a pose folder of an earlier result that this one has not
    return MergeResult(out_dir / "points.ply", out_dir / mesh_name if mesh_name else None,
                       out_dir / MERGE_REPORT_NAME, merged, regs, mesh, report)


def _names(inputs: list[Path]) -> list[str]:
    names = []
    for p in inputs:
        n = p.name if p.is_dir() else p.parent.name
        n = n or "pose"
        base, k = n, 2
        while n in names:
            n = f"{base}-{k}"
            k += 1
        names.append(n)
    return names


def _reconstruct_pose(capture: Path, rig: Path, out: Path, name: str) -> PoseScan:
    from reconstruct.scan import ReconstructOptions, reconstruct_capture

    res = reconstruct_capture(capture, rig, out, ReconstructOptions(mesh=False, progress=False))
    return PoseScan(name, read_points(res.points_path), str(res.report["rig_sha256"]), res.points_path,
                    res.report_path)


def _report(poses: list[PoseScan], regs: list[Registration | None], merged: PointCloud, mesh_info: dict,
            seconds: dict[str, float], inputs: list[Path]) -> dict[str, Any]:
    entries = []
    for p, reg, src in zip(poses, regs, inputs):
        e: dict[str, Any] = {"name": p.name, "input": str(src.resolve()), "points": len(p.cloud),
                             "rig_sha256": p.rig_sha256}
        if reg is None:
            e["registration"] = "reference: its turntable frame is the merged frame"
        else:
            e["registration"] = reg.to_dict()
        entries.append(e)
    return {
        "format": MERGE_REPORT_FORMAT,
        "frame": f"turntable frame of the first pose ({poses[0].name}) at step 0, mm",
        "rig_sha256": poses[0].rig_sha256,
        "poses": entries,
        "points": {"file": "points.ply", "count": len(merged), "colours": merged.colors is not None,
                   "sigma": merged.sigma is not None},
        "mesh": mesh_info,
        "warnings": [w for r in regs if r is not None for w in r.warnings],
        "seconds": seconds,
    }

