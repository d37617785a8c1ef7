"""Replay the loop's overrun trip over a run recorded with the timing trips off.

``rtctl jitter`` and ``bench/jitter.py`` run the paced loop under
``rtctl.config.NO_TIMING_TRIPS`` so that a VM hiccup does not end the measurement; this
module then asks what the *configured* loop would have done with the same ticks. It
replays the three overrun rules of ``_account_misses`` (rtctl/kernels/loopsteps.py), with
the thresholds taken from the same arrays the engine gives the loop
(``rtctl.engine.arrays.timing_array`` / ``limits_array``), in the loop's order:

* ``consecutive``: ``trip_consecutive_misses`` or more missed slots in a row;
* ``window``: more than ``max_miss_fraction`` of a ``miss_window_s`` window's ticks in
  missed slots (windows of whole ticks, from tick 0, as the loop counts them);
* ``density``: the exponentially weighted missed-slot fraction (``late_window_s``) above
  ``max_late_fraction``.

A tick's missed slots are the slots it skipped (``wake_late // period``) plus its own
when ``late + compute > period``. Telemetry carries no per-tick compute time, so the
replay takes one figure for every tick (the run's median): that rule can differ from
the loop's only for ticks that woke within a compute time of their slot's end. After a
trip the rules restart as a ``clear_trip`` restarts them (run, window count and density
to 0), so the count is what a supervisor that clears every trip at once would have seen.
Ticks missing from the record (dropped telemetry) count as on time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rtctl.config import RtctlConfig
from rtctl.engine.arrays import limits_array, timing_array
from rtctl.kernels import layout

__all__ = [
    "Replay",
    "Trip",
    "TripRules",
    "format_rate",
    "reconcile",
    "replay_trips",
    "verdict_line",
]

RULES = ("consecutive", "window", "density")


@dataclass(frozen=True)
class TripRules:
    """The overrun thresholds as the loop holds them (0 / < 0 / > 1: the rule is off)."""

    period_ns: int
    consecutive_slots: int  # trip at this many missed slots in a row (0: never)
    window_ticks: int
    window_max_slots: int  # trip above this many missed slots in one window (< 0: never)
    density_decay: float  # per-slot keep factor of the missed-slot density
    max_density: float  # trip above this density (> 1: never)

    @classmethod
    def from_config(cls, cfg: RtctlConfig) -> TripRules:
        """From the arrays the engine builds for the loop, so the values cannot drift."""
        tm = timing_array(cfg.loop, 0)
        lim = limits_array(cfg)
        return cls(
            int(tm[layout.TM_PERIOD_NS]),
            int(tm[layout.TM_TRIP_CONSECUTIVE]),
            int(tm[layout.TM_WINDOW_TICKS]),
            int(tm[layout.TM_WINDOW_MAX]),
            float(lim[layout.LP_LATE_DECAY]),
            float(lim[layout.LP_MAX_LATE_FRACTION]),
        )

    @property
    def any_on(self) -> bool:
        return self.consecutive_slots > 0 or self.window_max_slots >= 0 or self.max_density <= 1


@dataclass(frozen=True)
class Trip:
    """One trip the configured loop would have taken: its tick, rule, value and limit."""

    tick: int
    rule: str  # one of RULES
    value: float  # slots (consecutive, window) or a fraction (density)
    limit: float


@dataclass
class Replay:
    """What the configured rules made of the record."""

    ticks: int
    trips: list[Trip] = field(default_factory=list)
    longest_miss_slots: int = 0  # longest run of missed slots (ignoring trips)
    max_density: float = 0.0  # highest missed-slot density reached (ignoring trips)
    missed_ticks: int = 0
    skipped_slots: int = 0

    def trips_by_rule(self) -> dict[str, int]:
        return {rule: sum(t.rule == rule for t in self.trips) for rule in RULES}


def missed_slots(wake_late_ns: np.ndarray, period_ns: int, compute_ns: float) -> np.ndarray:
    """Each tick's missed slots: skipped ones, plus its own if its output came late."""
    late = np.asarray(wake_late_ns, dtype=np.int64)
    skip = late // period_ns
    own = (late - skip * period_ns) + compute_ns > period_ns
    return skip + own.astype(np.int64)


@dataclass
class _State:
    """The rules' running state (the loop's ST_CONSECUTIVE, ST_WINDOW_MISSES, G_DENSITY)."""

    run_slots: int = 0
    window_slots: int = 0
    window: int = 0
    density: float = 0.0

    def clear(self) -> None:
        """What ``clear_trip`` resets (the window's boundaries stay)."""
        self.run_slots = self.window_slots = 0
        self.density = 0.0


