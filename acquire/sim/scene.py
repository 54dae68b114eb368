"""Simulated scenes (``datasets/scenes/*.toml``): the true rig, the board and the object.

A scene is written in a *world frame* chosen for the author: origin where the turntable axis
meets the table, z up along the axis, y horizontal from the camera towards the axis, x to the
camera's right (mm). :func:`load_scene` turns it into the true rig in the camera frame
(:class:`calib.rig.Rig` conventions) and the object's pose in the turntable frame that
:meth:`calib.rig.Turntable.T_cam_table` defines. See ``docs/simulator.md`` for every field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mrcal
import numpy as np

from acquire.sim.fields import Fields, read_toml
from acquire.sim.objects import ReferenceObject, load_object, object_mesh
from calib.boards import BoardSpec, board_from_dict
from calib.camera_model import pinhole_model
from calib.errors import FabScanError
from calib.fileformat import check_format
from calib.rig import Laser, LaserAxis, Rig, Turntable, rotation_about_axis

SCENE_FORMAT = "fabscan.scene"
PRESETS = ("full", "small")
LENS_MODELS = {"LENSMODEL_PINHOLE": 0, "LENSMODEL_OPENCV4": 4, "LENSMODEL_OPENCV5": 5, "LENSMODEL_OPENCV8": 8}
DEFAULT_SCENE = Path(__file__).resolve().parents[2] / "datasets" / "scenes" / "cone.toml"


@dataclass
class Sensor:
    """The imaging chain: exposure, optical blur, noise (DN = 8-bit digital numbers)."""

    exposure: float = 1.0  # DN = 255 * exposure * radiance
    blur_px: float = 0.7  # Gaussian PSF sigma
    read_noise_dn: float = 1.0
    shot_noise_gain: float = 0.2  # DN per photo-electron: shot-noise variance = gain * signal
    speckle: float = 0.08  # relative sigma of the laser's multiplicative speckle
    ambient: float = 0.06  # room light, as a fraction of full-scale radiance on albedo 1
    colour: bool = True  # BGR frames; grey if false


LASER_COLOUR_RGB = {
    "red": (1.0, 0.12, 0.04),    # 650 nm through a webcam's Bayer filters
    "green": (0.10, 1.0, 0.18),  # 520-532 nm
    "blue": (0.04, 0.22, 1.0),   # 450 nm
    "white": (1.0, 1.0, 1.0),
}
"""The camera's response (R, G, B) to each laser colour of a scene's ``lasers.colour`` (``colour_rgb``
overrides it)."""


@dataclass
class LaserSource:
    """A line laser as placed in the scene, with its true plane in the camera frame."""

    laser: Laser  # true plane at step 0 and axis, camera frame
    source_cam: np.ndarray  # (3,) emitting point at step 0, camera frame, mm
    thickness_mm: float  # Gaussian sigma of the sheet
    power: float  # irradiance scale: radiance on albedo 1 at normal incidence, 300 mm away
    colour_rgb: np.ndarray  # camera response to the laser's wavelength, R G B
    movable: bool

    def source_at_step(self, step: int) -> np.ndarray:
        if self.laser.axis is None or step == 0:
            return self.source_cam.copy()
        ax = self.laser.axis
        R = rotation_about_axis(ax.direction, 2.0 * math.pi * step / self.laser.steps_per_revolution)
        return R @ (self.source_cam - ax.point) + ax.point


@dataclass
class BoardSetup:
    """The calibration board: its spec, print, and where it stands on the turntable."""

    spec: BoardSpec
    margin_mm: float
    white: float
    black: float
    T_table_board: tuple[np.ndarray, np.ndarray]  # board on the turntable (table frame at step 0)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(u0, u1, v0, v1)`` of the board's printed rectangle in the board frame, mm."""
        s, m = self.spec.square_mm, self.margin_mm
        return (-s - m, self.spec.cols * s + m, -s - m, self.spec.rows * s + m)


