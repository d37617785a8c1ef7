"""Timing statistics of the paced loop, derived from its live counters and histograms."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from rtctl.kernels import layout

__all__ = ["LoopStats", "histogram_quantile_ns", "loop_stats"]


@dataclass(frozen=True)
class LoopStats:
    """What the loop did so far. Lateness is the wake-up time past the slot's start."""

    ticks: int
    elapsed_s: float
    missed: int  # ticks that skipped slots or wrote their output after their slot ended
    skipped_slots: int  # slots in which no tick ran
    max_consecutive_missed: int  # longest run of slots without a timely output
    late_p50_us: float
    late_p99_us: float
    late_p999_us: float
    late_max_us: float
    late_over_period: int  # ticks that woke a whole period or more late
    compute_p50_us: float
    compute_p99_us: float
    compute_mean_us: float
    compute_max_us: float
    sensor_faults: int
    write_failures: int
    limited_ticks: int  # the clamp or slew limit acted
    telemetry_dropped: int
    late_ticks: int = 0  # woke a period or more late: the feedback was withdrawn
    degraded_ticks: int = 0  # ran with the feedback weight below 1 (docs/safety.md)
    overrun_bursts: int = 0  # runs of at least loop.burst_event_slots missed slots
    max_late_fraction: float = 0.0  # largest missed-slot density (loop.max_late_fraction)
    max_innovation_um: float = 0.0  # largest |sample - one-step prediction|, full feedback
    max_still_ticks: int = 0  # longest run of samples that stood still (frozen check)
    # From the sample's measuring time to its output written, for a driver that gives
    # sample times (rtctl.driver.base): NaN when it does not.
    sample_age_mean_us: float = math.nan
    sample_age_max_us: float = math.nan

    def as_dict(self) -> dict[str, float]:
        return asdict(self)

    @property
    def missed_fraction(self) -> float:
        slots = self.ticks + self.skipped_slots
        return (self.missed + self.skipped_slots) / slots if slots else math.nan


def histogram_quantile_ns(hist: np.ndarray, bin_ns: int, q: float) -> float:
    """The upper edge of the bin where the cumulative count first reaches q (a
    conservative quantile: the true value is at most one bin width lower)."""
    total = int(hist.sum())
    if total == 0:
        return math.nan
    idx = int(np.searchsorted(np.cumsum(hist), q * total, side="left"))
    return float((idx + 1) * bin_ns)


def loop_stats(
    st: np.ndarray,
    hist_late: np.ndarray,
    late_bin_ns: int,
    hist_compute: np.ndarray,
    compute_bin_ns: int,
    period_ns: int,
    elapsed_s: float,
    telemetry_dropped: int,
) -> LoopStats:
    """Snapshot the loop's counters (copied first, so the figures agree with each other
    to within the ticks that ran while copying)."""
    s = st.copy()
    late = hist_late.copy()
    comp = hist_compute.copy()
    ticks = int(s[layout.ST_TICKS])
    over_bin = period_ns // late_bin_ns
    return LoopStats(
        ticks=ticks,
        elapsed_s=elapsed_s,
        missed=int(s[layout.ST_MISSED]),
        skipped_slots=int(s[layout.ST_SKIPPED]),
        max_consecutive_missed=int(s[layout.ST_MAX_CONSECUTIVE]),
        late_p50_us=histogram_quantile_ns(late, late_bin_ns, 0.5) / 1e3,
        late_p99_us=histogram_quantile_ns(late, late_bin_ns, 0.99) / 1e3,
        late_p999_us=histogram_quantile_ns(late, late_bin_ns, 0.999) / 1e3,
        late_max_us=float(s[layout.ST_MAX_LATE_NS]) / 1e3,
        late_over_period=int(late[over_bin:].sum()),
        compute_p50_us=histogram_quantile_ns(comp, compute_bin_ns, 0.5) / 1e3,
        compute_p99_us=histogram_quantile_ns(comp, compute_bin_ns, 0.99) / 1e3,
        compute_mean_us=float(s[layout.ST_SUM_COMPUTE_NS]) / ticks / 1e3 if ticks else math.nan,
        compute_max_us=float(s[layout.ST_MAX_COMPUTE_NS]) / 1e3,
        sensor_faults=int(s[layout.ST_SENSOR_FAULTS]),
        write_failures=int(s[layout.ST_WRITE_FAILS]),
        limited_ticks=int(s[layout.ST_LIMITED]),
        telemetry_dropped=telemetry_dropped,
        late_ticks=int(s[layout.ST_LATE_TICKS]),
        degraded_ticks=int(s[layout.ST_DEGRADED_TICKS]),
        overrun_bursts=int(s[layout.ST_BURSTS]),
        max_late_fraction=float(s[layout.ST_MAX_LATE_PPM]) / 1e6,
        max_innovation_um=float(s[layout.ST_MAX_INNOVATION_NM]) / 1e3,
        max_still_ticks=int(s[layout.ST_MAX_FROZEN_TICKS]),
        sample_age_mean_us=_mean_us(s[layout.ST_SUM_AGE_NS], s[layout.ST_AGE_TICKS]),
        sample_age_max_us=(
            float(s[layout.ST_MAX_AGE_NS]) / 1e3 if s[layout.ST_AGE_TICKS] else math.nan
        ),
    )


def _mean_us(sum_ns: int, count: int) -> float:
    return float(sum_ns) / count / 1e3 if count else math.nan
