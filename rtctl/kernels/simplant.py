"""What sits between a controller and the simulated beam: sensor and amplifier.

Shared by the offline closed loop and the simulated driver backend, so the unpaced study
and the paced daemon on ``sim`` see the same sensor and the same amplifier.
"""

from __future__ import annotations

import math

import numpy as np

from rtctl.kernels.jit import inline_kernel

__all__ = ["plant_volts", "quantize", "sensor_sample"]


@inline_kernel
def quantize(x: float, quantum: float) -> float:
    """Round to the sensor's resolution (no-op for quantum 0)."""
    if quantum <= 0.0:
        return x
    return quantum * math.floor(x / quantum + 0.5)


@inline_kernel
def sensor_sample(x: float, noise_std_m: float, quantum_m: float) -> float:
    """The position the sensor reports for a true tip position ``x`` (m)."""
    y = x
    if noise_std_m > 0.0:
        y += noise_std_m * np.random.standard_normal()
    return quantize(y, quantum_m)


@inline_kernel
def plant_volts(
    commanded_v: float,
    gain_ratio: float,
    output_limit_v: float,
    dist_amp_v: float,
    dist_freq_rad_s: float,
    dist_offset_v: float,
    t_mid_s: float,
) -> float:
    """The voltage the beam gets: the amplifier's actual gain and saturation applied to
    the commanded voltage, plus the matched disturbance at mid-interval ``t_mid_s``."""
    volts = commanded_v * gain_ratio
    if volts > output_limit_v:
        volts = output_limit_v
    elif volts < -output_limit_v:
        volts = -output_limit_v
    return volts + dist_offset_v + dist_amp_v * math.sin(dist_freq_rad_s * t_mid_s)
