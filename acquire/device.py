"""The scanner interface that the real FabScan and the simulated one both implement.

Capture sequences (:mod:`acquire.sequences`) drive a scanner only through :class:`Scanner`,
so one sequence runs on either. Motions are relative, in signed microsteps; the sequence keeps
the count from the start of the capture. Board placement is the user's job on real hardware:
the three board hooks there prompt the user (see :class:`PromptingBoardHooks`); the simulator
moves its virtual board instead.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class LaserInfo:
    """One laser of a scanner: its id, its stepper's microsteps per revolution, whether it can turn."""

    id: int
    steps_per_revolution: int = 3200
    movable: bool = False
    colour: str | None = None  # red, green, blue or white; None: not known (read as red)

    def to_dict(self) -> dict[str, Any]:
        """The laser's entry in ``capture.json``'s ``lasers``."""
        d: dict[str, Any] = {"id": self.id, "steps_per_revolution": self.steps_per_revolution, "movable": self.movable}
        if self.colour is not None:
            d["colour"] = self.colour
        return d


@runtime_checkable
class Scanner(Protocol):
    """A turntable line-laser scanner: motors, lasers, light and a camera.

    Attributes: ``image_size`` ``(width, height)`` px of the frames :meth:`grab` returns,
    ``turntable_steps_per_revolution`` (microsteps) and ``lasers`` (:class:`LaserInfo` list).
    """

    image_size: tuple[int, int]
    turntable_steps_per_revolution: int
    lasers: list[LaserInfo]

    def turn_table(self, steps: int) -> None:
        """Turn the table by ``steps`` signed microsteps (positive: the table's positive direction)."""

    def turn_laser(self, steps: int, laser: int = 0) -> None:
        """Turn laser ``laser``'s stepper by ``steps`` signed microsteps (movable lasers only)."""

    def set_laser(self, on: bool, laser: int = 0) -> None:
        """Switch laser ``laser`` on or off."""

    def set_light(self, level: int) -> None:
        """Set the LED light, 0 (off) to 255 (full)."""

    def grab(self) -> np.ndarray:
        """A fresh frame of the current state: uint8 BGR (H,W,3) or grey (H,W)."""

    def info(self) -> dict[str, Any]:
        """What ``capture.json`` records as ``device`` (name, firmware, camera, exposure, ...)."""

    def close(self) -> None:
        """Switch lasers and light off and release the hardware."""

    # --- the board hooks: the user's part on real hardware, the simulator's on the virtual one
    def present_board(self, index: int, count: int) -> None:
        """Have the board held in front of the camera in pose ``index`` of ``count`` (camera calibration)."""

    def mount_board(self) -> None:
        """Have the board stand on the turntable facing the camera, fixed to it (laser/turntable calibration)."""

    def remove_board(self) -> None:
        """Have the board taken away (and the object put back on the table)."""

    def restore_state(self, turntable_step: int, laser_steps: dict[int, int]) -> None:
        """Told on resume where the capture left the motors (microsteps from the capture's start).

        Real hardware keeps its position and ignores this (the user must not move it while the
        capture is interrupted); the simulator starts afresh, so it takes up that state.
        """


class PromptingBoardHooks:
    """Board hooks for real hardware: each asks the user to place the board and waits.

    ``prompt`` shows a message and returns when the user is ready (default: ``input``).
    """

    def __init__(self, prompt: Callable[[str], Any] | None = None) -> None:
        self._prompt = prompt or (lambda msg: input(msg + " Press Enter when ready. "))

    def present_board(self, index: int, count: int) -> None:
        self._prompt(
            f"Board pose {index + 1} of {count}: hold the board still in front of the camera, "
            "in a new place and at a new tilt (fill the image's corners too)."
        )

    def mount_board(self) -> None:
        self._prompt("Stand the board on the turntable facing the camera (take any object off the table).")

    def remove_board(self) -> None:
        self._prompt("Take the board off the turntable and put the object on it.")

    def restore_state(self, turntable_step: int, laser_steps: dict[int, int]) -> None:
        return None
