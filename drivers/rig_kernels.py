"""The rig's compiled face: one tick's DAQ and laser I/O, on the driver's state arrays.

``rig_kernels(lib)`` returns the (read_position, write_voltage) pair of the driver
contract for one comedi library. With ``io = "single"`` the read does the tick's only
``comedi_do_insnlist``: it writes the code the previous tick's write stored, then reads
the position (AI conversions), both in one system call; the write only computes and
stores the next code. With ``io = "split"`` the read and the write each call their own
list. With the laser on Ethernet the read also drains the sensor's socket
(:func:`drivers.ild_stream.stream_poll`), on RS422 its serial port
(:func:`drivers.ild_rs422.rs422_poll`), and takes the newest value if it is fresh. A value
an earlier read already returned (no frame or byte arrived since) that is still fresh is
DS_HELD: the loop controls on it but does not judge the sensor by it (a repeat between
frames is not a frozen sensor). On
Ethernet, a newest frame whose counter did not advance (the sensor repeating its last
frame; see drivers.ild_stream) is no new data (DS_NO_DATA, counted in I_REPEATED) until
an advancing frame arrives: the loop's sensor-fault trip fires after
``loop.sensor_fault_ticks`` such ticks, whatever ``max_age_us`` allows.

Sample times (the contract's ``sample_ns``): with ``acquisition = "hardware"`` the card's
pacer converts one scan per loop period into a running comedi command's buffer; the read
takes its slot's scan from the mmap'd ring (slot + an offset the reads measure: see
scan_position; comedi_get_buffer_contents and comedi_mark_buffer_read called from here,
the samples loaded by address) and returns ``t0 + k * period`` (plus half the scan's
conversions) for scan k, t0 the driver's measure of scan 0's conversion (drivers.rig).
That scan not in the buffer: it spins up to I_WAIT_NS for it, then takes the newest scan
there is, or, none new, returns the previous one as DS_HELD (an underrun, counted); a scan
older than ``max_age_us`` (a stalled pacer: its scans' times fall behind) is DS_NO_DATA
(stale); a failed buffer call (an overrun ended the command) is DS_SENSOR_ERROR. Scans of
slots the loop had no tick for are dropped and counted (I_SKIPPED).
Software-timed, the sample time is the midpoint of the tick's comedi_do_insnlist; on
Ethernet it is the frame's measuring instant from its counter (the parser's on-time
clock PS_CLOCK_NS + seq x period, minus the configured sensor latency); RS422 gives -1
(the slot's start).

The voltage is clamped to the configured limits once more here, after the controller's
own clamp, and the code to the DAC's 0..maxdata: whatever the loop asks, the output stays
inside its limits. ``I_DRY`` set (the engine's compile tick, a closed driver) makes both
kernels touch no device.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from drivers.ild_rs422 import (
    RS_CONN,
    RS_ERROR,
    RS_NEW,
    RS_RAW,
    RS_VALUE_NS,
    RS_VALUES,
    rs422_poll,
)
from drivers.ild_stream import (
    PS_CLOCK_NS,
    PS_CONN,
    PS_FRAME_NS,
    PS_LAST_COUNTER,
    PS_NEW,
    PS_REPEAT_RUN,
    PS_SEQ,
    PS_VALUE_ERROR,
    PS_VALUE_NM,
    PS_VALUE_NS,
    stream_poll,
)
from rtctl.kernels.clock import now_ns
from rtctl.kernels.jit import io_kernel
from rtctl.kernels.layout import DS_HELD, DS_NO_DATA, DS_OK, DS_SENSOR_ERROR, DS_WRITE_FAILED
from rtctl.kernels.rawmem import peek_u16, peek_u32, poke_u32

__all__ = ["rig_kernels", "scan_clock_kernel"]

# fstate: scaling and limits (float64).
F_AO_SCALE = 0  # DAC codes per actuator volt
F_AO_OFFSET = 1  # DAC code (fractional) at 0 V on the actuator
F_AO_MAXDATA = 2
F_U_MIN = 3  # actuator voltage limits, V
F_U_MAX = 4
F_AI_MIN = 5  # AI range low end, V
F_AI_SPAN = 6  # AI range width, V
F_AI_MAXDATA = 7
F_LASER_V0 = 8  # analog output at the start of the measuring range, V
F_LASER_M_PER_V = 9  # measuring range / analog span, m/V (signed)
F_ZERO_M = 10  # distance with the tip at 0, m
F_SIGN = 11  # +1 / -1
F_RANGE_M = 12  # measuring range, m
F_LAST_Y = 13  # last good position, m
F_RANGE_MM = 14  # measuring range, mm (RS422 digits -> distance)
F_SIZE = 16

# istate: handles, addresses, settings, counters (int64).
I_DRY = 0  # 1: no I/O (compile tick, closed driver)
I_DEV = 1  # comedi_t * as an integer
I_READ_LIST = 2  # comedi_insnlist * the read calls (0: none)
I_READ_N = 3  # its instruction count
I_WRITE_LIST = 4  # split mode: the write's list
I_AO_DATA = 5  # address of the AO instruction's data word
I_AI_DATA = 6  # address of the AI instruction's data words (0: laser on Ethernet)
I_AI_N = 7  # AI conversions per tick
I_PENDING = 8  # the DAC code the next write puts out
I_SINGLE = 9  # 1: io = "single"
I_ETHERNET = 10  # 1: position from the sensor's Ethernet stream
I_FD = 11  # its socket
I_MAX_AGE_NS = 12
I_CALLS = 13  # comedi_do_insnlist calls
I_IO_ERRORS = 14
I_LAST_ERRNO = 15
I_IO_NS_MAX = 16
I_IO_NS_SUM = 17
I_CALL_FAILED = 18  # the last call failed (single mode: its write did not happen)
I_STALE = 19  # reads whose newest value was older than I_MAX_AGE_NS
I_ERROR_VALUES = 20  # reads that got a sensor error value
I_OUT_OF_RANGE = 21  # reads outside the measuring range (or a saturated input)
I_AGE_NS = 22  # age of the value the last read returned
I_AGE_MAX_NS = 23
I_PS_OFF = 24  # the Ethernet parse state, buffer and log, as slices of istate
I_PS_LEN = 25
I_BUF_OFF = 26
I_BUF_WORDS = 27
I_LOG_OFF = 28
I_LOG_LEN = 29
I_AGE_SUM_NS = 30
I_AGE_COUNT = 31
I_RS422 = 32  # 1: position from the sensor's RS422 output (parse state at I_PS_OFF)
I_REPEATED = 33  # reads whose newest Ethernet frame repeated an earlier one (no new data)
I_CALL_MID_NS = 34  # midpoint of the last comedi_do_insnlist (software-timed sample time)
I_SAMPLE_NS = 35  # sample time of the last value returned, -1 before one
# hardware-timed acquisition (a comedi command on the AI; set by the driver's arm)
I_HW = 36  # 1: the AI comes from a running command's buffer
I_AI_SUB = 37  # the AI subdevice
I_RING_ADDR = 38  # address of the mmap'd buffer (0: not mapped)
I_RING_BYTES = 39  # its size
I_RING_OFF = 40  # read offset in it (bytes), followed here
I_SCAN_BYTES = 41  # one scan: 2 bytes x I_AI_N
I_NEXT_SCAN = 42  # index k of the oldest unread scan
I_T0_NS = 43  # CLOCK_MONOTONIC estimate of scan 0's first conversion
I_PERIOD_NS = 44  # scan period (= the loop period)
I_SCAN_MID_NS = 45  # from a scan's first conversion to its middle
I_WAIT_NS = 46  # how long a read spins for a scan that is not there yet
I_SCANS = 47  # scans the reads used
I_SKIPPED = 48  # newer scans came: older ones dropped unread (the loop fell behind)
I_UNDERRUNS = 49  # reads that found no new scan in time
I_OVERRUNS = 50  # failed buffer calls (the command ended: buffer or FIFO overrun)
I_BUF_ERRNO = 51  # comedi_errno of the last failed buffer call
I_STARTED = 52  # 1 once a read took a scan (its backlog is dropped, not counted)
I_BACKLOG = 53  # scans the first read dropped (converted between arm and the first tick)
# Ethernet: the sensor's latency and what the host measures of it
I_LATENCY_NS = 54  # configured: measuring instant to the frame's on-time arrival
I_LAT_NS = 55  # arrival - sample time of the newest new frame
I_LAT_SUM_NS = 56
I_LAT_COUNT = 57
I_LAT_MAX_NS = 58
I_MARGIN_NS = 59  # hardware timing: a slot starts this long after its scan (scan_margin_us)
I_SCAN_OFFSET = 60  # slot s's scan is s + this (measured by the reads: scan_position)
I_HELD = 61  # reads that found no new scan and returned the previous one (DS_HELD)
I_HEADER = 64


@io_kernel
def dac_code(fs: np.ndarray, volts: float) -> int:
    """The DAC code for an actuator voltage, clamped to the limits and to 0..maxdata."""
    u = min(max(volts, fs[F_U_MIN]), fs[F_U_MAX])
    if not math.isfinite(u):
        u = 0.0
    code = math.floor(u * fs[F_AO_SCALE] + fs[F_AO_OFFSET] + 0.5)
    return int(min(max(code, 0.0), fs[F_AO_MAXDATA]))


@io_kernel
def _from_distance(fs: np.ndarray, is_: np.ndarray, distance_m: float) -> tuple[float, int]:
    """Tip position from a distance; outside the measuring range is a sensor fault."""
    if not 0.0 < distance_m < fs[F_RANGE_M]:
        is_[I_OUT_OF_RANGE] += 1
        return math.nan, DS_SENSOR_ERROR
    return fs[F_SIGN] * (distance_m - fs[F_ZERO_M]), DS_OK


@io_kernel
def _fresh(is_: np.ndarray, value_ns: int) -> bool:
    """Account the age of the newest value; False if it is too old to use."""
    age = now_ns() - value_ns
    is_[I_AGE_NS] = age
    if age > is_[I_MAX_AGE_NS]:
        is_[I_STALE] += 1
        return False
    is_[I_AGE_SUM_NS] += age
    is_[I_AGE_COUNT] += 1
    if age > is_[I_AGE_MAX_NS]:
        is_[I_AGE_MAX_NS] = age
    return True


@io_kernel
def _code_position(fs: np.ndarray, is_: np.ndarray, mean_code: float) -> tuple[float, int]:
    """Tip position from the mean AI code of a tick's conversions."""
    volts = fs[F_AI_MIN] + mean_code * fs[F_AI_SPAN] / fs[F_AI_MAXDATA]
    return _from_distance(fs, is_, (volts - fs[F_LASER_V0]) * fs[F_LASER_M_PER_V])


