"""The measuring clock both optoNCDT emulators run on, and their lifecycle.

A sensor measures value k at t0 + (k - k0) / rate on CLOCK_MONOTONIC: t0 is when
:meth:`SensorClock.start` ran (k0 = 0), and a rate change re-anchors the clock at the next
value to measure (:meth:`SensorClock._retime`), so the values already due keep their times.
What a value reports comes from the beam-position source, a function of the seconds since
start. The clock keeps its bookkeeping under one lock (the next value to send, injected
error values, a stall and the values it cost) and knows nothing of how values leave: the
Ethernet emulator (:mod:`drivers.emulators.ild2300`) sends packets on TCP, the RS422 one
(:mod:`drivers.emulators.ild_rs422`) writes bytes to a pty, each from threads it names in
:meth:`SensorClock._workers`. A sender that is not a Python thread (a C sender with a
fixed latency: :mod:`drivers.emulators.ild_sender`, through
``Ild2300Emulator(sender="c")``) needs only the clock's anchor (:meth:`SensorClock.anchor`),
:meth:`SensorClock._release` to close what it holds, and an override of
:meth:`SensorClock._retime` that re-anchors it (it, not :attr:`_next_k`, knows the next
value to measure).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any, Generic, Self, TypeVar, overload

from rtctl.closing import Closeable
from rtctl.errors import ConfigError

__all__ = ["MAX_SLEEP_S", "SensorClock", "locked", "require_positive", "stat"]

T = TypeVar("T")

MAX_SLEEP_S = 0.002  # a sending thread looks at requests at least this often


def require_positive(field: str, value: float) -> float:
    """``value`` as a float, or ConfigError naming ``emulator.<field>``."""
    if not value > 0.0:
        raise ConfigError(f"emulator.{field}", f"must be > 0, got {value!r}")
    return float(value)


class locked(Generic[T]):  # noqa: N801 - used like ``property``
    """A read-only property: the attribute ``attr`` of a :class:`SensorClock`, read under
    its lock (a sending or command thread may change it)."""

    def __init__(self, attr: str, doc: str | None = None) -> None:
        self.attr = attr
        self.__doc__ = doc

    @overload
    def __get__(self, obj: None, objtype: Any = None) -> Self: ...
    @overload
    def __get__(self, obj: SensorClock, objtype: Any = None) -> T: ...
    def __get__(self, obj: SensorClock | None, objtype: Any = None) -> Self | T:
        if obj is None:
            return self
        with obj._lock:
            value: T = getattr(obj, self.attr)
            return value


def stat(attr: str, doc: str | None = None) -> locked[int]:
    """A statistic the sending thread counts: :class:`locked` of an int."""
    return locked(attr, doc)


class SensorClock(Closeable):
    """The clock, the position source, error injection, stalls and the threads of one
    emulated sensor; ``start()`` it or use it as a context manager."""

    def __init__(
        self,
        *,
        measrate_hz: float,
        measuring_range_mm: float,
        position: Callable[[float], float] | None,
        mid_range: float,
    ) -> None:
        """``position(t_s)``: what value k reports, at ``t_s`` seconds after start;
        without one, ``mid_range`` (in the units ``position`` would return)."""
        self._rate_hz = require_positive("measrate_hz", measrate_hz)
        self._range_mm = require_positive("measuring_range_mm", measuring_range_mm)
        self._position = position or (lambda t_s: mid_range)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._stalled = threading.Event()
        self._threads: list[threading.Thread] = []
        self._started = False
        # value k is due at _t0_ns + (k - _k0) / rate; positions count from _start_ns
        self._start_ns = self._t0_ns = time.monotonic_ns()
        self._k0 = 0
        self._next_k = 0
        self._error_raw = 0
        self._error_left = 0
        self._stall_until_ns = 0
        self._skipped = 0

    # -- lifecycle ---------------------------------------------------------------------
    def _workers(self) -> Iterable[tuple[Callable[[], None], str]]:
        """The threads to start: (target, name) pairs."""
        raise NotImplementedError

    def _interrupt(self) -> None:
        """Wake the threads from a blocking call, once the stop is set (the default: none
        blocks longer than :data:`MAX_SLEEP_S`)."""

    def _release(self) -> None:
        """Close what the emulator holds, once its threads have ended."""

    def start(self) -> Self:
        """Start the clock (value 0 is due now) and the threads; a second call does nothing."""
        if self._started:
            return self
        self._started = True
        with self._lock:
            self._start_ns = self._t0_ns = time.monotonic_ns()
        for target, name in self._workers():
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        return self

    def close(self) -> None:
        """Stop the threads and release what the emulator holds. Idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._interrupt()
        for thread in self._threads:
            thread.join(timeout=5.0)
        self._release()

    def _enter(self) -> None:
        self.start()

    # -- the clock ---------------------------------------------------------------------
    measrate_hz = locked[float]("_rate_hz", "Values measured per second (MEASRATE).")
    measuring_range_mm = locked[float]("_range_mm", "The sensor model's measuring range.")

    def anchor(self) -> tuple[int, int, float]:
        """(t0_ns, k0, rate_hz): value k is due at t0_ns + (k - k0) / rate_hz."""
        with self._lock:
            return self._t0_ns, self._k0, self._rate_hz

    def due_ns(self, k: int) -> int:
        """When value k is measured (CLOCK_MONOTONIC ns), at the current rate."""
        with self._lock:
            return self._due_ns(k)

    def _due_ns(self, k: int) -> int:
        return self._t0_ns + math.ceil((k - self._k0) * 1e9 / self._rate_hz)

    def _values_due(self, now_ns: int) -> int:
        """How many values (from k = 0) are due by ``now_ns``."""
        return self._k0 + math.floor((now_ns - self._t0_ns) * self._rate_hz / 1e9) + 1

    def _retime(self, rate_hz: float) -> None:
        """Measure at ``rate_hz`` from now: the next value is due one new period on."""
        now = time.monotonic_ns()
        with self._lock:
            self._k0, self._t0_ns = self._next_k, now
            self._rate_hz = rate_hz

    def _position_at(self, k: int) -> float:
        """What value k reports (under the lock): the source at its measuring time."""
        return self._position((self._due_ns(k) - self._start_ns) / 1e9)

    def _sleep_until(self, wake_ns: int) -> None:
        """Sleep towards ``wake_ns``, at most :data:`MAX_SLEEP_S`; a stop ends it."""
        delay_s = (wake_ns - time.monotonic_ns()) / 1e9
        if delay_s > 0:
            self._stop.wait(min(delay_s, MAX_SLEEP_S))

    # -- faults ------------------------------------------------------------------------
    def _inject(self, raw: int, n: int) -> None:
        with self._lock:
            self._error_raw, self._error_left = raw, max(0, n)

    def _take_error(self) -> int | None:
        """The injected raw word for the next value, if one is left (under the lock)."""
        if self._error_left <= 0:
            return None
        self._error_left -= 1
        return self._error_raw

    errors_left = stat("_error_left", "Injected error values still to send.")

    def stall(self, seconds: float) -> None:
        """Send nothing for ``seconds``; the values due meanwhile are lost (the counter,
        where there is one, jumps). ``stall(0)`` ends a stall."""
        with self._lock:
            self._stalled.clear()
            self._stall_until_ns = time.monotonic_ns() + max(1, int(seconds * 1e9))

    def wait_stalled(self, timeout_s: float) -> bool:
        """True once the sender has seen the stall: everything it sent before is counted,
        and nothing more comes until the stall ends."""
        return self._stalled.wait(timeout_s)

    def _due_unless_stalled(self, now_ns: int, step: int = 1) -> int | None:
        """How many values are due by ``now_ns`` (under the lock); None while a stall
        lasts. The first call after a stall skips the values it cost, in whole ``step``s
        (a packet's frames), and counts them."""
        if now_ns < self._stall_until_ns:
            self._stalled.set()
            return None
        due = self._values_due(now_ns)
        if self._stall_until_ns:  # a stall just ended: its values are lost
            skip = max(0, due - self._next_k) // step * step
            self._next_k += skip
            self._skipped += skip
            self._stall_until_ns = 0
        return due
