"""The one protocol codec (rtctl.protocol.codec) and the wire codes (rtctl.protocol.codes):
every body it builds is the documented map, byte for byte; both channels refuse another
version with their own error; the client and the daemon's command server speak the same
bytes; and the flags word the compiled loop writes unpacks into what the loop did.

The loop tests share one engine on the simulated plant (starting one compiles its loop);
every wait is on the loop's tick or parameter counters, or a socket poll, with a timeout.
"""

from __future__ import annotations

import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zmq
from support import LENIENT, NO_RT

from drivers.sim import SimDriver
from rtctl import __version__
from rtctl.client import Client
from rtctl.config import RtctlConfig, ServiceConfig
from rtctl.engine.engine import Engine
from rtctl.errors import CommandError, TelemetryError
from rtctl.kernels import layout
from rtctl.physics.reference import Trajectory
from rtctl.protocol import codec, codes
from rtctl.protocol.telemetry import decode_batch, decode_message, encode_batch, status_of
from rtctl.schema import build, describe, replace
from rtctl.service.commands import CommandHandler, decode_request, status_dict
from rtctl.service.server import CommandServer, TelemetryPublisher

TIMEOUT_S = 5.0
HOLD = Trajectory(kind="hold", offset_um=0.0)


def _doc(body: bytes) -> Any:
    return msgpack.unpackb(body, raw=False)


# --- builders ---------------------------------------------------------------------------


def test_every_builder_writes_the_documented_map_in_wire_order() -> None:
    cases = [
        (
            codec.encode_request(3, "set_mode", {"mode": "off"}),
            {"v": 1, "id": 3, "cmd": "set_mode", "args": {"mode": "off"}},
        ),
        (
            codec.encode_ok(3, 120, {"mode": "off"}),
            {"v": 1, "id": 3, "ok": True, "tick": 120, "result": {"mode": "off"}},
        ),
        (
            codec.encode_error(None, "too_large", "2000000 bytes", None),
            {
                "v": 1,
                "id": None,
                "ok": False,
                "error": {"code": "too_large", "field": None, "message": "2000000 bytes"},
            },
        ),
        (
            codec.encode_event("mode", 9, {"mode": "open_loop"}),
            {"v": 1, "kind": "mode", "tick": 9, "detail": {"mode": "open_loop"}},
        ),
        (
            codec.encode_event("trip_cleared", 10),
            {"v": 1, "kind": "trip_cleared", "tick": 10, "detail": {}},
        ),
        (
            codec.encode_stats({"state": "running", "stats": {"missed": 0}}, {"ring_dropped": 0}),
            {"v": 1, "state": "running", "stats": {"missed": 0}, "telemetry": {"ring_dropped": 0}},
        ),
    ]
    for body, expected in cases:
        # The same bytes as the documented map packed by msgpack itself: same keys, same
        # order, same types (an int tick stays an int, None stays nil).
        assert body == msgpack.packb(expected, use_bin_type=True)
        assert list(_doc(body)) == list(expected)


def test_the_decoders_take_back_what_the_builders_wrote() -> None:
    req = codec.encode_request(None, "set_trajectory", {"kind": "hold", "offset_um": 5.0})
    assert decode_request(req) == {
        "v": 1,
        "id": None,
        "cmd": "set_trajectory",
        "args": {"kind": "hold", "offset_um": 5.0},
    }
    ev = codec.decode_event(codec.encode_event("trip", 42, {"reason": "NaN sample"}))
    assert ev == {"v": 1, "kind": "trip", "tick": 42, "detail": {"reason": "NaN sample"}}
    assert decode_message("event", codec.encode_event("armed", 1, {"armed": True}))["tick"] == 1
    status = {"state": "tripped", "trip": {"reason": "overrun"}, "stats": {"missed": 3}}
    stats = decode_message("stats", codec.encode_stats(status, {"published_rows": 7}))
    assert isinstance(stats, dict)
    assert status_of(stats) == {**status, "telemetry": {"published_rows": 7}}
    # Bytes stay bytes (msgpack bin), text stays text: the telemetry columns rely on it.
    assert codec.unpack(codec.pack({"b": b"\x00\x01", "s": "x"})) == {"b": b"\x00\x01", "s": "x"}


