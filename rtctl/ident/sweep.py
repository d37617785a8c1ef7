"""The identification sweep: sine voltages through the paced loop in open-loop mode.

First, on a beam at rest, a small sine at a few frequencies around the prior's second
mode (``mode2``); then the main grid near the first resonance. At each frequency the
amplitudes go upwards (the path matters near a softening jump, as on the rig). Each
point: ramp into the new sine (over a few of the beam's time constants, continuing the
old sine's phase at the same frequency), wait until consecutive windows agree
(``SettleDetector``), then average ``measure_periods`` periods (again, if stalls
scattered them). The loop does the driving and the limiting; this module only publishes
voltage references and reads telemetry.

Safety: before a point predicted to exceed ``max_response_um`` the rest of that
frequency is skipped; a sample beyond it (the ramp's too) ramps the voltage to 0 and
skips the rest of that frequency. The loop's own position limit trips beyond
``limits.position_limit_um`` whatever this module does, and ends the sweep.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from rtctl.config import ModelConfig, RtctlConfig
from rtctl.engine.engine import Engine
from rtctl.errors import ConfigError, IdentificationError
from rtctl.ident.config import IdentifyConfig
from rtctl.ident.fundamental import SettleDetector, fundamental
from rtctl.ident.harmonic import TipParams, response
from rtctl.ident.target import EngineTarget, SweepTarget
from rtctl.kernels.layout import TEL_SEQ, TEL_SLOT, TEL_T, TEL_U, TEL_Y
from rtctl.physics.model import modal_model
from rtctl.physics.reference import VoltageWave
from rtctl.protocol.codes import Mode
from rtctl.schema import replace as schema_replace

__all__ = [
    "MODE1",
    "MODE2",
    "MeasuredPoint",
    "SweepResult",
    "check_grid",
    "least_periods",
    "least_periods_for",
    "mode2_freqs",
    "predicted_sweep",
    "prior_mode2",
    "ramp_time_s",
    "sweep",
]

_POLL_S = 0.005  # how often the sweep drains the ring (the ring holds seconds of rows)
MODE1 = 1  # a point of the main grid (near the first resonance)
MODE2 = 2  # a point of the small-amplitude sweep around the second mode


@dataclass(frozen=True)
class MeasuredPoint:
    """One steady state: the tip's fundamental against the voltage acting on the beam."""

    freq_rad_s: float
    voltage_v: float  # commanded amplitude
    applied_v: float  # fundamental of the voltage on the beam (written, after the hold)
    amplitude_um: float
    lag_rad: float  # phase lag of the tip behind the applied voltage, in (-pi, pi]
    settle_s: float  # loop time from the end of the blend to the steady state
    amplitude_spread: float  # relative standard error of the amplitude (window scatter)
    lag_spread_rad: float  # standard error of the lag
    peak_um: float  # largest |tip| seen while measuring
    residual_um: float  # rms of what the fundamental does not explain
    skipped_slots: int = 0  # slots the loop skipped during this point (output held)
    mode: int = MODE1  # MODE1: the main grid; MODE2: the sweep around the second mode


@dataclass
class SweepResult:
    points: list[MeasuredPoint]
    notes: list[str] = field(default_factory=list)  # skipped points and why
    stopped: str = ""  # why the sweep ended early ("" when it ran through)
    elapsed_s: float = 0.0
    phase_step_max_rad: float = 0.0  # worst phase step at a change of amplitude
    guard_hits: int = 0  # frequencies cut short by identify.max_response_um


Progress = Callable[[str], None]


