"""Fit the beam to measured amplitudes AND phases (PAPER.md section 4.2, issue 12).

The model of a measured point (frequency w, applied voltage amplitude V) is

    X = (X1(w, V) + V sum_j H_j(w)) M(w) exp(-i w tau)

* X1: mode 1's steady state, the harmonic balance of eq. (21) (wn, xi, k1, k2, mu1, b);
* H_j: the linear higher modes, b_j / (w_j^2 - w^2 + 2 i xi_j w_j w) with
  b_j = r_j (b / wn^2) w_j^2; mode 2 fitted (w2, xi2, r2) when the mode-2 sweep measured
  it, else the prior's own higher modes, held;
* M(w): the sensor's moving average as the prior's [sensor] declares it (known, held);
* tau: the total latency, sensor plus output delay, beyond the hold's half sample that
  the sweep removes (fitted: the phase of the measurement against the model's grows as
  w tau).

Stages: a scan of tau with the direct (equation-error) solve at each value gives the
start with no start value to guess; Levenberg-Marquardt on the main grid then fits mode 1
and tau; the mode-2 points give mode 2's start (their peak, with mode 1 and tau known);
a last Levenberg-Marquardt fits everything on all the points. Each point contributes
ln(A_model / A_meas) and (phi_model - phi_meas) in radians: the real and imaginary parts
of the log of the complex amplitude ratio, so 1 % of amplitude weighs as 0.01 rad.

A fit is refused rather than returned when it cannot be trusted: too few points, too few
amplitude levels, a misfit, or a parameter whose standard error (from the Jacobian, with
a floor for the harmonic-balance and timing error) exceeds ``identify.max_rel_std``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from rtctl.errors import IdentificationError
from rtctl.ident.config import IdentifyConfig
from rtctl.ident.harmonic import TipParams, equation_error_fit, response
from rtctl.ident.sweep import MODE1, MODE2, MeasuredPoint
from rtctl.physics.model import ModalModel

__all__ = [
    "MIN_POINTS",
    "FitResult",
    "LinearMode",
    "fit_model",
    "mode1_points",
    "model_errors",
]

MIN_POINTS = 6
MIN_MODE2_POINTS = 4
# gain: b / the prior's b; tau: total latency, s; w2, xi2, r2: mode 2
_NAMES = ("wn", "xi", "k1", "k2", "mu1", "gain", "tau", "w2", "xi2", "r2")
_I = {n: i for i, n in enumerate(_NAMES)}
_REQUIRED = ("wn", "xi", "k1", "mu1")  # k2 may be held when asked to
_K2_AUTO_REL_STD = 1.0  # auto holds k2 only when the data cannot even tell its sign
_RESIDUAL_FLOOR = 2e-3  # harmonic balance and sampling error: 0.2 % and 0.1 deg
_MAX_ITER = 60
_ROBUST_PASSES = 2
_HUBER_K = 3.0  # points beyond 3 robust sigmas weigh as k / |r|
_MISFIT_RMS = 0.02  # a point's rms of ln(A ratio) and phase (rad): the median's limit
_SCAN_SAMPLES = 8.0  # the latency scan covers the output delay plus this many samples
_SCAN_STEP = 0.25  # samples
_MAX_LATENCY_STD_SAMPLES = 0.25  # a latency less certain than this is refused
_MODE2_SIGNIFICANCE = 10.0  # mode 2's peak over its point's standard error, at least
_DERIVED_RATIO = 0.088  # mode 2's static tip ratio for a tip-moment drive (docs/plant.md)


@dataclass(frozen=True)
class LinearMode:
    """A linear bending mode above the first, as [[higher_modes]] gives it."""

    freq_rad_s: float
    damping_ratio: float
    static_tip_ratio: float

    def response(self, w: float, static1_m_per_v: float) -> complex:
        """Tip metres per volt at ``w`` (complex, exp(i w t) convention)."""
        wj = self.freq_rad_s
        b = self.static_tip_ratio * static1_m_per_v * wj * wj
        return b / complex(wj * wj - w * w, 2.0 * self.damping_ratio * wj * w)


@dataclass
class FitResult:
    """The fitted model, its uncertainty and how well it explains the points."""

    params: TipParams
    linear: TipParams  # the same wn and xi, no nonlinear terms
    std: dict[str, float]  # standard error of each fitted parameter (tip units; xi bare)
    rel_std: dict[str, float]
    k2_held: bool
    gain_ratio: float  # fitted b / the prior's b (1.0 when b is held)
    amplitude_error_pct: np.ndarray  # per main-grid point, 100 |A_model - A_meas| / A_meas
    phase_error_deg: np.ndarray  # per main-grid point, phi_model - phi_meas
    linear_amplitude_error_pct: np.ndarray
    linear_phase_error_deg: np.ndarray
    iterations: int
    notes: list[str] = field(default_factory=list)
    latency_s: float = 0.0  # total: sensor plus output delay (beyond the hold's half sample)
    latency_std_s: float = 0.0
    latency_held: bool = False
    moving_average_values: int = 1  # the sensor's average the fit took as known
    dt_s: float = 5e-5
    mode2: LinearMode | None = None  # fitted (mode2_fitted) or the prior's, held
    mode2_fitted: bool = False
    higher_modes: tuple[LinearMode, ...] = ()  # every higher mode the model included
    mode2_amplitude_error_pct: np.ndarray = field(default_factory=lambda: np.zeros(0))
    mode2_phase_error_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def summary(self) -> dict[str, float]:
        """The figures in the paper's terms (mean and max amplitude error, %)."""
        out = {
            "amplitude_error_mean_pct": float(np.mean(self.amplitude_error_pct)),
            "amplitude_error_max_pct": float(np.max(self.amplitude_error_pct)),
            "phase_error_mean_deg": float(np.mean(np.abs(self.phase_error_deg))),
            "phase_error_max_deg": float(np.max(np.abs(self.phase_error_deg))),
            "linear_amplitude_error_mean_pct": float(np.mean(self.linear_amplitude_error_pct)),
            "linear_amplitude_error_max_pct": float(np.max(self.linear_amplitude_error_pct)),
            "linear_phase_error_max_deg": float(np.max(np.abs(self.linear_phase_error_deg))),
        }
        if self.mode2_amplitude_error_pct.size:
            out["mode2_amplitude_error_max_pct"] = float(np.max(self.mode2_amplitude_error_pct))
            out["mode2_phase_error_max_deg"] = float(np.max(np.abs(self.mode2_phase_error_deg)))
        return out


