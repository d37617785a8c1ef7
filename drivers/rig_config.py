"""The ``[driver.rig]`` section: DAQ card, laser, and the checks that need the whole config.

Everything the rig cannot do is refused here, when the configuration is loaded, before a
device is opened: an output range or channel the board lacks, voltage limits beyond what
DAC, bias and amplifier can produce, a position limit the laser cannot see, an I/O mode
that does not match the controller's delay compensation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from drivers.advantech import AREFS, BOARDS, board_profile, check_ai, check_ao, format_range
from rtctl.errors import ConfigError
from rtctl.schema import choice, flag, float_list, num, text

__all__ = [
    "RigDaqConfig",
    "RigDriverConfig",
    "RigLaserConfig",
    "actuator_range_v",
    "check_rig_config",
]


@dataclass(frozen=True)
class RigDaqConfig:
    """The PCI-1710/1716 card: which outputs and inputs, at which ranges."""

    device: str = text("/dev/comedi0", doc="comedi device file")
    library: str = text("", doc="comedilib file; empty: libcomedi.so.0 (an emulator's path)")
    board: str = choice("pci1710", tuple(BOARDS), doc="the board the device must be")
    io: str = choice(
        "single",
        ("single", "split"),
        doc="single: one comedi_do_insnlist per tick (write last tick's voltage, read the "
        "position; needs loop.computation_delay_samples = 1); split: read, then write",
    )
    ao_channel: int = num(0, integer=True, ge=0, le=31, doc="AO channel to the amplifier")
    ao_range_v: tuple[float, ...] = float_list(
        (0.0, 10.0), lo=-10, hi=10, min_len=2, max_len=2, unit="V", doc="[min, max] DAC range"
    )
    ao_bias_v: float = num(
        5.0,
        unit="V",
        ge=-10,
        le=10,
        doc="amplifier input = DAC output - bias (a unipolar DAC on a bipolar amplifier)",
    )
    ai_channel: int = num(0, integer=True, ge=0, le=63, doc="AI channel of the laser (analog)")
    ai_range_v: tuple[float, ...] = float_list(
        (0.0, 10.0), lo=-10, hi=10, min_len=2, max_len=2, unit="V", doc="[min, max] AI range"
    )
    ai_aref: str = choice("ground", AREFS, doc="AI reference")
    ai_samples: int = num(1, integer=True, ge=1, le=16, doc="conversions averaged per tick")
    acquisition: str = choice(
        "auto",
        ("auto", "hardware", "software"),
        doc="analog laser: hardware = the card's pacer converts one scan a loop period (a "
        "comedi command, needs the card's IRQ); software = an instruction per tick; auto: "
        "hardware if the AI offers commands (SDF_CMD_READ), else software",
    )
    scan_margin_us: float = num(
        20.0,
        unit="us",
        ge=0,
        le=10000,
        doc="hardware timing: each slot starts this long after its scan's conversion "
        "(the conversion, the interrupt and the copy into the buffer must fit)",
    )
    scan_wait_us: float = num(
        10.0,
        unit="us",
        ge=0,
        le=10000,
        doc="hardware timing: a read that finds no new scan spins this long for it, then "
        "reports no data",
    )


@dataclass(frozen=True)
class RigLaserConfig:
    """The optoNCDT 2300: where its distance comes from and how it maps to the tip."""

    source: str = choice(
        "analog", ("analog", "ethernet", "rs422"), doc="DAQ analog input, Ethernet or RS422"
    )
    measuring_range_mm: float = num(2.0, unit="mm", gt=0, le=1000, doc="sensor model's range")
    zero_mm: float = num(1.0, unit="mm", ge=0, le=1000, doc="distance with the tip at 0")
    sign: int = num(1, integer=True, ge=-1, le=1, doc="+1 or -1: tip direction vs distance")
    analog_v_min: float = num(0.0, unit="V", ge=-10, le=10, doc="output at range start")
    analog_v_max: float = num(10.0, unit="V", ge=-10, le=10, doc="output at range end")
    host: str = text("169.254.168.150", max_len=255, doc="sensor address (unverified default)")
    command_port: int = num(23, integer=True, ge=0, le=65535, doc="ASCII commands (telnet)")
    data_port: int = num(1024, integer=True, ge=1, le=65535, doc="measurement stream")
    configure: bool = flag(True, doc="set rate, output and fields at open (command port)")
    measrate_khz: float = num(20.0, unit="kHz", gt=0, le=50, doc="one of the MEASRATE values")
    stream_fields: str = text("distance", max_len=200, doc="selected output fields, in order")
    max_age_us: float = num(
        500.0,
        unit="us",
        gt=0,
        le=1e6,
        doc="an Ethernet value older than this (from its measuring instant: its on-time "
        "arrival less latency_us) is stale",
    )
    latency_us: float = num(
        0.0,
        unit="us",
        ge=0,
        le=100000,
        doc="Ethernet: the sensor's own delay from measuring a value to sending it "
        "(unverified; e.g. 2 measuring cycles): sample times are the frame's on-time "
        "arrival minus this",
    )
    connect_timeout_s: float = num(2.0, unit="s", gt=0, le=60)
    serial_device: str = text("/dev/ttyUSB0", doc="RS422 adapter (source = rs422)")
    baud: int = num(921600, integer=True, ge=9600, le=4_000_000, doc="RS422 baud rate")


@dataclass(frozen=True)
class RigDriverConfig:
    """The ``[driver.rig]`` section."""

    daq: RigDaqConfig = field(default_factory=RigDaqConfig)
    laser: RigLaserConfig = field(default_factory=RigLaserConfig)


def actuator_range_v(cfg: Any) -> tuple[float, float]:
    """The actuator voltages DAC range, bias and amplifier can produce together."""
    daq, amp = cfg.driver.options("rig").daq, cfg.amplifier
    lo_in = max(daq.ao_range_v[0] - daq.ao_bias_v, amp.input_min_v)
    hi_in = min(daq.ao_range_v[1] - daq.ao_bias_v, amp.input_max_v)
    lim = amp.output_limit_v
    return max(lo_in * amp.gain_v_per_v, -lim), min(hi_in * amp.gain_v_per_v, lim)


def _check_output(cfg: Any) -> None:
    daq = cfg.driver.options("rig").daq
    p = "driver.rig.daq"
    lo, hi = daq.ao_range_v
    if lo >= hi:
        raise ConfigError(f"{p}.ao_range_v", f"[{lo:g}, {hi:g}]: min must be below max")
    if not lo <= daq.ao_bias_v <= hi:
        raise ConfigError(
            f"{p}.ao_bias_v",
            f"{daq.ao_bias_v:g} V: the safe output (0 V at the actuator) needs the bias "
            f"inside the DAC range: allowed {lo:g}..{hi:g} V",
        )
    vmin, vmax = actuator_range_v(cfg)
    what = (
        f"the DAC's {format_range((lo, hi))} with bias {daq.ao_bias_v:g} V through the "
        f"amplifier (gain {cfg.amplifier.gain_v_per_v:g}) gives {vmin:g}..{vmax:g} V"
    )
    if cfg.limits.voltage_min_v < vmin:
        raise ConfigError(
            "limits.voltage_min_v",
            f"{cfg.limits.voltage_min_v:g} V cannot be produced: {what}; allowed >= {vmin:g} V",
        )
    if cfg.limits.voltage_max_v > vmax:
        raise ConfigError(
            "limits.voltage_max_v",
            f"{cfg.limits.voltage_max_v:g} V cannot be produced: {what}; allowed <= {vmax:g} V",
        )


def _check_laser(cfg: Any) -> None:
    laser, daq = cfg.driver.options("rig").laser, cfg.driver.options("rig").daq
    p = "driver.rig.laser"
    if laser.sign == 0:
        raise ConfigError(f"{p}.sign", "0: allowed -1 or 1")
    if not 0 < laser.zero_mm < laser.measuring_range_mm:
        raise ConfigError(
            f"{p}.zero_mm",
            f"{laser.zero_mm:g} mm: allowed inside the measuring range, "
            f"0..{laser.measuring_range_mm:g} mm",
        )
    room_um = 1000 * min(laser.zero_mm, laser.measuring_range_mm - laser.zero_mm)
    if cfg.limits.position_limit_um >= room_um:
        raise ConfigError(
            "limits.position_limit_um",
            f"{cfg.limits.position_limit_um:g} um: the laser sees {room_um:g} um either side "
            f"of zero_mm = {laser.zero_mm:g} mm, so the limit could not be detected: "
            f"allowed < {room_um:g} um",
        )
    if laser.source == "analog":
        if laser.analog_v_min == laser.analog_v_max:
            raise ConfigError(f"{p}.analog_v_max", "equal to analog_v_min: no scaling")
        lo, hi = daq.ai_range_v
        v_lo = min(laser.analog_v_min, laser.analog_v_max)
        v_hi = max(laser.analog_v_min, laser.analog_v_max)
        if not lo <= v_lo < v_hi <= hi:
            raise ConfigError(
                "driver.rig.daq.ai_range_v",
                f"{format_range((lo, hi))} does not hold the laser's analog output "
                f"{laser.analog_v_min:g}..{laser.analog_v_max:g} V (an input must not "
                "saturate inside the measuring range)",
            )
    else:
        # imported here: they compile kernels, and this module loads with the configuration
        from drivers.ild_commands import MEASRATES_KHZ
        from drivers.ild_stream import FrameLayout

        if laser.source == "ethernet":
            FrameLayout.parse(laser.stream_fields)
        else:
            _check_baud(laser)
        if not any(abs(laser.measrate_khz - r) < 1e-9 for r in MEASRATES_KHZ):
            raise ConfigError(
                f"{p}.measrate_khz",
                f"{laser.measrate_khz:g}: allowed {', '.join(f'{r:g}' for r in MEASRATES_KHZ)}",
            )


def _check_baud(laser: RigLaserConfig) -> None:
    from drivers.ild_rs422 import BAUD_RATES, min_baud

    need = min_baud(1e3 * laser.measrate_khz)
    if laser.baud not in BAUD_RATES or laser.baud < need:
        fast = [b for b in BAUD_RATES if b >= need]
        raise ConfigError(
            "driver.rig.laser.baud",
            f"{laser.baud}: {laser.measrate_khz:g} kHz needs more than {need:.0f} baud (33 bits "
            f"a value); allowed: {', '.join(str(b) for b in fast)}",
        )


def _check_acquisition(cfg: Any) -> None:
    daq = cfg.driver.options("rig").daq
    period_us = 1e6 / cfg.loop.rate_hz
    if daq.scan_margin_us + daq.scan_wait_us >= period_us:
        raise ConfigError(
            "driver.rig.daq.scan_margin_us",
            f"{daq.scan_margin_us:g} us + scan_wait_us {daq.scan_wait_us:g} us: together "
            f"they must leave the tick time within the loop period ({period_us:g} us at "
            f"loop.rate_hz = {cfg.loop.rate_hz:g}); allowed < {period_us:g} us",
        )


def check_rig_config(cfg: Any) -> None:
    """Every check of the rig that needs more than its own section (``cfg`` is a whole
    RtctlConfig); raises ConfigError naming the field to change."""
    rig = cfg.driver.options("rig")
    board = board_profile(rig.daq.board)
    check_ao(board, rig.daq.ao_channel, tuple(rig.daq.ao_range_v), "driver.rig.daq")
    if rig.laser.source == "analog":
        check_ai(
            board, rig.daq.ai_channel, tuple(rig.daq.ai_range_v), rig.daq.ai_aref, "driver.rig.daq"
        )
    _check_output(cfg)
    _check_laser(cfg)
    _check_acquisition(cfg)
    want = 1 if rig.daq.io == "single" else 0
    if cfg.loop.computation_delay_samples != want:
        raise ConfigError(
            "driver.rig.daq.io",
            f"{rig.daq.io!r} needs loop.computation_delay_samples = {want}: 'single' writes "
            "each tick's voltage with the next tick's read (one comedi_do_insnlist per "
            "tick, a one-sample delay the controller must compensate); 'split' writes it at "
            "once",
        )
