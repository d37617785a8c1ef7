"""The daemon's two ZeroMQ channels as threads: the command server and the telemetry
publisher. Neither can make the loop wait: commands go through the parameter slot,
telemetry comes out of the ring, and a slow subscriber only fills ZMQ's queue (dropped
and counted at its high-water mark)."""

from __future__ import annotations

import logging
import sys
import threading
import time
from pathlib import Path
from typing import Any, cast

import numpy as np
import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator

from rtctl.config import ServiceConfig
from rtctl.engine.engine import Engine, LoopEvent
from rtctl.errors import ConfigError
from rtctl.kernels.layout import TEL_SEQ
from rtctl.kernels.shm import RING_OVERFLOW
from rtctl.protocol.codec import encode_event, encode_stats
from rtctl.protocol.endpoints import default_endpoint, needs_curve
from rtctl.protocol.telemetry import encode_batch
from rtctl.rt.realtime import configure_sched_fifo, name_thread
from rtctl.service.commands import CommandHandler, status_dict

__all__ = [
    "CommandServer",
    "EventLog",
    "TelemetryPublisher",
    "bind_endpoint",
    "resolve_endpoints",
    "uses_curve",
]

_log = logging.getLogger("rtctl.server")
_POLL_MS = 50  # how often a waiting command thread looks at its stop flag (not a latency)
# The interpreter's GIL switch interval while the channels run: a thread that wants the GIL
# takes it from one that holds it after this long (Python's default: 5 ms). A request takes
# the GIL two or three times, so with a busy thread beside it (the margin check compiling
# after READY, the publisher encoding) each request waited up to 5 ms at each: ping p50 11 ms.
_SWITCH_INTERVAL_S = 0.0002
# The command thread's SCHED_FIFO priority below the loop's, when the loop runs SCHED_FIFO.
_COMMAND_PRIORITY_BELOW_LOOP = 10
_PUBLISH_PERIOD_S = 0.04  # 25 batches/s of ~800 rows: the per-message cost stays small
_BURST_LOG_PERIOD_S = 1.0  # at most one overrun-burst line per second


def resolve_endpoints(svc: ServiceConfig) -> tuple[str, str]:
    """(command, telemetry) endpoints, defaults filled in. CURVE keys are all or nothing:
    half a pair is refused, and so are keys with no TCP endpoint to guard (ipc:// is
    guarded by the runtime directory's permissions, check_runtime_dir). A non-loopback
    TCP endpoint without keys is refused (the daemon must not start open to the
    network). With keys, every TCP endpoint requires them, loopback included."""
    cmd = svc.command_endpoint or default_endpoint("cmd")
    tel = svc.telemetry_endpoint or default_endpoint("telemetry")
    keys = {
        "service.curve_secret_key_file": svc.curve_secret_key_file,
        "service.curve_clients_dir": svc.curve_clients_dir,
    }
    missing = [name for name, value in keys.items() if not value]
    if len(missing) == 1:
        (given,) = set(keys) - set(missing)
        raise ConfigError(missing[0], f"not set, but {given} is: CURVE needs both (or neither)")
    endpoints = (("service.command_endpoint", cmd), ("service.telemetry_endpoint", tel))
    for field, ep in endpoints:
        if needs_curve(ep, field) and missing:
            raise ConfigError(
                field,
                f"{ep} is reachable from the network: set service.curve_secret_key_file and "
                "service.curve_clients_dir (CURVE), or bind ipc:// or loopback TCP",
            )
    if not missing and not any(ep.startswith("tcp://") for _, ep in endpoints):
        raise ConfigError(
            "service.curve_secret_key_file",
            "CURVE keys are set but no endpoint is tcp://: keys guard TCP endpoints, and "
            "ipc:// ones are guarded by the runtime directory's permissions; remove the keys "
            "or bind tcp://",
        )
    return cmd, tel


def uses_curve(endpoint: str, svc: ServiceConfig) -> bool:
    """True when the endpoint is bound with CURVE: a TCP endpoint, keys configured."""
    return endpoint.startswith("tcp://") and bool(svc.curve_secret_key_file)


