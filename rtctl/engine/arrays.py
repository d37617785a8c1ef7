"""Every array the paced loop works on, in one object: allocated, owned and passed here.

The compiled loop (rtctl.kernels.paced.paced_loop) takes its state as plain arrays, one
argument each. :class:`LoopArrays` holds them all (the timing and limit blocks, control
words, statistics and histograms, observer state, reference pairs, gains and model, the
parameter slot, the telemetry and event rings, the live values, and the driver's state
arrays) and :meth:`LoopArrays.args` lays them out in the one order the loop takes,
:data:`LOOP_ARGS`, read off the loop's own signature. The engine calls the loop as
``paced_loop(read, write, *arrays.args())``, for its compile run on copies
(:meth:`LoopArrays.scratch`) and for the real run alike.

Python's halves of the shared channels keep their jobs: the parameter slot and the rings
are rtctl.engine.shm's ParamSlot and TelemetryRing (the loop gets their arrays), the
parameter set is rtctl.engine.params', the statistics' reading rtctl.engine.loopstats'.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass

import numpy as np

from rtctl.config import LoopConfig, RtctlConfig
from rtctl.engine.shm import ParamSlot, TelemetryRing
from rtctl.kernels import layout
from rtctl.kernels.paced import paced_loop

__all__ = [
    "COMPUTE_BINS",
    "COMPUTE_BIN_NS",
    "EVENT_RING_ROWS",
    "LATE_BINS",
    "LATE_BIN_NS",
    "LOOP_ARGS",
    "LoopArrays",
    "limits_array",
    "timing_array",
]

LATE_BIN_NS = 100  # lateness histogram: 100 ns bins up to 2 ms
LATE_BINS = 20000
COMPUTE_BIN_NS = 20  # compute histogram: 20 ns bins up to 100 us
COMPUTE_BINS = 5000
EVENT_RING_ROWS = 1024  # the publisher drains every 40 ms; bursts are >= 1 ms apart
SCRATCH_RING_ROWS = 16  # the rings of the one-tick compile run

# The loop's array arguments, in its order: its parameters after the driver's two kernels.
LOOP_ARGS: tuple[str, ...] = tuple(inspect.signature(paced_loop.py_func).parameters)[2:]


def timing_array(loop: LoopConfig, max_ticks: int) -> np.ndarray:
    """The loop's integer settings (TM_*); ``max_ticks`` > 0 ends a run by itself."""
    window = max(1, round(loop.miss_window_s * loop.rate_hz))
    tm = np.zeros(layout.TM_SIZE, dtype=np.int64)
    tm[layout.TM_PERIOD_NS] = round(1e9 / loop.rate_hz)
    tm[layout.TM_SPIN_NS] = round(loop.spin_margin_us * 1e3)
    tm[layout.TM_MAX_TICKS] = max_ticks
    tm[layout.TM_TRIP_CONSECUTIVE] = loop.trip_consecutive_misses
    tm[layout.TM_WINDOW_TICKS] = window
    tm[layout.TM_WINDOW_MAX] = (
        -1 if loop.max_miss_fraction >= 1.0 else int(loop.max_miss_fraction * window)
    )
    tm[layout.TM_SENSOR_TICKS] = loop.sensor_fault_ticks
    tm[layout.TM_LATE_BIN_NS] = LATE_BIN_NS
    tm[layout.TM_COMPUTE_BIN_NS] = COMPUTE_BIN_NS
    tm[layout.TM_FROZEN_TICKS] = loop.frozen_min_ticks
    tm[layout.TM_BURST_SLOTS] = loop.burst_event_slots
    tm[layout.TM_PHASE_NS] = -1  # set by Engine.start from the driver's sample clock
    return tm


def limits_array(cfg: RtctlConfig) -> np.ndarray:
    """The loop's float limits (LP_*): position, safe output, guards, late handling."""
    loop = cfg.loop
    lim = np.zeros(layout.LP_SIZE)
    lim[layout.LP_POSITION_LIMIT_M] = cfg.limits.position_limit_um * 1e-6
    lim[layout.LP_SAFE_V] = 0.0
    lim[layout.LP_FROZEN_BAND_M] = loop.frozen_band_um * 1e-6
    lim[layout.LP_FROZEN_MOTION_M] = loop.frozen_motion_um * 1e-6
    lim[layout.LP_INNOVATION_M] = loop.innovation_limit_um * 1e-6
    lim[layout.LP_LATE_DECAY] = math.exp(-1.0 / (loop.late_window_s * loop.rate_hz))
    lim[layout.LP_MAX_LATE_FRACTION] = loop.max_late_fraction if loop.max_late_fraction < 1 else 2.0
    recover_ticks = loop.late_recover_s * loop.rate_hz
    lim[layout.LP_TRUST_STEP] = 1.0 / recover_ticks if recover_ticks >= 1.0 else 1.0
    return lim


