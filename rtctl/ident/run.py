"""``rtctl identify`` end to end: sweep on a driver, fit, write the files, report.

The sweep runs the same paced loop as ``rtctl run`` (an Engine in open_loop on the
driver), so the timing, the limits and the trips are the ones the controller will have.
The points are written before the fit, also when the sweep stops early, so nothing that
was measured is lost.
"""

from __future__ import annotations

import math
import platform
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from rtctl.config import RtctlConfig
from rtctl.driver.base import Driver
from rtctl.engine.engine import Engine
from rtctl.errors import IdentificationError, RtctlError
from rtctl.ident.config import IdentifyConfig
from rtctl.ident.files import (
    fitted_model,
    sensor_latency_samples,
    write_model,
    write_points,
    write_report,
)
from rtctl.ident.fit import FitResult, fit_model, mode1_points
from rtctl.ident.sweep import MODE1, MODE2, MeasuredPoint, SweepResult, check_grid, sweep
from rtctl.ident.target import SweepTarget
from rtctl.physics.model import modal_model
from rtctl.physics.reference import Trajectory
from rtctl.protocol.codes import Mode
from rtctl.rt.realtime import RealtimeConfig
from rtctl.schema import to_dict

__all__ = [
    "PAPER_ERROR_MAX_PCT",
    "PAPER_ERROR_MEAN_PCT",
    "Identification",
    "fit_points",
    "identify",
    "identify_remote",
]

PAPER_ERROR_MEAN_PCT = 5.5  # section 4.2: the model's error inside the identified region
PAPER_ERROR_MAX_PCT = 7.0

MODEL_FILE = "model.toml"
POINTS_FILE = "points.csv"
REPORT_FILE = "report.json"


@dataclass
class Identification:
    """What an identification produced: its points, its fit, the files written."""

    points: list[MeasuredPoint]
    fit: FitResult
    files: dict[str, Path] = field(default_factory=dict)
    report: dict[str, Any] = field(default_factory=dict)
    sweep: SweepResult | None = None


Progress = Callable[[str], None]


def identify(
    cfg: RtctlConfig,
    driver: Driver,
    icfg: IdentifyConfig,
    out_dir: Path,
    realtime: RealtimeConfig | None = None,
    progress: Progress | None = None,
    plots: bool = True,
) -> Identification:
    """Sweep ``icfg``'s grid on ``driver`` (opened here if it is not), then fit."""
    say = progress or (lambda _: None)
    check_grid(cfg, icfg)
    out_dir.mkdir(parents=True, exist_ok=True)
    engine = Engine(cfg, driver, Trajectory(kind="hold"), realtime, mode=Mode.OFF.wire, armed=False)
    say(f"compiling and starting the loop on {driver.backend} ...")
    result = SweepResult(points=[])
    engine.start()
    try:
        result = sweep(engine, cfg, icfg, say, into=result)
    finally:
        try:
            engine.stop()
        finally:  # Ctrl-C or an engine error: what was measured is still written
            write_points(out_dir / POINTS_FILE, result.points)
    stats = engine.stats()
    loop = {"driver": driver.backend, "skipped_slots": stats.skipped_slots}
    return _fit_sweep(cfg, icfg, result, out_dir, say, plots, loop | {"missed": stats.missed})


def identify_remote(
    cfg: RtctlConfig,
    target: SweepTarget,
    icfg: IdentifyConfig,
    out_dir: Path,
    progress: Progress | None = None,
    plots: bool = True,
    loop_stats: Callable[[], dict[str, Any]] | None = None,
) -> Identification:
    """The same on a loop that runs elsewhere (the daemon): ``cfg`` must be the one it
    runs with (its limits, delay and model); ``loop_stats`` its timing statistics."""
    say = progress or (lambda _: None)
    check_grid(cfg, icfg)
    out_dir.mkdir(parents=True, exist_ok=True)
    before = loop_stats() if loop_stats else {}
    result = SweepResult(points=[])
    try:
        result = sweep(target, cfg, icfg, say, into=result)
    finally:
        write_points(out_dir / POINTS_FILE, result.points)
    after = loop_stats() if loop_stats else {}

    loop: dict[str, Any] = {"driver": "daemon"}
    for key in ("skipped_slots", "missed"):
        loop[key] = int(after.get(key, 0)) - int(before.get(key, 0))
    return _fit_sweep(cfg, icfg, result, out_dir, say, plots, loop)


