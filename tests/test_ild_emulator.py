"""The ILD2300 emulator end to end: its real-time stream read through StreamReader.

Nothing here asserts timing: the emulator paces frames by CLOCK_MONOTONIC, and on a busy
VM it sends them late and in bursts, but it sends every one, so counts are exact. Every
wait polls the socket with a deadline.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from sensor_support import DEADLINE_S, compile_stream_kernels, poll_until

from drivers.emulators.ild2300 import Ild2300Emulator
from drivers.ild_stream import (
    CONN_EOF,
    LOG_ARRIVAL_NS,
    LOG_COUNTER,
    LOG_ERROR,
    LOG_VALUE_NM,
    FrameLayout,
    StreamReader,
)

RATE_KHZ = 20.0
LAYOUT = FrameLayout(("counter", "distance"))


def _by_frame(t_s: float) -> int:
    """A distance that names its frame: 10 * k + 7 for frame k (t = k / 20 kHz)."""
    return 10 * round(t_s * RATE_KHZ * 1e3) + 7


def _open(emu: Ild2300Emulator, log_rows: int = 16384) -> StreamReader:
    return StreamReader("127.0.0.1", emu.data_port, emu.layout, RATE_KHZ * 1e3, log_rows=log_rows)


def _frames_at_least(reader: StreamReader, n: int) -> Callable[[], bool]:
    return lambda: reader.stats()["frames"] >= n


@pytest.fixture(scope="module", autouse=True)
def _compiled() -> None:
    compile_stream_kernels(LAYOUT)


@pytest.fixture
def emulator() -> Iterator[Ild2300Emulator]:
    with Ild2300Emulator(layout=LAYOUT, position_nm=_by_frame) as emu:
        yield emu


def test_every_frame_arrives_in_order(emulator: Ild2300Emulator) -> None:
    with _open(emulator) as reader:
        poll_until(reader, _frames_at_least(reader, 4000), "0.2 s of frames")
        sent = emulator.frames_sent  # counted once its send returned: may lag the reader
        poll_until(reader, _frames_at_least(reader, sent), "every frame sent")
        rows = reader.log_rows()
        stats = reader.stats()
    assert stats["lost"] == stats["resyncs"] == stats["error_frames"] == 0
    assert np.all(np.diff(rows[:, LOG_COUNTER]) == 1)
    assert np.array_equal(rows[:, LOG_VALUE_NM], 10 * rows[:, LOG_COUNTER] + 7)
    assert (stats["serial"], stats["order"]) == (10110002, 4120178)


def _sends_per_packet(emu: Ild2300Emulator, reader: StreamReader, packets: int) -> float:
    """Sends per packet while the emulator sends ``packets`` more (the reader drains)."""
    sends0, packets0 = emu.sends, emu.packets_sent
    poll_until(reader, lambda: emu.packets_sent >= packets0 + packets, f"{packets} packets")
    return (emu.sends - sends0) / (emu.packets_sent - packets0)


def test_split_and_joined_packets_carry_the_same_values(emulator: Ild2300Emulator) -> None:
    """Whole, split (36-byte packets in 8 sends), joined (7 per send), joined and split
    across packet boundaries (252-byte groups in 6 sends): the same frames, the same
    values. A phase's first send may still be of the previous mode: ratios are loose."""
    with _open(emulator) as reader:
        assert _sends_per_packet(emulator, reader, 100) == 1.0
        emulator.split_packets(5)
        assert _sends_per_packet(emulator, reader, 200) > 7.0
        emulator.split_packets(None)
        emulator.join_packets(7)
        assert _sends_per_packet(emulator, reader, 350) < 0.2
        emulator.split_packets(50)
        assert 0.7 < _sends_per_packet(emulator, reader, 350) < 1.0
        sent = emulator.frames_sent
        poll_until(reader, _frames_at_least(reader, sent), "every frame sent")
        rows = reader.log_rows()
        stats = reader.stats()
    assert stats["lost"] == stats["resyncs"] == 0
    assert np.all(np.diff(rows[:, LOG_COUNTER]) == 1)
    assert np.array_equal(rows[:, LOG_VALUE_NM], 10 * rows[:, LOG_COUNTER] + 7)


