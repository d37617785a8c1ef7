"""The loop on a driver that says when its samples were measured (rtctl.driver.base).

A software-timed card samples when the tick runs, not at the slot's start; a
hardware-timed one samples on its pacer, whose phase the loop's slots follow. The loop
runs the observer and the reference at the sample's time, shows it in telemetry (TEL_T),
counts each sample's age at its output, and starts its slots at the driver's phase.

The test driver is the simulated backend with a read that reports the time it ran as the
sample's time, and records it (so the test can check the phase the slots started at).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from support import LENIENT, NO_RT

from drivers.sim import SimDriver, sim_read_position, sim_write_voltage
from rtctl.config import RtctlConfig
from rtctl.engine.runner import run_paced
from rtctl.kernels import layout
from rtctl.kernels.clock import now_ns
from rtctl.kernels.jit import kernel
from rtctl.physics.reference import Trajectory
from rtctl.schema import replace

SINE = Trajectory(amplitude_um=20.0, freq_rad_s=2500.0)
SECONDS = 0.3
RECORDED = 1 << 14  # read times kept, by slot modulo this
PHASE_NS = 17_000


@kernel
def timed_read(fs: np.ndarray, is_: np.ndarray, slot: int) -> tuple[float, int, int]:
    """The simulated read, measured 'now': its time is the sample's, kept by slot."""
    y, status, _ = sim_read_position(fs, is_, slot)
    t = now_ns()
    is_[is_.shape[0] - RECORDED + slot % RECORDED] = t
    return y, status, t


class TimedSim(SimDriver):
    """The sim backend, reporting its read times as sample times, at a given phase."""

    backend = "sim"

    def __init__(self, cfg: RtctlConfig, phase_ns: int | None) -> None:
        super().__init__(cfg)
        self.phase_ns = phase_ns

    def open(self) -> None:
        super().open()
        # The sim kernels index from the start: what lies after is the test's record.
        self.istate = np.concatenate([self.istate, np.zeros(RECORDED, dtype=np.int64)])

    def kernels(self) -> tuple[Any, Any]:
        return timed_read, sim_write_voltage

    def sample_phase_ns(self, period_ns: int) -> int | None:
        return self.phase_ns

    def read_times(self) -> np.ndarray:
        return self.istate[-RECORDED:]


def _cfg() -> RtctlConfig:
    return replace(RtctlConfig(), LENIENT)


def _run(drv: SimDriver) -> tuple[Any, np.ndarray]:
    cfg = _cfg()
    report, rows = run_paced(cfg, drv, SINE, SECONDS, NO_RT)
    assert report.status.trip_reason == "none"
    return report, rows


def test_the_sim_backend_samples_at_the_slot_start_and_has_no_sample_age() -> None:
    drv = SimDriver(_cfg())
    with drv:
        report, rows = _run(drv)
    dt = _cfg().loop.dt_s
    assert np.array_equal(rows[:, layout.TEL_T], rows[:, layout.TEL_SLOT] * dt)
    assert math.isnan(report.stats.sample_age_mean_us)
    assert math.isnan(report.stats.sample_age_max_us)


def test_the_loop_runs_at_the_measured_sample_time_and_counts_its_age() -> None:
    cfg = _cfg()
    period_ns = round(1e9 / cfg.loop.rate_hz)
    drv = TimedSim(cfg, None)
    with drv:
        report, rows = _run(drv)
    # The sample came after the slot's start by the wake-up's lateness within the slot it
    # ran in (a tick a period or more late runs in a later slot) and the tick's work
    # before its read: TEL_T is that time, not the slot's.
    after_ns = rows[:, layout.TEL_T] * 1e9 - rows[:, layout.TEL_SLOT] * period_ns
    after_wake_ns = after_ns - np.mod(rows[:, layout.TEL_LATE_NS], period_ns)
    assert np.all(after_ns > 0.0), after_ns.min()
    assert np.median(after_wake_ns) < 5_000, np.median(after_wake_ns)
    assert np.all(after_wake_ns > -1_000), after_wake_ns.min()  # float rounding of TEL_T
    # Its age at the output: the read-to-write part of the tick, a few us here.
    st = report.stats
    assert 0.0 < st.sample_age_mean_us <= st.sample_age_max_us
    assert st.sample_age_mean_us < 20.0, st.sample_age_mean_us
    assert st.sample_age_max_us >= st.compute_p50_us * 0.5


@pytest.mark.parametrize("phase_ns", [0, PHASE_NS])
def test_slots_start_at_the_drivers_sample_phase(phase_ns: int) -> None:
    cfg = _cfg()
    period_ns = round(1e9 / cfg.loop.rate_hz)
    drv = TimedSim(cfg, phase_ns)
    with drv:
        _, rows = _run(drv)
        read_ns = drv.read_times().copy()
    slots = rows[:, layout.TEL_SLOT].astype(np.int64)
    wake_ns = read_ns[slots % RECORDED] - rows[:, layout.TEL_LATE_NS].astype(np.int64)
    # wake - lateness = the slot's deadline, up to the few us from wake-up to the read.
    offset_ns = (wake_ns - phase_ns) % period_ns
    offset_ns = np.minimum(offset_ns, period_ns - offset_ns)
    assert np.median(offset_ns) < 5_000, np.median(offset_ns)
