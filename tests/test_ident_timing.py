"""Issue 12 point 4: the identified latency and second mode, the model file that carries
them, and the hidden plant identified through the paced loop.

The fit-only tests build their points from the beam's own model: mode 1's harmonic
balance plus the linear mode 2, seen through a sensor latency and moving average (the
sim backend's plant, rtctl/kernels/beam.py, in closed form), with 0.3 % / 0.17 deg of
noise per point. The paced tests drive the sim backend.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from support import LENIENT_TOML

from rtctl.cli import main
from rtctl.config import ModelConfig, load_config, load_model
from rtctl.ident.config import IdentifyConfig
from rtctl.ident.files import fitted_model, write_model
from rtctl.ident.fit import FitResult, LinearMode, fit_model
from rtctl.ident.harmonic import TipParams, response
from rtctl.ident.sweep import MODE2, MeasuredPoint, mode2_freqs, predicted_sweep
from rtctl.physics.model import modal_model
from rtctl.schema import build

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
HIDDEN_CFG = load_model(EXAMPLES / "plant-hidden.toml")
HIDDEN = modal_model(HIDDEN_CFG)
DT = 5e-5


def _synthetic(
    plant: ModelConfig,
    latency_samples: float,
    n_average: int = 1,
    noise: float = 0.003,
    seed: int = 0,
    mode2: bool = True,
) -> list[MeasuredPoint]:
    """The default grid's points (those under 100 um) and the mode-2 sweep's, as the
    sweep reports them: the lag behind the written voltage less the hold's half sample."""
    m = modal_model(plant)
    tip = TipParams.of(m)
    static1 = tip.b_m_s2_per_v / tip.wn_rad_s**2
    highs = [LinearMode(h.freq_rad_s, h.damping_ratio, h.static_tip_ratio) for h in m.higher_modes]
    icfg = IdentifyConfig()
    rng = np.random.default_rng(seed)

    def seen(w: float, v: float, amp: float, lag: float) -> tuple[float, float]:
        x = amp * np.exp(-1j * lag) + v * sum(h.response(w, static1) for h in highs)
        x *= np.mean(np.exp(-1j * w * DT * np.arange(n_average)))
        x *= np.exp(-1j * w * latency_samples * DT)
        return (
            abs(x) * 1e6 * (1.0 + noise * rng.standard_normal()),
            float(-np.angle(x)) + noise * rng.standard_normal(),
        )

    out = []
    for q in predicted_sweep(tip, icfg.freqs_rad_s, icfg.amplitudes_v):
        if q.amplitude_um < 100.0:
            a, lag = seen(q.freq_rad_s, q.voltage_v, q.amplitude_um * 1e-6, q.lag_rad)
            out.append(replace(q, amplitude_um=a, lag_rad=lag, amplitude_spread=noise))
    if mode2:
        for w in mode2_freqs(load_config(None), icfg):
            amp, lag = response(tip, w, 1.0)
            a, lag = seen(w, 1.0, amp, lag)
            out.append(MeasuredPoint(w, 1.0, 1.0, a, lag, 0.0, noise, noise, a, 0.0, 0, MODE2))
    return out


def _fit(
    points: list[MeasuredPoint], prior: ModelConfig | None = None, delay: int = 0
) -> FitResult:
    return fit_model(points, modal_model(prior or ModelConfig()), IdentifyConfig(), DT, delay)


def test_the_latency_fit_recovers_a_known_latency_and_the_file_takes_off_the_output_delay():
    # 2 samples of sensor latency and 1 of output delay: the phase sees 3 samples.
    fit = _fit(_synthetic(HIDDEN_CFG, 3.0, seed=1), delay=1)
    assert fit.latency_s == pytest.approx(3.0 * DT, abs=0.5e-6)  # measured 0.06 us off
    assert fit.latency_std_s < 0.5e-6
    model = fitted_model(ModelConfig(), fit, delay_samples=1)
    assert model.sensor.latency_samples == pytest.approx(2.0, abs=0.01)


def test_a_declared_moving_average_is_taken_as_known_and_not_counted_as_latency():
    # The prior says the sensor averages 4 values (mean age 1.5 samples): the fitted
    # latency is the 2 samples before the average, as [sensor] latency_samples means.
    prior = build(ModelConfig, {"sensor": {"moving_average_values": 4}})
    fit = _fit(_synthetic(HIDDEN_CFG, 2.0, n_average=4, seed=2), prior)
    assert fit.latency_s == pytest.approx(2.0 * DT, abs=0.5e-6)
    assert fitted_model(prior, fit).sensor.moving_average_values == 4


def test_the_mode2_fit_recovers_frequency_damping_and_static_tip_ratio():
    fit = _fit(_synthetic(HIDDEN_CFG, 2.0, seed=3))
    truth = HIDDEN.higher_modes[0]
    assert fit.mode2_fitted and fit.mode2 is not None
    # Measured: 0.002 %, 0.03 %, 0.02 % off.
    assert fit.mode2.freq_rad_s == pytest.approx(truth.freq_rad_s, rel=0.001)
    assert fit.mode2.damping_ratio == pytest.approx(truth.damping_ratio, rel=0.03)
    assert fit.mode2.static_tip_ratio == pytest.approx(truth.static_tip_ratio, rel=0.02)
    # Mode 1 and the gain come back with it (the hidden plant's +7 % input gain).
    assert fit.params.wn_rad_s == pytest.approx(HIDDEN.wn_rad_s, rel=1e-4)
    assert fit.gain_ratio == pytest.approx(1.07, rel=0.003)
    assert not fit.k2_held  # fitted by default
    assert fit.summary()["amplitude_error_max_pct"] < 1.5


