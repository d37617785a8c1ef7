"""``rtctl identify`` through the paced loop on the sim backend, and its refusals.

The recovery test identifies a plant unlike the prior (every coefficient changed) with
20 nm rms of sensor noise on the paper's whole grid, through the same command line a user
types, then hands the parameter file to ``rtctl sim --model``.

Stated tolerances (measured values in ``bench/identify.py``'s output and the issue's
closing note): wn 0.5 %, xi 5 %, k1 5 %, mu1 8 %; model error mean below 1 % and max
below the paper's 7 %.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from test_ident_fit import PLANT, PLANT_CFG, PRIOR, _points

from drivers.sim import F_V_NOW, SimDriver, SimDriverConfig
from rtctl.cli import main
from rtctl.config import load_config, load_model
from rtctl.errors import ConfigError, IdentificationError
from rtctl.ident.config import IdentifyConfig
from rtctl.ident.files import read_points, write_model, write_points
from rtctl.ident.run import identify
from rtctl.model import modal_model
from rtctl.realtime import RealtimeConfig
from rtctl.schema import build

LENIENT = "[loop]\ntrip_consecutive_misses = 0\nmax_miss_fraction = 1.0\n"
NO_RT = RealtimeConfig(sched_fifo=False, lock_memory=False, cpu_dma_latency=False)


def _plant_file(tmp_path: Path) -> Path:
    path = tmp_path / "plant.toml"
    write_model(path, PLANT_CFG, ["the beam to identify"])
    return path


def _config(tmp_path: Path, extra: str = "") -> Path:
    path = tmp_path / "rtctl.toml"
    path.write_text(LENIENT + extra)
    return path


@pytest.mark.slow
def test_identify_recovers_a_plant_unlike_the_prior_and_sim_takes_its_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "ident"
    args = ["identify", "--config", str(_config(tmp_path)), "--plant", str(_plant_file(tmp_path))]
    # The default real-time setup (SCHED_FIFO as root), as on the rig: without it a busy VM
    # stalls the loop often enough to keep the off-resonance points from settling.
    args += ["--noise-nm", "20", "--seed", "5", "--out-dir", str(out)]
    assert main([*args, "--no-plots", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    dyn = load_model(out / "model.toml").dynamics
    truth = PLANT_CFG.dynamics
    assert dyn.natural_freq_rad_s == pytest.approx(truth.natural_freq_rad_s, rel=0.005)
    assert dyn.damping_ratio == pytest.approx(truth.damping_ratio, rel=0.05)
    assert dyn.k1_modal == pytest.approx(truth.k1_modal, rel=0.05)
    assert dyn.mu1_modal == pytest.approx(truth.mu1_modal, rel=0.08)
    assert doc["errors"]["amplitude_error_mean_pct"] < 1.0
    assert doc["errors"]["amplitude_error_max_pct"] < 7.0
    assert doc["points"] == 45
    with (out / "points.csv").open() as fh:
        assert len(list(csv.DictReader(fh))) == 45
    # The parameter file is a model: the offline simulation and the paced run take it.
    assert main(["sim", "--model", str(out / "model.toml"), "--seconds", "0.05"]) == 0


def _identify(tmp_path: Path, **icfg: object) -> tuple[SimDriver, Path]:
    cfg = load_config(_config(tmp_path))
    driver = SimDriver(cfg, build(SimDriverConfig, {"sensor": {"noise_nm_rms": 20.0}}), PLANT_CFG)
    out = tmp_path / "ident"
    with driver:
        identify(cfg, driver, build(IdentifyConfig, icfg), out, NO_RT)
    return driver, out


def test_a_response_that_never_settles_is_an_error_and_its_point_is_not_kept(
    tmp_path: Path,
) -> None:
    # A disturbance 30 rad/s from the drive beats with it (a 0.2 s period): the amplitude
    # keeps swinging, which is no steady state however long one waits.
    cfg = load_config(_config(tmp_path))
    env = {"disturbance": {"amplitude_v": 0.2, "freq_rad_s": 2730.0}}
    driver = SimDriver(cfg, build(SimDriverConfig, env), PLANT_CFG)
    icfg = build(
        IdentifyConfig,
        {"freqs_rad_s": [2700.0], "amplitudes_v": [0.4, 0.8], "settle_timeout_s": 0.6},
    )
    with driver, pytest.raises(IdentificationError, match=r"2700 rad/s, 0.4 V did not settle"):
        identify(cfg, driver, icfg, tmp_path / "ident", NO_RT)
    with (tmp_path / "ident" / "points.csv").open() as fh:
        assert list(csv.DictReader(fh)) == []
    assert driver.fstate[F_V_NOW] == 0.0  # the sweep left the output at 0 V


def test_a_response_over_the_limit_stops_the_sweep_with_the_output_at_zero(
    tmp_path: Path,
) -> None:
    cfg = load_config(_config(tmp_path))
    driver = SimDriver(cfg, SimDriverConfig(), PLANT_CFG)
    # 0.6 V at the plant's resonance rises to about 20 um: the first window over 12 um
    # ends the sweep.
    icfg = build(
        IdentifyConfig,
        {"freqs_rad_s": [2700.0], "amplitudes_v": [0.6], "max_response_um": 12.0},
    )
    with driver, pytest.raises(IdentificationError, match=r"exceeds identify\.max_response_um"):
        identify(cfg, driver, icfg, tmp_path / "ident", NO_RT)
    assert driver.fstate[F_V_NOW] == 0.0  # the voltage acting on the beam


def test_a_skipped_amplitude_is_reported_not_driven(tmp_path: Path) -> None:
    """0.2 V gives ~7 um at 2700 rad/s; 3 V would be ~100 um linearly: skipped, noted."""
    cfg = load_config(_config(tmp_path))
    driver = SimDriver(cfg, SimDriverConfig(), PLANT_CFG)
    icfg = build(
        IdentifyConfig,
        {"freqs_rad_s": [2700.0], "amplitudes_v": [0.2, 3.0], "max_response_um": 50.0},
    )
    from rtctl.engine import Engine
    from rtctl.ident.sweep import sweep
    from rtctl.reference import Trajectory

    with driver:
        engine = Engine(cfg, driver, Trajectory(kind="hold"), NO_RT, mode="off", armed=False)
        engine.start()
        try:
            result = sweep(engine, cfg, icfg)
            peak_after = float(np.max(np.abs(engine.ring.drain()[:, 3]))) * 1e6
        finally:
            engine.stop()
    assert result.stopped == ""
    assert [p.voltage_v for p in result.points] == [0.2]
    assert result.stopped == ""
    assert "skipped 1 amplitude(s) from 3 V" in result.notes[0]
    assert result.points[0].peak_um < 12.0
    assert peak_after < 12.0


def test_amplitudes_beyond_the_voltage_limits_are_refused_before_anything_moves(
    tmp_path: Path,
) -> None:
    cfg = load_config(_config(tmp_path))
    driver = SimDriver(cfg, SimDriverConfig(), PLANT_CFG)
    icfg = build(IdentifyConfig, {"amplitudes_v": [1.0, 120.0]})
    with pytest.raises(ConfigError, match=r"identify.amplitudes_v: element \[1\] = 120 V"):
        identify(cfg, driver, icfg, tmp_path / "ident", NO_RT)
    assert not driver.is_open


def test_max_response_beyond_the_position_limit_is_refused(tmp_path: Path) -> None:
    cfg = load_config(_config(tmp_path))
    with pytest.raises(ConfigError, match=r"identify\.max_response_um: 200 um"):
        identify(
            cfg, SimDriver(cfg), build(IdentifyConfig, {"max_response_um": 200.0}), tmp_path, NO_RT
        )


def test_fit_only_refits_saved_points_and_writes_a_loadable_model(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    points = tmp_path / "points.csv"
    write_points(points, _points(PLANT, noise=0.002, seed=4))
    out = tmp_path / "refit"
    assert main(["identify", "--fit-only", str(points), "--out-dir", str(out), "--no-plots"]) == 0
    text = capsys.readouterr().out
    assert "model error: amplitude mean" in text and "paper: 5.5 %, 7.0 %" in text
    model = load_model(out / "model.toml")
    assert model.actuator == PRIOR_ACTUATOR  # b comes from the [actuator] it was fitted with
    assert model.dynamics.k1_modal == pytest.approx(PLANT_CFG.dynamics.k1_modal, rel=0.02)
    report = json.loads((out / "report.json").read_text())
    assert report["points"] == 45 and not report["k2_held"]
    assert (out / "model.toml").read_text().startswith("# Identified by `rtctl identify`")


PRIOR_ACTUATOR = load_config(None).model.actuator


def test_points_round_trip_and_a_bad_cell_names_its_line(tmp_path: Path) -> None:
    pts = _points(PLANT, freqs=(2637.0,), volts=(0.5, 1.0))
    path = tmp_path / "p.csv"
    write_points(path, pts)
    assert read_points(path) == pts
    text = path.read_text().splitlines()
    text[2] = text[2].replace(text[2].split(",")[3], "abc", 1)
    path.write_text("\n".join(text) + "\n")
    with pytest.raises(ConfigError, match=r"p.csv:3:amplitude_um: 'abc' is not a number"):
        read_points(path)


def test_bad_grid_options_name_the_field(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["identify", "--freqs", "2512,abc", "--no-plots"]) == 2
    assert "identify.freqs_rad_s (--freqs)" in capsys.readouterr().err
    assert main(["identify", "--amplitudes", "0.5,0.5"]) == 2
    assert "amplitudes must be distinct" in capsys.readouterr().err


def test_the_fitted_model_converts_to_modal_units_exactly() -> None:
    from rtctl.ident.files import fitted_model
    from rtctl.ident.fit import fit_model

    fit = fit_model(_points(PLANT), PRIOR, IdentifyConfig())
    model = modal_model(fitted_model(PRIOR_CFG, fit))
    assert model.k1_tip_per_s2_m2 == pytest.approx(fit.params.k1_per_s2_m2, rel=1e-12)
    assert model.mu1_tip_per_s_m2 == pytest.approx(fit.params.mu1_per_s_m2, rel=1e-12)
    assert model.k2_tip_per_s2_m4 == pytest.approx(fit.params.k2_per_s2_m4, rel=1e-12)
    assert model.mu_per_s == pytest.approx(fit.params.mu_per_s, rel=1e-12)
    assert math.isclose(model.wn_rad_s, PLANT.wn_rad_s, rel_tol=1e-6)


PRIOR_CFG = load_config(None).model
assert modal_model(PRIOR_CFG) == PRIOR
