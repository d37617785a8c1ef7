"""Tracking metrics of a trace, as the paper reports them (PAPER.md point 9).

Peak |e| over a steady-state window of at least 10 periods after the ramp, divided by the
trajectory amplitude, with the RMS beside it; absolute figures in nm beside the
percentages, so a hold (amplitude 0) still has meaningful numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rtctl.errors import ConfigError
from rtctl.kernels.closedloop import TRACE_COLUMNS
from rtctl.kernels.jit import inline_kernel, kernel
from rtctl.kernels.layout import F_BAD_SAMPLE, F_BAD_STATE, F_CLAMPED, F_SLEWED
from rtctl.physics.reference import Trajectory

__all__ = [
    "TABLE3",
    "ErrorFigures",
    "Metrics",
    "error_figures",
    "period_rms_m",
    "reference_earlier",
    "steady_window",
    "tracking_metrics",
]

# The paper's Table 3: (amplitude um, frequency rad/s, its steady-state peak error %).
TABLE3 = (
    (20.0, 2500.0, 5.6),
    (30.0, 2630.0, 4.3),
    (40.0, 2700.0, 1.8),
    (60.0, 2800.0, 3.1),
    (95.0, 2500.0, 4.9),
)

MIN_STEADY_PERIODS = 10
MAX_STEADY_PERIODS = 40
SETTLE_S = 0.005  # after the ramp, before the window may start
_MIN_VELOCITY_M_S = 1e-4  # below this peak velocity a relative velocity error means nothing


@dataclass(frozen=True)
class Metrics:
    """Steady-state figures of a run; errors in % of the trajectory amplitude (NaN when the
    trajectory has no amplitude: see the nm figures)."""

    peak_error_pct: float
    rms_error_pct: float
    peak_error_nm: float
    rms_error_nm: float
    peak_velocity_error_pct: float  # peak |x' - x2_hat| / peak |x'|
    rms_velocity_error_pct: float
    peak_voltage_v: float  # whole run
    peak_voltage_steady_v: float
    max_step_v: float  # largest |u_k - u_k-1| in the window (chattering shows here)
    clamped_samples: int  # whole run: samples whose voltage hit the range limit
    slewed_samples: int  # whole run: samples whose voltage change was slew-limited
    fault_samples: int  # whole run: samples with a non-finite input or state
    window_start_s: float
    window_end_s: float
    window_periods: float

    def as_dict(self) -> dict[str, float]:
        return dict(self.__dict__)


def steady_window(traj: Trajectory, seconds: float) -> tuple[float, float, float]:
    """(start, end, periods) of the steady-state window: after ramp and settling, the last
    up to 40 periods, at least 10. Refuses (naming sim.seconds) a run too short for one."""
    earliest = traj.start_s + traj.ramp_s + SETTLE_S
    w = traj.fundamental_rad_s()
    if w is None:
        if seconds - earliest < 1e-3:
            raise ConfigError(
                "sim.seconds",
                f"{seconds:g} s leaves no steady state; need at least {earliest + 1e-3:g} s",
            )
        return earliest, seconds, 0.0
    period = 2 * math.pi / w
    start = max(earliest, seconds - MAX_STEADY_PERIODS * period)
    periods = (seconds - start) / period
    if periods < MIN_STEADY_PERIODS:
        need = earliest + MIN_STEADY_PERIODS * period
        raise ConfigError(
            "sim.seconds",
            f"{seconds:g} s holds only {max(periods, 0.0):.1f} steady-state periods after the "
            f"ramp; need at least {MIN_STEADY_PERIODS}: allowed seconds >= {need:.4g}",
        )
    return start, seconds, periods


@dataclass(frozen=True)
class ErrorFigures:
    """Peak and RMS tracking error over the steady-state window, in % and nm."""

    peak_pct: float
    rms_pct: float
    peak_nm: float
    rms_nm: float
    window_start_s: float
    window_end_s: float
    window_periods: float
    samples: int


def error_figures(
    t_s: np.ndarray, error_m: np.ndarray, traj: Trajectory, seconds: float
) -> ErrorFigures:
    """The paper's error metric for any record of (time, error), a trace or telemetry."""
    start, end, periods = steady_window(traj, seconds)
    err = error_m[t_s >= start]
    if err.size == 0:
        raise ConfigError("sim.seconds", "no sample falls in the steady-state window")
    peak = float(np.max(np.abs(err)))
    rms = float(np.sqrt(np.mean(err**2)))
    amp_m = traj.amplitude_for_metric_um() * 1e-6
    scale = 100.0 / amp_m if amp_m > 0 else math.nan
    return ErrorFigures(
        peak * scale, rms * scale, peak * 1e9, rms * 1e9, start, end, periods, int(err.size)
    )


