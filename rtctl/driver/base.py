"""The driver contract: the one interface at rtctl's hardware boundary.

A driver has two faces.

* The Python face manages its lifecycle: ``open`` (with errors that say what is missing:
  device, permission, wrong board), ``describe``, ``arm``, ``safe`` (output to its safe
  value), ``close``. A driver is a context manager; leaving the block makes it safe and
  closes it, whatever happened inside.
* The compiled face runs inside the 20 kHz tick. ``read_position`` and ``write_voltage``
  are numba kernels that work on the driver-owned state arrays ``fstate`` (float64) and
  ``istate`` (int64): a simulated plant's state, a device handle and its scaling, a
  socket's parse buffer. The paced loop is compiled against the driver's two kernels, so
  a tick calls no Python.

Compiled signatures (status codes DS_* and the slot index are from rtctl.kernels.layout):

    read_position(fstate, istate, slot: int64)
        -> (position_m: float64, status: int64, sample_ns: int64)
    write_voltage(fstate, istate, slot: int64, volts: float64) -> status: int64

``slot`` counts sample periods since the loop started, so a driver can tell how much time
passed (the simulated plant integrates over exactly that many periods). ``sample_ns`` is
when the position was measured, on CLOCK_MONOTONIC: a card's scan time, the midpoint of a
software-timed conversion, a sensor frame's measuring instant; or -1 for "at the slot's
start" (the simulated plant samples there exactly). The loop runs the observer and the
reference at that time, not at the slot's, so a late wake-up is not a sampling error, and
counts the age of each sample at its output (``sample_age`` in the loop statistics).
``volts`` is the voltage the actuator should get (the amplifier's output); a hardware
driver converts it to its DAQ's units.

A driver whose samples come on a clock of their own (a card's pacer) gives its phase
through :meth:`Driver.sample_phase_ns`; the loop then starts each slot at that phase, so
that each slot finds its scan just converted.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, ClassVar

import numpy as np

__all__ = ["Driver", "DriverInfo"]


@dataclass(frozen=True)
class DriverInfo:
    """What a driver can do, for the engine's checks and the operator's status view."""

    backend: str
    description: str
    position_range_m: tuple[float, float]  # what the sensor can report
    voltage_range_v: tuple[float, float]  # what the output can produce (actuator volts)
    safe_voltage_v: float  # what ``safe`` writes
    channels: dict[str, str] = field(default_factory=dict)  # role -> device channel


class Driver(ABC):
    """Base of every backend. Subclasses set ``backend`` and the two compiled kernels."""

    backend: ClassVar[str]
    read_position: ClassVar[Any]  # numba dispatcher, see the module docstring
    write_voltage: ClassVar[Any]
    # The record type (rtctl.schema: a frozen dataclass of num()/choice()/... fields) of
    # the backend's ``[driver.<backend>]`` table, or None if it takes no options. The
    # configuration is validated through it at load; ``cfg.driver.options(backend)``
    # gives the built record.
    config_type: ClassVar[type | None] = None

    @classmethod
    def check_config(cls, cfg: Any) -> None:
        """Checks of ``cfg`` (an ``RtctlConfig`` whose backend is this one) that need more
        than the backend's own table (e.g. the DAQ's range against the amplifier's); raise
        ConfigError naming the field and its allowed range. Run when the config is built.
        Default: nothing beyond the table's own bounds."""
        return None

    @classmethod
    def from_config(cls, cfg: Any, *args: Any, **kwargs: Any) -> Driver:
        """An unopened driver for ``cfg`` (an ``RtctlConfig``, with its ``[driver.<backend>]``
        table); backends override this, with their own optional extras. Default: the
        constructor, ``cls(cfg, *args, **kwargs)``."""
        factory: Any = cls  # a subclass constructor taking the config (Driver() takes none)
        driver: Driver = factory(cfg, *args, **kwargs)
        return driver

    def __init__(self) -> None:
        self.fstate: np.ndarray = np.zeros(0)
        self.istate: np.ndarray = np.zeros(0, dtype=np.int64)
        self._opened = False
        self._armed = False

    # -- lifecycle ---------------------------------------------------------------------
    @abstractmethod
    def open(self) -> None:
        """Acquire the hardware (or build the simulation) and fill the state arrays.
        Raises DriverError saying what is missing; drives nothing."""

    def open_output(self) -> None:
        """Acquire only what ``safe`` needs (``rtctl safe-off --direct`` after a crash): a
        dead sensor must not keep the output from being made safe. Default: ``open``."""
        self.open()

    @abstractmethod
    def describe(self) -> DriverInfo:
        """Channels, ranges and the safe value."""

    def arm(self) -> None:
        """Allow the loop to drive the output (after ``open``)."""
        if not self._opened:
            from rtctl.errors import DriverError

            raise DriverError(self.backend, "arm() before open()")
        self._armed = True

    def health(self) -> dict[str, float]:
        """The driver's own live counters for status views (I/O time and errors, sensor
        value age...); read while the loop runs, so each value whole, not a snapshot."""
        return {}

    @abstractmethod
    def safe(self) -> None:
        """Put the output at its safe value now, from Python (also after a crash of the loop)."""

    @abstractmethod
    def close(self) -> None:
        """Release the hardware. Idempotent."""

    # -- the compiled face ---------------------------------------------------------------
    def kernels(self) -> tuple[Any, Any]:
        """(read_position, write_voltage) the loop is compiled against. A backend whose
        kernels depend on what it opened (a C library's address) overrides this."""
        return type(self).read_position, type(self).write_voltage

    def compile_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the state arrays for the engine's compile tick. A hardware backend
        marks its copy so that the tick touches no device."""
        return self.fstate.copy(), self.istate.copy()

    def sample_phase_ns(self, period_ns: int) -> int | None:
        """Where, modulo ``period_ns`` on CLOCK_MONOTONIC, a slot should start so that its
        sample is ready (a hardware-timed card: a scan's conversion time plus its
        delivery margin); asked after ``arm``, just before the loop starts. None (the
        default): the slots start where the loop happens to start."""
        return None

    def simulated_plant(self) -> Any:
        """The plant (a ``rtctl.config.ModelConfig``) this backend simulates, so that the
        daemon judges the loop's margins on it; None for real hardware, whose plant is
        the controller's model as far as rtctl knows."""
        return None

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def is_open(self) -> bool:
        return self._opened

    def __enter__(self) -> Driver:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            if self._opened:
                self.safe()
        finally:
            self.close()
