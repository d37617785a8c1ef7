"""What sits between a controller and the simulated beam: sensor and amplifier.

Shared by the offline closed loop and the simulated driver backend, so the unpaced study
and the paced daemon on ``sim`` see the same sensor and the same amplifier.
"""

from __future__ import annotations

import math

import numpy as np

from rtctl.kernels.jit import inline_kernel

__all__ = ["amplifier_target", "disturbance", "plant_volts", "quantize", "sensor_sample"]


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
def amplifier_target(commanded_v: float, gain_ratio: float, output_limit_v: float) -> float:
    """The amplifier's output for a commanded voltage: its actual gain, then its swing."""
    volts = commanded_v * gain_ratio
    if volts > output_limit_v:
        return output_limit_v
    if volts < -output_limit_v:
        return -output_limit_v
    return volts


@inline_kernel
def disturbance(amp_v: float, freq_rad_s: float, offset_v: float, t_s: float) -> float:
    """The matched disturbance at time ``t_s``, in volts at the plant's input."""
    return offset_v + amp_v * math.sin(freq_rad_s * t_s)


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
    return amplifier_target(commanded_v, gain_ratio, output_limit_v) + disturbance(
        dist_amp_v, dist_freq_rad_s, dist_offset_v, t_mid_s
    )
