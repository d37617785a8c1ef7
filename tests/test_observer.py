"""The velocity observer's discretisation (PAPER.md point 7).

Bound: with y sampled exactly, the velocity-estimate error is the interpolation error of y
amplified by about h/w (eq. (38) feeds y in with gain h^2). The quadratic interpolation's
error is ~ (w dt)^3/16 of the amplitude: at 2.8 krad/s and 20 kHz, 1.3e-4, times h/w <= 3.6
for h = 10,000 rad/s gives ~0.05 %. We assert 0.1 %. The naive Euler step with y held
lags half a sample: w dt/2 = 0.0625 rad, so > 5 % error; we assert > 3 % so the test says
why the better discretisation exists.
"""

from __future__ import annotations

import numpy as np
import pytest

from rtctl.config import ModelConfig
from rtctl.kernels.layout import O_SIZE, O_V
from rtctl.kernels.observer import observer_reset, observer_step, observer_step_euler
from rtctl.kernels.plant import plant_step
from rtctl.physics.model import modal_model

DT = 5e-5
MODEL = modal_model(ModelConfig()).kernel_array()


def _velocity_error_pct(step: object, freq_rad_s: float, h: float, volts: float = 0.3) -> float:
    """Drive the plant open loop with a held sine; peak |v - v_hat| / peak |v| after 30 ms."""
    state = np.zeros(2)
    obs = np.zeros(O_SIZE)
    errs, vels = [], []
    applied = 0.0
    for k in range(1000):
        t = k * DT
        v_hat = step(obs, state[0], applied, DT, h, MODEL)  # type: ignore[operator]
        if t > 0.03:
            errs.append(state[1] - v_hat)
            vels.append(state[1])
        applied = volts * np.sin(freq_rad_s * t)
        plant_step(state, applied, DT, 4, MODEL)
    return 100.0 * float(np.max(np.abs(errs)) / np.max(np.abs(vels)))


@pytest.mark.parametrize("freq_rad_s", [2500.0, 2800.0])
@pytest.mark.parametrize("h", [2800.0, 10000.0])
def test_velocity_error_is_under_a_tenth_of_a_percent(freq_rad_s: float, h: float) -> None:
    assert _velocity_error_pct(observer_step, freq_rad_s, h) < 0.1


def test_naive_euler_with_held_sample_is_several_percent_off() -> None:
    err = _velocity_error_pct(observer_step_euler, 2500.0, 2800.0)
    assert 3.0 < err < 15.0


def test_estimate_converges_from_a_wrong_start() -> None:
    """Started at zero velocity while the beam moves, the error decays at rate ~h."""
    h = 10000.0
    state = np.array([0.0, 0.05])  # 5 cm/s at the tip
    obs = np.zeros(O_SIZE)
    errs = []
    for _ in range(40):
        v_hat = observer_step(obs, state[0], 0.0, DT, h, MODEL)
        errs.append(abs(state[1] - v_hat))
        plant_step(state, 0.0, DT, 4, MODEL)
    assert errs[0] == pytest.approx(0.05, rel=1e-9)
    # 10 samples = 0.5 ms = 5/h: the error must have shrunk by more than e^4.
    assert errs[10] < errs[0] * np.exp(-4.0)
    assert errs[-1] < 1e-3 * errs[0]


def test_reset_reinitialises() -> None:
    obs = np.zeros(O_SIZE)
    observer_step(obs, 1e-6, 0.0, DT, 2800.0, MODEL)
    observer_step(obs, 2e-6, 0.0, DT, 2800.0, MODEL)
    assert obs[O_V] != 0.0
    observer_reset(obs)
    assert observer_step(obs, 5e-6, 0.0, DT, 2800.0, MODEL) == 0.0
