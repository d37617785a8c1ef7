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
    C_BHAT,
    C_DELAY,
    C_DESIGN,
    C_DT,
    C_FIR,
    C_FIR_MAX,
    C_GDELAY,
    C_H,
    C_HM,
    C_HM_MAX,
    C_HM_STRIDE,
    C_ID_EMA,
    C_ID_GATE,
    C_ID_KMAX,
    C_ID_L1,
    C_ID_RATE,
    C_K,
    C_KRES,
    C_LAMBDA,
    C_LATENCY,
    C_LI,
    C_NFIR,
    C_PHI,
    F_BAD_SAMPLE,
    F_BAD_STATE,
    F_CLAMPED,
    F_SLEWED,
    M_B,
    M_K1,
    M_K2,
    M_MU,
    M_MU1,
    M_WN2,
    O_AGE,
    O_AGE_SET,
    O_HIST,
    O_HIST_N,
    O_RB,
    O_RB_EPS,
    O_RB_INT,
    O_RB_KHAT,
    O_RB_PSK,
    O_RB_READY,
    O_RB_RES,
    O_RB_RING_N,
    O_RB_SK,
    O_RB_SKV,
    O_RB_TICKS,
    O_RB_VM,
    O_RB_XM,
    O_RB_YH,
    O_RB_YPREV,
    O_RB_ZF,
    O_RB_ZFH,
    O_RB_ZH,
    O_RB_ZS,
    R_HEADER,
    R_KIND,
    R_NCOMP,
    R_WAVE_PERIOD,
    REF_SINES,
    REF_WAVE,
    Params,
)
from rtctl.kernels.observer import observer_coast, observer_reset, observer_step
from rtctl.kernels.plant import drift, rk4_step
from rtctl.kernels.reference import reference_at
from rtctl.kernels.smc import limit_voltage, smc_voltage

