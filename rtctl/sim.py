"""Offline closed-loop simulation on the compiled kernels, and its tracking metrics.

The plant may differ from the controller's model (mismatch); sensor resolution and noise,
amplifier gain error and saturation, a matched disturbance and the computation delay are
all part of the run, so the figures say what the rig would see.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rtctl.config import ModelConfig, RtctlConfig
from rtctl.controller import gain_array
from rtctl.errors import SimulationError
from rtctl.kernels.closedloop import (
    S_DELAY,
    S_DIST_AMP,
    S_DIST_FREQ,
    S_DIST_OFFSET,
    S_GAIN_RATIO,
    S_NOISE,
    S_OUT_LIMIT,
    S_RESOLUTION,
    S_SIZE,
    S_SUBSTEPS,
    TRACE_COLUMNS,
    closed_loop,
)
from rtctl.kernels.layout import O_SIZE
from rtctl.model import modal_model
from rtctl.reference import Trajectory, reference_array
from rtctl.schema import num, to_dict

__all__ = [
    "DisturbanceConfig",
    "Metrics",
    "SensorConfig",
    "SimConfig",
    "SimResult",
    "simulate",
    "steady_window",
    "tracking_metrics",
]

MIN_STEADY_PERIODS = 10  # PAPER.md point 9
MAX_STEADY_PERIODS = 40
SETTLE_S = 0.005  # after the ramp, before the window may start


@dataclass(frozen=True)
class SensorConfig:
    """The position sensor as the controller sees it (optoNCDT 2300: 10 nm resolution)."""

    resolution_nm: float = num(10.0, unit="nm", ge=0, le=1e5, doc="quantum; 0 for none")
    noise_nm_rms: float = num(0.0, unit="nm", ge=0, le=1e5, doc="white noise, standard deviation")


@dataclass(frozen=True)
class DisturbanceConfig:
    """A matched disturbance, in volts equivalent at the plant input: offset + A sin(w t)."""

    amplitude_v: float = num(0.0, unit="V", ge=0, le=1e3)
    freq_rad_s: float = num(1000.0, unit="rad/s", gt=0, le=1e6)
    offset_v: float = num(0.0, unit="V", ge=-1e3, le=1e3)


@dataclass(frozen=True)
class SimConfig:
    """How the offline simulation runs and what sits between controller and plant."""

    seconds: float = num(0.1, unit="s", gt=0, le=3600, doc="simulated duration")
    substeps: int = num(4, integer=True, ge=1, le=1000, doc="RK4 substeps per sample")
    seed: int = num(0, integer=True, ge=0, le=2**31 - 1, doc="sensor-noise seed")
    amplifier_gain_ratio: float = num(
        1.0, gt=0, le=10, doc="actual amplifier gain / configured gain (a gain error)"
    )
    sensor: SensorConfig = field(default_factory=SensorConfig)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)


@dataclass(frozen=True)
class Metrics:
    """Steady-state figures of a run; errors in % of the trajectory amplitude."""

    peak_error_pct: float
    rms_error_pct: float
    peak_velocity_error_pct: float  # peak |x' - x2_hat| / peak |x'|
    rms_velocity_error_pct: float
    peak_voltage_v: float  # whole run
    peak_voltage_steady_v: float
    max_step_v: float  # largest |u_k - u_k-1| in the window (chattering shows here)
    window_start_s: float
    window_end_s: float
    window_periods: float

    def as_dict(self) -> dict[str, float]:
        return dict(self.__dict__)


@dataclass
class SimResult:
    """A finished run: the trace (TRACE_COLUMNS) and its metrics."""

    trace: np.ndarray
    metrics: Metrics
    meta: dict[str, Any]

    def column(self, name: str) -> np.ndarray:
        return self.trace[:, TRACE_COLUMNS.index(name)]

    def save(self, path: str | Path) -> None:
        """Write the trace as .npz, one array per column plus the run's metadata as JSON."""
        meta = dict(self.meta, metrics=self.metrics.as_dict(), columns=list(TRACE_COLUMNS))
        arrays: dict[str, Any] = {name: self.column(name) for name in TRACE_COLUMNS}
        arrays["meta_json"] = np.array(json.dumps(meta))
        np.savez_compressed(Path(path), **arrays)


