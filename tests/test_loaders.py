"""Property-based tests of every file loader: any value anywhere gives a valid object or one clear line.

Each test takes a valid document, lets hypothesis replace one value (at any depth) by junk — null, NaN,
infinities, zero, negatives, huge numbers, strings such as "3200 steps", booleans, lists, objects — or drop
a key, writes it, and loads it. The loader must either return an object whose numbers satisfy the format's
rules (finite, positive where they count, unit normals, ...) or raise :class:`FormatError` whose message is
one line beginning with the file's path; never anything else (a traceback).
"""

from __future__ import annotations

import copy
import json
import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from calib.errors import FormatError  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
WORK = Path(tempfile.mkdtemp(prefix="fabscan-loaders-"))
SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

JUNK = st.one_of(
    st.none(), st.booleans(), st.just(0), st.just(-1), st.just(-3200), st.just(10**30), st.just(1e308),
    st.just(float("nan")), st.just(float("inf")), st.just(float("-inf")), st.just(0.5), st.just(""),
    st.just("3200 steps"), st.just("abc"), st.just([]), st.just([0, 0, 0]), st.just([0.0, 0.0, 0.0, 0.0]),
    st.just([1, "x", 3]), st.just({}), st.just({"a": 1}), st.integers(-10**6, 10**6),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=5),
)


