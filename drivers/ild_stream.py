"""The optoNCDT 2300 (ILD2300) Ethernet measurement stream, parsed in compiled code.

The sensor sends measurement value blocks over TCP: a 28-byte little-endian header
(preamble ``SAEM``, order number, serial number, flags 1 and 2, frames in the block,
bytes per frame, counter), then the frames. A frame holds only the values selected with
``OUTADD_ETH``, in a fixed order (:data:`FIELD_ORDER`); the distance is an int32 in nm,
or one of the error codes of :data:`ERROR_VALUES`.

Sources (optoNCDT 2300 operating instructions, as published on easymanua.ls): the header
fields and preamble (section 8.2.3), the frame order and "intensity before displacement"
(8.2.2), 32-bit words with reserved high bits for exposure and counter, a 24-bit counter
(8.2.2), int32 nm distances and the error codes (9.2). Not verified on a device, and so
configuration rather than constants: that the header counter is the first frame's
(a sister product, capaNCDT 6200, documents it so); the flag bit map (ignored here);
that the counter field has 24 valid bits (``FrameLayout.counter_bits``); which raw values
above the documented codes also mean an error (``parse_state(error_min_raw=...)``).

A frame whose counter does not advance is a repeat, not a measurement: its counter equals
the last one, or (a re-sent packet of n frames) lies less than n behind it. It is counted
(PS_REPEATED, ``frames_repeated``), logged, and otherwise ignored: the newest value, its
arrival time and the timing estimate stay those of the last advancing frame, and
PS_REPEAT_RUN counts the repeats since then (0 once the counter advances again), which
the rig's tick reports as no new data (DS_NO_DATA), so the loop's sensor-fault trip fires
on a sensor that keeps sending its last frame. A jump further back is a counter reset.

TCP is a byte stream, so a block may arrive split across reads or joined with others;
:func:`stream_feed` keeps the unparsed tail at the front of its buffer and resynchronises
on the preamble after garbage or a corrupt header. :func:`stream_poll` drains a
non-blocking socket with libc ``recv`` inside the 20 kHz tick: no Python, no allocation,
bounded work. Everything the tick needs lives in one int64 array (``PS_*`` indices).
"""

from __future__ import annotations

import ctypes
import errno
import select
import socket
import struct
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from rtctl.closing import Closeable
from rtctl.errors import ConfigError, DriverError
from rtctl.kernels.clock import now_ns as _clock_ns
from rtctl.kernels.jit import inline_kernel, io_kernel, kernel
from rtctl.kernels.libc import errno_location, function
from rtctl.kernels.rawmem import peek_i32

__all__ = [
    "CONN_EOF",
    "CONN_ERROR",
    "CONN_OK",
    "ERROR_MIN_RAW",
    "ERROR_VALUES",
    "FIELD_ORDER",
    "HEADER_BYTES",
    "LOG_ARRIVAL_NS",
    "LOG_COLS",
    "LOG_COUNTER",
    "LOG_ERROR",
    "LOG_VALUE_NM",
    "PREAMBLE",
    "PS_BPF",
    "PS_BPF_MISMATCHES",
    "PS_BYTES",
    "PS_CAPACITY",
    "PS_CLOCK_NS",
    "PS_CONN",
    "PS_COUNTER_MASK",
    "PS_COUNTER_OFF",
    "PS_COUNTER_RESETS",
    "PS_DISCARD",
    "PS_DIST_OFF",
    "PS_DRIFT_PPM",
    "PS_DROPPED_BYTES",
    "PS_ERRNO",
    "PS_ERROR_FRAMES",
    "PS_ERROR_MIN",
    "PS_FILL",
    "PS_FRAMES",
    "PS_FRAME_NS",
    "PS_LAST_COUNTER",
    "PS_LOG_COUNT",
    "PS_LOST",
    "PS_MAX_FRAMES",
    "PS_NEW",
    "PS_ORDER",
    "PS_OVERFLOWS",
    "PS_PACKETS",
    "PS_PACKET_FRAMES",
    "PS_POLL_LIMITED",
    "PS_POLL_MAX_BYTES",
    "PS_POLL_MAX_CALLS",
    "PS_RECV_CALLS",
    "PS_REPEATED",
    "PS_REPEAT_RUN",
    "PS_RESYNCS",
    "PS_RX_STAMPS",
    "PS_SEARCHING",
    "PS_SEEN_BPF",
    "PS_SEQ",
    "PS_SERIAL",
    "PS_SIZE",
    "PS_SKIPPED_BYTES",
    "PS_VALUE_ERROR",
    "PS_VALUE_LATE_NS",
    "PS_VALUE_NM",
    "PS_VALUE_NS",
    "STAT_INDICES",
    "FrameLayout",
    "SensorReader",
    "StreamReader",
    "enable_receive_stamps",
    "encode_packet",
    "error_name",
    "parse_state",
    "read_failed",
    "reset_connection",
    "stream_feed",
    "stream_poll",
    "stream_stats",
]

