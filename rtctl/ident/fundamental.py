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
    """Steady state: the means of the last three blocks of ``windows`` windows agree
    within ``tol`` (relative amplitude, and the same figure in radians of phase), or
    within what the windows' scatter can resolve (``z`` standard errors of a difference
    of two block means), whichever is larger.

    Deciding from the data, not from a fixed wait: near the jump of a softening response
    the transient lasts many times the linear time constant 1/(xi wn). Three blocks, not
    two: at the turn of a slow swing (a beat with a disturbance at a nearby frequency) two
    blocks either side of the turn have equal means; the middle one of three does not.
    The scatter term is for a loop that stalls: while it is late the output holds its
    last value, which kicks the beam; on this VM (about 100 stalls a second) 10-period
    windows scatter by 1-2 %, so a fixed 0.2 % would never be met.
    """

    blocks = 3

    def __init__(self, windows: int, tol: float, z: float = 3.0) -> None:
        if windows < 2:
            raise ValueError("a block needs at least 2 windows")
        self.windows = windows
        self.tol = tol
        self.z = z
        self._amp: list[float] = []
        self._phase: list[float] = []

    def add(self, f: Fundamental) -> bool:
        """Take the next window's fundamental; True once settled."""
        self._amp.append(f.amplitude)
        self._phase.append(f.phase_rad)
        return self.settled

    def _series(self) -> tuple[np.ndarray, np.ndarray] | None:
        n = self.blocks * self.windows
        if len(self._amp) < n:
            return None
        amp = np.array(self._amp[-n:])
        mean = float(np.mean(amp))
        if mean <= 0.0:
            return None
        return amp / mean, np.unwrap(np.array(self._phase[-n:]))

    @property
    def drift(self) -> float:
        """The spread of the last three block means (inf before there are three blocks):
        relative amplitude, or radians of phase, whichever is larger."""
        s = self._series()
        if s is None:
            return math.inf
        means = [np.mean(x.reshape(self.blocks, self.windows), axis=1) for x in s]
        return float(max(np.max(m) - np.min(m) for m in means))

    @property
    def resolution(self) -> float:
        """The smallest drift the windows' scatter can tell from none."""
        s = self._series()
        if s is None:
            return math.inf
        se = []
        for x in s:
            # The scatter from successive differences (von Neumann): a slow change (a
            # decay, a beat, a drift) moves neighbours together and barely counts, so it
            # cannot widen the allowance for itself; kicks from stalls, which decorrelate
            # within a window or two, count in full.
            d = np.diff(x)
            sigma = math.sqrt(float(d @ d) / (2.0 * d.shape[0]))
            se.append(sigma * math.sqrt(2.0 / self.windows))
        return self.z * max(se)

    @property
    def settled(self) -> bool:
        drift = self.drift  # inf until there are three blocks
        return math.isfinite(drift) and drift <= max(self.tol, self.resolution)
