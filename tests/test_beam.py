"""The realistic plant (docs/plant.md): higher bending modes, sensor latency and moving
average, output delay and the amplifier's pole, checked against numbers computed here
independently of rtctl.physics.model and against the kernels' own definitions.

The beam is driven through a small compiled wrapper that does per sample what the
offline closed loop and the ``sim`` backend do: queue the output (output delay), advance
the beam one period, store the tip in the sensor's history, read the sensor.
"""

from __future__ import annotations

import dataclasses
import json
import math
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq

from drivers.sim import SimDriver, sim_read_position, sim_write_voltage
from rtctl.cli import main
from rtctl.config import (
    Dynamics,
    ModelConfig,
    RtctlConfig,
    SensorTiming,
    load_config,
)
from rtctl.errors import ConfigError
from rtctl.kernels.beam import beam_period, beam_tip, output_delay, sensor_push, sensor_value
from rtctl.kernels.frozen import freeze_model
from rtctl.kernels.jit import kernel
from rtctl.kernels.layout import B_HIGH, B_SIZE, B_VA, DS_OK
from rtctl.physics.model import modal_model
from rtctl.physics.sim import json_safe
from rtctl.physics.simenv import (
    PlantEnvironment,
    SensorConfig,
    SimDriverConfig,
    beam_array,
    beam_state,
)
from rtctl.schema import build

DT = 1.0 / 20000.0  # the loop's default period
LINEAR = Dynamics(k1_modal=0.0, k2_modal=0.0, mu1_modal=0.0)  # mode 1 without eq. (21)'s terms


# -- the clamped-free beam, computed here (not with rtctl.physics.model) ---------------------------


def _beam_roots(n: int) -> list[float]:
    """The first n roots beta_j of 1 + cos(b) cosh(b) = 0: one in each ((j-1) pi, j pi)."""
    f = lambda b: 1.0 + math.cos(b) * math.cosh(b)  # noqa: E731
    return [brentq(f, (j - 1) * math.pi + 1e-9, j * math.pi, xtol=1e-14) for j in range(1, n + 1)]


@cache
def _tip_terms(n: int) -> np.ndarray:
    """phi_j(1) phi_j'(1) / (N_j beta_j^4) of the dimensionless mode shapes
    phi(s) = cosh(b s) - cos(b s) - sigma (sinh(b s) - sin(b s)), N_j = int_0^1 phi^2 ds.

    For a uniform cantilever of stiffness EI and length l under a tip moment M, mode j's
    static tip deflection is (M l^2 / EI) times this term (modal force M psi_j'(l) over
    omega_j^2 = beta_j^4 EI / (rho A l^4), times psi_j(l)); the terms sum to 1/2, the
    exact M l^2 / (2 EI)."""
    s = np.linspace(0.0, 1.0, 200001)
    out = []
    for b in _beam_roots(n):
        sigma = (math.cosh(b) + math.cos(b)) / (math.sinh(b) + math.sin(b))
        phi = np.cosh(b * s) - np.cos(b * s) - sigma * (np.sinh(b * s) - np.sin(b * s))
        norm = float(np.trapezoid(phi**2, s))
        tip = phi[-1]
        slope = b * (math.sinh(b) + math.sin(b) - sigma * (math.cosh(b) - math.cos(b)))
        out.append(tip * slope / (norm * b**4))
    return np.array(out)


# -- driving the beam kernel -----------------------------------------------------------------


@kernel
def _drive(
    b: np.ndarray,
    volts: np.ndarray,
    m_arr: np.ndarray,
    xm: np.ndarray,
    dt: float,
    substeps: int,
    delay: int,
    latency: float,
    n_average: int,
    tips: np.ndarray,
    reported: np.ndarray,
    va: np.ndarray,
) -> None:
    """Per sample k: the output volts[k] is issued (it acts ``delay`` samples later), the
    beam advances one period, then tips[k] is its tip at the period's end (t = (k+1) dt),
    reported[k] what the sensor reports then, va[k] the amplifier's output."""
    m = freeze_model(m_arr)
    for k in range(volts.shape[0]):
        acting = output_delay(b, volts[k], delay)
        beam_period(b, acting, 0.0, dt, substeps, m, xm)
        tips[k] = beam_tip(b, xm)
        sensor_push(b, tips[k])
        reported[k] = sensor_value(b, latency, n_average)
        va[k] = b[B_VA]


