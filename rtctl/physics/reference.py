"""The reference descriptions as the kernels' arrays (layout R_*).

The descriptions themselves (Trajectory, SineComponent, VoltageWave: validated records) live
in rtctl.trajectory, beside the configuration that aggregates ``[trajectory]``; they are
re-exported here, where they have always been imported from.
"""

from __future__ import annotations

import math

import numpy as np

from rtctl.errors import ConfigError
from rtctl.kernels import layout

# The records, re-exported (explicitly: ``X as X``) from where they used to be defined.
from rtctl.trajectory import MAX_EXCURSION_UM as MAX_EXCURSION_UM
from rtctl.trajectory import SineComponent as SineComponent
from rtctl.trajectory import Trajectory as Trajectory
from rtctl.trajectory import VoltageWave as VoltageWave
from rtctl.trajectory import periodic_spline_m as periodic_spline_m

__all__ = ["reference_array", "reference_pair", "voltage_reference_array"]

_MIN_SAMPLES_PER_PERIOD = 8.0


def reference_array(traj: Trajectory, rate_hz: float, path: str = "") -> np.ndarray:
    """The trajectory as the float64 array reference_eval reads.

    Refuses a frequency (or a waveform period) with fewer than 8 samples per period at
    ``rate_hz``: the observer and the zero-order hold are only accurate well below the
    Nyquist frequency. ``path`` prefixes the field named in that error (``"trajectory"``
    where it came from a file).
    """
    w_max = 2.0 * math.pi * rate_hz / _MIN_SAMPLES_PER_PERIOD
    for i, comp in enumerate(traj.sines()):
        if comp.freq_rad_s > w_max:
            where = "freq_rad_s" if traj.kind == "sine" else f"components[{i}].freq_rad_s"
            where = f"{path}.{where}" if path else where
            raise ConfigError(
                where,
                f"{comp.freq_rad_s:g} rad/s is too fast for {rate_hz:g} Hz: "
                f"allowed (0, {w_max:g}] rad/s (at least 8 samples per period)",
            )
    if traj.kind == "waveform" and traj.period_s * rate_hz < _MIN_SAMPLES_PER_PERIOD:
        where = f"{path}.period_s" if path else "period_s"
        raise ConfigError(
            where,
            f"{traj.period_s:g} s is too short for {rate_hz:g} Hz: allowed "
            f"[{_MIN_SAMPLES_PER_PERIOD / rate_hz:g}, 3600] s (at least 8 samples per period)",
        )
    r = np.zeros(layout.R_SIZE)
    r[layout.R_T0] = traj.start_s
    r[layout.R_RAMP] = traj.ramp_s
    r[layout.R_OFFSET] = traj.offset_um * 1e-6
    r[layout.R_TARGET] = traj.target_um * 1e-6
    if traj.kind == "step":
        r[layout.R_KIND] = layout.REF_STEP
    elif traj.kind == "hold":
        r[layout.R_KIND] = layout.REF_HOLD
    elif traj.kind == "waveform":
        y = np.array(traj.samples_um) * 1e-6
        n = y.shape[0]
        r[layout.R_KIND] = layout.REF_WAVE
        r[layout.R_WAVE_N] = n
        r[layout.R_WAVE_PERIOD] = traj.period_s
        r[layout.R_WAVE : layout.R_WAVE + n] = y
        m = layout.R_WAVE + layout.R_WAVE_MAX  # the knots' second derivatives follow
        r[m : m + n] = periodic_spline_m(y, traj.period_s)
    else:
        r[layout.R_KIND] = layout.REF_SINES
        sines = traj.sines()
        r[layout.R_NCOMP] = len(sines)
        for i, comp in enumerate(sines):
            j = layout.R_HEADER + 3 * i
            r[j] = comp.amplitude_um * 1e-6
            r[j + 1] = comp.freq_rad_s
            r[j + 2] = comp.phase_rad
    return r


def reference_pair(ref: np.ndarray) -> np.ndarray:
    """A reference array as the (current, previous) pair the kernels take, no blend."""
    return np.stack([ref, ref])


def voltage_reference_array(wave: VoltageWave) -> np.ndarray:
    """The voltage reference in the kernels' reference layout (values in volts)."""
    r = np.zeros(layout.R_SIZE)
    r[layout.R_RAMP] = wave.ramp_s
    r[layout.R_OFFSET] = wave.offset_v
    r[layout.R_TARGET] = wave.target_v
    if wave.kind == "sine":
        r[layout.R_KIND] = layout.REF_SINES
        r[layout.R_NCOMP] = 1
        j = layout.R_HEADER
        r[j : j + 3] = (wave.amplitude_v, wave.freq_rad_s, wave.phase_rad)
    else:
        r[layout.R_KIND] = layout.REF_STEP if wave.kind == "step" else layout.REF_HOLD
    return r
