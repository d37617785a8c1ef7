"""The telemetry channel's wire format (docs/protocol.md, "Telemetry") and a subscriber.

The daemon's publisher turns ring rows into ``samples``/``decimated`` bodies with
:func:`encode_batch`; every consumer (``rtctl monitor``, ``rtctl record``, tests, user
scripts) reads them back with :func:`decode_batch` or :class:`Subscriber`. Keeping both
directions in one module is what keeps them in agreement. The ``stats`` and ``event``
bodies, the msgpack settings and the version check are rtctl.protocol.codec's (re-exported
here); the column names and the ``flags`` word are rtctl.protocol.codes'.

Columns travel as raw little-endian bytes, never as msgpack lists: a 10 ms batch at
20 kHz is 200 rows x 10 columns, and packing 2000 Python floats per batch would cost the
publisher more than the loop spends computing them. Decoding is zero-copy
(``numpy.frombuffer``), so a decoded batch's columns are read-only views of the body.
"""

from __future__ import annotations

import os
import struct
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
import zmq

from rtctl.closing import Closeable
from rtctl.errors import ConfigError, TelemetryError
from rtctl.kernels.layout import TEL_SEQ, TEL_SIZE
from rtctl.protocol.codec import (
    decode_event,
    decode_map,
    encode_event,
    encode_stats,
    int_field,
    pack,
)
from rtctl.protocol.codes import (
    COLUMN_INDEX,
    COLUMNS,
    FLAGS_LAYOUT,
    INT_COLUMNS,
    PROTOCOL_VERSION,
    FlagFields,
    flags_armed,
    flags_control,
    flags_mode,
    flags_status,
    flags_trip,
    mode_name,
    status_name,
    trip_name,
    unpack_flags,
)
from rtctl.protocol.endpoints import TELEMETRY_ENV, default_endpoint, runtime_dir

__all__ = [
    "BATCH_TOPICS",
    "COLUMNS",
    "INT_COLUMNS",
    "PROTOCOL_VERSION",
    "RCVHWM",
    "TOPICS",
    "UNITS",
    "FlagFields",
    "SeqTracker",
    "Subscriber",
    "TelemetryBatch",
    "TelemetryError",
    "concat_batches",
    "decode_batch",
    "decode_message",
    "default_endpoint",
    "encode_batch",
    "encode_event",
    "encode_stats",
    "mode_name",
    "runtime_dir",
    "status_name",
    "status_of",
    "telemetry_endpoint",
    "trip_name",
    "unpack_flags",
]

TOPICS = ("samples", "decimated", "stats", "event")
BATCH_TOPICS = ("samples", "decimated")

_DTYPES = {name: np.dtype("<i8" if name in INT_COLUMNS else "<f8") for name in COLUMNS}
UNITS: dict[str, str] = {
    "seq": "tick",
    "slot": "slot",
    "t_s": "s",
    "y_m": "m",
    "xd_m": "m",
    "v_hat_m_s": "m/s",
    "u_v": "V",
    "s_m_s": "m/s",
    "late_ns": "ns",
    "flags": f"bits: {FLAGS_LAYOUT}",
}

# A full-rate subscriber gets ~100 samples + ~100 decimated messages a second (about
# 16 kB each at 20 kHz) and 4 stats: 2000 messages queue ~10 s (~32 MB) before ZMQ drops,
# enough to ride out a consumer's pause (a redraw, a file write) without a gap.
RCVHWM = 2000


def telemetry_endpoint(explicit: str | None = None) -> str:
    """The endpoint a client subscribes to: ``explicit``, else $RTCTL_TELEMETRY, else the
    daemon's default (:func:`default_endpoint`), so a client finds a default daemon with
    no option at all."""
    return explicit or os.environ.get(TELEMETRY_ENV) or default_endpoint("telemetry")


# --- batches ----------------------------------------------------------------------------


