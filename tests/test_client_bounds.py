"""Bounded clients (issue 11 item 7): the client library and the CLI check the documented
limits before sending, never re-send or wait forever, and name the bad line of a
waveform file. A fake ROUTER server in a thread stands in for the daemon."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zmq

from rtctl.cli import main
from rtctl.client import Client
from rtctl.errors import CommandError, ConfigError, ServiceUnavailableError
from rtctl.kernels.layout import R_MAX_COMPONENTS, R_WAVE_MAX

Replier = Callable[[dict[str, Any]], list[dict[str, Any]]]


class FakeDaemon:
    """A ROUTER that answers each request with what ``reply`` returns (maybe nothing)."""

    def __init__(self, endpoint: str, reply: Replier) -> None:
        self.endpoint = endpoint
        self.reply = reply
        self.requests: list[dict[str, Any]] = []
        self.envelopes: list[list[bytes]] = []
        self._stop = threading.Event()
        self._sock: zmq.Socket[bytes] = zmq.Context.instance().socket(zmq.ROUTER)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.bind(endpoint)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self._sock.poll(20):
                continue
            frames = self._sock.recv_multipart()
            req = msgpack.unpackb(frames[-1], raw=False)
            self.requests.append(req)
            self.envelopes.append(frames[:-1])
            for body in self.reply(req):
                to = body.pop("_to", frames[:-1])  # "_to": answer an earlier request
                self._sock.send_multipart([*to, msgpack.packb(body)])

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self._sock.close(linger=0)


@pytest.fixture
def endpoint(tmp_path: Path) -> str:
    return f"ipc://{tmp_path}/cmd.sock"


@pytest.fixture
def fake(endpoint: str) -> Iterator[Callable[[Replier], FakeDaemon]]:
    made: list[FakeDaemon] = []

    def start(reply: Replier) -> FakeDaemon:
        made.append(FakeDaemon(endpoint, reply))
        return made[-1]

    yield start
    for d in made:
        d.close()


def _ok(req: dict[str, Any], **result: Any) -> dict[str, Any]:
    return {"v": 1, "id": req["id"], "ok": True, "tick": 1, "result": result}


def _too_large(req: dict[str, Any]) -> list[dict[str, Any]]:
    error = {"code": "too_large", "field": None, "message": "2000000 bytes: allowed up to 1048576"}
    return [{"v": 1, "id": None, "ok": False, "error": error}]


# -- replies without an id, stale replies, timeouts ----------------------------------------
def test_a_reply_without_id_answers_the_request_in_flight(
    fake: Callable[[Replier], FakeDaemon], endpoint: str
) -> None:
    daemon = fake(_too_large)
    outcome: list[BaseException] = []

    def run() -> None:
        with Client(endpoint, timeout_s=1.0) as c:
            try:
                c.call("status")
            except BaseException as exc:
                outcome.append(exc)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(10.0)
    daemon.close()  # today's client re-sends until the replies stop
    t.join(5.0)
    assert outcome and isinstance(outcome[0], CommandError), outcome
    assert outcome[0].code == "too_large"
    assert len(daemon.requests) == 1  # sent once, never re-sent


def test_stale_replies_are_dropped_and_bounded(
    fake: Callable[[Replier], FakeDaemon], endpoint: str
) -> None:
    def stale_then_answer(req: dict[str, Any]) -> list[dict[str, Any]]:
        old = [{**_ok(req, n=i), "id": req["id"] - 1 - i} for i in range(3)]
        return [*old, _ok(req, fresh=True)]

    daemon = fake(stale_then_answer)
    with Client(endpoint, timeout_s=2.0) as c:
        assert c.call("status") == {"fresh": True}
    assert len(daemon.requests) == 1


def test_endless_stale_replies_give_up_within_the_timeout(
    fake: Callable[[Replier], FakeDaemon], endpoint: str
) -> None:
    def stale(req: dict[str, Any]) -> list[dict[str, Any]]:
        if len(daemon.requests) > 3:  # (bounds today's endless re-sending, for the test)
            return []
        return [{**_ok(req), "id": req["id"] - 1} for _ in range(2000)]

    daemon = fake(stale)
    t0 = time.monotonic()
    with Client(endpoint, timeout_s=1.0) as c, pytest.raises(ServiceUnavailableError) as info:
        c.arm()
    assert time.monotonic() - t0 < 3.0
    assert "stale" in str(info.value)
    assert len(daemon.requests) == 1


def test_read_only_commands_are_retried_a_bounded_number_of_times(
    fake: Callable[[Replier], FakeDaemon], endpoint: str
) -> None:
    daemon = fake(lambda req: [])  # never answers
    with Client(endpoint, timeout_s=0.1, retries=2) as c:
        with pytest.raises(ServiceUnavailableError) as info:
            c.status()
        assert "3 attempts" in str(info.value)
        assert len(daemon.requests) == 3
        with pytest.raises(ServiceUnavailableError):
            c.clear_trip()  # changes state: sent exactly once
    assert len(daemon.requests) == 4
    assert [r["cmd"] for r in daemon.requests] == ["status"] * 3 + ["clear_trip"]


def test_a_late_reply_is_not_taken_for_the_next_request(
    fake: Callable[[Replier], FakeDaemon], endpoint: str
) -> None:
    def late(req: dict[str, Any]) -> list[dict[str, Any]]:
        if len(daemon.requests) == 1:  # the first request's answer comes with the second's
            return []
        if len(daemon.requests) == 2:
            first = {**_too_large(req)[0], "_to": daemon.envelopes[0]}
            return [first, _ok(req, second=True)]
        return [_ok(req)]

    daemon = fake(late)
    with Client(endpoint, timeout_s=0.2) as c:
        with pytest.raises(ServiceUnavailableError):
            c.arm()
        assert c.call("disarm") == {"second": True}
        c.status()  # a round trip: the daemon has read everything sent before it
    assert [r["cmd"] for r in daemon.requests] == ["arm", "disarm", "status"]


# -- limits checked before sending ---------------------------------------------------------
def _components(n: int) -> list[dict[str, float]]:
    return [{"amplitude_um": 0.1, "freq_rad_s": 2500.0 + i} for i in range(n)]


@pytest.mark.parametrize(
    ("fields", "field", "limit"),
    [
        (
            {"kind": "multisine", "components": _components(R_MAX_COMPONENTS + 1)},
            "trajectory.components",
            R_MAX_COMPONENTS,
        ),
        (
            {"kind": "waveform", "samples_um": [0.0] * (R_WAVE_MAX + 1)},
            "trajectory.samples_um",
            R_WAVE_MAX,
        ),
    ],
)
def test_counts_are_checked_before_sending(
    fake: Callable[[Replier], FakeDaemon],
    endpoint: str,
    fields: dict[str, Any],
    field: str,
    limit: int,
) -> None:
    daemon = fake(lambda req: [_ok(req)])
    with Client(endpoint, timeout_s=1.0) as c, pytest.raises(ConfigError) as info:
        c.set_trajectory(**fields)
    assert info.value.field == field and f"at most {limit}" in info.value.reason
    assert daemon.requests == []


def test_the_message_size_is_checked_before_sending(
    fake: Callable[[Replier], FakeDaemon], endpoint: str
) -> None:
    daemon = fake(lambda req: [_ok(req)])
    with Client(endpoint, timeout_s=1.0) as c, pytest.raises(ConfigError) as info:
        c.call("set_mode", mode="x" * (2 << 20))
    assert "1048576" in info.value.reason
    assert daemon.requests == []


def test_the_client_limit_is_the_daemons_default() -> None:
    from rtctl.client import DEFAULT_MAX_MESSAGE_BYTES
    from rtctl.config import ServiceConfig

    assert ServiceConfig().max_message_bytes == DEFAULT_MAX_MESSAGE_BYTES


# -- the CLI ----------------------------------------------------------------------------------
def test_samples_file_names_the_bad_line(
    tmp_path: Path, endpoint: str, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "wave.txt"
    lines = [f"{i * 0.1:.3f}" for i in range(30)]
    lines[16] = "abc"
    path.write_text("\n".join(lines) + "\n")
    args = ["set", "--endpoint", endpoint, "--timeout-s", "0.2", "--samples-file", str(path)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "wave.txt line 17: 'abc' is not a number" in err


def test_samples_file_with_too_many_samples_fails_fast(
    tmp_path: Path, endpoint: str, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "wave.txt"
    path.write_text("".join(f"{i % 100 * 0.01:.2f}\n" for i in range(200_000)))
    args = ["set", "--endpoint", endpoint, "--timeout-s", "0.2", "--samples-file", str(path)]
    t0 = time.monotonic()
    assert main(args) == 2
    assert time.monotonic() - t0 < 2.0
    err = capsys.readouterr().err
    assert "200000 samples" in err and f"at most {R_WAVE_MAX}" in err


def test_samples_file_refuses_non_finite_values(
    tmp_path: Path, endpoint: str, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "wave.txt"
    path.write_text("1\n2\ninf\n4\n")
    args = ["set", "--endpoint", endpoint, "--timeout-s", "0.2", "--samples-file", str(path)]
    assert main(args) == 2
    assert "wave.txt line 3: 'inf' is not a finite number" in capsys.readouterr().err


def test_the_cli_prints_the_replys_warning(
    fake: Callable[[Replier], FakeDaemon], endpoint: str, capsys: pytest.CaptureFixture[str]
) -> None:
    warning = "loop tripped (position limit at tick 1234): stored, but ..."
    fake(lambda req: [_ok(req, warning=warning)])
    assert main(["set", "--endpoint", endpoint, "--kind", "hold"]) == 0
    out = capsys.readouterr()
    assert out.out.startswith("ok")
    assert f"rtctl: warning: {warning}" in out.err


def test_status_prints_the_trips_value_and_limit() -> None:
    from rtctl.cli.service import _format_trip

    trip = {"reason": "position limit", "tick": 1234, "value": 131.2, "limit": 130.0, "unit": "um"}
    assert _format_trip(trip) == "position limit at tick 1234 (131.2 um, limit 130 um)"
    assert _format_trip({"reason": "none", "tick": 0, "value": None}) == "none"
