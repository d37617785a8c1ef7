"""The paced 20 kHz loop: the whole tick in compiled code, with the GIL released.

Each tick: wait for the slot's absolute deadline (sleep, then spin), take a new parameter
set if one was published, read the position and check it, run the control tick and its
guards, write the voltage, account timing, push a telemetry row. The steps are the
inline kernels of rtctl.kernels.loopsteps, so this stays one compiled function; what
needs the driver's kernels (read, write) and the tick's scalar state stays here. Python
never runs inside it; other threads talk to it through the arrays it was given (layouts
in rtctl.kernels.layout; rtctl.engine.arrays.LoopArrays allocates them and passes them
in this signature's order).

Deadlines are absolute on CLOCK_MONOTONIC: slot k starts at start + k period, so lateness
never accumulates. Overrun policy:

* a tick that wakes a whole period or more late skips the slots it missed (counted as
  ``skipped``: no tick ran in them) and runs in the current slot, with the observer told
  how much time really passed;
* a tick whose output is written after the end of its slot, or that skipped slots, is
  ``missed``; the slots without a timely output (skipped ones, and a late tick's own) are
  the missed slots;
* a tick that woke a period or more late outputs the model's feed-forward, and the
  feedback comes back over the following on-time ticks (rtctl.kernels.tick.degraded_tick);
* the loop trips (safe output in the same tick) after ``TM_TRIP_CONSECUTIVE`` consecutive
  missed slots, more than ``TM_WINDOW_MAX`` missed slots in one window of
  ``TM_WINDOW_TICKS`` ticks, or a missed-slot density above ``LP_MAX_LATE_FRACTION``.

Other trips: position beyond the limit, a NaN sample, a non-finite state, the sensor
faulty for ``TM_SENSOR_TICKS`` consecutive ticks, a failed write, and the model-based
guards of rtctl.kernels.guard (frozen sample, innovation, predicted excursion). A tripped
loop keeps ticking and writing the safe value, so the output stays safe and the
statistics live. Mode and arm changes, trips and overrun bursts go into the event ring at
the tick they happen.

Memory ordering: the control words the other side polls (state, tick, stop) go through
atomic acquire/release operations, so neither LLVM nor the CPU can move them across the
tick's other memory accesses; the statistics are plain stores of aligned int64s, read as
an approximate live view (each value whole, the set not a snapshot).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from rtctl.kernels import layout
from rtctl.kernels.atomics import load_acquire, store_release
from rtctl.kernels.clock import now_ns, wait_until_ns
from rtctl.kernels.frozen import freeze_gains, freeze_model
from rtctl.kernels.guard import G_SIZE, guard_reset
from rtctl.kernels.jit import driver_kernel, kernel
from rtctl.kernels.loopsteps import (
    account_timing,
    check_sample,
    push_row,
    run_control,
    skip_missed_slots,
    take_params,
    trip,
)
from rtctl.kernels.shm import slot_try_read
from rtctl.kernels.tick import push_output

__all__ = ["control_load", "control_store", "paced_loop"]


@kernel
def control_store(ctl: np.ndarray, index: int, value: int) -> None:
    """Python's side of a control word: a release store (stop requests)."""
    store_release(ctl, index, value)


@kernel
def control_load(ctl: np.ndarray, index: int) -> int:
    """Python's side of a control word: an acquire load (state, tick)."""
    return load_acquire(ctl, index)


