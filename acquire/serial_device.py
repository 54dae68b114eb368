"""The FabScan scanner over its serial line: laser, light and the two steppers.

Speaks the FabScan100 byte protocol (9600 baud, raw bytes) that the original
FabScan firmware and this project's ``firmware/`` understand, and uses the
extensions of ``firmware/`` (version query, move acknowledgement, 16-bit step
counts, step rate and acceleration) when the firmware reports them.  The
protocol table is in ``firmware/README.md``.

Units: steps are integer microsteps (FabScan hardware: 3200 per revolution),
step rates are steps per second, accelerations steps per second squared,
times seconds, light levels 0..255.

The high-level interface, shared with the simulated scanner, is
:meth:`SerialDevice.turn_table`, :meth:`SerialDevice.turn_laser`,
:meth:`SerialDevice.set_laser`, :meth:`SerialDevice.set_light` and
:meth:`SerialDevice.close`; every call returns when the scanner has done it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import serial
import serial.tools.list_ports

from calib.errors import FabScanError

# Host -> device, the original FabScan100 commands.
LASER_OFF = 200
LASER_ON = 201
STEP = 202  # + N (0..255)
DIRECTION_CW = 203
DIRECTION_CCW = 204
STEPPER_ON = 205
STEPPER_OFF = 206
LIGHT_ON = 207  # + intensity (0..255)
LIGHT_OFF = 208
PING = 210
PONG = 211  # device -> host, also once at boot
SELECT_STEPPER = 212  # + id, echoed

TURNTABLE_STEPPER = 10
LASER_STEPPER = 11

# Host -> device, extensions of firmware/.
VERSION = 220  # reply: 220 MAJOR MINOR CAPS
SET_ACK = 221  # + 0/1
STEP16 = 222  # + HI LO
SET_RATE = 223  # + HI LO, steps/s
SET_ACCEL = 224  # + HI LO, steps/s^2
REPLY_DONE = 225  # device -> host after a move, while SET_ACK is on

CAP_ACK, CAP_STEP16, CAP_RATE, CAP_ACCEL = 0x01, 0x02, 0x04, 0x08

ORIGINAL_STEP_RATE = 1000.0 / 6.0  # steps/s: the original firmware's 3 ms low + 3 ms high
RATE_MIN, RATE_MAX = 16, 10000  # steps/s accepted by firmware/

# USB serial chips seen on Arduino Unos and their clones.
_ARDUINO_USB_VIDS = {0x2341, 0x2A03, 0x1A86, 0x0403, 0x10C4}


class DeviceError(FabScanError, RuntimeError):
    """The scanner cannot be opened, does not answer, or went away; the message is one line."""


@dataclass(frozen=True)
class FirmwareInfo:
    """What the firmware said of itself; ``version`` is None for the original firmware."""

    version: tuple[int, int] | None
    capabilities: int = 0

    @property
    def ack(self) -> bool:
        return bool(self.capabilities & CAP_ACK)

    @property
    def step16(self) -> bool:
        return bool(self.capabilities & CAP_STEP16)

    @property
    def rate(self) -> bool:
        return bool(self.capabilities & CAP_RATE)

    @property
    def accel(self) -> bool:
        return bool(self.capabilities & CAP_ACCEL)

    @property
    def name(self) -> str:
        if self.version is None:
            return "FabScan100 protocol (no extensions)"
        return f"fabscan-firmware {self.version[0]}.{self.version[1]}"


def find_ports() -> list[str]:
    """Serial ports that may be a FabScan's Arduino, most likely first (device paths)."""
    likely, other = [], []
    for info in serial.tools.list_ports.comports():
        name = info.device
        if info.vid in _ARDUINO_USB_VIDS:
            likely.append(name)
        elif any(k in name for k in ("ttyACM", "ttyUSB", "usbmodem", "usbserial")):
            other.append(name)
    return likely + other


