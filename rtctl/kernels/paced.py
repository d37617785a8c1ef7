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
from rtctl.kernels.frozen import freeze_gains, freeze_model
from rtctl.kernels.guard import (
    G_PRED,
    G_SIZE,
    frozen_check,
    frozen_reset,
    guard_reset,
    miss_density,
    observer_age,
    predict_next,
    trust_after,
)
from rtctl.kernels.jit import driver_kernel, kernel
from rtctl.kernels.layout import (
    C_DELAY,
    C_DESIGN,
    C_H,
    C_SIZE,
    CTL_ARMED,
    CTL_MODE,
    CTL_PARAM_SEQ,
    CTL_PARAM_TICK,
    CTL_STATE,
    CTL_STOP,
    CTL_TICK,
    CTL_TRIP_REASON,
    CTL_TRIP_TICK,
    DS_HELD,
    DS_OK,
    EV_A,
    EV_B,
    EV_C,
    EV_D,
    EV_KIND,
    EV_TICK,
    EVENT_ARMED,
    EVENT_MODE,
    EVENT_OVERRUN_BURST,
    EVENT_TRIP,
    EVENT_TRIP_CLEARED,
    F_BAD_STATE,
    F_CLAMPED,
    F_SLEWED,
    FW_ARMED_SHIFT,
    FW_MODE_SHIFT,
    FW_STATUS_SHIFT,
    FW_TRIP_SHIFT,
    LOOP_RUNNING,
    LOOP_STOPPED,
    LOOP_TRIPPED,
    LP_FROZEN_BAND_M,
    LP_FROZEN_MOTION_M,
    LP_INNOVATION_M,
    LP_LATE_DECAY,
    LP_MAX_LATE_FRACTION,
    LP_POSITION_LIMIT_M,
    LP_SAFE_V,
    LP_TRUST_STEP,
    LV_T,
    LV_TRIP_LIMIT,
    LV_TRIP_UNIT,
    LV_TRIP_VALUE,
    LV_U,
    LV_XD,
    LV_Y,
    MODE_CLOSED_LOOP,
    MODE_OFF,
    MODE_OPEN_LOOP,
    O_COAST_MISS,
    O_HIST_N,
    O_PEAK,
    O_READY,
    O_V,
    O_W,
    O_Y,
    P_ARMED,
    P_BLEND_S,
    P_CLEAR_SEQ,
    P_GAINS,
    P_MODE,
    P_REF,
    P_REF_SEQ,
    P_RESET_SEQ,
    P_VREF,
    P_VREF_SEQ,
    R_BLEND_S,
    R_BLEND_T0,
    R_SIZE,
    R_T0,
    ST_BURSTS,
    ST_CONSECUTIVE,
    ST_DEGRADED_TICKS,
    ST_LATE_TICKS,
    ST_LIMITED,
    ST_MAX_COMPUTE_NS,
    ST_MAX_CONSECUTIVE,
    ST_MAX_FROZEN_TICKS,
    ST_MAX_INNOVATION_NM,
    ST_MAX_LATE_NS,
    ST_MAX_LATE_PPM,
    ST_MISSED,
    ST_SENSOR_FAULTS,
    ST_SKIPPED,
    ST_SUM_COMPUTE_NS,
    ST_SUM_LATE_NS,
    ST_TICKS,
    ST_WINDOW_MISSES,
    ST_WRITE_FAILS,
    TEL_FLAGS,
    TEL_LATE_NS,
    TEL_S,
    TEL_SEQ,
    TEL_SLOT,
    TEL_T,
    TEL_U,
    TEL_V_HAT,
    TEL_XD,
    TEL_Y,
    TM_BURST_SLOTS,
    TM_COMPUTE_BIN_NS,
    TM_FROZEN_TICKS,
    TM_LATE_BIN_NS,
    TM_MAX_TICKS,
    TM_PERIOD_NS,
    TM_SENSOR_TICKS,
    TM_SPIN_NS,
    TM_TRIP_CONSECUTIVE,
    TM_WINDOW_MAX,
    TM_WINDOW_TICKS,
    TRIP_FROZEN,
    TRIP_INNOVATION,
    TRIP_NAN,
    TRIP_NONE,
    TRIP_OVERRUN,
    TRIP_POSITION,
    TRIP_PREDICTED,
    TRIP_SENSOR,
    TRIP_STATE,
    TRIP_WRITE,
    TU_FRACTION,
    TU_M,
    TU_NONE,
    TU_SLOTS,
    TU_TICKS,
    TU_V,
    Params,
)
from rtctl.kernels.observer import observer_reset
from rtctl.kernels.reference import reference_at
from rtctl.kernels.shm import ring_commit, ring_reserve, slot_try_read
from rtctl.kernels.smc import limit_voltage
from rtctl.kernels.tick import degraded_tick, observe, push_output, real_beam_pause

