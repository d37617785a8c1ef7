"""Harmonic balance, the fundamental, and the fit, without the paced loop.

The harmonic balance is checked against an independent time-domain integration (scipy's
DOP853 on eq. (21)); the fit against points the harmonic balance generates for a plant
that is not the prior, with noise on amplitude and phase.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from rtctl.config import ModelConfig, load_model
from rtctl.errors import IdentificationError
from rtctl.ident.config import IdentifyConfig
from rtctl.ident.exact import integrated_response
from rtctl.ident.fit import fit_model
from rtctl.ident.fundamental import Fundamental, SettleDetector, fundamental
from rtctl.ident.harmonic import TipParams, equation_error_fit, response, response_branches
from rtctl.ident.sweep import predicted_sweep
from rtctl.physics.model import modal_model
from rtctl.schema import build

PRIOR = modal_model(ModelConfig())
EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
# A beam unlike the prior: stiffer, more damped, 30 % less softening, 25 % more mu1.
PLANT_CFG = load_model(EXAMPLES / "plant-identify.toml")
PLANT = TipParams.of(modal_model(PLANT_CFG))
FREQS = (2512.0, 2580.0, 2637.0, 2680.0, 2736.0)
VOLTS = IdentifyConfig().amplitudes_v


def _points(p: TipParams, freqs=FREQS, volts=VOLTS, noise=0.0, seed=0):
    return predicted_sweep(p, freqs, volts, noise, seed)


@pytest.mark.parametrize(("w", "volts"), [(2637.0, 3.0), (2512.0, 3.0), (2736.0, 1.0)])
def test_harmonic_balance_matches_the_time_domain_within_half_a_percent(w, volts):
    p = TipParams.of(PRIOR)
    amp, lag = response(p, w, volts)
    amp_td, lag_td = integrated_response(p, w, volts, amp, lag)
    # Measured: 0.07 %, 0.29 %, 0.02 % and under 0.2 deg: the third harmonic is small.
    assert abs(amp / amp_td - 1.0) < 0.005
    assert abs(math.degrees(lag - lag_td)) < 0.3


def test_the_softening_jump_has_three_branches_and_the_linear_model_one():
    p = TipParams.of(PRIOR)
    branches = [b for b in response_branches(p, 2512.0, 2.0) if b[0] < 150e-6]
    assert [round(b[0] * 1e6, 1) for b in branches] == [34.7, 60.0, 84.9]
    assert len(response_branches(p.linear(), 2512.0, 2.0)) == 1
    # Linear resonance amplitude b V / (mu wn) at wn, lag 90 deg.
    amp, lag = response(p.linear(), p.wn_rad_s, 0.1)
    assert amp == pytest.approx(p.b_m_s2_per_v * 0.1 / (p.mu_per_s * p.wn_rad_s), rel=1e-9)
    assert math.degrees(lag) == pytest.approx(90.0, abs=1e-6)


def test_equation_error_fit_is_exact_on_exact_balance_data():
    pts = _points(PLANT)
    w = np.array([q.freq_rad_s for q in pts])
    v = np.array([q.applied_v for q in pts])
    a = np.array([q.amplitude_um for q in pts]) * 1e-6
    lag = np.array([q.lag_rad for q in pts])
    wn2, k1, k2, mu, mu1 = equation_error_fit(w, v, a, lag, PLANT.b_m_s2_per_v, True, 0.0)
    assert math.sqrt(wn2) == pytest.approx(PLANT.wn_rad_s, rel=1e-9)
    assert k1 == pytest.approx(PLANT.k1_per_s2_m2, rel=1e-6)
    assert k2 == pytest.approx(PLANT.k2_per_s2_m4, rel=1e-4)
    assert mu == pytest.approx(PLANT.mu_per_s, rel=1e-6)
    assert mu1 == pytest.approx(PLANT.mu1_per_s_m2, rel=1e-6)


def test_fundamental_recovers_amplitude_and_phase_without_whole_periods():
    t = np.arange(1234) / 20000.0 + 0.37
    x = 2e-5 * np.cos(2600.0 * t - 1.1) + 3e-7
    f = fundamental(t, x, 2600.0)
    assert f.amplitude == pytest.approx(2e-5, rel=1e-9)
    assert f.phase_rad == pytest.approx(-1.1, abs=1e-9)
    assert f.offset == pytest.approx(3e-7, rel=1e-6)
    ref = fundamental(t, np.cos(2600.0 * t), 2600.0)
    assert f.lag_behind(ref) == pytest.approx(1.1, abs=1e-9)


def _settles_at(values: list[float], windows: int = 3, tol: float = 0.002) -> int | None:
    det = SettleDetector(windows, tol)
    for k, a in enumerate(values):
        if det.add(Fundamental(a, 0.0, 0.0, 0.0)):
            return k
    return None


def test_settle_detector_waits_out_a_decay_and_not_longer():
    decay = [1.0 + 0.3 * math.exp(-k / 1.5) for k in range(40)]
    k = _settles_at(decay)
    assert k is not None
    # Settled only once the remaining transient is inside the 0.2 % tolerance, and no
    # later than when all 9 windows of the three blocks are.
    assert 0.3 * math.exp(-k / 1.5) < 0.002
    first_all_inside = next(j for j in range(8, 40) if 0.3 * math.exp(-(j - 8) / 1.5) < 0.002)
    assert k <= first_all_inside


def test_settle_detector_accepts_scatter_it_cannot_resolve_but_not_a_drift_or_a_beat():
    rng = np.random.default_rng(0)
    kicks = list(1.0 + 0.015 * rng.standard_normal(40))  # 1.5 % scatter, as a stalling VM
    assert _settles_at(kicks) is not None and _settles_at(kicks) <= 12
    drift = [1.0 + 0.01 * k + 0.005 * rng.standard_normal() for k in range(40)]
    assert _settles_at(drift) is None  # 1 % a window under 0.5 % scatter
    for period in (11, 40):  # windows: a disturbance at a nearby frequency
        beat = [1.0 + 0.3 * math.sin(2 * math.pi * k / period) for k in range(80)]
        assert _settles_at(beat) is None, period


@pytest.mark.parametrize("noise", [0.0, 0.003])
def test_fit_recovers_a_plant_unlike_the_prior(noise):
    fit = fit_model(_points(PLANT, noise=noise, seed=1), PRIOR, IdentifyConfig())
    p = fit.params
    tol = 1e-6 if noise == 0.0 else 1.0  # percent; 0.3 % / 0.17 deg noise per point
    assert p.wn_rad_s == pytest.approx(PLANT.wn_rad_s, rel=tol / 100 / 10)
    assert p.xi == pytest.approx(PLANT.xi, rel=tol / 100)
    assert p.k1_per_s2_m2 == pytest.approx(PLANT.k1_per_s2_m2, rel=tol / 100)
    assert p.mu1_per_s_m2 == pytest.approx(PLANT.mu1_per_s_m2, rel=2 * tol / 100)
    assert fit.summary()["amplitude_error_max_pct"] < (1e-4 if noise == 0.0 else 1.5)
    # The linear model cannot follow the softening: tens of percent off at the top.
    assert fit.summary()["linear_amplitude_error_max_pct"] > 30.0


def test_too_few_points_is_refused():
    pts = _points(PLANT, freqs=(2637.0,), volts=(1.0, 2.0, 3.0))
    with pytest.raises(IdentificationError, match="3 measured point"):
        fit_model(pts, PRIOR, IdentifyConfig())


def test_one_voltage_level_is_refused():
    pts = _points(PLANT, volts=(1.0,)) + _points(PLANT, freqs=(2600.0, 2650.0), volts=(1.0,))
    pts = [q for q in pts if q.freq_rad_s in (2512.0, 2580.0)] * 3
    with pytest.raises(IdentificationError, match="amplitudes"):
        fit_model(pts, PRIOR, IdentifyConfig())


def test_a_grid_in_the_linear_range_cannot_separate_k1_and_mu1():
    # 20-60 mV: under 4 um, where k1 moves the stiffness by 0.03 %.
    pts = _points(PLANT, volts=(0.02, 0.04, 0.06), noise=0.002, seed=2)
    with pytest.raises(IdentificationError, match=r"cannot separate .*k1.*mu1"):
        fit_model(pts, PRIOR, IdentifyConfig())


def test_k2_is_fitted_by_default_and_auto_holds_it_only_when_the_data_cannot_see_it():
    fit = fit_model(_points(PLANT, noise=0.003, seed=3), PRIOR, IdentifyConfig())
    assert not fit.k2_held and "k2" in fit.rel_std
    assert fit.params.k2_per_s2_m4 != PRIOR.k2_tip_per_s2_m4
    # 0.2 and 0.4 V: under 15 um, where the A^4 term is 3e-4 of the stiffness: +-359 %.
    pts = _points(PLANT, volts=(0.2, 0.4), noise=0.003, seed=3)
    fit = fit_model(pts, PRIOR, build(IdentifyConfig, {"fit_k2": "auto", "max_rel_std": 10.0}))
    assert fit.k2_held
    assert fit.params.k2_per_s2_m4 == PRIOR.k2_tip_per_s2_m4
    assert "k2 held" in fit.notes[0]


def test_one_spoiled_point_neither_fails_the_fit_nor_drags_it():
    """A point 10 % and 10 deg off (a stall during its measurement) is down-weighted by
    the fit's Huber passes: the parameters stay where the other 44 points put them.
    Measured: mu1 +0.01 %, xi -0.25 %; plain least squares gives +2.8 % and -1.35 %."""
    from dataclasses import replace

    pts = _points(PLANT, noise=0.003, seed=7)
    bad = pts[30]  # 2680 rad/s, 0.8 V: near resonance, where it pulls hardest
    pts[30] = replace(bad, amplitude_um=bad.amplitude_um * 1.1, lag_rad=bad.lag_rad + 0.17)
    fit = fit_model(pts, PRIOR, IdentifyConfig())
    assert fit.params.mu1_per_s_m2 == pytest.approx(PLANT.mu1_per_s_m2, rel=0.01)
    assert fit.params.xi == pytest.approx(PLANT.xi, rel=0.007)
    assert fit.amplitude_error_pct[30] > 8.0  # the spoiled point is not fitted


def test_a_gain_error_is_refused_as_a_misfit_or_fitted_when_asked():
    """An amplifier 10 % weaker than configured: with b held the model cannot fit (and
    says where to look); with fit_gain the gain comes back, the rest with it."""
    from dataclasses import replace

    from rtctl.ident.files import fitted_model

    weak = replace(PLANT, b_m_s2_per_v=0.9 * PLANT.b_m_s2_per_v)
    pts = _points(weak, noise=0.003, seed=3)
    with pytest.raises(IdentificationError, match="the amplifier's gain"):
        fit_model(pts, PRIOR, build(IdentifyConfig, {"fit_gain": False}))
    fit = fit_model(pts, PRIOR, IdentifyConfig())  # fit_gain is the default
    assert fit.gain_ratio == pytest.approx(0.9, rel=0.003)  # measured 0.9007
    assert fit.params.mu1_per_s_m2 == pytest.approx(weak.mu1_per_s_m2, rel=0.02)
    assert fit.params.xi == pytest.approx(weak.xi, rel=0.01)
    # The parameter file carries it in e31 (Mp = Y e31 (tp + tb) enters only b).
    model = modal_model(fitted_model(ModelConfig(), fit))
    assert model.b_tip_m_s2_per_v == pytest.approx(fit.params.b_m_s2_per_v, rel=1e-12)
