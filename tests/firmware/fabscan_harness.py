"""The firmware's build and the simavr harness, for tests: ``build_firmware()`` and :class:`Harness`.

Shared by ``tests/firmware`` (its conftest's fixtures) and ``tests/acquire/test_e2e_simavr.py``.
"""

from __future__ import annotations

import fcntl
import os
import queue
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

FIRMWARE_DIR = Path(__file__).resolve().parents[2] / "firmware"
BUILD_DIR = FIRMWARE_DIR / "build"


def _missing_tools() -> list[str]:
    missing = [t for t in ("make", "avr-gcc", "avr-objcopy", "cc", "g++") if shutil.which(t) is None]
    if not Path("/usr/lib/avr/include/avr/io.h").exists():
        missing.append("avr-libc")
    if not Path("/usr/include/simavr/sim_avr.h").exists():
        missing.append("libsimavr-dev")
    if not Path("/usr/include/gtest/gtest.h").exists():
        missing.append("libgtest-dev")
    return missing


def build_firmware() -> Path:
    """Builds firmware/build/{fabscan.elf,fabscan.hex,fabscan-sim,protocol_test}; skips (fails on CI) without the tools."""
    missing = _missing_tools()
    if missing:
        message = f"firmware toolchain missing ({', '.join(missing)}): run .ci/install-firmware-deps"
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)
    BUILD_DIR.mkdir(exist_ok=True)
    # Parallel pytest workers share the build directory: one make at a time.
    with open(BUILD_DIR / ".make.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        result = subprocess.run(
            ["make", "-C", str(FIRMWARE_DIR), "firmware", "harness", "build/protocol_test"],
            capture_output=True,
            text=True,
        )
    if result.returncode != 0:
        pytest.fail(f"firmware build failed:\n{result.stdout}\n{result.stderr}")
    return BUILD_DIR


def _number(text: str) -> int | float:
    try:
        return int(text)
    except ValueError:
        return float(text)


class Harness:
    """A running fabscan-sim: ``pty`` is the serial port, ``status()`` the pin counters now."""

    def __init__(self, build: Path, speed: float = 1.0, trace: Path | None = None) -> None:
        cmd = [str(build / "fabscan-sim"), "--exit-on-eof", "--speed", str(speed)]
        if trace is not None:
            cmd += ["--trace", str(trace)]
        cmd.append(str(build / "fabscan.elf"))
        self.process = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1
        )
        self._lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._reader, daemon=True).start()
        ready = self._expect("ready", 10.0)
        self.fields = ready
        self.pty: str = str(ready["pty"])

    def _reader(self) -> None:
        for line in self.process.stdout:
            self._lines.put(line.rstrip("\n"))

    def _expect(self, word: str, timeout: float) -> dict[str, str]:
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self._lines.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"fabscan-sim printed no '{word}' line within {timeout} s") from None
            head, _, rest = line.partition(" ")
            if head == word:
                return dict(kv.split("=", 1) for kv in rest.split())

    def command(self, line: str) -> None:
        self.process.stdin.write(line + "\n")
        self.process.stdin.flush()

    def status(self) -> dict[str, int | float]:
        self.command("status")
        return {k: _number(v) for k, v in self._expect("status", 5.0).items()}

    def mark(self) -> None:
        """Restart the step-period statistics (first/last/min/max)."""
        self.command("mark")

    def reset(self) -> None:
        """Reset the MCU, as opening a real Uno's port does."""
        self.command("reset")

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
            self.process.wait(5)

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(5)
            except subprocess.TimeoutExpired:
                self.kill()
        for stream in (self.process.stdin, self.process.stderr):
            try:
                stream.close()
            except OSError:
                pass
