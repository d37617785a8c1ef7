"""The offline closed loop: tracking, robustness, the boundary layer and the limits."""

from __future__ import annotations

import numpy as np
import pytest

from rtctl.config import RtctlConfig
from rtctl.errors import ConfigError
from rtctl.kernels.closedloop import TRACE_COLUMNS, closed_loop
from rtctl.kernels.layout import (
    C_DELAY,
    C_DV,
    C_PHI,
    C_SIZE,
    C_VMAX,
    C_VMIN,
    F_BAD_SAMPLE,
    F_BAD_STATE,
    F_CLAMPED,
    F_SLEWED,
    O_READY,
    O_SIZE,
)
from rtctl.kernels.plant import plant_step
from rtctl.kernels.smc import limit_voltage
from rtctl.kernels.tick import control_tick, push_output
from rtctl.physics.controller import gain_array
from rtctl.physics.mismatch import DECLARED, mismatched_plant
from rtctl.physics.model import modal_model
from rtctl.physics.reference import SineComponent, Trajectory, reference_array, reference_pair
from rtctl.physics.sim import (
    DisturbanceConfig,
    SensorConfig,
    SimConfig,
    environment_array,
    simulate,
)
from rtctl.physics.simenv import beam_array, beam_state
from rtctl.schema import replace

TABLE3 = [
    (20.0, 2500.0, 5.6),
    (30.0, 2630.0, 4.3),
    (40.0, 2700.0, 1.8),
    (60.0, 2800.0, 3.1),
    (95.0, 2500.0, 4.9),
]
SIM = SimConfig(seconds=0.06)


@pytest.mark.parametrize(("amp", "w", "paper"), TABLE3)
def test_exact_model_tracks_well_under_one_percent(amp: float, w: float, paper: float) -> None:
    m = simulate(RtctlConfig(), Trajectory(amplitude_um=amp, freq_rad_s=w), SIM).metrics
    assert m.peak_error_pct < 0.2  # measured 0.03-0.06 %, sensor quantum 10 nm
    assert m.peak_velocity_error_pct < 0.5
    assert m.peak_voltage_v < 25.0


@pytest.mark.parametrize(("amp", "w", "paper"), TABLE3)
def test_declared_mismatch_is_at_or_below_the_papers_error(
    amp: float, w: float, paper: float
) -> None:
    cfg = RtctlConfig()
    sim = replace(SIM, {"disturbance": {"amplitude_v": 0.5, "freq_rad_s": 1000.0}})
    plant = mismatched_plant(cfg.model, DECLARED)
    m = simulate(cfg, Trajectory(amplitude_um=amp, freq_rad_s=w), sim, plant).metrics
    assert m.peak_error_pct <= paper
    # The limits never acted: the law asked for no more than the actuator may get.
    assert (m.clamped_samples, m.slewed_samples, m.fault_samples) == (0, 0, 0)
    assert m.peak_voltage_v < 0.5 * cfg.limits.voltage_max_v


def test_paper_gains_let_a_wn_error_through() -> None:
    """Why the defaults raise h: with h = 2,800 rad/s a 3 % wn error alone costs > 3 %."""
    paper = replace(
        RtctlConfig(),
        {
            "controller": {
                "observer_gain_rad_s": 2800.0,
                "lambda_rad_s": 4000.0,
                "boundary_layer_mm_s": 7.5,
            }
        },
    )
    plant = mismatched_plant(paper.model, replace(DECLARED, {"k1": 0, "k2": 0, "mu1": 0, "mpi": 0}))
    traj = Trajectory(amplitude_um=40.0, freq_rad_s=2700.0)
    worse = simulate(paper, traj, SIM, plant).metrics.peak_error_pct
    better = simulate(RtctlConfig(), traj, SIM, plant).metrics.peak_error_pct
    assert worse > 3.0
    assert better < worse / 3.0


