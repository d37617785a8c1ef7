"""The ``[identify]`` section: the sweep grid, the steady-state test, the fit's limits."""

from __future__ import annotations

from dataclasses import dataclass

from rtctl.errors import ConfigError
from rtctl.schema import choice, flag, float_list, num

__all__ = ["PAPER_AMPLITUDES_V", "PAPER_FREQS_RAD_S", "IdentifyConfig"]

PAPER_FREQS_RAD_S = (2512.0, 2580.0, 2637.0, 2680.0, 2736.0)  # section 4.2
# Nine levels (the paper's count; it gives only Figure 2's 3 V): 3 V drives the default
# beam to 60-90 um near resonance, inside the position limit and the model's valid range.
PAPER_AMPLITUDES_V = (0.2, 0.4, 0.6, 0.8, 1.0, 1.5, 2.0, 2.5, 3.0)


@dataclass(frozen=True)
class IdentifyConfig:
    """How ``rtctl identify`` sweeps and fits (PAPER.md section 4.2)."""

    freqs_rad_s: tuple[float, ...] = float_list(
        PAPER_FREQS_RAD_S,
        lo=1.0,
        hi=1e5,
        min_len=1,
        max_len=200,
        unit="rad/s",
        doc="drive frequencies",
    )
    amplitudes_v: tuple[float, ...] = float_list(
        PAPER_AMPLITUDES_V,
        lo=1e-3,
        hi=1e4,
        min_len=1,
        max_len=100,
        unit="V",
        doc="voltage amplitudes at the actuator, swept upwards at each frequency",
    )
    window_periods: int = num(
        10, integer=True, ge=2, le=1000, doc="drive periods in one steady-state window"
    )
    settle_windows: int = num(
        3, integer=True, ge=2, le=100, doc="windows in each of the three blocks that must agree"
    )
    settle_tol: float = num(
        0.002,
        gt=0,
        le=0.5,
        doc="block agreement: relative amplitude, and radians of phase (or their scatter)",
    )
    settle_timeout_s: float = num(
        3.0, unit="s", gt=0, le=600, doc="a point that has not settled by then fails"
    )
    measure_periods: int = num(
        80, integer=True, ge=4, le=100000, doc="periods averaged once settled"
    )
    blend_s: float = num(0.02, unit="s", gt=0, le=10, doc="voltage blend between points")
    remeasure_spread: float = num(
        0.005,
        gt=0,
        le=1,
        doc="a measurement whose windows scatter more (relative amplitude s.e., or rad of "
        "phase) is taken again (stalls during it), up to remeasure_times",
    )
    remeasure_times: int = num(
        3, integer=True, ge=0, le=100, doc="extra measurements of a scattered point at most"
    )
    max_response_um: float = num(
        100.0,
        unit="um",
        gt=0,
        le=5000,
        doc="a response beyond this stops the sweep (safe off); <= limits.position_limit_um",
    )
    fit_latency: bool = flag(
        True,
        doc="fit the total sensor-plus-output latency from the phase (written as "
        "[sensor] latency_samples); false: hold it at the output delay + sensor_delay_us",
    )
    sensor_delay_us: float = num(
        0.0,
        unit="us",
        ge=0,
        le=1e5,
        doc="the sensor's latency when fit_latency = false (else only a start of the scan)",
    )
    mode2: bool = flag(
        True, doc="sweep around the second mode first and fit its frequency, damping, ratio"
    )
    mode2_span: float = num(
        0.05, gt=0, le=0.5, doc="mode-2 sweep: +- this fraction around the prior's mode 2"
    )
    mode2_points: int = num(11, integer=True, ge=4, le=101, doc="mode-2 sweep: frequencies")
    mode2_amplitude_v: float = num(
        1.0, unit="V", gt=0, le=1e4, doc="mode-2 sweep: voltage (small: the beam stays linear)"
    )
    mode2_window_periods: int = num(
        40, integer=True, ge=2, le=10000, doc="mode-2 sweep: drive periods in one window"
    )
    ramp_time_constants: float = num(
        4.0,
        ge=0,
        le=100,
        doc="each new point ramps in over this many of the prior's 1/(xi wn) (at least blend_s)",
    )
    fit_k2: str = choice(
        "fit",
        ("auto", "fit", "hold"),
        doc="fit (default), hold the configured value, or auto: hold it when the data "
        "cannot tell its sign (standard error over 100 %)",
    )
    fit_gain: bool = flag(
        True,
        doc="fit the input gain b (amplifier gain x mpi), written as a scaled e31; false: "
        "hold the [actuator]'s",
    )
    max_rel_std: float = num(
        0.1, gt=0, le=10, doc="a fitted wn, xi, k1 or mu1 less certain than this fails"
    )

    def __post_init__(self) -> None:
        if len(set(self.freqs_rad_s)) != len(self.freqs_rad_s):
            raise ConfigError("identify.freqs_rad_s", "frequencies must be distinct")
        if len(set(self.amplitudes_v)) != len(self.amplitudes_v):
            raise ConfigError("identify.amplitudes_v", "amplitudes must be distinct")

    @property
    def points(self) -> int:
        return len(self.freqs_rad_s) * len(self.amplitudes_v)