def _paths(doc: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key path of a nested document (dict keys and list indices)."""
    out = [prefix] if prefix else []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += _paths(v, prefix + (i,))
    return out


@st.composite
def mutated(draw, base: dict, keep: tuple[str, ...] = ("format",)) -> dict:
    """``base`` with one value replaced by junk, or one key deleted (never the ``keep`` keys at the top)."""
    doc = copy.deepcopy(base)
    paths = [p for p in _paths(doc) if p[0] not in keep]
    path = draw(st.sampled_from(paths))
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    if isinstance(parent, dict) and draw(st.booleans()) and draw(st.booleans()):
        del parent[path[-1]]
    else:
        parent[path[-1]] = draw(JUNK)
    return doc


def _one_line(e: FormatError, path: Path, referenced: tuple[str, ...] = ()) -> None:
    """One line, naming the file (or a file it refers to: a scene's object file)."""
    msg = str(e)
    assert "\n" not in msg, msg
    assert msg.startswith((str(path),) + referenced), msg


def _write_json(name: str, doc: Any) -> Path:
    d = Path(tempfile.mkdtemp(dir=WORK))
    p = d / name
    p.write_text(json.dumps(doc, allow_nan=True))
    return p


# ---------------------------------------------------------------- rig

RIG = {
    "format": "fabscan.rig/1",
    "camera": "camera.cameramodel",
    "turntable": {"point": [0.5, 30.0, 320.0], "axis": [0.0, -0.92, -0.39], "steps_per_revolution": 3200,
                  "direction": 1},
    "lasers": [{"id": 0, "plane": [0.85, 0.0, 0.52, 159.5], "axis": {"point": [140.0, 0.0, 10.0],
                                                                       "direction": [0.0, 1.0, 0.0]},
                "steps_per_revolution": 3200, "colour": "red"}],
    "uncertainty": {"turntable": {"axis_cov": np.eye(3).tolist(), "point_cov": np.eye(3).tolist()},
                    "lasers": {"0": {"plane_cov": (np.eye(4) * 1e-6).tolist(), "stripe_sigma_px": 0.1}}},
    "provenance": {"tool": "test"},
}


def _check_rig(rig) -> None:
    if rig.turntable is not None:
        tt = rig.turntable
        assert np.all(np.isfinite(tt.point)) and abs(np.linalg.norm(tt.axis) - 1) < 1e-9
        assert tt.steps_per_revolution >= 1 and tt.direction in (1, -1)
    for las in rig.lasers:
        assert np.all(np.isfinite(las.plane)) and abs(np.linalg.norm(las.plane[:3]) - 1) < 1e-9
        assert abs(las.plane[3]) >= 1.0 and las.steps_per_revolution >= 1
        if las.axis is not None:
            assert np.all(np.isfinite(las.axis.point)) and abs(np.linalg.norm(las.axis.direction) - 1) < 1e-9
    assert isinstance(rig.uncertainty, dict) and isinstance(rig.provenance, dict)


@SETTINGS
@given(mutated(RIG))
def test_rig_loader(doc):
    from calib.rig import read_rig

    path = _write_json("rig.json", doc)
    try:
        rig = read_rig(path)
    except FormatError as e:
        _one_line(e, path)
        return
    _check_rig(rig)


@pytest.mark.parametrize("change, words", [
    (lambda d: d["turntable"].update(axis=[0, 0, 0]), "turntable.axis = [0, 0, 0]: is a zero vector"),
    (lambda d: d["lasers"][0].update(plane=[0, 0, 0, 5]), "lasers[0].plane"),
    (lambda d: d["lasers"][0].update(plane=[0.85, 0, 0.52, 0.0]), "passes through the camera centre"),
    (lambda d: d.update(camera=None), "camera = null"),
    (lambda d: d["turntable"].update(steps_per_revolution=0), "turntable.steps_per_revolution = 0"),
    (lambda d: d["turntable"].update(steps_per_revolution="3200 steps"), '"3200 steps": must be an integer'),
    (lambda d: d["turntable"].update(point=[0, float("nan"), 1]), "turntable.point"),
    (lambda d: d["turntable"].update(direction=0), "turntable.direction = 0"),
    (lambda d: d["lasers"].append(dict(d["lasers"][0])), "lasers[1].id = 0: is listed twice"),
])
def test_rig_faults_name_key_and_value(change, words):
    from calib.rig import read_rig

    doc = copy.deepcopy(RIG)
    change(doc)
    path = _write_json("rig.json", doc)
    with pytest.raises(FormatError) as e:
        read_rig(path)
    _one_line(e.value, path)
    assert words in str(e.value)


def test_null_turntable_is_a_rig_without_one():
    from calib.rig import read_rig

    doc = copy.deepcopy(RIG)
    doc["turntable"] = None
    assert read_rig(_write_json("rig.json", doc)).turntable is None


# ---------------------------------------------------------------- capture

CAPTURE = {
    "format": "fabscan.capture/1",
    "kind": "laser-calibration",
    "image_size": [64, 48],
    "turntable": {"steps_per_revolution": 3200},
    "lasers": [{"id": 0, "steps_per_revolution": 3200, "colour": "green", "movable": True}],
    "board": {"type": "chessboard", "inner_corners": [9, 6], "square_mm": 15.0, "base_mm": 12.0},
    "device": {"name": "test"},
    "frames": [
        {"file": "frames/000000.png", "role": "board", "turntable_step": 0, "laser": None, "laser_step": 0,
         "laser_on": False},
        {"file": "frames/000001.png", "role": "background", "turntable_step": 0, "laser": None, "laser_step": 0,
         "laser_on": False, "pose": 1},
        {"file": "frames/000002.png", "role": "laser", "turntable_step": 0, "laser": 0, "laser_step": 0,
         "laser_on": True, "pose": 1},
    ],
}


def _check_capture(cap) -> None:
    assert cap.image_size[0] >= 1 and cap.image_size[1] >= 1
    assert isinstance(cap.turntable_steps_per_revolution, int) and cap.turntable_steps_per_revolution >= 1
    for f in cap.frames:
        assert isinstance(f.turntable_step, int) and isinstance(f.laser_step, int)
        assert f.laser is None or isinstance(f.laser, int)
        assert not Path(f.file).is_absolute() and ".." not in Path(f.file).parts
        if f.role == "laser":
            assert f.laser is not None
    list(cap.laser_pairs(require_background=False))
    for meta in cap.lasers:
        cap.laser_colour(meta.get("id", 0))


@SETTINGS
@given(mutated(CAPTURE))
def test_capture_loader(doc):
    from calib.capture import read_capture

    path = _write_json("capture.json", doc)
    try:
        cap = read_capture(path.parent)
    except FormatError as e:
        _one_line(e, path)
        return
    _check_capture(cap)


@pytest.mark.parametrize("change, words", [
    (lambda d: d["turntable"].update(steps_per_revolution=0), "turntable.steps_per_revolution = 0"),
    (lambda d: d["turntable"].update(steps_per_revolution=-3200), "= -3200: must be an integer >= 1"),
    (lambda d: d["turntable"].update(steps_per_revolution="3200 steps"), '= "3200 steps"'),
    (lambda d: d["frames"][2].update(turntable_step=float("nan")), "frames[2].turntable_step = nan"),
    (lambda d: d["frames"][2].update(turntable_step=1.5), "frames[2].turntable_step = 1.5"),
    (lambda d: d["frames"][2].update(file="../../etc/passwd"), "frames[2].file"),
    (lambda d: d["frames"][2].update(laser=3), "the capture has no laser 3"),
    (lambda d: d.update(image_size=[0, 48]), "image_size[0] = 0"),
    (lambda d: d["board"].update(square_mm=float("inf")), "board"),
])
def test_capture_faults_name_key_and_value(change, words):
    from calib.capture import read_capture

    doc = copy.deepcopy(CAPTURE)
    change(doc)
    path = _write_json("capture.json", doc)
    with pytest.raises(FormatError) as e:
        read_capture(path.parent)
    _one_line(e.value, path)
    assert words in str(e.value)


# ---------------------------------------------------------------- camera model

def _model_text() -> str:
    from calib.camera_model import pinhole_model

    m = pinhole_model(600.0, 601.0, 320.0, 240.0, (640, 480), np.array([0.01, -0.02, 0.001, 0.0, 0.003]))
    p = WORK / "base.cameramodel"
    m.write(str(p))
    return p.read_text()


MODEL_TEXT = _model_text() if True else ""
_NUMBER_SPANS = [m.span() for m in __import__("re").finditer(r"-?\d+\.?\d*(e-?\d+)?", MODEL_TEXT)]


@SETTINGS
@given(st.sampled_from(range(len(_NUMBER_SPANS))),
       st.sampled_from(["nan", "inf", "-1", "0", "1e400", "'x'", "", "[]", "None", "1e-300", "-600"]))
def test_camera_model_loader(i, token):
    from calib.camera_model import read_cameramodel

    a, b = _NUMBER_SPANS[i]
    d = Path(tempfile.mkdtemp(dir=WORK))
    path = d / "camera.cameramodel"
    path.write_text(MODEL_TEXT[:a] + token + MODEL_TEXT[b:])
    try:
        model = read_cameramodel(path)
    except FormatError as e:
        _one_line(e, path)
        return
    intr = model.intrinsics()[1]
    assert np.all(np.isfinite(intr)) and intr[0] > 0 and intr[1] > 0
    assert all(v >= 1 for v in model.imagersize())


# ---------------------------------------------------------------- marker layout

LAYOUT = {"format": "fabscan.marker-layout/1", "marker_mm": 30.0, "dictionary": "DICT_4X4_50",
          "markers": [{"id": 0, "corners_mm": [[45, -15, 0], [75, -15, 0], [75, 15, 0], [45, 15, 0]]},
                      {"id": 1, "centre_mm": [0, 60], "angle_deg": 30, "z_mm": 0}]}


@SETTINGS
@given(mutated(LAYOUT))
def test_marker_layout_loader(doc):
    from calib.markers import read_marker_layout

    path = _write_json("layout.json", doc)
    try:
        layout = read_marker_layout(path, 30.0)
    except FormatError as e:
        _one_line(e, path)
        return
    for mid, c in layout.items():
        assert isinstance(mid, int) and c.shape == (4, 3) and np.all(np.isfinite(c))


# ---------------------------------------------------------------- reference objects and scenes (TOML)

def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def to_toml(doc: dict) -> str:
    """A small TOML writer (top-level keys, tables, arrays of tables; null values left out)."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in doc.items() if not isinstance(v, (dict, list)) and v is not None]
    lines += [f"{k} = {_toml_value(v)}" for k, v in doc.items()
              if isinstance(v, list) and not (v and all(isinstance(x, dict) for x in v))]
    for k, v in doc.items():
        if isinstance(v, dict):
            lines.append(f"[{json.dumps(k)}]")
            lines += [f"{json.dumps(kk)} = {_toml_value(x)}" for kk, x in v.items() if x is not None]
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for item in v:
                lines.append(f"[[{json.dumps(k)}]]")
                lines += [f"{json.dumps(kk)} = {_toml_value(x)}" for kk, x in item.items() if x is not None]
    return "\n".join(lines) + "\n"


def _toml_or_skip(doc: dict) -> str:
    """The document as TOML; a null inside a list has no TOML form: that example is skipped."""
    from hypothesis import assume

    try:
        return to_toml(doc)
    except TypeError:
        assume(False)
        raise


def _read_toml(path: Path) -> dict:
    import tomllib

    return tomllib.loads(path.read_text())


OBJECT = _read_toml(REPO / "datasets" / "objects" / "cone.toml")
SCENE = _read_toml(REPO / "datasets" / "scenes" / "cone.toml")
SCENE["object"]["file"] = str(REPO / "datasets" / "objects" / "cone.toml")


@SETTINGS
@given(mutated(OBJECT))
def test_reference_object_loader(doc):
    from acquire.sim.objects import load_object

    d = Path(tempfile.mkdtemp(dir=WORK))
    path = d / "object.toml"
    path.write_text(_toml_or_skip(doc))
    try:
        obj = load_object(path)
    except FormatError as e:
        _one_line(e, path)
        return
    for k, v in obj.params.items():
        if k.endswith("_mm"):
            assert math.isfinite(v) and v >= 0


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated(SCENE))
def test_scene_loader(doc):
    from acquire.sim.scene import load_scene

    d = Path(tempfile.mkdtemp(dir=WORK))
    path = d / "scene.toml"
    path.write_text(_toml_or_skip(doc))
    try:
        scene = load_scene(path, "small")
    except FormatError as e:
        _one_line(e, path, (str(REPO / "datasets"),))
        return
    rig = scene.rig(d / "camera.cameramodel")
    _check_rig(rig)
