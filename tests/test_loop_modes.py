"""Loop modes, arming, trip clearing, statistics reset and live changes, on the real paced
loop (rtctl.engine.Engine) driving the simulated plant (drivers.sim.SimDriver).

Every assertion is read from the loop's telemetry (one row per tick) and its status, never
from this shared VM's timing. This VM skips single slots often (every few ms under load),
and the first ticks after a skip carry the observer's restart transient (a few volts for
two or three ticks: see ``_settled``). Sample-to-sample comparisons therefore use settled
ticks only, and a test that must see one particular tick settled reruns (a few times).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np
import pytest

from drivers.sim import SimDriver, SimDriverConfig
from rtctl.config import RtctlConfig
from rtctl.engine import Engine
from rtctl.errors import ConfigError
from rtctl.kernels.layout import (
    C_H,
    F_CLAMPED,
    MODE_CLOSED_LOOP,
    MODE_OFF,
    MODE_OPEN_LOOP,
    R_BLEND_S,
    R_BLEND_T0,
    R_T0,
    TEL_FLAGS,
    TEL_SEQ,
    TEL_SLOT,
    TEL_T,
    TEL_U,
    TEL_V_HAT,
    TEL_XD,
    TEL_Y,
    TRIP_NONE,
    TRIP_SENSOR,
)
from rtctl.kernels.reference import reference_at, reference_eval
from rtctl.realtime import RealtimeConfig
from rtctl.reference import Trajectory, VoltageWave, voltage_reference_array
from rtctl.schema import build, replace

NO_RT = RealtimeConfig(sched_fifo=False, lock_memory=False, cpu_dma_latency=False)
LENIENT = {"loop": {"trip_consecutive_misses": 0, "max_miss_fraction": 1.0}}
DT = 1.0 / 20000.0
SLEW_V = 20.0  # default limits.slew_v_per_s = 4e5 V/s, at 20 kHz
HOLD50 = Trajectory(kind="hold", offset_um=50.0)  # holding 50 um takes well over 20 V
HOLD20 = Trajectory(kind="hold", offset_um=20.0)
SINE20 = Trajectory(amplitude_um=20.0, freq_rad_s=2500.0, ramp_s=0.01)
# Without RT privileges the loop thread is SCHED_OTHER: when the test's thread shares its
# CPU, a publish (~1 ms of Python for publish_gains) starves the loop, and the tick that
# applies the change follows skipped slots. So the loop is pinned to one CPU and the test's
# thread to the others (no privilege needed), as a deployment isolates the loop's core;
# other processes may still preempt the loop, hence the retries.
RETRIES = 8
SETTLE = 6  # ticks after a skipped slot before sample-to-sample comparisons resume
TRACKING_M = 0.5e-6  # "tracks": within 0.5 um (VM stalls included; the hold error is 20 um)
# An ideal sensor (no 10 nm quantum), where a test looks for a jump in a smooth signal: the
# quantum makes the output chatter by up to ~1.5 V per sample at the default gains.
SMOOTH = {"sensor": {"resolution_nm": 0.0}}


def _cfg(**sections: dict[str, object]) -> RtctlConfig:
    loop = {**LENIENT["loop"], **sections.pop("loop", {})}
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
    """An engine running until the block ends (stopped even if the block fails)."""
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


def _until(engine: Engine, tick: int) -> None:
    assert engine.wait_for("tick", tick), f"the loop did not reach tick {tick}"


def _applied(engine: Engine, seq: int) -> int:
    tick = engine.applied_tick(seq)
    assert tick is not None, f"parameter set {seq} was not taken"
    return tick


def _rows(engine: Engine) -> np.ndarray:
    """Every telemetry row of the (stopped) run, row i being tick i."""
    rows = engine.ring.drain()
    np.testing.assert_array_equal(rows[:, TEL_SEQ], np.arange(rows.shape[0]))
    return rows


def _bits(rows: np.ndarray, shift: int, mask: int) -> np.ndarray:
    return (rows[:, TEL_FLAGS].astype(np.int64) >> shift) & mask


def _mode(rows: np.ndarray) -> np.ndarray:
    return _bits(rows, 24, 0x3)


def _armed(rows: np.ndarray) -> np.ndarray:
    return _bits(rows, 26, 0x1)


def _trip(rows: np.ndarray) -> np.ndarray:
    return _bits(rows, 16, 0xFF)


def _settled(rows: np.ndarray, settle: int = SETTLE) -> np.ndarray:
    """Per tick j: True if ticks j - settle .. j ran in consecutive slots.

    After a skipped slot the observer coasts and restarts; its first steps then carry an
    error (see the report on rtctl/kernels/observer.py, observer_coast), which shows as a
    voltage kick of a few volts over the next two or three ticks. Those are excluded."""
    bad = np.concatenate([[0], np.cumsum(np.diff(rows[:, TEL_SLOT]) != 1)])
    out = np.zeros(rows.shape[0], dtype=bool)
    out[settle:] = bad[settle:] == bad[:-settle]
    return out


def _assert_ramps_to_safe(u: np.ndarray, k: int, end: int | None = None) -> None:
    """From tick k on the output goes to 0 V by the slew limit, then stays there (up to
    tick ``end``)."""
    assert abs(u[k - 1]) > 1.5 * SLEW_V  # far enough from 0 V to show the ramp
    steps = math.ceil(abs(u[k - 1]) / SLEW_V)
    for j in range(k, k + steps):
        want = math.copysign(max(abs(u[j - 1]) - SLEW_V, 0.0), u[j - 1])
        assert u[j] == pytest.approx(want, abs=1e-9)
    assert np.all(u[k + steps - 1 : end] == 0.0)


def _velocity_tracks(rows: np.ndarray, lo: int, hi: int) -> None:
    """The velocity estimate follows the measured motion over ticks [lo, hi): central
    differences of y (error (w dt)^2/6 = 0.3 % at 2.6 krad/s, 10 nm quantum ~1e-4 m/s)."""
    y, v = rows[:, TEL_Y], rows[:, TEL_V_HAT]
    assert np.all(np.isfinite(v[lo:hi]))
    j = np.arange(lo + 1, hi - 1)
    ok = _settled(rows)[j + 1]
    assert np.count_nonzero(ok) >= 50
    fd = (y[j + 1] - y[j - 1]) / (2 * DT)
    v_peak = float(np.max(np.abs(fd[ok])))
    assert v_peak > 0.01  # the beam moves: there is something to estimate
    assert np.max(np.abs(v[j][ok] - fd[ok])) < 0.05 * v_peak


# --- mode off and disarming ------------------------------------------------------------


def test_mode_off_ramps_to_the_safe_value_and_stays_there() -> None:
    with _running(_cfg(), HOLD50) as (engine, drv):
        _until(engine, 1000)
        k = _applied(engine, engine.set_mode("off"))
        _until(engine, k + 400)
    status = engine.status()
    assert (status.mode, status.armed, status.state) == ("off", True, "stopped")
    rows = _rows(engine)
    assert np.all(_mode(rows[:k]) == MODE_CLOSED_LOOP)
    assert np.all(_mode(rows[k:]) == MODE_OFF)
    assert np.all(_armed(rows) == 1)
    u = rows[:, TEL_U]
    _assert_ramps_to_safe(u, k)
    # The observer kept running while off: the estimate follows the released beam.
    _velocity_tracks(rows, k, rows.shape[0])
    np.testing.assert_array_equal(rows[k:, TEL_XD], HOLD50.offset_um * 1e-6)  # still reported
    assert np.all(_trip(rows) == TRIP_NONE)
    assert drv.output_v == 0.0


def _hold_40v(engine: Engine) -> None:
    engine.publish_voltage(VoltageWave(kind="hold", offset_v=40.0, ramp_s=0.002))


@pytest.mark.parametrize("mode", ["closed_loop", "open_loop"])
def test_disarming_ramps_to_the_safe_value_whatever_the_mode(mode: str) -> None:
    traj = HOLD50 if mode == "closed_loop" else Trajectory(kind="hold")
    before = _hold_40v if mode == "open_loop" else None
    with _running(_cfg(), traj, mode, before_start=before) as (engine, _):
        _until(engine, 1000)
        k = _applied(engine, engine.set_armed(False))
        _until(engine, k + 400)
    status = engine.status()
    assert (status.mode, status.armed, status.state) == (mode, False, "stopped")
    rows = _rows(engine)
    assert np.all(_armed(rows[:k]) == 1) and np.all(_armed(rows[k:]) == 0)
    assert np.all(_mode(rows) == (MODE_CLOSED_LOOP if mode == "closed_loop" else MODE_OPEN_LOOP))
    if mode == "open_loop":
        assert rows[k - 1, TEL_U] == pytest.approx(40.0, abs=1e-9)  # the voltage reference
    _assert_ramps_to_safe(rows[:, TEL_U], k)
    _velocity_tracks(rows, k, rows.shape[0])


def test_rearming_in_closed_loop_resumes_tracking_bumplessly() -> None:
    with _running(_cfg(), HOLD50) as (engine, _):
        _until(engine, 1000)
        off = _applied(engine, engine.set_armed(False))
        _until(engine, off + 200)
        on = _applied(engine, engine.set_armed(True))
        _until(engine, on + 2000)
    rows = _rows(engine)
    u, y, xd = rows[:, TEL_U], rows[:, TEL_Y], rows[:, TEL_XD]
    _assert_ramps_to_safe(u, off, on)
    # The observer ran while disarmed: its estimate is valid at the moment of re-arming,
    # so the law starts from the true state (no reset, no start from zero velocity).
    _velocity_tracks(rows, off, on)
    assert np.all(np.isfinite(rows[on - 5 : on + 5, TEL_V_HAT]))
    assert abs(y[on - 1] - 50e-6) > 5e-6  # the beam had moved away from the hold
    # No jump beyond the slew limit anywhere, the re-arming tick included.
    assert np.max(np.abs(np.diff(u))) <= SLEW_V + 1e-9
    assert u[on] != 0.0 and abs(u[on] - u[on - 1]) <= SLEW_V + 1e-9
    # And it tracks again.
    assert np.max(np.abs(y[-200:] - xd[-200:])) < TRACKING_M
    assert np.all(_armed(rows[on:]) == 1)


# --- open loop -------------------------------------------------------------------------


def test_open_loop_plays_the_voltage_reference() -> None:
    wave = VoltageWave(kind="sine", amplitude_v=2.0, freq_rad_s=2500.0, ramp_s=0.005)
    with _running(_cfg(), Trajectory(kind="hold"), "open_loop") as (engine, _):
        _until(engine, 100)
        k = _applied(engine, engine.publish_voltage(wave))
        _until(engine, k + 2000)
    rows = _rows(engine)
    u, y = rows[:, TEL_U], rows[:, TEL_Y]
    assert np.all(_mode(rows) == MODE_OPEN_LOOP)
    assert np.all(u[:k] == 0.0)  # the hold at 0 V until the wave was published
    # After the ramp-in (and the blend from the hold, as long): exactly the sine, from the
    # tick that applied it.
    t = rows[:, TEL_T]
    after = slice(k + 100, None)
    np.testing.assert_allclose(u[after], 2.0 * np.sin(2500.0 * (t[after] - t[k])), atol=1e-9)
    assert np.max(np.abs(u[after])) == pytest.approx(2.0, abs=2e-3)
    # The position responds (near resonance, several times the 2.7 um static deflection).
    assert np.ptp(y[k + 1000 :]) > 5e-6
    assert np.all(_trip(rows) == TRIP_NONE)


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
        # Past the check (as a buggy client of the parameter slot would be), the loop's
        # own clamp still holds the output inside the limits.
        vref = voltage_reference_array(VoltageWave(kind="hold", offset_v=30.0))
        k = _applied(engine, engine.params.set_voltage_reference(vref, 0.002))
        _until(engine, k + 400)
        limited = engine.stats().limited_ticks
    rows = _rows(engine)
    u = rows[:, TEL_U]
    assert np.max(u) == 10.0 and np.min(u) >= -10.0
    clamped = (_bits(rows, 0, 0xFF) & F_CLAMPED) != 0
    assert np.all(u[k + 100 :] == 10.0) and np.all(clamped[k + 100 :])
    assert not np.any(clamped[:k])
    assert limited >= 300


# --- trips -----------------------------------------------------------------------------


def test_clear_trip_returns_to_running_and_tracks_again() -> None:
    with _running(_cfg(), HOLD20, faults=(("error_value", 300, 1),)) as (engine, _):
        _until(engine, 500)
        tripped = engine.status()
        c = _applied(engine, engine.clear_trip())
        cleared = engine.status()
        _until(engine, c + 2000)
    final = engine.status()
    assert (tripped.state, tripped.trip_reason, tripped.trip_tick) == (
        "tripped",
        "sensor fault",
        300,
    )
    assert (cleared.state, cleared.trip_reason) == ("running", "none")
    assert final.trip_reason == "none"
    rows = _rows(engine)
    u, y, xd = rows[:, TEL_U], rows[:, TEL_Y], rows[:, TEL_XD]
    trip = _trip(rows)
    assert np.all(trip[:300] == TRIP_NONE)
    assert np.all(trip[300:c] == TRIP_SENSOR) and np.all(u[300:c] == 0.0)
    assert np.all(trip[c:] == TRIP_NONE)
    assert np.max(np.abs(np.diff(u[c - 1 :]))) <= SLEW_V + 1e-9  # resumes from 0 V
    assert np.max(np.abs(y[-200:] - xd[-200:])) < TRACKING_M  # tracking the hold again


def test_clearing_while_the_fault_persists_trips_again_at_once() -> None:
    with _running(_cfg(), HOLD20, faults=(("error_value", 300, 10**6),)) as (engine, _):
        _until(engine, 500)
        assert engine.status().trip_tick == 300
        c = _applied(engine, engine.clear_trip())
        _until(engine, c + 100)
        status = engine.status()
    assert (status.state, status.trip_reason, status.trip_tick) == ("tripped", "sensor fault", c)
    rows = _rows(engine)
    assert np.all(rows[300:, TEL_U] == 0.0)  # the output never left the safe value
    assert np.all(_trip(rows[300:]) == TRIP_SENSOR)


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
    # The histograms restarted at tick k exactly: they hold the ticks from k on.
    n = engine.ticks_run
    assert int(engine.hist_late.sum()) == n - k
    assert int(engine.hist_compute.sum()) == n - k
    assert int(engine.stats_array[0]) == n


# --- live changes ----------------------------------------------------------------------


def test_a_new_trajectory_blends_in_without_a_jump() -> None:
    new = Trajectory(amplitude_um=30.0, freq_rad_s=2700.0, ramp_s=0.005)
    for _ in range(RETRIES):  # a skipped slot right at the change would hide what it did
        with _running(_cfg(), SINE20, sim=SMOOTH) as (engine, _):
            _until(engine, 600)
            k = _applied(engine, engine.publish(new))
            _until(engine, k + 400)
        rows = _rows(engine)
        settled = _settled(rows)
        if np.all(settled[k : k + 3]):
            break
    t, xd, u = rows[:, TEL_T], rows[:, TEL_XD], rows[:, TEL_U]
    refs = engine.refs  # the loop's own pair: (new from tick k, the sine before it)
    assert refs[0, R_T0] == t[k]  # the new trajectory starts at the applying tick
    assert (refs[0, R_BLEND_T0], refs[0, R_BLEND_S]) == (t[k], 0.005)  # blend: its ramp_s
    # The reference is the specified blend, tick by tick.
    want = [reference_eval(float(x), refs[1])[0] for x in t[:k]]
    want += [reference_at(float(x), refs)[0] for x in t[k:]]
    np.testing.assert_array_equal(xd, np.array(want))
    # Continuous: no step larger than the blend's steepest slope allows over the slots
    # between two ticks, max(A0 w0, A1 w1 + 1.875 A1 / ramp) + 1.875 (A0 + A1) / blend.
    a0, w0, a1, w1, ramp = 20e-6, 2500.0, 30e-6, 2700.0, 0.005
    slope = max(a0 * w0, a1 * w1 + 1.875 * a1 / ramp) + 1.875 * (a0 + a1) / ramp
    gap = np.diff(rows[:, TEL_SLOT])
    assert np.all(np.abs(np.diff(xd[200:])) <= slope * DT * gap[200:] * (1 + 1e-9))
    assert abs(xd[k] - xd[k - 1]) <= 1.01 * a0 * w0 * DT * gap[k - 1]  # as the old sine
    # The output never jumps around the change (settled ticks).
    lo, hi = k - 20, k + 300
    pairs = np.arange(lo, hi)[settled[lo:hi]]  # u[j] - u[j - 1], slots consecutive
    assert pairs.size > 200  # and k among them, unless every retry had a skip at k
    assert np.max(np.abs(u[pairs] - u[pairs - 1])) < 2.0
    assert engine.trajectory == new


def test_a_new_observer_gain_keeps_the_velocity_estimate_continuous() -> None:
    # Offset so that y is never near 0: without re-anchoring w, the change would make
    # v_hat = w + h y jump by (h_new - h_old) y, at least 5000 * 5 um = 25 mm/s here.
    traj = Trajectory(amplitude_um=20.0, freq_rad_s=2500.0, offset_um=25.0, ramp_s=0.01)
    for _ in range(RETRIES):
        with _running(_cfg(), traj, sim=SMOOTH) as (engine, _):
            _until(engine, 600)
            controller = replace(engine.cfg.controller, {"observer_gain_rad_s": 5000.0})
            k = _applied(engine, engine.publish_gains(controller))
            _until(engine, k + 400)
        rows = _rows(engine)
        settled = _settled(rows)
        if np.all(settled[k : k + 3]):
            break
    else:
        pytest.skip(f"the applying tick followed a skipped slot in all {RETRIES} runs")
    assert engine.cfg.controller.observer_gain_rad_s == 5000.0
    assert engine.gains[C_H] == 5000.0  # the loop's gains in use
    v, y = rows[:, TEL_V_HAT], rows[:, TEL_Y]
    assert np.min(y[k - 100 : k]) > 4e-6
    # Second differences of v_hat, over settled ticks: a smooth estimate changes them by
    # about A w^3 dt^2 = 0.8 mm/s (20 um at 2500 rad/s).
    j = np.arange(300, rows.shape[0] - 1)
    j = j[settled[j + 1]]  # v[j-1], v[j], v[j+1] in consecutive slots, past any restart
    d2 = np.abs(v[j + 1] - 2 * v[j] + v[j - 1])
    smooth = float(np.max(d2[j < k - 1]))  # entirely before the change
    assert smooth < 2e-3
    at_change = d2[(j >= k - 1) & (j <= k + 1)]  # the ones that involve v_hat[k]
    assert at_change.size == 3
    assert np.max(at_change) < 2 * smooth
    assert abs(v[k] - v[k - 1]) < 0.2 * 5000.0 * float(np.min(y[k - 100 : k]))
    assert np.max(np.abs(y[k + 300 :] - rows[k + 300 :, TEL_XD])) < TRACKING_M  # tracking
