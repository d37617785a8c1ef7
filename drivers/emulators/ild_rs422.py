"""An optoNCDT 2300 RS422 output on a pseudo-terminal: the real tty boundary.

``os.openpty()`` gives a master (the emulator writes the sensor's bytes there) and a
slave, a real tty that :class:`drivers.ild_rs422.Rs422Port` opens by path (:attr:`device`)
with pyserial, as it opens ``/dev/ttyUSB0`` on the rig: same termios set-up, same
non-blocking ``read``. The sensor's clock (:mod:`drivers.emulators.sensor_clock`) runs
from :meth:`start`: value k is due at t0 + k / rate on CLOCK_MONOTONIC; each pass writes
every value due (several per write, as a UART's FIFO delivers them in bursts) and sleeps
until the next one.

A pty has no baud rate: the rate pyserial sets is accepted and ignored, bytes move as
fast as both sides go, and the pacing is the emulator's clock alone. On the rig a value
takes 33 bits of line time (36 us at 921.6 kBaud), and a USB adapter adds its own
batching (an FTDI's latency timer); neither is emulated.

Serial has no back-pressure: a write the pty cannot take whole is cut short and the rest
is lost (:attr:`bytes_dropped`), as a UART overruns when nobody reads.

Fault injection (thread-safe, effective from the next value): :meth:`inject_error`,
:meth:`drop_byte`, :meth:`stall`. :meth:`close` closes the master: the port then hangs up.
"""

from __future__ import annotations

import math
import os
import time
import tty
from collections.abc import Callable, Iterable

from drivers.emulators.sensor_clock import SensorClock, stat
from drivers.ild_rs422 import encode_frame, encode_value
from rtctl.rt.realtime import set_timer_slack

__all__ = ["Ild2300Rs422Emulator"]

_MAX_VALUES_PER_WRITE = 64  # a late writer still sees requests promptly
# What the emulator sends for a position it cannot report (ILD1420 codes; unverified
# for the 2300): nearer than the start of the range, beyond its end, or not a number.
_PEAK_BEFORE, _PEAK_BEHIND, _NOT_CALCULABLE = 262077, 262078, 262080


class Ild2300Rs422Emulator(SensorClock):
    """An emulated ILD2300 sending distances over a pty; ``start()`` it or use it as a
    context manager. ``position_mm(t_s)`` gives the distance from the start of the
    measuring range at ``t_s`` seconds after start (default: mid-range)."""

    def __init__(
        self,
        *,
        measrate_hz: float = 20_000.0,
        measuring_range_mm: float = 20.0,
        position_mm: Callable[[float], float] | None = None,
    ) -> None:
        super().__init__(
            measrate_hz=measrate_hz,
            measuring_range_mm=measuring_range_mm,
            position=position_mm,
            mid_range=measuring_range_mm / 2,
        )
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line editing, 8 bits through, until pyserial
        os.set_blocking(self._master, False)
        self._device = os.ttyname(self._slave)
        self._drop_index = -1
        self._values_sent = 0
        self._bytes_sent = 0
        self._bytes_dropped = 0

    # -- lifecycle ---------------------------------------------------------------------
    def _workers(self) -> Iterable[tuple[Callable[[], None], str]]:
        return ((self._run, "ild-rs422"),)

    def _release(self) -> None:
        """Close the pty: the port hangs up."""
        os.close(self._master)
        os.close(self._slave)

    # -- properties --------------------------------------------------------------------
    @property
    def device(self) -> str:
        """The slave tty's path (``/dev/pts/N``), for ``Rs422Port(device, ...)``."""
        return self._device

    values_sent = stat("_values_sent", "Values written (one that lost a byte included).")
    bytes_sent = stat("_bytes_sent", "Bytes the pty took.")
    bytes_dropped = stat("_bytes_dropped", "Bytes lost because the pty was full.")
    values_skipped = stat("_skipped", "Values measured during stalls but never sent.")
    value_due_ns = SensorClock.due_ns

    # -- fault injection ---------------------------------------------------------------
    def inject_error(self, code: int, n: int) -> None:
        """The next ``n`` values carry the 18-bit ``code`` instead of a distance
        (``n = 0`` ends an injection early)."""
        encode_frame(code)  # validates the code
        self._inject(code, n)

    def drop_byte(self, index: int = 1) -> None:
        """The next value loses its byte ``index`` (0 L, 1 M, 2 H) on the way."""
        if index not in (0, 1, 2):
            raise ValueError(f"a value has bytes 0..2, got {index!r}")
        with self._lock:
            self._drop_index = index

    @property
    def drop_pending(self) -> bool:
        """A :meth:`drop_byte` request not yet applied to a value."""
        with self._lock:
            return self._drop_index >= 0

    # -- the writer --------------------------------------------------------------------
    def _raw(self, k: int) -> int:
        """Value k's 18-bit word (under the lock)."""
        error = self._take_error()
        if error is not None:
            return error
        x_mm = float(self._position_at(k))
        if not math.isfinite(x_mm):
            return _NOT_CALCULABLE
        try:
            return encode_value(x_mm, self._range_mm)
        except ValueError:  # beyond the back-up zones
            return _PEAK_BEFORE if x_mm < 0.0 else _PEAK_BEHIND

    def _frame(self, k: int) -> bytes:
        frame = encode_frame(self._raw(k))
        if self._drop_index >= 0:
            i, self._drop_index = self._drop_index, -1
            frame = frame[:i] + frame[i + 1 :]
        return frame

    def _run(self) -> None:
        set_timer_slack(1)
        while not self._stop.is_set():
            now = time.monotonic_ns()
            with self._lock:
                due = self._due_unless_stalled(now)
                if due is None:
                    wake_ns = self._stall_until_ns
                    data, n = b"", 0
                else:
                    n = min(due - self._next_k, _MAX_VALUES_PER_WRITE)
                    data = b"".join(self._frame(k) for k in range(self._next_k, self._next_k + n))
                    self._next_k += n
                    wake_ns = self._due_ns(self._next_k)
            if data:
                try:
                    written = os.write(self._master, data)
                except BlockingIOError:
                    written = 0
                except OSError:
                    return  # the pty is gone
                with self._lock:
                    self._values_sent += n
                    self._bytes_sent += written
                    self._bytes_dropped += len(data) - written
            self._sleep_until(wake_ns)
