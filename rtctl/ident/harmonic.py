"""Single-harmonic balance of the model (21): steady-state amplitude and phase of the tip.

With x = A cos(w t - phi) and V = V0 cos(w t), keeping the fundamental of every term
(cos^3 -> 3/4 cos, cos^5 -> 5/8 cos, cos^2 sin -> 1/4 sin) gives, in tip coordinates,

    S(A) A = F cos(phi),  S(A) = wn^2 - w^2 + 3/4 k1 A^2 + 5/8 k2 A^4
    C(A) A = F sin(phi),  C(A) = (mu + 1/4 mu1 A^2) w,           F = b V0.

Squared and summed, z = A^2 solves z (S^2 + C^2) = F^2, a degree-5 polynomial in z: every
branch of a softening response (up to three near the jump) comes from one ``np.roots``.
The same two equations, read with A and phi measured, are linear in (wn^2, k1, k2) and in
(mu, mu1): that is the identification's starting point (``equation_error_fit``).

Why harmonic balance rather than a simulation-based fit: it is exact up to the third
harmonic, which for this beam is below 0.5 % of the fundamental at 100 um (the stiffness
nonlinearity is 14 % of wn^2 there), it evaluates 45 points in microseconds, and it has
every branch in closed form, where a simulation finds only the branch its start state
falls into. ``tests/test_harmonic.py`` checks it against the time-domain RK4 plant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rtctl.physics.model import ModalModel

__all__ = ["TipParams", "equation_error_fit", "response", "response_branches"]


@dataclass(frozen=True)
class TipParams:
    """The model in tip coordinates (x in m), as the kernels use it (M_* layout)."""

    wn_rad_s: float
    mu_per_s: float  # 2 xi wn
    k1_per_s2_m2: float
    k2_per_s2_m4: float
    mu1_per_s_m2: float
    b_m_s2_per_v: float  # modal input mpi times phi1(l)

    @property
    def xi(self) -> float:
        return self.mu_per_s / (2.0 * self.wn_rad_s)

    @classmethod
    def of(cls, m: ModalModel) -> TipParams:
        return cls(
            m.wn_rad_s,
            m.mu_per_s,
            m.k1_tip_per_s2_m2,
            m.k2_tip_per_s2_m4,
            m.mu1_tip_per_s_m2,
            m.b_tip_m_s2_per_v,
        )

    @property
    def fold_m(self) -> float:
        """The amplitude where the stiffness wn^2 + 3 k1 x^2 + 5 k2 x^4 first vanishes
        (inf: never). Beyond it the single-mode model does not hold; balance roots there
        are artefacts of the polynomial, not steady states of the beam."""
        roots = np.roots([5.0 * self.k2_per_s2_m4, 3.0 * self.k1_per_s2_m2, self.wn_rad_s**2])
        real = [r.real for r in np.atleast_1d(roots) if abs(r.imag) < 1e-12 * abs(r) and r.real > 0]
        return math.sqrt(min(real)) if real else math.inf

    def linear(self) -> TipParams:
        """The same beam without its nonlinear terms (the paper's linear model)."""
        return TipParams(self.wn_rad_s, self.mu_per_s, 0.0, 0.0, 0.0, self.b_m_s2_per_v)


def _phase_lag_rad(p: TipParams, w: float, amp_m: float) -> float:
    s = p.wn_rad_s**2 - w * w + 0.75 * p.k1_per_s2_m2 * amp_m**2 + 0.625 * p.k2_per_s2_m4 * amp_m**4
    c = (p.mu_per_s + 0.25 * p.mu1_per_s_m2 * amp_m**2) * w
    return math.atan2(c, s)


def response_branches(p: TipParams, w_rad_s: float, volts: float) -> list[tuple[float, float]]:
    """Every steady state (amplitude m, phase lag rad in (0, pi)) at one frequency and
    voltage amplitude below the fold, smallest amplitude first; counting from the
    smallest, every second one (the middle of three) is unstable."""
    f2 = (p.b_m_s2_per_v * volts) ** 2
    if f2 == 0.0:
        return [(0.0, _phase_lag_rad(p, w_rad_s, 0.0))]
    # S(z) = s0 + s1 z + s2 z^2, C(z) = c0 + c1 z; z (S^2 + C^2) - F^2 = 0 (high power first)
    s0 = p.wn_rad_s**2 - w_rad_s**2
    s1 = 0.75 * p.k1_per_s2_m2
    s2 = 0.625 * p.k2_per_s2_m4
    c0 = p.mu_per_s * w_rad_s
    c1 = 0.25 * p.mu1_per_s_m2 * w_rad_s
    # S^2 + C^2 = s2^2 z^4 + 2 s1 s2 z^3 + (s1^2 + 2 s0 s2 + c1^2) z^2
    #             + (2 s0 s1 + 2 c0 c1) z + (s0^2 + c0^2)
    # Scaled by z0 = F^2/(s0^2 + c0^2) (the linear answer) so the coefficients are O(1).
    z0 = f2 / (s0 * s0 + c0 * c0)
    coeffs = np.array(
        [
            s2 * s2 * z0**4,
            2.0 * s1 * s2 * z0**3,
            (s1 * s1 + 2.0 * s0 * s2 + c1 * c1) * z0**2,
            (2.0 * s0 * s1 + 2.0 * c0 * c1) * z0,
            s0 * s0 + c0 * c0,
            -(s0 * s0 + c0 * c0),
        ]
    )
    first = int(np.argmax(np.abs(coeffs) > 1e-14 * np.max(np.abs(coeffs))))
    roots = np.roots(coeffs[first:])
    fold = p.fold_m
    out = []
    for r in roots:
        if abs(r.imag) <= 1e-9 * max(1.0, abs(r.real)) and r.real > 0.0:
            amp = math.sqrt(r.real * z0)
            if amp < fold:
                out.append((amp, _phase_lag_rad(p, w_rad_s, amp)))
    return sorted(out)


def response(
    p: TipParams, w_rad_s: float, volts: float, near_m: float | None = None
) -> tuple[float, float]:
    """One stable steady state: the one nearest ``near_m`` (in log amplitude), else the
    largest one. Raises ValueError when there is none below the fold (a drive the model
    cannot hold, or parameters outside any physical range, as during a wild fit step)."""
    branches = response_branches(p, w_rad_s, volts)
    if not branches:
        raise ValueError("no steady state")
    stable = branches[::2]  # counting from the smallest, every second one is unstable
    if near_m is None or near_m <= 0.0 or len(stable) == 1:
        return stable[-1]
    return min(stable, key=lambda b: abs(math.log(max(b[0], 1e-30) / near_m)))


def equation_error_fit(
    w_rad_s: np.ndarray,
    volts: np.ndarray,
    amp_m: np.ndarray,
    lag_rad: np.ndarray,
    b_m_s2_per_v: float,
    fit_k2: bool,
    k2_fixed: float,
) -> tuple[float, float, float, float, float]:
    """(wn^2, k1, k2, mu, mu1) from the balance equations read as linear in them.

    Each row is divided by its force-per-amplitude F/A, so every point weighs as a
    relative error, and each column is scaled to unit norm before the solve.
    """
    force = b_m_s2_per_v * volts
    g = force / amp_m  # F/A, 1/s^2
    z = amp_m**2
    # S equation: wn^2 + 3/4 k1 z + 5/8 k2 z^2 = w^2 + (F/A) cos(phi)
    rhs_s = w_rad_s**2 + g * np.cos(lag_rad)
    cols = [np.ones_like(z), 0.75 * z]
    if fit_k2:
        cols.append(0.625 * z * z)
    else:
        rhs_s = rhs_s - 0.625 * k2_fixed * z * z
    sol_s = _scaled_lstsq(np.column_stack(cols) / g[:, None], rhs_s / g)
    k2 = float(sol_s[2]) if fit_k2 else k2_fixed
    # C equation: mu + 1/4 mu1 z = (F/A) sin(phi) / w
    rhs_c = g * np.sin(lag_rad) / w_rad_s
    a_c = np.column_stack([np.ones_like(z), 0.25 * z])
    sol_c = _scaled_lstsq(a_c / (g / w_rad_s)[:, None], rhs_c / (g / w_rad_s))
    return float(sol_s[0]), float(sol_s[1]), k2, float(sol_c[0]), float(sol_c[1])


def _scaled_lstsq(a: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    scale = np.linalg.norm(a, axis=0)
    scale[scale == 0.0] = 1.0
    sol, *_ = np.linalg.lstsq(a / scale, rhs, rcond=None)
    return np.asarray(sol / scale)
