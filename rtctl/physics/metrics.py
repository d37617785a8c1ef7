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
from rtctl.kernels.layout import F_BAD_SAMPLE, F_BAD_STATE, F_CLAMPED, F_SLEWED
from rtctl.physics.reference import Trajectory

__all__ = [
    "TABLE3",
    "ErrorFigures",
    "Metrics",
    "error_figures",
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


def tracking_metrics(trace: np.ndarray, traj: Trajectory, seconds: float) -> Metrics:
    """The metrics over the steady-state window of a closed_loop trace (the same figures
    as error_figures on its error, computed over views of the window)."""
    col = TRACE_COLUMNS.index
    start, end, periods = steady_window(traj, seconds)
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
    if flags.any():
        bits = flags.astype(np.int64)
        clamped, slewed, faults = (
            int(np.count_nonzero(bits & b))
            for b in (F_CLAMPED, F_SLEWED, F_BAD_SAMPLE | F_BAD_STATE)
        )
    else:  # no flag anywhere (the usual run): every count is 0
        clamped = slewed = faults = 0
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
