"""The C sender of the ILD2300 stream (drivers/emulators/ild_sender.c): its bytes, its
timing, its values, its end.

Timing figures are measured by a receiving socket in this process: a select-bounded
recv loop stamps each chunk with CLOCK_MONOTONIC, with the garbage collector off (a
full collection held this loop for ~20 ms on the test VM, longer than any sender
delay). A window is 0.2 s at 20 kHz (4000 values); on a loaded 2-core VM one window may
be disturbed, so the timing test passes when one of up to 10 windows meets every bound,
and fails with the figures of all of them (or skips, see that test, when the CPU was
saturated). Every wait is a select or a join with a
deadline, never a sleep.
"""

from __future__ import annotations

import ctypes
import errno
import gc
import math
import os
import select
import socket
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from sensor_support import DEADLINE_S, compile_stream_kernels, poll_until

from drivers.emulators.comedi_build import EmulatedDevice, write_device_file
from drivers.emulators.ild2300 import Ild2300Emulator
from drivers.emulators.ild_sender import (
    Constant,
    IldSender,
    Sine,
    Snapshot,
    Source,
    encode_frame,
    load_sender,
)
from drivers.ild_commands import IldCommandClient
from drivers.ild_stream import (
    CONN_EOF,
    ERROR_VALUES,
    FIELD_ORDER,
    HEADER_BYTES,
    LOG_ARRIVAL_NS,
    LOG_COUNTER,
    LOG_ERROR,
    LOG_VALUE_NM,
    FrameLayout,
    StreamReader,
    encode_packet,
)
from rtctl.errors import ConfigError

RATE_HZ = 20_000.0
PERIOD_NS = 50_000
LAYOUT = FrameLayout(("counter", "distance"))
FRAME = HEADER_BYTES + LAYOUT.bytes_per_frame  # 36 bytes: one value per packet
WINDOW = 4000  # values per timing window: 0.2 s
WINDOWS = 10  # timing windows tried before the timing test fails (2 s)
BURSTY_PCT = 2.0  # at most this share of recv calls may return more than 2 frames
LATENCY = 2  # cycles: 100 us at 20 kHz
ORDER, SERIAL = 4120178, 10110002


@pytest.fixture(scope="module", autouse=True)
def _compiled() -> None:
    load_sender()
    compile_stream_kernels(LAYOUT)


@pytest.fixture
def link() -> Iterator[tuple[socket.socket, socket.socket]]:
    """(the sender's end, the receiver's end) of a loopback TCP connection."""
    with socket.create_server(("127.0.0.1", 0)) as server:
        client = socket.create_connection(server.getsockname())
        conn, _ = server.accept()
    with conn, client:
        yield conn, client


def _due_ns(t0_ns: int, k: int) -> int:
    """Value k's measuring instant, as sensor_clock.py and ild_sender.c compute it."""
    return t0_ns + math.ceil(k * 1e9 / RATE_HZ)


def _start(
    conn: socket.socket,
    source: Source,
    *,
    counter_start: int = 0,
    latency_cycles: int = LATENCY,
    spin_us: float = 0.0,
) -> IldSender:
    """A sender whose value 0 is measured 1 ms from now (after its thread starts)."""
    return IldSender(
        conn.fileno(),
        LAYOUT,
        (time.monotonic_ns() + 1_000_000, 0, RATE_HZ),
        first_k=0,
        latency_cycles=latency_cycles,
        spin_us=spin_us,
        source=source,
        counter_start=counter_start,
        order=ORDER,
        serial=SERIAL,
    )


@dataclass
class Received:
    """Frames received: their counters, distance words, arrival stamps; frames per recv."""

    data: bytes
    counters: np.ndarray
    raw: np.ndarray
    arrival_ns: np.ndarray
    per_recv: np.ndarray