PREAMBLE = 0x4D454153  # b"SAEM" on the wire (little endian)
HEADER_BYTES = 28
WORD_BYTES = 4  # every selected value is one 32-bit word (manual 8.2.2, displacement mode)
FIELD_ORDER = (
    "video",
    "exposure",
    "counter",
    "timestamp",
    "temperature",
    "intensity",
    "distance",
    "status",
    "trigger_count",
)
ERROR_VALUES: dict[int, str] = {
    0x7FFFFFFB: "no peak",
    0x7FFFFFFA: "peak before the measuring range",
    0x7FFFFFF9: "peak after the measuring range",
    0x7FFFFFF8: "measurement not calculable",
    0x7FFFFFF7: "global error (peak not fully evaluated)",
    0x7FFFFFF6: "peak too wide",
    0x7FFFFFF5: "laser off",
}
# Raw distances from here up are errors: the manual lists 0x7ffffff5..0x7ffffffb; the
# values around them (2.147 m) are beyond every ILD2300 range (unverified for the gaps).
ERROR_MIN_RAW = 0x7FFFFFF0
_FIELD = "driver.rig.laser.stream_fields"
_MAX_FRAMES = 1024  # a header claiming more frames is corrupt (unverified sensor limit)

# --- parse state indices (int64 array built by parse_state) ----------------------------
# configuration, written once by parse_state
PS_CAPACITY = 0  # bytes of buf the parser may use
PS_BPF = 1  # expected bytes per frame (the layout's)
PS_DIST_OFF = 2  # byte offset of the distance word in a frame
PS_COUNTER_OFF = 3  # byte offset of the counter word, -1 if not selected
PS_COUNTER_MASK = 4  # valid bits of the counter in use (field: counter_bits; header: 32)
PS_FRAME_NS = 5  # sensor period, ns (from the measuring rate)
PS_MAX_FRAMES = 6  # more frames in a header than this: corrupt, resynchronise
PS_ERROR_MIN = 7  # raw distances >= this are error values
PS_POLL_MAX_BYTES = 8  # stream_poll stops after this many bytes in one call
PS_POLL_MAX_CALLS = 9  # ... or after this many recv calls
# parser state
PS_FILL = 10  # bytes carried over at the front of buf
PS_SEARCHING = 11  # 1 while the parser looks for a preamble (sync lost)
PS_DISCARD = 12  # bytes of an oversized packet still to drop
# counters (totals since parse_state)
PS_BYTES = 13  # bytes fed
PS_PACKETS = 14  # packets decoded
PS_FRAMES = 15  # frames decoded (repeats included: PS_REPEATED)
PS_LOST = 16  # frames missing by counter gaps (u32/24-bit wrap handled)
PS_RESYNCS = 17  # times sync was lost (bad preamble, absurd frames/bpf)
PS_SKIPPED_BYTES = 18  # bytes skipped while looking for sync
PS_ERROR_FRAMES = 19  # frames whose distance is an error value
PS_BPF_MISMATCHES = 20  # headers whose bytes per frame differ from the layout's
PS_SEEN_BPF = 21  # the bytes per frame of the last mismatching header
PS_OVERFLOWS = 22  # packets (or chunks) too large for the buffer, dropped
PS_DROPPED_BYTES = 23  # bytes dropped by overflows
PS_COUNTER_RESETS = 24  # counter jumped backwards (sensor reset), not counted as lost
# the last header
PS_ORDER = 25  # order (article) number of the sensor, as GETINFO's "Article"
PS_SERIAL = 26  # serial number of the sensor
PS_PACKET_FRAMES = 27  # frames in the last packet (more than 1 adds latency)
# the newest frame
PS_LAST_COUNTER = 28  # its counter (masked), -1 before the first frame
PS_VALUE_NM = 29  # its distance in nm, or the raw error value
PS_VALUE_ERROR = 30  # 1 if PS_VALUE_NM is an error value
PS_VALUE_NS = 31  # host time it arrived minus (frames after it in its packet) x period
PS_NEW = 32  # new (advancing) frames decoded since the consumer last set it to 0
# connection (stream_poll)
PS_CONN = 33  # CONN_OK, CONN_EOF (peer closed) or CONN_ERROR
PS_ERRNO = 34  # errno of the failed recv (CONN_ERROR)
PS_RECV_CALLS = 35  # recv system calls made
PS_POLL_LIMITED = 36  # polls that stopped at their work bound with data maybe left
# log ring
PS_LOG_COUNT = 37  # rows ever written to the log ring
# lateness: a frame that waited in a backlog (a reader that paused, a stalled link)
# arrives "now" like a fresh one; its counter says it is old. The parser keeps the
# earliest arrival seen per frame period (a minimum filter, which may rise by
# PS_DRIFT_PPM to follow a sensor clock slower than the host's) and measures each frame
# against it.
PS_SEQ = 38  # unwrapped sequence number of the newest frame (counter gaps included)
PS_CLOCK_NS = 39  # estimated host time at which frame seq 0 would have arrived on time
PS_VALUE_LATE_NS = 40  # how much later than on time the newest frame arrived (>= 0)
PS_DRIFT_PPM = 41  # how fast the on-time estimate may rise (config; clock tolerance)
# frames whose counter did not advance (the sensor repeating itself)
PS_REPEATED = 42  # total: counter equal to the last, or a re-sent packet's (see above)
PS_REPEAT_RUN = 43  # repeats since the last advancing frame (0: the newest frame is new)
# arrival times: the kernel's receive timestamp of the bytes (SO_TIMESTAMPNS, set by
# enable_receive_stamps), not when the reader got round to them: a loop that reads once a
# tick would date a frame up to a period late, a different amount each run by the phase
# of its slots against the frames (measured 18-33 us late on the emulated rig)
PS_RX_STAMPS = 44  # receives dated by the kernel's timestamp (the rest: the clock after)
PS_MSG = 45  # scratch for recvmsg: struct msghdr (7 words)
PS_IOV = 52  # struct iovec (2 words)
PS_CMSG = 54  # the control buffer (8 words)
PS_TS = 62  # a struct timespec (2 words), CLOCK_REALTIME
PS_SIZE = 64

