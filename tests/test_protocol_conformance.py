"""docs/protocol.md stands alone: a client written from its tables only (raw pyzmq and
msgpack, nothing of rtctl's protocol code) talks to a real daemon, and what the document
says is what the daemon sends.

The tables are parsed out of the document here; each is compared twice: with the
reference codes (rtctl.protocol.codes, rtctl.schema), so the document cannot drift from
the source, and with the daemon's own replies and telemetry, so it cannot drift from the
wire.
"""

from __future__ import annotations

import itertools
import re
import socket
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import msgpack
import pytest
import zmq
from support import LENIENT_TOML, READY_TIMEOUT_S, REPO, serve

from rtctl.config import ControllerConfig
from rtctl.protocol import codes
from rtctl.schema import describe
from rtctl.trajectory import Trajectory, VoltageWave

DOC = (REPO / "docs" / "protocol.md").read_text()
CONFIG = (
    LENIENT_TOML
    + """
[service]
start_mode = "closed_loop"
start_armed = true

[trajectory]
kind = "hold"
offset_um = 0.0
"""
)
TIMEOUT_MS = 5000


# -- the document's tables ----------------------------------------------------------------
def section(heading: str) -> str:
    """The text under a ``##``/``###`` heading, up to the next heading."""
    m = re.search(rf"^#+ {re.escape(heading)}\n(.*?)(?=^#+ |\Z)", DOC, re.MULTILINE | re.DOTALL)
    assert m is not None, f"docs/protocol.md has no section {heading!r}"
    return m[1]


def tables(heading: str) -> list[tuple[list[str], list[list[str]]]]:
    """Every Markdown table in a section: (header cells, rows of cells)."""
    found: list[tuple[list[str], list[list[str]]]] = []
    lines: list[list[str]] = []
    for line in [*section(heading).splitlines(), ""]:
        if line.startswith("|"):
            lines.append([c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]])
        elif lines:
            found.append((lines[0], lines[2:]))  # lines[1] is the rule
            lines = []
    return found


def table(heading: str, header_start: str, index: int = 0) -> list[list[str]]:
    """The ``index``-th table in ``heading`` whose header's first cell is ``header_start``."""
    matching = [rows for header, rows in tables(heading) if header[0] == header_start]
    assert len(matching) > index, f"{heading!r}: no table {index} headed {header_start!r}"
    return matching[index]


def names(cell: str) -> str:
    """The name in a table cell: ``sine`` of `` `sine` ``."""
    return cell.strip("`")


def braced_keys(cell: str) -> set[str]:
    """The quoted keys of a ``{"a", "b"}`` cell."""
    m = re.search(r"\{([^}]*)\}", cell)
    return set(re.findall(r'"(\w+)"', m[1])) if m else set()


# -- an independent client ------------------------------------------------------------------
@dataclass
class Daemon:
    proc: subprocess.Popen[str]
    cmd: str
    telemetry: str


@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory, margin_kernels: None) -> Iterator[Daemon]:
    tmp = tmp_path_factory.mktemp("conformance")
    proc, notify = serve(tmp, CONFIG)
    try:
        _wait_ready(notify, proc)
        run = tmp / "run"
        yield Daemon(proc, f"ipc://{run}/cmd.sock", f"ipc://{run}/telemetry.sock")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
        notify.close()


def _wait_ready(notify: socket.socket, proc: subprocess.Popen[str]) -> None:
    notify.settimeout(READY_TIMEOUT_S)
    while True:
        try:
            data = notify.recv(4096).decode()
        except TimeoutError:
            proc.kill()
            pytest.fail(f"no READY=1: {proc.communicate(timeout=10)}")
        if "READY=1" in data.splitlines():
            return