def _keep(decay: float, slots: int) -> float:
    """The density's keep factor over ``slots`` slots, as guard.miss_density takes it."""
    if slots == 1:
        return decay
    return math.exp(slots * math.log(decay)) if decay > 0.0 else 0.0


def _check(r: TripRules, s: _State) -> tuple[str, float, float] | None:
    """The loop's order: consecutive, window, density."""
    if 0 < r.consecutive_slots <= s.run_slots:
        return "consecutive", float(s.run_slots), float(r.consecutive_slots)
    if 0 <= r.window_max_slots < s.window_slots:
        return "window", float(s.window_slots), float(r.window_max_slots)
    if s.density > r.max_density:
        return "density", s.density, r.max_density
    return None


def replay_trips(
    rules: TripRules, tick: np.ndarray, wake_late_ns: np.ndarray, compute_ns: float = 0.0
) -> Replay:
    """Replay the rules over ticks (increasing tick numbers) and their wake-up lateness.

    Only ticks with missed slots change a rule's state beyond the density's decay, so
    the walk visits those alone and decays the density over the on-time ticks between."""
    tick = np.asarray(tick, dtype=np.int64)
    missed = missed_slots(wake_late_ns, rules.period_ns, compute_ns)
    skip = np.asarray(wake_late_ns, dtype=np.int64) // rules.period_ns
    out = Replay(int(tick.size), missed_ticks=int(np.count_nonzero(missed)))
    out.skipped_slots = int(skip.sum())
    state, free_run, free_density = _State(), 0, 0.0
    last_tick, prev_miss = -1, -2
    for i in np.flatnonzero(missed):
        t, m, slots = int(tick[i]), int(missed[i]), int(skip[i]) + 1
        gap_keep = rules.density_decay ** (t - last_tick - 1)  # on-time ticks in between
        keep = _keep(rules.density_decay, slots)
        state.density = (state.density * gap_keep) * keep + (1.0 - keep) * (m / slots)
        free_density = (free_density * gap_keep) * keep + (1.0 - keep) * (m / slots)
        adjacent = t == prev_miss + 1
        state.run_slots = state.run_slots + m if adjacent else m
        free_run = free_run + m if adjacent else m
        window = t // rules.window_ticks
        if window != state.window:
            state.window, state.window_slots = window, 0
        state.window_slots += m
        out.longest_miss_slots = max(out.longest_miss_slots, free_run)
        out.max_density = max(out.max_density, free_density)
        hit = _check(rules, state)
        if hit is not None:
            out.trips.append(Trip(t, *hit))
            state.clear()
        last_tick, prev_miss = t, t
    return out


def reconcile(
    rules: TripRules, r: Replay, loop_longest_slots: int, loop_max_density: float
) -> Replay:
    """Add one trip (tick -1: not located) when the replay found none but the loop's own
    exact counters of the same run (run with no trip, so never cleared) crossed a limit:
    the replay's one-compute-for-all can miss a tick's own late output."""
    if r.trips:
        return r
    if 0 < rules.consecutive_slots <= loop_longest_slots:
        r.trips.append(Trip(-1, "consecutive", float(loop_longest_slots), rules.consecutive_slots))
    elif loop_max_density > rules.max_density:
        r.trips.append(Trip(-1, "density", loop_max_density, rules.max_density))
    return r


def format_rate(rate_hz: float) -> str:
    """20000 -> '20 kHz', 12500 -> '12.5 kHz', 500 -> '500 Hz'."""
    return f"{rate_hz / 1e3:g} kHz" if rate_hz >= 1e3 else f"{rate_hz:g} Hz"


def verdict_line(
    rate_hz: float,
    rules: TripRules,
    r: Replay,
    seconds: float,
    p99_us: float,
    cyclictest_p99_us: float | None,
) -> str:
    """The answer first: would the configured loop have tripped, then the two figures
    that say why (the longest miss against its limit, p99 lateness against cyclictest)."""
    n = len(r.trips)
    head = f"{format_rate(rate_hz)} with this configuration: "
    if n == 0:
        head += f"OK, no trip in {seconds:g} s"
    else:
        head += f"would have tripped {n} time{'s' if n != 1 else ''} in {seconds:g} s"
    limit = str(rules.consecutive_slots) if rules.consecutive_slots > 0 else "off"
    ct = (
        f"vs cyclictest {cyclictest_p99_us:.0f} us"
        if cyclictest_p99_us is not None
        else "(no cyclictest)"
    )
    return (
        f"{head} (longest miss {r.longest_miss_slots} slots, limit {limit}); "
        f"p99 lateness {p99_us:.0f} us {ct}"
    )
