"""A Python client for the daemon's command channel (docs/protocol.md).

    with Client() as c:                 # the default endpoint of this machine
        c.set_trajectory(kind="sine", amplitude_um=30, freq_rad_s=2630)
        c.set_mode(Mode.CLOSED_LOOP); c.arm()   # or set_mode("closed_loop")
        print(c.status()["stats"]["late_p99_us"])

Every call returns the reply's ``result`` (and the tick it took effect at, as
``last_tick``); an error reply raises :class:`rtctl.errors.CommandError` with its code and field.
Requests and replies go through rtctl.protocol.codec, the daemon's own codec; ``Mode`` is
rtctl.protocol.codes'.

Every call is bounded:

- the documented limits (components, waveform samples, message size) are checked before
  anything is sent, raising :class:`rtctl.errors.ConfigError` naming the field;
- a reply whose ``id`` is nil answers the request in flight (the daemon could not read the
  request's id: ``too_large``, ``bad_message``); replies with another id are stale answers
  to abandoned requests and are dropped, at most ``MAX_STALE_REPLIES`` per call;
- a call waits ``timeout_s`` for its answer. Only the read-only commands (``ping``,
  ``status``, ``config``) are re-sent after a timeout, ``retries`` times: a lost reply
  does not mean a change was not made, and re-sending one is not harmless (a second
  ``clear_trip`` clears a trip that fired after the first; a second ``arm`` re-arms after
  another operator's ``safe_off``). A change is sent exactly once;
- after a timeout the socket is replaced, so a late answer to the abandoned request can
  never be taken for the next one's.
"""

from __future__ import annotations

import itertools
import time
from typing import Any, TypedDict, cast

import zmq

from rtctl.closing import Closeable
from rtctl.errors import CommandError, ConfigError, ServiceUnavailableError
from rtctl.kernels.layout import R_MAX_COMPONENTS, R_WAVE_MAX
from rtctl.protocol.codec import encode_request, unpack
from rtctl.protocol.codes import Mode
from rtctl.protocol.endpoints import default_endpoint

__all__ = [
    "DEFAULT_MAX_MESSAGE_BYTES",
    "MAX_STALE_REPLIES",
    "READ_ONLY_COMMANDS",
    "Client",
    "LoopState",
    "ParamInfo",
    "PingResult",
    "StatusResult",
    "TripInfo",
    "check_request",
]

DEFAULT_MAX_MESSAGE_BYTES = 1 << 20  # the daemon's default [service] max_message_bytes
MAX_STALE_REPLIES = 100
READ_ONLY_COMMANDS = frozenset({"ping", "status", "config"})


# -- typed results (docs/protocol.md; the wire is unchanged: these only name its fields) --
class PingResult(TypedDict):
    """``ping``'s result."""

    pong: bool
    protocol: int
    version: str


class TripInfo(TypedDict):
    """``status.trip``: value, limit and unit are None while untripped."""

    reason: str
    tick: int
    value: float | None
    limit: float | None
    unit: str | None


class ParamInfo(TypedDict):
    """``status.param``: the last parameter set the loop took, and the tick it took it."""

    seq: int
    tick: int


class StatusResult(TypedDict):
    """``status``'s result (docs/protocol.md, "The status reply")."""

    state: str
    mode: str
    armed: bool
    tick: int
    trip: TripInfo
    param: ParamInfo
    stats: dict[str, float]
    trajectory: dict[str, Any]
    gains: dict[str, Any]
    realtime: list[dict[str, Any]]
    driver: str
    driver_health: dict[str, Any]


class LoopState(TypedDict):
    """``result["loop"]`` of every change: the loop once the change was taken."""

    state: str
    mode: str
    armed: bool
    trip: dict[str, Any]
    output_follows: bool


