"""Who may reach the daemon (issue 11, item 5): CURVE keys are honoured on every TCP
endpoint, loopback included, and are never half-configured or configured for nothing;
the runtime directory that holds the IPC sockets must be the daemon's own and writable
by it alone."""

from __future__ import annotations

import os
import signal
import socket
import stat
import sys
import threading
import traceback
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zmq
import zmq.auth
from support import curve_keys
from test_daemon_instance import SIM, Proc, _start

from rtctl.client import Client
from rtctl.config import ServiceConfig
from rtctl.errors import ConfigError, ServiceUnavailableError
from rtctl.schema import replace

# A daemon here may judge its margins: their kernels are compiled first (conftest.py).
pytestmark = pytest.mark.usefixtures("margin_kernels")

KEYS = ("service.curve_secret_key_file", "service.curve_clients_dir")


def _svc(**fields: Any) -> ServiceConfig:
    svc: ServiceConfig = replace(ServiceConfig(), fields)
    return svc


# --- CURVE: configuration ------------------------------------------------------------


@pytest.mark.parametrize(("given", "missing"), [(KEYS[0], KEYS[1]), (KEYS[1], KEYS[0])])
@pytest.mark.parametrize("endpoint", ["tcp://127.0.0.1:5599", "tcp://0.0.0.0:5599", ""])
def test_half_a_key_pair_is_refused_naming_the_missing_field(
    given: str, missing: str, endpoint: str
) -> None:
    from rtctl.service.server import resolve_endpoints

    svc = _svc(**{given.split(".")[1]: "/etc/rtctl/x", "command_endpoint": endpoint})
    with pytest.raises(ConfigError) as info:
        resolve_endpoints(svc)
    assert info.value.field == missing and given in info.value.reason


def test_keys_with_only_ipc_endpoints_are_refused_not_ignored(tmp_path: Path) -> None:
    from rtctl.service.server import resolve_endpoints

    svc = _svc(curve_secret_key_file="/k", curve_clients_dir="/c")
    with pytest.raises(ConfigError) as info:
        resolve_endpoints(svc)  # the defaults: two ipc:// endpoints
    assert info.value.field == KEYS[0] and "no endpoint is tcp://" in info.value.reason
    mixed = _svc(
        curve_secret_key_file="/k", curve_clients_dir="/c", telemetry_endpoint="tcp://[::1]:1"
    )
    assert resolve_endpoints(mixed)[1] == "tcp://[::1]:1"


def test_keys_apply_to_every_tcp_endpoint_loopback_included() -> None:
    from rtctl.service.server import uses_curve

    keyed = _svc(curve_secret_key_file="/k", curve_clients_dir="/c")
    for ep in ("tcp://127.0.0.1:1", "tcp://localhost:1", "tcp://[::1]:1", "tcp://10.0.0.1:1"):
        assert uses_curve(ep, keyed) and not uses_curve(ep, ServiceConfig())
    assert not uses_curve("ipc:///run/rtctl/cmd.sock", keyed)


# --- CURVE: a real daemon on loopback ------------------------------------------------


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port: int = probe.getsockname()[1]
        return port


def _first_stats(sub: zmq.Socket[bytes], timeout_ms: int) -> dict[str, Any] | None:
    if not sub.poll(timeout_ms):
        return None
    _, body = sub.recv_multipart()
    stats: dict[str, Any] = msgpack.unpackb(body, raw=False)
    return stats


def test_curve_keys_on_loopback_are_honoured(tmp_path: Path) -> None:
    """Both channels on loopback TCP with keys: a client without them gets no command
    answered and no telemetry; a client with an authorised key gets both."""
    server_pub, server_sec, _, client_sec, clients = curve_keys(tmp_path)
    cmd, tel = f"tcp://127.0.0.1:{_free_port()}", f"tcp://127.0.0.1:{_free_port()}"
    config = SIM.replace(
        "[service]\n",
        f'[service]\ncommand_endpoint = "{cmd}"\ntelemetry_endpoint = "{tel}"\n'
        f'curve_secret_key_file = "{server_sec}"\ncurve_clients_dir = "{clients}"\n',
    )
    daemon = _start(tmp_path / "d", config, tmp_path / "run")
    outcome: list[str] = []
    spub, _ = zmq.auth.load_certificate(server_pub)
    cpub, csec = zmq.auth.load_certificate(client_sec)
    assert csec is not None

    def exchange() -> None:
        with Client(cmd, 1.0) as c:
            try:
                c.ping()  # no keys: the handshake never completes, nothing is answered
                outcome.append("command answered without keys")
            except ServiceUnavailableError:
                outcome.append("refused")
        with Client(cmd, 5.0, spub, (cpub, csec)) as c:
            outcome.append("pong" if c.ping()["pong"] else "no pong")
        ctx = zmq.Context.instance()
        for keyed in (False, True):
            with ctx.socket(zmq.SUB) as sub:
                sub.linger = 0
                if keyed:
                    sub.curve_serverkey = spub
                    sub.curve_publickey = cpub
                    sub.curve_secretkey = csec
                sub.setsockopt(zmq.SUBSCRIBE, b"stats")
                sub.connect(tel)
                stats = _first_stats(sub, 3000 if keyed else 1000)  # 4 Hz when allowed
                outcome.append(f"stats {'keyed' if keyed else 'unkeyed'} {stats is not None}")

    try:
        daemon.wait_ready()
        worker = threading.Thread(target=exchange, daemon=True)
        worker.start()
        worker.join(60.0)  # bounded: a stuck handshake fails the test, never hangs it
        if worker.is_alive():
            frame = sys._current_frames().get(worker.ident or 0)
            pytest.fail(f"stuck after {outcome} at:\n{''.join(traceback.format_stack(frame))}")
        assert outcome == ["refused", "pong", "stats unkeyed False", "stats keyed True"]
    finally:
        daemon.proc.send_signal(signal.SIGTERM)
        code, err = daemon.finish()
    assert code == 0, err


