"""rtctl: real-time position control of a nonlinear piezoelectric bending actuator.

The public API of the physics core; the kernels themselves live in ``rtctl.kernels``.
"""

from rtctl.config import ModelConfig, RtctlConfig, load_config, load_model
from rtctl.errors import ConfigError, RtctlError, SimulationError
from rtctl.metrics import Metrics
from rtctl.mismatch import Mismatch, mismatched_plant
from rtctl.model import ModalModel, modal_model
from rtctl.reference import SineComponent, Trajectory
from rtctl.sim import DisturbanceConfig, SensorConfig, SimConfig, SimResult, simulate

__version__ = "0.1.0"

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