def move_duration(steps: int, rate: float, accel: float = 0.0) -> float:
    """Seconds a move of ``steps`` takes at top ``rate`` (steps/s) and ``accel`` (steps/s^2, 0 = none).

    Mirrors the firmware's symmetric ramp (firmware/src/motion.c) to within a few percent.
    """
    if steps <= 0:
        return 0.0
    if accel <= 0:
        return steps / rate
    ramp_steps = rate * rate / (2.0 * accel)
    if steps >= 2.0 * ramp_steps:
        return 2.0 * rate / accel + (steps - 2.0 * ramp_steps) / rate
    return 2.0 * math.sqrt(steps / accel)


class SerialDevice:
    """A FabScan on a serial port.

    ``port`` is a device path (``/dev/ttyACM0``, ``COM3``, a pty); None tries
    :func:`find_ports` in turn.  ``timeout`` (s) bounds the handshake and every
    reply.  ``step_rate`` (steps/s) and ``acceleration`` (steps/s^2) are sent
    when the firmware supports them; None keeps the firmware's default (the
    original 166.7 steps/s, no ramp).  ``use_extensions=False`` speaks only
    the original protocol, as to an original FabScan firmware.

    Raises :class:`DeviceError` when no scanner answers.
    """

    def __init__(
        self,
        port: str | None = None,
        *,
        timeout: float = 2.0,
        step_rate: int | None = None,
        acceleration: int | None = None,
        use_extensions: bool = True,
        baudrate: int = 9600,
    ) -> None:
        self.timeout = float(timeout)
        self._serial: serial.Serial | None = None
        self._selected: int | None = None
        self._clockwise: dict[int, bool] = {}
        self._enabled: dict[int, bool] = {}
        self.step_rate: float = ORIGINAL_STEP_RATE
        self.acceleration: float = 0.0
        self.firmware = FirmwareInfo(None)
        #: signed microsteps turned since open, per stepper id
        self.position: dict[int, int] = {TURNTABLE_STEPPER: 0, LASER_STEPPER: 0}

        candidates = [port] if port is not None else find_ports()
        if not candidates:
            raise DeviceError("no FabScan found: no serial port looks like an Arduino (give the port)")
        errors = []
        for name in candidates:
            try:
                self._open(name, baudrate)
                break
            except DeviceError as e:
                errors.append(str(e))
        else:
            raise DeviceError(errors[0] if len(errors) == 1 else "; ".join(errors))

        if use_extensions:
            self.firmware = self.query_version()
            if self.firmware.ack:
                self._send(SET_ACK, 1)
            if step_rate is not None and self.firmware.rate:
                self.set_step_rate(step_rate)
            if acceleration is not None and self.firmware.accel:
                self.set_acceleration(acceleration)

    # ---- connection ----

    def _open(self, port: str, baudrate: int) -> None:
        self.port = port
        try:
            self._serial = serial.Serial(port, baudrate, timeout=0.05, write_timeout=self.timeout)
        except (serial.SerialException, OSError, ValueError) as e:
            raise DeviceError(f"cannot open {port}: {_reason(e)}") from None
        try:
            self._handshake()
        except DeviceError:
            self._serial.close()
            self._serial = None
            raise

    def _handshake(self) -> None:
        # A real Uno resets when the port opens and sends a pong once booted;
        # pings also hurry its bootloader on to the firmware.
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            self._write(bytes([PING]))
            if self._read_until(PONG, min(0.25, max(0.0, deadline - time.monotonic()))):
                time.sleep(0.03)  # let an answer to an earlier ping arrive, then drop it
                self._serial.reset_input_buffer()
                return
        raise DeviceError(f"no FabScan answered on {self.port} within {self.timeout:g} s")

    def close(self) -> None:
        """Turn the laser off, release the steppers, restore the original protocol's
        behaviour (no acks, default timing) and close the port; safe to call twice."""
        if self._serial is None:
            return
        try:
            self._write(bytes([LASER_OFF]))
            if self.firmware.ack:
                self._send(SET_ACK, 0)
            if self.step_rate != ORIGINAL_STEP_RATE:
                self._send(SET_RATE, 0, 0)
            if self.acceleration:
                self._send(SET_ACCEL, 0, 0)
            for stepper, enabled in self._enabled.items():
                if enabled:
                    self.select_stepper(stepper)
                    self._write(bytes([STEPPER_OFF]))
            self.ping()  # answered once the commands above are done
        except DeviceError:
            pass
        finally:
            self._serial.close()
            self._serial = None

    def __enter__(self) -> SerialDevice:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- bytes ----

    def _write(self, data: bytes) -> None:
        if self._serial is None:
            raise DeviceError(f"the FabScan on {self.port} is closed")
        try:
            self._serial.write(data)
        except (serial.SerialException, OSError) as e:
            raise DeviceError(f"lost the FabScan on {self.port}: {_reason(e)}") from None

    def _send(self, *values: int) -> None:
        self._write(bytes(values))

    def _read(self, n: int, timeout: float) -> bytes:
        """Up to n bytes, waiting at most ``timeout`` s."""
        if self._serial is None:
            raise DeviceError(f"the FabScan on {self.port} is closed")
        out = b""
        deadline = time.monotonic() + timeout
        try:
            while len(out) < n:
                out += self._serial.read(n - len(out))
                if time.monotonic() >= deadline:
                    break
        except (serial.SerialException, OSError) as e:
            raise DeviceError(f"lost the FabScan on {self.port}: {_reason(e)}") from None
        return out

    def _read_until(self, byte: int, timeout: float) -> bool:
        """Read and drop bytes until ``byte``; False if it did not come within ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while True:
            got = self._read(1, max(0.0, deadline - time.monotonic()))
            if got and got[0] == byte:
                return True
            if time.monotonic() >= deadline:
                return False

    # ---- the protocol, command by command ----

    def ping(self) -> float:
        """Round trip of a ping, in seconds."""
        t0 = time.monotonic()
        self._send(PING)
        if not self._read_until(PONG, self.timeout):
            raise DeviceError(f"no FabScan answered on {self.port} within {self.timeout:g} s")
        return time.monotonic() - t0

    def query_version(self) -> FirmwareInfo:
        """Ask for the version; the original firmware ignores the question and gives FirmwareInfo(None)."""
        self._send(VERSION)
        if not self._read_until(VERSION, min(self.timeout, 0.3)):
            return FirmwareInfo(None)
        rest = self._read(3, self.timeout)
        if len(rest) < 3:
            raise DeviceError(f"short version reply from the FabScan on {self.port}")
        return FirmwareInfo((rest[0], rest[1]), rest[2])

    def laser_on(self) -> None:
        self._send(LASER_ON)

    def laser_off(self) -> None:
        self._send(LASER_OFF)

    def light(self, intensity: int) -> None:
        """Light at ``intensity`` 0..255 (0 is off, 255 fully on)."""
        if not 0 <= intensity <= 255:
            raise ValueError(f"light intensity {intensity} is not in 0..255")
        self._send(LIGHT_ON, int(intensity))

    def light_off(self) -> None:
        self._send(LIGHT_OFF)

    def select_stepper(self, stepper: int) -> None:
        """Make ``stepper`` (TURNTABLE_STEPPER or LASER_STEPPER) the one later commands act on."""
        if self._selected == stepper:
            return
        self._send(SELECT_STEPPER, stepper)
        got = self._read(1, self.timeout)
        if got != bytes([stepper]):
            raise DeviceError(f"the FabScan on {self.port} did not confirm stepper {stepper} (got {got!r})")
        self._selected = stepper

    def set_direction(self, clockwise: bool) -> None:
        """Direction of the selected stepper: clockwise drives DIR high."""
        self._send(DIRECTION_CW if clockwise else DIRECTION_CCW)
        if self._selected is not None:
            self._clockwise[self._selected] = bool(clockwise)

    def enable(self) -> None:
        """Power the selected stepper (it then holds its position)."""
        self._send(STEPPER_ON)
        if self._selected is not None:
            self._enabled[self._selected] = True

    def disable(self) -> None:
        """Release the selected stepper."""
        self._send(STEPPER_OFF)
        if self._selected is not None:
            self._enabled[self._selected] = False

    def set_step_rate(self, rate: int) -> None:
        """Top step rate in steps/s (RATE_MIN..RATE_MAX); needs the extensions."""
        if not self.firmware.rate:
            raise DeviceError(f"the firmware on {self.port} ({self.firmware.name}) has a fixed step rate")
        rate = int(min(max(rate, RATE_MIN), RATE_MAX))
        self._send(SET_RATE, rate >> 8, rate & 0xFF)
        self.step_rate = float(rate)

    def set_acceleration(self, accel: int) -> None:
        """Acceleration in steps/s^2, 0 for none; needs the extensions."""
        if not self.firmware.accel:
            raise DeviceError(f"the firmware on {self.port} ({self.firmware.name}) has no acceleration")
        accel = int(min(max(accel, 0), 0xFFFF))
        self._send(SET_ACCEL, accel >> 8, accel & 0xFF)
        self.acceleration = float(accel)

    def step(self, steps: int) -> None:
        """Make ``steps`` >= 0 steps on the selected stepper and return when they are done.

        Sent in chunks of at most 65535 steps (16-bit extension) or 255 (original
        protocol).  Each chunk's end is the firmware's acknowledgement; without
        it, the time the chunk takes at the step rate and then a ping, which the
        original firmware answers only once it has finished stepping.
        """
        if steps < 0:
            raise ValueError(f"step count {steps} is negative; set the direction instead")
        chunk_max = 0xFFFF if self.firmware.step16 else 255
        while steps > 0:
            n = min(steps, chunk_max)
            if self.firmware.step16:
                self._send(STEP16, n >> 8, n & 0xFF)
            else:
                self._send(STEP, n)
            duration = move_duration(n, self.step_rate, self.acceleration)
            if self.firmware.ack:
                if not self._read_until(REPLY_DONE, 1.5 * duration + self.timeout):
                    raise DeviceError(
                        f"the FabScan on {self.port} did not finish a move of {n} steps "
                        f"within {1.5 * duration + self.timeout:.1f} s"
                    )
            else:
                time.sleep(duration)
                self._send(PING)
                if not self._read_until(PONG, 0.5 * duration + self.timeout):
                    raise DeviceError(f"no FabScan answered on {self.port} after a move of {n} steps")
            if self._selected in self.position:
                self.position[self._selected] += n if self._clockwise.get(self._selected, False) else -n
            steps -= n

    # ---- the high-level interface ----

    def turn_table(self, steps: int) -> None:
        """Turn the table by ``steps`` signed microsteps (positive = clockwise, DIR high); blocks until done."""
        self._turn(TURNTABLE_STEPPER, int(steps))

    def turn_laser(self, steps: int) -> None:
        """Turn the laser stepper by ``steps`` signed microsteps (positive = clockwise); blocks until done."""
        self._turn(LASER_STEPPER, int(steps))

    def set_laser(self, on: bool) -> None:
        self.laser_on() if on else self.laser_off()

    def set_light(self, level: int) -> None:
        """Light level 0..255; 0 turns it off."""
        self.light(level) if level > 0 else self.light_off()

    def _turn(self, stepper: int, steps: int) -> None:
        if steps == 0:
            return
        self.select_stepper(stepper)
        if not self._enabled.get(stepper, False):
            self.enable()
        clockwise = steps > 0
        if self._clockwise.get(stepper) is not clockwise:
            self.set_direction(clockwise)
        self.step(abs(steps))


def _reason(e: BaseException) -> str:
    """The last line of an exception's message, for one-line errors."""
    text = str(e).strip() or type(e).__name__
    if isinstance(getattr(e, "errno", None), int) and e.errno > 0:  # pyserial's "[Errno 2] could not open port..."
        import os

        return os.strerror(e.errno)
    if "returned no data" in text:  # pyserial's words for a port that went away
        return "the device disconnected"
    return text.splitlines()[-1]
