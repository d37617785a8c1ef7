"""A record as a figure in the manner of the paper's Figures 9-13 (``rtctl plot``).

Four panels share the time axis: (a) desired and measured tip displacement, (b) the
tracking error in um and in % of the amplitude, (c) the control voltage, (d) the
observer's velocity estimate. For a periodic trajectory a second column zooms on the last
five periods, where the paper's figures show their steady state. A long whole-record view
draws each signal's envelope (its min and max per reference period, or per
``ENVELOPE_WINDOW_S`` when the record has no period) and the per-period RMS error: its
every sample of a 20 kHz sine over seconds would fill the panel solid and hide the run.
The title gives the paper's metric (peak and RMS |e| over the steady-state window,
rtctl.physics.metrics) when the record says which trajectory it tracked, else peak and
RMS over its last half.

matplotlib is optional (``rtctl[plot]``) and used through its Agg canvas only: no
display, no pyplot global state, safe in a daemon or a test.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rtctl.data.record import load_record, require_optional
from rtctl.errors import PlotError, RtctlError

__all__ = ["PlotError", "period_envelope", "period_rms", "plot_record"]

ZOOM_PERIODS = 5
ENVELOPE_WINDOW_S = 2.5e-3  # the envelope's window when the record has no period
ENVELOPE_MIN_SAMPLES = 2000  # fewer samples than this are drawn as they are
_ENVELOPE_MIN_WINDOW_SAMPLES = 4  # a window must hold several samples to be an envelope
_BOUNDARY_EPS = 1e-9  # of a period: a sample this close to a boundary starts the next
_MIN_SAMPLES_PER_PERIOD = 8  # below this the record cannot show the waveform (decimated)


@dataclass(frozen=True)
class _Summary:
    peak_um: float
    rms_um: float
    amplitude_um: float | None
    window_start_s: float
    how: str  # which window the figures cover


def _trajectory(meta: Mapping[str, Any]) -> Any:
    """The record's Trajectory, or None when it has none or this rtctl cannot read it."""
    data = meta.get("trajectory")
    if not isinstance(data, Mapping):
        return None
    from rtctl.physics.reference import Trajectory
    from rtctl.schema import build

    try:
        return build(Trajectory, data, "trajectory")
    except (RtctlError, TypeError, ValueError):
        return None


def _estimated_period(t: np.ndarray, xd: np.ndarray) -> float | None:
    """The period of a reference that is dominated by one frequency, else None."""
    x = xd - np.mean(xd)
    if x.size < 16 or not np.any(x):
        return None
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        return None
    power = np.abs(np.fft.rfft(x)) ** 2
    k = int(np.argmax(power[1:])) + 1
    if power[max(k - 1, 1) : k + 2].sum() < 0.5 * power[1:].sum():
        return None
    return float(x.size * dt / k)


def _window_summary(
    t: np.ndarray, e_m: np.ndarray, traj: Any, amplitude_um: float | None
) -> _Summary:
    start = None
    how = "last half of the record"
    if traj is not None:
        from rtctl.physics.metrics import error_figures

        try:
            fig = error_figures(t, e_m, traj, float(t[-1]))
        except (RtctlError, ValueError):
            fig = None
        if fig is not None:
            start = fig.window_start_s
            how = (
                f"steady state, {fig.window_periods:.1f} periods"
                if fig.window_periods
                else "steady state"
            )
    if start is None or not np.any(t >= start):
        start = float(t[0] + 0.5 * (t[-1] - t[0]))
        how = "last half of the record"
    err = e_m[t >= start] * 1e6
    return _Summary(
        float(np.max(np.abs(err))),
        float(np.sqrt(np.mean(err**2))),
        amplitude_um,
        start,
        how,
    )


def _period_index(t_s: np.ndarray, period_s: float) -> np.ndarray:
    """Which period from t_s[0] each sample falls in (t_s ascending)."""
    if not period_s > 0:
        raise ValueError(f"period {period_s!r} s: expected > 0")
    index: np.ndarray = np.floor((t_s - t_s[0]) / period_s + _BOUNDARY_EPS).astype(np.int64)
    return index


