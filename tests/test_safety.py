"""Safety under faults, judged on the TRUE simulated beam (issue 11; docs/safety.md).

Every test injects a fault into the paced loop on the sim backend and asserts what the
simulated beam did (its peak |x| over every integration substep), not only what the
samples showed. The figures are this loop's on any machine: the injected faults dominate
the VM's own late ticks, and where the VM could add to them the bound has a margin.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from support import NO_RT

from drivers.sim import SimDriver, SimDriverConfig
from rtctl.config import RtctlConfig
from rtctl.engine.engine import Engine
from rtctl.engine.runner import RunReport, TelemetryConsumer, run_paced
from rtctl.kernels.guard import G_DENSITY, G_SIZE, guard_reset, miss_density
from rtctl.kernels.layout import (
    M_B,
    M_WN2,
    O_PEAK,
    O_READY,
    O_SIZE,
    O_V,
    O_Y,
    TEL_FLAGS,
    TEL_SEQ,
    TEL_U,
)
from rtctl.kernels.observer import observer_coast
from rtctl.kernels.plant import rk4_step
from rtctl.physics.model import modal_model
from rtctl.physics.reference import Trajectory
from rtctl.schema import build, replace

RATE_HZ = 20000.0
SETTLED = 4000  # 0.2 s: the 10 ms ramp-in is long over
TABLE3 = ((20.0, 2500.0), (30.0, 2630.0), (40.0, 2700.0), (60.0, 2800.0), (95.0, 2500.0))
LIMIT_UM = 130.0  # limits.position_limit_um's default
# The guards under test at their defaults, the timing trips off: on a loaded machine an
# overrun trip could come first and hide what is asserted (tests of timing say so).
GUARDS = replace(
    RtctlConfig(),
    {"loop": {"trip_consecutive_misses": 0, "max_miss_fraction": 1.0, "max_late_fraction": 1.0}},
)


def _run(
    traj: Trajectory,
    faults: tuple[tuple[str, int, int, float], ...],
    seconds: float = 0.4,
    cfg: RtctlConfig | None = None,
    mark: int = SETTLED,
    options: dict[str, object] | None = None,
) -> tuple[RunReport, np.ndarray, SimDriver]:
    """The default configuration (every trip on), one fresh beam; the true peak is split
    at ``mark``."""
    cfg = cfg or GUARDS
    drv = SimDriver(cfg, build(SimDriverConfig, options or {"start_um": traj.offset_um}))
    drv.open()
    for kind, at, length, value in faults:
        drv.inject(kind, at, length, value)
    drv.mark_peak(mark)
    report, rows = run_paced(cfg, drv, traj, seconds, NO_RT)
    return report, rows, drv


def _sine(amplitude_um: float, freq_rad_s: float) -> Trajectory:
    return Trajectory(amplitude_um=amplitude_um, freq_rad_s=freq_rad_s)


# -- a frozen sensor ---------------------------------------------------------------------
@pytest.mark.parametrize(("amplitude_um", "freq_rad_s"), [TABLE3[0], TABLE3[4]])
def test_a_frozen_sensor_trips_within_a_few_ticks_and_the_beam_stays_near_its_path(
    amplitude_um: float, freq_rad_s: float
) -> None:
    """Before: no trip in 200 ms, the law ramped to -35 V and the tip reached 438 um.
    Frozen at four phases of the period, the loop trips within 12 ticks (docs/safety.md:
    frozen_min_ticks, or the time the increment model needs to move 2 um, longest at a
    turning point) and the beam never goes past 2.5x the amplitude (22-41 um measured for
    20 um frozen at a turning point, where only the law's ramp against the frozen error
    shows in the model), nowhere near the 130 um limit."""
    period_ticks = 2 * math.pi / freq_rad_s * RATE_HZ
    for quarter in range(4):
        at = SETTLED + round(quarter * period_ticks / 4)
        report, _, drv = _run(_sine(amplitude_um, freq_rad_s), (("stuck", at, 4000, 0.0),))
        status = report.status
        assert status.trip_reason in ("sensor frozen", "innovation"), quarter
        assert 0 <= status.trip_tick - at <= 12, (quarter, status.trip_tick - at)
        assert drv.peak_after_m * 1e6 < 2.5 * amplitude_um, (quarter, drv.peak_after_m)


def test_a_frozen_sensor_on_a_still_beam_does_not_trip_and_moves_nothing() -> None:
    """Holding still with a noise-free sensor, every sample repeats exactly: the model
    says the beam stays, so neither the exact repeats nor a stuck sensor trip; the beam
    stays where it was (the stuck value is the truth)."""
    hold = Trajectory(kind="hold", offset_um=50.0)
    report, _, drv = _run(hold, (("stuck", SETTLED, 3000, 0.0),))
    assert report.status.trip_reason == "none"
    assert report.stats.max_still_ticks >= 3000  # the check ran and saw the still run
    assert abs(drv.peak_after_m * 1e6 - 50.0) < 0.5


def test_a_frozen_sensor_trips_when_the_trajectory_starts_moving() -> None:
    """Stuck while holding, then a sine commanded: the output moves, the model says the
    beam moves, the sample does not: the trip comes within the blend, and the beam (which
    rings down from where the trip found it) never goes 8 um from where it was."""
    cfg = GUARDS
    drv = SimDriver(cfg, SimDriverConfig())
    drv.open()
    drv.inject("stuck", 2000, 20000, 0.0)
    engine = Engine(cfg, drv, Trajectory(kind="hold"), NO_RT)
    engine.start(max_ticks=8000)
    try:
        assert engine.wait_for("tick", 3000, 10.0)
        seq = engine.publish(_sine(20.0, 2500.0), blend_s=0.002)
        applied = engine.applied_tick(seq, 5.0)
        assert applied is not None
        assert engine.wait(10.0)
    finally:
        engine.stop()
    status = engine.status()
    assert status.trip_reason == "sensor frozen"
    assert applied <= status.trip_tick <= applied + 40  # within the 2 ms blend
    assert abs(drv.true_peak_m) < 8e-6


# -- late ticks ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("amplitude_um", "freq_rad_s", "late_us"),
    [(20.0, 2500.0, 450.0), (95.0, 2500.0, 450.0), (60.0, 2800.0, 450.0), (40.0, 2700.0, 1000.0)],
)
def test_a_run_of_late_ticks_does_not_pump_the_resonance(
    amplitude_um: float, freq_rad_s: float, late_us: float
) -> None:
    """Before: 20 late ticks of 0.45 ms gave 146 % error at 24 V, and the true tip went
    far past the samples. Now the output falls back to the model's feed-forward while
    ticks are late: the pattern does not trip (15 late ticks of 10 missed slots each:
    under 200 consecutive, with room for the VM's own) and
    the true peak stays within 1.25x the amplitude, the output within the Table 3 range."""
    n = 8 if late_us >= 1000.0 else 15  # 8 x 21 or 15 x 10 missed slots: well under 200
    injected = n * round(late_us * RATE_HZ / 1e6)  # the slots the pattern skips
    sine = _sine(amplitude_um, freq_rad_s)
    for _ in range(4):  # the VM's own stalls on top are not the pattern under test
        report, rows, drv = _run(sine, (("stall", SETTLED, n, late_us),), cfg=RtctlConfig())
        if report.stats.skipped_slots <= injected + 40:
            break
    else:
        pytest.skip("the VM stalled on top of the injected pattern in all 4 runs")
    assert report.stats.late_ticks >= n
    assert report.status.trip_reason == "none", report.status
    assert drv.peak_after_m * 1e6 <= 1.25 * amplitude_um
    assert np.max(np.abs(rows[SETTLED:, TEL_U])) < 40.0


def test_sparse_late_ticks_trip_on_their_density() -> None:
    """One tick in two 0.45 ms late never makes 200 consecutive missed slots (each on-time
    tick ends the run), yet 10 of every 11 slots go without a timely output. The density
    the loop keeps (docs/safety.md) crosses the default 0.6 after about 1.1 time
    constants (0.02 s = 400 slots), where the 1 s window would take 1100 slots."""
    cfg = RtctlConfig()
    g = np.zeros(G_SIZE)
    guard_reset(g)
    decay = math.exp(-1.0 / (cfg.loop.late_window_s * RATE_HZ))
    slots = 0
    while g[G_DENSITY] <= cfg.loop.max_late_fraction:
        miss_density(g, 10, 10, decay)  # a late tick: 9 skipped slots and its own
        miss_density(g, 1, 0, decay)  # then one on time
        slots += 11
        assert slots < 2000
    assert 350 <= slots <= 550


def test_the_missed_slot_density_follows_its_exponential_window() -> None:
    g = np.zeros(G_SIZE)
    guard_reset(g)
    decay = math.exp(-1.0 / 400.0)
    miss_density(g, 150, 150, decay)  # one 7.5 ms stall: 150 slots without an output
    assert g[G_DENSITY] == pytest.approx(1.0 - math.exp(-150.0 / 400.0), rel=1e-12)
    for _ in range(400):
        miss_density(g, 1, 0, decay)
    assert g[G_DENSITY] == pytest.approx((1.0 - math.exp(-150.0 / 400.0)) / math.e, rel=1e-9)


# -- the excursion between samples --------------------------------------------------------
def test_the_coast_keeps_the_largest_excursion_no_sample_saw() -> None:
    """Across a 1.2 ms gap the beam swings out and back; the coast's O_PEAK is the largest
    |x| along the model's path, which the gap's end sample does not show."""
    model = modal_model(RtctlConfig().model).kernel_array()
    dt = 1.0 / RATE_HZ
    obs = np.zeros(O_SIZE)
    obs[O_READY], obs[O_Y], obs[O_V] = 1.0, 0.0, 0.2  # through zero at 0.2 m/s
    volts = 0.0
    x, v, path = 0.0, 0.2, []
    for _ in range(24):  # half a period of the 2637 rad/s mode: out and back
        x, v = rk4_step(x, v, volts, dt, model)
        path.append(abs(x))
    observer_coast(obs, x, volts, 24 * dt, dt, 10000.0, model)
    assert obs[O_PEAK] == pytest.approx(max(path), rel=1e-12)
    assert obs[O_PEAK] > 5.0 * abs(x)  # the end sample saw a fraction of it
    assert model[M_B] > 0 and model[M_WN2] > 0


def test_an_excursion_beyond_the_limit_between_samples_trips() -> None:
    """A 7.5 ms stall while tracking 20 um: the held voltage swings the beam out by up to
    2.5 um, by how much depends on the phase the stall hits. With the limit at 21.5 um,
    every run whose true beam went clearly beyond it tripped (on the prediction, or on
    the sample), and none was driven further than the stall alone took it. (A run the
    VM's own late ticks tripped before the stall proves nothing and is left out.)"""
    cfg = replace(GUARDS, {"limits": {"position_limit_um": 21.5}})
    beyond = 0
    for phase in range(6):
        stall = (("stall", SETTLED + 2 * phase, 1, 7500.0),)
        report, _, drv = _run(_sine(20.0, 2500.0), stall, cfg=cfg)
        status = report.status
        if status.trip_reason != "none" and status.trip_tick < SETTLED:
            continue
        if drv.peak_after_m * 1e6 > 22.0:
            beyond += 1
            assert status.trip_reason in ("predicted position", "position limit"), status
            assert status.trip_value > 21.5 and status.trip_limit == 21.5
            assert status.trip_unit == "um"
        assert drv.peak_after_m * 1e6 < 26.0
    if beyond == 0:
        pytest.skip("no run's stall swung the beam beyond the limit (the VM tripped them first)")


# -- random fault schedules ------------------------------------------------------------------
def test_random_fault_schedules_never_take_the_true_tip_past_the_limit() -> None:
    """A property over random schedules: any fault kind, tick, length and value, on any
    Table 3 trajectory, with the default configuration: the TRUE tip never exceeds the
    position limit, before or after whatever trip the fault causes."""
    rng = np.random.default_rng(11)
    kinds = ("dropout", "error_value", "nan", "stuck", "write_fail", "stall")
    for case in range(10):
        amplitude_um, freq_rad_s = TABLE3[int(rng.integers(len(TABLE3)))]
        faults = []
        for kind in rng.choice(kinds, size=int(rng.integers(1, 4)), replace=False):
            at = int(rng.integers(2000, 6000))
            length = int(rng.choice((1, 5, 20, 200, 2000)))
            value = float(rng.choice((300.0, 450.0, 1000.0, 3000.0, 20000.0)))
            faults.append((str(kind), at, length, value if kind == "stall" else 0.0))
        sine = _sine(amplitude_um, freq_rad_s)
        report, _, drv = _run(sine, tuple(faults), 0.35, RtctlConfig(), mark=0)
        assert drv.true_peak_m * 1e6 <= LIMIT_UM, (case, faults, report.status.trip_reason)


# -- events from the loop ---------------------------------------------------------------------
def test_the_loop_emits_every_change_and_trip_with_its_exact_tick() -> None:
    """Before: four mode and arm changes within 1 ms produced no event, an event's tick
    was when the publisher noticed it, and overrun bursts never appeared. Now every
    change of mode or arming the loop made (as its telemetry rows show) has one event
    at exactly that tick, and a stall and a trip have theirs."""
    cfg = replace(GUARDS, {"loop": {"burst_event_slots": 20}})
    drv = SimDriver(cfg, SimDriverConfig())
    drv.open()
    drv.inject("stall", 3000, 1, 2000.0)  # a 2 ms burst: 40 missed slots
    engine = Engine(cfg, drv, Trajectory(kind="hold"), NO_RT, mode="off", armed=False)
    consumer = TelemetryConsumer(engine)
    consumer.start()
    engine.start(max_ticks=9000)
    try:
        assert engine.wait_for("tick", 4000, 10.0)
        for change in (  # four changes, each taken by the loop before the next
            lambda: engine.set_mode("open_loop"),
            lambda: engine.set_armed(True),
            lambda: engine.set_mode("closed_loop"),
            lambda: engine.set_armed(False),
        ):
            assert engine.applied_tick(change(), 5.0) is not None
        drv.inject("nan", engine.status().tick + 200, 1, 0.0)
        assert engine.wait(10.0)
    finally:
        engine.stop()
        rows = consumer.stop()
    flags = rows[:, TEL_FLAGS].astype(np.int64)
    seq = rows[:, TEL_SEQ].astype(np.int64)
    mode, armed = (flags >> 24) & 3, (flags >> 26) & 1
    names = ("off", "open_loop", "closed_loop")
    expected = [("mode", int(seq[0]), {"mode": names[mode[0]]})] if mode[0] else []
    expected += [("armed", int(seq[0]), {"armed": True})] if armed[0] else []
    for i in range(1, len(seq)):
        if mode[i] != mode[i - 1]:
            expected.append(("mode", int(seq[i]), {"mode": names[mode[i]]}))
        if armed[i] != armed[i - 1]:
            expected.append(("armed", int(seq[i]), {"armed": bool(armed[i])}))
    events = engine.drain_events()
    got = [(e.kind, e.tick, e.detail) for e in events if e.kind in ("mode", "armed")]
    assert got == expected
    assert [k for k, _, _ in got] == ["mode", "armed", "mode", "armed"]
    assert got[-1][1] - got[0][1] < 200  # all four within 10 ms of loop time
    bursts = [e for e in events if e.kind == "overrun_burst"]
    assert any(e.detail["first_tick"] == 3000 and e.detail["slots"] >= 39 for e in bursts)
    trips = [e for e in events if e.kind == "trip"]
    assert len(trips) == 1
    assert trips[0].detail["reason"] == "NaN sample"
    assert trips[0].tick == engine.status().trip_tick
    assert engine.drain_events() == []  # drained once
