"""The work folder of ``fabscan serve``: where its captures, calibration and scans live, and the only
place its requests may reach.

Layout (every file in the formats of ``docs/formats.md``; ``scan.json`` in ``docs/serve.md``)::

    WORKDIR/
      captures/camera/ captures/laser/ captures/turntable/   the calibration captures
      calibration/camera.cameramodel, rig.json               what `calibrate` writes, with its reports and plots
      scans/NAME/scan.json                                   fabscan.serve-scan/1: when, what device, how it ended
      scans/NAME/capture/                                    the scan capture
      scans/NAME/reconstruction/                             points.ply, mesh.stl, reconstruct-report.json
      scans/NAME/accuracy/                                   accuracy.json and accuracy.html (when measured)
      uploads/                                               uploaded reference objects and calibrations

:meth:`WorkFolder.resolve` turns a relative path from a request into a path inside the folder, or refuses
it in one line (``..``, an absolute path, a symbolic link that leads out, a NUL byte).
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path
from typing import Any

from calib.errors import FabScanError

SCAN_FORMAT = "fabscan.serve-scan/1"
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


class OutsideWorkFolder(FabScanError):
    """A request's path that does not lead to a file inside the work folder."""


class WorkFolder:
    """The folder ``root`` (created if missing) and the paths of what ``fabscan serve`` keeps in it."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root).expanduser().resolve()
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise FabScanError(f"cannot create the work folder {self.root}: {e.strerror or e}") from None
        self.captures = self.root / "captures"
        self.calibration = self.root / "calibration"
        self.scans = self.root / "scans"
        self.uploads = self.root / "uploads"

    @property
    def camera_model(self) -> Path:
        return self.calibration / "camera.cameramodel"

    @property
    def rig(self) -> Path:
        return self.calibration / "rig.json"

    def capture(self, step: str) -> Path:
        return self.captures / step

    def resolve(self, relative: str) -> Path:
        """``relative`` (a request's path, ``/`` separated) as a path inside the folder; it need not exist.
        Raises :class:`OutsideWorkFolder` for anything that leads elsewhere."""
        if "\x00" in relative or "\\" in relative:
            raise OutsideWorkFolder(f"'{relative[:80]}' is not a path in the work folder")
        rel = relative.strip()
        if rel.startswith("/") or re.match(r"^[A-Za-z]:", rel) or any(p == ".." for p in rel.split("/")):
            raise OutsideWorkFolder(f"'{rel[:80]}' is not a path in the work folder")
        path = (self.root / rel).resolve()  # follows symbolic links: one that leads out is refused here
        if path != self.root and not path.is_relative_to(self.root):
            raise OutsideWorkFolder(f"'{rel[:80]}' leads outside the work folder")
        return path

    def relative(self, path: Path) -> str:
        """``path`` (inside the folder) as the relative path the page uses."""
        return Path(path).resolve().relative_to(self.root).as_posix()

    # ---- scans
    def scan_dir(self, name: str) -> Path:
        """The folder of scan ``name``; a one-line error for a name that is not a plain folder name."""
        if not NAME_RE.match(name or "") or name in (".", ".."):
            raise OutsideWorkFolder(f"'{(name or '')[:80]}' is not a scan name (letters, digits, . _ -)")
        return self.resolve(f"scans/{name}")

    def new_scan_name(self, label: str | None = None) -> str:
        """A fresh scan name: ``label`` made safe, else ``scan-YYYYmmdd-HHMMSS`` (``-2``, ... if taken)."""
        base = re.sub(r"[^A-Za-z0-9._-]+", "-", (label or "").strip()).strip(".-_")[:48]
        base = base or time.strftime("scan-%Y%m%d-%H%M%S")
        name, k = base, 2
        while (self.scans / name).exists():
            name, k = f"{base}-{k}", k + 1
        return name

    def write_scan_note(self, name: str, **fields: Any) -> dict[str, Any]:
        """Update ``scans/NAME/scan.json`` with ``fields``; the note as written."""
        path = self.scan_dir(name) / "scan.json"
        note = self.scan_note(name) or {"format": SCAN_FORMAT, "name": name}
        note.update(fields)
        from calib.fileformat import write_json_atomic

        path.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, note)
        return note

    def scan_note(self, name: str) -> dict[str, Any] | None:
        path = self.scan_dir(name) / "scan.json"
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            return None

    def scan_summary(self, name: str) -> dict[str, Any]:
        """What the results list shows of a scan: its note, points, mesh, accuracy and files."""
        d = self.scan_dir(name)
        note = self.scan_note(name) or {"name": name}
        out: dict[str, Any] = {"name": name, "started": note.get("started"), "state": note.get("state", "unknown"),
                               "error": note.get("error"),
                               "device": note.get("device"), "positions": note.get("positions"),
                               "points": None, "mesh": None, "partial": False, "accuracy": None, "files": {}}
        cap = d / "capture" / "capture.json"
        if cap.is_file():
            try:
                out["frames"] = len(json.loads(cap.read_text()).get("frames", []))
            except (OSError, ValueError):
                out["frames"] = None
        rep = _read_json(d / "reconstruction" / "reconstruct-report.json")
        if rep:
            out["points"] = rep.get("points", {}).get("count")
            out["colours"] = rep.get("points", {}).get("colours")
            out["partial"] = bool(rep.get("counts", {}).get("partial"))
            mesh = rep.get("mesh") or {}
            out["mesh"] = {"written": bool(mesh.get("written")), "summary": mesh.get("summary"),
                           "problems": mesh.get("problems", [])} if mesh.get("requested") else None
            out["seconds"] = rep.get("seconds", {}).get("total")
        for key, rel in (("ply", "reconstruction/points.ply"), ("stl", "reconstruction/mesh.stl"),
                         ("accuracy_html", "accuracy/accuracy.html"), ("accuracy_json", "accuracy/accuracy.json"),
                         ("truth_report", "accuracy/truth-report.json"),
                         ("report", "reconstruction/reconstruct-report.json")):
            if (d / rel).is_file():
                out["files"][key] = self.relative(d / rel)
        acc = _read_json(d / "accuracy" / "accuracy.json")
        if acc:
            out["accuracy"] = accuracy_summary(acc)
        else:
            tr = _read_json(d / "accuracy" / "truth-report.json")
            if tr:
                out["accuracy"] = {"reference": "the simulator's truth (a mesh object: no dimensions)",
                                   "within_tolerance": None, "dimensions": [],
                                   "truth_rms_mm": (tr.get("truth") or {}).get("points_to_truth", {}).get("rms_mm"),
                                   "warnings": []}
        return out

    def list_scans(self) -> list[dict[str, Any]]:
        """Every scan in ``scans/``, newest first."""
        if not self.scans.is_dir():
            return []
        names = [p.name for p in self.scans.iterdir() if p.is_dir() and NAME_RE.match(p.name)]
        rows = [self.scan_summary(n) for n in names]
        return sorted(rows, key=lambda r: (r.get("started") or "", r["name"]), reverse=True)


def accuracy_summary(acc: dict[str, Any]) -> dict[str, Any]:
    """The figures the page shows of an ``accuracy.json`` (``fabscan.accuracy/1``)."""
    truth = acc.get("truth") or {}
    return {
        "reference": (acc.get("reference") or {}).get("name"),
        "within_tolerance": acc.get("within_tolerance"),
        "dimensions": [{k: d.get(k) for k in ("name", "nominal", "fitted", "sigma", "error", "tolerance",
                                                "within_tolerance", "note")} for d in acc.get("dimensions", [])],
        "rms_from_fitted_mm": (acc.get("deviation_from_fitted") or {}).get("rms_mm"),
        "truth_rms_mm": (truth.get("points_to_truth") or {}).get("rms_mm"),
        "warnings": acc.get("warnings", []),
    }


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None
