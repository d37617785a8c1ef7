"""Offline closed-loop simulation on the compiled kernels.

The plant may differ from the controller's model (mismatch); sensor resolution and noise,
amplifier gain error and saturation, a matched disturbance and the computation delay are
all part of the run, so the figures say what the rig would see.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import weakref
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
from rtctl.physics.metrics import Metrics, scan_trace, scanned_metrics, steady_window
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
    window: tuple[float, float, float]  # steady_window(traj, sim.seconds)
    beam: np.ndarray
    plant_m: np.ndarray
    plant_x: np.ndarray
    model_m: np.ndarray
    gains: np.ndarray
    refs: np.ndarray
    env: np.ndarray


_DEFAULT_SIM = SimConfig()  # frozen: one shared default keeps the memo hitting
_INPUTS: IdentityMemo[_KernelInputs] = IdentityMemo(size=32)


class _TracePool:
    """The last few traces simulate() handed out, so that a run can write into one that
    nothing references any more instead of into fresh memory.

    Fresh memory costs a page fault per 4 KiB on first write (a 1 s trace is 1.6 MB: ~390
    faults, ~1 ms on a VM, 25 % of the run), and malloc returns freed blocks of that size
    to the system, so each new trace is fresh. An array here is reused only when the pool
    holds the sole reference to it: a result, a view or slice of the trace (which refers to
    it as its base), a memoryview or a weak reference all keep it out. Bounded: ``size``
    arrays, each at most ``max_bytes``.
    """

    def __init__(self, size: int, max_bytes: int) -> None:
        self._size = size
        self._max_bytes = max_bytes
        self._arrays: list[np.ndarray] = []
        self._lock = threading.Lock()
        self._free_refs = 0
        self._free_refs = self._refs([np.empty(0)], 0)  # what "only the pool" counts to

    @staticmethod
    def _refs(arrays: list[np.ndarray], i: int) -> int:
        a = arrays[i]
        return sys.getrefcount(a)

    def _unreferenced(self, arrays: list[np.ndarray], i: int) -> bool:
        """Whether only the pool refers to ``arrays[i]`` (calibrated, not assumed: how
        CPython counts its own references differs between versions)."""
        return self._refs(arrays, i) <= self._free_refs and not weakref.getweakrefcount(arrays[i])

    def take(self, shape: tuple[int, int]) -> np.ndarray:
        """An unreferenced array of ``shape`` from the pool (contents unspecified), or a new
        one, remembered."""
        with self._lock:
            arrays = self._arrays
            for i in range(len(arrays)):
                if arrays[i].shape == shape and self._unreferenced(arrays, i):
                    a = arrays.pop(i)
                    arrays.append(a)  # most recently used last
                    return a
        trace = np.empty(shape)
        if trace.nbytes <= self._max_bytes:
            with self._lock:
                self._arrays.append(trace)
                if len(self._arrays) > self._size:
                    del self._arrays[0]
        return trace

    def clear(self) -> None:
        with self._lock:
            self._arrays.clear()


_TRACES = _TracePool(size=4, max_bytes=16 << 20)  # 16 MiB: 10 simulated seconds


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
    # Not zeroed (and maybe a dead run's: _TracePool): closed_loop writes every row; a run
    # it stops early (the beam diverged) has a NaN x in every row it did not write, and is
    # refused below, unseen.
    trace = _TRACES.take((inputs.n_ticks, len(TRACE_COLUMNS)))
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
    scan = scan_trace(trace, inputs.window[0])  # one pass: the finiteness check and the peaks
    if not scan[3]:
        raise SimulationError("the simulated plant diverged (non-finite position)")
    metrics = scanned_metrics(trace, traj, inputs.window, scan)
    return SimResult(trace=trace, metrics=metrics, meta=_RunMeta(cfg, traj, sim, plant))


def _kernel_inputs(
    cfg: RtctlConfig, traj: Trajectory, sim: SimConfig, plant: ModelConfig
) -> _KernelInputs:
    """closed_loop's inputs for one run, after refusing what cannot be evaluated or would
    be meaningless (in this order)."""
    window = steady_window(traj, sim.seconds)
    ref = reference_array(traj, cfg.loop.rate_hz, "trajectory")
    model = modal_model(cfg.model)
    _check_excursion(traj, model)
    plant_model = model if plant is cfg.model else modal_model(plant)
    check_substeps(plant_model, cfg.loop.dt_s, sim.substeps)
    return _KernelInputs(
        n_ticks=round(sim.seconds * cfg.loop.rate_hz),
        window=window,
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
