"""rtctl.kernels.plant.plant_step against an independent high-accuracy integration.

The reference is scipy's DOP853 (rtol 1e-12) of the tip equation written out here,
    x'' = -(mu + mu1 x^2) x' - wn^2 x - k1 x^3 - k2 x^5 + b V,
restarted at every 50 us sample so the voltage is exactly piecewise constant, as the
closed loop holds it.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from rtctl.config import ModelConfig
from rtctl.kernels.layout import M_B, M_K1, M_K2, M_MU, M_MU1, M_WN2
from rtctl.kernels.plant import plant_step
from rtctl.physics.model import modal_model

DT = 5e-5  # 20 kHz
N = 400  # 20 ms
DRIVE_V = 4.0  # amplitude of the held sine
DRIVE_W = 2500.0  # rad/s, near the softened resonance: builds up to ~98 um in 20 ms


@pytest.fixture(scope="module")
def m() -> np.ndarray:
    return modal_model(ModelConfig()).kernel_array()


def _volts(k: int) -> float:
    """Piecewise-constant sine: the value at the middle of sample k."""
    return DRIVE_V * math.sin(DRIVE_W * (k + 0.5) * DT)


def _rhs(m: np.ndarray, volts: float) -> Callable[[float, np.ndarray], list[float]]:
    mu, mu1, wn2, k1, k2, b = m[M_MU], m[M_MU1], m[M_WN2], m[M_K1], m[M_K2], m[M_B]

    def f(_t: float, s: np.ndarray) -> list[float]:
        x, v = s
        return [v, -(mu + mu1 * x**2) * v - wn2 * x - k1 * x**3 - k2 * x**5 + b * volts]

    return f


@pytest.fixture(scope="module")
def reference(m: np.ndarray) -> np.ndarray:
    s = np.zeros(2)
    out = [s.copy()]
    for k in range(N):
        sol = solve_ivp(_rhs(m, _volts(k)), (0.0, DT), s, method="DOP853", rtol=1e-12, atol=1e-20)
        assert sol.success
        s = sol.y[:, -1]
        out.append(s.copy())
    return np.array(out)


def _rk4(m: np.ndarray, substeps: int) -> np.ndarray:
    s = np.zeros(2)
    out = [s.copy()]
    for k in range(N):
        plant_step(s, _volts(k), DT, substeps, m)
        out.append(s.copy())
    return np.array(out)


def _rel_err(a: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    ex = np.max(np.abs(a[:, 0] - ref[:, 0])) / np.max(np.abs(ref[:, 0]))
    ev = np.max(np.abs(a[:, 1] - ref[:, 1])) / np.max(np.abs(ref[:, 1]))
    return float(ex), float(ev)


def test_reference_run_reaches_large_amplitude(reference: np.ndarray) -> None:
    peak_um = np.max(np.abs(reference[:, 0])) * 1e6
    assert 90.0 < peak_um < 110.0  # measured 98.25 um: deep in the nonlinear range


def test_rk4_matches_dop853(m: np.ndarray, reference: np.ndarray) -> None:
    # Measured: 4 substeps 2.26e-7 (x) / 2.21e-7 (x'); 8 substeps 1.43e-8 / 1.41e-8.
    ex, ev = _rel_err(_rk4(m, 4), reference)
    assert ex < 5e-7
    assert ev < 5e-7
    ex, ev = _rel_err(_rk4(m, 8), reference)
    assert ex < 3e-8
    assert ev < 3e-8


def test_rk4_is_fourth_order(m: np.ndarray, reference: np.ndarray) -> None:
    errs = [_rel_err(_rk4(m, n), reference)[0] for n in (2, 4, 8)]
    # Halving the step divides the error by 2^4 = 16 (measured 15.4 and 15.7).
    for coarse, fine in itertools.pairwise(errs):
        assert 13.0 < coarse / fine < 19.0


def test_zero_input_at_rest_stays_at_rest(m: np.ndarray) -> None:
    s = np.zeros(2)
    for _ in range(100):
        plant_step(s, 0.0, DT, 4, m)
    assert s[0] == 0.0
    assert s[1] == 0.0


def test_static_deflection(m: np.ndarray) -> None:
    """A held volt settles at x with wn^2 x + k1 x^3 + k2 x^5 = b V (about 1.3346 um)."""
    s = np.zeros(2)
    for _ in range(8000):  # 0.4 s = 10.5 time constants 1/(xi wn)
        plant_step(s, 1.0, DT, 4, m)
    x = s[0]
    residual = m[M_WN2] * x + m[M_K1] * x**3 + m[M_K2] * x**5 - m[M_B]
    assert abs(residual) < 1e-4 * m[M_B]
    assert x * 1e6 == pytest.approx(1.3346383823, rel=1e-3)


def _free(m: np.ndarray, x0: float, n: int) -> np.ndarray:
    s = np.array([x0, 0.0])
    out = [s.copy()]
    for _ in range(n):
        plant_step(s, 0.0, DT, 8, m)
        out.append(s.copy())
    return np.array(out)


def _energy(m: np.ndarray, xs: np.ndarray) -> np.ndarray:
    x, v = xs[:, 0], xs[:, 1]
    return 0.5 * v**2 + 0.5 * m[M_WN2] * x**2 + m[M_K1] * x**4 / 4 + m[M_K2] * x**6 / 6


@pytest.mark.parametrize("x0_um", [5.0, 95.0])
def test_free_response_energy_decays(m: np.ndarray, x0_um: float) -> None:
    xs = _free(m, x0_um * 1e-6, N)
    e = _energy(m, xs)
    # dE/dt = -(mu + mu1 x^2) x'^2 <= 0: the energy falls at every sample.
    assert np.all(np.diff(e) < 0.0)
    assert e[-1] < 0.4 * e[0]  # measured 0.345 (5 um) and 0.268 (95 um) after 20 ms


def test_small_amplitude_decay_rate_is_xi_wn(m: np.ndarray) -> None:
    """At 5 um mu1 x^2 ~ 0.3 1/s << mu: the envelope decays as exp(-xi wn t) = exp(-26.37 t)."""
    xs = _free(m, 5e-6, 2000)
    x = xs[:, 0]
    peaks = np.where((x[1:-1] > x[:-2]) & (x[1:-1] >= x[2:]))[0] + 1
    i0, i1 = peaks[0], peaks[20]
    rate = math.log(x[i0] / x[i1]) / ((i1 - i0) * DT)
    assert rate == pytest.approx(0.01 * 2637.0, rel=5e-3)  # measured 26.373


def _first_period_freq(xs: np.ndarray) -> float:
    """Frequency from the first two downward zero crossings (linear interpolation)."""
    x = xs[:, 0]
    idx = np.where((x[:-1] > 0) & (x[1:] <= 0))[0]
    tc = (idx + x[idx] / (x[idx] - x[idx + 1])) * DT
    return 2 * math.pi / (tc[1] - tc[0])


def test_softening(m: np.ndarray) -> None:
    w5 = _first_period_freq(_free(m, 5e-6, 200))
    w95 = _first_period_freq(_free(m, 95e-6, 200))
    # Harmonic balance wn^2 + 3/4 k1 A^2 + 5/8 k2 A^4: 2636.49 rad/s at 5 um (measured
    # 2636.40 with damping), 2453.5 at 95 um (measured 2479: the amplitude decays over the
    # period).
    assert w5 == pytest.approx(2636.49, rel=1e-4)
    assert 2440.0 < w95 < 2500.0
    assert w95 < w5 - 100.0
