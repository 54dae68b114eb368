"""Per-step turntable angle corrections (reconstruct/refine_angles.py) against simulated truth.

A synthetic two-sheet point set (an off-centre, lobed surface cut by two vertical sheets 60 degrees
apart, 0.02 mm noise) with injected losses; a simulated two-laser scan with missed steps
(``turntable.missed_steps``) through the command; bad input.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from calib.errors import FabScanError
from reconstruct.refine_angles import ONE_SHEET_MESSAGE, apply_angle_corrections, estimate_angle_corrections

REPO = Path(__file__).resolve().parents[2]
SPR = 3200
MICROSTEP_DEG = 360.0 / SPR


def synthetic_scan(K: int = 60, losses: tuple[tuple[int, int], ...] = ((12, 2), (31, 1), (47, 3)),
                   noise_mm: float = 0.02, seed: int = 0, sheets_deg: tuple[float, ...] = (31.7, -28.9)):
    """Points (N,3) mm in the turntable frame as triangulated with the commanded angles, their commanded
    steps (N,), sheets (N,), the K commanded steps and the true correction (deg) per step: ``losses``
    (index, microsteps) make the table lag from that step index on."""
    rng = np.random.default_rng(seed)
    cmd = np.round(np.arange(K) * SPR / K).astype(int)
    lost = np.zeros(K, int)
    for k, c in losses:
        lost[k:] += c
    true = cmd - lost
    z0 = np.arange(2.0, 60.0, 0.25)
    pts, steps, sheet = [], [], []
    for k in range(K):
        z = z0 + rng.uniform(0, 0.25)
        for s, az in enumerate(sheets_deg):
            phi = math.radians(az) - 2 * math.pi * true[k] / SPR  # the object azimuth the sheet crosses
            r = 30 + 4 * np.cos(3 * phi + z / 15) + 2 * np.sin(2 * phi) - 0.1 * z
            x = np.column_stack([r * np.cos(phi) + 5, r * np.sin(phi) - 3, z])
            err = 2 * math.pi * (true[k] - cmd[k]) / SPR  # put back at the commanded angle: turned by the error
            c, sn = math.cos(err), math.sin(err)
            p = np.column_stack([c * x[:, 0] - sn * x[:, 1], sn * x[:, 0] + c * x[:, 1], x[:, 2]])
            pts.append(p + rng.normal(0, noise_mm, p.shape))
            steps.append(np.full(len(z), cmd[k]))
            sheet.append(np.full(len(z), s))
    return np.concatenate(pts), np.concatenate(steps), np.concatenate(sheet), cmd, -lost * MICROSTEP_DEG


def test_synthetic_losses_recovered_within_0_02_deg():
    p, steps, sheet, cmd, truth = synthetic_scan()
    ref = estimate_angle_corrections(p, steps, sheet, SPR)
    assert [j.step for j in ref.jumps] == [cmd[12], cmd[31], cmd[47]]
    assert np.abs(ref.correction_deg - truth).max() < 0.02
    for j, want in zip(ref.jumps, (-2, -1, -3)):
        assert j.microsteps == pytest.approx(want, abs=0.1)
        assert abs(j.correction_deg) > 10 * ref.z_threshold * j.sigma_deg  # found far above the threshold
    # undone: the points turned back lie where the truth puts them
    p_true = apply_angle_corrections(p, np.radians(truth[np.searchsorted(cmd, steps)]))
    fixed = apply_angle_corrections(p, ref.correction_rad_at(steps))
    assert np.sqrt(np.mean(np.sum((fixed - p_true) ** 2, axis=1))) < 0.1 * np.sqrt(
        np.mean(np.sum((p - p_true) ** 2, axis=1)))


def test_synthetic_without_losses_finds_none():
    p, steps, sheet, _, _ = synthetic_scan(losses=())
    ref = estimate_angle_corrections(p, steps, sheet, SPR)
    assert ref.jumps == []
    assert np.all(ref.correction_deg == 0.0)
    rej = ref.strongest_rejected
    assert rej is not None and abs(rej["correction_deg"]) < ref.z_threshold * rej["sigma_deg"]
    assert abs(rej["correction_deg"]) < 0.02
    # the sheets' own turn against each other is measured too, and near zero here (none was put in)
    assert abs(ref.sheet_offset_deg[1]) < 0.03


def test_synthetic_sheet_turn_is_not_taken_for_a_jump():
    """A laser sheet whose whole cloud is turned (a plane's calibration error) is a sheet offset, not a loss."""
    p, steps, sheet, _, _ = synthetic_scan(losses=())
    turned = p.copy()
    turned[sheet == 1] = apply_angle_corrections(p[sheet == 1], np.full(int((sheet == 1).sum()), math.radians(0.2)))
    ref = estimate_angle_corrections(turned, steps, sheet, SPR)
    assert ref.jumps == []
    assert ref.sheet_offset_deg[1] == pytest.approx(-0.2, abs=0.03)  # turned by -0.2: its correction


def test_one_sheet_is_refused_in_one_line():
    p, steps, sheet, _, _ = synthetic_scan(losses=((20, 2),))
    one = sheet == 0
    with pytest.raises(FabScanError) as e:
        estimate_angle_corrections(p[one], steps[one], sheet[one], SPR)
    assert str(e.value) == ONE_SHEET_MESSAGE
    assert "\n" not in str(e.value)


def _scene(tmp_path: Path, missed: str | None, name: str = "cone-two-lasers.toml") -> Path:
    text = (REPO / "datasets" / "scenes" / name).read_text()
    text = text.replace('"../objects/', f'"{REPO}/datasets/objects/')
    if missed is not None:
        text = text.replace("[turntable]\n", f"[turntable]\nmissed_steps = {missed}\n", 1)
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def missed_capture(tmp_path_factory) -> Path:
    from acquire.sim import simulate_capture

    tmp = tmp_path_factory.mktemp("refine")
    out = tmp / "cap"
    simulate_capture("scan", out, scene=_scene(tmp, "[[700, 2], [1650, 1], [2400, 3]]"), preset="small", seed=3,
                     scan_positions=60, texture=False)
    return out


def test_command_writes_the_corrections(missed_capture, tmp_path, capsys):
    from reconstruct import cli

    out = tmp_path / "out"
    code = cli.main([str(missed_capture), "--rig", str(missed_capture / "truth" / "rig.json"), "-o", str(out),
                     "--refine-angles", "--no-mesh", "--quiet", "--workers", "2"])
    assert code == 0
    printed = capsys.readouterr().out
    block = json.loads((out / "reconstruct-report.json").read_text())["refine_angles"]
    assert block["summary"] in printed and block["summary"].startswith("refine-angles: ")
    assert block["method"] and block["jumps"]
    for j in block["jumps"]:
        assert set(j) >= {"step", "correction_deg", "sigma_deg"} and j["sigma_deg"] > 0
    assert len(block["steps"]) == len(block["correction_deg"]) == len(block["sigma_deg"]) == 60
    # the largest loss (3 microsteps at step 2400) is found where it happened
    assert any(j["step"] == 2400 and j["correction_deg"] < -0.2 for j in block["jumps"])


def test_simulated_missed_steps_corrected_to_the_measured_level(missed_capture):
    """What the estimate reaches on a small simulated two-laser scan (docs/refine-angles.md): every step's
    angle within 0.2 deg of the truth (measured 0.12 deg worst; the issue's target, 0.02 deg, is not met)
    and at most a third of the uncorrected error, whose worst is the 6 lost microsteps' 0.675 deg."""
    from acquire.sim.truth import read_turntable_truth
    from reconstruct.scan import ReconstructOptions, open_scan, refine_cloud_angles
    from reconstruct.scan import _place_table, _triangulate_all, filter_cloud

    scan = open_scan(missed_capture, missed_capture / "truth" / "rig.json")
    opts = ReconstructOptions(workers=2, progress=False)
    raw, _ = _triangulate_all(scan, opts, None)
    raw, _ = _place_table(raw, scan, opts)
    cloud, _ = filter_cloud(raw, opts, scan.rig, np.array([f.turntable_step for f in scan.capture.frames]))
    _, info = refine_cloud_angles(cloud, scan)
    truth = read_turntable_truth(missed_capture)
    want = np.array([(truth[s] - s) * MICROSTEP_DEG for s in info["steps"]])
    err = np.abs(np.array(info["correction_deg"]) - want)
    assert err.max() < 0.2
    assert np.sqrt(np.mean(err ** 2)) < np.sqrt(np.mean(want ** 2)) / 3


def test_command_refuses_one_laser(tmp_path, capsys):
    from acquire.sim import simulate_capture
    from reconstruct import cli

    cap = tmp_path / "cap"
    simulate_capture("scan", cap, scene=_scene(tmp_path, None, "cone.toml"), preset="small", seed=1,
                     scan_positions=8, texture=False)
    code = cli.main([str(cap), "--rig", str(cap / "truth" / "rig.json"), "-o", str(tmp_path / "out"),
                     "--refine-angles", "--no-mesh", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code != 0
    assert err == f"reconstruct: error: {ONE_SHEET_MESSAGE}"