def steady_window(traj: Trajectory, seconds: float) -> tuple[float, float, float]:
    """(start, end, periods) of the steady-state window: after ramp and settling, the last
    up to 40 periods, at least 10 (PAPER.md point 9)."""
    earliest = traj.start_s + traj.ramp_s + SETTLE_S
    w = traj.fundamental_rad_s()
    if w is None:
        if seconds - earliest < 1e-3:
            raise SimulationError(
                f"seconds: {seconds:g} s leaves no steady state; "
                f"need at least {earliest + 1e-3:g} s"
            )
        return earliest, seconds, 0.0
    period = 2 * math.pi / w
    start = max(earliest, seconds - MAX_STEADY_PERIODS * period)
    periods = (seconds - start) / period
    if periods < MIN_STEADY_PERIODS:
        need = earliest + MIN_STEADY_PERIODS * period
        raise SimulationError(
            f"seconds: {seconds:g} s holds only {max(periods, 0.0):.1f} steady-state periods "
            f"after the ramp; need at least {MIN_STEADY_PERIODS}: use seconds >= {need:.4g}"
        )
    return start, seconds, periods


def tracking_metrics(trace: np.ndarray, traj: Trajectory, seconds: float) -> Metrics:
    """The metrics of PAPER.md point 9 over the steady-state window of a trace."""
    start, end, periods = steady_window(traj, seconds)
    col = TRACE_COLUMNS.index
    t = trace[:, col("t_s")]
    win = t >= start
    err = trace[win, col("x_m")] - trace[win, col("xd_m")]
    amp_m = traj.amplitude_for_metric_um() * 1e-6
    scale = 100.0 / amp_m if amp_m > 0 else math.nan
    v = trace[win, col("v_m_s")]
    dv = v - trace[win, col("v_hat_m_s")]
    v_peak = float(np.max(np.abs(v))) if v.size else 0.0
    u = trace[:, col("u_v")]
    u_win = u[win]
    return Metrics(
        peak_error_pct=float(np.max(np.abs(err))) * scale,
        rms_error_pct=float(np.sqrt(np.mean(err**2))) * scale,
        peak_velocity_error_pct=100.0 * float(np.max(np.abs(dv))) / v_peak if v_peak else math.nan,
        rms_velocity_error_pct=100.0 * float(np.sqrt(np.mean(dv**2))) / v_peak
        if v_peak
        else math.nan,
        peak_voltage_v=float(np.max(np.abs(u))),
        peak_voltage_steady_v=float(np.max(np.abs(u_win))),
        max_step_v=float(np.max(np.abs(np.diff(u_win)))) if u_win.size > 1 else 0.0,
        window_start_s=start,
        window_end_s=end,
        window_periods=periods,
    )


def environment_array(cfg: RtctlConfig, sim: SimConfig) -> np.ndarray:
    """The sensor/amplifier/disturbance/delay settings as the closed_loop kernel reads them."""
    env = np.zeros(S_SIZE)
    env[S_RESOLUTION] = sim.sensor.resolution_nm * 1e-9
    env[S_NOISE] = sim.sensor.noise_nm_rms * 1e-9
    env[S_GAIN_RATIO] = sim.amplifier_gain_ratio
    env[S_OUT_LIMIT] = cfg.amplifier.output_limit_v
    env[S_DIST_AMP] = sim.disturbance.amplitude_v
    env[S_DIST_FREQ] = sim.disturbance.freq_rad_s
    env[S_DIST_OFFSET] = sim.disturbance.offset_v
    env[S_DELAY] = cfg.loop.computation_delay_samples
    env[S_SUBSTEPS] = sim.substeps
    return env


def simulate(
    cfg: RtctlConfig,
    traj: Trajectory,
    sim: SimConfig | None = None,
    plant: ModelConfig | None = None,
) -> SimResult:
    """Run the closed loop unpaced; ``plant`` defaults to the controller's own model."""
    sim = sim or SimConfig()
    plant = plant or cfg.model
    steady_window(traj, sim.seconds)  # refuse an unevaluable run before computing it
    ref = reference_array(traj, cfg.loop.rate_hz, "trajectory")
    model = modal_model(cfg.model)
    plant_model = modal_model(plant)
    n = round(sim.seconds * cfg.loop.rate_hz)
    trace = np.zeros((n, len(TRACE_COLUMNS)))
    state = np.array([traj.offset_um * 1e-6, 0.0])  # at rest where the reference starts
    closed_loop(
        n,
        state,
        plant_model.kernel_array(),
        model.kernel_array(),
        gain_array(cfg, model),
        ref,
        environment_array(cfg, sim),
        np.zeros(O_SIZE),
        sim.seed,
        trace,
    )
    meta = {
        "config": to_dict(cfg),
        "trajectory": to_dict(traj),
        "sim": to_dict(sim),
        "plant": to_dict(plant),
        "units": {
            "t_s": "s",
            "x_m": "m",
            "v_m_s": "m/s",
            "y_m": "m",
            "xd_m": "m",
            "v_hat_m_s": "m/s",
            "u_v": "V",
            "s_m_s": "m/s",
            "applied_v": "V",
        },
    }
    return SimResult(trace=trace, metrics=tracking_metrics(trace, traj, sim.seconds), meta=meta)