@dataclass(frozen=True)
class TelemetryBatch:
    """One ``samples`` or ``decimated`` message: ``n`` rows from tick ``seq0``.

    ``columns`` maps each name of COLUMNS to an array of ``n`` values (int64 for
    INT_COLUMNS, float64 otherwise); decoded arrays are read-only views of the body.
    """

    seq0: int
    n: int
    columns: Mapping[str, np.ndarray]

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    @property
    def seq(self) -> np.ndarray:
        return self.columns["seq"]

    @property
    def flags(self) -> np.ndarray:
        return self.columns["flags"]

    # The flags word's fields, decoded per row: properties like the columns themselves.
    @property
    def control_flags(self) -> np.ndarray:
        """Flag bits of every row (bad sample, bad state, clamped, slewed)."""
        return np.asarray(flags_control(self.flags))

    @property
    def driver_status(self) -> np.ndarray:
        """DriverStatus code of every row (0: ok)."""
        return np.asarray(flags_status(self.flags))

    @property
    def trip_reason(self) -> np.ndarray:
        """Trip code of every row (0: not tripped); names in TRIP_NAMES."""
        return np.asarray(flags_trip(self.flags))

    @property
    def mode(self) -> np.ndarray:
        """Mode code of every row (0 off, 1 open_loop, 2 closed_loop)."""
        return np.asarray(flags_mode(self.flags))

    @property
    def armed(self) -> np.ndarray:
        """True where the loop was armed."""
        return np.asarray(flags_armed(self.flags), dtype=bool)

    @property
    def last_seq(self) -> int:
        """The tick of the batch's last row (seq0 - 1 for an empty batch)."""
        return self.seq0 + self.n - 1 if self.n == 0 else int(self.seq[-1])

    def rows(self) -> np.ndarray:
        """The batch as float64 ring rows (n, TEL_SIZE), the layout the engine writes."""
        out = np.empty((self.n, TEL_SIZE))
        for name, idx in COLUMN_INDEX.items():
            out[:, idx] = self.columns[name]
        return out


def concat_batches(batches: Iterable[TelemetryBatch]) -> TelemetryBatch:
    """One batch holding the rows of ``batches`` in order (a recorded window); gaps stay
    visible in ``seq``. TelemetryError for no batches at all."""
    parts = [b for b in batches if b.n]
    if not parts:
        raise TelemetryError("concat_batches: no rows to join")
    columns = {name: np.concatenate([b.columns[name] for b in parts]) for name in COLUMNS}
    return TelemetryBatch(seq0=parts[0].seq0, n=sum(b.n for b in parts), columns=columns)


# The batch body's fixed parts, in the order pack() would write the map (COLUMNS' order).
_INT_ROWS = np.array(sorted(COLUMN_INDEX[name] for name in INT_COLUMNS))
_COLUMN_ORDER = tuple(COLUMN_INDEX.items())
_HEAD_KEYS = tuple(pack(key) for key in ("v", "seq0", "n", "columns"))
_COLUMN_KEYS = tuple(pack(name) for name, _ in _COLUMN_ORDER)
_PACKER = msgpack.Packer(use_bin_type=True)


def _bin_header(nbytes: int) -> bytes:
    """msgpack's header of a bin of ``nbytes`` (bin 8, 16 or 32, the shortest that fits,
    as pack writes it)."""
    if nbytes < 1 << 8:
        return struct.pack(">BB", 0xC4, nbytes)
    if nbytes < 1 << 16:
        return struct.pack(">BH", 0xC5, nbytes)
    return struct.pack(">BI", 0xC6, nbytes)