__all__ = [
    "control_tick",
    "degraded_tick",
    "feedforward_voltage",
    "observe",
    "push_output",
    "real_beam_pause",
    "real_beam_tick",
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
def sample_age(obs: np.ndarray, c: Params) -> float:
    """The sample's age the predictor compensates, samples: the one the paced loop measured
    for this tick (O_AGE, from a driver's sample time), else the model's C_LATENCY."""
    return obs[O_AGE] if obs[O_AGE_SET] != 0.0 else c[C_LATENCY]


@inline_kernel
def _predicted_state(
    dt: float, y: float, obs: np.ndarray, c: Params, m: Params
) -> tuple[float, float, float]:
    """The latency predictor: the observer on a sample L samples old (``dt`` after the
    previous one), then the model over the L + D sample periods to when this tick's output
    starts acting. Returns (x, v) predicted then and the velocity estimate at the sample."""
    latency = sample_age(obs, c)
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

    The gain array's C_DESIGN chooses the design: single_mode is the law below,
    real_beam is :func:`real_beam_tick` (its x2_hat is the velocity at the sample's time).
    """
    if c[C_DESIGN] != 0.0:
        return real_beam_tick(t, dt, y, u_prev, obs, refs, c, m)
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


# --- The real_beam design (design C3 of docs/controller.md) ----------------------------

# The resonant term's gain k_r (1/s, c[C_KRES], [controller.real_beam] resonant_gain_per_s):
# its poles leave +-j w0 at about k_r / (2 |D(j w0)|) 1/s, D(p) = p + lambda + L_i / p
# (25 1/s at 2700 rad/s with the defaults: 40 ms). It acts only for a fundamental below
# this multiple of the model's wn: above, 3 w0 and then w0 itself near the tip's
# antiresonance between modes 1 and 2 (6.2-9.4 krad/s),
# where the voltage's effect on the tip is small and of either sign.
RB_RESONANT_MAX_WN = 2.0


@inline_kernel
def _ring_push(obs: np.ndarray, base: int, value: float) -> None:
    """Push ``value`` into the ring at ``base`` (O_RB_RING_N entries, newest first)."""
    for i in range(O_RB_RING_N - 1, 0, -1):
        obs[base + i] = obs[base + i - 1]
    obs[base] = value


@inline_kernel
def _ring_at(obs: np.ndarray, base: int, n: int, f: float) -> float:
    """The ring's value ``n + f`` entries back, linear between entries."""
    a = obs[base + n]
    if f > 0.0:
        return (1.0 - f) * a + f * obs[base + n + 1]
    return a


@inline_kernel
def real_beam_pause(obs: np.ndarray) -> None:
    """The loop is not controlling (off, open loop): the real_beam state but the identified
    stiffness is forgotten, so the next closed-loop tick starts it afresh."""
    obs[O_RB + 1 : O_HIST] = 0.0


@inline_kernel
def _shape_step(
    obs: np.ndarray, ts: float, refs: np.ndarray, c: Params, m: Params
) -> tuple[float, float, float]:
    """Reference shaping for the output acting from ``ts``: the model inverse of the
    reference drives the higher-mode model (held over the interval, taken at its
    midpoint), and mode 1 is asked for the reference less what those modes add. Returns
    mode 1's (x, v, a) reference; pushes the higher modes' share into the O_RB_ZFH ring."""
    period = c[C_DT]
    xd, vd, ad = reference_at(ts, refs)
    xm, vm, am = reference_at(ts - 0.5 * period, refs)
    b1 = m[M_B]
    u_mid = (-drift(xm, vm, m) + am) / b1
    u_ff = (-drift(xd, vd, m) + ad) / b1
    sx = 0.0
    sv = 0.0
    sa = 0.0
    for j in range(C_HM_MAX):
        q = C_HM + C_HM_STRIDE * j
        z0n, z1n = _mode_step(obs, O_RB_ZF + 2 * j, q, u_mid, c)
        sx += z0n
        sv += z1n
        sa += -c[q + 6] * z1n - c[q + 7] * z0n + c[q + 8] * u_ff
    _ring_push(obs, O_RB_ZFH, sx)
    return xd - sx, vd - sv, ad - sa


@inline_kernel
def _fundamental(refs: np.ndarray) -> float:
    """The current reference's fundamental, rad/s: its largest sine's frequency, the
    waveform's 2 pi / period, or 0 (hold, step)."""
    kind = refs[0, R_KIND]
    if kind == REF_WAVE:
        return 2.0 * math.pi / refs[0, R_WAVE_PERIOD]
    w0 = 0.0
    if kind == REF_SINES:
        top = 0.0
        for i in range(int(refs[0, R_NCOMP])):
            amp = abs(refs[0, R_HEADER + 3 * i])
            if amp > top:
                top = amp
                w0 = refs[0, R_HEADER + 3 * i + 1]
    return w0


@inline_kernel
def _mode_step(obs: np.ndarray, k: int, q: int, volts: float, c: Params) -> tuple[float, float]:
    """One higher mode's (x, v) at obs[k], obs[k + 1] over one sample, by its exact map at
    c[q:]; returns the new (x, v)."""
    z0 = obs[k]
    z1 = obs[k + 1]
    z0n = c[q] * z0 + c[q + 1] * z1 + c[q + 4] * volts
    z1n = c[q + 2] * z0 + c[q + 3] * z1 + c[q + 5] * volts
    obs[k] = z0n
    obs[k + 1] = z1n
    return z0n, z1n


@inline_kernel
def _higher_modes_step(obs: np.ndarray, volts: float, c: Params) -> None:
    """The higher-mode model over one sample with ``volts`` acting; its tip into O_RB_ZH."""
    tip = 0.0
    for j in range(C_HM_MAX):
        q = C_HM + C_HM_STRIDE * j
        tip += _mode_step(obs, O_RB_ZS + 2 * j, q, volts, c)[0]
    _ring_push(obs, O_RB_ZH, tip)


@inline_kernel
def _identify_stiffness(obs: np.ndarray, yc: float, volts: float, c: Params, m: Params) -> None:
    """One step of the output-error stiffness identification: a low-gain observer of mode
    1 on the corrected sample ``yc`` (``volts`` acting over the interval), the sensitivity
    of its position to the stiffness, and a normalised gradient step on the wn^2 fraction
    O_RB_KHAT, bounded by C_ID_KMAX, once C_ID_GATE ticks have passed since the restart."""
    period = c[C_DT]
    wn2 = m[M_WN2]
    scale = wn2 * 1e6  # sensitivities in um per unit of the wn^2 fraction
    kh = obs[O_RB_KHAT]
    mq = (m[M_MU], m[M_MU1], wn2 + kh * wn2, m[M_K1], m[M_K2], m[M_B])
    l1 = c[C_ID_L1]
    xm = obs[O_RB_XM]
    vm = obs[O_RB_VM]
    sk = obs[O_RB_SK]
    skv = obs[O_RB_SKV]
    x2 = xm * xm
    dfx = -(mq[2] + 3.0 * mq[3] * x2 + 5.0 * mq[4] * x2 * x2 + 2.0 * mq[1] * xm * vm)
    dfv = -(mq[0] + mq[1] * x2)
    bu = mq[5] * volts
    d_sk = skv - l1 * sk
    d_skv = dfx * sk + dfv * skv - xm * scale
    xm1 = xm + period * (vm + l1 * obs[O_RB_EPS])
    # RK4 of the identification observer, the sample interpolated linearly over the step.
    y0 = obs[O_RB_YPREV]
    ymid = 0.5 * (y0 + yc)
    k1x = vm + l1 * (y0 - xm)
    k1v = drift(xm, vm, mq) + bu
    x_ = xm + 0.5 * period * k1x
    v_ = vm + 0.5 * period * k1v
    k2x = v_ + l1 * (ymid - x_)
    k2v = drift(x_, v_, mq) + bu
    x_ = xm + 0.5 * period * k2x
    v_ = vm + 0.5 * period * k2v
    k3x = v_ + l1 * (ymid - x_)
    k3v = drift(x_, v_, mq) + bu
    x_ = xm + period * k3x
    v_ = vm + period * k3v
    k4x = v_ + l1 * (yc - x_)
    k4v = drift(x_, v_, mq) + bu
    xm = xm + period / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
    vm = vm + period / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
    # Heun step of the sensitivities.
    sk1 = sk + period * d_sk
    skv1 = skv + period * d_skv
    sk = sk + 0.5 * period * (d_sk + skv1 - l1 * sk1)
    skv = skv + 0.5 * period * (d_skv + dfx * sk1 + dfv * skv1 - xm1 * scale)
    eps = yc - xm
    psk = obs[O_RB_PSK] + c[C_ID_EMA] * (sk * sk - obs[O_RB_PSK])
    ticks = min(obs[O_RB_TICKS] + 1.0, c[C_ID_GATE] + 2.0)
    if ticks > c[C_ID_GATE] + 1.0:
        kh += c[C_ID_RATE] * eps * 1e6 * sk / (psk + 1e-26 * scale * scale)
        kmax = c[C_ID_KMAX]
        kh = min(max(kh, -kmax), kmax)
    obs[O_RB_KHAT] = kh
    obs[O_RB_XM] = xm
    obs[O_RB_VM] = vm
    obs[O_RB_SK] = sk
    obs[O_RB_SKV] = skv
    obs[O_RB_PSK] = psk
    obs[O_RB_EPS] = eps
    obs[O_RB_YPREV] = yc
    obs[O_RB_TICKS] = ticks


@inline_kernel
def real_beam_tick(
    t: float,
    dt: float,
    y: float,
    u_prev: float,
    obs: np.ndarray,
    refs: np.ndarray,
    c: Params,
    m: Params,
) -> tuple[float, float, float, float, int]:
    """The real_beam design's tick (docs/controller.md): :func:`control_tick`'s arguments
    and returns, x2_hat being mode 1's velocity at the sample's time.

    1. The higher-mode model (modes 2, 3 of the controller's model, exact per-sample maps)
       runs on the issued outputs; its tip at the sample's time is subtracted from it.
    2. The model inverse of the reference drives the same modes; mode 1 tracks the
       reference less what they add.
    3. A linear-phase notch FIR with zeros at those modes filters the corrected sample;
       only the tracking error passes it (the shaped reference's own filtered history is
       subtracted and its value G samples back added), so its droop cancels. Its group
       delay G is added to the predictor's horizon.
    4. A low-gain output-error observer identifies the wn^2 error online; the observer,
       predictor and law use the corrected model.
    5. The law has an integral term in its sliding surface, and a resonant term at the
       reference's fundamental w0 driven by the measured tip error (sample less the
       reference at the sample's time): it removes the steady error at w0 that a mode 1
       mismatch leaves in the prediction, which the law's own error cannot see.
    """
    if not math.isfinite(y):
        observer_reset(obs)
        return 0.0, math.nan, reference_at(t, refs)[0], math.nan, F_BAD_SAMPLE
    period = c[C_DT]
    delay = int(c[C_DELAY])
    latency = sample_age(obs, c)
    n = int(latency)
    f = latency - n
    g = int(c[C_GDELAY])
    a = n + g  # the filtered sample's age, whole samples
    steps = max(1, min(O_RB_RING_N, int(dt / period + 0.5)))
    restart = obs[O_RB_READY] == 0.0 or steps > 1
    # 1, 2: the higher modes and the shaped reference, one entry per slot since the last.
    xd = 0.0
    vd = 0.0
    ad = 0.0
    for back in range(steps - 1, -1, -1):
        _higher_modes_step(obs, _issued(obs, delay + 1 + back), c)
        xd, vd, ad = _shape_step(obs, t + (delay - back) * period, refs, c, m)
    yc = y - _ring_at(obs, O_RB_ZH, n, f)
    # What acted over the interval the sample closes.
    held = (1.0 - f) * _issued(obs, n + 1 + delay) + f * _issued(obs, n + 2 + delay)
    if restart:
        # The sample history and the identifier start again here (the identified
        # stiffness, the integral and the model states are kept).
        for i in range(O_RB_RING_N):
            obs[O_RB_YH + i] = yc
        obs[O_RB_XM] = yc
        obs[O_RB_VM] = 0.0
        obs[O_RB_SK] = 0.0
        obs[O_RB_SKV] = 0.0
        obs[O_RB_PSK] = 0.0
        obs[O_RB_EPS] = 0.0
        obs[O_RB_YPREV] = yc
        obs[O_RB_TICKS] = 0.0
    else:
        _ring_push(obs, O_RB_YH, yc)
    obs[O_RB_READY] = 1.0
    # 4: the stiffness, before the observer uses it.
    if c[C_ID_RATE] > 0.0:
        _identify_stiffness(obs, yc, held, c, m)
    wn2 = m[M_WN2]
    ma = (m[M_MU], m[M_MU1], wn2 + obs[O_RB_KHAT] * wn2, m[M_K1], m[M_K2], m[M_B])
    # 3: the notch on the tracking error only.
    yf = yc
    if c[C_NFIR] > 1.0:
        yf = 0.0
        ref_f = 0.0
        ref_g = 0.0
        for i in range(C_FIR_MAX):
            tap = c[C_FIR + i]
            xr = reference_at(t - (latency + i) * period, refs)[0]
            xr -= _ring_at(obs, O_RB_ZFH, n + i + delay, f)
            if i == g:
                ref_g = xr
            yf += tap * obs[O_RB_YH + i]
            ref_f += tap * xr
        yf += ref_g - ref_f
    # The observer on the filtered sample (a + f old), then the model to when the output
    # acts; the velocity G samples into it is the one at the sample's time.
    held_f = (1.0 - f) * _issued(obs, a + 1 + delay) + f * _issued(obs, a + 2 + delay)
    v_hat = observe(obs, yf, held_f, dt, c, ma)
    x = yf
    v = v_hat
    if f > 0.0:
        x, v = rk4_step(x, v, _issued(obs, a + 1 + delay), f * period, ma)
    v_sample = v
    for age in range(a + delay, 0, -1):
        x, v = rk4_step(x, v, _issued(obs, age), period, ma)
        if age == a + delay - g + 1:
            v_sample = v
    # 5: the law with an integral and a resonant term.
    lam = c[C_LAMBDA]
    li = c[C_LI]
    e = x - xd
    e_dot = v - vd
    integral = obs[O_RB_INT] + li * period * e
    # The resonator q1' = k_r e_m - w0 q2, q2' = w0 q1 (exact rotation, then the input)
    # on the measured error e_m, its output turned ahead by the sample's age and the
    # output delay, and by the phase of D(j w0) = j w0 + lambda + L_i / (j w0), so that
    # the loop through it is in phase at w0 (e = -out / D(p), e_m = e that long before).
    q1 = obs[O_RB_RES]
    q2 = obs[O_RB_RES + 1]
    res = 0.0
    d_res = 0.0
    w0 = _fundamental(refs)
    kr = c[C_KRES]
    if kr > 0.0 and w0 > 0.0 and w0 * w0 < RB_RESONANT_MAX_WN * RB_RESONANT_MAX_WN * wn2:
        e_m = y - reference_at(t - latency * period, refs)[0]
        cw = math.cos(w0 * period)
        sw = math.sin(w0 * period)
        q1, q2 = cw * q1 - sw * q2 + kr * period * e_m, sw * q1 + cw * q2
        th = w0 * (latency + delay) * period + math.atan2(w0 - li / w0, lam)
        ct = math.cos(th)
        st = math.sin(th)
        res = ct * q1 - st * q2
        d_res = ct * (kr * e_m - w0 * q2) - st * w0 * q1
    else:
        q1 = 0.0
        q2 = 0.0
    s = e_dot + lam * e + integral + res
    sat = s / c[C_PHI]
    if sat > 1.0:
        sat = 1.0
    elif sat < -1.0:
        sat = -1.0
    u = (-drift(x, v, ma) + ad - lam * e_dot - li * e - d_res - c[C_K] * sat) / c[C_BHAT]
    xd0 = reference_at(t, refs)[0]
    if not (math.isfinite(u) and math.isfinite(v_hat)):
        observer_reset(obs)
        return 0.0, s, xd0, v_sample, F_BAD_STATE
    volts, flags = limit_voltage(u, u_prev, c)
    if not flags & F_CLAMPED:  # no wind-up against the voltage range
        obs[O_RB_INT] = integral
        obs[O_RB_RES] = q1
        obs[O_RB_RES + 1] = q2
    return volts, s, xd0, v_sample, flags
