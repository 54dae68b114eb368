"""Property-based tests of the firmware's byte protocol (host build of firmware/src/protocol.c).

The parser and dispatcher are compiled for the host into a small shared library with recording fs_hw_*
functions; hypothesis feeds them arbitrary byte streams (biased towards the opcodes) with parser resets (the
250 ms silence timeout) anywhere, and every call they make must be what an independent Python model of the
protocol (as docs/hardware.md and protocol.h describe it) makes: no byte sequence hangs the parser, moves an
unknown stepper, or sets a rate outside its clamp.
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess
from pathlib import Path

import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

FIRMWARE = Path(__file__).resolve().parents[2] / "firmware"

SHIM = r"""
#include <stdbool.h>
#include <stdint.h>
#include "protocol.h"

enum { MAXLOG = 1 << 16 };
static int32_t log_[MAXLOG][5];
static int n_;

static void rec(int a, int b, int c, int d, int e)
{
    if (n_ < MAXLOG) {
        log_[n_][0] = a; log_[n_][1] = b; log_[n_][2] = c; log_[n_][3] = d; log_[n_][4] = e;
        n_++;
    }
}
void fs_hw_laser(bool on) { rec(1, on, 0, 0, 0); }
void fs_hw_light(uint8_t v) { rec(2, v, 0, 0, 0); }
void fs_hw_enable(uint8_t s, bool on) { rec(3, s, on, 0, 0); }
void fs_hw_direction(uint8_t s, bool cw) { rec(4, s, cw, 0, 0); }
void fs_hw_move(uint8_t s, uint16_t steps, uint16_t rate, uint16_t accel) { rec(5, s, steps, rate, accel); }
void fs_hw_send(uint8_t b) { rec(6, b, 0, 0, 0); }

