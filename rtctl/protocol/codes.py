"""Every code that crosses the wire, named once: the protocol version, the loop's modes,
trip reasons, driver status codes, control flags, the layout of the telemetry
``flags`` word and the columns of a telemetry row.

The compiled loop needs plain integers (rtctl.kernels.layout holds them: numba freezes
them as constants); everything above the kernels reads them through the enums here, so
a mode is spelled ``Mode.CLOSED_LOOP`` (wire name ``"closed_loop"``) in the server, the
client, the telemetry decoder and the CLI alike. Pure Python: nothing here imports numpy.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag
from typing import Any, NamedTuple

from rtctl.kernels import layout

__all__ = [
    "COLUMNS",
    "COLUMN_INDEX",
    "FLAGS_LAYOUT",
    "INT_COLUMNS",
    "MODE_NAMES",
    "PROTOCOL_VERSION",
    "TRIP_NAMES",
    "DriverStatus",
    "Flag",
    "FlagFields",
    "Mode",
    "Trip",
    "flags_armed",
    "flags_control",
    "flags_mode",
    "flags_status",
    "flags_trip",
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


# The fields of ``flags`` values: each takes an int or an integer numpy array (a
# telemetry column) and returns the same kind, so a column is unpacked without a loop.
def flags_control(flags: Any) -> Any:
    """The Flag bits (bad sample, bad state, clamped, slewed)."""
    return flags & layout.FW_BYTE_MASK


def flags_status(flags: Any) -> Any:
    """The DriverStatus code."""
    return (flags >> layout.FW_STATUS_SHIFT) & layout.FW_BYTE_MASK


def flags_trip(flags: Any) -> Any:
    """The Trip code (0: not tripped)."""
    return (flags >> layout.FW_TRIP_SHIFT) & layout.FW_BYTE_MASK


def flags_mode(flags: Any) -> Any:
    """The Mode code."""
    return (flags >> layout.FW_MODE_SHIFT) & layout.FW_MODE_MASK


def flags_armed(flags: Any) -> Any:
    """1 where the loop was armed, else 0."""
    return (flags >> layout.FW_ARMED_SHIFT) & 1


def unpack_flags(flags: int) -> FlagFields:
    """The fields of one ``flags`` value (docs/protocol.md, "The flags word")."""
    f = int(flags)
    return FlagFields(
        flags_control(f), flags_status(f), flags_trip(f), flags_mode(f), bool(flags_armed(f))
    )


def _bits(shift: int, mask: int) -> str:
    top = shift + mask.bit_length() - 1
    return f"{shift}-{top}" if top > shift else str(shift)


FLAGS_LAYOUT = (
    f"F_* {_bits(0, layout.FW_BYTE_MASK)}, driver status "
    f"{_bits(layout.FW_STATUS_SHIFT, layout.FW_BYTE_MASK)}, trip reason "
    f"{_bits(layout.FW_TRIP_SHIFT, layout.FW_BYTE_MASK)}, mode "
    f"{_bits(layout.FW_MODE_SHIFT, layout.FW_MODE_MASK)}, armed {_bits(layout.FW_ARMED_SHIFT, 1)}"
)
"""Where each field of ``flags`` sits, in words (the ``flags`` column's unit)."""

# The wire name of every column of a telemetry row (rtctl.kernels.layout's TEL_*);
# COLUMNS is in ring order.
COLUMN_INDEX: dict[str, int] = {
    "seq": layout.TEL_SEQ,
    "slot": layout.TEL_SLOT,
    "t_s": layout.TEL_T,
    "y_m": layout.TEL_Y,
    "xd_m": layout.TEL_XD,
    "v_hat_m_s": layout.TEL_V_HAT,
    "u_v": layout.TEL_U,
    "s_m_s": layout.TEL_S,
    "late_ns": layout.TEL_LATE_NS,
    "flags": layout.TEL_FLAGS,
}
COLUMNS: tuple[str, ...] = tuple(sorted(COLUMN_INDEX, key=COLUMN_INDEX.__getitem__))
INT_COLUMNS = frozenset({"seq", "slot", "flags"})  # "<i8" on the wire; the rest "<f8"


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
