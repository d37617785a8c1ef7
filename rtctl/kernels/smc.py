"""The boundary-layer sliding-mode law, eq. (31), and the output limits.

u = (1/b_hat) (-f_hat(y, x2_hat) + xd'' - lambda e' - K sat(s/Phi)),  s = e' + lambda e.
Inside the boundary layer the switching term is linear in s (gain K/Phi), so the voltage
changes smoothly from sample to sample instead of chattering at the sample rate.
"""

from __future__ import annotations

from rtctl.kernels.jit import inline_kernel
from rtctl.kernels.layout import (
    C_BHAT,
    C_DV,
    C_K,
    C_LAMBDA,
    C_PHI,
    C_VMAX,
    C_VMIN,
    F_CLAMPED,
    F_SLEWED,
    Params,
)
from rtctl.kernels.plant import drift

__all__ = ["limit_voltage", "smc_voltage"]


@inline_kernel
def smc_voltage(
    y: float, v_hat: float, xd: float, vd: float, ad: float, c: Params, m: Params
) -> tuple[float, float]:
    """Unlimited plant voltage and sliding variable s (m/s) for one sample."""
    lam = c[C_LAMBDA]
    e = y - xd
    e_dot = v_hat - vd
    s = e_dot + lam * e
    sat = s / c[C_PHI]
    if sat > 1.0:
        sat = 1.0
    elif sat < -1.0:
        sat = -1.0
    u = (-drift(y, v_hat, m) + ad - lam * e_dot - c[C_K] * sat) / c[C_BHAT]
    return u, s


@inline_kernel
def limit_voltage(u: float, u_prev: float, c: Params) -> tuple[float, int]:
    """Slew-limit against the previous output, then clamp to the range (last, so it always
    holds). Returns the voltage and the F_SLEWED / F_CLAMPED flags that acted.

    A NaN request yields the previous output clamped: a NaN never reaches the amplifier
    (control_tick flags and handles non-finite values before they get here).
    """
    du = c[C_DV]
    flags = 0
    if u != u:  # NaN
        u = u_prev
    elif u > u_prev + du:
        u = u_prev + du
        flags |= F_SLEWED
    elif u < u_prev - du:
        u = u_prev - du
        flags |= F_SLEWED
    if u > c[C_VMAX]:
        u = c[C_VMAX]
        flags |= F_CLAMPED
    elif u < c[C_VMIN]:
        u = c[C_VMIN]
        flags |= F_CLAMPED
    return u, flags
