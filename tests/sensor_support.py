"""Helpers of the optoNCDT sensor tests (the Ethernet stream and RS422 readers and their
emulators): a parser fed by hand, a deadline-bounded poll, and an early compile of the
stream kernels so no emulator test starts with a backlog piled up during compilation."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np
import pytest

from drivers.ild_stream import (
    LOG_COLS,
    LOG_COUNTER,
    PS_FILL,
    PS_VALUE_LATE_NS,
    PS_VALUE_NM,
    PS_VALUE_NS,
    FrameLayout,
    parse_state,
    stream_feed,
    stream_poll,
    stream_stats,
)

RATE_HZ = 20_000.0
PERIOD_NS = 50_000
DEADLINE_S = 20.0  # how long a test waits for what an emulator sends, on a busy machine
DIST = FrameLayout(("distance",))  # the header's counter
CNT = FrameLayout(("counter", "distance"))  # the frame's counter field (24 bits)


class Parser:
    """A parse state, its buffer and a log ring; feeds bytes as a socket would."""

    def __init__(self, layout: FrameLayout, capacity: int = 4096, log_rows: int = 4096) -> None:
        self.ps = parse_state(layout, RATE_HZ, capacity)
        self.buf = np.zeros(capacity, dtype=np.uint8)
        self.log = np.zeros(log_rows * LOG_COLS, dtype=np.int64)

    def feed(self, data: bytes, now_ns: int = 0, chunk: int | None = None) -> int:
        """Copy ``data`` into the free tail in pieces of at most ``chunk``; frames decoded."""
        frames, pos = 0, 0
        while pos < len(data):
            fill = int(self.ps[PS_FILL])
            n = min(len(data) - pos, int(self.buf.size) - fill, chunk or len(data))
            self.buf[fill : fill + n] = np.frombuffer(data[pos : pos + n], dtype=np.uint8)
            frames += int(stream_feed(self.buf, self.ps, n, now_ns, self.log))
            pos += n
        return frames

    @property
    def stats(self) -> dict[str, int]:
        return stream_stats(self.ps)

    def rows(self) -> np.ndarray:
        n = min(int(self.stats["log_count"]), self.log.size // LOG_COLS)
        return self.log.reshape(-1, LOG_COLS)[:n]

    def newest(self) -> tuple[int, int, int]:
        """(distance nm or raw error, arrival ns, late ns) of the newest new frame."""
        ps = self.ps
        return int(ps[PS_VALUE_NM]), int(ps[PS_VALUE_NS]), int(ps[PS_VALUE_LATE_NS])

    def counters(self) -> list[int]:
        """The counters of the frames logged, in order."""
        return [int(c) for c in self.rows()[:, LOG_COUNTER]]


class Polled(Protocol):
    """A reader of a sensor's output: StreamReader or Rs422Port."""

    def wait_readable(self, timeout_s: float) -> bool: ...
    def poll(self, now_ns: int | None = None) -> int: ...
    def stats(self) -> dict[str, int]: ...


def poll_until(reader: Polled, done: Callable[[], bool], what: str) -> None:
    """Poll ``reader`` until ``done()``; fail, with its counters, after DEADLINE_S."""
    deadline = time.monotonic() + DEADLINE_S
    while not done():
        if time.monotonic() > deadline:
            pytest.fail(f"gave up waiting for {what}: {reader.stats()}")
        reader.wait_readable(0.05)
        reader.poll()


def compile_stream_kernels(layout: FrameLayout) -> None:
    """Compile stream_poll (and the parser it calls) for ``layout``'s arrays, on an idle
    socket pair."""
    a, b = socket.socketpair()
    with a, b:
        empty = np.zeros(0, dtype=np.int64)
        stream_poll(a.fileno(), np.zeros(64, np.uint8), parse_state(layout, 1e3, 64), 0, empty)