/* bytes[i] < 0 is a parser reset (the silence timeout); returns the number of log entries */
int shim_run(const int32_t *bytes, int n, int32_t *out, int max)
{
    fs_parser p;
    fs_device d;
    fs_command c;
    fs_parser_init(&p);
    fs_device_init(&d);
    n_ = 0;
    for (int i = 0; i < n; i++) {
        if (bytes[i] < 0) {
            fs_parser_reset(&p);
            continue;
        }
        if (fs_parser_feed(&p, (uint8_t)bytes[i], &c)) {
            rec(100, c.opcode, c.arg, 0, 0);
            fs_device_execute(&d, &c);
        }
    }
    rec(101, fs_parser_pending(&p), 0, 0, 0);
    int m = n_ < max ? n_ : max;
    for (int i = 0; i < m; i++)
        for (int k = 0; k < 5; k++)
            out[5 * i + k] = log_[i][k];
    return m;
}
"""


@pytest.fixture(scope="module")
def protocol(tmp_path_factory):
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler for the host build of the protocol")
    d = tmp_path_factory.mktemp("protocol")
    (d / "shim.c").write_text(SHIM)
    lib = d / "libprotocol.so"
    r = subprocess.run([cc, "-std=c99", "-O1", "-shared", "-fPIC", "-I", str(FIRMWARE / "src"), "-o", str(lib),
                        str(FIRMWARE / "src" / "protocol.c"), str(d / "shim.c")], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.fail(f"host build of the protocol failed: {r.stderr}")
    so = ctypes.CDLL(str(lib))
    so.shim_run.restype = ctypes.c_int

    def run(stream: list[int]) -> list[tuple[int, ...]]:
        arr = (ctypes.c_int32 * max(1, len(stream)))(*stream)
        out = (ctypes.c_int32 * (5 * 20000))()
        n = so.shim_run(arr, len(stream), out, 20000)
        return [tuple(out[5 * i: 5 * i + 5]) for i in range(n)]

    return run


# ---------------------------------------------------------------- the model

ARGS = {200: 0, 201: 0, 203: 0, 204: 0, 205: 0, 206: 0, 208: 0, 209: 0, 210: 0, 220: 0,
        202: 1, 207: 1, 212: 1, 221: 1, 222: 2, 223: 2, 224: 2}
TURNTABLE, LASER = 10, 11


def model(stream: list[int]) -> list[tuple[int, ...]]:
    """What the protocol says the firmware does with ``stream`` (negative entries: a parser reset)."""
    log: list[tuple[int, ...]] = []
    pending, missing, arg = None, 0, 0
    selected, ack, rate, accel = TURNTABLE, False, 0, 0

    def execute(op: int, a: int) -> None:
        nonlocal selected, ack, rate, accel
        known = selected in (TURNTABLE, LASER)
        if op in (200, 201):
            log.append((1, int(op == 201), 0, 0, 0))
        elif op in (202, 222):
            if known and a > 0:
                log.append((5, selected, a, rate, accel))
            if ack:
                log.append((6, 225, 0, 0, 0))
        elif op in (203, 204) and known:
            log.append((4, selected, int(op == 203), 0, 0))
        elif op in (205, 206) and known:
            log.append((3, selected, int(op == 205), 0, 0))
        elif op == 207:
            log.append((2, a & 0xFF, 0, 0, 0))
        elif op == 208:
            log.append((2, 0, 0, 0, 0))
        elif op == 209:
            log.append((6, 254, 0, 0, 0))
        elif op == 210:
            log.append((6, 211, 0, 0, 0))
        elif op == 212:
            selected = a & 0xFF
            log.append((6, selected, 0, 0, 0))
        elif op == 220:
            log.extend([(6, 220, 0, 0, 0), (6, 1, 0, 0, 0), (6, 0, 0, 0, 0), (6, 0x0F, 0, 0, 0)])
        elif op == 221:
            ack = a != 0
        elif op == 223:
            rate = 0 if a == 0 else min(max(a, 16), 10000)
        elif op == 224:
            accel = a

    for b in stream:
        if b < 0:
            pending, missing, arg = None, 0, 0
            continue
        if pending is None:
            n = ARGS.get(b)
            if n is None:
                continue
            if n == 0:
                log.append((100, b, 0, 0, 0))
                execute(b, 0)
            else:
                pending, missing, arg = b, n, 0
            continue
        arg = ((arg << 8) | b) & 0xFFFF
        missing -= 1
        if missing == 0:
            log.append((100, pending, arg, 0, 0))
            execute(pending, arg)
            pending, arg = None, 0
    log.append((101, int(pending is not None), 0, 0, 0))
    return log


opcode = st.sampled_from(sorted(ARGS) + [211, 213, 214, 225, 254, 255, 0])
byte = st.one_of(opcode, st.integers(0, 255), st.sampled_from([TURNTABLE, LASER]))
streams = st.lists(st.one_of(byte, byte, byte, byte, st.just(-1)), max_size=120)


@settings(max_examples=400, deadline=None)
@given(streams)
def test_parser_and_dispatcher_follow_the_protocol(protocol, stream):
    assert protocol(stream) == model(stream)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 255), max_size=60), st.lists(st.sampled_from(sorted(ARGS)), min_size=1, max_size=10),
       st.data())
def test_a_reset_after_any_junk_resynchronises(protocol, junk, ops, data):
    """After any bytes and a timeout reset, well-formed commands are parsed exactly (nothing is lost)."""
    cmds = []
    for op in ops:
        cmds += [op] + [data.draw(st.integers(0, 255)) for _ in range(ARGS[op])]
    got = [e for e in protocol(junk + [-1] + cmds) if e[0] == 100]
    tail = [e for e in model(cmds) if e[0] == 100]
    assert got[len(got) - len(tail):] == tail and len(got) >= len(tail)


@settings(max_examples=200, deadline=None)
@given(streams)
def test_no_stream_moves_an_unknown_stepper_or_leaves_the_rate_clamp(protocol, stream):
    for kind, a, b, c, d in protocol(stream):
        if kind in (3, 4, 5):
            assert a in (TURNTABLE, LASER)
        if kind == 5:
            assert b > 0 and (c == 0 or 16 <= c <= 10000)


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.integers(0, 65535), st.integers(0, 40), st.integers(9990, 10010)), st.integers(1, 255))
def test_set_rate_then_step(protocol, rate, steps):
    stream = [223, rate >> 8, rate & 0xFF, 202, steps]
    assert protocol(stream) == model(stream)