@io_kernel
def _analog_position(fs: np.ndarray, is_: np.ndarray) -> tuple[float, int]:
    n = is_[I_AI_N]
    maxdata = fs[F_AI_MAXDATA]
    total = 0.0
    for k in range(n):
        raw = float(peek_u32(is_[I_AI_DATA] + 4 * k))
        if raw <= 0.0 or raw >= maxdata:  # a saturated input says nothing of the tip
            is_[I_OUT_OF_RANGE] += 1
            return math.nan, DS_SENSOR_ERROR
        total += raw
    return _code_position(fs, is_, total / n)


@io_kernel
def _scan_position(fs: np.ndarray, is_: np.ndarray, off: int) -> tuple[float, int]:
    """The scan at byte ``off`` of the ring (its samples may wrap at the ring's end)."""
    n = is_[I_AI_N]
    ring = is_[I_RING_BYTES]
    maxdata = fs[F_AI_MAXDATA]
    total = 0.0
    for j in range(n):
        raw = float(peek_u16(is_[I_RING_ADDR] + (off + 2 * j) % ring))
        if raw <= 0.0 or raw >= maxdata:
            is_[I_OUT_OF_RANGE] += 1
            return math.nan, DS_SENSOR_ERROR
        total += raw
    return _code_position(fs, is_, total / n)


