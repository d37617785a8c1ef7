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
from rtctl.kernels import layout
from rtctl.schema import num, text

if TYPE_CHECKING:  # the model module imports the configuration, which imports this
    from rtctl.physics.model import ModalModel

__all__ = [
    "DisturbanceConfig",
    "PlantEnvironment",
    "SensorConfig",
    "SimDriverConfig",
    "beam_array",
    "beam_state",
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
    amplifier_bandwidth_hz: float = num(
        0.0, unit="Hz", ge=0, le=1e7, doc="the amplifier's first-order pole (0: ideal)"
    )
    sensor: SensorConfig = field(default_factory=SensorConfig)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)


def environment_array(cfg: Any, sim: PlantEnvironment, plant: ModalModel) -> np.ndarray:
    """The sensor/amplifier/disturbance/delay settings as the closed_loop kernel reads them;
    the sensor's timing is the plant's ([sensor] of its description)."""
    env = np.zeros(layout.S_SIZE)
    env[layout.S_RESOLUTION] = sim.sensor.resolution_nm * 1e-9
    env[layout.S_NOISE] = sim.sensor.noise_nm_rms * 1e-9
    env[layout.S_GAIN_RATIO] = sim.amplifier_gain_ratio
    env[layout.S_OUT_LIMIT] = cfg.amplifier.output_limit_v
    env[layout.S_DIST_AMP] = sim.disturbance.amplitude_v
    env[layout.S_DIST_FREQ] = sim.disturbance.freq_rad_s
    env[layout.S_DIST_OFFSET] = sim.disturbance.offset_v
    env[layout.S_DELAY] = cfg.loop.computation_delay_samples
    env[layout.S_SUBSTEPS] = sim.substeps
    env[layout.S_LATENCY] = plant.sensor_latency_samples
    env[layout.S_AVERAGE] = plant.moving_average_values
    return env


def beam_state(plant: ModalModel, tip_m: float) -> np.ndarray:
    """A beam at rest with its tip at ``tip_m`` (layout B_*): mode 1 holds the offset,
    the higher modes are at rest, and the sensor's past is that position."""
    b = np.zeros(layout.B_SIZE)
    b[layout.B_X] = tip_m
    b[layout.B_RING : layout.B_RING + layout.B_RING_N] = tip_m
    b[layout.B_COUNT] = 1.0
    return b


def beam_array(plant: ModalModel, dt_s: float, sim: PlantEnvironment) -> np.ndarray:
    """The higher modes and the amplifier's pole as exact maps over one RK4 substep
    (layout X_*, read by rtctl.kernels.beam)."""
    x = np.zeros(layout.X_SIZE)
    h = dt_s / sim.substeps
    a = 2.0 * math.pi * sim.amplifier_bandwidth_hz
    if a > 0.0:
        x[layout.X_AMP_E] = math.exp(-a * h)
        x[layout.X_AMP_EH] = math.exp(-0.5 * a * h)
    modes = plant.higher_modes[: layout.X_MAX_MODES]
    x[layout.X_N] = len(modes)
    for j, mode in enumerate(modes):
        w = mode.freq_rad_s
        # State (x, v, gap, held): the input is held + gap, the gap decaying at the pole.
        aug = np.array(
            [
                [0.0, 1.0, 0.0, 0.0],
                [-(w**2), -2.0 * mode.damping_ratio * w, 1.0, 1.0],
                [0.0, 0.0, -a, 0.0],
                [0.0, 0.0, 0.0, 0.0],
            ]
        )
        aug[1, 2:] *= mode.b_tip_m_s2_per_v
        phi = expm(aug * h)
        k = layout.X_MODES + layout.X_MODE_STRIDE * j
        x[k : k + 4] = phi[:2, :2].ravel()
        x[k + 4 : k + 6] = phi[:2, 3]
        x[k + 6 : k + 8] = phi[:2, 2]
    return x


def expm(a: np.ndarray) -> np.ndarray:
    """The matrix exponential by scaling and squaring a Taylor series (small matrices)."""
    norm = float(np.max(np.sum(np.abs(a), axis=1)))
    squarings = max(0, math.ceil(math.log2(norm)) + 1) if norm > 0.5 else 0
    scaled = a / 2.0**squarings
    term = np.eye(a.shape[0])
    out = term.copy()
    for i in range(1, 20):
        term = term @ scaled / i
        out = out + term
    for _ in range(squarings):
        out = out @ out
    return out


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