@dataclass
class TableMarkers:
    """ArUco/AprilTag markers printed on the turntable plate, each on a white square ``margin_mm`` wider.

    ``spec`` is the marker target (``calib.boards.BoardSpec`` of type ``markers``, with its ids);
    ``centres`` (N,2) mm and ``angles`` (N,) rad place each marker in the turntable frame at step 0,
    lying face up on the table surface (see :func:`calib.markers.flat_marker_corners`); ``cells`` the
    printed patterns, 1 white and 0 black, border included.
    """

    spec: BoardSpec
    centres: np.ndarray
    angles: np.ndarray
    margin_mm: float
    white: float
    black: float
    cells: list[np.ndarray]

    def corners_table(self) -> dict[int, np.ndarray]:
        """Each marker's corners (4,3) mm in the turntable frame at step 0 (on the table surface, z = 0)."""
        from calib.markers import flat_marker_corners

        return {int(i): flat_marker_corners(c, math.degrees(a), self.spec.marker_mm)
                for i, c, a in zip(self.spec.ids, self.centres, self.angles)}


@dataclass
class PlacedObject:
    """The object and its pose on the table: ``x_table = R x_obj + t`` (turntable frame, step 0)."""

    object: ReferenceObject
    albedo: np.ndarray
    T_table_obj: tuple[np.ndarray, np.ndarray]
    placement: dict[str, Any]


@dataclass
class Scene:
    """A loaded scene: the true rig, its camera model, the imaging chain, board and object."""

    path: Path
    name: str
    preset: str
    camera: mrcal.cameramodel
    turntable: Turntable
    table_radius_mm: float
    table_albedo: np.ndarray
    lasers: list[LaserSource]
    light_cam: np.ndarray  # (3,) LED position, camera frame
    light_power: float
    sensor: Sensor
    board: BoardSetup
    object: PlacedObject | None
    T_cam_world: tuple[np.ndarray, np.ndarray]
    hand_poses: dict[str, float] = field(default_factory=dict)
    markers: TableMarkers | None = None
    missed_steps: list[tuple[int, int]] = field(default_factory=list)  # (commanded step, microsteps lost)

    def true_turntable_step(self, commanded: int) -> int:
        """Where the table really is (microsteps) when it was commanded to ``commanded``: a stepper that
        missed steps (``turntable.missed_steps``) lags by every loss at or below the commanded step."""
        return int(commanded) - sum(count for at, count in self.missed_steps if commanded >= at)

    @property
    def image_size(self) -> tuple[int, int]:
        w, h = self.camera.imagersize()
        return int(w), int(h)

    def rig(self, camera_path: Path | str) -> Rig:
        """The true rig, naming ``camera_path`` as its camera model."""
        return Rig(
            camera=Path(camera_path),
            turntable=self.turntable,
            lasers=[ls.laser for ls in self.lasers],
            provenance={"tool": "acquire.sim (ground truth)", "inputs": [str(self.path)], "preset": self.preset},
        )

    def T_cam_board_on_table(self, turntable_step: int) -> tuple[np.ndarray, np.ndarray]:
        """Camera-from-board ``(R, t)`` of the board standing on the turntable at ``turntable_step``."""
        R_tb, t_tb = self.board.T_table_board
        return T_cam_table_at(self.turntable, turntable_step, R_tb, t_tb)


