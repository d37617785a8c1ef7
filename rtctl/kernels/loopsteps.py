"""The steps of the paced loop's tick.

rtctl.kernels.paced.paced_loop runs them in this order: skip the slots a late wake-up
missed (:func:`skip_missed`), take a new parameter set (:func:`take_params`), judge the
sample (:func:`check_sample`), run the control and its guards (:func:`run_control`),
account the tick's timing and the overrun trip (:func:`account_timing`), push the
telemetry row (:func:`push_row`). The loop itself keeps the driver calls, the trip and
output decisions, and the state carried from tick to tick.

The steps that run every tick are inlined into the loop at numba IR level, so the loop
stays one compiled function: as a real call, :func:`run_control` alone cost 130 ns per
tick (compute p10 570 ns against 430 ns inlined, in-process A/B on this machine), since
each call passes a few hundred words of arrays and scalars and LLVM cannot see across
it. The two that run only on a late wake-up or a new parameter set stay calls: they
keep the loop's code small where it is rarely needed.
"""

from __future__ import annotations

import math

import numpy as np

from rtctl.kernels.atomics import store_release
from rtctl.kernels.guard import (
    G_PRED,
    G_PRED_U,
    G_PRED_V,
    G_PRED_Y,
    frozen_check,
    frozen_reset,
    guard_reset,
    miss_density,
    observer_age,
    predict_next,
    predict_over,
    trust_after,
)
from rtctl.kernels.jit import inline_kernel, kernel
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
    LOOP_TRIPPED,
    LP_FROZEN_BAND_M,
    LP_FROZEN_MOTION_M,
    LP_INNOVATION_M,
    LP_LATE_DECAY,
    LP_MAX_LATE_FRACTION,
    LP_POSITION_LIMIT_M,
    LP_SAFE_V,
    LP_TRUST_STEP,
    LV_TRIP_LIMIT,
    LV_TRIP_UNIT,
    LV_TRIP_VALUE,
    MODE_CLOSED_LOOP,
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
    ST_AGE_TICKS,
    ST_BURSTS,
    ST_CONSECUTIVE,
    ST_DEGRADED_TICKS,
    ST_LATE_TICKS,
    ST_LIMITED,
    ST_MAX_AGE_NS,
    ST_MAX_COMPUTE_NS,
    ST_MAX_CONSECUTIVE,
    ST_MAX_FROZEN_TICKS,
    ST_MAX_INNOVATION_NM,
    ST_MAX_LATE_NS,
    ST_MAX_LATE_PPM,
    ST_MISSED,
    ST_SENSOR_FAULTS,
    ST_SKIPPED,
    ST_SUM_AGE_NS,
    ST_SUM_COMPUTE_NS,
    ST_SUM_LATE_NS,
    ST_TICKS,
    ST_WINDOW_MISSES,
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
    TM_LATE_BIN_NS,
    TM_PERIOD_NS,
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
    TU_FRACTION,
    TU_M,
    TU_NONE,
    TU_SLOTS,
    TU_TICKS,
    Params,
)
from rtctl.kernels.observer import observer_reset
from rtctl.kernels.reference import reference_at
from rtctl.kernels.shm import ring_commit, ring_reserve
from rtctl.kernels.smc import limit_voltage
from rtctl.kernels.tick import degraded_tick, observe, push_output, real_beam_pause

__all__ = [
    "OV_SIZE",
    "OV_WINDOW_END",
    "account_timing",
    "check_sample",
    "push_row",
    "run_control",
    "skip_missed",
    "take_params",
    "trip",
]


# The overrun bookkeeping paced_loop keeps in one int64 array ("burst"): the current run of
# missed slots, its first tick and largest lateness, and the tick the miss window ends.
OV_SLOTS = 0
OV_FIRST_TICK = 1
OV_MAX_LATE = 2
OV_WINDOW_END = 3
OV_SIZE = 4

