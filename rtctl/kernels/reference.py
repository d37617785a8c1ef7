"""Reference trajectories with analytic first and second derivatives.

The sliding-mode law needs xd, xd' and xd''. Sines ramp in with a quintic smoothstep
(C2-continuous, so xd'' has no jump and the voltage no kick, PAPER.md point 9).
"""

from __future__ import annotations

import math

import numpy as np

from rtctl.kernels.jit import inline_kernel
from rtctl.kernels.layout import (
    R_HEADER,
    R_KIND,
    R_NCOMP,
    R_OFFSET,
    R_RAMP,
    R_T0,
    R_TARGET,
    REF_SINES,
    REF_STEP,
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


@inline_kernel
def reference_eval(t: float, r: np.ndarray) -> tuple[float, float, float]:
    """(xd, xd', xd'') in tip metres at time ``t`` (s) for the reference array ``r``."""
    kind = r[R_KIND]
    tr = t - r[R_T0]
    if kind == REF_STEP:
        g, dg, ddg = smoothstep(tr, r[R_RAMP])
        span = r[R_TARGET] - r[R_OFFSET]
        return r[R_OFFSET] + span * g, span * dg, span * ddg
    if kind != REF_SINES or tr <= 0.0:
        return r[R_OFFSET], 0.0, 0.0
    x = 0.0
    dx = 0.0
    ddx = 0.0
    for i in range(int(r[R_NCOMP])):
        j = R_HEADER + 3 * i
        amp = r[j]
        w = r[j + 1]
        phase = w * tr + r[j + 2]
        sn = math.sin(phase)
        cs = math.cos(phase)
        x += amp * sn
        dx += amp * w * cs
        ddx -= amp * w * w * sn
    g, dg, ddg = smoothstep(tr, r[R_RAMP])
    return (
        r[R_OFFSET] + g * x,
        dg * x + g * dx,
        ddg * x + 2.0 * dg * dx + g * ddx,
    )
