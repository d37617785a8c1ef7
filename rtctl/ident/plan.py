"""``rtctl identify --dry-run``: what the grid will do to the beam, before it does it.

The prior model's harmonic balance along the sweep's own path (amplitudes upwards, each
on the branch the beam would be on), the points the safety rule would skip, and the
least time the sweep needs. Nothing is opened or driven.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass

from rtctl.config import RtctlConfig
from rtctl.ident.config import IdentifyConfig
from rtctl.ident.fit import LinearMode
from rtctl.ident.harmonic import TipParams, response
from rtctl.ident.sweep import (
    MODE1,
    MODE2,
    check_grid,
    least_periods,
    least_periods_for,
    mode2_freqs,
    predicted_sweep,
    prior_mode2,
    ramp_time_s,
)
from rtctl.physics.model import modal_model

__all__ = ["PlannedPoint", "format_plan", "plan_sweep"]


@dataclass(frozen=True)
class PlannedPoint:
    freq_rad_s: float
    voltage_v: float
    amplitude_um: float  # nan: no steady state below the prior's fold
    lag_deg: float
    skipped: bool  # over identify.max_response_um: the sweep would not drive it
    mode: int = MODE1  # MODE2: the small sweep around the second mode (driven first)


def plan_sweep(cfg: RtctlConfig, icfg: IdentifyConfig) -> tuple[list[PlannedPoint], float]:
    """The planned points and the least time the sweep takes (s); refuses the grid as
    the sweep would (ConfigError)."""
    check_grid(cfg, icfg)
    prior = TipParams.of(modal_model(cfg.model))
    predicted = {
        (q.freq_rad_s, q.voltage_v): q
        for q in predicted_sweep(prior, icfg.freqs_rad_s, icfg.amplitudes_v)
    }
    out = []
    least_s = 0.0
    w2, xi2, r2 = prior_mode2(cfg.model)
    static1 = prior.b_m_s2_per_v / prior.wn_rad_s**2
    mode2 = LinearMode(w2, xi2, r2)
    v2 = icfg.mode2_amplitude_v
    for w in mode2_freqs(cfg, icfg):
        amp1, lag1 = response(prior, w, v2)
        x = amp1 * cmath.exp(-1j * lag1) + v2 * mode2.response(w, static1)
        out.append(PlannedPoint(w, v2, abs(x) * 1e6, -math.degrees(cmath.phase(x)), False, MODE2))
        periods = least_periods_for(icfg, icfg.mode2_window_periods) + icfg.measure_periods
        least_s += icfg.blend_s + periods * 2.0 * math.pi / w
    ramp_s = ramp_time_s(cfg, icfg)
    for w in icfg.freqs_rad_s:
        over = False
        for v in sorted(icfg.amplitudes_v):
            q = predicted.get((w, v))
            amp = q.amplitude_um if q else math.nan
            over = over or not amp <= icfg.max_response_um
            out.append(PlannedPoint(w, v, amp, math.degrees(q.lag_rad) if q else math.nan, over))
            if not over:
                periods = least_periods(icfg) + icfg.measure_periods
                least_s += ramp_s + periods * 2.0 * math.pi / w
    return out, least_s


def format_plan(points: list[PlannedPoint], least_s: float, icfg: IdentifyConfig) -> str:
    lines = [
        "planned sweep (the prior model's harmonic balance; nothing driven):",
        f"{'rad/s':>8s} {'V':>6s} {'um':>8s} {'lag deg':>8s}",
    ]
    for p in points:
        mark = "  skipped: over identify.max_response_um" if p.skipped else ""
        mark += "  (mode-2 sweep)" if p.mode == MODE2 else ""
        lines.append(
            f"{p.freq_rad_s:8g} {p.voltage_v:6g} {p.amplitude_um:8.2f} {p.lag_deg:8.1f}{mark}"
        )
    driven = [p for p in points if not p.skipped]
    peak = max((p.amplitude_um for p in driven), default=math.nan)
    lines.append(
        f"{len(driven)} of {len(points)} points driven, largest {peak:.1f} um "
        f"(identify.max_response_um = {icfg.max_response_um:g}); at least {least_s:.1f} s"
    )
    return "\n".join(lines)