class RawClient:
    """A DEALER socket speaking the documented envelope; nothing else."""

    def __init__(self, endpoint: str) -> None:
        self.sock = zmq.Context.instance().socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.connect(endpoint)
        self.ids = itertools.count(1000)

    def raw(self, body: bytes) -> dict[str, Any]:
        self.sock.send_multipart([b"", body])
        assert self.sock.poll(TIMEOUT_MS), "no reply"
        reply: dict[str, Any] = msgpack.unpackb(self.sock.recv_multipart()[-1], raw=False)
        return reply

    def request(self, cmd: str, args: dict[str, Any] | None = None, **env: Any) -> dict[str, Any]:
        req = {"v": 1, "id": next(self.ids), "cmd": cmd, "args": args or {}, **env}
        return self.raw(msgpack.packb(req, use_bin_type=True))

    def result(self, cmd: str, args: dict[str, Any] | None = None) -> dict[str, Any]:
        reply = self.request(cmd, args)
        assert reply["ok"], reply
        result: dict[str, Any] = reply["result"]
        return result


@pytest.fixture(scope="module")
def client(daemon: Daemon) -> Iterator[RawClient]:
    c = RawClient(daemon.cmd)
    yield c
    c.sock.close(linger=0)


# -- codes: the document against the reference ---------------------------------------------
def test_mode_table_is_the_codes() -> None:
    rows = table("Modes", "code")
    assert {int(r[0]): names(r[1]) for r in rows} == {m.value: m.wire for m in codes.Mode}


def test_trip_table_is_the_codes() -> None:
    rows = table("Trip reasons", "index")
    assert [(int(r[0]), names(r[1])) for r in rows] == list(enumerate(codes.TRIP_NAMES))


def test_flag_and_driver_status_tables_are_the_codes() -> None:
    flags = table("The flags word", "bit value")
    assert {int(r[0]): names(r[1]) for r in flags} == {int(f): str(f.name) for f in codes.Flag}
    status = table("The flags word", "code")
    assert {int(r[0]): names(r[1]) for r in status} == {s.value: s.wire for s in codes.DriverStatus}


def test_flags_word_bits_are_where_the_document_says() -> None:
    bits = {r[1]: r[0] for r in table("The flags word", "bits")}
    word = codes.pack_flags(0x0F, 4, 9, 2, True)
    for field, value in [
        ("control flags", 0x0F),
        ("driver status", 4),
        ("trip reason", 9),
        ("mode", 2),
        ("armed", 1),
    ]:
        lo, _, hi = bits[field].partition("-")
        width = int(hi or lo) - int(lo) + 1
        assert (word >> int(lo)) & ((1 << width) - 1) == value, field


def _field_table(heading: str, index: int = 0) -> dict[str, list[str]]:
    return {names(r[0]): r for r in table(heading, "field", index)}


@pytest.mark.parametrize(
    ("heading", "cls"),
    [
        ("Trajectories (`set_trajectory`)", Trajectory),
        ("Voltage waves (`set_voltage`)", VoltageWave),
        ("Gains (`set_gains`)", ControllerConfig),
    ],
)
def test_field_tables_give_every_field_and_its_range(heading: str, cls: type) -> None:
    documented = {name: row[1] for name, row in _field_table(heading).items()}
    assert documented == {name: allowed for name, allowed, _ in describe(cls)}


def test_column_table_is_the_wire_columns() -> None:
    rows = table("Columns", "column")
    assert [names(r[0]) for r in rows] == list(codes.COLUMNS)
    ints = {names(r[0]) for r in rows if r[1] == "`<i8`"}
    assert ints == codes.INT_COLUMNS


# -- the document against the daemon ---------------------------------------------------------
@pytest.mark.slow  # a real daemon
def test_the_id_is_echoed_and_nil_when_unreadable(client: RawClient) -> None:
    ok = client.raw(msgpack.packb({"v": 1, "id": 424242, "cmd": "ping"}))
    assert (ok["id"], ok["ok"], ok["result"]["pong"], ok["result"]["protocol"]) == (
        424242,
        True,
        True,
        1,
    )
    refused = client.raw(msgpack.packb({"v": 1, "id": 77, "cmd": "nope"}))
    assert (refused["id"], refused["ok"], refused["error"]["code"]) == (
        77,
        False,
        "unknown_command",
    )
    assert client.raw(b"\xc1 not msgpack")["id"] is None
    assert client.raw(msgpack.packb({"v": 1, "id": "7", "cmd": "ping"}))["id"] is None


