"""The ILD2300 RS422 path: the value format, the compiled parser (rs422_feed), and the
tty reader (rs422_poll through Rs422Port) against the emulator on a pseudo-terminal.

The parser tests build byte streams with encode_frame and check exact counts, so a
reviewer can recompute every expected number from the test itself. The pty tests assert
no timing: the emulator paces by CLOCK_MONOTONIC and may write late and in bursts, but
every count is exact once a stall has stopped it and the port has read every byte.
"""

from __future__ import annotations

import errno
import os
import random
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from sensor_support import DEADLINE_S, poll_until

from drivers.emulators.ild_rs422 import Ild2300Rs422Emulator
from drivers.ild_rs422 import (
    CONN_ERROR,
    CONN_OK,
    DIGIT_MAX,
    EMR_DIGIT,
    ERROR_CODES,
    ERROR_MIN_RAW,
    RAW_MAX,
    RS_ADDITIONAL,
    RS_CONN,
    RS_ERRNO,
    RS_ERROR,
    RS_EXTRA_RAW,
    RS_FILL,
    RS_NEW,
    RS_RAW,
    RS_VALUE_NS,
    SMR_DIGIT,
    Rs422Port,
    decode_value,
    encode_frame,
    encode_value,
    error_name,
    min_baud,
    rs422_feed,
    rs422_poll,
    rs422_state,
    rs422_stats,
)
from rtctl.errors import ConfigError, DriverError

RATE_HZ = 20_000.0
MR_MM = 20.0
RAMP = EMR_DIGIT - SMR_DIGIT  # the ramp's period in values


class Parser:
    """A parse state and its buffer; feeds bytes as a tty read would."""

    def __init__(self, capacity: int = 4096) -> None:
        self.rs = rs422_state(RATE_HZ, capacity)
        self.buf = np.zeros(capacity, dtype=np.uint8)

    def feed(self, data: bytes, now_ns: int = 0) -> int:
        fill = int(self.rs[RS_FILL])
        self.buf[fill : fill + len(data)] = np.frombuffer(data, dtype=np.uint8)
        return int(rs422_feed(self.buf, self.rs, len(data), now_ns))

    def values_byte_by_byte(self, data: bytes) -> list[int]:
        """Every first value decoded, in order (one feed per byte)."""
        out = []
        for b in data:
            if self.feed(bytes((b,))):
                out.append(int(self.rs[RS_RAW]))
        return out

    def stats(self) -> dict[str, int]:
        return rs422_stats(self.rs)


def _stream(values: list[int]) -> bytes:
    return b"".join(encode_frame(v) for v in values)


# --- the value format -------------------------------------------------------------------
@pytest.mark.parametrize("mr_mm", [2.0, 20.0, 200.0])
def test_decode_encode_round_trip_over_the_whole_range(mr_mm: float) -> None:
    for raw in range(DIGIT_MAX + 1):
        x = decode_value(raw, mr_mm)
        assert x is not None
        assert encode_value(x, mr_mm) == raw


def test_the_formula_at_the_ends_and_the_middle_of_the_range() -> None:
    digit_mm = MR_MM * 1.02 / 65520  # one digit
    start = decode_value(SMR_DIGIT, MR_MM)
    end = decode_value(EMR_DIGIT, MR_MM)
    below = decode_value(SMR_DIGIT - 1, MR_MM)
    assert start is not None and end is not None and below is not None
    assert start == pytest.approx((643 * 1.02 / 65520 - 0.01) * MR_MM)
    assert 0.0 <= start < digit_mm  # 643 is the first digit at or past the start
    assert below < 0.0  # 0..642: the start's back-up zone
    assert end == pytest.approx((64876 * 1.02 / 65520 - 0.01) * MR_MM)
    assert MR_MM - 2 * digit_mm < end <= MR_MM
    past_end = decode_value(EMR_DIGIT + 2, MR_MM)
    assert past_end is not None and past_end > MR_MM  # 64877 still decodes inside
    assert decode_value(32760, MR_MM) == pytest.approx(MR_MM / 2)  # 32760 * 1.02 / 65520 = 0.51
    assert decode_value(DIGIT_MAX, MR_MM) == pytest.approx(1.01 * MR_MM, abs=digit_mm)