def encode_batch(rows: np.ndarray) -> bytes:
    """The documented body of ring rows (k, TEL_SIZE) float64, k >= 1.

    Integer columns (seq, slot, flags) are converted to int64; the loop writes them as
    exact integers, so nothing is lost. Float columns are sent bit for bit.

    The bytes are what ``pack`` makes of the map ``{"v", "seq0", "n", "columns"}``, put
    together by hand: the rows are copied once, transposed into one (TEL_SIZE, k) block
    whose integer rows are converted in place, and the block's rows go into the body
    with the map's headers in one join. No per-column array or bytes object is made
    (the publisher's cost, and how long it holds the GIL, is in the copies).
    """
    if rows.ndim != 2 or rows.shape[1] != TEL_SIZE:
        raise TelemetryError(
            f"encode_batch: expected rows of shape (k, {TEL_SIZE}), got {rows.shape}"
        )
    n = rows.shape[0]
    if n == 0:
        raise TelemetryError("encode_batch: no rows to encode (skip the message instead)")
    block = np.empty((TEL_SIZE, n), dtype="<f8")
    block[...] = rows.T
    ints = block.view("<i8")
    ints[_INT_ROWS] = block[_INT_ROWS]  # float -> int64, row by row, in place
    v_key, seq0_key, n_key, columns_key = _HEAD_KEYS
    pk = _PACKER.pack
    parts: list[bytes | memoryview] = [
        _PACKER.pack_map_header(4),
        v_key,
        pk(PROTOCOL_VERSION),
        seq0_key,
        pk(int(rows[0, TEL_SEQ])),
        n_key,
        pk(n),
        columns_key,
        _PACKER.pack_map_header(TEL_SIZE),
    ]
    nbytes = 8 * n
    bin_header = _bin_header(nbytes)
    data = block.data.cast("B")  # the block's rows one after another
    for key, (_, idx) in zip(_COLUMN_KEYS, _COLUMN_ORDER, strict=True):
        parts += (key, bin_header, data[idx * nbytes : (idx + 1) * nbytes])
    return b"".join(parts)


def decode_batch(body: bytes, topic: str = "samples") -> TelemetryBatch:
    """The columns of a ``samples``/``decimated`` body, validated: v == 1, exactly the
    documented column names, each ``n`` values long, and ``seq[0] == seq0``."""
    what = f"telemetry {topic!r} message"
    doc = decode_map(body, what)
    seq0 = int_field(doc, "seq0", what)
    n = int_field(doc, "n", what, minimum=0)
    raw = doc.get("columns")
    if not isinstance(raw, dict):
        raise TelemetryError(f"{what}: 'columns' must be a map, got {type(raw).__name__}")
    missing = [c for c in COLUMNS if c not in raw]
    if missing:
        raise TelemetryError(f"{what}: missing columns {missing}; expected {list(COLUMNS)}")
    unknown = sorted(set(raw) - set(COLUMNS))
    if unknown:
        raise TelemetryError(f"{what}: unknown columns {unknown}; expected {list(COLUMNS)}")
    columns: dict[str, np.ndarray] = {}
    for name in COLUMNS:
        data = raw[name]
        if not isinstance(data, bytes):
            raise TelemetryError(
                f"{what}: column {name!r} is {type(data).__name__}, expected bytes (msgpack bin)"
            )
        dtype = _DTYPES[name]
        if len(data) != n * dtype.itemsize:
            raise TelemetryError(
                f"{what}: column {name!r} has {len(data)} bytes, expected {n * dtype.itemsize} "
                f"(n={n} values of {dtype.itemsize} bytes)"
            )
        columns[name] = np.frombuffer(data, dtype=dtype)
    if n and int(columns["seq"][0]) != seq0:
        raise TelemetryError(f"{what}: seq0={seq0} but the first seq is {int(columns['seq'][0])}")
    return TelemetryBatch(seq0=seq0, n=n, columns=columns)


def decode_message(topic: str, body: bytes) -> TelemetryBatch | dict[str, Any]:
    """Any telemetry message: a :class:`TelemetryBatch` for samples/decimated, the
    validated map for stats/event (an event has a string ``kind`` and an integer ``tick``)."""
    if topic in BATCH_TOPICS:
        return decode_batch(body, topic)
    if topic not in TOPICS:
        raise TelemetryError(f"unknown telemetry topic {topic!r}; expected one of {list(TOPICS)}")
    what = f"telemetry {topic!r} message"
    return decode_event(body, what) if topic == "event" else decode_map(body, what)


def status_of(stats_body: Mapping[str, Any]) -> dict[str, Any]:
    """The status map of a ``stats`` message.

    docs/protocol.md (and encode_stats) put the status fields at the top level, with the
    publisher's ``telemetry`` counters beside them; a map nesting them as ``status`` (with
    ``stats`` beside it) reads the same here, so consumers need not care.
    """
    inner = stats_body.get("status")
    status = dict(inner) if isinstance(inner, Mapping) else dict(stats_body)
    if "stats" not in status and isinstance(stats_body.get("stats"), Mapping):
        status["stats"] = stats_body["stats"]
    status.pop("v", None)
    return status