# One bad request per documented error code: (request body, field the reply names).
def _bad_requests() -> dict[str, tuple[bytes, str | None]]:
    def req(**body: Any) -> bytes:
        return msgpack.packb({"v": 1, "id": 5, **body}, use_bin_type=True)

    many = [{"amplitude_um": 1.0}] * 17
    return {
        "bad_message": (req(cmd="ping", extra=1), "extra"),
        "bad_version": (msgpack.packb({"v": True, "id": 5, "cmd": "ping"}), "v"),
        "unknown_command": (req(cmd="levitate"), "cmd"),
        "bad_field": (
            req(cmd="set_trajectory", args={"kind": "sine", "amplitude_um": -1.0}),
            "trajectory.amplitude_um",
        ),
        "too_large": (
            req(cmd="set_trajectory", args={"kind": "multisine", "components": many}),
            "trajectory.components",
        ),
    }


# The codes no request from outside can provoke on a healthy daemon, and why.
UNPROVOKABLE = {
    "not_applied": "needs a loop that is not running",
    "internal": "needs a server bug",
}


@pytest.mark.slow  # a real daemon
def test_every_documented_error_code_is_what_the_daemon_sends(client: RawClient) -> None:
    documented = {names(r[0]) for r in table("Error codes", "code")}
    bad = _bad_requests()
    assert documented == set(bad) | set(UNPROVOKABLE)
    for code, (body, field) in bad.items():
        error = client.raw(body)["error"]
        assert (error["code"], error["field"]) == (code, field), error


@pytest.mark.slow  # a real daemon
def test_status_fields_are_the_documented_ones(client: RawClient) -> None:
    status = client.result("status")
    assert set(status) == set(_field_table("The status reply"))
    assert set(status["stats"]) == set(_field_table("The status reply", 1))
    rows = _field_table("The status reply")
    assert set(status["trip"]) == braced_keys(rows["trip"][2])
    assert set(status["param"]) == braced_keys(rows["param"][2])
    assert set(status["trajectory"]) == {
        n.split("[")[0] for n in _field_table("Trajectories (`set_trajectory`)")
    }
    assert set(status["gains"]) == {n.split(".")[0] for n in _field_table("Gains (`set_gains`)")}
    assert status["mode"] in {names(r[1]) for r in table("Modes", "code")}
    assert status["trip"]["reason"] in {names(r[1]) for r in table("Trip reasons", "index")}


def _ranges(heading: str) -> Iterator[tuple[str, float]]:
    """(field, a value just below its documented range) for every numeric field."""
    for name, row in _field_table(heading).items():
        m = re.fullmatch(r"a finite number in ([\[(])(\S+), (\S+)([\])])( .*)?", row[1])
        if m is None:
            continue
        lo = float(m[2])
        below = lo - 1.0 - 1e-3 * abs(lo) if m[1] == "[" else lo - 1e-9  # [lo: lo itself is in
        yield name, below


@pytest.mark.slow  # a real daemon
def test_every_trajectory_range_is_enforced_at_its_lower_edge(client: RawClient) -> None:
    checked = 0
    for name, value in _ranges("Trajectories (`set_trajectory`)"):
        if name.startswith("components[]."):
            args = {"kind": "multisine", "components": [{name.split(".")[1]: value}]}
            field = f"trajectory.components[0].{name.split('.')[1]}"
        else:
            args, field = {"kind": "sine", name: value}, f"trajectory.{name}"
        error = client.request("set_trajectory", args)["error"]
        assert (error["code"], error["field"]) == ("bad_field", field), (name, error)
        checked += 1
    assert checked >= 10


@pytest.mark.slow  # a real daemon
def test_every_voltage_range_is_enforced(client: RawClient) -> None:
    for name, value in _ranges("Voltage waves (`set_voltage`)"):
        error = client.request("set_voltage", {"kind": "sine", name: value})["error"]
        assert (error["code"], error["field"]) == ("bad_field", f"voltage.{name}"), error


@pytest.mark.slow  # a real daemon
def test_the_excursion_envelope(client: RawClient) -> None:
    # 100 and 40 um are each within their field's range; their sum, the peak, is beyond
    # the 130 um default position limit: refused by the envelope, not by a field range.
    args = {"kind": "sine", "amplitude_um": 100.0, "offset_um": 40.0}
    error = client.request("set_trajectory", args)["error"]
    assert error["code"] == "bad_field" and error["field"] == "trajectory.amplitude_um", error
    assert "peak excursion 140 um" in error["message"]


