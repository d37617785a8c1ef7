"""The one exception tree of rtctl.

Every error a user can cause derives from :class:`RtctlError`, so a caller (CLI, service,
client) can catch one type and print a message that already says what to fix.
"""

from __future__ import annotations

__all__ = [
    "CommandError",
    "ConfigError",
    "DriverError",
    "EngineError",
    "IdentificationError",
    "RtctlError",
    "SensorCommandError",
    "ServiceUnavailableError",
    "SimulationError",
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
