"""Telemetry wire format, subscriber, record/load, plot and the telemetry CLI commands.

A real PUB socket publishes from a thread. PUB/SUB drops what is sent before the
subscription arrives (slow joiner), so a publisher that must not lose anything first
repeats a stats message until the subscriber says it has seen one (bounded); a streaming
publisher paces itself like the daemon (every few ms) and the test only checks what
arrived. Nothing sleeps to wait for a condition: the waits are socket polls and events.
"""

from __future__ import annotations

import argparse
import io
import math
import re
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zmq

from rtctl.cli.monitor import monitor
from rtctl.cli.telemetry import HANDLERS, add_parsers, cmd_monitor, cmd_plot, cmd_record
from rtctl.data.record import RecordError, load_record, record, write_record
from rtctl.errors import RtctlError
from rtctl.kernels.layout import TEL_SIZE
from rtctl.protocol.codes import COLUMN_INDEX, DriverStatus, Flag, Mode, Trip
from rtctl.protocol.telemetry import (
    COLUMNS,
    INT_COLUMNS,
    UNITS,
    SeqTracker,
    Subscriber,
    TelemetryBatch,
    TelemetryError,
    decode_batch,
    decode_message,
    default_endpoint,
    encode_batch,
    encode_event,
    encode_stats,
    status_of,
    telemetry_endpoint,
    trip_name,
    unpack_flags,
)

DT = 5e-5
AMP_M = 20e-6
W = 2500.0
F_CLAMPED, DS_NO_DATA = int(Flag.CLAMPED), int(DriverStatus.NO_DATA)
MODE_CLOSED_LOOP, TRIP_POSITION = int(Mode.CLOSED_LOOP), int(Trip.POSITION)
# The documented layout, written out (rtctl.protocol.codes.pack_flags is checked against it).
FLAGS = F_CLAMPED | (DS_NO_DATA << 8) | (MODE_CLOSED_LOOP << 24) | (1 << 26)
TRAJECTORY = {"kind": "sine", "amplitude_um": 20.0, "freq_rad_s": W, "ramp_s": 0.01}
STATUS = {
    "state": "running",
    "mode": "closed_loop",
    "armed": True,
    "tick": 0,
    "trip": {"reason": "none", "tick": 0},
    "trajectory": TRAJECTORY,
}
STATS = {"late_p99_us": 44.8, "late_max_us": 7490.0, "missed": 12, "skipped_slots": 3}
COUNTERS = {"published_rows": 0, "dropped_messages": 0, "ring_dropped": 0}
TIMEOUT_S = 5.0


def ring_rows(seq0: int, n: int, stride: int = 1) -> np.ndarray:
    """Ring rows as the paced loop writes them: a 20 um sine tracked with a small error."""
    rows = np.zeros((n, TEL_SIZE))
    seq = seq0 + stride * np.arange(n)
    t = seq * DT
    xd = AMP_M * np.sin(W * t)
    values = {
        "seq": seq,
        "slot": seq + 7,
        "t_s": t,
        "xd_m": xd,
        "y_m": xd + 40e-9 * np.sin(3 * W * t),
        "v_hat_m_s": AMP_M * W * np.cos(W * t),
        "u_v": 3.0 * np.sin(W * t + 0.3),
        "s_m_s": 1e-4 * np.cos(5 * W * t),
        "late_ns": 1000.0 + (seq % 17) * 250.0,
        "flags": FLAGS,
    }
    for name, value in values.items():
        rows[:, COLUMN_INDEX[name]] = value
    return rows


# --- wire format ------------------------------------------------------------------------


def test_columns_are_the_documented_names_in_ring_order() -> None:
    assert len(COLUMNS) == TEL_SIZE
    assert COLUMNS == (
        "seq", "slot", "t_s", "y_m", "xd_m", "v_hat_m_s", "u_v", "s_m_s", "late_ns", "flags"
    )  # fmt: skip
    assert frozenset({"seq", "slot", "flags"}) == INT_COLUMNS
    assert set(UNITS) == set(COLUMNS) and UNITS["t_s"] == "s" and UNITS["late_ns"] == "ns"


