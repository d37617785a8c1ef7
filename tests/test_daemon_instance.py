"""One daemon per runtime directory (issue 11, item 3), with real processes.

A first ``rtctl serve`` runs; a second one on the same runtime directory must exit 1
naming the first's PID and touch nothing of it; a daemon whose driver cannot open must
exit 1 without a traceback and without binding anything; and after a SIGKILL the socket
files left behind are removed at the next start, but only if they are sockets.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from support import LENIENT_TOML, READY_TIMEOUT_S, REPO, serve

from rtctl.client import Client

# A daemon here may judge its margins: their kernels are compiled first (conftest.py).
pytestmark = pytest.mark.usefixtures("margin_kernels")

SIM = (
    LENIENT_TOML
    + """
[service]
start_mode = "closed_loop"
start_armed = true

[trajectory]
kind = "hold"
offset_um = 5.0
"""
)
SOCKETS = ("cmd.sock", "telemetry.sock")


@dataclass
class Proc:
    proc: subprocess.Popen[str]
    notify: socket.socket
    run_dir: Path

    @property
    def cmd(self) -> str:
        return f"ipc://{self.run_dir}/cmd.sock"

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> None:
        """Until READY=1 (compiling the loop takes a few seconds), or fail with stderr."""
        self.notify.settimeout(timeout_s)
        try:
            while b"READY=1" not in self.notify.recv(4096):
                pass
        except TimeoutError:
            self.proc.kill()
            pytest.fail(f"no READY=1: {self.proc.communicate(timeout=10)}")

    def finish(self, timeout_s: float = 30.0) -> tuple[int, str]:
        """(exit status, stderr) once it exits by itself; killed (and failed) if it does
        not within the timeout."""
        try:
            _, err = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate(timeout=10)
            pytest.fail(f"still running after {timeout_s:g} s: {err}")
        finally:
            self.notify.close()
        return self.proc.returncode, err


def _start(tmp: Path, config: str, run_dir: Path) -> Proc:
    return Proc(*serve(tmp, config, run_dir), run_dir)


def _identity_of(path: Path) -> tuple[int, int]:
    """Inode and change time: a re-created file differs at least in the second (the file
    system may give it the inode just freed)."""
    st = os.lstat(path)
    return st.st_ino, st.st_ctime_ns


def _identity(run_dir: Path) -> dict[str, tuple[int, int]]:
    return {name: _identity_of(run_dir / name) for name in SOCKETS}


@pytest.fixture(scope="module")
def first(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Proc]:
    tmp = tmp_path_factory.mktemp("first")
    daemon = _start(tmp, SIM, tmp / "run")
    daemon.wait_ready()
    yield daemon
    if daemon.proc.poll() is None:
        daemon.proc.kill()
        daemon.proc.communicate(timeout=10)
    daemon.notify.close()


def test_a_second_daemon_exits_naming_the_first_and_leaves_it_untouched(
    first: Proc, tmp_path: Path
) -> None:
    before = _identity(first.run_dir)
    with Client(first.cmd, 5.0) as c:
        assert c.status()["armed"] is True
    second = _start(tmp_path, SIM, first.run_dir)
    code, err = second.finish()
    assert code == 1, err
    assert f"another rtctl daemon (pid {first.proc.pid}) holds {first.run_dir}/rtctl.lock" in err
    assert "stop it first" in err
    assert "Traceback" not in err
    assert _identity(first.run_dir) == before  # neither removed nor re-created
    with Client(first.cmd, 5.0) as c:  # the first still answers, and can be made safe
        assert c.status()["state"] == "running"
        c.safe_off()
        st = c.status()
    assert st["mode"] == "off" and st["armed"] is False
    assert (first.run_dir / "rtctl.lock").read_text().strip() == str(first.proc.pid)


def test_a_driver_that_cannot_open_exits_1_cleanly_and_binds_nothing(tmp_path: Path) -> None:
    config = (REPO / "examples" / "rig-pci1710.toml").read_text()
    config = config.replace('"/dev/comedi0"', f'"{tmp_path}/no-such-comedi0"')
    assert "no-such-comedi0" in config
    daemon = _start(tmp_path, config, tmp_path / "run")
    code, err = daemon.finish()
    assert code == 1, err
    assert "Traceback" not in err and "cannot join thread" not in err
    assert "ERROR rtctl.daemon: comedi:" in err  # the DriverError's message, and only that
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["rtctl.lock"]


def test_stale_sockets_after_sigkill_are_removed_and_nothing_else_is(
    first: Proc, tmp_path: Path
) -> None:
    run = first.run_dir
    first.proc.send_signal(signal.SIGKILL)
    first.proc.communicate(timeout=10)
    assert all((run / n).is_socket() for n in SOCKETS)  # left behind
    precious = tmp_path / "precious"
    precious.write_text("not yours")
    stale = _identity(run)["cmd.sock"]
    (run / "telemetry.sock").unlink()
    for i, make in enumerate((lambda p: p.symlink_to(precious), lambda p: p.write_text("a file"))):
        make(run / "telemetry.sock")
        daemon = _start(tmp_path / f"refused{i}", SIM, run)
        code, err = daemon.finish()
        assert code == 2, err  # a configuration problem: systemd does not restart it
        assert f"{run}/telemetry.sock is" in err and "move it away" in err
        assert _identity_of(run / "cmd.sock") == stale  # nothing removed
        assert precious.read_text() == "not yours"
        (run / "telemetry.sock").unlink()
    daemon = _start(tmp_path / "again", SIM, run)
    try:
        daemon.wait_ready()
        assert _identity_of(run / "cmd.sock") != stale  # the stale one replaced
        with Client(daemon.cmd, 5.0) as c:
            assert c.status()["state"] == "running"
        daemon.proc.send_signal(signal.SIGTERM)
        code, err = daemon.finish()
        assert code == 0, err
    finally:
        if daemon.proc.poll() is None:
            daemon.proc.kill()
            daemon.proc.communicate(timeout=10)


def test_the_instance_lock_names_its_holder_and_is_free_once_released(tmp_path: Path) -> None:
    from rtctl.errors import ConfigError
    from rtctl.service.daemon import AlreadyRunningError, InstanceLock

    held = InstanceLock(tmp_path)
    held.acquire()
    with pytest.raises(AlreadyRunningError, match=rf"\(pid {os.getpid()}\) holds {tmp_path}"):
        InstanceLock(tmp_path).acquire()  # flock: per open file, so also within a process
    held.release()
    again = InstanceLock(tmp_path)
    again.acquire()
    again.release()
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "rtctl.lock").mkdir()
    with pytest.raises(ConfigError, match="cannot open"):
        InstanceLock(tmp_path / "d").acquire()
