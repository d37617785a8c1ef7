"""rtctl.physics.model against hand calculations from Table 1 (PAPER.md), written out independently.

Nothing here calls rtctl.physics.model's helpers: the expected values are computed from the
paper's formulas in a different arrangement (parallel-axis integral for eq. (6), a root
solve for the mode's eigenvalue, scipy quadrature for the normalisation, closed forms for
the tip value and slope) and, where exact, also spelled out as decimal literals.
"""

from __future__ import annotations

import math

import pytest
from scipy.integrate import quad
from scipy.optimize import brentq

from rtctl.config import ModelConfig
from rtctl.physics.model import ModalModel, modal_model
from rtctl.schema import build

# Table 1, SI.
L = 24.53e-3
Y = 6.4e-3
TP = 0.265e-3
TB = 0.140e-3
RHO_P = 7500.0
RHO_B = 9000.0
C11 = 51.51e9
CB = 105e9
E31 = 13.11
WN = 2637.0
XI = 0.01
K1 = -6.94e17
K2 = 1.443e28
MU1 = 6.28e13

# First root of 1 + cos(x) cosh(x) = 0, solved here rather than copied.
GL = brentq(lambda x: 1.0 + math.cos(x) * math.cosh(x), 1.5, 2.5, xtol=1e-15, rtol=1e-15)
G = GL / L

TIGHT = 1e-9  # same quantity, computed a different way in float64
CLOSED = 1e-8  # closed forms that rely on the eigenvalue being an exact root


@pytest.fixture(scope="module")
def mm() -> ModalModel:
    return modal_model(ModelConfig())


def _phibar(x: float) -> float:
    """Un-normalised eq. (13) mode, written from the paper."""
    s = (math.cos(GL) + math.cosh(GL)) / (math.sin(GL) + math.sinh(GL))
    gx = G * x
    return math.cos(gx) - math.cosh(gx) - s * (math.sin(gx) - math.sinh(gx))


def _rho_ae() -> float:
    return Y * (RHO_B * TB + 2 * RHO_P * TP)


def _cie() -> float:
    """Eq. (6) as a parallel-axis sum: shim about the mid-plane plus two PZT layers
    spanning |z| in [tb/2, tb/2 + tp], each  c * Y * int z^2 dz."""
    shim = CB * Y * TB**3 / 12.0
    layers = 2.0 * C11 * Y * ((TB / 2 + TP) ** 3 - (TB / 2) ** 3) / 3.0
    return shim + layers


def _phi_l() -> float:
    """phi1(l) with eta1 from an independent quadrature, sign chosen so phi1(l) > 0."""
    integral, _ = quad(lambda x: _rho_ae() * _phibar(x) ** 2, 0.0, L, epsabs=0, epsrel=1e-13)
    return abs(_phibar(L)) / math.sqrt(integral)


def _dphi_l() -> float:
    """phi1'(l) from the closed form phi'(l)/phi(l) = g sin(gl) sinh(gl) /
    (sin(gl) cosh(gl) - cos(gl) sinh(gl)), which follows from eq. (13) with
    cos^2 + sin^2 = cosh^2 - sinh^2 = 1."""
    ratio = (
        G
        * math.sin(GL)
        * math.sinh(GL)
        / (math.sin(GL) * math.cosh(GL) - math.cos(GL) * math.sinh(GL))
    )
    return _phi_l() * ratio


def test_eigenvalue_matches_paper() -> None:
    assert abs(GL - 1.8751040687) < 1e-10
    assert round(GL, 4) == 1.8751  # the paper's g*l


def test_bending_stiffness_eq6(mm: ModalModel) -> None:
    # 105e9*6.4e-3*(0.14e-3)^3/12 = 1.53664e-4 ;
    # (6.4e-3*51.51e9/6) * (4 tp^3 + 6 tp^2 tb + 3 tb^2 tp) = 5.4944e7 * 1.490095e-10
    #                                                       = 8.187177968e-3
    expected = 8.340841968e-3
    assert _cie() == pytest.approx(expected, rel=TIGHT)
    assert mm.bending_stiffness_n_m2 == pytest.approx(expected, rel=TIGHT)


def test_mass_per_length_and_beam_mass(mm: ModalModel) -> None:
    # 6.4e-3 * (9000*0.14e-3 + 2*7500*0.265e-3) = 6.4e-3 * 5.235
    assert mm.mass_per_length_kg_m == pytest.approx(0.033504, rel=TIGHT)
    assert mm.mass_per_length_kg_m == pytest.approx(_rho_ae(), rel=TIGHT)
    # 0.033504 * 24.53e-3
    assert mm.beam_mass_kg == pytest.approx(8.2185312e-4, rel=TIGHT)


