"""The firmware in simavr, through the Python driver and through raw bytes.

Each test starts its own simulator (fixture ``harness``); pin effects are read
from the simulator's counters, never inferred from the replies alone.
"""

from __future__ import annotations

import math
import os
import pty
import subprocess
import threading
import time

import pytest
import serial

from acquire.serial_device import (
    DeviceError,
    SerialDevice,
    LASER_STEPPER,
    TURNTABLE_STEPPER,
    move_duration,
)

PING, PONG = 210, 211
DONE, UNKNOWN = 225, 254


@pytest.fixture
def port(harness):
    s = serial.Serial(harness.pty, 9600, timeout=2)
    # The boot pong may come before or after the open: wait for a pong, then drop the rest.
    s.write(bytes([PING]))
    assert s.read(1) == bytes([PONG])
    time.sleep(0.05)
    s.reset_input_buffer()
    yield s
    s.close()


def exchange(port: serial.Serial, *data: int, timeout: float = 5.0) -> bytes:
    """Send ``data`` then a ping; return what came back before the pong.

    The firmware runs commands in order, so the pong means all of ``data`` is done.
    """
    port.write(bytes(data) + bytes([PING]))
    got = b""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        b = port.read(1)
        if b == bytes([PONG]):
            return got
        got += b
    raise AssertionError(f"no pong within {timeout} s (got {got!r})")


def wait_sim(harness, seconds: float) -> None:
    """Wait until the simulated clock has advanced by ``seconds`` (it may lag the wall clock)."""
    start = harness.status()["sim_us"]
    deadline = time.monotonic() + 10 * seconds + 5
    while harness.status()["sim_us"] - start < seconds * 1e6:
        assert time.monotonic() < deadline, "the simulator stalled"
        time.sleep(0.02)


def ramp_periods_us(n: int, rate: int, accel: int) -> list[float]:
    """Step periods the firmware should make (a mirror of firmware/src/motion.c)."""
    half = []
    for k in range(n):
        d = min(k, n - 1 - k)
        v = max(math.sqrt(2.0 * accel * (d + 0.5)), 16.0) if accel else rate
        half.append(round(1e6 / min(v, rate)) * 0.5)  # 0.5 us timer ticks
    return [a + b for a, b in zip(half, half[1:])]


