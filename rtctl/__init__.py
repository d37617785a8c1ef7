"""rtctl: real-time position control of a nonlinear piezoelectric bending actuator.

The public API of the physics core; the kernels themselves live in ``rtctl.kernels``.
The names below are imported on first use (PEP 562), so ``import rtctl`` and the modules
that only talk to a running daemon (``rtctl.client``, ``rtctl status``) never load numba.
The version is declared once, in pyproject.toml, and read from the installed metadata
(``rtctl.__version__``, on first use).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# public name -> the module that defines it
_EXPORTS = {
    "ConfigError": "rtctl.errors",
    "RtctlError": "rtctl.errors",
    "SimulationError": "rtctl.errors",
    "ModelConfig": "rtctl.config",
    "RtctlConfig": "rtctl.config",
    "load_config": "rtctl.config",
    "load_model": "rtctl.config",
    "Metrics": "rtctl.metrics",
    "Mismatch": "rtctl.mismatch",
    "mismatched_plant": "rtctl.mismatch",
    "ModalModel": "rtctl.model",
    "modal_model": "rtctl.model",
    "SineComponent": "rtctl.reference",
    "Trajectory": "rtctl.reference",
    "DisturbanceConfig": "rtctl.sim",
    "SensorConfig": "rtctl.sim",
    "SimConfig": "rtctl.sim",
    "SimResult": "rtctl.sim",
    "simulate": "rtctl.sim",
}

__all__ = [
    "ConfigError",
    "DisturbanceConfig",
    "Metrics",
    "Mismatch",
    "ModalModel",
    "ModelConfig",
    "RtctlConfig",
    "RtctlError",
    "SensorConfig",
    "SimConfig",
    "SimResult",
    "SimulationError",
    "SineComponent",
    "Trajectory",
    "__version__",
    "load_config",
    "load_model",
    "mismatched_plant",
    "modal_model",
    "simulate",
]

if TYPE_CHECKING:
    __version__: str
    from rtctl.config import ModelConfig, RtctlConfig, load_config, load_model
    from rtctl.errors import ConfigError, RtctlError, SimulationError
    from rtctl.metrics import Metrics
    from rtctl.mismatch import Mismatch, mismatched_plant
    from rtctl.model import ModalModel, modal_model
    from rtctl.reference import SineComponent, Trajectory
    from rtctl.sim import DisturbanceConfig, SensorConfig, SimConfig, SimResult, simulate


def _version() -> str:
    from importlib import metadata  # 50 ms of imports: only when the version is asked for

    try:
        return metadata.version("rtctl")
    except metadata.PackageNotFoundError:  # a source tree that was never installed
        return "0+unknown"


def __getattr__(name: str) -> Any:
    if name == "__version__":
        globals()[name] = value = _version()
        return value
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'rtctl' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # once: later lookups do not come here
    return value


def __dir__() -> list[str]:
    return __all__
