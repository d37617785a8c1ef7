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
from rtctl.physics.metrics import period_rms_m, reference_earlier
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


STALE_PERIOD_NS = 50_000  # the default loop rate's period: the stale sensor's clock


@kernel
def stale_read(fs: np.ndarray, is_: np.ndarray, slot: int) -> tuple[float, int, int]:
    """The simulated read of a sensor whose value is the plant's sensor latency old, with
    its true measuring time. Slots start on whole periods (phase 0), so the loop's start
    is the earliest ``now`` rounded down to a period, less ``slot`` periods, over the run
    (a late tick only raises that figure; a slot count that did not rise is a new run:
    the engine's compile run reads too). The integer state ends with that start and the
    last slot; the float state with the age (samples)."""
    y, status, _ = sim_read_position(fs, is_, slot)
    n = is_.shape[0]
    start_ns = now_ns() // STALE_PERIOD_NS * STALE_PERIOD_NS - slot * STALE_PERIOD_NS
    if is_[n - 2] < 0 or slot <= is_[n - 1] or start_ns < is_[n - 2]:
        is_[n - 2] = start_ns
    is_[n - 1] = slot
    age_ns = round(fs[fs.shape[0] - 1] * STALE_PERIOD_NS)
    return y, status, is_[n - 2] + slot * STALE_PERIOD_NS - age_ns


class StaleSim(SimDriver):
    """The sim backend behind a sensor ``age_samples`` old that says when it measured."""

    backend = "sim"

    def __init__(self, cfg: RtctlConfig, age_samples: float) -> None:
        plant = replace(cfg.model, {"sensor": {"latency_samples": age_samples}})
        super().__init__(cfg, plant=plant)
        self.age_samples = age_samples

    def open(self) -> None:
        super().open()
        self.fstate = np.concatenate([self.fstate, [self.age_samples]])
        self.istate = np.concatenate([self.istate, np.full(2, -1, dtype=np.int64)])

    def kernels(self) -> tuple[Any, Any]:
        return stale_read, sim_write_voltage

    def sample_phase_ns(self, period_ns: int) -> int | None:
        return 0


def _period_rms_nm(rows: np.ndarray, age_s: float) -> float:
    """The median over whole periods (after the first 0.1 s) of the RMS error between each
    sample and the reference at its measuring time (TEL_XD is the reference ``age_s``
    later). A median over periods: one stall of this shared VM spoils a period, not the
    figure."""
    t = rows[:, layout.TEL_T]
    e_m = rows[:, layout.TEL_Y] - reference_earlier(t, rows[:, layout.TEL_XD], age_s)
    return period_rms_m(t, e_m, SINE.freq_rad_s) * 1e9


@pytest.mark.parametrize("age_samples", [2.0, 3.0])
def test_the_predictor_takes_each_samples_measured_age(age_samples: float) -> None:
    """The model declares 2.5 samples of latency (a stream's 2 cycles plus half a period
    of waiting, on average); the sensor's values are 2 or 3 periods old by the phase of
    its frames against the slots. The predictor's horizon is each sample's own age: the
    per-period error is then that of the sim backend told the latency exactly. Before,
    the declared 2.5 was compensated whatever the age: half a period off (measured here
    52 nm at age 2 and 32 nm at age 3, against 6 nm for the exactly-told sim)."""
    dt = _cfg().loop.dt_s
    told = replace(_cfg(), {"model": {"sensor": {"latency_samples": age_samples}}})
    with SimDriver(told) as exact:
        report, rows = run_paced(told, exact, SINE, 0.5, NO_RT)
    assert report.status.trip_reason == "none"
    exact_nm = _period_rms_nm(rows, age_samples * dt)

    cfg = replace(_cfg(), {"model": {"sensor": {"latency_samples": 2.5}}})
    with StaleSim(cfg, age_samples) as drv:
        report, rows = run_paced(cfg, drv, SINE, 0.5, NO_RT)
    assert report.status.trip_reason == "none"
    # the sample's age at its slot, as measured: the sensor's own
    sample_t = rows[:, layout.TEL_T] - 2.5 * dt
    age = rows[:, layout.TEL_SLOT] - sample_t / dt
    assert np.median(age) == pytest.approx(age_samples, abs=0.01)
    stale_nm = _period_rms_nm(rows, 2.5 * dt)
    assert stale_nm < 1.15 * exact_nm, (stale_nm, exact_nm)


HOLD_EVERY = 400  # slots: a stall of the sensor's stream every 20 ms ...
HOLD_TICKS = 6  # ... for 6 periods, then it catches up (the newest value is on time)


@kernel
def holding_read(fs: np.ndarray, is_: np.ndarray, slot: int) -> tuple[float, int, int]:
    """The simulated read of a sensor on its own clock (sample time: the slot's start)
    that holds its last value (DS_HELD, with that value's time) for HOLD_TICKS slots of
    every HOLD_EVERY: an Ethernet stream that stalled. The integer state ends with the
    last value's time, the loop's start and the last slot (as :func:`stale_read`); the
    float state with the last value."""
    y, status, _ = sim_read_position(fs, is_, slot)  # the beam moves on meanwhile
    n = is_.shape[0]
    start_ns = now_ns() // STALE_PERIOD_NS * STALE_PERIOD_NS - slot * STALE_PERIOD_NS
    if is_[n - 2] < 0 or slot <= is_[n - 1] or start_ns < is_[n - 2]:
        is_[n - 2] = start_ns
    is_[n - 1] = slot
    if slot > HOLD_EVERY and slot % HOLD_EVERY < HOLD_TICKS:
        return fs[fs.shape[0] - 1], layout.DS_HELD, is_[n - 3]
    fs[fs.shape[0] - 1] = y
    is_[n - 3] = is_[n - 2] + slot * STALE_PERIOD_NS
    return y, status, is_[n - 3]


class HoldingSim(SimDriver):
    """The sim backend behind a sensor stream that stalls now and then."""

    backend = "sim"

    def open(self) -> None:
        super().open()
        self.fstate = np.concatenate([self.fstate, [0.0]])
        self.istate = np.concatenate([self.istate, np.full(3, -1, dtype=np.int64)])

    def kernels(self) -> tuple[Any, Any]:
        return holding_read, sim_write_voltage

    def sample_phase_ns(self, period_ns: int) -> int | None:
        return 0


def test_a_sample_after_a_held_run_is_judged_over_its_own_spacing() -> None:
    """95 um at 2500 rad/s (0.24 m/s at the crossings) over a stream that holds for 6
    periods every 20 ms: the beam moves up to 71 um in such a hold. The innovation check
    predicts the sample after it over the 6 periods since the last new one, so the loop
    runs through 25 holds without a trip. Before, it predicted one period's motion:
    tripped on innovation (32 um against the 20 um limit, as measured on the emulated
    rig's Ethernet stream)."""
    cfg = replace(_cfg(), {"loop": {"sensor_fault_ticks": 40}})
    traj = Trajectory(amplitude_um=95.0, freq_rad_s=2500.0)
    with HoldingSim(cfg) as drv:
        report, rows = run_paced(cfg, drv, traj, 0.5, NO_RT)
    status = (rows[:, layout.TEL_FLAGS].astype(np.int64) >> layout.FW_STATUS_SHIFT) & 0xFF
    held = np.count_nonzero(status == layout.DS_HELD)
    assert held >= 20 * HOLD_TICKS, held
    assert report.status.trip_reason == "none", report.status
