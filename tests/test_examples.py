"""The shipped example files load, and say what they claim to say."""

from __future__ import annotations

from pathlib import Path

from rtctl.cli import main
from rtctl.config import RtctlConfig, load_config, load_model
from rtctl.physics.mismatch import DECLARED, mismatched_plant

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_full_example_is_exactly_the_defaults() -> None:
    assert load_config(EXAMPLES / "rtctl.toml") == RtctlConfig()


def test_paper_gains_example() -> None:
    c = load_config(EXAMPLES / "paper-gains.toml").controller
    assert (c.switching_gain_mm_s2, c.observer_gain_rad_s) == (75000.0, 2800.0)


def test_plant_example_is_the_declared_mismatch() -> None:
    expected = mismatched_plant(RtctlConfig().model, DECLARED)
    got = load_model(EXAMPLES / "plant-mismatch.toml")
    for section in ("actuator", "dynamics"):
        for name, value in vars(getattr(expected, section)).items():
            assert abs(getattr(getattr(got, section), name) - value) <= 1e-9 * abs(value), name


def test_scenario_example_runs() -> None:
    assert (
        main(["sim", "--scenario", str(EXAMPLES / "scenario-40um.toml"), "--seconds", "0.05"]) == 0
    )


def test_service_example_starts_tracking_armed() -> None:
    cfg = load_config(EXAMPLES / "sim-service.toml")
    assert (cfg.service.start_mode, cfg.service.start_armed) == ("closed_loop", True)
    assert cfg.trajectory.amplitude_um == 20.0 and cfg.driver.backend == "sim"


def test_rig_examples_load_and_pass_the_rig_checks() -> None:
    single = load_config(EXAMPLES / "rig-pci1710.toml")
    assert (single.driver.options("rig").daq.board, single.driver.options("rig").daq.io) == (
        "pci1710",
        "single",
    )
    assert single.loop.computation_delay_samples == 1
    ether = load_config(EXAMPLES / "rig-ethernet.toml")
    assert ether.driver.options("rig").laser.source == "ethernet"
    assert ether.driver.options("rig").daq.ao_range_v == (-10.0, 10.0)
