"""The paced 20 kHz loop: the whole tick in compiled code, with the GIL released.

Each tick: wait for the slot's absolute deadline (sleep, then spin), take a new parameter
set if one was published, read the position, run the control tick, check limits, write
the voltage, account timing, push a telemetry row. Python never runs inside it; other
threads talk to it through the arrays it was given (layouts in rtctl.kernels.layout).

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

from rtctl.kernels.atomics import load_acquire, store_release
from rtctl.kernels.clock import now_ns, wait_until_ns
from rtctl.kernels.frozen import freeze_gains
from rtctl.kernels.guard import G_SIZE, guard_reset
from rtctl.kernels.jit import driver_kernel, kernel
from rtctl.kernels.layout import (
    C_DELAY,
    C_LATENCY,
    CTL_STATE,
    CTL_STOP,
    CTL_TICK,
    CTL_TRIP_REASON,
    DS_OK,
    LOOP_RUNNING,
    LOOP_STOPPED,
    LP_POSITION_LIMIT_M,
    LP_SAFE_V,
    LV_T,
    LV_U,
    LV_XD,
    LV_Y,
    MODE_OFF,
    O_AGE,
    O_AGE_SET,
    O_HIST_N,
    ST_TICKS,
    ST_WRITE_FAILS,
    TM_FROZEN_TICKS,
    TM_MAX_TICKS,
    TM_PERIOD_NS,
    TM_PHASE_NS,
    TM_SENSOR_TICKS,
    TM_SPIN_NS,
    TM_WINDOW_TICKS,
    TRIP_NONE,
    TRIP_WRITE,
    TU_V,
)
from rtctl.kernels.loopsteps import (
    OV_SIZE,
    OV_WINDOW_END,
    account_timing,
    check_sample,
    push_row,
    run_control,
    skip_missed,
    take_params,
    trip,
)
from rtctl.kernels.rawmem import borrow
from rtctl.kernels.reference import reference_at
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
    """Run until ``ctl[CTL_STOP]`` is set or ``timing[TM_MAX_TICKS]`` ticks ran; returns the
    number of ticks. ``read_position``/``write_voltage`` are the driver's compiled face;
    ``ev_rows``/``ev_ctrl`` the event ring (EV_* rows: mode, armed, trips, bursts).

    The loop starts off and disarmed (safe output) until it takes its first parameter set
    from the slot (P_* layout: mode, armed, references, gains); the engine publishes one
    before starting it, so that happens in the first tick.
    """
    # The engine holds every array for the loop's run: no reference counting on them.
    fstate = borrow(fstate)
    istate = borrow(istate)
    timing = borrow(timing)
    limits = borrow(limits)
    ctl = borrow(ctl)
    stats = borrow(stats)
    hist_late = borrow(hist_late)
    hist_compute = borrow(hist_compute)
    obs = borrow(obs)
    refs = borrow(refs)
    vrefs = borrow(vrefs)
    gains = borrow(gains)
    model = borrow(model)
    slot_seq = borrow(slot_seq)
    slot_data = borrow(slot_data)
    ring_rows = borrow(ring_rows)
    ring_ctrl = borrow(ring_ctrl)
    live = borrow(live)
    ev_rows = borrow(ev_rows)
    ev_ctrl = borrow(ev_ctrl)
    period = timing[TM_PERIOD_NS]
    spin = timing[TM_SPIN_NS]
    dt = period * 1e-9
    params = np.empty(slot_data.shape[1])
    seen = np.zeros(2)  # reference counters taken so far
    seen[:] = -1.0
    g = np.zeros(G_SIZE)
    guard_reset(g)
    burst = np.zeros(OV_SIZE, dtype=np.int64)
    burst[OV_WINDOW_END] = timing[TM_WINDOW_TICKS]
    cc = freeze_gains(gains)
    safe_v = limits[LP_SAFE_V]
    pos_limit = limits[LP_POSITION_LIMIT_M]
    frozen_ticks = timing[TM_FROZEN_TICKS]
    sensor_ticks = timing[TM_SENSOR_TICKS]
    last_seq = 0
    mode = MODE_OFF
    armed = False
    tripped = False
    clear_seq = -1.0
    reset_seq = -1.0
    u_prev = safe_v
    applied = safe_v
    pending = safe_v
    last_sample_slot = -1
    last_sample_t = 0.0
    late_prev = 0  # the previous tick's lateness within its slot, ns
    sensor_run = 0
    start = now_ns() + period
    if timing[TM_PHASE_NS] >= 0:  # at the phase of the driver's sample clock
        start += (timing[TM_PHASE_NS] - start) % period
    slot = 0
    tick = 0
    store_release(ctl, CTL_STATE, LOOP_RUNNING)
    while True:
        deadline = start + slot * period
        wake = wait_until_ns(deadline, spin)
        wake_late = wake - deadline  # the figure cyclictest reports; feeds the statistics
        skip = 0
        if wake_late >= period:
            skip = skip_missed(stats, obs, wake_late, period, u_prev)
            slot += skip
        late = wake_late - skip * period  # lateness within the slot this tick runs in
        t = slot * dt
        seq = slot_try_read(slot_seq, slot_data, params, last_seq)
        if seq >= 0:
            last_seq = seq
            mode, armed, still_tripped, clear_seq, reset_seq = take_params(
                params,
                seq,
                seen,
                refs,
                vrefs,
                gains,
                obs,
                g,
                stats,
                hist_late,
                hist_compute,
                ctl,
                ev_rows,
                ev_ctrl,
                tick,
                t,
                mode,
                armed,
                tripped,
                clear_seq,
                reset_seq,
            )
            if tripped and not still_tripped:  # a cleared trip restarts the fault count
                sensor_run = 0
            tripped = still_tripped
            cc = freeze_gains(gains)
        y, status, sample_ns = read_position(fstate, istate, slot)
        # The sample's time in the loop's seconds: the slot's start, unless the driver
        # says when it was measured (rtctl.driver.base). Then, when the model declares a
        # latency to compensate (C_LATENCY > 0), the predictor's horizon is the sample's
        # own age at the slot's start (O_AGE): a stream's value is 2 or 3 periods old by
        # the phase of its frames against the slots, not the declared 2.5.
        sample_t = t
        t_s = t
        obs[O_AGE_SET] = 0.0
        if sample_ns >= 0:
            sample_t = (sample_ns - start) * 1e-9
            t_s = sample_t
            if cc[C_LATENCY] > 0.0:
                age = min(max((t - sample_t) / dt, 0.0), O_HIST_N - 3.0 - cc[C_DELAY])
                obs[O_AGE] = age
                obs[O_AGE_SET] = 1.0
                t_s = sample_t + age * dt
        sensor_run, reason, value, limit, unit = check_sample(
            y, status, sensor_run, stats, sensor_ticks, pos_limit
        )
        u = u_prev
        s = xd = v_hat = math.nan
        flags = 0
        if not tripped and reason == TRIP_NONE and sensor_run == 0:
            slots = slot - last_sample_slot if last_sample_slot >= 0 else 1
            elapsed = slots * dt
            if sample_ns >= 0 and last_sample_slot >= 0:
                elapsed = sample_t - last_sample_t  # the samples' own spacing
            last_sample_slot = slot
            last_sample_t = sample_t
            u, s, xd, v_hat, flags, reason, value, limit, unit = run_control(
                t_s,
                dt,
                slots,
                elapsed,
                skip > 0,
                y,
                status,
                applied,
                u_prev,
                (late + late_prev) * 1e-9,
                mode,
                armed,
                obs,
                refs,
                vrefs,
                g,
                stats,
                limits,
                frozen_ticks,
                gains,
                model,
            )
            if obs[O_AGE_SET] != 0.0:
                # Telemetry keeps its rule (TEL_T: the sample's time plus the declared
                # latency, TEL_XD the reference then), which the tracking figures
                # (rtctl.engine.runner) undo to compare each sample with its reference.
                t_s = sample_t + cc[C_LATENCY] * dt
                if math.isfinite(xd):
                    xd = reference_at(t_s, refs)[0]
        if not tripped and reason != TRIP_NONE:
            tripped = True
            trip(ctl, live, ev_rows, ev_ctrl, reason, tick, value, limit, unit)
        if tripped:
            u = safe_v
        if write_voltage(fstate, istate, slot, u) != DS_OK:
            stats[ST_WRITE_FAILS] += 1
            if not tripped:
                tripped = True
                trip(ctl, live, ev_rows, ev_ctrl, TRIP_WRITE, tick, u, 0.0, TU_V)
                write_voltage(fstate, istate, slot, safe_v)
            u = safe_v
        if cc[C_DELAY] == 0.0:  # the observer's input is what acts over the next period
            applied = u
        else:
            applied = pending
            pending = u
        u_prev = u
        late_prev = late
        live[LV_U] = u
        live[LV_Y] = y
        live[LV_XD] = xd
        live[LV_T] = t_s
        compute = now_ns() - wake
        age_ns = wake + compute - sample_ns if sample_ns >= 0 and sensor_run == 0 else -1
        reason, value, limit, unit = account_timing(
            g,
            stats,
            timing,
            limits,
            burst,
            hist_late,
            hist_compute,
            ev_rows,
            ev_ctrl,
            tick,
            skip,
            late,
            wake_late,
            compute,
            age_ns,
        )
        if reason != TRIP_NONE and not tripped:
            tripped = True
            trip(ctl, live, ev_rows, ev_ctrl, reason, tick, value, limit, unit)
            write_voltage(fstate, istate, slot, safe_v)
            u = safe_v
            u_prev = safe_v
            live[LV_U] = safe_v
        push_output(obs, u)  # the latency predictor's record of what was issued
        trip_reason = ctl[CTL_TRIP_REASON]
        push_row(
            ring_rows,
            ring_ctrl,
            tick,
            slot,
            t_s,
            y,
            xd,
            v_hat,
            u,
            s,
            wake_late,
            flags,
            status,
            trip_reason,
            mode,
            armed,
        )
        tick += 1
        stats[ST_TICKS] = tick
        store_release(ctl, CTL_TICK, tick)
        slot += 1
        if load_acquire(ctl, CTL_STOP) != 0 or (0 < timing[TM_MAX_TICKS] <= tick):
            break
    write_voltage(fstate, istate, slot, safe_v)
    live[LV_U] = safe_v
    store_release(ctl, CTL_STATE, LOOP_STOPPED)
    return tick
