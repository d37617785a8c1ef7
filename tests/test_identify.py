"""``rtctl identify`` through the paced loop on the sim backend, and its refusals.

The recovery test identifies a plant unlike the prior (every coefficient changed) with
20 nm rms of sensor noise on the paper's whole grid, through the same command line a user
types, then hands the parameter file to ``rtctl sim --model``.

Stated tolerances (measured values in ``bench/identify.py``'s output and the issue's
closing note): wn 0.5 %, xi 5 %, k1 5 %, mu1 6 %; model error mean below 1 % and max
below the paper's 7 %.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import pytest
from support import LENIENT_TOML, NO_RT
from test_ident_fit import PLANT, PLANT_CFG, PRIOR, _points

from drivers.sim import SimDriver, SimDriverConfig
from rtctl.cli import main
from rtctl.config import load_config, load_model
from rtctl.engine.engine import Engine, EngineStatus
from rtctl.errors import ConfigError, IdentificationError
from rtctl.ident.config import IdentifyConfig
from rtctl.ident.files import read_points, write_model, write_points
from rtctl.ident.run import identify
from rtctl.ident.sweep import SweepResult, sweep
from rtctl.physics.model import modal_model
from rtctl.physics.reference import Trajectory
from rtctl.schema import build


def _plant_file(tmp_path: Path) -> Path:
    path = tmp_path / "plant.toml"
    write_model(path, PLANT_CFG, ["the beam to identify"])
    return path


def _config(tmp_path: Path, extra: str = "") -> Path:
    path = tmp_path / "rtctl.toml"
    path.write_text(LENIENT_TOML + extra)
    return path


@pytest.mark.slow
def test_identify_recovers_a_plant_unlike_the_prior_and_sim_takes_its_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "ident"
    args = ["identify", "--config", str(_config(tmp_path)), "--plant", str(_plant_file(tmp_path))]
    # The default real-time setup (SCHED_FIFO as root), as on the rig: without it a busy VM
    # stalls the loop often enough to keep the off-resonance points from settling.
    # The 2580 rad/s, 3 V point jumps to 98 um: 120 um keeps that point (130 um trips).
    args += ["--noise-nm", "20", "--seed", "5", "--out-dir", str(out), "--max-response-um", "120"]
    assert main([*args, "--no-plots", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    dyn = load_model(out / "model.toml").dynamics
    truth = PLANT_CFG.dynamics
    errors = {
        k: 100 * (getattr(dyn, k) / getattr(truth, k) - 1)
        for k in ("natural_freq_rad_s", "damping_ratio", "k1_modal", "mu1_modal")
    }
    print("identify errors %:", {k: round(v, 3) for k, v in errors.items()}, doc["errors"])
    assert dyn.natural_freq_rad_s == pytest.approx(truth.natural_freq_rad_s, rel=0.005)
    assert dyn.damping_ratio == pytest.approx(truth.damping_ratio, rel=0.05)
    assert dyn.k1_modal == pytest.approx(truth.k1_modal, rel=0.05)
    assert dyn.mu1_modal == pytest.approx(truth.mu1_modal, rel=0.06)
    assert doc["errors"]["amplitude_error_mean_pct"] < 1.0
    assert doc["errors"]["amplitude_error_max_pct"] < 7.0
    # The paper's 45 and the mode-2 sweep's 11: this beam has no mode 2 (a note says so).
    assert doc["points"] == 56
    assert any("no resonance in the mode-2 sweep" in n for n in doc["notes"])
    with (out / "points.csv").open() as fh:
        assert len(list(csv.DictReader(fh))) == 56
    # The parameter file is a model: the offline simulation and the paced run take it.
    assert main(["sim", "--model", str(out / "model.toml"), "--seconds", "0.05"]) == 0


@dataclass
class _Swept:
    result: SweepResult
    status: EngineStatus  # the loop 200 ticks after the sweep returned, engine running


def _sweep(tmp_path: Path, env: dict[str, object], **icfg: object) -> _Swept:
    """sweep() on a started engine, and the loop's state after it, before the engine's
    stop writes the driver's safe value (which would hide what the sweep left)."""
    cfg = load_config(_config(tmp_path))
    driver = SimDriver(cfg, build(SimDriverConfig, env), PLANT_CFG)
    with driver:
        engine = Engine(cfg, driver, Trajectory(kind="hold"), NO_RT, mode="off", armed=False)
        engine.start()
        try:
            result = sweep(engine, cfg, build(IdentifyConfig, icfg))
            end = engine.status().tick
            assert engine.wait_for("tick", end + 200, 5.0)
            status = engine.status()
        finally:
            engine.stop()
    return _Swept(result, status)