@kernel
def _sense(samples: np.ndarray, latency: float, n_average: int, reported: np.ndarray) -> None:
    """The sensor alone: store samples[k] as the tip at sample k, then report."""
    b = np.zeros(B_SIZE)
    for k in range(samples.shape[0]):
        sensor_push(b, samples[k])
        reported[k] = sensor_value(b, latency, n_average)


def _run(
    plant_cfg: ModelConfig,
    volts: np.ndarray,
    *,
    delay: int = 0,
    bandwidth_hz: float = 0.0,
    high_x0: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    plant = modal_model(plant_cfg)
    env = PlantEnvironment(amplifier_bandwidth_hz=bandwidth_hz)
    b = beam_state(plant, 0.0)
    b[B_HIGH] = high_x0  # mode 2 displaced (tip metres), at rest
    n = volts.shape[0]
    tips, reported, va = np.zeros(n), np.zeros(n), np.zeros(n)
    _drive(
        b,
        np.ascontiguousarray(volts, dtype=np.float64),
        plant.kernel_array(),
        beam_array(plant, DT, env),
        DT,
        env.substeps,
        delay,
        plant.sensor_latency_samples,
        plant.moving_average_values,
        tips,
        reported,
        va,
    )
    return tips, reported, va


def _plant(**changes: object) -> ModelConfig:
    return dataclasses.replace(ModelConfig(), **changes)  # type: ignore[arg-type]


def _wiggle(n: int) -> np.ndarray:
    """A voltage that excites every mode: two sines and a few steps, +-30 V."""
    k = np.arange(n)
    volts: np.ndarray = (
        12.0 * np.sin(2500.0 * k * DT) + 8.0 * np.sin(17000.0 * k * DT) + 10.0 * (k % 40 < 7)
    )
    return volts


# -- derived higher modes --------------------------------------------------------------------


def test_derived_frequencies_follow_the_beam_roots() -> None:
    m = modal_model(_plant(modes=5))
    beta = _beam_roots(5)
    assert [h.index for h in m.higher_modes] == [2, 3, 4, 5]
    assert all(h.source == "derived" for h in m.higher_modes)
    for h, b in zip(m.higher_modes, beta[1:], strict=True):
        # the beam formula scaled by mode 1's measured / theoretical ratio: wn (b_j / b_1)^2
        assert h.freq_rad_s == pytest.approx(2637.0 * (b / beta[0]) ** 2, rel=1e-9)
        assert h.freq_theory_rad_s == pytest.approx(
            m.omega1_theory_rad_s * (b / beta[0]) ** 2, rel=1e-9
        )
        assert h.damping_ratio == 0.01  # mode 1's
    assert m.higher_modes[0].freq_rad_s == pytest.approx(16526.0, rel=1e-3)
    assert m.higher_modes[1].freq_rad_s == pytest.approx(46273.0, rel=1e-3)
    assert m.fastest_rad_s == m.higher_modes[-1].freq_rad_s


def test_derived_static_tip_ratios_match_the_mode_shapes() -> None:
    m = modal_model(_plant(modes=5))
    terms = _tip_terms(5)
    ratios = terms[1:] / terms[0]
    assert ratios == pytest.approx([0.08843, 0.018518, 0.006756, 0.0031786], rel=1e-3)
    got = [h.static_tip_ratio for h in m.higher_modes]
    assert got == pytest.approx(list(ratios), rel=1e-7)
    assert got[0] == pytest.approx(0.088, abs=5e-4) and got[1] == pytest.approx(0.0185, abs=5e-5)
    # The modal input per volt in tip terms, b_j = phi_j(l) Mp phi_j'(l): b_2 / b_1 = 3.47.
    b_ratio = m.higher_modes[0].b_tip_m_s2_per_v / m.b_tip_m_s2_per_v
    assert b_ratio == pytest.approx(ratios[0] * (_beam_roots(2)[1] / _beam_roots(1)[0]) ** 4)
    assert b_ratio == pytest.approx(3.473, abs=1e-3)


def test_static_ratios_sum_toward_the_exact_tip_moment_deflection() -> None:
    """The exact static tip of a cantilever under a tip moment, M l^2 / (2 EI), relative
    to mode 1's share of it: 1.12262. Five modes give 1.11689 (0.51 % short, the tail
    falling as 1/beta_j^3); each added mode comes closer."""
    terms = _tip_terms(5)
    exact = 0.5 / terms[0]
    assert exact == pytest.approx(1.12262, abs=1e-5)
    m = modal_model(_plant(modes=5))
    partial = 1.0 + np.cumsum([h.static_tip_ratio for h in m.higher_modes])
    assert np.all(np.diff(partial) > 0) and np.all(partial < exact)
    assert partial[-1] == pytest.approx(1.11689, abs=1e-5)
    assert 0.004 < 1.0 - partial[-1] / exact < 0.006
    gaps = exact - partial
    assert np.all(gaps[1:] < gaps[:-1])


# -- explicit [[higher_modes]] and validation ------------------------------------------------


def test_explicit_higher_modes_are_used_and_the_rest_derived() -> None:
    cfg = build(
        ModelConfig,
        {
            "modes": 3,
            "higher_modes": [
                {"freq_rad_s": 20000.0, "damping_ratio": 0.02, "static_tip_ratio": -0.05}
            ],
        },
        "plant",
    )
    m = modal_model(cfg)
    h2, h3 = m.higher_modes
    assert (h2.source, h2.freq_rad_s, h2.damping_ratio, h2.static_tip_ratio) == (
        "higher_modes",
        20000.0,
        0.02,
        -0.05,
    )
    static1 = m.static_tip_um_per_v * 1e-6
    assert h2.b_tip_m_s2_per_v == pytest.approx(-0.05 * static1 * 20000.0**2, rel=1e-12)
    assert h3.source == "derived" and h3.freq_rad_s == pytest.approx(46273.0, rel=1e-3)
    # Listing more higher modes than modes - 1 raises the count.
    two = build(ModelConfig, {"higher_modes": [{}, {}]}, "plant")
    assert two.mode_count == 3 and len(modal_model(two).higher_modes) == 2


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"higher_modes": [{"damping_ratio": 1.5}]}, "plant.higher_modes[0].damping_ratio"),
        ({"higher_modes": [{}, {"damping_ratio": 0.0}]}, "plant.higher_modes[1].damping_ratio"),
        ({"sensor": {"moving_average_values": 3}}, "plant.sensor.moving_average_values"),
        ({"sensor": {"latency_samples": 9.0}}, "plant.sensor.latency_samples"),
        ({"modes": 6}, "plant.modes"),
        ({"higher_modes": [{}] * 5}, "plant.higher_modes"),
    ],
)
def test_bad_plant_fields_are_refused_by_name(data: dict[str, object], field: str) -> None:
    with pytest.raises(ConfigError) as err:
        build(ModelConfig, data, "plant")
    assert err.value.field == field


