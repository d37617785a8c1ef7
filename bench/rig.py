"""Closed-loop tracking on the emulated rig, next to the simulated backend, back to back.

    python bench/rig.py [--seconds 1.0] [--repeats 3] [--json]

Every case runs the same compiled loop (paced, 20 kHz, no RT privileges asked beyond the
timer slack; on two CPUs or more pinned to the last, with the laser emulator's sender on
the first), one after the other, ``repeats`` times; the figures are medians over the
repeats. The trajectory is 20 um at 2500 rad/s unless the case names a Table 3 row.

* ``sim d0`` / ``sim d1``: the simulated backend (no delay / one sample of delay): the
  baseline of the same run;
* ``sim d1 card lsb``: the same with the sensor quantised to the PCI-1716's code (30.5 nm
  over the laser's 2 mm in 0..10 V, against the sim sensor's 10 nm): the baseline with the
  card's resolution, so that what remains between it and ``rig 1716 hw`` is timing;
* ``rig 1716 sw``: the real binding and one comedi_do_insnlist per tick on the emulated
  PCI-1716 (16-bit), laser on an analog input, beam integrated over real time: a
  software-timed card samples when the tick runs, and the loop uses the measured time of
  each conversion (the driver's sample time) instead of the slot's;
* ``rig 1716 hw``: the same card hardware-timed (``acquisition = "hardware"``): a comedi
  command converts on the card's pacer at the loop rate, the loop takes each scan from
  the mmap'd buffer with its exact time on the card's clock, and its slots follow the
  card's phase; the output stays one instruction per tick;
* ``rig 1716 clk``: the emulator's ``clock = slots`` (every call lands on a clock edge):
  the reference for what a card clock can give;
* ``rig 1710 sw`` / ``rig 1710 hw``: the paper's PCI-1710 (12-bit, unipolar DAC with a
  5 V bias), both ways;
* ``eth T3 <um>/<rad/s>``: PCI-1716 output, position from the optoNCDT emulator's 20 kHz
  Ethernet stream sent by its C sender (one frame per value, ``LATENCY_CYCLES`` measuring
  cycles after the value was measured, the beam read through the comedi emulator's
  snapshot), closed loop with the latency predictor, at each of the paper's five Table 3
  trajectories; ``table3_peak_pct`` is the paper's row. The host dates each value from
  when its frame was read (the sensor's on-time clock + the configured latency), which
  is later than the value's true measuring instant by the sender's and the loopback's
  delay and the wait for the loop's read; the emulator knows the true instant, so these
  rows also give ``true_time_bias_us`` and the error at the true times
  (``true_peak_pct``, ``true_rms_pct``, ``true_period_rms_um``): what the beam did.

Columns: RMS and peak error over the steady-state window (% of the amplitude), the median
of the per-period RMS error (a VM stall spoils a few periods, not the median), missed
slots, wake-up lateness p50, the sample's age at its output (mean), and the tick's I/O
time (mean, max) from the driver. The JSON has the same per case, and the issue-14
targets checked against this run's own sim baseline.
"""

from __future__ import annotations

import ctypes
import json
import math
import os
import sys
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import bench_args
from machine import format_machine, machine_info

from drivers.comedi import load_library
from drivers.emulators.comedi_build import build_comedi_emulator, plant_settings, write_device_file
from drivers.emulators.ild2300 import Ild2300Emulator
from drivers.emulators.ild_sender import Constant, Snapshot
from drivers.ild_stream import PS_CLOCK_NS, PS_FRAME_NS, PS_LAST_COUNTER, PS_SEQ
from drivers.rig import RigDriver
from drivers.rig_kernels import I_DEV, I_LATENCY_NS, I_PS_OFF
from drivers.sim import SimDriver, SimDriverConfig
from rtctl.config import NO_TIMING_TRIPS, RtctlConfig, load_config
from rtctl.driver.base import Driver
from rtctl.engine.runner import run_paced
from rtctl.kernels.layout import TEL_LATE_NS, TEL_T, TEL_XD, TEL_Y
from rtctl.physics.metrics import TABLE3, error_figures, period_rms_m, reference_earlier
from rtctl.physics.model import modal_model
from rtctl.physics.reference import Trajectory
from rtctl.rt.realtime import NO_REALTIME