def _receive(sock: socket.socket, n_frames: int) -> Received:
    """Receive ``n_frames`` 36-byte frames (or fail after DEADLINE_S), each stamped when
    the recv that completed it returned."""
    buf = bytearray(1 << 16)
    view = memoryview(buf)
    data = bytearray()
    stamps: list[int] = []
    per_recv: list[int] = []
    deadline = time.monotonic() + DEADLINE_S
    gc.disable()
    try:
        while len(data) < n_frames * FRAME:
            if not _readable(sock, deadline - time.monotonic()):
                pytest.fail(f"{len(data) // FRAME} of {n_frames} frames within {DEADLINE_S} s")
            n = sock.recv_into(view)
            now = time.monotonic_ns()
            if n == 0:
                pytest.fail(f"end of stream after {len(data) // FRAME} frames")
            before = len(data) // FRAME
            data += view[:n]
            done = len(data) // FRAME - before
            stamps += [now] * done
            per_recv.append(done)
    finally:
        gc.enable()
    data = data[: n_frames * FRAME]
    words = np.frombuffer(bytes(data), dtype="<u4").reshape(-1, FRAME // 4)
    return Received(
        bytes(data),
        words[:, 6].astype(np.int64),  # the header's counter
        words[:, 8].astype(np.int64),  # counter word 7, distance word 8
        np.array(stamps[:n_frames], dtype=np.int64),
        np.array(per_recv, dtype=np.int64),
    )


def _readable(sock: socket.socket, timeout_s: float) -> bool:
    readable, _, _ = select.select([sock], [], [], max(0.0, timeout_s))
    return bool(readable)


# -- bytes -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "fields",
    [
        ("distance",),
        ("counter", "distance"),
        ("exposure", "counter", "timestamp", "intensity", "distance", "status"),
        tuple(f for f in FIELD_ORDER if f != "video"),
    ],
)
def test_frames_are_the_python_encoders_bytes(fields: tuple[str, ...]) -> None:
    layout = FrameLayout(fields, counter_bits=24)
    cases = [  # (k, counter_start, raw distance word)
        (0, 0, 1_000_000),
        (7, 3, 0),
        (12345, 0xFFFFF0, 1_234_567),  # the 24-bit frame counter wraps, the header's not
        (2**33 + 5, 0xFFFFFFFF, 999),  # the u32 header counter wraps
        (1, 0, -5),  # a negative distance: two's complement
        *((k, 0, raw) for k, raw in enumerate(ERROR_VALUES)),
    ]
    for k, start, raw in cases:
        c = encode_frame(layout, k, raw, counter_start=start, order=ORDER, serial=SERIAL)
        py = encode_packet(layout, start + k, [raw], order=ORDER, serial=SERIAL)
        assert c == py, (fields, k, start, raw, c.hex(), py.hex())


def test_frames_are_the_python_emulators_packets() -> None:
    """The Python emulator's _packet for value k (a constant position) equals the C
    encoder's bytes for the same counter and value."""
    emu = Ild2300Emulator(layout=LAYOUT, counter_start=11, position_nm=lambda _t: 1_002_500)
    with emu, emu._lock:
        python = [emu._packet(k) for k in range(5)]
    c = [
        encode_frame(LAYOUT, k, 1_002_500, counter_start=11, order=ORDER, serial=SERIAL)
        for k in range(5)
    ]
    assert c == python


def test_the_stream_on_the_wire_is_the_encoders(
    link: tuple[socket.socket, socket.socket],
) -> None:
    """2000 values of a constant 2.5 um (1 mm + 2.5 um = 1002500 nm), counters from 40:
    the received bytes are encode_packet's, packet by packet, with nothing between."""
    conn, client = link
    with _start(conn, Constant(2.5e-6), counter_start=40) as sender:
        got = _receive(client, 2000)
    expected = b"".join(
        encode_packet(LAYOUT, 40 + k, [1_002_500], order=ORDER, serial=SERIAL) for k in range(2000)
    )
    assert got.data == expected
    assert sender.stats().send_failures == 0