def test_host_unit_tests(firmware_build):
    result = subprocess.run([str(firmware_build / "protocol_test")], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "PASSED" in result.stdout


def test_hex_is_built(firmware_build):
    hex_lines = (firmware_build / "fabscan.hex").read_text().splitlines()
    assert hex_lines[0].startswith(":") and hex_lines[-1] == ":00000001FF"


def test_boot_state_and_pong_at_boot(harness, port):
    state = harness.status()
    # Steppers off (ENABLE high), microstepping selected, laser and light off.
    assert (state["tt_enable"], state["ls_enable"], state["ms"]) == (1, 1, 1)
    assert (state["laser"], state["light"], state["tt_steps"], state["ls_steps"]) == (0, 0, 0, 0)
    port.reset_input_buffer()
    harness.reset()
    assert port.read(1) == bytes([PONG])
    port.write(bytes([PING]))
    assert port.read(1) == bytes([PONG])


def test_laser_and_light_bytes(harness, port):
    assert exchange(port, 201) == b""
    assert harness.status()["laser"] == 1
    exchange(port, 200)
    assert harness.status()["laser"] == 0
    exchange(port, 207, 255)
    assert harness.status()["light"] == 1
    exchange(port, 207, 0)
    assert harness.status()["light"] == 0
    exchange(port, 207, 255, 208)
    assert harness.status()["light"] == 0


def test_light_intensity_is_a_pwm_duty(harness, port):
    exchange(port, 207, 64)
    time.sleep(0.05)
    a = harness.status()
    time.sleep(0.3)
    b = harness.status()
    duty = (b["light_high_us"] - a["light_high_us"]) / (b["sim_us"] - a["sim_us"])
    assert duty == pytest.approx(64 / 256, abs=0.02)
    cycles = (b["light_edges"] - a["light_edges"]) / 2 / ((b["sim_us"] - a["sim_us"]) * 1e-6)
    assert cycles == pytest.approx(976.6, rel=0.02)
    exchange(port, 208)
    c = harness.status()
    time.sleep(0.05)
    assert c["light"] == 0 and harness.status()["light_edges"] == c["light_edges"]


def test_select_stepper_echoes_and_routes_commands(harness, port):
    assert exchange(port, 212, 10, 203, 205) == bytes([10])
    s = harness.status()
    assert (s["tt_dir"], s["tt_enable"], s["ls_dir"], s["ls_enable"]) == (1, 0, 0, 1)
    assert exchange(port, 212, 11, 203, 205) == bytes([11])
    s = harness.status()
    assert (s["tt_dir"], s["tt_enable"], s["ls_dir"], s["ls_enable"]) == (1, 0, 1, 0)
    exchange(port, 204, 206)
    s = harness.status()
    assert (s["tt_dir"], s["tt_enable"], s["ls_dir"], s["ls_enable"]) == (1, 0, 0, 1)
    # An unknown id is echoed; stepper commands then do nothing.
    assert exchange(port, 212, 42, 203, 205, 202, 5) == bytes([42])
    s2 = harness.status()
    assert {k: s2[k] for k in s if k.startswith(("tt_", "ls_"))} == {k: s[k] for k in s if k.startswith(("tt_", "ls_"))}


def test_exact_step_counts_direction_and_original_timing(harness, port):
    exchange(port, 212, 10, 205, 203, 202, 37)
    s = harness.status()
    assert (s["tt_steps"], s["tt_pos"], s["tt_steps_disabled"], s["ls_steps"]) == (37, 37, 0, 0)
    # The original firmware's 3 ms low + 3 ms high.
    assert s["tt_min_period_us"] == pytest.approx(6000, rel=0.002)
    assert s["tt_max_period_us"] == pytest.approx(6000, rel=0.002)
    exchange(port, 204, 202, 13)
    s = harness.status()
    assert (s["tt_steps"], s["tt_pos"]) == (50, 24)
    exchange(port, 212, 11, 205, 203, 202, 20, 212, 10)
    s = harness.status()
    assert (s["tt_steps"], s["ls_steps"], s["ls_pos"]) == (50, 20, 20)
    exchange(port, 202, 0)
    assert harness.status()["tt_steps"] == 50


def test_argument_byte_may_be_any_byte(harness, port):
    exchange(port, 223, 0x13, 0x88)  # 5000 steps/s, to keep it short
    exchange(port, 202, PING)  # 210 steps, not a ping
    assert harness.status()["tt_steps"] == 210
    exchange(port, 207, 212)  # intensity 212, not a select
    assert harness.status()["light"] in (0, 1) and harness.status()["light_edges"] > 0


def test_bytes_sent_during_a_move_are_kept(harness, port):
    port.write(bytes([202, 40, 201, 212, 11, 202, 3]))
    got = exchange(port)
    s = harness.status()
    assert got == bytes([11])
    assert (s["tt_steps"], s["ls_steps"], s["laser"]) == (40, 3, 1)


def test_209_and_junk_do_not_hang(harness, port):
    before = harness.status()
    assert exchange(port, 209) == bytes([UNKNOWN])
    junk = [b for b in range(256) if b < 200 or b == 211 or 213 <= b <= 219 or b >= 225]
    assert exchange(port, *junk) == b""
    after = harness.status()
    for key in ("tt_steps", "ls_steps", "laser", "light", "tt_enable", "tt_dir", "ls_enable", "ls_dir"):
        assert after[key] == before[key], key
    assert exchange(port, 209, 209) == bytes([UNKNOWN, UNKNOWN])


def test_interrupted_command_is_dropped_after_the_parse_timeout(harness, port):
    port.write(bytes([202]))  # a step command whose count never comes
    wait_sim(harness, 0.4)  # > FS_PARSE_TIMEOUT_MS (250 ms)
    assert exchange(port) == b""  # so this ping is a ping, not "210 steps"
    assert harness.status()["tt_steps"] == 0
    port.write(bytes([202]))
    time.sleep(0.05)  # well within the timeout: the argument still counts
    exchange(port, 4)
    assert harness.status()["tt_steps"] == 4


def test_ack_is_opt_in(harness, port):
    assert exchange(port, 202, 3) == b""
    assert exchange(port, 221, 1, 202, 3, 202, 0) == bytes([DONE, DONE])
    assert exchange(port, 221, 0, 202, 3) == b""
    assert harness.status()["tt_steps"] == 9


def test_version_query(harness, port):
    assert exchange(port, 220) == bytes([220, 1, 0, 0x0F])


def test_driver_with_extensions(harness):
    with SerialDevice(harness.pty, step_rate=8000) as dev:
        assert dev.firmware.version == (1, 0)
        assert dev.firmware.ack and dev.firmware.step16 and dev.firmware.rate and dev.firmware.accel
        harness.mark()
        t0 = time.monotonic()
        dev.turn_table(3200)  # one revolution in a single 16-bit command
        elapsed = time.monotonic() - t0
        s = harness.status()  # the move is acknowledged, so it is over now
        assert (s["tt_steps"], s["tt_pos"], s["tt_dir"], s["tt_enable"], s["tt_steps_disabled"]) == (3200, 3200, 1, 0, 0)
        assert (s["tt_last_us"] - s["tt_first_us"]) / 3199 == pytest.approx(125, abs=0.1)
        assert s["tt_min_period_us"] == pytest.approx(125, abs=5)
        assert s["tt_max_period_us"] == pytest.approx(125, abs=5)
        assert elapsed >= 0.38  # 3200 steps at 8000 steps/s in simulated real time
        dev.turn_table(-1000)
        dev.turn_laser(-70)
        s = harness.status()
        assert (s["tt_steps"], s["tt_pos"], s["ls_steps"], s["ls_pos"], s["ls_enable"]) == (4200, 2200, 70, -70, 0)
        assert dev.position == {TURNTABLE_STEPPER: 2200, LASER_STEPPER: -70}
        dev.set_laser(True)
        dev.set_light(255)
        dev.ping()
        s = harness.status()
        assert (s["laser"], s["light"]) == (1, 1)
        dev.set_light(0)
        dev.ping()
        assert harness.status()["light"] == 0
    s = harness.status()  # close() leaves the scanner safe
    assert (s["laser"], s["tt_enable"], s["ls_enable"]) == (0, 1, 1)


def test_close_restores_the_original_behaviour(harness, port):
    with SerialDevice(harness.pty, step_rate=5000, acceleration=1000):
        pass
    harness.mark()
    assert exchange(port, 202, 3) == b""  # no acknowledgement any more
    s = harness.status()
    assert s["tt_min_period_us"] == pytest.approx(6000, rel=0.002)
    assert s["tt_max_period_us"] == pytest.approx(6000, rel=0.002)


def test_acceleration_ramp(harness):
    rate, accel, n = 2000, 20000, 400
    with SerialDevice(harness.pty, step_rate=rate, acceleration=accel) as dev:
        harness.mark()
        dev.turn_table(n)
        s = harness.status()
    assert s["tt_steps"] == n
    assert s["tt_min_period_us"] == pytest.approx(1e6 / rate, rel=0.01)
    assert s["tt_max_period_us"] > 10 * 1e6 / rate  # it starts slowly
    duration_s = (s["tt_last_us"] - s["tt_first_us"]) * 1e-6
    assert duration_s == pytest.approx(move_duration(n, rate, accel), rel=0.05)
    assert duration_s * 1e6 == pytest.approx(sum(ramp_periods_us(n, rate, accel)), abs=50)


def test_ramp_at_top_rate_follows_the_profile(harness_factory, tmp_path):
    # Near 10000 steps/s the firmware has one period (1600 cycles) to compute the next.
    trace = tmp_path / "trace.txt"
    h = harness_factory(trace=trace)
    with SerialDevice(h.pty, step_rate=10000, acceleration=65535) as dev:
        dev.turn_table(6400)
    h.stop()  # flushes the trace
    rises = [int(line.split()[0]) for line in trace.read_text().splitlines() if line.endswith("tt_step 1")]
    periods = [(b - a) / 16.0 for a, b in zip(rises, rises[1:])]  # 16 cycles per us
    expected = ramp_periods_us(6400, 10000, 65535)
    assert len(periods) == len(expected)
    assert max(abs(p - e) for p, e in zip(periods, expected)) <= 3.0


def test_top_step_rate(harness):
    with SerialDevice(harness.pty, step_rate=10000) as dev:
        harness.mark()
        dev.turn_laser(2000)
        s = harness.status()
    assert s["ls_steps"] == 2000
    assert (s["ls_last_us"] - s["ls_first_us"]) / 1999 == pytest.approx(100, abs=0.1)
    # An interrupt (serial, light PWM) may delay one edge by a few microseconds.
    assert s["ls_min_period_us"] == pytest.approx(100, abs=5)
    assert s["ls_max_period_us"] == pytest.approx(100, abs=5)


def test_driver_with_original_protocol_only(harness, port):
    with SerialDevice(harness.pty, use_extensions=False) as dev:
        assert dev.firmware.version is None
        harness.mark()
        dev.turn_table(300)  # 255 + 45 with 202, timed from the original 166.7 steps/s
        s = harness.status()
        assert (s["tt_steps"], s["tt_pos"]) == (300, 300)
        assert s["tt_min_period_us"] == pytest.approx(6000, rel=0.002)
        assert s["tt_max_period_us"] < 50000  # the second chunk follows after one ping
        dev.turn_table(-5)
        assert harness.status()["tt_pos"] == 295
    # No acknowledgements were switched on: the firmware sends only pongs and echoes.
    assert exchange(port, 202, 1) == b""


def test_killed_harness_gives_device_error(harness):
    dev = SerialDevice(harness.pty, step_rate=1000)
    dev.turn_table(10)
    harness.kill()
    t0 = time.monotonic()
    with pytest.raises(DeviceError) as info:
        dev.turn_table(1000)
        dev.ping()
    assert time.monotonic() - t0 < 5
    assert harness.pty in str(info.value) and "\n" not in str(info.value)
    dev.close()


def test_killed_during_move_gives_device_error(harness):
    dev = SerialDevice(harness.pty)
    threading.Timer(0.5, harness.kill).start()
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match=harness.pty):
        dev.turn_table(1000)  # 6 s at the default 166.7 steps/s
    assert time.monotonic() - t0 < 2  # at once, not at the end of the move's timeout
    dev.close()


def test_silent_port_gives_one_line_error():
    master, slave = pty.openpty()
    name = os.ttyname(slave)
    try:
        t0 = time.monotonic()
        with pytest.raises(DeviceError, match=f"^no FabScan answered on {name} within 0.5 s$"):
            SerialDevice(name, timeout=0.5)
        assert time.monotonic() - t0 < 2
    finally:
        os.close(master)
        os.close(slave)


def test_missing_port_gives_one_line_error():
    with pytest.raises(DeviceError, match="^cannot open /dev/no-such-fabscan: "):
        SerialDevice("/dev/no-such-fabscan")