@dataclass(frozen=True)
class _Timing:
    dt_s: float
    n_average: int


def _arrays(points: list[MeasuredPoint]) -> tuple[np.ndarray, ...]:
    w = np.array([p.freq_rad_s for p in points])
    v = np.array([p.applied_v for p in points])
    a = np.array([p.amplitude_um for p in points]) * 1e-6
    lag = np.array([p.lag_rad for p in points])
    return w, v, a, lag


def _average(w: np.ndarray, timing: _Timing) -> np.ndarray:
    """The moving average's response at w: the mean of exp(-i w k dt), k = 0..N-1."""
    n = timing.n_average
    k = np.arange(n)
    return np.asarray(np.mean(np.exp(-1j * np.outer(w, k) * timing.dt_s), axis=1))


def _params(theta: np.ndarray, b: float) -> TipParams:
    wn, xi, k1, k2, mu1, gain = (float(x) for x in theta[:6])
    return TipParams(wn, 2.0 * xi * wn, k1, k2, mu1, gain * b)


def _modes(theta: np.ndarray, held: tuple[LinearMode, ...], fit2: bool) -> tuple[LinearMode, ...]:
    if not fit2:
        return held
    m2 = LinearMode(float(theta[7]), float(theta[8]), float(theta[9]))
    return (m2, *held[1:])


