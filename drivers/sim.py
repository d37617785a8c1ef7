"""The ``sim`` backend: the paper's plant behind the driver contract, with injectable faults.

The plant advances by the real elapsed slots: a read at slot k first integrates the beam
from the last slot it reached to k, with the voltage the output held over each of those
periods. A missed deadline therefore acts on the simulated actuator as it would on the
real one (the amplifier keeps the last voltage while the loop is late).

Faults (``inject``), each active for ``length`` ticks from tick ``at_tick`` (ticks count
reads since the loop started):

* ``dropout``: no new sample (DS_NO_DATA, the previous value repeated);
* ``error_value``: the sensor reports an error (DS_SENSOR_ERROR);
* ``nan``: the sample is NaN (a broken scaling, a corrupt frame);
* ``stuck``: the sample freezes at the value it had when the fault began;
* ``write_fail``: the output write fails (DS_WRITE_FAILED; the output keeps its value);
* ``stall``: the read busy-waits ``value_us`` microseconds (a slow device, a bus hiccup).

A fault is written on the command line as ``KIND:AT_TICK:LENGTH[:VALUE]``
(:func:`parse_fault`; ``rtctl run --driver sim --fault ...``).

The driver also records what the samples cannot show: the true peak |x| of the beam over
every RK4 substep (``true_peak_m``; between samples it can be well above the sampled
peak) and the peak |commanded voltage| that acted on the simulated amplifier over an
integrated period (``true_peak_v``), since ``open``/``reset_true_peak``. ``mark_peak``
splits the position peak at a tick (before / from a fault on). One compare per substep.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from rtctl.config import ModelConfig, RtctlConfig, load_model
from rtctl.driver.base import Driver, DriverInfo
from rtctl.driver.registry import register_backend
from rtctl.errors import ConfigError, DriverError
from rtctl.kernels import layout
from rtctl.kernels.beam import beam_period, beam_tip, output_delay, sensor_push, sensor_value
from rtctl.kernels.clock import now_ns, spin_until_ns
from rtctl.kernels.jit import inline_kernel, kernel
from rtctl.kernels.layout import (
    B_HIGH,
    B_PEAK,
    B_QUEUE,
    B_QUEUE_N,
    B_SIZE,
    B_X,
    DS_NO_DATA,
    DS_OK,
    DS_SENSOR_ERROR,
    DS_WRITE_FAILED,
    M_SIZE,
    X_N,
    X_SIZE,
)
from rtctl.kernels.simplant import amplifier_target, disturbance, sensor_sample
from rtctl.physics.model import modal_model
from rtctl.physics.simenv import (
    SimDriverConfig,
    beam_array,
    beam_state,
    check_substeps,
    environment_array,
)

__all__ = ["FAULT_KINDS", "FaultSpec", "SimDriver", "SimDriverConfig", "parse_fault"]

_N = TypeVar("_N", int, float)

FAULT_KINDS = ("dropout", "error_value", "nan", "stuck", "write_fail", "stall")
_DROPOUT, _ERROR, _NAN, _STUCK, _WRITE_FAIL, _STALL = range(len(FAULT_KINDS))

# fstate layout: outputs, peaks, then the environment (S_*), the plant model (M_*), one
# (start tick, length, value) triple per fault kind, the beam (B_*) and its higher modes (X_*).
F_WRITTEN = 0  # the last voltage written (it acts after the output delay)
F_ACTING = 2  # the commanded voltage that acted over the last integrated period
F_LAST_Y = 4  # last reported sample, m
F_STUCK_Y = 5  # the frozen sample of a stuck fault
F_DT = 6  # sample period, s
F_PEAK_X = 7  # true peak |x| over every substep since open / reset_true_peak, m
F_PEAK_V = 8  # peak |commanded voltage| acting over an integrated period since then, V
F_MARK_TICK = 9  # mark_peak's tick (-1: none)
F_PEAK_X_BEFORE = 10  # true peak |x| before the mark tick's read, m
F_PEAK_X_AFTER = 11  # true peak |x| from the mark tick's read on (its integration too), m
F_ENV = 12
F_MODEL = F_ENV + layout.S_SIZE
F_FAULTS = F_MODEL + M_SIZE
F_BEAM = F_FAULTS + 3 * len(FAULT_KINDS)
F_XM = F_BEAM + B_SIZE
F_SIZE = F_XM + X_SIZE
# istate layout
I_SLOT = 0  # the slot the beam has been integrated to
I_TICK = 1  # reads so far (the tick the faults are scheduled in)
I_SEEDED = 2  # the noise generator was seeded in the loop's thread
I_SEED = 3
I_SIZE = 4

_NEVER = -1.0
_MAX_TICK = 10**9  # 50000 s at 20 kHz: beyond any run
_MAX_STALL_US = 1e6  # a read late by more than a second is not a stall but a hang
_SPEC = "KIND:AT_TICK:LENGTH[:VALUE]"


@dataclass(frozen=True)
class FaultSpec:
    """One scheduled fault: ``kind`` for ``length`` reads from read ``at_tick`` (reads
    count from the loop's start); ``value_us`` is the stall per read (``stall`` only)."""

    kind: str
    at_tick: int
    length: int = 1
    value_us: float = 0.0

    def __post_init__(self) -> None:
        allowed = ", ".join(FAULT_KINDS)
        if self.kind not in FAULT_KINDS:
            raise ConfigError("fault.kind", f"{self.kind!r}; allowed: {allowed}")
        for name, value, low in (("at_tick", self.at_tick, 0), ("length", self.length, 1)):
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value:
                raise ConfigError(f"fault.{name}", f"{value!r}: expected an integer >= {low}")
            if value > _MAX_TICK:
                raise ConfigError(f"fault.{name}", f"{value}: allowed up to {_MAX_TICK}")
        us = self.value_us
        if self.kind == "stall":
            if not (isinstance(us, int | float) and 0.0 < us <= _MAX_STALL_US):
                raise ConfigError(
                    "fault.value_us",
                    f"{us!r}: a stall needs VALUE, the microseconds each read is late, "
                    f"in (0, {_MAX_STALL_US:g}]",
                )
        elif us != 0.0:
            raise ConfigError(
                "fault.value_us", f"{us!r}: VALUE applies to stall only, not to {self.kind}"
            )

    def __str__(self) -> str:
        tail = f":{self.value_us:g}" if self.kind == "stall" else ""
        return f"{self.kind}:{self.at_tick}:{self.length}{tail}"


def parse_fault(text: str) -> FaultSpec:
    """``KIND:AT_TICK:LENGTH[:VALUE]`` (``nan:4000:1``, ``stall:4000:20:1000``) as a
    FaultSpec; ConfigError naming the bad part and what is allowed."""
    parts = text.strip().split(":")
    if len(parts) not in (3, 4):
        raise ConfigError(
            "fault", f"{text!r}: expected {_SPEC}, KIND one of {', '.join(FAULT_KINDS)}"
        )
    kind = parts[0].strip()
    if kind not in FAULT_KINDS:
        raise ConfigError("fault.kind", f"{kind!r} in {text!r}; allowed: {', '.join(FAULT_KINDS)}")
    integer = f"an integer ({_SPEC})"
    at_tick = _fault_field("at_tick", parts[1], text, int, integer)
    length = _fault_field("length", parts[2], text, int, integer)
    value = 0.0
    if len(parts) == 4:
        value = _fault_field("value_us", parts[3], text, float, "a number of microseconds")
        if not math.isfinite(value):
            raise ConfigError("fault.value_us", f"{parts[3]!r} in {text!r}: must be finite")
    return FaultSpec(kind, at_tick, length, value)


def _fault_field(name: str, part: str, text: str, convert: Callable[[str], _N], what: str) -> _N:
    """One number of a fault spec, or ConfigError naming ``fault.<name>``."""
    try:
        return convert(part.strip())
    except ValueError:
        raise ConfigError(f"fault.{name}", f"{part!r} in {text!r}: expected {what}") from None


@kernel
def _fault_active(fs: np.ndarray, kind: int, tick: int) -> bool:
    j = F_FAULTS + 3 * kind
    start = fs[j]
    return bool(start >= 0.0 and start <= tick < start + fs[j + 1])


@kernel
def _advance(fs: np.ndarray, is_: np.ndarray, slot: int) -> None:
    """Integrate the beam from its last slot to ``slot``, each period with the voltage the
    output delay makes act then, keeping the sensor's history (one tip per slot) and the
    true peaks (|tip| at every substep, |commanded volts| per period)."""
    dt = fs[F_DT]
    substeps = int(fs[F_ENV + layout.S_SUBSTEPS])
    delay = int(fs[F_ENV + layout.S_DELAY])
    m = (
        fs[F_MODEL],
        fs[F_MODEL + 1],
        fs[F_MODEL + 2],
        fs[F_MODEL + 3],
        fs[F_MODEL + 4],
        fs[F_MODEL + 5],
    )
    beam = fs[F_BEAM : F_BEAM + B_SIZE]
    xm = fs[F_XM : F_XM + X_SIZE]
    peak_x = 0.0
    peak_v = fs[F_PEAK_V]
    for s in range(is_[I_SLOT], slot):
        commanded = output_delay(beam, fs[F_WRITTEN], delay)
        fs[F_ACTING] = commanded
        if abs(commanded) > peak_v:
            peak_v = abs(commanded)
        beam_period(
            beam,
            amplifier_target(
                commanded, fs[F_ENV + layout.S_GAIN_RATIO], fs[F_ENV + layout.S_OUT_LIMIT]
            ),
            disturbance(
                fs[F_ENV + layout.S_DIST_AMP],
                fs[F_ENV + layout.S_DIST_FREQ],
                fs[F_ENV + layout.S_DIST_OFFSET],
                (s + 0.5) * dt,
            ),
            dt,
            substeps,
            m,
            xm,
        )
        if beam[B_PEAK] > peak_x:
            peak_x = beam[B_PEAK]
        sensor_push(beam, beam_tip(beam, xm))
    fs[F_PEAK_V] = peak_v
    if peak_x > fs[F_PEAK_X]:
        fs[F_PEAK_X] = peak_x
    mark = fs[F_MARK_TICK]
    if mark >= 0.0:
        tick = is_[I_TICK]
        if tick < mark:
            fs[F_PEAK_X_BEFORE] = fs[F_PEAK_X]
        elif peak_x > fs[F_PEAK_X_AFTER]:
            fs[F_PEAK_X_AFTER] = peak_x
    if slot > is_[I_SLOT]:
        is_[I_SLOT] = slot


@kernel
def sim_read_position(fs: np.ndarray, is_: np.ndarray, slot: int) -> tuple[float, int, int]:
    """The driver contract's read: advance the beam to ``slot``, then sample it. The
    simulated sensor samples at the slot's start exactly: sample time -1."""
    y, status = _sim_sample(fs, is_, slot)
    return y, status, -1


@inline_kernel
def _sim_sample(fs: np.ndarray, is_: np.ndarray, slot: int) -> tuple[float, int]:
    if is_[I_SEEDED] == 0:  # numba's generator is per thread: seed it in the loop's
        np.random.seed(is_[I_SEED])
        is_[I_SEEDED] = 1
    _advance(fs, is_, slot)
    tick = is_[I_TICK]
    is_[I_TICK] = tick + 1
    if _fault_active(fs, _STALL, tick):
        spin_until_ns(now_ns() + int(fs[F_FAULTS + 3 * _STALL + 2] * 1000.0))
    if _fault_active(fs, _DROPOUT, tick):
        return fs[F_LAST_Y], DS_NO_DATA
    if _fault_active(fs, _ERROR, tick):
        return math.nan, DS_SENSOR_ERROR
    beam = fs[F_BEAM : F_BEAM + B_SIZE]
    reported = sensor_value(beam, fs[F_ENV + layout.S_LATENCY], int(fs[F_ENV + layout.S_AVERAGE]))
    y = sensor_sample(reported, fs[F_ENV + layout.S_NOISE], fs[F_ENV + layout.S_RESOLUTION])
    if _fault_active(fs, _NAN, tick):
        y = math.nan
    if _fault_active(fs, _STUCK, tick):
        if tick == int(fs[F_FAULTS + 3 * _STUCK]):
            fs[F_STUCK_Y] = fs[F_LAST_Y]
        y = fs[F_STUCK_Y]
    fs[F_LAST_Y] = y
    return y, DS_OK


@kernel
def sim_write_voltage(fs: np.ndarray, is_: np.ndarray, slot: int, volts: float) -> int:
    """The driver contract's write: the voltage acts from now, or after the output delay."""
    if _fault_active(fs, _WRITE_FAIL, is_[I_TICK] - 1):
        return DS_WRITE_FAILED
    fs[F_WRITTEN] = volts
    return DS_OK


@register_backend
class SimDriver(Driver):
    """The simulated plant (PAPER.md's model) as a driver."""

    backend = "sim"
    read_position = sim_read_position
    write_voltage = sim_write_voltage
    config_type = SimDriverConfig

    def __init__(
        self,
        cfg: RtctlConfig,
        options: SimDriverConfig | None = None,
        plant: ModelConfig | None = None,
    ) -> None:
        super().__init__()
        self._cfg = cfg
        self._options = options or SimDriverConfig()
        self._plant = plant or cfg.model

    @classmethod
    def from_config(
        cls,
        cfg: RtctlConfig,
        options: SimDriverConfig | None = None,
        plant: ModelConfig | None = None,
    ) -> SimDriver:
        """The ``[driver.sim]`` section of ``cfg`` unless ``options`` is given; the plant
        from ``plant``, else ``[driver.sim] plant_file``, else the controller's model."""
        options = options or cfg.driver.options("sim")
        if plant is None and options.plant_file:
            plant = load_model(options.plant_file)
        return cls(cfg, options, plant)

    def simulated_plant(self) -> ModelConfig:
        return self._plant

    def open(self) -> None:
        plant = modal_model(self._plant)
        dt = self._cfg.loop.dt_s
        check_substeps(plant, dt, self._options.substeps)
        fs = np.zeros(F_SIZE)
        start_m = self._options.start_um * 1e-6
        fs[F_LAST_Y] = start_m
        fs[F_DT] = dt
        fs[F_PEAK_X] = abs(start_m)
        fs[F_MARK_TICK] = _NEVER
        fs[F_ENV : F_ENV + layout.S_SIZE] = environment_array(self._cfg, self._options, plant)
        fs[F_MODEL : F_MODEL + M_SIZE] = plant.kernel_array()
        fs[F_BEAM : F_BEAM + B_SIZE] = beam_state(plant, start_m)
        fs[F_XM : F_XM + X_SIZE] = beam_array(plant, dt, self._options)
        self._plant_model = plant
        fs[F_FAULTS::3][: len(FAULT_KINDS)] = _NEVER
        istate = np.zeros(I_SIZE, dtype=np.int64)
        istate[I_SEED] = self._options.seed
        self.fstate, self.istate = fs, istate
        self._opened = True

    def describe(self) -> DriverInfo:
        r = self._options.sensor_range_um * 1e-6
        lim = self._cfg.amplifier.output_limit_v
        return DriverInfo(
            backend=self.backend,
            description="simulated bimorph (PAPER.md model), sensor "
            f"{self._options.sensor.resolution_nm:g} nm, noise "
            f"{self._options.sensor.noise_nm_rms:g} nm rms",
            position_range_m=(-r, r),
            voltage_range_v=(-lim, lim),
            safe_voltage_v=0.0,
            channels={"position": "simulated sensor", "voltage": "simulated amplifier"},
        )

    def safe(self) -> None:
        self._require_open()
        self.fstate[F_WRITTEN] = 0.0
        self.fstate[F_BEAM + B_QUEUE : F_BEAM + B_QUEUE + B_QUEUE_N] = 0.0
        self.fstate[F_ACTING] = 0.0

    def close(self) -> None:
        self._opened = False
        self._armed = False

    def inject(self, kind: str, at_tick: int, length: int = 1, value_us: float = 0.0) -> None:
        """Schedule a fault (see the module docstring); takes effect from ``at_tick``. One
        fault per kind: a second of the same kind replaces the first."""
        self._require_open()
        if kind not in FAULT_KINDS:
            raise ConfigError("fault.kind", f"{kind!r}; allowed: {', '.join(FAULT_KINDS)}")
        if at_tick < 0 or length < 1:
            raise ConfigError("fault.at_tick", "at_tick must be >= 0 and length >= 1")
        j = F_FAULTS + 3 * FAULT_KINDS.index(kind)
        self.fstate[j + 1] = length
        self.fstate[j + 2] = value_us
        self.fstate[j] = at_tick  # last: the loop sees a complete fault or none

    def inject_all(self, faults: Iterable[FaultSpec]) -> None:
        """Schedule every fault of ``faults``; two of one kind are refused (the driver
        holds one per kind), before any is scheduled."""
        faults = list(faults)
        kinds = [f.kind for f in faults]
        for kind in FAULT_KINDS:
            if kinds.count(kind) > 1:
                raise ConfigError(
                    "fault.kind", f"{kind!r} given {kinds.count(kind)} times: one fault per kind"
                )
        for f in faults:
            self.inject(f.kind, f.at_tick, f.length, f.value_us)

    @property
    def true_peak_m(self) -> float:
        """The true peak |x| of the beam (every RK4 substep, not only the samples) since
        ``open`` or ``reset_true_peak``, m."""
        return float(self.fstate[F_PEAK_X])

    @property
    def true_peak_v(self) -> float:
        """The peak |commanded voltage| the simulated amplifier held over an integrated
        period since ``open`` or ``reset_true_peak``, V (before its gain and saturation)."""
        return float(self.fstate[F_PEAK_V])

    def reset_true_peak(self) -> None:
        """Start both peaks afresh: |x| from the beam's position now, the voltage from 0.
        Meant for a stopped loop; while it runs, a reset may be lost to a read in flight."""
        self._require_open()
        self.fstate[F_PEAK_X] = abs(self.position_m)
        self.fstate[F_PEAK_V] = 0.0
        self.fstate[F_PEAK_X_BEFORE] = self.fstate[F_PEAK_X]
        self.fstate[F_PEAK_X_AFTER] = 0.0

    def mark_peak(self, at_tick: int) -> None:
        """Split the position peak at ``at_tick`` (a fault's first tick): ``peak_before_m``
        covers the integration before that tick's read, ``peak_after_m`` from it on
        (including the period just before it). Set before the loop starts."""
        self._require_open()
        if at_tick < 0:
            raise ConfigError("fault.at_tick", f"{at_tick}: allowed >= 0")
        self.fstate[F_PEAK_X_BEFORE] = self.fstate[F_PEAK_X]
        self.fstate[F_PEAK_X_AFTER] = 0.0
        self.fstate[F_MARK_TICK] = at_tick

    @property
    def peak_before_m(self) -> float:
        """True peak |x| before the marked tick (``mark_peak``), m."""
        return float(self.fstate[F_PEAK_X_BEFORE])

    @property
    def peak_after_m(self) -> float:
        """True peak |x| from the marked tick on (``mark_peak``), m; 0 before it."""
        return float(self.fstate[F_PEAK_X_AFTER])

    @property
    def position_m(self) -> float:
        """The true tip position now: every mode (what the sensor would see without noise,
        latency or averaging)."""
        b = self.fstate[F_BEAM : F_BEAM + B_SIZE]
        n = int(self.fstate[F_XM + X_N])
        return float(b[B_X] + sum(b[B_HIGH + 2 * j] for j in range(n)))

    @property
    def output_v(self) -> float:
        """The commanded voltage the simulated amplifier holds now: the last one written,
        or with an output delay the one whose turn comes next."""
        if self.fstate[F_ENV + layout.S_DELAY] == 0.0:
            return float(self.fstate[F_WRITTEN])
        return float(self.fstate[F_BEAM + B_QUEUE])

    def _require_open(self) -> None:
        if not self._opened:
            raise DriverError(self.backend, "driver is not open", "call open() first")