def bind_endpoint(
    sock: zmq.Socket[Any], endpoint: str, svc: ServiceConfig, field: str = "service"
) -> None:
    """Bind, as a CURVE server when ``uses_curve``; a key that cannot be loaded or an
    endpoint that cannot be bound is a ConfigError naming it. An IPC endpoint's directory
    must have been checked (check_runtime_dir) and its stale socket removed under the
    instance lock (rtctl.service.daemon): ZeroMQ unlinks whatever is at the path before it binds."""
    if uses_curve(endpoint, svc):
        key_field = "service.curve_secret_key_file"
        try:
            public, secret = zmq.auth.load_certificate(svc.curve_secret_key_file)
        except (OSError, ValueError) as exc:
            raise ConfigError(key_field, f"{svc.curve_secret_key_file}: {exc}") from None
        if secret is None:
            raise ConfigError(key_field, f"{svc.curve_secret_key_file} holds no secret key")
        sock.curve_secretkey = secret
        sock.curve_publickey = public
        sock.curve_server = True
    try:
        sock.bind(endpoint)
    except zmq.ZMQError as exc:
        raise ConfigError(field, f"cannot bind {endpoint}: {exc}") from None


class _Worker:
    def __init__(self, name: str) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run_safe, name=name, daemon=True)
        self.error: BaseException | None = None

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread; safe also when it never started (a failed start-up)."""
        self._stop.set()
        if self._thread.ident is not None:
            self._thread.join(timeout_s)

    def _run_safe(self) -> None:
        name_thread(self._thread.name)
        try:
            self._run()
        except BaseException as exc:
            self.error = exc
            _log.exception("%s stopped", self._thread.name)

    def _run(self) -> None:
        raise NotImplementedError


class CommandServer(_Worker):
    """ROUTER socket: answers REQ and DEALER clients alike, one request at a time."""

    def __init__(
        self, ctx: zmq.Context[Any], engine: Engine, endpoint: str, svc: ServiceConfig
    ) -> None:
        super().__init__("rtctl-commands")
        self.handler = CommandHandler(engine, svc.max_message_bytes)
        self.sock = ctx.socket(zmq.ROUTER)
        self.sock.linger = 0
        # No ZMQ limit: it would drop a larger message (and disconnect its sender) without
        # a reply. Any size is received and refused by the handler with too_large.
        self.sock.maxmsgsize = -1
        self.max_message_bytes = svc.max_message_bytes
        bind_endpoint(self.sock, endpoint, svc, "service.command_endpoint")
        self.requests = 0
        self._switch_interval_before: float | None = None

    def start(self) -> None:
        """Start the thread, with the interpreter's switch interval at most
        _SWITCH_INTERVAL_S (process-wide) until :meth:`stop`."""
        self._switch_interval_before = sys.getswitchinterval()
        if self._switch_interval_before > _SWITCH_INTERVAL_S:
            sys.setswitchinterval(_SWITCH_INTERVAL_S)
        super().start()

    def stop(self, timeout_s: float = 2.0) -> None:
        super().stop(timeout_s)
        before = self._switch_interval_before
        if before is not None and abs(sys.getswitchinterval() - _SWITCH_INTERVAL_S) < 1e-7:
            sys.setswitchinterval(before)  # unless someone set another one meanwhile
        self._switch_interval_before = None

    def _realtime(self) -> None:
        """SCHED_FIFO below the loop's priority when the loop itself runs SCHED_FIFO (a
        rig): a request is then answered as soon as its thread is runnable, ahead of
        every ordinary thread, never ahead of the loop. Without the permission the
        thread stays as it is, logged, and serves all the same."""
        rt = self.handler.engine.realtime
        if not rt.sched_fifo:
            return
        result = configure_sched_fifo(max(1, rt.priority - _COMMAND_PRIORITY_BELOW_LOOP))
        level = logging.INFO if result.ok else logging.WARNING
        _log.log(level, "command thread: %s", result.detail)

    def _run(self) -> None:
        self._realtime()
        self.sock.rcvtimeo = _POLL_MS  # a blocking receive wakes on the request itself
        with self.sock:
            while not self._stop.is_set():
                try:
                    frames = self.sock.recv_multipart(copy=False)
                except zmq.Again:
                    continue
                self.requests += 1
                # REQ: [identity, b"", body]; DEALER: [identity, body].
                envelope, body = frames[:-1], frames[-1]
                reply = self.handler.handle(self._body(body))
                self.sock.send_multipart([*envelope, reply])

    def _body(self, frame: zmq.Frame) -> bytes:
        """The request's bytes. An oversized one stays a view of ZMQ's buffer, not copied:
        the handler reads only its length before refusing it (too_large)."""
        if len(frame) <= self.max_message_bytes:
            return frame.bytes
        return cast(bytes, frame.buffer)


def _quantity(value: float, unit: str) -> str:
    return f"{value:.4g} {unit}".rstrip()


class EventLog:
    """The loop's events in the daemon's log: every trip once at ERROR with its cause,
    tick and values; overrun bursts at WARNING, at most one line per second (a line
    stands for the bursts since the last one, counted); mode and arm changes at INFO."""

    def __init__(self, log: logging.Logger = _log) -> None:
        self.log = log
        self._burst_logged_at = -float("inf")
        self._bursts_pending = 0
        self._last_burst: LoopEvent | None = None

    def record(self, ev: LoopEvent, now: float) -> None:
        """Log one event (``now``: time.monotonic(), for the rate limit)."""
        d = ev.detail
        if ev.kind == "trip":
            self.log.error(
                "TRIP %s at tick %d: value %s, limit %s",
                d.get("reason"),
                ev.tick,
                _quantity(d.get("value", float("nan")), d.get("unit", "")),
                _quantity(d.get("limit", float("nan")), d.get("unit", "")),
            )
        elif ev.kind == "overrun_burst":
            self._bursts_pending += 1
            self._last_burst = ev
            self.flush(now)
        elif ev.kind == "events_dropped":
            self.log.warning("%d loop events lost: the event ring was full", d.get("count"))
        elif ev.kind == "trip_cleared":
            self.log.info("trip cleared at tick %d", ev.tick)
        elif ev.kind == "mode":
            self.log.info("mode %s at tick %d", d.get("mode"), ev.tick)
        elif ev.kind == "armed":
            self.log.info("%s at tick %d", "armed" if d.get("armed") else "disarmed", ev.tick)
        else:
            self.log.warning("loop event %s at tick %d: %s", ev.kind, ev.tick, d)

    def flush(self, now: float) -> None:
        """The bursts held back, in one line, once a second has passed since the last."""
        ev = self._last_burst
        if ev is None or not self._bursts_pending:
            return
        if now - self._burst_logged_at < _BURST_LOG_PERIOD_S:
            return
        d = ev.detail
        what = (
            "overrun burst"
            if self._bursts_pending == 1
            else f"{self._bursts_pending} overrun bursts since the last line, the last"
        )
        self.log.warning(
            "%s at tick %d: %d slots skipped from tick %d, max %.0f us late",
            what,
            ev.tick,
            d.get("slots", 0),
            d.get("first_tick", ev.tick),
            d.get("max_late_us", float("nan")),
        )
        self._burst_logged_at = now
        self._bursts_pending = 0


class TelemetryPublisher(_Worker):
    """Drains the telemetry ring every 40 ms and publishes full-rate and decimated
    batches, stats a few times a second, and the loop's events as it wrote them (each
    with its exact tick, none lost: the engine's event ring), logging them (EventLog).
    Never blocks: a refused send is counted."""

    def __init__(
        self, ctx: zmq.Context[Any], engine: Engine, endpoint: str, svc: ServiceConfig
    ) -> None:
        super().__init__("rtctl-telemetry")
        self.engine = engine
        self.decimation = svc.decimation
        self.stats_period_s = 1.0 / svc.stats_hz
        self.sock = ctx.socket(zmq.PUB)
        self.sock.linger = 0
        self.sock.sndhwm = 10000  # ~100 s of batches before a stalled subscriber drops
        bind_endpoint(self.sock, endpoint, svc, "service.telemetry_endpoint")
        self.published_rows = 0
        self.dropped_messages = 0
        self.last_seq = -1
        self.events_published = 0
        self.event_log = EventLog()

    def _send(self, topic: bytes, body: bytes) -> None:
        try:
            # Copied (5 us for a batch): a zero-copy send of a body over pyzmq's 64 kB
            # threshold (a batch of 820 rows) hands its freeing to pyzmq's garbage thread,
            # one more Python thread taking the GIL from the command thread.
            self.sock.send_multipart([topic, body], flags=zmq.NOBLOCK)
        except zmq.Again:
            self.dropped_messages += 1

    def _event(self, kind: str, tick: int, detail: dict[str, Any]) -> None:
        self._send(b"event", encode_event(kind, tick, detail))
        self.events_published += 1

    def _publish_rows(self) -> None:
        rows = self.engine.ring.drain()
        n = rows.shape[0]
        if n == 0:
            return
        self._send(b"samples", encode_batch(rows))
        first, last = int(rows[0, TEL_SEQ]), int(rows[-1, TEL_SEQ])
        step = self.decimation
        if last - first == n - 1:  # consecutive ticks (seq only grows): a strided view
            kept = rows[-first % step :: step]
        else:  # the ring dropped rows: pick by seq
            kept = rows[rows[:, TEL_SEQ].astype(np.int64) % step == 0]
        if kept.shape[0]:
            self._send(b"decimated", encode_batch(kept))
        self.published_rows += n
        self.last_seq = last

    def _publish_events(self) -> None:
        """Every event the loop wrote since the last cycle, with its own tick, in order:
        published, and logged (the publisher is the event ring's one consumer)."""
        now = time.monotonic()
        for ev in self.engine.drain_events():
            self._event(ev.kind, ev.tick, ev.detail)
            self.event_log.record(ev, now)
        self.event_log.flush(now)

    def stats_body(self) -> bytes:
        counters = {
            "published_rows": self.published_rows,
            "dropped_messages": self.dropped_messages,
            "ring_dropped": self.engine.ring.overflow,
        }
        return encode_stats(status_dict(self.engine), counters)

    def _run(self) -> None:
        next_stats = time.monotonic()
        ring_dropped = 0
        ring = self.engine.ring
        next_cycle = time.monotonic()
        with self.sock:
            while not self._stop.is_set():
                # A plain sleep, not the stop event's timed wait: half the CPU a wake-up
                # costs (43 us against 78 us here); a stop waits for this cycle's end.
                next_cycle = max(next_cycle + _PUBLISH_PERIOD_S, time.monotonic())
                time.sleep(max(0.0, next_cycle - time.monotonic()))
                if self._stop.is_set():
                    break
                self._publish_rows()
                self._publish_events()
                overflow = int(ring.ctrl[RING_OVERFLOW])  # producer-owned count: a plain read
                if overflow != ring_dropped:
                    ring_dropped = overflow
                    tick = self.engine.status().tick
                    self._event("telemetry_dropped", tick, {"ring_rows": ring_dropped})
                now = time.monotonic()
                if now >= next_stats:
                    next_stats = now + self.stats_period_s
                    self._send(b"stats", self.stats_body())
            self._publish_rows()
            self._publish_events()  # the last ones (the shutdown's mode off) are logged too


def start_authenticator(ctx: zmq.Context[Any], svc: ServiceConfig) -> ThreadAuthenticator | None:
    """CURVE client authentication from the allowed clients' public keys, when needed."""
    if not svc.curve_clients_dir:
        return None
    if not Path(svc.curve_clients_dir).is_dir():
        raise ConfigError(
            "service.curve_clients_dir", f"{svc.curve_clients_dir}: no such directory"
        )
    auth = ThreadAuthenticator(ctx)
    auth.start()
    auth.configure_curve(domain="*", location=svc.curve_clients_dir)
    return auth