def test_a_single_mode_beam_gets_no_mode2_and_says_why():
    plant = build(ModelConfig, {"dynamics": {"natural_freq_rad_s": 2600.0}})
    fit = _fit(_synthetic(plant, 0.0, seed=4))
    assert not fit.mode2_fitted
    assert any("no resonance in the mode-2 sweep" in n for n in fit.notes)
    model = fitted_model(ModelConfig(), fit)
    assert model.mode_count == 1 and model.higher_modes == ()
    assert fit.latency_s == pytest.approx(0.0, abs=0.5e-6)


def test_the_model_file_round_trips_and_model_and_sim_take_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    fit = _fit(_synthetic(HIDDEN_CFG, 2.0, seed=5))
    model = fitted_model(ModelConfig(), fit)
    path = tmp_path / "model.toml"
    write_model(path, model, ["a test"])  # it reads the file back and compares
    loaded = modal_model(load_model(path))
    assert loaded.sensor_latency_samples == pytest.approx(2.0, abs=0.01)
    (m2,) = loaded.higher_modes
    assert (m2.source, m2.freq_rad_s) == ("higher_modes", fit.mode2.freq_rad_s if fit.mode2 else 0)
    text = path.read_text()
    assert "\nmodes = 2\n" in text and "[[higher_modes]]" in text and "[sensor]" in text
    assert main(["model", "--model", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["derived"]["higher_modes"][0]["freq_rad_s"] == pytest.approx(m2.freq_rad_s)
    assert doc["derived"]["sensor_latency_samples"] == pytest.approx(2.0, abs=0.01)
    # --model: the controller's model (the latency it compensates) and, with no --plant,
    # the simulated plant too. (Whether the default gains survive this mode 2 is the
    # controller's business: rtctl margins.)
    assert main(["sim", "--model", str(path), "--seconds", "0.05", "--json"]) == 0
    used = json.loads(capsys.readouterr().out)["config"]["model"]
    assert used["modes"] == 2 and used["higher_modes"][0]["freq_rad_s"] == m2.freq_rad_s
    assert used["sensor"]["latency_samples"] == pytest.approx(2.0, abs=0.01)


@pytest.mark.slow
def test_the_hidden_plant_is_identified_with_the_default_grid(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 12's hidden plant on the sim backend, 20 nm noise, as a user types it.
    Targets: model error mean and max at or below the paper's 5.5 % and 7 %; latency
    within 10 us of the true 100 us; mode 2 within 1 % (bench/identify.py --plant
    examples/plant-hidden.toml gives the measured figures)."""
    cfg = tmp_path / "rtctl.toml"
    cfg.write_text(LENIENT_TOML)
    out = tmp_path / "ident"
    args = ["identify", "--config", str(cfg), "--plant", str(EXAMPLES / "plant-hidden.toml")]
    args += ["--noise-nm", "20", "--out-dir", str(out), "--no-plots", "--json", "--no-realtime"]
    assert main(args) == 0
    doc = json.loads(capsys.readouterr().out)
    print("hidden plant:", doc["errors"], doc["latency"], doc["mode2"])
    assert doc["errors"]["amplitude_error_mean_pct"] <= 5.5
    assert doc["errors"]["amplitude_error_max_pct"] <= 7.0
    assert doc["latency"]["total_us"] == pytest.approx(100.0, abs=10.0)
    assert doc["mode2"]["freq_rad_s"] == pytest.approx(16360.5, rel=0.01)
    assert not doc["k2_held"]
    identified = modal_model(load_model(out / "model.toml"))
    print("valid range", identified.valid_excursion_um, "k2", identified.k2_modal)
    assert identified.valid_excursion_um >= 95.0, doc["rel_std"]  # the paper's fifth trajectory
    assert len(identified.higher_modes) == 1


@pytest.mark.slow
def test_a_grid_up_to_6_v_does_not_stop(tmp_path: Path) -> None:
    """Ramped, phase-continuous amplitude steps: no overshoot trips the guard or the
    position limit; where the softening jump's steady state is beyond
    identify.max_response_um, that frequency ends with a note and the sweep goes on."""
    from drivers.sim import SimDriver, SimDriverConfig
    from rtctl.engine.engine import Engine
    from rtctl.ident.sweep import sweep
    from rtctl.physics.reference import Trajectory
    from rtctl.rt.realtime import RealtimeConfig

    cfg = load_config({"loop": {"trip_consecutive_misses": 0, "max_miss_fraction": 1.0}})
    icfg = build(
        IdentifyConfig,
        {"freqs_rad_s": [2512.0, 2637.0], "amplitudes_v": [2.0, 4.0, 6.0], "mode2": False},
    )
    rt = RealtimeConfig(sched_fifo=False, lock_memory=False, cpu_dma_latency=False)
    driver = SimDriver(cfg, build(SimDriverConfig, {"sensor": {"noise_nm_rms": 20.0}}), HIDDEN_CFG)
    with driver:
        engine = Engine(cfg, driver, Trajectory(kind="hold"), rt, mode="off", armed=False)
        engine.start()
        try:
            result = sweep(engine, cfg, icfg)
            assert not engine.tripped
        finally:
            engine.stop()
    print(
        "6 V grid:", [(p.freq_rad_s, p.voltage_v, round(p.amplitude_um, 1)) for p in result.points]
    )
    print("notes:", result.notes)
    assert result.stopped == ""
    at_2637 = [p.voltage_v for p in result.points if p.freq_rad_s == 2637.0]
    assert at_2637 == [2.0, 4.0, 6.0], result.notes
    assert all(p.peak_um <= icfg.max_response_um for p in result.points)
    # The drive's phase does not step between amplitudes (before: up to pi). What is left
    # is the stalls' mark on the held voltage's fundamental.
    assert result.phase_step_max_rad < 0.05