def reference_earlier(t_s: np.ndarray, xd: np.ndarray, age_s: float) -> np.ndarray:
    """The reference ``age_s`` before each time of a record (``xd`` sampled at ``t_s``,
    increasing), by cubic interpolation between the record's own samples: a sample that
    old is compared with the reference of its measuring time. Linear interpolation would
    not do at a fractional age: half a sample between the points of a 20 um sine at
    2500 rad/s and 20 kHz it misses by 20 um x (2500 x 50 us / 2)^2 / 2 = 39 nm, more
    than the tracking error it measures. Times before the record take its first value;
    where two of the four points share a time (a sample served twice), linear it is."""
    n = t_s.shape[0]
    query = t_s - age_s
    linear: np.ndarray = np.interp(query, t_s, xd)
    if age_s <= 0.0 or n < 4:
        return linear
    i = np.clip(np.searchsorted(t_s, query) - 2, 0, n - 4)  # points i .. i + 3 bracket it
    ts = [t_s[i + k] for k in range(4)]
    out = np.zeros(n)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(4):  # Lagrange's basis on the four points
            w = np.ones(n)
            for j in range(4):
                if j != k:
                    w *= (query - ts[j]) / (ts[k] - ts[j])
            out += w * xd[i + k]
    out = np.where(np.isfinite(out), out, linear)
    out[query <= t_s[0]] = xd[0]
    return out


def period_rms_m(
    t_s: np.ndarray, error_m: np.ndarray, freq_rad_s: float, settle_s: float = 0.1
) -> float:
    """The median over the whole periods after ``settle_s`` (the ramp and the transient)
    of the RMS error in each: one stall of a shared machine spoils a period, not the
    figure. Periods with 10 samples or fewer are left out; NaN when none is left."""
    period_s = 2 * math.pi / freq_rad_s
    k = np.floor(t_s / period_s).astype(int)
    first = int(settle_s / period_s) + 1
    whole = [k == p for p in range(first, k.max()) if np.count_nonzero(k == p) > 10]
    rms = [np.sqrt(np.mean(error_m[m] ** 2)) for m in whole]
    return float(np.nanmedian(rms)) if rms else math.nan


def _window(t_s: np.ndarray, start: float) -> slice | np.ndarray:
    """The samples with ``t_s >= start``: as a slice (views, no gather) when they are the
    record's tail, as a closed_loop trace's are, else the boolean mask."""
    mask = t_s >= start
    first = int(np.argmax(mask))  # 0 when none is: then the count below is 0, not n
    if int(np.count_nonzero(mask)) == t_s.shape[0] - first and (first > 0 or bool(mask[0])):
        return slice(first, None)
    return mask


def _peak_abs(x: np.ndarray) -> float:
    return float(np.max(np.abs(x)))


def _rms(x: np.ndarray) -> float:
    """sqrt(mean(x**2)) as numpy computes it (the same pairwise sum, divided by the
    count, both correctly rounded), without np.mean's Python-level overhead."""
    return math.sqrt(float(np.add.reduce(x * x)) / x.shape[0])


# Column indices of a closed_loop trace, for the compiled scan below.
_T, _X, _V, _XD, _VHAT, _U, _FLAGS = (
    TRACE_COLUMNS.index(c) for c in ("t_s", "x_m", "v_m_s", "xd_m", "v_hat_m_s", "u_v", "flags")
)


TraceScan = tuple[int, bool, int, bool, bool, float, float, float, float, float, float]


@inline_kernel
def _peak(peak: float, value: float) -> float:
    """max(peak, |value|), NaN aside (a select, not a branch: see _scan_trace)."""
    a = abs(value)
    return a if a > peak else peak


