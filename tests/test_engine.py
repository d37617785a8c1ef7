"""The paced loop on the simulated backend: trips, overruns, stop, tracking, parameters.

No test here asserts a timing figure of this shared machine (those belong to
bench/jitter.py); they assert what the loop did, tick by tick, from its telemetry.
"""

from __future__ import annotations

import numpy as np
import pytest
from support import LENIENT, LENIENT_LOOP, NO_RT

from drivers.sim import (
    FAULT_KINDS,
    SimDriver,
    SimDriverConfig,
    sim_read_position,
    sim_write_voltage,
)
from rtctl.config import RtctlConfig
from rtctl.engine.engine import Engine
from rtctl.engine.runner import RunReport, run_paced
from rtctl.errors import ConfigError
from rtctl.kernels.guard import late_trust
from rtctl.kernels.layout import O_SIZE, TEL_FLAGS, TEL_SEQ, TEL_SLOT, TEL_U, TEL_XD, TEL_Y
from rtctl.kernels.tick import degraded_tick
from rtctl.physics.controller import gain_array
from rtctl.physics.model import modal_model
from rtctl.physics.reference import Trajectory, reference_array, reference_pair
from rtctl.physics.sim import SimConfig, simulate
from rtctl.rt.realtime import RealtimeConfig
from rtctl.schema import build, replace

TRAJ = Trajectory(amplitude_um=20.0, freq_rad_s=2500.0)
HOLD = Trajectory(kind="hold", offset_um=20.0)  # holding 20 um takes ~15 V


def _cfg(**sections: dict[str, object]) -> RtctlConfig:
    return replace(RtctlConfig(), {**LENIENT, **sections})


def _run(
    cfg: RtctlConfig,
    traj: Trajectory,
    ticks: int,
    faults: tuple[tuple[str, int, int, float], ...] = (),
    options: SimDriverConfig | None = None,
) -> tuple[RunReport, np.ndarray, SimDriver]:
    drv = SimDriver(cfg, options or SimDriverConfig(start_um=traj.offset_um))
    drv.open()
    for kind, at, length, value in faults:
        drv.inject(kind, at, length, value)
    report, rows = run_paced(cfg, drv, traj, ticks / cfg.loop.rate_hz, NO_RT)
    assert report.telemetry_rows == ticks and report.telemetry_gaps == 0
    return report, rows, drv


@pytest.mark.parametrize(
    ("fault", "reason"),
    [("error_value", "sensor fault"), ("nan", "NaN sample"), ("write_fail", "output write failed")],
)
def test_a_fault_trips_to_the_safe_value_in_the_same_tick(fault: str, reason: str) -> None:
    report, rows, drv = _run(_cfg(), HOLD, 600, ((fault, 400, 1, 0.0),))
    status = report.status
    assert status.trip_reason == reason
    assert status.trip_tick == 400
    u = rows[:, TEL_U]
    assert abs(u[399]) > 10.0  # holding 20 um before the fault
    assert np.all(u[400:] == 0.0)  # safe from the tripping tick on, while still ticking
    assert rows[-1, TEL_SEQ] == 599
    assert drv.output_v == 0.0  # and the simulated amplifier holds 0 V


def test_a_write_that_fails_is_retried_safe_next_tick() -> None:
    _, rows, drv = _run(_cfg(), HOLD, 500, (("write_fail", 300, 1, 0.0),))
    assert drv.output_v == 0.0
    assert (int(rows[300, TEL_FLAGS]) >> 16) & 0xFF == 6  # TRIP_WRITE recorded in the row


def test_position_limit_trip() -> None:
    """An amplifier with 4x the configured gain makes the loop unstable: the tip swings
    out and the position limit trips it."""
    cfg = _cfg(limits={"position_limit_um": 30.0})
    opts = build(SimDriverConfig, {"amplifier_gain_ratio": 4.0, "start_um": 20.0})
    report, rows, _ = _run(cfg, HOLD, 2000, options=opts)
    status = report.status
    assert status.trip_reason == "position limit"
    k = status.trip_tick
    assert abs(rows[k, TEL_Y]) > 30e-6 >= abs(rows[k - 1, TEL_Y])
    assert np.all(rows[k:, TEL_U] == 0.0)