CONN_OK, CONN_EOF, CONN_ERROR = 0, 1, 2
LOG_COUNTER, LOG_VALUE_NM, LOG_ERROR, LOG_ARRIVAL_NS = 0, 1, 2, 3
LOG_COLS = 4

STAT_INDICES: dict[str, int] = {
    "bytes": PS_BYTES,
    "packets": PS_PACKETS,
    "frames": PS_FRAMES,
    "lost": PS_LOST,
    "resyncs": PS_RESYNCS,
    "skipped_bytes": PS_SKIPPED_BYTES,
    "error_frames": PS_ERROR_FRAMES,
    "bpf_mismatches": PS_BPF_MISMATCHES,
    "seen_bpf": PS_SEEN_BPF,
    "overflows": PS_OVERFLOWS,
    "dropped_bytes": PS_DROPPED_BYTES,
    "counter_resets": PS_COUNTER_RESETS,
    "frames_repeated": PS_REPEATED,
    "repeat_run": PS_REPEAT_RUN,
    "order": PS_ORDER,
    "serial": PS_SERIAL,
    "packet_frames": PS_PACKET_FRAMES,
    "last_counter": PS_LAST_COUNTER,
    "value_late_ns": PS_VALUE_LATE_NS,
    "conn": PS_CONN,
    "errno": PS_ERRNO,
    "recv_calls": PS_RECV_CALLS,
    "poll_limited": PS_POLL_LIMITED,
    "fill": PS_FILL,
    "log_count": PS_LOG_COUNT,
}


def error_name(raw: int) -> str:
    """What a raw distance word means if it is an error value; "" for a distance."""
    if raw in ERROR_VALUES:
        return ERROR_VALUES[raw]
    if raw >= ERROR_MIN_RAW:
        return f"unknown error value 0x{raw:08x}"
    return ""


@dataclass(frozen=True)
class FrameLayout:
    """Which values a frame carries (normalised to :data:`FIELD_ORDER`).

    ``counter_bits``: valid low bits of the counter word (24 per the manual; the upper
    8 are reserved). Video is not supported: its 512-pixel images do not belong in a
    control stream.
    """

    fields: tuple[str, ...] = ("distance",)
    counter_bits: int = 24

    def __post_init__(self) -> None:
        allowed = ", ".join(f for f in FIELD_ORDER if f != "video")
        names = tuple(self.fields)
        for name in names:
            if name == "video":
                raise ConfigError(_FIELD, f"video frames are not supported; allowed: {allowed}")
            if name not in FIELD_ORDER:
                raise ConfigError(_FIELD, f"unknown field {name!r}; allowed: {allowed}")
        if len(set(names)) != len(names):
            raise ConfigError(_FIELD, f"duplicate field in {names}; allowed: {allowed}")
        if "distance" not in names:
            raise ConfigError(_FIELD, f"must contain 'distance'; allowed: {allowed}")
        bits = self.counter_bits
        if isinstance(bits, bool) or not isinstance(bits, int) or not 1 <= bits <= 32:
            raise ConfigError("driver.rig.laser.counter_bits", f"expected 1..32, got {bits!r}")
        object.__setattr__(self, "fields", tuple(sorted(names, key=FIELD_ORDER.index)))

    @classmethod
    def parse(cls, text: str, counter_bits: int = 24) -> FrameLayout:
        """A layout from a comma-separated list (``"counter, distance"``)."""
        names = tuple(p.strip().lower() for p in text.split(",") if p.strip())
        return cls(names, counter_bits)

    @property
    def bytes_per_frame(self) -> int:
        return WORD_BYTES * len(self.fields)

    @property
    def counter_mask(self) -> int:
        return (1 << self.counter_bits) - 1

    def offset(self, name: str) -> int:
        """Byte offset of ``name`` in a frame; -1 if the layout does not carry it."""
        return WORD_BYTES * self.fields.index(name) if name in self.fields else -1


