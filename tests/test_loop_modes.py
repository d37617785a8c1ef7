"""Loop modes, arming, trip clearing, statistics reset and live changes, on the real paced
loop (rtctl.engine.engine.Engine) driving the simulated plant (drivers.sim.SimDriver).

Every assertion is read from the loop's telemetry (one row per tick) and its status, never
from this shared VM's timing. The VM skips slots (single ones every few ms, more when other
processes load it), and the ticks after a skip carry a disturbance: the beam drifted on the
held voltage, and the observer's restart after its coast kicks the output by a few volts
for two or three ticks (rtctl/kernels/observer.py, observer_coast: it restarts the
position history flat, O_Y2 = y, so the next step's interpolation lags). So:

* per-tick facts (modes, the slew ramp, trips, counters, the references) are asserted on
  every tick;
* sample-to-sample smoothness and tracking are asserted on *settled* ticks only: the last
  SETTLE ticks ran in consecutive slots and, where the loop tracks a moving reference, the
  last RECOVER ticks skipped no more than SMALL_SKIP slots at a time. (A longer stall
  during a sine leaves an error of microns that the law removes outside its boundary
  layer; its return into the layer is a step of several volts in one sample, K dt/Phi = 1:
  the design, but not what a test of a change looks for. A hold is barely disturbed.)
* where a claim concerns one tick (the change), the paced run is shown to compute exactly
  what the kernels compute for its slot sequence, and the claim is checked on the same
  change replayed over consecutive slots;
* a run with too few settled ticks where a test looks is rerun, and after RETRIES such
  runs the test is skipped, saying why.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TypeVar

import numpy as np
import pytest
from support import LENIENT_LOOP, NO_RT

from drivers.sim import SimDriver, SimDriverConfig, sim_read_position, sim_write_voltage
from rtctl.config import RtctlConfig
from rtctl.engine.engine import Engine
from rtctl.errors import ConfigError
from rtctl.kernels import layout
from rtctl.kernels.guard import late_trust
from rtctl.kernels.reference import reference_at, reference_eval
from rtctl.kernels.tick import degraded_tick
from rtctl.physics.controller import gain_array
from rtctl.physics.model import modal_model
from rtctl.physics.reference import Trajectory, VoltageWave, reference_pair, voltage_reference_array
from rtctl.schema import build, replace

T = TypeVar("T")

DT = 1.0 / 20000.0
SLEW_V = 20.0  # default limits.slew_v_per_s = 4e5 V/s, at 20 kHz
HOLD50 = Trajectory(kind="hold", offset_um=50.0)  # holding 50 um takes well over 20 V
HOLD20 = Trajectory(kind="hold", offset_um=20.0)
SINE20 = Trajectory(amplitude_um=20.0, freq_rad_s=2500.0, ramp_s=0.01)
RETRIES = 8
SETTLE = 8  # ticks in consecutive slots before a tick counts as settled (the restart: 3)
RECOVER = 100  # ticks (5 ms) without a longer skip than SMALL_SKIP slots, too
SMALL_SKIP = 2
TRACKING_M = 0.5e-6  # "tracks": within 0.5 um on settled ticks (the hold error is 20 um)
# An ideal sensor (no 10 nm quantum) where a test looks for a jump in a smooth signal: the
# quantum alone makes the output chatter by up to ~1.4 V per sample at the default gains.
SMOOTH = {"sensor": {"resolution_nm": 0.0}}


def _cfg(**sections: dict[str, object]) -> RtctlConfig:
    loop = {**LENIENT_LOOP, **sections.pop("loop", {})}
    return replace(RtctlConfig(), {"loop": loop, **sections})


@contextmanager
def _running(
    cfg: RtctlConfig,
    traj: Trajectory,
    mode: str = "closed_loop",
    faults: tuple[tuple[str, int, int], ...] = (),
    before_start: Callable[[Engine], object] | None = None,
    sim: dict[str, object] | None = None,
) -> Iterator[tuple[Engine, SimDriver]]:
    """An engine running until the block ends (stopped even if the block fails).

    Without RT privileges the loop thread is SCHED_OTHER: sharing a CPU with this thread,
    it starves while Python works on a publish (publish_gains: ~1 ms), and the tick that
    applies the change comes after skipped slots. So the loop is pinned to one CPU and this
    thread to the others (no privilege needed), as a deployment isolates the loop's core.
    """
    options = build(SimDriverConfig, {"start_um": traj.offset_um, **(sim or {})})
    drv = SimDriver(cfg, options)
    drv.open()
    for kind, at, length in faults:
        drv.inject(kind, at, length)
    cpus = sorted(os.sched_getaffinity(0))
    realtime = NO_RT if len(cpus) < 2 else replace(NO_RT, {"cpus": [cpus[-1]]})
    engine = Engine(cfg, drv, traj, realtime, mode=mode)
    if before_start is not None:
        before_start(engine)
    try:
        if len(cpus) >= 2:
            os.sched_setaffinity(0, set(cpus[:-1]))  # this thread only (Linux)
        engine.start()
        yield engine, drv
    finally:
        engine.stop()
        os.sched_setaffinity(0, set(cpus))


def _rerun(run: Callable[[], T], quiet: Callable[[T], bool], what: str) -> T:
    """``run()`` until ``quiet`` holds for its result, at most RETRIES times."""
    for _ in range(RETRIES):
        result = run()
        if quiet(result):
            return result
    pytest.skip(f"the VM skipped too many slots {what} in all {RETRIES} runs")


def _until(engine: Engine, tick: int) -> None:
    assert engine.wait_for("tick", tick), f"the loop did not reach tick {tick}"


def _applied(engine: Engine, seq: int) -> int:
    tick = engine.applied_tick(seq)
    assert tick is not None, f"parameter set {seq} was not taken"
    return tick


def _rows(engine: Engine) -> np.ndarray:
    """Every telemetry row of the (stopped) run, row i being tick i."""
    rows = engine.ring.drain()
    np.testing.assert_array_equal(rows[:, layout.TEL_SEQ], np.arange(rows.shape[0]))
    return rows


def _bits(rows: np.ndarray, shift: int, mask: int) -> np.ndarray:
    return (rows[:, layout.TEL_FLAGS].astype(np.int64) >> shift) & mask


def _mode(rows: np.ndarray) -> np.ndarray:
    return _bits(rows, 24, 0x3)


def _armed(rows: np.ndarray) -> np.ndarray:
    return _bits(rows, 26, 0x1)


def _trip(rows: np.ndarray) -> np.ndarray:
    return _bits(rows, 16, 0xFF)


def _assert_changed_at(rows: np.ndarray, k: int) -> None:
    """The tick Engine.applied_tick reported is the one where the telemetry's mode/armed
    bits changed (the first change after tick 0)."""
    state = _bits(rows, 24, 0x7)
    changes = np.flatnonzero(np.diff(state)) + 1
    assert changes.size > 0 and changes[0] == k, (
        f"applied_tick said {k}; the telemetry's mode/armed bits change at {changes[:3]}"
    )


def _settled(
    rows: np.ndarray, lo: int = 0, hi: int | None = None, recover: bool = False
) -> np.ndarray:
    """The ticks j in [lo, hi) such that ticks j - SETTLE .. j ran in consecutive slots
    and, with ``recover``, ticks j - RECOVER .. j skipped at most SMALL_SKIP slots at a
    time."""
    step = np.diff(rows[:, layout.TEL_SLOT])

    def none_in_last(n: int, bad: np.ndarray) -> np.ndarray:
        count = np.concatenate([[0], np.cumsum(bad)])  # bad steps before each tick
        clean = np.zeros(rows.shape[0], dtype=bool)
        clean[n:] = count[n:] == count[:-n]
        return clean

    ok = none_in_last(SETTLE, step != 1)
    if recover:
        ok &= none_in_last(RECOVER, step > 1 + SMALL_SKIP)
    j = np.arange(rows.shape[0])[lo:hi]
    return j[ok[lo:hi]]


def _assert_ramps_to_safe(u: np.ndarray, k: int, end: int | None = None) -> None:
    """From tick k on the output goes to 0 V by the slew limit, then stays there (up to
    tick ``end``)."""
    assert abs(u[k - 1]) > 1.5 * SLEW_V  # far enough from 0 V to show the ramp
    steps = math.ceil(abs(u[k - 1]) / SLEW_V)
    for j in range(k, k + steps):
        want = math.copysign(max(abs(u[j - 1]) - SLEW_V, 0.0), u[j - 1])
        assert u[j] == pytest.approx(want, abs=1e-9)
    assert np.all(u[k + steps - 1 : end] == 0.0)


def _centred(rows: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """Settled ticks j in (lo, hi - 1) whose next tick j + 1 is settled too."""
    j = _settled(rows, lo + 1, hi)
    return j[np.isin(j + 1, j)]


def _velocity_quiet(rows: np.ndarray, lo: int, hi: int) -> bool:
    return _centred(rows, lo, hi).size >= 40


def _assert_velocity_tracks(rows: np.ndarray, lo: int, hi: int) -> None:
    """The velocity estimate is finite over ticks [lo, hi) and, on settled ticks, follows
    central differences of y (their error: (w dt)^2/6 = 0.3 % at 2.6 krad/s, and 10 nm
    quantum / 2 dt = 1e-4 m/s)."""
    y, v = rows[:, layout.TEL_Y], rows[:, layout.TEL_V_HAT]
    assert np.all(np.isfinite(v[lo:hi]))
    j = _centred(rows, lo, hi)
    fd = (y[j + 1] - y[j - 1]) / (2 * DT)
    v_peak = float(np.max(np.abs(fd)))
    assert v_peak > 0.01  # the beam moves: there is something to estimate
    assert np.max(np.abs(v[j] - fd)) < 0.05 * v_peak


def _tracking_quiet(rows: np.ndarray, lo: int) -> bool:
    return _settled(rows, lo).size >= 100


def _assert_tracks(rows: np.ndarray, lo: int) -> None:
    j = _settled(rows, lo)
    assert j.size >= 20
    assert np.max(np.abs(rows[j, layout.TEL_Y] - rows[j, layout.TEL_XD])) < TRACKING_M


# --- mode off and disarming ------------------------------------------------------------


def _switch_off(mode: str, how: str) -> Callable[[], tuple[Engine, np.ndarray, int]]:
    """A run that holds (50 um closed loop, or 40 V open loop), then at tick k switches to
    mode off (``how="mode"``) or disarms (``how="disarm"``), and runs 400 ticks more."""
    traj = HOLD50 if mode == "closed_loop" else Trajectory(kind="hold")

    def hold_40v(engine: Engine) -> None:
        engine.publish_voltage(VoltageWave(kind="hold", offset_v=40.0, ramp_s=0.002))

    def run() -> tuple[Engine, np.ndarray, int]:
        before = hold_40v if mode == "open_loop" else None
        with _running(_cfg(), traj, mode, before_start=before) as (engine, _):
            _until(engine, 1000)
            seq = engine.set_mode("off") if how == "mode" else engine.set_armed(False)
            k = _applied(engine, seq)
            _until(engine, k + 400)
        rows = _rows(engine)
        _assert_changed_at(rows, k)
        return engine, rows, k

    return run


def _quiet_after_switch(r: tuple[Engine, np.ndarray, int]) -> bool:
    """The run shows the ramp: the hold had settled (a VM stall just before the switch can
    leave the output mid-transient, too near 0 V to show a ramp) and no slots were
    skipped after it."""
    _, rows, k = r
    return abs(rows[k - 1, layout.TEL_U]) > 1.5 * SLEW_V and _velocity_quiet(rows, k, rows.shape[0])


def test_mode_off_ramps_to_the_safe_value_and_stays_there() -> None:
    engine, rows, k = _rerun(
        _switch_off("closed_loop", "mode"),
        _quiet_after_switch,
        "while off",
    )
    status = engine.status()
    assert (status.mode, status.armed, status.state) == ("off", True, "stopped")
    assert np.all(_mode(rows[:k]) == layout.MODE_CLOSED_LOOP)
    assert np.all(_mode(rows[k:]) == layout.MODE_OFF)
    assert np.all(_armed(rows) == 1)
    _assert_ramps_to_safe(rows[:, layout.TEL_U], k)
    # The observer kept running while off: the estimate follows the released beam.
    _assert_velocity_tracks(rows, k, rows.shape[0])
    np.testing.assert_array_equal(
        rows[k:, layout.TEL_XD], HOLD50.offset_um * 1e-6
    )  # still reported
    assert np.all(_trip(rows) == layout.TRIP_NONE)
    assert isinstance(engine.driver, SimDriver) and engine.driver.output_v == 0.0


@pytest.mark.parametrize("mode", ["closed_loop", "open_loop"])
def test_disarming_ramps_to_the_safe_value_whatever_the_mode(mode: str) -> None:
    engine, rows, k = _rerun(
        _switch_off(mode, "disarm"),
        _quiet_after_switch,
        "while disarmed",
    )
    status = engine.status()
    assert (status.mode, status.armed, status.state) == (mode, False, "stopped")
    assert np.all(_armed(rows[:k]) == 1) and np.all(_armed(rows[k:]) == 0)
    assert np.all(
        _mode(rows) == (layout.MODE_CLOSED_LOOP if mode == "closed_loop" else layout.MODE_OPEN_LOOP)
    )
    if mode == "open_loop":
        assert rows[k - 1, layout.TEL_U] == pytest.approx(40.0, abs=1e-9)  # the voltage reference
    _assert_ramps_to_safe(rows[:, layout.TEL_U], k)
    _assert_velocity_tracks(rows, k, rows.shape[0])


def test_rearming_in_closed_loop_resumes_tracking_bumplessly() -> None:
    def run() -> tuple[np.ndarray, int, int]:
        with _running(_cfg(), HOLD50) as (engine, _):
            _until(engine, 1000)
            off = _applied(engine, engine.set_armed(False))
            _until(engine, off + 400)
            on = _applied(engine, engine.set_armed(True))
            _until(engine, on + 2000)
        rows = _rows(engine)
        _assert_changed_at(rows, off)
        assert np.all(_armed(rows[off:on]) == 0) and np.all(_armed(rows[on:]) == 1)
        return rows, off, on

    rows, off, on = _rerun(
        run,
        # The precondition too: the output held away from 0 V just before disarming (a
        # run where it was not, seen once in CI with a cold numba cache, shows no ramp).
        lambda r: (
            abs(r[0][r[1] - 1, layout.TEL_U]) > 1.5 * SLEW_V
            and _velocity_quiet(r[0], r[1], r[2])
            and _tracking_quiet(r[0], r[2] + 1500)
        ),
        "while disarmed or after re-arming",
    )
    u, y = rows[:, layout.TEL_U], rows[:, layout.TEL_Y]
    _assert_ramps_to_safe(u, off, on)
    # The observer ran while disarmed: its estimate is valid at the moment of re-arming,
    # so the law starts from the true state (no reset, no start from zero velocity).
    _assert_velocity_tracks(rows, off, on)
    assert np.all(np.isfinite(rows[on - 5 : on + 5, layout.TEL_V_HAT]))
    assert abs(y[on - 1] - 50e-6) > 5e-6  # the beam had moved away from the hold
    # No jump beyond the slew limit anywhere, the re-arming tick included.
    assert np.max(np.abs(np.diff(u))) <= SLEW_V + 1e-9
    assert u[on] != 0.0
    assert np.all(_armed(rows[on:]) == 1)
    _assert_tracks(rows, on + 1500)  # and it tracks again


# --- open loop -------------------------------------------------------------------------


def test_open_loop_plays_the_voltage_reference() -> None:
    wave = VoltageWave(kind="sine", amplitude_v=2.0, freq_rad_s=2500.0, ramp_s=0.005)
    with _running(_cfg(), Trajectory(kind="hold"), "open_loop") as (engine, _):
        _until(engine, 100)
        k = _applied(engine, engine.publish_voltage(wave))
        _until(engine, k + 2000)
    rows = _rows(engine)
    u, y = rows[:, layout.TEL_U], rows[:, layout.TEL_Y]
    assert np.all(_mode(rows) == layout.MODE_OPEN_LOOP)
    assert np.all(u[:k] == 0.0)  # the hold at 0 V until the wave was published
    # After the ramp-in (and the blend from the hold, as long): exactly the sine, from the
    # tick that applied it (the loop evaluates it at each tick's slot time).
    t = rows[:, layout.TEL_T]
    after = slice(k + 100, None)
    np.testing.assert_allclose(u[after], 2.0 * np.sin(2500.0 * (t[after] - t[k])), atol=1e-9)
    assert np.max(np.abs(u[after])) == pytest.approx(2.0, abs=2e-3)
    # The position responds (near resonance, several times the 2.7 um static deflection).
    assert np.ptp(y[k + 1000 :]) > 5e-6
    assert np.all(np.isfinite(rows[:, layout.TEL_V_HAT]))
    assert np.all(_trip(rows) == layout.TRIP_NONE)


def test_open_loop_requests_beyond_the_voltage_limits() -> None:
    cfg = _cfg(limits={"voltage_min_v": -10.0, "voltage_max_v": 10.0})
    with _running(cfg, Trajectory(kind="hold"), "open_loop") as (engine, _):
        for wave in (
            VoltageWave(kind="hold", offset_v=30.0),
            VoltageWave(kind="sine", amplitude_v=8.0, offset_v=-5.0),
            VoltageWave(kind="step", offset_v=0.0, target_v=-10.5),
        ):
            with pytest.raises(ConfigError) as info:
                engine.publish_voltage(wave)
            assert info.value.field == "voltage.amplitude_v"
            assert "[-10, 10] V" in info.value.reason
        # Past that check (as a faulty client of the parameter slot would be), the loop's
        # own clamp still holds the output inside the limits.
        vref = voltage_reference_array(VoltageWave(kind="hold", offset_v=30.0))
        k = _applied(engine, engine.params.set_voltage_reference(vref, 0.002))
        _until(engine, k + 400)
        limited = engine.stats().limited_ticks
    rows = _rows(engine)
    u = rows[:, layout.TEL_U]
    assert np.max(u) == 10.0 and np.min(u) >= -10.0
    clamped = (_bits(rows, 0, 0xFF) & layout.F_CLAMPED) != 0
    assert np.all(u[k + 100 :] == 10.0) and np.all(clamped[k + 100 :])
    assert not np.any(clamped[:k])
    assert limited >= 300


# --- trips -----------------------------------------------------------------------------


def test_clear_trip_returns_to_running_and_tracks_again() -> None:
    def run() -> tuple[Engine, np.ndarray, int, tuple[object, ...]]:
        with _running(_cfg(), HOLD20, faults=(("error_value", 300, 1),)) as (engine, _):
            _until(engine, 500)
            tripped = engine.status()
            c = _applied(engine, engine.clear_trip())
            cleared = engine.status()
            _until(engine, c + 2000)
        return engine, _rows(engine), c, (tripped, cleared)

    engine, rows, c, (tripped, cleared) = _rerun(
        run, lambda r: _tracking_quiet(r[1], r[2] + 1500), "after the clear"
    )
    assert (tripped.state, tripped.trip_reason, tripped.trip_tick) == (  # type: ignore[attr-defined]
        "tripped",
        "sensor fault",
        300,
    )
    assert (cleared.state, cleared.trip_reason) == ("running", "none")  # type: ignore[attr-defined]
    assert engine.status().trip_reason == "none"
    u = rows[:, layout.TEL_U]
    trip = _trip(rows)
    assert np.all(trip[:300] == layout.TRIP_NONE)
    assert np.all(trip[300:c] == layout.TRIP_SENSOR) and np.all(u[300:c] == 0.0)
    assert np.all(trip[c:] == layout.TRIP_NONE)
    assert np.max(np.abs(np.diff(u[c - 1 :]))) <= SLEW_V + 1e-9  # resumes from 0 V
    assert np.all(np.isfinite(rows[c:, layout.TEL_V_HAT]))  # the observer restarted cleanly
    _assert_tracks(rows, c + 1500)  # tracking the hold again


def test_clearing_while_the_fault_persists_trips_again_at_once() -> None:
    with _running(_cfg(), HOLD20, faults=(("error_value", 300, 10**6),)) as (engine, _):
        _until(engine, 500)
        assert engine.status().trip_tick == 300
        c = _applied(engine, engine.clear_trip())
        _until(engine, c + 100)
        status = engine.status()
    assert (status.state, status.trip_reason, status.trip_tick) == ("tripped", "sensor fault", c)
    rows = _rows(engine)
    assert np.all(rows[300:, layout.TEL_U] == 0.0)  # the output never left the safe value
    assert np.all(_trip(rows[300:]) == layout.TRIP_SENSOR)


# --- statistics ------------------------------------------------------------------------


def test_reset_stats_zeroes_the_counters_at_the_tick_it_applies() -> None:
    cfg = _cfg(loop={"sensor_fault_ticks": 3})
    with _running(cfg, HOLD20, faults=(("dropout", 200, 2),)) as (engine, drv):
        _until(engine, 400)
        before = engine.stats()
        k = _applied(engine, engine.reset_stats())
        _until(engine, k + 1)
        after = engine.stats()
        # A dropout after the reset counts from zero again.
        again = engine.status().tick + 400
        drv.inject("dropout", again, 1)
        _until(engine, again + 100)
        later = engine.stats()
    assert before.sensor_faults == 2 and before.ticks >= 400
    assert after.sensor_faults == 0 and after.ticks >= k + 1  # ticks keep counting
    assert later.sensor_faults == 1 and later.ticks >= again + 100
    assert engine.status().trip_reason == "none"
    rows = _rows(engine)
    status = _bits(rows, 8, 0xFF)
    assert list(np.flatnonzero(status)) == [200, 201, again]
    # The histograms restarted at tick k exactly: they hold the ticks from k on, while
    # the tick counter kept the total.
    n = engine.ticks_run
    assert int(engine.hist_late.sum()) == n - k
    assert int(engine.hist_compute.sum()) == n - k
    assert int(engine.arrays.stats[layout.ST_TICKS]) == n == rows.shape[0]


# --- live changes ----------------------------------------------------------------------


def _replay(
    cfg: RtctlConfig,
    slots: np.ndarray,
    k: int,
    refs: np.ndarray,
    gains: np.ndarray | None = None,
    sim: dict[str, object] | None = None,
    reanchor: bool = True,
) -> np.ndarray:
    """The paced loop's computation, replayed in plain order through the driver's and the
    tick's kernels for the slot sequence ``slots`` (``cfg``: the configuration the run
    started with), with a change taking effect at tick k:
    from reference_pair(refs[1]) to the pair ``refs`` (as the loop left it), or to
    ``gains``, with the observer re-anchored as the loop specifies (v_hat = w + h y kept;
    ``reanchor=False`` shows what would happen without). Returns (y, u, v_hat) per tick."""
    drv = SimDriver(cfg, build(SimDriverConfig, sim or {}))
    drv.open()
    model = modal_model(cfg.model)
    m, c = model.kernel_array(), gain_array(cfg, model)
    pair = reference_pair(refs[1]) if gains is None else refs
    obs = np.zeros(layout.O_SIZE)
    out = np.zeros((len(slots), 3))
    u_prev, last, trust = 0.0, -1, 1.0
    step = 1.0 / (cfg.loop.late_recover_s * cfg.loop.rate_hz)
    for i, slot in enumerate(int(x) for x in slots):
        if i == k and gains is None:
            pair = refs
        elif i == k and gains is not None:
            c = gains.copy()
            if reanchor:
                obs[layout.O_W] = obs[layout.O_V] - c[layout.C_H] * obs[layout.O_Y]
        y, _, _ = sim_read_position(drv.fstate, drv.istate, slot)
        elapsed = (slot - last) * DT if last >= 0 else DT
        trust = late_trust(trust, slot - last > 1, step)
        last = slot
        u, _, _, v_hat, _ = degraded_tick(
            slot * DT, elapsed, y, u_prev, u_prev, obs, pair, c, m, trust
        )
        sim_write_voltage(drv.fstate, drv.istate, slot, u)
        u_prev = u
        out[i] = (y, u, v_hat)
    return out


def test_a_new_trajectory_blends_in_without_a_jump() -> None:
    new = Trajectory(amplitude_um=30.0, freq_rad_s=2700.0, ramp_s=0.005)
    lo, hi = -20, 300  # the window around the change, in ticks from it

    def run() -> tuple[Engine, np.ndarray, int]:
        with _running(_cfg(), SINE20, sim=SMOOTH) as (engine, _):
            _until(engine, 600)
            k = _applied(engine, engine.publish(new))
            _until(engine, k + 400)
        return engine, _rows(engine), k

    def quiet(r: tuple[Engine, np.ndarray, int]) -> bool:
        return _settled(r[1], r[2] + lo, r[2] + hi, recover=True).size >= 50

    engine, rows, k = _rerun(run, quiet, "around the change")
    t, xd, u = rows[:, layout.TEL_T], rows[:, layout.TEL_XD], rows[:, layout.TEL_U]
    refs = engine.arrays.refs  # the loop's own pair: (new from tick k, the sine before it)
    assert refs[0, layout.R_T0] == t[k]  # the new trajectory starts at the applying tick
    assert (refs[0, layout.R_BLEND_T0], refs[0, layout.R_BLEND_S]) == (
        t[k],
        0.005,
    )  # blend: its ramp_s
    assert engine.trajectory == new
    # The reference is the specified blend, tick by tick.
    want = [reference_eval(float(x), refs[1])[0] for x in t[:k]]
    want += [reference_at(float(x), refs)[0] for x in t[k:]]
    np.testing.assert_array_equal(xd, np.array(want))
    # Continuous: no step larger than the blend's steepest slope allows over the slots
    # between two ticks, max(A0 w0, A1 w1 + 1.875 A1 / ramp) + 1.875 (A0 + A1) / blend.
    a0, w0, a1, w1, ramp = 20e-6, 2500.0, 30e-6, 2700.0, 0.005
    slope = max(a0 * w0, a1 * w1 + 1.875 * a1 / ramp) + 1.875 * (a0 + a1) / ramp
    gap = np.diff(rows[:, layout.TEL_SLOT])
    assert np.all(np.abs(np.diff(xd[200:])) <= slope * DT * gap[200:] * (1 + 1e-9))
    # The output never jumps around the change: on the settled ticks of the paced run...
    j = _settled(rows, k + lo, k + hi, recover=True)
    assert np.max(np.abs(u[j] - u[j - 1])) < 2.0
    # ...which computed exactly what the kernels compute for its slots...
    replay = _replay(engine.cfg, rows[:, layout.TEL_SLOT], k, refs, sim=SMOOTH)
    np.testing.assert_allclose(replay[:, 1], u, rtol=1e-9, atol=1e-12)
    # ...and on every tick of the same change over consecutive slots (1.0 V at most).
    slot_k = int(rows[k, layout.TEL_SLOT])
    ideal = _replay(engine.cfg, np.arange(slot_k + 400), slot_k, refs, sim=SMOOTH)
    assert np.max(np.abs(np.diff(ideal[slot_k + lo :, 1]))) < 2.0


def test_a_new_observer_gain_keeps_the_velocity_estimate_continuous() -> None:
    # A hold at 30 um: v_hat is ~0 throughout, while without re-anchoring w the change
    # would make v_hat = w + h y jump by (h_new - h_old) y = -5000 * 30 um = -0.15 m/s.
    # (A hold is also what a stall of this VM disturbs least.)
    hold = Trajectory(kind="hold", offset_um=30.0)
    cfg = _cfg()

    def run() -> tuple[Engine, np.ndarray, int]:
        with _running(cfg, hold, sim=SMOOTH) as (engine, _):
            _until(engine, 1000)
            controller = replace(engine.cfg.controller, {"observer_gain_rad_s": 5000.0})
            k = _applied(engine, engine.publish_gains(controller))
            _until(engine, k + 1000)
        return engine, _rows(engine), k

    def quiet(r: tuple[Engine, np.ndarray, int]) -> bool:
        # Tick k must be a plain observer step: after a skip the observer coasts, and the
        # coast re-anchors w by itself, which would hide what this test looks for.
        rows, k = r[1], r[2]
        return bool(np.isin([k, k + 1], _settled(rows)).all())

    engine, rows, k = _rerun(run, quiet, "right at the change")
    assert engine.cfg.controller.observer_gain_rad_s == 5000.0
    assert engine.arrays.gains[layout.C_H] == 5000.0  # the gains the loop uses
    v, y = rows[:, layout.TEL_V_HAT], rows[:, layout.TEL_Y]
    assert abs(y[k - 1] - 30e-6) < 0.1e-6
    # Continuous: the step at the change is no larger than the estimate's own sample-to-
    # sample steps on the settled ticks before it (the hold's v_hat: ~0.1 mm/s).
    j = _settled(rows, k - 300, k)
    noise = float(np.max(np.abs(v[j] - v[j - 1])))
    assert noise < 2e-3
    assert abs(v[k] - v[k - 1]) <= max(2 * noise, 1e-4)
    assert abs(v[k + 1] - v[k]) <= max(2 * noise, 1e-4)
    # The paced run computed exactly the specified sequence (re-anchoring at tick k),
    # where the same run without re-anchoring would have jumped by about 0.15 m/s.
    slots, gains = rows[:, layout.TEL_SLOT], engine.arrays.gains
    sim = {**SMOOTH, "start_um": hold.offset_um}
    replay = _replay(cfg, slots, k, engine.arrays.refs, gains, sim)
    np.testing.assert_allclose(replay[:, 2], v, rtol=1e-9, atol=1e-12)
    unanchored = _replay(cfg, slots, k, engine.arrays.refs, gains, sim, reanchor=False)
    assert abs(unanchored[k, 2] - v[k - 1]) > 0.1
    _assert_tracks(rows, k + 500)  # and it holds with the new gain