def check_grid(cfg: RtctlConfig, icfg: IdentifyConfig) -> None:
    """Refuse, before anything moves, a grid the loop could not play or limits that do
    not hold each other."""
    lim = cfg.limits
    vmax = min(abs(lim.voltage_min_v), lim.voltage_max_v)
    for i, v in enumerate(icfg.amplitudes_v):
        if v > vmax:
            raise ConfigError(
                "identify.amplitudes_v",
                f"element [{i}] = {v:g} V is beyond the voltage limits "
                f"[{lim.voltage_min_v:g}, {lim.voltage_max_v:g}] V: allowed up to {vmax:g} V",
            )
    nyquist = math.pi * cfg.loop.rate_hz
    for i, w in enumerate(icfg.freqs_rad_s):
        if w > nyquist / 4.0:
            raise ConfigError(
                "identify.freqs_rad_s",
                f"element [{i}] = {w:g} rad/s: allowed up to {nyquist / 4.0:g} rad/s "
                f"(8 samples a period at {cfg.loop.rate_hz:g} Hz)",
            )
    for i, w in enumerate(icfg.freqs_rad_s):
        needed_s = least_periods(icfg) * 2.0 * math.pi / w
        if needed_s > icfg.settle_timeout_s:
            raise ConfigError(
                "identify.freqs_rad_s",
                f"element [{i}] = {w:g} rad/s: three blocks of identify.settle_windows x "
                f"identify.window_periods periods take {needed_s:.3g} s, over "
                f"identify.settle_timeout_s = {icfg.settle_timeout_s:g} s: allowed from "
                f"{least_periods(icfg) * 2.0 * math.pi / icfg.settle_timeout_s:.4g} rad/s",
            )
    if icfg.mode2:
        for w in mode2_freqs(cfg, icfg):
            if w > nyquist / 2.0:
                raise ConfigError(
                    "identify.mode2_span",
                    f"the mode-2 sweep reaches {w:.0f} rad/s: allowed up to {nyquist / 2.0:g} "
                    f"rad/s (4 samples a period at {cfg.loop.rate_hz:g} Hz); narrow it or set "
                    "identify.mode2 = false",
                )
        for w in mode2_freqs(cfg, icfg):
            if w * icfg.mode2_amplitude_v > lim.slew_v_per_s:
                raise ConfigError(
                    "identify.mode2_amplitude_v",
                    f"{icfg.mode2_amplitude_v:g} V at {w:.0f} rad/s is over "
                    f"limits.slew_v_per_s = {lim.slew_v_per_s:g} V/s",
                )
        if icfg.mode2_amplitude_v > vmax:
            raise ConfigError(
                "identify.mode2_amplitude_v",
                f"{icfg.mode2_amplitude_v:g} V: allowed up to {vmax:g} V (the voltage limits)",
            )
    peak_rate = max(icfg.freqs_rad_s) * max(icfg.amplitudes_v)
    if peak_rate > lim.slew_v_per_s:
        raise ConfigError(
            "identify.amplitudes_v",
            f"{max(icfg.amplitudes_v):g} V at {max(icfg.freqs_rad_s):g} rad/s changes at "
            f"{peak_rate:.4g} V/s, over limits.slew_v_per_s = {lim.slew_v_per_s:g} V/s (the "
            "sine would be distorted)",
        )
    if icfg.max_response_um > lim.position_limit_um:
        raise ConfigError(
            "identify.max_response_um",
            f"{icfg.max_response_um:g} um: allowed up to limits.position_limit_um = "
            f"{lim.position_limit_um:g} um",
        )


def prior_mode2(model: ModelConfig) -> tuple[float, float, float]:
    """(frequency rad/s, damping ratio, static tip ratio) of the prior's second mode: its
    [[higher_modes]] entry, else the one derived from its beam (also when it has 1 mode)."""
    two = model if model.mode_count >= 2 else schema_replace(model, {"modes": 2}, "prior")
    h = modal_model(two).higher_modes[0]
    return h.freq_rad_s, h.damping_ratio, h.static_tip_ratio


def mode2_freqs(cfg: RtctlConfig, icfg: IdentifyConfig) -> tuple[float, ...]:
    """The mode-2 sweep's frequencies: ``mode2_points`` evenly over +- ``mode2_span``
    around the prior's mode 2 (none with ``mode2 = false``)."""
    if not icfg.mode2:
        return ()
    w2 = prior_mode2(cfg.model)[0]
    span = icfg.mode2_span
    return tuple(float(w2 * x) for x in np.linspace(1.0 - span, 1.0 + span, icfg.mode2_points))


def least_periods(icfg: IdentifyConfig) -> int:
    """Drive periods a point needs at the least before it can count as settled (the
    measurement's periods come on top)."""
    return least_periods_for(icfg, icfg.window_periods)


