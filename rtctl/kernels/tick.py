"""One control tick: reference, observer, sliding-mode law, limits.

This is the function both the offline simulation and the paced loop call, so what the
benchmarks and tests measure is what runs on the rig.

With an output delay of D samples the voltage computed now only acts D samples later, and
with a sensor latency of L samples the sample describes the beam L samples ago. The
observer then runs on the late sample, with the voltage that acted on the beam at that
time (from the tick's own record of the outputs it issued, O_HIST), and the state is
propagated by the model over the L + D samples to when the new output starts acting, with
the outputs that act meanwhile. The law is evaluated on that predicted state against the
reference at that time: a model-based predictor that removes most of the latency's cost
(docs/controller.md). With L = 0 and D <= 1 this is the one-step predictor of earlier
releases, computed from the ``applied_volts`` and ``u_prev`` arguments.

A non-finite sample, or a non-finite observer state or law output, never reaches the
amplifier and never poisons the observer: the tick outputs 0 V at once (the amplifier's
neutral input; 0 is inside every accepted voltage range), resets the observer so the next
good sample starts it afresh, and flags why. Tripping on it is the caller's policy.
"""

from __future__ import annotations

import math

import numpy as np

from rtctl.kernels.jit import inline_kernel
from rtctl.kernels.layout import (
    C_DELAY,
    C_DT,
    C_H,
    C_LATENCY,
    F_BAD_SAMPLE,
    F_BAD_STATE,
    F_CLAMPED,
    F_SLEWED,
    O_HIST,
    O_HIST_N,
    Params,
)
from rtctl.kernels.observer import observer_coast, observer_reset, observer_step
from rtctl.kernels.plant import rk4_step
from rtctl.kernels.reference import reference_at
from rtctl.kernels.smc import limit_voltage, smc_voltage

__all__ = [
    "control_tick",
    "degraded_tick",
    "feedforward_voltage",
    "observe",
    "push_output",
]


@inline_kernel
def observe(
    obs: np.ndarray, y: float, applied_volts: float, dt: float, c: Params, m: Params
) -> float:
    """The velocity estimate for sample ``y``, ``dt`` after the previous one: one observer
    step, or a coast through a gap when the paced loop skipped slots."""
    if dt > 1.5 * c[C_DT]:
        return observer_coast(obs, y, applied_volts, dt, c[C_DT], c[C_H], m)
    return observer_step(obs, y, applied_volts, dt, c[C_H], m)


@inline_kernel
def feedforward_voltage(t: float, hold_s: float, refs: np.ndarray, c: Params, m: Params) -> float:
    """The model's inverse on the reference (the law at zero error), as the one voltage
    that best stands for it over a hold of ``hold_s`` from when the output starts acting
    (``t``, or a sample later with a computation delay): its mean over the hold, taken at
    the slots' midpoints. A held sine sample lags by half the hold; its mean does not, and
    over a hold longer than the period it tends to the reference's own mean."""
    dt = c[C_DT]
    t0 = t + c[C_DELAY] * dt
    n = max(1, min(64, int(hold_s / dt + 0.5)))
    h = hold_s / n
    total = 0.0
    for i in range(n):
        xd, vd, ad = reference_at(t0 + (i + 0.5) * h, refs)
        u, _ = smc_voltage(xd, vd, xd, vd, ad, c, m)
        total += u
    return total / n


@inline_kernel
def push_output(obs: np.ndarray, volts: float) -> None:
    """Record the output of this slot (the latency predictor's history, newest first): once
    per tick, and once more for each slot a late tick skipped (it held the last output)."""
    for i in range(O_HIST_N - 1, 0, -1):
        obs[O_HIST + i] = obs[O_HIST + i - 1]
    obs[O_HIST] = volts


@inline_kernel
def _issued(obs: np.ndarray, age: int) -> float:
    """The output issued ``age`` >= 1 ticks before this one (the oldest kept if older)."""
    return obs[O_HIST + min(age, O_HIST_N) - 1]