# -- timing ----------------------------------------------------------------------------
def _window_figures(got: Received, t0_ns: int, first_k: int) -> dict[str, float]:
    due_ns = t0_ns + np.ceil((got.counters - first_k) * 1e9 / RATE_HZ)  # counter_start 0
    age_us = (got.arrival_ns - due_ns) / 1e3
    gaps_us = np.diff(got.arrival_ns) / 1e3
    return {
        "age_min_us": float(np.min(age_us)),
        "age_p50_us": float(np.median(age_us)),
        "age_p99_us": float(np.percentile(age_us, 99)),
        "gap_p50_us": float(np.median(gaps_us)),
        "gap_p99_us": float(np.percentile(gaps_us, 99)),
        "bursty_recv_pct": 100.0 * float(np.mean(got.per_recv > 2)),
        "recv_calls": float(got.per_recv.size),
    }


def _window_ok(f: dict[str, float]) -> bool:
    latency_us = LATENCY * PERIOD_NS / 1e3
    return (
        abs(f["age_p50_us"] - latency_us) <= 100.0
        and abs(f["gap_p50_us"] - PERIOD_NS / 1e3) <= 5.0
        and f["bursty_recv_pct"] < BURSTY_PCT
    )


def test_each_value_arrives_alone_latency_after_its_instant(
    link: tuple[socket.socket, socket.socket],
) -> None:
    """Value k is measured at t0 + k / 20 kHz and arrives 2 periods (100 us) later, plus
    the loopback's delivery: median (arrival - t_k) within 100 +- 100 us, median gap
    between arrivals 50 +- 5 us, fewer than 2 % of recv calls carrying more than 2 frames
    (the Python sender, measured the same way on this VM: median age 0.37-16 ms, median
    gap 16-39 us, 5-16 % such recv calls). The windows start after 200 values (the
    sender's start-up). In every window, no value arrives before its send time
    (t_k + 100 us): that holds whatever the load.

    Skipped, with the figures, when every window fails while the sender's own wake-ups
    were more than a period late for over 10 % of its sends: the CPU was saturated
    (an unprivileged thread waits for other tasks' slices), which no sender can beat."""
    conn, client = link
    windows: list[dict[str, float]] = []
    with _start(conn, Constant(0.0)) as sender:
        t0_ns = sender.anchor[0]
        _receive(client, 200)
        before = sender.stats()
        for _ in range(WINDOWS):
            windows.append(_window_figures(_receive(client, WINDOW), t0_ns, 0))
            if _window_ok(windows[-1]):
                break
        stats = sender.stats()
    late_pct = (
        100.0 * (stats.late_frames - before.late_frames) / (stats.frames_sent - before.frames_sent)
    )
    report = f"windows: {windows}; sends > 1 period late: {late_pct:.1f} %; sender: {stats}"
    assert all(w["age_min_us"] >= LATENCY * PERIOD_NS / 1e3 for w in windows), report
    assert stats.send_failures == 0, report
    assert stats.first_k == 0 and stats.first_due_ns == t0_ns, report
    assert stats.first_sent_ns >= t0_ns + LATENCY * PERIOD_NS, report
    if not _window_ok(windows[-1]) and late_pct > 10.0:
        pytest.skip(f"the CPU was saturated: {report}")
    assert _window_ok(windows[-1]), report


# -- values ----------------------------------------------------------------------------
def test_values_are_the_sine_at_their_instants(link: tuple[socket.socket, socket.socket]) -> None:
    """x = 1 um + 5 um sin(2 pi 50 Hz (t - t0)) at t_k, as round((1 mm + x) 1e9) nm: equal
    to within 1 nm (C's sin against Python's), the counter advancing by 1."""
    conn, client = link
    t0 = time.monotonic_ns() + 1_000_000
    sine = Sine(amplitude_m=5e-6, freq_rad_s=2 * math.pi * 50, offset_m=1e-6, t_ref_ns=t0)
    conn_fd = conn.fileno()
    with IldSender(conn_fd, LAYOUT, (t0, 0, RATE_HZ), first_k=0, source=sine):
        got = _receive(client, 2000)  # 0.1 s: five periods
    expected = np.array(
        [round((sine.zero_m + sine.x_at(_due_ns(t0, int(k)))) * 1e9) for k in got.counters]
    )
    assert np.array_equal(got.counters, np.arange(2000))
    assert np.max(np.abs(got.raw.astype(np.int32) - expected)) <= 1
    assert np.ptp(expected) > 9_900  # it did swing: 10 um peak to peak