def test_model_json_lists_the_higher_modes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plant = tmp_path / "plant.toml"
    plant.write_text("modes = 3\n[sensor]\nlatency_samples = 2.0\nmoving_average_values = 4\n")
    assert main(["model", "--model", str(plant), "--json"]) == 0
    derived = json.loads(capsys.readouterr().out)["derived"]
    modes = derived["higher_modes"]
    assert [h["index"] for h in modes] == [2, 3] and modes[0]["source"] == "derived"
    assert modes[0]["freq_rad_s"] == pytest.approx(16526.0, rel=1e-3)
    assert derived["sensor_latency_samples"] == 2.0 and derived["moving_average_values"] == 4
    json.dumps(json_safe(modal_model(_plant(modes=5)).as_dict()), allow_nan=False)
    assert main(["model", "--model", str(plant)]) == 0
    out = capsys.readouterr().out
    assert "mode 2 (derived)" in out and "static tip ratio       +0.08843" in out
    assert "total mean age           3.5 samples" in out


# -- the beam kernel -------------------------------------------------------------------------


def test_a_held_voltage_settles_to_every_modes_static_deflection() -> None:
    """Mode 1 made linear (k1 = k2 = mu1 = 0) and well damped (xi = 0.2: settled to
    ~1e-40 in 0.1 s): 1 V held gives static1 (1 + the four ratios) = 1.11689 static1."""
    cfg = _plant(modes=5, dynamics=dataclasses.replace(LINEAR, damping_ratio=0.2))
    m = modal_model(cfg)
    tips, reported, _ = _run(cfg, np.ones(2000))
    terms = _tip_terms(5)
    expected = m.static_tip_um_per_v * 1e-6 * terms.sum() / terms[0]
    assert tips[-1] == pytest.approx(expected, rel=1e-7)
    assert tips[-1] / (m.static_tip_um_per_v * 1e-6) == pytest.approx(1.11689, abs=1e-5)
    assert reported[-1] == tips[-1]