# The sample is judged (innovation, frozen) once the observer's velocity is an estimate,
# not its start's assumption of 0: 20 samples = 1 ms = 10/h at the default h.
OBSERVER_SETTLE_TICKS = 20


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
    spacing: float,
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
    and the previous one's lateness within their slots, added; ``spacing``: the seconds
    since the previous new sample."""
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
        pred = g[G_PRED]
        if spacing > 1.5 * dt:  # the sensor held for some ticks: its own spacing
            pred = predict_over(g[G_PRED_Y], g[G_PRED_V], g[G_PRED_U], spacing, dt, m)
        r = abs(y - pred) - abs(v_prev) * jitter_s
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
    if not held:
        g[G_PRED_Y] = y
        g[G_PRED_V] = v_hat
        g[G_PRED_U] = volts_next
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
        if burst[OV_SLOTS] == 0:
            burst[OV_FIRST_TICK] = tick
            burst[OV_MAX_LATE] = 0
        burst[OV_SLOTS] += missed_slots
        if wake_late > burst[OV_MAX_LATE]:
            burst[OV_MAX_LATE] = wake_late
    else:
        st[ST_CONSECUTIVE] = 0
        if 0 < tm[TM_BURST_SLOTS] <= burst[OV_SLOTS]:
            st[ST_BURSTS] += 1
            first, slots = float(burst[OV_FIRST_TICK]), float(burst[OV_SLOTS])
            max_late = float(burst[OV_MAX_LATE])
            _event(ev_rows, ev_ctrl, tick, EVENT_OVERRUN_BURST, first, slots, max_late, 0.0)
        burst[OV_SLOTS] = 0
    if 0 < tm[TM_TRIP_CONSECUTIVE] <= st[ST_CONSECUTIVE]:
        return TRIP_OVERRUN, float(st[ST_CONSECUTIVE]), float(tm[TM_TRIP_CONSECUTIVE]), TU_SLOTS
    if 0 <= tm[TM_WINDOW_MAX] < st[ST_WINDOW_MISSES]:
        return TRIP_OVERRUN, float(st[ST_WINDOW_MISSES]), float(tm[TM_WINDOW_MAX]), TU_SLOTS
    if density > lim[LP_MAX_LATE_FRACTION]:
        return TRIP_OVERRUN, density, lim[LP_MAX_LATE_FRACTION], TU_FRACTION
    return TRIP_NONE, 0.0, 0.0, TU_NONE


# ---- the tick's steps, in the order paced_loop runs them ----


@kernel
def skip_missed(st: np.ndarray, obs: np.ndarray, late: int, period: int, u_prev: float) -> int:
    """A tick that woke a whole period or more late skips the slots it missed: count them,
    and record the last output as held over them (the output record is per slot). Returns
    the number of slots skipped."""
    skip = late // period
    st[ST_SKIPPED] += skip
    st[ST_LATE_TICKS] += 1
    for _ in range(min(skip, O_HIST_N)):
        push_output(obs, u_prev)
    return skip


@kernel
def take_params(
    params: np.ndarray,
    seq: int,
    seen: np.ndarray,
    refs: np.ndarray,
    vrefs: np.ndarray,
    c: np.ndarray,
    obs: np.ndarray,
    g: np.ndarray,
    st: np.ndarray,
    hist_late: np.ndarray,
    hist_compute: np.ndarray,
    ctl: np.ndarray,
    ev_rows: np.ndarray,
    ev_ctrl: np.ndarray,
    tick: int,
    t_s: float,
    mode: int,
    armed: bool,
    tripped: bool,
    clear_seq: float,
    reset_seq: float,
) -> tuple[int, bool, bool, float, float]:
    """Take the parameter set ``params`` (sequence ``seq``) at this tick: references, gains,
    mode and arming (each change an event), a trip clear (a changed P_CLEAR_SEQ while
    tripped) and a statistics reset. Returns (mode, armed, tripped, clear_seq, reset_seq);
    the control words CTL_MODE/ARMED/PARAM_TICK, then CTL_PARAM_SEQ (release) say it was
    taken."""
    _apply_params(params, seen, refs, vrefs, c, obs, t_s)
    new_mode = int(params[P_MODE])
    new_armed = params[P_ARMED] != 0.0
    if new_mode != mode:
        _event(ev_rows, ev_ctrl, tick, EVENT_MODE, new_mode, 0.0, 0.0, 0.0)
    if new_armed != armed:
        _event(ev_rows, ev_ctrl, tick, EVENT_ARMED, 1.0 if new_armed else 0.0, 0.0, 0.0, 0.0)
    if clear_seq >= 0.0 and params[P_CLEAR_SEQ] != clear_seq and tripped:
        tripped = False
        st[ST_CONSECUTIVE] = 0
        st[ST_WINDOW_MISSES] = 0
        observer_reset(obs)
        guard_reset(g)
        ctl[CTL_TRIP_REASON] = TRIP_NONE
        _event(ev_rows, ev_ctrl, tick, EVENT_TRIP_CLEARED, 0.0, 0.0, 0.0, 0.0)
        store_release(ctl, CTL_STATE, LOOP_RUNNING)
    if reset_seq >= 0.0 and params[P_RESET_SEQ] != reset_seq:
        _reset_stats(st, hist_late, hist_compute)
    ctl[CTL_MODE] = new_mode
    ctl[CTL_ARMED] = 1 if new_armed else 0
    ctl[CTL_PARAM_TICK] = tick
    # Release, last: whoever sees this sequence number sees its tick and mode too.
    store_release(ctl, CTL_PARAM_SEQ, seq)
    return new_mode, new_armed, tripped, params[P_CLEAR_SEQ], params[P_RESET_SEQ]


@inline_kernel
def check_sample(
    y: float, status: int, sensor_run: int, st: np.ndarray, sensor_ticks: int, pos_limit: float
) -> tuple[int, int, float, float, int]:
    """Judge the driver's sample before any control uses it: a sensor fault (tripping after
    ``sensor_ticks`` in a row), a NaN, a position beyond the limit. Returns (the sensor
    fault run, TRIP_* or TRIP_NONE, value, limit, TU_*)."""
    if status != DS_OK and status != DS_HELD:
        sensor_run += 1
        st[ST_SENSOR_FAULTS] += 1
        if sensor_run >= sensor_ticks:
            return sensor_run, TRIP_SENSOR, float(sensor_run), float(sensor_ticks), TU_TICKS
        return sensor_run, TRIP_NONE, 0.0, 0.0, TU_NONE
    if not math.isfinite(y):
        return 0, TRIP_NAN, y, 0.0, TU_NONE
    if abs(y) > pos_limit:
        return 0, TRIP_POSITION, abs(y), pos_limit, TU_M
    return 0, TRIP_NONE, 0.0, 0.0, TU_NONE


@inline_kernel
def run_control(
    t: float,
    dt: float,
    slots: int,
    elapsed: float,
    skipped: bool,
    y: float,
    status: int,
    applied: float,
    u_prev: float,
    jitter_s: float,
    mode: int,
    armed: bool,
    obs: np.ndarray,
    refs: np.ndarray,
    vrefs: np.ndarray,
    g: np.ndarray,
    st: np.ndarray,
    lim: np.ndarray,
    frozen_ticks: int,
    cc: np.ndarray,
    mm: np.ndarray,
) -> tuple[float, float, float, float, int, int, float, float, int]:
    """One good sample's control: the closed-loop tick (degraded to the model's
    feed-forward after a late tick) or, off and open loop, the observer alone and the
    commanded or safe voltage at the slew limit; then the model-based guards. ``t``: when
    the sample was measured; ``slots``: the slots since the previous sample, ``elapsed``:
    the seconds since it; ``skipped``: this tick skipped slots;
    ``jitter_s``: this tick's and the previous one's lateness within their slots, added.
    Returns (u, s, xd, v_hat, F_* flags, TRIP_* or TRIP_NONE, value, limit, TU_*)."""
    ready = obs[O_READY] != 0.0
    v_prev = obs[O_V]
    trust = trust_after(g, skipped, lim[LP_TRUST_STEP])
    if trust < 1.0:
        st[ST_DEGRADED_TICKS] += 1
    safe_v = lim[LP_SAFE_V]
    s = math.nan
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
        return u, s, xd, v_hat, flags, TRIP_STATE, v_hat, 0.0, TU_NONE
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
        jitter_s,
        trust,
        dt,
        elapsed,
        lim,
        frozen_ticks,
        mm,
    )
    if flags & (F_CLAMPED | F_SLEWED):
        st[ST_LIMITED] += 1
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
    late: int,
    wake_late: int,
    compute: int,
    age_ns: int,
) -> tuple[int, float, float, int]:
    """This tick's timing: its missed slots and the overrun trip (:func:`_account_misses`),
    the miss window, the lateness and compute statistics and histograms. ``late``: the
    lateness within the slot the tick ran in; ``wake_late``: against its own deadline;
    ``age_ns``: from the sample's measurement to the output written (< 0: not known).
    Returns TRIP_OVERRUN with its value, limit and unit, or TRIP_NONE."""
    missed_slots = skip + (1 if late + compute > tm[TM_PERIOD_NS] else 0)
    reason, value, limit, unit = _account_misses(
        g, st, tm, lim, burst, ev_rows, ev_ctrl, tick, skip, missed_slots, wake_late
    )
    if tick + 1 >= burst[OV_WINDOW_END]:
        burst[OV_WINDOW_END] += tm[TM_WINDOW_TICKS]
        st[ST_WINDOW_MISSES] = 0
    if wake_late > st[ST_MAX_LATE_NS]:
        st[ST_MAX_LATE_NS] = wake_late
    if compute > st[ST_MAX_COMPUTE_NS]:
        st[ST_MAX_COMPUTE_NS] = compute
    st[ST_SUM_COMPUTE_NS] += compute
    st[ST_SUM_LATE_NS] += wake_late
    if age_ns >= 0:
        st[ST_AGE_TICKS] += 1
        st[ST_SUM_AGE_NS] += age_ns
        if age_ns > st[ST_MAX_AGE_NS]:
            st[ST_MAX_AGE_NS] = age_ns
    _bin(hist_late, wake_late, tm[TM_LATE_BIN_NS])
    _bin(hist_compute, compute, tm[TM_COMPUTE_BIN_NS])
    return reason, value, limit, unit


@inline_kernel
def push_row(
    ring_rows: np.ndarray,
    ring_ctrl: np.ndarray,
    tick: int,
    slot: int,
    t: float,
    y: float,
    xd: float,
    v_hat: float,
    u: float,
    s: float,
    wake_late: int,
    flags: int,
    status: int,
    trip: int,
    mode: int,
    armed: bool,
) -> None:
    """Push this tick's telemetry row; never waits (a full ring counts it as dropped). The
    flags word packs the F_* flags with the driver status, trip, mode and arming."""
    idx = ring_reserve(ring_ctrl, ring_rows.shape[0])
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
            | (trip << FW_TRIP_SHIFT)
            | (mode << FW_MODE_SHIFT)
            | ((1 if armed else 0) << FW_ARMED_SHIFT)
        )
        ring_commit(ring_ctrl)