def T_cam_table_at(tt: Turntable, step: int, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Compose camera-from-table at ``step`` with a table-fixed pose ``(R, t)``."""
    R_ct, t_ct = tt.T_cam_table()
    Rz = rotation_about_axis(np.array([0.0, 0.0, 1.0]), tt.angle(step))
    return R_ct @ Rz @ R, R_ct @ (Rz @ t) + t_ct


def look_at(position: np.ndarray, target: np.ndarray, roll: float) -> tuple[np.ndarray, np.ndarray]:
    """Camera-from-world ``(R, t)`` of a camera at ``position`` looking at ``target`` (world z up)."""
    fwd = target - position
    fwd = fwd / np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:
        raise FabScanError("the camera must not look straight up or down")
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    Rroll = rotation_about_axis(fwd, roll)
    R_world_cam = Rroll @ np.column_stack([right, down, fwd])
    R = R_world_cam.T
    return R, -R @ position


def scale_camera(model: mrcal.cameramodel, s: float) -> mrcal.cameramodel:
    """The same lens on a sensor ``s`` times as many pixels across (distortion unchanged)."""
    lens, intr = model.intrinsics()
    w, h = model.imagersize()
    intr = np.array(intr, float)
    intr[0:2] *= s
    intr[2:4] = (intr[2:4] + 0.5) * s - 0.5
    return mrcal.cameramodel(intrinsics=(lens, intr), imagersize=(round(w * s), round(h * s)))


def load_scene(path: Path | str | None = None, preset: str = "full") -> Scene:
    """Read a scene file; every missing or wrong field is a :class:`FabScanError` naming it.

    ``preset`` ``small`` halves the image size (same lens and geometry).
    """
    path = Path(path) if path is not None else DEFAULT_SCENE
    if preset not in PRESETS:
        raise FabScanError(f"preset '{preset}' is not one of {', '.join(PRESETS)}")
    doc = read_toml(path)
    check_format(doc, path, SCENE_FORMAT, 1)
    f = Fields(doc, path)
    f.string("format")
    name = f.string("name", path.stem)

    # camera
    c = f.table("camera")
    size = c.vector("image_size", 2, lo=16)
    lens = c.string("lens_model", "LENSMODEL_OPENCV5", choices=tuple(LENS_MODELS))
    focal = c.vector("focal_px", 2, lo=1.0)
    centre = c.vector("center_px", 2, [size[0] / 2 - 0.5, size[1] / 2 - 0.5])
    ndist = LENS_MODELS[lens]
    dist = c.vector("distortion", (ndist,), [0.0] * ndist) if ndist else c.vector("distortion", (0,), [])
    cam_pos = c.vector("position_mm", 3)
    look = c.vector("look_at_mm", 3, [0.0, 0.0, 50.0])
    roll = math.radians(c.number("roll_deg", 0.0, lo=-45, hi=45))
    c.done()
    if lens == "LENSMODEL_PINHOLE":
        model = pinhole_model(focal[0], focal[1], centre[0], centre[1], (int(size[0]), int(size[1])))
    else:
        model = mrcal.cameramodel(
            intrinsics=(lens, np.concatenate([focal, centre, dist])), imagersize=(int(size[0]), int(size[1]))
        )
    if np.linalg.norm(cam_pos[:2]) < 50:
        raise c.fail("position_mm", "must be at least 50 mm from the turntable axis")
    R_cw, t_cw = look_at(cam_pos, look, roll)

    def to_cam(p: np.ndarray) -> np.ndarray:
        return R_cw @ p + t_cw

    # sensor
    s = f.table("sensor", {})
    sensor = Sensor(
        exposure=s.number("exposure", 1.0, positive=True),
        blur_px=s.number("blur_px", 0.7, lo=0.0, hi=10.0),
        read_noise_dn=s.number("read_noise_dn", 1.0, lo=0.0),
        shot_noise_gain=s.number("shot_noise_gain", 0.2, lo=0.0),
        speckle=s.number("speckle", 0.08, lo=0.0, hi=1.0),
        ambient=s.number("ambient", 0.06, lo=0.0),
        colour=s.boolean("colour", True),
    )
    s.done()

    # light (LED ring near the camera)
    li = f.table("light", {})
    light_world = cam_pos + li.vector("offset_mm", 3, [0.0, 0.0, 30.0])
    light_power = li.number("power", 0.9, lo=0.0)
    li.done()

    # turntable
    t = f.table("turntable")
    spr = t.integer("steps_per_revolution", 3200, lo=4)
    direction = t.integer("direction", 1)
    if direction not in (1, -1):
        raise t.fail("direction", f"must be 1 or -1, got {direction}")
    table_radius = t.number("radius_mm", 100.0, positive=True)
    table_albedo = t.vector("albedo", 3, [0.35, 0.35, 0.35], lo=0.0)
    marker_fields = t.table("markers") if t.has("markers") else None
    missed = t.integer_rows("missed_steps", 2, [])
    for at, count in missed:
        if at < 1:
            raise t.fail("missed_steps", f"must each start at a commanded step of at least 1, got {at}")
        if not 1 <= count < spr:
            raise t.fail("missed_steps", f"must each lose 1 to {spr - 1} microsteps, got {count}")
    if len({at for at, _ in missed}) != len(missed):
        raise t.fail("missed_steps", f"repeat a step: {missed}")
    t.done()
    turntable = Turntable(point=to_cam(np.zeros(3)), axis=R_cw @ [0.0, 0.0, 1.0],
                          steps_per_revolution=spr, direction=direction)
    R_ct, t_ct = turntable.T_cam_table()
    # table-from-world: both frames share origin and z; they differ by a turn about z
    R_tw = R_ct.T @ R_cw
    markers = None if marker_fields is None else _table_markers(marker_fields, R_tw, table_radius)

    # lasers
    lasers = []
    for i, lf in enumerate(f.tables("lasers")):
        lid = lf.integer("id", i, lo=0)
        pos = lf.vector("position_mm", 3)
        aim = lf.vector("aim_mm", 3, [0.0, 0.0, 50.0])
        lroll = math.radians(lf.number("roll_deg", 0.0, lo=-45, hi=45))
        thick = lf.number("thickness_mm", 0.4, positive=True)
        power = lf.number("power", 2.0, lo=0.0)
        colour_name = lf.string("colour", None, choices=tuple(LASER_COLOUR_RGB)) if lf.has("colour") else None
        colour = lf.vector("colour_rgb", 3, list(LASER_COLOUR_RGB[colour_name or "red"]), lo=0.0)
        if colour_name is None:  # named by the channel it is brightest in (white if none stands out)
            order = np.argsort(colour)[::-1]
            colour_name = ("red", "green", "blue")[order[0]] if colour[order[0]] > 2 * colour[order[1]] else "white"
        stepper = lf.boolean("stepper", False)
        lspr = lf.integer("steps_per_revolution", 3200, lo=4)
        ax_off = lf.vector("axis_offset_mm", 3, [0.0, 0.0, 0.0])
        ax_dir = lf.vector("axis_direction", 3, [0.0, 0.0, 1.0])
        lf.done()
        beam = aim - pos
        if np.linalg.norm(beam) < 1.0:
            raise lf.fail("aim_mm", "must be away from position_mm")
        beam /= np.linalg.norm(beam)
        up = rotation_about_axis(beam, lroll) @ [0.0, 0.0, 1.0]
        n_w = np.cross(beam, up)
        if np.linalg.norm(n_w) < 1e-3:
            raise lf.fail("aim_mm", "must not lie straight above or below the laser")
        n_w /= np.linalg.norm(n_w)
        n_c = R_cw @ n_w
        src_c = to_cam(pos)
        axis = None
        if stepper:
            if np.linalg.norm(ax_dir) < 1e-9:
                raise lf.fail("axis_direction", "must not be zero")
            axis = LaserAxis(point=to_cam(pos + ax_off), direction=R_cw @ (ax_dir / np.linalg.norm(ax_dir)))
        laser = Laser(id=lid, plane=np.concatenate([n_c, [n_c @ src_c]]), axis=axis, steps_per_revolution=lspr,
                      colour=colour_name)
        lasers.append(LaserSource(laser, src_c, thick, power, colour, stepper))
    ids = [ls.laser.id for ls in lasers]
    if len(set(ids)) != len(ids):
        raise f.fail("lasers", f"have repeated ids {ids}")

    # board
    b = f.table("board")
    btype = b.string("type", "chessboard", choices=("chessboard",))
    corners = b.vector("inner_corners", 2, lo=2)
    square = b.number("square_mm", positive=True)
    spec = board_from_dict({"type": btype, "inner_corners": [int(corners[0]), int(corners[1])], "square_mm": square})
    margin = b.number("margin_mm", square, lo=0.0)
    white = b.number("white", 0.85, lo=0.0, hi=1.0)
    black = b.number("black", 0.04, lo=0.0, hi=1.0)
    mount_h = b.number("mount_height_mm", 10.0, lo=0.0)
    mount_y = b.number("mount_offset_mm", 0.0)
    hand = b.table("hand", {})
    hand_poses = {
        "min_distance_mm": hand.number("min_distance_mm", 200.0, positive=True),
        "max_distance_mm": hand.number("max_distance_mm", 450.0, positive=True),
        "max_tilt_deg": hand.number("max_tilt_deg", 35.0, lo=0.0, hi=70.0),
    }
    hand.done()
    b.done()
    # standing on the table facing the camera: board x -> world x, board y -> world -z, z -> world +y
    R_wb = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    u0, u1, v0, v1 = (-square - margin, spec.cols * square + margin, -square - margin, spec.rows * square + margin)
    top = mount_h + (v1 - v0)
    t_wb = np.array([-(u0 + u1) / 2, -mount_y, top + v0])  # board origin sits v0 below the top edge
    board = BoardSetup(spec, margin, white, black, (R_tw @ R_wb, R_tw @ t_wb))

    # object
    obj = None
    if f.has("object"):
        o = f.table("object")
        ref_path = (path.parent / o.string("file")).resolve()
        if not ref_path.exists():
            raise o.fail("file", f"names {ref_path}: no such file")
        if not ref_path.is_file():
            raise o.fail("file", f"names {ref_path}, which is not a reference object file (.toml)")
        ref = load_object(ref_path)
        offset = o.vector("offset_mm", 2, [0.0, 0.0])
        yaw = o.number("yaw_deg", 0.0)
        tilt = o.number("tilt_deg", 0.0, lo=0.0, hi=30.0)
        tilt_az = o.number("tilt_azimuth_deg", 0.0)
        pose_axis = o.vector("pose_axis", 3, [1.0, 0.0, 0.0])
        if not np.linalg.norm(pose_axis) > 0:
            raise o.fail("pose_axis", "must not be the zero vector")
        pose_deg = o.number("pose_deg", 0.0, lo=-360.0, hi=360.0)
        albedo = o.vector("albedo", 3, ref.albedo.tolist(), lo=0.0)
        o.done()
        R_pose = rotation_about_axis(pose_axis / np.linalg.norm(pose_axis), math.radians(pose_deg)) if pose_deg else None
        R_wo, t_wo = _resting_pose(object_mesh(ref), offset, math.radians(yaw), math.radians(tilt), math.radians(tilt_az),
                                   R_pose)
        placement = {"offset_mm": offset.tolist(), "yaw_deg": yaw, "tilt_deg": tilt, "tilt_azimuth_deg": tilt_az,
                     "pose_axis": pose_axis.tolist(), "pose_deg": pose_deg}
        obj = PlacedObject(ref, albedo, (R_tw @ R_wo, R_tw @ t_wo), placement)
    f.done()

    scene = Scene(
        path=path.resolve(), name=name, preset=preset, camera=model, turntable=turntable,
        table_radius_mm=table_radius, table_albedo=table_albedo, lasers=lasers,
        light_cam=to_cam(light_world), light_power=light_power, sensor=sensor, board=board,
        object=obj, T_cam_world=(R_cw, t_cw), hand_poses=hand_poses, markers=markers,
        missed_steps=sorted((int(a), int(c)) for a, c in missed),
    )
    if preset == "small":
        scene.camera = scale_camera(model, 0.5)
        scene.sensor.blur_px = max(0.5, sensor.blur_px * 0.5)
    return scene


def _table_markers(m: Fields, R_tw: np.ndarray, table_radius: float) -> TableMarkers:
    """``[turntable.markers]``: the markers printed on the plate (positions in the world frame at step 0)."""
    from calib.markers import make_markers, marker_cells

    dictionary = m.string("dictionary", "DICT_4X4_50")
    size = m.number("size_mm", positive=True)
    ids_raw = m.integer_list("ids")
    if len(set(ids_raw)) != len(ids_raw):
        raise m.fail("ids", f"repeat an id: {ids_raw}")
    n = len(ids_raw)
    pos = m.vectors("positions_mm", 2, n)
    angles = m.vector("angles_deg", (n,), [0.0] * n)
    margin = m.number("margin_mm", size / 4, lo=0.0)
    white = m.number("white", 0.85, lo=0.0, hi=1.0)
    black = m.number("black", 0.04, lo=0.0, hi=1.0)
    m.done()
    try:
        spec = make_markers(dictionary, size, ids_raw)
    except FabScanError as e:
        raise m.fail("ids" if "ids" in str(e) else "dictionary", f"is wrong: {e}") from None
    order = np.argsort(ids_raw)
    pos_w = pos[order]
    centres = np.column_stack([pos_w, np.zeros(n)]) @ R_tw.T
    turn = math.atan2(R_tw[1, 0], R_tw[0, 0])
    reach = np.linalg.norm(centres[:, :2], axis=1) + (size / 2 + margin) * math.sqrt(2)
    if np.any(reach > table_radius):
        raise m.fail("positions_mm", f"put a marker past the table's edge (radius {table_radius:g} mm)")
    ids = [int(ids_raw[i]) for i in order]
    return TableMarkers(spec, centres[:, :2], np.radians(angles[order]) + turn, margin, white, black,
                        [marker_cells(dictionary, i) for i in ids])


def _resting_pose(mesh, offset: np.ndarray, yaw: float, tilt: float, tilt_az: float,
                  R_pose: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World-from-object pose of an object first turned over by ``R_pose`` (the pose it is scanned in:
    upright is the identity, on its back a 90 degree turn about a horizontal axis), then turned by ``yaw``,
    tilted, resting on z = 0 (its lowest point on the table plane) at ``offset``."""
    R = rotation_about_axis(np.array([math.cos(tilt_az), math.sin(tilt_az), 0.0]), tilt) @ rotation_about_axis(
        np.array([0.0, 0.0, 1.0]), yaw
    )
    if R_pose is not None:
        R = R @ R_pose
    v = np.asarray(mesh.vertices) @ R.T
    return R, np.array([offset[0], offset[1], -v[:, 2].min()])


def hand_board_pose(scene: Scene, index: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Camera-from-board ``(R, t)`` of the ``index``-th hand-held board pose (camera calibration).

    Poses spread over the image (the first ones cover its centre and corners, for the lens's
    distortion), at varied distances and tilts, always wholly in view. Deterministic in
    ``(seed, index)``.
    """
    w, h = scene.image_size
    u0, u1, v0, v1 = scene.board.extent
    outline = np.array([[u0, v0, 0], [u1, v0, 0], [u1, v1, 0], [u0, v1, 0]], float)
    centre = np.array([(u0 + u1) / 2, (v0 + v1) / 2, 0.0])
    hp = scene.hand_poses
    lens, intr = scene.camera.intrinsics()
    rng = np.random.default_rng([seed, 9137, index])
    # a 3x3 grid of image targets first (centre, edges and corners), then random ones; the board
    # is pulled from its target towards the image centre until it is wholly in view
    grid = [(0.5, 0.5)] + [(x, y) for y in (0.05, 0.5, 0.95) for x in (0.05, 0.5, 0.95) if (x, y) != (0.5, 0.5)]
    margin = 0.01 * w
    mt = math.radians(hp["max_tilt_deg"])
    for attempt in range(500):
        if index < len(grid):
            tx, ty = grid[index]
        else:
            tx, ty = rng.uniform(0.0, 1.0), rng.uniform(0.0, 1.0)
        lo_d, hi_d = hp["min_distance_mm"], hp["max_distance_mm"]
        if (tx, ty) != (0.5, 0.5) and index < len(grid):
            lo_d = (lo_d + hi_d) / 2  # far enough to reach the image's edges and corners
        dist = rng.uniform(lo_d, hi_d)
        ax, ay, az = rng.uniform(-mt, mt), rng.uniform(-mt, mt), rng.uniform(-0.35, 0.35)
        R = (rotation_about_axis(np.array([0, 0, 1.0]), az) @ rotation_about_axis(np.array([1.0, 0, 0]), ax)
             @ rotation_about_axis(np.array([0, 1.0, 0]), ay))
        for alpha in np.linspace(1.0, 0.0, 21):
            target = np.array([0.5 + alpha * (tx - 0.5), 0.5 + alpha * (ty - 0.5)]) * [w - 1, h - 1]
            ray = mrcal.unproject(target, lens, intr, normalize=True)
            t = ray * dist / ray[2] - R @ centre
            pts = outline @ R.T + t
            if np.any(pts[:, 2] < 50):
                continue
            px = mrcal.project(pts, lens, intr)
            if np.all((px[:, 0] > margin) & (px[:, 0] < w - 1 - margin)
                      & (px[:, 1] > margin) & (px[:, 1] < h - 1 - margin)):
                return R, t
    raise FabScanError(f"cannot place hand-held board pose {index}: the board is too large for the view")