@dataclass(eq=False)
class LoopArrays:
    """The paced loop's arrays (layouts in rtctl.kernels.layout). Build with
    :meth:`allocate`; the loop takes :meth:`args`. The loop writes ``ctl`` (CTL_*: state,
    tick, trip, parameter set in use), ``stats`` (ST_*), the histograms, ``obs``,
    ``refs``/``vrefs`` (when it blends into a new reference), ``gains``, ``live`` (LV_*)
    and the rings; it only reads ``timing`` (TM_*), ``limits`` (LP_*) and ``model``."""

    timing: np.ndarray  # int64[TM_SIZE]
    limits: np.ndarray  # float64[LP_SIZE]
    ctl: np.ndarray  # int64[CTL_SIZE], control words (atomic access: rtctl.kernels.paced)
    stats: np.ndarray  # int64[ST_SIZE]
    hist_late: np.ndarray  # int64[LATE_BINS], LATE_BIN_NS wide
    hist_compute: np.ndarray  # int64[COMPUTE_BINS], COMPUTE_BIN_NS wide
    obs: np.ndarray  # float64[O_SIZE], observer and output record
    refs: np.ndarray  # float64[2, R_SIZE]: the position reference in use, the one before
    vrefs: np.ndarray  # float64[2, R_SIZE]: the same for the open-loop voltage
    gains: np.ndarray  # float64[C_SIZE], in use
    model: np.ndarray  # float64[M_SIZE]
    slot: ParamSlot  # the parameter set (P_*), published by rtctl.engine.params
    ring: TelemetryRing  # TEL_* rows, one a tick
    events: TelemetryRing  # EV_* rows
    live: np.ndarray  # float64[LV_SIZE]: newest output, sample, reference, time, trip
    fstate: np.ndarray  # the driver's state (Driver.fstate, float64) ...
    istate: np.ndarray  # ... and (Driver.istate, int64), bound by bind_driver

    @classmethod
    def allocate(
        cls,
        cfg: RtctlConfig,
        refs: np.ndarray,
        vrefs: np.ndarray,
        gains: np.ndarray,
        model: np.ndarray,
        slot: ParamSlot | None = None,
    ) -> LoopArrays:
        """Fresh arrays for a loop on ``cfg`` starting from these references, gains and
        model (kept, not copied); a new parameter slot unless one is given. No driver is
        bound yet (empty driver state)."""
        return cls(
            timing=timing_array(cfg.loop, 0),
            limits=limits_array(cfg),
            ctl=np.zeros(layout.CTL_SIZE, dtype=np.int64),
            stats=np.zeros(layout.ST_SIZE, dtype=np.int64),
            hist_late=np.zeros(LATE_BINS, dtype=np.int64),
            hist_compute=np.zeros(COMPUTE_BINS, dtype=np.int64),
            obs=np.zeros(layout.O_SIZE),
            refs=refs,
            vrefs=vrefs,
            gains=gains,
            model=model,
            slot=slot if slot is not None else ParamSlot(layout.P_SIZE, "params"),
            ring=TelemetryRing(cfg.loop.telemetry_ring_rows, layout.TEL_SIZE),
            events=TelemetryRing(EVENT_RING_ROWS, layout.EV_SIZE),
            live=np.zeros(layout.LV_SIZE),
            fstate=np.zeros(0),
            istate=np.zeros(0, dtype=np.int64),
        )

    def bind_driver(self, fstate: np.ndarray, istate: np.ndarray) -> None:
        """The driver state arrays the loop's read and write kernels work on."""
        self.fstate = fstate
        self.istate = istate

    def scratch(self, fstate: np.ndarray, istate: np.ndarray, max_ticks: int) -> LoopArrays:
        """Copies for a run that must not touch these (the compile run): the same shapes
        and settings, zeroed counters, small fresh rings and slot, the given driver
        state, ending after ``max_ticks``."""
        tm = self.timing.copy()
        tm[layout.TM_MAX_TICKS] = max_ticks
        return LoopArrays(
            timing=tm,
            limits=self.limits.copy(),
            ctl=np.zeros_like(self.ctl),
            stats=np.zeros_like(self.stats),
            hist_late=np.zeros_like(self.hist_late),
            hist_compute=np.zeros_like(self.hist_compute),
            obs=np.zeros_like(self.obs),
            refs=self.refs.copy(),
            vrefs=self.vrefs.copy(),
            gains=self.gains.copy(),
            model=self.model.copy(),
            slot=ParamSlot(self.slot.n_values, self.slot.name),
            ring=TelemetryRing(SCRATCH_RING_ROWS, self.ring.n_cols),
            events=TelemetryRing(SCRATCH_RING_ROWS, self.events.n_cols),
            live=np.zeros_like(self.live),
            fstate=fstate,
            istate=istate,
        )

    def channels(self) -> dict[str, np.ndarray]:
        """The shared channels' arrays, by the names the loop takes them by."""
        slot, ring, events = self.slot, self.ring, self.events
        return {
            "slot_seq": slot.seq,
            "slot_data": slot.data,
            "ring_rows": ring.rows,
            "ring_ctrl": ring.ctrl,
            "ev_rows": events.rows,
            "ev_ctrl": events.ctrl,
        }

    def args(self) -> tuple[np.ndarray, ...]:
        """The loop's array arguments in its order (:data:`LOOP_ARGS`): the fields of the
        same names, and the channels' arrays."""
        channels = self.channels()
        return tuple(channels[n] if n in channels else getattr(self, n) for n in LOOP_ARGS)
