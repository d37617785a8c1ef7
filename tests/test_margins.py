"""rtctl.physics.margins against closed-loop simulation: what it predicts unstable diverges, and
what it gives a delay margin tolerates that much unmodelled latency and no more."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rtctl.cli import main
from rtctl.config import RtctlConfig
from rtctl.errors import SimulationError
from rtctl.physics.margins import loop_margins
from rtctl.physics.reference import Trajectory
from rtctl.physics.sim import SimConfig, simulate
from rtctl.schema import replace

TRAJ = Trajectory(amplitude_um=40.0, freq_rad_s=2700.0)


def _steady_volts(cfg: RtctlConfig, plant: object) -> float:
    """The steady state's peak voltage; inf when the beam diverged. Tracking 40 um at
    2700 rad/s takes 3.1 V; an unstable loop oscillates at its crossover until the
    boundary layer's saturation bounds it, at several times that."""
    try:
        m = simulate(cfg, TRAJ, SimConfig(seconds=0.1), plant).metrics  # type: ignore[arg-type]
    except SimulationError:
        return float("inf")
    return m.peak_voltage_steady_v


@pytest.fixture(scope="module")
def nominal() -> object:
    return loop_margins(RtctlConfig(), TRAJ, points=2)


def test_the_default_loop_has_one_and_a_half_samples_of_delay_margin(nominal: object) -> None:
    m = nominal
    assert m.stable and m.spectral_radius < 0.75  # type: ignore[attr-defined]
    # h = 10000, lambda = 8000, K/Phi = 20000: crossover ~12.5 krad/s with ~54 degrees.
    assert m.delay_margin_samples == pytest.approx(1.5, abs=0.1)  # type: ignore[attr-defined]
    assert m.phase_margin_deg == pytest.approx(53.5, abs=3.0)  # type: ignore[attr-defined]


@pytest.mark.parametrize(("latency", "lost"), [(1.0, False), (1.4, False), (1.6, True)])
def test_unmodelled_latency_inside_the_delay_margin_is_tolerated_beyond_it_lost(
    nominal: object, latency: float, lost: bool
) -> None:
    """The plant's sensor reports `latency` samples late and the controller does not know:
    stable below the predicted 1.5-sample margin, oscillating above it."""
    cfg = RtctlConfig()
    plant = replace(cfg.model, {"sensor": {"latency_samples": latency}})
    m = loop_margins(cfg, TRAJ, plant, points=2)
    margin = nominal.delay_margin_samples  # type: ignore[attr-defined]
    assert m.stable == bool(latency < margin)
    if not lost:  # the margin left is the nominal one less the latency added
        assert m.delay_margin_samples == pytest.approx(margin - latency, abs=0.05)
    volts = _steady_volts(cfg, plant)
    if lost:
        assert volts > 8.0
    else:
        assert volts < 3.5


def test_a_second_mode_the_default_gains_cannot_take_is_predicted_and_diverges() -> None:
    cfg = RtctlConfig()
    plant = replace(cfg.model, {"modes": 2})
    m = loop_margins(cfg, TRAJ, plant, points=2)
    assert not m.stable and m.spectral_radius > 1.1
    assert _steady_volts(cfg, plant) > 8.0


def test_the_cli_prints_json_and_exits_1_on_an_unstable_loop(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert (
        main(["margins", "--amplitude-um", "40", "--freq-rad-s", "2700", "--points", "2", "--json"])
        == 0
    )
    doc = json.loads(capsys.readouterr().out)
    assert doc["stable"] is True and doc["delay_margin_samples"] == pytest.approx(1.5, abs=0.1)
    assert len(doc["points"]) == 2
    assert main(["margins", "--modes", "2", "--points", "2"]) == 1
    assert "UNSTABLE" in capsys.readouterr().out
    assert np.isfinite(doc["peak_sensitivity"])


def test_loading_a_thin_margin_configuration_warns() -> None:
    """What rtctl sim prints and rtctl serve logs at load: nothing on the default loop;
    a warning naming the instability for the single-mode design on a model that declares
    the real beam's mode 2, and
    the sub-sample delay margin for an unmodelled 1.2-sample latency."""
    from rtctl.physics.margins import margin_warning

    cfg = RtctlConfig()
    assert margin_warning(cfg, TRAJ, None) is None
    real = replace(cfg, {"model": {"modes": 2}, "controller": {"design": "single_mode"}})
    assert "predicted unstable" in (margin_warning(real, TRAJ, None) or "")
    late = replace(cfg.model, {"sensor": {"latency_samples": 1.2}})
    assert "delay margin is 0.3" in (margin_warning(cfg, TRAJ, late) or "")
    assert margin_warning(cfg, Trajectory(kind="hold", offset_um=10.0), late) is None