# --- gaps -------------------------------------------------------------------------------


class SeqTracker:
    """Counts the discontinuities of one topic's ``seq``, within and across batches.

    ``stride`` is 1 for ``samples``; for ``decimated`` (None) it is learnt as the smallest
    step seen, so the subscriber need not know the daemon's decimation. A step backwards
    (a restarted daemon) counts as a gap with no rows missed.
    """

    def __init__(self, stride: int | None = None) -> None:
        self.stride = stride
        self._learn = stride is None
        self.last: int | None = None
        self.gaps = 0
        self.missed_rows = 0

    def update(self, seq: np.ndarray) -> int:
        """Account for one batch's seq column; returns the gaps it revealed."""
        if seq.size == 0:
            return 0
        chain = seq if self.last is None else np.concatenate(([self.last], seq))
        self.last = int(seq[-1])
        if chain.size < 2:
            return 0
        steps = np.diff(chain.astype(np.int64))
        if self._learn:
            positive = steps[steps > 0]
            if positive.size:
                smallest = int(positive.min())
                self.stride = smallest if self.stride is None else min(self.stride, smallest)
        if self.stride is None:
            return 0
        bad = steps != self.stride
        found = int(np.count_nonzero(bad))
        forward = steps[bad & (steps > 0)]
        self.gaps += found
        self.missed_rows += int(np.sum(forward // self.stride - 1))
        return found


# --- subscriber -------------------------------------------------------------------------

Message = tuple[str, TelemetryBatch | dict[str, Any]]


class Subscriber(Closeable):
    """A SUB socket on the daemon's telemetry, decoding and gap-counting what it receives.

    ``endpoint`` None connects to :func:`telemetry_endpoint`'s default ($RTCTL_TELEMETRY,
    else ``telemetry.sock`` in the runtime directory), the daemon a bare ``rtctl serve``
    binds. Use as a context manager. PUB/SUB has a slow-joiner window: messages published before
    the connection completes are never seen; ``gaps`` counts only what went missing after
    the first batch. Meant for one publisher per topic (seq numbers are per daemon).
    """

    def __init__(
        self,
        endpoint: str | None = None,
        topics: Iterable[str] = TOPICS,
        *,
        rcvhwm: int = RCVHWM,
        context: zmq.Context[Any] | None = None,
    ) -> None:
        self.topics = tuple(dict.fromkeys(topics))
        for topic in self.topics:
            if topic not in TOPICS:
                raise TelemetryError(f"unknown telemetry topic {topic!r}; expected {list(TOPICS)}")
        ctx = context if context is not None else zmq.Context.instance()
        self._sock: zmq.Socket[Any] = ctx.socket(zmq.SUB)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.setsockopt(zmq.RCVHWM, rcvhwm)
        for topic in self.topics:
            self._sock.setsockopt(zmq.SUBSCRIBE, topic.encode())
        self._trackers = {t: SeqTracker(1 if t == "samples" else None) for t in BATCH_TOPICS}
        self.endpoints: list[str] = []
        self.received: dict[str, int] = dict.fromkeys(TOPICS, 0)
        self.rows: dict[str, int] = dict.fromkeys(BATCH_TOPICS, 0)
        self.closed = False
        self.connect(telemetry_endpoint(endpoint))

    def connect(self, endpoint: str) -> None:
        """Connect to a publisher (returns at once; ZMQ completes the connection, and
        reconnects, in the background)."""
        try:
            self._sock.connect(endpoint)
        except zmq.ZMQError as exc:
            raise TelemetryError(
                f"cannot connect to telemetry endpoint {endpoint!r}: {exc}"
            ) from None
        self.endpoints.append(endpoint)

    @property
    def socket(self) -> zmq.Socket[Any]:
        """The SUB socket, for a caller's own poller."""
        return self._sock

    @property
    def gaps(self) -> int:
        """Discontinuities seen in seq so far, over samples and decimated."""
        return sum(t.gaps for t in self._trackers.values())

    @property
    def missed_rows(self) -> int:
        """Rows known to be missing (in units of each topic's stride)."""
        return sum(t.missed_rows for t in self._trackers.values())

    def gaps_in(self, topic: str) -> int:
        """Discontinuities seen in one batch topic's seq."""
        return self._trackers[topic].gaps

    def missed_rows_in(self, topic: str) -> int:
        """Rows known to be missing from one batch topic."""
        return self._trackers[topic].missed_rows

    def recv(self, timeout_s: float | None) -> Message | None:
        """The next message of a subscribed topic, decoded, or None after ``timeout_s``
        (None: wait indefinitely). Raises TelemetryError for a malformed message."""
        deadline = None if timeout_s is None else time.monotonic() + max(timeout_s, 0.0)
        while True:
            if deadline is None:
                wait_ms = -1
            else:
                wait_ms = max(0, int(np.ceil((deadline - time.monotonic()) * 1e3)))
            if not self._sock.poll(wait_ms, zmq.POLLIN):
                return None
            frames = self._sock.recv_multipart(zmq.NOBLOCK)
            if len(frames) != 2:
                raise TelemetryError(
                    f"telemetry message with {len(frames)} frames, expected 2 (topic, body)"
                )
            try:
                topic = frames[0].decode()
            except UnicodeDecodeError:
                raise TelemetryError(f"telemetry topic {frames[0][:40]!r} is not UTF-8") from None
            if topic not in self.topics:  # a prefix match of a longer, unknown topic
                continue
            decoded = decode_message(topic, frames[1])
            self.received[topic] += 1
            if isinstance(decoded, TelemetryBatch):
                self._trackers[topic].update(decoded.seq)
                self.rows[topic] += decoded.n
            return topic, decoded

    def next_batch(self, timeout_s: float, topic: str = "samples") -> TelemetryBatch:
        """The next ``topic`` batch (other messages are skipped); TelemetryError naming the
        endpoint if none comes within ``timeout_s``."""
        if topic not in BATCH_TOPICS or topic not in self.topics:
            raise TelemetryError(
                f"topic {topic!r}: not a subscribed batch topic; subscribed {list(self.topics)}"
            )
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self.recv(max(0.0, deadline - time.monotonic()))
            if msg is None:
                raise TelemetryError(
                    f"no {topic!r} telemetry from {', '.join(self.endpoints)} within "
                    f"{timeout_s:g} s (is the daemon running?)"
                )
            if msg[0] == topic and isinstance(msg[1], TelemetryBatch):
                return msg[1]

    def wait_for_tick(self, tick: int, timeout_s: float, topic: str = "samples") -> TelemetryBatch:
        """The first ``topic`` batch that reaches loop tick ``tick`` (its last seq >= tick):
        waits on the telemetry itself, never by sleeping. TelemetryError after
        ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            batch = self.next_batch(max(0.0, deadline - time.monotonic()), topic)
            if batch.n and batch.last_seq >= tick:
                return batch

    def record(self, ticks: int, timeout_s: float, topic: str = "samples") -> TelemetryBatch:
        """A window of at least ``ticks`` consecutive-in-time rows of ``topic``, from the
        next batch on, joined into one batch (gaps, if any, show in its ``seq``).
        TelemetryError after ``timeout_s``; ConfigError for ``ticks`` < 1."""
        if ticks < 1:
            raise ConfigError("ticks", f"expected an integer >= 1, got {ticks}")
        deadline = time.monotonic() + timeout_s
        batches: list[TelemetryBatch] = []
        rows = 0
        while rows < ticks:
            batch = self.next_batch(max(0.0, deadline - time.monotonic()), topic)
            batches.append(batch)
            rows += batch.n
        joined = concat_batches(batches)
        columns = {name: col[:ticks] for name, col in joined.columns.items()}
        return TelemetryBatch(seq0=joined.seq0, n=ticks, columns=columns)

    def close(self) -> None:
        if not self.closed:
            self._sock.close(linger=0)
            self.closed = True