@inline_kernel
def _predicted_state(
    dt: float, y: float, obs: np.ndarray, c: Params, m: Params
) -> tuple[float, float, float]:
    """The latency predictor: the observer on a sample L samples old (``dt`` after the
    previous one), then the model over the L + D sample periods to when this tick's output
    starts acting. Returns (x, v) predicted then and the velocity estimate at the sample."""
    latency = c[C_LATENCY]
    delay = int(c[C_DELAY])
    n = int(latency)
    f = latency - n
    # What acted on the beam between the sample before this one and this one: the output
    # issued n + 1 + D ticks ago, and for a fractional L the one before it for the part f.
    held = (1.0 - f) * _issued(obs, n + 1 + delay) + f * _issued(obs, n + 2 + delay)
    v_hat = observe(obs, y, held, dt, c, m)
    # The horizon is L + D sample periods whatever the gap since the last sample was.
    period = c[C_DT]
    x = y
    v = v_hat
    if f > 0.0:
        x, v = rk4_step(x, v, _issued(obs, n + 1 + delay), f * period, m)
    for age in range(n + delay, 0, -1):
        x, v = rk4_step(x, v, _issued(obs, age), period, m)
    return x, v, v_hat


@inline_kernel
def control_tick(
    t: float,
    dt: float,
    y: float,
    applied_volts: float,
    u_prev: float,
    obs: np.ndarray,
    refs: np.ndarray,
    c: Params,
    m: Params,
) -> tuple[float, float, float, float, int]:
    """Voltage to output now, given the sample ``y`` (tip m) taken at time ``t`` (s).

    ``dt`` is the time since the previous sample: the sample period, or a multiple of it
    when the paced loop skipped slots. ``applied_volts`` is what the plant received since
    the previous sample (the observer's input); ``u_prev`` is the last output (the slew
    limit's anchor).
    ``refs`` is a reference pair (rtctl.kernels.reference.reference_at).
    Returns (volts, s, xd, x2_hat, flags), xd being the reference at ``t``, flags F_*.
    """
    if not math.isfinite(y):
        observer_reset(obs)
        return 0.0, math.nan, reference_at(t, refs)[0], math.nan, F_BAD_SAMPLE
    if c[C_LATENCY] != 0.0 or c[C_DELAY] > 1.0:
        x_ahead, v_ahead, v_hat = _predicted_state(dt, y, obs, c, m)
        xd1, vd1, ad1 = reference_at(t + c[C_DELAY] * c[C_DT], refs)
        u, s = smc_voltage(x_ahead, v_ahead, xd1, vd1, ad1, c, m)
        xd = reference_at(t, refs)[0]
        if not (math.isfinite(u) and math.isfinite(v_hat)):
            observer_reset(obs)
            return 0.0, s, xd, v_hat, F_BAD_STATE
        volts, flags = limit_voltage(u, u_prev, c)
        return volts, s, xd, v_hat, flags
    v_hat = observe(obs, y, applied_volts, dt, c, m)
    if c[C_DELAY] == 0.0:
        xd, vd, ad = reference_at(t, refs)
        u, s = smc_voltage(y, v_hat, xd, vd, ad, c, m)
    else:
        x_next, v_next = rk4_step(y, v_hat, u_prev, dt, m)
        xd1, vd1, ad1 = reference_at(t + dt, refs)
        u, s = smc_voltage(x_next, v_next, xd1, vd1, ad1, c, m)
        xd = reference_at(t, refs)[0]  # report the reference of this sample, not the next
    if not (math.isfinite(u) and math.isfinite(v_hat)):
        observer_reset(obs)
        return 0.0, s, xd, v_hat, F_BAD_STATE
    volts, flags = limit_voltage(u, u_prev, c)
    return volts, s, xd, v_hat, flags


@inline_kernel
def degraded_tick(
    t: float,
    dt: float,
    y: float,
    applied_volts: float,
    u_prev: float,
    obs: np.ndarray,
    refs: np.ndarray,
    c: Params,
    m: Params,
    trust: float,
) -> tuple[float, float, float, float, int]:
    """:func:`control_tick` with the feedback weighted by ``trust`` (0..1) against the
    model's feed-forward held over ``dt`` (the paced loop after a late tick: it cannot
    know how long its output will be held, so the last gap stands for it). ``trust`` = 1
    is control_tick itself."""
    u, s, xd, v_hat, flags = control_tick(t, dt, y, applied_volts, u_prev, obs, refs, c, m)
    if trust >= 1.0 or flags & (F_BAD_SAMPLE | F_BAD_STATE):
        return u, s, xd, v_hat, flags
    u_ff = feedforward_voltage(t, dt, refs, c, m)
    volts, lim_flags = limit_voltage(u_ff + trust * (u - u_ff), u_prev, c)
    return volts, s, xd, v_hat, (flags & ~(F_CLAMPED | F_SLEWED)) | lim_flags
