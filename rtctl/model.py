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

import numpy as np

from rtctl.config import ModelConfig
from rtctl.kernels.layout import M_B, M_K1, M_K2, M_MU, M_MU1, M_SIZE, M_WN2
from rtctl.reference import MAX_EXCURSION_UM

__all__ = ["GAMMA1_L", "ModalModel", "modal_model"]

GAMMA1_L = 1.8751040687  # first root of 1 + cos(x) cosh(x) = 0 (clamped-free beam)
_QUADRATURE_POINTS = 96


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

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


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


def _mode_shape(x: np.ndarray, length_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Un-normalised clamped-free first mode phibar(x) and its slope, eq. (13)."""
    g = GAMMA1_L / length_m
    gl = GAMMA1_L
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
    c11 = a.piezo_modulus_gpa * 1e9
    cb = a.shim_modulus_gpa * 1e9

    cie = cb * width * tb**3 / 12.0 + (width * c11 / 6.0) * (
        4 * tp**3 + 6 * tp**2 * tb + 3 * tb**2 * tp
    )
    rho_ae = width * (a.shim_density_kg_m3 * tb + 2 * a.piezo_density_kg_m3 * tp)

    nodes, weights = _gauss_legendre()
    xs = 0.5 * length * (nodes + 1.0)
    phibar, _ = _mode_shape(xs, length)
    integral = 0.5 * length * float(np.sum(weights * rho_ae * phibar**2))
    eta1 = 1.0 / math.sqrt(integral)
    phi_tip, dphi_tip = _mode_shape(np.array([length]), length)
    # eq. (13) leaves the mode's sign free; choose it so that positive q bends the tip to +x.
    sign = 1.0 if phi_tip[0] > 0 else -1.0
    phi_l = sign * eta1 * float(phi_tip[0])
    dphi_l = sign * eta1 * float(dphi_tip[0])

    mp = width * a.e31_c_m2 * (tp + tb)
    mpi = mp * dphi_l
    wn = d.natural_freq_rad_s
    omega1 = (GAMMA1_L / length) ** 2 * math.sqrt(cie / rho_ae)
    mu = 2.0 * d.damping_ratio * wn
    b_tip = phi_l * mpi
    k1_tip = d.k1_modal / phi_l**2
    k2_tip = d.k2_modal / phi_l**4
    fold_um = _fold_tip_um(wn**2, k1_tip, k2_tip) if (k1_tip < 0 or k2_tip < 0) else math.inf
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
    )