def _reduce_per_period(
    t_s: np.ndarray, values: np.ndarray, period_s: float, ufuncs: tuple[np.ufunc, ...]
) -> tuple[np.ndarray, list[np.ndarray]]:
    """(mid-period times, each ufunc's reduction of ``values`` per period); a period with
    no samples (a telemetry gap) is NaN, so a line or fill breaks there."""
    t = np.asarray(t_s, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    if t.size == 0 or t.shape != v.shape:
        raise ValueError(f"times {t.shape} and values {v.shape}: expected equal, non-empty")
    k = _period_index(t, period_s)
    starts = np.flatnonzero(np.r_[True, np.diff(k) != 0])
    n = int(k[-1]) + 1
    t_mid_s = t[0] + (np.arange(n) + 0.5) * period_s
    out = []
    for f in ufuncs:
        r = np.full(n, np.nan)
        r[k[starts]] = f.reduceat(v, starts)
        out.append(r)
    return t_mid_s, out


def period_envelope(
    t_s: np.ndarray, values: np.ndarray, period_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_mid_s, lo, hi): the min and max of ``values`` in each period from t_s[0]
    (ascending), two numbers a period where drawing every sample fills the panel solid."""
    t_mid_s, (lo, hi) = _reduce_per_period(t_s, values, period_s, (np.minimum, np.maximum))
    return t_mid_s, lo, hi


def period_rms(
    t_s: np.ndarray, values: np.ndarray, period_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """(t_mid_s, rms): the RMS of ``values`` in each period from t_s[0], the envelope's
    companion for the error (its min and max show the worst sample, this the typical)."""
    v = np.asarray(values, dtype=np.float64)
    t_mid_s, (sq_sum,) = _reduce_per_period(t_s, v * v, period_s, (np.add,))
    _, (count,) = _reduce_per_period(t_s, np.ones_like(v), period_s, (np.add,))
    return t_mid_s, np.sqrt(sq_sum / count)


def _envelope_window(t_s: np.ndarray, period_s: float | None) -> tuple[float, str] | None:
    """(window in s, its name) the whole-record view is reduced over: the reference's
    period when the record spans many of them (a step's estimated "period" is the whole
    record), else ``ENVELOPE_WINDOW_S``; None draws every sample (a short record, or a
    window too short to hold several samples)."""
    if t_s.size < ENVELOPE_MIN_SAMPLES:
        return None
    span_s = float(t_s[-1] - t_s[0])
    if period_s is not None and span_s > 2 * ZOOM_PERIODS * period_s:
        window_s, name = period_s, "period"
    else:
        window_s, name = ENVELOPE_WINDOW_S, f"{ENVELOPE_WINDOW_S * 1e3:g} ms"
    dt_s = float(np.median(np.diff(t_s)))
    return (window_s, name) if window_s >= _ENVELOPE_MIN_WINDOW_SAMPLES * dt_s else None


def _with_breaks(t: np.ndarray, *ys: np.ndarray) -> list[np.ndarray]:
    """Insert NaN where samples are missing, so lines do not bridge telemetry gaps."""
    if t.size < 3:
        return [t, *ys]
    dt = np.diff(t)
    at = np.flatnonzero(dt > 1.5 * np.median(dt)) + 1
    if at.size == 0:
        return [t, *ys]
    return [np.insert(a.astype(np.float64), at, np.nan) for a in (t, *ys)]


def _signals(columns: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    # An offline trace (rtctl sim --save) has the true tip position x_m beside the sensor's
    # y_m; rtctl sim's metrics use x_m, so the figure does too. Telemetry has only y_m.
    measured = "x_m" if "x_m" in columns else "y_m"
    need = ["t_s", "xd_m", measured, "u_v", "v_hat_m_s"]
    missing = [c for c in need if c not in columns]
    if missing:
        raise PlotError(f"the record lacks the columns {missing} (has {sorted(columns)})")
    sig = {k: np.asarray(columns[k], dtype=np.float64) for k in need}
    sig["y_m"] = sig.pop(measured)
    sig["simulated"] = np.array(measured == "x_m")
    if "v_m_s" in columns:  # an offline trace also has the true velocity
        sig["v_m_s"] = np.asarray(columns["v_m_s"], dtype=np.float64)
    if sig["t_s"].size < 2:
        raise PlotError(f"the record has {sig['t_s'].size} samples; need at least 2")
    return sig


def _describe(traj: Any) -> str:
    if traj is None:
        return ""
    if traj.kind == "sine":
        return f"sine {traj.amplitude_um:g} um at {traj.freq_rad_s:g} rad/s"
    if traj.kind == "multisine":
        return f"multisine of {len(traj.components)} components"
    if traj.kind == "step":
        return f"step {traj.offset_um:g} -> {traj.target_um:g} um"
    return f"{traj.kind} {traj.offset_um:g} um"


@dataclass(frozen=True)
class _Labels:
    y: str  # the measured (or simulated) position
    e: str  # the tracking error
    v: str  # the reference velocity


@dataclass(frozen=True)
class _Traces:
    """One view's samples, in the panels' units."""

    t_s: np.ndarray
    xd_um: np.ndarray
    y_um: np.ndarray
    e_um: np.ndarray
    u_v: np.ndarray
    v_hat_mm_s: np.ndarray
    v_ref_mm_s: np.ndarray


def _draw_samples(axes: Any, tr: _Traces, t0_s: float, labels: _Labels) -> None:
    """Every sample as a line (a zoom, or a record short enough to show them)."""
    tm, xd, y, e, u, vh, vr = _with_breaks(
        (tr.t_s - t0_s) * 1e3, tr.xd_um, tr.y_um, tr.e_um, tr.u_v, tr.v_hat_mm_s, tr.v_ref_mm_s
    )
    a, b, c, d = axes
    a.plot(tm, xd, "--", color="tab:red", lw=1.0, label="desired $x_d$")
    a.plot(tm, y, color="tab:blue", lw=0.8, label=labels.y)
    b.plot(tm, e, color="tab:purple", lw=0.8)
    c.plot(tm, u, color="tab:green", lw=0.8)
    d.plot(tm, vr, "--", color="0.5", lw=0.8, label=labels.v)
    d.plot(tm, vh, color="tab:orange", lw=0.8, label="observer $\\hat{x}_2$")


def _fill(ax: Any, t_ms: np.ndarray, lo: np.ndarray, hi: np.ndarray, **style: Any) -> None:
    ax.fill_between(t_ms, lo, hi, where=np.isfinite(lo) & np.isfinite(hi), lw=0, **style)


def _draw_envelopes(axes: Any, tr: _Traces, t0_s: float, window_s: float, labels: _Labels) -> None:
    """Each signal's min and max per window, filled (the reference's as its two edges, so
    the measured fill shows where it departs), and the per-window RMS error."""

    def env(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t_mid_s, lo, hi = period_envelope(tr.t_s, values, window_s)
        return (t_mid_s - t0_s) * 1e3, lo, hi

    a, b, c, d = axes
    tm, lo, hi = env(tr.y_um)
    _fill(a, tm, lo, hi, color="tab:blue", alpha=0.45, label=labels.y)
    tm, lo, hi = env(tr.xd_um)
    a.plot(tm, hi, "--", color="tab:red", lw=1.0, label="desired $x_d$")
    a.plot(tm, lo, "--", color="tab:red", lw=1.0)
    tm, lo, hi = env(tr.e_um)
    _fill(b, tm, lo, hi, color="tab:purple", alpha=0.35, label="min to max")
    t_mid_s, rms = period_rms(tr.t_s, tr.e_um, window_s)
    b.plot((t_mid_s - t0_s) * 1e3, rms, color="tab:purple", lw=1.0, label="RMS")
    tm, lo, hi = env(tr.u_v)
    _fill(c, tm, lo, hi, color="tab:green", alpha=0.45)
    tm, lo, hi = env(tr.v_ref_mm_s)
    d.plot(tm, hi, "--", color="0.5", lw=0.8, label=labels.v)
    d.plot(tm, lo, "--", color="0.5", lw=0.8)
    tm, lo, hi = env(tr.v_hat_mm_s)
    _fill(d, tm, lo, hi, color="tab:orange", alpha=0.45, label="observer $\\hat{x}_2$")


def _decorate(
    axes: Any,
    name: str,
    labels: _Labels,
    amplitude_um: float | None,
    shade: _Summary | None,
    t_s: np.ndarray,
) -> None:
    """Titles, labels, legends, the error's % axis; ``shade`` (the whole-record column's
    summary) shades the window the title's figures cover."""
    t0_s = float(t_s[0])
    a, b, c, d = axes
    a.set_ylabel("tip displacement (um)")
    a.set_title(f"(a) tracking, {name}", loc="left", fontsize=10)
    a.legend(loc="upper right", fontsize=8)
    b.axhline(0.0, color="0.6", lw=0.5)
    b.set_ylabel("tracking error (um)")
    b.set_title(f"(b) tracking error {labels.e}", loc="left", fontsize=10)
    if shade is not None:
        b.axvspan(
            (shade.window_start_s - t0_s) * 1e3,
            (t_s[-1] - t0_s) * 1e3,
            color="0.9",
            zorder=0,
            label=shade.how,
        )
        b.legend(loc="upper right", fontsize=8)
    if amplitude_um is not None:
        amp = amplitude_um
        sec = b.secondary_yaxis(
            "right", functions=(lambda v, a_=amp: v / a_ * 100, lambda p, a_=amp: p * a_ / 100)
        )
        sec.set_ylabel("% of amplitude")
    c.set_ylabel("control voltage (V)")
    c.set_title("(c) control voltage", loc="left", fontsize=10)
    d.set_ylabel("velocity (mm/s)")
    d.set_title("(d) velocity estimate", loc="left", fontsize=10)
    d.legend(loc="upper right", fontsize=8)
    d.set_xlabel(f"time (ms) from t = {t0_s:.4f} s")
    for ax in axes:
        ax.grid(True, lw=0.3)