@driver_kernel
def paced_loop(
    read_position: Any,
    write_voltage: Any,
    fstate: np.ndarray,
    istate: np.ndarray,
    timing: np.ndarray,
    limits: np.ndarray,
    ctl: np.ndarray,
    stats: np.ndarray,
    hist_late: np.ndarray,
    hist_compute: np.ndarray,
    obs: np.ndarray,
    refs: np.ndarray,
    vrefs: np.ndarray,
    gains: np.ndarray,
    model: np.ndarray,
    slot_seq: np.ndarray,
    slot_data: np.ndarray,
    ring_rows: np.ndarray,
    ring_ctrl: np.ndarray,
    live: np.ndarray,
    ev_rows: np.ndarray,
    ev_ctrl: np.ndarray,
) -> int:
    """Run until ``ctl[CTL_STOP]`` is set or ``timing[TM_MAX_TICKS]`` ticks ran; returns
    the number of ticks. ``read_position``/``write_voltage`` are the driver's compiled
    face, ``fstate``/``istate`` its state; the other arrays are rtctl.engine.arrays'
    LoopArrays, in the order of its ``args()`` (which is this signature's).

    The loop starts off and disarmed (safe output) until it takes its first parameter set
    from the slot (P_* layout: mode, armed, references, gains); the engine publishes one
    before starting it, so that happens in the first tick.
    """
    tm, lim, st = timing, limits, stats
    period = tm[layout.TM_PERIOD_NS]
    spin = tm[layout.TM_SPIN_NS]
    dt = period * 1e-9
    params = np.empty(slot_data.shape[1])
    seen = np.zeros(2)  # reference counters taken so far
    seen[:] = -1.0
    g = np.zeros(G_SIZE)
    guard_reset(g)
    burst = np.zeros(3, dtype=np.int64)  # missed slots in the current run, first tick, max late
    cc = freeze_gains(gains)
    mm = freeze_model(model)
    safe_v = lim[layout.LP_SAFE_V]
    pos_limit = lim[layout.LP_POSITION_LIMIT_M]
    frozen_ticks = tm[layout.TM_FROZEN_TICKS]
    trust_step = lim[layout.LP_TRUST_STEP]
    last_seq = 0
    mode = layout.MODE_OFF
    armed = False
    clear_seq = -1.0
    reset_seq = -1.0
    u_prev = safe_v
    applied = safe_v
    pending = safe_v
    last_sample_slot = -1
    late_prev = 0  # the previous tick's lateness within its slot, ns
    sensor_run = 0
    window_end = tm[layout.TM_WINDOW_TICKS]
    tripped = False
    start = now_ns() + period
    slot = 0
    tick = 0
    store_release(ctl, layout.CTL_STATE, layout.LOOP_RUNNING)
    while True:
        deadline = start + slot * period
        wake = wait_until_ns(deadline, spin)
        wake_late = wake - deadline  # the figure cyclictest reports; feeds the statistics
        skip = skip_missed_slots(st, obs, wake_late, period, u_prev)
        slot += skip
        late = wake_late - skip * period  # lateness within the slot this tick runs in
        t = slot * dt
        # 1. Take the parameters.
        seq = slot_try_read(slot_seq, slot_data, params, last_seq)
        if seq >= 0:
            last_seq = seq
            mode, armed, cleared, clear_seq, reset_seq = take_params(
                params, seen, refs, vrefs, gains, obs, g, ctl, st, hist_late, hist_compute,
                ev_rows, ev_ctrl, t, tick, seq, mode, armed, tripped, clear_seq, reset_seq,
            )  # fmt: skip
            cc = freeze_gains(gains)
            if cleared:
                tripped = False
                sensor_run = 0
        # 2. Check the sample.
        y, status = read_position(fstate, istate, slot)
        good, sensor_run, reason, value, limit, unit = check_sample(
            st, tm, y, status, sensor_run, pos_limit
        )
        # 3. Run the control.
        u = u_prev
        s = math.nan
        xd = math.nan
        v_hat = math.nan
        flags = 0
        if not tripped and reason == layout.TRIP_NONE and good:
            slots = slot - last_sample_slot if last_sample_slot >= 0 else 1
            last_sample_slot = slot
            u, s, xd, v_hat, flags, reason, value, limit, unit = run_control(
                obs, refs, vrefs, g, st, lim, cc, mm, mode, armed, status == layout.DS_HELD,
                t, y, slots, dt, applied, u_prev, skip > 0, (late + late_prev) * 1e-9,
                frozen_ticks, trust_step,
            )  # fmt: skip
        if not tripped and reason != layout.TRIP_NONE:
            tripped = True
            trip(ctl, live, ev_rows, ev_ctrl, reason, tick, value, limit, unit)
        if tripped:
            u = safe_v
        if write_voltage(fstate, istate, slot, u) != layout.DS_OK:
            st[layout.ST_WRITE_FAILS] += 1
            if not tripped:
                tripped = True
                trip(ctl, live, ev_rows, ev_ctrl, layout.TRIP_WRITE, tick, u, 0.0, layout.TU_V)
                write_voltage(fstate, istate, slot, safe_v)
            u = safe_v
        if cc[layout.C_DELAY] == 0.0:  # the observer's input is what acts over the next period
            applied = u
        else:
            applied = pending
            pending = u
        u_prev = u
        late_prev = late
        live[layout.LV_U] = u
        live[layout.LV_Y] = y
        live[layout.LV_XD] = xd
        live[layout.LV_T] = t
        # 4. Account timing, and the overrun trip.
        compute = now_ns() - wake
        reason, value, limit, unit, window_end = account_timing(
            g, st, tm, lim, burst, hist_late, hist_compute, ev_rows, ev_ctrl,
            tick, skip, late, wake_late, compute, window_end,
        )  # fmt: skip
        if reason != layout.TRIP_NONE and not tripped:
            tripped = True
            trip(ctl, live, ev_rows, ev_ctrl, reason, tick, value, limit, unit)
            write_voltage(fstate, istate, slot, safe_v)
            u = safe_v
            u_prev = safe_v
            live[layout.LV_U] = safe_v
        push_output(obs, u)  # the latency predictor's record of what was issued
        # 5. Push the telemetry row.
        push_row(
            ring_rows, ring_ctrl, ctl, tick, slot, t, y, xd, v_hat, u, s, wake_late, flags,
            status, mode, armed,
        )  # fmt: skip
        tick += 1
        st[layout.ST_TICKS] = tick
        store_release(ctl, layout.CTL_TICK, tick)
        slot += 1
        if load_acquire(ctl, layout.CTL_STOP) != 0 or (0 < tm[layout.TM_MAX_TICKS] <= tick):
            break
    write_voltage(fstate, istate, slot, safe_v)
    live[layout.LV_U] = safe_v
    store_release(ctl, layout.CTL_STATE, layout.LOOP_STOPPED)
    return tick
