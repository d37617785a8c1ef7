"""The reference descriptions: the ``[trajectory]`` section's records and the open-loop
voltage wave, validated (rtctl.schema); rtctl.physics.reference makes the kernels' arrays.

Kinds: ``sine`` (the paper's A sin(w t) with a smooth ramp-in), ``multisine`` (up to
R_MAX_COMPONENTS sines sharing the ramp), ``waveform`` (an uploaded period of
``samples_um``, played as the periodic cubic spline through them, with the same ramp-in),
``hold`` (a constant position) and ``step`` (a C2-smooth transition from ``offset_um`` to
``target_um`` over ``ramp_s``).

The records sit below rtctl.config, which aggregates ``[trajectory]``. A waveform's peak
check needs the spline through its samples, so ``periodic_spline_m`` lives here too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rtctl.errors import ConfigError
from rtctl.kernels.layout import R_MAX_COMPONENTS, R_WAVE_MAX
from rtctl.schema import check_field, choice, float_list, num

__all__ = [
    "MAX_EXCURSION_UM",
    "SineComponent",
    "Trajectory",
    "VoltageWave",
    "periodic_spline_m",
]

MAX_EXCURSION_UM = 500.0  # no trajectory may ask for more than this peak tip displacement
_MIN_WAVE_SAMPLES = 4
_PEAK_GRID = 32  # points per spline interval where peak_um looks for the overshoot


def periodic_spline_m(y: np.ndarray, period: float) -> np.ndarray:
    """Second derivatives M_i at the knots of the periodic cubic spline through the N
    samples ``y`` spaced h = period / N (same unit as y, per s^2).

    The continuity of the first derivative at every knot gives the cyclic tridiagonal
    system (h/6) M_{i-1} + (2h/3) M_i + (h/6) M_{i+1} = (y_{i+1} - 2 y_i + y_{i-1}) / h.
    Its matrix is circulant, so the DFT diagonalises it: eigenvalue
    2h/3 + (h/3) cos(2 pi k / N) >= h/3 > 0 (always solvable, well conditioned).
    """
    y = np.asarray(y, dtype=np.float64)
    n = y.shape[0]
    h = period / n
    rhs = (np.roll(y, -1) - 2.0 * y + np.roll(y, 1)) / h
    k = np.arange(n // 2 + 1)
    eig = 2.0 * h / 3.0 + (h / 3.0) * np.cos(2.0 * np.pi * k / n)
    return np.asarray(np.fft.irfft(np.fft.rfft(rhs) / eig, n=n), dtype=np.float64)


def _spline_extent(y: np.ndarray, period: float) -> tuple[float, float]:
    """(lowest, highest) value of the periodic spline through ``y``, bounded from outside.

    The spline is evaluated on a grid of _PEAK_GRID points per interval (spacing d); at
    an interior extremum S' = 0, so the grid misses it by at most max|S''| (d/2)^2 / 2,
    and |S''| <= max |M_i| (S'' is linear between knots). That margin is added."""
    n = y.shape[0]
    h = period / n
    m = periodic_spline_m(y, period)
    u = np.linspace(0.0, h, _PEAK_GRID + 1)[None, :]
    v = h - u
    y0, y1 = y[:, None], np.roll(y, -1)[:, None]
    m0, m1 = m[:, None], np.roll(m, -1)[:, None]
    a = y0 / h - m0 * h / 6.0
    b = y1 / h - m1 * h / 6.0
    s = (m0 * v**3 + m1 * u**3) / (6.0 * h) + a * v + b * u
    margin = float(np.max(np.abs(m))) * (h / _PEAK_GRID) ** 2 / 8.0
    return float(np.min(s)) - margin, float(np.max(s)) + margin


@dataclass(frozen=True)
class SineComponent:
    """One term A sin(w (t - start) + phase) of a multi-sine."""

    amplitude_um: float = num(20.0, unit="um", ge=0, le=MAX_EXCURSION_UM)
    freq_rad_s: float = num(2500.0, unit="rad/s", gt=0, le=1e5)
    phase_rad: float = num(0.0, unit="rad", ge=-2 * math.pi, le=2 * math.pi)


@dataclass(frozen=True)
class Trajectory:
    """A desired tip trajectory (the paper's Table 3 uses ``sine``)."""

    kind: str = choice("sine", ("sine", "multisine", "waveform", "hold", "step"))
    amplitude_um: float = num(20.0, unit="um", ge=0, le=MAX_EXCURSION_UM, doc="sine amplitude")
    freq_rad_s: float = num(2500.0, unit="rad/s", gt=0, le=1e5, doc="sine frequency")
    phase_rad: float = num(0.0, unit="rad", ge=-2 * math.pi, le=2 * math.pi)
    offset_um: float = num(
        0.0, unit="um", ge=-MAX_EXCURSION_UM, le=MAX_EXCURSION_UM, doc="hold value / step start"
    )
    target_um: float = num(0.0, unit="um", ge=-MAX_EXCURSION_UM, le=MAX_EXCURSION_UM)
    ramp_s: float = num(
        0.01, unit="s", gt=0, le=3600, doc="sine/waveform ramp-in, or the step's transition time"
    )
    start_s: float = num(0.0, unit="s", ge=0, le=1e9, doc="when the motion begins")
    components: tuple[SineComponent, ...] = ()
    samples_um: tuple[float, ...] = float_list(
        (),
        lo=-MAX_EXCURSION_UM,
        hi=MAX_EXCURSION_UM,
        min_len=_MIN_WAVE_SAMPLES,
        max_len=R_WAVE_MAX,
        unit="um",
        doc="waveform: one period, equally spaced, relative to offset_um",
    )
    period_s: float = num(2 * math.pi / 2500.0, unit="s", gt=0, le=3600, doc="waveform period")

    def __post_init__(self) -> None:
        if self.kind == "waveform":
            if len(self.samples_um) == 0:
                raise ConfigError(
                    "samples_um",
                    f"a waveform needs {_MIN_WAVE_SAMPLES} to {R_WAVE_MAX} samples, got none",
                )
            # build() checked them already; a record constructed directly is checked here.
            samples = check_field(Trajectory, "samples_um", self.samples_um)
            object.__setattr__(self, "samples_um", samples)
        elif self.samples_um:
            raise ConfigError("samples_um", f"only a waveform takes samples_um, not {self.kind!r}")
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

    def wave_extent_um(self) -> tuple[float, float]:
        """(lowest, highest) the waveform's spline reaches relative to offset_um, um, with
        the spline's overshoot between samples (bounded from outside); (0, 0) otherwise."""
        if self.kind != "waveform":
            return 0.0, 0.0
        return _spline_extent(np.array(self.samples_um), self.period_s)

    def peak_um(self) -> float:
        """Largest |xd| the trajectory can reach, um."""
        if self.kind == "step":
            return max(abs(self.offset_um), abs(self.target_um))
        if self.kind == "waveform":
            lo, hi = self.wave_extent_um()
            return abs(self.offset_um) + max(abs(lo), abs(hi))
        return abs(self.offset_um) + sum(c.amplitude_um for c in self.sines())

    def peak_field(self) -> str:
        """The field most responsible for the peak excursion (for error messages)."""
        if self.kind == "step":
            return "target_um" if abs(self.target_um) >= abs(self.offset_um) else "offset_um"
        if self.kind == "hold" or abs(self.offset_um) >= self.peak_um() - abs(self.offset_um):
            return "offset_um"
        return {"sine": "amplitude_um", "waveform": "samples_um"}.get(self.kind, "components")

    def fundamental_rad_s(self) -> float | None:
        """The slowest sine's frequency, or the waveform's 2 pi / period (sets the
        steady-state window); None for hold and step."""
        if self.kind == "waveform":
            return 2.0 * math.pi / self.period_s
        sines = self.sines()
        return min(c.freq_rad_s for c in sines) if sines else None

    def amplitude_for_metric_um(self) -> float:
        """The amplitude tracking errors are normalised by (PAPER.md point 9): a
        waveform's is half its samples' peak-to-peak."""
        if self.kind == "step":
            return abs(self.target_um - self.offset_um)
        if self.kind == "waveform":
            return (max(self.samples_um) - min(self.samples_um)) / 2.0
        return sum(c.amplitude_um for c in self.sines())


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