def encode_packet(
    layout: FrameLayout,
    first_counter: int,
    distances_nm: Sequence[int],
    *,
    order: int = 0,
    serial: int = 0,
    extra: Mapping[str, Sequence[int]] | None = None,
) -> bytes:
    """One measurement block as the sensor sends it (for the emulator and tests).

    Frame i's counter field (if selected) is ``first_counter + i`` masked to the layout's
    counter bits; the header counter is ``first_counter`` (u32). Other fields come from
    ``extra`` (one value per frame) or are 0. Flags are 0 (their bit map is unverified).
    """
    n = len(distances_nm)
    if not 1 <= n <= 0xFFFF:
        raise ValueError(f"a packet holds 1..65535 frames, got {n}")
    extra = extra or {}
    for name, values in extra.items():
        if name not in layout.fields or name in ("distance", "counter"):
            raise ValueError(f"extra field {name!r} is not a free field of {layout.fields}")
        if len(values) != n:
            raise ValueError(f"extra[{name!r}] has {len(values)} values for {n} frames")
    m32 = 0xFFFFFFFF
    words: list[int] = []
    for i in range(n):
        for name in layout.fields:
            if name == "distance":
                value = int(distances_nm[i])
            elif name == "counter":
                value = (first_counter + i) & layout.counter_mask
            else:
                value = int(extra[name][i]) if name in extra else 0
            words.append(value & m32)
    header = struct.pack(
        "<IIIIIHHI",
        PREAMBLE,
        order & m32,
        serial & m32,
        0,
        0,
        n,
        layout.bytes_per_frame,
        first_counter & m32,
    )
    return header + struct.pack(f"<{len(words)}I", *words)


def parse_state(
    layout: FrameLayout,
    measrate_hz: float,
    capacity_bytes: int = 8192,
    *,
    max_frames: int = _MAX_FRAMES,
    error_min_raw: int = ERROR_MIN_RAW,
    poll_max_bytes: int | None = None,
    poll_max_calls: int = 16,
    drift_ppm: int = 200,
) -> np.ndarray:
    """A fresh parse state for ``layout`` (buffer: ``np.zeros(capacity_bytes, np.uint8)``).

    A packet larger than the buffer is dropped and counted (PS_OVERFLOWS); a header with
    more than ``max_frames`` frames is taken as corrupt. ``stream_poll`` reads at most
    ``poll_max_bytes`` (default 4 buffer-fulls) in ``poll_max_calls`` recv calls per call.
    ``drift_ppm``: how much slower than nominal the sensor's clock may run before its
    frames look late (the crystal tolerance is unverified: 200 ppm is generous).
    """
    if not measrate_hz > 0.0:
        raise ConfigError("driver.rig.laser.measrate_khz", f"must be > 0, got {measrate_hz!r}")
    if capacity_bytes < HEADER_BYTES + layout.bytes_per_frame:
        raise ConfigError(
            "driver.rig.laser.stream_buffer_bytes",
            f"{capacity_bytes} bytes cannot hold one packet "
            f"({HEADER_BYTES + layout.bytes_per_frame} bytes)",
        )
    ps = np.zeros(PS_SIZE, dtype=np.int64)
    ps[PS_CAPACITY] = capacity_bytes
    ps[PS_BPF] = layout.bytes_per_frame
    ps[PS_DIST_OFF] = layout.offset("distance")
    ps[PS_COUNTER_OFF] = layout.offset("counter")
    ps[PS_COUNTER_MASK] = layout.counter_mask if "counter" in layout.fields else 0xFFFFFFFF
    ps[PS_FRAME_NS] = round(1e9 / measrate_hz)
    ps[PS_MAX_FRAMES] = max(1, min(max_frames, 0xFFFF))
    ps[PS_ERROR_MIN] = error_min_raw
    ps[PS_POLL_MAX_BYTES] = poll_max_bytes if poll_max_bytes else 4 * capacity_bytes
    ps[PS_POLL_MAX_CALLS] = max(1, poll_max_calls)
    ps[PS_DRIFT_PPM] = drift_ppm
    ps[PS_LAST_COUNTER] = -1
    ps[PS_SEQ] = -1
    return ps


