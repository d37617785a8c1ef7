"""From Table 1 to modal constants: the paper's equations (6), (13), (19) evaluated once.

The kernels never see beam geometry: they take the six tip-coordinate coefficients of
:meth:`ModalModel.kernel_array`. Working in tip metres (x = phi1(l) q) lets the sensor,
the references and the telemetry share one unit, and the same f(x, x') serves plant,
observer and controller.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import cache
from typing import Any

import numpy as np

from rtctl.config import ModelConfig
from rtctl.kernels.layout import M_B, M_K1, M_K2, M_MU, M_MU1, M_SIZE, M_WN2
from rtctl.physics.reference import MAX_EXCURSION_UM

__all__ = ["GAMMA1_L", "GAMMA_L", "HigherModeModel", "ModalModel", "modal_model"]

GAMMA1_L = 1.8751040687  # first root of 1 + cos(x) cosh(x) = 0 (clamped-free beam)
# The first five roots of 1 + cos(x) cosh(x) = 0: gamma_j l of mode j.
GAMMA_L = (1.8751040687, 4.6940911330, 7.8547574382, 10.9955407349, 14.1371683910)
_QUADRATURE_POINTS = 96


@dataclass(frozen=True)
class HigherModeModel:
    """A linear bending mode above the first, in tip coordinates:
    x_j'' = -2 xi_j w_j x_j' - w_j^2 x_j + b_j V, the tip being x_1 + sum x_j."""

    index: int  # 2, 3, ...
    source: str  # "derived" (clamped-free beam) or "higher_modes" (the plant file)
    freq_rad_s: float
    freq_theory_rad_s: float  # the beam formula's, before scaling by wn / omega1
    damping_ratio: float
    static_tip_ratio: float  # (b_j / w_j^2) / (b_1 / w_1^2), signed
    tip_mode_phi_l: float  # phi_j(l), 1/sqrt(kg) (derived modes; 0 for explicit ones)
    tip_slope_dphi_l: float  # phi_j'(l), 1/(m sqrt(kg))
    b_tip_m_s2_per_v: float

    def as_dict(self) -> dict[str, float | int | str]:
        return asdict(self)


@dataclass(frozen=True)
class ModalModel:
    """Derived constants of the first bending mode, in SI units unless the name says so."""

    bending_stiffness_n_m2: float  # CIe, eq. (6)
    mass_per_length_kg_m: float  # rhoAe
    beam_mass_kg: float
    mode_norm_eta1: float  # 1/sqrt(kg): eta1 of eq. (13)
    tip_mode_phi_l: float  # phi1(l), 1/sqrt(kg): tip metres per unit of q
    tip_slope_dphi_l: float  # phi1'(l), 1/(m sqrt(kg))
    coupling_mp: float  # Mp = Y e31 (tp + tb), N m/V
    modal_input_mpi: float  # mpi = Mp phi1'(l), eq. (19): modal force per volt
    wn_rad_s: float  # the measured natural frequency the model uses
    omega1_theory_rad_s: float  # g^2 sqrt(CIe/rhoAe) from Table 1
    damping_ratio: float
    mu_per_s: float  # 2 xi wn
    k1_modal: float
    k2_modal: float
    mu1_modal: float
    # Tip-coordinate coefficients: x'' = -(mu + mu1_tip x^2) x' - wn^2 x - k1_tip x^3
    #                                      - k2_tip x^5 + b_tip V
    mu1_tip_per_s_m2: float
    k1_tip_per_s2_m2: float
    k2_tip_per_s2_m4: float
    b_tip_m_s2_per_v: float
    static_tip_um_per_v: float  # quasi-static deflection b/wn^2
    resonant_tip_um_per_v: float  # linear peak amplitude b/(mu wn)
    fold_tip_um: float  # where wn^2 + 3 k1 x^2 + 5 k2 x^4 first vanishes (inf: never)
    valid_excursion_um: float  # 80 % of the fold, capped at MAX_EXCURSION_UM
    higher_modes: tuple[HigherModeModel, ...] = ()  # modes 2.. (empty: the single-mode plant)
    sensor_latency_samples: float = 0.0  # [sensor] latency_samples
    moving_average_values: int = 1

    def q_from_tip_um(self, tip_um: float) -> float:
        """Modal coordinate (m kg^0.5) of a tip displacement in micrometres."""
        return tip_um * 1e-6 / self.tip_mode_phi_l

    def tip_um_from_q(self, q: float) -> float:
        """Tip displacement in micrometres of a modal coordinate (m kg^0.5)."""
        return q * self.tip_mode_phi_l * 1e6

    def kernel_array(self) -> np.ndarray:
        """The model as the float64 array the compiled kernels read (layout M_*)."""
        m = np.zeros(M_SIZE)
        m[M_MU] = self.mu_per_s
        m[M_MU1] = self.mu1_tip_per_s_m2
        m[M_WN2] = self.wn_rad_s**2
        m[M_K1] = self.k1_tip_per_s2_m2
        m[M_K2] = self.k2_tip_per_s2_m4
        m[M_B] = self.b_tip_m_s2_per_v
        return m

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def total_latency_samples(self) -> float:
        """The sensor value's mean age in samples: latency plus (N - 1)/2 of the average."""
        return self.sensor_latency_samples + 0.5 * (self.moving_average_values - 1)

    @property
    def fastest_rad_s(self) -> float:
        """The highest natural frequency in the plant."""
        return max([self.wn_rad_s] + [h.freq_rad_s for h in self.higher_modes])


