"""The fundamental of a sampled sine response, and when it has stopped changing.

Least squares on [cos, sin, 1] at the known drive frequency: unlike a DFT it needs no
whole number of periods in the window and no window function, and the sample times come
from the loop's slots, so a skipped slot is a missing sample, not a phase error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Fundamental", "SettleDetector", "fundamental"]


@dataclass(frozen=True)
class Fundamental:
    """x(t) ~ offset + amplitude cos(w t + phase)."""

    amplitude: float
    phase_rad: float
    offset: float
    residual_rms: float  # what the sine does not explain (noise, harmonics)

    def lag_behind(self, other: Fundamental) -> float:
        """This signal's phase lag behind ``other``, wrapped to (-pi, pi]."""
        d = other.phase_rad - self.phase_rad
        return math.atan2(math.sin(d), math.cos(d))


def fundamental(t_s: np.ndarray, x: np.ndarray, w_rad_s: float) -> Fundamental:
    """The component of ``x`` at ``w_rad_s`` (same unit as ``x``); needs >= 4 samples."""
    if t_s.shape[0] < 4:
        raise ValueError("a fundamental needs at least 4 samples")
    # Time from the window's start keeps the cos/sin columns well conditioned.
    t0 = float(t_s[0])
    wt = w_rad_s * (t_s - t0)
    a = np.column_stack([np.cos(wt), np.sin(wt), np.ones_like(wt)])
    (c, s, off), *_ = np.linalg.lstsq(a, x, rcond=None)
    resid = x - a @ np.array([c, s, off])
    # c cos + s sin = R cos(wt - atan2(s, c)); referred back to t = 0.
    phase = -math.atan2(s, c) - w_rad_s * t0
    return Fundamental(
        float(math.hypot(c, s)),
        math.atan2(math.sin(phase), math.cos(phase)),
        float(off),
        float(np.sqrt(np.mean(resid * resid))),
    )


class SettleDetector:
    """Steady state when ``windows`` consecutive windows agree with their mean within
    ``tol`` (relative amplitude, and the same figure in radians of phase).

    Deciding from the data, not from a fixed wait: near the jump of a softening response
    the transient lasts many times the linear time constant 1/(xi wn).
    """

    def __init__(self, windows: int, tol: float) -> None:
        self.windows = windows
        self.tol = tol
        self._amp: list[float] = []
        self._phase: list[float] = []

    def add(self, f: Fundamental) -> bool:
        """Take the next window's fundamental; True once settled."""
        self._amp.append(f.amplitude)
        self._phase.append(f.phase_rad)
        return self.settled

    @property
    def drift(self) -> float:
        """The largest relative deviation within the last ``windows`` windows (inf
        before there are enough of them)."""
        if len(self._amp) < self.windows:
            return math.inf
        amp = np.array(self._amp[-self.windows :])
        ph = np.unwrap(np.array(self._phase[-self.windows :]))
        mean = float(np.mean(amp))
        if mean <= 0.0:
            return math.inf
        return float(max(np.max(np.abs(amp - mean)) / mean, np.max(np.abs(ph - np.mean(ph)))))

    @property
    def settled(self) -> bool:
        return self.drift <= self.tol
