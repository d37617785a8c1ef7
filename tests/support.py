"""Shared test constants and helpers (tests/conftest.py holds the shared fixtures): a loop
that never trips on this VM's timing unless a test means it to, no RT privileges, and the
ways the daemon and child interpreters are started."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any, NamedTuple

from rtctl.config import NO_TIMING_TRIPS
from rtctl.rt.realtime import NO_REALTIME

__all__ = [
    "LENIENT",
    "LENIENT_LOOP",
    "LENIENT_TOML",
    "NO_RT",
    "REPO",
    "CurveKeys",
    "curve_keys",
    "run_python",
    "serve",
]

REPO = Path(__file__).resolve().parents[1]
NO_RT = NO_REALTIME
LENIENT_LOOP: dict[str, Any] = dict(NO_TIMING_TRIPS)  # the [loop] table's entries
LENIENT: dict[str, Any] = {"loop": LENIENT_LOOP}  # a config mapping
LENIENT_TOML = "[loop]\n" + "".join(f"{k} = {v}\n" for k, v in LENIENT_LOOP.items())
# How long a test waits for a daemon's READY=1: it compiles the paced loop first, which
# took 78-146 s of CPU on this 2-core VM under load (issue 16 is to cache it). A bound,
# not a sleep: a daemon that never gets ready still fails the test.
READY_TIMEOUT_S = 300.0


def serve(
    tmp: Path, config: str, run_dir: Path | None = None, **env_extra: str
) -> tuple[subprocess.Popen[str], socket.socket]:
    """Start ``rtctl serve`` on ``config`` (written to tmp/rtctl.toml) as systemd would:
    with NOTIFY_SOCKET at tmp/notify.sock, bound here (recv times out after READY_TIMEOUT_S),
    and the runtime directory ``run_dir`` (default tmp/run). stdout and stderr are pipes (text)."""
    tmp.mkdir(parents=True, exist_ok=True)
    (tmp / "rtctl.toml").write_text(config)
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp / "notify.sock"))
    notify.settimeout(READY_TIMEOUT_S)
    env = dict(os.environ, RTCTL_RUNTIME_DIR=str(run_dir or tmp / "run"), **env_extra)
    env["NOTIFY_SOCKET"] = str(tmp / "notify.sock")
    cmd = [sys.executable, "-m", "rtctl.cli", "serve", "--config", str(tmp / "rtctl.toml")]
    pipe = subprocess.PIPE
    return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=pipe, stderr=pipe, text=True), notify


class CurveKeys(NamedTuple):
    """Key files made by :func:`curve_keys` (paths as zmq.auth returns them)."""

    server_public: str
    server_secret: str
    client_public: str
    client_secret: str
    clients_dir: Path  # holds the client's public key: the daemon's curve_clients_dir


def curve_keys(tmp: Path) -> CurveKeys:
    """A server and a client CURVE key pair under tmp/keys, the client authorised."""
    import zmq.auth

    keys, clients = tmp / "keys", tmp / "clients"
    keys.mkdir()
    clients.mkdir()
    server_pub, server_sec = zmq.auth.create_certificates(str(keys), "server")
    client_pub, client_sec = zmq.auth.create_certificates(str(keys), "client")
    (clients / "client.key").write_text(Path(client_pub).read_text())
    return CurveKeys(server_pub, server_sec, client_pub, client_sec, clients)


def run_python(
    code: str, *args: str, timeout_s: float, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    """``python -c code args...`` in the repository, output captured as text; the caller
    checks the return code (a timeout raises subprocess.TimeoutExpired)."""
    cmd = [sys.executable, "-c", code, *args]
    return subprocess.run(
        cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout_s, check=False
    )