@cache
def _gauss_legendre() -> tuple[np.ndarray, np.ndarray]:
    """Quadrature nodes and weights on [-1, 1] (computing them costs ~1 ms: do it once)."""
    return np.polynomial.legendre.leggauss(_QUADRATURE_POINTS)


def _fold_tip_um(wn2: float, k1: float, k2: float) -> float:
    """Smallest tip displacement (um) where the tangent stiffness wn^2 + 3 k1 x^2 + 5 k2 x^4
    (tip coordinates) reaches zero: past it the single-mode model folds over."""
    roots = np.roots([5.0 * k2, 3.0 * k1, wn2]) if k2 != 0.0 else np.array([-wn2 / (3.0 * k1)])
    real = [
        float(r.real) for r in np.atleast_1d(roots) if abs(r.imag) < 1e-12 * abs(r) and r.real > 0
    ]
    return math.sqrt(min(real)) * 1e6 if real else math.inf


def _mode_shape(
    x: np.ndarray, length_m: float, gamma_l: float = GAMMA1_L
) -> tuple[np.ndarray, np.ndarray]:
    """Un-normalised clamped-free mode phibar(x) and its slope, eq. (13) (mode 1 by
    default; ``gamma_l`` selects another root of 1 + cos cosh = 0)."""
    g = gamma_l / length_m
    gl = gamma_l
    s = (math.cos(gl) + math.cosh(gl)) / (math.sin(gl) + math.sinh(gl))
    gx = g * x
    phi = np.cos(gx) - np.cosh(gx) - s * (np.sin(gx) - np.sinh(gx))
    dphi = g * (-np.sin(gx) - np.sinh(gx) - s * (np.cos(gx) - np.cosh(gx)))
    return phi, dphi


def modal_model(cfg: ModelConfig) -> ModalModel:
    """Evaluate the paper's modal constants for one plant description."""
    a, d = cfg.actuator, cfg.dynamics
    length = a.length_mm * 1e-3
    width = a.width_mm * 1e-3
    tp = a.piezo_thickness_mm * 1e-3
    tb = a.shim_thickness_mm * 1e-3
    cie = _bending_stiffness(cfg)
    rho_ae = width * (a.shim_density_kg_m3 * tb + 2 * a.piezo_density_kg_m3 * tp)

    eta1, phi_l, dphi_l = _tip_values(length, rho_ae, GAMMA1_L)

    mp = width * a.e31_c_m2 * (tp + tb)
    mpi = mp * dphi_l
    wn = d.natural_freq_rad_s
    omega1 = (GAMMA1_L / length) ** 2 * math.sqrt(cie / rho_ae)
    mu = 2.0 * d.damping_ratio * wn
    b_tip = phi_l * mpi
    k1_tip = d.k1_modal / phi_l**2
    k2_tip = d.k2_modal / phi_l**4
    fold_um = _fold_tip_um(wn**2, k1_tip, k2_tip) if (k1_tip < 0 or k2_tip < 0) else math.inf
    static1 = b_tip / wn**2
    higher = tuple(
        _higher_mode(cfg, j, length, rho_ae, mp, wn / omega1, static1)
        for j in range(2, cfg.mode_count + 1)
    )
    return ModalModel(
        bending_stiffness_n_m2=cie,
        mass_per_length_kg_m=rho_ae,
        beam_mass_kg=rho_ae * length,
        mode_norm_eta1=eta1,
        tip_mode_phi_l=phi_l,
        tip_slope_dphi_l=dphi_l,
        coupling_mp=mp,
        modal_input_mpi=mpi,
        wn_rad_s=wn,
        omega1_theory_rad_s=omega1,
        damping_ratio=d.damping_ratio,
        mu_per_s=mu,
        k1_modal=d.k1_modal,
        k2_modal=d.k2_modal,
        mu1_modal=d.mu1_modal,
        mu1_tip_per_s_m2=d.mu1_modal / phi_l**2,
        k1_tip_per_s2_m2=k1_tip,
        k2_tip_per_s2_m4=k2_tip,
        b_tip_m_s2_per_v=b_tip,
        static_tip_um_per_v=b_tip / wn**2 * 1e6,
        resonant_tip_um_per_v=b_tip / (mu * wn) * 1e6,
        fold_tip_um=fold_um,
        valid_excursion_um=min(0.8 * fold_um, MAX_EXCURSION_UM),
        higher_modes=higher,
        sensor_latency_samples=cfg.sensor.latency_samples,
        moving_average_values=cfg.sensor.moving_average_values,
    )