@kernel
def _scan_trace(trace: np.ndarray, start: float) -> TraceScan:
    """One pass over a closed_loop trace: everything the metrics read from the whole run,
    and every peak (max |.|) over the window ``t >= start``.

    A column scan of the trace reads one cache line per row (a row is 80 bytes), so each
    numpy pass over a column costs as much memory traffic as the whole trace; this reads it
    once. Returns (first window row (n if none), the window is the record's tail, window
    rows, every x finite, any flag set, peak |u| over the run, then over the window: peak
    |x - xd|, peak |v|, peak |v - v_hat|, peak |u|, largest |u_k - u_k-1| between
    consecutive window rows, 0 for fewer than two). A peak is NaN when any of its values
    is (as np.max); max and abs are exact, so each equals numpy's bit for bit. NaN is
    tracked apart from the running maxima, so that these stay selects.
    """
    n = trace.shape[0]
    finite = True
    flagged = False
    nan_u = False
    peak_u = 0.0
    first = n
    for k in range(n):  # before the window: the whole-run figures only
        if trace[k, _T] >= start:
            first = k
            break
        finite &= abs(trace[k, _X]) < np.inf
        flagged |= trace[k, _FLAGS] != 0.0  # as ndarray.any(): NaN counts as set
        u = trace[k, _U]
        nan_u |= u != u
        peak_u = _peak(peak_u, u)
    tail = True
    count = 0
    nan_w = nan_uw = nan_step = False  # NaN in the error or velocity figures / u / steps
    peak_e = peak_v = peak_dv = peak_uw = step = 0.0
    u_last = 0.0
    for k in range(first, n):
        x = trace[k, _X]
        finite &= abs(x) < np.inf
        flagged |= trace[k, _FLAGS] != 0.0
        u = trace[k, _U]
        nan_u |= u != u
        peak_u = _peak(peak_u, u)
        if not trace[k, _T] >= start:  # not a closed_loop trace's time column
            tail = False
            continue
        v = trace[k, _V]
        e = x - trace[k, _XD]
        dv = v - trace[k, _VHAT]
        peak_e = _peak(peak_e, e)
        peak_v = _peak(peak_v, v)
        peak_dv = _peak(peak_dv, dv)
        nan_w |= (e != e) | (v != v) | (dv != dv)
        nan_uw |= u != u
        peak_uw = _peak(peak_uw, u)
        if count > 0:
            d = u - u_last
            nan_step |= d != d
            step = _peak(step, d)
        u_last = u
        count += 1
    if nan_u:
        peak_u = np.nan
    if nan_uw:
        peak_uw = np.nan
    if nan_step:
        step = np.nan
    if nan_w:  # which of the three: rare enough to look again
        for k in range(first, n):
            if trace[k, _T] >= start:
                x, v = trace[k, _X], trace[k, _V]
                if x - trace[k, _XD] != x - trace[k, _XD]:
                    peak_e = np.nan
                if v != v:
                    peak_v = np.nan
                if v - trace[k, _VHAT] != v - trace[k, _VHAT]:
                    peak_dv = np.nan
    return first, tail, count, finite, flagged, peak_u, peak_e, peak_v, peak_dv, peak_uw, step


def _scannable(trace: np.ndarray) -> bool:
    """Whether _scan_trace takes ``trace`` as it is compiled for (a closed_loop trace: C
    order, float64, writeable, at least one row); anything else goes the numpy way."""
    return (
        isinstance(trace, np.ndarray)
        and trace.dtype == np.float64
        and trace.ndim == 2
        and trace.shape[0] > 0
        and trace.shape[1] == len(TRACE_COLUMNS)
        and trace.flags.c_contiguous
        and trace.flags.writeable
    )


def tracking_metrics(trace: np.ndarray, traj: Trajectory, seconds: float) -> Metrics:
    """The metrics over the steady-state window of a closed_loop trace (the same figures
    as error_figures on its error, computed over views of the window)."""
    start, end, periods = steady_window(traj, seconds)
    if _scannable(trace):
        return scanned_metrics(trace, traj, (start, end, periods), _scan_trace(trace, start))
    return _numpy_metrics(trace, traj, (start, end, periods))


def scan_trace(trace: np.ndarray, start: float) -> TraceScan:
    """_scan_trace for a trace closed_loop wrote (rtctl.physics.sim: check _scannable
    first for any other)."""
    return _scan_trace(trace, start)  # type: ignore[no-any-return]


