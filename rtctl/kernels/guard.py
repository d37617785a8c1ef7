"""Plausibility and timing guards of the paced loop: what the samples alone cannot show.

The loop's own checks (position limit, NaN, driver status) look at one sample. These look
at the beam through the model, so that a sensor which freezes, a sample that jumps, an
excursion between samples or a run of late ticks is caught before it moves the beam far
(docs/safety.md derives each bound):

* **frozen sample** (:func:`frozen_check`): the sample stays within ``band`` of the first
  of its run while a linear increment model, started from the observer's (averaged)
  velocity at the run's first sample and driven by the applied voltage less its mean
  over the run, says the beam moved more than ``motion``. A still beam under a constant
  voltage keeps that model at rest whatever the model's static error, so holding still
  never trips; a moving beam leaves the band within a tick or two.
* **innovation**: the sample against the model's one-step prediction from the previous
  sample and velocity estimate, the voltage applied in between (:func:`predict_next`,
  made once per tick and kept in ``G_PRED``).
* **predicted excursion** (:func:`predict_next`): where the beam will be at the next
  sample under the voltage that acts until then; across skipped slots the observer's coast
  keeps the largest excursion no sample saw (``O_PEAK``).
* **late ticks** (:func:`trust_after`, :func:`miss_density`): after a tick that woke a
  period or more late, the feedback's weight drops to 0 and comes back over the following
  on-time ticks, so the law never acts on a stale estimate with a high gain and a hold of
  unknown length; the missed-slot density (an exponentially weighted fraction of slots
  without a timely output) trips the loop when it stays high.

Each is a few flops per tick; the guard's state is a small float64 array owned by the loop.
"""

from __future__ import annotations

import math

import numpy as np

from rtctl.kernels.jit import inline_kernel
from rtctl.kernels.layout import M_B, M_MU, M_WN2, Params
from rtctl.kernels.plant import rk4_step

__all__ = [
    "G_PRED_U",
    "G_PRED_V",
    "G_PRED_Y",
    "G_SIZE",
    "G_TRUST",
    "frozen_check",
    "frozen_reset",
    "guard_reset",
    "late_trust",
    "miss_density",
    "observer_age",
    "predict_next",
    "predict_over",
    "trust_after",
]

# Guard state (float64), the loop's own.
G_ANCHOR_Y = 0  # the first sample of the current still run, m
G_ANCHOR_U = 1  # the sum of the voltages applied over the run, V
G_DX = 2  # the increment model's displacement since, m
G_DV = 3  # ... and velocity, m/s
G_RUN = 4  # samples in the run (0: no run)
G_TRUST = 5  # weight of the feedback in the output, 0..1
G_DENSITY = 6  # missed-slot density, 0..1
G_OBS_TICKS = 7  # good samples since the observer (re)started
G_V_MEAN = 8  # the observer's velocity, averaged over ~1/V_MEAN_GAIN samples, m/s
G_PRED = 9  # the position the last tick predicted for this sample, m
# The last new sample, its velocity estimate and the voltage acting after it: a sample
# that comes more than a period after it (a sensor that held its value for some ticks,
# then caught up) is judged against the model's prediction over that spacing, not one
# period's. Judged against one period's, a stream that stalled for 6 periods at 95 um,
# 2500 rad/s read as a 32 um innovation: a trip on a sensor that had done nothing wrong.
G_PRED_Y = 10  # m
G_PRED_V = 11  # m/s
G_PRED_U = 12  # V
G_SIZE = 13
# A coarse ADC's code step kicks the velocity estimate for a sample or two (h x one code:
# 5 mm/s at 0.49 um); a still run starts exactly there. Averaged over 8 samples the kick
# is a quarter as large, a real velocity is kept (the run's start is judged with it).
V_MEAN_GAIN = 0.125


@inline_kernel
def guard_reset(g: np.ndarray) -> None:
    """A fresh guard: no still run, full feedback, no misses."""
    g[:] = 0.0
    g[G_TRUST] = 1.0


@inline_kernel
def frozen_reset(g: np.ndarray) -> None:
    """Forget the still run (a held sample, the observer restarted)."""
    g[G_RUN] = 0.0


@inline_kernel
def observer_age(g: np.ndarray, ready: bool) -> float:
    """Good samples the observer has taken since it (re)started, this one included: its
    velocity is an assumption (0) at the start, an estimate only after ~5/h."""
    if not ready:
        g[G_OBS_TICKS] = 0.0
    else:
        g[G_OBS_TICKS] += 1.0
    return g[G_OBS_TICKS]