def _tip_values(length_m: float, rho_ae: float, gamma_l: float) -> tuple[float, float, float]:
    """(eta_j, phi_j(l), phi_j'(l)) of a mass-normalised clamped-free mode, signed so that
    positive q bends the tip to +x (eq. (13) leaves the sign free)."""
    nodes, weights = _gauss_legendre()
    xs = 0.5 * length_m * (nodes + 1.0)
    phibar, _ = _mode_shape(xs, length_m, gamma_l)
    integral = 0.5 * length_m * float(np.sum(weights * rho_ae * phibar**2))
    eta = 1.0 / math.sqrt(integral)
    phi_tip, dphi_tip = _mode_shape(np.array([length_m]), length_m, gamma_l)
    sign = 1.0 if phi_tip[0] > 0 else -1.0
    return eta, sign * eta * float(phi_tip[0]), sign * eta * float(dphi_tip[0])


def _higher_mode(
    cfg: ModelConfig,
    j: int,
    length_m: float,
    rho_ae: float,
    mp: float,
    freq_scale: float,
    static1_m_per_v: float,
) -> HigherModeModel:
    """Mode ``j`` >= 2: from [[higher_modes]] if listed there, else derived from the beam.

    Derived: the modal expansion of eqs. (6), (13), (19) with the j-th root, the beam
    formula's frequency scaled by mode 1's measured/theoretical ratio, the piezo moment's
    modal input Mp phi_j'(l), and mode 1's damping ratio. In tip terms b_j = phi_j(l) Mp
    phi_j'(l); its static tip deflection per volt b_j / w_j^2 does not depend on the scale.
    """
    g_l = GAMMA_L[j - 1]
    omega_theory = (g_l / length_m) ** 2 * math.sqrt(_bending_stiffness(cfg) / rho_ae)
    _, phi_l, dphi_l = _tip_values(length_m, rho_ae, g_l)
    explicit = cfg.higher_modes[j - 2] if j - 2 < len(cfg.higher_modes) else None
    if explicit is None:
        w = omega_theory * freq_scale
        b = phi_l * mp * dphi_l
        return HigherModeModel(
            index=j,
            source="derived",
            freq_rad_s=w,
            freq_theory_rad_s=omega_theory,
            damping_ratio=cfg.dynamics.damping_ratio,
            static_tip_ratio=(b / w**2) / static1_m_per_v,
            tip_mode_phi_l=phi_l,
            tip_slope_dphi_l=dphi_l,
            b_tip_m_s2_per_v=b,
        )
    w = explicit.freq_rad_s
    return HigherModeModel(
        index=j,
        source="higher_modes",
        freq_rad_s=w,
        freq_theory_rad_s=omega_theory,
        damping_ratio=explicit.damping_ratio,
        static_tip_ratio=explicit.static_tip_ratio,
        tip_mode_phi_l=0.0,
        tip_slope_dphi_l=0.0,
        b_tip_m_s2_per_v=explicit.static_tip_ratio * static1_m_per_v * w**2,
    )


def _bending_stiffness(cfg: ModelConfig) -> float:
    """The bimorph's bending stiffness CIe of eq. (6), N m^2."""
    a = cfg.actuator
    width = a.width_mm * 1e-3
    tp = a.piezo_thickness_mm * 1e-3
    tb = a.shim_thickness_mm * 1e-3
    c11 = a.piezo_modulus_gpa * 1e9
    cb = a.shim_modulus_gpa * 1e9
    return cb * width * tb**3 / 12.0 + (width * c11 / 6.0) * (
        4 * tp**3 + 6 * tp**2 * tb + 3 * tb**2 * tp
    )
