"""Where the daemon's sockets live, and which endpoints need CURVE.

By default both channels are IPC sockets in the service's runtime directory, so the file
permissions of that directory decide who may command the actuator. Loopback TCP is
allowed as it is; anything else is reachable from the network and must be encrypted and
authenticated (CURVE), or the daemon refuses to start.
"""

from __future__ import annotations

import ipaddress
import os
from pathlib import Path

from rtctl.errors import ConfigError

__all__ = ["default_endpoint", "needs_curve", "runtime_dir"]

_NAMES = {"cmd": "cmd.sock", "telemetry": "telemetry.sock"}


def runtime_dir() -> Path:
    """$RTCTL_RUNTIME_DIR, else systemd's $RUNTIME_DIRECTORY, else $XDG_RUNTIME_DIR/rtctl,
    else /tmp/rtctl-<uid>."""
    for var in ("RTCTL_RUNTIME_DIR", "RUNTIME_DIRECTORY"):
        value = os.environ.get(var)
        if value:
            return Path(value.split(":")[0])
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg:
        return Path(xdg) / "rtctl"
    return Path(f"/tmp/rtctl-{os.getuid()}")


def default_endpoint(kind: str) -> str:
    """``ipc://<runtime dir>/cmd.sock`` or ``.../telemetry.sock``."""
    return f"ipc://{runtime_dir() / _NAMES[kind]}"


def needs_curve(endpoint: str, field: str) -> bool:
    """True for a TCP endpoint that is not loopback; ConfigError for a malformed one."""
    if endpoint.startswith(("ipc://", "inproc://")):
        return False
    if not endpoint.startswith("tcp://"):
        raise ConfigError(field, f"{endpoint!r}: allowed ipc://PATH, tcp://HOST:PORT")
    host = endpoint[len("tcp://") :].rsplit(":", 1)[0].strip("[]")
    if host in ("localhost", "lo"):
        return False
    try:
        return not ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name or an interface: not provably loopback
        return True