TRAJ = Trajectory(amplitude_um=20.0, freq_rad_s=2500.0, ramp_s=0.01)
LATENCY_CYCLES = 2  # the Ethernet sender's latency, measuring cycles
# What the predictor compensates on Ethernet: the sender's latency, the half period a
# value waits on average for the tick that reads it, and the transport.
ETH_LATENCY_SAMPLES = LATENCY_CYCLES + 0.5
# With two CPUs or more, every row's loop runs on the last CPU and the emulated laser's
# sender on the first: on a rig the sensor is hardware of its own, and a spinning loop and
# a SCHED_FIFO sender that share one CPU of a 2-core VM delay each other by whole slots.
SENDER_CPU = 0 if (os.cpu_count() or 1) >= 2 else None
LOOP_REALTIME = (
    replace(NO_REALTIME, cpus=((os.cpu_count() or 1) - 1,))
    if SENDER_CPU is not None
    else NO_REALTIME
)
ETH_FAULT_TICKS = 40  # 2 ms: the emulator's sender is a thread on a shared 2-core VM
HW_MARGIN_SAMPLES = 0.4  # the rig's default scan_margin_us (20 us) in sample periods
# The PCI-1716's 16-bit code over the 0..10 V input, through the laser's 2 mm per 10 V:
# the quantum the rig's samples carry (the sim backend's sensor default is 10 nm).
CARD_LSB_NM = 10.0 / 2**16 * (2e6 / 10.0)  # 30.5 nm
SW_BASELINE_PERIOD_UM = 0.29  # issue 14's software-timed row before measured sample times
LASER = {"laser_range_m": 2e-3, "laser_zero_m": 1e-3, "laser_v_min": 0.0, "laser_v_max": 10.0}
PCI1716 = {"board": "pci1716", "ao_range_v": [-10.0, 10.0], "ao_bias_v": 0.0}

Case = Callable[[], Any]  # a context manager yielding (cfg, driver)


def _config(
    rig: dict[str, Any] | None,
    delay: int,
    latency: float = 0.0,
    fault_ticks: int = 1,
    frozen_motion_um: float = 2.0,
) -> RtctlConfig:
    loop = {
        "computation_delay_samples": delay,
        "sensor_fault_ticks": fault_ticks,
        "frozen_motion_um": frozen_motion_um,
    }
    data: dict[str, Any] = {"loop": {**loop, **NO_TIMING_TRIPS}}
    if rig is not None:
        data["driver"] = {"backend": "rig", "rig": rig}
    if latency:
        data["model"] = {"sensor": {"latency_samples": latency}}
    return load_config(data)