class _Model:
    """The complex model of every point for one parameter vector."""

    def __init__(
        self,
        points: list[MeasuredPoint],
        timing: _Timing,
        b: float,
        held_modes: tuple[LinearMode, ...],
        fit2: bool,
    ) -> None:
        self.w, self.v, self.a, self.lag = _arrays(points)
        self.meas = self.a * np.exp(-1j * self.lag)
        self.avg = _average(self.w, timing)
        self.b = b
        self.held = held_modes
        self.fit2 = fit2

    def higher(self, theta: np.ndarray) -> np.ndarray:
        p = _params(theta, self.b)
        static1 = p.b_m_s2_per_v / p.wn_rad_s**2
        modes = _modes(theta, self.held, self.fit2)
        return np.array([sum(m.response(float(w), static1) for m in modes) for w in self.w])

    def evaluate(self, theta: np.ndarray) -> np.ndarray:
        """The model's complex tip per point; nan where mode 1 has no steady state."""
        p = _params(theta, self.b)
        tau = float(theta[_I["tau"]])
        path = self.avg * np.exp(-1j * self.w * tau)
        hv = self.higher(theta) * self.v
        near = np.abs(self.meas / path - hv)
        out = np.empty(self.w.shape[0], dtype=complex)
        for i in range(out.shape[0]):
            try:
                am, pm = response(p, float(self.w[i]), float(self.v[i]), near_m=float(near[i]))
            except ValueError:
                out[i] = complex(math.nan, math.nan)
                continue
            out[i] = (am * np.exp(-1j * pm) + hv[i]) * path[i]
        return out

    def residuals(self, theta: np.ndarray) -> np.ndarray:
        x = self.evaluate(theta)
        r = np.empty(2 * x.shape[0])
        bad = ~np.isfinite(x)
        ratio = np.where(bad, 1.0, x) / self.meas
        r[0::2] = np.where(bad, math.log(1e-30), np.log(np.abs(ratio)))
        # lag_model - lag_meas = -(angle(x) - angle(meas))
        r[1::2] = np.where(bad, math.pi, -np.angle(ratio))
        return r


