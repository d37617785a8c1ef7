"""The optoNCDT 2300 ASCII command interface over TCP (telnet style).

Protocol, per the optoNCDT 2300 operating instructions (appendix A 6, as published on
easymanua.ls): a command is ``NAME [param ...]`` ended by CR LF; after processing, the
sensor returns its reply and the prompt ``->``. An error is a line ``Exx <text>`` before
the prompt (the command was refused); a warning ``Wxx <text>`` (the command was executed).
A query's reply has the form of the command that would set the value (``MEASRATE 20``);
with ``ECHO ON`` a setting is acknowledged as ``<command> ok``. ``GETINFO`` replies with
``Key: value`` lines. ``MEASRATE 1.5|2.5|5|10|20|30|49`` is in kHz, ``49`` meaning 49.14.
``OUTADD_ETH`` selects the optional values of the Ethernet frame (the distance is always
there in displacement mode).

Unverified, and so parameters with documented defaults: the command port (23, as for the
vendor's capaNCDT/combiSENSOR controllers); the exact ``OUTPUT`` keywords (``NONE``,
``RS422``, ``ETHERNET``); whether a telnet session echoes the command line (the echo is
stripped if present); whether writing settings needs ``LOGIN`` first (``password``);
the ``MEASTRANSFER`` syntax (passed through verbatim from the configuration).
"""

from __future__ import annotations

import re
import socket
import time
from collections.abc import Iterable
from dataclasses import dataclass, field

from drivers.ild_stream import FrameLayout
from rtctl.closing import Closeable
from rtctl.errors import ConfigError, DriverError, SensorCommandError

__all__ = [
    "MEASRATES_KHZ",
    "OUTADD_TOKENS",
    "OUTPUT_KINDS",
    "PROMPT",
    "IldCommandClient",
    "StreamSetup",
    "measrate_token",
]

BACKEND = "optoncdt"
PROMPT = "->"
MEASRATES_KHZ = (1.5, 2.5, 5.0, 10.0, 20.0, 30.0, 49.14)
OUTPUT_KINDS = ("NONE", "RS422", "ETHERNET")
# FrameLayout field -> OUTADD_ETH keyword (manual A 6.5.2.5)
OUTADD_TOKENS = {
    "exposure": "SHUTTER",
    "counter": "COUNTER",
    "timestamp": "TIMESTAMP",
    "temperature": "TEMP",
    "intensity": "INTENSITY",
    "status": "STATE",
    "trigger_count": "TRIGCNT",
}
_CODE = re.compile(r"^([EW])(\d{2,3})\b\s*(.*)$")
_HINT = (
    "check the cable, the sensor's IP address and the command port (23 by default, "
    "unverified), and that no other program holds the sensor's command connection"
)


def measrate_token(khz: float) -> str:
    """The MEASRATE parameter for ``khz``; ConfigError naming the field if the ILD2300
    has no such rate."""
    for rate in MEASRATES_KHZ:
        if isinstance(khz, int | float) and not isinstance(khz, bool) and abs(khz - rate) < 1e-6:
            return "49" if rate == 49.14 else f"{rate:g}"
    raise ConfigError(
        "driver.rig.laser.measrate_khz",
        f"{khz!r} kHz is not an ILD2300 measuring rate; allowed: "
        + ", ".join(f"{r:g}" for r in MEASRATES_KHZ),
    )


@dataclass(frozen=True)
class StreamSetup:
    """What :meth:`IldCommandClient.configure_stream` set and read back."""

    info: dict[str, str]
    measrate_khz: float
    outadd_eth: str
    warnings: list[str] = field(default_factory=list)


