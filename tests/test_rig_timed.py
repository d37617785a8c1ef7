"""Hardware-timed acquisition on the rig (issue 14): the emulated PCI-1716's pacer converts
one scan a loop period into a comedi command's buffer (``irq = 1``, clock realtime), the
compiled read takes the newest scan from the mmap'd ring and returns its time
t0 + k * period; the loop starts each slot at the scan's phase. Against the same emulator,
software-timed (an instruction per tick, sample time the call's midpoint).

The paced runs (each compiles the paced loop for the rig's kernels on first use, ~100 s of
CPU here) share one module-scoped fixture: one kernel set, one compile, several scenarios.
No test sleeps: waits are bounded polls of the loop's own state."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support import LENIENT_LOOP, NO_RT

from drivers.comedi import ComediLibrary
from drivers.emulators.comedi_build import plant_settings, write_device_file
from drivers.rig import RigDriver
from drivers.rig_kernels import I_DEV, I_PERIOD_NS, I_T0_NS
from rtctl.config import RtctlConfig, load_config
from rtctl.engine.engine import Engine
from rtctl.engine.runner import run_paced
from rtctl.errors import DriverError
from rtctl.kernels.layout import TEL_T, TEL_XD, TEL_Y
from rtctl.physics.model import modal_model
from rtctl.physics.reference import Trajectory

TRAJ = Trajectory(amplitude_um=20.0, freq_rad_s=2500.0, ramp_s=0.01)
LASER = {"laser_range_m": 2e-3, "laser_zero_m": 1e-3, "laser_v_min": 0.0, "laser_v_max": 10.0}
PCI1716 = {"board": "pci1716", "ao_range_v": [-10.0, 10.0], "ao_bias_v": 0.0}
PERIOD_NS = 50_000
RUN_S = 0.4
# A fault run must outlast the stall's underruns, so that the overrun (and the stale scans
# after a pacer stall) are what the loop sees when it trips: 0.2 s of faults in a row.
FAULT_TICKS = 4000


def device_file(tmp: Path, name: str, **settings: Any) -> Path:
    plant = plant_settings(modal_model(RtctlConfig().model).kernel_array())
    return write_device_file(tmp / name, "pci1716", amp_bias_v=0.0, **plant, **LASER, **settings)


def timed_config(emu: ComediLibrary, device: Path, **daq: Any) -> RtctlConfig:
    loop = {"computation_delay_samples": 1, **LENIENT_LOOP, "frozen_min_ticks": 0}
    loop.update(daq.pop("loop", {}))
    return load_config(
        {
            "loop": loop,
            "driver": {
                "backend": "rig",
                "rig": {"daq": {"device": str(device), "library": emu.path, **PCI1716, **daq}},
            },
        }
    )


def emu_get(emu: ComediLibrary, drv: RigDriver, key: str) -> float:
    return float(emu.lib.rtctl_emu_get(int(drv.istate[I_DEV]), key.encode()))


def emu_set(emu: ComediLibrary, drv: RigDriver, key: str, value: float) -> None:
    assert emu.lib.rtctl_emu_set(int(drv.istate[I_DEV]), key.encode(), value) == 0, key


def period_rms_um(rows: np.ndarray) -> np.ndarray:
    """RMS tracking error (sample against the reference at the sample's time) of each
    reference period after the first 0.1 s."""
    period_s = 2 * np.pi / TRAJ.freq_rad_s
    k = np.floor(rows[:, TEL_T] / period_s).astype(int)
    e_um = (rows[:, TEL_Y] - rows[:, TEL_XD]) * 1e6
    return np.array(
        [
            np.sqrt(np.mean(e_um[k == p] ** 2))
            for p in range(int(0.1 / period_s), k.max())
            if np.count_nonzero(k == p) > 10
        ]
    )


def wait_until(pred: Callable[[], bool], timeout_s: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.001)
    return True


def _tracking(emu: ComediLibrary, tmp: Path, acquisition: str) -> dict[str, Any]:
    cfg = timed_config(
        emu, device_file(tmp, f"track-{acquisition}", irq=1), acquisition=acquisition
    )
    drv = RigDriver(cfg)
    with drv:
        report, rows = run_paced(cfg, drv, TRAJ, RUN_S, NO_RT)
        out = {
            "mode": drv.acquisition,
            "description": drv.describe().description,
            "status": report.status,
            "stats": report.stats,
            "io": drv.io_stats(),
            "rows": rows,
            "t0_ns": int(drv.istate[I_T0_NS]),
            "period_ns": int(drv.istate[I_PERIOD_NS]),
            "emu_t0_ns": emu_get(emu, drv, "cmd_t0_ns") if drv.acquisition == "hardware" else 0,
        }
    out["median_um"] = float(np.median(period_rms_um(rows)))
    return out


def _fault(emu: ComediLibrary, tmp: Path, fault: str, seconds: float) -> dict[str, Any]:
    cfg = timed_config(
        emu, device_file(tmp, f"fault-{fault}", irq=1), loop={"sensor_fault_ticks": FAULT_TICKS}
    )
    drv = RigDriver(cfg)
    with drv:
        engine = Engine(cfg, drv, Trajectory(kind="hold", offset_um=5.0), NO_RT)
        engine.start()
        try:
            assert engine.wait_for("tick", 400, timeout_s=30.0)
            before = engine.status().trip_reason
            emu_set(emu, drv, fault, seconds)
            tripped = wait_until(lambda: engine.status().trip_reason != "none")
            status = engine.status()
        finally:
            engine.stop()
        return {"before": before, "tripped": tripped, "status": status, "io": drv.io_stats()}


@pytest.fixture(scope="module")
def runs(emu: ComediLibrary, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("timed")
    out = {mode: _tracking(emu, tmp, mode) for mode in ("hardware", "software")}
    out["irq_stall"] = _fault(emu, tmp, "irq_stall_s", 0.1)  # the 1716's FIFO: 51 ms
    out["pacer_stall"] = _fault(emu, tmp, "pacer_stall_s", 0.05)
    for mode in ("hardware", "software"):
        r = out[mode]
        print(r["io"], r["status"])
        print(
            f"{mode}: median period rms {r['median_um']:.4f} um, sample age mean "
            f"{r['stats'].sample_age_mean_us:.1f} us max {r['stats'].sample_age_max_us:.1f} us"
        )
    return out


def test_hardware_samples_are_the_pacers_scans(runs: dict[str, Any]) -> None:
    hw = runs["hardware"]
    assert hw["mode"] == "hardware" and "hardware-timed" in hw["description"]
    io = hw["io"]
    assert hw["status"].trip_reason == "none", (hw["status"], io)
    ticks = round(RUN_S * 20_000)
    assert io["scans"] >= ticks - io["scan_underruns"] - 5 and io["buffer_overruns"] == 0
    # every sample time is t0 + k * period: spacing exact, whatever the ticks' wake-ups
    t_ns = hw["rows"][:, TEL_T] * 1e9
    steps = np.diff(t_ns) / PERIOD_NS
    assert np.all(np.abs(steps - np.round(steps)) < 1e-3), steps[
        np.abs(steps - np.round(steps)) > 1e-3
    ]
    assert np.all(np.round(steps) >= 1)
    assert (io["last_sample_ns"] - hw["t0_ns"]) % hw["period_ns"] == 0
    # the measured scan clock against the emulator's own t0 (conversion 0): it errs late
    # by one poll of the buffer at most
    assert 0 <= hw["t0_ns"] - hw["emu_t0_ns"] < 50_000, hw["t0_ns"] - hw["emu_t0_ns"]
    # the slot starts scan_margin_us (20) after its scan: the sample's age at the output
    # is the margin, the wake-up and the tick's compute
    assert 20.0 <= hw["stats"].sample_age_mean_us < 500.0, hw["stats"]


def test_hardware_timing_tracks_better_than_software(runs: dict[str, Any]) -> None:
    hw, sw = runs["hardware"], runs["software"]
    assert sw["mode"] == "software" and sw["status"].trip_reason == "none", sw["status"]
    msg = f"median period rms: hardware {hw['median_um']:.4f} um, software {sw['median_um']:.4f} um"
    assert hw["median_um"] < 0.5, msg  # 2.5 % of 20 um
    assert hw["median_um"] < 0.7 * sw["median_um"], msg


def test_software_timing_returns_measured_sample_times(runs: dict[str, Any]) -> None:
    sw = runs["software"]
    assert sw["io"]["last_sample_ns"] > 0 and sw["io"]["hardware_timed"] == 0
    # measured times, not the slots' starts: off the period's grid by the wake-ups
    off_grid = np.abs(sw["rows"][:, TEL_T] * 20_000 - np.round(sw["rows"][:, TEL_T] * 20_000))
    assert np.count_nonzero(off_grid > 1e-3) > 0.5 * len(off_grid)
    assert sw["stats"].sample_age_mean_us > 0.0


@pytest.mark.parametrize(("fault", "counter"), [("irq_stall", "buffer_overruns"),
                                                ("pacer_stall", "scan_underruns")])  # fmt: skip
def test_stalls_and_overruns_trip_the_loop(runs: dict[str, Any], fault: str, counter: str) -> None:
    r = runs[fault]
    assert r["before"] == "none"
    assert r["tripped"] and r["status"].trip_reason == "sensor fault", r["status"]
    assert r["io"]["scan_underruns"] >= 100, r["io"]  # the stall: no scan came
    # after a pacer stall the scans stay behind the loop's slots: underruns until the trip
    assert r["io"][counter] >= 1, r["io"]


def test_auto_picks_by_the_cards_irq(emu: ComediLibrary, tmp_path: Path) -> None:
    for irq, mode in ((0, "software"), (1, "hardware")):
        cfg = timed_config(emu, device_file(tmp_path, f"auto{irq}", irq=irq))
        with RigDriver(cfg) as drv:
            assert drv.acquisition == mode
            assert f"{mode}-timed" in drv.describe().description
            assert drv.sample_phase_ns(PERIOD_NS) is None  # not armed: no command yet


def test_hardware_without_irq_fails_at_open(emu: ComediLibrary, tmp_path: Path) -> None:
    cfg = timed_config(emu, device_file(tmp_path, "noirq", irq=0), acquisition="hardware")
    with pytest.raises(DriverError, match=r"acquisition = \"hardware\".*no IRQ") as info:
        RigDriver(cfg).open()
    assert 'acquisition = "software"' in info.value.hint


def test_a_rate_the_pacer_cannot_make_fails_at_open(emu: ComediLibrary, tmp_path: Path) -> None:
    cfg = timed_config(
        emu, device_file(tmp_path, "odd", irq=1), acquisition="hardware", ai_samples=3
    )  # 50 us / 3 is off the 8254's 100 ns grid
    with pytest.raises(DriverError, match="pacer cannot convert 3 sample") as info:
        RigDriver(cfg).open()
    assert "loop.rate_hz" in info.value.hint
