"""sd_notify against a real notify socket the test binds (a path, and the abstract namespace).

The receiving socket plays systemd: it is bound before the notifier sends, so a datagram is
queued by the time ``sendto`` returns and ``recv`` (with a timeout, never a sleep) gets it at
once. "Nothing was sent" is checked without waiting: a later datagram must be the next one in
the queue, or a non-blocking ``recv`` must find the queue empty.
"""

from __future__ import annotations

import os
import socket
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from rtctl.service.sdnotify import Heartbeat, Notifier

RECV_TIMEOUT_S = 5.0


def _receiver(address: str) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(address)
    sock.settimeout(RECV_TIMEOUT_S)
    return sock


def _assert_queue_empty(sock: socket.socket) -> None:
    sock.setblocking(False)
    try:
        with pytest.raises(BlockingIOError):
            sock.recv(4096)
    finally:
        sock.settimeout(RECV_TIMEOUT_S)


@pytest.fixture
def path_socket(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[socket.socket]:
    """A bound socket file in tmp_path, named by $NOTIFY_SOCKET; no watchdog variables."""
    address = str(tmp_path / "notify")
    assert len(address) < 108, "sun_path is 108 bytes"
    sock = _receiver(address)
    monkeypatch.setenv("NOTIFY_SOCKET", address)
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    yield sock
    sock.close()


@pytest.fixture
def abstract_socket(monkeypatch: pytest.MonkeyPatch) -> Iterator[socket.socket]:
    """A socket in the abstract namespace, named ``@name`` in $NOTIFY_SOCKET."""
    name = f"rtctl-test-{os.getpid()}-{uuid.uuid4().hex}"
    sock = _receiver("\0" + name)
    monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    yield sock
    sock.close()


@pytest.fixture(params=["path", "abstract"])
def receiver(request: pytest.FixtureRequest) -> socket.socket:
    fixture = "path_socket" if request.param == "path" else "abstract_socket"
    sock: socket.socket = request.getfixturevalue(fixture)
    return sock


def test_ready_sends_one_datagram_with_exact_lines(receiver: socket.socket) -> None:
    notifier = Notifier.from_env()
    assert notifier.enabled
    assert notifier.ready("loop running at 20000 Hz, tick 1234")
    assert receiver.recv(4096) == b"READY=1\nSTATUS=loop running at 20000 Hz, tick 1234\n"
    _assert_queue_empty(receiver)
    assert (notifier.sent, notifier.failures, notifier.last_error) == (1, 0, None)
    notifier.close()


def test_status_stopping_and_fields(path_socket: socket.socket) -> None:
    notifier = Notifier.from_env()
    assert notifier.status("tripped: position limit\nat tick 42")
    assert path_socket.recv(4096) == b"STATUS=tripped: position limit at tick 42\n"
    assert notifier.stopping("ramping to safe")
    assert path_socket.recv(4096) == b"STOPPING=1\nSTATUS=ramping to safe\n"
    assert notifier.stopping()
    assert path_socket.recv(4096) == b"STOPPING=1\n"
    assert notifier.notify(EXTEND_TIMEOUT_USEC=5_000_000, X_RTCTL_TICK=7)
    assert path_socket.recv(4096) == b"EXTEND_TIMEOUT_USEC=5000000\nX_RTCTL_TICK=7\n"
    assert notifier.sent == 4
    notifier.close()
    notifier.close()  # idempotent


def test_malformed_fields_raise_even_when_disabled(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    notifier = Notifier.from_env()
    with pytest.raises(ValueError, match="one line"):
        notifier.notify(STATUS="two\nlines")
    with pytest.raises(ValueError, match="malformed key"):
        notifier.notify(status="lower case")


@pytest.mark.parametrize(
    ("pid", "expected_s"), [("self", 1.0), (None, 1.0), ("other", None), ("junk", None)]
)
def test_watchdog_interval_from_env(
    path_socket: socket.socket,
    monkeypatch: pytest.MonkeyPatch,
    pid: str | None,
    expected_s: float | None,
) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    if pid is not None:
        value = {"self": os.getpid(), "other": os.getppid(), "junk": "x"}[pid]
        monkeypatch.setenv("WATCHDOG_PID", str(value))
    notifier = Notifier.from_env()
    assert notifier.watchdog_interval_s == expected_s
    pinged = notifier.watchdog()
    assert pinged == (expected_s is not None)
    notifier.status("sentinel")  # the next datagram: proves whether WATCHDOG=1 came first
    if pinged:
        assert path_socket.recv(4096) == b"WATCHDOG=1\n"
    assert path_socket.recv(4096) == b"STATUS=sentinel\n"
    notifier.close()


@pytest.mark.parametrize("usec", ["0", "-5", "abc", ""])
def test_malformed_watchdog_usec_means_no_watchdog(
    path_socket: socket.socket, monkeypatch: pytest.MonkeyPatch, usec: str
) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", usec)
    notifier = Notifier.from_env()
    assert notifier.watchdog_interval_s is None
    assert not notifier.watchdog()
    _assert_queue_empty(path_socket)


def test_no_notify_socket_is_disabled_and_silent(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")  # meaningless without a socket
    notifier = Notifier.from_env()
    assert not notifier.enabled
    assert notifier.watchdog_interval_s is None
    assert not notifier.ready("x")
    assert not notifier.status("x")
    assert not notifier.watchdog()
    assert not notifier.stopping()
    assert (notifier.sent, notifier.failures, notifier.last_error) == (0, 0, None)


def test_from_env_takes_an_explicit_mapping(path_socket: socket.socket) -> None:
    notifier = Notifier.from_env({})
    assert not notifier.enabled
    assert not notifier.ready("x")
    _assert_queue_empty(path_socket)


@pytest.mark.parametrize("unlink", [True, False], ids=["removed", "closed"])
def test_vanished_socket_counts_a_failure(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, unlink: bool
) -> None:
    address = tmp_path / "notify"
    sock = _receiver(str(address))
    monkeypatch.setenv("NOTIFY_SOCKET", str(address))
    notifier = Notifier.from_env()
    assert notifier.ready("up")
    assert sock.recv(4096) == b"READY=1\nSTATUS=up\n"
    sock.close()  # the manager is gone: ECONNREFUSED, or ENOENT once the file is removed
    if unlink:
        address.unlink()
    assert not notifier.status("still here")
    assert not notifier.watchdog()  # no watchdog asked: not even attempted
    assert (notifier.sent, notifier.failures) == (1, 1)
    assert isinstance(notifier.last_error, FileNotFoundError | ConnectionRefusedError)
    assert not notifier.stopping()
    assert notifier.failures == 2
    notifier.close()


def test_vanished_abstract_socket_counts_a_failure(abstract_socket: socket.socket) -> None:
    notifier = Notifier.from_env()
    abstract_socket.close()
    assert not notifier.ready("up")
    assert notifier.failures == 1
    assert isinstance(notifier.last_error, ConnectionRefusedError)
    notifier.close()


def test_unsupported_address_is_counted_not_raised(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", "vsock:2:1234")
    notifier = Notifier.from_env()
    assert notifier.enabled
    assert not notifier.ready("up")
    assert notifier.failures == 1
    assert notifier.last_error is not None
    assert "unsupported NOTIFY_SOCKET" in str(notifier.last_error)


def test_heartbeat_pings_only_when_the_tick_advances(
    path_socket: socket.socket, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    notifier = Notifier.from_env()
    ticks = [100]
    heartbeat = Heartbeat(notifier, lambda: ticks[0])

    assert not heartbeat.maybe_ping()  # no progress since the heartbeat was made
    ticks[0] += 20_000
    assert heartbeat.maybe_ping()
    assert path_socket.recv(4096) == b"WATCHDOG=1\n"
    assert not heartbeat.maybe_ping()  # stuck loop: no ping, systemd will act
    assert not heartbeat.maybe_ping()
    assert heartbeat.stalls == 3
    _assert_queue_empty(path_socket)
    ticks[0] += 1
    assert heartbeat.maybe_ping()
    assert path_socket.recv(4096) == b"WATCHDOG=1\n"
    _assert_queue_empty(path_socket)
    assert notifier.sent == 2
    notifier.close()


def test_heartbeat_without_watchdog_sends_nothing(path_socket: socket.socket) -> None:
    notifier = Notifier.from_env()
    ticks = [0]
    heartbeat = Heartbeat(notifier, lambda: ticks[0])
    ticks[0] = 5
    assert not heartbeat.maybe_ping()
    _assert_queue_empty(path_socket)
    assert notifier.sent == 0