# --- the runtime directory -----------------------------------------------------------


def test_a_missing_runtime_directory_is_created_0750(tmp_path: Path) -> None:
    from rtctl.protocol.endpoints import check_runtime_dir

    run = tmp_path / "a" / "run"
    old = os.umask(0o002)  # even a lax umask gives no write access to others
    try:
        check_runtime_dir(run)
    finally:
        os.umask(old)
    assert stat.S_IMODE(run.stat().st_mode) == 0o750
    check_runtime_dir(run)  # an existing good one is used as it is


@pytest.mark.parametrize("mode", [0o777, 0o770, 0o1777, 0o757])
def test_a_runtime_directory_others_may_write_is_refused_with_the_fix(
    tmp_path: Path, mode: int
) -> None:
    from rtctl.protocol.endpoints import check_runtime_dir

    run = tmp_path / "run"
    run.mkdir()
    run.chmod(mode)
    with pytest.raises(ConfigError) as info:
        check_runtime_dir(run)
    assert f"mode {mode:04o}" in info.value.reason
    assert f"&& chmod 0750 {run}" in info.value.reason and "chown " in info.value.reason


@pytest.mark.skipif(os.geteuid() != 0, reason="making a directory another user owns needs root")
def test_a_runtime_directory_owned_by_another_user_is_refused(tmp_path: Path) -> None:
    from rtctl.protocol.endpoints import check_runtime_dir

    run = tmp_path / "run"
    run.mkdir(mode=0o750)
    os.chown(run, 65534, 65534)
    with pytest.raises(ConfigError) as info:
        check_runtime_dir(run)
    assert "owned by uid 65534" in info.value.reason and "chown " in info.value.reason


def test_a_symlinked_runtime_directory_is_refused(tmp_path: Path) -> None:
    from rtctl.protocol.endpoints import check_runtime_dir

    real = tmp_path / "real"
    real.mkdir(mode=0o750)
    (tmp_path / "run").symlink_to(real)
    with pytest.raises(ConfigError, match="is a symlink"):
        check_runtime_dir(tmp_path / "run")


def test_serve_refuses_a_world_writable_runtime_directory_and_binds_nothing(
    tmp_path: Path,
) -> None:
    run = tmp_path / "run"
    run.mkdir()
    run.chmod(0o777)
    daemon: Proc = _start(tmp_path, SIM, run)
    code, err = daemon.finish()
    assert code == 2, err  # a configuration problem: the unit does not restart it
    assert f"rtctl: invalid runtime directory: {run} has mode 0777" in err
    assert f"chmod 0750 {run}" in err and "Traceback" not in err
    assert list(run.iterdir()) == []


@pytest.mark.parametrize("problem", ["port in use", "no key file", "no clients dir"])
def test_an_endpoint_or_key_that_cannot_be_used_is_a_clean_configuration_error(
    tmp_path: Path, problem: str
) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        keys = tmp_path / "keys"
        keys.mkdir()
        _, server_sec = zmq.auth.create_certificates(str(keys), "server")
        key_file, clients = Path(server_sec), keys
        expected = ("service.command_endpoint", f"cannot bind tcp://127.0.0.1:{port}")
        if problem == "no key file":
            key_file = tmp_path / "missing.key_secret"
            expected = (KEYS[0], str(key_file))
        elif problem == "no clients dir":
            clients = tmp_path / "missing"
            expected = (KEYS[1], f"{clients}: no such directory")
        config = SIM.replace(
            "[service]\n",
            f'[service]\ncommand_endpoint = "tcp://127.0.0.1:{port}"\n'
            f'curve_secret_key_file = "{key_file}"\ncurve_clients_dir = "{clients}"\n',
        )
        daemon = _start(tmp_path / "d", config, tmp_path / "run")
        code, err = daemon.finish()
    assert code == 2, err
    assert f"rtctl: invalid {expected[0]}" in err and expected[1] in err
    assert "Traceback" not in err