def model_errors(
    p: TipParams, points: list[MeasuredPoint], fit: FitResult | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(model amplitude m, model lag rad, amplitude error %, phase error deg) per point;
    the model's branch is the one nearest the measured amplitude. With ``fit``, its
    latency, sensor average and higher modes are part of the model; without, mode 1 alone."""
    theta = _theta_of(p, fit)
    timing = _Timing(fit.dt_s, fit.moving_average_values) if fit else _Timing(5e-5, 1)
    modes = fit.higher_modes if fit else ()
    model = _Model(points, timing, 1.0, modes, False)
    x = model.evaluate(theta)
    if not np.all(np.isfinite(x)):
        i = int(np.flatnonzero(~np.isfinite(x))[0])
        raise IdentificationError(
            f"the fitted model has no steady state at {model.w[i]:g} rad/s, {model.v[i]:g} V "
            "(beyond its fold): the fit went outside the model's valid range"
        )
    am = np.abs(x)
    pm = -np.angle(x)
    dphi = np.angle(np.exp(1j * (pm - model.lag)))
    return am, pm, 100.0 * np.abs(am - model.a) / model.a, np.degrees(dphi)


def _theta_of(p: TipParams, fit: FitResult | None) -> np.ndarray:
    theta = np.zeros(len(_NAMES))
    theta[:6] = (p.wn_rad_s, p.xi, p.k1_per_s2_m2, p.k2_per_s2_m4, p.mu1_per_s_m2, p.b_m_s2_per_v)
    if fit is not None:
        theta[_I["tau"]] = fit.latency_s
    return theta


def mode1_points(points: list[MeasuredPoint], fit: FitResult) -> list[MeasuredPoint]:
    """The main grid's points as mode 1 alone would have given them: the fitted latency,
    the sensor's average and the higher modes' share taken out (for the figures, which
    draw mode 1's harmonic balance)."""
    main = [q for q in points if q.mode == MODE1]
    theta = _theta_of(fit.params, fit)
    model = _Model(main, _Timing(fit.dt_s, fit.moving_average_values), 1.0, fit.higher_modes, False)
    path = model.avg * np.exp(-1j * model.w * fit.latency_s)
    x1 = model.meas / path - model.higher(theta) * model.v
    return [
        replace(q, amplitude_um=float(abs(x)) * 1e6, lag_rad=float(-np.angle(x)))
        for q, x in zip(main, x1, strict=True)
    ]


def _weights(points: list[MeasuredPoint]) -> np.ndarray:
    """Per residual, floor / max(standard error, floor): a point the loop's stalls made
    uncertain counts less; points better than the floor all count alike."""
    wts = np.empty(2 * len(points))
    for i, p in enumerate(points):
        wts[2 * i] = _RESIDUAL_FLOOR / max(p.amplitude_spread, _RESIDUAL_FLOOR)
        wts[2 * i + 1] = _RESIDUAL_FLOOR / max(p.lag_spread_rad, _RESIDUAL_FLOOR)
    return wts


Residuals = Callable[[np.ndarray], np.ndarray]


def _jacobian(fn: Residuals, x: np.ndarray, r0: np.ndarray, free: np.ndarray) -> np.ndarray:
    jac = np.zeros((r0.shape[0], x.shape[0]))
    for j in np.flatnonzero(free):
        h = 1e-6 * max(1.0, abs(x[j]))
        xp = x.copy()
        xp[j] += h
        jac[:, j] = (fn(xp) - r0) / h
    return jac


def _levenberg_marquardt(
    f: Residuals, x0: np.ndarray, free: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Minimise ||f(x)||^2 over the ``free`` entries of x (scaled to O(1))."""
    x = x0.copy()
    r = f(x)
    cost = float(r @ r)
    lam = 1e-3
    it = 0
    while it < _MAX_ITER:
        it += 1
        jac = _jacobian(f, x, r, free)[:, free]
        jtj = jac.T @ jac
        g = jac.T @ r
        improved = False
        small = False
        for _ in range(20):
            a = jtj + lam * np.diag(np.maximum(np.diag(jtj), 1e-12))
            try:
                step = -np.linalg.solve(a, g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            xn = x.copy()
            xn[free] += step
            rn = f(xn)
            cn = float(rn @ rn)
            if cn < cost:
                improved = True
                small = cost - cn < 1e-12 * max(cost, 1e-30) or np.max(np.abs(step)) < 1e-10
                x, r, cost = xn, rn, cn
                lam = max(lam / 3.0, 1e-12)
                break
            lam *= 4.0
        if not improved or small:
            break
    jac = _jacobian(f, x, r, free)[:, free]
    return x, r, jac, it


def _check_data(points: list[MeasuredPoint]) -> None:
    if len(points) < MIN_POINTS:
        raise IdentificationError(
            f"{len(points)} measured point(s): a fit of wn, xi, k1 and mu1 needs at least "
            f"{MIN_POINTS} (identify.freqs_rad_s x identify.amplitudes_v)"
        )
    levels = {round(p.voltage_v, 9) for p in points}
    freqs = {round(p.freq_rad_s, 9) for p in points}
    if len(levels) < 2:
        raise IdentificationError(
            f"1 voltage level at {len(freqs)} frequency(ies): the nonlinear terms show as "
            "the response's change with amplitude; give at least 2 in identify.amplitudes_v "
            "(the paper uses 9)"
        )
    bad = [p for p in points if not (p.amplitude_um > 0.0 and p.applied_v > 0.0)]
    if bad:
        raise IdentificationError(
            f"no response at {bad[0].freq_rad_s:g} rad/s, {bad[0].voltage_v:g} V "
            "(zero amplitude): is the amplifier on and the sensor on the tip?"
        )


class _Problem:
    """Points, prior and what is free; fits run on scaled parameters."""

    def __init__(
        self,
        main: list[MeasuredPoint],
        extra: list[MeasuredPoint],
        prior: TipParams,
        held_modes: tuple[LinearMode, ...],
        timing: _Timing,
        free: np.ndarray,
        scale: np.ndarray,
    ) -> None:
        self.main = main
        self.extra = extra
        self.prior = prior
        self.held = held_modes
        self.timing = timing
        self.free = free
        self.scale = scale

    def run(
        self, points: list[MeasuredPoint], theta0: np.ndarray, free: np.ndarray, robust: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """(parameters, scaled residuals, scaled Jacobian of the free ones, iterations)."""
        model = _Model(points, self.timing, self.prior.b_m_s2_per_v, self.held, bool(free[7]))
        base = _weights(points)
        wts = np.ones_like(base)
        scale = self.scale

        def fun(x: np.ndarray) -> np.ndarray:
            return np.asarray(base * wts * model.residuals(x * scale))

        x, r, jac, it = _levenberg_marquardt(fun, theta0 / scale, free)
        for _ in range(_ROBUST_PASSES if robust else 0):
            # Huber reweighting, per point: a point the model cannot follow (a stall
            # during its measurement, a point on the steep side of a fold) is
            # down-weighted instead of dragging every parameter.
            per_point = np.hypot(r[0::2], r[1::2]) / np.maximum(
                np.hypot(base[0::2], base[1::2]), 1e-12
            )
            scale_r = max(1.4826 * float(np.median(per_point)), _RESIDUAL_FLOOR)
            k = _HUBER_K * scale_r
            w_pt = np.minimum(1.0, k / np.maximum(per_point, 1e-300))
            wts = np.repeat(w_pt, 2)
            x, r, jac, it_more = _levenberg_marquardt(fun, x, free)
            it += it_more
        return x * scale, r, jac, it


def _direct_start(
    main: list[MeasuredPoint],
    prior: TipParams,
    tau: float,
    fit_k2: bool,
    timing: _Timing,
    held: tuple[LinearMode, ...],
) -> np.ndarray:
    """The equation-error solve with the measurement's latency, average and higher modes
    taken out at ``tau``: mode 1's parameters with no start value to guess."""
    w, v, _, _ = _arrays(main)
    theta = _theta_of(prior, None)
    theta[5] = 1.0
    theta[_I["tau"]] = tau
    model = _Model(main, timing, prior.b_m_s2_per_v, held, False)
    x1 = model.meas / (model.avg * np.exp(-1j * w * tau)) - model.higher(theta) * v
    a1 = np.maximum(np.abs(x1), 1e-12)
    lag1 = -np.angle(x1)
    b = prior.b_m_s2_per_v
    wn2, k1, k2, mu, mu1 = equation_error_fit(w, v, a1, lag1, b, fit_k2, prior.k2_per_s2_m4)
    wn = math.sqrt(wn2) if wn2 > 0.0 else prior.wn_rad_s
    xi = mu / (2.0 * wn) if mu > 0.0 else prior.xi
    theta[:5] = (wn, xi, k1, k2, max(mu1, 0.0))
    return theta


def _resonance_seen(extra: list[MeasuredPoint], theta: np.ndarray, prob: _Problem) -> bool:
    """Whether the mode-2 points show a mode of their own: what is left of them once mode
    1's share is taken out peaks above half of mode 1's share (a mode with a static tip
    ratio of 0.01 and damping 0.05 still shows 4 times it; noise alone is a 1000th) ..."""
    b = prob.prior.b_m_s2_per_v
    alone = _Model(extra, prob.timing, b, (), False)
    x1 = alone.evaluate(theta)
    rest = np.abs(alone.meas - np.nan_to_num(x1))
    # ... and stands out of the points' own scatter: a sensor whose resolution or noise
    # swamps mode 1's share leaves a remainder as large, but no larger than its scatter.
    noise = np.array([max(q.amplitude_spread, _RESIDUAL_FLOOR) for q in extra]) * alone.a
    big = bool(np.max(rest) > 0.5 * float(np.median(np.abs(np.nan_to_num(x1)))))
    return big and float(np.max(rest / noise)) > _MODE2_SIGNIFICANCE


def _mode2_start(extra: list[MeasuredPoint], theta: np.ndarray, prob: _Problem) -> np.ndarray:
    """Mode 2's start from its points: mode 1's share (and the modes above, held) and the
    latency taken out, its peak gives the frequency and, with the prior's damping, the
    static tip ratio."""
    b = prob.prior.b_m_s2_per_v
    others = _Model(extra, prob.timing, b, prob.held[1:], False)
    x_others = others.evaluate(theta)  # mode 1, the modes above 2, the path
    path = others.avg * np.exp(-1j * others.w * theta[_I["tau"]])
    h2 = (others.meas - np.nan_to_num(x_others)) / path / others.v  # tip m per volt
    k = int(np.argmax(np.abs(h2)))
    p = _params(theta, b)
    static1 = p.b_m_s2_per_v / p.wn_rad_s**2
    xi2 = float(theta[_I["xi2"]]) if theta[_I["xi2"]] > 0.0 else 0.01
    out = theta.copy()
    out[7:] = (float(others.w[k]), xi2, float((h2[k] * 2j * xi2).real / static1))
    return out


def fit_model(
    points: list[MeasuredPoint],
    model: ModalModel,
    icfg: IdentifyConfig,
    dt_s: float = 5e-5,
    delay_samples: int = 0,
) -> FitResult:
    """The identified model for ``points``; ``model`` supplies b and the prior (scales,
    k2 when it is held, the sensor's average, higher modes not measured); ``dt_s`` and
    ``delay_samples`` are the loop's period and output delay (the latency scan's range,
    and the held latency). Raises IdentificationError for data that cannot support it."""
    main = [q for q in points if q.mode == MODE1]
    extra = [q for q in points if q.mode == MODE2]
    _check_data(main)
    prior = TipParams.of(model)
    notes: list[str] = []
    timing = _Timing(dt_s, model.moving_average_values)
    prior_modes = tuple(
        LinearMode(h.freq_rad_s, h.damping_ratio, h.static_tip_ratio) for h in model.higher_modes
    )
    fit2 = bool(extra) and icfg.mode2
    if fit2 and len(extra) < MIN_MODE2_POINTS:
        raise IdentificationError(
            f"{len(extra)} mode-2 point(s): mode 2's frequency, damping and static tip ratio "
            f"need at least {MIN_MODE2_POINTS} (identify.mode2_points)"
        )
    held = prior_modes
    if fit2 and not held:  # the start of mode 2: the middle of its sweep
        w2 = float(np.median([q.freq_rad_s for q in extra]))
        held = (LinearMode(w2, model.damping_ratio, _DERIVED_RATIO),)
    fit_k2 = icfg.fit_k2 != "hold"
    fit_tau = icfg.fit_latency
    tau_held = delay_samples * dt_s + icfg.sensor_delay_us * 1e-6
    ref = _theta_of(prior, None)
    ref[5] = 1.0
    m2 = held[0] if held else LinearMode(1.0, 0.01, 0.1)
    ref[7:] = (m2.freq_rad_s, m2.damping_ratio, abs(m2.static_tip_ratio) or 0.1)
    scale = np.where(np.abs(ref) > 0.0, np.abs(ref), 1.0)
    scale[_I["tau"]] = dt_s
    scale[_I["k2"]] = max(abs(ref[_I["k2"]]), 1e-30) if ref[_I["k2"]] else 1.0
    free = np.array([True, True, True, fit_k2, True, icfg.fit_gain, fit_tau, fit2, fit2, fit2])
    prob = _Problem(main, extra, prior, held, timing, free, scale)

    theta0 = _scan_latency(prob, tau_held, fit_tau, fit_k2, delay_samples)
    theta0[7:] = ref[7:]
    if icfg.fit_k2 == "auto":
        k2_rel = _k2_rel(prob, theta0, free)
        if not k2_rel <= _K2_AUTO_REL_STD:
            notes.append(
                f"k2 held at the configured {model.k2_modal:.4g}: the data determines it only "
                f"to +-{min(k2_rel, 99.0) * 100:.0f} % (its effect is the A^4 term)"
            )
            fit_k2 = False
            free[3] = False
            theta0[3] = prior.k2_per_s2_m4
    stage1 = free.copy()
    stage1[7:] = False
    theta, _, _, it = prob.run(main, theta0, stage1, robust=True)
    if fit2 and not _resonance_seen(extra, theta, prob):
        notes.append(
            f"no resonance in the mode-2 sweep ({min(q.freq_rad_s for q in extra):.0f}.."
            f"{max(q.freq_rad_s for q in extra):.0f} rad/s): its points follow mode 1 "
            "alone; the model file gets no mode 2 from it (widen identify.mode2_span if "
            "the beam has one)"
        )
        fit2 = False
        free[7:] = False
        held = prior_modes
        prob = _Problem(main, extra, prior, held, timing, free, scale)
        theta, _, _, it_more = prob.run(main, theta, stage1, robust=True)
        it += it_more
        main_and_extra = main + extra
    else:
        main_and_extra = main + extra
    if fit2:
        theta = _mode2_start(extra, theta, prob)
        only2 = np.zeros_like(free)
        only2[7:] = True
        theta, _, _, it2 = prob.run(extra, theta, only2, robust=False)
        it += it2
    everything = main_and_extra if extra else main
    theta, r, jac, it3 = prob.run(everything, theta, free, robust=True)
    it += it3
    std = _std(r, jac, free, scale)
    rel = {
        n: (std[i] / abs(theta[i]) if theta[i] != 0.0 else math.inf)
        for i, n in enumerate(_NAMES)
        if free[i] and n != "tau"
    }
    p = _params(theta, prior.b_m_s2_per_v)
    modes = _modes(theta, held, fit2)
    result = FitResult(
        params=p,
        linear=p.linear(),
        std={n: float(std[i]) for i, n in enumerate(_NAMES)},
        rel_std={n: float(v) for n, v in rel.items()},
        k2_held=not fit_k2,
        gain_ratio=float(theta[5]),
        amplitude_error_pct=np.zeros(0),
        phase_error_deg=np.zeros(0),
        linear_amplitude_error_pct=np.zeros(0),
        linear_phase_error_deg=np.zeros(0),
        iterations=it,
        notes=notes,
        latency_s=float(theta[_I["tau"]]),
        latency_std_s=float(std[_I["tau"]]),
        latency_held=not fit_tau,
        moving_average_values=timing.n_average,
        dt_s=dt_s,
        mode2=modes[0] if modes else None,
        mode2_fitted=fit2,
        higher_modes=modes,
    )
    _, _, amp_err, ph_err = model_errors(p, main, result)
    _check_fits(amp_err, ph_err)
    _check_identifiable(theta, rel, main, icfg.max_rel_std, icfg.fit_gain)
    _, _, lin_amp, lin_ph = model_errors(p.linear(), main, result)
    result.amplitude_error_pct, result.phase_error_deg = amp_err, ph_err
    result.linear_amplitude_error_pct, result.linear_phase_error_deg = lin_amp, lin_ph
    if fit_tau:
        _check_latency(result, delay_samples)
    if fit2:
        _, _, a2, p2 = model_errors(p, extra, result)
        result.mode2_amplitude_error_pct, result.mode2_phase_error_deg = a2, p2
        _check_mode2(result, rel, a2, p2, icfg.max_rel_std)
    if it >= _MAX_ITER:
        notes.append(f"the fit stopped at its {_MAX_ITER}-iteration limit")
    return result


def _std(r: np.ndarray, jac: np.ndarray, free: np.ndarray, scale: np.ndarray) -> np.ndarray:
    dof = max(r.shape[0] - int(free.sum()), 1)
    sigma = max(math.sqrt(float(r @ r) / dof), _RESIDUAL_FLOOR)
    std = np.zeros(len(_NAMES))
    try:
        cov = np.linalg.inv(jac.T @ jac) * sigma**2
        std[free] = np.sqrt(np.maximum(np.diag(cov), 0.0)) * scale[free]
    except np.linalg.LinAlgError:
        std[free] = math.inf
    return std


def _k2_rel(prob: _Problem, theta0: np.ndarray, free: np.ndarray) -> float:
    stage = free.copy()
    stage[7:] = False
    theta, r, jac, _ = prob.run(prob.main, theta0, stage, robust=False)
    std = _std(r, jac, stage, prob.scale)
    return float(std[3] / abs(theta[3])) if theta[3] != 0.0 else math.inf


def _scan_latency(
    prob: _Problem, tau_held: float, fit_tau: bool, fit_k2: bool, delay_samples: int
) -> np.ndarray:
    """The start: the direct solve at each latency of a scan (or at the held one), the one
    whose output error is least."""
    dt = prob.timing.dt_s
    if fit_tau:
        taus = list(np.arange(0.0, delay_samples + _SCAN_SAMPLES + 1e-9, _SCAN_STEP) * dt)
        taus.append(tau_held)
    else:
        taus = [tau_held]
    model = _Model(prob.main, prob.timing, prob.prior.b_m_s2_per_v, prob.held, False)
    wts = _weights(prob.main)
    best: tuple[float, np.ndarray] | None = None
    for tau in taus:
        theta = _direct_start(prob.main, prob.prior, float(tau), fit_k2, prob.timing, prob.held)
        r = wts * model.residuals(theta)
        cost = float(np.sum(np.minimum(np.abs(r), 0.5)))  # robust to a point off its branch
        if best is None or cost < best[0]:
            best = (cost, theta)
    assert best is not None
    return best[1]


def _check_fits(amp_err_pct: np.ndarray, phase_err_deg: np.ndarray) -> None:
    """The model must explain the data before its parameters mean anything: a typical
    (median) point misfit over 2 % (1.1 deg) is not noise but a wrong gain, sign or
    sensor. The median, so one point a stall spoiled cannot fail a fit the rest supports."""
    per_point = np.sqrt(((amp_err_pct / 100.0) ** 2 + np.radians(phase_err_deg) ** 2) / 2.0)
    if float(np.median(per_point)) > _MISFIT_RMS:
        raise IdentificationError(
            f"the model does not fit the points (amplitude error mean "
            f"{np.mean(amp_err_pct):.1f} %, max {np.max(amp_err_pct):.1f} %; phase error max "
            f"{np.max(np.abs(phase_err_deg)):.1f} deg): check the amplifier's gain and the "
            "[actuator] (they set the input gain b), the sensor's sign, and, with "
            "identify.fit_latency = false, identify.sensor_delay_us"
        )


def _check_latency(fit: FitResult, delay_samples: int) -> None:
    dt = fit.dt_s
    if not fit.latency_std_s <= _MAX_LATENCY_STD_SAMPLES * dt:
        raise IdentificationError(
            f"the grid cannot determine the latency (+-{fit.latency_std_s * 1e6:.3g} us): add "
            "frequencies on both sides of resonance, or keep the mode-2 sweep "
            "(identify.mode2), or hold it: identify.fit_latency = false with "
            "identify.sensor_delay_us"
        )
    sensor = fit.latency_s / dt - delay_samples
    if sensor < -0.5:
        raise IdentificationError(
            f"the fitted latency, {fit.latency_s * 1e6:.1f} us, is {-sensor:.2f} samples less "
            f"than the loop's own output delay (loop.computation_delay_samples = "
            f"{delay_samples}): check that setting and the sensor's sign"
        )


def _check_mode2(
    fit: FitResult, rel: dict[str, float], a2: np.ndarray, p2: np.ndarray, max_rel: float
) -> None:
    per_point = np.sqrt(((a2 / 100.0) ** 2 + np.radians(p2) ** 2) / 2.0)
    m = fit.mode2
    assert m is not None
    where = f"around {m.freq_rad_s:.0f} rad/s"
    if float(np.median(per_point)) > _MISFIT_RMS:
        raise IdentificationError(
            f"mode 2 does not fit its points {where} (amplitude error max "
            f"{np.max(a2):.1f} %, phase error max {np.max(np.abs(p2)):.1f} deg): widen "
            "identify.mode2_span, or skip it with identify.mode2 = false"
        )
    if m.damping_ratio <= 0.0:
        raise IdentificationError(
            f"the fitted mode-2 damping ratio is {m.damping_ratio:.3g} (not positive) {where}:"
            " identify.mode2 = false skips the mode-2 sweep"
        )
    weak = [n for n in ("w2", "xi2", "r2") if not rel.get(n, math.inf) <= max_rel]
    if weak:
        raise IdentificationError(
            "the mode-2 sweep cannot separate "
            + ", ".join(f"{n} (+-{min(rel[n], 99.0) * 100:.0f} %)" for n in weak)
            + f" {where}: raise identify.mode2_amplitude_v or identify.mode2_points, "
            "or skip it with identify.mode2 = false"
        )


def _check_identifiable(
    theta: np.ndarray,
    rel: dict[str, float],
    points: list[MeasuredPoint],
    max_rel: float,
    fit_gain: bool,
) -> None:
    weak = [n for n in (*_REQUIRED, *(("gain",) if fit_gain else ())) if not rel[n] <= max_rel]
    if theta[1] <= 0.0:
        raise IdentificationError(
            f"the fitted damping ratio is {theta[1]:.3g} (not positive): the phases do not "
            "fit a damped resonance; check the sensor's sign"
        )
    if theta[4] < 0.0 and "mu1" not in weak:
        raise IdentificationError(
            f"the fitted mu1 is negative ({theta[4]:.3g}): damping that falls with amplitude "
            "is outside the model (PAPER.md point 1); check the amplifier gain and the phase"
        )
    if weak:
        peak = max(p.amplitude_um for p in points)
        raise IdentificationError(
            "the grid cannot separate "
            + ", ".join(f"{n} (+-{min(rel[n], 99.0) * 100:.0f} %)" for n in weak)
            + f": the largest response is {peak:.1f} um over "
            f"{len({p.freq_rad_s for p in points})} frequency(ies); add larger amplitudes "
            "(the nonlinear terms grow as A^2) and frequencies on both sides of resonance"
        )