def test_a_response_that_never_settles_is_an_error_and_the_output_goes_to_zero(
    tmp_path: Path,
) -> None:
    # A disturbance 30 rad/s from the drive beats with it (a 0.2 s period): the amplitude
    # keeps swinging, which is no steady state however long one waits.
    env = {"disturbance": {"amplitude_v": 0.2, "freq_rad_s": 2730.0}}
    grid = {"freqs_rad_s": [2700.0], "amplitudes_v": [0.4, 0.8], "settle_timeout_s": 0.6}
    swept = _sweep(tmp_path, env, mode2=False, **grid)
    assert "2700 rad/s, 0.4 V did not settle" in swept.result.stopped
    assert swept.result.points == []
    # Left off, disarmed, at 0 V (the sweep's own doing: the engine still runs).
    assert (swept.status.mode, swept.status.armed, swept.status.state) == (
        "off",
        False,
        "running",
    )
    assert swept.status.output_v == 0.0
    # Through identify(): the same, as an error, with the (empty) points file written.
    cfg = load_config(_config(tmp_path))
    driver = SimDriver(cfg, build(SimDriverConfig, env), PLANT_CFG)
    with driver, pytest.raises(IdentificationError, match=r"0 point\(s\) kept in .*points"):
        identify(
            cfg, driver, build(IdentifyConfig, {**grid, "mode2": False}), tmp_path / "ident", NO_RT
        )
    with (tmp_path / "ident" / "points.csv").open() as fh:
        assert list(csv.DictReader(fh)) == []


def test_a_response_over_the_limit_skips_the_rest_of_its_frequency_with_the_output_at_zero(
    tmp_path: Path,
) -> None:
    # At the plant's resonance 0.6 V rises to about 20 um (a first point: nothing to
    # predict it from): the first row over 12 um (the ramp's too) ramps the voltage to 0
    # and ends that frequency; the next one (2512 rad/s: 5 um) is driven.
    swept = _sweep(
        tmp_path,
        {},
        freqs_rad_s=[2700.0, 2512.0],
        amplitudes_v=[0.6],
        max_response_um=12.0,
        mode2=False,
    )
    assert swept.result.stopped == "" and swept.result.guard_hits == 1
    note = swept.result.notes[0]
    assert "exceeds identify.max_response_um = 12 um" in note
    assert "2700 rad/s" in note and "skipped 1 amplitude(s)" in note
    assert [(p.freq_rad_s, p.voltage_v) for p in swept.result.points] == [(2512.0, 0.6)]
    assert all(p.peak_um < 12.0 for p in swept.result.points)
    assert (swept.status.mode, swept.status.armed) == ("off", False)
    assert swept.status.output_v == 0.0
    assert abs(swept.status.position_um) < 12.0


def test_an_amplitude_predicted_over_the_limit_is_skipped_not_driven(tmp_path: Path) -> None:
    """0.2 V gives ~7 um at 2700 rad/s; 3 V would be ~100 um linearly: skipped, noted."""
    swept = _sweep(
        tmp_path,
        {},
        freqs_rad_s=[2700.0],
        amplitudes_v=[0.2, 3.0],
        max_response_um=50.0,
        mode2=False,
    )
    assert swept.result.stopped == ""
    assert [p.voltage_v for p in swept.result.points] == [0.2]
    assert "skipped 1 amplitude(s) from 3 V" in swept.result.notes[0]
    assert swept.result.points[0].peak_um < 12.0
    assert swept.status.output_v == 0.0