class IldCommandClient(Closeable):
    """One command connection to the sensor. Not thread-safe: one command at a time."""

    def __init__(self, host: str, port: int = 23, timeout_s: float = 1.0) -> None:
        self.host = host
        self.port = port
        self.timeout_s = timeout_s
        self.warnings: list[str] = []  # every warning line received, oldest first
        self._sock: socket.socket | None = None

    # -- connection --------------------------------------------------------------------
    def connect(self) -> None:
        if self._sock is not None:
            return
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self.timeout_s)
        except OSError as exc:
            raise DriverError(
                BACKEND,
                f"cannot open the command connection to {self.host}:{self.port}: {exc}",
                hint=_HINT,
            ) from exc
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = sock

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _enter(self) -> None:
        self.connect()

    # -- protocol ----------------------------------------------------------------------
    def command(self, text: str) -> str:
        """Send one command; its reply without echo and prompt (warnings included).

        Raises SensorCommandError on an ``Exx`` reply, DriverError if no prompt arrives
        within ``timeout_s`` or the sensor closes the connection.
        """
        text = text.strip()
        if not text or "\r" in text or "\n" in text or not text.isascii():
            raise ValueError(f"a command is one line of ASCII, got {text!r}")
        self.connect()
        assert self._sock is not None
        self._drain()
        try:
            self._sock.sendall(text.encode("ascii") + b"\r\n")
        except OSError as exc:
            self.close()
            raise DriverError(BACKEND, f"cannot send {text!r}: {exc}", hint=_HINT) from exc
        lines = self._reply_lines(text, self._read_until_prompt(text))
        for line in lines:
            m = _CODE.match(line)
            if m and m.group(1) == "E":
                raise SensorCommandError(BACKEND, text, f"E{m.group(2)}", m.group(3))
            if m:
                self.warnings.append(f"{text}: {line}")
        return "\n".join(lines)

    def _drain(self) -> None:
        """Discard what arrived unasked (a greeting, a stale prompt)."""
        assert self._sock is not None
        self._sock.setblocking(False)
        try:
            while self._sock.recv(4096):
                pass
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            pass  # a dead socket shows up at the send or the read
        finally:
            self._sock.settimeout(self.timeout_s)

    def _read_until_prompt(self, text: str) -> str:
        assert self._sock is not None
        deadline = time.monotonic() + self.timeout_s
        data = b""
        while not data.rstrip().endswith(PROMPT.encode()):
            remaining = deadline - time.monotonic()
            try:
                if remaining <= 0:
                    raise TimeoutError
                self._sock.settimeout(remaining)
                chunk = self._sock.recv(4096)
            except TimeoutError:
                self.close()
                raise DriverError(
                    BACKEND, f"no reply to {text!r} within {self.timeout_s:g} s", hint=_HINT
                ) from None
            except OSError as exc:
                self.close()
                raise DriverError(BACKEND, f"reading the reply to {text!r}: {exc}") from exc
            if not chunk:
                self.close()
                raise DriverError(BACKEND, f"the sensor closed the connection after {text!r}")
            data += chunk
        return data.decode("latin-1").rstrip()[: -len(PROMPT)]

    @staticmethod
    def _reply_lines(text: str, body: str) -> list[str]:
        lines = [ln.strip().removeprefix(PROMPT).strip() for ln in body.splitlines()]
        lines = [ln for ln in lines if ln]
        if lines and " ".join(lines[0].split()).upper() == " ".join(text.split()).upper():
            lines = lines[1:]  # the terminal echo of the command line
        return lines

    # -- typed helpers -----------------------------------------------------------------
    def get_info(self) -> dict[str, str]:
        """GETINFO as a dict (``Name``, ``Serial``, ``Article``, ``Measuring range``...)."""
        info: dict[str, str] = {}
        for line in self.command("GETINFO").splitlines():
            key, sep, value = line.partition(":")
            if sep:
                info[key.strip()] = value.strip()
        return info

    def measrate_khz(self) -> float:
        """The measuring rate in kHz (the sensor's ``49`` read as 49.14)."""
        reply = self.command("MEASRATE")
        tokens = [t for t in reply.replace(",", " ").split() if t.upper() != "MEASRATE"]
        for token in reversed(tokens):
            try:
                khz = float(token)
            except ValueError:
                continue
            return 49.14 if abs(khz - 49.0) < 0.5 else khz
        raise DriverError(BACKEND, f"cannot read a measuring rate from {reply!r}")

    def set_measrate(self, khz: float) -> None:
        """Set the measuring rate; ConfigError before anything is sent if not allowed."""
        self.command(f"MEASRATE {measrate_token(khz)}")

    def set_output(self, kind: str) -> None:
        """Select the measurement output (Ethernet and RS422 exclude each other)."""
        word = kind.strip().upper()
        if word not in OUTPUT_KINDS:
            raise ConfigError(
                "driver.rig.laser.output", f"{kind!r}; allowed: {', '.join(OUTPUT_KINDS)}"
            )
        self.command(f"OUTPUT {word}")

    def set_ethernet_fields(self, fields: FrameLayout | Iterable[str]) -> str:
        """OUTADD_ETH for the optional values of ``fields``; the parameter sent."""
        layout = fields if isinstance(fields, FrameLayout) else FrameLayout(tuple(fields))
        tokens = [OUTADD_TOKENS[f] for f in layout.fields if f in OUTADD_TOKENS]
        param = " ".join(tokens) if tokens else "NONE"
        self.command(f"OUTADD_ETH {param}")
        return param

    def login(self, password: str) -> None:
        """LOGIN to the PROFESSIONAL user level (needed for writing settings: unverified)."""
        self.command(f"LOGIN {password}")

    def configure_stream(
        self,
        layout: FrameLayout,
        measrate_khz: float,
        *,
        output: str = "ETHERNET",
        meastransfer: str | None = None,
        password: str | None = None,
    ) -> StreamSetup:
        """What the rig needs at open: Ethernet output, the rate, the frame's fields,
        optionally the transfer mode; then reads the rate back. Everything is validated
        before the first command is sent."""
        measrate_token(measrate_khz)
        if output.strip().upper() not in OUTPUT_KINDS:
            raise ConfigError(
                "driver.rig.laser.output", f"{output!r}; allowed: {', '.join(OUTPUT_KINDS)}"
            )
        first_warning = len(self.warnings)
        info = self.get_info()
        if password is not None:
            self.login(password)
        self.set_output(output)
        self.set_measrate(measrate_khz)
        outadd = self.set_ethernet_fields(layout)
        if meastransfer:
            self.command(f"MEASTRANSFER {meastransfer}")
        got = self.measrate_khz()
        if abs(got - measrate_khz) > 1e-3:
            raise DriverError(
                BACKEND,
                f"asked for {measrate_khz:g} kHz, the sensor reports {got:g} kHz",
                hint="check the sensor's user level (LOGIN) and its web interface settings",
            )
        return StreamSetup(info, got, outadd, self.warnings[first_warning:])
