"""rtctl's configuration: frozen, validated records with the paper's values as defaults.

Every field names its unit (in the name, or in ``unit=`` where the unit is awkward to spell,
such as the modal nonlinear coefficients). Files are TOML; see ``examples/rtctl.toml`` and
``rtctl config-schema`` for the full reference.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rtctl.errors import ConfigError
from rtctl.protocol.codes import MODE_NAMES
from rtctl.rt.realtime import RealtimeConfig
from rtctl.schema import build, choice, count, flag, float_list, num, sections, text
from rtctl.trajectory import Trajectory

__all__ = [
    "NO_TIMING_TRIPS",
    "PAPER_AMPLITUDES_V",
    "PAPER_FREQS_RAD_S",
    "Actuator",
    "AmplifierConfig",
    "ControllerConfig",
    "DriverConfig",
    "Dynamics",
    "HigherMode",
    "IdentifyConfig",
    "LimitsConfig",
    "LoopConfig",
    "ModelConfig",
    "RealBeamGains",
    "RealtimeConfig",
    "RtctlConfig",
    "SensorTiming",
    "ServiceConfig",
    "load_config",
    "load_model",
    "load_toml",
]


# [loop] overrides under which timing never trips the loop (misses and lateness are still
# counted and reported): for tests and benchmarks on a shared VM, never for a rig.
NO_TIMING_TRIPS: Mapping[str, Any] = {
    "trip_consecutive_misses": 0,
    "max_miss_fraction": 1.0,
    "max_late_fraction": 1.0,
}


@dataclass(frozen=True)
class Actuator:
    """Geometry and materials of the bimorph (the paper's Table 1, part T226-H4-203X)."""

    length_mm: float = num(24.53, unit="mm", gt=0, le=1000, doc="free length l")
    width_mm: float = num(6.4, unit="mm", gt=0, le=1000, doc="width Y")
    piezo_thickness_mm: float = num(0.265, unit="mm", gt=0, le=10, doc="one PZT layer, tp")
    shim_thickness_mm: float = num(0.140, unit="mm", gt=0, le=10, doc="brass shim, tb")
    piezo_density_kg_m3: float = num(7500.0, unit="kg/m^3", gt=0, le=30000)
    shim_density_kg_m3: float = num(9000.0, unit="kg/m^3", gt=0, le=30000)
    piezo_modulus_gpa: float = num(51.51, unit="GPa", gt=0, le=1000, doc="c11E")
    shim_modulus_gpa: float = num(105.0, unit="GPa", gt=0, le=1000, doc="cb")
    e31_c_m2: float = num(13.11, unit="C/m^2", gt=0, le=100, doc="piezoelectric constant")
    eps33_nf_m: float = num(25.5, unit="nF/m", gt=0, le=1e4, doc="permittivity (reported only)")


@dataclass(frozen=True)
class Dynamics:
    """The single-mode equation (21) in the mass-normalised modal coordinate q (m*kg^0.5).

    Signs follow PAPER.md: softening k1 < 0, mu1 > 0 (damping grows with amplitude), and
    k2 > 0 so that the quintic keeps the potential bounded at large amplitude (the paper
    does not give its sign; it adds well under 1 % of stiffness in the range used).
    """

    natural_freq_rad_s: float = num(
        2637.0, unit="rad/s", gt=0, le=1e6, doc="measured first natural frequency wn"
    )
    damping_ratio: float = num(
        0.01, gt=0, lt=1, doc="linear damping ratio xi (not given by the paper: assumed Q=50)"
    )
    k1_modal: float = num(-6.94e17, unit="1/(s^2 m^2 kg)", ge=-1e22, le=1e22, doc="cubic stiffness")
    k2_modal: float = num(
        1.443e28, unit="1/(s^2 m^4 kg^2)", ge=-1e33, le=1e33, doc="quintic stiffness"
    )
    mu1_modal: float = num(
        6.28e13, unit="1/(s m^2 kg)", ge=0, le=1e18, doc="amplitude-dependent damping"
    )


@dataclass(frozen=True)
class HigherMode:
    """One linear bending mode above the first (``[[higher_modes]]``), in tip terms.

    ``static_tip_ratio`` is the mode's static tip deflection per volt relative to mode 1's,
    signed: for this beam mode 2 gives +0.088 and mode 3 +0.019 (docs/plant.md derives them).
    """

    freq_rad_s: float = num(16526.0, unit="rad/s", gt=0, le=1e7, doc="natural frequency")
    damping_ratio: float = num(0.01, gt=0, lt=1, doc="modal damping ratio")
    static_tip_ratio: float = num(
        0.088, ge=-10, le=10, doc="static tip deflection per volt relative to mode 1's, signed"
    )


MOVING_AVERAGE_VALUES = (1, 2, 4, 8, 16, 32, 64, 128)  # the ILD2300's moving-average settings


@dataclass(frozen=True)
class SensorTiming:
    """When the position sensor's value was taken (``[sensor]`` of a plant description).

    The value reported at sample k is the mean of the tip over the ``moving_average_values``
    measuring cycles ending at (k - latency_samples) dt: the optoNCDT 2300 reports each value
    about two cycles after it was taken, and averages over 1-128 values (its
    AVERAGE_TYPE MOVING setting, powers of two). A controller model compensates what it
    declares here (docs/controller.md).
    """

    latency_samples: float = num(
        0.0, unit="samples", ge=0, le=8, doc="age of a value when reported (fractional allowed)"
    )
    moving_average_values: int = count(
        1, ge=1, le=128, doc="moving average over this many values (1, 2, 4..128)"
    )

    def __post_init__(self) -> None:
        if self.moving_average_values not in MOVING_AVERAGE_VALUES:
            raise ConfigError(
                "moving_average_values",
                f"{self.moving_average_values}: allowed "
                + ", ".join(map(str, MOVING_AVERAGE_VALUES)),
            )

    @property
    def total_latency_samples(self) -> float:
        """The value's mean age: the latency plus the moving average's (N - 1)/2."""
        return self.latency_samples + 0.5 * (self.moving_average_values - 1)


MAX_MODES = 5


@dataclass(frozen=True)
class ModelConfig:
    """A plant description: what the controller believes, or what the simulator is.

    The plant has ``modes`` bending modes: mode 1 is the paper's nonlinear single-mode
    equation (21); modes 2.. are linear, taken from ``[[higher_modes]]`` in order where
    given and otherwise derived from the clamped-free beam of ``[actuator]``. Listing more
    higher modes than ``modes - 1`` raises ``modes`` to match.
    """

    actuator: Actuator = field(default_factory=Actuator)
    dynamics: Dynamics = field(default_factory=Dynamics)
    modes: int = count(1, ge=1, le=MAX_MODES, doc="bending modes in the plant")
    higher_modes: tuple[HigherMode, ...] = ()
    sensor: SensorTiming = field(default_factory=SensorTiming)

    def __post_init__(self) -> None:
        if len(self.higher_modes) > MAX_MODES - 1:
            raise ConfigError(
                "higher_modes", f"{len(self.higher_modes)} given: allowed at most {MAX_MODES - 1}"
            )

    @property
    def mode_count(self) -> int:
        """How many modes the plant has: ``modes``, or more if [[higher_modes]] lists more."""
        return max(self.modes, 1 + len(self.higher_modes))


@dataclass(frozen=True)
class RealBeamGains:
    """Gains of the real_beam design (``[controller.real_beam]``, docs/controller.md):
    the slower loop that keeps its crossover below mode 2, the integral term of its sliding
    surface and the online stiffness identification. K is the controller's
    ``switching_gain_mm_s2``; the defaults give K/Phi = 5,000 1/s."""

    observer_gain_rad_s: float = num(5000.0, unit="rad/s", gt=0, le=1e6, doc="h of eq. (38)")
    lambda_rad_s: float = num(2000.0, unit="rad/s", gt=0, le=1e5, doc="sliding surface slope")
    boundary_layer_mm_s: float = num(
        15.0, unit="mm/s (tip)", gt=0, le=1e6, doc="Phi: width of the saturation in s"
    )
    integral_gain_per_s2: float = num(
        8e6, unit="1/s^2", ge=0, le=1e9, doc="integral term of the sliding surface (0: none)"
    )
    stiffness_time_constant_s: float = num(
        0.01, unit="s", ge=0, le=10, doc="online stiffness identification's time constant (0: off)"
    )
    stiffness_bound: float = num(
        0.15, ge=0, le=0.5, doc="largest stiffness correction, fraction of wn^2"
    )
    identification_damping: float = num(
        0.3, gt=0, le=2, doc="damping ratio of the identification observer"
    )
    sensitivity_time_constant_s: float = num(
        0.001, unit="s", gt=0, le=1, doc="averaging of the identification's sensitivity power"
    )
    identification_start_s: float = num(
        0.01, unit="s", ge=0, le=10, doc="the stiffness adapts from this long after a (re)start"
    )
    resonant_gain_per_s: float = num(
        1e5,
        unit="1/s",
        ge=0,
        le=1e6,
        doc="k_r of the resonant term at the reference's fundamental (0: none; ~40 ms at 1e5)",
    )


DESIGNS = ("auto", "single_mode", "real_beam")


@dataclass(frozen=True)
class ControllerConfig:
    """Gains of the boundary-layer sliding-mode law (31) and the observer (38)-(39).

    The state is the tip displacement. K and Phi are in tip millimetres so that the paper's
    K = 75,000 (Table 2) reads as printed (PAPER.md point 5). lambda and Phi are not given
    by the paper. The paper's observer gain h = 2,800 rad/s is about the tracking frequency
    itself, which lets a 3 % error in wn through as a 4-7 % tracking error; the defaults
    raise h to 10,000 rad/s and lambda to 8,000 rad/s (h dt = 0.5, lambda dt = 0.4) and set
    K/Phi = 20,000 1/s (K dt/Phi = 1). docs/controller.md gives the analysis and
    bench/tracking.py the figures; examples/paper-gains.toml holds the paper's set.
    """

    lambda_rad_s: float = num(8000.0, unit="rad/s", gt=0, le=1e5, doc="sliding surface slope")
    switching_gain_mm_s2: float = num(
        75000.0, unit="mm/s^2 (tip)", gt=0, le=1e9, doc="K of eq. (31)"
    )
    boundary_layer_mm_s: float = num(
        3.75, unit="mm/s (tip)", gt=0, le=1e6, doc="Phi: width of the saturation in s"
    )
    observer_gain_rad_s: float = num(10000.0, unit="rad/s", gt=0, le=1e6, doc="h of eq. (38)")
    b_min_ratio: float = num(
        1.0, gt=0, le=1, doc="lower bound of the input gain b as a fraction of the model's"
    )
    b_max_ratio: float = num(
        1.0, ge=1, le=100, doc="upper bound of b as a multiple of the model's; b_hat=sqrt(min*max)"
    )
    design: str = choice(
        "auto", DESIGNS, doc="auto: real_beam when the model has 2 or more modes, else single_mode"
    )
    real_beam: RealBeamGains = field(default_factory=RealBeamGains)

    def design_for(self, model: ModelConfig) -> str:
        """The design in use with this model: ``design``, or for auto the model's choice."""
        if self.design != "auto":
            return self.design
        return "real_beam" if model.mode_count >= 2 else "single_mode"

    def law_gains(self, model: ModelConfig) -> tuple[float, float, float]:
        """(lambda rad/s, Phi mm/s, h rad/s) of the design in use."""
        if self.design_for(model) == "real_beam":
            rb = self.real_beam
            return rb.lambda_rad_s, rb.boundary_layer_mm_s, rb.observer_gain_rad_s
        return self.lambda_rad_s, self.boundary_layer_mm_s, self.observer_gain_rad_s


@dataclass(frozen=True)
class LimitsConfig:
    """Limits on the actuator voltage (the amplifier's output, i.e. the plant's input)."""

    voltage_min_v: float = num(-90.0, unit="V", ge=-1e4, le=0)
    voltage_max_v: float = num(90.0, unit="V", ge=0, le=1e4)
    slew_v_per_s: float = num(
        4e5, unit="V/s", gt=0, le=1e9, doc="largest voltage change rate (20 V per 50 us sample)"
    )
    position_limit_um: float = num(
        130.0, unit="um", gt=0, le=5000, doc="the paced loop trips beyond |tip position|"
    )

    def __post_init__(self) -> None:
        if self.voltage_max_v <= self.voltage_min_v:
            raise ConfigError("voltage_max_v", "must be greater than voltage_min_v")


@dataclass(frozen=True)
class AmplifierConfig:
    """The linear piezo amplifier between the DAQ output and the actuator (EPA-104-230)."""

    gain_v_per_v: float = num(20.0, unit="V/V", gt=0, le=1e4, doc="voltage gain (unverified)")
    input_min_v: float = num(-10.0, unit="V", ge=-100, le=0)
    input_max_v: float = num(10.0, unit="V", ge=0, le=100)
    output_limit_v: float = num(200.0, unit="V", gt=0, le=1e4, doc="+- output swing")


@dataclass(frozen=True)
class LoopConfig:
    """The control loop's timing."""

    rate_hz: float = num(20000.0, unit="Hz", ge=100, le=200000, doc="sample rate")
    computation_delay_samples: int = count(
        0, le=3, doc="output delay: the new voltage applies this many samples later (0: at once)"
    )
    spin_margin_us: float = num(
        20.0, unit="us", ge=0, le=1000, doc="sleep until this long before a deadline, then spin"
    )
    # 10 ms: long enough that a shared VM's 7.5 ms stalls do not end a run, short enough
    # that a loop which has stopped controlling is caught; the position limit guards the
    # beam meanwhile (held voltage: at most ~2x its static deflection, Q = 50 ringing).
    trip_consecutive_misses: int = count(
        200, le=10**9, doc="trip after this many missed slots in a row (0: never)"
    )
    miss_window_s: float = num(1.0, unit="s", gt=0, le=3600, doc="miss-rate window")
    max_miss_fraction: float = num(
        0.05,
        ge=0,
        le=1,
        doc="trip when more than this fraction of a window's ticks miss (1: never)",
    )
    sensor_fault_ticks: int = count(
        1, ge=1, le=10**6, doc="trip after this many consecutive sensor faults"
    )
    # The guards of docs/safety.md: what the samples alone cannot show.
    frozen_min_ticks: int = count(
        3, le=10**6, doc="a still sample trips after at least this many ticks (0: never)"
    )
    frozen_band_um: float = num(
        0.01, unit="um", ge=0, le=100, doc="a sample within this of its run's first counts as still"
    )
    frozen_motion_um: float = num(
        2.0,
        unit="um",
        gt=0,
        le=1000,
        doc="a still sample trips once the model says the beam moved this far",
    )
    innovation_limit_um: float = num(
        20.0,
        unit="um",
        ge=0,
        le=5000,
        doc="trip when a sample leaves the one-step prediction by more (0: never)",
    )
    late_recover_s: float = num(
        0.001, unit="s", ge=0, le=1, doc="after a late tick, the feedback comes back over this long"
    )
    late_window_s: float = num(
        0.02, unit="s", gt=0, le=60, doc="time constant of the missed-slot density"
    )
    max_late_fraction: float = num(
        0.6, ge=0, le=1, doc="trip when the missed-slot density exceeds this (1: never)"
    )
    burst_event_slots: int = count(
        20, le=10**9, doc="a run of this many missed slots is an overrun_burst event (0: none)"
    )
    telemetry_ring_rows: int = count(
        65536, ge=16, le=2**24, doc="telemetry ring capacity (a power of two)"
    )

    def __post_init__(self) -> None:
        if self.frozen_motion_um <= 2.0 * self.frozen_band_um:
            raise ConfigError(
                "frozen_motion_um",
                f"{self.frozen_motion_um:g} um: must exceed twice frozen_band_um "
                f"({2.0 * self.frozen_band_um:g} um), or a healthy sample could look frozen",
            )

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class ServiceConfig:
    """The daemon's channels and start-up state (docs/protocol.md)."""

    command_endpoint: str = text("", doc="empty: ipc://<runtime dir>/cmd.sock")
    telemetry_endpoint: str = text("", doc="empty: ipc://<runtime dir>/telemetry.sock")
    curve_secret_key_file: str = text("", doc="server key pair (needed for non-loopback TCP)")
    curve_clients_dir: str = text("", doc="public keys of allowed clients (non-loopback TCP)")
    max_message_bytes: int = count(
        1 << 20, ge=1024, le=1 << 26, doc="larger commands get 'too_large'"
    )
    decimation: int = count(20, ge=1, le=100000, doc="every n-th tick, decimated")
    stats_hz: float = num(4.0, unit="Hz", gt=0, le=100, doc="stats messages per second")
    start_mode: str = choice("off", MODE_NAMES, doc="mode at start")
    start_armed: bool = flag(False, doc="arm at start (else: an explicit arm command)")
    shutdown_timeout_s: float = num(
        2.0, unit="s", gt=0, le=60, doc="SIGTERM: longest wait for the output to reach safe"
    )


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
    window_periods: int = count(10, ge=2, le=1000, doc="drive periods in one steady-state window")
    settle_windows: int = count(
        3, ge=2, le=100, doc="windows in each of the three blocks that must agree"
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
    measure_periods: int = count(80, ge=4, le=100000, doc="periods averaged once settled")
    blend_s: float = num(0.02, unit="s", gt=0, le=10, doc="voltage blend between points")
    remeasure_spread: float = num(
        0.005,
        gt=0,
        le=1,
        doc="a measurement whose windows scatter more (relative amplitude s.e., or rad of "
        "phase) is taken again (stalls during it), up to remeasure_times",
    )
    remeasure_times: int = count(3, le=100, doc="extra measurements of a scattered point at most")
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
    mode2_points: int = count(11, ge=4, le=101, doc="mode-2 sweep: frequencies")
    mode2_amplitude_v: float = num(
        1.0, unit="V", gt=0, le=1e4, doc="mode-2 sweep: voltage (small: the beam stays linear)"
    )
    mode2_window_periods: int = count(
        40, ge=2, le=10000, doc="mode-2 sweep: drive periods in one window"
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


def _backend_section_type(name: str, path: str) -> type:
    from rtctl.driver.registry import backend_config_type

    return backend_config_type(name, path or "driver")


def _backend_section_types() -> list[tuple[str, type]]:
    from rtctl.driver.registry import backend_class, backend_names

    found = ((name, backend_class(name).config_type) for name in backend_names())
    return [(name, cls) for name, cls in found if cls is not None]


@dataclass(frozen=True)
class DriverConfig:
    """The ``[driver]`` section: which backend, and each backend's own ``[driver.<name>]``
    table, validated by the record type that backend declares (rtctl.driver: no core
    module names a backend)."""

    backend: str = text("sim", max_len=64, doc="a registered backend (rtctl run --driver)")
    tables: tuple[tuple[str, Any], ...] = sections(
        _backend_section_type, _backend_section_types, what="backend"
    )

    def options(self, backend: str | None = None) -> Any:
        """The ``[driver.<backend>]`` record (default: the chosen backend's); its defaults
        when the file has no such table."""
        name = backend or self.backend
        for table, record in self.tables:
            if table == name:
                return record
        return build(_backend_section_type(name, "driver"), {}, f"driver.{name}")


@dataclass(frozen=True)
class RtctlConfig:
    """The whole controller configuration (the daemon's and the offline simulation's)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    amplifier: AmplifierConfig = field(default_factory=AmplifierConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    service: ServiceConfig = field(default_factory=ServiceConfig)
    driver: DriverConfig = field(default_factory=DriverConfig)
    trajectory: Trajectory = field(default_factory=Trajectory)
    identify: IdentifyConfig = field(default_factory=IdentifyConfig)

    def __post_init__(self) -> None:
        amp = self.amplifier
        lo = max(amp.gain_v_per_v * amp.input_min_v, -amp.output_limit_v)
        hi = min(amp.gain_v_per_v * amp.input_max_v, amp.output_limit_v)
        if self.limits.voltage_min_v < lo:
            raise ConfigError(
                "limits.voltage_min_v",
                f"{self.limits.voltage_min_v:g} V is beyond what the amplifier can produce: "
                f"allowed [{lo:g}, 0] V",
            )
        if self.limits.voltage_max_v > hi:
            raise ConfigError(
                "limits.voltage_max_v",
                f"{self.limits.voltage_max_v:g} V is beyond what the amplifier can produce: "
                f"allowed [0, {hi:g}] V",
            )
        dt = self.loop.dt_s
        c = self.controller
        if self.loop.spin_margin_us * 1e-6 >= dt:
            raise ConfigError(
                "loop.spin_margin_us",
                f"{self.loop.spin_margin_us:g} us would spin through the whole "
                f"{dt * 1e6:g} us period: allowed [0, {dt * 1e6:g}) us",
            )
        wn = self.model.dynamics.natural_freq_rad_s
        if wn * dt > 0.5:
            raise ConfigError(
                "loop.rate_hz",
                f"{self.loop.rate_hz:g} Hz cannot control a {wn:g} rad/s resonance: "
                f"allowed rate_hz >= {2.0 * wn:g} (wn*dt <= 0.5)",
            )
        # Discrete-time stability: each continuous rate must stay well below the sample rate.
        lam, phi, h = c.law_gains(self.model)
        prefix = (
            "controller.real_beam." if c.design_for(self.model) == "real_beam" else "controller."
        )
        for name, rate in (
            (prefix + "lambda_rad_s", lam),
            (prefix + "observer_gain_rad_s", h),
        ):
            if rate * dt > 0.5:
                raise ConfigError(
                    name,
                    f"{rate:g} rad/s is too fast for {self.loop.rate_hz:g} Hz: "
                    f"allowed (0, {0.5 / dt:g}] rad/s (rate*dt <= 0.5)",
                )
        from rtctl.driver.registry import check_backend_config

        check_backend_config(self)  # the backend's own checks (e.g. the DAQ's ranges)
        # Inside the layer s decays by (1 - (b/b_hat) K dt/Phi) per sample, and b/b_hat can
        # reach beta = sqrt(b_max/b_min) (the paper's eq. (32)).
        beta = math.sqrt(c.b_max_ratio / c.b_min_ratio)
        layer_rate = beta * c.switching_gain_mm_s2 / phi
        if layer_rate * dt > 1.0:
            raise ConfigError(
                prefix + "boundary_layer_mm_s",
                f"beta*K/Phi = {layer_rate:g} 1/s would chatter at {self.loop.rate_hz:g} Hz "
                f"(beta = {beta:g} from b_min_ratio, b_max_ratio): allowed Phi >= "
                f"{beta * c.switching_gain_mm_s2 * dt:g} mm/s (beta*K*dt/Phi <= 1)",
            )


def load_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a syntax error becomes a ConfigError naming the file."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(str(p), "file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(p), f"not valid TOML: {exc}") from None


def load_model(source: str | Path | Mapping[str, Any] | None = None) -> ModelConfig:
    """A plant description from a TOML file (sections [actuator], [dynamics]) or a mapping."""
    data = load_toml(source) if isinstance(source, str | Path) else source
    return build(ModelConfig, data)


def load_config(source: str | Path | Mapping[str, Any] | None = None) -> RtctlConfig:
    """The controller configuration from a TOML file or a mapping; defaults where absent."""
    data = load_toml(source) if isinstance(source, str | Path) else source
    return build(RtctlConfig, data)
