"""What the sweep drives: the paced loop, in this process or in the daemon.

The sweep needs five things of a loop: take a voltage reference (and say at which tick it
did), take a mode and arming, give its telemetry rows, and say whether it tripped or
stopped. ``EngineTarget`` is an Engine in this process (``rtctl identify``);
``DaemonTarget`` is the running daemon over its command and telemetry sockets
(``rtctl identify --connect``): the same loop, the same limits, the same trips.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any, Protocol

import numpy as np

from rtctl.client import Client
from rtctl.engine.engine import Engine
from rtctl.errors import CommandError, IdentificationError
from rtctl.kernels.layout import TEL_FLAGS, TEL_SEQ, TEL_SIZE
from rtctl.physics.reference import VoltageWave
from rtctl.protocol.codes import flags_trip
from rtctl.protocol.telemetry import Subscriber, TelemetryBatch, trip_name
from rtctl.schema import to_dict

__all__ = ["DaemonTarget", "EngineTarget", "SweepTarget"]

_APPLY_TIMEOUT_S = 2.0
_POLL_S = 0.002


class SweepTarget(Protocol):
    """A running paced loop the sweep can drive (see the module docstring)."""

    def publish_voltage(self, wave: VoltageWave, blend_s: float, start_s: float) -> int:
        """Play ``wave``, blended from the one before over ``blend_s``; the tick at which
        the loop took it. ``start_s``: the loop time its sine counts from (nan: the tick
        that takes it; a target may ignore it). Raises IdentificationError if the loop
        did not take it."""
        ...

    def set_mode(self, mode: str) -> None: ...

    def set_armed(self, armed: bool) -> None: ...

    def drain(self) -> np.ndarray:
        """Telemetry rows (n, TEL_SIZE) that arrived since the last call."""
        ...

    def wait_tick(self, tick: int, timeout_s: float) -> None:
        """Return once the loop ran ``tick`` (or the timeout passed); rows are dropped."""
        ...

    @property
    def tripped(self) -> str:
        """The trip reason, "" while not tripped."""
        ...

    @property
    def running(self) -> bool: ...


class EngineTarget:
    """An Engine in this process; the sweep is its only telemetry consumer."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine

    def publish_voltage(self, wave: VoltageWave, blend_s: float, start_s: float) -> int:
        # A sine counted from the old one's start (start_s) is the same sine rescaled: the
        # blend then changes only its amplitude.
        seq = self.engine.publish_voltage(wave, blend_s, None if math.isnan(start_s) else start_s)
        tick = self.engine.applied_tick(seq, timeout_s=_APPLY_TIMEOUT_S)
        if tick is None:
            raise IdentificationError(
                f"the loop did not take the new voltage within {_APPLY_TIMEOUT_S:g} s"
            )
        return tick

    def set_mode(self, mode: str) -> None:
        self.engine.set_mode(mode)

    def set_armed(self, armed: bool) -> None:
        self.engine.set_armed(armed)

    def drain(self) -> np.ndarray:
        return self.engine.ring.drain()

    def wait_tick(self, tick: int, timeout_s: float) -> None:
        self.engine.wait_for("tick", tick, timeout_s)

    @property
    def tripped(self) -> str:
        return self.engine.status().trip_reason if self.engine.tripped else ""

    @property
    def running(self) -> bool:
        return self.engine.running


class DaemonTarget:
    """The daemon, through a Client and a Subscriber to its full-rate ``samples`` topic.
    The trip state comes with every row (its flags), so no status poll is needed."""

    def __init__(self, client: Client, subscriber: Subscriber) -> None:
        self.client = client
        self.subscriber = subscriber
        self._trip = 0
        self._last_seq = -1

    def _call(self, what: str, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> int:
        try:
            fn(*args, **kwargs)
        except CommandError as exc:
            raise IdentificationError(f"the daemon refused {what}: {exc}") from None
        return int(self.client.last_tick or 0)

    def publish_voltage(self, wave: VoltageWave, blend_s: float, start_s: float) -> int:
        # start_s is not part of the protocol: each wave starts where the daemon takes it.
        # The protocol's set_voltage has one duration for the sine's own ramp-in and the
        # blend from the previous wave: the blend's.
        wave = replace(wave, ramp_s=max(wave.ramp_s, blend_s))
        return self._call("the voltage", self.client.set_voltage, **to_dict(wave))

    def set_mode(self, mode: str) -> None:
        self._call(f"mode {mode}", self.client.set_mode, mode)

    def set_armed(self, armed: bool) -> None:
        self._call("arming", self.client.arm if armed else self.client.disarm)

    def drain(self) -> np.ndarray:
        chunks = []
        while True:
            msg = self.subscriber.recv(0.0)
            if msg is None:
                break
            topic, body = msg
            if topic == "samples" and isinstance(body, TelemetryBatch):
                rows = body.rows()
                if rows.shape[0]:
                    chunks.append(rows)
                    self._last_seq = int(rows[-1, TEL_SEQ])
                    self._trip = flags_trip(int(rows[-1, TEL_FLAGS]))
        return np.concatenate(chunks) if chunks else np.zeros((0, TEL_SIZE))

    def wait_tick(self, tick: int, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while self._last_seq < tick and time.monotonic() < deadline:
            self.drain()
            time.sleep(_POLL_S)

    @property
    def tripped(self) -> str:
        return trip_name(self._trip) if self._trip else ""

    @property
    def running(self) -> bool:
        return True  # a daemon that stopped publishes nothing: the sweep's wait times out
