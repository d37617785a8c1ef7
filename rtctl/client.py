"""A Python client for the daemon's command channel (docs/protocol.md).

    with Client() as c:                 # the default endpoint of this machine
        c.set_trajectory(kind="sine", amplitude_um=30, freq_rad_s=2630)
        c.set_mode("closed_loop"); c.arm()
        print(c.status()["stats"]["late_p99_us"])

Every call returns the reply's ``result`` (and the tick it took effect at, as
``last_tick``); an error reply raises :class:`rtctl.errors.CommandError` with its code and field.
"""

from __future__ import annotations

import itertools
from types import TracebackType
from typing import Any

import msgpack
import zmq

from rtctl.endpoints import default_endpoint
from rtctl.errors import CommandError, ServiceUnavailableError

__all__ = ["Client"]


class Client:
    """One connection (a DEALER socket, so a lost reply never wedges it)."""

    def __init__(
        self,
        endpoint: str | None = None,
        timeout_s: float = 3.0,
        curve_server_key: bytes | None = None,
        curve_client_keys: tuple[bytes, bytes] | None = None,
    ) -> None:
        self.endpoint = endpoint or default_endpoint("cmd")
        self.timeout_ms = int(timeout_s * 1000)
        self._sock: zmq.Socket[bytes] = zmq.Context.instance().socket(zmq.DEALER)
        self._sock.setsockopt(zmq.LINGER, 0)
        if curve_server_key is not None and curve_client_keys is not None:
            public, secret = curve_client_keys
            self._sock.setsockopt(zmq.CURVE_SERVERKEY, curve_server_key)
            self._sock.setsockopt(zmq.CURVE_PUBLICKEY, public)
            self._sock.setsockopt(zmq.CURVE_SECRETKEY, secret)
        self._sock.connect(self.endpoint)
        self._ids = itertools.count(1)
        self.last_tick: int | None = None

    def close(self) -> None:
        self._sock.close(linger=0)

    def __enter__(self) -> Client:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def send_raw(self, body: bytes) -> dict[str, Any]:
        """Send raw bytes as one request and return the decoded reply (for tests/tools)."""
        self._sock.send_multipart([b"", body])
        if not self._sock.poll(self.timeout_ms):
            raise ServiceUnavailableError(
                f"no reply from {self.endpoint} within {self.timeout_ms / 1000:g} s"
            )
        frames = self._sock.recv_multipart()
        reply: dict[str, Any] = msgpack.unpackb(frames[-1], raw=False)
        return reply

    def call(self, cmd: str, **args: Any) -> dict[str, Any]:
        """One command; its result, or CommandError."""
        req_id = next(self._ids)
        body = msgpack.packb({"v": 1, "id": req_id, "cmd": cmd, "args": args}, use_bin_type=True)
        while True:
            reply = self.send_raw(body)
            if reply.get("id") == req_id:  # an older, timed-out reply may arrive first
                break
        if not reply.get("ok"):
            err = reply.get("error", {})
            raise CommandError(str(err.get("code")), str(err.get("message")), err.get("field"))
        self.last_tick = reply.get("tick")
        result: dict[str, Any] = reply.get("result", {})
        return result

    # -- the commands -------------------------------------------------------------------
    def ping(self) -> dict[str, Any]:
        return self.call("ping")

    def status(self) -> dict[str, Any]:
        return self.call("status")

    def config(self) -> dict[str, Any]:
        """The daemon's whole configuration (the ``config`` command's ``config`` field)."""
        result: dict[str, Any] = self.call("config")["config"]
        return result

    def set_trajectory(self, **trajectory: Any) -> dict[str, Any]:
        return self.call("set_trajectory", **trajectory)

    def set_gains(self, **gains: Any) -> dict[str, Any]:
        return self.call("set_gains", **gains)

    def set_voltage(self, **wave: Any) -> dict[str, Any]:
        return self.call("set_voltage", **wave)

    def set_mode(self, mode: str) -> dict[str, Any]:
        return self.call("set_mode", mode=mode)

    def arm(self) -> dict[str, Any]:
        return self.call("arm")

    def disarm(self) -> dict[str, Any]:
        return self.call("disarm")

    def clear_trip(self) -> dict[str, Any]:
        return self.call("clear_trip")

    def reset_stats(self) -> dict[str, Any]:
        return self.call("reset_stats")

    def safe_off(self) -> dict[str, Any]:
        return self.call("safe_off")
