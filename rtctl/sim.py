"""Offline closed-loop simulation on the compiled kernels.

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
from rtctl.errors import ConfigError, SimulationError
from rtctl.kernels.closedloop import TRACE_COLUMNS, TRACE_UNITS, closed_loop
from rtctl.kernels.layout import (
    O_SIZE,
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
)
from rtctl.metrics import Metrics, steady_window, tracking_metrics
from rtctl.model import ModalModel, modal_model
from rtctl.reference import Trajectory, reference_array
from rtctl.schema import num, to_dict

__all__ = [
    "DisturbanceConfig",
    "SensorConfig",
    "SimConfig",
    "SimResult",
    "environment_array",
    "json_safe",
    "simulate",
]

_MAX_SUBSTEP_RAD = 0.5  # wn * (dt / substeps): RK4 is accurate and stable well below 2.8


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
        arrays["meta_json"] = np.array(json.dumps(json_safe(meta), allow_nan=False))
        np.savez_compressed(Path(path), **arrays)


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
    # Refuse what cannot be evaluated or would be meaningless before computing anything.
    steady_window(traj, sim.seconds)
    ref = reference_array(traj, cfg.loop.rate_hz, "trajectory")
    model = modal_model(cfg.model)
    _check_excursion(traj, model)
    plant_model = modal_model(plant)
    _check_substeps(plant_model, cfg.loop.dt_s, sim.substeps)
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
    if not np.all(np.isfinite(trace[:, TRACE_COLUMNS.index("x_m")])):
        raise SimulationError("the simulated plant diverged (non-finite position)")
    meta = {
        "config": to_dict(cfg),
        "trajectory": to_dict(traj),
        "sim": to_dict(sim),
        "plant": to_dict(plant),
        "units": dict(TRACE_UNITS),
    }
    return SimResult(trace=trace, metrics=tracking_metrics(trace, traj, sim.seconds), meta=meta)


def _check_excursion(traj: Trajectory, model: ModalModel) -> None:
    """The trajectory must stay where the controller's model means something."""
    limit_um = model.valid_excursion_um
    if traj.peak_um() > limit_um:
        raise ConfigError(
            f"trajectory.{traj.peak_field()}",
            f"peak excursion {traj.peak_um():g} um is outside the model's valid range: allowed "
            f"up to {limit_um:.4g} um (80 % of {model.fold_tip_um:.4g} um, where the model's "
            "tangent stiffness wn^2 + 3 k1 x^2 + 5 k2 x^4 vanishes)",
        )


def _check_substeps(plant: ModalModel, dt_s: float, substeps: int) -> None:
    """The plant's RK4 substep must resolve its natural frequency."""
    if plant.wn_rad_s * dt_s / substeps > _MAX_SUBSTEP_RAD:
        need = math.ceil(plant.wn_rad_s * dt_s / _MAX_SUBSTEP_RAD)
        raise ConfigError(
            "sim.substeps",
            f"{substeps} RK4 substeps of {dt_s / substeps:.3g} s do not resolve wn = "
            f"{plant.wn_rad_s:g} rad/s: allowed substeps >= {need}",
        )


def json_safe(value: Any) -> Any:
    """``value`` with every NaN or infinity replaced by None, so JSON output stays JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value
