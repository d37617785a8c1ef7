"""The exact steady state of eq. (21), by integrating it: the yardstick of the balance.

Used by the tests and ``bench/identify.py`` to measure what harmonic balance itself costs
the fit. An independent solver (scipy's DOP853, tight tolerances, continuous drive) rather
than rtctl's own RK4 kernel, so that a shared mistake cannot hide. scipy is optional (the
``test`` extra).
"""

from __future__ import annotations

import math

import numpy as np

from rtctl.data.record import require_optional
from rtctl.ident.fundamental import fundamental
from rtctl.ident.harmonic import TipParams

__all__ = ["integrated_response"]


def integrated_response(
    p: TipParams, w_rad_s: float, volts: float, amp0_m: float, lag0_rad: float
) -> tuple[float, float]:
    """(amplitude m, lag rad) of the fundamental over periods 180-200 of V0 cos(w t),
    started on the orbit (amp0_m, lag0_rad), so it stays on that branch."""
    integrate = require_optional("scipy.integrate", "test", "the exact steady state")

    def rhs(t: float, s: np.ndarray) -> list[float]:
        x, v = s
        x2 = x * x
        acc = -(p.mu_per_s + p.mu1_per_s_m2 * x2) * v
        acc -= x * (p.wn_rad_s**2 + x2 * (p.k1_per_s2_m2 + p.k2_per_s2_m4 * x2))
        return [v, acc + p.b_m_s2_per_v * volts * math.cos(w_rad_s * t)]

    period = 2.0 * math.pi / w_rad_s
    start = [amp0_m * math.cos(lag0_rad), amp0_m * w_rad_s * math.sin(lag0_rad)]
    sol = integrate.solve_ivp(
        rhs,
        (0.0, 200.0 * period),
        start,
        method="DOP853",
        rtol=1e-10,
        atol=1e-15,
        t_eval=np.linspace(180.0 * period, 200.0 * period, 4000, endpoint=False),
    )
    f = fundamental(sol.t, sol.y[0], w_rad_s)
    return f.amplitude, -f.phase_rad