def _kernel_run(
    cfg: RtctlConfig, traj: Trajectory, c_overrides: dict[int, float], ticks: int = 1200
) -> np.ndarray:
    """Run the closed_loop kernel directly with entries of its gain array overridden:
    settings that validation refuses on purpose, to show why it does."""
    model = modal_model(cfg.model)
    c = gain_array(cfg, model)
    for index, value in c_overrides.items():
        c[index] = value
    plant = modal_model(mismatched_plant(cfg.model, DECLARED))
    trace = np.zeros((ticks, len(TRACE_COLUMNS)))
    closed_loop(
        ticks,
        beam_state(plant, 0.0),
        plant.kernel_array(),
        beam_array(plant, cfg.loop.dt_s, SimConfig()),
        model.kernel_array(),
        c,
        reference_pair(reference_array(traj, cfg.loop.rate_hz)),
        environment_array(cfg, SimConfig(), plant),
        np.zeros(O_SIZE),
        0,
        trace,
    )
    return trace


def _max_step_v(phi_m_s: float | None) -> float:
    """Largest sample-to-sample voltage change in the steady state under DECLARED mismatch."""
    cfg = replace(RtctlConfig(), {"limits": {"slew_v_per_s": 1e9}})
    traj = Trajectory(amplitude_um=40.0, freq_rad_s=2700.0)
    trace = _kernel_run(cfg, traj, {} if phi_m_s is None else {C_PHI: phi_m_s})
    return float(np.max(np.abs(np.diff(trace[600:, TRACE_COLUMNS.index("u_v")]))))


def test_boundary_layer_prevents_chattering() -> None:
    """Default Phi: the voltage moves smoothly (the ideal voltage's own slope is about
    w * 6 V * dt = 0.8 V per sample). A layer 1000x thinner acts as the sign function of
    eq. (31) and switches by up to 2K/b = 16 V between samples."""
    smooth = _max_step_v(None)
    sign_like = _max_step_v(3.75e-6)
    assert smooth < 2.0
    assert sign_like > 8.0


def test_voltage_and_slew_limits_always_hold() -> None:
    cfg = replace(
        RtctlConfig(),
        {"limits": {"voltage_min_v": -3.0, "voltage_max_v": 3.0, "slew_v_per_s": 10000.0}},
    )
    traj = Trajectory(amplitude_um=95.0, freq_rad_s=2500.0)  # needs ~7 V: it must saturate
    r = simulate(cfg, traj, SimConfig(seconds=0.06, sensor=SensorConfig(noise_nm_rms=30.0)))
    u = r.column("u_v")
    assert np.max(u) <= 3.0 and np.min(u) >= -3.0
    assert np.max(u) == pytest.approx(3.0)  # it did saturate
    assert r.metrics.clamped_samples > 100 and r.metrics.slewed_samples > 0
    assert np.max(np.abs(np.diff(u))) <= 10000.0 * 5e-5 + 1e-12
    assert r.metrics.peak_error_pct > 10.0  # and could not track: the limit won


def test_limit_voltage_never_passes_nan_or_out_of_range() -> None:
    c = np.zeros(C_SIZE)
    c[C_VMIN], c[C_VMAX], c[C_DV] = -5.0, 5.0, 1.0
    assert limit_voltage(np.nan, 2.0, c) == (2.0, 0)
    assert limit_voltage(np.inf, 2.0, c) == (3.0, F_SLEWED)
    assert limit_voltage(-np.inf, -4.5, c) == (-5.0, F_SLEWED | F_CLAMPED)
    assert limit_voltage(100.0, 4.9, c) == (5.0, F_SLEWED | F_CLAMPED)
    assert limit_voltage(0.3, 0.0, c) == (0.3, 0)


def _tick_loop(inject: dict[int, tuple[float, float]], ticks: int = 600) -> list[tuple]:
    """control_tick against the plant in a Python loop; ``inject`` maps a tick to a
    (sample, applied voltage) pair to feed instead of the true ones."""
    cfg = RtctlConfig()
    model = modal_model(cfg.model)
    m, c = model.kernel_array(), gain_array(cfg, model)
    ref = reference_pair(
        reference_array(Trajectory(kind="hold", offset_um=30.0, ramp_s=0.001), 20000.0)
    )
    obs, state = np.zeros(O_SIZE), np.array([30e-6, 0.0])
    out, u_prev = [], 0.0
    for k in range(ticks):
        y, applied = inject.get(k, (state[0], u_prev))
        row = control_tick(k * 5e-5, 5e-5, y, applied, u_prev, obs, ref, c, m)
        out.append((*row, obs[O_READY]))
        u_prev = row[0]
        plant_step(state, u_prev, 5e-5, 4, m)
    return out