def test_eta1_mass_normalises_the_mode(mm: ModalModel) -> None:
    eta1 = mm.mode_norm_eta1
    integral, _ = quad(
        lambda x: _rho_ae() * (eta1 * _phibar(x)) ** 2, 0.0, L, epsabs=0, epsrel=1e-13
    )
    assert integral == pytest.approx(1.0, rel=TIGHT)
    # Known identity for the clamped-free mode in this form: int_0^l phibar^2 dx = l,
    # so eta1 = 1/sqrt(rhoAe l) = 1/sqrt(m).
    assert eta1 == pytest.approx(1.0 / math.sqrt(8.2185312e-4), rel=CLOSED)
    assert eta1 == pytest.approx(34.882121936, rel=1e-9)


def test_tip_value_of_mode(mm: ModalModel) -> None:
    # |phibar(l)| = 2 for a clamped-free mode, so phi1(l)^2 * m_beam = 4.
    m_beam = 8.2185312e-4
    assert mm.tip_mode_phi_l > 0  # sign convention: positive q bends the tip to +x
    assert mm.tip_mode_phi_l**2 * m_beam == pytest.approx(4.0, rel=CLOSED)
    assert mm.tip_mode_phi_l == pytest.approx(2.0 / math.sqrt(m_beam), rel=CLOSED)
    assert mm.tip_mode_phi_l == pytest.approx(_phi_l(), rel=TIGHT)
    assert mm.tip_mode_phi_l == pytest.approx(69.764243871, rel=1e-9)


def test_tip_slope_of_mode(mm: ModalModel) -> None:
    assert mm.tip_slope_dphi_l == pytest.approx(_dphi_l(), rel=CLOSED)
    # l phi'(l)/phi(l) = 1.37651 for the first cantilever mode (the "1.377" of AFM texts).
    ratio = L * mm.tip_slope_dphi_l / mm.tip_mode_phi_l
    assert ratio == pytest.approx(1.3765055, abs=1e-7)
    assert mm.tip_slope_dphi_l == pytest.approx(3914.8334416, rel=1e-9)


def test_coupling_mp_and_mpi(mm: ModalModel) -> None:
    # 6.4e-3 * 13.11 * (0.265e-3 + 0.140e-3) = 0.083904 * 0.405e-3
    assert mm.coupling_mp == pytest.approx(3.398112e-5, rel=TIGHT)
    assert mm.modal_input_mpi == pytest.approx(3.398112e-5 * _dphi_l(), rel=CLOSED)
    assert mm.modal_input_mpi == pytest.approx(0.13303042496, rel=1e-9)


def test_theoretical_natural_frequency(mm: ModalModel) -> None:
    expected = G**2 * math.sqrt(_cie() / _rho_ae())
    assert mm.omega1_theory_rad_s == pytest.approx(expected, rel=TIGHT)
    assert mm.omega1_theory_rad_s == pytest.approx(2915.4948079, rel=1e-9)
    # With the paper's rounded g = 1.8751/l the value moves by only 4e-6 relative.
    paper = (1.8751 / L) ** 2 * math.sqrt(8.340841968e-3 / 0.033504)
    assert mm.omega1_theory_rad_s == pytest.approx(paper, rel=1e-5)
    # The beam formula is stiffer than the measured resonance (PAPER.md point 2).
    assert mm.omega1_theory_rad_s > 2637.0
    assert mm.wn_rad_s == 2637.0


def test_damping_and_input_gain(mm: ModalModel) -> None:
    assert mm.mu_per_s == pytest.approx(2 * XI * WN, rel=TIGHT)  # 52.74
    b = _phi_l() * 3.398112e-5 * _dphi_l()
    assert mm.b_tip_m_s2_per_v == pytest.approx(b, rel=CLOSED)
    assert mm.b_tip_m_s2_per_v == pytest.approx(9.2807670092, rel=1e-9)
    assert mm.b_tip_m_s2_per_v == pytest.approx(mm.tip_mode_phi_l * mm.modal_input_mpi, rel=TIGHT)


def test_static_and_resonant_deflection_per_volt(mm: ModalModel) -> None:
    b = 9.2807670092
    assert mm.static_tip_um_per_v == pytest.approx(b / WN**2 * 1e6, rel=1e-9)  # 1.33464 um/V
    assert mm.static_tip_um_per_v == pytest.approx(1.3346383823, rel=1e-9)
    # linear resonant peak b/(mu wn) = static / (2 xi) = 50 x static
    assert mm.resonant_tip_um_per_v == pytest.approx(50.0 * mm.static_tip_um_per_v, rel=TIGHT)