class Bench:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.lib = load_library(str(build_comedi_emulator()))
        self.lib.lib.rtctl_emu_get.argtypes = [ctypes.c_void_p, ctypes.c_char_p]
        self.lib.lib.rtctl_emu_get.restype = ctypes.c_double
        plant = plant_settings(modal_model(RtctlConfig().model).kernel_array())
        self.plant = {**plant, **LASER}
        self.emulator: Ild2300Emulator | None = None

    def _device(self, name: str, board: str, **settings: Any) -> Path:
        return write_device_file(self.tmp / name, board, **self.plant, **settings)

    def _daq(self, dev: Path, extra: dict[str, Any]) -> dict[str, Any]:
        return {"device": str(dev), "library": self.lib.path, **extra}

    @contextmanager
    def sim(
        self, delay: int, resolution_nm: float | None = None
    ) -> Iterator[tuple[RtctlConfig, Driver]]:
        cfg = _config(None, delay)
        options = SimDriverConfig()
        if resolution_nm is not None:
            options = replace(options, sensor=replace(options.sensor, resolution_nm=resolution_nm))
        yield cfg, SimDriver(cfg, options)

    @contextmanager
    def rig(
        self, board: str, clock: str, daq: dict[str, Any], acquisition: str = "software"
    ) -> Iterator[tuple[RtctlConfig, Driver]]:
        bias = daq.get("ao_bias_v", 5.0)
        irq = 1 if acquisition == "hardware" else 0
        name = f"{board}-{clock}-{acquisition}"
        dev = self._device(name, board, amp_bias_v=bias, clock=clock, irq=irq)
        # A hardware-timed sample is the scan margin old when its slot starts: the
        # predictor takes it as that much older (docs/hardware.md).
        latency = HW_MARGIN_SAMPLES if acquisition == "hardware" else 0.0
        # On the 12-bit PCI-1710 the frozen-sample check's motion is 10 codes (5 um), as
        # docs/safety.md says: its 0.49 um code holds for 3-4 samples at a turning point,
        # while the check's averaged start velocity still says the beam moves.
        motion_um = 5.0 if board == "pci1710" else 2.0
        daq_cfg = self._daq(dev, {**daq, "acquisition": acquisition})
        cfg = _config({"daq": daq_cfg}, 1, latency, frozen_motion_um=motion_um)
        yield cfg, RigDriver(cfg)

    @contextmanager
    def ethernet(self) -> Iterator[tuple[RtctlConfig, Driver]]:
        dev = self._device("eth", "pci1716", amp_bias_v=0.0)
        snapshot = ctypes.cast(self.lib.lib.rtctl_emu_snapshot_now, ctypes.c_void_p).value
        assert snapshot is not None
        emulator = Ild2300Emulator(
            measrate_hz=20000.0,
            sender="c",
            latency_cycles=LATENCY_CYCLES,
            source=Constant(),
            rt_priority=10,  # SCHED_FIFO where permitted: a sensor's timing, not a thread's
            sender_cpu=SENDER_CPU,  # a sensor's own hardware: not the loop's CPU
        )
        with emulator as em:
            self.emulator = em
            laser = {
                "source": "ethernet",
                "host": "127.0.0.1",
                "command_port": em.command_port,
                "data_port": em.data_port,
                "stream_fields": "counter,distance",
                "latency_us": LATENCY_CYCLES * 50.0,  # the sensor's own delay, at 20 kHz
            }
            daq = self._daq(dev, {**PCI1716, "io": "split"})
            cfg = _config({"daq": daq, "laser": laser}, 0, ETH_LATENCY_SAMPLES, ETH_FAULT_TICKS)
            drv = RigDriver(cfg)
            drv.open()
            # From now on the laser looks at the emulated beam (the handle exists now).
            em.set_source(Snapshot(snapshot, int(drv.istate[I_DEV])))
            try:
                yield cfg, drv
            finally:
                em.set_source(Constant())  # returns once the sender no longer calls it
                drv.close()
                self.emulator = None

    def true_time_bias_ns(self, drv: Driver) -> float:
        """On the Ethernet laser: how much later than its true measuring instant the host
        dates the newest value (its on-time clock + seq x period - the configured latency,
        against the emulator's measuring instant of that counter). The host cannot see it
        (no common clock with a real sensor); the emulator can, so the figures below are
        also given at the true times: what the beam did. NaN for any other case."""
        if self.emulator is None or not isinstance(drv, RigDriver):
            return math.nan  # the emulator is there only inside ethernet()
        ps_off = int(drv.istate[I_PS_OFF])
        ps = drv.istate[ps_off:]
        k = int(ps[PS_LAST_COUNTER]) - self.emulator.counter_start
        host_ns = ps[PS_CLOCK_NS] + ps[PS_SEQ] * ps[PS_FRAME_NS] - drv.istate[I_LATENCY_NS]
        return float(host_ns - self.emulator.due_ns(k))


