"""The rig driver end to end on emulated hardware: the real binding and the compiled tick
against the comedilib-ABI emulator (a PCI-1710/1716 whose output drives a simulated beam
whose position comes back on an analog input), and the optoNCDT 2300 emulator on loopback.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numba
import numpy as np
import pytest
from support import LENIENT_LOOP, NO_RT, READY_TIMEOUT_S

from drivers.comedi import ComediLibrary
from drivers.emulators.comedi_build import plant_settings, write_device_file
from drivers.emulators.ild2300 import Ild2300Emulator
from drivers.ild_stream import stream_stats
from drivers.rig import RigDriver
from drivers.rig_kernels import I_DEV, I_REPEATED
from drivers.sim import SimDriver, SimDriverConfig
from rtctl.cli import main
from rtctl.config import RtctlConfig, load_config
from rtctl.engine.engine import Engine
from rtctl.engine.runner import run_paced
from rtctl.errors import DriverError
from rtctl.kernels.layout import O_SIZE, TEL_T, TEL_XD, TEL_Y
from rtctl.kernels.tick import control_tick
from rtctl.physics.controller import gain_array
from rtctl.physics.model import modal_model
from rtctl.physics.reference import Trajectory, reference_array, reference_pair
from rtctl.schema import to_dict

# A daemon here may judge its margins: their kernels are compiled first (conftest.py).
pytestmark = pytest.mark.usefixtures("margin_kernels")

TRAJ = Trajectory(amplitude_um=20.0, freq_rad_s=2500.0, ramp_s=0.01)
LASER = {"laser_range_m": 2e-3, "laser_zero_m": 1e-3, "laser_v_min": 0.0, "laser_v_max": 10.0}


def emu_get(lib: ComediLibrary, drv: RigDriver, key: str) -> float:
    return float(lib.lib.rtctl_emu_get(int(drv.istate[I_DEV]), key.encode()))


def emu_set(lib: ComediLibrary, drv: RigDriver, key: str, value: float) -> None:
    assert lib.lib.rtctl_emu_set(int(drv.istate[I_DEV]), key.encode(), value) == 0, key


def rig_config(
    emu: ComediLibrary, device: Path, daq: dict[str, Any] | None = None, **laser: Any
) -> RtctlConfig:
    single = (daq or {}).get("io", "single") == "single"
    # The frozen-sample check is off on the emulated rig (docs/safety.md, "What is not
    # guarded"): the laser emulators on Ethernet and RS422 report a position of their own,
    # not the card's beam (a frozen sensor, to the loop); the emulated card's clock can
    # serve one slot's sample twice; and the PCI-1710's 12-bit ADC (0.49 um a code) under
    # a software-timed loop false-trips it now and then. Until issue 14's hardware-timed
    # sampling, the check is validated on the sim backend (tests/test_safety.py).
    frozen = {"frozen_min_ticks": 0}
    return load_config(
        {
            "loop": {"computation_delay_samples": 1 if single else 0, **LENIENT_LOOP, **frozen},
            "driver": {
                "backend": "rig",
                "rig": {
                    "daq": {"device": str(device), "library": emu.path, **(daq or {})},
                    "laser": laser,
                },
            },
        }
    )


def device_file(tmp_path: Path, board: str, **settings: Any) -> Path:
    plant = plant_settings(modal_model(RtctlConfig().model).kernel_array())
    return write_device_file(tmp_path / "comedi0", board, **plant, **LASER, **settings)


PCI1716 = {"board": "pci1716", "ao_range_v": [-10.0, 10.0], "ao_bias_v": 0.0}


def toml_text(tree: dict[str, Any], prefix: str = "") -> str:
    """A config tree as TOML (tables after their scalars), for the CLI."""
    scalars = {k: v for k, v in tree.items() if not isinstance(v, dict)}
    out = [f"[{prefix}]"] if prefix and scalars else []
    for key, value in scalars.items():
        if isinstance(value, str):
            out.append(f'{key} = "{value}"')
        elif isinstance(value, bool):
            out.append(f"{key} = {str(value).lower()}")
        elif isinstance(value, list | tuple):
            out.append(f"{key} = [{', '.join(repr(v) for v in value)}]")
        else:
            out.append(f"{key} = {value!r}")
    for key, value in tree.items():
        if isinstance(value, dict):
            out.append(toml_text(value, f"{prefix}.{key}" if prefix else key))
    return "\n".join(line for line in out if line)


def wait_until(pred: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.001)
    return True


def test_open_puts_the_biased_output_at_zero_volts(emu: ComediLibrary, tmp_path: Path) -> None:
    dev = device_file(tmp_path, "pci1710", amp_bias_v=5.0)
    with RigDriver(rig_config(emu, dev)) as drv:
        assert emu_get(emu, drv, "ao_volts") == pytest.approx(5.0, abs=10 / 4095)
        assert emu_get(emu, drv, "amp_volts") == pytest.approx(0.0, abs=20 * 10 / 4095)
        info = drv.describe()
        assert info.voltage_range_v == (-100.0, 100.0)
        assert "pci1710" in info.description and "AI0 0..10 V" in info.channels["position"]


def test_wrong_board_and_missing_device_are_refused_at_open(
    emu: ComediLibrary, tmp_path: Path
) -> None:
    dev = device_file(tmp_path, "pci1711")
    with pytest.raises(DriverError, match=r"is a pci1711 .* configuration says pci1710"):
        RigDriver(rig_config(emu, dev)).open()
    with pytest.raises(DriverError, match="No such file") as info:
        RigDriver(rig_config(emu, tmp_path / "comedi7")).open()
    assert "modprobe" in info.value.hint
    busy = write_device_file(tmp_path / "busy", "pci1710", busy=1)
    with pytest.raises(DriverError, match="busy"):
        RigDriver(rig_config(emu, busy)).open()


def test_safe_off_direct_needs_only_the_card(
    emu: ComediLibrary, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """ExecStopPost's `rtctl safe-off --direct` after a crash: the laser is not contacted
    (here: nothing listens on its ports), the output goes to 0 V at the actuator."""
    dev = device_file(tmp_path, "pci1716")
    cfg = rig_config(
        emu, dev, {**PCI1716, "io": "split"}, source="ethernet", host="127.0.0.1", data_port=9
    )
    path = tmp_path / "rig.toml"
    path.write_text(toml_text(to_dict(cfg)))
    assert main(["safe-off", "--direct", "--config", str(path)]) == 0
    assert "rig: output at its safe value 0 V" in capsys.readouterr().out
    drv = RigDriver(cfg)
    drv.open_output()
    with pytest.raises(DriverError, match="the output only"):
        drv.arm()
    drv.close()


def test_a_second_driver_cannot_take_the_output(emu: ComediLibrary, tmp_path: Path) -> None:
    dev = device_file(tmp_path, "pci1710")
    with RigDriver(rig_config(emu, dev)):
        with pytest.raises(DriverError, match="cannot lock subdevice 1") as info:
            RigDriver(rig_config(emu, dev)).open()
        assert "second rtctl daemon" in info.value.hint
    with RigDriver(rig_config(emu, dev)) as again:  # released by close
        assert again.is_open


def test_dac_codes_never_leave_the_limits(emu: ComediLibrary, tmp_path: Path) -> None:
    """Whatever the loop asks (far beyond the limits, NaN), the DAC gets at most the code of
    the configured voltage limit; with io = "split" the write goes out at once."""
    dev = device_file(tmp_path, "pci1716", amp_bias_v=0.0)
    with RigDriver(rig_config(emu, dev, {**PCI1716, "io": "split"})) as drv:
        _, write = drv.kernels()
        for asked, expected in ((1e6, 90.0), (-1e6, -90.0), (float("nan"), 0.0), (45.0, 45.0)):
            assert write(drv.fstate, drv.istate, 0, asked) == 0
            assert emu_get(emu, drv, "amp_volts") == pytest.approx(expected, abs=20 * 20 / 65535)


@numba.njit
def _closed_loop(read: Any, write: Any, fs: Any, is_: Any, dt: float, obs: Any, refs: Any,
                 c: Any, m: Any, out: Any) -> None:  # fmt: skip
    """The paced loop's tick sequence without its pacing: read, control, write."""
    u_prev = applied = pending = 0.0
    for k in range(out.shape[0]):
        y, _, _ = read(fs, is_, k)
        u, _, xd, _, _ = control_tick(k * dt, dt, y, applied, u_prev, obs, refs, c, m)
        write(fs, is_, k, u)
        applied, pending = pending, u  # one sample of delay (io = "single")
        u_prev = u
        out[k, 0] = y - xd


