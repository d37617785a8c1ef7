"""Faults from the command line (``rtctl run --driver sim --fault ...``) and the true peak
of the simulated beam: spec parsing and its errors, the peaks in the run's JSON and text.

The paced runs share one process (the loop compiles once) and last 0.2-0.3 s each; the
overrun and late-density trips are off in them (a VM stall must not end a run before its
fault).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.sim import FAULT_KINDS, FaultSpec, SimDriver, SimDriverConfig, parse_fault
from drivers.sim import sim_read_position as read
from drivers.sim import sim_write_voltage as write
from rtctl.cli import main
from rtctl.config import RtctlConfig
from rtctl.errors import ConfigError

ALLOWED = "allowed: dropout, error_value, nan, stuck, write_fail, stall"


# -- the spec ----------------------------------------------------------------------------
def test_a_spec_parses_into_its_parts_and_back() -> None:
    assert parse_fault("nan:4000:1") == FaultSpec("nan", 4000, 1, 0.0)
    assert parse_fault(" stall : 10 : 20 : 1000 ") == FaultSpec("stall", 10, 20, 1000.0)
    assert str(parse_fault("stall:10:20:450")) == "stall:10:20:450"
    assert str(parse_fault("stuck:0:5")) == "stuck:0:5"
    assert {parse_fault(f"{k}:1:1" + (":5" if k == "stall" else "")).kind for k in FAULT_KINDS} == (
        set(FAULT_KINDS)
    )


@pytest.mark.parametrize(
    ("spec", "field", "words"),
    [
        ("nan:1", "fault", ["'nan:1'", "expected KIND:AT_TICK:LENGTH[:VALUE]"]),
        ("nan:1:2:3:4", "fault", ["expected KIND:AT_TICK:LENGTH[:VALUE]"]),
        ("melt:1:1", "fault.kind", ["'melt'", ALLOWED]),
        ("nan:x:1", "fault.at_tick", ["'x'", "expected an integer"]),
        ("nan:-1:1", "fault.at_tick", ["-1", "expected an integer >= 0"]),
        ("nan:1:0", "fault.length", ["0", "expected an integer >= 1"]),
        ("nan:1:1.5", "fault.length", ["'1.5'", "expected an integer"]),
        ("stall:1:1", "fault.value_us", ["a stall needs VALUE", "(0, 1e+06]"]),
        ("stall:1:1:2e6", "fault.value_us", ["2000000.0", "(0, 1e+06]"]),
        ("stall:1:1:nan", "fault.value_us", ["must be finite"]),
        ("stall:1:1:abc", "fault.value_us", ["'abc'", "microseconds"]),
        ("nan:1:1:5", "fault.value_us", ["VALUE applies to stall only, not to nan"]),
    ],
)
def test_bad_specs_name_the_part_and_what_is_allowed(
    spec: str, field: str, words: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(ConfigError) as err:
        parse_fault(spec)
    assert err.value.field == field
    assert main(["run", "--driver", "sim", "--seconds", "0.1", "--fault", spec]) == 2
    message = capsys.readouterr().err
    assert message.startswith(f"rtctl: invalid {field} (--fault): ")
    for word in words:
        assert word in message


@pytest.mark.parametrize(
    ("argv", "field", "words"),
    [
        (["--fault", "nan:2000:1"], "fault.at_tick", ["2000", "the run has 2000 ticks"]),
        (
            ["--fault", "nan:10:1", "--fault", "nan:20:1"],
            "fault.kind",
            ["'nan' given 2 times", "one fault per kind"],
        ),
        (["--driver", "rig", "--fault", "nan:1:1"], "fault", ["only the sim driver", "'rig'"]),
    ],
)
def test_faults_the_run_cannot_hold_are_refused(
    argv: list[str], field: str, words: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    driver = [] if "--driver" in argv else ["--driver", "sim"]
    assert main(["run", *driver, "--seconds", "0.1", *argv]) == 2
    message = capsys.readouterr().err
    assert message.startswith(f"rtctl: invalid {field} (--fault): ")
    for word in words:
        assert word in message


# -- the true peak in the driver ---------------------------------------------------------
def _stepped(every: int, slots: int = 400, volts: float = 10.0) -> tuple[SimDriver, list[float]]:
    """A beam from rest under a constant ``volts``, read every ``every`` slots; returns
    the driver and the true position at each read."""
    drv = SimDriver(RtctlConfig(), SimDriverConfig())
    drv.open()
    write(drv.fstate, drv.istate, 0, volts)
    seen = []
    for slot in range(0, slots + 1, every):
        read(drv.fstate, drv.istate, slot)
        seen.append(drv.position_m)
    return drv, seen


def test_the_true_peak_covers_every_substep_not_only_the_reads() -> None:
    dense, at_slots = _stepped(1)
    sparse, at_reads = _stepped(200)  # three reads: slots 0, 200 and 400
    # The integration is the same whatever the reads: so is its peak, to the last bit.
    assert sparse.true_peak_m == dense.true_peak_m
    assert dense.position_m == sparse.position_m
    # A step to 10 V overshoots the static 13.35 um: the peak between samples is seen.
    assert 20e-6 < dense.true_peak_m < 27e-6
    assert dense.true_peak_m >= max(np.abs(at_slots))
    assert dense.true_peak_m - max(np.abs(at_slots)) < 0.01e-6  # slots 50 us apart
    assert max(np.abs(at_reads)) < 0.8 * sparse.true_peak_m
    assert dense.true_peak_v == sparse.true_peak_v == 10.0


def test_reset_and_mark_split_the_peak() -> None:
    drv, _ = _stepped(1, slots=100)
    peak = drv.true_peak_m
    drv.reset_true_peak()
    assert drv.true_peak_m == abs(drv.position_m) and drv.true_peak_v == 0.0
    drv.mark_peak(150)  # reads so far: 101 (slots 0..100); the mark is 49 reads ahead
    write(drv.fstate, drv.istate, 100, 0.0)
    for slot in range(101, 400):
        read(drv.fstate, drv.istate, slot)
    assert max(drv.peak_before_m, drv.peak_after_m) == drv.true_peak_m
    assert drv.peak_before_m >= abs(drv.position_m) or drv.peak_after_m > 0.0
    assert drv.true_peak_m <= peak  # the beam rings down from its step
    assert drv.true_peak_v == 0.0  # nothing but 0 V acted since the reset


# -- paced runs through the CLI (one process, one compile) -------------------------------
@pytest.fixture(scope="module")
def lenient(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("cfg") / "lenient.toml"
    path.write_text(
        "[loop]\ntrip_consecutive_misses = 0\nmax_miss_fraction = 1.0\nmax_late_fraction = 1.0\n"
    )
    return path


def _run_json(
    capsys: pytest.CaptureFixture[str], lenient: Path, *extra: str
) -> tuple[int, dict[str, Any]]:
    argv = ["run", "--driver", "sim", "--config", str(lenient), "--no-realtime", "--json"]
    code = main([*argv, *extra])
    return code, json.loads(capsys.readouterr().out)


def test_paced_runs_report_faults_and_true_peaks(
    capsys: pytest.CaptureFixture[str], lenient: Path
) -> None:
    # An untouched 20 um run: the true peak is the trajectory's (when no tick came late,
    # which could let the beam overshoot), never below what the samples saw.
    code, doc = _run_json(capsys, lenient, "--seconds", "0.3")
    st, status = doc["stats"], doc["status"]
    assert isinstance(st, dict) and isinstance(status, dict)
    assert code == 0 and status["trip_reason"] == "none" and doc["extra"] == {"faults": []}
    assert st["true_peak_um"] >= 19.0 and st["sampled_peak_um"] <= st["true_peak_um"] + 0.005
    if st["missed"] == 0 and st["skipped_slots"] == 0:
        assert st["true_peak_um"] <= 22.0
    assert 0.0 < st["true_peak_v"] <= st["peak_output_v"] + 1e-9

    # A NaN sample at read 2000 trips at exactly that tick: the faults count the loop's
    # reads from its first tick (the engine's compile tick ran on copies of the state).
    code, doc = _run_json(capsys, lenient, "--seconds", "0.2", "--fault", "nan:2000:1")
    status, st = doc["status"], doc["stats"]
    assert isinstance(status, dict) and isinstance(st, dict)
    assert code == 3
    assert (status["trip_reason"], status["trip_tick"]) == ("NaN sample", 2000)
    assert doc["extra"] == {
        "faults": [{"kind": "nan", "at_tick": 2000, "length": 1, "value_us": 0.0}]
    }
    assert st["true_peak_um"] >= 19.0 and st["sampled_peak_um"] <= st["true_peak_um"] + 0.005

    # The text report names the faults, the trip (a dropout is a sensor fault, tripping
    # at its first tick by default) and the peaks.
    argv = ["run", "--driver", "sim", "--config", str(lenient), "--no-realtime"]
    faults = ["--fault", "dropout:1000:2", "--fault", "stall:1500:1:200"]
    assert main([*argv, "--seconds", "0.2", *faults]) == 3
    text = capsys.readouterr().out
    assert "trip: sensor fault at tick 1000" in text
    assert "faults      dropout at tick 1000 for 2, stall at tick 1500 for 1 (200 us each)" in text
    assert "peaks       true |x| " in text and "(limit 130 um), sampled |y| " in text


def test_run_on_sim_takes_the_configs_driver_sim_section_then_the_options(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`rtctl run --driver sim` built the driver from [sim] and the options alone, so a
    config's [driver.sim] (its plant file, start position, amplifier) was ignored
    (failed before the fix: start_um 0, amplifier_bandwidth_hz 0)."""
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        "[driver.sim]\nstart_um = 12.0\namplifier_bandwidth_hz = 5000.0\n"
        "[driver.sim.sensor]\nresolution_nm = 5.0\n"
    )
    seen: dict[str, Any] = {}

    class CapturedError(Exception):
        pass

    def capture(cfg: Any, backend: str | None = None, **kwargs: Any) -> Any:
        seen["name"], seen["options"] = backend, kwargs["options"]
        raise CapturedError

    monkeypatch.setattr("rtctl.driver.registry.create_driver", capture)
    with pytest.raises(CapturedError):
        main(["run", "--driver", "sim", "--config", str(cfg), "--noise-nm", "3"])
    opts = seen["options"]
    assert seen["name"] == "sim"
    assert (opts.start_um, opts.amplifier_bandwidth_hz) == (12.0, 5000.0)
    assert (opts.sensor.resolution_nm, opts.sensor.noise_nm_rms) == (5.0, 3.0)