def test_error_values_decode_to_none_and_have_names() -> None:
    for code, name in ERROR_CODES.items():
        assert decode_value(code, MR_MM) is None
        assert error_name(code) == name
    assert decode_value(ERROR_MIN_RAW, MR_MM) is None
    assert error_name(ERROR_MIN_RAW) == f"unknown error value {ERROR_MIN_RAW}"
    assert error_name(DIGIT_MAX) == ""
    # mastering may use 18-bit distances: then only the codes are errors
    assert decode_value(70000, MR_MM, error_min_raw=262075) is not None


def test_encode_refuses_what_the_sensor_reports_as_an_error() -> None:
    digit_mm = MR_MM * 1.02 / 65520
    with pytest.raises(ValueError, match="outside"):
        encode_value(-0.011 * MR_MM - digit_mm, MR_MM)
    with pytest.raises(ValueError, match="outside"):
        encode_value(1.01 * MR_MM + digit_mm, MR_MM)
    with pytest.raises(ValueError, match="18 bits"):
        encode_frame(RAW_MAX + 1)
    with pytest.raises(ValueError, match="measuring range"):
        decode_value(0, 0.0)


def test_frame_layout_l_m_h_with_flag_bits() -> None:
    assert encode_frame(0) == bytes((0x00, 0x40, 0x80))
    assert encode_frame(RAW_MAX) == bytes((0x3F, 0x7F, 0xBF))
    assert encode_frame(0b000011_000010_000001) == bytes((0x01, 0x42, 0x83))
    assert encode_frame(0, additional=True)[2] == 0xC0
    assert [b >> 6 for b in encode_frame(262076)] == [0, 1, 2]


def test_min_baud_is_33_bits_per_value() -> None:
    assert min_baud(20_000.0) == 660_000.0
    assert min_baud(49_140.0, 2) == pytest.approx(3_243_240.0)


# --- the compiled parser ------------------------------------------------------------------
def test_the_kernel_decodes_every_18_bit_value() -> None:
    every = list(range(RAW_MAX + 1))
    p = Parser(capacity=3 * len(every))
    assert p.feed(_stream(every), now_ns=123) == len(every)
    s = p.stats()
    assert (s["values"], s["lost_sync"], s["skipped_bytes"], s["fill"]) == (len(every), 0, 0, 0)
    assert s["error_values"] == RAW_MAX + 1 - ERROR_MIN_RAW
    assert (p.rs[RS_RAW], p.rs[RS_ERROR], p.rs[RS_VALUE_NS]) == (RAW_MAX, 1, 123)
    # value by value: each decodes to itself (boundaries of every 6-bit field, codes, random)
    rng = random.Random(1420)
    sample = [0, 1, 63, 64, 4095, 4096, SMR_DIGIT, EMR_DIGIT, DIGIT_MAX, ERROR_MIN_RAW, RAW_MAX]
    sample += [*ERROR_CODES, *rng.sample(every, 500)]
    q = Parser()
    for v in sample:
        assert q.feed(encode_frame(v)) == 1
        assert q.rs[RS_RAW] == v
        assert q.rs[RS_ERROR] == (v >= ERROR_MIN_RAW)
    assert q.stats()["error_values"] == sum(v >= ERROR_MIN_RAW for v in sample)


def _damaged_stream() -> tuple[bytes, list[int], dict[str, int]]:
    """20 values with, in order: value 3's M byte lost, value 8's H byte corrupted to an
    L-tagged byte, an L-tagged noise byte before value 12, an M-tagged one before 15.
    Expected: values 3 and 8 lost; skipped 2 + 3 + 1 + 1 bytes in 4 losses of sync."""
    values = [1000 + 37 * i for i in range(20)]
    parts = []
    for i, v in enumerate(values):
        f = encode_frame(v)
        if i == 3:
            f = f[:1] + f[2:]
        if i == 8:
            f = f[:2] + bytes((f[2] & 0x3F,))
        if i == 12:
            f = b"\x15" + f
        if i == 15:
            f = b"\x55" + f
        parts.append(f)
    kept = [v for i, v in enumerate(values) if i not in (3, 8)]
    return b"".join(parts), kept, {"lost_sync": 4, "skipped_bytes": 7, "values": 18}


def test_every_split_of_the_stream_gives_the_same_values() -> None:
    data, kept, want = _damaged_stream()
    whole = Parser()
    assert whole.feed(data) == len(kept)
    reference = whole.stats()
    assert {k: reference[k] for k in want} == want
    assert Parser().values_byte_by_byte(data) == kept
    for cut in range(len(data) + 1):
        p = Parser()
        n = p.feed(data[:cut]) + p.feed(data[cut:])
        assert n == len(kept), cut
        assert p.stats() == reference, cut
        assert p.rs[RS_RAW] == kept[-1]
    rng = random.Random(2300)
    for _ in range(200):  # random splits into many pieces, empty ones included
        cuts = sorted(rng.randrange(len(data) + 1) for _ in range(rng.randrange(1, 12)))
        p = Parser()
        n = sum(p.feed(data[a:b]) for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True))
        assert (n, p.stats()) == (len(kept), reference)


