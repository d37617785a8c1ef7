"""Trajectory descriptions (validated) and their kernel arrays (layout R_*).

Kinds: ``sine`` (the paper's A sin(w t) with a smooth ramp-in), ``multisine`` (up to
R_MAX_COMPONENTS sines sharing the ramp), ``hold`` (a constant position) and ``step`` (a
C2-smooth transition from ``offset_um`` to ``target_um`` over ``ramp_s``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rtctl.errors import ConfigError
from rtctl.kernels.layout import (
    R_HEADER,
    R_KIND,
    R_MAX_COMPONENTS,
    R_NCOMP,
    R_OFFSET,
    R_RAMP,
    R_SIZE,
    R_T0,
    R_TARGET,
    REF_HOLD,
    REF_SINES,
    REF_STEP,
)
from rtctl.schema import choice, num

__all__ = [
    "MAX_EXCURSION_UM",
    "SineComponent",
    "Trajectory",
    "VoltageWave",
    "reference_array",
    "reference_pair",
    "voltage_reference_array",
]

MAX_EXCURSION_UM = 500.0  # no trajectory may ask for more than this peak tip displacement
_MIN_SAMPLES_PER_PERIOD = 8.0


@dataclass(frozen=True)
class SineComponent:
    """One term A sin(w (t - start) + phase) of a multi-sine."""

    amplitude_um: float = num(20.0, unit="um", ge=0, le=MAX_EXCURSION_UM)
    freq_rad_s: float = num(2500.0, unit="rad/s", gt=0, le=1e5)
    phase_rad: float = num(0.0, unit="rad", ge=-2 * math.pi, le=2 * math.pi)


@dataclass(frozen=True)
class Trajectory:
    """A desired tip trajectory (the paper's Table 3 uses ``sine``)."""

    kind: str = choice("sine", ("sine", "multisine", "hold", "step"))
    amplitude_um: float = num(20.0, unit="um", ge=0, le=MAX_EXCURSION_UM, doc="sine amplitude")
    freq_rad_s: float = num(2500.0, unit="rad/s", gt=0, le=1e5, doc="sine frequency")
    phase_rad: float = num(0.0, unit="rad", ge=-2 * math.pi, le=2 * math.pi)
    offset_um: float = num(
        0.0, unit="um", ge=-MAX_EXCURSION_UM, le=MAX_EXCURSION_UM, doc="hold value / step start"
    )
    target_um: float = num(0.0, unit="um", ge=-MAX_EXCURSION_UM, le=MAX_EXCURSION_UM)
    ramp_s: float = num(
        0.01, unit="s", gt=0, le=3600, doc="sine ramp-in, or the step's transition time"
    )
    start_s: float = num(0.0, unit="s", ge=0, le=1e9, doc="when the motion begins")
    components: tuple[SineComponent, ...] = ()

    def __post_init__(self) -> None:
        if self.kind == "multisine":
            if not 1 <= len(self.components) <= R_MAX_COMPONENTS:
                raise ConfigError(
                    "components",
                    f"a multisine needs 1 to {R_MAX_COMPONENTS} components, "
                    f"got {len(self.components)}",
                )
        elif self.components:
            raise ConfigError("components", f"only a multisine takes components, not {self.kind!r}")
        if self.peak_um() > MAX_EXCURSION_UM:
            raise ConfigError(
                self.peak_field(),
                f"peak excursion {self.peak_um():g} um exceeds the allowed {MAX_EXCURSION_UM:g} um",
            )

    def sines(self) -> tuple[SineComponent, ...]:
        """The sine terms this trajectory plays (empty for hold and step)."""
        if self.kind == "sine":
            return (SineComponent(self.amplitude_um, self.freq_rad_s, self.phase_rad),)
        return self.components if self.kind == "multisine" else ()

    def peak_um(self) -> float:
        """Largest |xd| the trajectory can reach, um."""
        if self.kind == "step":
            return max(abs(self.offset_um), abs(self.target_um))
        return abs(self.offset_um) + sum(c.amplitude_um for c in self.sines())

    def peak_field(self) -> str:
        """The field most responsible for the peak excursion (for error messages)."""
        if self.kind == "step":
            return "target_um" if abs(self.target_um) >= abs(self.offset_um) else "offset_um"
        if self.kind == "hold" or abs(self.offset_um) >= self.peak_um() - abs(self.offset_um):
            return "offset_um"
        return "amplitude_um" if self.kind == "sine" else "components"

    def fundamental_rad_s(self) -> float | None:
        """The slowest sine's frequency (sets the steady-state window), None if no sine."""
        sines = self.sines()
        return min(c.freq_rad_s for c in sines) if sines else None

    def amplitude_for_metric_um(self) -> float:
        """The amplitude tracking errors are normalised by (PAPER.md point 9)."""
        if self.kind == "step":
            return abs(self.target_um - self.offset_um)
        return sum(c.amplitude_um for c in self.sines())


def reference_array(traj: Trajectory, rate_hz: float, path: str = "") -> np.ndarray:
    """The trajectory as the float64 array reference_eval reads.

    Refuses a frequency with fewer than 8 samples per period at ``rate_hz``: the observer
    and the zero-order hold are only accurate well below the Nyquist frequency. ``path``
    prefixes the field named in that error (``"trajectory"`` where it came from a file).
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
    r = np.zeros(R_SIZE)
    r[R_T0] = traj.start_s
    r[R_RAMP] = traj.ramp_s
    r[R_OFFSET] = traj.offset_um * 1e-6
    r[R_TARGET] = traj.target_um * 1e-6
    if traj.kind == "step":
        r[R_KIND] = REF_STEP
    elif traj.kind == "hold":
        r[R_KIND] = REF_HOLD
    else:
        r[R_KIND] = REF_SINES
        sines = traj.sines()
        r[R_NCOMP] = len(sines)
        for i, comp in enumerate(sines):
            j = R_HEADER + 3 * i
            r[j] = comp.amplitude_um * 1e-6
            r[j + 1] = comp.freq_rad_s
            r[j + 2] = comp.phase_rad
    return r


def reference_pair(ref: np.ndarray) -> np.ndarray:
    """A reference array as the (current, previous) pair the kernels take, no blend."""
    return np.stack([ref, ref])


@dataclass(frozen=True)
class VoltageWave:
    """An open-loop voltage reference (mode open_loop), in actuator volts."""

    kind: str = choice("hold", ("sine", "hold", "step"))
    amplitude_v: float = num(0.0, unit="V", ge=0, le=1e4)
    freq_rad_s: float = num(2500.0, unit="rad/s", gt=0, le=1e5)
    phase_rad: float = num(0.0, unit="rad", ge=-2 * math.pi, le=2 * math.pi)
    offset_v: float = num(0.0, unit="V", ge=-1e4, le=1e4, doc="hold value / step start")
    target_v: float = num(0.0, unit="V", ge=-1e4, le=1e4, doc="step end")
    ramp_s: float = num(0.01, unit="s", gt=0, le=3600, doc="sine ramp-in / step transition")

    def peak_v(self) -> float:
        if self.kind == "step":
            return max(abs(self.offset_v), abs(self.target_v))
        return abs(self.offset_v) + (self.amplitude_v if self.kind == "sine" else 0.0)


def voltage_reference_array(wave: VoltageWave) -> np.ndarray:
    """The voltage reference in the kernels' reference layout (values in volts)."""
    r = np.zeros(R_SIZE)
    r[R_RAMP] = wave.ramp_s
    r[R_OFFSET] = wave.offset_v
    r[R_TARGET] = wave.target_v
    if wave.kind == "sine":
        r[R_KIND] = REF_SINES
        r[R_NCOMP] = 1
        r[R_HEADER : R_HEADER + 3] = (wave.amplitude_v, wave.freq_rad_s, wave.phase_rad)
    else:
        r[R_KIND] = REF_STEP if wave.kind == "step" else REF_HOLD
    return r