def test_mode_2_rings_at_its_frequency_and_decays_at_its_damping() -> None:
    """Mode 2 displaced by 1 um, mode 1 at rest and no voltage: the tip is mode 2 alone."""
    tips, _, _ = _run(_plant(modes=2), np.zeros(400), high_x0=1e-6)
    # Zero crossings, linearly interpolated: half a damped period apart.
    k = np.nonzero(np.sign(tips[:-1]) != np.sign(tips[1:]))[0]
    t = (k + tips[k] / (tips[k] - tips[k + 1])) * DT
    wd = math.pi / float(np.mean(np.diff(t)))
    assert wd == pytest.approx(16526.0, rel=5e-3)
    # The samples of a damped sine obey x[k+1] = 2 r cos(th) x[k] - r^2 x[k-1] with
    # r = exp(-xi wn dt), th = wd dt (least squares over all samples).
    a = np.column_stack([tips[1:-1], tips[:-2]])
    c1, c2 = np.linalg.lstsq(a, tips[2:], rcond=None)[0]
    r = math.sqrt(-c2)
    sigma = -math.log(r) / DT
    wd = math.acos(c1 / (2 * r)) / DT
    wn = math.hypot(wd, sigma)
    assert wn == pytest.approx(16525.8, rel=1e-5)
    assert sigma / wn == pytest.approx(0.01, rel=1e-4)


def test_integer_sensor_latency_reports_the_tip_of_l_samples_before() -> None:
    tips, reported, _ = _run(
        _plant(modes=3, sensor=SensorTiming(latency_samples=2.0)), _wiggle(600)
    )
    assert np.all(tips != 0.0)
    np.testing.assert_array_equal(reported[2:], tips[:-2])
    np.testing.assert_array_equal(reported[:2], 0.0)  # before: the rest position


def test_fractional_latency_interpolates_a_sine() -> None:
    """1.5 samples behind a 2500 rad/s sine (0.125 rad per sample): the cubic through four
    samples errs by at most (0.125)^4 |s(s-1)(s-2)(s-3)|/4! = 5.7e-6 of the amplitude."""
    w = 2500.0
    k = np.arange(400)
    samples = np.sin(w * k * DT)
    reported = np.zeros_like(samples)
    _sense(samples, 1.5, 1, reported)
    err = reported[4:] - np.sin(w * (k[4:] - 1.5) * DT)
    assert np.max(np.abs(err)) < 1e-5  # well inside 1e-4 of the amplitude
    assert np.max(np.abs(err)) > 1e-7  # an interpolation, not a lookup
    _sense(samples, 2.0, 1, reported)
    np.testing.assert_array_equal(reported[2:], samples[:-2])