@io_kernel
def _frame_time(is_: np.ndarray, ps: np.ndarray) -> int:
    """The newest frame's measuring instant: on time by its counter, minus the sensor's
    latency; a new frame's measured latency (arrival - that instant) is accounted."""
    sample_ns = ps[PS_CLOCK_NS] + ps[PS_SEQ] * ps[PS_FRAME_NS] - is_[I_LATENCY_NS]
    if ps[PS_NEW] != 0:
        lat = ps[PS_VALUE_NS] - sample_ns
        is_[I_LAT_NS] = lat
        is_[I_LAT_SUM_NS] += lat
        is_[I_LAT_COUNT] += 1
        if lat > is_[I_LAT_MAX_NS]:
            is_[I_LAT_MAX_NS] = lat
    return sample_ns


@io_kernel
def _ethernet_position(fs: np.ndarray, is_: np.ndarray) -> tuple[float, int]:
    ps = is_[is_[I_PS_OFF] : is_[I_PS_OFF] + is_[I_PS_LEN]]
    buf = is_[is_[I_BUF_OFF] : is_[I_BUF_OFF] + is_[I_BUF_WORDS]].view(np.uint8)
    log = is_[is_[I_LOG_OFF] : is_[I_LOG_OFF] + is_[I_LOG_LEN]]
    stream_poll(is_[I_FD], buf, ps, -1, log)  # -1: each chunk stamped after its recv
    if ps[PS_CONN] != 0:  # the sensor closed the stream or the socket failed
        return math.nan, DS_SENSOR_ERROR
    if ps[PS_LAST_COUNTER] < 0:
        return fs[F_LAST_Y], DS_NO_DATA
    if ps[PS_REPEAT_RUN] > 0:  # frames arrive but their counter stands still
        is_[I_REPEATED] += 1
        return fs[F_LAST_Y], DS_NO_DATA
    # The value's age is its sample's: since its measuring instant (the on-time arrival
    # by its counter, less the sensor's latency), as the sample time the loop gets; a
    # frame that waited in a backlog is as old as its counter says.
    sample_ns = _frame_time(is_, ps)
    if not _fresh(is_, sample_ns):
        return fs[F_LAST_Y], DS_NO_DATA
    if ps[PS_VALUE_ERROR] != 0:
        is_[I_ERROR_VALUES] += 1
        return math.nan, DS_SENSOR_ERROR
    y, status = _from_distance(fs, is_, ps[PS_VALUE_NM] * 1e-9)
    if status == DS_OK and ps[PS_NEW] == 0:  # the value an earlier read returned
        status = DS_HELD
    is_[I_SAMPLE_NS] = sample_ns
    ps[PS_NEW] = 0
    return y, status