__all__ = ["control_load", "control_store", "paced_loop"]

# The sample is judged (innovation, frozen) once the observer's velocity is an estimate,
# not its start's assumption of 0: 20 samples = 1 ms = 10/h at the default h.
OBSERVER_SETTLE_TICKS = 20


@kernel
def control_store(ctl: np.ndarray, index: int, value: int) -> None:
    """Python's side of a control word: a release store (stop requests)."""
    store_release(ctl, index, value)


@kernel
def control_load(ctl: np.ndarray, index: int) -> int:
    """Python's side of a control word: an acquire load (state, tick)."""
    return load_acquire(ctl, index)


@kernel
def _bin(hist: np.ndarray, value_ns: int, width_ns: int) -> None:
    i = value_ns // width_ns if value_ns > 0 else 0
    n = hist.shape[0]
    hist[i if i < n else n - 1] += 1


@kernel
def _event(
    ev_rows: np.ndarray,
    ev_ctrl: np.ndarray,
    tick: int,
    kind: int,
    a: float,
    b: float,
    c: float,
    d: float,
) -> None:
    """Push one event row; never waits (a full ring counts it as dropped)."""
    idx = ring_reserve(ev_ctrl, ev_rows.shape[0])
    if idx >= 0:
        ev_rows[idx, EV_TICK] = tick
        ev_rows[idx, EV_KIND] = kind
        ev_rows[idx, EV_A] = a
        ev_rows[idx, EV_B] = b
        ev_rows[idx, EV_C] = c
        ev_rows[idx, EV_D] = d
        ring_commit(ev_ctrl)


@kernel
def _trip(
    ctl: np.ndarray,
    live: np.ndarray,
    ev_rows: np.ndarray,
    ev_ctrl: np.ndarray,
    reason: int,
    tick: int,
    value: float,
    limit: float,
    unit: int,
) -> None:
    """Record why the loop trips (reason, tick, the value and the limit it crossed), and
    announce it; the state word last, so whoever sees TRIPPED sees the rest too."""
    live[LV_TRIP_VALUE] = value
    live[LV_TRIP_LIMIT] = limit
    live[LV_TRIP_UNIT] = unit
    ctl[CTL_TRIP_REASON] = reason
    ctl[CTL_TRIP_TICK] = tick
    _event(ev_rows, ev_ctrl, tick, EVENT_TRIP, reason, value, limit, unit)
    store_release(ctl, CTL_STATE, LOOP_TRIPPED)


@kernel
def _new_reference(refs: np.ndarray, new: np.ndarray, t_s: float, blend_s: float) -> None:
    """Make ``new`` the current reference, blending from the one in use over ``blend_s``.
    A start time < 0 means 'from the tick that applies it'."""
    refs[1, :] = refs[0, :]
    refs[0, :] = new
    if refs[0, R_T0] < 0.0:
        refs[0, R_T0] = t_s
    refs[0, R_BLEND_T0] = t_s
    refs[0, R_BLEND_S] = blend_s


@kernel
def _apply_params(
    p: np.ndarray,
    last: np.ndarray,
    refs: np.ndarray,
    vrefs: np.ndarray,
    c: np.ndarray,
    obs: np.ndarray,
    t_s: float,
) -> None:
    """Take a parameter set at a tick boundary. ``last`` holds the reference counters seen
    so far: only a reference that changed is blended into, and a changed observer gain
    re-anchors w so that the velocity estimate (w + h y) does not jump."""
    if p[P_REF_SEQ] != last[0]:
        last[0] = p[P_REF_SEQ]
        _new_reference(refs, p[P_REF : P_REF + R_SIZE], t_s, p[P_BLEND_S])
    if p[P_VREF_SEQ] != last[1]:
        last[1] = p[P_VREF_SEQ]
        _new_reference(vrefs, p[P_VREF : P_VREF + R_SIZE], t_s, p[P_BLEND_S])
    h_old = c[C_H]
    c[:] = p[P_GAINS : P_GAINS + C_SIZE]
    if c[C_H] != h_old and obs[O_READY] != 0.0:
        obs[O_W] = obs[O_V] - c[C_H] * obs[O_Y]