def test_moving_average_is_the_mean_of_the_delayed_tips() -> None:
    cfg = _plant(modes=3, sensor=SensorTiming(latency_samples=2.0, moving_average_values=4))
    tips, reported, _ = _run(cfg, _wiggle(600))
    mean = (tips[3:-2] + tips[2:-3] + tips[1:-4] + tips[:-5]) / 4.0  # tips k-2 .. k-5
    np.testing.assert_allclose(reported[5:], mean, rtol=1e-14, atol=1e-20)
    assert modal_model(cfg).total_latency_samples == 3.5


@pytest.mark.parametrize("delay", [0, 2])
def test_output_delay_holds_a_step_back_by_d_samples(delay: int) -> None:
    """A 5 V step issued at tick 10 acts over [t_{10+D}, t_{11+D}] first: the tip at the
    sample instants up to t_{10+D} is still at rest."""
    volts = np.zeros(40)
    volts[10:] = 5.0
    tips, _, _ = _run(_plant(modes=2), volts, delay=delay)
    first_moved = int(np.nonzero(tips)[0][0])  # tips[k] is the tip at t_{k+1}
    assert first_moved == 10 + delay


def test_amplifier_pole_is_a_first_order_lag_at_the_samples() -> None:
    a = 2.0 * math.pi * 5000.0
    _, _, va = _run(_plant(modes=2), np.ones(12), bandwidth_hz=5000.0)
    t = np.arange(1, 13) * DT  # va[k] is the amplifier's output at t_{k+1}
    np.testing.assert_allclose(va, 1.0 - np.exp(-a * t), rtol=0, atol=1e-12)
    _, _, ideal = _run(_plant(modes=2), np.ones(3))
    np.testing.assert_array_equal(ideal, 1.0)


def test_the_sim_backend_samples_the_same_beam() -> None:
    """The ``sim`` driver, 3 modes and a 2-sample latency, read and written slot by slot,
    reports at slot k + 1 what the offline beam reports after k periods."""
    plant_cfg = _plant(modes=3, sensor=SensorTiming(latency_samples=2.0))
    cfg: RtctlConfig = load_config(None)
    opts = SimDriverConfig(sensor=SensorConfig(resolution_nm=0.0))
    drv = SimDriver(cfg, opts, plant_cfg)
    drv.open()
    volts = _wiggle(500)
    ys = []
    for slot, v in enumerate(volts):
        y, status, _ = sim_read_position(drv.fstate, drv.istate, slot)
        assert status == DS_OK
        ys.append(y)
        assert sim_write_voltage(drv.fstate, drv.istate, slot, v) == DS_OK
    y, _, _ = sim_read_position(drv.fstate, drv.istate, len(volts))
    ys.append(y)
    _, reported, _ = _run(plant_cfg, volts)
    assert ys[0] == 0.0
    np.testing.assert_array_equal(ys[1:], reported)  # bit-identical


# -- the command line ------------------------------------------------------------------------

QUICK = ["--amplitude-um", "20", "--freq-rad-s", "2500", "--seconds", "0.05"]


def _exit(args: list[str]) -> int:
    try:
        return main(args)
    except SystemExit as exc:  # argparse's own refusal
        return int(exc.code or 0)


def test_sim_runs_with_plant_options(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", *QUICK, "--modes", "2", "--sensor-latency-samples", "0"]) == 0
    out = capsys.readouterr().out
    assert "tracking error" in out
    plant_line = next(line for line in out.splitlines() if line.startswith("plant:"))
    assert plant_line.startswith(
        "plant: the controller model with --modes 2 --sensor-latency-samples 0, 2 modes, "
        "sensor latency 0 samples, no moving average, output delay 0 samples, ideal amplifier;"
    )


@pytest.mark.parametrize(
    ("option", "value", "field"),
    [
        ("--modes", "6", "modes"),
        ("--moving-average-values", "3", "moving_average_values"),
    ],
)
def test_sim_refuses_bad_plant_options(
    option: str, value: str, field: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _exit(["sim", *QUICK, option, value]) == 2
    err = capsys.readouterr().err
    assert field in err and option in err
