"""The real-time engine: one thread running the compiled paced loop on a driver.

The engine owns every array the loop touches (control words, statistics, histograms,
parameter slot, telemetry ring) and starts one thread that applies the real-time setup to
itself, then calls the compiled loop, which releases the GIL for as long as it runs. The
rest of the process (CLI, service, tests) reads statistics live, publishes new parameter
sets and drains telemetry without ever making the loop wait.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rtctl.config import ControllerConfig, RtctlConfig
from rtctl.driver.base import Driver
from rtctl.engine.loopstats import LoopStats, loop_stats
from rtctl.engine.params import MODES, LoopParams, ParamState
from rtctl.engine.shm import ParamSlot, TelemetryRing
from rtctl.errors import ConfigError, EngineError
from rtctl.kernels.layout import (
    CTL_ARMED,
    CTL_MODE,
    CTL_PARAM_SEQ,
    CTL_PARAM_TICK,
    CTL_SIZE,
    CTL_STATE,
    CTL_STOP,
    CTL_TICK,
    CTL_TRIP_REASON,
    CTL_TRIP_TICK,
    EV_A,
    EV_B,
    EV_C,
    EV_D,
    EV_KIND,
    EV_SIZE,
    EV_TICK,
    EVENT_ARMED,
    EVENT_MODE,
    EVENT_OVERRUN_BURST,
    EVENT_TRIP,
    EVENT_TRIP_CLEARED,
    LOOP_IDLE,
    LOOP_STOPPED,
    LOOP_TRIPPED,
    LP_FROZEN_BAND_M,
    LP_FROZEN_MOTION_M,
    LP_INNOVATION_M,
    LP_LATE_DECAY,
    LP_MAX_LATE_FRACTION,
    LP_POSITION_LIMIT_M,
    LP_SAFE_V,
    LP_SIZE,
    LP_TRUST_STEP,
    LV_SIZE,
    LV_TRIP_LIMIT,
    LV_TRIP_UNIT,
    LV_TRIP_VALUE,
    LV_U,
    LV_XD,
    LV_Y,
    O_SIZE,
    P_SIZE,
    ST_SIZE,
    TEL_SIZE,
    TM_BURST_SLOTS,
    TM_COMPUTE_BIN_NS,
    TM_FROZEN_TICKS,
    TM_LATE_BIN_NS,
    TM_MAX_TICKS,
    TM_PERIOD_NS,
    TM_SENSOR_TICKS,
    TM_SIZE,
    TM_SPIN_NS,
    TM_TRIP_CONSECUTIVE,
    TM_WINDOW_MAX,
    TM_WINDOW_TICKS,
    TRIP_NAMES,
    TU_FRACTION,
    TU_M,
    TU_SLOTS,
    TU_TICKS,
    TU_V,
)
from rtctl.kernels.paced import control_load, control_store, paced_loop
from rtctl.physics.controller import gain_array
from rtctl.physics.model import modal_model
from rtctl.physics.reference import (
    Trajectory,
    VoltageWave,
    reference_array,
    reference_pair,
    voltage_reference_array,
)
from rtctl.rt.realtime import RealtimeConfig, RealtimeSetup, apply_realtime, name_thread
from rtctl.schema import replace, to_dict

__all__ = ["COMPUTE_BIN_NS", "LATE_BIN_NS", "MIN_BLEND_S", "Engine", "EngineStatus", "LoopEvent"]

LATE_BIN_NS = 100  # lateness histogram: 100 ns bins up to 2 ms
LATE_BINS = 20000
COMPUTE_BIN_NS = 20  # compute histogram: 20 ns bins up to 100 us
COMPUTE_BINS = 5000
_START_TIMEOUT_S = 30.0  # includes compiling the loop for this driver on first use
_STATE_NAMES = ("idle", "running", "tripped", "stopped")
_MODE_NAMES = ("off", "open_loop", "closed_loop")
EVENT_RING_ROWS = 1024  # the publisher drains every 40 ms; bursts are >= 1 ms apart
# The shortest blend into a new reference: over 2 ms a 20 um change needs accelerations of
# the order of the Table 3 sines' own, where 0 s would be a 13 V jump in one slot.
MIN_BLEND_S = 0.002
# Trip value units as the operator reads them: (name, factor from the loop's SI value).
_UNITS = {
    TU_M: ("um", 1e6),
    TU_TICKS: ("ticks", 1.0),
    TU_SLOTS: ("slots", 1.0),
    TU_FRACTION: ("fraction", 1.0),
    TU_V: ("V", 1.0),
}


@dataclass(frozen=True)
class LoopEvent:
    """Something the loop did, stamped with the exact tick it happened at (the loop writes
    it to its event ring in that tick; docs/protocol.md lists kinds and details)."""

    kind: str
    tick: int
    detail: dict[str, Any] = field(default_factory=dict)


def _trip_value(unit: int, value: float) -> tuple[str, float]:
    """(unit name, value in it), to 1e-9 of the unit: 21.5 um, not 21.499999999999996."""
    name, factor = _UNITS.get(unit, ("", 1.0))
    return name, round(value * factor, 9) if math.isfinite(value) else value


def decode_event(row: np.ndarray) -> LoopEvent:
    """One EV_* row of the event ring as a LoopEvent."""
    kind, tick = int(row[EV_KIND]), int(row[EV_TICK])
    if kind == EVENT_TRIP:
        unit, value = _trip_value(int(row[EV_D]), float(row[EV_B]))
        _, limit = _trip_value(int(row[EV_D]), float(row[EV_C]))
        reason = int(row[EV_A])
        name = TRIP_NAMES[reason] if 0 <= reason < len(TRIP_NAMES) else f"trip {reason}"
        detail: dict[str, Any] = {"reason": name, "value": value, "limit": limit, "unit": unit}
        return LoopEvent("trip", tick, detail)
    if kind == EVENT_TRIP_CLEARED:
        return LoopEvent("trip_cleared", tick, {})
    if kind == EVENT_MODE:
        return LoopEvent("mode", tick, {"mode": _MODE_NAMES[int(row[EV_A])]})
    if kind == EVENT_ARMED:
        return LoopEvent("armed", tick, {"armed": bool(row[EV_A])})
    if kind == EVENT_OVERRUN_BURST:
        detail = {
            "first_tick": int(row[EV_A]),
            "slots": int(row[EV_B]),
            "max_late_us": float(row[EV_C]) / 1e3,
        }
        return LoopEvent("overrun_burst", tick, detail)
    return LoopEvent(f"unknown_{kind}", tick, {"values": [float(v) for v in row[EV_A:]]})


@dataclass(frozen=True)
class EngineStatus:
    """The loop's state as the operator sees it."""

    state: str
    tick: int
    trip_reason: str
    trip_tick: int
    param_seq: int
    param_tick: int
    mode: str
    armed: bool
    output_v: float  # the voltage written last
    position_um: float  # the last sample
    reference_um: float
    trip_value: float = math.nan  # what tripped the loop, in trip_unit ...
    trip_limit: float = math.nan  # ... and the limit it crossed
    trip_unit: str = ""


