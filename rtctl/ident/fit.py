"""Fit wn, xi, k1, k2 and mu1 to measured amplitudes AND phases (PAPER.md section 4.2).

Two stages. The balance equations read with the measured amplitude and phase are linear in
the parameters (``equation_error_fit``): a direct solve with no start value to guess.
Then Levenberg-Marquardt on the output error, the model's steady state against the
measured one, each point contributing ln(A_model / A_meas) and (phi_model - phi_meas) in
radians: the real and imaginary parts of the log of the complex amplitude ratio, so 1 %
of amplitude weighs as 0.01 rad (0.57 deg) of phase and no unit choice tilts the fit.

The input gain b (mpi phi1(l), from the actuator's geometry) is held: with it free, b and
the damping trade off against each other at resonance. An error in b shows up as an
error in xi and mu1, which is why the parameter file keeps the [actuator] it was fitted
with.

A fit is refused rather than returned when it cannot be trusted: too few points, too few
amplitude levels, or a parameter whose standard error (from the Jacobian, with a floor
for the harmonic-balance and timing error) exceeds ``identify.max_rel_std``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from rtctl.errors import IdentificationError
from rtctl.ident.config import IdentifyConfig
from rtctl.ident.harmonic import TipParams, equation_error_fit, response
from rtctl.ident.sweep import MeasuredPoint
from rtctl.model import ModalModel

__all__ = ["MIN_POINTS", "FitResult", "fit_model", "model_errors"]

MIN_POINTS = 6
_NAMES = ("wn", "xi", "k1", "k2", "mu1", "gain")  # gain: b / the prior's b
_REQUIRED = ("wn", "xi", "k1", "mu1")  # k2 may be held when the data cannot see it
_K2_AUTO_REL_STD = 0.3  # auto mode fits k2 only when its standard error is below this
_RESIDUAL_FLOOR = 2e-3  # harmonic balance and sampling error: 0.2 % and 0.1 deg
_MAX_ITER = 60
_ROBUST_PASSES = 2
_HUBER_K = 3.0  # points beyond 3 robust sigmas weigh as k / |r|
_MISFIT_RMS = 0.02  # a point's rms of ln(A ratio) and phase (rad): the median's limit


@dataclass
class FitResult:
    """The fitted model, its uncertainty and how well it explains the points."""

    params: TipParams
    linear: TipParams  # the same wn and xi, no nonlinear terms
    std: dict[str, float]  # standard error of each fitted parameter (tip units; xi bare)
    rel_std: dict[str, float]
    k2_held: bool
    gain_ratio: float  # fitted b / the prior's b (1.0 when b is held)
    amplitude_error_pct: np.ndarray  # per point, 100 |A_model - A_meas| / A_meas
    phase_error_deg: np.ndarray  # per point, phi_model - phi_meas
    linear_amplitude_error_pct: np.ndarray
    linear_phase_error_deg: np.ndarray
    iterations: int
    notes: list[str] = field(default_factory=list)

    def summary(self) -> dict[str, float]:
        """The figures in the paper's terms (mean and max amplitude error, %)."""
        return {
            "amplitude_error_mean_pct": float(np.mean(self.amplitude_error_pct)),
            "amplitude_error_max_pct": float(np.max(self.amplitude_error_pct)),
            "phase_error_mean_deg": float(np.mean(np.abs(self.phase_error_deg))),
            "phase_error_max_deg": float(np.max(np.abs(self.phase_error_deg))),
            "linear_amplitude_error_mean_pct": float(np.mean(self.linear_amplitude_error_pct)),
            "linear_amplitude_error_max_pct": float(np.max(self.linear_amplitude_error_pct)),
            "linear_phase_error_max_deg": float(np.max(np.abs(self.linear_phase_error_deg))),
        }


def _arrays(points: list[MeasuredPoint]) -> tuple[np.ndarray, ...]:
    w = np.array([p.freq_rad_s for p in points])
    v = np.array([p.applied_v for p in points])
    a = np.array([p.amplitude_um for p in points]) * 1e-6
    lag = np.array([p.lag_rad for p in points])
    return w, v, a, lag


