"""Reference trajectories with analytic first and second derivatives.

The sliding-mode law needs xd, xd' and xd''. Sines and waveforms ramp in with a quintic
smoothstep (C2-continuous, so xd'' has no jump and the voltage no kick, PAPER.md point 9);
an uploaded periodic waveform is played as the periodic cubic spline through its samples
(C2 as well); a change of reference blends from the old one into the new one.
"""

from __future__ import annotations

import math

import numpy as np

from rtctl.kernels.jit import inline_kernel, kernel
from rtctl.kernels.layout import (
    R_BLEND_S,
    R_BLEND_T0,
    R_HEADER,
    R_KIND,
    R_NCOMP,
    R_OFFSET,
    R_RAMP,
    R_T0,
    R_TARGET,
    R_WAVE,
    R_WAVE_MAX,
    R_WAVE_N,
    R_WAVE_PERIOD,
    REF_SINES,
    REF_STEP,
    REF_WAVE,
)

__all__ = ["reference_eval", "smoothstep"]


@inline_kernel
def smoothstep(t: float, duration: float) -> tuple[float, float, float]:
    """Quintic 0 -> 1 over [0, duration] with its first and second time derivatives."""
    if t <= 0.0:
        return 0.0, 0.0, 0.0
    if t >= duration:
        return 1.0, 0.0, 0.0
    tau = t / duration
    one = 1.0 - tau
    r = tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau))
    dr = 30.0 * tau * tau * one * one / duration
    ddr = 60.0 * tau * one * (1.0 - 2.0 * tau) / (duration * duration)
    return r, dr, ddr


@kernel
def _waveform(tau: float, r: np.ndarray, row: int) -> tuple[float, float, float]:
    """The periodic cubic spline through the waveform table at phase time ``tau`` (s)."""
    n = int(r[row, R_WAVE_N])
    period = r[row, R_WAVE_PERIOD]
    h = period / n
    tau = tau - period * math.floor(tau / period)
    i = int(tau / h)
    if i >= n:
        i = n - 1
    u = tau - i * h
    v = h - u
    j = i + 1 if i + 1 < n else 0
    y0 = r[row, R_WAVE + i]
    y1 = r[row, R_WAVE + j]
    m0 = r[row, R_WAVE + R_WAVE_MAX + i]
    m1 = r[row, R_WAVE + R_WAVE_MAX + j]
    a = y0 / h - m0 * h / 6.0
    b = y1 / h - m1 * h / 6.0
    x = (m0 * v * v * v + m1 * u * u * u) / (6.0 * h) + a * v + b * u
    dx = (m1 * u * u - m0 * v * v) / (2.0 * h) - a + b
    ddx = (m0 * v + m1 * u) / h
    return x, dx, ddx


@kernel
def reference_row(t: float, r: np.ndarray, row: int) -> tuple[float, float, float]:
    """(xd, xd', xd'') at time ``t`` (s) for row ``row`` of a reference pair ``r``."""
    kind = r[row, R_KIND]
    tr = t - r[row, R_T0]
    offset = r[row, R_OFFSET]
    if kind == REF_STEP:
        g, dg, ddg = smoothstep(tr, r[row, R_RAMP])
        span = r[row, R_TARGET] - offset
        return offset + span * g, span * dg, span * ddg
    if tr <= 0.0 or (kind != REF_SINES and kind != REF_WAVE):
        return offset, 0.0, 0.0
    x = 0.0
    dx = 0.0
    ddx = 0.0
    if kind == REF_WAVE:
        x, dx, ddx = _waveform(tr, r, row)
    else:
        for i in range(int(r[row, R_NCOMP])):
            j = R_HEADER + 3 * i
            amp = r[row, j]
            w = r[row, j + 1]
            phase = w * tr + r[row, j + 2]
            sn = math.sin(phase)
            cs = math.cos(phase)
            x += amp * sn
            dx += amp * w * cs
            ddx -= amp * w * w * sn
    g, dg, ddg = smoothstep(tr, r[row, R_RAMP])
    return (
        offset + g * x,
        dg * x + g * dx,
        ddg * x + 2.0 * dg * dx + g * ddx,
    )


@inline_kernel
def reference_at(t: float, refs: np.ndarray) -> tuple[float, float, float]:
    """The reference pair's value at ``t``: the current row, blended in from the previous
    one with a quintic smoothstep while a change is under way (C2: no voltage kick)."""
    x1, v1, a1 = reference_row(t, refs, 0)
    blend = refs[0, R_BLEND_S]
    tb = t - refs[0, R_BLEND_T0]
    if blend <= 0.0 or tb >= blend:
        return x1, v1, a1
    x0, v0, a0 = reference_row(t, refs, 1)
    g, dg, ddg = smoothstep(tb, blend)
    dx, dv, da = x1 - x0, v1 - v0, a1 - a0
    return x0 + g * dx, v0 + g * dv + dg * dx, a0 + g * da + 2.0 * dg * dv + ddg * dx


@inline_kernel
def reference_eval(t: float, r: np.ndarray) -> tuple[float, float, float]:
    """(xd, xd', xd'') in tip metres at time ``t`` (s) for one reference array ``r``."""
    return reference_row(t, r.reshape((1, r.shape[0])), 0)