def _period_rms_um(rows: np.ndarray, traj: Trajectory, age_s: float) -> float:
    """The median over whole periods of the RMS error between each sample and the
    reference at the time the sample was taken: the loop's TEL_XD is the reference
    ``age_s`` (the latency its predictor compensates) after the sample, as in
    rtctl.engine.runner's tracking figures."""
    t = rows[:, TEL_T]
    e_m = rows[:, TEL_Y] - reference_earlier(t, rows[:, TEL_XD], age_s)
    return period_rms_m(t, e_m, traj.freq_rad_s) * 1e6


def _true_figures(
    rows: np.ndarray, traj: Trajectory, seconds: float, age_s: float, bias_ns: float
) -> dict[str, float]:
    """Peak, RMS and per-period error of each sample against the reference at its true
    measuring instant (the host's date less ``bias_ns``): what the beam did."""
    if not math.isfinite(bias_ns):
        return {"true_peak_pct": math.nan, "true_rms_pct": math.nan, "true_period_rms_um": math.nan}
    true_age_s = age_s + bias_ns * 1e-9
    t = rows[:, TEL_T]
    err = error_figures(
        t, rows[:, TEL_Y] - reference_earlier(t, rows[:, TEL_XD], true_age_s), traj, seconds
    )
    return {
        "true_peak_pct": err.peak_pct,
        "true_rms_pct": err.rms_pct,
        "true_period_rms_um": _period_rms_um(rows, traj, true_age_s),
    }


def _run(b: Bench, case: Case, traj: Trajectory, seconds: float) -> dict[str, Any]:
    with case() as (cfg, drv):
        if not drv.is_open:
            drv.open()
        try:
            report, rows = run_paced(cfg, drv, traj, seconds, LOOP_REALTIME)
            io = drv.io_stats() if isinstance(drv, RigDriver) else {}
            bias_ns = b.true_time_bias_ns(drv)
        finally:
            drv.close()
    track = report.tracking
    age_s = cfg.model.sensor.total_latency_samples * cfg.loop.dt_s
    return {
        "rms_pct": track.rms_pct if track else float("nan"),
        "peak_pct": track.peak_pct if track else float("nan"),
        "period_rms_um": _period_rms_um(rows, traj, age_s),
        "true_time_bias_us": bias_ns / 1e3,
        **_true_figures(rows, traj, seconds, age_s, bias_ns),
        "missed": float(report.stats.missed),
        "late_p50_us": float(np.percentile(rows[:, TEL_LATE_NS], 50) / 1e3),
        "io_mean_us": float(io.get("io_mean_us", 0.0)),
        "io_max_us": float(io.get("io_max_us", 0.0)),
        "calls_per_tick": io.get("insnlist_calls", 0) / max(1, rows.shape[0]),
        "age_mean_us": float(io.get("value_age_mean_us", 0.0)),
        "sample_age_mean_us": report.stats.sample_age_mean_us,
        "stale": float(io.get("stale_reads", 0)),
        "tripped": float(report.status.trip_reason != "none"),
        "trip": report.status.trip_reason,
    }


def _cases(b: Bench) -> dict[str, tuple[Case, Trajectory]]:
    cases: dict[str, tuple[Case, Trajectory]] = {
        "sim d0": (lambda: b.sim(0), TRAJ),
        "sim d1": (lambda: b.sim(1), TRAJ),
        "sim d1 card lsb": (lambda: b.sim(1, CARD_LSB_NM), TRAJ),
        "rig 1716 sw": (lambda: b.rig("pci1716", "realtime", PCI1716), TRAJ),
        "rig 1716 hw": (lambda: b.rig("pci1716", "realtime", PCI1716, "hardware"), TRAJ),
        "rig 1716 clk": (lambda: b.rig("pci1716", "slots", PCI1716), TRAJ),
        "rig 1710 sw": (lambda: b.rig("pci1710", "realtime", {}), TRAJ),
        "rig 1710 hw": (lambda: b.rig("pci1710", "realtime", {}, "hardware"), TRAJ),
    }
    for amplitude_um, freq_rad_s, _ in TABLE3:
        traj = Trajectory(amplitude_um=amplitude_um, freq_rad_s=freq_rad_s, ramp_s=0.01)
        cases[f"eth T3 {amplitude_um:g}/{freq_rad_s:g}"] = (b.ethernet, traj)
    return cases