def test_a_snapshot_is_extrapolated_to_each_instant(
    link: tuple[socket.socket, socket.socket],
) -> None:
    """A fixed snapshot (t_s = t0 - 1 ms, x = 2 um, v = 1 mm/s): value k reports
    x + v (t_k - t_s), 3 um at k = 0 rising 50 nm per value, to within 1 nm."""
    conn, client = link
    t0 = time.monotonic_ns() + 1_000_000
    snap = (ctypes.c_double * 3)((t0 - 1_000_000) / 1e9, 2e-6, 1e-3)
    lib = load_sender()
    source = Snapshot(
        function=int(ctypes.cast(lib.ild_sender_test_snapshot, ctypes.c_void_p).value or 0),
        ctx=ctypes.addressof(snap),
    )
    with IldSender(conn.fileno(), LAYOUT, (t0, 0, RATE_HZ), first_k=0, source=source) as sender:
        got = _receive(client, 400)
        stats = sender.stats()
    t_s = snap[0]
    expected = np.array(
        [
            round((1e-3 + 2e-6 + 1e-3 * (_due_ns(t0, int(k)) / 1e9 - t_s)) * 1e9)
            for k in got.counters
        ]
    )
    assert abs(int(got.raw[0]) - 1_003_000) <= 1
    assert np.max(np.abs(got.raw.astype(np.int64) - expected)) <= 1
    assert stats.snapshot_failures == 0


def test_a_failing_snapshot_sends_not_calculable(
    link: tuple[socket.socket, socket.socket],
) -> None:
    conn, client = link
    snap = (ctypes.c_double * 3)(math.nan, 0.0, 0.0)  # the test snapshot fails on NaN
    lib = load_sender()
    fn = int(ctypes.cast(lib.ild_sender_test_snapshot, ctypes.c_void_p).value or 0)
    with _start(conn, Snapshot(fn, ctypes.addressof(snap))) as sender:
        got = _receive(client, 50)
        stats = sender.stats()
    assert np.all(got.raw == 0x7FFFFFF8)
    assert stats.snapshot_failures >= 50


def test_the_comedi_emulators_beam_through_its_snapshot(
    tmp_path: Path, link: tuple[socket.socket, socket.socket]
) -> None:
    """With rtctl_emu_snapshot (comedi_emu.c) as the source, a beam at rest reads
    1 mm + x_m (x_m as rtctl_emu_get reports it), to within 10 nm."""
    dev = EmulatedDevice(write_device_file(tmp_path / "dev", "pci1716"))
    with dev:
        if not hasattr(dev.lib, "rtctl_emu_snapshot"):
            pytest.skip("comedi_emu.c has no rtctl_emu_snapshot yet")
        fn = int(ctypes.cast(dev.lib.rtctl_emu_snapshot, ctypes.c_void_p).value or 0)
        conn, client = link
        with _start(conn, Snapshot(fn, dev.handle)) as sender:
            got = _receive(client, 100)
            stats = sender.stats()
        x_nm = round((1e-3 + dev.get("x_m")) * 1e9)
    assert stats.snapshot_failures == 0
    assert np.max(np.abs(got.raw.astype(np.int64) - x_nm)) <= 10


