"""Where the daemon's sockets live, who may reach them, and which endpoints need CURVE.

By default both channels are IPC sockets in the service's runtime directory, so the file
permissions of that directory decide who may command the actuator: the daemon refuses a
directory that is not its own or that others may write (``check_runtime_dir``), since
anyone who can write it can replace ``cmd.sock``. Loopback TCP is allowed without keys;
anything else is reachable from the network and must be encrypted and authenticated
(CURVE), or the daemon refuses to start. Keys, once configured, guard every TCP endpoint,
loopback included (rtctl.service.server.resolve_endpoints).
"""

from __future__ import annotations

import ipaddress
import os
import stat
from pathlib import Path

from rtctl.errors import ConfigError

__all__ = [
    "TELEMETRY_ENV",
    "check_runtime_dir",
    "default_endpoint",
    "ipc_path",
    "needs_curve",
    "remove_stale_sockets",
    "runtime_dir",
]

_NAMES = {"cmd": "cmd.sock", "telemetry": "telemetry.sock"}
TELEMETRY_ENV = "RTCTL_TELEMETRY"  # overrides the default telemetry endpoint of clients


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


def ipc_path(endpoint: str) -> Path | None:
    """The socket file of an ``ipc://`` endpoint; None for any other transport."""
    return Path(endpoint[len("ipc://") :]) if endpoint.startswith("ipc://") else None


def _fix(path: Path) -> str:
    import grp
    import pwd

    uid, gid = os.geteuid(), os.getegid()
    try:
        owner = f"{pwd.getpwuid(uid).pw_name}:{grp.getgrgid(gid).gr_name}"
    except KeyError:  # no name for the id (a container): the numbers do as well
        owner = f"{uid}:{gid}"
    return f"fix: chown {owner} {path} && chmod 0750 {path}"


def check_runtime_dir(path: Path) -> None:
    """Create the directory of the daemon's sockets and lock (mode 0750: members of its
    group may connect) if it is missing, and refuse one that others control: a symlink
    (whoever owns the link can point it elsewhere), not a directory, owned by another
    user than the daemon's, or writable by its group or by everyone (who could then
    replace ``cmd.sock`` with their own). ConfigError with the fix in the message."""
    try:
        path.mkdir(mode=0o750, parents=True)
    except FileExistsError:
        pass
    except OSError as exc:
        raise ConfigError("runtime directory", f"cannot create {path}: {exc}") from None
    st = path.lstat()
    problem = None
    if stat.S_ISLNK(st.st_mode):
        problem = f"is a symlink (to {os.readlink(path)}): use the directory itself"
    elif not stat.S_ISDIR(st.st_mode):
        problem = "is not a directory"
    elif st.st_uid != os.geteuid():
        problem = f"is owned by uid {st.st_uid}, not by this daemon's uid {os.geteuid()}"
    elif st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        mode = stat.S_IMODE(st.st_mode)
        problem = f"has mode {mode:04o}: others may write it and replace the daemon's sockets"
    if problem is not None:
        raise ConfigError("runtime directory", f"{path} {problem}; {_fix(path)}")


def remove_stale_sockets(paths: list[Path]) -> None:
    """Remove the socket files a daemon that was killed (SIGKILL) left behind. Call it only
    while holding their directory's instance lock: then no live daemon is behind them.
    Anything else at one of these paths (a regular file, a symlink, a directory) is
    refused, and then nothing is removed: ZeroMQ's bind would unlink whatever it found."""
    stale = []
    for path in paths:
        try:
            st = path.lstat()
        except FileNotFoundError:
            continue
        if not stat.S_ISSOCK(st.st_mode):
            kind = "a symlink" if stat.S_ISLNK(st.st_mode) else "not a socket"
            raise ConfigError(
                "runtime directory",
                f"{path} is {kind}: move it away, the daemon binds its socket there",
            )
        stale.append(path)
    for path in stale:
        path.unlink()
