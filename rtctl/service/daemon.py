"""``rtctl serve``: the service. The engine on a driver, the command server, the telemetry
publisher, systemd notification, and the shutdown that leaves the actuator safe.

* READY=1 is sent once the loop ticks; STATUS= carries a one-line summary every second.
* WATCHDOG=1 is sent only while the loop's tick counter advances, so systemd restarts a
  service whose loop is stuck even though its Python threads still answer.
* SIGTERM/SIGINT: mode off (the loop ramps the output to its safe value at the slew
  limit), wait until it is there, stop the loop, make the driver safe, close it, exit 0.
* Once the loop ticks, the loop's margins on the configured trajectory are judged in a
  background thread at the lowest CPU priority (rtctl.physics.margins.margin_warning: on
  the sim backend's plant, else on the controller's model), and a delay margin under one
  sample, or a loop predicted unstable, is logged as a WARNING. Not before READY: on a cold
  kernel cache the analysis compiles for tens of seconds, which must delay neither the
  first tick nor systemd's start timeout. A daemon thread, no child process: it never
  holds up the shutdown.
* A trip leaves the output safe and the process serving status, so an operator can see
  why and clear it.
* One daemon per runtime directory. Before anything is bound, the directory of the IPC
  endpoints (or the runtime directory, for TCP only) is checked (its owner and mode) and
  locked (``rtctl.lock``, flock, held for the process's life, the PID written in it). A
  second daemon finds the lock taken and exits 1 naming the first's PID, having touched
  nothing. Then the driver is opened, and only then are the sockets bound: a daemon that
  cannot drive the hardware never takes the endpoints. Socket files a killed daemon left
  behind are removed under the lock, and only if they are sockets.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import signal
import threading
import time
from pathlib import Path
from types import FrameType
from typing import Any

import zmq

from rtctl.config import RtctlConfig
from rtctl.driver.base import Driver
from rtctl.engine.engine import Engine
from rtctl.errors import AlreadyRunningError, ConfigError, DriverError, EngineError
from rtctl.kernels.layout import LP_SAFE_V
from rtctl.protocol.endpoints import check_runtime_dir, ipc_path, remove_stale_sockets, runtime_dir
from rtctl.service.sdnotify import Heartbeat, Notifier
from rtctl.service.server import (
    CommandServer,
    TelemetryPublisher,
    resolve_endpoints,
    start_authenticator,
)

__all__ = ["AlreadyRunningError", "Daemon", "InstanceLock"]

_log = logging.getLogger("rtctl.daemon")
_margin_log = logging.getLogger("rtctl.margins")
_STATUS_PERIOD_S = 1.0
LOCK_NAME = "rtctl.lock"


class InstanceLock:
    """``<dir>/rtctl.lock``: an exclusive flock held while the process lives (the kernel
    releases it when the process ends, however it ends), with the holder's PID inside."""

    def __init__(self, directory: Path) -> None:
        self.path = directory / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> None:
        """Take the lock without waiting; AlreadyRunningError naming the holder if taken."""
        flags = os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC
        try:
            fd = os.open(self.path, flags, 0o644)
        except OSError as exc:  # a directory or a symlink by that name, a read-only mount
            raise ConfigError("runtime directory", f"cannot open {self.path}: {exc}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise AlreadyRunningError(
                f"another rtctl daemon (pid {holder}) holds {self.path}: stop it first "
                "(systemctl stop rtctl, or rtctl safe-off then kill it), or give this one "
                "another runtime directory (RTCTL_RUNTIME_DIR) and endpoints"
            ) from None
        except BaseException:
            os.close(fd)
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd

    def release(self) -> None:
        """Unlock (the file stays: removing it would let two daemons lock two files)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def _socket_dirs(endpoints: tuple[str, ...]) -> tuple[list[Path], list[Path]]:
    """(directories to check and lock, IPC socket files): the directories of the IPC
    endpoints, or the runtime directory when every endpoint is TCP."""
    sockets = [p for p in (ipc_path(ep) for ep in endpoints) if p is not None]
    dirs = list(dict.fromkeys(p.parent for p in sockets)) or [runtime_dir()]
    return dirs, sockets


class Daemon:
    """One service instance. ``run()`` blocks until a stop signal (or ``request_stop``)."""

    def __init__(self, cfg: RtctlConfig, driver: Driver) -> None:
        self.cfg = cfg
        self.driver = driver
        self.cmd_endpoint, self.tel_endpoint = resolve_endpoints(cfg.service)
        svc = cfg.service
        self.engine = Engine(
            cfg, driver, cfg.trajectory, mode=svc.start_mode, armed=svc.start_armed
        )
        self.notifier = Notifier.from_env()
        self._stop = threading.Event()
        self._locks: list[InstanceLock] = []
        self._margins: threading.Thread | None = None
        self.exit_code = 0

    def request_stop(self, *_: Any) -> None:
        self._stop.set()

    def _install_signals(self) -> None:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, self._on_signal)
            signal.signal(signal.SIGINT, self._on_signal)

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        _log.info("signal %d: shutting down", signum)
        self._stop.set()

    def summary(self) -> str:
        st = self.engine.status()
        stats = self.engine.stats()
        trip = (
            f", TRIPPED ({st.trip_reason} at tick {st.trip_tick})"
            if st.trip_reason != "none"
            else ""
        )
        return (
            f"{st.state}, mode {st.mode}{' armed' if st.armed else ' disarmed'}{trip}; "
            f"tick {st.tick}, late p99 {stats.late_p99_us:.0f} us, missed "
            f"{100 * stats.missed_fraction:.2f} %"
        )

    def run(self) -> int:
        """Serve until stopped; the process exit code. A start refused for a reason a
        restart may cure (another daemon, a driver that cannot open, a loop that does not
        start) is logged and gives 1; a configuration error (ConfigError) propagates."""
        self._install_signals()
        try:
            self._claim_runtime_dirs()
            if not self.driver.is_open:
                self.driver.open()  # before any socket: a daemon that cannot drive, binds nothing
            return self._serve()
        except (AlreadyRunningError, DriverError, EngineError) as exc:
            _log.error("%s", exc)
            return 1
        finally:
            for lock in self._locks:
                lock.release()

    def _start_margin_check(self) -> None:
        self._margins = threading.Thread(
            target=self._check_margins, name="rtctl-margins", daemon=True
        )
        self._margins.start()

    def abandon_margin_check(self) -> bool:
        """True if the margin check is still running (compiling, on a cold cache) when the
        daemon is done: the caller then leaves with os._exit, since interpreter shutdown
        beside a thread inside LLVM is not safe. The output is safe by then, the driver
        closed and the sockets gone."""
        if self._margins is None or not self._margins.is_alive():
            return False
        _margin_log.info("the margin check was still running at exit: abandoned")
        return True

    def _check_margins(self) -> None:
        """Log the load-time margin warning. Advisory: an analysis that fails is logged
        and the daemon serves anyway (the loop's own trips still guard the beam)."""
        with contextlib.suppress(OSError):  # nice 19 for this thread only (a Linux task)
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
        from rtctl.physics.margins import margin_warning

        try:
            warning = margin_warning(self.cfg, self.cfg.trajectory, self.driver.simulated_plant())
        except Exception as exc:  # a failed analysis must not stop the service
            _margin_log.warning("the margin check failed (%s: %s)", type(exc).__name__, exc)
            return
        if warning:
            _margin_log.warning("%s", warning)

    def _claim_runtime_dirs(self) -> None:
        """Check and lock every directory the daemon's sockets live in, then remove the
        socket files a killed daemon left there (safe: no live daemon holds the lock)."""
        dirs, sockets = _socket_dirs((self.cmd_endpoint, self.tel_endpoint))
        for d in dirs:
            check_runtime_dir(d)
            lock = InstanceLock(d)
            lock.acquire()
            self._locks.append(lock)
        remove_stale_sockets(sockets)

    def _serve(self) -> int:
        ctx: zmq.Context[Any] = zmq.Context()
        server: CommandServer | None = None
        publisher: TelemetryPublisher | None = None
        auth = None
        try:
            auth = start_authenticator(ctx, self.cfg.service)
            server = CommandServer(ctx, self.engine, self.cmd_endpoint, self.cfg.service)
            publisher = TelemetryPublisher(ctx, self.engine, self.tel_endpoint, self.cfg.service)
            self.engine.start()
            server.start()
            publisher.start()
            _log.info("serving: commands %s, telemetry %s", self.cmd_endpoint, self.tel_endpoint)
            self.notifier.ready(self.summary())
            self._start_margin_check()
            self._supervise()
        finally:
            self._shutdown(server, publisher)
            if auth is not None:
                auth.stop()
            ctx.destroy(linger=0)  # closes any socket left open: term() alone could block
        return self.exit_code

    def _supervise(self) -> None:
        beat = Heartbeat(self.notifier, lambda: self.engine.status().tick)
        ping = self.notifier.watchdog_interval_s or _STATUS_PERIOD_S
        period = min(ping, _STATUS_PERIOD_S)
        next_status = 0.0
        while not self._stop.wait(period):
            if not self.engine.running and self.engine.error is not None:
                _log.error("the loop died: %s", self.engine.error)
                self.exit_code = 1
                return
            beat.maybe_ping()
            now = time.monotonic()
            if now >= next_status:
                next_status = now + _STATUS_PERIOD_S
                self.notifier.status(self.summary())

    def _shutdown(self, server: CommandServer | None, publisher: TelemetryPublisher | None) -> None:
        self.notifier.stopping("ramping the output to its safe value")
        engine = self.engine
        if engine.running:
            seq = engine.set_mode("off")  # the loop ramps at the slew limit
            tick = engine.applied_tick(seq, 1.0)
            deadline = time.monotonic() + self.cfg.service.shutdown_timeout_s
            while tick is not None and time.monotonic() < deadline:
                if engine.status().output_v == engine.limits[LP_SAFE_V]:
                    break
                engine.wait_for("tick", engine.status().tick + 20, 0.1)
        for worker in (server, publisher):
            if worker is not None:
                worker.stop()
        try:
            engine.stop(timeout_s=2.0)
        finally:
            if self.driver.is_open:
                try:
                    self.driver.safe()
                finally:  # a card that fails its safe write is still released
                    self.driver.close()