def test_sensor_dropouts_are_tolerated_up_to_the_configured_count() -> None:
    cfg = _cfg(loop={**LENIENT_LOOP, "sensor_fault_ticks": 3})  # type: ignore[dict-item]
    report, rows, _ = _run(cfg, HOLD, 600, (("dropout", 200, 2, 0.0),))
    assert report.status.trip_reason == "none"
    assert report.stats.sensor_faults == 2
    np.testing.assert_array_equal(rows[200:202, TEL_U], rows[199, TEL_U])  # output held
    report, rows, _ = _run(cfg, HOLD, 600, (("dropout", 200, 5, 0.0),))
    assert report.status.trip_reason == "sensor fault"
    assert report.status.trip_tick == 202


def test_a_stuck_sensor_never_drives_the_output_beyond_its_limits() -> None:
    """Even with the frozen-sample and innovation checks off (tests/test_safety.py has
    them on), the law driving against a stuck sensor stays within range and slew."""
    guards_off = {**LENIENT_LOOP, "frozen_min_ticks": 0, "innovation_limit_um": 0.0}
    cfg = _cfg(limits={"voltage_min_v": -40.0, "voltage_max_v": 40.0}, loop=guards_off)
    _, rows, _ = _run(cfg, TRAJ, 2000, (("stuck", 500, 1500, 0.0),))
    u = rows[:, TEL_U]
    assert np.max(u) <= 40.0 and np.min(u) >= -40.0
    assert np.max(np.abs(np.diff(u))) <= 20.0 + 1e-9  # the slew limit held too


def test_an_injected_stall_is_detected_and_trips_on_overrun() -> None:
    # A 20 ms stall (400 slots) against a 200-slot threshold: far beyond this VM's own
    # hiccups (a few ms at worst), so the trip is the injected stall's.
    cfg = _cfg(
        loop={"trip_consecutive_misses": 200, "max_miss_fraction": 1.0, "max_late_fraction": 1.0}
    )
    report, rows, _ = _run(cfg, HOLD, 1500, (("stall", 1000, 1, 20000.0),))
    stats, status = report.stats, report.status
    assert stats.skipped_slots >= 390
    assert stats.max_consecutive_missed >= 390
    assert stats.late_max_us >= 19000.0  # the tick after the stall woke ~20 ms late
    assert status.trip_reason == "overrun"
    assert status.trip_tick in (1000, 1001)
    k = status.trip_tick
    assert abs(rows[k - 1, TEL_U]) > 10.0
    assert np.all(rows[k:, TEL_U] == 0.0)
    assert rows[1001, TEL_SLOT] - rows[1000, TEL_SLOT] >= 390  # the slots it skipped


def test_a_stall_without_the_overrun_trip_is_counted_and_survived() -> None:
    report, rows, _ = _run(_cfg(), HOLD, 1500, (("stall", 1000, 1, 2000.0),))
    assert report.status.trip_reason == "none"
    assert report.stats.skipped_slots >= 39
    assert abs(rows[-1, TEL_Y] - 20e-6) < 0.5e-6  # back on the hold after the stall


def _replay(cfg: RtctlConfig, traj: Trajectory, slots: np.ndarray) -> np.ndarray:
    """The paced loop's tick sequence, replayed in plain order through the driver's and
    the tick's kernels for the given slot numbers: (y, u, xd) per tick. Skipped slots are
    integrated by the driver with the held voltage; the observer gets the elapsed time."""
    drv = SimDriver(cfg)
    drv.open()
    model = modal_model(cfg.model)
    m, c = model.kernel_array(), gain_array(cfg, model)
    ref = reference_pair(reference_array(traj, cfg.loop.rate_hz))
    obs = np.zeros(O_SIZE)
    dt = cfg.loop.dt_s
    out = np.zeros((len(slots), 3))
    u_prev, last, trust = 0.0, -1, 1.0
    step = 1.0 / (cfg.loop.late_recover_s * cfg.loop.rate_hz)
    for k, slot in enumerate(slots):
        y, status, _ = sim_read_position(drv.fstate, drv.istate, int(slot))
        assert status == 0
        elapsed = (slot - last) * dt if last >= 0 else dt
        trust = late_trust(trust, slot - last > 1, step)
        u, _, xd, _, _ = degraded_tick(slot * dt, elapsed, y, u_prev, u_prev, obs, ref, c, m, trust)
        last = slot
        sim_write_voltage(drv.fstate, drv.istate, int(slot), u)
        u_prev = u
        out[k] = (y, u, xd)
    return out


