"""The steps of one paced tick (rtctl.kernels.paced.paced_loop), each its own kernel.

In tick order: :func:`skip_missed_slots` (a wake-up a period or more late), then
:func:`take_params` (a new parameter set at the tick boundary), :func:`check_sample` (the
driver's sample), :func:`run_control` (the control law or the open-loop output, and the
model-based guards), :func:`account_timing` (missed slots, the overrun trip, statistics
and histograms) and :func:`push_row` (one telemetry row). The loop itself keeps what
needs the driver's compiled functions (read, write) and the tick's scalar state.

The steps are inline kernels: numba inlines them into the loop at IR level, so the loop
stays one compiled function with the code a single long body had (numba would otherwise
call each across a function boundary, with its argument marshalling and status checks,
every tick). The helpers they call that already were calls (events, trips, guards,
miss accounting) stay plain kernels.

Array layouts are rtctl.kernels.layout's, read as ``layout.NAME``: numba resolves a
module attribute to a compile-time constant, exactly as an imported name (the optimised
LLVM IR of the two spellings is the same but for value names).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from rtctl.kernels import layout
from rtctl.kernels.atomics import store_release
from rtctl.kernels.guard import (
    G_PRED,
    frozen_check,
    frozen_reset,
    guard_reset,
    miss_density,
    observer_age,
    predict_next,
    trust_after,
)
from rtctl.kernels.jit import inline_kernel, kernel
from rtctl.kernels.layout import Params
from rtctl.kernels.observer import observer_reset
from rtctl.kernels.reference import reference_at
from rtctl.kernels.shm import ring_commit, ring_reserve
from rtctl.kernels.smc import limit_voltage
from rtctl.kernels.tick import degraded_tick, observe, push_output, real_beam_pause

__all__ = [
    "OBSERVER_SETTLE_TICKS",
    "account_timing",
    "check_sample",
    "push_row",
    "run_control",
    "skip_missed_slots",
    "take_params",
    "trip",
]

# The sample is judged (innovation, frozen) once the observer's velocity is an estimate,
# not its start's assumption of 0: 20 samples = 1 ms = 10/h at the default h.
OBSERVER_SETTLE_TICKS = 20

NO_TRIP = (layout.TRIP_NONE, 0.0, 0.0, layout.TU_NONE)  # (reason, value, limit, unit)

# The columns of an event row and of a telemetry row, in the order their values are given.
EV_COLUMNS = (layout.EV_TICK, layout.EV_KIND, layout.EV_A, layout.EV_B, layout.EV_C, layout.EV_D)
TEL_COLUMNS = (
    *(layout.TEL_SEQ, layout.TEL_SLOT, layout.TEL_T, layout.TEL_Y, layout.TEL_XD),
    *(layout.TEL_V_HAT, layout.TEL_U, layout.TEL_S, layout.TEL_LATE_NS, layout.TEL_FLAGS),
)


@inline_kernel
def _store_row(rows: np.ndarray, idx: int, columns: tuple[int, ...], values: Any) -> None:
    """``rows[idx, columns[i]] = values[i]`` for each column, as element stores (a row view
    would count references); numba unrolls the loop into the stores it stands for."""
    for i in range(len(columns)):
        rows[idx, columns[i]] = values[i]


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
        values = (float(tick), float(kind), float(a), float(b), float(c), float(d))
        _store_row(ev_rows, idx, EV_COLUMNS, values)
        ring_commit(ev_ctrl)


@kernel
def trip(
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
    live[layout.LV_TRIP_VALUE] = value
    live[layout.LV_TRIP_LIMIT] = limit
    live[layout.LV_TRIP_UNIT] = unit
    ctl[layout.CTL_TRIP_REASON] = reason
    ctl[layout.CTL_TRIP_TICK] = tick
    _event(ev_rows, ev_ctrl, tick, layout.EVENT_TRIP, reason, value, limit, unit)
    store_release(ctl, layout.CTL_STATE, layout.LOOP_TRIPPED)


@kernel
def _new_reference(refs: np.ndarray, new: np.ndarray, t_s: float, blend_s: float) -> None:
    """Make ``new`` the current reference, blending from the one in use over ``blend_s``.
    A start time < 0 means 'from the tick that applies it'."""
    refs[1, :] = refs[0, :]
    refs[0, :] = new
    if refs[0, layout.R_T0] < 0.0:
        refs[0, layout.R_T0] = t_s
    refs[0, layout.R_BLEND_T0] = t_s
    refs[0, layout.R_BLEND_S] = blend_s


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
    r_size = layout.R_SIZE
    blend_s = p[layout.P_BLEND_S]
    if p[layout.P_REF_SEQ] != last[0]:
        last[0] = p[layout.P_REF_SEQ]
        _new_reference(refs, p[layout.P_REF : layout.P_REF + r_size], t_s, blend_s)
    if p[layout.P_VREF_SEQ] != last[1]:
        last[1] = p[layout.P_VREF_SEQ]
        _new_reference(vrefs, p[layout.P_VREF : layout.P_VREF + r_size], t_s, blend_s)
    h_old = c[layout.C_H]
    c[:] = p[layout.P_GAINS : layout.P_GAINS + layout.C_SIZE]
    if c[layout.C_H] != h_old and obs[layout.O_READY] != 0.0:
        obs[layout.O_W] = obs[layout.O_V] - c[layout.C_H] * obs[layout.O_Y]


@kernel
def _reset_stats(st: np.ndarray, hist_late: np.ndarray, hist_compute: np.ndarray) -> None:
    ticks = st[layout.ST_TICKS]
    st[:] = 0
    st[layout.ST_TICKS] = ticks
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
    pos_limit = lim[layout.LP_POSITION_LIMIT_M]
    tu_m = layout.TU_M
    # The sample is judged against the observer's estimate only once that is one (not
    # its start's assumption of 0 velocity), and only when the sample is new.
    settled = observer_age(g, obs_ready) > OBSERVER_SETTLE_TICKS
    if not settled or held:
        frozen_reset(g)
        if not obs_ready:
            return NO_TRIP
    innov_limit = lim[layout.LP_INNOVATION_M]
    # The excursion no sample saw, on a coasted path that ended where the beam was found.
    if slots > 1 and coast_peak > pos_limit and coast_miss <= max(innov_limit, 1e-6):
        return layout.TRIP_PREDICTED, coast_peak, pos_limit, tu_m
    if slots == 1 and trust >= 1.0 and settled and not held and innov_limit > 0.0:
        # A card that samples when the tick wakes took these two samples up to their
        # ticks' lateness off their slots: the beam moved |v| x that meanwhile.
        r = abs(y - g[G_PRED]) - abs(v_prev) * jitter_s
        r_nm = int(r * 1e9)
        if r_nm > st[layout.ST_MAX_INNOVATION_NM]:
            st[layout.ST_MAX_INNOVATION_NM] = r_nm
        if r > innov_limit:
            return layout.TRIP_INNOVATION, r, innov_limit, tu_m
    if frozen_ticks > 0 and settled and not held:
        band, motion_limit = lim[layout.LP_FROZEN_BAND_M], lim[layout.LP_FROZEN_MOTION_M]
        run, motion = frozen_check(g, y, v_hat, applied, slots, dt, band, m)
        if run > st[layout.ST_MAX_FROZEN_TICKS]:
            st[layout.ST_MAX_FROZEN_TICKS] = int(run)
        if run >= frozen_ticks and motion > motion_limit:
            return layout.TRIP_FROZEN, motion, motion_limit, tu_m
    x_next = predict_next(y, v_hat, volts_next, dt, m)
    g[G_PRED] = x_next  # the next sample's innovation: one model step per tick, not two
    excursion = max(abs(y), abs(x_next))
    if excursion > pos_limit:
        return layout.TRIP_PREDICTED, excursion, pos_limit, tu_m
    return NO_TRIP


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
    density = miss_density(g, skip + 1, missed_slots, lim[layout.LP_LATE_DECAY])
    ppm = int(density * 1e6)
    if ppm > st[layout.ST_MAX_LATE_PPM]:
        st[layout.ST_MAX_LATE_PPM] = ppm
    if missed_slots > 0:
        st[layout.ST_MISSED] += 1
        st[layout.ST_WINDOW_MISSES] += missed_slots
        st[layout.ST_CONSECUTIVE] += missed_slots
        if st[layout.ST_CONSECUTIVE] > st[layout.ST_MAX_CONSECUTIVE]:
            st[layout.ST_MAX_CONSECUTIVE] = st[layout.ST_CONSECUTIVE]
        if burst[0] == 0:
            burst[1] = tick
            burst[2] = 0
        burst[0] += missed_slots
        if wake_late > burst[2]:
            burst[2] = wake_late
    else:
        st[layout.ST_CONSECUTIVE] = 0
        if 0 < tm[layout.TM_BURST_SLOTS] <= burst[0]:
            st[layout.ST_BURSTS] += 1
            first, slots, max_late = float(burst[1]), float(burst[0]), float(burst[2])
            kind = layout.EVENT_OVERRUN_BURST
            _event(ev_rows, ev_ctrl, tick, kind, first, slots, max_late, 0.0)
        burst[0] = 0
    consecutive, window = st[layout.ST_CONSECUTIVE], st[layout.ST_WINDOW_MISSES]
    trip_consecutive, window_max = tm[layout.TM_TRIP_CONSECUTIVE], tm[layout.TM_WINDOW_MAX]
    max_fraction = lim[layout.LP_MAX_LATE_FRACTION]
    if 0 < trip_consecutive <= consecutive:
        return layout.TRIP_OVERRUN, float(consecutive), float(trip_consecutive), layout.TU_SLOTS
    if 0 <= window_max < window:
        return layout.TRIP_OVERRUN, float(window), float(window_max), layout.TU_SLOTS
    if density > max_fraction:
        return layout.TRIP_OVERRUN, density, max_fraction, layout.TU_FRACTION
    return NO_TRIP


# --- The steps, in tick order ---------------------------------------------------------


@inline_kernel
def skip_missed_slots(
    st: np.ndarray, obs: np.ndarray, late_ns: int, period_ns: int, u_prev: float
) -> int:
    """The slots a tick that woke ``late_ns`` past its deadline skips (0 unless a whole
    period or more late), counted; the skipped slots held the last output ``u_prev``, so
    the output record gets it once per skipped slot."""
    if late_ns < period_ns:
        return 0
    skip = late_ns // period_ns
    st[layout.ST_SKIPPED] += skip
    st[layout.ST_LATE_TICKS] += 1
    for _ in range(min(skip, layout.O_HIST_N)):
        push_output(obs, u_prev)
    return skip


@inline_kernel
def take_params(
    params: np.ndarray,
    seen: np.ndarray,
    refs: np.ndarray,
    vrefs: np.ndarray,
    gains: np.ndarray,
    obs: np.ndarray,
    g: np.ndarray,
    ctl: np.ndarray,
    st: np.ndarray,
    hist_late: np.ndarray,
    hist_compute: np.ndarray,
    ev_rows: np.ndarray,
    ev_ctrl: np.ndarray,
    t: float,
    tick: int,
    seq: int,
    mode: int,
    armed: bool,
    tripped: bool,
    clear_seq: float,
    reset_seq: float,
) -> tuple[int, bool, bool, float, float]:
    """Apply parameter set ``seq`` (just read into ``params``) at this tick: references,
    gains, mode and arming (announced as events when they change), a trip clear and a
    statistics reset requested since the last set. Returns (mode, armed, cleared: the
    trip was cleared, clear_seq, reset_seq); the set's sequence number is released into
    ``ctl`` last, so whoever sees it sees its tick and mode too."""
    _apply_params(params, seen, refs, vrefs, gains, obs, t)
    new_mode = int(params[layout.P_MODE])
    new_armed = params[layout.P_ARMED] != 0.0
    if new_mode != mode:
        _event(ev_rows, ev_ctrl, tick, layout.EVENT_MODE, new_mode, 0.0, 0.0, 0.0)
    if new_armed != armed:
        flag = 1.0 if new_armed else 0.0
        _event(ev_rows, ev_ctrl, tick, layout.EVENT_ARMED, flag, 0.0, 0.0, 0.0)
    cleared = False
    if clear_seq >= 0.0 and params[layout.P_CLEAR_SEQ] != clear_seq and tripped:
        cleared = True
        st[layout.ST_CONSECUTIVE] = 0
        st[layout.ST_WINDOW_MISSES] = 0
        observer_reset(obs)
        guard_reset(g)
        ctl[layout.CTL_TRIP_REASON] = layout.TRIP_NONE
        _event(ev_rows, ev_ctrl, tick, layout.EVENT_TRIP_CLEARED, 0.0, 0.0, 0.0, 0.0)
        store_release(ctl, layout.CTL_STATE, layout.LOOP_RUNNING)
    if reset_seq >= 0.0 and params[layout.P_RESET_SEQ] != reset_seq:
        _reset_stats(st, hist_late, hist_compute)
    ctl[layout.CTL_MODE] = new_mode
    ctl[layout.CTL_ARMED] = 1 if new_armed else 0
    ctl[layout.CTL_PARAM_TICK] = tick
    store_release(ctl, layout.CTL_PARAM_SEQ, seq)
    return new_mode, new_armed, cleared, params[layout.P_CLEAR_SEQ], params[layout.P_RESET_SEQ]


@inline_kernel
def check_sample(
    st: np.ndarray, tm: np.ndarray, y: float, status: int, sensor_run: int, pos_limit: float
) -> tuple[bool, int, int, float, float, int]:
    """Judge the driver's sample ``y`` with its ``status``: (good: a sample to control
    on, the run of faulty samples so far, then the trip it calls for as reason, value,
    limit, unit: the sensor faulty too long, a NaN, the position beyond the limit)."""
    if status != layout.DS_OK and status != layout.DS_HELD:
        sensor_run += 1
        st[layout.ST_SENSOR_FAULTS] += 1
        if sensor_run >= tm[layout.TM_SENSOR_TICKS]:
            limit = float(tm[layout.TM_SENSOR_TICKS])
            return False, sensor_run, layout.TRIP_SENSOR, float(sensor_run), limit, layout.TU_TICKS
        return False, sensor_run, layout.TRIP_NONE, 0.0, 0.0, layout.TU_NONE
    if not math.isfinite(y):
        return True, 0, layout.TRIP_NAN, y, 0.0, layout.TU_NONE
    if abs(y) > pos_limit:
        return True, 0, layout.TRIP_POSITION, abs(y), pos_limit, layout.TU_M
    return True, 0, layout.TRIP_NONE, 0.0, 0.0, layout.TU_NONE


@inline_kernel
def run_control(
    obs: np.ndarray,
    refs: np.ndarray,
    vrefs: np.ndarray,
    g: np.ndarray,
    st: np.ndarray,
    lim: np.ndarray,
    cc: Params,
    mm: Params,
    mode: int,
    armed: bool,
    held: bool,
    t: float,
    y: float,
    slots: int,
    dt: float,
    applied: float,
    u_prev: float,
    late_tick: bool,
    jitter_s: float,
    frozen_ticks: int,
    trust_step: float,
) -> tuple[float, float, float, float, int, int, float, float, int]:
    """The output for a good sample ``y``, ``slots`` slots after the previous one: the
    (trust-weighted) control law when closed-loop and armed, else the observer and the
    open-loop or safe target, ramped at the slew limit; then the model-based guards.
    Returns (u, s, xd, v_hat, flags, then the trip as reason, value, limit, unit)."""
    elapsed = slots * dt
    ready = obs[layout.O_READY] != 0.0
    v_prev = obs[layout.O_V]
    trust = trust_after(g, late_tick, trust_step)
    if trust < 1.0:
        st[layout.ST_DEGRADED_TICKS] += 1
    if mode == layout.MODE_CLOSED_LOOP and armed:
        # After a late tick the feedback is withdrawn to the model's feed-forward and
        # brought back as the observer re-converges (docs/safety.md).
        u, s, xd, v_hat, flags = degraded_tick(
            t, elapsed, y, applied, u_prev, obs, refs, cc, mm, trust
        )
    else:
        s = math.nan
        v_hat = observe(obs, y, applied, elapsed, cc, mm)
        if cc[layout.C_DESIGN] != 0.0:
            real_beam_pause(obs)  # the next closed-loop tick starts it afresh
        xd = reference_at(t, refs)[0]
        target = lim[layout.LP_SAFE_V]
        if mode == layout.MODE_OPEN_LOOP and armed:
            target = reference_at(t, vrefs)[0]
        u, flags = limit_voltage(target, u_prev, cc)  # off/disarm ramps at the slew
        if not math.isfinite(v_hat):
            flags |= layout.F_BAD_STATE
    if flags & layout.F_BAD_STATE:
        return u, s, xd, v_hat, flags, layout.TRIP_STATE, v_hat, 0.0, layout.TU_NONE
    reason, value, limit, unit = _guards(
        g,
        st,
        ready,
        held,
        y,
        v_prev,
        v_hat,
        applied,
        u if cc[layout.C_DELAY] == 0.0 else u_prev,  # what acts until the next sample
        slots,
        obs[layout.O_PEAK],
        obs[layout.O_COAST_MISS],
        jitter_s,
        trust,
        dt,
        lim,
        frozen_ticks,
        mm,
    )
    if flags & (layout.F_CLAMPED | layout.F_SLEWED):
        st[layout.ST_LIMITED] += 1
    return u, s, xd, v_hat, flags, reason, value, limit, unit


@inline_kernel
def account_timing(
    g: np.ndarray,
    st: np.ndarray,
    tm: np.ndarray,
    lim: np.ndarray,
    burst: np.ndarray,
    hist_late: np.ndarray,
    hist_compute: np.ndarray,
    ev_rows: np.ndarray,
    ev_ctrl: np.ndarray,
    tick: int,
    skip: int,
    late_ns: int,
    wake_late_ns: int,
    compute_ns: int,
    window_end: int,
) -> tuple[int, float, float, int, int]:
    """This tick's timing: its missed slots and the overrun trip they call for, the miss
    window, the lateness and compute statistics and histograms. ``late_ns``: lateness
    within the slot it ran in, ``wake_late_ns``: past the slot it was meant for. Returns
    the trip (reason, value, limit, unit) and the end of the miss window."""
    period = tm[layout.TM_PERIOD_NS]
    missed_slots = skip + (1 if late_ns + compute_ns > period else 0)
    reason, value, limit, unit = _account_misses(
        g, st, tm, lim, burst, ev_rows, ev_ctrl, tick, skip, missed_slots, wake_late_ns
    )
    if tick + 1 >= window_end:
        window_end += tm[layout.TM_WINDOW_TICKS]
        st[layout.ST_WINDOW_MISSES] = 0
    if wake_late_ns > st[layout.ST_MAX_LATE_NS]:
        st[layout.ST_MAX_LATE_NS] = wake_late_ns
    if compute_ns > st[layout.ST_MAX_COMPUTE_NS]:
        st[layout.ST_MAX_COMPUTE_NS] = compute_ns
    st[layout.ST_SUM_COMPUTE_NS] += compute_ns
    st[layout.ST_SUM_LATE_NS] += wake_late_ns
    _bin(hist_late, wake_late_ns, tm[layout.TM_LATE_BIN_NS])
    _bin(hist_compute, compute_ns, tm[layout.TM_COMPUTE_BIN_NS])
    return reason, value, limit, unit, window_end


@inline_kernel
def push_row(
    ring_rows: np.ndarray,
    ring_ctrl: np.ndarray,
    ctl: np.ndarray,
    tick: int,
    slot: int,
    t: float,
    y: float,
    xd: float,
    v_hat: float,
    u: float,
    s: float,
    wake_late_ns: int,
    flags: int,
    status: int,
    mode: int,
    armed: bool,
) -> None:
    """One telemetry row (TEL_*); never waits: a full ring counts the row as dropped."""
    idx = ring_reserve(ring_ctrl, ring_rows.shape[0])
    if idx < 0:
        return
    word = (
        flags
        | (status << layout.FW_STATUS_SHIFT)
        | (ctl[layout.CTL_TRIP_REASON] << layout.FW_TRIP_SHIFT)
        | (mode << layout.FW_MODE_SHIFT)
        | ((1 if armed else 0) << layout.FW_ARMED_SHIFT)
    )
    values = (float(tick), float(slot), t, y, xd, v_hat, u, s, float(wake_late_ns), float(word))
    _store_row(ring_rows, idx, TEL_COLUMNS, values)
    ring_commit(ring_ctrl)
