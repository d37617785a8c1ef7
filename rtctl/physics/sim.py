"""Offline closed-loop simulation on the compiled kernels.

The plant may differ from the controller's model (mismatch); sensor resolution and noise,
amplifier gain error and saturation, a matched disturbance and the computation delay are
all part of the run, so the figures say what the rig would see.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rtctl.config import ModelConfig, RtctlConfig
from rtctl.errors import ConfigError, SimulationError
from rtctl.kernels.closedloop import TRACE_COLUMNS, TRACE_UNITS, closed_loop
from rtctl.kernels.layout import O_SIZE
from rtctl.physics.controller import gain_array
from rtctl.physics.memo import IdentityMemo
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


class SimResult:
    """A finished run: the trace (TRACE_COLUMNS), its metrics and its metadata.

    ``meta`` may be given as a zero-argument callable: it is then called on first access
    (simulate() passes one, so a run whose metadata nobody reads does not build it), and
    every result gets its own dict.
    """

    def __init__(
        self,
        trace: np.ndarray,
        metrics: Metrics,
        meta: dict[str, Any] | Callable[[], dict[str, Any]],
    ) -> None:
        self.trace = trace
        self.metrics = metrics
        self._meta = meta

    @property
    def meta(self) -> dict[str, Any]:
        if not isinstance(self._meta, dict):
            self._meta = self._meta()
        return self._meta

    @meta.setter
    def meta(self, value: dict[str, Any]) -> None:
        self._meta = value

    def __repr__(self) -> str:
        return f"SimResult(trace={self.trace!r}, metrics={self.metrics!r}, meta={self.meta!r})"

    def column(self, name: str) -> np.ndarray:
        return self.trace[:, TRACE_COLUMNS.index(name)]

    def save(self, path: str | Path) -> None:
        """Write the trace as .npz, one array per column plus the run's metadata as JSON."""
        meta = dict(self.meta, metrics=self.metrics.as_dict(), columns=list(TRACE_COLUMNS))
        arrays: dict[str, Any] = {name: self.column(name) for name in TRACE_COLUMNS}
        arrays["meta_json"] = np.array(json.dumps(json_safe(meta), allow_nan=False))
        np.savez_compressed(Path(path), **arrays)


@dataclass(frozen=True)
class _RunMeta:
    """A run's metadata, built when first read (a picklable callable, not a closure)."""

    cfg: RtctlConfig
    traj: Trajectory
    sim: SimConfig
    plant: ModelConfig

    def __call__(self) -> dict[str, Any]:
        return {
            "config": to_dict(self.cfg),
            "trajectory": to_dict(self.traj),
            "sim": to_dict(self.sim),
            "plant": to_dict(self.plant),
            "units": dict(TRACE_UNITS),
        }


@dataclass(frozen=True)
class _KernelInputs:
    """Everything closed_loop reads that depends only on the (frozen) inputs of a run.

    Shared between the runs of one memo entry: the arrays go to closed_loop only, which
    never writes them (tests/test_sim_overhead.py checks it), and are never handed out.
    They stay writeable because numba types a read-only array differently (a new
    compilation of the whole loop). ``beam`` is a template: each run gets a copy.
    """

    n_ticks: int
    beam: np.ndarray
    plant_m: np.ndarray
    plant_x: np.ndarray
    model_m: np.ndarray
    gains: np.ndarray
    refs: np.ndarray
    env: np.ndarray


_DEFAULT_SIM = SimConfig()  # frozen: one shared default keeps the memo hitting
_INPUTS: IdentityMemo[_KernelInputs] = IdentityMemo(size=32)


def simulate(
    cfg: RtctlConfig,
    traj: Trajectory,
    sim: SimConfig | None = None,
    plant: ModelConfig | None = None,
) -> SimResult:
    """Run the closed loop unpaced; ``plant`` defaults to the controller's own model."""
    sim = sim or _DEFAULT_SIM
    plant = plant or cfg.model
    inputs = _INPUTS.get((cfg, traj, sim, plant), lambda: _kernel_inputs(cfg, traj, sim, plant))
    trace = np.zeros((inputs.n_ticks, len(TRACE_COLUMNS)))
    closed_loop(
        inputs.n_ticks,
        inputs.beam.copy(),
        inputs.plant_m,
        inputs.plant_x,
        inputs.model_m,
        inputs.gains,
        inputs.refs,
        inputs.env,
        np.zeros(O_SIZE),
        sim.seed,
        trace,
    )
    if not np.all(np.isfinite(trace[:, TRACE_COLUMNS.index("x_m")])):
        raise SimulationError("the simulated plant diverged (non-finite position)")
    metrics = tracking_metrics(trace, traj, sim.seconds)
    return SimResult(trace=trace, metrics=metrics, meta=_RunMeta(cfg, traj, sim, plant))


def _kernel_inputs(
    cfg: RtctlConfig, traj: Trajectory, sim: SimConfig, plant: ModelConfig
) -> _KernelInputs:
    """closed_loop's inputs for one run, after refusing what cannot be evaluated or would
    be meaningless (in this order)."""
    steady_window(traj, sim.seconds)
    ref = reference_array(traj, cfg.loop.rate_hz, "trajectory")
    model = modal_model(cfg.model)
    _check_excursion(traj, model)
    plant_model = model if plant is cfg.model else modal_model(plant)
    check_substeps(plant_model, cfg.loop.dt_s, sim.substeps)
    return _KernelInputs(
        n_ticks=round(sim.seconds * cfg.loop.rate_hz),
        beam=beam_state(plant_model, traj.offset_um * 1e-6),  # at rest where the reference starts
        plant_m=plant_model.kernel_array(),
        plant_x=beam_array(plant_model, cfg.loop.dt_s, sim),
        model_m=model.kernel_array(),
        gains=gain_array(cfg, model),
        refs=reference_pair(ref),
        env=environment_array(cfg, sim, plant_model),
    )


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