def test_the_skip_rule_sees_a_softening_jump_coming() -> None:
    """Below resonance the prior model predicts the jump that a linear extrapolation
    misses (2580 rad/s: 43.7 um at 2.5 V, 97.7 um at 3 V; linear: 52 um)."""
    from rtctl.ident.sweep import _predicted_um, predicted_sweep

    pts = predicted_sweep(PLANT, (2580.0,), (2.5, 3.0))
    prior = {(q.freq_rad_s, q.voltage_v): q.amplitude_um for q in pts}
    guess = _predicted_um(pts[0], 3.0, prior)
    assert pts[0].amplitude_um * 3.0 / 2.5 < 60.0 < 90.0 < guess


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
    # b comes from the [actuator] it was fitted with, its e31 scaled by the fitted gain
    # (the points' b is the prior's: within their noise)
    assert replace(model.actuator, e31_c_m2=PRIOR_ACTUATOR.e31_c_m2) == PRIOR_ACTUATOR
    assert model.actuator.e31_c_m2 == pytest.approx(PRIOR_ACTUATOR.e31_c_m2, rel=0.005)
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


def test_points_out_of_range_and_a_spreadsheet_bom_are_handled(tmp_path: Path) -> None:
    pts = _points(PLANT, freqs=(2637.0,), volts=(0.5, 1.0))
    path = tmp_path / "p.csv"
    write_points(path, pts)
    path.write_text("\ufeff" + path.read_text())  # as Excel saves UTF-8
    assert read_points(path) == pts
    lines = path.read_text().splitlines()
    lines[1] = "-" + lines[1].lstrip("\ufeff")
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ConfigError, match=r"p.csv:2:freq_rad_s: '-2637.0': allowed \(0, 100000\]"):
        read_points(path)


def test_a_model_that_does_not_fit_is_refused_as_such() -> None:
    """Points with a 50 us sensor delay (7.7 deg at 2700 rad/s): fitted by default; with
    the latency held at 0 the fit must say the model does not fit, not blame the grid."""
    from rtctl.ident.fit import fit_model

    pts = [replace(q, lag_rad=q.lag_rad + q.freq_rad_s * 50e-6) for q in _points(PLANT)]
    fit = fit_model(pts, PRIOR, IdentifyConfig())
    assert fit.latency_s == pytest.approx(50e-6, abs=0.5e-6)
    with pytest.raises(IdentificationError, match="the model does not fit the points"):
        fit_model(pts, PRIOR, build(IdentifyConfig, {"fit_latency": False}))


@pytest.mark.parametrize(
    ("grid", "message"),
    [
        ({"freqs_rad_s": [100.0]}, r"identify\.freqs_rad_s: element \[0\] = 100 rad/s"),
        ({"amplitudes_v": [80.0]}, r"identify\.amplitudes_v: 80 V at 2736 rad/s changes"),
    ],
)
def test_grids_the_loop_cannot_play_are_refused(
    tmp_path: Path, grid: dict[str, object], message: str
) -> None:
    cfg = load_config(_config(tmp_path, "[limits]\nslew_v_per_s = 1e5\n"))
    with pytest.raises(ConfigError, match=message):
        identify(cfg, SimDriver(cfg), build(IdentifyConfig, grid), tmp_path, NO_RT)


def test_dry_run_shows_the_grid_s_responses_and_skips_and_drives_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "ident"
    args = ["identify", "--dry-run", "--out-dir", str(out), "--max-response-um", "60"]
    assert main(args) == 0
    text = capsys.readouterr().out
    # The default beam at 2512 rad/s, 3 V: 91.7 um after the jump (harmonic balance).
    assert "    2512      3    91.67" in text and "skipped: over identify.max_response_um" in text
    assert "of 56 points driven" in text  # 45 and the 11 of the mode-2 sweep
    assert text.count("(mode-2 sweep)") == 11
    assert not out.exists()  # nothing opened, nothing written
