"""rtctl: real-time position control of a nonlinear piezoelectric bending actuator.

The package is layered; a layer imports only from the layers below it (checked by
``make lint``: the import-linter contracts in pyproject.toml)::

    rtctl.cli        the command line (the only layer, with service, that knows drivers/)
    rtctl.service    rtctl serve: daemon, command and telemetry servers, sd_notify
    rtctl.ident      identification: sweeps through the paced loop, fits, model files
    rtctl.data       records and figures
    rtctl.engine     the paced loop as a thread: Engine, parameter blocks, shm, stats
    rtctl.physics    model, references, gains, offline simulation, metrics, margins
    rtctl.config     the configuration records (on rtctl.schema) and their loading
    rtctl.driver | rtctl.protocol | rtctl.rt | rtctl.trajectory
                     the driver contract and registry | wire codes, codec, endpoints,
                     telemetry frames | SCHED_FIFO, memory locking, affinity |
                     the [trajectory] records (references, waveforms)
    rtctl.kernels    the numba kernels: the tick, the paced loop in steps, the plant, libc

beside ``rtctl.errors`` (the one exception tree), ``rtctl.schema`` and ``rtctl.closing``
(the ``with`` protocol) at the bottom and ``rtctl.client`` (the command client) on
``rtctl.protocol``. Backends (``drivers``, or any
package's ``rtctl.drivers`` entry points) implement ``rtctl.driver`` from outside.

The names below, the physics core's public API and the daemon's client API (``Client``,
``Subscriber``: docs/api.md), are imported on first use (PEP 562), so
``import rtctl`` and the modules that only talk to a running daemon (``rtctl.client``,
``rtctl status``) never load numba. The version is declared once, in pyproject.toml, and
read from the installed metadata (``rtctl.__version__``, on first use).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# public name -> the module that defines it
_EXPORTS = {
    "Client": "rtctl.client",
    "Mode": "rtctl.protocol.codes",
    "Subscriber": "rtctl.protocol.telemetry",  # numpy: loaded on first use only
    "TelemetryBatch": "rtctl.protocol.telemetry",
    "CommandError": "rtctl.errors",
    "ServiceUnavailableError": "rtctl.errors",
    "TelemetryError": "rtctl.errors",
    "ConfigError": "rtctl.errors",
    "RtctlError": "rtctl.errors",
    "SimulationError": "rtctl.errors",
    "ModelConfig": "rtctl.config",
    "RtctlConfig": "rtctl.config",
    "load_config": "rtctl.config",
    "load_model": "rtctl.config",
    "Metrics": "rtctl.physics.metrics",
    "Mismatch": "rtctl.physics.mismatch",
    "mismatched_plant": "rtctl.physics.mismatch",
    "ModalModel": "rtctl.physics.model",
    "modal_model": "rtctl.physics.model",
    "SineComponent": "rtctl.physics.reference",
    "Trajectory": "rtctl.physics.reference",
    "DisturbanceConfig": "rtctl.physics.sim",
    "SensorConfig": "rtctl.physics.sim",
    "SimConfig": "rtctl.physics.sim",
    "SimResult": "rtctl.physics.sim",
    "simulate": "rtctl.physics.sim",
}

__all__ = [
    "Client",
    "CommandError",
    "ConfigError",
    "DisturbanceConfig",
    "Metrics",
    "Mismatch",
    "ModalModel",
    "Mode",
    "ModelConfig",
    "RtctlConfig",
    "RtctlError",
    "SensorConfig",
    "ServiceUnavailableError",
    "SimConfig",
    "SimResult",
    "SimulationError",
    "SineComponent",
    "Subscriber",
    "TelemetryBatch",
    "TelemetryError",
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
    from rtctl.client import Client
    from rtctl.config import ModelConfig, RtctlConfig, load_config, load_model
    from rtctl.errors import (
        CommandError,
        ConfigError,
        RtctlError,
        ServiceUnavailableError,
        SimulationError,
        TelemetryError,
    )
    from rtctl.physics.metrics import Metrics
    from rtctl.physics.mismatch import Mismatch, mismatched_plant
    from rtctl.physics.model import ModalModel, modal_model
    from rtctl.physics.reference import SineComponent, Trajectory
    from rtctl.physics.sim import DisturbanceConfig, SensorConfig, SimConfig, SimResult, simulate
    from rtctl.protocol.codes import Mode
    from rtctl.protocol.telemetry import Subscriber, TelemetryBatch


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
