"""Closed-loop tracking on the emulated rig, next to the simulated backend, back to back.

    python bench/rig.py [--seconds 1.0] [--repeats 3] [--json]

Every case runs the same compiled loop (paced, 20 kHz, no RT privileges asked beyond the
timer slack) on the same trajectory (20 um at 2500 rad/s), one after the other, ``repeats``
times; the figures are medians over the repeats:

* ``sim d0`` / ``sim d1``: the simulated backend (no delay / one sample of delay);
* ``rig 1716``: the real binding and one comedi_do_insnlist per tick on the emulated
  PCI-1716 (16-bit), laser on an analog input, beam integrated over real time (each
  tick's wake-up jitter is a sampling-time error, as on a software-timed card);
* ``rig 1716 clk``: the same with the emulator's ``clock = slots`` (a card that samples
  on its own clock edges: the wake-up jitter no longer reaches the beam);
* ``rig 1710``: the paper's PCI-1710 (12-bit, unipolar DAC with a 5 V bias);
* ``rig eth``: PCI-1716 output, position from the optoNCDT emulator's 20 kHz Ethernet
  stream (the emulator reads the emulated beam), io = "split" (no added delay);
* ``rig eth d1``: the same with io = "single" and the one-sample delay compensation.
  On this VM both trip (position limit): the emulator is a Python thread that reads the
  beam when it sends, in bursts of several frames, so a frame's content is as old as the
  burst, which the high-gain observer cannot take. A sensor samples on its own clock;
  these rows measure the emulator, not the Ethernet path (its delivery and age figures
  are bench/ild_stream.py's).

Columns: RMS and peak error over the steady-state window (% of the amplitude), the median
of the per-period RMS error (a VM stall spoils a few periods, not the median), missed
slots, wake-up lateness p50, and the tick's I/O time (mean, max) from the driver.
"""

from __future__ import annotations

import ctypes
import json
import sys
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import bench_args
from machine import format_machine, machine_info

from drivers.comedi import load_library
from drivers.emulators.comedi_build import build_comedi_emulator, plant_settings, write_device_file
from drivers.emulators.ild2300 import Ild2300Emulator
from drivers.rig import RigDriver
from drivers.rig_kernels import I_DEV
from drivers.sim import SimDriver, SimDriverConfig
from rtctl.config import NO_TIMING_TRIPS, RtctlConfig, load_config
from rtctl.driver.base import Driver
from rtctl.engine.runner import run_paced
from rtctl.kernels.layout import TEL_LATE_NS, TEL_T, TEL_XD, TEL_Y
from rtctl.physics.model import modal_model
from rtctl.physics.reference import Trajectory
from rtctl.rt.realtime import NO_REALTIME

TRAJ = Trajectory(amplitude_um=20.0, freq_rad_s=2500.0, ramp_s=0.01)
LASER = {"laser_range_m": 2e-3, "laser_zero_m": 1e-3, "laser_v_min": 0.0, "laser_v_max": 10.0}
PCI1716 = {"board": "pci1716", "ao_range_v": [-10.0, 10.0], "ao_bias_v": 0.0}

Case = Callable[[], Any]  # a context manager yielding (cfg, driver)


def _config(rig: dict[str, Any] | None, delay: int) -> RtctlConfig:
    data: dict[str, Any] = {"loop": {"computation_delay_samples": delay, **NO_TIMING_TRIPS}}
    if rig is not None:
        data["driver"] = {"backend": "rig", "rig": rig}
    return load_config(data)


class Bench:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.lib = load_library(str(build_comedi_emulator()))
        self.lib.lib.rtctl_emu_get.argtypes = [ctypes.c_void_p, ctypes.c_char_p]
        self.lib.lib.rtctl_emu_get.restype = ctypes.c_double
        plant = plant_settings(modal_model(RtctlConfig().model).kernel_array())
        self.plant = {**plant, **LASER}

    def _device(self, name: str, board: str, **settings: Any) -> Path:
        return write_device_file(self.tmp / name, board, **self.plant, **settings)

    def _daq(self, dev: Path, extra: dict[str, Any]) -> dict[str, Any]:
        return {"device": str(dev), "library": self.lib.path, **extra}

    @contextmanager
    def sim(self, delay: int) -> Iterator[tuple[RtctlConfig, Driver]]:
        cfg = _config(None, delay)
        yield cfg, SimDriver(cfg, SimDriverConfig())

    @contextmanager
    def rig(
        self, board: str, clock: str, daq: dict[str, Any]
    ) -> Iterator[tuple[RtctlConfig, Driver]]:
        bias = daq.get("ao_bias_v", 5.0)
        dev = self._device(f"{board}-{clock}", board, amp_bias_v=bias, clock=clock)
        cfg = _config({"daq": self._daq(dev, daq)}, 1)
        yield cfg, RigDriver(cfg)

    @contextmanager
    def ethernet(self, io: str = "split") -> Iterator[tuple[RtctlConfig, Driver]]:
        dev = self._device("eth", "pci1716", amp_bias_v=0.0)
        handle: list[int] = []
        get = self.lib.lib.rtctl_emu_get

        def position_nm(_t: float) -> int:  # the laser looks at the emulated beam
            x_m = float(get(handle[0], b"x_m")) if handle else 0.0
            return round((1e-3 + x_m) * 1e9)

        with Ild2300Emulator(measrate_hz=20000.0, position_nm=position_nm) as em:
            laser = {
                "source": "ethernet",
                "host": "127.0.0.1",
                "command_port": em.command_port,
                "data_port": em.data_port,
                "stream_fields": "counter,distance",
                # the emulator is a Python thread reading the beam per frame: its bursts
                # are longer than a sensor's, so the age limit is wider than the default
                "max_age_us": 5000.0,
            }
            daq = self._daq(dev, {**PCI1716, "io": io})
            cfg = _config({"daq": daq, "laser": laser}, 1 if io == "single" else 0)
            drv = RigDriver(cfg)
            drv.open()
            handle.append(int(drv.istate[I_DEV]))
            try:
                yield cfg, drv
            finally:
                drv.close()