def test_the_compiled_parser_computes_what_its_source_says() -> None:
    """The same damaged stream through rs422_feed and its plain-Python source."""
    data, kept, _ = _damaged_stream()
    compiled, python = Parser(), Parser()
    for a in range(0, len(data), 5):
        chunk = data[a : a + 5]
        assert compiled.feed(chunk) == _feed_python(python, chunk)
        assert np.array_equal(compiled.rs, python.rs)
    assert python.rs[RS_RAW] == kept[-1]


def _feed_python(p: Parser, data: bytes) -> int:
    fill = int(p.rs[RS_FILL])
    p.buf[fill : fill + len(data)] = np.frombuffer(data, dtype=np.uint8)
    return int(rs422_feed.py_func(p.buf, p.rs, len(data), 0))


@pytest.mark.parametrize("lost", [0, 1, 2])
def test_a_lost_byte_costs_exactly_its_value(lost: int) -> None:
    values = list(range(100, 110))
    frames = [encode_frame(v) for v in values]
    frames[5] = frames[5][:lost] + frames[5][lost + 1 :]
    p = Parser()
    assert p.values_byte_by_byte(b"".join(frames)) == values[:5] + values[6:]
    s = p.stats()
    assert (s["lost_sync"], s["skipped_bytes"], s["values"]) == (1, 2, 9)


# (byte index, the flags it gets): every tag that does not fit the byte's place. An H
# byte tagged 3 still fits: it reads as an additional value (undetectable by design).
_MISPLACED = [(0, 1), (0, 2), (0, 3), (1, 0), (1, 2), (1, 3), (2, 0), (2, 1)]


@pytest.mark.parametrize(("index", "tag"), _MISPLACED)
def test_a_corrupt_flag_costs_exactly_its_value(index: int, tag: int) -> None:
    """Byte ``index`` of value 5 gets the flags ``tag``."""
    values = list(range(200, 210))
    frames = [bytearray(encode_frame(v)) for v in values]
    frames[5][index] = (frames[5][index] & 0x3F) | (tag << 6)
    p = Parser()
    assert p.values_byte_by_byte(b"".join(frames)) == values[:5] + values[6:]
    s = p.stats()
    assert (s["lost_sync"], s["skipped_bytes"], s["values"]) == (1, 3, 9)


def test_noise_between_values_costs_no_value() -> None:
    values = [7, 8, 9]
    data = encode_frame(7) + b"\x01\x41" + encode_frame(8) + b"\xff" + encode_frame(9)
    p = Parser()
    assert p.values_byte_by_byte(data) == values
    s = p.stats()
    assert (s["lost_sync"], s["skipped_bytes"]) == (2, 3)


def test_a_start_in_mid_value_is_no_loss_of_sync() -> None:
    p = Parser()
    assert p.feed(encode_frame(5)[1:] + _stream([6, 7])) == 2
    s = p.stats()
    assert (s["lost_sync"], s["skipped_bytes"], p.rs[RS_RAW]) == (0, 2, 7)


def test_error_values_are_flagged_as_they_arrive() -> None:
    p = Parser()
    for v, err in [(1234, 0), (262076, 1), (262082, 1), (65520, 1), (65519, 0)]:
        p.feed(encode_frame(v))
        assert (p.rs[RS_RAW], p.rs[RS_ERROR]) == (v, err)
    assert p.stats()["error_values"] == 3
    assert p.rs[RS_NEW] == 5


def test_additional_values_are_counted_but_not_taken_for_the_distance() -> None:
    p = Parser()
    assert p.feed(encode_frame(111) + encode_frame(222, additional=True)) == 1
    assert (p.rs[RS_RAW], p.rs[RS_EXTRA_RAW], p.rs[RS_ADDITIONAL]) == (111, 222, 1)
    assert p.stats()["values"] == 2


