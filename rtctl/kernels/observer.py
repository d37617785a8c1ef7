"""The reduced-order high-gain velocity observer, eqs. (38), (39), (42).

Discretisation (PAPER.md point 7). A plain Euler step with y held over the sample puts a
half-sample lag on the position the observer sees: at 2.5 krad/s and 20 kHz that is a
0.06 rad phase error, several percent of the velocity (6.8 % measured). Here each tick
integrates eq. (38) from the previous sample to this one with RK4, the voltage that was
actually applied over that interval held, and the measurement interpolated between samples
already taken. The interpolation must be better than linear: eq. (38) feeds y in with gain
h^2, so an interpolation error dy shows in the velocity amplified by about h/w. Linear
interpolation (error ~ (w dt)^2/12) cost 0.4 % at h = 8,000 rad/s when measured; the
quadratic through the last three samples used here (error ~ (w dt)^3/16) costs under 0.1 %
at 2.5-2.8 krad/s (tests/test_observer.py asserts that bound and the Euler baseline's).
"""

from __future__ import annotations

import numpy as np

from rtctl.kernels.jit import inline_kernel, kernel
from rtctl.kernels.layout import (
    M_B,
    O_COAST_MISS,
    O_HIST,
    O_PEAK,
    O_RB,
    O_READY,
    O_V,
    O_W,
    O_Y,
    O_Y2,
    Params,
)
from rtctl.kernels.plant import drift, rk4_step

__all__ = ["observer_coast", "observer_reset", "observer_step", "observer_step_euler"]


@inline_kernel
def observer_reset(o: np.ndarray) -> None:
    """Forget the past: the next sample re-initialises the observer at zero velocity. The
    record of issued outputs (O_HIST) stays: those outputs still act on the beam. Of the
    real_beam design's state only the identified stiffness (a property of the beam, not
    of the samples) stays; its sample history, identifier, integral and model states
    restart with the next sample."""
    o[:O_RB] = 0.0
    o[O_RB + 1 : O_HIST] = 0.0


@inline_kernel
def _start(o: np.ndarray, y: float, h: float) -> float:
    """First sample: no velocity information yet, so start at x2_hat = 0 (w = -h y)."""
    o[O_W] = -h * y
    o[O_Y] = y
    o[O_Y2] = y
    o[O_V] = 0.0
    o[O_READY] = 1.0
    return 0.0


@inline_kernel
def _w_dot(w: float, y: float, volts: float, h: float, m: Params) -> float:
    """Eq. (38): w' = -h (w + h y) + f0(y, w + h y, u)."""
    v_hat = w + h * y
    return -h * v_hat + drift(y, v_hat, m) + m[M_B] * volts


@inline_kernel
def observer_step(
    o: np.ndarray, y: float, applied_volts: float, dt: float, h: float, m: Params
) -> float:
    """Take the sample ``y`` (tip m) and return the velocity estimate x2_hat (m/s).

    ``applied_volts`` is the plant voltage that was in effect since the previous sample.
    """
    if o[O_READY] == 0.0:
        return _start(o, y, h)
    y1 = o[O_Y]
    # Quadratic through y(-dt), y(0), y(dt), evaluated at dt/2.
    y_half = 0.125 * (3.0 * y + 6.0 * y1 - o[O_Y2])
    w = o[O_W]
    k1 = _w_dot(w, y1, applied_volts, h, m)
    k2 = _w_dot(w + 0.5 * dt * k1, y_half, applied_volts, h, m)
    k3 = _w_dot(w + 0.5 * dt * k2, y_half, applied_volts, h, m)
    k4 = _w_dot(w + dt * k3, y, applied_volts, h, m)
    w = w + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    v_hat = w + h * y
    o[O_W] = w
    o[O_Y2] = y1
    o[O_Y] = y
    o[O_V] = v_hat
    return v_hat


@kernel
def observer_step_euler(
    o: np.ndarray, y: float, applied_volts: float, dt: float, h: float, m: Params
) -> float:
    """The naive forward-Euler discretisation with y held, kept as the documented baseline."""
    if o[O_READY] == 0.0:
        return _start(o, y, h)
    w = o[O_W] + dt * _w_dot(o[O_W], o[O_Y], applied_volts, h, m)
    o[O_W] = w
    o[O_Y] = y
    o[O_V] = w + h * y
    return o[O_V]


@inline_kernel
def observer_coast(
    o: np.ndarray, y: float, applied_volts: float, elapsed: float, dt: float, h: float, m: Params
) -> float:
    """Take the sample ``y`` after a gap of ``elapsed`` > dt (the paced loop skipped slots).

    One RK4 step over the gap would be unstable (h * elapsed >> 2.8), and interpolating y
    across it is meaningless. Instead the state estimate coasts through the gap on the
    model alone, with the voltage the output held, in steps of dt; the observer then
    restarts from the predicted velocity at the new sample. The largest |x| along the
    coasted path is kept in ``o[O_PEAK]``: the excursion no sample saw (the position limit
    is checked on it), and how far the path ended from the sample in ``o[O_COAST_MISS]``
    (a path that missed the sample is no evidence of anything).
    """
    if o[O_READY] == 0.0:
        return _start(o, y, h)
    x = o[O_Y]
    v = o[O_V]
    peak = abs(y)
    for _ in range(int(elapsed / dt + 0.5)):
        x, v = rk4_step(x, v, applied_volts, dt, m)
        peak = max(peak, abs(x))
    o[O_PEAK] = peak
    o[O_COAST_MISS] = abs(x - y)
    o[O_W] = v - h * y
    o[O_Y] = y
    o[O_Y2] = y - v * dt  # where the beam was one period ago: no false standstill
    o[O_V] = v
    return v