def least_periods_for(icfg: IdentifyConfig, window_periods: int) -> int:
    return SettleDetector.blocks * icfg.settle_windows * window_periods


def ramp_time_s(cfg: RtctlConfig, icfg: IdentifyConfig) -> float:
    """How long each main-grid point ramps in: ``ramp_time_constants`` of the prior's
    1/(xi wn), at least ``blend_s``."""
    m = modal_model(cfg.model)
    return max(icfg.blend_s, icfg.ramp_time_constants / (m.damping_ratio * m.wn_rad_s))


class _Rows:
    """The loop's telemetry, drained by the sweep alone: rows of (slot, time s,
    position m, voltage V). It also keeps the largest |position| of every row drained
    (the guard's), and the loop time of one watched tick (where the playing sine began)."""

    def __init__(self, target: SweepTarget) -> None:
        self._target = target
        self._buf = np.zeros((0, 4))
        self.watch = -1
        self.watched_t = math.nan
        self.peak_m = 0.0  # the largest |position| in every row drained since reset_peak

    def reset_peak(self) -> None:
        self.peak_m = 0.0

    def _look(self, rows: np.ndarray) -> None:
        if not rows.shape[0]:
            return
        self.peak_m = max(self.peak_m, float(np.max(np.abs(rows[:, TEL_Y]))))
        if self.watch >= 0 and math.isnan(self.watched_t):
            hit = rows[rows[:, TEL_SEQ] == self.watch]
            if hit.shape[0]:
                self.watched_t = float(hit[0, TEL_T])

    def drain(self, from_tick: int) -> None:
        rows = self._target.drain()
        self._look(rows)
        if rows.shape[0]:
            new = rows[rows[:, TEL_SEQ] >= from_tick][:, [TEL_SLOT, TEL_T, TEL_Y, TEL_U]]
            self._buf = np.concatenate([self._buf, new])

    def discard(self) -> None:
        self._look(self._target.drain())
        self._buf = np.zeros((0, 4))

    def __len__(self) -> int:
        return int(self._buf.shape[0])

    def take(self, n: int) -> np.ndarray:
        out, self._buf = self._buf[:n], self._buf[n:]
        return out


@dataclass
class _Playing:
    """The sine the loop plays: sin(w (t - t0) + phase) from loop time t0."""

    freq_rad_s: float = 0.0
    phase_rad: float = 0.0
    t0_s: float = math.nan