def test_a_feed_past_the_capacity_is_cut_and_counted() -> None:
    p = Parser(capacity=9)
    assert p.feed(_stream([1, 2])) == 2
    p.rs[RS_FILL] = 0
    p.buf[:9] = np.frombuffer(_stream([3, 4, 5]), dtype=np.uint8)
    assert rs422_feed(p.buf, p.rs, 12, 0) == 3  # claims 12 bytes in a 9-byte buffer
    assert (p.stats()["overflows"], p.stats()["dropped_bytes"]) == (1, 3)


# --- the tty reader -------------------------------------------------------------------------
@pytest.fixture(scope="module", autouse=True)
def _compiled() -> None:
    """Compile the reader before an emulator runs, so no test starts with a backlog."""
    r, w = os.pipe()
    os.set_blocking(r, False)
    try:
        rs422_poll(r, np.zeros(64, np.uint8), rs422_state(RATE_HZ, 64), -1)
    finally:
        os.close(r)
        os.close(w)


def test_poll_reads_nothing_quietly_and_flags_a_read_error() -> None:
    r, w = os.pipe()
    os.set_blocking(r, False)
    rs, buf = rs422_state(RATE_HZ, 64), np.zeros(64, np.uint8)
    try:
        assert rs422_poll(r, buf, rs, -1) == 0  # EAGAIN
        os.write(w, _stream([11, 12]))
        assert rs422_poll(r, buf, rs, -1) == 2
        assert (rs[RS_RAW], rs[RS_CONN]) == (12, CONN_OK)
    finally:
        os.close(r)
        os.close(w)
    assert rs422_poll(r, buf, rs, -1) == 0  # a closed fd: EBADF
    assert (rs[RS_CONN], rs[RS_ERRNO]) == (CONN_ERROR, errno.EBADF)
    calls = rs422_stats(rs)["read_calls"]
    assert rs422_poll(r, buf, rs, -1) == 0
    assert rs422_stats(rs)["read_calls"] == calls  # stopped until reset


def _ramp(k: int) -> int:
    return SMR_DIGIT + k % RAMP


def _ramp_mm(t_s: float) -> float:
    """A distance that names its value: digit 643 + k for value k (t = k / 20 kHz)."""
    x = decode_value(_ramp(round(t_s * RATE_HZ)), MR_MM)
    assert x is not None
    return x


@pytest.fixture
def rig() -> Iterator[tuple[Ild2300Rs422Emulator, Rs422Port]]:
    """An emulator and the port open on it; the emulator starts once the port is open."""
    emu = Ild2300Rs422Emulator(measrate_hz=RATE_HZ, measuring_range_mm=MR_MM, position_mm=_ramp_mm)
    try:
        with Rs422Port(emu.device, 921600, RATE_HZ) as port:
            emu.start()
            yield emu, port
    finally:
        emu.close()


def _stop_and_drain(emu: Ild2300Rs422Emulator, port: Rs422Port) -> dict[str, int]:
    """Stall the emulator and read every byte it wrote; the port's counters then."""
    emu.stall(60.0)
    assert emu.wait_stalled(DEADLINE_S)
    poll_until(port, lambda: port.stats()["bytes"] >= emu.bytes_sent, "every byte sent")
    return port.stats()


def test_every_value_arrives_in_order_through_the_pty(
    rig: tuple[Ild2300Rs422Emulator, Rs422Port],
) -> None:
    emu, port = rig
    seen, last = 0, SMR_DIGIT - 1  # value -1: the first value read must be value 0
    deadline = time.monotonic() + DEADLINE_S
    while seen < 2000:  # 0.1 s of values
        assert time.monotonic() < deadline, port.stats()
        port.wait_readable(0.05)
        n = port.poll()
        if n:
            raw, err, age_ns = port.newest()
            assert not err and age_ns >= 0
            assert raw == _ramp(last - SMR_DIGIT + n)  # exactly n values after the last
            last, seen = raw, seen + n
    stats = _stop_and_drain(emu, port)
    assert stats["values"] == emu.values_sent
    assert stats["bytes"] == emu.bytes_sent == 3 * emu.values_sent
    assert stats["lost_sync"] == stats["skipped_bytes"] == stats["error_values"] == 0
    assert emu.bytes_dropped == 0
    assert port.newest()[0] == _ramp(emu.values_sent - 1)
    assert port.take_new() == emu.values_sent and port.take_new() == 0


