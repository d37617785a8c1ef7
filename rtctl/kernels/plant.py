"""The single-mode plant, eq. (21), in tip coordinates, and its RK4 step.

``drift`` is f(X) of eq. (25); the observer and the controller call the same function
with their own model array, so there is one implementation of the physics.
"""

from __future__ import annotations

import numpy as np

from rtctl.kernels.jit import inline_kernel, kernel
from rtctl.kernels.layout import M_B, M_K1, M_K2, M_MU, M_MU1, M_WN2, Params

__all__ = ["acceleration", "drift", "plant_step", "rk4_step", "rk4_step_inputs"]


@inline_kernel
def drift(x: float, v: float, m: Params) -> float:
    """f(x, x') = -(mu + mu1 x^2) x' - wn^2 x - k1 x^3 - k2 x^5 (tip metres, m/s^2)."""
    x2 = x * x
    return -(m[M_MU] + m[M_MU1] * x2) * v - x * (m[M_WN2] + x2 * (m[M_K1] + m[M_K2] * x2))


@inline_kernel
def acceleration(x: float, v: float, volts: float, m: Params) -> float:
    """x'' of the plant for an input voltage (the amplifier's output)."""
    return drift(x, v, m) + m[M_B] * volts


@inline_kernel
def rk4_step_inputs(
    x: float, v: float, u0: float, u_mid: float, u1: float, h: float, m: Params
) -> tuple[float, float]:
    """One classical Runge-Kutta step of length ``h`` with the voltage u0, u_mid, u1 at the
    step's start, middle and end (an amplifier's output relaxing toward its input)."""
    a1 = acceleration(x, v, u0, m)
    x2 = x + 0.5 * h * v
    v2 = v + 0.5 * h * a1
    a2 = acceleration(x2, v2, u_mid, m)
    x3 = x + 0.5 * h * v2
    v3 = v + 0.5 * h * a2
    a3 = acceleration(x3, v3, u_mid, m)
    x4 = x + h * v3
    v4 = v + h * a3
    a4 = acceleration(x4, v4, u1, m)
    return (
        x + h / 6.0 * (v + 2.0 * v2 + 2.0 * v3 + v4),
        v + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
    )


@inline_kernel
def rk4_step(x: float, v: float, volts: float, h: float, m: Params) -> tuple[float, float]:
    """One classical Runge-Kutta step of length ``h`` with the voltage held."""
    return rk4_step_inputs(x, v, volts, volts, volts, h, m)


@kernel
def plant_step(state: np.ndarray, volts: float, dt: float, substeps: int, m: Params) -> None:
    """Advance ``state`` = [x, x'] by ``dt`` with the voltage held, in RK4 substeps."""
    h = dt / substeps
    x = state[0]
    v = state[1]
    for _ in range(substeps):
        x, v = rk4_step(x, v, volts, h, m)
    state[0] = x
    state[1] = v