def _subscriber(endpoint: str, *topics: bytes) -> zmq.Socket[bytes]:
    sock: zmq.Socket[bytes] = zmq.Context.instance().socket(zmq.SUB)
    sock.setsockopt(zmq.LINGER, 0)
    for topic in topics:
        sock.setsockopt(zmq.SUBSCRIBE, topic)
    sock.connect(endpoint)
    return sock


def _next(sock: zmq.Socket[bytes], topic: bytes) -> dict[str, Any]:
    for _ in range(1000):
        assert sock.poll(TIMEOUT_MS), f"no {topic!r} message"
        got, body = sock.recv_multipart()
        if got == topic:
            doc: dict[str, Any] = msgpack.unpackb(body, raw=False)
            return doc
    raise AssertionError(f"no {topic!r} message among 1000")


def _int64_le(column: bytes, n: int) -> list[int]:
    """A ``<i8`` column, as the document says it travels."""
    assert len(column) == 8 * n
    return [int.from_bytes(column[8 * i : 8 * i + 8], "little", signed=True) for i in range(n)]


@pytest.mark.slow  # a real daemon
def test_telemetry_flags_decode_the_documented_way(daemon: Daemon, client: RawClient) -> None:
    sock = _subscriber(daemon.telemetry, b"samples", b"stats")
    try:
        stats = _next(sock, b"stats")
        assert set(stats) == {"v", "telemetry"} | set(_field_table("The status reply"))
        assert set(stats["telemetry"]) == {"published_rows", "dropped_messages", "ring_dropped"}
        body = _next(sock, b"samples")
        assert set(body["columns"]) == {names(r[0]) for r in table("Columns", "column")}
        n = body["n"]
        flags = [
            int.from_bytes(body["columns"]["flags"][8 * i : 8 * i + 8], "little") for i in range(n)
        ]
        seq = [
            int.from_bytes(body["columns"]["seq"][8 * i : 8 * i + 8], "little") for i in range(n)
        ]
    finally:
        sock.close(linger=0)
    assert seq[0] == body["seq0"] and seq == list(range(seq[0], seq[0] + n))
    status = client.result("status")
    mode_codes = {names(r[1]): int(r[0]) for r in table("Modes", "code")}
    for f in flags:  # the daemon runs untouched: closed loop, armed, untripped
        assert (f >> 24) & 0x3 == mode_codes[status["mode"]] == 2
        assert (f >> 26) & 1 == int(status["armed"]) == 1
        assert (f >> 16) & 0xFF == 0
        assert (f >> 8) & 0xFF in {int(r[0]) for r in table("The flags word", "code")}
        assert f & 0xFF & ~0x0F == 0 and f >> 27 == 0


@pytest.mark.slow  # a real daemon
def test_events_carry_the_documented_detail(daemon: Daemon, client: RawClient) -> None:
    documented = {names(r[0]): braced_keys(r[1]) for r in table("Events", "kind")}
    sock = _subscriber(daemon.telemetry, b"event")
    try:
        # the subscription is complete once a message can pass: drive changes until one does
        seen: dict[str, dict[str, Any]] = {}
        for _ in range(50):
            client.result("disarm")
            client.result("arm")
            while sock.poll(200):
                _, body = sock.recv_multipart()
                ev = msgpack.unpackb(body, raw=False)
                seen.setdefault(ev["kind"], ev)
            if "armed" in seen:
                break
    finally:
        sock.close(linger=0)
    ev = seen["armed"]
    assert set(ev) == {"v", "kind", "tick", "detail"} and isinstance(ev["tick"], int)
    assert set(ev["detail"]) == documented["armed"]
    assert set(documented) == {
        "trip",
        "trip_cleared",
        "mode",
        "armed",
        "overrun_burst",
        "telemetry_dropped",
        "events_dropped",
    }


@pytest.mark.slow  # a real daemon
def test_ping_result_is_documented(client: RawClient) -> None:
    row = next(r for r in table("Commands", "cmd") if names(r[0]) == "ping")
    assert set(client.result("ping")) == braced_keys(row[2])