def test_round_trip_is_bit_exact() -> None:
    rows = ring_rows(1000, 257)
    rows[3, COLUMN_INDEX["y_m"]] = np.nan
    rows[4, COLUMN_INDEX["u_v"]] = -0.0
    rows[5, COLUMN_INDEX["s_m_s"]] = np.inf
    rows[6, COLUMN_INDEX["v_hat_m_s"]] = 5e-324  # subnormal
    payload_nan = np.frombuffer(np.uint64(0x7FF8_0000_DEAD_BEEF).tobytes(), "<f8")[0]
    rows[7, COLUMN_INDEX["y_m"]] = payload_nan
    body = encode_batch(rows)
    batch = decode_batch(body)
    assert batch.seq0 == 1000 and batch.n == 257
    assert batch.rows().view(np.int64).tolist() == rows.view(np.int64).tolist()
    for name in INT_COLUMNS:
        assert batch[name].dtype == np.dtype("<i8")
    assert batch["t_s"].dtype == np.dtype("<f8")
    # The body is exactly the documented map, columns as raw little-endian bytes.
    doc = msgpack.unpackb(body, raw=False)
    assert set(doc) == {"v", "seq0", "n", "columns"} and doc["v"] == 1
    assert doc["columns"]["y_m"] == rows[:, COLUMN_INDEX["y_m"]].astype("<f8").tobytes()
    assert np.frombuffer(doc["columns"]["seq"], "<i8")[0] == 1000


def test_flags_unpack_into_their_fields() -> None:
    rows = ring_rows(0, 4)
    rows[2, COLUMN_INDEX["flags"]] = TRIP_POSITION << 16
    batch = decode_batch(encode_batch(rows))
    assert batch.control_flags.tolist() == [F_CLAMPED, F_CLAMPED, 0, F_CLAMPED]
    assert batch.driver_status.tolist() == [DS_NO_DATA, DS_NO_DATA, 0, DS_NO_DATA]
    assert batch.trip_reason.tolist() == [0, 0, TRIP_POSITION, 0]
    assert batch.mode.tolist() == [MODE_CLOSED_LOOP, MODE_CLOSED_LOOP, 0, MODE_CLOSED_LOOP]
    assert batch.armed.tolist() == [True, True, False, True]
    f = unpack_flags(FLAGS)
    assert (f.control, f.status, f.trip, f.mode, f.armed) == (
        F_CLAMPED,
        DS_NO_DATA,
        0,
        MODE_CLOSED_LOOP,
        True,
    )
    assert trip_name(TRIP_POSITION) == "position limit" and trip_name(99) == "trip 99"


def _body(**changes: Any) -> bytes:
    doc = msgpack.unpackb(encode_batch(ring_rows(10, 5)), raw=False)
    cols = changes.pop("columns_", None)
    if cols is not None:
        cols(doc["columns"])
    for key, value in changes.items():
        if value is ...:
            del doc[key]
        else:
            doc[key] = value
    return msgpack.packb(doc, use_bin_type=True)  # type: ignore[no-any-return]


def _drop(name: str) -> Callable[[dict[str, Any]], None]:
    return lambda c: c.pop(name)


@pytest.mark.parametrize(
    ("body", "match"),
    [
        (b"\xc1", "not a msgpack body"),
        (b"\x92\x01\x02", "expected a msgpack map"),
        (msgpack.packb({"v": 1, "seq0": 0, "n": 0, "columns": {}}) + b"x", "not a msgpack"),
        (_body(v=2), "version v=2"),
        (_body(v=True), "version v=True"),
        (_body(v=...), "version v=None"),
        (_body(seq0="0"), "'seq0' must be an integer"),
        (_body(n=-1), "'n' must be >= 0"),
        (_body(n=6), "has 40 bytes, expected 48"),
        (_body(columns=[1, 2]), "'columns' must be a map"),
        (_body(columns_=_drop("u_v")), r"missing columns \['u_v'\]"),
        (_body(columns_=lambda c: c.update(extra=b"")), r"unknown columns \['extra'\]"),
        (_body(columns_=lambda c: c.update(y_m=c["y_m"][:-1])), "'y_m' has 39 bytes"),
        (_body(columns_=lambda c: c.update(t_s="text")), "'t_s' is str, expected bytes"),
        (_body(seq0=11), "seq0=11 but the first seq is 10"),
    ],
)
def test_malformed_bodies_are_refused_with_a_reason(body: bytes, match: str) -> None:
    with pytest.raises(TelemetryError, match=match) as info:
        decode_batch(body)
    assert isinstance(info.value, RtctlError)


