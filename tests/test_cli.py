"""The ``rtctl`` command line, run in-process through its entry point."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rtctl.cli import main
from rtctl.kernels.closedloop import TRACE_COLUMNS

QUICK = ["--amplitude-um", "20", "--freq-rad-s", "2500", "--seconds", "0.05"]


def _run_json(capsys: pytest.CaptureFixture[str], *args: str) -> dict[str, object]:
    assert main([*args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)  # type: ignore[no-any-return]


def test_sim_prints_the_papers_metrics(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", *QUICK]) == 0
    out = capsys.readouterr().out
    assert "tracking error" in out and "velocity estimate" in out and "peak" in out
    assert "1000 ticks at 20000 Hz" in out


def test_sim_json_has_metrics_and_the_run_description(capsys: pytest.CaptureFixture[str]) -> None:
    doc = _run_json(capsys, "sim", *QUICK)
    metrics = doc["metrics"]
    assert isinstance(metrics, dict)
    assert 0.0 < metrics["peak_error_pct"] < 0.2
    assert metrics["peak_voltage_v"] < 90.0
    assert doc["trajectory"]["amplitude_um"] == 20.0  # type: ignore[index]


def test_plant_file_changes_the_plant_only(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plant = tmp_path / "plant.toml"
    plant.write_text("[dynamics]\nnatural_freq_rad_s = 2716.11\n")  # +3 %
    exact = _run_json(capsys, "sim", *QUICK)
    off = _run_json(capsys, "sim", *QUICK, "--plant", str(plant))
    assert off["plant"]["dynamics"]["natural_freq_rad_s"] == 2716.11  # type: ignore[index]
    assert off["config"]["model"]["dynamics"]["natural_freq_rad_s"] == 2637.0  # type: ignore[index]
    e0 = exact["metrics"]["peak_error_pct"]  # type: ignore[index]
    e1 = off["metrics"]["peak_error_pct"]  # type: ignore[index]
    assert e1 > 5 * e0


def test_scenario_file_and_options_combine(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scen = tmp_path / "scenario.toml"
    scen.write_text(
        '[trajectory]\nkind = "sine"\namplitude_um = 40.0\nfreq_rad_s = 2700.0\n'
        "[sim]\nseconds = 0.05\n[sim.sensor]\nnoise_nm_rms = 5.0\n"
    )
    doc = _run_json(capsys, "sim", "--scenario", str(scen), "--amplitude-um", "30")
    assert doc["trajectory"]["amplitude_um"] == 30.0  # type: ignore[index]
    assert doc["trajectory"]["freq_rad_s"] == 2700.0  # type: ignore[index]
    assert doc["sim"]["sensor"]["noise_nm_rms"] == 5.0  # type: ignore[index]


def test_save_writes_the_trace_with_units(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run.npz"
    assert main(["sim", *QUICK, "--save", str(out)]) == 0
    with np.load(out) as data:
        assert set(TRACE_COLUMNS) <= set(data.files)
        assert data["t_s"].shape == (1000,)
        meta = json.loads(str(data["meta_json"]))
    assert meta["units"]["u_v"] == "V"
    assert meta["metrics"]["window_periods"] >= 10


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (
            ["--amplitude-um", "-5"],
            "trajectory.amplitude_um (--amplitude-um): -5.0 is out of range",
        ),
        (["--freq-rad-s", "30000"], "freq_rad_s (--freq-rad-s): 30000 rad/s is too fast"),
        (["--delay-samples", "4"], "loop.computation_delay_samples (--delay-samples)"),
        (["--noise-nm", "nan"], "sim.sensor.noise_nm_rms (--noise-nm)"),
        (["--seconds", "0.01"], "sim.seconds (--seconds): 0.01 s holds only 0.0 steady-state"),
        (["--kind", "hold", "--offset-um", "300"], "trajectory.offset_um (--offset-um): peak"),
        (["--amplitude-um", "120"], "allowed up to 109.6 um"),
        (["--substeps", "1", "--delay-samples", "0"], None),
    ],
)
def test_bad_options_exit_2_naming_the_field(
    args: list[str], words: str | None, capsys: pytest.CaptureFixture[str]
) -> None:
    if words is None:  # a valid corner: one substep of 50 us still resolves wn
        assert main(["sim", *args, "--seconds", "0.05"]) == 0
        return
    assert main(["sim", *args]) == 2
    err = capsys.readouterr().err
    assert words in err


def test_bad_plant_file_names_file_field(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plant = tmp_path / "plant.toml"
    plant.write_text("[actuator]\nshim_thickness_mm = -1\n")
    assert main(["sim", *QUICK, "--plant", str(plant)]) == 2
    assert "actuator.shim_thickness_mm" in capsys.readouterr().err


def test_model_reports_theory_next_to_measurement(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["model"]) == 0
    out = capsys.readouterr().out
    assert "2637 rad/s" in out and "2915.5 rad/s" in out
    doc = _run_json(capsys, "model")
    derived = doc["derived"]
    assert isinstance(derived, dict)
    assert derived["omega1_theory_rad_s"] == pytest.approx(2915.5, abs=0.1)
    assert derived["static_tip_um_per_v"] == pytest.approx(1.3346, rel=1e-3)


def test_config_schema_lists_fields(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config-schema"]) == 0
    out = capsys.readouterr().out
    assert "controller.switching_gain_mm_s2" in out and "mm/s^2" in out
    assert "sensor.noise_nm_rms" in out


def test_console_script_is_installed() -> None:
    exe = Path(sys.executable).with_name("rtctl")
    res = subprocess.run([str(exe), "sim", *QUICK], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "tracking error" in res.stdout


def _lenient(tmp_path: Path) -> str:
    cfg = tmp_path / "lenient.toml"
    cfg.write_text(
        "[loop]\ntrip_consecutive_misses = 0\nmax_miss_fraction = 1.0\nmax_late_fraction = 1.0\n"
    )
    return str(cfg)


def test_run_reports_timing_setup_and_tracking(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["run", "--config", _lenient(tmp_path), "--seconds", "0.1", "--no-realtime"]
    doc = _run_json(capsys, *args)
    stats = doc["stats"]
    assert isinstance(stats, dict)
    assert stats["ticks"] == 2000
    assert stats["compute_p50_us"] < 50.0
    assert doc["telemetry_rows"] == 2000 and doc["telemetry_gaps"] == 0
    assert doc["status"]["state"] == "stopped"  # type: ignore[index]
    assert doc["status"]["trip_reason"] == "none"  # type: ignore[index]
    names = {r["name"] for r in doc["realtime"]}  # type: ignore[union-attr]
    assert "timer_slack" in names and "sched_fifo" not in names  # --no-realtime asked less
    assert doc["tracking"]["peak_pct"] > 0.0  # type: ignore[index]
    assert main([*args]) == 0
    out = capsys.readouterr().out
    assert "lateness (wake - slot start)" in out and "tracking" in out and "realtime: got" in out


def test_run_refuses_an_unknown_driver(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--driver", "warp", "--seconds", "0.1"]) == 2
    assert "driver.backend: unknown backend 'warp'; allowed: rig, sim" in capsys.readouterr().err


_NO_HEAVY = """
import sys
from rtctl.cli import main
code = main(sys.argv[1:])
heavy = sorted(m for m in ("numba", "numpy", "llvmlite", "shtab") if m in sys.modules)
print("heavy:", ",".join(heavy) or "none")
sys.exit(code)
"""


@pytest.mark.parametrize("command", [["status"], ["set", "--component", "1:100"]])
def test_status_loads_no_numba_or_numpy(command: list[str]) -> None:
    """rtctl status must answer in a fraction of a second: numba alone costs ~1 s of CPU to
    import, so neither it nor numpy may be loaded on that path (``import rtctl`` is lazy);
    nor shtab, which only ``rtctl completion`` needs."""
    argv = [*command, "--endpoint", "ipc:///nonexistent/cmd.sock", "--timeout-s", "0.05"]
    done = subprocess.run(
        [sys.executable, "-c", _NO_HEAVY, *argv, "--retries", "0"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 4, done.stderr  # no daemon there: unavailable, exit 4
    assert "heavy: none" in done.stdout, done.stdout


def test_version_comes_from_the_package_metadata() -> None:
    from importlib import metadata

    done = subprocess.run(
        [sys.executable, "-m", "rtctl.cli", "--version"], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == f"rtctl {metadata.version('rtctl')}"


def test_importing_rtctl_or_its_client_loads_no_numba() -> None:
    code = (
        "import sys, rtctl, rtctl.client\n"
        "assert 'numba' not in sys.modules and 'numpy' not in sys.modules, sorted(sys.modules)\n"
        "assert rtctl.Trajectory.__name__ == 'Trajectory'  # the public API, imported on use\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