def reset_connection(ps: np.ndarray) -> None:
    """Forget the buffered bytes, the connection status and the timing estimate, for a
    new connection. The counters (and the last frame counter, so frames missed meanwhile
    count as lost) stay."""
    for i in (PS_FILL, PS_SEARCHING, PS_DISCARD, PS_CONN, PS_ERRNO, PS_VALUE_LATE_NS):
        ps[i] = 0
    ps[PS_SEQ] = -1  # the next frame re-anchors the on-time estimate


def stream_stats(ps: np.ndarray) -> dict[str, int]:
    """The named counters of a parse state (:data:`STAT_INDICES`)."""
    return {name: int(ps[i]) for name, i in STAT_INDICES.items()}


# --- compiled parser ------------------------------------------------------------------
@inline_kernel
def _u16(buf: np.ndarray, i: int) -> int:
    return int(np.int64(buf[i]) | (np.int64(buf[i + 1]) << 8))


@inline_kernel
def _u32(buf: np.ndarray, i: int) -> int:
    lo = np.int64(buf[i]) | (np.int64(buf[i + 1]) << 8)
    return int(lo | (np.int64(buf[i + 2]) << 16) | (np.int64(buf[i + 3]) << 24))


@inline_kernel
def _i32(buf: np.ndarray, i: int) -> int:
    v: int = _u32(buf, i)
    if v >= 0x80000000:
        v -= 0x100000000
    return v


@inline_kernel
def _prefix_of_preamble(buf: np.ndarray, pos: int, n: int) -> bool:
    """buf[pos:pos+n] (n <= 4) equals the first n bytes of b"SAEM"."""
    ok = True
    for j in range(min(n, 4)):
        ok = ok and np.int64(buf[pos + j]) == ((PREAMBLE >> (8 * j)) & 0xFF)
    return ok


@inline_kernel
def _scan(buf: np.ndarray, start: int, end: int) -> int:
    """The first position >= start holding the preamble, or a preamble prefix that runs
    to ``end``; ``end`` if none."""
    q = start
    while q < end:
        if _prefix_of_preamble(buf, q, end - q):
            return q
        q += 1
    return end


@inline_kernel
def _lose_sync(ps: np.ndarray) -> None:
    if ps[PS_SEARCHING] == 0:
        ps[PS_RESYNCS] += 1
        ps[PS_SEARCHING] = 1


@inline_kernel
def _decode_packet(
    buf: np.ndarray, ps: np.ndarray, pos: int, frames: int, now_ns: int, log: np.ndarray
) -> None:
    bpf = ps[PS_BPF]
    dist_off = ps[PS_DIST_OFF]
    cnt_off = ps[PS_COUNTER_OFF]
    mask = ps[PS_COUNTER_MASK]
    frame_ns = ps[PS_FRAME_NS]
    err_min = ps[PS_ERROR_MIN]
    rows = log.shape[0] // LOG_COLS
    hdr_counter = _u32(buf, pos + 24)
    last = ps[PS_LAST_COUNTER]
    seq = ps[PS_SEQ]
    clock = ps[PS_CLOCK_NS]
    drift = ps[PS_DRIFT_PPM]
    run = ps[PS_REPEAT_RUN]
    raw = ps[PS_VALUE_NM]
    err = ps[PS_VALUE_ERROR]
    late = ps[PS_VALUE_LATE_NS]
    value_ns = ps[PS_VALUE_NS]
    new = 0
    for i in range(frames):
        base = pos + HEADER_BYTES + i * bpf
        frame_raw = _i32(buf, base + dist_off)
        c = _u32(buf, base + cnt_off) & mask if cnt_off >= 0 else (hdr_counter + i) & mask
        t = now_ns - (frames - 1 - i) * frame_ns
        frame_err = 1 if frame_raw >= err_min else 0
        ps[PS_ERROR_FRAMES] += frame_err
        if rows > 0:
            r = (ps[PS_LOG_COUNT] % rows) * LOG_COLS
            log[r + LOG_COUNTER] = c
            log[r + LOG_VALUE_NM] = frame_raw
            log[r + LOG_ERROR] = frame_err
            log[r + LOG_ARRIVAL_NS] = t
            ps[PS_LOG_COUNT] += 1
        back = (last - c) & mask  # how far behind the last counter (0: the same)
        if last >= 0 and back < frames and back <= (mask >> 1):  # it did not advance
            ps[PS_REPEATED] += 1
            run += 1
            continue
        step = 1
        anchor = seq < 0
        if last >= 0:
            gap = (c - last - 1) & mask
            if gap <= (mask >> 1):
                ps[PS_LOST] += gap
                step += gap
            else:
                ps[PS_COUNTER_RESETS] += 1
                anchor = True  # a new counter run: its timing starts afresh
        last = c
        run = 0
        new += 1
        seq = 0 if seq < 0 else seq + step
        zero_ns = t - seq * frame_ns  # when frame 0 arrived, judged by this frame
        rise = step * frame_ns * drift // 1_000_000
        clock = zero_ns if anchor else min(clock + rise, zero_ns)
        late = zero_ns - clock
        raw = frame_raw
        err = frame_err
        value_ns = t
    ps[PS_ORDER] = _u32(buf, pos + 4)
    ps[PS_SERIAL] = _u32(buf, pos + 8)
    ps[PS_PACKET_FRAMES] = frames
    ps[PS_PACKETS] += 1
    ps[PS_FRAMES] += frames
    ps[PS_NEW] += new
    ps[PS_REPEAT_RUN] = run
    ps[PS_LAST_COUNTER] = last
    ps[PS_SEQ] = seq
    ps[PS_CLOCK_NS] = clock
    ps[PS_VALUE_LATE_NS] = late
    ps[PS_VALUE_NM] = raw
    ps[PS_VALUE_ERROR] = err
    ps[PS_VALUE_NS] = value_ns  # the newest new frame's (a packet's last: its arrival)