def plot_record(
    path_or_columns: str | os.PathLike[str] | Mapping[str, np.ndarray],
    out_png: str | os.PathLike[str],
    amplitude_um: float | None = None,
    *,
    meta: Mapping[str, Any] | None = None,
) -> Path:
    """Draw a record (a file from ``rtctl record`` / ``rtctl sim --save``, or its columns
    with ``meta``) to a PNG; ``amplitude_um`` overrides the amplitude errors are given
    in % of. Returns the PNG's path."""
    out = Path(out_png)
    if out.suffix.lower() != ".png":
        raise PlotError(f"{out}: the figure is written as PNG; name it *.png")
    if not out.parent.is_dir():
        raise PlotError(f"{out}: directory {out.parent} does not exist")
    columns: Mapping[str, np.ndarray]
    if isinstance(path_or_columns, str | os.PathLike):
        columns, file_meta = load_record(path_or_columns)
        meta = {**file_meta, **(meta or {})}
        source = Path(path_or_columns).name
    else:
        columns, meta, source = path_or_columns, dict(meta or {}), "record"
    figure_mod = require_optional("matplotlib.figure", "plot", "rtctl plot")
    agg = require_optional("matplotlib.backends.backend_agg", "plot", "rtctl plot")

    sig = _signals(columns)
    t, xd, y = sig["t_s"], sig["xd_m"], sig["y_m"]
    e = y - xd
    traj = _trajectory(meta)
    if traj is not None and traj.fundamental_rad_s():
        period: float | None = 2 * math.pi / traj.fundamental_rad_s()
    else:
        period = _estimated_period(t, xd)
    if amplitude_um is None and traj is not None and traj.amplitude_for_metric_um() > 0:
        amplitude_um = traj.amplitude_for_metric_um()
    if amplitude_um is None:
        half = xd[t >= t[0] + 0.5 * (t[-1] - t[0])]
        estimate = 0.5 * float(np.ptp(half)) * 1e6
        amplitude_um = estimate if estimate > 1e-3 else None
    if amplitude_um is not None and not amplitude_um > 0:
        raise PlotError(f"amplitude {amplitude_um!r} um: expected a number > 0")
    summary = _window_summary(t, e, traj, amplitude_um)

    span = float(t[-1] - t[0])
    zoom = period is not None and span > 2 * ZOOM_PERIODS * period
    fig = figure_mod.Figure(figsize=(14 if zoom else 9, 11), layout="constrained")
    agg.FigureCanvasAgg(fig)
    axes = fig.subplots(4, 2 if zoom else 1, sharex="col", squeeze=False)
    views = [(np.ones(t.size, dtype=bool), "whole record")]
    if zoom and period is not None:
        views.append((t >= t[-1] - ZOOM_PERIODS * period, f"last {ZOOM_PERIODS} periods"))
    dt = float(np.median(np.diff(t)))
    aliased = period is not None and period / dt < _MIN_SAMPLES_PER_PERIOD
    v_ref = sig.get("v_m_s")
    v_label = "true velocity"
    if v_ref is None:  # the reference's slope, unless the samples are too sparse for it
        v_ref = np.full(t.size, np.nan) if aliased else np.gradient(xd, t)
        v_label = "desired $dx_d/dt$"
    simulated = bool(sig["simulated"])
    labels = _Labels(
        y="simulated tip $x$" if simulated else "measured $y$",
        e="$x - x_d$" if simulated else "$y - x_d$",
        v=v_label,
    )
    for col, (mask, name) in enumerate(views):
        traces = _Traces(
            t_s=t[mask],
            xd_um=xd[mask] * 1e6,
            y_um=y[mask] * 1e6,
            e_um=e[mask] * 1e6,
            u_v=sig["u_v"][mask],
            v_hat_mm_s=sig["v_hat_m_s"][mask] * 1e3,
            v_ref_mm_s=v_ref[mask] * 1e3,
        )
        window = _envelope_window(traces.t_s, period) if col == 0 else None
        if window is None:
            _draw_samples(axes[:, col], traces, float(t[0]), labels)
        else:
            _draw_envelopes(axes[:, col], traces, float(t[0]), window[0], labels)
            name = f"{name} (min to max per {window[1]})"
        shade = summary if col == 0 else None
        _decorate(axes[:, col], name, labels, summary.amplitude_um, shade, t)

    pct = ""
    if summary.amplitude_um is not None:
        amp = summary.amplitude_um
        pct = f" = {summary.peak_um / amp * 100:.3g} % of {amp:.3g} um"
        rms_pct = f" ({summary.rms_um / amp * 100:.3g} %)"
    else:
        rms_pct = ""
    lines = [
        f"{source}: peak |e| {summary.peak_um * 1e3:.4g} nm{pct}, RMS "
        f"{summary.rms_um * 1e3:.4g} nm{rms_pct} over the {summary.how}",
    ]
    info = [
        s
        for s in (
            _describe(traj),
            f"{t.size} samples, " + (f"{span:.3f} s" if span >= 1 else f"{span * 1e3:.4g} ms"),
        )
        if s
    ]
    topic = meta.get("topic")
    if isinstance(topic, str):
        info.append(f"topic {topic}")
    gaps = meta.get("gaps")
    if isinstance(gaps, int) and gaps:
        info.append(f"{gaps} telemetry gaps")
    lines.append(", ".join(info))
    if aliased and period is not None:
        lines.append(
            f"only {period / dt:.1f} samples per period: the waveform is aliased, "
            "record the full-rate samples topic to see it"
        )
    fig.suptitle("\n".join(lines), fontsize=11)
    try:
        fig.savefig(out, dpi=110)
    except OSError as exc:
        raise PlotError(f"{out}: cannot write: {exc}") from None
    return out
