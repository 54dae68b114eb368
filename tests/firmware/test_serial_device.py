"""The serial driver's pure parts: port discovery and move timing (no simulator needed)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from acquire import serial_device
from acquire.serial_device import DeviceError, FirmwareInfo, move_duration
from calib.errors import FabScanError


def test_device_error_is_a_user_error():
    assert issubclass(DeviceError, FabScanError) and issubclass(DeviceError, RuntimeError)


def test_find_ports_puts_arduinos_first(monkeypatch):
    ports = [
        SimpleNamespace(device="/dev/ttyS0", vid=None),
        SimpleNamespace(device="/dev/ttyUSB3", vid=0x9999),
        SimpleNamespace(device="/dev/ttyACM0", vid=0x2341),
    ]
    monkeypatch.setattr(serial_device.serial.tools.list_ports, "comports", lambda: ports)
    assert serial_device.find_ports() == ["/dev/ttyACM0", "/dev/ttyUSB3"]


def test_no_port_found_is_a_one_line_error(monkeypatch):
    monkeypatch.setattr(serial_device.serial.tools.list_ports, "comports", lambda: [])
    with pytest.raises(DeviceError, match="^no FabScan found: no serial port looks like an Arduino"):
        serial_device.SerialDevice()


def test_move_duration():
    assert move_duration(0, 1000) == 0
    assert move_duration(255, serial_device.ORIGINAL_STEP_RATE) == pytest.approx(1.53)
    # Trapezoid: 0.1 s up, 200 steps at 2000/s, 0.1 s down.
    assert move_duration(400, 2000, 20000) == pytest.approx(0.3)
    # Triangle: too short to reach the top rate.
    assert move_duration(10, 5000, 1000) == pytest.approx(2 * (10 / 1000) ** 0.5)


def test_firmware_info():
    assert FirmwareInfo(None).name == "FabScan100 protocol (no extensions)"
    info = FirmwareInfo((1, 0), 0x0F)
    assert info.name == "fabscan-firmware 1.0" and info.ack and info.step16 and info.rate and info.accel
    assert not FirmwareInfo((1, 0), 0x02).ack
