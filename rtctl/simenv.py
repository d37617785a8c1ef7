"""The simulated plant's surroundings: sensor, amplifier, disturbance, integration.

One record and one array layout (S_* of rtctl.kernels.layout) serve the offline closed loop
and the ``sim`` driver backend, so both put the same sensor and amplifier around the beam.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from rtctl.errors import ConfigError
from rtctl.kernels.layout import (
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
from rtctl.schema import num, text

if TYPE_CHECKING:  # the model module imports the configuration, which imports this
    from rtctl.model import ModalModel

__all__ = [
    "DisturbanceConfig",
    "PlantEnvironment",
    "SensorConfig",
    "SimDriverConfig",
    "check_substeps",
    "environment_array",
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
class PlantEnvironment:
    """What sits between the controller and the simulated plant, and how it is integrated."""

    substeps: int = num(4, integer=True, ge=1, le=1000, doc="RK4 substeps per sample")
    seed: int = num(0, integer=True, ge=0, le=2**31 - 1, doc="sensor-noise seed")
    amplifier_gain_ratio: float = num(
        1.0, gt=0, le=10, doc="actual amplifier gain / configured gain (a gain error)"
    )
    sensor: SensorConfig = field(default_factory=SensorConfig)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)


def environment_array(cfg: Any, sim: PlantEnvironment) -> np.ndarray:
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


def check_substeps(plant: ModalModel, dt_s: float, substeps: int) -> None:
    """The plant's RK4 substep must resolve its natural frequency."""
    if plant.wn_rad_s * dt_s / substeps > _MAX_SUBSTEP_RAD:
        need = math.ceil(plant.wn_rad_s * dt_s / _MAX_SUBSTEP_RAD)
        raise ConfigError(
            "sim.substeps",
            f"{substeps} RK4 substeps of {dt_s / substeps:.3g} s do not resolve wn = "
            f"{plant.wn_rad_s:g} rad/s: allowed substeps >= {need}",
        )


@dataclass(frozen=True)
class SimDriverConfig(PlantEnvironment):
    """The ``[driver.sim]`` section: the plant's surroundings and where the beam starts."""

    start_um: float = num(0.0, unit="um", ge=-500, le=500, doc="initial tip position")
    sensor_range_um: float = num(
        1000.0, unit="um", gt=0, le=1e5, doc="+- range the simulated sensor reports"
    )
    plant_file: str = text("", doc="plant TOML (model schema); empty: the controller's model")