def _fit_sweep(
    cfg: RtctlConfig,
    icfg: IdentifyConfig,
    result: SweepResult,
    out_dir: Path,
    say: Progress,
    plots: bool,
    loop: dict[str, Any],
) -> Identification:
    """Refuse a sweep that stopped early, else fit it; ``loop``: driver, skipped slots and
    missed ticks during the sweep, for the report."""
    points_path = out_dir / POINTS_FILE
    if result.stopped:
        raise IdentificationError(
            f"{result.stopped} ({len(result.points)} point(s) kept in {points_path}; "
            "`rtctl identify --fit-only` fits them)"
        )
    say(
        f"swept {len(result.points)} points in {result.elapsed_s:.1f} s "
        f"({loop['skipped_slots']} skipped slots); fitting ..."
    )
    ident = fit_points(cfg, icfg, result.points, out_dir, say, plots)
    ident.sweep = result
    ident.files["points"] = points_path
    ident.report["sweep"] = {
        "elapsed_s": result.elapsed_s,
        "notes": result.notes,
        "guard_hits": result.guard_hits,
        "phase_step_max_rad": result.phase_step_max_rad,
        **loop,
    }
    write_report(ident.files["report"], ident.report)
    return ident


def fit_points(
    cfg: RtctlConfig,
    icfg: IdentifyConfig,
    points: list[MeasuredPoint],
    out_dir: Path,
    progress: Progress | None = None,
    plots: bool = True,
) -> Identification:
    """Fit ``points`` with ``cfg.model`` as the prior; write model, report and plots."""
    say = progress or (lambda _: None)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    delay = cfg.loop.computation_delay_samples
    fit = fit_model(points, modal_model(cfg.model), icfg, cfg.loop.dt_s, delay)
    fit_s = time.perf_counter() - t0
    for note in fit.notes:
        say(note)
    model = fitted_model(cfg.model, fit, delay)
    summary = fit.summary()
    files = {"model": out_dir / MODEL_FILE, "report": out_dir / REPORT_FILE}
    write_model(files["model"], model, _header(fit, points, summary, delay))
    report: dict[str, Any] = {
        "machine": platform.node(),
        "points": len(points),
        "fit_s": fit_s,
        "iterations": fit.iterations,
        "dynamics": to_dict(model.dynamics),
        "prior_dynamics": to_dict(cfg.model.dynamics),
        "rel_std": fit.rel_std,
        "k2_held": fit.k2_held,
        "gain_ratio": fit.gain_ratio,
        "notes": fit.notes,
        "errors": summary,
        "paper_errors": {"mean_pct": PAPER_ERROR_MEAN_PCT, "max_pct": PAPER_ERROR_MAX_PCT},
        "tip_params": asdict(fit.params),
        "latency": _latency_report(fit, delay),
        "mode2": _mode2_report(fit),
        "model_file": {
            "modes": model.mode_count,
            "higher_modes": [to_dict(h) for h in model.higher_modes],
            "sensor": to_dict(model.sensor),
        },
    }
    if plots:
        files.update(_plots(points, fit, out_dir, say, report["dynamics"]))
    write_report(files["report"], report)
    return Identification(points=points, fit=fit, files=files, report=report)


def _latency_report(fit: FitResult, delay: int) -> dict[str, Any]:
    dt = fit.dt_s
    return {
        "total_us": fit.latency_s * 1e6,
        "std_us": fit.latency_std_s * 1e6,
        "total_samples": fit.latency_s / dt,
        "held": fit.latency_held,
        "output_delay_samples": delay,
        "sensor_latency_samples": sensor_latency_samples(fit, delay),
        "moving_average_values": fit.moving_average_values,
    }