def test_injected_error_values_arrive_flagged(emulator: Ild2300Emulator) -> None:
    with _open(emulator) as reader:
        poll_until(reader, _frames_at_least(reader, 100), "the stream")
        emulator.inject_error(0x7FFFFFF5, 5)  # laser off
        poll_until(reader, lambda: reader.stats()["error_frames"] >= 5, "the errors")
        poll_until(reader, lambda: not reader.newest()[1], "a good value after them")
        rows = reader.log_rows()
    flagged = rows[rows[:, LOG_ERROR] == 1]
    assert len(flagged) == 5
    assert np.all(flagged[:, LOG_VALUE_NM] == 0x7FFFFFF5)
    assert np.all(np.diff(flagged[:, LOG_COUNTER]) == 1)
    good = rows[rows[:, LOG_ERROR] == 0]
    assert np.array_equal(good[:, LOG_VALUE_NM], 10 * good[:, LOG_COUNTER] + 7)


def test_a_stall_loses_exactly_the_frames_it_skipped(emulator: Ild2300Emulator) -> None:
    with _open(emulator) as reader:
        poll_until(reader, _frames_at_least(reader, 100), "the stream")
        emulator.stall(0.05)
        poll_until(reader, lambda: reader.stats()["lost"] > 0, "the gap")
        n = reader.stats()["frames"]
        poll_until(reader, _frames_at_least(reader, n + 20), "frames after the gap")
        stats = reader.stats()
    assert emulator.frames_skipped > 0
    assert stats["lost"] == emulator.frames_skipped
    assert stats["resyncs"] == 0


def test_a_backlog_shows_as_late_values(emulator: Ild2300Emulator) -> None:
    """The reader stops reading while 2000 frames (0.1 s) are sent; its next poll takes
    at most 4 buffer-fulls (about 900 frames), so its newest value is >= 1100 frames
    (55 ms) old, although it has just arrived."""
    with _open(emulator) as reader:
        poll_until(reader, _frames_at_least(reader, 200), "the stream")
        sent = emulator.frames_sent
        idle = threading.Event()  # never set: a timed wait between looks at the count
        deadline = time.monotonic() + DEADLINE_S
        while emulator.frames_sent < sent + 2000 and time.monotonic() < deadline:
            idle.wait(0.002)
        reader.poll()
        stats = reader.stats()
        assert stats["poll_limited"] == 1
        assert stats["value_late_ns"] > 20_000_000
        assert reader.newest()[3] > 20_000_000
        assert stats["lost"] == 0


def test_disconnect_is_seen_as_end_of_stream(emulator: Ild2300Emulator) -> None:
    with _open(emulator) as reader:
        poll_until(reader, _frames_at_least(reader, 10), "the stream")
        assert emulator.disconnect()
        poll_until(reader, lambda: reader.stats()["conn"] == CONN_EOF, "end of stream")
    with _open(emulator) as again:  # the emulator takes the next client
        poll_until(again, _frames_at_least(again, 10), "the stream after reconnecting")


def test_garbage_is_skipped_exactly(emulator: Ild2300Emulator) -> None:
    with _open(emulator) as reader:
        poll_until(reader, _frames_at_least(reader, 50), "the stream")
        emulator.send_garbage(123)
        poll_until(reader, lambda: reader.stats()["resyncs"] == 1, "the resync")
        n = reader.stats()["frames"]
        poll_until(reader, _frames_at_least(reader, n + 10), "frames after the garbage")
        stats = reader.stats()
    assert (stats["skipped_bytes"], stats["lost"]) == (123, 0)


def test_multi_frame_packets_give_older_frames_older_times() -> None:
    with (
        Ild2300Emulator(layout=LAYOUT, frames_per_packet=4, position_nm=_by_frame) as emu,
        _open(emu) as reader,
    ):
        poll_until(reader, _frames_at_least(reader, 400), "the stream")
        rows = reader.log_rows()
        stats = reader.stats()
    assert (stats["packet_frames"], stats["lost"]) == (4, 0)
    assert stats["packets"] * 4 == stats["frames"]
    arrival = rows[:, LOG_ARRIVAL_NS].reshape(-1, 4)  # the log starts at a packet boundary
    assert np.all(np.diff(arrival, axis=1) == 50_000)
    assert np.array_equal(rows[:, LOG_VALUE_NM], 10 * rows[:, LOG_COUNTER] + 7)


def test_stop_is_idempotent_and_closes_the_stream() -> None:
    emu = Ild2300Emulator(layout=LAYOUT).start()
    with _open(emu) as reader:
        poll_until(reader, _frames_at_least(reader, 10), "the stream")
        emu.stop()
        emu.stop()
        poll_until(reader, lambda: reader.stats()["conn"] == CONN_EOF, "end of stream")
