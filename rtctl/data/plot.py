"""A record as a figure in the manner of the paper's Figures 9-13 (``rtctl plot``).

Four panels share the time axis: (a) desired and measured tip displacement, (b) the
tracking error in um and in % of the amplitude, (c) the control voltage, (d) the
observer's velocity estimate. For a periodic trajectory a second column zooms on the last
five periods, where the paper's figures show their steady state. The title gives the
paper's metric (peak and RMS |e| over the steady-state window, rtctl.physics.metrics) when the
record says which trajectory it tracked, else peak and RMS over its last half.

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

__all__ = ["PlotError", "plot_record"]

ZOOM_PERIODS = 5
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
    y_label = "simulated tip $x$" if simulated else "measured $y$"
    e_label = "$x - x_d$" if simulated else "$y - x_d$"
    for col, (mask, name) in enumerate(views):
        tm, xdm, ym, em, um, vh, vr = _with_breaks(
            (t[mask] - t[0]) * 1e3,
            xd[mask] * 1e6,
            y[mask] * 1e6,
            e[mask] * 1e6,
            sig["u_v"][mask],
            sig["v_hat_m_s"][mask] * 1e3,
            v_ref[mask] * 1e3,
        )
        a, b, c, d = axes[:, col]
        a.plot(tm, xdm, "--", color="tab:red", lw=1.0, label="desired $x_d$")
        a.plot(tm, ym, color="tab:blue", lw=0.8, label=y_label)
        a.set_ylabel("tip displacement (um)")
        a.set_title(f"(a) tracking, {name}", loc="left", fontsize=10)
        a.legend(loc="upper right", fontsize=8)
        b.plot(tm, em, color="tab:purple", lw=0.8)
        b.axhline(0.0, color="0.6", lw=0.5)
        b.set_ylabel("tracking error (um)")
        b.set_title(f"(b) tracking error {e_label}", loc="left", fontsize=10)
        if col == 0:
            b.axvspan(
                (summary.window_start_s - t[0]) * 1e3,
                (t[-1] - t[0]) * 1e3,
                color="0.9",
                zorder=0,
                label=summary.how,
            )
            b.legend(loc="upper right", fontsize=8)
        amp = summary.amplitude_um
        if amp is not None:
            sec = b.secondary_yaxis(
                "right", functions=(lambda v, a_=amp: v / a_ * 100, lambda p, a_=amp: p * a_ / 100)
            )
            sec.set_ylabel("% of amplitude")
        c.plot(tm, um, color="tab:green", lw=0.8)
        c.set_ylabel("control voltage (V)")
        c.set_title("(c) control voltage", loc="left", fontsize=10)
        d.plot(tm, vr, "--", color="0.5", lw=0.8, label=v_label)
        d.plot(tm, vh, color="tab:orange", lw=0.8, label="observer $\\hat{x}_2$")
        d.set_ylabel("velocity (mm/s)")
        d.set_title("(d) velocity estimate", loc="left", fontsize=10)
        d.legend(loc="upper right", fontsize=8)
        d.set_xlabel(f"time (ms) from t = {t[0]:.4f} s")
        for ax in axes[:, col]:
            ax.grid(True, lw=0.3)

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