def test_a_new_source_applies_and_the_old_snapshot_is_never_called_again(
    link: tuple[socket.socket, socket.socket],
) -> None:
    """A snapshot source (x = 4 um at rest) swapped for a constant 0: once set_source
    returned, the snapshot is poisoned (NaN: the test snapshot then fails, and a failure
    is counted); the frames after the swap read 1 mm, and no failure is counted."""
    conn, client = link
    snap = (ctypes.c_double * 3)(time.monotonic_ns() / 1e9, 4e-6, 0.0)
    fn = int(ctypes.cast(load_sender().ild_sender_test_snapshot, ctypes.c_void_p).value or 0)
    with _start(conn, Snapshot(fn, ctypes.addressof(snap))) as sender:
        before = _receive(client, 50)
        sender.set_source(Constant(0.0))
        snap[0] = math.nan
        after = _receive(client, 400)
        with pytest.raises(ConfigError, match="source"):
            sender.set_source(Snapshot(0, 0))  # no function: refused, the old one stays
        stats = sender.stats()
    assert np.all(before.raw == 1_004_000)
    assert np.all(after.raw[-200:] == 1_000_000)  # the first may be measured before the swap
    assert set(after.raw.tolist()) <= {1_004_000, 1_000_000}
    assert stats.snapshot_failures == 0


def test_injected_errors_replace_exactly_n_values(
    link: tuple[socket.socket, socket.socket],
) -> None:
    conn, client = link
    with _start(conn, Constant(0.0)) as sender:
        _receive(client, 20)
        sender.inject_error(0x7FFFFFF5, 5)  # laser off
        got = _receive(client, 400)
    flagged = got.raw == 0x7FFFFFF5
    assert np.count_nonzero(flagged) == 5
    assert np.all(np.diff(got.counters[flagged]) == 1)
    assert np.all(got.raw[~flagged] == 1_000_000)


# -- the end ---------------------------------------------------------------------------
def test_the_peer_closing_stops_the_thread(link: tuple[socket.socket, socket.socket]) -> None:
    conn, client = link
    with _start(conn, Constant(0.0)) as sender:
        _receive(client, 20)
        client.close()
        assert sender.wait(DEADLINE_S), sender.stats()
        stats = sender.stats()
    assert not stats.running
    assert stats.send_failures == 1
    assert stats.last_errno in (errno.EPIPE, errno.ECONNRESET), stats


def test_a_peer_that_stops_reading_is_dropped(link: tuple[socket.socket, socket.socket]) -> None:
    """Small socket buffers fill in well under a second at 720 kB/s: the non-blocking
    send fails with EAGAIN and the thread ends (no back-pressure, no burst later)."""
    conn, client = link
    conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    client.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    with _start(conn, Constant(0.0)) as sender:
        assert sender.wait(DEADLINE_S), sender.stats()
        stats = sender.stats()
    assert (stats.send_failures, stats.last_errno) == (1, errno.EAGAIN), stats
    assert stats.frames_sent > 0


def test_close_joins_a_running_thread(link: tuple[socket.socket, socket.socket]) -> None:
    conn, client = link
    sender = _start(conn, Constant(0.0))
    _receive(client, 20)
    sender.close()
    sender.close()
    stats = sender.stats()
    assert not stats.running and stats.send_failures == 0
    n = stats.frames_sent
    # nothing more comes: the socket holds at most what was sent before the join
    got = bytearray()
    while _readable(client, 0.05):
        chunk = client.recv(65536)
        if not chunk:
            break
        got += chunk
    assert len(got) <= n * FRAME


def test_a_bad_configuration_is_refused(link: tuple[socket.socket, socket.socket]) -> None:
    conn, _ = link
    with pytest.raises(ConfigError, match="latency_cycles"):
        _start(conn, Constant(0.0), latency_cycles=-1)
    with pytest.raises(ConfigError, match="frames_per_packet"):
        Ild2300Emulator(sender="c", frames_per_packet=4)
    with pytest.raises(ConfigError, match="position_nm"):
        Ild2300Emulator(sender="c", position_nm=lambda _t: 0)