class _Sweep:
    def __init__(self, target: SweepTarget, cfg: RtctlConfig, icfg: IdentifyConfig) -> None:
        self.target = target
        self.icfg = icfg
        self.dt = cfg.loop.dt_s
        # The written voltage acts as a zero-order hold: its fundamental lags the samples
        # by half a sample (and is scaled by sinc(w dt / 2)). Every other delay, the
        # loop's output delay and the sensor's latency, is left in the lag: the fit
        # measures it (the total latency).
        self.delay_s = 0.5 * self.dt
        self.ramp_s = ramp_time_s(cfg, icfg)
        self.quiet_s = _quiet_s(cfg)  # at 0 V after a guard hit, for mode 1 to ring down
        self.rows = _Rows(target)
        self._from_tick = 0
        self.playing = _Playing()
        self.phase_steps_rad: list[float] = []  # the drive's phase change at new amplitudes
        self._last_u: tuple[float, float] = (math.nan, math.nan)  # (w, phase) of the last

    def _check_loop(self, where: str) -> None:
        if self.target.tripped:
            raise IdentificationError(f"the loop tripped ({self.target.tripped}) {where}")
        if not self.target.running:
            raise IdentificationError(f"the loop stopped {where}")

    def _apply(self, wave: VoltageWave, blend_s: float | None = None) -> int:
        """Play ``wave``, blended from the one before over ``blend_s`` (default blend_s).

        A sine at the frequency already playing is started from the old one's own start
        time and phase (where the target can: the Engine here; the daemon's protocol
        starts every wave where it takes it): the same sine, scaled, so the blend only
        changes the amplitude. Two sines of unrelated phase would blend through a dip
        and a turn of the drive: a kick."""
        blend = self.icfg.blend_s if blend_s is None else blend_s
        old = self.playing
        start = math.nan
        if wave.kind == "sine" and old.freq_rad_s == wave.freq_rad_s:
            start = old.t0_s
            wave = replace(wave, phase_rad=old.phase_rad)
        try:
            tick = self.target.publish_voltage(wave, blend, start)
        except IdentificationError:
            self._check_loop("while applying a point")
            raise
        self.rows.watch = tick
        self.rows.watched_t = math.nan
        if wave.kind == "sine":
            self.playing = _Playing(wave.freq_rad_s, wave.phase_rad, start)
        else:
            self.playing = _Playing()
        return tick

    def _took(self) -> None:
        """Once the applied tick's time is known: the playing sine's start."""
        if math.isnan(self.playing.t0_s) and not math.isnan(self.rows.watched_t):
            self.playing.t0_s = self.rows.watched_t

    def _windows(self, n_rows: int, what: str, limit_s: float) -> np.ndarray:
        """Wait for ``n_rows`` rows (loop time allows ``limit_s``); returns them."""
        wall_deadline = time.monotonic() + 3.0 * limit_s + 5.0
        while len(self.rows) < n_rows:
            self._check_loop(what)
            if time.monotonic() > wall_deadline:
                raise IdentificationError(f"no telemetry for {what} (the ring stalled)")
            time.sleep(_POLL_S)
            self.rows.drain(self._from_tick)
            self._took()
            # Every row counts for the guard, also those of the ramp (not measured).
            self._guard_peak(self.rows.peak_m * 1e6, what)
        return self.rows.take(n_rows)

    def _guard_peak(self, peak_um: float, where: str) -> None:
        if peak_um > self.icfg.max_response_um:
            self.safe_off()
            raise _GuardError(
                f"{peak_um:.1f} um {where} exceeds identify.max_response_um = "
                f"{self.icfg.max_response_um:g} um: voltage ramped to 0"
            )

    def _guard(self, rows: np.ndarray, where: str) -> float:
        peak_um = float(np.max(np.abs(rows[:, 2]))) * 1e6
        self._guard_peak(peak_um, f"at {where}")
        return peak_um

    def safe_off(self) -> None:
        """Blend the voltage to 0 V and wait for the blend to end (bounded)."""
        tick = self._apply(VoltageWave(kind="hold"))
        self.target.wait_tick(tick + math.ceil(self.icfg.blend_s / self.dt) + 1, 2.0)

    def wait_quiet(self, seconds: float) -> None:
        """Hold 0 V for ``seconds`` of loop time (a ringing beam decays)."""
        tick = self._apply(VoltageWave(kind="hold"))
        self.target.wait_tick(tick + math.ceil(seconds / self.dt), 3.0 * seconds + 2.0)

    def _held_voltage(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(times, volts) of the voltage the beam saw, slot by slot: through a skipped
        slot the output held the value written last, which no telemetry row records. A
        busy machine skips hundreds of slots a second, and the recorded rows alone then
        misstate the drive's fundamental by percents."""
        slots = rows[:, 0].astype(np.int64)
        every = np.arange(slots[0], slots[-1] + 1)
        last = np.searchsorted(slots, every, side="right") - 1
        return rows[0, 1] + (every - slots[0]) * self.dt, rows[last, 3]

    @staticmethod
    def _skipped(rows: np.ndarray) -> int:
        """Slots the loop skipped within these rows: the output held its last value."""
        return int(np.sum(np.diff(rows[:, 0]) - 1.0))

    def point(
        self, w: float, volts: float, mode: int = MODE1, window_periods: int | None = None
    ) -> MeasuredPoint:
        """Ramp into the sine, wait for the steady state, then measure."""
        icfg = self.icfg
        where = f"{w:g} rad/s, {volts:g} V"
        # A ramp over a few of the beam's time constants: the response follows its
        # steady state instead of ringing past it (a step in amplitude, off resonance,
        # beats up to twice the change; near the softening jump that can reach the
        # position limit). The mode-2 points are far from mode 1: the base blend.
        ramp = self.ramp_s if mode == MODE1 else icfg.blend_s
        # The sine itself starts at once (a 2-sample ramp-in); the blend ramps it in.
        wave = VoltageWave(kind="sine", amplitude_v=volts, freq_rad_s=w, ramp_s=2.0 * self.dt)
        tick = self._apply(wave, ramp)
        self._from_tick = tick + math.ceil(ramp / self.dt)
        self.rows.discard()
        self.rows.reset_peak()
        periods = window_periods or icfg.window_periods
        n_win = math.ceil(periods * 2.0 * math.pi / (w * self.dt))
        n_meas = max(math.ceil(icfg.measure_periods * 2.0 * math.pi / (w * self.dt)), n_win)
        if mode == MODE2:
            n_meas = max(n_meas, 2 * n_win)
        det = SettleDetector(icfg.settle_windows, icfg.settle_tol)
        t_start = math.nan
        skipped = 0
        wall_deadline = time.monotonic() + 3.0 * icfg.settle_timeout_s + 5.0
        while True:
            rows = self._windows(n_win, f"settling at {where}", icfg.settle_timeout_s)
            self._guard(rows, where)
            skipped += self._skipped(rows)
            if math.isnan(t_start):
                t_start = float(rows[0, 1])
            if det.add(fundamental(rows[:, 1], rows[:, 2], w)):
                break
            if rows[-1, 1] - t_start > icfg.settle_timeout_s or time.monotonic() > wall_deadline:
                stalls = f"; the loop skipped {skipped} slots meanwhile" if skipped else ""
                raise IdentificationError(
                    f"the response at {where} did not settle within identify.settle_timeout_s "
                    f"= {icfg.settle_timeout_s:g} s: its last two blocks of "
                    f"{icfg.settle_windows} windows differ by {det.drift * 100:.2g} % "
                    f"(identify.settle_tol = {icfg.settle_tol * 100:g} %, their scatter "
                    f"resolves {det.resolution * 100:.2g} %){stalls}; raise the timeout, check "
                    "the loop's timing (`rtctl status`), or look for a disturbance at a "
                    "nearby frequency"
                )
        settle_s = float(rows[-1, 1]) - t_start
        n_part = n_win if mode == MODE1 else max(n_win // 4, 8)
        best: MeasuredPoint | None = None
        for _ in range(1 + icfg.remeasure_times):
            # A measurement the loop's stalls scattered (each holds the output, which
            # kicks the beam) is taken again, and the steadiest one kept: on a busy
            # machine one point in tens is 5-15 % off otherwise.
            meas = self._windows(n_meas, f"measuring at {where}", 10.0 * n_meas * self.dt)
            peak_um = self._guard(meas, where)
            skipped += self._skipped(meas)
            point = self._reduce(w, volts, meas, n_part, settle_s, peak_um, skipped)
            if best is None or _scatter(point) < _scatter(best):
                best = point
            if _scatter(best) <= icfg.remeasure_spread:
                break
        assert best is not None
        return replace(best, mode=mode, skipped_slots=skipped)

    def _reduce(
        self,
        w: float,
        volts: float,
        rows: np.ndarray,
        n_win: int,
        settle_s: float,
        peak: float,
        skipped: int,
    ) -> MeasuredPoint:
        t, y = rows[:, 1], rows[:, 2]
        fy = fundamental(t, y, w)
        fu = fundamental(*self._held_voltage(rows), w)
        if self._last_u[0] == w:  # the drive's phase (from loop time 0) should not move
            d = fu.phase_rad - self._last_u[1]
            self.phase_steps_rad.append(abs(math.atan2(math.sin(d), math.cos(d))))
        self._last_u = (w, fu.phase_rad)
        lag = fy.lag_behind(fu) - w * self.delay_s
        hold_gain = _sinc(0.5 * w * self.dt)  # the zero-order hold's gain at w
        parts = [
            fundamental(t[i : i + n_win], y[i : i + n_win], w)
            for i in range(0, rows.shape[0] - n_win + 1, n_win)
        ]
        amps = np.array([f.amplitude for f in parts])
        lags = np.unwrap(np.array([f.lag_behind(fu) for f in parts]))
        return MeasuredPoint(
            freq_rad_s=w,
            voltage_v=volts,
            applied_v=fu.amplitude * hold_gain,
            amplitude_um=fy.amplitude * 1e6,
            lag_rad=math.atan2(math.sin(lag), math.cos(lag)),
            settle_s=settle_s,
            amplitude_spread=_standard_error(amps / np.mean(amps)),
            lag_spread_rad=_standard_error(lags),
            peak_um=peak,
            residual_um=fy.residual_rms * 1e6,
            skipped_slots=skipped,
        )


class _GuardError(Exception):
    """A response beyond identify.max_response_um: the voltage is at 0 already; the sweep
    skips the rest of that frequency (a steady state there is beyond the limit: the
    softening jump, which no prediction caught) and goes on."""


def _predicted_um(
    last: MeasuredPoint, volts: float, prior_um: dict[tuple[float, float], float]
) -> float:
    """The next point's amplitude, guessed before driving it: the larger of the linear
    extrapolation from the last point and the prior model's prediction scaled to the last
    point. Below resonance a softening beam grows faster than linearly (and may jump up),
    which only the model sees coming."""
    linear = last.amplitude_um * volts / last.voltage_v
    then = prior_um.get((last.freq_rad_s, last.voltage_v), 0.0)
    if then <= 0.0:
        return linear
    # No prediction for the next one: the prior cannot hold that drive below its fold.
    nxt = prior_um.get((last.freq_rad_s, volts), math.inf)
    return max(linear, nxt * last.amplitude_um / then)


def _skip_rest(result: SweepResult, say: Progress, note: str) -> None:
    result.notes.append(note)
    result.guard_hits += 1
    say(note)


def _guarded_point(
    sw: _Sweep,
    result: SweepResult,
    say: Progress,
    skipped: str,
    w: float,
    volts: float,
    mode: int = MODE1,
    window_periods: int | None = None,
) -> MeasuredPoint | None:
    """One point, kept in ``result``; None when the guard stopped it: the note
    ``skipped`` (its ``{}`` the guard's reason) is kept, and the beam left at 0 V until
    it is quiet, before the caller skips the rest of its run."""
    try:
        pt = sw.point(w, volts, mode, window_periods)
    except _GuardError as hit:
        _skip_rest(result, say, skipped.format(hit))
        sw.wait_quiet(sw.quiet_s)
        return None
    result.points.append(pt)
    return pt


def _quiet_s(cfg: RtctlConfig) -> float:
    """Long enough at 0 V for the prior's mode 1 to ring down by e^-5."""
    m = modal_model(cfg.model)
    return 5.0 / (m.damping_ratio * m.wn_rad_s)


def _leave_safe(target: SweepTarget, sw: _Sweep) -> None:
    """Voltage blended to 0, then off and disarmed, whatever failed before; an error here
    still sets off and disarmed (the engine's stop writes the driver's safe value)."""
    if not target.running:
        return
    try:
        if not target.tripped:
            sw.safe_off()
    finally:
        target.set_mode(Mode.OFF.wire)
        target.set_armed(False)


def _scatter(p: MeasuredPoint) -> float:
    return max(p.amplitude_spread, p.lag_spread_rad)


def _standard_error(x: np.ndarray) -> float:
    return float(np.std(x, ddof=1) / math.sqrt(len(x))) if len(x) > 1 else 0.0


def _sinc(x: float) -> float:
    return math.sin(x) / x if x != 0.0 else 1.0


def sweep(
    loop: Engine | SweepTarget,
    cfg: RtctlConfig,
    icfg: IdentifyConfig,
    progress: Progress | None = None,
    into: SweepResult | None = None,
) -> SweepResult:
    """Run the grid on a running loop, an Engine here or a target (the daemon: any mode,
    this sets open_loop and arms it), and
    leave it off with the voltage ramped to 0. A point that does not settle, a loop that
    trips and a safety stop end the sweep with ``stopped`` saying why, and the points
    measured until then kept (in ``into``, if given, also when an exception escapes)."""
    check_grid(cfg, icfg)
    say = progress or (lambda _: None)
    target = EngineTarget(loop) if isinstance(loop, Engine) else loop
    sw = _Sweep(target, cfg, icfg)
    result = into if into is not None else SweepResult(points=[])
    t0 = time.monotonic()
    sw.safe_off()  # from whatever it played: a held 0 V first, then open loop, armed
    target.set_mode(Mode.OPEN_LOOP.wire)
    target.set_armed(True)
    n_total = icfg.points
    done = 0
    prior = predicted_sweep(
        TipParams.of(modal_model(cfg.model)), icfg.freqs_rad_s, icfg.amplitudes_v
    )
    prior_um = {(q.freq_rad_s, q.voltage_v): q.amplitude_um for q in prior}
    try:
        freqs2 = mode2_freqs(cfg, icfg)
        if freqs2:
            # First, on a beam at rest: a small sine around the second mode, far above
            # mode 1 (which it barely moves), so the beam stays linear.
            n_total += len(freqs2)
            for w in freqs2:
                note = f"mode 2 at {w:.0f} rad/s: {{}}, rest skipped"
                volts2, periods2 = icfg.mode2_amplitude_v, icfg.mode2_window_periods
                pt = _guarded_point(sw, result, say, note, w, volts2, MODE2, periods2)
                if pt is None:
                    break
                done += 1
                say(
                    f"[{done}/{n_total}] mode 2: {w:.0f} rad/s {icfg.mode2_amplitude_v:g} V: "
                    f"{pt.amplitude_um:.3f} um +-{pt.amplitude_spread * 100:.2f} %, lag "
                    f"{math.degrees(pt.lag_rad):.1f} deg"
                )
            sw.safe_off()
        for w in icfg.freqs_rad_s:
            last: MeasuredPoint | None = None
            for k, volts in enumerate(sorted(icfg.amplitudes_v)):
                if last is not None:
                    predicted = _predicted_um(last, volts, prior_um)
                    if predicted > icfg.max_response_um:
                        rest = len(icfg.amplitudes_v) - k
                        note = (
                            f"{w:g} rad/s: skipped {rest} amplitude(s) from {volts:g} V: "
                            f"about {predicted:.0f} um expected, over identify.max_response_um"
                        )
                        result.notes.append(note)
                        say(note)
                        done += rest
                        break
                rest = len(icfg.amplitudes_v) - k
                note = f"{w:g} rad/s: {{}}; skipped {rest} amplitude(s)"
                last = _guarded_point(sw, result, say, note, w, volts)
                if last is None:
                    done += rest
                    break
                done += 1
                say(
                    f"[{done}/{n_total}] {w:g} rad/s {volts:g} V: {last.amplitude_um:.2f} um "
                    f"+-{last.amplitude_spread * 100:.2f} %, lag "
                    f"{math.degrees(last.lag_rad):.1f} deg (settled in "
                    f"{last.settle_s * 1e3:.0f} ms)"
                )
    except IdentificationError as stop:
        result.stopped = str(stop)
        say(result.stopped)
    finally:
        result.elapsed_s = time.monotonic() - t0
        if sw.phase_steps_rad:
            result.phase_step_max_rad = max(sw.phase_steps_rad)
        _leave_safe(target, sw)
    return result


def predicted_sweep(
    p: TipParams,
    freqs_rad_s: tuple[float, ...],
    amplitudes_v: tuple[float, ...],
    noise: float = 0.0,
    seed: int = 0,
) -> list[MeasuredPoint]:
    """The points a perfect sweep of the model ``p`` would measure (harmonic balance, the
    amplitudes upwards at each frequency, each on the branch nearest the previous one, as
    the beam goes), with relative amplitude and phase noise ``noise`` if asked: what the
    grid will drive the beam to before it does, and the fit's noise-free baseline. A
    frequency's list ends where the model has no steady state below its fold."""
    rng = np.random.default_rng(seed)
    out = []
    for w in freqs_rad_s:
        last: float | None = None
        for v in sorted(amplitudes_v):
            try:
                amp, lag = response(p, w, v, near_m=last)
            except ValueError:  # beyond the fold: no steady state for this or more
                break
            last = amp
            amp *= 1.0 + noise * float(rng.standard_normal())
            lag += noise * float(rng.standard_normal())
            out.append(MeasuredPoint(w, v, v, amp * 1e6, lag, 0.0, 0.0, 0.0, amp * 1e6, 0.0))
    return out