@inline_kernel
def _compact(buf: np.ndarray, pos: int, end: int) -> None:
    for j in range(end - pos):  # forward copy: safe for an overlapping move down
        buf[j] = buf[pos + j]


@kernel
def stream_feed(buf: np.ndarray, ps: np.ndarray, n_new: int, now_ns: int, log: np.ndarray) -> int:
    """Parse ``buf[PS_FILL:PS_FILL+n_new]`` after the carried-over bytes; the frames decoded.

    Every complete packet updates the state (and the log ring: rows of LOG_COLS, row
    PS_LOG_COUNT % rows; an empty ``log`` disables it); the unparsed tail moves to the
    front of ``buf``. ``now_ns`` is when the bytes arrived (CLOCK_MONOTONIC).
    """
    cap = min(ps[PS_CAPACITY], buf.shape[0])
    end = ps[PS_FILL] + n_new
    ps[PS_BYTES] += n_new
    if end > cap:  # the caller wrote past the capacity: keep what fits
        ps[PS_OVERFLOWS] += 1
        ps[PS_DROPPED_BYTES] += end - cap
        end = cap
    bpf = ps[PS_BPF]
    pos = 0
    decoded = 0
    while pos < end:
        avail = end - pos
        if ps[PS_DISCARD] > 0:  # the rest of a packet too large for the buffer
            k = min(ps[PS_DISCARD], avail)
            pos += k
            ps[PS_DISCARD] -= k
            ps[PS_DROPPED_BYTES] += k
            continue
        if _prefix_of_preamble(buf, pos, avail):
            if avail < HEADER_BYTES:
                break  # wait for the rest of the header
            frames = _u16(buf, pos + 20)
            seen_bpf = _u16(buf, pos + 22)
            if seen_bpf != bpf:
                ps[PS_BPF_MISMATCHES] += 1
                ps[PS_SEEN_BPF] = seen_bpf
            if frames < 1 or frames > ps[PS_MAX_FRAMES] or seen_bpf != bpf:
                _lose_sync(ps)
                q = _scan(buf, pos + 1, end)
                ps[PS_SKIPPED_BYTES] += q - pos
                pos = q
                continue
            ps[PS_SEARCHING] = 0
            plen = HEADER_BYTES + frames * bpf
            if plen > cap:
                ps[PS_OVERFLOWS] += 1
                ps[PS_DISCARD] = plen
                continue
            if avail < plen:
                break  # wait for the rest of the packet
            _decode_packet(buf, ps, pos, frames, now_ns, log)
            decoded += frames
            pos += plen
            continue
        _lose_sync(ps)
        q = _scan(buf, pos + 1, end)
        ps[PS_SKIPPED_BYTES] += q - pos
        pos = q
    _compact(buf, pos, end)
    ps[PS_FILL] = end - pos
    return decoded


# --- compiled socket reader -----------------------------------------------------------
# ssize_t recvmsg(int fd, struct msghdr *msg, int flags)
_recvmsg = function("recvmsg", ctypes.c_int64, ctypes.c_int, ctypes.c_int64, ctypes.c_int)
# int clock_gettime(clockid_t clk, struct timespec *ts)
_clock_gettime = function("clock_gettime", ctypes.c_int, ctypes.c_int, ctypes.c_int64)
_MSG_DONTWAIT = socket.MSG_DONTWAIT
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # = SCM_TIMESTAMPNS (Linux)
# the first control message's level and type words, as one little-endian int64
_CMSG_STAMP = socket.SOL_SOCKET | (_SO_TIMESTAMPNS << 32)
_CMSG_BYTES = 8 * (PS_TS - PS_CMSG)
_CLOCK_REALTIME = 0
_NS = 1_000_000_000