class Engine:
    """The paced loop on one driver. Use: ``start()``, then ``stop()`` (or ``wait()``)."""

    def __init__(
        self,
        cfg: RtctlConfig,
        driver: Driver,
        trajectory: Trajectory,
        realtime: RealtimeConfig | None = None,
        mode: str = "closed_loop",
        armed: bool = True,
    ) -> None:
        self.cfg = cfg
        self.driver = driver
        self.realtime = realtime or cfg.realtime
        self._model = modal_model(cfg.model)
        self._check_trajectory(trajectory)
        self.trajectory = trajectory
        self.ctl = np.zeros(CTL_SIZE, dtype=np.int64)
        self.stats_array = np.zeros(ST_SIZE, dtype=np.int64)
        self.hist_late = np.zeros(LATE_BINS, dtype=np.int64)
        self.hist_compute = np.zeros(COMPUTE_BINS, dtype=np.int64)
        self.obs = np.zeros(O_SIZE)
        self.live = np.zeros(LV_SIZE)  # newest output, sample, reference, time
        ref = reference_array(trajectory, cfg.loop.rate_hz, "trajectory")
        self.refs = reference_pair(ref)
        self.vrefs = reference_pair(voltage_reference_array(VoltageWave(kind="hold")))
        self.gains = gain_array(cfg, self._model)
        self.params = LoopParams(
            ParamState(MODES[mode], armed, ref, self.vrefs[0].copy(), self.gains.copy())
        )
        self.slot = self.params.slot
        self.ring = TelemetryRing(cfg.loop.telemetry_ring_rows, TEL_SIZE)
        self.events = TelemetryRing(EVENT_RING_ROWS, EV_SIZE)
        self.events_dropped = 0  # announced so far (events_dropped events)
        self.timing = self._timing_array(0)
        self.limits = self._limits_array()
        self.setup: RealtimeSetup | None = None
        self.error: BaseException | None = None
        self.ticks_run = 0
        self.compile_s = 0.0
        self._thread: threading.Thread | None = None
        self._done = threading.Event()
        self._t_start = 0.0
        self._t_end = 0.0

    # -- configuration ------------------------------------------------------------------
    def _check_trajectory(self, traj: Trajectory) -> None:
        limit = min(self.cfg.limits.position_limit_um, self._model.valid_excursion_um)
        if traj.peak_um() > limit:
            raise ConfigError(
                f"trajectory.{traj.peak_field()}",
                f"peak excursion {traj.peak_um():g} um: allowed up to {limit:.4g} um (the "
                "position limit and the model's valid range)",
            )

    def _timing_array(self, max_ticks: int) -> np.ndarray:
        loop = self.cfg.loop
        period_ns = round(1e9 / loop.rate_hz)
        window = max(1, round(loop.miss_window_s * loop.rate_hz))
        tm = np.zeros(TM_SIZE, dtype=np.int64)
        tm[TM_PERIOD_NS] = period_ns
        tm[TM_SPIN_NS] = round(loop.spin_margin_us * 1e3)
        tm[TM_MAX_TICKS] = max_ticks
        tm[TM_TRIP_CONSECUTIVE] = loop.trip_consecutive_misses
        tm[TM_WINDOW_TICKS] = window
        tm[TM_WINDOW_MAX] = (
            -1 if loop.max_miss_fraction >= 1.0 else int(loop.max_miss_fraction * window)
        )
        tm[TM_SENSOR_TICKS] = loop.sensor_fault_ticks
        tm[TM_LATE_BIN_NS] = LATE_BIN_NS
        tm[TM_COMPUTE_BIN_NS] = COMPUTE_BIN_NS
        tm[TM_FROZEN_TICKS] = loop.frozen_min_ticks
        tm[TM_BURST_SLOTS] = loop.burst_event_slots
        return tm

    def _limits_array(self) -> np.ndarray:
        loop = self.cfg.loop
        lim = np.zeros(LP_SIZE)
        lim[LP_POSITION_LIMIT_M] = self.cfg.limits.position_limit_um * 1e-6
        lim[LP_SAFE_V] = 0.0
        lim[LP_FROZEN_BAND_M] = loop.frozen_band_um * 1e-6
        lim[LP_FROZEN_MOTION_M] = loop.frozen_motion_um * 1e-6
        lim[LP_INNOVATION_M] = loop.innovation_limit_um * 1e-6
        lim[LP_LATE_DECAY] = math.exp(-1.0 / (loop.late_window_s * loop.rate_hz))
        lim[LP_MAX_LATE_FRACTION] = loop.max_late_fraction if loop.max_late_fraction < 1 else 2.0
        recover_ticks = loop.late_recover_s * loop.rate_hz
        lim[LP_TRUST_STEP] = 1.0 / recover_ticks if recover_ticks >= 1.0 else 1.0
        return lim

    # -- lifecycle ----------------------------------------------------------------------
    def compile(self) -> float:
        """Compile the loop for this driver (seconds taken), by running one tick on copies
        of every array: the real driver state and statistics are not touched. The first
        call in a process compiles (the loop is specialised on the driver's kernels and
        cannot come from numba's cache); later calls return at once."""
        t0 = time.perf_counter()
        tm = self._timing_array(1)
        ctl = np.zeros_like(self.ctl)
        control_store(ctl, CTL_STOP, 0)  # compile Python's control-word helpers now, so a
        control_load(ctl, CTL_STATE)  # stop request never waits for the compiler
        scratch_ring = TelemetryRing(16, TEL_SIZE)
        scratch_events = TelemetryRing(16, EV_SIZE)
        scratch_slot = ParamSlot(P_SIZE)
        read, write = self.driver.kernels()
        fstate, istate = self.driver.compile_state()
        paced_loop(
            read,
            write,
            fstate,
            istate,
            tm,
            self.limits.copy(),
            ctl,
            np.zeros_like(self.stats_array),
            np.zeros_like(self.hist_late),
            np.zeros_like(self.hist_compute),
            np.zeros_like(self.obs),
            self.refs.copy(),
            self.vrefs.copy(),
            self.gains.copy(),
            self._model.kernel_array(),
            scratch_slot.seq,
            scratch_slot.data,
            scratch_ring.rows,
            scratch_ring.ctrl,
            np.zeros_like(self.live),
            scratch_events.rows,
            scratch_events.ctrl,
        )
        # Compile the Python side's helpers too (drain, counters, publish), so no call from
        # the service ever waits for the compiler, also after privileges were dropped.
        scratch_ring.drain()
        scratch_events.drain()
        _ = scratch_ring.overflow, scratch_ring.pending
        scratch_slot.publish(self.params.state.payload())
        return time.perf_counter() - t0

    def start(self, max_ticks: int = 0) -> None:
        """Open and arm the driver if needed, start the loop thread, and return once the
        loop ticks. ``max_ticks`` > 0 ends the run by itself after that many ticks."""
        if self._thread is not None:
            raise EngineError("the engine was already started; make a new one")
        if not self.driver.is_open:
            self.driver.open()
        self.compile_s = self.compile()
        self.driver.arm()  # last before the loop: a stream driver drops what piled up
        self.timing = self._timing_array(max_ticks)
        self.params.publish()  # the loop takes it in its first tick
        self._thread = threading.Thread(target=self._run, name="rtctl-loop", daemon=True)
        self._t_start = time.monotonic()
        self._thread.start()
        deadline = time.monotonic() + _START_TIMEOUT_S
        while self.ctl[CTL_TICK] == 0 and not self._done.is_set():
            if time.monotonic() > deadline:
                raise EngineError("the loop did not start ticking within 30 s")
            time.sleep(0.0005)
        if self.error is not None:
            raise self.error

    def _run(self) -> None:
        name_thread("rtctl-loop")
        setup = apply_realtime(self.realtime)
        self.setup = setup
        try:
            drv = self.driver
            read, write = drv.kernels()
            self.ticks_run = paced_loop(
                read,
                write,
                drv.fstate,
                drv.istate,
                self.timing,
                self.limits,
                self.ctl,
                self.stats_array,
                self.hist_late,
                self.hist_compute,
                self.obs,
                self.refs,
                self.vrefs,
                self.gains,
                self._model.kernel_array(),
                self.slot.seq,
                self.slot.data,
                self.ring.rows,
                self.ring.ctrl,
                self.live,
                self.events.rows,
                self.events.ctrl,
            )
        except BaseException as exc:  # the loop thread must never die silently
            self.error = exc
        finally:
            self._t_end = time.monotonic()
            setup.release()
            self._done.set()

    def request_stop(self) -> None:
        """Ask the loop to end after its current tick (it outputs the safe value)."""
        control_store(self.ctl, CTL_STOP, 1)

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the loop ended (True) or the timeout passed (False)."""
        return self._done.wait(timeout_s)

    def wait_for(self, what: str, value: int, timeout_s: float = 5.0) -> bool:
        """Block until the loop's tick count (``what="tick"``) reaches ``value``, or the
        parameter set ``value`` is in use (``what="param"``); False on timeout or if the
        loop ended first. Polls every 0.5 ms: the loop itself never signals Python."""
        index = {"tick": CTL_TICK, "param": CTL_PARAM_SEQ}[what]
        spin_until = time.monotonic() + 0.0003  # most waits end within a tick or two
        while control_load(self.ctl, index) < value and time.monotonic() < spin_until:
            pass
        deadline = time.monotonic() + timeout_s
        while control_load(self.ctl, index) < value:
            if self._done.is_set() or time.monotonic() > deadline:
                return False
            time.sleep(0.0001)  # 2 ticks: a command's reply follows the applying tick closely
        return True

    def stop(self, timeout_s: float = 1.0) -> None:
        """Stop the loop, make the driver safe. Raises if the loop did not end in time."""
        if self._thread is None:
            return
        self.request_stop()
        if not self._done.wait(timeout_s):
            raise EngineError(f"the loop did not stop within {timeout_s:g} s")
        self._thread.join(timeout_s)
        if self.driver.is_open:
            self.driver.safe()
        if self.error is not None:
            raise self.error

    # -- live views ---------------------------------------------------------------------
    def publish(self, trajectory: Trajectory, blend_s: float | None = None) -> int:
        """A new position reference, applied at the next tick boundary and blended in
        from the one in use over ``blend_s`` (default: the trajectory's ramp_s), so the
        output does not jump. Returns the sequence number the loop acknowledges."""
        self._check_trajectory(trajectory)
        ref = reference_array(trajectory, self.cfg.loop.rate_hz, "trajectory")
        blend = max(MIN_BLEND_S, trajectory.ramp_s if blend_s is None else blend_s)
        seq = self.params.set_reference(ref, blend)
        self.trajectory = trajectory
        return seq

    def publish_voltage(self, wave: VoltageWave, blend_s: float | None = None) -> int:
        """A new open-loop voltage reference (used in mode open_loop)."""
        lim = self.cfg.limits
        if wave.peak_v() > min(abs(lim.voltage_min_v), lim.voltage_max_v):
            raise ConfigError(
                "voltage.amplitude_v",
                f"peak {wave.peak_v():g} V: allowed up to the voltage limits "
                f"[{lim.voltage_min_v:g}, {lim.voltage_max_v:g}] V",
            )
        vref = voltage_reference_array(wave)
        blend = max(MIN_BLEND_S, wave.ramp_s if blend_s is None else blend_s)
        return self.params.set_voltage_reference(vref, blend)

    def publish_gains(self, controller: ControllerConfig) -> int:
        """New controller gains (validated with the rest of the configuration)."""
        cfg = replace(self.cfg, {"controller": to_dict(controller)})
        self.cfg = cfg
        return self.params.set_gains(gain_array(cfg, self._model))

    def set_mode(self, mode: str) -> int:
        return self.params.set_mode(mode)

    def set_armed(self, armed: bool) -> int:
        return self.params.set_armed(armed)

    def clear_trip(self) -> int:
        return self.params.clear_trip()

    def reset_stats(self) -> int:
        return self.params.reset_stats()

    def applied_tick(self, seq: int, timeout_s: float = 1.0) -> int | None:
        """The tick at which parameter set ``seq`` took effect, once the loop took it;
        None if it did not within the timeout (or the loop is not running)."""
        if not self.wait_for("param", seq, timeout_s):
            return None
        return int(self.ctl[CTL_PARAM_TICK])

    def drain_events(self) -> list[LoopEvent]:
        """The events the loop emitted since the last call, oldest first; one consumer
        (the telemetry publisher). Events the full ring dropped are announced once as an
        ``events_dropped`` event with the count since the last announcement."""
        events = [decode_event(row) for row in self.events.drain()]
        dropped = self.events.overflow
        if dropped != self.events_dropped:
            events.append(
                LoopEvent(
                    "events_dropped", self.status().tick, {"count": dropped - self.events_dropped}
                )
            )
            self.events_dropped = dropped
        return events

    def status(self) -> EngineStatus:
        state = int(control_load(self.ctl, CTL_STATE))
        reason = int(self.ctl[CTL_TRIP_REASON])
        unit, value = _trip_value(int(self.live[LV_TRIP_UNIT]), float(self.live[LV_TRIP_VALUE]))
        _, limit = _trip_value(int(self.live[LV_TRIP_UNIT]), float(self.live[LV_TRIP_LIMIT]))
        return EngineStatus(
            state=_STATE_NAMES[state] if 0 <= state < len(_STATE_NAMES) else str(state),
            tick=int(self.ctl[CTL_TICK]),
            trip_reason=TRIP_NAMES[int(self.ctl[CTL_TRIP_REASON])],
            trip_tick=int(self.ctl[CTL_TRIP_TICK]),
            param_seq=int(self.ctl[CTL_PARAM_SEQ]),
            param_tick=int(self.ctl[CTL_PARAM_TICK]),
            mode=_MODE_NAMES[int(self.ctl[CTL_MODE])],
            armed=bool(self.ctl[CTL_ARMED]),
            output_v=float(self.live[LV_U]),
            position_um=float(self.live[LV_Y]) * 1e6,
            reference_um=float(self.live[LV_XD]) * 1e6,
            trip_value=value if reason else math.nan,
            trip_limit=limit if reason else math.nan,
            trip_unit=unit if reason else "",
        )

    @property
    def tripped(self) -> bool:
        return int(self.ctl[CTL_STATE]) == LOOP_TRIPPED or int(self.ctl[CTL_TRIP_REASON]) != 0

    @property
    def running(self) -> bool:
        return int(self.ctl[CTL_STATE]) not in (LOOP_IDLE, LOOP_STOPPED)

    def stats(self) -> LoopStats:
        """Timing statistics now (the loop keeps running)."""
        elapsed = (self._t_end or time.monotonic()) - self._t_start if self._t_start else math.nan
        return loop_stats(
            self.stats_array,
            self.hist_late,
            LATE_BIN_NS,
            self.hist_compute,
            COMPUTE_BIN_NS,
            round(1e9 / self.cfg.loop.rate_hz),
            elapsed,
            self.ring.overflow,
        )
