"""``rtctl identify --connect``: the sweep through a running daemon's loop.

A real ``rtctl serve`` subprocess on the sim backend, its plant
examples/plant-identify.toml; identify drives it over the command socket and reads the
full-rate ``samples`` telemetry, with the daemon's own configuration (limits, delay,
model). Afterwards the daemon still serves, off, disarmed, at 0 V.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from support import serve
from test_ident_fit import EXAMPLES, PLANT_CFG

from rtctl.cli import main
from rtctl.client import Client
from rtctl.config import load_model

# A daemon here may judge its margins: their kernels are compiled first (conftest.py).
pytestmark = pytest.mark.usefixtures("margin_kernels")


@pytest.mark.slow
def test_identify_through_the_daemon_recovers_its_plant_and_leaves_it_safe(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = (
        "[loop]\ntrip_consecutive_misses = 0\nmax_miss_fraction = 1.0\nmax_late_fraction = 1.0\n"
        f'[driver.sim]\nplant_file = "{EXAMPLES / "plant-identify.toml"}"\n'
        "[driver.sim.sensor]\nnoise_nm_rms = 20.0\n"
    )
    proc, notify = serve(tmp_path, config)
    cmd, tel = f"ipc://{tmp_path}/run/cmd.sock", f"ipc://{tmp_path}/run/telemetry.sock"
    try:
        while b"READY=1" not in notify.recv(4096):
            pass
        out = tmp_path / "ident"
        # 12 points (the test's time): both sides of resonance, up to 60-100 um; no mode-2
        # sweep (the beam has one mode).
        args = ["identify", "--connect", "--endpoint", cmd, "--telemetry-endpoint", tel]
        args += ["--freqs", "2580,2700,2780", "--amplitudes", "0.4,1,2,3", "--no-mode2"]
        args += ["--max-response-um", "120", "--out-dir", str(out), "--no-plots", "--json"]
        assert main(args) == 0, capsys.readouterr().err
        doc = json.loads(capsys.readouterr().out)
        with Client(cmd) as c:
            st = c.status()
        assert (st["state"], st["mode"], st["armed"], st["trip"]["reason"]) == (
            "running",
            "off",
            False,
            "none",
        )
    finally:
        proc.terminate()
        proc.communicate(timeout=30)
        notify.close()
    assert doc["sweep"]["driver"] == "daemon" and doc["points"] == 12
    dyn, truth = load_model(out / "model.toml").dynamics, PLANT_CFG.dynamics
    assert dyn.natural_freq_rad_s == pytest.approx(truth.natural_freq_rad_s, rel=0.005)
    assert dyn.k1_modal == pytest.approx(truth.k1_modal, rel=0.1)
    assert dyn.mu1_modal == pytest.approx(truth.mu1_modal, rel=0.15)


def test_connect_refuses_a_config_of_its_own(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["identify", "--connect", "--config", "x.toml"]) == 2
    assert "the daemon's own configuration applies" in capsys.readouterr().err
