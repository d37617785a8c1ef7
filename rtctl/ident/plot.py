"""An identification as figures in the manner of the paper's Figures 2 and 4-7.

``amplitude.png`` and ``phase.png`` put the measured steady states beside the fitted
nonlinear model and its linear part against frequency, one colour per voltage level;
``amplitude_vs_voltage.png`` shows, at each measured frequency, where the linear model
departs as the voltage grows. The model curves come from the harmonic balance's every
branch, so the softening jump shows as the two stable branches (solid) with the unstable
one (dotted) between them, where a simulation would show only the branch it fell into.

matplotlib is optional (``rtctl[plot]``), used through its Agg canvas only, as in
rtctl.data.plot.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rtctl.data.plot import PlotError
from rtctl.data.record import require_optional
from rtctl.ident.harmonic import TipParams, response_branches

if TYPE_CHECKING:
    from rtctl.ident.fit import FitResult
    from rtctl.ident.sweep import MeasuredPoint

__all__ = ["MODAL_UNITS", "SHORT_NAMES", "parameter_text", "plot_identification"]

# The units of [model.dynamics] (rtctl.config.Dynamics): model.toml holds these, and
# `rtctl identify` prints them, so the figures' titles give the same quantities.
MODAL_UNITS = {
    "natural_freq_rad_s": "rad/s",
    "damping_ratio": "",
    "k1_modal": "1/(s^2 m^2 kg)",
    "k2_modal": "1/(s^2 m^4 kg^2)",
    "mu1_modal": "1/(s m^2 kg)",
}
SHORT_NAMES = {
    "natural_freq_rad_s": "wn",
    "damping_ratio": "xi",
    "k1_modal": "k1",
    "k2_modal": "k2",
    "mu1_modal": "mu1",
}
_TITLE = ("natural_freq_rad_s", "damping_ratio", "k1_modal", "mu1_modal")

FREQ_MARGIN = 0.05  # of the frequency, each side: wide enough to show the jumps' ends
CURVE_POINTS = 400
BRANCH_CAP = 2.0  # branches beyond this times the largest measured amplitude are spurious
_LOWER, _UPPER, _UNSTABLE = 0, 1, 2  # lines of a curve array: (line, amplitude|lag, grid)
_PURPOSE = "plotting an identification"
_MARKER: dict[str, Any] = {"ls": "", "marker": "o", "ms": 6, "mec": "k", "mew": 0.6, "zorder": 3}


def _curves(p: TipParams, w_rad_s: np.ndarray, volts: np.ndarray, cap_m: float) -> np.ndarray:
    """Steady states along a grid, shape (3 lines, [amplitude m, lag rad], n), NaN where
    a line has none: the smallest and largest stable branch, and the first unstable one.

    Sorted by amplitude, the branches alternate stable/unstable from the smallest
    (z (S^2 + C^2) - F^2 rises through its odd-numbered roots: d(F^2)/d(A^2) > 0).
    """
    out = np.full((3, 2, w_rad_s.size), np.nan)
    n_stable = np.zeros(w_rad_s.size, dtype=int)
    for i in range(w_rad_s.size):
        branches = response_branches(p, float(w_rad_s[i]), float(volts[i]))
        stable = [b for b in branches[0::2] if b[0] <= cap_m]
        unstable = [b for b in branches[1::2] if b[0] <= cap_m]
        if stable:
            out[_LOWER, :, i], out[_UPPER, :, i] = stable[0], stable[-1]
        if unstable:
            out[_UNSTABLE, :, i] = unstable[0]
        n_stable[i] = len(stable)
    _break_jumps(out, n_stable)
    return out


def _break_jumps(out: np.ndarray, n_stable: np.ndarray) -> None:
    """Where one stable branch ends, the line that would jump to the other is cut, so a
    jump is not drawn as if the states between were steady (both lines coincide where
    only one branch exists)."""
    for i in np.flatnonzero(np.diff(n_stable)) + 1:
        if n_stable[i - 1] == 0 or n_stable[i] == 0:
            continue
        single = i if n_stable[i] < n_stable[i - 1] else i - 1
        with np.errstate(divide="ignore", invalid="ignore"):
            jump = np.abs(np.log(out[:_UNSTABLE, 0, i] / out[:_UNSTABLE, 0, i - 1]))
        out[int(np.argmax(jump)), :, single] = np.nan


def _levels(points: list[MeasuredPoint]) -> list[list[MeasuredPoint]]:
    """The points grouped by commanded voltage, lowest level first."""
    groups: dict[float, list[MeasuredPoint]] = {}
    for pt in points:
        groups.setdefault(round(pt.voltage_v, 9), []).append(pt)
    return [sorted(groups[v], key=lambda q: q.freq_rad_s) for v in sorted(groups)]


def _lag_deg(lag_rad: np.ndarray) -> np.ndarray:
    """Degrees in (-90, 270]: a lag just past 180 deg stays beside its neighbours."""
    return np.asarray(np.degrees(np.mod(lag_rad + 0.5 * math.pi, 2.0 * math.pi) - 0.5 * math.pi))


def parameter_text(key: str, value: float) -> str:
    """``value`` of [model.dynamics] field ``key`` with its unit ("-6.94e+17 1/(s^2 m^2
    kg)"): one spelling for the printed summary and the figures' titles."""
    unit = MODAL_UNITS[key]
    return f"{value:.5g} {unit}" if unit else f"{value:.5g}"


