"""The ILD2300 stream parser (stream_feed) and socket reader (stream_poll).

The parser tests build byte streams with encode_packet and check exact counts, so a
reviewer can recompute every expected number from the test itself.
"""

from __future__ import annotations

import errno
import os
import select
import socket
import time
from collections.abc import Iterator, Sequence

import numpy as np
import pytest
from sensor_support import CNT, DIST, PERIOD_NS, RATE_HZ, Parser

from drivers.ild_stream import (
    CONN_EOF,
    CONN_ERROR,
    CONN_OK,
    ERROR_VALUES,
    FIELD_ORDER,
    HEADER_BYTES,
    LOG_ARRIVAL_NS,
    LOG_COLS,
    LOG_COUNTER,
    LOG_ERROR,
    LOG_VALUE_NM,
    PS_CONN,
    PS_ERRNO,
    PS_FILL,
    PS_LAST_COUNTER,
    PS_NEW,
    PS_RX_STAMPS,
    PS_VALUE_ERROR,
    PS_VALUE_LATE_NS,
    PS_VALUE_NM,
    PS_VALUE_NS,
    FrameLayout,
    StreamReader,
    enable_receive_stamps,
    encode_packet,
    error_name,
    parse_state,
    reset_connection,
    stream_feed,
    stream_poll,
    stream_stats,
)
from rtctl.errors import ConfigError, DriverError

RISE_NS = PERIOD_NS * 200 // 1_000_000  # the default drift allowance, per frame
ALL = FrameLayout(tuple(f for f in FIELD_ORDER if f != "video"))  # all a 2300 sends


def packets(
    layout: FrameLayout, first: int, n_packets: int, fpp: int = 1, skip: Sequence[int] = ()
) -> bytes:
    """Packets of fpp frames, counters from ``first``; frame k's distance is 1000 + k;
    packets whose index is in ``skip`` are left out."""
    out = []
    for p in range(n_packets):
        k = first + p * fpp
        if p not in skip:
            out.append(encode_packet(layout, k, [1000 + k + i for i in range(fpp)]))
    return b"".join(out)


# --- layouts ---------------------------------------------------------------------------


def test_layout_normalises_order_and_knows_offsets() -> None:
    layout = FrameLayout(("status", "distance", "counter"))
    assert layout.fields == ("counter", "distance", "status")
    assert layout.bytes_per_frame == 12
    assert (layout.offset("counter"), layout.offset("distance"), layout.offset("status")) == (
        0,
        4,
        8,
    )
    assert layout.offset("timestamp") == -1
    assert FrameLayout.parse(" Distance , counter,") == CNT


@pytest.mark.parametrize(
    "fields",
    [("counter",), ("distance", "distance"), ("distance", "video"), ("distance", "speed")],
)
def test_layout_refuses_bad_fields(fields: tuple[str, ...]) -> None:
    with pytest.raises(ConfigError) as info:
        FrameLayout(fields)
    assert info.value.field == "driver.rig.laser.stream_fields"
    assert "trigger_count" in info.value.reason  # the allowed names are listed


def test_parse_state_refuses_impossible_settings() -> None:
    with pytest.raises(ConfigError, match="measrate"):
        parse_state(DIST, 0.0)
    with pytest.raises(ConfigError, match="stream_buffer_bytes"):
        parse_state(DIST, RATE_HZ, HEADER_BYTES + 3)


# --- decoding --------------------------------------------------------------------------