def _targets(table: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Issue 14's targets, each against this run's own figures."""
    sim = table["sim d1"]["period_rms_um"]  # the rig cases compensate one sample, as d1
    hw = table["rig 1716 hw"]["period_rms_um"]
    sw = table["rig 1716 sw"]["period_rms_um"]
    eth = {name: r for name, r in table.items() if name.startswith("eth T3")}
    card = table["sim d1 card lsb"]["period_rms_um"]
    return {
        "hardware_timed_within_2x_sim": {
            "ratio": hw / sim,
            "ratio_to_sim_at_card_lsb": hw / card,
            "met": hw <= 2.0 * sim,
        },
        "software_timed_3x_below_0.29_um": {
            "period_rms_um": sw,
            "met": sw * 3.0 <= SW_BASELINE_PERIOD_UM,
        },
        "ethernet_table3_no_trip_peak_at_or_below_paper": {
            "met": all(
                not r["trips"] and r["peak_pct"] <= r["table3_peak_pct"] for r in eth.values()
            ),
            # the same at the true measuring instants (the host dates values late)
            "met_at_true_times": all(
                not r["trips"] and r["true_peak_pct"] <= r["table3_peak_pct"] for r in eth.values()
            ),
        },
    }


def main() -> int:
    args = bench_args(__doc__, seconds=1.0, repeats=3)
    with tempfile.TemporaryDirectory() as tmp:
        bench = Bench(Path(tmp))
        cases = _cases(bench)
        runs: dict[str, list[dict[str, Any]]] = {name: [] for name in cases}
        for _ in range(args.repeats):
            for name, (case, traj) in cases.items():
                runs[name].append(_run(bench, case, traj, args.seconds))
    table: dict[str, dict[str, Any]] = {
        name: {k: float(np.median([r[k] for r in rs])) for k in rs[0] if k != "trip"}
        for name, rs in runs.items()
    }
    for name, rs in runs.items():
        table[name]["trips"] = sorted({str(r["trip"]) for r in rs} - {"none"})
    for amplitude_um, freq_rad_s, peak_pct in TABLE3:
        table[f"eth T3 {amplitude_um:g}/{freq_rad_s:g}"]["table3_peak_pct"] = peak_pct
    targets = _targets(table)
    if args.json:
        out = {"machine": machine_info(), "cases": table, "targets": targets}
        print(json.dumps(out, indent=2))
        return 0
    print(format_machine())
    print(f"{args.seconds:g} s per run, median of {args.repeats}")
    head = f"{'case':20s} {'rms %':>7s} {'peak %':>7s} {'per-period um':>14s} {'missed':>7s}"
    print(head + f" {'late p50 us':>12s} {'age us':>7s} {'io mean us':>11s} {'io max us':>10s}")
    for name, r in table.items():
        paper = ""
        if "table3_peak_pct" in r:
            paper = (
                f"  (paper {r['table3_peak_pct']:g} %; at true times peak "
                f"{r['true_peak_pct']:.2f} %, dated {r['true_time_bias_us']:.1f} us late)"
            )
        print(
            f"{name:20s} {r['rms_pct']:7.2f} {r['peak_pct']:7.2f} {r['period_rms_um']:14.3f} "
            f"{r['missed']:7.0f} {r['late_p50_us']:12.1f} {r['sample_age_mean_us']:7.1f} "
            f"{r['io_mean_us']:11.2f} {r['io_max_us']:10.1f}"
            + paper
            + (f"  tripped: {', '.join(r['trips'])}" if r["trips"] else "")
        )
    for name, t in targets.items():
        detail = ", ".join(
            f"{k} {v:.3g}" if not isinstance(v, bool) else f"{k} {v}"
            for k, v in t.items()
            if k != "met"
        )
        print(
            f"target {name}: {'met' if t['met'] else 'NOT met'}"
            + (f" ({detail})" if detail else "")
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
