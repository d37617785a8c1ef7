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
    max_response_um: float = num(
        100.0,
        unit="um",
        gt=0,
        le=5000,
        doc="a response beyond this stops the sweep (safe off); <= limits.position_limit_um",
    )
    sensor_delay_us: float = num(
        0.0,
        unit="us",
        ge=0,
        le=1e5,
        doc="known sensor and amplifier latency, removed from the measured phase",
    )
    fit_k2: str = choice(
        "auto",
        ("auto", "fit", "hold"),
        doc="auto: fit k2 when the data determines it, else hold the configured value",
    )
    fit_gain: bool = flag(
        False,
        doc="also fit the input gain b (amplifier gain x mpi); written as a scaled e31",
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