def check_request(cmd: str, args: dict[str, Any]) -> None:
    """The documented count limits of a request's fields (ConfigError naming the field),
    checked before a large upload is packed and sent."""
    if cmd != "set_trajectory":
        return
    for key, limit, noun in (
        ("components", R_MAX_COMPONENTS, "components"),
        ("samples_um", R_WAVE_MAX, "samples"),
    ):
        value = args.get(key)
        if isinstance(value, list | tuple) and len(value) > limit:
            raise ConfigError(f"trajectory.{key}", f"{len(value)} {noun}: allowed at most {limit}")


class Client(Closeable):
    """One connection (a DEALER socket, so a lost reply never wedges it).

    ``endpoint`` None connects to the default (``cmd.sock`` in the runtime directory:
    $RTCTL_RUNTIME_DIR, $RUNTIME_DIRECTORY, $XDG_RUNTIME_DIR/rtctl or /tmp/rtctl-$UID).
    ``last_tick`` is the tick the last call's reply carried.
    """

    def __init__(
        self,
        endpoint: str | None = None,
        timeout_s: float = 3.0,
        curve_server_key: bytes | None = None,
        curve_client_keys: tuple[bytes, bytes] | None = None,
        retries: int = 1,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    ) -> None:
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        self.endpoint = endpoint or default_endpoint("cmd")
        self.timeout_ms = int(timeout_s * 1000)
        self.retries = retries
        self.max_message_bytes = max_message_bytes
        self._curve = (curve_server_key, curve_client_keys)
        self._sock = self._connect()
        self._ids = itertools.count(1)
        self.last_tick: int | None = None

    def _connect(self) -> zmq.Socket[bytes]:
        sock: zmq.Socket[bytes] = zmq.Context.instance().socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        # A DEALER with no peer blocks its send: a peer whose handshake failed (a CURVE
        # server to a keyless client) leaves none. Bounded like the reply's wait.
        sock.setsockopt(zmq.SNDTIMEO, self.timeout_ms)
        server_key, client_keys = self._curve
        if server_key is not None and client_keys is not None:
            public, secret = client_keys
            sock.setsockopt(zmq.CURVE_SERVERKEY, server_key)
            sock.setsockopt(zmq.CURVE_PUBLICKEY, public)
            sock.setsockopt(zmq.CURVE_SECRETKEY, secret)
        sock.connect(self.endpoint)
        return sock

    def _send(self, body: bytes) -> bool:
        """Queue one request; False if no peer took it within the timeout."""
        try:
            self._sock.send_multipart([b"", body])
        except zmq.Again:
            return False
        return True

    def _reconnect(self) -> None:
        """A fresh socket (a new identity): replies to abandoned requests go nowhere."""
        self._sock.close(linger=0)
        self._sock = self._connect()

    def close(self) -> None:
        self._sock.close(linger=0)

    def _no_reply(self, attempts: int = 1) -> ServiceUnavailableError:
        tries = f" ({attempts} attempts)" if attempts > 1 else ""
        return ServiceUnavailableError(
            f"no reply from {self.endpoint} within {self.timeout_ms / 1000:g} s{tries}"
        )

    def send_raw(self, body: bytes) -> dict[str, Any]:
        """Send raw bytes as one request and return the first reply, whatever its id
        (for tests and tools). ServiceUnavailableError after the timeout."""
        if not self._send(body) or not self._sock.poll(self.timeout_ms):
            self._reconnect()
            raise self._no_reply()
        reply: dict[str, Any] = unpack(self._sock.recv_multipart()[-1])
        return reply

    def _await(self, req_id: int) -> dict[str, Any] | None:
        """The answer to request ``req_id`` (or a nil-id reply), None on timeout;
        stale replies dropped, ServiceUnavailableError after MAX_STALE_REPLIES of them."""
        deadline = time.monotonic() + self.timeout_ms / 1000
        stale = 0
        while True:
            remaining_ms = (deadline - time.monotonic()) * 1000
            if remaining_ms <= 0 or not self._sock.poll(max(1, int(remaining_ms))):
                return None
            try:
                reply = unpack(self._sock.recv_multipart()[-1])
            except Exception:  # not a reply of this protocol: counted as stale
                reply = None
            if isinstance(reply, dict) and reply.get("id") in (req_id, None):
                return reply
            stale += 1
            if stale >= MAX_STALE_REPLIES:
                self._reconnect()
                raise ServiceUnavailableError(
                    f"{self.endpoint}: {stale} stale replies and none to request {req_id}"
                )

    def call(self, cmd: str, **args: Any) -> dict[str, Any]:
        """One command; its result, or CommandError. Limits are checked before sending
        (ConfigError); a read-only command is re-sent up to ``retries`` times after a
        timeout, any other is sent once."""
        check_request(cmd, args)
        req_id = next(self._ids)
        body = encode_request(req_id, cmd, args)
        if len(body) > self.max_message_bytes:
            raise ConfigError(
                "request",
                f"{cmd}: the request is {len(body)} bytes: the daemon accepts at most "
                f"{self.max_message_bytes} ([service] max_message_bytes)",
            )
        attempts = 1 + (self.retries if cmd in READ_ONLY_COMMANDS else 0)
        for _ in range(attempts):
            reply = self._await(req_id) if self._send(body) else None
            if reply is not None:
                break
            self._reconnect()
        else:
            raise self._no_reply(attempts)
        if not reply.get("ok"):
            err = reply.get("error") or {}
            raise CommandError(str(err.get("code")), str(err.get("message")), err.get("field"))
        self.last_tick = reply.get("tick")
        result: dict[str, Any] = reply.get("result", {})
        return result

    # -- the commands -------------------------------------------------------------------
    def ping(self) -> PingResult:
        """Whether the daemon answers, and its protocol and package versions."""
        return cast(PingResult, self.call("ping"))

    def status(self) -> StatusResult:
        """The loop's state, trip, statistics, trajectory, gains and driver."""
        return cast(StatusResult, self.call("status"))

    def config(self) -> dict[str, Any]:
        """The daemon's whole configuration (the ``config`` command's ``config`` field)."""
        result: dict[str, Any] = self.call("config")["config"]
        return result

    def set_trajectory(self, **trajectory: Any) -> dict[str, Any]:
        """A new position reference (``kind`` required; optional ``blend_s``), blended in;
        result ``trajectory``, ``loop`` and maybe ``warning`` (or ``unchanged``)."""
        return self.call("set_trajectory", **trajectory)

    def set_gains(self, **gains: Any) -> dict[str, Any]:
        """New controller gains (any subset); result ``gains``, ``loop``."""
        return self.call("set_gains", **gains)

    def set_voltage(self, **wave: Any) -> dict[str, Any]:
        """The open-loop voltage reference (``kind`` required); result ``voltage``, ``loop``."""
        return self.call("set_voltage", **wave)

    def set_mode(self, mode: str | Mode) -> dict[str, Any]:
        """``mode``: a Mode or its wire name (``"closed_loop"``); a name the protocol does
        not know is sent as given, for the daemon to refuse (bad_field)."""
        if isinstance(mode, Mode):
            mode = mode.wire
        return self.call("set_mode", mode=mode)

    def arm(self) -> dict[str, Any]:
        """Allow the loop to drive the output; result ``loop``."""
        return self.call("arm")

    def disarm(self) -> dict[str, Any]:
        """Hold the output at its safe value; result ``loop``."""
        return self.call("disarm")

    def clear_trip(self) -> dict[str, Any]:
        """Leave the tripped state (re-trips at once if the fault persists)."""
        return self.call("clear_trip")

    def reset_stats(self) -> dict[str, Any]:
        """Zero the timing statistics and histograms."""
        return self.call("reset_stats")

    def safe_off(self) -> dict[str, Any]:
        """Mode off and disarm, in one change."""
        return self.call("safe_off")
