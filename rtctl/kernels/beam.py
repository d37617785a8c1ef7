"""The simulated beam as a real one is: several bending modes, an amplifier with a finite
bandwidth, an output delay and a sensor that reports late and averages.

Shared by the offline closed loop and the ``sim`` driver backend, so the unpaced study and
the paced daemon on ``sim`` see the same beam. State layout B_*, parameters X_* (exact
per-substep maps built by rtctl.physics.simenv.beam_array).

* Mode 1 is the paper's nonlinear equation (21), integrated by RK4 in substeps.
* Modes 2.. are linear and driven by the same voltage. Their tip contributions add to
  mode 1's. They step by exact maps, so a 46 krad/s mode needs no finer substeps than
  mode 1.
* The amplifier's pole a: its output relaxes to the commanded voltage as
  exp(-a t) within a period. RK4 sees it at the substep's ends and middle; the modes'
  maps include it exactly.
* The sensor's value at sample k is the mean of the tip over the N measuring instants
  ending at (k - L) dt. A fractional L interpolates the stored tip history by the cubic
  through four samples.
"""

from __future__ import annotations

import numpy as np

from rtctl.kernels.jit import inline_kernel
from rtctl.kernels.layout import (
    B_COUNT,
    B_HIGH,
    B_PEAK,
    B_QUEUE,
    B_RING,
    B_RING_N,
    B_V,
    B_VA,
    B_X,
    X_AMP_E,
    X_AMP_EH,
    X_MODE_STRIDE,
    X_MODES,
    X_N,
    Params,
)
from rtctl.kernels.plant import rk4_step, rk4_step_inputs

__all__ = [
    "beam_period",
    "beam_tip",
    "beam_tip_velocity",
    "output_delay",
    "sensor_push",
    "sensor_value",
]


@inline_kernel
def beam_tip(b: np.ndarray, xm: Params) -> float:
    """The tip displacement: mode 1's plus every higher mode's, m."""
    x = b[B_X]
    for j in range(int(xm[X_N])):
        x += b[B_HIGH + 2 * j]
    return x


@inline_kernel
def beam_tip_velocity(b: np.ndarray, xm: Params) -> float:
    """The tip velocity, m/s."""
    v = b[B_V]
    for j in range(int(xm[X_N])):
        v += b[B_HIGH + 2 * j + 1]
    return v


@inline_kernel
def beam_period(
    b: np.ndarray,
    target_v: float,
    disturbance_v: float,
    dt: float,
    substeps: int,
    m: Params,
    xm: Params,
) -> None:
    """Advance the beam by one period: the amplifier driven toward ``target_v`` (its
    saturated output for the commanded voltage), ``disturbance_v`` added at the plant's
    input. Keeps the largest |tip| over the substeps in ``b[B_PEAK]``."""
    h = dt / substeps
    n_high = int(xm[X_N])
    e_full = xm[X_AMP_E]
    e_half = xm[X_AMP_EH]
    x = b[B_X]
    v = b[B_V]
    peak = 0.0
    if n_high == 0 and e_full == 0.0:  # the single-mode beam with an ideal amplifier
        volts = target_v + disturbance_v
        for _ in range(substeps):
            x, v = rk4_step(x, v, volts, h, m)
            if abs(x) > peak:  # NaN never compares greater: a NaN beam shows in B_X
                peak = abs(x)
        b[B_X] = x
        b[B_V] = v
        b[B_VA] = target_v
        b[B_PEAK] = peak
        return
    va = b[B_VA]
    for _ in range(substeps):
        gap = va - target_v if e_full > 0.0 else 0.0  # an ideal amplifier follows at once
        u0 = target_v + gap + disturbance_v
        x, v = rk4_step_inputs(
            x, v, u0, target_v + gap * e_half + disturbance_v, target_v + gap * e_full, h, m
        )
        tip = x
        for j in range(n_high):
            k = X_MODES + X_MODE_STRIDE * j
            i = B_HIGH + 2 * j
            xj = b[i]
            vj = b[i + 1]
            held = target_v + disturbance_v
            b[i] = xm[k] * xj + xm[k + 1] * vj + xm[k + 4] * held + xm[k + 6] * gap
            b[i + 1] = xm[k + 2] * xj + xm[k + 3] * vj + xm[k + 5] * held + xm[k + 7] * gap
            tip += b[i]
        va = target_v + gap * e_full
        if abs(tip) > peak:
            peak = abs(tip)
    b[B_X] = x
    b[B_V] = v
    b[B_VA] = va
    b[B_PEAK] = peak


@inline_kernel
def output_delay(b: np.ndarray, volts: float, delay: int) -> float:
    """Queue the output just issued; return the one that acts now (issued ``delay``
    samples ago, 0 V before the loop had issued that many)."""
    if delay <= 0:
        return volts
    acting = b[B_QUEUE]
    for i in range(delay - 1):
        b[B_QUEUE + i] = b[B_QUEUE + i + 1]
    b[B_QUEUE + delay - 1] = volts
    return acting


@inline_kernel
def sensor_push(b: np.ndarray, tip_m: float) -> None:
    """Store the tip at this sample instant: the sensor's measurement history."""
    n = int(b[B_COUNT])
    b[B_RING + n % B_RING_N] = tip_m
    b[B_COUNT] = n + 1


@inline_kernel
def _tip_back(b: np.ndarray, back: int) -> float:
    """The tip ``back`` samples before the newest stored one (the oldest if further)."""
    n = int(b[B_COUNT])
    if back > n - 1:
        back = n - 1
    return b[B_RING + (n - 1 - back) % B_RING_N]


@inline_kernel
def _tip_at(b: np.ndarray, age: float) -> float:
    """The tip ``age`` samples ago; a fractional age takes the cubic through the four
    stored samples around it (the newest four when it is under one sample)."""
    k = int(age)  # age >= 0
    f = age - k
    if f == 0.0:
        return _tip_back(b, k)
    j0 = max(k - 1, 0)
    s = age - j0  # in (0, 3): where the age falls among the nodes j0 .. j0 + 3
    p0 = _tip_back(b, j0)
    p1 = _tip_back(b, j0 + 1)
    p2 = _tip_back(b, j0 + 2)
    p3 = _tip_back(b, j0 + 3)
    return (
        -(s - 1.0) * (s - 2.0) * (s - 3.0) / 6.0 * p0
        + s * (s - 2.0) * (s - 3.0) / 2.0 * p1
        - s * (s - 1.0) * (s - 3.0) / 2.0 * p2
        + s * (s - 1.0) * (s - 2.0) / 6.0 * p3
    )


@inline_kernel
def sensor_value(b: np.ndarray, latency: float, n_average: int) -> float:
    """What the sensor reports now: the mean of its last ``n_average`` measurements, the
    newest taken ``latency`` samples ago."""
    if n_average <= 1:
        return _tip_at(b, latency)
    total = 0.0
    for i in range(n_average):
        total += _tip_at(b, latency + i)
    return total / n_average
