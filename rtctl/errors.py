"""The one exception tree of rtctl: every exception class rtctl raises on purpose is
defined here and nowhere else.

Every error a user can cause derives from :class:`RtctlError`, so a caller (CLI, service,
client) can catch one type and print a message that already says what to fix::

    RtctlError
    |-- ConfigError (also ValueError)   a field out of its range; .field names it
    |-- DriverError                     a backend cannot open, arm or drive; .hint
    |   `-- SensorCommandError          the sensor refused a command; .code, .reply
    |-- EngineError                     the engine used out of order
    |-- SimulationError                 a run that cannot be evaluated as asked
    |-- IdentificationError             no trustworthy model from the data
    |-- CommandError                    a refused command; .code, .field (docs/protocol.md)
    |-- ServiceUnavailableError         no daemon reply within the timeout
    |-- AlreadyRunningError             another daemon holds the runtime directory
    |-- TelemetryError                  a telemetry message off the protocol
    |-- RecordError                     a record cannot be made, written or read
    |-- MissingDependencyError          an optional package is needed
    `-- PlotError                       a record cannot be plotted as asked

Modules raise these and re-export the one they own (``rtctl.protocol.telemetry``
exports ``TelemetryError``) so that callers import it from where they use the feature.
"""

from __future__ import annotations

__all__ = [
    "AlreadyRunningError",
    "CommandError",
    "ConfigError",
    "DriverError",
    "EngineError",
    "IdentificationError",
    "MissingDependencyError",
    "PlotError",
    "RecordError",
    "RtctlError",
    "SensorCommandError",
    "ServiceUnavailableError",
    "SimulationError",
    "TelemetryError",
]


class RtctlError(Exception):
    """Base of every error rtctl raises on purpose."""


class ConfigError(RtctlError, ValueError):
    """A configuration value is missing, malformed or out of its allowed range.

    ``field`` is the dotted path of the offending value (``controller.lambda_rad_s``), so
    the message can point at the exact line of a TOML file or the exact CLI option.
    """

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        self.reason = message
        super().__init__(f"{field}: {message}")


class TelemetryError(RtctlError):
    """A telemetry message does not follow docs/protocol.md (version, names, lengths), or
    telemetry could not be received. The message says which part is wrong."""


class SimulationError(RtctlError):
    """A run cannot be evaluated as asked (for example too short for a steady state)."""


class DriverError(RtctlError):
    """A driver cannot open, arm or drive its hardware; ``hint`` says what to check."""

    def __init__(self, backend: str, message: str, hint: str = "") -> None:
        self.backend = backend
        self.hint = hint
        super().__init__(f"{backend}: {message}" + (f" ({hint})" if hint else ""))


class SensorCommandError(DriverError):
    """A sensor refused a command: ``code`` is its own error code (``E32``), ``reply`` the
    text it sent back, so the operator sees the sensor's words, not a paraphrase."""

    def __init__(self, backend: str, command: str, code: str, reply: str, hint: str = "") -> None:
        self.command = command
        self.code = code
        self.reply = reply
        super().__init__(backend, f"{command!r} refused: {code} {reply}".rstrip(), hint)


class EngineError(RtctlError):
    """The real-time engine was used out of order (started twice, read before start...)."""


class CommandError(RtctlError):
    """A command was refused: ``code`` and ``field`` as in docs/protocol.md. The server
    raises it to build an error reply; the client raises it when it gets one."""

    def __init__(self, code: str, message: str, field: str | None = None) -> None:
        self.code = code
        self.field = field
        self.message = message
        super().__init__(f"{code}" + (f" ({field})" if field else "") + f": {message}")


class ServiceUnavailableError(RtctlError):
    """No reply within the timeout: the daemon is not running or not reachable."""


class IdentificationError(RtctlError):
    """An identification cannot give a trustworthy model: too little data, a response
    that never settled, a grid that cannot separate the parameters, or a safety stop.
    The message names the point or the parameter and what to change."""


class RecordError(RtctlError):
    """A record cannot be made, written or read; the message names the file."""


class MissingDependencyError(RtctlError):
    """An optional package (h5py, matplotlib) is needed and not installed."""


class PlotError(RtctlError):
    """A record cannot be plotted as asked (missing columns, wrong output suffix)."""


class AlreadyRunningError(RtctlError):
    """Another daemon holds the runtime directory's lock."""