@pytest.mark.parametrize("layout", [DIST, CNT, ALL, FrameLayout(("distance", "status"))])
@pytest.mark.parametrize("fpp", [1, 3])
def test_round_trip(layout: FrameLayout, fpp: int) -> None:
    p = Parser(layout)
    data = b"".join(
        encode_packet(
            layout,
            10 + 3 * j,
            [-5_000 * j - i for i in range(fpp)],
            serial=10110002,
            order=4120178,
            extra={f: [0xABC0 + i for i in range(fpp)] for f in ("status", "timestamp")}
            if "status" in layout.fields and "timestamp" in layout.fields
            else None,
        )
        for j in range(4)
    )
    assert p.feed(data) == 4 * fpp
    s = p.stats
    assert (s["packets"], s["frames"], s["bytes"], s["fill"]) == (4, 4 * fpp, len(data), 0)
    assert (s["serial"], s["order"], s["packet_frames"]) == (10110002, 4120178, fpp)
    assert s["resyncs"] == s["skipped_bytes"] == s["error_frames"] == 0
    rows = p.rows()
    assert rows[:, LOG_VALUE_NM].tolist() == [-5_000 * j - i for j in range(4) for i in range(fpp)]
    # counters: 10 + 3j + i; with fpp = 3 they are contiguous, with fpp = 1 two go missing
    assert rows[:, LOG_COUNTER].tolist() == [10 + 3 * j + i for j in range(4) for i in range(fpp)]
    assert s["lost"] == (0 if fpp == 3 else 3 * 2)
    assert p.ps[PS_VALUE_NM] == -15_000 - (fpp - 1)
    assert p.ps[PS_NEW] == 4 * fpp