def enable_receive_stamps(sock: socket.socket) -> bool:
    """Ask the kernel to date each received segment (SO_TIMESTAMPNS); False where it
    refuses (the reader then dates bytes when it reads them)."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


@io_kernel
def _receive(fd: int, ps: np.ndarray, addr: int, free: int) -> tuple[int, int]:
    """recv(2) through recvmsg(2): (bytes or -1, CLOCK_MONOTONIC ns at which the kernel
    received the newest of them, or -1 without a timestamp). The kernel's stamp is on
    CLOCK_REALTIME; it is moved to CLOCK_MONOTONIC by the clocks' offset read now."""
    base = np.int64(ps.ctypes.data)
    ps[PS_MSG] = 0  # msg_name
    ps[PS_MSG + 1] = 0  # msg_namelen
    ps[PS_MSG + 2] = base + 8 * PS_IOV  # msg_iov
    ps[PS_MSG + 3] = 1  # msg_iovlen
    ps[PS_MSG + 4] = base + 8 * PS_CMSG  # msg_control
    ps[PS_MSG + 5] = _CMSG_BYTES  # msg_controllen (the kernel writes back what it used)
    ps[PS_MSG + 6] = 0  # msg_flags
    ps[PS_IOV] = addr
    ps[PS_IOV + 1] = free
    ps[PS_CMSG + 1] = 0
    n = _recvmsg(fd, base + 8 * PS_MSG, _MSG_DONTWAIT)
    if n <= 0 or ps[PS_MSG + 5] < 32 or ps[PS_CMSG + 1] != _CMSG_STAMP:
        return n, -1
    rx_real_ns = ps[PS_CMSG + 2] * _NS + ps[PS_CMSG + 3]
    before = _clock_ns()
    _clock_gettime(_CLOCK_REALTIME, base + 8 * PS_TS)
    after = _clock_ns()
    real_ns = ps[PS_TS] * _NS + ps[PS_TS + 1]
    ps[PS_RX_STAMPS] += 1
    return n, rx_real_ns - real_ns + (before + after) // 2


_EAGAIN, _EWOULDBLOCK, _EINTR = errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR


@io_kernel
def read_failed(state: np.ndarray, conn_index: int, errno_index: int) -> bool:
    """After a read or recv returned -1 (both readers): False for EINTR, read again;
    otherwise True, the poll ends, and an error that is not EAGAIN (nothing waiting)
    sets ``state[conn_index]`` to CONN_ERROR and ``state[errno_index]`` to its errno."""
    err = peek_i32(errno_location())
    if err == _EINTR:
        return False
    if err != _EAGAIN and err != _EWOULDBLOCK:
        state[conn_index] = CONN_ERROR
        state[errno_index] = err
    return True


@io_kernel
def stream_poll(fd: int, buf: np.ndarray, ps: np.ndarray, now_ns: int, log: np.ndarray) -> int:
    """Receive what the socket holds (non-blocking) and parse it; the frames decoded.

    ``now_ns`` stamps the bytes' arrival; prefer -1: the kernel's receive timestamp where
    the socket has them (:func:`enable_receive_stamps`), else CLOCK_MONOTONIC read after
    each recv. A stamp taken before the call is too early whenever the thread is
    preempted before its recv (hundreds of us on a VM), and one early stamp makes the
    frames after it look late until PS_DRIFT_PPM lets the estimate catch up.
    ``buf`` must be C-contiguous.

    Stops when the socket is drained (EAGAIN, or a read shorter than the free space),
    at the peer's close (PS_CONN = CONN_EOF), at an error (CONN_ERROR, PS_ERRNO), or at
    the PS_POLL_MAX_* bound so a flood cannot stall the tick. Does nothing once PS_CONN
    is set: the owner reconnects and calls :func:`reset_connection`.
    """
    if ps[PS_CONN] != CONN_OK:
        return 0
    cap = min(ps[PS_CAPACITY], buf.shape[0])
    addr = np.int64(buf.ctypes.data)
    decoded = 0
    received = 0
    limited = 1
    for _ in range(ps[PS_POLL_MAX_CALLS]):
        fill = ps[PS_FILL]
        free = cap - fill
        n, rx_ns = _receive(fd, ps, addr + fill, free)
        ps[PS_RECV_CALLS] += 1
        if n > 0:
            stamp = now_ns
            if now_ns < 0:
                stamp = rx_ns if rx_ns >= 0 else _clock_ns()
            decoded += stream_feed(buf, ps, n, stamp, log)
            received += n
            if n < free:
                limited = 0
                break
            if received >= ps[PS_POLL_MAX_BYTES]:
                break
            continue
        if n == 0:
            ps[PS_CONN] = CONN_EOF
            limited = 0
            break
        if read_failed(ps, PS_CONN, PS_ERRNO):
            limited = 0
            break
    ps[PS_POLL_LIMITED] += limited
    return decoded


