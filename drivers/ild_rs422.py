"""The optoNCDT 2300 (ILD2300) RS422 measurement output, parsed in compiled code.

The RS422 alternative to the Ethernet stream of :mod:`drivers.ild_stream`: 8N1, each
value in three bytes sent L, M, H. The two top bits of each byte say which byte it is
(L ``00``, M ``01``, H ``1x``), the six low bits carry data, so a value has 18 bits:
``raw = L[5:0] | M[5:0] << 6 | H[5:0] << 12``. There is no checksum and no counter: a
lost byte shows only as a byte out of place, and :func:`rs422_feed` then skips to the
next L byte, so one lost or corrupt byte costs at most the one value it belonged to. A
corruption that keeps the flag bits is invisible (as on the sensor's own link).

Sources:

* optoNCDT 2300 operating instructions (easymanua.ls), 9.1 (p. 94): unsigned raw
  values, 16 bits per distance, 0..65519 valid: 0..642 SMR back-up, 643..64876 measuring
  range, 64877..65519 EMR back-up; ``x = (d * 1.02 / 65520 - 0.01) * MR`` from the start
  of the range (with mastering: ``- 0.51``); one or two values per measurement. P. 57,
  Fig. 32 (baud rate with synchronization, ``BR > 33 * MR * m / ODR / a``): 33 bits on
  the line per value (3 bytes of 11 bits), so without output reduction the baud rate
  must exceed ``33 * rate * values``: more than 660 kBaud at 20 kHz.
* optoNCDT 1420 operating instructions, 8.2 (p. 84): the 3-byte layout and flag bits
  above, the L, M, H order, 8N1, error values coded with 18 bits, RS422 up to 1 MBaud
  (factory 921.6 kBaud); bit 6 of the H byte (the manual's footnote says bit 7, which
  cannot be, as bit 7 marks the H byte) is 0 for the first value of a block and 1 for
  additional values. P. 66 ("additional information transmitted in the distance
  value"): the error values of :data:`ERROR_CODES`.

Not verified for the 2300 (configuration or documented defaults, not buried constants):
the byte layout and the H bit 6 meaning (taken from the 1420); the error codes (from the
1420; any raw value >= 65520 is treated as an error, as the 2300 documents no distance
there, configurable with ``error_min_raw`` for mastering, whose distances may use 18
bits); the baud rates the sensor offers (:data:`BAUD_RATES`).

:func:`rs422_poll` drains a non-blocking tty with libc ``read`` inside the 20 kHz tick:
no Python, no allocation, bounded work. Everything the tick needs lives in one int64
array (``RS_*`` indices).
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import importlib
import os
import termios
import time
from typing import Any

import numpy as np

from drivers.ild_stream import CONN_ERROR, CONN_OK, SensorReader, read_failed
from rtctl.errors import ConfigError, DriverError
from rtctl.kernels.clock import now_ns as _clock_ns
from rtctl.kernels.jit import io_kernel, kernel
from rtctl.kernels.libc import function

__all__ = [
    "BAUD_RATES",
    "BITS_PER_VALUE",
    "BYTES_PER_VALUE",
    "CONN_ERROR",
    "CONN_OK",
    "DIGITS_FULL_SCALE",
    "DIGIT_MAX",
    "EMR_DIGIT",
    "ERROR_CODES",
    "ERROR_MIN_RAW",
    "RAW_MAX",
    "RS_ADDITIONAL",
    "RS_BYTES",
    "RS_CAPACITY",
    "RS_CONN",
    "RS_DROPPED_BYTES",
    "RS_ERRNO",
    "RS_ERROR",
    "RS_ERROR_MIN",
    "RS_ERROR_VALUES",
    "RS_EXTRA_RAW",
    "RS_FILL",
    "RS_LOST_SYNC",
    "RS_NEW",
    "RS_OVERFLOWS",
    "RS_PERIOD_NS",
    "RS_POLL_LIMITED",
    "RS_POLL_MAX_BYTES",
    "RS_POLL_MAX_CALLS",
    "RS_RAW",
    "RS_READ_CALLS",
    "RS_SEARCHING",
    "RS_SIZE",
    "RS_SKIPPED_BYTES",
    "RS_VALUES",
    "RS_VALUE_NS",
    "SMR_DIGIT",
    "STAT_INDICES",
    "Rs422Port",
    "decode_value",
    "encode_frame",
    "encode_value",
    "error_name",
    "min_baud",
    "rs422_feed",
    "rs422_poll",
    "rs422_reset",
    "rs422_state",
    "rs422_stats",
]

BYTES_PER_VALUE = 3
BITS_PER_VALUE = 33  # 3 bytes of 11 bits on the line: the 2300 manual's figure (8N1 is 10)
RAW_MAX = (1 << 18) - 1
DIGITS_FULL_SCALE = 65520  # the formula's divisor
DIGIT_MAX = 65519  # the largest distance digit ("16 bit - 16")
SMR_DIGIT = 643  # the first digit inside the measuring range (start)
EMR_DIGIT = 64876  # the last digit inside the measuring range (end), per the manual
ERROR_MIN_RAW = DIGIT_MAX + 1  # no distance above 65519 without mastering
ERROR_CODES: dict[int, str] = {  # ILD1420 manual 7.5.2; unverified for the 2300
    262075: "data amount too big for the selected baud rate",
    262076: "no peak",
    262077: "peak before the measuring range",
    262078: "peak behind the measuring range",
    262080: "measurement value cannot be calculated",
    262081: "peak too wide",
    262082: "laser off",
}
# Baud rates this driver accepts (unverified for the 2300: the 1420 offers 9.6 kBaud to
# 1 MBaud, factory 921.6 kBaud). Non-standard rates (691200) need an adapter whose Linux
# driver takes arbitrary rates (pyserial sets them with BOTHER).
BAUD_RATES: tuple[int, ...] = (
    9600,
    115200,
    230400,
    460800,
    691200,
    921600,
    1000000,
    1500000,
    2000000,
    3000000,
    3500000,
    4000000,
)
_H_ADDITIONAL = 0x40  # H byte bit 6: an additional value of the block (not the first)

# --- parse state indices (int64 array built by rs422_state) ----------------------------
# configuration, written once by rs422_state
RS_CAPACITY = 0  # bytes of buf the parser may use
RS_PERIOD_NS = 1  # sensor period, ns (from the measuring rate; for the consumer's age checks)
RS_ERROR_MIN = 2  # raw values >= this are error values
RS_POLL_MAX_BYTES = 3  # rs422_poll stops after this many bytes in one call
RS_POLL_MAX_CALLS = 4  # ... or after this many read calls
# parser state
RS_FILL = 5  # bytes of an incomplete value carried over at the front of buf (0..2)
RS_SEARCHING = 6  # 1 until a value decodes: at the start, and after a byte out of place
# counters (totals since rs422_state)
RS_BYTES = 7  # bytes fed
RS_VALUES = 8  # complete values decoded (first and additional)
RS_LOST_SYNC = 9  # times sync was lost once held (a byte lost, corrupt or noise)
RS_SKIPPED_BYTES = 10  # bytes skipped to get in sync (also a start in mid-value)
RS_ERROR_VALUES = 11  # first values that are error values
RS_ADDITIONAL = 12  # additional values (H bit 6 set): not the distance, only counted
RS_OVERFLOWS = 13  # feeds that claimed more bytes than the buffer holds
RS_DROPPED_BYTES = 14  # bytes dropped by overflows
# the newest first value (the distance when only DIST1 is output)
RS_RAW = 15  # its raw 18-bit value: a distance digit or an error code
RS_ERROR = 16  # 1 if RS_RAW is an error value
RS_VALUE_NS = 17  # host time (CLOCK_MONOTONIC ns) the bytes completing it were read
RS_NEW = 18  # first values decoded since the consumer last set it to 0
RS_EXTRA_RAW = 19  # the newest additional value, -1 before any
# the port (rs422_poll)
RS_CONN = 20  # CONN_OK or CONN_ERROR
RS_ERRNO = 21  # errno of the failed read (CONN_ERROR)
RS_READ_CALLS = 22  # read system calls made
RS_POLL_LIMITED = 23  # polls that stopped at their work bound with data maybe left
RS_SIZE = 24

STAT_INDICES: dict[str, int] = {
    "bytes": RS_BYTES,
    "values": RS_VALUES,
    "lost_sync": RS_LOST_SYNC,
    "skipped_bytes": RS_SKIPPED_BYTES,
    "error_values": RS_ERROR_VALUES,
    "additional": RS_ADDITIONAL,
    "overflows": RS_OVERFLOWS,
    "dropped_bytes": RS_DROPPED_BYTES,
    "conn": RS_CONN,
    "errno": RS_ERRNO,
    "read_calls": RS_READ_CALLS,
    "poll_limited": RS_POLL_LIMITED,
    "fill": RS_FILL,
}


# --- Python reference -------------------------------------------------------------------
def _check_range(measuring_range_mm: float) -> None:
    if not measuring_range_mm > 0.0:
        raise ValueError(f"measuring range must be > 0 mm, got {measuring_range_mm!r}")


def decode_value(
    raw18: int, measuring_range_mm: float, *, error_min_raw: int = ERROR_MIN_RAW
) -> float | None:
    """Distance in mm from the start of the measuring range; None for an error value.

    The back-up zones are valid distances too: 0..642 decode below 0, 64877..65519 up to
    1.01 x MR (the manual ends the range at 64876, one digit early: 64877 decodes to
    0.99999 x MR, 64878 is the first past it)."""
    _check_range(measuring_range_mm)
    if not 0 <= raw18 <= RAW_MAX:
        raise ValueError(f"an RS422 value has 18 bits, got {raw18!r}")
    if raw18 >= error_min_raw:
        return None
    return (raw18 * 1.02 / DIGITS_FULL_SCALE - 0.01) * measuring_range_mm


def encode_value(x_mm: float, measuring_range_mm: float) -> int:
    """The digit the sensor sends for ``x_mm`` (inverse of :func:`decode_value`).

    Raises ValueError beyond the back-up zones: there the sensor sends an error code
    (peak before/behind the measuring range) instead."""
    _check_range(measuring_range_mm)
    digit = round((x_mm / measuring_range_mm + 0.01) * DIGITS_FULL_SCALE / 1.02)
    if not 0 <= digit <= DIGIT_MAX:
        raise ValueError(
            f"{x_mm!r} mm is outside what a {measuring_range_mm:g} mm sensor reports "
            f"(digit {digit}, allowed 0..{DIGIT_MAX})"
        )
    return int(digit)


def encode_frame(raw18: int, *, additional: bool = False) -> bytes:
    """The three bytes (L, M, H) of one value; ``additional`` sets H bit 6."""
    if not 0 <= raw18 <= RAW_MAX:
        raise ValueError(f"an RS422 value has 18 bits, got {raw18!r}")
    h = 0x80 | (_H_ADDITIONAL if additional else 0) | (raw18 >> 12) & 0x3F
    return bytes((raw18 & 0x3F, 0x40 | (raw18 >> 6) & 0x3F, h))


def error_name(raw18: int, *, error_min_raw: int = ERROR_MIN_RAW) -> str:
    """What a raw value means if it is an error value; "" for a distance digit."""
    if raw18 in ERROR_CODES:
        return ERROR_CODES[raw18]
    if raw18 >= error_min_raw:
        return f"unknown error value {raw18}"
    return ""


def min_baud(measrate_hz: float, values_per_measurement: int = 1) -> float:
    """The baud rate the link must exceed to carry every value (33 bits each)."""
    return BITS_PER_VALUE * measrate_hz * values_per_measurement


def rs422_state(
    measrate_hz: float,
    capacity_bytes: int = 4096,
    *,
    error_min_raw: int = ERROR_MIN_RAW,
    poll_max_bytes: int | None = None,
    poll_max_calls: int = 16,
) -> np.ndarray:
    """A fresh parse state (buffer: ``np.zeros(capacity_bytes, np.uint8)``).

    4096 bytes hold 68 ms of values at 20 kHz. :func:`rs422_poll` reads at most
    ``poll_max_bytes`` (default 4 buffer-fulls) in ``poll_max_calls`` reads per call.
    """
    if not measrate_hz > 0.0:
        raise ConfigError("driver.rig.laser.measrate_khz", f"must be > 0, got {measrate_hz!r}")
    if capacity_bytes < 2 * BYTES_PER_VALUE:
        raise ConfigError(
            "driver.rig.laser.rs422_buffer_bytes", f"at least 6 bytes, got {capacity_bytes}"
        )
    if not 0 < error_min_raw <= RAW_MAX + 1:
        raise ConfigError(
            "driver.rig.laser.rs422_error_min_raw", f"1..{RAW_MAX + 1}, got {error_min_raw}"
        )
    rs = np.zeros(RS_SIZE, dtype=np.int64)
    rs[RS_CAPACITY] = capacity_bytes
    rs[RS_PERIOD_NS] = round(1e9 / measrate_hz)
    rs[RS_ERROR_MIN] = error_min_raw
    rs[RS_POLL_MAX_BYTES] = poll_max_bytes if poll_max_bytes else 4 * capacity_bytes
    rs[RS_POLL_MAX_CALLS] = max(1, poll_max_calls)
    rs[RS_SEARCHING] = 1  # the first bytes may start mid-value: no loss of sync yet
    rs[RS_RAW] = -1
    rs[RS_EXTRA_RAW] = -1
    return rs


def rs422_reset(rs: np.ndarray) -> None:
    """Forget the carried-over bytes and the port status, for a reopened port; the
    counters stay, and the first bytes may again start mid-value."""
    for i in (RS_FILL, RS_CONN, RS_ERRNO):
        rs[i] = 0
    rs[RS_SEARCHING] = 1


def rs422_stats(rs: np.ndarray) -> dict[str, int]:
    """The named counters of a parse state (:data:`STAT_INDICES`)."""
    return {name: int(rs[i]) for name, i in STAT_INDICES.items()}


# --- compiled parser ------------------------------------------------------------------
@kernel
def rs422_feed(buf: np.ndarray, rs: np.ndarray, n_new: int, now_ns: int) -> int:
    """Parse ``buf[RS_FILL:RS_FILL+n_new]`` after the carried-over bytes; the first values
    (distances) decoded.

    Every complete value updates the counters, first values also RS_RAW, RS_ERROR,
    RS_VALUE_NS (= ``now_ns``, when the bytes arrived) and RS_NEW. A byte whose flags do
    not fit its place starts a skip to the next L byte; an incomplete but well-formed
    value (L, or L M) moves to the front of ``buf`` and waits for its rest, so how the
    stream is split between calls changes nothing.
    """
    cap = min(rs[RS_CAPACITY], buf.shape[0])
    end = rs[RS_FILL] + n_new
    rs[RS_BYTES] += n_new
    if end > cap:  # the caller wrote past the capacity: keep what fits
        rs[RS_OVERFLOWS] += 1
        rs[RS_DROPPED_BYTES] += end - cap
        end = cap
    err_min = rs[RS_ERROR_MIN]
    pos = 0
    decoded = 0
    while pos < end:
        avail = end - pos
        b0 = np.int64(buf[pos])
        ok = (b0 >> 6) == 0
        b1 = np.int64(0)
        b2 = np.int64(0)
        if ok and avail >= 2:
            b1 = np.int64(buf[pos + 1])
            ok = (b1 >> 6) == 1
        if ok and avail >= 3:
            b2 = np.int64(buf[pos + 2])
            ok = (b2 >> 7) == 1
        if ok:
            if avail < 3:
                break  # a well-formed start: wait for the rest
            raw = (b0 & 0x3F) | ((b1 & 0x3F) << 6) | ((b2 & 0x3F) << 12)
            rs[RS_SEARCHING] = 0
            rs[RS_VALUES] += 1
            if b2 & _H_ADDITIONAL:
                rs[RS_ADDITIONAL] += 1
                rs[RS_EXTRA_RAW] = raw
            else:
                err = 1 if raw >= err_min else 0
                rs[RS_ERROR_VALUES] += err
                rs[RS_RAW] = raw
                rs[RS_ERROR] = err
                rs[RS_VALUE_NS] = now_ns
                rs[RS_NEW] += 1
                decoded += 1
            pos += BYTES_PER_VALUE
            continue
        if rs[RS_SEARCHING] == 0:  # in sync until now: a loss (at the start: not yet)
            rs[RS_LOST_SYNC] += 1
            rs[RS_SEARCHING] = 1
        q = pos + 1
        while q < end and (np.int64(buf[q]) >> 6) != 0:
            q += 1
        rs[RS_SKIPPED_BYTES] += q - pos
        pos = q
    for j in range(end - pos):  # at most 2 bytes to the front
        buf[j] = buf[pos + j]
    rs[RS_FILL] = end - pos
    return decoded


# --- compiled tty reader --------------------------------------------------------------
# ssize_t read(int fd, void *buf, size_t count)
_read = function("read", ctypes.c_int64, ctypes.c_int, ctypes.c_int64, ctypes.c_int64)


@io_kernel
def rs422_poll(fd: int, buf: np.ndarray, rs: np.ndarray, now_ns: int) -> int:
    """Read what the tty holds (``fd`` non-blocking) and parse it; the first values decoded.

    ``now_ns`` stamps the bytes' arrival; -1 reads CLOCK_MONOTONIC after each read
    (a stamp taken before the call is early whenever the thread is preempted first).
    ``buf`` must be C-contiguous.

    Stops when the tty is drained (EAGAIN, a read of 0 bytes, which is how a tty with
    VMIN = 0 says "nothing", or a read shorter than the free space), at an error
    (RS_CONN = CONN_ERROR, RS_ERRNO), or at the RS_POLL_MAX_* bound so a flood cannot
    stall the tick. Does nothing once RS_CONN is set: the owner reopens and calls
    :func:`rs422_reset`. A hung-up tty (adapter unplugged) also reads 0 bytes: the tick
    sees it as values growing old (RS_VALUE_NS); :meth:`Rs422Port.link_ok` tells apart.
    """
    if rs[RS_CONN] != CONN_OK:
        return 0
    cap = min(rs[RS_CAPACITY], buf.shape[0])
    addr = np.int64(buf.ctypes.data)
    decoded = 0
    received = 0
    limited = 1
    for _ in range(rs[RS_POLL_MAX_CALLS]):
        fill = rs[RS_FILL]
        free = cap - fill
        n = _read(fd, addr + fill, free)
        rs[RS_READ_CALLS] += 1
        if n > 0:
            stamp = _clock_ns() if now_ns < 0 else now_ns
            decoded += rs422_feed(buf, rs, n, stamp)
            received += n
            if n < free:
                limited = 0
                break
            if received >= rs[RS_POLL_MAX_BYTES]:
                break
            continue
        if n == 0 or read_failed(rs, RS_CONN, RS_ERRNO):
            limited = 0
            break
    rs[RS_POLL_LIMITED] += limited
    return decoded


# --- Python convenience ---------------------------------------------------------------
_BAUD_FIELD = "driver.rig.laser.rs422_baud"
_DIALOUT_HINT = (
    "the user needs read/write access to the port: add it to the dialout group "
    "(sudo usermod -aG dialout $USER, then log in again) or install a udev rule"
)
_PATH_HINT = (
    "check the device path (ls -l /dev/serial/by-id/ names USB adapters stably; "
    "/dev/ttyUSB0 may move when adapters are replugged) and that the adapter is plugged in"
)
_BAUD_HINT = (
    "the adapter or its driver may not support this baud rate; set the same rate on the "
    "sensor (BAUDRATE) and here, and check the sensor's output is RS422 (OUTPUT RS422)"
)


def _hint(exc: BaseException) -> str:
    code = getattr(exc, "errno", None)
    if code in (errno.EACCES, errno.EPERM):
        return _DIALOUT_HINT
    if code in (errno.ENOENT, errno.ENODEV, errno.ENXIO):
        return _PATH_HINT
    if code == errno.EBUSY:
        return "another program holds the port (check with: fuser -v <device>)"
    if isinstance(exc, ValueError) or code == errno.EINVAL:
        return _BAUD_HINT
    return f"{_PATH_HINT}; {_DIALOUT_HINT}; {_BAUD_HINT}"


def _check_baud(baud: int, measrate_hz: float) -> None:
    if baud not in BAUD_RATES:
        allowed = ", ".join(str(b) for b in BAUD_RATES)
        raise ConfigError(_BAUD_FIELD, f"{baud!r} baud is not offered; allowed: {allowed}")
    need = min_baud(measrate_hz)
    if baud <= need:
        raise ConfigError(
            _BAUD_FIELD,
            f"{baud} baud carries at most {baud / BITS_PER_VALUE:.0f} values/s (33 bits "
            f"each); {measrate_hz:g} Hz needs more than {need:.0f} baud",
        )


class Rs422Port(SensorReader):
    """The sensor's RS422 output on a serial port (USB adapter or UART), opened with
    pyserial, with its parse state; the rig's tick calls :func:`rs422_poll` on the same
    arrays and :meth:`fileno`.

    ``low_latency`` asks the driver for ASYNC_LOW_LATENCY (FTDI adapters otherwise hold
    bytes up to their 16 ms latency timer); a port that refuses it (a pty) still works,
    :attr:`low_latency` says whether it took.
    """

    NEW = RS_NEW
    STATS = STAT_INDICES

    def __init__(
        self,
        device: str,
        baud: int = 921600,
        measrate_hz: float = 20_000.0,
        *,
        capacity_bytes: int = 4096,
        error_min_raw: int = ERROR_MIN_RAW,
        low_latency: bool = True,
    ) -> None:
        _check_baud(baud, measrate_hz)
        self.device = device
        self.baud = baud
        self.state = rs422_state(measrate_hz, capacity_bytes, error_min_raw=error_min_raw)
        self.buf = np.zeros(capacity_bytes, dtype=np.uint8)
        self.low_latency = False
        try:  # lazily: the parser works without pyserial
            serial: Any = importlib.import_module("serial")
        except ImportError as exc:
            raise DriverError(
                "optoncdt",
                "RS422 needs pyserial, which is not installed",
                hint="pip install pyserial",
            ) from exc
        try:
            port: Any = serial.Serial(
                device, baudrate=baud, bytesize=8, parity="N", stopbits=1, timeout=0
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DriverError(
                "optoncdt", f"cannot open {device} at {baud} baud: {exc}", hint=_hint(exc)
            ) from exc
        try:
            fd = port.fileno()  # pyserial opens O_NONBLOCK; the tick relies on it
            fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) | os.O_NONBLOCK)
            if low_latency:
                try:
                    port.set_low_latency_mode(True)
                    self.low_latency = True
                except (ValueError, OSError, AttributeError):
                    pass  # not a real UART (pty) or a driver without the flag
            port.reset_input_buffer()  # bytes from before the open are of unknown age
        except (OSError, termios.error) as exc:
            port.close()
            raise DriverError(
                "optoncdt", f"cannot set up {device}: {exc}", hint=_hint(exc)
            ) from exc
        self._port: Any = port

    def fileno(self) -> int:
        if self._port is None:
            raise DriverError("optoncdt", f"the RS422 port {self.device} is closed")
        return int(self._port.fileno())

    def poll(self, now_ns: int | None = None) -> int:
        """Read and parse what arrived; the first values decoded (never blocks). Without
        ``now_ns`` each chunk is stamped when its read returned."""
        stamp = -1 if now_ns is None else now_ns
        return int(rs422_poll(self.fileno(), self.buf, self.state, stamp))

    def newest(self, now_ns: int | None = None) -> tuple[int, bool, int]:
        """(raw, is_error, age_ns) of the newest first value; (-1, False, -1) before one.

        The age counts from when its bytes were read: RS422 carries no counter, so a
        value that waited in a buffer (the adapter's, the kernel's) looks fresh."""
        rs = self.state
        raw = int(rs[RS_RAW])
        if raw < 0:
            return -1, False, -1
        now = time.monotonic_ns() if now_ns is None else now_ns
        return raw, bool(rs[RS_ERROR]), now - int(rs[RS_VALUE_NS])

    def link_ok(self) -> bool:
        """False once the tty hung up (adapter unplugged, pty master closed): it then
        reads 0 bytes like an idle line, but refuses terminal requests."""
        if self._port is None:
            return False
        try:
            termios.tcgetattr(self.fileno())
        except termios.error:
            return False
        return True

    def close(self) -> None:
        if self._port is not None:
            with contextlib.suppress(OSError):  # a hung-up tty may refuse the final flush
                self._port.close()
            self._port = None