# The second mode's report fields, each with its standard deviation's key in FitResult.std.
_MODE2_FIELDS = {"freq_rad_s": "w2", "damping_ratio": "xi2", "static_tip_ratio": "r2"}


def _mode2_report(fit: FitResult) -> dict[str, Any] | None:
    m = fit.mode2
    if m is None:
        return None
    values = {name: getattr(m, name) for name in _MODE2_FIELDS}
    std = {name: fit.std[key] for name, key in _MODE2_FIELDS.items()} if fit.mode2_fitted else None
    return {"fitted": fit.mode2_fitted, **values, "std": std}


def _plots(
    points: list[MeasuredPoint],
    fit: FitResult,
    out_dir: Path,
    say: Progress,
    dynamics: dict[str, float],
) -> dict[str, Path]:
    try:
        from rtctl.ident.plot import plot_identification

        # The figures draw mode 1's harmonic balance: the points with the latency, the
        # sensor's average and the higher modes' share taken out.
        # Titled with the written model's modal values, in the units rtctl identify prints.
        paths = plot_identification(mode1_points(points, fit), fit, out_dir, dynamics)
    except RtctlError as exc:  # matplotlib missing: the fit stands, say what is absent
        say(f"no plots: {exc}")
        return {}
    return {p.stem: p for p in paths}


def _header(
    fit: FitResult, points: list[MeasuredPoint], s: dict[str, float], delay: int
) -> list[str]:
    main = [p for p in points if p.mode == MODE1]
    freqs = sorted({p.freq_rad_s for p in main})
    volts = sorted({p.voltage_v for p in main})
    rel = fit.rel_std
    lat = (
        f"Latency: total {fit.latency_s * 1e6:.1f} us (+- {fit.latency_std_s * 1e6:.2g} us), "
        f"{fit.latency_s / fit.dt_s:.3f} samples; [sensor] latency_samples = "
        f"{sensor_latency_samples(fit, delay):.4g} is that less the loop's output delay "
        f"({delay} samples)."
        if not fit.latency_held
        else f"Latency held at {fit.latency_s * 1e6:.1f} us (identify.fit_latency = false)."
    )
    m2 = fit.mode2
    mode2 = (
        [
            f"Mode 2 fitted from {sum(p.mode == MODE2 for p in points)} points: "
            f"{m2.freq_rad_s:.1f} rad/s (+- {_pct(rel['w2'])}), damping "
            f"{m2.damping_ratio:.4g} (+- {_pct(rel['xi2'])}), static tip ratio "
            f"{m2.static_tip_ratio:+.4g} (+- {_pct(rel['r2'])})."
        ]
        if m2 is not None and fit.mode2_fitted
        else []
    )
    return [
        "Identified by `rtctl identify` (PAPER.md section 4.2): amplitude and phase fit.",
        f"{time.strftime('%Y-%m-%d %H:%M:%S %Z')} on {platform.node()}: {len(points)} points, "
        f"{len(freqs)} frequencies {freqs[0]:g}..{freqs[-1]:g} rad/s, {len(volts)} voltages "
        f"{volts[0]:g}..{volts[-1]:g} V.",
        f"Model error: amplitude mean {s['amplitude_error_mean_pct']:.2f} %, max "
        f"{s['amplitude_error_max_pct']:.2f} % (paper: {PAPER_ERROR_MEAN_PCT} %, "
        f"{PAPER_ERROR_MAX_PCT} %); phase max {s['phase_error_max_deg']:.2f} deg.",
        "Standard errors: "
        + ", ".join(f"{n} {_pct(rel[n])}" for n in ("wn", "xi", "k1", "mu1"))
        + (", k2 held (not identifiable)" if fit.k2_held else f", k2 {_pct(rel['k2'])}"),
        (
            f"Input gain b fitted: {fit.gain_ratio:.5g} x the prior's, carried by e31_c_m2."
            if fit.gain_ratio != 1.0
            else "The fitted damping belongs with this [actuator] (it sets the input gain b)."
        ),
        lat,
        *mode2,
    ]


def _pct(x: float) -> str:
    return f"{x * 100:.2g} %" if math.isfinite(x) else "n/a"