def _params_line(fit: FitResult, dynamics: Mapping[str, float] | None) -> str:
    """The fitted parameters as model.toml's [model.dynamics] has them; without it (a
    caller that has no model) the tip coefficients, named as such."""
    if dynamics is not None:
        return ", ".join(f"{SHORT_NAMES[k]} = {parameter_text(k, dynamics[k])}" for k in _TITLE)
    p = fit.params
    return (
        f"wn = {p.wn_rad_s:.5g} rad/s, xi = {p.xi:.5g}, tip k1 = {p.k1_per_s2_m2:.5g} "
        f"1/(s^2 m^2), tip mu1 = {p.mu1_per_s_m2:.5g} 1/(s m^2)"
    )


def _title(fit: FitResult, what: str, dynamics: Mapping[str, float] | None = None) -> str:
    s = fit.summary()
    errors = (
        f"nonlinear model: amplitude error mean {s['amplitude_error_mean_pct']:.2f} %, max "
        f"{s['amplitude_error_max_pct']:.2f} %, phase error max {s['phase_error_max_deg']:.2f} deg"
    )
    if "linear_amplitude_error_max_pct" in s:
        errors += f" (linear model: amplitude max {s['linear_amplitude_error_max_pct']:.0f} %)"
    return f"{what}\n{errors}\n{_params_line(fit, dynamics)}"


def _figure(mpl: dict[str, Any], size_in: tuple[float, float]) -> Any:
    fig = mpl["figure"].Figure(figsize=size_in, layout="constrained")
    mpl["agg"].FigureCanvasAgg(fig)
    return fig


def _style_key(mpl: dict[str, Any], nonlinear: str = "0.3", linear: str = "0.3") -> list[Any]:
    line = mpl["lines"].Line2D
    return [
        line([], [], ls="", marker="o", color="0.3", mec="k", label="measured"),
        line([], [], ls="-", color=nonlinear, label="nonlinear model (stable)"),
        line([], [], ls=":", color=nonlinear, label="nonlinear model (unstable)"),
        line([], [], ls="--", color=linear, label="linear model"),
    ]


_Pair = tuple[np.ndarray, np.ndarray]  # (nonlinear, linear) model curves from _curves


def _models(fit: FitResult, w_rad_s: np.ndarray, volts: np.ndarray, cap_m: float) -> _Pair:
    return _curves(fit.params, w_rad_s, volts, cap_m), _curves(fit.linear, w_rad_s, volts, math.inf)


def _draw_models(ax: Any, x: np.ndarray, models: _Pair, q: int, colours: tuple[Any, Any]) -> None:
    """Quantity ``q`` (0 amplitude in um, 1 lag in deg) of both models against x."""
    scale = (lambda a: a * 1e6) if q == 0 else _lag_deg
    for line, ls in ((_LOWER, "-"), (_UPPER, "-"), (_UNSTABLE, ":")):
        ax.plot(x, scale(models[0][line, q]), ls=ls, color=colours[0], lw=1.4 if ls == "-" else 1)
    ax.plot(x, scale(models[1][_LOWER, q]), ls="--", color=colours[1], lw=1.0, alpha=0.8)


def _top_um(measured_um: np.ndarray, models: list[_Pair], cap_m: float) -> float:
    """A y limit for the measured and nonlinear states, with room to see the linear model
    leave them (its resonance peak would otherwise flatten everything else)."""
    ours = np.concatenate([measured_um, *(nl[:, 0].ravel() * 1e6 for nl, _ in models)])
    all_um = np.concatenate([ours, *(lin[_LOWER, 0] * 1e6 for _, lin in models)])
    return 1.06 * min(float(np.nanmax(all_um)), 1.3 * float(np.nanmax(ours)), cap_m * 1e6)


