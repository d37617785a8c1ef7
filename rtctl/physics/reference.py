"""Trajectory descriptions (validated) and their kernel arrays (layout R_*).

Kinds: ``sine`` (the paper's A sin(w t) with a smooth ramp-in), ``multisine`` (up to
R_MAX_COMPONENTS sines sharing the ramp), ``waveform`` (an uploaded period of
``samples_um``, played as the periodic cubic spline through them, with the same ramp-in),
``hold`` (a constant position) and ``step`` (a C2-smooth transition from ``offset_um`` to
``target_um`` over ``ramp_s``).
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
    R_WAVE,
    R_WAVE_MAX,
    R_WAVE_N,
    R_WAVE_PERIOD,
    REF_HOLD,
    REF_SINES,
    REF_STEP,
    REF_WAVE,
)
from rtctl.schema import check_field, choice, float_list, num

__all__ = [
    "MAX_EXCURSION_UM",
    "SineComponent",
    "Trajectory",
    "VoltageWave",
    "periodic_spline_m",
    "reference_array",
    "reference_pair",
    "voltage_reference_array",
]

MAX_EXCURSION_UM = 500.0  # no trajectory may ask for more than this peak tip displacement
_MIN_SAMPLES_PER_PERIOD = 8.0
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
    r = np.zeros(R_SIZE)
    r[R_T0] = traj.start_s
    r[R_RAMP] = traj.ramp_s
    r[R_OFFSET] = traj.offset_um * 1e-6
    r[R_TARGET] = traj.target_um * 1e-6
    if traj.kind == "step":
        r[R_KIND] = REF_STEP
    elif traj.kind == "hold":
        r[R_KIND] = REF_HOLD
    elif traj.kind == "waveform":
        y = np.array(traj.samples_um) * 1e-6
        n = y.shape[0]
        r[R_KIND] = REF_WAVE
        r[R_WAVE_N] = n
        r[R_WAVE_PERIOD] = traj.period_s
        r[R_WAVE : R_WAVE + n] = y
        r[R_WAVE + R_WAVE_MAX : R_WAVE + R_WAVE_MAX + n] = periodic_spline_m(y, traj.period_s)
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
