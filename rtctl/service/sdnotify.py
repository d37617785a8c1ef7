"""A small, dependency-free sd_notify client: readiness, status and a watchdog that means it.

systemd starts a ``Type=notify`` service with ``$NOTIFY_SOCKET`` naming an AF_UNIX datagram
socket (a path, or ``@name`` in the abstract namespace); the service sends it ``KEY=VALUE``
lines, one message per datagram (sd_notify(3)). ``READY=1`` ends the start-up, ``STATUS=``
is the line ``systemctl status`` shows, ``STOPPING=1`` says the shutdown has begun (and
turns the watchdog off), and ``WATCHDOG=1`` is the keep-alive a unit with ``WatchdogSec=``
expects at least every ``$WATCHDOG_USEC``.

Why not libsystemd (or a PyPI wrapper): the protocol is one ``sendto``; a C dependency for
it would not be worth a rig's install, and this client can promise what the daemon needs:

- Outside systemd (no ``$NOTIFY_SOCKET``) every call is a cheap no-op, so the same code
  runs in a terminal, in tests and under the unit.
- A send never raises: a service must not die because the notify socket vanished (a
  manager re-exec, a test harness gone). Failures are counted and the last one is kept,
  so the service can report them.
- A send never hangs the caller for long: the socket has a short timeout
  (``send_timeout_s``), so a stalled manager cannot stall a service thread.

:class:`Heartbeat` feeds the watchdog only while the real-time loop's tick counter
advances: the Python threads can be alive while the loop is stuck, and then systemd should
kill and restart the service (``ExecStopPost=`` then puts the output at its safe value).
"""

from __future__ import annotations

import errno
import os
import re
import socket
import threading
from collections.abc import Callable, Mapping

__all__ = ["Heartbeat", "Notifier"]

_KEY = re.compile(r"[A-Z_][A-Z0-9_]*\Z")


def _socket_address(value: str) -> str | None:
    """The address to ``sendto`` for a ``$NOTIFY_SOCKET`` value, or None if unsupported.

    ``@name`` is Linux's abstract namespace (a leading NUL byte, no file, unaffected by
    chroot or a read-only root); an absolute path is an ordinary socket file. Other forms
    (``vsock:``, relative paths) are not used by a service manager on a rig.
    """
    if value.startswith("@") and len(value) > 1:
        return "\0" + value[1:]
    if value.startswith("/"):
        return value
    return None


def _watchdog_usec(environ: Mapping[str, str], pid: int) -> int | None:
    """``$WATCHDOG_USEC`` if it is meant for process ``pid`` (sd_watchdog_enabled(3)).

    ``$WATCHDOG_PID`` names the process the manager expects pings from; a child that
    inherited the environment (a forked helper, a subprocess) must not feed the watchdog
    on its parent's behalf. A malformed or non-positive value means no watchdog.
    """
    text = environ.get("WATCHDOG_USEC")
    if not text:
        return None
    owner = environ.get("WATCHDOG_PID")
    if owner:
        try:
            if int(owner) != pid:
                return None
        except ValueError:
            return None
    try:
        usec = int(text)
    except ValueError:
        return None
    return usec if usec > 0 else None


def _one_line(text: str) -> str:
    """A value fit for one ``KEY=VALUE`` line: the protocol separates fields by newlines."""
    return " ".join(text.splitlines())