@pytest.mark.parametrize(
    ("v", "shown"), [(2, "2"), (0, "0"), (True, "True"), (1.0, "1.0"), ("1", "'1'"), (None, "None")]
)
def test_another_version_is_refused_with_each_channels_error(v: Any, shown: str) -> None:
    with pytest.raises(CommandError) as cmd:
        codec.check_version({"v": v}, "command")
    assert (cmd.value.code, cmd.value.field) == ("bad_version", "v")
    assert cmd.value.message == f"v={shown}: allowed the integer 1"
    what = "telemetry 'stats' message"
    with pytest.raises(TelemetryError) as tel:
        codec.check_version({"v": v}, "telemetry", what)
    assert str(tel.value) == f"{what}: protocol version v={shown}, this client speaks v=1"
    body = msgpack.packb({"v": v, "kind": "mode", "tick": 1})
    with pytest.raises(TelemetryError, match=r"'event' message: protocol version v="):
        decode_message("event", body)
    codec.check_version({"v": codes.PROTOCOL_VERSION}, "command")  # the one version passes


def test_a_garbage_telemetry_body_is_refused_with_a_reason() -> None:
    with pytest.raises(TelemetryError, match="expected bytes, got str"):
        codec.decode_map("x", "m")  # type: ignore[arg-type]
    with pytest.raises(TelemetryError, match="not a msgpack body"):
        codec.decode_map(b"\xc1", "m")
    with pytest.raises(TelemetryError, match="expected a msgpack map, got list"):
        codec.decode_map(msgpack.packb([1]), "m")
    with pytest.raises(TelemetryError, match="'tick' must be an integer, got True"):
        codec.decode_event(msgpack.packb({"v": 1, "kind": "mode", "tick": True}))
    with pytest.raises(TelemetryError, match="'detail' must be a map"):
        codec.decode_event(msgpack.packb({"v": 1, "kind": "mode", "tick": 1, "detail": 3}))