@io_kernel
def _rs422_position(fs: np.ndarray, is_: np.ndarray) -> tuple[float, int]:
    rs = is_[is_[I_PS_OFF] : is_[I_PS_OFF] + is_[I_PS_LEN]]
    buf = is_[is_[I_BUF_OFF] : is_[I_BUF_OFF] + is_[I_BUF_WORDS]].view(np.uint8)
    rs422_poll(is_[I_FD], buf, rs, -1)
    if rs[RS_CONN] != 0:
        return math.nan, DS_SENSOR_ERROR
    if rs[RS_VALUES] == 0:
        return fs[F_LAST_Y], DS_NO_DATA
    if not _fresh(is_, rs[RS_VALUE_NS]):  # a silent line: unplugged, or stalled
        return fs[F_LAST_Y], DS_NO_DATA
    if rs[RS_ERROR] != 0:
        is_[I_ERROR_VALUES] += 1
        return math.nan, DS_SENSOR_ERROR
    x_mm = (rs[RS_RAW] * 1.02 / 65520.0 - 0.01) * fs[F_RANGE_MM]  # the manual's formula
    y, status = _from_distance(fs, is_, x_mm * 1e-3)
    if status == DS_OK and rs[RS_NEW] == 0:  # the value an earlier read returned
        status = DS_HELD
    rs[RS_NEW] = 0
    return y, status


_KERNELS: dict[int, tuple[Any, Any]] = {}
_CLOCKS: dict[int, Any] = {}