# -- in the emulator -------------------------------------------------------------------
def test_the_emulator_hands_its_stream_to_the_c_sender() -> None:
    """sender="c": the rig's parser reads 4000 values without a loss, resync or error,
    the counter advancing by 1, each value the sine at its instant (the clock's
    due_ns(k)); the statistics say when the first value was measured and sent."""
    sine = Sine(amplitude_m=5e-6, freq_rad_s=2 * math.pi * 50)
    with (
        Ild2300Emulator(layout=LAYOUT, sender="c", source=sine, latency_cycles=LATENCY) as emu,
        StreamReader("127.0.0.1", emu.data_port, LAYOUT, RATE_HZ, log_rows=8192) as reader,
    ):
        poll_until(reader, lambda: reader.stats()["frames"] >= 4000, "4000 frames")
        rows = reader.log_rows()
        stats = reader.stats()
        sent = emu.sender_stats()
        # the sender counts a frame once its send returned: one may be on its way
        assert emu.frames_sent >= stats["frames"] - 1
        due = np.array([emu.due_ns(int(k)) for k in rows[:, LOG_COUNTER]])
        assert emu.latency_ns == LATENCY * PERIOD_NS
    assert sent is not None and sent.first_k == rows[0, LOG_COUNTER], sent
    assert sent.first_due_ns == emu.due_ns(sent.first_k)
    for key in ("lost", "resyncs", "error_frames", "bpf_mismatches", "overflows"):
        assert stats[key] == 0, stats
    assert np.all(np.diff(rows[:, LOG_COUNTER]) == 1)
    expected = np.round([(1e-3 + sine.x_at(int(t))) * 1e9 for t in due])
    assert np.max(np.abs(rows[:, LOG_VALUE_NM] - expected)) <= 1
    assert np.all(rows[:, LOG_ARRIVAL_NS] >= due + LATENCY * PERIOD_NS)  # none before its time


def test_the_emulators_errors_disconnect_and_stop_reach_the_c_sender() -> None:
    with Ild2300Emulator(layout=LAYOUT, sender="c", source=Constant(0.0)) as emu:
        emu.inject_error(0x7FFFFFFB, 3)  # before a client: handed to its sender
        with StreamReader("127.0.0.1", emu.data_port, LAYOUT, RATE_HZ, log_rows=4096) as r:
            poll_until(r, lambda: r.stats()["frames"] >= 100, "the stream")
            emu.inject_error(0x7FFFFFF5, 4)
            poll_until(r, lambda: r.stats()["error_frames"] >= 7, "the errors")
            n = r.stats()["frames"]
            poll_until(r, lambda: r.stats()["frames"] >= n + 10, "good values after them")
            rows = r.log_rows()
            assert emu.disconnect()
            poll_until(r, lambda: r.stats()["conn"] == CONN_EOF, "end of stream")
        flagged = rows[rows[:, LOG_ERROR] == 1, LOG_VALUE_NM]
        assert list(flagged) == [0x7FFFFFFB] * 3 + [0x7FFFFFF5] * 4
        assert np.all(rows[rows[:, LOG_ERROR] == 0, LOG_VALUE_NM] == 1_000_000)
        last = emu.sender_stats()
        assert last is not None and not last.running
        with pytest.raises(ConfigError, match="Python sender"):
            emu.stall(0.01)
        with StreamReader("127.0.0.1", emu.data_port, LAYOUT, RATE_HZ, log_rows=64) as again:
            poll_until(again, lambda: again.stats()["frames"] >= 10, "the next client")
            first = int(again.log_rows()[0, LOG_COUNTER])
            assert first > int(rows[-1, LOG_COUNTER])  # the sensor's counter ran on
            emu.stop()
            poll_until(again, lambda: again.stats()["conn"] == CONN_EOF, "end at stop")
        assert emu.sender_stats() is not None