def _params(theta: np.ndarray, b: float) -> TipParams:
    wn, xi, k1, k2, mu1, gain = (float(x) for x in theta)
    return TipParams(wn, 2.0 * xi * wn, k1, k2, mu1, gain * b)


def model_errors(
    p: TipParams, points: list[MeasuredPoint]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(model amplitude m, model lag rad, amplitude error %, phase error deg) per point;
    the model's branch is the one nearest the measured amplitude."""
    w, v, a, lag = _arrays(points)
    am = np.empty_like(a)
    pm = np.empty_like(a)
    for i in range(a.shape[0]):
        try:
            am[i], pm[i] = response(p, w[i], v[i], near_m=a[i])
        except ValueError:
            raise IdentificationError(
                f"the fitted model has no steady state at {w[i]:g} rad/s, {v[i]:g} V "
                "(beyond its fold): the fit went outside the model's valid range"
            ) from None
    dphi = np.angle(np.exp(1j * (pm - lag)))
    return am, pm, 100.0 * np.abs(am - a) / a, np.degrees(dphi)


def _weights(points: list[MeasuredPoint]) -> np.ndarray:
    """Per residual, floor / max(standard error, floor): a point the loop's stalls made
    uncertain counts less; points better than the floor all count alike."""
    wts = np.empty(2 * len(points))
    for i, p in enumerate(points):
        wts[2 * i] = _RESIDUAL_FLOOR / max(p.amplitude_spread, _RESIDUAL_FLOOR)
        wts[2 * i + 1] = _RESIDUAL_FLOOR / max(p.lag_spread_rad, _RESIDUAL_FLOOR)
    return wts


def _residuals(
    theta: np.ndarray, b: float, w: np.ndarray, v: np.ndarray, a: np.ndarray, lag: np.ndarray
) -> np.ndarray:
    p = _params(theta, b)
    r = np.empty(2 * a.shape[0])
    for i in range(a.shape[0]):
        try:
            am, pm = response(p, w[i], v[i], near_m=a[i])
        except ValueError:
            am, pm = 1e-30, lag[i] + math.pi
        r[2 * i] = math.log(am / a[i])
        d = pm - lag[i]
        r[2 * i + 1] = math.atan2(math.sin(d), math.cos(d))
    return r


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


def _fit_once(
    points: list[MeasuredPoint], prior: TipParams, fit_k2: bool, fit_gain: bool
) -> tuple[np.ndarray, np.ndarray, int]:
    """(parameters, their standard errors, iterations)."""
    w, v, a, lag = _arrays(points)
    b = prior.b_m_s2_per_v
    wn2, k1, k2, mu, mu1 = equation_error_fit(w, v, a, lag, b, fit_k2, prior.k2_per_s2_m4)
    wn = math.sqrt(wn2) if wn2 > 0.0 else prior.wn_rad_s
    xi = mu / (2.0 * wn) if mu > 0.0 else prior.xi
    theta0 = np.array([wn, xi, k1, k2, max(mu1, 0.0), 1.0])  # the gain starts at the prior
    # Scales from the prior (or the start, when the prior's value is 0): the solver works
    # on O(1) numbers whatever the units.
    ref = np.array(
        [prior.wn_rad_s, prior.xi, prior.k1_per_s2_m2, prior.k2_per_s2_m4, prior.mu1_per_s_m2, 1.0]
    )
    scale = np.where(np.abs(ref) > 0.0, np.abs(ref), np.maximum(np.abs(theta0), 1.0))
    free = np.array([True, True, True, fit_k2, True, fit_gain])

    base = _weights(points)
    robust = np.ones_like(base)

    def fun(x: np.ndarray) -> np.ndarray:
        return np.asarray(base * robust * _residuals(x * scale, b, w, v, a, lag))

    x, r, jac, it = _levenberg_marquardt(fun, theta0 / scale, free)
    for _ in range(_ROBUST_PASSES):
        # Huber reweighting, per point: a point the model cannot follow (a stall during its
        # measurement, a point on the steep side of a fold) is down-weighted instead of
        # dragging every parameter; the others keep their full weight.
        per_point = np.hypot(r[0::2], r[1::2]) / np.maximum(np.hypot(base[0::2], base[1::2]), 1e-12)
        scale_r = max(1.4826 * float(np.median(per_point)), _RESIDUAL_FLOOR)
        k = _HUBER_K * scale_r
        w_pt = np.minimum(1.0, k / np.maximum(per_point, 1e-300))
        robust = np.repeat(w_pt, 2)
        x, r, jac, it_more = _levenberg_marquardt(fun, x, free)
        it += it_more
    dof = max(r.shape[0] - int(free.sum()), 1)
    sigma = max(math.sqrt(float(r @ r) / dof), _RESIDUAL_FLOOR)
    std = np.zeros(len(_NAMES))
    try:
        cov = np.linalg.inv(jac.T @ jac) * sigma**2
        std[free] = np.sqrt(np.maximum(np.diag(cov), 0.0)) * scale[free]
    except np.linalg.LinAlgError:
        std[free] = math.inf
    return x * scale, std, it


def fit_model(points: list[MeasuredPoint], model: ModalModel, icfg: IdentifyConfig) -> FitResult:
    """The identified model for ``points``; ``model`` supplies b and the prior (scales,
    and k2 when it is held). Raises IdentificationError for data that cannot support it."""
    _check_data(points)
    prior = TipParams.of(model)
    notes: list[str] = []
    fit_k2 = icfg.fit_k2 != "hold"
    fit_gain = icfg.fit_gain
    theta, std, it = _fit_once(points, prior, fit_k2, fit_gain)
    k2_rel = std[3] / abs(theta[3]) if theta[3] != 0.0 else math.inf
    if icfg.fit_k2 == "auto" and not k2_rel <= _K2_AUTO_REL_STD:
        notes.append(
            f"k2 held at the configured {model.k2_modal:.4g}: the data determines it only to "
            f"+-{min(k2_rel, 99.0) * 100:.0f} % (its effect is the A^4 term of the stiffness)"
        )
        fit_k2 = False
        theta, std, it = _fit_once(points, prior, False, fit_gain)
    rel = {
        n: (std[i] / abs(theta[i]) if theta[i] != 0.0 else math.inf)
        for i, n in enumerate(_NAMES)
        if (fit_k2 or n != "k2") and (fit_gain or n != "gain")  # held: no standard error
    }
    p = _params(theta, prior.b_m_s2_per_v)
    _, _, amp_err, ph_err = model_errors(p, points)
    _check_fits(amp_err, ph_err)
    _check_identifiable(theta, rel, points, icfg.max_rel_std, fit_gain)
    lin = p.linear()
    _, _, lin_amp, lin_ph = model_errors(lin, points)
    if it >= _MAX_ITER:
        notes.append(f"the fit stopped at its {_MAX_ITER}-iteration limit")
    return FitResult(
        params=p,
        linear=lin,
        std={n: float(std[i]) for i, n in enumerate(_NAMES)},
        rel_std={n: float(v) for n, v in rel.items()},
        k2_held=not fit_k2,
        gain_ratio=float(theta[5]),
        amplitude_error_pct=amp_err,
        phase_error_deg=ph_err,
        linear_amplitude_error_pct=lin_amp,
        linear_phase_error_deg=lin_ph,
        iterations=it,
        notes=notes,
    )


def _check_fits(amp_err_pct: np.ndarray, phase_err_deg: np.ndarray) -> None:
    """The model must explain the data before its parameters mean anything: a typical
    (median) point misfit over 2 % (1.1 deg) is not noise but a wrong delay, gain or sign.
    The median, so one point a stall spoiled cannot fail a fit the rest supports."""
    per_point = np.sqrt(((amp_err_pct / 100.0) ** 2 + np.radians(phase_err_deg) ** 2) / 2.0)
    if float(np.median(per_point)) > _MISFIT_RMS:
        raise IdentificationError(
            f"the model does not fit the points (amplitude error mean "
            f"{np.mean(amp_err_pct):.1f} %, max {np.max(amp_err_pct):.1f} %; phase error max "
            f"{np.max(np.abs(phase_err_deg)):.1f} deg): check identify.sensor_delay_us, the "
            "amplifier's gain and the [actuator] (they set the input gain b), and the "
            "sensor's sign"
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
            "fit a damped resonance; check identify.sensor_delay_us and the sensor's sign"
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