def _frequency_figure(
    mpl: dict[str, Any],
    points: list[MeasuredPoint],
    fit: FitResult,
    cap_m: float,
    dynamics: Mapping[str, float] | None,
) -> tuple[Any, Any]:
    """Figures 2/4 (amplitude) and 5/6 (phase lag) of the paper; the model curves are at
    each level's mean applied voltage (the commanded one only groups the points)."""
    freqs = [pt.freq_rad_s for pt in points]
    w = np.linspace(min(freqs) * (1 - FREQ_MARGIN), max(freqs) * (1 + FREQ_MARGIN), CURVE_POINTS)
    levels = _levels(points)
    models = [
        _models(fit, w, np.full(w.size, np.mean([p.applied_v for p in lv])), cap_m) for lv in levels
    ]
    figs = []
    for q, what in enumerate(("amplitude", "phase lag")):
        fig = _figure(mpl, (11.0, 6.5))
        ax = fig.subplots()
        handles = []
        for k, (level, pair) in enumerate(zip(levels, models, strict=True)):
            colour = mpl["cm"]["viridis"](0.85 * k / max(len(levels) - 1, 1))
            _draw_models(ax, w, pair, q, (colour, colour))
            y = np.array([pt.lag_rad for pt in level])
            y = np.array([pt.amplitude_um for pt in level]) if q == 0 else _lag_deg(y)
            label = f"{level[0].voltage_v:g} V"
            handles += ax.plot(
                [pt.freq_rad_s for pt in level], y, color=colour, label=label, **_MARKER
            )
        ax.set_xlim(w[0], w[-1])
        ax.set_xlabel("drive frequency (rad/s)")
        if q == 0:
            ax.set_ylim(0.0, _top_um(np.array([p.amplitude_um for p in points]), models, cap_m))
        ax.set_ylabel(
            "tip amplitude (um)" if q == 0 else "phase lag of the tip behind the voltage (deg)"
        )
        ax.grid(True, lw=0.3)
        fig.legend(handles=handles, loc="outside right upper", title="voltage amplitude")
        fig.legend(handles=_style_key(mpl), loc="outside right lower", fontsize=9)
        ax.set_title(_title(fit, f"steady-state {what} against frequency", dynamics), fontsize=10)
        figs.append(fig)
    return figs[0], figs[1]


def _voltage_figure(
    mpl: dict[str, Any],
    points: list[MeasuredPoint],
    fit: FitResult,
    cap_m: float,
    dynamics: Mapping[str, float] | None,
) -> Any:
    """Figure 7 of the paper: amplitude against voltage, one panel per frequency."""
    freqs = sorted({round(pt.freq_rad_s, 9) for pt in points})
    v = np.linspace(0.005, 1.05, CURVE_POINTS // 2) * max(pt.applied_v for pt in points)
    ncols = min(len(freqs), 3)
    nrows = math.ceil(len(freqs) / ncols)
    fig = _figure(mpl, (4.2 * ncols + 2.5, 3.4 * nrows + 1.2))
    axes = fig.subplots(nrows, ncols, squeeze=False, sharex=True)
    for ax, f in zip(axes.flat, freqs, strict=False):
        here = sorted((p for p in points if round(p.freq_rad_s, 9) == f), key=lambda p: p.applied_v)
        pair = _models(fit, np.full(v.size, here[0].freq_rad_s), v, cap_m)
        _draw_models(ax, v, pair, 0, ("tab:blue", "tab:red"))
        am = np.array([pt.amplitude_um for pt in here])
        ax.plot([pt.applied_v for pt in here], am, color="0.3", **_MARKER)
        ax.set_ylim(0.0, _top_um(am, [pair], cap_m))
        ax.set_xlim(0.0, v[-1])
        ax.set_title(f"{here[0].freq_rad_s:g} rad/s", fontsize=10)
        ax.grid(True, lw=0.3)
    for ax in axes.flat[len(freqs) :]:
        ax.set_visible(False)
    for ax in axes[-1, :]:
        ax.set_xlabel("voltage amplitude on the beam (V)")
    for ax in axes[:, 0]:
        ax.set_ylabel("tip amplitude (um)")
    fig.legend(handles=_style_key(mpl, "tab:blue", "tab:red"), loc="outside lower center", ncols=4)
    fig.suptitle(_title(fit, "steady-state amplitude against voltage", dynamics), fontsize=10)
    return fig


def plot_identification(
    points: list[MeasuredPoint],
    fit: FitResult,
    out_dir: Path,
    dynamics: Mapping[str, float] | None = None,
) -> list[Path]:
    """Write amplitude.png, phase.png and amplitude_vs_voltage.png into ``out_dir`` (which
    must exist) from the sweep's points and their fit; returns the paths written.

    ``dynamics``: the written model's [model.dynamics] (rtctl.ident.files.fitted_model),
    whose modal k1 and mu1 the titles then give as `rtctl identify` prints them; without
    it the titles give the fit's tip coefficients, labelled "tip".
    """
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise PlotError(f"{out_dir}: not a directory (create it first)")
    if not points:
        raise PlotError("no measured points to plot")
    mpl = {
        "figure": require_optional("matplotlib.figure", "plot", _PURPOSE),
        "agg": require_optional("matplotlib.backends.backend_agg", "plot", _PURPOSE),
        "lines": require_optional("matplotlib.lines", "plot", _PURPOSE),
        "cm": require_optional("matplotlib", "plot", _PURPOSE).colormaps,
    }
    cap_m = BRANCH_CAP * max(pt.amplitude_um for pt in points) * 1e-6
    amplitude, phase = _frequency_figure(mpl, points, fit, cap_m, dynamics)
    figures = {
        "amplitude.png": amplitude,
        "phase.png": phase,
        "amplitude_vs_voltage.png": _voltage_figure(mpl, points, fit, cap_m, dynamics),
    }
    written = []
    for name, fig in figures.items():
        path = out_dir / name
        try:
            fig.savefig(path, dpi=110)
        except OSError as exc:
            raise PlotError(f"{path}: cannot write: {exc}") from None
        written.append(path)
    return written