# --- Python convenience ---------------------------------------------------------------
_CONNECT_HINT = (
    "check the Ethernet cable and link, the sensor's IP address and data port, and that "
    "the sensor's output is set to Ethernet (OUTPUT ETHERNET)"
)


class SensorReader(Closeable):
    """What both optoNCDT readers (this stream's and :class:`drivers.ild_rs422.Rs422Port`)
    offer over their non-blocking file descriptor and parse state: a subclass sets
    ``state``, :attr:`NEW` (the index of its new-values count) and :attr:`STATS` (its
    named counters), and gives :meth:`fileno`."""

    NEW: int
    STATS: Mapping[str, int]
    state: np.ndarray

    def fileno(self) -> int:
        raise NotImplementedError

    def wait_readable(self, timeout_s: float) -> bool:
        """Block (GIL released) until bytes are waiting or ``timeout_s`` passed."""
        readable, _, _ = select.select([self.fileno()], [], [], timeout_s)
        return bool(readable)

    def take_new(self) -> int:
        """New values decoded since the last call (clears the count)."""
        n = int(self.state[self.NEW])
        self.state[self.NEW] = 0
        return n

    def stats(self) -> dict[str, int]:
        """The named counters of the parse state."""
        return {name: int(self.state[i]) for name, i in self.STATS.items()}


class StreamReader(SensorReader):
    """A connected measurement stream with its parse state, for tests, benches and
    ``rtctl probe``; the rig's tick calls :func:`stream_poll` on the same arrays."""

    NEW = PS_NEW
    STATS = STAT_INDICES

    def __init__(
        self,
        host: str,
        port: int,
        layout: FrameLayout,
        measrate_hz: float,
        *,
        capacity_bytes: int = 8192,
        log_rows: int = 0,
        timeout_s: float = 2.0,
    ) -> None:
        self.layout = layout
        self.state = parse_state(layout, measrate_hz, capacity_bytes)
        self.buf = np.zeros(capacity_bytes, dtype=np.uint8)
        self.log = np.zeros(max(0, log_rows) * LOG_COLS, dtype=np.int64)
        try:
            sock = socket.create_connection((host, port), timeout=timeout_s)
        except OSError as exc:
            raise DriverError(
                "optoncdt",
                f"cannot connect to the measurement stream at {host}:{port}: {exc}",
                hint=_CONNECT_HINT,
            ) from exc
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        enable_receive_stamps(sock)
        sock.setblocking(False)
        self._sock: socket.socket | None = sock

    def fileno(self) -> int:
        if self._sock is None:
            raise DriverError("optoncdt", "the stream reader is closed")
        return self._sock.fileno()

    def poll(self, now_ns: int | None = None) -> int:
        """Receive and parse what arrived; the frames decoded (never blocks). Without
        ``now_ns`` each chunk is stamped when its recv returned."""
        stamp = -1 if now_ns is None else now_ns
        return int(stream_poll(self.fileno(), self.buf, self.state, stamp, self.log))

    def newest(self, now_ns: int | None = None) -> tuple[int, bool, int, int]:
        """(value_nm or raw error, is_error, counter, age_ns) of the newest frame;
        counter and age are -1 before the first frame. The age counts from when the
        frame should have arrived: since its arrival, plus how late it came."""
        ps = self.state
        counter = int(ps[PS_LAST_COUNTER])
        if counter < 0:
            return 0, False, -1, -1
        now = time.monotonic_ns() if now_ns is None else now_ns
        age_ns = now - int(ps[PS_VALUE_NS]) + int(ps[PS_VALUE_LATE_NS])
        return int(ps[PS_VALUE_NM]), bool(ps[PS_VALUE_ERROR]), counter, age_ns

    def log_rows(self) -> np.ndarray:
        """The log ring's rows, oldest first: shape (n, LOG_COLS)."""
        rows = self.log.size // LOG_COLS
        n = min(int(self.state[PS_LOG_COUNT]), rows)
        if n == 0:
            return np.zeros((0, LOG_COLS), dtype=np.int64)
        table = self.log.reshape(rows, LOG_COLS)
        first = int(self.state[PS_LOG_COUNT]) - n
        return table[(first + np.arange(n)) % rows].copy()

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
