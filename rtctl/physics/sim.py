"""Offline closed-loop simulation on the compiled kernels.

The plant may differ from the controller's model (mismatch); sensor resolution and noise,
amplifier gain error and saturation, a matched disturbance and the computation delay are
all part of the run, so the figures say what the rig would see.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rtctl.config import ModelConfig, RtctlConfig
from rtctl.errors import ConfigError, SimulationError
from rtctl.kernels.closedloop import TRACE_COLUMNS, TRACE_UNITS, closed_loop
from rtctl.kernels.layout import O_SIZE
from rtctl.physics.controller import gain_array
from rtctl.physics.metrics import Metrics, steady_window, tracking_metrics
from rtctl.physics.model import ModalModel, modal_model
from rtctl.physics.reference import Trajectory, reference_array, reference_pair
from rtctl.physics.simenv import (
    DisturbanceConfig,
    PlantEnvironment,
    SensorConfig,
    beam_array,
    beam_state,
    check_substeps,
    environment_array,
)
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


@dataclass(frozen=True)
class SimConfig(PlantEnvironment):
    """How the offline simulation runs: its duration, and the plant's surroundings."""

    seconds: float = num(0.1, unit="s", gt=0, le=3600, doc="simulated duration")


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
    check_substeps(plant_model, cfg.loop.dt_s, sim.substeps)
    n = round(sim.seconds * cfg.loop.rate_hz)
    trace = np.zeros((n, len(TRACE_COLUMNS)))
    closed_loop(
        n,
        beam_state(plant_model, traj.offset_um * 1e-6),  # at rest where the reference starts
        plant_model.kernel_array(),
        beam_array(plant_model, cfg.loop.dt_s, sim),
        model.kernel_array(),
        gain_array(cfg, model),
        reference_pair(ref),
        environment_array(cfg, sim, plant_model),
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


def json_safe(value: Any) -> Any:
    """``value`` with every NaN or infinity replaced by None, so JSON output stays JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value