def test_a_non_finite_sample_gives_zero_volts_and_a_clean_restart() -> None:
    rows = _tick_loop({300: (np.nan, 0.0)})
    u_before = rows[299][0]
    assert abs(u_before) > 10.0  # holding 30 um takes ~22 V
    volts, _, _, v_hat, flags, ready = rows[300]
    assert (volts, flags, ready) == (0.0, F_BAD_SAMPLE, 0.0)  # safe at once, observer reset
    assert np.isnan(v_hat)
    # The next good sample is used at once; the output climbs back under the slew limit.
    assert rows[301][4] == F_SLEWED and rows[301][0] == pytest.approx(20.0)
    assert all(np.isfinite(r[0]) for r in rows)
    # Back on the hold within 10 ms: the observer restarted from the next good sample.
    assert rows[-1][0] == pytest.approx(u_before, rel=0.02)


def test_a_non_finite_state_gives_zero_volts() -> None:
    rows = _tick_loop({300: (30e-6, np.inf)})  # an infinite voltage poisons the observer
    assert rows[300][0] == 0.0
    assert rows[300][4] == F_BAD_STATE
    assert rows[300][5] == 0.0  # reset
    assert rows[-1][0] == pytest.approx(rows[299][0], rel=0.02)


def test_one_sample_delay_is_modelled_and_compensated() -> None:
    traj = Trajectory(amplitude_um=20.0, freq_rad_s=2500.0)
    cfg1 = replace(RtctlConfig(), {"loop": {"computation_delay_samples": 1}})
    r0 = simulate(RtctlConfig(), traj, SIM)
    r1 = simulate(cfg1, traj, SIM)
    applied, u = r1.column("applied_v"), r1.column("u_v")
    np.testing.assert_array_equal(applied[1:], u[:-1])  # the plant gets last sample's output
    np.testing.assert_array_equal(r0.column("applied_v"), r0.column("u_v"))
    assert r1.metrics.peak_error_pct < 0.2  # the predictor removes the delay's cost

    # Under mismatch, without the predictor (the law unaware of the delay) it is worse.
    def peak_pct(trace: np.ndarray) -> float:
        x, xd = trace[600:, TRACE_COLUMNS.index("x_m")], trace[600:, TRACE_COLUMNS.index("xd_m")]
        return float(np.max(np.abs(x - xd))) / 20e-6 * 100

    with_predictor = peak_pct(_kernel_run(cfg1, traj, {}))
    without = peak_pct(_kernel_run(cfg1, traj, {C_DELAY: 0.0}))
    assert with_predictor < 3.0
    assert without > 1.5 * with_predictor


@pytest.mark.parametrize(
    ("latency", "delay"), [(2.0, 0), (1.5, 0), (0.0, 2), (0.0, 3), (2.0, 1), (2.5, 2)]
)
def test_sensor_latency_and_output_delay_are_compensated_by_the_predictor(
    latency: float, delay: int
) -> None:
    """The plant reports each value `latency` samples late and applies each output `delay`
    samples late; a controller whose model declares the latency (and whose loop declares
    the delay) tracks as if neither were there. Told nothing about the latency, the same
    loop is 10-30 % off: the phase lag w L dt alone is 0.125 L at 2500 rad/s."""
    traj = Trajectory(amplitude_um=20.0, freq_rad_s=2500.0)
    told = replace(
        RtctlConfig(),
        {
            "loop": {"computation_delay_samples": delay},
            "model": {"sensor": {"latency_samples": latency}},
        },
    )
    plant = replace(RtctlConfig().model, {"sensor": {"latency_samples": latency}})
    r = simulate(told, traj, SIM, plant)
    assert r.metrics.peak_error_pct < 0.15
    applied, u = r.column("applied_v"), r.column("u_v")
    if delay:
        np.testing.assert_array_equal(applied[delay:], u[:-delay])
    if latency >= 1.0:
        untold = replace(told, {"model": {"sensor": {"latency_samples": 0.0}}})
        assert simulate(untold, traj, SIM, plant).metrics.peak_error_pct > 10.0


