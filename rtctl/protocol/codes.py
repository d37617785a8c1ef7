"""Every code that crosses the wire, named once: the protocol version, the loop's modes,
trip reasons, driver status codes, control flags and the layout of the telemetry
``flags`` word.

The compiled loop needs plain integers (rtctl.kernels.layout holds them: numba freezes
them as constants); everything above the kernels reads them through the enums here, so
a mode is spelled ``Mode.CLOSED_LOOP`` (wire name ``"closed_loop"``) in the server, the
client, the telemetry decoder and the CLI alike. Pure Python: nothing here imports numpy.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag
from typing import NamedTuple

from rtctl.kernels import layout

__all__ = [
    "MODE_NAMES",
    "PROTOCOL_VERSION",
    "TRIP_NAMES",
    "DriverStatus",
    "Flag",
    "FlagFields",
    "Mode",
    "Trip",
    "mode_code",
    "mode_name",
    "pack_flags",
    "status_name",
    "trip_name",
    "unpack_flags",
]

PROTOCOL_VERSION = 1
"""The one version of both channels (commands and telemetry); a message carries it as
``"v"`` and a peer refuses any other value."""


class Mode(IntEnum):
    """What the loop outputs while armed and not tripped (docs/protocol.md, "Modes")."""

    OFF = layout.MODE_OFF
    OPEN_LOOP = layout.MODE_OPEN_LOOP
    CLOSED_LOOP = layout.MODE_CLOSED_LOOP

    @property
    def wire(self) -> str:
        """The name commands, status and events use (``"closed_loop"``)."""
        return self.name.lower()


MODE_NAMES: tuple[str, ...] = tuple(m.wire for m in Mode)


class Trip(IntEnum):
    """Why the loop put its output at the safe value (``status.trip``, event ``trip``)."""

    NONE = layout.TRIP_NONE
    POSITION = layout.TRIP_POSITION
    SENSOR = layout.TRIP_SENSOR
    NAN = layout.TRIP_NAN
    STATE = layout.TRIP_STATE
    OVERRUN = layout.TRIP_OVERRUN
    WRITE = layout.TRIP_WRITE
    FROZEN = layout.TRIP_FROZEN
    INNOVATION = layout.TRIP_INNOVATION
    PREDICTED = layout.TRIP_PREDICTED

    @property
    def wire(self) -> str:
        """The readable reason status and events carry (``"position limit"``)."""
        return layout.TRIP_NAMES[self.value]


TRIP_NAMES: tuple[str, ...] = layout.TRIP_NAMES


class DriverStatus(IntEnum):
    """What a driver's compiled read or write reported for one tick."""

    OK = layout.DS_OK
    NO_DATA = layout.DS_NO_DATA
    SENSOR_ERROR = layout.DS_SENSOR_ERROR
    WRITE_FAILED = layout.DS_WRITE_FAILED
    HELD = layout.DS_HELD

    @property
    def wire(self) -> str:
        """A readable name (``"no data"``)."""
        return self.name.lower().replace("_", " ")


class Flag(IntFlag):
    """The control bits of a tick (bits 0-7 of the ``flags`` word)."""

    BAD_SAMPLE = layout.F_BAD_SAMPLE
    BAD_STATE = layout.F_BAD_STATE
    CLAMPED = layout.F_CLAMPED
    SLEWED = layout.F_SLEWED


class FlagFields(NamedTuple):
    """One telemetry row's ``flags`` word, unpacked."""

    control: int  # Flag bits
    status: int  # DriverStatus
    trip: int  # Trip
    mode: int  # Mode
    armed: bool


def pack_flags(control: int, status: int, trip: int, mode: int, armed: bool) -> int:
    """The ``flags`` word the loop writes (rtctl.kernels.paced packs it the same way)."""
    return (
        control
        | status << layout.FW_STATUS_SHIFT
        | trip << layout.FW_TRIP_SHIFT
        | mode << layout.FW_MODE_SHIFT
        | int(armed) << layout.FW_ARMED_SHIFT
    )


def unpack_flags(flags: int) -> FlagFields:
    """The fields of one ``flags`` value (docs/protocol.md, "The flags word")."""
    f = int(flags)
    return FlagFields(
        f & layout.FW_BYTE_MASK,
        (f >> layout.FW_STATUS_SHIFT) & layout.FW_BYTE_MASK,
        (f >> layout.FW_TRIP_SHIFT) & layout.FW_BYTE_MASK,
        (f >> layout.FW_MODE_SHIFT) & layout.FW_MODE_MASK,
        bool((f >> layout.FW_ARMED_SHIFT) & 1),
    )


def trip_name(code: int) -> str:
    """The wire name of a trip reason code (``"trip N"`` if this version does not know it)."""
    return TRIP_NAMES[code] if 0 <= code < len(TRIP_NAMES) else f"trip {code}"


def mode_name(code: int) -> str:
    """The wire name of a mode code (``off``, ``open_loop``, ``closed_loop``)."""
    try:
        return Mode(code).wire
    except ValueError:
        return f"mode {code}"


def mode_code(name: str) -> Mode:
    """The mode a wire name stands for; ValueError naming the allowed names otherwise."""
    for m in Mode:
        if m.wire == name:
            return m
    raise ValueError(f"mode must be one of {', '.join(MODE_NAMES)}, got {name!r}")


def status_name(code: int) -> str:
    """A readable name of a driver status code."""
    try:
        return DriverStatus(code).wire
    except ValueError:
        return f"status {code}"
