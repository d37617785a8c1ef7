"""The real-time engine: one thread running the compiled paced loop on a driver.

The engine owns every array the loop touches (control words, statistics, histograms,
parameter slot, telemetry ring: one rtctl.engine.arrays.LoopArrays, passed to the loop in
one call for its compile run and its real run alike) and starts one thread that applies
the real-time setup to itself, then calls the compiled loop, which releases the GIL for
as long as it runs. The rest of the process (CLI, service, tests) reads statistics live,
publishes new parameter sets and drains telemetry without ever making the loop wait.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rtctl.config import ControllerConfig, LimitsConfig, RtctlConfig
from rtctl.driver.base import Driver
from rtctl.engine.arrays import COMPUTE_BIN_NS, LATE_BIN_NS, LoopArrays
from rtctl.engine.loopcache import LoopFunction, loop_for
from rtctl.engine.loopstats import LoopStats, loop_stats
from rtctl.engine.params import LoopParams, ParamState
from rtctl.errors import ConfigError, EngineError
from rtctl.kernels import layout
from rtctl.kernels.paced import control_load, control_store
from rtctl.kernels.shm import RING_HEAD, RING_OVERFLOW, RING_TAIL
from rtctl.physics.controller import gain_array
from rtctl.physics.model import modal_model
from rtctl.physics.reference import (
    Trajectory,
    VoltageWave,
    reference_array,
    reference_pair,
    voltage_reference_array,
)
from rtctl.protocol.codes import mode_code, mode_name, trip_name
from rtctl.rt.realtime import RealtimeConfig, RealtimeSetup, apply_realtime, name_thread
from rtctl.schema import replace, to_dict

__all__ = [
    "COMPUTE_BIN_NS",
    "LATE_BIN_NS",
    "MIN_BLEND_S",
    "Engine",
    "EngineStatus",
    "LoopEvent",
    "check_voltage_wave",
]

_START_TIMEOUT_S = 30.0  # includes compiling the loop for this driver on first use
_STATE_NAMES = ("idle", "running", "tripped", "stopped")
# wait_for: how long it spins for a count that is due (20 ticks at 20 kHz: an acknowledgement
# comes at the next tick; a VM's typical stall is shorter), and how often it polls after.
_SPIN_S = 0.001
_STALLED_POLL_S = 0.0002
# The shortest blend into a new reference: over 2 ms a 20 um change needs accelerations of
# the order of the Table 3 sines' own, where 0 s would be a 13 V jump in one slot.
MIN_BLEND_S = 0.002
# Trip value units as the operator reads them: (name, factor from the loop's SI value).
_UNITS = {
    layout.TU_M: ("um", 1e6),
    layout.TU_TICKS: ("ticks", 1.0),
    layout.TU_SLOTS: ("slots", 1.0),
    layout.TU_FRACTION: ("fraction", 1.0),
    layout.TU_V: ("V", 1.0),
}


@dataclass(frozen=True)
class LoopEvent:
    """Something the loop did, stamped with the exact tick it happened at (the loop writes
    it to its event ring in that tick; docs/protocol.md lists kinds and details)."""

    kind: str
    tick: int
    detail: dict[str, Any] = field(default_factory=dict)


def check_voltage_wave(limits: LimitsConfig, wave: VoltageWave) -> None:
    """ConfigError unless the open-loop wave stays within the voltage limits."""
    low, high = limits.voltage_min_v, limits.voltage_max_v
    peak = wave.peak_v()
    if peak > min(abs(low), high):  # the wave swings both ways about 0 V
        allowed = f"allowed up to the voltage limits [{low:g}, {high:g}] V"
        raise ConfigError("voltage.amplitude_v", f"peak {peak:g} V: {allowed}")


def _trip_value(unit: int, value: float) -> tuple[str, float]:
    """(unit name, value in it), to 1e-9 of the unit: 21.5 um, not 21.499999999999996."""
    name, factor = _UNITS.get(unit, ("", 1.0))
    return name, round(value * factor, 9) if math.isfinite(value) else value


def decode_event(row: np.ndarray) -> LoopEvent:
    """One EV_* row of the event ring as a LoopEvent."""
    kind, tick = int(row[layout.EV_KIND]), int(row[layout.EV_TICK])
    a, b, c, d = (float(row[i]) for i in (layout.EV_A, layout.EV_B, layout.EV_C, layout.EV_D))
    if kind == layout.EVENT_TRIP:
        unit, value = _trip_value(int(d), b)
        _, limit = _trip_value(int(d), c)
        detail: dict[str, Any] = {
            "reason": trip_name(int(a)),
            "value": value,
            "limit": limit,
            "unit": unit,
        }
        return LoopEvent("trip", tick, detail)
    if kind == layout.EVENT_TRIP_CLEARED:
        return LoopEvent("trip_cleared", tick, {})
    if kind == layout.EVENT_MODE:
        return LoopEvent("mode", tick, {"mode": mode_name(int(a))})
    if kind == layout.EVENT_ARMED:
        return LoopEvent("armed", tick, {"armed": bool(a)})
    if kind == layout.EVENT_OVERRUN_BURST:
        detail = {"first_tick": int(a), "slots": int(b), "max_late_us": c / 1e3}
        return LoopEvent("overrun_burst", tick, detail)
    values = [float(v) for v in row[layout.EV_A :]]
    return LoopEvent(f"unknown_{kind}", tick, {"values": values})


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
        ref = reference_array(trajectory, cfg.loop.rate_hz, "trajectory")
        vrefs = reference_pair(voltage_reference_array(VoltageWave(kind="hold")))
        gains = gain_array(cfg, self._model)
        self.arrays = LoopArrays.allocate(
            cfg, reference_pair(ref), vrefs, gains, self._model.kernel_array()
        )
        self.params = LoopParams(
            ParamState(mode_code(mode), armed, ref, vrefs[0].copy(), gains.copy()),
            self.arrays.slot,
        )
        # What others read of the arrays (never replaced, so these names stay theirs):
        self.ctl = self.arrays.ctl  # the control words (CTL_*)
        self.ring = self.arrays.ring  # telemetry
        self.limits = self.arrays.limits
        self.hist_late = self.arrays.hist_late
        self.hist_compute = self.arrays.hist_compute
        self.events_dropped = 0  # announced so far (events_dropped events)
        self.setup: RealtimeSetup | None = None
        self.error: BaseException | None = None
        self.ticks_run = 0
        self.compile_s = 0.0
        self._loop: LoopFunction | None = None  # chosen at compile (rtctl.engine.loopcache)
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

    # -- lifecycle ----------------------------------------------------------------------
    def compile(self) -> float:
        """Compile the loop for this driver (seconds taken), by running one tick on copies
        of every array: the real driver state and statistics are not touched. The first
        call in a process compiles (the loop is specialised on the driver's kernels and
        cannot come from numba's cache unless the driver's kernels are cached kernels:
        rtctl.engine.loopcache); later calls return at once."""
        t0 = time.perf_counter()
        scratch = self.arrays.scratch(*self.driver.compile_state(), max_ticks=1)
        control_store(scratch.ctl, layout.CTL_STOP, 0)  # compile Python's control-word
        control_load(scratch.ctl, layout.CTL_STATE)  # helpers now: a stop never waits
        self._loop = loop_for(*self.driver.kernels())
        self._loop(*scratch.args())
        # Compile the Python side's helpers too (drain, counters, publish), so no call from
        # the service ever waits for the compiler, also after privileges were dropped.
        scratch.ring.drain()
        scratch.events.drain()
        _ = scratch.ring.overflow, scratch.ring.pending
        scratch.slot.publish(self.params.state.payload())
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
        self.arrays.timing[layout.TM_MAX_TICKS] = max_ticks
        self.arrays.bind_driver(self.driver.fstate, self.driver.istate)
        period_ns = int(self.arrays.timing[layout.TM_PERIOD_NS])
        phase_ns = self.driver.sample_phase_ns(period_ns)
        self.arrays.timing[layout.TM_PHASE_NS] = -1 if phase_ns is None else phase_ns % period_ns
        self.params.publish()  # the loop takes it in its first tick
        self._thread = threading.Thread(target=self._run, name="rtctl-loop", daemon=True)
        self._t_start = time.monotonic()
        self._thread.start()
        deadline = time.monotonic() + _START_TIMEOUT_S
        while self.ctl[layout.CTL_TICK] == 0 and not self._done.is_set():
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
            assert self._loop is not None  # start() compiles first
            self.ticks_run = self._loop(*self.arrays.args())
        except BaseException as exc:  # the loop thread must never die silently
            self.error = exc
        finally:
            self._t_end = time.monotonic()
            setup.release()
            self._done.set()

    def request_stop(self) -> None:
        """Ask the loop to end after its current tick (it outputs the safe value)."""
        control_store(self.ctl, layout.CTL_STOP, 1)

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the loop ended (True) or the timeout passed (False)."""
        return self._done.wait(timeout_s)

    def wait_for(self, what: str, value: int, timeout_s: float = 5.0) -> bool:
        """Block until the loop's tick count (``what="tick"``) reaches ``value``, or the
        parameter set ``value`` is in use (``what="param"``); False on timeout or if the
        loop ended first.

        The loop never signals Python, so the wait follows its tick: a count more than
        _SPIN_S away sleeps through all but that (the period says how long), and the
        last stretch, an acknowledgement's whole wait (due at the next tick), spins on
        the control word. The answer is seen within microseconds of the tick that gives
        it, not a sleep's granularity after it (a 0.1 ms sleep takes 0.15-0.2 ms with the
        default timer slack; even sleep(0) yields the CPU: 60 us on a loaded 2-core VM).
        Another Python thread that wants the GIL meanwhile gets it at the interpreter's
        switch interval (rtctl.service.server shortens it). A loop stalled for longer
        than the spin is polled every _STALLED_POLL_S.
        """
        index = {"tick": layout.CTL_TICK, "param": layout.CTL_PARAM_SEQ}[what]
        ctl, period_s = self.ctl, 1.0 / self.cfg.loop.rate_hz
        now = time.monotonic()
        deadline = now + timeout_s
        spin_until = now + _SPIN_S
        while True:
            got = int(control_load(ctl, index))
            if got >= value:
                return True
            now = time.monotonic()
            if now > deadline or self._done.is_set():
                return False
            ahead_s = (value - got) * period_s if what == "tick" else 0.0
            if ahead_s > _SPIN_S:  # far ahead: sleep until it is one spin away
                time.sleep(min(ahead_s - _SPIN_S, deadline - now))
                spin_until = time.monotonic() + _SPIN_S
            elif now >= spin_until:
                time.sleep(_STALLED_POLL_S)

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

    def publish_voltage(
        self, wave: VoltageWave, blend_s: float | None = None, start_s: float | None = None
    ) -> int:
        """A new open-loop voltage reference (used in mode open_loop), from the tick that
        takes it or, given ``start_s``, counted from that loop time."""
        check_voltage_wave(self.cfg.limits, wave)
        vref = voltage_reference_array(wave)
        blend = max(MIN_BLEND_S, wave.ramp_s if blend_s is None else blend_s)
        return self.params.set_voltage_reference(vref, blend, start_s)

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
        return int(self.ctl[layout.CTL_PARAM_TICK])

    def drain_events(self) -> list[LoopEvent]:
        """The events the loop emitted since the last call, oldest first; one consumer
        (the telemetry publisher). Events the full ring dropped are announced once as an
        ``events_dropped`` event with the count since the last announcement.

        Nothing new, the usual case, costs two plain reads of the ring's counters: no
        compiled call, no allocation (a stale read only leaves an event to the next
        call; the drain itself reads them with acquire ordering)."""
        ring = self.arrays.events
        ctrl = ring.ctrl
        quiet = ctrl[RING_HEAD] == ctrl[RING_TAIL] and ctrl[RING_OVERFLOW] == self.events_dropped
        if quiet:
            return []
        events = [decode_event(row) for row in ring.drain()]
        dropped = ring.overflow
        if dropped != self.events_dropped:
            events.append(
                LoopEvent(
                    "events_dropped", self.status().tick, {"count": dropped - self.events_dropped}
                )
            )
            self.events_dropped = dropped
        return events

    def status(self) -> EngineStatus:
        ctl, live = self.ctl, self.arrays.live
        state = int(control_load(ctl, layout.CTL_STATE))
        reason = int(ctl[layout.CTL_TRIP_REASON])
        trip_unit = int(live[layout.LV_TRIP_UNIT])
        unit, value = _trip_value(trip_unit, float(live[layout.LV_TRIP_VALUE]))
        _, limit = _trip_value(trip_unit, float(live[layout.LV_TRIP_LIMIT]))
        return EngineStatus(
            state=_STATE_NAMES[state] if 0 <= state < len(_STATE_NAMES) else str(state),
            tick=int(ctl[layout.CTL_TICK]),
            trip_reason=trip_name(reason),
            trip_tick=int(ctl[layout.CTL_TRIP_TICK]),
            param_seq=int(ctl[layout.CTL_PARAM_SEQ]),
            param_tick=int(ctl[layout.CTL_PARAM_TICK]),
            mode=mode_name(int(ctl[layout.CTL_MODE])),
            armed=bool(ctl[layout.CTL_ARMED]),
            output_v=float(live[layout.LV_U]),
            position_um=float(live[layout.LV_Y]) * 1e6,
            reference_um=float(live[layout.LV_XD]) * 1e6,
            trip_value=value if reason else math.nan,
            trip_limit=limit if reason else math.nan,
            trip_unit=unit if reason else "",
        )

    @property
    def tripped(self) -> bool:
        tripped_state = int(self.ctl[layout.CTL_STATE]) == layout.LOOP_TRIPPED
        return tripped_state or int(self.ctl[layout.CTL_TRIP_REASON]) != 0

    @property
    def running(self) -> bool:
        return int(self.ctl[layout.CTL_STATE]) not in (layout.LOOP_IDLE, layout.LOOP_STOPPED)

    def stats(self) -> LoopStats:
        """Timing statistics now (the loop keeps running)."""
        elapsed = (self._t_end or time.monotonic()) - self._t_start if self._t_start else math.nan
        arrays = self.arrays
        return loop_stats(
            arrays.stats,
            arrays.hist_late,
            LATE_BIN_NS,
            arrays.hist_compute,
            COMPUTE_BIN_NS,
            round(1e9 / self.cfg.loop.rate_hz),
            elapsed,
            self.ring.overflow,
        )
