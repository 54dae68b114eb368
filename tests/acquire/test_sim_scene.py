"""Scene files: every shipped scene loads, the true rig is consistent, and bad fields are named."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from acquire.cli import main as acquire_main
from acquire.sim.objects import load_object, object_mesh, surface_distance
from acquire.sim.scene import load_scene
from calib.errors import FabScanError

REPO = Path(__file__).resolve().parents[2]
SCENES = REPO / "datasets" / "scenes"
CONE = SCENES / "cone.toml"


def _needs_mesh(path: Path) -> None:
    text = path.read_text()
    if "bunny" in text or "fandisk" in text:
        if not (REPO.parent / "shared" / "data" / "meshes").is_dir():
            pytest.skip("../shared/data/meshes is absent")


@pytest.mark.parametrize("path", sorted(SCENES.glob("*.toml")), ids=lambda p: p.stem)
def test_shipped_scenes_load(path):
    _needs_mesh(path)
    scene = load_scene(path)
    assert scene.image_size == (1280, 960)
    small = load_scene(path, "small")
    assert small.image_size == (640, 480)
    # the object rests on the table: its lowest point is on z = 0 of the turntable frame
    R, t = scene.object.T_table_obj
    v = np.asarray(object_mesh(scene.object.object).vertices) @ R.T + t
    assert abs(v[:, 2].min()) < 1e-9
    # FabScan geometry: the turntable axis is roughly -y in the camera (the camera looks down at up to
    # ~25 deg to see the object's top), the lasers ~30 deg off the optical axis
    assert scene.turntable.axis @ [0, -1, 0] > 0.9
    for src in scene.lasers:
        n, d = src.laser.plane[:3], src.laser.plane[3]
        assert abs(n @ src.source_cam - d) < 1e-9  # the plane holds its source
        angle = np.degrees(np.arcsin(abs(n @ [0, 0, 1.0])))  # plane vs optical axis
        assert 20 < 90 - angle < 40 or 20 < angle < 40


def _edited(tmp_path: Path, old: str, new: str) -> Path:
    text = CONE.read_text()
    assert re.search(old, text, flags=re.M), old
    p = tmp_path / "scene.toml"
    p.write_text(re.sub(old, new, text, count=1, flags=re.M).replace("../objects/", str(REPO / "datasets/objects") + "/"))
    return p


@pytest.mark.parametrize(
    "old, new, message",
    [
        (r"^focal_px = .*$", "", "camera.focal_px is missing"),
        (r"^focal_px = .*$", 'focal_px = "big"', "camera.focal_px must be a list of 2 numbers"),
        (r"^focal_px = .*$", "focal = [1400.0, 1400.0]", "camera.focal_px is missing"),
        (r"^distortion = .*$", "distortion = [0.1, 0.2]", "camera.distortion must be a list of 5 numbers"),
        (r"^lens_model = .*$", 'lens_model = "fisheye"', "camera.lens_model is 'fisheye', expected one of"),
        (r"^position_mm = \[148.0.*$", "", "lasers[0].position_mm is missing"),
        (r"^thickness_mm = .*$", "thickness_mm = -1.0", "lasers[0].thickness_mm must be positive"),
        (r"^square_mm = .*$", "squares_mm = 15.0", "board.square_mm is missing"),
        (r"^steps_per_revolution = 3200\ndirection", "steps_per_revolution = 3200.5\ndirection",
         "turntable.steps_per_revolution must be an integer"),
        (r"^roll_deg = 0.6$", "roll_deg = 0.6\nrol_deg = 1", "camera.rol_deg is not a known field"),
        (r'^file = .*$', 'file = "nowhere.toml"', "nowhere.toml: no such file"),
        (r'^format = .*$', 'format = "fabscan.scene/2"', "version 2 is not supported"),
        (r"^radius_mm = 100.0$", "radius_mm = 100.0\nmissed_steps = [[0, 2]]",
         "turntable.missed_steps must each start at a commanded step of at least 1, got 0"),
        (r"^radius_mm = 100.0$", "radius_mm = 100.0\nmissed_steps = [[10, 0]]",
         "turntable.missed_steps must each lose 1 to 3199 microsteps, got 0"),
        (r"^radius_mm = 100.0$", "radius_mm = 100.0\nmissed_steps = [10, 2]",
         "turntable.missed_steps must be a list of lists of 2 integers"),
        (r"^radius_mm = 100.0$", "radius_mm = 100.0\nmissed_steps = [[10, 2], [10, 1]]",
         "turntable.missed_steps repeat a step"),
    ],
)
def test_bad_scene_field_is_named(tmp_path, old, new, message):
    path = _edited(tmp_path, old, new)
    with pytest.raises(FabScanError) as e:
        load_scene(path)
    text = str(e.value)
    assert message in text
    assert "\n" not in text


def test_bad_scene_on_the_command_line_is_one_line(tmp_path, capsys):
    path = _edited(tmp_path, r"^focal_px = .*$", "")
    code = acquire_main(["scan", "--scene", str(path), "-o", str(tmp_path / "cap")])
    err = capsys.readouterr().err.strip()
    assert code != 0
    assert err == f"acquire: error: {path}: camera.focal_px is missing"
    assert not (tmp_path / "cap" / "capture.json").exists()


def test_reference_objects_and_their_true_surface():
    cone = load_object(REPO / "datasets" / "objects" / "cone.toml")
    mesh = object_mesh(cone)
    assert mesh.is_watertight and mesh.volume > 0
    # the tessellation lies on the analytic surface (chord error well under a micrometre)
    assert surface_distance(cone, np.asarray(mesh.vertices)).max() < 1e-9
    assert surface_distance(cone, mesh.triangles_center).max() < 1e-3
    # a point 1 mm outside the side, 2 mm above the top
    h, rb, rt = 80.0, 40.0, 20.0
    side_n = np.array([h, 0.0, rb - rt]) / np.hypot(h, rb - rt)
    p_side = np.array([(rb + rt) / 2, 0.0, h / 2]) + side_n
    assert surface_distance(cone, np.array([p_side, [0.0, 0.0, h + 2.0]])) == pytest.approx([1.0, 2.0])


def test_mesh_distance_is_exact_on_a_box():
    import trimesh

    from acquire.sim.objects import mesh_distance

    box = trimesh.creation.box(extents=(20.0, 10.0, 4.0))  # few, large triangles
    pts = np.array([[0.0, 0.0, 5.0], [13.0, 0.0, 0.0], [13.0, 8.0, 5.0], [0.0, 0.0, 0.0], [9.0, 4.0, 1.0]])
    want = [3.0, 3.0, np.sqrt(3**2 + 3**2 + 3**2), 2.0, 1.0]  # above, beside, off a corner, inside, inside
    np.testing.assert_allclose(mesh_distance(box, pts), want, atol=1e-9)
    assert mesh_distance(box, np.zeros((0, 3))).shape == (0,)


def test_missed_steps_render_the_true_angle(tmp_path):
    """A stepper that loses 5 microsteps at commanded step 100 shows, from then on, the table 5 microsteps
    short: the same frame, byte for byte, as a faultless scanner there (the noise follows the true state)."""
    from acquire.sim.device import SimScanner

    path = _edited(tmp_path, r"^radius_mm = 100.0$", "radius_mm = 100.0\nmissed_steps = [[100, 5], [300, 2]]")
    faulty, clean = SimScanner(load_scene(path, "small"), seed=4), SimScanner(load_scene(CONE, "small"), seed=4)
    assert faulty.scene.missed_steps == [(100, 5), (300, 2)]
    for commanded, true in ((99, 99), (100, 95), (299, 294), (400, 393)):
        faulty.restore_state(commanded, {})
        clean.restore_state(true, {})
        for dev in (faulty, clean):
            dev.set_laser(True)
        assert faulty.state().turntable_step == true
        assert faulty.grab().tobytes() == clean.grab().tobytes()
        if commanded != true:  # and not the commanded angle's frame
            clean.restore_state(commanded, {})
            assert faulty.grab().tobytes() != clean.grab().tobytes()


def test_missed_steps_in_the_capture_truth(tmp_path):
    """The capture records the commanded steps, truth/turntable.json the true ones and their angles."""
    import json

    from acquire.capture import read_capture
    from acquire.sim import simulate_capture
    from acquire.sim.truth import read_turntable_truth

    path = _edited(tmp_path, r"^radius_mm = 100.0$", "radius_mm = 100.0\nmissed_steps = [[1000, 3]]")
    out = tmp_path / "cap"
    simulate_capture("scan", out, scene=path, preset="small", scan_positions=4, texture=False)
    steps = sorted({f.turntable_step for f in read_capture(out).frames})
    assert steps == [0, 800, 1600, 2400]
    assert read_turntable_truth(out) == {0: 0, 800: 800, 1600: 1597, 2400: 2397}
    doc = json.loads((out / "truth" / "turntable.json").read_text())
    assert doc["missed_steps"] == [[1000, 3]]
    assert doc["steps"]["1600"]["error_deg"] == pytest.approx(-3 * 360 / 3200)