def test_the_codec_loads_neither_numpy_nor_numba() -> None:
    code = (
        "import sys, rtctl.protocol.codec, rtctl.client; "
        "bad = [m for m in ('numpy', 'numba') if m in sys.modules]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


# --- the codes --------------------------------------------------------------------------


def test_the_codes_are_the_kernels_constants_and_the_documented_layout() -> None:
    assert [(m.wire, int(m)) for m in codes.Mode] == [
        ("off", 0),
        ("open_loop", 1),
        ("closed_loop", 2),
    ]
    assert codes.MODE_NAMES == ("off", "open_loop", "closed_loop")
    allowed = next(a for name, a, _ in describe(ServiceConfig) if name == "start_mode")
    assert allowed == f"one of {', '.join(map(repr, codes.MODE_NAMES))}"  # [service] start_mode
    assert [codes.mode_code(n) for n in codes.MODE_NAMES] == list(codes.Mode)
    with pytest.raises(ValueError, match="off, open_loop, closed_loop"):
        codes.mode_code("warp")
    assert [t.wire for t in codes.Trip] == list(layout.TRIP_NAMES)
    for name, index in codes.COLUMN_INDEX.items():  # every TEL_* of the ring row, once
        assert codes.COLUMNS[index] == name
    assert sorted(codes.COLUMN_INDEX.values()) == list(range(layout.TEL_SIZE))
    assert codes.COLUMN_INDEX["flags"] == layout.TEL_FLAGS
    assert codes.COLUMN_INDEX["seq"] == layout.TEL_SEQ
    # docs/protocol.md: F_* bits 0-7, driver status 8-15, trip 16-23, mode 24-25, armed 26.
    word = codes.pack_flags(codes.Flag.SLEWED, 0xAB, 0xCD, 3, True)
    assert word == int(codes.Flag.SLEWED) | 0xAB << 8 | 0xCD << 16 | 3 << 24 | 1 << 26
    assert codes.unpack_flags(word) == (int(codes.Flag.SLEWED), 0xAB, 0xCD, 3, True)
    assert codes.FLAGS_LAYOUT == (
        "F_* 0-7, driver status 8-15, trip reason 16-23, mode 24-25, armed 26"
    )
    column = np.array([word, 0], dtype=np.int64)  # the accessors take a column too
    assert codes.flags_trip(column).tolist() == [0xCD, 0]
    assert codes.flags_armed(column).tolist() == [1, 0]


def test_the_documented_tables_match_the_codes() -> None:
    """docs/protocol.md's mode, trip and flags-word tables are the codes' values."""
    doc = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    for trip in codes.Trip:
        assert f"| {int(trip)} | `{trip.wire}` |" in doc, trip
    for mode in codes.Mode:
        assert f"| {int(mode)} | `{mode.wire}` |" in doc, mode
    # The flags word's table: | bits | field | values |, one row a field.
    table = {
        cells[0]: cells[1:]
        for line in doc.splitlines()
        if line.startswith("| ")
        for cells in [[c.strip() for c in line.strip("|").split("|")]]
    }
    fields = [
        ("control flags", 0, layout.FW_BYTE_MASK),
        ("driver status", layout.FW_STATUS_SHIFT, layout.FW_BYTE_MASK),
        ("trip reason", layout.FW_TRIP_SHIFT, layout.FW_BYTE_MASK),
        ("mode", layout.FW_MODE_SHIFT, layout.FW_MODE_MASK),
        ("armed", layout.FW_ARMED_SHIFT, 1),
    ]
    for name, shift, mask in fields:
        top = shift + mask.bit_length() - 1
        assert table[f"{shift}-{top}" if top > shift else f"{shift}"][0] == name
    for flag in codes.Flag:
        assert f"{int(flag)} {flag.name.lower().replace('_', ' ')}" in table["0-7"][1], flag
    for status in codes.DriverStatus:
        assert f"{int(status)} {status.wire}" in table["8-15"][1], status


# --- on a running loop ------------------------------------------------------------------


@pytest.fixture(scope="module")
def engine() -> Iterator[Engine]:
    cfg = replace(RtctlConfig(), LENIENT)
    eng = Engine(cfg, SimDriver.from_config(cfg), HOLD, NO_RT, mode="off", armed=False)
    eng.start()
    yield eng
    eng.stop()


@pytest.fixture(scope="module")
def client(engine: Engine, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Client]:
    """A Client talking to the daemon's own CommandServer on the shared engine."""
    endpoint = f"ipc://{tmp_path_factory.mktemp('codec')}/cmd.sock"
    svc = build(ServiceConfig, {"command_endpoint": endpoint}, "service")
    ctx = zmq.Context()
    server = CommandServer(ctx, engine, endpoint, svc)
    server.start()
    with Client(endpoint, timeout_s=TIMEOUT_S) as c:
        yield c
    server.stop()
    ctx.term()
    assert server.error is None


def _rows_after(engine: Engine, tick: int, n: int = 40) -> np.ndarray:
    """The ring rows of ticks tick..tick+n (the ring is drained first by the caller)."""
    assert engine.wait_for("tick", tick + n, TIMEOUT_S), "the loop stopped ticking"
    rows = engine.ring.drain()
    return rows[rows[:, layout.TEL_SEQ] >= tick]


def test_the_flags_the_compiled_loop_writes_unpack_into_what_it_did(
    engine: Engine, client: Client
) -> None:
    drv = engine.driver
    assert isinstance(drv, SimDriver)
    for mode, armed in [
        (codes.Mode.OPEN_LOOP, True),
        (codes.Mode.CLOSED_LOOP, False),
        (codes.Mode.CLOSED_LOOP, True),
        (codes.Mode.OFF, True),
    ]:
        client.set_mode(mode)
        (client.arm if armed else client.disarm)()
        engine.ring.drain()
        rows = _rows_after(engine, int(client.last_tick or 0) + 1)
        assert rows.shape[0] > 0
        batch = decode_batch(encode_batch(rows))  # the way a subscriber reads them
        assert set(batch.mode.tolist()) == {mode}, mode
        assert set(batch.armed.tolist()) == {armed}
        assert set(batch.trip_reason.tolist()) == {codes.Trip.NONE}
        assert set(batch.driver_status.tolist()) <= {int(s) for s in codes.DriverStatus}
        assert not np.any(batch.control_flags & ~int(sum(codes.Flag)))
        last = codes.unpack_flags(int(batch.flags[-1]))
        st = client.status()
        assert (codes.mode_name(last.mode), last.armed) == (st["mode"], st["armed"])
    # A NaN sample trips the loop: from the tick the status names, the flags carry it.
    client.set_mode(codes.Mode.CLOSED_LOOP)
    at = engine.status().tick + 20
    drv.inject("nan", at, 1)
    engine.ring.drain()
    rows = _rows_after(engine, at - 10, 60)
    st = client.status()
    assert st["trip"]["reason"] == codes.Trip.NAN.wire == "NaN sample"
    trips = codes.flags_trip(rows[:, layout.TEL_FLAGS].astype(np.int64))
    tripped = rows[:, layout.TEL_SEQ] >= st["trip"]["tick"]
    assert tripped.any() and not tripped.all()
    assert set(trips[tripped].tolist()) == {codes.Trip.NAN}
    assert set(trips[~tripped].tolist()) == {codes.Trip.NONE}
    client.clear_trip()
    engine.ring.drain()
    rows = _rows_after(engine, int(client.last_tick or 0) + 1)
    assert set(codes.flags_trip(rows[:, layout.TEL_FLAGS].astype(np.int64)).tolist()) == {0}


def test_the_client_and_the_server_speak_the_same_bytes(engine: Engine, tmp_path: Path) -> None:
    """What the Client sends is encode_request's bytes, which the handler decodes; what the
    handler answers is encode_ok's bytes, which the Client takes."""
    endpoint = f"ipc://{tmp_path}/cmd.sock"
    handler = CommandHandler(engine, 1 << 20)
    seen: list[bytes] = []
    replies: list[bytes] = []
    ctx = zmq.Context()
    router = ctx.socket(zmq.ROUTER)
    router.linger = 0
    router.bind(endpoint)

    def serve() -> None:
        if router.poll(int(TIMEOUT_S * 1000)):
            frames = router.recv_multipart()
            seen.append(frames[-1])
            replies.append(handler.handle(frames[-1]))
            router.send_multipart([*frames[:-1], replies[-1]])

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        with Client(endpoint, timeout_s=TIMEOUT_S) as c:
            result = c.call("ping")
    finally:
        thread.join(TIMEOUT_S)
        router.close()
        ctx.term()
    assert seen == [codec.encode_request(1, "ping", {})]
    assert decode_request(seen[0]) == {"v": 1, "id": 1, "cmd": "ping", "args": {}}
    assert result == {"pong": True, "protocol": codes.PROTOCOL_VERSION, "version": __version__}
    assert replies == [codec.encode_ok(1, None, result)]


def test_the_publisher_builds_its_stats_with_the_codec(engine: Engine, tmp_path: Path) -> None:
    endpoint = f"ipc://{tmp_path}/tel.sock"
    svc = build(ServiceConfig, {"telemetry_endpoint": endpoint}, "service")
    ctx = zmq.Context()
    publisher = TelemetryPublisher(ctx, engine, endpoint, svc)
    try:
        body = publisher.stats_body()
    finally:
        publisher.sock.close()
        ctx.term()
    doc = decode_message("stats", body)
    assert isinstance(doc, dict)
    assert list(doc) == ["v", *status_dict(engine), "telemetry"]
    assert doc["telemetry"] == {
        "published_rows": 0,
        "dropped_messages": 0,
        "ring_dropped": engine.ring.overflow,  # nothing drains the ring between the tests
    }
    assert status_of(doc)["mode"] in codes.MODE_NAMES
