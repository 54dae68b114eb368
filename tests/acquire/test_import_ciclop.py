"""Real data end to end: BQ Ciclop's frames and its published calibration through `acquire import`,
`calibrate import` and `reconstruct` (docs/import.md's worked example). Skips without ../shared/data."""

from __future__ import annotations

import json
import os
import re
import runpy
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from acquire.capture import read_capture
from acquire.importer import import_frames
from calib.calibration_import import read_horus_calibration, write_imported_calibration

pytestmark = pytest.mark.realdata

DOC = Path(__file__).parents[2] / "docs" / "import.md"


def doc_block(title: str) -> str:
    """The ```sh block under the heading ``title`` in docs/import.md."""
    text = DOC.read_text()
    at = text.index(title)
    m = re.search(r"```sh\n(.*?)```", text[at:], re.DOTALL)
    return m.group(1)


def horus_calibration_script() -> str:
    """The Python that docs/import.md pipes to `uv run python -` to write Ciclop's calibration.json."""
    block = doc_block("### Ciclop, step by step")
    return re.search(r"<<'EOF'\n(.*?)\nEOF\n", block, re.DOTALL).group(1)


def test_ciclop_object_frame_end_to_end(shared_data, tmp_path, monkeypatch):
    """The one real object frame (laser, laser-off and texture) with the published calibration: the bust's
    profile, and the turntable's rim standing vertical with its top edge on the table plane (z = 0) — a check
    of the imported platform pose, laser plane and intrinsics together that no fit was tuned to."""
    import trimesh

    from reconstruct.scan import ReconstructOptions, reconstruct_capture

    data = shared_data("ciclop")
    calib_json = tmp_path / "calibration.json"
    script = tmp_path / "write_calibration.py"
    script.write_text(horus_calibration_script())
    monkeypatch.setattr(sys, "argv", ["-", str(data / "reference" / "published_values.json"), str(calib_json)])
    runpy.run_path(str(script), run_name="__main__")
    cal = read_horus_calibration(calib_json)
    write_imported_calibration(cal, tmp_path / "rig.json")
    s = import_frames(data / "laser_segmentation_object", tmp_path / "scan", laser_id=1,
                      patterns={"laser": ["laser.png"], "background": ["laser_background.png"],
                                "texture": ["texture.png"]})
    assert s.image_size == (960, 1280) and s.frames == 3
    assert any("red stripe found" in n for n in s.notes)
    cap = read_capture(tmp_path / "scan")
    assert [f.file[-4:] for f in cap.frames] == [".png"] * 3
    opts = ReconstructOptions(mesh=False, lower_limit_mm=-20.0, table_cut="height", roi_radius_mm=150.0,
                              outlier_std_ratio=None,
                              progress=False, workers=1)
    reconstruct_capture(tmp_path / "scan", tmp_path / "rig.json", tmp_path / "out", opts)
    p = np.asarray(trimesh.load(tmp_path / "out" / "points.ply", process=False).vertices)
    r = np.hypot(p[:, 0], p[:, 1])
    outer, bust = p[r > 90], p[r < 70]
    # the rim: the stripe down the platform's cylindrical edge, a vertical run at one radius
    r_rim = np.median(r[r > 90])
    rim = p[np.abs(r - r_rim) < 0.5]
    print(f"Ciclop object frame: {len(p)} points; bust {len(bust)} points, z {bust[:, 2].min():.2f}.."
          f"{bust[:, 2].max():.2f} mm, r {r[r < 70].min():.1f}..{r[r < 70].max():.1f} mm; rim {len(rim)} points at "
          f"r {r_rim:.2f} mm (spread {np.ptp(np.hypot(rim[:, 0], rim[:, 1])):.2f}), "
          f"z {rim[:, 2].min():.2f}..{rim[:, 2].max():.2f} mm; {len(outer)} points beyond 90 mm")
    assert len(bust) > 900 and len(p) - len(bust) - len(outer) < 20
    # the bust stands on the table: its lowest measured point a few mm up, its top ~200 mm up
    assert 0.0 < bust[:, 2].min() < 3.0 and 190 < bust[:, 2].max() < 210
    # the rim ends at the table surface: nothing beyond the bust rises above the table plane, and the
    # rim's vertical run reaches it within 1.5 mm
    assert len(rim) >= 30 and np.ptp(rim[:, 2]) > 5.0 and np.ptp(rim[:, :2], axis=0).max() < 0.5
    assert -1.5 < rim[:, 2].max() < 0.5 and outer[:, 2].max() < 0.5


@pytest.mark.slow
def test_docs_worked_example_runs(shared_data, tmp_path):
    """docs/import.md's Ciclop example, pasted into bash from the repository root, runs as written."""
    shared_data("ciclop")
    repo = Path(__file__).parents[2]
    block = doc_block("### Ciclop, step by step")
    venv_bin = Path(sys.executable).parent
    script = block.replace("uv run ", "")
    data = os.environ.get("FABSCAN_SHARED_DATA")
    if data:
        script = script.replace("../shared/data", shlex.quote(data))
    script = script.replace("ciclop/", f"{tmp_path}/ciclop/")
    env = {**os.environ, "PATH": f"{venv_bin}{os.pathsep}{os.environ.get('PATH', '')}"}
    res = subprocess.run(["bash", "-euo", "pipefail", "-c", script], cwd=repo, env=env, capture_output=True,
                         check=False, text=True, timeout=900)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert (tmp_path / "ciclop" / "out" / "points.ply").is_file()
    own = json.loads((tmp_path / "ciclop" / "own" / "camera-report.json").read_text())["summary"]["intrinsics"]
    pub = json.loads((Path(data or repo.parent / "shared" / "data") / "ciclop" / "reference" /
                      "published_values.json").read_text())["camera_calibration_notebook_4.2"]["camera_matrix"]
    # the imported camera-calibration capture reproduces the published intrinsics, turned to portrait
    assert abs(own["fx"] - pub[1][1]) < 3 and abs(own["fy"] - pub[0][0]) < 3
    assert abs(own["cx"] - pub[1][2]) < 3 and abs(own["cy"] - (1279 - pub[0][2])) < 3
