"""The renderer: one ray per pixel of the distorted camera, hit geometry, lighting, the sensor.

Frames are rendered in two passes. The *geometry pass* (per turntable step and board
placement, cached) casts the camera's rays, which are unprojected once per camera through its
full lens model: the object with embree (in the object frame, so its BVH is built once), the
table disk and the board analytically. It keeps, per pixel, what was hit, where (camera frame,
mm), its normal (facing the camera) and albedo (the board's print box-filtered over the pixel).
The *shading pass* (per frame) adds ambient and LED light, each laser's sheet (a Gaussian in
the hit point's distance from the plane, Lambertian in the direction to the laser source,
shadowed by anything between the point and the source), speckle, optical blur, shot and read
noise, and 8-bit quantisation with saturation. Noise is drawn from a generator seeded by the
caller, so a frame is a pure function of (scene, state, seed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import embreex.mesh_construction as em_mesh
import embreex.rtcore_scene as em_scene
import mrcal
import numpy as np

from acquire.sim.objects import object_mesh
from acquire.sim.scene import Scene, T_cam_table_at

NOTHING, OBJECT, TABLE, BOARD = 0, 1, 2, 3
_SHEET_SIGMAS = 4.0  # the sheet is evaluated out to this many sigmas from the plane
_SHADOW_EPS_MM = 0.01


_RAYS: dict = {}
_BVHS: dict = {}


def camera_rays(model: mrcal.cameramodel):
    """Unit rays (N,3) float64 and float32 of every pixel (row-major), and which are valid.

    Unprojecting a frame's pixels through the lens model costs more than casting them, so the
    rays are cached per camera (a few cameras at most).
    """
    lens, intr = model.intrinsics()
    w, h = (int(v) for v in model.imagersize())
    key = (lens, tuple(np.round(intr, 12)), w, h)
    if key not in _RAYS:
        x, y = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        rays = mrcal.unproject(np.stack([x.ravel(), y.ravel()], axis=1), lens, intr, normalize=True)
        bad = ~np.all(np.isfinite(rays), axis=1) | (rays[:, 2] <= 0)
        rays[bad] = [0.0, 0.0, 1.0]
        rays = np.ascontiguousarray(rays)
        if len(_RAYS) >= 4:
            _RAYS.pop(next(iter(_RAYS)))
        _RAYS[key] = (rays, rays.astype(np.float32), ~bad)
    return _RAYS[key]


def _object_bvh(obj):
    """The object's mesh, face normals, bounding sphere and embree scene (cached per definition)."""
    key = repr(obj.to_dict())
    if key not in _BVHS:
        mesh = object_mesh(obj)
        lo, hi = mesh.bounds
        centre = (lo + hi) / 2
        bound = (centre, float(np.linalg.norm(mesh.vertices - centre, axis=1).max()) * 1.001 + 0.01)
        bvh = em_scene.EmbreeScene()
        em_mesh.TriangleMesh(bvh, np.ascontiguousarray(mesh.vertices[mesh.faces], dtype=np.float32))
        if len(_BVHS) >= 4:
            _BVHS.pop(next(iter(_BVHS)))
        _BVHS[key] = (mesh, np.asarray(mesh.face_normals, dtype=float), bound, bvh)
    return _BVHS[key]


@dataclass
class SimState:
    """What the simulated scanner is doing: steps, lasers, light and where the board is.

    ``board`` is None (no board), ``"turntable"`` (standing on the table, turning with it) or
    ``("hand", R, t)`` (held in front of the camera, camera-from-board pose in mm).
    """

    turntable_step: int = 0
    laser_steps: tuple[int, ...] = ()
    lasers_on: tuple[bool, ...] = ()
    light: int = 0
    board: object = None
    object_visible: bool = True
    table_visible: bool = True