def scanned_metrics(
    trace: np.ndarray,
    traj: Trajectory,
    window: tuple[float, float, float],
    scan: TraceScan,
) -> Metrics:
    """The metrics from one _scan_trace of ``trace`` (the peaks) and numpy over the window
    (the two RMS figures: numpy's pairwise sum, as before)."""
    start, end, periods = window
    first, tail, count, _, flagged, peak_u, peak, v_peak, peak_dv, peak_uw, step = scan
    if count == 0:
        raise ConfigError("sim.seconds", "no sample falls in the steady-state window")
    win: slice | np.ndarray = slice(first, None) if tail else trace[:, _T] >= start
    rows = trace[win]
    rms = _rms(rows[:, _X] - rows[:, _XD])
    amp_m = traj.amplitude_for_metric_um() * 1e-6
    scale = 100.0 / amp_m if amp_m > 0 else math.nan
    v_scale = 100.0 / v_peak if v_peak > _MIN_VELOCITY_M_S else math.nan
    clamped, slewed, faults = _flag_counts(trace[:, _FLAGS]) if flagged else (0, 0, 0)
    return Metrics(
        peak_error_pct=peak * scale,
        rms_error_pct=rms * scale,
        peak_error_nm=peak * 1e9,
        rms_error_nm=rms * 1e9,
        peak_velocity_error_pct=peak_dv * v_scale,
        rms_velocity_error_pct=_rms(rows[:, _V] - rows[:, _VHAT]) * v_scale,
        peak_voltage_v=peak_u,
        peak_voltage_steady_v=peak_uw,
        max_step_v=step,
        clamped_samples=clamped,
        slewed_samples=slewed,
        fault_samples=faults,
        window_start_s=start,
        window_end_s=end,
        window_periods=periods,
    )


def _flag_counts(flags: np.ndarray) -> tuple[int, int, int]:
    """(clamped, slewed, fault) sample counts of a flags column."""
    bits = flags.astype(np.int64)
    clamped, slewed, faults = (
        int(np.count_nonzero(bits & b)) for b in (F_CLAMPED, F_SLEWED, F_BAD_SAMPLE | F_BAD_STATE)
    )
    return clamped, slewed, faults


def _numpy_metrics(
    trace: np.ndarray, traj: Trajectory, window: tuple[float, float, float]
) -> Metrics:
    """tracking_metrics in numpy, for a trace _scan_trace is not compiled for."""
    col = TRACE_COLUMNS.index
    start, end, periods = window
    win = _window(trace[:, col("t_s")], start)
    tail = trace[win]  # the window's rows: a view when it is the tail
    err = tail[:, col("x_m")] - tail[:, col("xd_m")]
    if err.size == 0:
        raise ConfigError("sim.seconds", "no sample falls in the steady-state window")
    peak = _peak_abs(err)
    rms = _rms(err)
    amp_m = traj.amplitude_for_metric_um() * 1e-6
    scale = 100.0 / amp_m if amp_m > 0 else math.nan
    v = tail[:, col("v_m_s")]
    dv = v - tail[:, col("v_hat_m_s")]
    v_peak = _peak_abs(v)
    v_scale = 100.0 / v_peak if v_peak > _MIN_VELOCITY_M_S else math.nan
    u_win = tail[:, col("u_v")]
    flags = trace[:, col("flags")]
    # no flag anywhere (the usual run): every count is 0
    clamped, slewed, faults = _flag_counts(flags) if flags.any() else (0, 0, 0)
    return Metrics(
        peak_error_pct=peak * scale,
        rms_error_pct=rms * scale,
        peak_error_nm=peak * 1e9,
        rms_error_nm=rms * 1e9,
        peak_velocity_error_pct=_peak_abs(dv) * v_scale,
        rms_velocity_error_pct=_rms(dv) * v_scale,
        peak_voltage_v=_peak_abs(trace[:, col("u_v")]),
        peak_voltage_steady_v=_peak_abs(u_win),
        max_step_v=_peak_abs(u_win[1:] - u_win[:-1]) if u_win.size > 1 else 0.0,
        clamped_samples=clamped,
        slewed_samples=slewed,
        fault_samples=faults,
        window_start_s=start,
        window_end_s=end,
        window_periods=periods,
    )