def test_every_split_point_gives_the_same_result() -> None:
    data = packets(CNT, 0, 3, fpp=2)
    whole = Parser(CNT)
    whole.feed(data)
    for cut in range(1, len(data)):
        p = Parser(CNT)
        first = p.feed(data[:cut])
        assert first == 2 * (cut // (len(data) // 3))  # only the packets completed so far
        p.feed(data[cut:])
        assert p.stats == whole.stats, f"cut at {cut}"
        np.testing.assert_array_equal(p.rows(), whole.rows())


def test_byte_by_byte() -> None:
    data = packets(ALL, 5, 4, fpp=2)
    p = Parser(ALL)
    assert p.feed(data, chunk=1) == 8
    s = p.stats
    assert (s["packets"], s["lost"], s["resyncs"], s["fill"]) == (4, 0, 0, 0)
    assert p.rows()[:, LOG_VALUE_NM].tolist() == [1000 + k for k in range(5, 13)]


def test_many_packets_joined_in_one_chunk() -> None:
    data = packets(CNT, 0, 300)  # 300 x 36 bytes: several buffer-fulls
    p = Parser(CNT, capacity=4096)
    assert p.feed(data) == 300  # Parser.feed fills the whole free tail each time
    assert p.stats["lost"] == 0
    assert p.rows()[:, LOG_COUNTER].tolist() == list(range(300))


# --- resynchronisation -----------------------------------------------------------------


def test_garbage_between_packets_is_skipped_and_counted() -> None:
    # the last one looks like the start of a preamble until the byte after it
    garbage = [b"\x00" * 7, bytes(range(0x60, 0x60 + 40)), b"\xff", b"SAE"]
    data = b""
    for j, g in enumerate(garbage):
        data += packets(CNT, 10 * j, 10) + g
    data += packets(CNT, 40, 10)
    p = Parser(CNT)
    assert p.feed(data, chunk=13) == 50
    s = p.stats
    assert s["resyncs"] == len(garbage)
    assert s["skipped_bytes"] == sum(len(g) for g in garbage)
    assert s["lost"] == 0


def test_garbage_before_the_first_packet() -> None:
    p = Parser(DIST)
    assert p.feed(b"\x01\x02S" + packets(DIST, 0, 2)) == 2
    assert (p.stats["resyncs"], p.stats["skipped_bytes"]) == (1, 3)


@pytest.mark.parametrize(
    ("offset", "value"),
    [(0, b"X"), (3, b"N"), (20, b"\x00\x00"), (20, b"\xff\xff"), (22, b"\x0c\x00")],
    ids=["preamble0", "preamble3", "zero-frames", "absurd-frames", "wrong-bpf"],
)
def test_corrupt_header_resyncs_on_the_next_preamble(offset: int, value: bytes) -> None:
    """Packet 3 of 6 (one frame, 36 bytes) is corrupt: it is skipped whole, once."""
    good = [encode_packet(CNT, k, [1000 + k]) for k in range(6)]
    bad = bytearray(good[3])
    bad[offset : offset + len(value)] = value
    data = b"".join(good[:3]) + bytes(bad) + b"".join(good[4:])
    p = Parser(CNT)
    assert p.feed(data) == 5
    s = p.stats
    assert (s["resyncs"], s["skipped_bytes"], s["lost"]) == (1, len(bad), 1)
    assert s["bpf_mismatches"] == (1 if offset == 22 else 0)
    assert s["seen_bpf"] == (12 if offset == 22 else 0)
    assert p.rows()[:, LOG_COUNTER].tolist() == [0, 1, 2, 4, 5]


def test_a_stream_of_the_wrong_layout_is_refused_and_counted() -> None:
    p = Parser(CNT)
    assert p.feed(packets(ALL, 0, 5)) == 0  # 32 bytes per frame where 8 are expected
    s = p.stats
    assert (s["bpf_mismatches"], s["seen_bpf"], s["resyncs"], s["frames"]) == (5, 32, 1, 0)


# --- counters --------------------------------------------------------------------------


@pytest.mark.parametrize("layout", [DIST, CNT], ids=["header-counter", "counter-field"])
def test_counter_gaps_count_lost_frames_exactly(layout: FrameLayout) -> None:
    data = packets(layout, 100, 20, fpp=2, skip=(3, 4, 11))  # 3 packets of 2 frames
    p = Parser(layout)
    assert p.feed(data) == 34
    assert p.stats["lost"] == 6
    assert p.stats["counter_resets"] == 0


def test_header_counter_wraps_at_32_bits() -> None:
    first = 2**32 - 3
    data = b"".join(encode_packet(DIST, first + 2 * j, [j, j]) for j in range(4) if j != 2)
    p = Parser(DIST)
    assert p.feed(data) == 6
    assert p.rows()[:, LOG_COUNTER].tolist() == [2**32 - 3, 2**32 - 2, 2**32 - 1, 0, 3, 4]
    assert p.stats["lost"] == 2  # counters 1 and 2, across the wrap
    assert p.stats["counter_resets"] == 0


def test_counter_field_wraps_at_its_bits() -> None:
    p = Parser(CNT)
    data = packets(CNT, 2**24 - 2, 4)  # the field holds 24 bits: ..., 0xfffffe, 0xffffff, 0, 1
    assert p.feed(data) == 4
    assert p.rows()[:, LOG_COUNTER].tolist() == [2**24 - 2, 2**24 - 1, 0, 1]
    assert p.stats["lost"] == 0
    wide = FrameLayout(("counter", "distance"), counter_bits=32)
    q = Parser(wide)
    assert q.feed(packets(wide, 2**24 - 1, 2)) == 2
    assert q.rows()[:, LOG_COUNTER].tolist() == [2**24 - 1, 2**24]


def test_a_counter_that_jumps_back_is_a_reset_not_a_loss() -> None:
    p = Parser(CNT)
    p.feed(packets(CNT, 5000, 3) + packets(CNT, 0, 3))
    assert (p.stats["lost"], p.stats["counter_resets"], p.stats["frames"]) == (0, 1, 6)


# --- values ----------------------------------------------------------------------------


def test_every_error_value_is_flagged() -> None:
    raws = [*ERROR_VALUES, 0x7FFFFFF0, 0x7FFFFFFF]
    values = [12_345, -2_000_000, 200_000_000, *raws]
    p = Parser(CNT)
    assert p.feed(encode_packet(CNT, 0, values)) == len(values)
    rows = p.rows()
    assert rows[:, LOG_VALUE_NM].tolist() == values
    assert rows[:, LOG_ERROR].tolist() == [0, 0, 0] + [1] * len(raws)
    assert p.stats["error_frames"] == len(raws)
    assert (p.ps[PS_VALUE_NM], p.ps[PS_VALUE_ERROR]) == (0x7FFFFFFF, 1)
    for raw, name in ERROR_VALUES.items():
        assert error_name(raw) == name
    assert error_name(0x7FFFFFF0).startswith("unknown error value")
    assert error_name(12_345) == ""


def test_multi_frame_packets_date_older_frames_earlier() -> None:
    p = Parser(CNT)
    now = 10_000_000
    p.feed(encode_packet(CNT, 7, [1, 2, 3, 4]), now_ns=now)
    ages = now - p.rows()[:, LOG_ARRIVAL_NS]
    assert ages.tolist() == [3 * PERIOD_NS, 2 * PERIOD_NS, PERIOD_NS, 0]
    assert (p.ps[PS_VALUE_NS], p.ps[PS_LAST_COUNTER], p.ps[PS_VALUE_NM]) == (now, 10, 4)
    assert p.stats["packet_frames"] == 4


def _feed_at(p: Parser, layout: FrameLayout, first: int, arrivals_ns: Sequence[int]) -> list[int]:
    """One single-frame packet per arrival time (counters from ``first``); the newest
    frame's lateness after each."""
    late = []
    for j, t in enumerate(arrivals_ns):
        p.feed(encode_packet(layout, first + j, [j]), now_ns=t)
        late.append(int(p.ps[PS_VALUE_LATE_NS]))
    return late


def test_frames_on_time_are_not_late_and_a_backlog_is() -> None:
    p = Parser(CNT)
    t0 = 1_000_000_000
    on_time = [t0 + 3_000 + k * PERIOD_NS for k in range(100)]  # 3 us of transport
    assert _feed_at(p, CNT, 0, on_time) == [0] * 100
    # frames 100..139 wait 4 ms in a backlog, then arrive in one burst
    burst = t0 + 3_000 + 139 * PERIOD_NS + 4_000_000
    late = _feed_at(p, CNT, 100, [burst] * 40)
    # the newest of the burst is 4 ms late, the oldest 4 ms + 39 periods (less the rise
    # the drift allowance grants per frame since the last on-time one)
    assert late[-1] == 4_000_000 - 40 * RISE_NS
    assert late[0] == 4_000_000 + 39 * PERIOD_NS - RISE_NS
    assert _feed_at(p, CNT, 140, [t0 + 3_000 + k * PERIOD_NS for k in range(140, 150)]) == [0] * 10
    assert p.stats["value_late_ns"] == 0


def test_lateness_follows_lost_frames_and_multi_frame_packets() -> None:
    p = Parser(CNT)
    t0 = 5_000_000
    p.feed(encode_packet(CNT, 0, [0, 0, 0, 0]), now_ns=t0 + 3 * PERIOD_NS)
    assert p.ps[PS_VALUE_LATE_NS] == 0
    # frames 4..9 lost; frames 10..13 arrive on time
    p.feed(encode_packet(CNT, 10, [0, 0, 0, 0]), now_ns=t0 + 13 * PERIOD_NS)
    assert (p.ps[PS_VALUE_LATE_NS], p.stats["lost"]) == (0, 6)
    p.feed(encode_packet(CNT, 14, [0, 0, 0, 0]), now_ns=t0 + 17 * PERIOD_NS + 250_000)
    assert p.ps[PS_VALUE_LATE_NS] == 250_000 - 4 * RISE_NS


@pytest.mark.parametrize("ppm", [-150, 150])
def test_a_drifting_sensor_clock_is_not_late(ppm: int) -> None:
    """A sensor 150 ppm fast or slow against the host, over 20 000 frames: the estimate
    follows it (200 ppm allowed), so no frame looks late by more than a rounding."""
    p = Parser(CNT, log_rows=0)
    arrivals = [10**9 + round(k * PERIOD_NS * (1 + ppm * 1e-6)) for k in range(20_000)]
    assert max(_feed_at(p, CNT, 0, arrivals)) <= 1


def test_log_ring_keeps_the_newest_rows() -> None:
    p = Parser(CNT, log_rows=4)
    p.feed(packets(CNT, 0, 10), now_ns=5)
    assert p.stats["log_count"] == 10
    table = p.log.reshape(4, LOG_COLS)
    # frame k sits in row k % 4: rows 0, 1 hold frames 8, 9; rows 2, 3 hold 6, 7
    assert table[:, LOG_COUNTER].tolist() == [8, 9, 6, 7]
    assert table[:, LOG_VALUE_NM].tolist() == [1008, 1009, 1006, 1007]
    assert table[:, LOG_ARRIVAL_NS].tolist() == [5, 5, 5, 5]


def test_an_empty_log_disables_logging() -> None:
    p = Parser(CNT, log_rows=0)
    assert p.feed(packets(CNT, 0, 3)) == 3
    assert p.stats["log_count"] == 0


# --- overflow --------------------------------------------------------------------------


def test_a_packet_larger_than_the_buffer_is_dropped_and_counted() -> None:
    p = Parser(CNT, capacity=128)
    big = encode_packet(CNT, 1, list(range(20)))  # 28 + 160 bytes > 128
    data = packets(CNT, 0, 1) + big + packets(CNT, 21, 2)
    assert p.feed(data, chunk=50) == 3
    s = p.stats
    assert (s["overflows"], s["dropped_bytes"]) == (1, len(big))
    assert (s["resyncs"], s["lost"]) == (0, 20)
    assert p.rows()[:, LOG_COUNTER].tolist() == [0, 21, 22]


def test_bytes_written_past_the_capacity_are_dropped() -> None:
    p = Parser(DIST, capacity=64)
    data = packets(DIST, 0, 2)  # 2 x 32 bytes
    p.buf[:64] = np.frombuffer(data, dtype=np.uint8)
    assert stream_feed(p.buf, p.ps, 100, 0, p.log) == 2  # the caller claims 100 bytes
    assert (p.stats["overflows"], p.stats["dropped_bytes"]) == (1, 36)


# --- stream_poll -----------------------------------------------------------------------


@pytest.fixture
def pair() -> Iterator[tuple[socket.socket, socket.socket]]:
    a, b = socket.socketpair()
    a.setblocking(False)
    yield a, b
    a.close()
    b.close()


def test_poll_receives_what_arrived(pair: tuple[socket.socket, socket.socket]) -> None:
    a, b = pair
    p = Parser(CNT)
    assert stream_poll(a.fileno(), p.buf, p.ps, 1, p.log) == 0  # EAGAIN: nothing yet
    assert (p.stats["recv_calls"], p.ps[PS_CONN]) == (1, CONN_OK)
    data = packets(CNT, 0, 3)
    b.sendall(data[:50])
    assert stream_poll(a.fileno(), p.buf, p.ps, 2, p.log) == 1
    b.sendall(data[50:])
    assert stream_poll(a.fileno(), p.buf, p.ps, 3, p.log) == 2
    assert p.stats["bytes"] == len(data)
    assert p.ps[PS_VALUE_NS] == 3


def test_poll_stamps_arrival_itself_when_asked(pair: tuple[socket.socket, socket.socket]) -> None:
    a, b = pair
    p = Parser(CNT)
    b.sendall(packets(CNT, 0, 1))
    before = time.monotonic_ns()
    assert stream_poll(a.fileno(), p.buf, p.ps, -1, p.log) == 1
    assert before <= p.ps[PS_VALUE_NS] <= time.monotonic_ns()


@pytest.fixture
def tcp_pair() -> Iterator[tuple[socket.socket, socket.socket]]:
    """(the reader's end, the sender's end) of a loopback TCP connection, the reader's
    asking for the kernel's receive timestamps."""
    with socket.create_server(("127.0.0.1", 0)) as server:
        b = socket.create_connection(server.getsockname())
        a, _ = server.accept()
    with a, b:
        b.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        assert enable_receive_stamps(a)
        a.setblocking(False)
        yield a, b


def test_poll_dates_bytes_when_the_kernel_received_them(
    tcp_pair: tuple[socket.socket, socket.socket],
) -> None:
    """A frame read 5 ms after it came is dated when it came (the kernel's receive
    timestamp), not when the reader got to it: a loop reading once a tick dated frames
    up to a period late. Failed before (dated at the read: >= 5 ms after sending)."""
    a, b = tcp_pair
    p = Parser(CNT)
    sent = time.monotonic_ns()
    b.sendall(packets(CNT, 0, 1))
    select.select([a], [], [], 2.0)  # arrived
    read_at = sent + 5_000_000
    while time.monotonic_ns() < read_at:  # the reader is busy elsewhere for 5 ms
        pass
    assert stream_poll(a.fileno(), p.buf, p.ps, -1, p.log) == 1
    arrival = int(p.ps[PS_VALUE_NS])
    assert sent <= arrival + 50_000 and arrival - sent < 1_000_000, (arrival - sent) / 1e3
    assert p.ps[PS_RX_STAMPS] == 1


def test_reset_connection_keeps_counts_and_reanchors_timing() -> None:
    p = Parser(CNT)
    p.feed(packets(CNT, 0, 3) + packets(CNT, 10, 1)[:20], now_ns=10**9)
    reset_connection(p.ps)
    assert (p.ps[PS_FILL], p.ps[PS_CONN]) == (0, CONN_OK)
    p.feed(packets(CNT, 20, 2), now_ns=2 * 10**9)  # a new connection, a second later
    s = p.stats
    assert (s["frames"], s["lost"], s["value_late_ns"]) == (5, 17, 0)


def test_poll_detects_the_peer_closing(pair: tuple[socket.socket, socket.socket]) -> None:
    a, b = pair
    p = Parser(CNT)
    b.sendall(packets(CNT, 0, 2))
    b.close()
    assert stream_poll(a.fileno(), p.buf, p.ps, 0, p.log) == 2
    # a read shorter than the free space ends the poll: the close shows on the next one
    assert stream_poll(a.fileno(), p.buf, p.ps, 0, p.log) == 0
    assert p.ps[PS_CONN] == CONN_EOF
    calls = p.stats["recv_calls"]
    assert stream_poll(a.fileno(), p.buf, p.ps, 0, p.log) == 0
    assert p.stats["recv_calls"] == calls  # a closed stream costs no system call


def test_poll_reports_a_socket_error() -> None:
    r, w = os.pipe()  # recv on a pipe fails with ENOTSOCK
    try:
        p = Parser(CNT)
        assert stream_poll(r, p.buf, p.ps, 0, p.log) == 0
        assert p.ps[PS_CONN] == CONN_ERROR
        assert p.ps[PS_ERRNO] == errno.ENOTSOCK
    finally:
        os.close(r)
        os.close(w)


def test_poll_work_is_bounded(pair: tuple[socket.socket, socket.socket]) -> None:
    a, b = pair
    layout = CNT
    ps = parse_state(layout, RATE_HZ, 128, poll_max_calls=2)
    buf = np.zeros(128, dtype=np.uint8)
    log = np.zeros(0, dtype=np.int64)
    b.sendall(packets(layout, 0, 40))  # 1440 bytes: more than 2 reads of <= 128
    first = stream_poll(a.fileno(), buf, ps, 0, log)
    assert 0 < first < 40
    assert stream_stats(ps)["poll_limited"] == 1
    total = first
    for _ in range(40):
        total += stream_poll(a.fileno(), buf, ps, 0, log)
    assert total == 40
    assert stream_stats(ps)["lost"] == 0


def test_stream_reader_over_loopback_tcp() -> None:
    with socket.create_server(("127.0.0.1", 0)) as server:
        port = server.getsockname()[1]
        with StreamReader("127.0.0.1", port, CNT, RATE_HZ, log_rows=64) as reader:
            conn, _ = server.accept()
            with conn:
                conn.sendall(packets(CNT, 0, 5, fpp=2))
                deadline = time.monotonic() + 10.0
                while reader.stats()["frames"] < 10 and time.monotonic() < deadline:
                    reader.wait_readable(0.1)
                    reader.poll()
                value, error, counter, age_ns = reader.newest()
                assert (value, error, counter) == (1009, False, 9)
                assert age_ns >= 0
                assert reader.take_new() == 10
                assert reader.take_new() == 0
                assert reader.log_rows()[:, LOG_COUNTER].tolist() == list(range(10))
            deadline = time.monotonic() + 10.0
            while reader.stats()["conn"] == CONN_OK and time.monotonic() < deadline:
                reader.wait_readable(0.1)
                reader.poll()
            assert reader.stats()["conn"] == CONN_EOF


def test_stream_reader_says_what_to_check_when_it_cannot_connect() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens here once closed
    with pytest.raises(DriverError) as info:
        StreamReader("127.0.0.1", port, CNT, RATE_HZ, timeout_s=1.0)
    assert info.value.backend == "optoncdt"
    assert "Ethernet" in info.value.hint and "IP address" in info.value.hint