def _after_gap(latency: float, gap: int) -> tuple[float, int]:
    """The tick's output after ``gap`` skipped slots, tracking 20 um at 2500 rad/s with a
    sensor ``latency`` samples late that the controller compensates."""
    cfg = replace(RtctlConfig(), {"model": {"sensor": {"latency_samples": latency}}})
    model = modal_model(cfg.model)
    m, c = model.kernel_array(), gain_array(cfg, model)
    ref = reference_pair(reference_array(Trajectory(amplitude_um=20.0), 20000.0))
    obs, state = np.zeros(O_SIZE), np.array([0.0, 0.0])
    past = [0.0] * (int(latency) + 1)  # the sensor reports the oldest
    u = 0.0
    for k in range(600):
        u, _, _, _, _ = control_tick(k * 5e-5, 5e-5, past[0], u, u, obs, ref, c, m)
        push_output(obs, u)
        plant_step(state, u, 5e-5, 4, m)
        past = [*past[1:], state[0]]
    for _ in range(gap):  # skipped slots: the output held, and recorded per slot
        plant_step(state, u, 5e-5, 4, m)
        past = [*past[1:], state[0]]
        push_output(obs, u)
    t = (600 + gap) * 5e-5
    u_after, _, _, _, flags = control_tick(t, (gap + 1) * 5e-5, past[0], u, u, obs, ref, c, m)
    return u_after, flags


@pytest.mark.parametrize("gap", [1, 3, 7])
def test_the_latency_predictor_steps_by_the_sample_period_after_a_gap(gap: int) -> None:
    """After skipped slots the paced loop passes the elapsed time as dt; the predictor must
    still propagate over L + D sample periods, not L + D elapsed gaps. It did, and RK4
    steps of 0.4 ms on a 2.6 krad/s beam put the tick 9 V away from what the same loop
    without latency outputs after the same gap (19.6 V against 10.7 V at gap 7; tripped
    the paced loop as a non-finite state after longer gaps). Gap 7 failed before the fix."""
    reference, _ = _after_gap(0.0, gap)
    compensated, flags = _after_gap(2.0, gap)
    assert flags & (F_BAD_STATE | F_BAD_SAMPLE) == 0
    assert abs(compensated - reference) < 1.0  # 0.3 V, 0.9 V, 0.1 V measured


def test_multisine_step_and_hold_track() -> None:
    cfg = RtctlConfig()
    multi = Trajectory(
        kind="multisine",
        components=(SineComponent(20.0, 2500.0, 0.0), SineComponent(10.0, 2700.0, 1.0)),
    )
    assert simulate(cfg, multi, SIM).metrics.peak_error_pct < 0.5
    step = Trajectory(kind="step", offset_um=0.0, target_um=30.0, ramp_s=0.005)
    m = simulate(cfg, step, SimConfig(seconds=0.03)).metrics
    assert m.peak_error_pct < 0.5
    hold = Trajectory(kind="hold", offset_um=10.0)
    r = simulate(cfg, hold, SimConfig(seconds=0.02, disturbance=DisturbanceConfig(amplitude_v=0.5)))
    # 0.5 V of disturbance moves the open-loop tip by ~0.7 um; closed loop holds 0.2 um.
    assert np.max(np.abs(r.column("x_m")[-100:] - 10e-6)) < 0.2e-6


def test_a_run_too_short_for_a_steady_state_is_refused_before_running() -> None:
    with pytest.raises(ConfigError) as info:
        simulate(RtctlConfig(), Trajectory(), SimConfig(seconds=0.02))
    assert info.value.field == "sim.seconds"


def test_noise_is_seeded_and_reproducible() -> None:
    sim = SimConfig(seconds=0.05, sensor=SensorConfig(noise_nm_rms=20.0), seed=7)
    a = simulate(RtctlConfig(), Trajectory(), sim).trace
    b = simulate(RtctlConfig(), Trajectory(), sim).trace
    c = simulate(RtctlConfig(), Trajectory(), replace(sim, {"seed": 8})).trace
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