@dataclass
class Geometry:
    """The geometry pass: per pixel (flattened, row-major) what the camera ray hits first."""

    kind: np.ndarray  # (N,) uint8: NOTHING, OBJECT, TABLE or BOARD
    depth: np.ndarray  # (N,) float64 ray length to the hit, mm (inf where nothing)
    normal: np.ndarray  # (N,3) float32 unit normal facing the camera (camera frame)
    albedo: np.ndarray  # (N,3) float32 R G B
    T_cam_obj: tuple[np.ndarray, np.ndarray] | None  # object pose at this step
    T_cam_board: tuple[np.ndarray, np.ndarray] | None
    led: np.ndarray | None = None  # (N,) float32 LED irradiance (cos / r^2), computed on first use


class Renderer:
    """Renders a :class:`Scene` for a :class:`SimState`; camera rays and the object's BVH are built once."""

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self.width, self.height = scene.image_size
        self.rays, self._rays32, self._ray_ok = camera_rays(scene.camera)
        self._mesh = None
        self._embree = None
        if scene.object is not None:
            self._mesh, self._face_normals, self._bound, self._embree = _object_bvh(scene.object.object)
        self._cache_key = None
        self._cache: Geometry | None = None

    # ---------------------------------------------------------------- geometry pass
    def geometry(self, state: SimState) -> Geometry:
        """The geometry pass for ``state`` (cached for the last turntable step and board placement)."""
        board = state.board
        bkey = board if not isinstance(board, tuple) else ("hand", board[1].tobytes(), board[2].tobytes())
        key = (state.turntable_step, bkey, state.object_visible, state.table_visible)
        if key != self._cache_key:
            self._cache = self._geometry(state)
            self._cache_key = key
        return self._cache

    def _geometry(self, state: SimState) -> Geometry:
        sc = self.scene
        n = len(self.rays)
        depth = np.full(n, np.inf)
        kind = np.zeros(n, np.uint8)
        normal = np.zeros((n, 3), np.float32)
        albedo = np.zeros((n, 3), np.float32)
        rays = self.rays

        T_obj = None
        if self._embree is not None and state.object_visible:
            R, t = T_cam_table_at(sc.turntable, state.turntable_step, *sc.object.T_table_obj)
            T_obj = (R, t)
            hit, dist, prim = self._cast_object(R, t)
            depth[hit] = dist
            kind[hit] = OBJECT
            nrm = _times(self._face_normals[prim], R.T).astype(np.float32)
            # normals face the camera (surfaces are opaque: the side the camera sees is the lit side)
            flip = np.einsum("ij,ij->i", nrm, self._rays32[hit]) > 0
            nrm[flip] *= -1
            normal[hit] = nrm
            albedo[hit] = sc.object.albedo

        # table disk: the plane through the turntable point, normal along the axis (facing up)
        ax, pt = sc.turntable.axis, sc.turntable.point
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = (ax @ pt) / (rays @ ax)
            # |tt*ray - pt|^2 without forming the points
            r2 = tt * tt - 2.0 * tt * (rays @ pt) + pt @ pt
            on_table = (tt > 0) & (tt < depth) & (r2 < sc.table_radius_mm**2) & self._ray_ok
        idx = np.flatnonzero(on_table) if state.table_visible else np.zeros(0, int)
        depth[idx] = tt[idx]
        kind[idx] = TABLE
        normal[idx] = ax if ax @ pt < 0 else -ax
        albedo[idx] = sc.table_albedo

        T_board = None
        if state.board is not None:
            if isinstance(state.board, tuple):
                T_board = (state.board[1], state.board[2])
            else:
                T_board = sc.T_cam_board_on_table(state.turntable_step)
            self._board_pass(T_board, depth, kind, normal, albedo)

        kind[~self._ray_ok] = NOTHING
        return Geometry(kind, depth, normal, albedo, T_obj, T_board)

    def _cast_object(self, R: np.ndarray, t: np.ndarray):
        """Cast the camera rays at the object posed ``x_cam = R x_obj + t``: hit mask, depths, faces.

        Only rays inside the cone around the object's bounding sphere are cast.
        """
        centre_obj, radius = self._bound
        c = R @ centre_obj + t
        dc = np.linalg.norm(c)
        if dc <= radius:
            cand = np.flatnonzero(self._ray_ok)
        else:
            cos_max = math.sqrt(1.0 - (radius / dc) ** 2)
            cand = np.flatnonzero((self._rays32 @ (c / dc).astype(np.float32) > cos_max - 1e-6) & self._ray_ok)
        origin = (-R.T @ t).astype(np.float32)
        dirs = _times(self._rays32[cand], R.astype(np.float32))  # R^T d
        origins = np.broadcast_to(origin, dirs.shape).copy()
        res = self._embree.run(origins, dirs, query="INTERSECT", output=1)
        prim = res["primID"]
        ok = prim >= 0
        hit = np.zeros(len(self.rays), bool)
        hit[cand[ok]] = True
        return hit, res["tfar"][ok].astype(float), prim[ok]

    def _board_pass(self, T_board, depth, kind, normal, albedo) -> None:
        sc = self.scene
        R, t = T_board
        nb = R[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            tb = (nb @ t) / (self.rays @ nb)
        # board-frame (u, v) of every pixel's ray on the board plane: R^T (tb * ray - t)
        uv = tb[:, None] * _times(self.rays, R[:, :2]) - (t @ R[:, :2])
        u0, u1, v0, v1 = sc.board.extent
        with np.errstate(invalid="ignore"):
            on_board = ((tb > 0) & (tb < depth) & self._ray_ok & (uv[:, 0] >= u0) & (uv[:, 0] <= u1)
                        & (uv[:, 1] >= v0) & (uv[:, 1] <= v1))
        idx = np.flatnonzero(on_board)
        depth[idx] = tb[idx]
        kind[idx] = BOARD
        normal[idx] = nb if nb @ t < 0 else -nb
        albedo[idx] = self._board_albedo(idx, uv)[:, None]

    def _board_albedo(self, idx: np.ndarray, uv_all: np.ndarray) -> np.ndarray:
        """The board's print box-filtered over each pixel's footprint, analytically.

        ``uv_all`` (N,2) holds every pixel's board-plane coordinates (mm); the footprint of a
        pixel is spanned by the central differences to its neighbours' (u, v). The filter is a
        box in (u, v) with the footprint's variance along each axis: it is symmetric, so every
        printed edge keeps its exact position (no sampling phase bias), and it is separable, so
        the chessboard's average is a product of one-dimensional integrals.
        """
        b = self.scene.board
        U = uv_all.reshape(self.height, self.width, 2)
        with np.errstate(invalid="ignore"):
            Jx = np.empty_like(U)
            Jx[:, 1:-1] = 0.5 * (U[:, 2:] - U[:, :-2])
            Jx[:, 0], Jx[:, -1] = U[:, 1] - U[:, 0], U[:, -1] - U[:, -2]
            Jy = np.empty_like(U)
            Jy[1:-1] = 0.5 * (U[2:] - U[:-2])
            Jy[0], Jy[-1] = U[1] - U[0], U[-1] - U[-2]
        uv = uv_all[idx]
        J_x = Jx.reshape(-1, 2)[idx]
        J_y = Jy.reshape(-1, 2)[idx]
        width = np.sqrt(J_x**2 + J_y**2)  # (M,2) box widths along u and v, mm
        width[~np.isfinite(width)] = 0.0
        sq = b.spec.square_mm
        fu_in, fu_sig = _box_filtered_grid(uv[:, 0], width[:, 0], -sq, b.spec.cols * sq, sq)
        fv_in, fv_sig = _box_filtered_grid(uv[:, 1], width[:, 1], -sq, b.spec.rows * sq, sq)
        black = 0.5 * (fu_in * fv_in + fu_sig * fv_sig)  # fraction of the footprint on black squares
        return (b.white - (b.white - b.black) * black).astype(np.float32)

    # ---------------------------------------------------------------- shading pass
    def radiance(self, state: SimState, rng: np.random.Generator, details: dict | None = None) -> np.ndarray:
        """Scene radiance (H,W,3) float32, R G B, 1.0 = full scale on a white surface.

        ``details``, if a dict, receives per-laser truth: the pixels inside the sheet, their
        distance from the plane, whether they are shadowed and their laser irradiance.
        """
        sc = self.scene
        g = self.geometry(state)
        hit = g.kind != NOTHING
        light = sc.sensor.ambient * np.ones(len(g.kind), np.float32)
        if state.light > 0:
            light += (state.light / 255.0) * sc.light_power * self._led(g)
        rad = g.albedo * light[:, None]
        for li, src in enumerate(sc.lasers):
            if li >= len(state.lasers_on) or not state.lasers_on[li]:
                continue
            step = state.laser_steps[li] if li < len(state.laser_steps) else 0
            plane = src.laser.plane_at_step(step)
            source = src.source_at_step(step)
            sig = src.thickness_mm
            dist = np.full(len(g.kind), np.inf)
            dist[hit] = (self.rays[hit] @ plane[:3]) * g.depth[hit] - plane[3]
            idx = np.flatnonzero(np.abs(dist) < _SHEET_SIGMAS * sig)
            p = self.rays[idx] * g.depth[idx, None]
            to_src = source - p
            r = np.linalg.norm(to_src, axis=1)
            ldir = to_src / r[:, None]
            cos_i = np.maximum(0.0, np.einsum("ij,ij->i", g.normal[idx].astype(float), ldir))
            shadow = self._shadowed(g, idx, p, ldir, r)
            sheet = np.exp(-0.5 * (dist[idx] / sig) ** 2)
            irr = src.power * sheet * cos_i * (300.0 / r) * ~shadow
            if sc.sensor.speckle > 0:
                irr = irr * np.maximum(0.0, 1.0 + sc.sensor.speckle * rng.standard_normal(len(idx)))
            band = int(np.argmax(src.colour_rgb))  # the albedo at the laser's wavelength: its brightest channel's
            rad[idx] += (g.albedo[idx, band] * irr)[:, None].astype(np.float32) * src.colour_rgb.astype(np.float32)
            if details is not None:
                details[src.laser.id] = {"pixels": idx, "distance": dist[idx], "shadowed": shadow,
                                         "irradiance": irr, "cos": cos_i}
        return rad.reshape(self.height, self.width, 3)

    def _led(self, g: Geometry) -> np.ndarray:
        if g.led is None:
            hit = np.flatnonzero(g.kind != NOTHING)
            p = self.rays[hit] * g.depth[hit, None]
            to_l = self.scene.light_cam - p
            r = np.linalg.norm(to_l, axis=1)
            cos = np.maximum(0.0, np.einsum("ij,ij->i", g.normal[hit].astype(float), to_l) / r)
            led = np.zeros(len(g.kind), np.float32)
            led[hit] = cos * (300.0 / r) ** 2
            g.led = led
        return g.led

    def _shadowed(self, g: Geometry, idx: np.ndarray, p: np.ndarray, ldir: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Whether anything lies between the hit points ``p`` (M,3) and the laser source."""
        shadow = np.zeros(len(idx), bool)
        if len(idx) == 0:
            return shadow
        start = p + _SHADOW_EPS_MM * (ldir + g.normal[idx].astype(float))
        if g.T_cam_obj is not None:
            R, t = g.T_cam_obj
            o = _times(start - t, R).astype(np.float32)
            d = _times(ldir, R).astype(np.float32)
            occ = self._embree.run(o, d, dists=(r - 2 * _SHADOW_EPS_MM).astype(np.float32), query="OCCLUDED")
            shadow |= np.asarray(occ) >= 0
        if g.T_cam_board is not None:
            R, t = g.T_cam_board
            nb = R[:, 2]
            den = ldir @ nb
            with np.errstate(divide="ignore", invalid="ignore"):
                s = (nb @ t - start @ nb) / den
            ok = np.isfinite(s) & (s > 0) & (s < r) & (g.kind[idx] != BOARD)
            q = _times(start + ldir * np.where(ok, s, 0.0)[:, None] - t, R)
            u0, u1, v0, v1 = self.scene.board.extent
            shadow |= ok & (q[:, 0] >= u0) & (q[:, 0] <= u1) & (q[:, 1] >= v0) & (q[:, 1] <= v1)
        return shadow

    # ---------------------------------------------------------------- the sensor
    def render(self, state: SimState, rng: np.random.Generator) -> np.ndarray:
        """One 8-bit frame for ``state``: BGR (H,W,3), or grey (H,W) if the scene's sensor is grey."""
        s = self.scene.sensor
        dn = self.radiance(state, rng)
        dn *= np.float32(255.0 * s.exposure)
        if s.blur_px > 0:
            dn = cv2.GaussianBlur(dn, (0, 0), s.blur_px, borderType=cv2.BORDER_REFLECT)
        if not s.colour:
            dn = cv2.transform(dn, np.array([[0.299, 0.587, 0.114]], np.float32))[:, :, 0]
        # OpenCV's generator, seeded from the caller's: 10x faster than numpy's for a frame
        noise = np.empty(dn.shape, np.float32)
        cv2.setRNGSeed(int(rng.integers(0, 2**31 - 1)))
        cv2.randn(noise.reshape(dn.shape[0], -1), 0.0, 1.0)
        # shot noise (variance proportional to the signal) and read noise
        sd = np.maximum(dn, 0)
        sd *= np.float32(s.shot_noise_gain)
        sd += np.float32(s.read_noise_dn**2)
        np.sqrt(sd, out=sd)
        noise *= sd
        dn += noise
        np.rint(dn, out=dn)
        np.clip(dn, 0, 255, out=dn)
        img = dn.astype(np.uint8)
        return np.ascontiguousarray(img[:, :, ::-1]) if img.ndim == 3 else img

def _times(X: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``X @ M`` for points (N,3) and a (3,k) matrix; OpenCV's transform is ~30x faster than matmul here."""
    if len(X) == 0:
        return np.zeros((0, M.shape[1]), X.dtype)
    out = cv2.transform(np.ascontiguousarray(X).reshape(-1, 1, 3), np.ascontiguousarray(M.T, dtype=X.dtype))
    return out.reshape(len(X), M.shape[1])


def _tri(u: np.ndarray, sq: float) -> np.ndarray:
    """Primitive of the square wave that is +1 on [0, sq), -1 on [sq, 2 sq), periodic."""
    x = np.mod(u / sq, 2.0)
    return sq * (1.0 - np.abs(x - 1.0))


def _box_filtered_grid(u: np.ndarray, w: np.ndarray, lo: float, hi: float, sq: float):
    """Box averages (width ``w``) at ``u`` of the grid's indicator on [lo, hi] and of indicator x square wave."""
    half = np.maximum(w, 1e-9) / 2
    a = np.clip(u - half, lo, hi)
    b = np.clip(u + half, lo, hi)
    inside = (b - a) / (2 * half)
    signed = (_tri(b, sq) - _tri(a, sq)) / (2 * half)
    point = w < 1e-6  # a vanishing footprint: the point value
    if np.any(point):
        up = u[point]
        ins = ((up >= lo) & (up <= hi)).astype(float)
        inside[point] = ins
        signed[point] = ins * np.where(np.mod(np.floor(up / sq), 2) == 0, 1.0, -1.0)
    return inside, signed


def state_seed(seed: int, state: SimState, board_index: int) -> list[int]:
    """The noise generator's seed for a frame: the user's seed and the whole scanner state."""
    off = 1 << 40
    return [int(seed), state.turntable_step + off, *(s + off for s in state.laser_steps),
            int("".join("1" if on else "0" for on in state.lasers_on) or "0", 2),
            state.light, board_index + 2, int(state.object_visible) + 2 * int(state.table_visible)]


def frame_angle(scene: Scene, step: int) -> float:
    """The table angle in degrees at turntable ``step`` (for messages)."""
    return math.degrees(scene.turntable.angle(step))
