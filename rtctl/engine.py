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
from dataclasses import dataclass

import numpy as np

from drivers.base import Driver
from rtctl.config import RtctlConfig
from rtctl.controller import gain_array
from rtctl.errors import ConfigError, EngineError
from rtctl.kernels.layout import (
    C_SIZE,
    CTL_PARAM_SEQ,
    CTL_PARAM_TICK,
    CTL_SIZE,
    CTL_STATE,
    CTL_STOP,
    CTL_TICK,
    CTL_TRIP_REASON,
    CTL_TRIP_TICK,
    LOOP_IDLE,
    LOOP_STOPPED,
    LOOP_TRIPPED,
    LP_POSITION_LIMIT_M,
    LP_SAFE_V,
    LP_SIZE,
    O_SIZE,
    R_SIZE,
    R_T0,
    ST_SIZE,
    TEL_SIZE,
    TM_COMPUTE_BIN_NS,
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
)
from rtctl.kernels.paced import control_load, control_store, paced_loop
from rtctl.loopstats import LoopStats, loop_stats
from rtctl.model import modal_model
from rtctl.realtime import RealtimeConfig, RealtimeSetup, apply_realtime
from rtctl.reference import Trajectory, reference_array
from rtctl.shm import ParamSlot, TelemetryRing

__all__ = ["COMPUTE_BIN_NS", "LATE_BIN_NS", "Engine", "EngineStatus"]

LATE_BIN_NS = 100  # lateness histogram: 100 ns bins up to 2 ms
LATE_BINS = 20000
COMPUTE_BIN_NS = 20  # compute histogram: 20 ns bins up to 100 us
COMPUTE_BINS = 5000
_START_TIMEOUT_S = 30.0  # includes compiling the loop for this driver on first use
_STATE_NAMES = ("idle", "running", "tripped", "stopped")


@dataclass(frozen=True)
class EngineStatus:
    """The loop's state as the operator sees it."""

    state: str
    tick: int
    trip_reason: str
    trip_tick: int
    param_seq: int
    param_tick: int


class Engine:
    """The paced loop on one driver. Use: ``start()``, then ``stop()`` (or ``wait()``)."""

    def __init__(
        self,
        cfg: RtctlConfig,
        driver: Driver,
        trajectory: Trajectory,
        realtime: RealtimeConfig | None = None,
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
        self.ref = reference_array(trajectory, cfg.loop.rate_hz, "trajectory")
        self.gains = gain_array(cfg, self._model)
        self.slot = ParamSlot(R_SIZE + C_SIZE)
        self.ring = TelemetryRing(cfg.loop.telemetry_ring_rows, TEL_SIZE)
        self.timing = self._timing_array(0)
        self.limits = np.zeros(LP_SIZE)
        self.limits[LP_POSITION_LIMIT_M] = cfg.limits.position_limit_um * 1e-6
        self.limits[LP_SAFE_V] = 0.0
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
        return tm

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
        scratch_slot = ParamSlot(R_SIZE + C_SIZE)
        paced_loop(
            type(self.driver).read_position,
            type(self.driver).write_voltage,
            self.driver.fstate.copy(),
            self.driver.istate.copy(),
            tm,
            self.limits.copy(),
            ctl,
            np.zeros_like(self.stats_array),
            np.zeros_like(self.hist_late),
            np.zeros_like(self.hist_compute),
            np.zeros_like(self.obs),
            self.ref.copy(),
            self.gains.copy(),
            self._model.kernel_array(),
            scratch_slot.seq,
            scratch_slot.data,
            scratch_ring.rows,
            scratch_ring.ctrl,
        )
        # Compile the Python side's helpers too (drain, counters, publish), so no call from
        # the service ever waits for the compiler, also after privileges were dropped.
        scratch_ring.drain()
        _ = scratch_ring.overflow, scratch_ring.pending
        scratch_slot.publish(np.concatenate([self.ref, self.gains]))
        return time.perf_counter() - t0

    def start(self, max_ticks: int = 0) -> None:
        """Open and arm the driver if needed, start the loop thread, and return once the
        loop ticks. ``max_ticks`` > 0 ends the run by itself after that many ticks."""
        if self._thread is not None:
            raise EngineError("the engine was already started; make a new one")
        if not self.driver.is_open:
            self.driver.open()
        self.driver.arm()
        self.compile_s = self.compile()
        self.timing = self._timing_array(max_ticks)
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
        setup = apply_realtime(self.realtime)
        self.setup = setup
        try:
            drv = self.driver
            self.ticks_run = paced_loop(
                type(drv).read_position,
                type(drv).write_voltage,
                drv.fstate,
                drv.istate,
                self.timing,
                self.limits,
                self.ctl,
                self.stats_array,
                self.hist_late,
                self.hist_compute,
                self.obs,
                self.ref,
                self.gains,
                self._model.kernel_array(),
                self.slot.seq,
                self.slot.data,
                self.ring.rows,
                self.ring.ctrl,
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
        deadline = time.monotonic() + timeout_s
        while control_load(self.ctl, index) < value:
            if self._done.is_set() or time.monotonic() > deadline:
                return False
            time.sleep(0.0005)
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
    def publish(self, trajectory: Trajectory | None = None, gains: np.ndarray | None = None) -> int:
        """Hand the loop a new (trajectory, gains) set; applied at the next tick boundary.
        A trajectory starts at the tick that applies it. Returns the sequence number."""
        traj = trajectory or self.trajectory
        self._check_trajectory(traj)
        ref = reference_array(traj, self.cfg.loop.rate_hz, "trajectory")
        ref[R_T0] = -1.0  # < 0: start at the tick that applies it
        payload = np.concatenate([ref, self.gains if gains is None else gains])
        seq = self.slot.publish(payload)
        self.trajectory = traj
        return seq

    def status(self) -> EngineStatus:
        state = int(control_load(self.ctl, CTL_STATE))
        return EngineStatus(
            state=_STATE_NAMES[state] if 0 <= state < len(_STATE_NAMES) else str(state),
            tick=int(self.ctl[CTL_TICK]),
            trip_reason=TRIP_NAMES[int(self.ctl[CTL_TRIP_REASON])],
            trip_tick=int(self.ctl[CTL_TRIP_TICK]),
            param_seq=int(self.ctl[CTL_PARAM_SEQ]),
            param_tick=int(self.ctl[CTL_PARAM_TICK]),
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