@kernel
def _reset_stats(st: np.ndarray, hist_late: np.ndarray, hist_compute: np.ndarray) -> None:
    ticks = st[ST_TICKS]
    st[:] = 0
    st[ST_TICKS] = ticks
    hist_late[:] = 0
    hist_compute[:] = 0


@kernel
def _guards(
    g: np.ndarray,
    st: np.ndarray,
    obs_ready: bool,
    held: bool,
    y: float,
    v_prev: float,
    v_hat: float,
    applied: float,
    volts_next: float,
    slots: int,
    coast_peak: float,
    coast_miss: float,
    jitter_s: float,
    trust: float,
    dt: float,
    lim: np.ndarray,
    frozen_ticks: int,
    m: Params,
) -> tuple[int, float, float, int]:
    """The model-based checks of a good sample (rtctl.kernels.guard): (TRIP_* or
    TRIP_NONE, value, limit, TU_*). ``obs_ready``: the observer had a previous sample;
    ``held``: the driver's DS_HELD (the sample is not new); ``applied``: the voltage that
    acted up to this sample, ``volts_next``: the one that acts until the next;
    ``coast_peak``/``coast_miss``: the largest |x| of its coast when ``slots`` > 1 were
    skipped over, and how far from the sample the coast ended; ``jitter_s``: this tick's
    and the previous one's lateness within their slots, added."""
    pos_limit = lim[LP_POSITION_LIMIT_M]
    # The sample is judged against the observer's estimate only once that is one (not
    # its start's assumption of 0 velocity), and only when the sample is new.
    settled = observer_age(g, obs_ready) > OBSERVER_SETTLE_TICKS
    if not settled or held:
        frozen_reset(g)
        if not obs_ready:
            return TRIP_NONE, 0.0, 0.0, TU_NONE
    innov_limit = lim[LP_INNOVATION_M]
    # The excursion no sample saw, on a coasted path that ended where the beam was found.
    if slots > 1 and coast_peak > pos_limit and coast_miss <= max(innov_limit, 1e-6):
        return TRIP_PREDICTED, coast_peak, pos_limit, TU_M
    if slots == 1 and trust >= 1.0 and settled and not held and innov_limit > 0.0:
        # A card that samples when the tick wakes took these two samples up to their
        # ticks' lateness off their slots: the beam moved |v| x that meanwhile.
        r = abs(y - g[G_PRED]) - abs(v_prev) * jitter_s
        r_nm = int(r * 1e9)
        if r_nm > st[ST_MAX_INNOVATION_NM]:
            st[ST_MAX_INNOVATION_NM] = r_nm
        if r > innov_limit:
            return TRIP_INNOVATION, r, innov_limit, TU_M
    if frozen_ticks > 0 and settled and not held:
        run, motion = frozen_check(g, y, v_hat, applied, slots, dt, lim[LP_FROZEN_BAND_M], m)
        if run > st[ST_MAX_FROZEN_TICKS]:
            st[ST_MAX_FROZEN_TICKS] = int(run)
        if run >= frozen_ticks and motion > lim[LP_FROZEN_MOTION_M]:
            return TRIP_FROZEN, motion, lim[LP_FROZEN_MOTION_M], TU_M
    x_next = predict_next(y, v_hat, volts_next, dt, m)
    g[G_PRED] = x_next  # the next sample's innovation: one model step per tick, not two
    excursion = max(abs(y), abs(x_next))
    if excursion > pos_limit:
        return TRIP_PREDICTED, excursion, pos_limit, TU_M
    return TRIP_NONE, 0.0, 0.0, TU_NONE