def test_the_paced_loop_computes_its_specified_sequence_across_skipped_slots() -> None:
    """The telemetry of a run that skipped slots (an injected stall guarantees some, this
    VM adds its own) equals the replay of the same slot sequence."""
    cfg = _cfg()
    _, rows, _ = _run(cfg, TRAJ, 1200, (("stall", 500, 1, 1000.0),))
    slots = rows[:, TEL_SLOT]
    assert np.max(np.diff(slots)) >= 20  # the 1 ms stall
    replay = _replay(cfg, TRAJ, slots)
    np.testing.assert_array_equal(rows[:, TEL_Y], replay[:, 0])
    np.testing.assert_allclose(rows[:, TEL_U], replay[:, 1], rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(rows[:, TEL_XD], replay[:, 2])


def test_without_missed_deadlines_the_paced_loop_is_the_offline_simulation() -> None:
    """The sequence the paced loop computes, for consecutive slots (no deadline missed),
    is the offline simulation's, to rounding: one implementation of the physics. With the
    test above, the paced loop with no missed deadline tracks exactly as rtctl sim does."""
    cfg = RtctlConfig()
    offline = simulate(cfg, TRAJ, SimConfig(seconds=0.05)).trace
    replay = _replay(cfg, TRAJ, np.arange(1000))
    np.testing.assert_array_equal(replay[:, 0], offline[:, 3])  # y
    np.testing.assert_allclose(replay[:, 1], offline[:, 6], rtol=1e-9, atol=1e-12)  # u
    np.testing.assert_array_equal(replay[:, 2], offline[:, 4])  # xd


def test_a_stop_request_ends_the_loop_within_a_millisecond_of_ticks() -> None:
    cfg = _cfg()
    drv = SimDriver(cfg)
    engine = Engine(cfg, drv, HOLD, NO_RT)
    engine.start()  # runs until stopped
    assert engine.wait_for("tick", 200)
    tick_at_request = engine.status().tick
    engine.request_stop()
    assert engine.wait(5.0)
    ticks_after = engine.status().tick - tick_at_request
    assert ticks_after <= 20  # 20 ticks = 1 ms at 20 kHz
    assert engine.status().state == "stopped"
    assert drv.output_v == 0.0  # the loop's last write was the safe value
    engine.stop()


def _publish_step_run() -> tuple[int, np.ndarray]:
    cfg = _cfg()
    drv = SimDriver(cfg, SimDriverConfig(start_um=20.0))
    engine = Engine(cfg, drv, HOLD, NO_RT)
    engine.start()
    assert engine.wait_for("tick", 400)
    seq = engine.publish(Trajectory(kind="step", offset_um=20.0, target_um=40.0, ramp_s=0.005))
    assert engine.wait_for("param", seq)
    applied = engine.status().param_tick
    assert engine.wait_for("tick", applied + 300)
    engine.stop()
    return applied, engine.ring.drain()


def test_published_parameters_apply_at_a_tick_boundary() -> None:
    for _ in range(5):  # a VM stall right at the change would hide the boundary: retry
        applied, rows = _publish_step_run()
        if np.all(np.diff(rows[applied - 2 : applied + 2, TEL_SLOT]) == 1):
            break
    else:  # seen in CI with a cold numba cache: compiling beside the loop starves it
        pytest.skip("the VM skipped slots at the change in all 5 runs")
    assert applied > 0
    before, after = rows[applied - 1], rows[applied:]
    assert before[TEL_XD] == pytest.approx(20e-6)  # the hold, up to the applying tick
    assert after[0, TEL_XD] == pytest.approx(20e-6)  # the step starts where the hold was
    assert after[-1, TEL_XD] == pytest.approx(40e-6)
    assert rows[applied + 1, TEL_XD] > 20e-6  # and moves from the next tick on
    # No jump in the output at the change: C2-smooth step, same gains.
    assert np.all(np.diff(rows[applied - 2 : applied + 2, TEL_SLOT]) == 1)
    assert np.max(np.abs(np.diff(rows[applied - 2 : applied + 2, TEL_U]))) < 0.5


def test_the_loop_runs_without_realtime_settings_and_says_what_it_lacks() -> None:
    cfg = _cfg()
    drv = SimDriver(cfg)
    drv.open()
    wants_all = RealtimeConfig(cpus=(99,))  # a CPU this machine lacks: refused, reported
    report, _ = run_paced(cfg, drv, HOLD, 0.01, wants_all)
    assert report.stats.ticks == 200
    assert any(lack.startswith("affinity") for lack in report.realtime_lacks)


def test_fault_kinds_are_validated() -> None:
    drv = SimDriver(RtctlConfig())
    drv.open()
    assert "stall" in FAULT_KINDS
    with pytest.raises(ConfigError, match=r"fault\.kind"):
        drv.inject("meltdown", 10)