def test_encode_refuses_what_is_not_ring_rows() -> None:
    with pytest.raises(TelemetryError, match="shape"):
        encode_batch(np.zeros((3, TEL_SIZE - 1)))
    with pytest.raises(TelemetryError, match="no rows"):
        encode_batch(np.zeros((0, TEL_SIZE)))


def test_stats_and_event_messages() -> None:
    doc = decode_message("stats", encode_stats({**STATUS, "stats": STATS}, COUNTERS))
    assert isinstance(doc, dict)
    assert list(doc)[:2] == ["v", "state"] and doc["telemetry"] == COUNTERS  # as documented
    st = status_of(doc)
    assert st["mode"] == "closed_loop" and st["stats"]["missed"] == 12 and "v" not in st
    nested = {"v": 1, "status": STATUS, "stats": STATS}  # an older publisher's layout
    assert status_of(nested)["trip"]["reason"] == "none" and status_of(nested)["stats"] == STATS
    ev = decode_message("event", encode_event("trip", 42, {"reason": "overrun"}))
    assert isinstance(ev, dict) and ev["kind"] == "trip" and ev["tick"] == 42
    with pytest.raises(TelemetryError, match="'kind' must be a string"):
        decode_message("event", msgpack.packb({"v": 1, "tick": 1}))
    with pytest.raises(TelemetryError, match="unknown telemetry topic"):
        decode_message("bogus", b"")


def test_seq_tracker_counts_gaps_and_missing_rows() -> None:
    samples = SeqTracker(1)
    samples.update(np.arange(0, 10))
    samples.update(np.arange(10, 20))
    assert samples.gaps == 0
    samples.update(np.arange(30, 40))  # 20..29 lost
    assert (samples.gaps, samples.missed_rows) == (1, 10)
    samples.update(np.array([40, 41, 45]))  # a gap inside a batch (the ring dropped rows)
    assert (samples.gaps, samples.missed_rows) == (2, 13)
    samples.update(np.arange(0, 5))  # the daemon restarted
    assert (samples.gaps, samples.missed_rows) == (3, 13)
    decimated = SeqTracker()  # learns the decimation
    decimated.update(np.array([0]))
    decimated.update(np.array([20, 40]))
    decimated.update(np.array([100]))  # 60, 80 lost
    assert (decimated.stride, decimated.gaps, decimated.missed_rows) == (20, 1, 2)


