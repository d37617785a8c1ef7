"""The identification sweep: sine voltages through the paced loop in open-loop mode.

At each frequency the amplitudes go upwards (the path matters near a softening jump, as
on the rig). Each point: blend into the new sine, wait until consecutive windows agree
(``SettleDetector``), then average ``measure_periods`` periods. The loop does the driving
and the limiting; this module only publishes voltage references and reads telemetry.

Safety: before a point whose linear extrapolation from the last one at that frequency
exceeds ``max_response_um``, the rest of that frequency is skipped; a sample beyond it
ramps the voltage to 0 and ends the sweep. The loop's own position limit trips beyond
``limits.position_limit_um`` whatever this module does.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from rtctl.config import RtctlConfig
from rtctl.engine import Engine
from rtctl.errors import ConfigError, IdentificationError
from rtctl.ident.config import IdentifyConfig
from rtctl.ident.fundamental import SettleDetector, fundamental
from rtctl.ident.harmonic import TipParams, response
from rtctl.ident.target import EngineTarget, SweepTarget
from rtctl.kernels.layout import TEL_SEQ, TEL_SLOT, TEL_T, TEL_U, TEL_Y
from rtctl.model import modal_model
from rtctl.reference import VoltageWave

__all__ = [
    "MeasuredPoint",
    "SweepResult",
    "check_grid",
    "least_periods",
    "predicted_sweep",
    "sweep",
]

_POLL_S = 0.005  # how often the sweep drains the ring (the ring holds seconds of rows)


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


@dataclass
class SweepResult:
    points: list[MeasuredPoint]
    notes: list[str] = field(default_factory=list)  # skipped points and why
    stopped: str = ""  # why the sweep ended early ("" when it ran through)
    safety_stop: bool = False  # it ended on identify.max_response_um
    elapsed_s: float = 0.0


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


def least_periods(icfg: IdentifyConfig) -> int:
    """Drive periods a point needs at the least before it can count as settled (the
    measurement's periods come on top)."""
    return SettleDetector.blocks * icfg.settle_windows * icfg.window_periods


class _Rows:
    """The loop's telemetry, drained by the sweep alone: rows of (slot, time s,
    position m, voltage V)."""

    def __init__(self, target: SweepTarget) -> None:
        self._target = target
        self._buf = np.zeros((0, 4))

    def drain(self, from_tick: int) -> None:
        rows = self._target.drain()
        if rows.shape[0]:
            new = rows[rows[:, TEL_SEQ] >= from_tick][:, [TEL_SLOT, TEL_T, TEL_Y, TEL_U]]
            self._buf = np.concatenate([self._buf, new])

    def discard(self) -> None:
        self._target.drain()
        self._buf = np.zeros((0, 4))

    def __len__(self) -> int:
        return int(self._buf.shape[0])

    def take(self, n: int) -> np.ndarray:
        out, self._buf = self._buf[:n], self._buf[n:]
        return out


class _Sweep:
    def __init__(self, target: SweepTarget, cfg: RtctlConfig, icfg: IdentifyConfig) -> None:
        self.target = target
        self.icfg = icfg
        self.dt = cfg.loop.dt_s
        # The written voltage acts over [t_k + d dt, t_k + (d + 1) dt]: its fundamental
        # lags the samples by (d + 1/2) dt; the sensor's latency delays the tip's.
        self.delay_s = (cfg.loop.computation_delay_samples + 0.5) * self.dt
        self.delay_s += icfg.sensor_delay_us * 1e-6
        self.rows = _Rows(target)
        self._from_tick = 0

    def _check_loop(self, where: str) -> None:
        if self.target.tripped:
            raise IdentificationError(f"the loop tripped ({self.target.tripped}) {where}")
        if not self.target.running:
            raise IdentificationError(f"the loop stopped {where}")

    def _apply(self, wave: VoltageWave) -> int:
        try:
            return self.target.publish_voltage(replace(wave, ramp_s=self.icfg.blend_s))
        except IdentificationError:
            self._check_loop("while applying a point")
            raise

    def _windows(self, n_rows: int, what: str, limit_s: float) -> np.ndarray:
        """Wait for ``n_rows`` rows (loop time allows ``limit_s``); returns them."""
        wall_deadline = time.monotonic() + 3.0 * limit_s + 5.0
        while len(self.rows) < n_rows:
            self._check_loop(what)
            if time.monotonic() > wall_deadline:
                raise IdentificationError(f"no telemetry for {what} (the ring stalled)")
            time.sleep(_POLL_S)
            self.rows.drain(self._from_tick)
        return self.rows.take(n_rows)

    def _guard(self, rows: np.ndarray, where: str) -> float:
        peak_um = float(np.max(np.abs(rows[:, 2]))) * 1e6
        if peak_um > self.icfg.max_response_um:
            self.safe_off()
            raise _SafetyStopError(
                f"{peak_um:.1f} um at {where} exceeds identify.max_response_um = "
                f"{self.icfg.max_response_um:g} um: voltage ramped to 0, sweep stopped"
            )
        return peak_um

    def safe_off(self) -> None:
        """Blend the voltage to 0 V and wait for the blend to end (bounded)."""
        tick = self._apply(VoltageWave(kind="hold"))
        self.target.wait_tick(tick + math.ceil(self.icfg.blend_s / self.dt) + 1, 2.0)

    @staticmethod
    def _skipped(rows: np.ndarray) -> int:
        """Slots the loop skipped within these rows: the output held its last value."""
        return int(np.sum(np.diff(rows[:, 0]) - 1.0))

    def point(self, w: float, volts: float) -> MeasuredPoint:
        """Blend into the sine, wait for the steady state, then measure."""
        icfg = self.icfg
        where = f"{w:g} rad/s, {volts:g} V"
        tick = self._apply(
            VoltageWave(kind="sine", amplitude_v=volts, freq_rad_s=w, ramp_s=icfg.blend_s)
        )
        self._from_tick = tick + math.ceil(icfg.blend_s / self.dt)
        self.rows.discard()
        n_win = math.ceil(icfg.window_periods * 2.0 * math.pi / (w * self.dt))
        n_meas = max(math.ceil(icfg.measure_periods * 2.0 * math.pi / (w * self.dt)), n_win)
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
        meas = self._windows(n_meas, f"measuring at {where}", 10.0 * n_meas * self.dt)
        peak_um = self._guard(meas, where)
        skipped += self._skipped(meas)
        return self._reduce(w, volts, meas, n_win, settle_s, peak_um, skipped)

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
        t, y, u = rows[:, 1], rows[:, 2], rows[:, 3]
        fy = fundamental(t, y, w)
        fu = fundamental(t, u, w)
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


class _SafetyStopError(Exception):
    """A safety stop inside the sweep (caught there, reported as ``stopped``)."""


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


def _leave_safe(target: SweepTarget, sw: _Sweep) -> None:
    """Voltage blended to 0, then off and disarmed, whatever failed before; an error here
    still sets off and disarmed (the engine's stop writes the driver's safe value)."""
    if not target.running:
        return
    try:
        if not target.tripped:
            sw.safe_off()
    finally:
        target.set_mode("off")
        target.set_armed(False)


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
    target.set_mode("open_loop")
    target.set_armed(True)
    n_total = icfg.points
    done = 0
    prior = predicted_sweep(
        TipParams.of(modal_model(cfg.model)), icfg.freqs_rad_s, icfg.amplitudes_v
    )
    prior_um = {(q.freq_rad_s, q.voltage_v): q.amplitude_um for q in prior}
    try:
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
                last = sw.point(w, volts)
                result.points.append(last)
                done += 1
                say(
                    f"[{done}/{n_total}] {w:g} rad/s {volts:g} V: {last.amplitude_um:.2f} um "
                    f"+-{last.amplitude_spread * 100:.2f} %, lag "
                    f"{math.degrees(last.lag_rad):.1f} deg (settled in "
                    f"{last.settle_s * 1e3:.0f} ms)"
                )
    except (_SafetyStopError, IdentificationError) as stop:
        result.stopped = str(stop)
        result.safety_stop = isinstance(stop, _SafetyStopError)
        say(result.stopped)
    finally:
        result.elapsed_s = time.monotonic() - t0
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
