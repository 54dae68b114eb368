"""The simulated scanner: a :class:`acquire.device.Scanner` that renders its scene.

It keeps the state real hardware would have (step counters from its start, lasers, light,
where the board is) and renders that state on :meth:`SimScanner.grab`. Frames are a pure
function of the scene, the state and the seed: the same seed gives the same bytes, and a
resumed capture the same frames as an uninterrupted one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from acquire.device import LaserInfo
from acquire.sim.render import Renderer, SimState, state_seed
from acquire.sim.scene import Scene, hand_board_pose, load_scene
from calib.boards import BoardSpec
from calib.errors import FabScanError


class SimScanner:
    """A virtual FabScan over a :class:`Scene` (see :func:`acquire.sim.scene.load_scene`).

    ``seed`` seeds the sensor noise and the hand-held board poses.
    """

    def __init__(self, scene: Scene | Path | str | None = None, seed: int = 0, preset: str = "full") -> None:
        self.scene = scene if isinstance(scene, Scene) else load_scene(scene, preset)
        self.seed = int(seed)
        self.renderer = Renderer(self.scene)
        self.image_size = self.scene.image_size
        self.turntable_steps_per_revolution = self.scene.turntable.steps_per_revolution
        self.lasers = [
            LaserInfo(ls.laser.id, ls.laser.steps_per_revolution, ls.movable, ls.laser.colour)
            for ls in self.scene.lasers
        ]
        self._index = {ls.laser.id: i for i, ls in enumerate(self.scene.lasers)}
        self.turntable_step = 0
        self.laser_steps = [0] * len(self.lasers)
        self.lasers_on = [False] * len(self.lasers)
        self.light = 0
        self.board: Any = None  # None, "turntable" or ("hand", index)
        self.object_visible = True
        self.table_visible = True
        self.grabs = 0
        self._hand_poses: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    @property
    def board_base_mm(self) -> float:
        """Height (mm) of the board's lowest row of points above the table, standing on the turntable."""
        R, t = self.scene.board.T_table_board
        return float(np.min((self.scene.board.spec.object_points() @ np.asarray(R).T + t)[:, 2]))

    @property
    def board_spec(self) -> BoardSpec:
        """The board the scene's user holds."""
        return self.scene.board.spec

    @property
    def marker_spec(self) -> BoardSpec | None:
        """The marker target printed on the scene's turntable (None: a plain table)."""
        return None if self.scene.markers is None else self.scene.markers.spec

    # ------------------------------------------------------------------ Scanner
    def _laser(self, laser: int) -> int:
        if laser not in self._index:
            raise FabScanError(f"the simulated scanner has no laser {laser} (it has {sorted(self._index)})")
        return self._index[laser]

    def turn_table(self, steps: int) -> None:
        self.turntable_step += int(steps)

    def turn_laser(self, steps: int, laser: int = 0) -> None:
        i = self._laser(laser)
        if not self.lasers[i].movable:
            raise FabScanError(f"laser {laser} of the scene is fixed; it has no stepper to turn")
        self.laser_steps[i] += int(steps)

    def set_laser(self, on: bool, laser: int = 0) -> None:
        self.lasers_on[self._laser(laser)] = bool(on)

    def set_light(self, level: int) -> None:
        if not 0 <= int(level) <= 255:
            raise FabScanError(f"light level must be 0..255, got {level}")
        self.light = int(level)

    def state(self) -> SimState:
        """The current state as the renderer takes it (board pose resolved)."""
        board = self.board
        if isinstance(board, tuple):
            if board[1] not in self._hand_poses:
                self._hand_poses[board[1]] = hand_board_pose(self.scene, board[1], self.seed)
            R, t = self._hand_poses[board[1]]
            board = ("hand", R, t)
        # the table is where the stepper really went (it may have missed steps), not where it was told to go
        return SimState(self.scene.true_turntable_step(self.turntable_step), tuple(self.laser_steps),
                        tuple(self.lasers_on), self.light, board, self.object_visible, self.table_visible)

    def _board_index(self) -> int:
        if self.board is None:
            return -1
        if self.board == "turntable":
            return -2
        return int(self.board[1])

    def grab(self) -> np.ndarray:
        state = self.state()
        rng = np.random.default_rng(state_seed(self.seed, state, self._board_index()))
        self.grabs += 1
        return self.renderer.render(state, rng)

    def info(self) -> dict[str, Any]:
        lens, _ = self.scene.camera.intrinsics()
        w, h = self.image_size
        return {
            "name": "fabscan-sim",
            "firmware": "simulated",
            "camera": f"simulated {lens} {w}x{h}",
            "exposure": f"{self.scene.sensor.exposure:g}",
            "scene": str(self.scene.path),
            "preset": self.scene.preset,
            "seed": self.seed,
        }

    def close(self) -> None:
        self.lasers_on = [False] * len(self.lasers)
        self.light = 0

    # ------------------------------------------------------------------ board hooks
    def present_board(self, index: int, count: int) -> None:
        """Hold the board in hand pose ``index``: away from the scanner, so table and object are out of view."""
        self.board = ("hand", int(index))
        self.object_visible = False
        self.table_visible = False

    def mount_board(self) -> None:
        """Stand the board on the turntable (the object is taken off)."""
        self.board = "turntable"
        self.object_visible = False
        self.table_visible = True

    def remove_board(self) -> None:
        self.board = None
        self.object_visible = True
        self.table_visible = True

    def clear_table(self) -> None:
        """Take board and object off: the bare turntable (its markers) in view."""
        self.board = None
        self.object_visible = False
        self.table_visible = True

    def restore_state(self, turntable_step: int, laser_steps: dict[int, int]) -> None:
        self.turntable_step = int(turntable_step)
        for lid, s in laser_steps.items():
            self.laser_steps[self._laser(lid)] = int(s)

    # ------------------------------------------------------------------ truth
    def board_pose(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Camera-from-board ``(R, t)`` (mm) of the board in the current state, or None."""
        st = self.state()
        if st.board is None:
            return None
        if isinstance(st.board, tuple):
            return st.board[1], st.board[2]
        return self.scene.T_cam_board_on_table(st.turntable_step)