def test_a_stall_brings_no_new_values(rig: tuple[Ild2300Rs422Emulator, Rs422Port]) -> None:
    emu, port = rig
    poll_until(port, lambda: port.stats()["values"] >= 100, "the stream")
    before = _stop_and_drain(emu, port)["values"]
    assert not port.wait_readable(0.05)
    assert port.poll() == 0 and port.stats()["values"] == before
    emu.stall(0.0)
    poll_until(port, lambda: port.stats()["values"] >= before + 100, "values after the stall")
    assert emu.values_skipped > 0
    assert port.stats()["lost_sync"] == 0  # a stall falls between values


def test_a_dropped_byte_costs_one_value_through_the_pty(
    rig: tuple[Ild2300Rs422Emulator, Rs422Port],
) -> None:
    emu, port = rig
    poll_until(port, lambda: port.stats()["values"] >= 100, "the stream")
    emu.drop_byte(1)
    poll_until(port, lambda: not emu.drop_pending, "the byte dropped")
    stats = _stop_and_drain(emu, port)
    assert stats["values"] == emu.values_sent - 1
    assert stats["bytes"] == 3 * emu.values_sent - 1
    assert (stats["lost_sync"], stats["skipped_bytes"]) == (1, 2)


def test_injected_error_values_arrive_flagged(
    rig: tuple[Ild2300Rs422Emulator, Rs422Port],
) -> None:
    emu, port = rig
    poll_until(port, lambda: port.stats()["values"] >= 100, "the stream")
    emu.inject_error(262076, 5)  # no peak
    poll_until(
        port,
        lambda: port.stats()["error_values"] >= 5 and not port.newest()[1],
        "the errors, then a distance",
    )
    assert _stop_and_drain(emu, port)["error_values"] == 5
    emu.inject_error(262082, 10**9)  # laser off, until further notice
    emu.stall(0.0)
    poll_until(port, lambda: port.newest()[1], "an error as the newest value")
    assert port.newest()[0] == 262082
    assert error_name(port.newest()[0]) == "laser off"


def test_a_closed_emulator_hangs_the_port_up(rig: tuple[Ild2300Rs422Emulator, Rs422Port]) -> None:
    emu, port = rig
    poll_until(port, lambda: port.stats()["values"] >= 10, "the stream")
    assert port.link_ok()
    emu.close()
    port.poll()
    assert not port.link_ok()  # reads return 0 bytes, like an idle line: link_ok tells


def test_a_non_standard_baud_rate_opens_on_a_tty() -> None:
    with Ild2300Rs422Emulator() as emu, Rs422Port(emu.device, 691200, RATE_HZ) as port:
        assert port.fileno() >= 0


def test_a_bad_device_path_is_a_driver_error_with_a_hint() -> None:
    with pytest.raises(DriverError, match="device path") as info:
        Rs422Port("/dev/rtctl-no-such-tty", 921600, RATE_HZ)
    assert info.value.backend == "optoncdt"
    assert "/dev/rtctl-no-such-tty" in str(info.value)


@pytest.mark.skipif(os.geteuid() == 0, reason="root opens any file")
def test_a_port_without_permission_points_at_the_dialout_group(tmp_path: Path) -> None:
    path = tmp_path / "ttyS9"
    path.touch(mode=0)
    with pytest.raises(DriverError, match="dialout"):
        Rs422Port(str(path), 921600, RATE_HZ)


def test_a_refused_open_maps_to_its_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    """As pyserial reports them (SerialException carrying the errno), whoever runs this."""
    serial = pytest.importorskip("serial")
    cases = [
        (errno.EACCES, "dialout"),
        (errno.ENOENT, "device path"),
        (errno.EBUSY, "another program"),
        (errno.EIO, "baud rate"),  # unknown: every hint
    ]
    for code, hint in cases:

        def refuse(*args: object, code: int = code, **kwargs: object) -> None:
            raise serial.SerialException(code, f"could not open port: {os.strerror(code)}")

        monkeypatch.setattr(serial, "Serial", refuse)
        with pytest.raises(DriverError, match=hint) as info:
            Rs422Port("/dev/ttyUSB7", 921600, RATE_HZ)
        assert os.strerror(code) in str(info.value)


def test_baud_rates_are_checked_before_opening() -> None:
    with pytest.raises(ConfigError, match="not offered"):
        Rs422Port("/dev/null", 12345, RATE_HZ)
    with pytest.raises(ConfigError, match="more than 660000 baud"):
        Rs422Port("/dev/null", 460800, RATE_HZ)


def test_without_pyserial_the_port_says_what_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "serial", None)  # import serial now raises ImportError
    with pytest.raises(DriverError, match="pyserial"):
        Rs422Port("/dev/null", 921600, RATE_HZ)