def scan_clock_kernel(buffer_contents: Any) -> Any:
    """``scan_clock(dev, sub, scan_bytes, period_ns, window_ns) -> (t_ns, n)``, compiled:
    the time scan 0 entered the buffer, measured by polling comedi_get_buffer_contents in
    a tight loop for ``window_ns`` (from the first scan on; 100 ms at most for it).

    Each poll that finds one more scan than the one before brackets that scan's arrival
    between the two polls; the midpoint of the two polls' midpoints, less (scans - 1)
    periods, is one estimate of scan 0's arrival, and the mean over the window's
    arrivals (about window / period of them) is the result, n the arrivals it averaged
    (0: no scan came). Polls a few hundred ns apart put each estimate within about one
    poll of the truth, and the mean much closer: issue 14's per-period error is about
    0.035 um per microsecond of sample-time error at 20 um and 2500 rad/s, so a Python
    poll loop (1-2 us a poll, and the smallest bound of them, which errs late) was not
    good enough. The arrival is the scan's conversion plus the delivery (the interrupt;
    on the emulator nothing)."""
    key = id(buffer_contents)
    if key in _CLOCKS:
        return _CLOCKS[key]

    @io_kernel
    def scan_clock(
        dev: int, sub: int, scan_bytes: int, period_ns: int, window_ns: int
    ) -> tuple[int, int]:
        sub32 = np.uint32(sub)
        a_prev = now_ns()
        n_prev = buffer_contents(dev, sub32)
        b_prev = now_ns()
        if n_prev < 0:
            return 0, 0
        first_deadline = b_prev + 100_000_000
        end = -1
        base = 0
        total = 0
        count = 0
        while True:
            a = now_ns()
            n = buffer_contents(dev, sub32)
            b = now_ns()
            if n < 0:
                break
            if n // scan_bytes == n_prev // scan_bytes + 1:
                mid = (a_prev + b_prev + a + b) // 4
                est = mid - (n // scan_bytes - 1) * period_ns
                if count == 0:
                    base = est
                    end = b + window_ns
                total += est - base
                count += 1
            n_prev, a_prev, b_prev = n, a, b
            if (end >= 0 and b > end) or (count == 0 and b > first_deadline):
                break
        if count == 0:
            return 0, 0
        return base + total // count, count

    _CLOCKS[key] = scan_clock
    return scan_clock


def rig_kernels(
    do_insnlist: Any, last_errno: Any, buffer_contents: Any, mark_buffer_read: Any
) -> tuple[Any, Any]:
    """(read_position, write_voltage) calling comedi through these compiled functions
    (:func:`drivers.comedi.insnlist_kernels`, :func:`drivers.comedi.buffer_kernels`);
    built once per library."""
    key = id(do_insnlist)
    if key in _KERNELS:
        return _KERNELS[key]

    @io_kernel
    def call(is_: np.ndarray, list_addr: int, n: int) -> bool:
        t0 = now_ns()
        done = do_insnlist(is_[I_DEV], list_addr)
        spent = now_ns() - t0
        is_[I_CALL_MID_NS] = t0 + spent // 2
        is_[I_CALLS] += 1
        is_[I_IO_NS_SUM] += spent
        if spent > is_[I_IO_NS_MAX]:
            is_[I_IO_NS_MAX] = spent
        if done != n:
            is_[I_IO_ERRORS] += 1
            is_[I_LAST_ERRNO] = last_errno() if done < 0 else 0
            is_[I_CALL_FAILED] = 1
            return False
        is_[I_CALL_FAILED] = 0
        return True

    @io_kernel
    def buffer_failed(is_: np.ndarray) -> tuple[float, int]:
        is_[I_OVERRUNS] += 1
        is_[I_BUF_ERRNO] = last_errno()
        return math.nan, DS_SENSOR_ERROR

    @io_kernel
    def held_scan(fs: np.ndarray, is_: np.ndarray) -> tuple[float, int]:
        """No new scan for this read: the previous one again (DS_HELD, its own time), while
        it is fresh; a scan older than I_MAX_AGE_NS (a stalled pacer) is DS_NO_DATA."""
        is_[I_UNDERRUNS] += 1
        if is_[I_STARTED] == 0 or not _fresh(is_, is_[I_SAMPLE_NS]):
            return fs[F_LAST_Y], DS_NO_DATA
        is_[I_HELD] += 1
        return fs[F_LAST_Y], DS_HELD

    @io_kernel
    def scan_position(fs: np.ndarray, is_: np.ndarray, slot: int) -> tuple[float, int]:
        """The scan of this tick's slot, its time in I_SAMPLE_NS.

        Slot s's scan is s + I_SCAN_OFFSET. The offset is measured at each read from the
        clock, as the newest scan converted at least half of I_MARGIN_NS ago minus the
        slot, and the smallest such figure is kept: the loop starts its slots I_MARGIN_NS
        after their scans, so a read on time gives the true offset and a late one (by
        more than the period less half the margin) one more, never less. So a tick that
        runs late still takes its own slot's scan, not the next slot's (which the next
        tick would then miss), and skipped slots drop their scans (counted, I_SKIPPED).
        The slot's scan not in the buffer yet: spin up to I_WAIT_NS for it, then take the
        newest scan there is (an underrun, I_UNDERRUNS); none new at all: the previous
        scan again, DS_HELD while fresh (held_scan)."""
        dev, sub, scan = is_[I_DEV], is_[I_AI_SUB], is_[I_SCAN_BYTES]
        period, first = is_[I_PERIOD_NS], is_[I_NEXT_SCAN]
        due = now_ns() - is_[I_T0_NS] - is_[I_SCAN_MID_NS] - is_[I_MARGIN_NS] // 2
        offset = due // period - slot  # floor: the true offset, or more for a late read
        if is_[I_STARTED] == 0 or offset < is_[I_SCAN_OFFSET]:
            is_[I_SCAN_OFFSET] = offset
        want = slot + is_[I_SCAN_OFFSET]
        if want < first:  # an earlier tick took this slot's scan (the offset was high)
            return held_scan(fs, is_)
        n = buffer_contents(dev, np.uint32(sub))
        if 0 <= n < (want - first + 1) * scan:  # not in yet (its interrupt): wait a little
            deadline = now_ns() + is_[I_WAIT_NS]
            while 0 <= n < (want - first + 1) * scan and now_ns() < deadline:
                n = buffer_contents(dev, np.uint32(sub))
        if n < 0:
            return buffer_failed(is_)
        newest = first + n // scan - 1
        if newest < want:
            if newest < first:  # nothing new at all
                return held_scan(fs, is_)
            is_[I_UNDERRUNS] += 1  # late: the newest there is, not the slot's
            want = newest
        if is_[I_STARTED] != 0:
            is_[I_SKIPPED] += want - first  # scans of slots the loop had no tick for
        else:
            is_[I_STARTED] = 1
            is_[I_BACKLOG] = want - first
        need = (want - first + 1) * scan
        off = (is_[I_RING_OFF] + (want - first) * scan) % is_[I_RING_BYTES]
        y, status = _scan_position(fs, is_, off)
        if mark_buffer_read(dev, np.uint32(sub), np.uint32(need)) < 0:
            return buffer_failed(is_)
        is_[I_RING_OFF] = (is_[I_RING_OFF] + need) % is_[I_RING_BYTES]
        is_[I_NEXT_SCAN] = want + 1
        is_[I_SCANS] += 1
        sample_ns = is_[I_T0_NS] + want * period + is_[I_SCAN_MID_NS]
        is_[I_SAMPLE_NS] = sample_ns
        if not _fresh(is_, sample_ns):  # e.g. the pacer stood still: its scans come late
            return fs[F_LAST_Y], DS_NO_DATA
        return y, status

    @io_kernel
    def rig_read_position(fs: np.ndarray, is_: np.ndarray, slot: int) -> tuple[float, int, int]:
        if is_[I_DRY] != 0:
            return fs[F_LAST_Y], DS_OK, -1
        if is_[I_SINGLE] != 0:
            poke_u32(is_[I_AO_DATA], is_[I_PENDING])
        if is_[I_READ_N] > 0 and not call(is_, is_[I_READ_LIST], is_[I_READ_N]):
            return math.nan, DS_SENSOR_ERROR, -1
        if is_[I_HW] != 0:
            y, status = scan_position(fs, is_, slot)
        elif is_[I_ETHERNET] != 0:
            y, status = _ethernet_position(fs, is_)
        elif is_[I_RS422] != 0:
            is_[I_SAMPLE_NS] = -1  # the slot's start (the line's timing is not modelled)
            y, status = _rs422_position(fs, is_)
        else:
            is_[I_SAMPLE_NS] = is_[I_CALL_MID_NS]  # the conversion, inside the call
            y, status = _analog_position(fs, is_)
        if status in (DS_OK, DS_HELD):
            fs[F_LAST_Y] = y
        return y, status, is_[I_SAMPLE_NS]

    @io_kernel
    def rig_write_voltage(fs: np.ndarray, is_: np.ndarray, slot: int, volts: float) -> int:
        code = dac_code(fs, volts)
        is_[I_PENDING] = code
        if is_[I_DRY] != 0:
            return DS_OK
        if is_[I_SINGLE] != 0:  # written by the next read; a failed call lost this one's
            return DS_WRITE_FAILED if is_[I_CALL_FAILED] != 0 else DS_OK
        poke_u32(is_[I_AO_DATA], code)
        return DS_OK if call(is_, is_[I_WRITE_LIST], 1) else DS_WRITE_FAILED

    _KERNELS[key] = (rig_read_position, rig_write_voltage)
    return _KERNELS[key]