@inline_kernel
def _increment_step(x: float, v: float, du: float, dt: float, m: Params) -> tuple[float, float]:
    """RK4 of dx'' = -mu dx' - wn^2 dx + b du (the model's linear part, about the anchor)."""
    mu = m[M_MU]
    wn2 = m[M_WN2]
    f = m[M_B] * du
    a1 = f - mu * v - wn2 * x
    v2 = v + 0.5 * dt * a1
    a2 = f - mu * v2 - wn2 * (x + 0.5 * dt * v)
    v3 = v + 0.5 * dt * a2
    a3 = f - mu * v3 - wn2 * (x + 0.5 * dt * v2)
    v4 = v + dt * a3
    a4 = f - mu * v4 - wn2 * (x + dt * v3)
    x_new = x + dt / 6.0 * (v + 2.0 * v2 + 2.0 * v3 + v4)
    v_new = v + dt / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    return x_new, v_new


@inline_kernel
def frozen_check(
    g: np.ndarray,
    y: float,
    v_hat: float,
    applied_v: float,
    slots: int,
    dt: float,
    band_m: float,
    m: Params,
) -> tuple[float, float]:
    """Take sample ``y`` (``slots`` periods after the previous one, ``applied_v`` held in
    between; ``v_hat`` the observer's velocity after it). Returns (samples the run has
    lasted, |displacement| the increment model gives since its first sample).

    The model's input is the voltage less its mean over the run: a still beam under a
    voltage that chatters about a constant (a coarse ADC's code flicker makes the law do
    that) drives it with zero mean, where a single voltage taken as the anchor would be
    an offset of up to half the chatter. A law ramping against a frozen sample still
    drives it, by half the ramp. The model starts from the averaged velocity estimate."""
    g[G_V_MEAN] += (v_hat - g[G_V_MEAN]) * V_MEAN_GAIN
    if g[G_RUN] > 0.0 and abs(y - g[G_ANCHOR_Y]) <= band_m:
        g[G_RUN] += 1.0
        g[G_ANCHOR_U] += applied_v
        du = applied_v - g[G_ANCHOR_U] / g[G_RUN]
        x = g[G_DX]
        v = g[G_DV]
        for _ in range(slots):
            x, v = _increment_step(x, v, du, dt, m)
        g[G_DX] = x
        g[G_DV] = v
        return g[G_RUN], abs(x)
    g[G_ANCHOR_Y] = y
    g[G_ANCHOR_U] = applied_v
    g[G_DX] = 0.0
    g[G_DV] = g[G_V_MEAN]
    g[G_RUN] = 1.0
    return 1.0, 0.0


@inline_kernel
def predict_next(y: float, v_hat: float, volts: float, dt: float, m: Params) -> float:
    """The position the model predicts at the next sample with ``volts`` acting, m: the
    excursion the limit is checked on now, and the next sample's innovation reference."""
    x_next, _ = rk4_step(y, v_hat, volts, dt, m)
    return x_next


@inline_kernel
def predict_over(
    y: float, v_hat: float, volts: float, spacing: float, dt: float, m: Params
) -> float:
    """:func:`predict_next` over ``spacing`` seconds, in steps of at most ``dt`` (up to
    64 of them; RK4 is accurate to well under 1 % at one period's step)."""
    n = min(64, max(1, int(spacing / dt - 1e-9) + 1))
    h = spacing / n
    x = y
    v = v_hat
    for _ in range(n):
        x, v = rk4_step(x, v, volts, h, m)
    return x


@inline_kernel
def late_trust(trust: float, late_tick: bool, step: float) -> float:
    """The feedback weight after ``trust``: 0 for a late tick, else ``step`` more, up to 1."""
    if late_tick:
        return 0.0
    return min(1.0, trust + step)


@inline_kernel
def trust_after(g: np.ndarray, late_tick: bool, step: float) -> float:
    """The feedback weight for this tick (:func:`late_trust`), kept in the guard state."""
    g[G_TRUST] = late_trust(g[G_TRUST], late_tick, step)
    return g[G_TRUST]


@inline_kernel
def miss_density(g: np.ndarray, slots: int, missed: int, decay: float) -> float:
    """Account ``missed`` of the ``slots`` slots this tick covered; the density now (an
    exponentially weighted fraction of missed slots, time constant 1/(1 - decay) slots)."""
    keep = decay  # the common case: one slot, no exp
    if slots != 1:
        keep = math.exp(slots * math.log(decay)) if decay > 0.0 else 0.0
    g[G_DENSITY] = g[G_DENSITY] * keep + (1.0 - keep) * (missed / slots)
    return g[G_DENSITY]