class Notifier:
    """The service's channel to systemd: ``READY``, ``STATUS``, ``WATCHDOG``, ``STOPPING``.

    Build it with :meth:`from_env` in the daemon; the constructor takes the values directly
    (for tests and tools). Thread-safe: the service thread pings while the main thread
    reports status. ``sent``, ``failures`` and ``last_error`` say how delivery went.
    """

    def __init__(
        self,
        notify_socket: str | None,
        *,
        watchdog_usec: int | None = None,
        send_timeout_s: float = 0.25,
    ) -> None:
        self._raw_address = notify_socket or None
        self._address = _socket_address(notify_socket) if notify_socket else None
        self._watchdog_usec = watchdog_usec if self._raw_address and watchdog_usec else None
        self._send_timeout_s = send_timeout_s
        self._pid = os.getpid()
        self._lock = threading.Lock()
        self._socket: socket.socket | None = None
        self.sent = 0
        self.failures = 0
        self.last_error: OSError | None = None

    @classmethod
    def from_env(
        cls, environ: Mapping[str, str] | None = None, *, send_timeout_s: float = 0.25
    ) -> Notifier:
        """A notifier for what the service manager set in ``environ`` (default os.environ)."""
        env = os.environ if environ is None else environ
        return cls(
            env.get("NOTIFY_SOCKET"),
            watchdog_usec=_watchdog_usec(env, os.getpid()),
            send_timeout_s=send_timeout_s,
        )

    @property
    def enabled(self) -> bool:
        """True when a service manager listens (``$NOTIFY_SOCKET`` was set)."""
        return self._raw_address is not None

    @property
    def watchdog_interval_s(self) -> float | None:
        """How often to send ``WATCHDOG=1`` (half the timeout, as sd_watchdog_enabled(3)
        recommends), or None when no watchdog was asked of this process."""
        return None if self._watchdog_usec is None else self._watchdog_usec / 2e6

    def ready(self, status: str) -> bool:
        """Start-up is done (the loop runs): ``READY=1`` and ``STATUS=`` in one datagram,
        so ``systemctl status`` never shows an active service with a stale status."""
        return self.notify(READY=1, STATUS=_one_line(status))

    def status(self, text: str) -> bool:
        """Set the one-line status ``systemctl status`` shows (newlines become spaces)."""
        return self.notify(STATUS=_one_line(text))

    def watchdog(self) -> bool:
        """Send the keep-alive; a no-op without a watchdog or from another process.

        The pid check covers a fork after construction: only the process the manager
        watches may say it is alive. Prefer :class:`Heartbeat`, which pings only while the
        loop makes progress.
        """
        if self._watchdog_usec is None or os.getpid() != self._pid:
            return False
        return self.notify(WATCHDOG=1)

    def stopping(self, status: str | None = None) -> bool:
        """The shutdown has begun: systemd stops the watchdog and starts TimeoutStopSec=,
        so the ramp to the safe output is not mistaken for a hang."""
        if status is None:
            return self.notify(STOPPING=1)
        return self.notify(STOPPING=1, STATUS=_one_line(status))

    def notify(self, **fields: str | int) -> bool:
        """Send ``KEY=VALUE`` lines as one datagram; True if it was delivered.

        Keys are upper case (``EXTEND_TIMEOUT_USEC=...``, ``ERRNO=...`` are sent the same
        way); a value must fit on one line. A malformed field is a programming error and
        raises ValueError even when disabled, so it shows up in tests run outside systemd.
        A failed send never raises: it is counted in ``failures`` and kept in
        ``last_error``.
        """
        lines = []
        for key, value in fields.items():
            text = str(int(value)) if isinstance(value, bool) else str(value)
            if not _KEY.match(key):
                raise ValueError(f"sd_notify: malformed key {key!r} (expected [A-Z_][A-Z0-9_]*)")
            if "\n" in text or "\r" in text:
                raise ValueError(f"sd_notify: {key} must be one line, got {text!r}")
            lines.append(f"{key}={text}\n")
        if self._raw_address is None or not lines:
            return False
        return self._send("".join(lines).encode("utf-8"))

    def _send(self, payload: bytes) -> bool:
        with self._lock:
            try:
                if self._address is None:
                    raise OSError(
                        errno.EAFNOSUPPORT,
                        f"unsupported NOTIFY_SOCKET {self._raw_address!r} "
                        "(expected an absolute path or @abstract)",
                    )
                if self._socket is None:
                    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                    sock.settimeout(self._send_timeout_s)
                    self._socket = sock
                self._socket.sendto(payload, self._address)
            except OSError as exc:  # ENOENT, ECONNREFUSED, EAGAIN/timeout, ENOBUFS...
                self.failures += 1
                self.last_error = exc
                return False
            self.sent += 1
            return True

    def close(self) -> None:
        """Close the client socket (idempotent); a later send opens a new one."""
        with self._lock:
            if self._socket is not None:
                self._socket.close()
                self._socket = None


class Heartbeat:
    """Feeds the watchdog only while the loop's tick counter advances.

    A thread that pinged on a timer would keep a service alive whose real-time loop is
    stuck (a driver call that never returns, a deadlock): the Python threads live, the
    output does not. Call :meth:`maybe_ping` every ``notifier.watchdog_interval_s`` from a
    service thread; it sends ``WATCHDOG=1`` only if the tick moved since the last ping (or
    since this object was made). A tripped loop keeps ticking and writing the safe value,
    so it keeps the service alive for an operator to see why.
    """

    def __init__(self, notifier: Notifier, tick: Callable[[], int]) -> None:
        self._notifier = notifier
        self._tick = tick
        self._last_tick = tick()
        self.stalls = 0  # calls that found the tick where the previous ping left it

    def maybe_ping(self) -> bool:
        """Ping if the loop made progress; True if a ``WATCHDOG=1`` was delivered."""
        tick = self._tick()
        if tick == self._last_tick:
            self.stalls += 1
            return False
        self._last_tick = tick
        return self._notifier.watchdog()
