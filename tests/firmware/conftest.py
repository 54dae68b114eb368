"""Fixtures for the firmware tests: the build (AVR firmware, host unit tests,
simavr harness) and a running harness with the firmware on a pty (helpers in fabscan_harness.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from fabscan_harness import BUILD_DIR, FIRMWARE_DIR, Harness, build_firmware  # noqa: F401


@pytest.fixture(scope="session")
def firmware_build() -> Path:
    """Builds firmware/build/{fabscan.elf,fabscan.hex,fabscan-sim,protocol_test} once per session."""
    return build_firmware()


@pytest.fixture
def harness(firmware_build: Path):
    h = Harness(firmware_build)
    yield h
    h.stop()


@pytest.fixture
def harness_factory(firmware_build: Path):
    """Starts harnesses with options (``speed``, ``trace``); all are stopped at the end of the test."""
    started: list[Harness] = []

    def start(**options) -> Harness:
        h = Harness(firmware_build, **options)
        started.append(h)
        return h

    yield start
    for h in started:
        h.stop()