@kernel
def _account_misses(
    g: np.ndarray,
    st: np.ndarray,
    tm: np.ndarray,
    lim: np.ndarray,
    burst: np.ndarray,
    ev_rows: np.ndarray,
    ev_ctrl: np.ndarray,
    tick: int,
    skip: int,
    missed_slots: int,
    wake_late: int,
) -> tuple[int, float, float, int]:
    """Count this tick's missed slots (the skipped ones, plus its own if its output came
    after the slot's end), announce a burst that ended, and decide the overrun trip:
    TRIP_OVERRUN with its value, limit and unit, or TRIP_NONE."""
    density = miss_density(g, skip + 1, missed_slots, lim[LP_LATE_DECAY])
    ppm = int(density * 1e6)
    if ppm > st[ST_MAX_LATE_PPM]:
        st[ST_MAX_LATE_PPM] = ppm
    if missed_slots > 0:
        st[ST_MISSED] += 1
        st[ST_WINDOW_MISSES] += missed_slots
        st[ST_CONSECUTIVE] += missed_slots
        if st[ST_CONSECUTIVE] > st[ST_MAX_CONSECUTIVE]:
            st[ST_MAX_CONSECUTIVE] = st[ST_CONSECUTIVE]
        if burst[0] == 0:
            burst[1] = tick
            burst[2] = 0
        burst[0] += missed_slots
        if wake_late > burst[2]:
            burst[2] = wake_late
    else:
        st[ST_CONSECUTIVE] = 0
        if 0 < tm[TM_BURST_SLOTS] <= burst[0]:
            st[ST_BURSTS] += 1
            first, slots, max_late = float(burst[1]), float(burst[0]), float(burst[2])
            _event(ev_rows, ev_ctrl, tick, EVENT_OVERRUN_BURST, first, slots, max_late, 0.0)
        burst[0] = 0
    if 0 < tm[TM_TRIP_CONSECUTIVE] <= st[ST_CONSECUTIVE]:
        return TRIP_OVERRUN, float(st[ST_CONSECUTIVE]), float(tm[TM_TRIP_CONSECUTIVE]), TU_SLOTS
    if 0 <= tm[TM_WINDOW_MAX] < st[ST_WINDOW_MISSES]:
        return TRIP_OVERRUN, float(st[ST_WINDOW_MISSES]), float(tm[TM_WINDOW_MAX]), TU_SLOTS
    if density > lim[LP_MAX_LATE_FRACTION]:
        return TRIP_OVERRUN, density, lim[LP_MAX_LATE_FRACTION], TU_FRACTION
    return TRIP_NONE, 0.0, 0.0, TU_NONE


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
    """Run until ``ctl[CTL_STOP]`` is set or ``tm[TM_MAX_TICKS]`` ticks ran; returns the
    number of ticks. ``read_position``/``write_voltage`` are the driver's compiled face;
    ``ev_rows``/``ev_ctrl`` the event ring (EV_* rows: mode, armed, trips, bursts).

    The loop starts off and disarmed (safe output) until it takes its first parameter set
    from the slot (P_* layout: mode, armed, references, gains); the engine publishes one
    before starting it, so that happens in the first tick.
    """
    # The names rtctl.engine.arrays.LoopArrays passes them by; the body's short ones.
    tm, lim, st, c, m = timing, limits, stats, gains, model
    period = tm[TM_PERIOD_NS]
    spin = tm[TM_SPIN_NS]
    dt = period * 1e-9
    capacity = ring_rows.shape[0]
    params = np.empty(slot_data.shape[1])
    seen = np.zeros(2)  # reference counters taken so far
    seen[:] = -1.0
    g = np.zeros(G_SIZE)
    guard_reset(g)
    burst = np.zeros(3, dtype=np.int64)  # missed slots in the current run, first tick, max late
    cc = freeze_gains(c)
    mm = freeze_model(m)
    safe_v = lim[LP_SAFE_V]
    pos_limit = lim[LP_POSITION_LIMIT_M]
    frozen_ticks = tm[TM_FROZEN_TICKS]
    trust_step = lim[LP_TRUST_STEP]
    last_seq = 0
    mode = MODE_OFF
    armed = False
    clear_seq = -1.0
    reset_seq = -1.0
    u_prev = safe_v
    applied = safe_v
    pending = safe_v
    last_sample_slot = -1
    late_prev = 0  # the previous tick's lateness within its slot, ns
    sensor_run = 0
    window_end = tm[TM_WINDOW_TICKS]
    tripped = False
    start = now_ns() + period
    slot = 0
    tick = 0
    store_release(ctl, CTL_STATE, LOOP_RUNNING)
    while True:
        deadline = start + slot * period
        wake = wait_until_ns(deadline, spin)
        wake_late = wake - deadline  # the figure cyclictest reports; feeds the statistics
        late = wake_late  # lateness within the slot this tick runs in
        skip = 0
        if late >= period:
            skip = late // period
            slot += skip
            st[ST_SKIPPED] += skip
            st[ST_LATE_TICKS] += 1
            late -= skip * period
            # The output record is per slot: the skipped slots held the last output.
            for _ in range(min(skip, O_HIST_N)):
                push_output(obs, u_prev)
        t = slot * dt
        seq = slot_try_read(slot_seq, slot_data, params, last_seq)
        if seq >= 0:
            last_seq = seq
            _apply_params(params, seen, refs, vrefs, c, obs, t)
            cc = freeze_gains(c)
            new_mode = int(params[P_MODE])
            new_armed = params[P_ARMED] != 0.0
            if new_mode != mode:
                _event(ev_rows, ev_ctrl, tick, EVENT_MODE, new_mode, 0.0, 0.0, 0.0)
            if new_armed != armed:
                flag = 1.0 if new_armed else 0.0
                _event(ev_rows, ev_ctrl, tick, EVENT_ARMED, flag, 0.0, 0.0, 0.0)
            mode = new_mode
            armed = new_armed
            if clear_seq >= 0.0 and params[P_CLEAR_SEQ] != clear_seq and tripped:
                tripped = False
                sensor_run = 0
                st[ST_CONSECUTIVE] = 0
                st[ST_WINDOW_MISSES] = 0
                observer_reset(obs)
                guard_reset(g)
                ctl[CTL_TRIP_REASON] = TRIP_NONE
                _event(ev_rows, ev_ctrl, tick, EVENT_TRIP_CLEARED, 0.0, 0.0, 0.0, 0.0)
                store_release(ctl, CTL_STATE, LOOP_RUNNING)
            clear_seq = params[P_CLEAR_SEQ]
            if reset_seq >= 0.0 and params[P_RESET_SEQ] != reset_seq:
                _reset_stats(st, hist_late, hist_compute)
            reset_seq = params[P_RESET_SEQ]
            ctl[CTL_MODE] = mode
            ctl[CTL_ARMED] = 1 if armed else 0
            ctl[CTL_PARAM_TICK] = tick
            # Release, last: whoever sees this sequence number sees its tick and mode too.
            store_release(ctl, CTL_PARAM_SEQ, seq)
        y, status = read_position(fstate, istate, slot)
        u = u_prev
        s = math.nan
        xd = math.nan
        v_hat = math.nan
        flags = 0
        reason = TRIP_NONE
        value = 0.0
        limit = 0.0
        unit = TU_NONE
        good = status in (DS_OK, DS_HELD)
        if not good:
            sensor_run += 1
            st[ST_SENSOR_FAULTS] += 1
            if sensor_run >= tm[TM_SENSOR_TICKS]:
                reason, unit = TRIP_SENSOR, TU_TICKS
                value, limit = float(sensor_run), float(tm[TM_SENSOR_TICKS])
        else:
            sensor_run = 0
            if not math.isfinite(y):
                reason, value, limit, unit = TRIP_NAN, y, 0.0, TU_NONE
            elif abs(y) > pos_limit:
                reason, value, limit, unit = TRIP_POSITION, abs(y), pos_limit, TU_M
        if not tripped and reason == TRIP_NONE and good:
            slots = slot - last_sample_slot if last_sample_slot >= 0 else 1
            elapsed = slots * dt
            last_sample_slot = slot
            ready = obs[O_READY] != 0.0
            v_prev = obs[O_V]
            trust = trust_after(g, skip > 0, trust_step)
            if trust < 1.0:
                st[ST_DEGRADED_TICKS] += 1
            if mode == MODE_CLOSED_LOOP and armed:
                # After a late tick the feedback is withdrawn to the model's feed-forward
                # and brought back as the observer re-converges (docs/safety.md).
                u, s, xd, v_hat, flags = degraded_tick(
                    t, elapsed, y, applied, u_prev, obs, refs, cc, mm, trust
                )
            else:
                v_hat = observe(obs, y, applied, elapsed, cc, mm)
                if cc[C_DESIGN] != 0.0:
                    real_beam_pause(obs)  # the next closed-loop tick starts it afresh
                xd = reference_at(t, refs)[0]
                target = safe_v
                if mode == MODE_OPEN_LOOP and armed:
                    target = reference_at(t, vrefs)[0]
                u, flags = limit_voltage(target, u_prev, cc)  # off/disarm ramps at the slew
                if not math.isfinite(v_hat):
                    flags |= F_BAD_STATE
            if flags & F_BAD_STATE:
                reason, value, limit, unit = TRIP_STATE, v_hat, 0.0, TU_NONE
            else:
                reason, value, limit, unit = _guards(
                    g,
                    st,
                    ready,
                    status == DS_HELD,
                    y,
                    v_prev,
                    v_hat,
                    applied,
                    u if cc[C_DELAY] == 0.0 else u_prev,  # what acts until the next sample
                    slots,
                    obs[O_PEAK],
                    obs[O_COAST_MISS],
                    (late + late_prev) * 1e-9,
                    trust,
                    dt,
                    lim,
                    frozen_ticks,
                    mm,
                )
                if flags & (F_CLAMPED | F_SLEWED):
                    st[ST_LIMITED] += 1
        if not tripped and reason != TRIP_NONE:
            tripped = True
            _trip(ctl, live, ev_rows, ev_ctrl, reason, tick, value, limit, unit)
        if tripped:
            u = safe_v
        if write_voltage(fstate, istate, slot, u) != DS_OK:
            st[ST_WRITE_FAILS] += 1
            if not tripped:
                tripped = True
                _trip(ctl, live, ev_rows, ev_ctrl, TRIP_WRITE, tick, u, 0.0, TU_V)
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
        live[LV_T] = t
        compute = now_ns() - wake
        # Timing accounting and the overrun trip.
        missed_slots = skip + (1 if late + compute > period else 0)
        reason, value, limit, unit = _account_misses(
            g, st, tm, lim, burst, ev_rows, ev_ctrl, tick, skip, missed_slots, wake_late
        )
        if reason != TRIP_NONE and not tripped:
            tripped = True
            _trip(ctl, live, ev_rows, ev_ctrl, reason, tick, value, limit, unit)
            write_voltage(fstate, istate, slot, safe_v)
            u = safe_v
            u_prev = safe_v
            live[LV_U] = safe_v
        push_output(obs, u)  # the latency predictor's record of what was issued
        if tick + 1 >= window_end:
            window_end += tm[TM_WINDOW_TICKS]
            st[ST_WINDOW_MISSES] = 0
        if wake_late > st[ST_MAX_LATE_NS]:
            st[ST_MAX_LATE_NS] = wake_late
        if compute > st[ST_MAX_COMPUTE_NS]:
            st[ST_MAX_COMPUTE_NS] = compute
        st[ST_SUM_COMPUTE_NS] += compute
        st[ST_SUM_LATE_NS] += wake_late
        _bin(hist_late, wake_late, tm[TM_LATE_BIN_NS])
        _bin(hist_compute, compute, tm[TM_COMPUTE_BIN_NS])
        # Telemetry: never waits; a full ring counts the row as dropped.
        idx = ring_reserve(ring_ctrl, capacity)
        if idx >= 0:  # element stores, not a row view: a view would count references
            ring_rows[idx, TEL_SEQ] = tick
            ring_rows[idx, TEL_SLOT] = slot
            ring_rows[idx, TEL_T] = t
            ring_rows[idx, TEL_Y] = y
            ring_rows[idx, TEL_XD] = xd
            ring_rows[idx, TEL_V_HAT] = v_hat
            ring_rows[idx, TEL_U] = u
            ring_rows[idx, TEL_S] = s
            ring_rows[idx, TEL_LATE_NS] = wake_late
            ring_rows[idx, TEL_FLAGS] = (
                flags
                | (status << FW_STATUS_SHIFT)
                | (ctl[CTL_TRIP_REASON] << FW_TRIP_SHIFT)
                | (mode << FW_MODE_SHIFT)
                | ((1 if armed else 0) << FW_ARMED_SHIFT)
            )
            ring_commit(ring_ctrl)
        tick += 1
        st[ST_TICKS] = tick
        store_release(ctl, CTL_TICK, tick)
        slot += 1
        if load_acquire(ctl, CTL_STOP) != 0 or (0 < tm[TM_MAX_TICKS] <= tick):
            break
    write_voltage(fstate, istate, slot, safe_v)
    live[LV_U] = safe_v
    store_release(ctl, CTL_STATE, LOOP_STOPPED)
    return tick
