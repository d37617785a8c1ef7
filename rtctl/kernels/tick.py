"""One control tick: reference, observer, sliding-mode law, limits.

This is the function both the offline simulation and the paced loop call, so what the
benchmarks and tests measure is what runs on the rig.
"""

from __future__ import annotations

import numpy as np

from rtctl.kernels.jit import kernel
from rtctl.kernels.layout import C_DT, C_H
from rtctl.kernels.observer import observer_step
from rtctl.kernels.reference import reference_eval
from rtctl.kernels.smc import limit_voltage, smc_voltage

__all__ = ["control_tick"]


@kernel
def control_tick(
    t: float,
    y: float,
    applied_volts: float,
    u_prev: float,
    obs: np.ndarray,
    ref: np.ndarray,
    c: np.ndarray,
    m: np.ndarray,
) -> tuple[float, float, float, float]:
    """Voltage to output now, given the sample ``y`` (tip m) taken at time ``t`` (s).

    ``applied_volts`` is what the plant received since the previous sample (the observer's
    input); ``u_prev`` is the last output (the slew limit's anchor).
    Returns (volts, s, xd, x2_hat).
    """
    xd, vd, ad = reference_eval(t, ref)
    v_hat = observer_step(obs, y, applied_volts, c[C_DT], c[C_H], m)
    u, s = smc_voltage(y, v_hat, xd, vd, ad, c, m)
    return limit_voltage(u, u_prev, c), s, xd, v_hat
