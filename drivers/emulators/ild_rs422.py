"""An optoNCDT 2300 RS422 output on a pseudo-terminal: the real tty boundary.

``os.openpty()`` gives a master (the emulator writes the sensor's bytes there) and a
slave, a real tty that :class:`drivers.ild_rs422.Rs422Port` opens by path (:attr:`device`)
with pyserial, as it opens ``/dev/ttyUSB0`` on the rig: same termios set-up, same
non-blocking ``read``. The sensor's clock runs from :meth:`start`: value k is due at
t0 + k / rate on CLOCK_MONOTONIC; each pass writes every value due (several per write,
as a UART's FIFO delivers them in bursts) and sleeps until the next one.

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
import threading
import time
import tty
from collections.abc import Callable

from drivers.ild_rs422 import encode_frame, encode_value
from rtctl.closing import Closeable
from rtctl.errors import ConfigError
from rtctl.rt.realtime import set_timer_slack

__all__ = ["Ild2300Rs422Emulator"]

_MAX_SLEEP_S = 0.002  # the writer looks at requests at least this often
_MAX_VALUES_PER_WRITE = 64  # a late writer still sees requests promptly
# What the emulator sends for a position it cannot report (ILD1420 codes; unverified
# for the 2300): nearer than the start of the range, beyond its end, or not a number.
_PEAK_BEFORE, _PEAK_BEHIND, _NOT_CALCULABLE = 262077, 262078, 262080


class Ild2300Rs422Emulator(Closeable):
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
        if not measrate_hz > 0.0:
            raise ConfigError("emulator.measrate_hz", f"must be > 0, got {measrate_hz!r}")
        if not measuring_range_mm > 0.0:
            raise ConfigError(
                "emulator.measuring_range_mm", f"must be > 0, got {measuring_range_mm!r}"
            )
        mid_mm = measuring_range_mm / 2
        self._position_mm = position_mm or (lambda t_s: mid_mm)
        self._rate_hz = float(measrate_hz)
        self._range_mm = float(measuring_range_mm)
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line editing, 8 bits through, until pyserial
        os.set_blocking(self._master, False)
        self._device = os.ttyname(self._slave)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._stalled = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0_ns = time.monotonic_ns()
        self._next_k = 0
        # faults
        self._error_raw = 0
        self._error_left = 0
        self._drop_index = -1
        self._stall_until_ns = 0
        # statistics
        self._values_sent = 0
        self._bytes_sent = 0
        self._bytes_dropped = 0
        self._values_skipped = 0
        self._closed = False

    # -- lifecycle ---------------------------------------------------------------------
    def start(self) -> Ild2300Rs422Emulator:
        if self._thread is None:
            with self._lock:
                self._t0_ns = time.monotonic_ns()
            self._thread = threading.Thread(target=self._run, name="ild-rs422", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop writing and close the pty (the port hangs up). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        os.close(self._master)
        os.close(self._slave)

    def _enter(self) -> None:
        self.start()

    # -- properties --------------------------------------------------------------------
    @property
    def device(self) -> str:
        """The slave tty's path (``/dev/pts/N``), for ``Rs422Port(device, ...)``."""
        return self._device

    @property
    def measrate_hz(self) -> float:
        return self._rate_hz

    @property
    def measuring_range_mm(self) -> float:
        return self._range_mm

    @property
    def values_sent(self) -> int:
        """Values written (a value that lost a byte to :meth:`drop_byte` included)."""
        with self._lock:
            return self._values_sent

    @property
    def bytes_sent(self) -> int:
        """Bytes the pty took."""
        with self._lock:
            return self._bytes_sent

    @property
    def bytes_dropped(self) -> int:
        """Bytes lost because the pty was full (nobody read)."""
        with self._lock:
            return self._bytes_dropped

    @property
    def values_skipped(self) -> int:
        """Values measured during stalls but never sent."""
        with self._lock:
            return self._values_skipped

    def value_due_ns(self, k: int) -> int:
        """When value k is measured (CLOCK_MONOTONIC ns)."""
        with self._lock:
            return self._due_ns(k)

    # -- fault injection ---------------------------------------------------------------
    def inject_error(self, code: int, n: int) -> None:
        """The next ``n`` values carry the 18-bit ``code`` instead of a distance
        (``n = 0`` ends an injection early)."""
        encode_frame(code)  # validates the code
        with self._lock:
            self._error_raw, self._error_left = code, max(0, n)

    @property
    def errors_left(self) -> int:
        """Injected error values still to send."""
        with self._lock:
            return self._error_left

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

    def stall(self, seconds: float) -> None:
        """Send nothing for ``seconds``; the values due meanwhile are lost. ``stall(0)``
        ends a stall."""
        with self._lock:
            self._stalled.clear()
            self._stall_until_ns = time.monotonic_ns() + max(1, int(seconds * 1e9))

    def wait_stalled(self, timeout_s: float) -> bool:
        """True once the writer has seen the stall: everything it wrote before is in
        :attr:`bytes_sent`, and nothing more comes until the stall ends."""
        return self._stalled.wait(timeout_s)

    # -- the writer --------------------------------------------------------------------
    def _due_ns(self, k: int) -> int:
        return self._t0_ns + math.ceil(k * 1e9 / self._rate_hz)

    def _values_due(self, now_ns: int) -> int:
        """How many values (from k = 0) are due by ``now_ns``."""
        return math.floor((now_ns - self._t0_ns) * self._rate_hz / 1e9) + 1

    def _raw(self, k: int) -> int:
        """Value k's 18-bit word (under the lock)."""
        if self._error_left > 0:
            self._error_left -= 1
            return self._error_raw
        x_mm = float(self._position_mm((self._due_ns(k) - self._t0_ns) / 1e9))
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
                if now < self._stall_until_ns:
                    self._stalled.set()
                    wake_ns = self._stall_until_ns
                    data, n = b"", 0
                else:
                    due = self._values_due(now)
                    if self._stall_until_ns:  # a stall just ended: its values are lost
                        skip = max(0, due - self._next_k)
                        self._next_k += skip
                        self._values_skipped += skip
                        self._stall_until_ns = 0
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
            delay_s = (wake_ns - time.monotonic_ns()) / 1e9
            if delay_s > 0:
                self._stop.wait(min(delay_s, _MAX_SLEEP_S))