def test_tip_modal_round_trip(mm: ModalModel) -> None:
    phi_l = 2.0 / math.sqrt(8.2185312e-4)
    for tip_um in (-95.0, -1e-3, 0.0, 20.0, 123.456):
        q = mm.q_from_tip_um(tip_um)
        assert q == pytest.approx(tip_um * 1e-6 / phi_l, rel=CLOSED, abs=1e-30)
        assert mm.tip_um_from_q(q) == pytest.approx(tip_um, rel=1e-14, abs=1e-18)
    q = 1.234e-7
    assert mm.q_from_tip_um(mm.tip_um_from_q(q)) == pytest.approx(q, rel=1e-14)
    assert mm.tip_um_from_q(q) == pytest.approx(q * phi_l * 1e6, rel=CLOSED)


def test_tip_coordinate_coefficients(mm: ModalModel) -> None:
    p = _phi_l()
    assert mm.k1_tip_per_s2_m2 == pytest.approx(K1 / p**2, rel=TIGHT)
    assert mm.k2_tip_per_s2_m4 == pytest.approx(K2 / p**4, rel=TIGHT)
    assert mm.mu1_tip_per_s_m2 == pytest.approx(MU1 / p**2, rel=TIGHT)
    # With phi(l)^2 = 4/m:  k1/phi^2 = k1 m/4, k2/phi^4 = k2 m^2/16.
    m_beam = 8.2185312e-4
    assert mm.k1_tip_per_s2_m2 == pytest.approx(K1 * m_beam / 4, rel=CLOSED)  # -1.42592e14
    assert mm.k2_tip_per_s2_m4 == pytest.approx(K2 * m_beam**2 / 16, rel=CLOSED)  # 6.09165e20
    assert mm.mu1_tip_per_s_m2 == pytest.approx(MU1 * m_beam / 4, rel=CLOSED)  # 1.29031e10
    assert mm.k1_tip_per_s2_m2 < 0 < mm.k2_tip_per_s2_m4  # softening cubic, bounded quintic


def test_tip_equation_equals_modal_equation(mm: ModalModel) -> None:
    """x = phi_l q turns the modal eq. (21) into the tip equation the kernels use."""
    p = mm.tip_mode_phi_l
    q, dq, volts = mm.q_from_tip_um(80.0), 3.0e-4, 2.5
    modal = -(2 * XI * WN + MU1 * q**2) * dq - WN**2 * q - K1 * q**3 - K2 * q**5
    modal += mm.modal_input_mpi * volts
    x, dx = p * q, p * dq
    tip = (
        -(mm.mu_per_s + mm.mu1_tip_per_s_m2 * x**2) * dx
        - mm.wn_rad_s**2 * x
        - mm.k1_tip_per_s2_m2 * x**3
        - mm.k2_tip_per_s2_m4 * x**5
        + mm.b_tip_m_s2_per_v * volts
    )
    assert tip == pytest.approx(p * modal, rel=1e-12)


def test_kernel_array_layout(mm: ModalModel) -> None:
    from rtctl.kernels.layout import M_B, M_K1, M_K2, M_MU, M_MU1, M_SIZE, M_WN2

    arr = mm.kernel_array()
    assert arr.shape == (M_SIZE,)
    assert arr[M_MU] == mm.mu_per_s
    assert arr[M_MU1] == mm.mu1_tip_per_s_m2
    assert arr[M_WN2] == pytest.approx(WN**2, rel=1e-15)
    assert arr[M_K1] == mm.k1_tip_per_s2_m2
    assert arr[M_K2] == mm.k2_tip_per_s2_m4
    assert arr[M_B] == mm.b_tip_m_s2_per_v


def test_constants_scale_with_geometry() -> None:
    """Doubling the length: rhoAe, CIe and Mp unchanged, omega1 / 4, phi_l / sqrt(2)."""
    base = modal_model(ModelConfig())
    long = modal_model(build(ModelConfig, {"actuator": {"length_mm": 49.06}}))
    assert long.bending_stiffness_n_m2 == pytest.approx(base.bending_stiffness_n_m2, rel=TIGHT)
    assert long.mass_per_length_kg_m == pytest.approx(base.mass_per_length_kg_m, rel=TIGHT)
    assert long.coupling_mp == pytest.approx(base.coupling_mp, rel=TIGHT)
    assert long.omega1_theory_rad_s == pytest.approx(base.omega1_theory_rad_s / 4, rel=TIGHT)
    assert long.tip_mode_phi_l == pytest.approx(base.tip_mode_phi_l / math.sqrt(2), rel=TIGHT)
    assert long.tip_slope_dphi_l == pytest.approx(
        base.tip_slope_dphi_l / (2 * math.sqrt(2)), rel=TIGHT
    )
