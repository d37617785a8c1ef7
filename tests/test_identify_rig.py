"""``identify`` on the emulated rig: the real comedilib binding, one instruction list per
tick (io = "single", so the written voltage acts one sample late), the laser's analog
scaling, and a beam the emulator integrates on the card's slots (``clock = slots``).

This is where the phase bookkeeping is tested: with one sample of delay and the hold,
the voltage's fundamental lags its samples by 1.5 samples (11 deg at 2637 rad/s). The
sweep takes out the hold's half sample; the fit measures the rest as the total latency,
which must come out as the loop's one sample of output delay and no sensor latency (the
emulated laser has none).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from support import NO_RT
from test_ident_fit import PLANT_CFG
from test_rig import LASER, PCI1716, rig_config

from drivers.comedi import ComediLibrary
from drivers.emulators.comedi_build import plant_settings, write_device_file
from drivers.rig import RigDriver
from rtctl.ident.config import IdentifyConfig
from rtctl.ident.run import identify
from rtctl.physics.model import modal_model
from rtctl.schema import build


@pytest.mark.slow
def test_identify_on_the_emulated_pci1716_recovers_its_beam(
    emu: ComediLibrary,
    tmp_path: Path,
) -> None:
    plant = plant_settings(modal_model(PLANT_CFG).kernel_array())
    dev = write_device_file(
        tmp_path / "comedi0", "pci1716", **plant, **LASER, amp_bias_v=0.0, clock="slots"
    )
    cfg = rig_config(emu, dev, PCI1716)
    # A smaller grid than the paper's (12 points: the test's time), still both sides of
    # the resonance and up to 60 um; no mode-2 sweep (the emulated beam has one mode).
    icfg = build(
        IdentifyConfig,
        {
            "freqs_rad_s": [2580.0, 2700.0, 2780.0],
            "amplitudes_v": [0.4, 1.0, 2.0, 3.0],
            "mode2": False,
        },
    )
    drv = RigDriver(cfg)
    with drv:
        ident = identify(cfg, drv, icfg, tmp_path / "ident", NO_RT, plots=False)
    p = ident.fit.params
    dt = cfg.loop.dt_s
    assert cfg.loop.computation_delay_samples == 1
    assert ident.fit.latency_s / dt == pytest.approx(1.0, abs=0.1)
    assert ident.report["latency"]["sensor_latency_samples"] == pytest.approx(0.0, abs=0.1)
    truth = PLANT_CFG.dynamics
    assert p.wn_rad_s == pytest.approx(truth.natural_freq_rad_s, rel=0.005)
    assert p.xi == pytest.approx(truth.damping_ratio, rel=0.1)
    model = modal_model(PLANT_CFG)
    assert p.k1_per_s2_m2 == pytest.approx(model.k1_tip_per_s2_m2, rel=0.1)
    assert p.mu1_per_s_m2 == pytest.approx(model.mu1_tip_per_s_m2, rel=0.15)
    # The model error: mean below the paper's 5.5 % (measured 0.4-0.9 %). Not the max: a
    # stall of this unprivileged VM can spoil one of the 12 points (seen once in CI: 7.3 %,
    # against 1-3 % usually); the fit's Huber pass keeps it from moving the parameters,
    # which the lines above check.
    summary = ident.fit.summary()
    print("rig identify:", summary)
    assert summary["amplitude_error_mean_pct"] < 5.5