def test_default_endpoints_follow_the_runtime_directory(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    for var in ("RTCTL_RUNTIME_DIR", "RUNTIME_DIRECTORY", "XDG_RUNTIME_DIR", "RTCTL_TELEMETRY"):
        monkeypatch.delenv(var, raising=False)
    assert default_endpoint("cmd") == f"ipc:///tmp/rtctl-{__import__('os').getuid()}/cmd.sock"
    monkeypatch.setenv("XDG_RUNTIME_DIR", "/run/user/1000")
    assert default_endpoint("telemetry") == "ipc:///run/user/1000/rtctl/telemetry.sock"
    monkeypatch.setenv("RUNTIME_DIRECTORY", "/run/rtctl")
    assert default_endpoint("cmd") == "ipc:///run/rtctl/cmd.sock"
    monkeypatch.setenv("RTCTL_RUNTIME_DIR", str(tmp_path))
    assert default_endpoint("telemetry") == f"ipc://{tmp_path}/telemetry.sock"
    assert telemetry_endpoint() == f"ipc://{tmp_path}/telemetry.sock"
    monkeypatch.setenv("RTCTL_TELEMETRY", "tcp://127.0.0.1:5556")
    assert telemetry_endpoint() == "tcp://127.0.0.1:5556"
    assert telemetry_endpoint("ipc:///x") == "ipc:///x"


# --- a real publisher -------------------------------------------------------------------


class FakePublisher:
    """The daemon's PUB socket, bound here and then used by one thread only."""

    def __init__(self, endpoint: str) -> None:
        self.ctx = zmq.Context()
        self.sock = self.ctx.socket(zmq.PUB)
        self.sock.linger = 0
        self.sock.bind(endpoint)
        self.endpoint: str = self.sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self.seen = threading.Event()  # the subscriber has received something
        self.stop = threading.Event()
        self.sent_batches = 0
        self.error: BaseException | None = None
        self._thread: threading.Thread | None = None

    def send(self, topic: str, body: bytes) -> None:
        self.sock.send_multipart([topic.encode(), body])

    def handshake(self) -> None:
        """Repeat a stats message until the subscriber has seen one (at most ~5 s)."""
        for _ in range(500):
            self.send("stats", encode_stats({**STATUS, "stats": STATS}, COUNTERS))
            if self.seen.wait(0.01):
                return
        raise AssertionError("the subscriber never received the handshake")

    def stream(self, batch_rows: int = 100, period_s: float = 0.005, decimation: int = 20) -> None:
        """Publish like the daemon, paced every ``period_s`` (at most ~20 s) until stopped."""
        seq = 0
        for i in range(4000):
            if i % 10 == 0:
                self.send("stats", encode_stats({**STATUS, "tick": seq, "stats": STATS}, COUNTERS))
            rows = ring_rows(seq, batch_rows)
            self.send("samples", encode_batch(rows))
            keep = rows[:, COLUMN_INDEX["seq"]].astype(np.int64) % decimation == 0
            if keep.any():
                self.send("decimated", encode_batch(rows[keep]))
            self.sent_batches += 1
            seq += batch_rows
            if self.stop.wait(period_s):
                return

    def start(self, script: Callable[[], None]) -> FakePublisher:
        def run() -> None:
            try:
                script()
            except BaseException as exc:
                self.error = exc

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self.stop.set()
        if self._thread is not None:
            self._thread.join(TIMEOUT_S)
            assert not self._thread.is_alive()
        self.sock.close()
        self.ctx.term()
        if self.error is not None:
            raise self.error


@pytest.fixture
def publisher(tmp_path: Path) -> Iterator[FakePublisher]:
    sock = tmp_path / "tel.sock"
    pub = FakePublisher(f"ipc://{sock}" if len(str(sock)) < 90 else "tcp://127.0.0.1:*")
    try:
        yield pub
    finally:
        pub.close()


def test_subscriber_receives_batches_and_counts_a_skipped_one(publisher: FakePublisher) -> None:
    n = 50

    def script() -> None:
        publisher.handshake()
        for k in range(6):
            if k != 3:  # batch 3 is lost on purpose
                publisher.send("samples", encode_batch(ring_rows(k * n, n)))
        publisher.send("event", encode_event("trip", 5 * n, {"reason": "overrun"}))

    with Subscriber(publisher.endpoint, ("samples", "stats", "event")) as sub:
        publisher.start(script)
        seq0s: list[int] = []
        while True:
            msg = sub.recv(TIMEOUT_S)
            assert msg is not None, "timed out"
            topic, body = msg
            if topic == "stats":
                publisher.seen.set()
            elif topic == "samples":
                assert isinstance(body, TelemetryBatch)
                seq0s.append(body.seq0)
            else:
                assert isinstance(body, dict) and body["kind"] == "trip"
                break
        assert seq0s == [0, 50, 100, 200, 250]
        assert (sub.gaps, sub.missed_rows, sub.gaps_in("samples")) == (1, n, 1)
        assert sub.rows["samples"] == 5 * n and sub.received["event"] == 1
        assert sub.recv(0.0) is None  # nothing else pending: a zero timeout returns at once


def test_subscriber_refuses_unknown_topics() -> None:
    with pytest.raises(TelemetryError, match="unknown telemetry topic"):
        Subscriber(None, ("samples", "nope"))


# --- record and load --------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".npz", ".h5"])
def test_record_writes_every_column_with_metadata(
    publisher: FakePublisher, tmp_path: Path, suffix: str
) -> None:
    h5py = pytest.importorskip("h5py") if suffix == ".h5" else None
    publisher.start(publisher.stream)
    path = tmp_path / f"run{suffix}"
    meta_in = {"config": {"loop": {"rate_hz": 20000.0}}, "note": "bench 3"}
    summary = record(publisher.endpoint, 0.4, path, metadata=meta_in)
    assert summary.path == path and path.is_file() and not summary.interrupted
    assert summary.rows == 100 * summary.batches > 0
    assert summary.gaps == 0 and summary.missed_rows == 0
    assert 0.35 < summary.duration_s < 2.0
    columns, meta = load_record(path)
    assert list(columns) == list(COLUMNS)
    seq = columns["seq"]
    assert seq.size == summary.rows and np.all(np.diff(seq) == 1)
    expected = ring_rows(int(seq[0]), seq.size)
    assert np.array_equal(columns["y_m"], expected[:, COLUMN_INDEX["y_m"]])
    assert np.array_equal(columns["flags"], expected[:, COLUMN_INDEX["flags"]].astype(np.int64))
    assert meta["config"] == meta_in["config"] and meta["note"] == "bench 3"
    assert meta["rows"] == summary.rows and meta["gaps"] == 0 and meta["topic"] == "samples"
    assert meta["units"]["u_v"] == "V" and meta["units"]["v_hat_m_s"] == "m/s"
    assert meta["trajectory"] == TRAJECTORY  # from the stats topic
    assert meta["start_time_utc"].endswith("+00:00")
    if h5py is not None:
        with h5py.File(path) as f:
            assert f["t_s"].attrs["unit"] == "s" and f.attrs["rows"] == summary.rows


def test_record_refuses_bad_paths_before_subscribing(tmp_path: Path) -> None:
    with pytest.raises(RecordError, match=r"run\.csv: unsupported record format '\.csv'"):
        record("ipc:///nonexistent", 1.0, tmp_path / "run.csv")
    with pytest.raises(RecordError, match="does not exist"):
        record("ipc:///nonexistent", 1.0, tmp_path / "no" / "run.npz")
    with pytest.raises(RecordError, match="expected a number > 0"):
        record("ipc:///nonexistent", math.nan, tmp_path / "run.npz")
    with pytest.raises(RecordError, match="cannot record topic 'stats'"):
        record("ipc:///nonexistent", 1.0, tmp_path / "run.npz", topic="stats")
    with pytest.raises(RecordError, match="no such file"):
        load_record(tmp_path / "missing.npz")


def test_record_without_a_daemon_says_so(tmp_path: Path) -> None:
    with pytest.raises(RecordError, match=r"no socket at .*absent\.sock"):
        record(f"ipc://{tmp_path}/absent.sock", 0.1, tmp_path / "run.npz")
    assert not (tmp_path / "run.npz").exists()


def test_write_and_load_round_trip(tmp_path: Path) -> None:
    cols = {"t_s": np.arange(3.0), "seq": np.arange(3)}
    path = write_record(tmp_path / "x.npz", cols, {"a": np.float64(1.5), "b": math.inf})
    back, meta = load_record(path)
    assert back["seq"].tolist() == [0, 1, 2] and meta == {"a": 1.5, "b": None}
    assert [p.name for p in tmp_path.iterdir()] == ["x.npz"]  # no partial file left


# --- plot -------------------------------------------------------------------------------


def _steady_columns() -> dict[str, np.ndarray]:
    rows = ring_rows(0, 2000)  # 0.1 s, 40 periods of 2500 rad/s
    return {name: rows[:, i] for i, name in enumerate(COLUMNS)}


def _assert_png(path: Path) -> None:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def test_plot_record_writes_a_png(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from rtctl.data.plot import PlotError, plot_record

    out = plot_record(_steady_columns(), tmp_path / "fig.png", meta={"trajectory": TRAJECTORY})
    _assert_png(out)
    out = plot_record(_steady_columns(), tmp_path / "bare.png")  # no trajectory: estimated
    _assert_png(out)
    with pytest.raises(PlotError, match=r"fig\.jpg"):
        plot_record(_steady_columns(), tmp_path / "fig.jpg")
    with pytest.raises(PlotError, match="lacks the columns"):
        plot_record({"t_s": np.arange(3.0)}, tmp_path / "f.png")


# --- CLI --------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rtctl")
    add_parsers(p.add_subparsers(dest="command", required=True))
    return p


def test_parsers_register_the_three_commands(tmp_path: Path) -> None:
    args = _parser().parse_args(["record", "--seconds", "2", "--out", str(tmp_path / "r.h5")])
    assert args.handler is cmd_record is HANDLERS["record"] and args.topic == "samples"
    args = _parser().parse_args(["plot", "in.npz"])
    assert args.handler is cmd_plot and args.out is None
    args = _parser().parse_args(["monitor", "--telemetry", "tcp://127.0.0.1:1"])
    assert args.handler is cmd_monitor and args.seconds is None
    with pytest.raises(SystemExit):
        _parser().parse_args(["monitor", "--seconds", "-1"])


def test_monitor_prints_one_line_per_refresh(
    publisher: FakePublisher, capsys: pytest.CaptureFixture[str]
) -> None:
    publisher.start(publisher.stream)
    args = _parser().parse_args(["monitor", "--telemetry", publisher.endpoint, "--seconds", "1"])
    assert args.handler(args) == 0
    lines = capsys.readouterr().out.splitlines()
    assert 2 <= len(lines) <= 6 and "\x1b" not in "".join(lines)
    last = lines[-1]
    for part in (
        "state=running",
        "mode=closed_loop",
        "armed=yes",
        "trip=none",
        "late_p99=44.8us",
        "missed=12",
        "skipped=3",
        "gaps=0",
    ):
        assert part in last, (part, last)
    # The error is 40 nm sin(3 w t) on a 20 um sine: at most 40 nm, 0.2 %.
    peak = re.search(r"err_peak=([0-9.]+)nm/([0-9.]+)%", last)
    assert peak is not None, last
    assert 30.0 < float(peak[1]) <= 40.0 and float(peak[2]) == pytest.approx(
        float(peak[1]) / 200, rel=0.01
    )
    assert re.search(r"u_peak=(2\.9\d|3\.00)V", last), last


def test_monitor_redraws_a_terminal(publisher: FakePublisher) -> None:
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    publisher.start(publisher.stream)
    out = Tty()
    assert monitor(publisher.endpoint, 0.6, out) == 0
    screens = out.getvalue().split("\x1b[H\x1b[2J")[1:]
    assert screens and "lateness p99 44.8 us" in screens[-1] and "mode closed_loop" in screens[-1]


def test_record_and_plot_commands(
    publisher: FakePublisher, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    publisher.start(publisher.stream)
    path = tmp_path / "run.npz"
    p = _parser()
    args = p.parse_args(
        ["record", "--telemetry", publisher.endpoint, "--seconds", "0.3", "--out", str(path)]
    )
    assert args.handler(args) == 0
    out = capsys.readouterr().out
    assert out.startswith("rtctl record: ") and "gaps 0" in out and str(path) in out
    _, meta = load_record(path)
    assert meta["command"] == "rtctl record" and meta["rows"] > 0
    pytest.importorskip("matplotlib")
    args = p.parse_args(["plot", str(path)])
    assert args.handler(args) == 0
    assert f"wrote {path.with_suffix('.png')}" in capsys.readouterr().out
    _assert_png(path.with_suffix(".png"))


def test_monitor_ends_cleanly_on_ctrl_c(tmp_path: Path) -> None:
    class Interrupted(io.StringIO):
        def write(self, s: str) -> int:
            raise KeyboardInterrupt  # what Ctrl-C raises at the first refresh

    assert monitor(f"ipc://{tmp_path}/absent.sock", None, Interrupted(), refresh_s=0.05) == 0