def test_measrate_re_anchors_the_c_sender() -> None:
    """MEASRATE 10 while streaming: the clock's new anchor is the sender's (value k0 is
    measured at t0, then one every 100 us), no value arrives before its new send time
    (t_k + 2 periods = 200 us), the counter still advances by 1, and the arrivals keep
    up with 10 kHz: the last of 1000 more values arrives within 20 ms of its time."""
    with (
        Ild2300Emulator(layout=LAYOUT, sender="c", source=Constant(0.0)) as emu,
        StreamReader("127.0.0.1", emu.data_port, LAYOUT, RATE_HZ, log_rows=8192) as reader,
        IldCommandClient("127.0.0.1", emu.command_port, timeout_s=DEADLINE_S) as cmd,
    ):
        poll_until(reader, lambda: reader.stats()["frames"] >= 200, "the stream")
        cmd.set_measrate(10)
        t0, k0, rate = emu.anchor()
        n = reader.stats()["frames"]
        poll_until(reader, lambda: reader.stats()["frames"] >= n + 1000, "1000 more")
        rows = reader.log_rows()
        due = np.array([emu.due_ns(int(k)) for k in rows[:, LOG_COUNTER]])
        latency_ns = emu.latency_ns
    assert (rate, latency_ns) == (10_000.0, 200_000)
    assert np.all(np.diff(rows[:, LOG_COUNTER]) == 1)
    after = rows[:, LOG_COUNTER] >= k0
    assert np.count_nonzero(after) >= 900
    assert due[after][0] == t0 + (int(rows[after][0, LOG_COUNTER]) - k0) * 100_000
    age_ns = rows[after, LOG_ARRIVAL_NS] - due[after]
    assert np.all(age_ns >= latency_ns), np.min(age_ns)
    assert age_ns[-1] < 20_000_000, age_ns[-1]


def test_sched_fifo_is_asked_for_and_reported(link: tuple[socket.socket, socket.socket]) -> None:
    """rt_priority: SCHED_FIFO where the process may (1), else its refusal (-EPERM), and
    the values flow either way."""
    conn, client = link
    t0 = time.monotonic_ns() + 1_000_000
    with IldSender(conn.fileno(), LAYOUT, (t0, 0, RATE_HZ), first_k=0, rt_priority=10) as s:
        _receive(client, 20)
        stats = s.stats()
    assert stats.sched_fifo in (1, -errno.EPERM), stats


def _threads_on(cpus: str) -> int:
    """How many of this process's threads may run on exactly ``cpus`` (a list like "1")."""
    n = 0
    for status in Path("/proc/self/task").glob("*/status"):
        fields = dict(line.split(":\t", 1) for line in status.read_text().splitlines())
        n += fields.get("Cpus_allowed_list", "").strip() == cpus
    return n


def test_the_sender_runs_on_the_cpu_asked_for(link: tuple[socket.socket, socket.socket]) -> None:
    """cpu: the sender's thread, and only it, is pinned to that CPU (pinned 1); unasked,
    it is left alone (pinned 0); a CPU the machine lacks is refused, naming the field."""
    conn, client = link
    cpu = (os.cpu_count() or 1) - 1
    before = _threads_on(str(cpu))
    t0 = time.monotonic_ns() + 1_000_000
    with IldSender(conn.fileno(), LAYOUT, (t0, 0, RATE_HZ), first_k=0, cpu=cpu) as s:
        _receive(client, 20)
        assert s.stats().pinned == 1
        assert _threads_on(str(cpu)) == before + 1
    with IldSender(conn.fileno(), LAYOUT, (t0, 0, RATE_HZ), first_k=40) as s:
        _receive(client, 20)
        assert s.stats().pinned == 0
    with pytest.raises(ConfigError, match=r"emulator\.cpu"):
        IldSender(conn.fileno(), LAYOUT, (t0, 0, RATE_HZ), first_k=0, cpu=4096)


def test_the_emulators_source_can_change_while_streaming() -> None:
    """set_source on the emulator reaches the running sender: 1 mm, then 1 mm + 1 um."""
    with (
        Ild2300Emulator(layout=LAYOUT, sender="c", source=Constant(0.0)) as emu,
        StreamReader("127.0.0.1", emu.data_port, LAYOUT, RATE_HZ, log_rows=4096) as reader,
    ):
        poll_until(reader, lambda: reader.newest()[0] == 1_000_000, "the first source")
        emu.set_source(Constant(1e-6))
        poll_until(reader, lambda: reader.newest()[0] == 1_001_000, "the new source")
        values = set(reader.log_rows()[:, LOG_VALUE_NM].tolist())
    assert values == {1_000_000, 1_001_000}