def _unpaced_error_nm(cfg: RtctlConfig, drv: Any, ticks: int = 6000) -> float:
    model = modal_model(cfg.model)
    refs = reference_pair(reference_array(TRAJ, cfg.loop.rate_hz, "trajectory"))
    out = np.zeros((ticks, 1))
    read, write = drv.kernels()
    obs = np.zeros(O_SIZE)
    gains, m = gain_array(cfg, model), model.kernel_array()
    _closed_loop(read, write, drv.fstate, drv.istate, cfg.loop.dt_s, obs, refs, gains, m, out)
    return float(np.sqrt(np.mean(out[ticks // 2 :, 0] ** 2)) * 1e9)


def test_tracking_through_the_emulated_card_equals_the_simulated_backends(
    emu: ComediLibrary, tmp_path: Path
) -> None:
    """Deterministic (the emulator's virtual clock: one period per call): the same ticks
    through the real binding, the DAC and ADC codes and the laser scaling track as the
    simulated backend does, up to the 16-bit ADC's 31 nm quantum."""
    dev = device_file(tmp_path, "pci1716", amp_bias_v=0.0, clock="virtual")
    cfg = rig_config(emu, dev, PCI1716)
    with RigDriver(cfg) as drv:
        rig_nm = _unpaced_error_nm(cfg, drv)
    sim_cfg = load_config({"loop": {"computation_delay_samples": 1}})
    with SimDriver(sim_cfg, SimDriverConfig()) as sim:
        sim_nm = _unpaced_error_nm(sim_cfg, sim)
    print(f"unpaced rms error: rig {rig_nm:.1f} nm, sim {sim_nm:.1f} nm")
    assert sim_nm < 10.0
    assert rig_nm < 3.0 * sim_nm + 10.0  # 10 nm ~ the ADC quantum's rms share


def _period_rms_um(rows: np.ndarray) -> np.ndarray:
    """RMS error of each reference period after the first 0.1 s: a stall of the VM spoils
    a few periods, not the median."""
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


def test_paced_closed_loop_on_the_emulated_pci1716(emu: ComediLibrary, tmp_path: Path) -> None:
    """The compiled loop, unchanged, on the rig: one comedi_do_insnlist per tick, against a
    beam integrated over real time (so each tick's wake-up jitter is a sampling-time
    error, as on a real card: about peak velocity x jitter, 0.05 um per us here)."""
    dev = device_file(tmp_path, "pci1716", amp_bias_v=0.0)
    cfg = rig_config(emu, dev, PCI1716)
    drv = RigDriver(cfg)
    with drv:
        report, rows = run_paced(cfg, drv, TRAJ, 0.3, NO_RT)
        calls = drv.io_stats()["insnlist_calls"]
    assert report.status.trip_reason == "none", report.status
    ticks = round(0.3 * cfg.loop.rate_hz)
    assert calls == ticks  # one call per tick (the compile tick made none)
    median_um = float(np.median(_period_rms_um(rows)))
    print(f"paced rig: median period rms {median_um:.3f} um")
    assert median_um < 2.0  # 10 % of 20 um: a broken scaling, sign or delay is far off


@pytest.mark.parametrize(
    ("fault", "counter"), [("fail_insnlists", "io_errors"), ("ai_overrange", "out_of_range")]
)
def test_daq_faults_trip_to_the_safe_output(
    emu: ComediLibrary, tmp_path: Path, fault: str, counter: str
) -> None:
    dev = device_file(tmp_path, "pci1710", amp_bias_v=5.0)
    cfg = rig_config(emu, dev)
    drv = RigDriver(cfg)
    with drv:
        engine = Engine(cfg, drv, Trajectory(kind="hold", offset_um=10.0), NO_RT)
        engine.start()
        assert engine.wait_for("tick", 200)
        emu_set(emu, drv, fault, 1e9 if fault == "fail_insnlists" else 1.0)
        assert wait_until(lambda: engine.status().trip_reason != "none")
        assert engine.status().trip_reason == "sensor fault"
        emu_set(emu, drv, fault, 0.0)  # a card that still fails cannot be made safe
        engine.stop()
        assert drv.io_stats()[counter] >= 1
        assert emu_get(emu, drv, "amp_volts") == pytest.approx(0.0, abs=20 * 10 / 4095)


# -- the laser on Ethernet --------------------------------------------------------------
@pytest.fixture()
def laser() -> Iterator[Ild2300Emulator]:
    with Ild2300Emulator(measrate_hz=20000.0, position_nm=lambda t: 1_000_000) as em:
        yield em


def ethernet_config(
    emu: ComediLibrary, dev: Path, em: Ild2300Emulator, max_age_us: float = 500.0
) -> RtctlConfig:
    return rig_config(
        emu,
        dev,
        {**PCI1716, "io": "split"},
        source="ethernet",
        host="127.0.0.1",
        command_port=em.command_port,
        data_port=em.data_port,
        stream_fields="counter,distance",
        max_age_us=max_age_us,
    )


def test_ethernet_stream_delivers_every_value_with_its_age(
    emu: ComediLibrary, tmp_path: Path, laser: Ild2300Emulator
) -> None:
    from drivers.ild_stream import PS_FRAMES, PS_LOST, PS_RESYNCS

    # a generous age limit: this test is about delivery; the VM's stalls must not trip it
    cfg = ethernet_config(emu, device_file(tmp_path, "pci1716"), laser, max_age_us=50000.0)
    drv = RigDriver(cfg)
    with drv:
        engine = Engine(cfg, drv, Trajectory(kind="hold"), NO_RT, mode="off")
        engine.start(max_ticks=4000)
        assert engine.wait(30.0)
        ps = drv.stream_state()
        stats = drv.io_stats()
        assert engine.status().trip_reason == "none"
    # the connection made at arm: every frame of it decoded, none lost, at the loop's rate
    assert ps[PS_LOST] == 0 and ps[PS_RESYNCS] == 0
    assert 0.9 * 4000 <= ps[PS_FRAMES] <= 1.1 * 4000 + 400
    # The emulator sends from Python, in bursts when the VM is busy (issue 14): a value is
    # as old as its burst, so this bounds the age's bookkeeping, not the sensor's latency.
    assert 0.0 < stats["value_age_mean_us"] < 5000.0
    print(f"frames {ps[PS_FRAMES]} in 4000 ticks, age mean {stats['value_age_mean_us']:.1f} us")


@pytest.mark.parametrize("fault", ["error", "stall", "disconnect", "repeat"])
def test_ethernet_faults_trip_the_loop(
    emu: ComediLibrary, tmp_path: Path, laser: Ild2300Emulator, fault: str
) -> None:
    # Only the stall test relies on the age limit; the others get one no burst of the
    # (Python) emulator on a loaded VM can reach, so that only their own fault trips.
    # "repeat": frames keep coming on time with their counter frozen; a repeat does not
    # refresh the value's time, but the age limit would see it only after 0.2 s.
    max_age_us = 5000.0 if fault == "stall" else 200000.0
    cfg = ethernet_config(emu, device_file(tmp_path, "pci1716"), laser, max_age_us)
    drv = RigDriver(cfg)
    with drv:
        engine = Engine(cfg, drv, Trajectory(kind="hold"), NO_RT, mode="off")
        engine.start()
        assert engine.wait_for("tick", 200)
        if fault == "error":
            laser.inject_error(0x7FFFFFFB, 50)  # no peak
        elif fault == "stall":
            laser.stall(0.2)
        elif fault == "repeat":
            laser.repeat_packets(10**6)  # the sensor re-sends its last frame from now on
        else:
            laser.disconnect()
        assert wait_until(lambda: engine.status().trip_reason != "none")
        assert engine.status().trip_reason == "sensor fault"
        stale_at_trip = drv.io_stats()["stale_reads"]
        engine.stop()
        stats = drv.io_stats()
        stream = stream_stats(drv.stream_state())
        repeated_reads = int(drv.istate[I_REPEATED])
    if fault == "error":
        assert stats["error_values"] >= 1
    elif fault == "stall":
        assert stats["stale_reads"] >= 1
    elif fault == "repeat":
        assert stream["frames_repeated"] >= 1 and repeated_reads >= 1
        assert stale_at_trip == 0  # the repeat tripped the loop, not the value's age


def test_rig_config_round_trips(emu: ComediLibrary, tmp_path: Path) -> None:
    cfg = rig_config(emu, device_file(tmp_path, "pci1710"))
    assert load_config(to_dict(cfg)) == cfg


def test_the_daemon_serves_on_the_emulated_rig(emu: ComediLibrary, tmp_path: Path) -> None:
    """`rtctl serve` on the rig backend: READY once the loop ticks on the card, the status
    carries the driver's counters, closed-loop tracking commanded over ZeroMQ, SIGTERM
    makes it safe and exit 0."""
    import os
    import signal
    import socket
    import subprocess
    import sys

    from rtctl.client import Client

    dev = device_file(tmp_path, "pci1716", amp_bias_v=0.0)
    cfg = to_dict(rig_config(emu, dev, PCI1716))
    cfg["realtime"] = {"sched_fifo": False, "lock_memory": False, "cpu_dma_latency": False}
    (tmp_path / "rtctl.toml").write_text(toml_text(cfg))
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify.sock"))
    notify.settimeout(READY_TIMEOUT_S)
    env = dict(os.environ, RTCTL_RUNTIME_DIR=str(tmp_path / "run"))
    env["NOTIFY_SOCKET"] = str(tmp_path / "notify.sock")
    proc = subprocess.Popen(
        [sys.executable, "-m", "rtctl.cli", "serve", "--config", str(tmp_path / "rtctl.toml")],
        cwd=Path(__file__).resolve().parents[1],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        while b"READY=1" not in notify.recv(4096):  # compiling takes seconds: a timeout
            pass  # raises TimeoutError (after 120 s) if it never comes
        with Client(f"ipc://{tmp_path}/run/cmd.sock") as c:
            st = c.status()
            assert st["driver"] == "rig" and st["mode"] == "off" and st["armed"] is False
            assert st["driver_health"]["insnlist_calls"] >= 1
            assert st["driver_health"]["io_errors"] == 0
            c.call("set_trajectory", kind="sine", amplitude_um=20.0, freq_rad_s=2500.0)
            c.call("set_mode", mode="closed_loop")
            c.call("arm")
            assert c.status()["armed"] is True
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0, proc.communicate()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=10)
        notify.close()


# -- the laser on RS422 (a pseudo-terminal: the real tty boundary) ----------------------
@pytest.mark.parametrize("fault", [None, "error", "stall"])
def test_rs422_position_and_its_faults(
    emu: ComediLibrary, tmp_path: Path, fault: str | None
) -> None:
    from drivers.emulators.ild_rs422 import Ild2300Rs422Emulator

    with Ild2300Rs422Emulator(measuring_range_mm=2.0, position_mm=lambda t: 1.05) as em:
        cfg = rig_config(
            emu,
            device_file(tmp_path, "pci1716"),
            {**PCI1716, "io": "split"},
            source="rs422",
            serial_device=em.device,
            max_age_us=5000.0 if fault == "stall" else 200000.0,  # as for Ethernet
        )
        drv = RigDriver(cfg)
        with drv:
            assert "RS422" in drv.describe().channels["position"]
            engine = Engine(cfg, drv, Trajectory(kind="hold"), NO_RT, mode="off")
            engine.start(max_ticks=0 if fault else 2000)
            assert engine.wait_for("tick", 200)
            if fault == "error":
                em.inject_error(262076, 50)  # no peak
            elif fault == "stall":
                em.stall(0.2)
            if fault:
                assert wait_until(lambda: engine.status().trip_reason != "none")
                assert engine.status().trip_reason == "sensor fault"
                engine.stop()
            else:
                assert engine.wait(30.0)
                st = engine.status()
                assert st.trip_reason == "none"
                # 1.05 mm from the range start, zero at 1 mm: the tip at +50 um (1 digit
                # of the 16-bit value is 0.031 um of a 2 mm range)
                assert st.position_um == pytest.approx(50.0, abs=0.05)
            stats = drv.io_stats()
    if fault == "error":
        assert stats["error_values"] >= 1
    elif fault == "stall":
        assert stats["stale_reads"] >= 1
