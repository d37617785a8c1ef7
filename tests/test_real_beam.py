"""The real_beam design (design C3, docs/controller.md): the figures of its design study on
plant R, never lost at the study grid's worst points, the design switch, and what a NaN
sample makes it forget."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rtctl.config import ModelConfig, RtctlConfig, load_config, load_model
from rtctl.kernels.closedloop import TRACE_COLUMNS, closed_loop
from rtctl.kernels.layout import (
    C_DESIGN,
    C_FIR,
    C_GDELAY,
    C_H,
    C_LAMBDA,
    C_NFIR,
    C_NHM,
    C_PHI,
    F_BAD_SAMPLE,
    O_HIST,
    O_RB,
    O_RB_INT,
    O_RB_KHAT,
    O_RB_READY,
    O_RB_YH,
    O_READY,
    O_SIZE,
)
from rtctl.kernels.tick import control_tick
from rtctl.physics.controller import gain_array
from rtctl.physics.metrics import TABLE3, error_figures
from rtctl.physics.mismatch import DECLARED, Mismatch, mismatched_plant
from rtctl.physics.model import modal_model
from rtctl.physics.reference import Trajectory, reference_array, reference_pair
from rtctl.physics.sim import DisturbanceConfig, SimConfig, simulate
from rtctl.physics.simenv import beam_array, beam_state, environment_array
from rtctl.schema import replace

# bench/robustness.py --set real_beam, 0.3 s runs, with the resonant term at the
# fundamental (docs/study/robust-controller/c4-resonant/NOTES.md; the design study's
# figures without it, docs/study/robust-controller/final.txt, were 0.15 0.09 0.27 0.71 0.63
# and 3.33 2.30 1.79 1.32 1.70).
STUDY_R_EXACT = (0.04, 0.08, 0.14, 0.38, 0.60)
STUDY_R_DECLARED = (2.46, 1.68, 1.32, 1.09, 0.95)
SECONDS = 0.3
DISTURBANCE = DisturbanceConfig(amplitude_v=0.5, freq_rad_s=1000.0)


def _controller(latency: float = 2.0, delay: int = 0, **controller: object) -> RtctlConfig:
    return load_config(
        {
            "model": {"modes": 3, "sensor": {"latency_samples": latency}},
            "controller": controller,
            "loop": {"computation_delay_samples": delay},
        }
    )


def _peak(cfg: RtctlConfig, plant: ModelConfig, amp: float, w: float, dist: bool) -> float:
    sim = SimConfig(seconds=SECONDS, disturbance=DISTURBANCE if dist else DisturbanceConfig())
    return simulate(
        cfg, Trajectory(amplitude_um=amp, freq_rad_s=w), sim, plant
    ).metrics.peak_error_pct


@pytest.fixture(scope="module")
def plant_r() -> ModelConfig:
    return load_model("examples/plant-real-beam.toml")


def test_auto_picks_real_beam_for_a_model_with_higher_modes() -> None:
    single = RtctlConfig()
    real = _controller()
    assert single.controller.design_for(single.model) == "single_mode"
    assert real.controller.design_for(real.model) == "real_beam"
    c = gain_array(real, modal_model(real.model))
    assert c[C_DESIGN] == 1.0
    assert (c[C_LAMBDA], c[C_PHI], c[C_H]) == (2000.0, 0.015, 5000.0)
    assert c[C_NHM] == 2 and c[C_NFIR] == 5 and c[C_GDELAY] == 2
    # The study's notch (zeros at the derived modes 2 and 3).
    taps = c[C_FIR : C_FIR + 5]
    assert taps == pytest.approx([0.462577, -0.001135, 0.077116, -0.001135, 0.462577], abs=2e-6)
    # A model with mode 2 only, as identification writes it: mode 3 is derived and notched
    # too (without it the loop on a real beam was unstable, radius 1.01).
    two = load_config(
        {"model": {"modes": 2, "higher_modes": [{"freq_rad_s": 16000.0, "static_tip_ratio": 0.1}]}}
    )
    c2 = gain_array(two, modal_model(two.model))
    assert c2[C_NHM] == 2 and c2[C_NFIR] == 5 and c2[C_GDELAY] == 2
    taps2 = c2[C_FIR : C_FIR + 5]
    assert taps2.sum() == pytest.approx(1.0)
    for w in (16000.0, 46272.7):  # zeros at the file's mode 2 and the derived mode 3
        z = np.exp(1j * w * 5e-5 * np.arange(5))
        assert abs(np.sum(taps2 / z)) < 1e-4
    forced = _controller(design="single_mode")
    assert gain_array(forced, modal_model(forced.model))[C_DESIGN] == 0.0


def test_single_mode_is_bit_identical_whatever_the_design_field_says() -> None:
    traj = Trajectory(amplitude_um=40.0, freq_rad_s=2700.0)
    sim = SimConfig(seconds=0.05)
    base = simulate(RtctlConfig(), traj, sim).trace
    forced = simulate(load_config({"controller": {"design": "single_mode"}}), traj, sim).trace
    assert np.array_equal(base, forced)
    # The gains single_mode reads are those of before the design switch existed.
    c = gain_array(RtctlConfig(), modal_model(RtctlConfig().model))
    assert (c[C_LAMBDA], c[C_PHI], c[C_H]) == (8000.0, 0.00375, 10000.0)


def test_real_beam_gains_are_validated() -> None:
    from rtctl.errors import ConfigError

    with pytest.raises(ConfigError, match="real_beam"):
        _controller(real_beam={"boundary_layer_mm_s": 1.0})  # K/Phi * dt > 1
    with pytest.raises(ConfigError):
        _controller(real_beam={"stiffness_bound": 0.9})
    with pytest.raises(ConfigError):
        _controller(design="two_mode")


def test_r_exact_reproduces_the_study(plant_r: ModelConfig) -> None:
    cfg = _controller()
    peaks = [_peak(cfg, plant_r, a, w, False) for a, w, _ in TABLE3]
    for got, study in zip(peaks, STUDY_R_EXACT, strict=True):
        assert got == pytest.approx(study, abs=0.03)
    assert max(peaks[:4]) < 0.5  # 60 um was 0.71 % before the resonant term


def test_r_with_the_declared_mismatch_is_within_table_3(plant_r: ModelConfig) -> None:
    cfg = _controller()
    plant = mismatched_plant(plant_r, DECLARED)
    peaks = [_peak(cfg, plant, a, w, True) for a, w, _ in TABLE3]
    for got, study, (*_, paper) in zip(peaks, STUDY_R_DECLARED, TABLE3, strict=True):
        assert got == pytest.approx(study, abs=0.1)
        assert got <= paper


def test_row_3_worst_mismatch_corner_is_within_table_3(plant_r: ModelConfig) -> None:
    # The bench grid's worst cell before the resonant term: 2.51 % against 1.8 %, of which
    # 1.17 % at the fundamental that the online stiffness did not remove (c3-limits).
    cfg = _controller()
    mm = Mismatch(k1=0.3, k2=-0.3, mu1=0.3, wn=-0.03, mpi=-0.1)
    a, w, paper = TABLE3[2]
    assert _peak(cfg, mismatched_plant(plant_r, mm), a, w, True) < paper - 0.2


@pytest.mark.parametrize(
    ("latency", "delay", "mismatch", "rows"),
    [
        # docs/study/robust-controller/grid_C3_0.txt and grid_C3_1.txt: the grid's worst.
        (3.0, 2, (1, -1, 1, -1, -1), (0, 4)),
        (2.0, 2, (1, -1, -1, -1, 1), (4,)),
    ],
)
def test_never_lost_at_the_grid_worst_points(
    latency: float, delay: int, mismatch: tuple[int, ...], rows: tuple[int, ...]
) -> None:
    cfg = _controller(latency=latency, delay=delay)
    derived = modal_model(ModelConfig(modes=3)).higher_modes
    mm = Mismatch(
        k1=0.3 * mismatch[0],
        k2=0.3 * mismatch[1],
        mu1=0.3 * mismatch[2],
        wn=0.03 * mismatch[3],
        mpi=0.1 * mismatch[4],
    )
    plant = ModelConfig(
        modes=3,
        higher_modes=(
            {
                "freq_rad_s": derived[0].freq_rad_s,
                "damping_ratio": 0.005,
                "static_tip_ratio": 2.0 * derived[0].static_tip_ratio,
            },
            {
                "freq_rad_s": derived[1].freq_rad_s,
                "damping_ratio": 0.01,
                "static_tip_ratio": derived[1].static_tip_ratio,
            },
        ),  # type: ignore[arg-type]
    )
    plant = mismatched_plant(replace(plant, {"sensor": {"latency_samples": latency}}), mm)
    for i in rows:
        a, w, _ = TABLE3[i]
        assert _peak(cfg, plant, a, w, True) < 8.0


def _segment(
    cfg: RtctlConfig, plant: ModelConfig, beam: np.ndarray, obs: np.ndarray, n: int
) -> np.ndarray:
    traj = Trajectory(amplitude_um=40.0, freq_rad_s=2700.0)
    pm = modal_model(plant)
    model = modal_model(cfg.model)
    sim = SimConfig(seconds=n * cfg.loop.dt_s)
    trace = np.zeros((n, len(TRACE_COLUMNS)))
    closed_loop(
        n,
        beam,
        pm.kernel_array(),
        beam_array(pm, cfg.loop.dt_s, sim),
        model.kernel_array(),
        gain_array(cfg, model),
        reference_pair(reference_array(traj, cfg.loop.rate_hz, "trajectory")),
        environment_array(cfg, sim, pm),
        obs,
        0,
        trace,
    )
    return trace


def test_a_nan_sample_forgets_the_sample_history_and_keeps_the_stiffness(
    plant_r: ModelConfig,
) -> None:
    cfg = _controller()
    plant = mismatched_plant(plant_r, DECLARED)
    model = modal_model(cfg.model)
    c = tuple(gain_array(cfg, model))
    m = tuple(model.kernel_array())
    refs = reference_pair(reference_array(Trajectory(), cfg.loop.rate_hz, "trajectory"))
    obs = np.zeros(O_SIZE)
    beam = beam_state(modal_model(plant), 0.0)
    _segment(cfg, plant, beam, obs, 4000)
    khat = obs[O_RB_KHAT]
    assert khat != 0.0 and abs(khat) <= 0.15  # identified (wn -3 %: about -6 % of wn^2)
    hist = obs[O_HIST:].copy()
    u, _s, _, v_hat, flags = control_tick(0.2, cfg.loop.dt_s, math.nan, 0.0, 1.0, obs, refs, c, m)
    assert (u, flags) == (0.0, F_BAD_SAMPLE) and math.isnan(v_hat)
    assert obs[O_READY] == 0.0 and obs[O_RB_READY] == 0.0 and obs[O_RB_INT] == 0.0
    assert not np.any(obs[O_RB + 1 : O_HIST])  # sample history, identifier, model states
    assert obs[O_RB_KHAT] == khat  # a property of the beam, not of the samples
    assert np.array_equal(obs[O_HIST:], hist)  # those outputs still act on the beam
    # The next good sample restarts it: the sample ring filled with it.
    y = 12e-6
    u, *_ = control_tick(0.2, cfg.loop.dt_s, y, 0.0, 0.0, obs, refs, c, m)
    assert math.isfinite(u) and obs[O_RB_READY] == 1.0
    assert np.all(obs[O_RB_YH : O_RB_YH + 5] == obs[O_RB_YH])
    # ... and the loop goes on tracking (a restart from wherever the beam is).
    trace = _segment(cfg, plant, beam, obs, 6000)
    t = trace[:, 0]
    e = error_figures(
        t, trace[:, 1] - trace[:, 4], Trajectory(amplitude_um=40.0, freq_rad_s=2700.0), 0.3
    )
    assert e.peak_pct < 3.0


def test_the_resonant_gain_is_a_config_field_and_zero_turns_the_term_off(
    plant_r: ModelConfig,
) -> None:
    """[controller.real_beam] resonant_gain_per_s reaches the gain array; at 0 the row-3
    worst corner is back above Table 3 (2.51 % before the term existed), at the default
    it is within it (the test above)."""
    from rtctl.kernels.layout import C_KRES

    cfg = _controller()
    assert gain_array(cfg, modal_model(cfg.model))[C_KRES] == 1e5
    off = replace(cfg, {"controller": {"real_beam": {"resonant_gain_per_s": 0.0}}})
    assert gain_array(off, modal_model(off.model))[C_KRES] == 0.0
    mm = Mismatch(k1=0.3, k2=-0.3, mu1=0.3, wn=-0.03, mpi=-0.1)
    a, w, paper = TABLE3[2]
    assert _peak(off, mismatched_plant(plant_r, mm), a, w, True) > paper + 0.3