def _period_rms_um(rows: np.ndarray) -> float:
    period_s = 2 * np.pi / TRAJ.freq_rad_s
    k = np.floor(rows[:, TEL_T] / period_s).astype(int)
    e_um = (rows[:, TEL_Y] - rows[:, TEL_XD]) * 1e6
    periods = [p for p in range(int(0.1 / period_s), k.max()) if np.count_nonzero(k == p) > 10]
    return float(np.median([np.sqrt(np.mean(e_um[k == p] ** 2)) for p in periods]))


def _run(case: Case, seconds: float) -> dict[str, Any]:
    with case() as (cfg, drv):
        if not drv.is_open:
            drv.open()
        try:
            report, rows = run_paced(cfg, drv, TRAJ, seconds, NO_REALTIME)
            io = drv.io_stats() if isinstance(drv, RigDriver) else {}
        finally:
            drv.close()
    track = report.tracking
    return {
        "rms_pct": track.rms_pct if track else float("nan"),
        "peak_pct": track.peak_pct if track else float("nan"),
        "period_rms_um": _period_rms_um(rows),
        "missed": float(report.stats.missed),
        "late_p50_us": float(np.percentile(rows[:, TEL_LATE_NS], 50) / 1e3),
        "io_mean_us": float(io.get("io_mean_us", 0.0)),
        "io_max_us": float(io.get("io_max_us", 0.0)),
        "calls_per_tick": io.get("insnlist_calls", 0) / max(1, rows.shape[0]),
        "age_mean_us": float(io.get("value_age_mean_us", 0.0)),
        "stale": float(io.get("stale_reads", 0)),
        "tripped": float(report.status.trip_reason != "none"),
        "trip": report.status.trip_reason,
    }


def main() -> int:
    args = bench_args(__doc__, seconds=1.0, repeats=3)
    with tempfile.TemporaryDirectory() as tmp:
        b = Bench(Path(tmp))
        cases: dict[str, Case] = {
            "sim d0": lambda: b.sim(0),
            "sim d1": lambda: b.sim(1),
            "rig 1716": lambda: b.rig("pci1716", "realtime", PCI1716),
            "rig 1716 clk": lambda: b.rig("pci1716", "slots", PCI1716),
            "rig 1710": lambda: b.rig("pci1710", "realtime", {}),
            "rig eth": b.ethernet,
            "rig eth d1": lambda: b.ethernet("single"),
        }
        runs: dict[str, list[dict[str, Any]]] = {name: [] for name in cases}
        for _ in range(args.repeats):
            for name, case in cases.items():
                runs[name].append(_run(case, args.seconds))
    table: dict[str, dict[str, Any]] = {
        name: {k: float(np.median([r[k] for r in rs])) for k in rs[0] if k != "trip"}
        for name, rs in runs.items()
    }
    for name, rs in runs.items():
        table[name]["trips"] = sorted({str(r["trip"]) for r in rs} - {"none"})
    if args.json:
        print(json.dumps({"machine": machine_info(), "cases": table}, indent=2))
        return 0
    print(format_machine())
    print(f"trajectory 20 um at 2500 rad/s, {args.seconds:g} s per run, median of {args.repeats}")
    head = f"{'case':14s} {'rms %':>7s} {'peak %':>7s} {'per-period um':>14s} {'missed':>7s}"
    print(
        head + f" {'late p50 us':>12s} {'io mean us':>11s} {'io max us':>10s} {'calls/tick':>11s}"
    )
    for name, r in table.items():
        print(
            f"{name:14s} {r['rms_pct']:7.2f} {r['peak_pct']:7.2f} {r['period_rms_um']:14.3f} "
            f"{r['missed']:7.0f} {r['late_p50_us']:12.1f} {r['io_mean_us']:11.2f} "
            f"{r['io_max_us']:10.1f} {r['calls_per_tick']:11.3f} {r['age_mean_us']:7.1f} "
            f"{r['stale']:6.0f}" + (f"  tripped: {', '.join(r['trips'])}" if r["trips"] else "")
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
