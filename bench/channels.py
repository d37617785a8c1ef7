"""The service's channels, measured on a daemon running the simulated plant.

    python bench/channels.py [--seconds 60] [--commands 500] [--interval-ms 10] [--json]

* command round trip (ping) and time-to-apply (set_trajectory: the reply comes once the
  loop took the change), p50, p99 and max, from a separate client process's point of view,
  one request every ``--interval-ms``; next to them, the baseline: a bare pyzmq
  DEALER -> ROUTER echo (the daemon's socket pattern, the same request bytes as ping) in
  a third process, its requests interleaved with the daemon's pings in the same run, so a
  shared machine's load weighs on both alike; measured once the daemon's margin check
  (compiling after READY on a cold cache) has gone quiet;
* the same beside a Python thread that never waits (as that margin check is): a command
  server on an engine in a process of its own, with a busy thread, after the daemon
  ended: what the GIL costs a request (issue 16's "GIL held by another thread");
* full-rate telemetry over N seconds: rows received, sequence gaps, rows the ring or the
  socket dropped, and the CPU the telemetry thread used (its OS thread is named
  rtctl-telemetry; utime + stime from /proc) as a percentage of one core;
* loop jitter with the service running (telemetry subscribed, commands arriving) against
  the same loop without it (``rtctl run``), back to back: p99 lateness and missed slots.

Targets (issue 16): ping p99 at most 3x the echo's, apply p99 < 1 ms (on a quiet
machine), zero telemetry loss, telemetry < 1 % of a core, jitter with the service within
1.1x of without (issue 4).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zmq

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import LENIENT_LOOP_TOML, bench_args
from machine import format_machine, machine_info

from rtctl.client import Client

REPO = Path(__file__).resolve().parents[1]
CONFIG = (
    LENIENT_LOOP_TOML
    + """[service]
start_mode = "closed_loop"
start_armed = true
[trajectory]
kind = "sine"
amplitude_um = 20.0
freq_rad_s = 2500.0
"""
)
_TICK_S = 1.0 / 20000.0


def _ratio(a: float, b: float) -> float:
    return a / b if b else float("inf")


def _thread_cpu_s(pid: int, comm: str) -> float:
    """utime + stime (s) of the OS thread of ``pid`` named ``comm``."""
    hz = os.sysconf("SC_CLK_TCK")
    for task in Path(f"/proc/{pid}/task").iterdir():
        if (task / "comm").read_text().strip() == comm:
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / hz
    raise RuntimeError(f"no thread {comm!r} in process {pid}")


def _busy_other_threads_s(pid: int) -> float:
    """CPU seconds so far of the threads of ``pid`` that are not the daemon's named ones
    (rtctl-*): the main thread, and the margin check (a Python thread: no OS name)."""
    hz = os.sysconf("SC_CLK_TCK")
    total = 0
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError):  # the thread ended meanwhile
            if (task / "comm").read_text().startswith("rtctl-"):
                continue
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
            total += int(fields[11]) + int(fields[12])
    return total / hz


def _wait_quiet(pid: int, timeout_s: float) -> float:
    """Seconds until the daemon's unnamed threads use under 5 % of a core over a second
    (the margin check has finished compiling), at most ``timeout_s``."""
    t0 = time.monotonic()
    before = _busy_other_threads_s(pid)
    while time.monotonic() - t0 < timeout_s:
        time.sleep(1.0)
        now = _busy_other_threads_s(pid)
        if now - before < 0.05:
            break
        before = now
    return time.monotonic() - t0


def _start_daemon(tmp: Path) -> tuple[subprocess.Popen[bytes], str, str]:
    (tmp / "rtctl.toml").write_text(CONFIG)
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp / "notify.sock"))
    notify.settimeout(900)  # a cold start compiles the kernels for minutes
    env = dict(
        os.environ, RTCTL_RUNTIME_DIR=str(tmp / "run"), NOTIFY_SOCKET=str(tmp / "notify.sock")
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "rtctl.cli", "serve", "--config", str(tmp / "rtctl.toml")],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        while b"READY=1" not in notify.recv(4096):
            pass
    except BaseException:  # no READY in time (or Ctrl-C): leave no daemon spinning behind
        proc.kill()
        proc.wait(30)
        raise
    finally:
        notify.close()
    return proc, f"ipc://{tmp}/run/cmd.sock", f"ipc://{tmp}/run/telemetry.sock"


def _percentiles_ms(samples: list[float]) -> dict[str, float]:
    a = np.asarray(samples) * 1e3
    return {
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
    }


# The baseline: ZeroMQ's own round trip, in a process of its own as the daemon is.
_ECHO_SERVER = """
import sys, zmq
ctx = zmq.Context()
sock = ctx.socket(zmq.ROUTER)
sock.linger = 0
sock.bind(sys.argv[1])
print("bound", flush=True)
while True:
    sock.send_multipart(sock.recv_multipart())
"""


def _start_echo(tmp: Path) -> tuple[subprocess.Popen[bytes], str]:
    endpoint = f"ipc://{tmp}/echo.sock"
    proc = subprocess.Popen([sys.executable, "-c", _ECHO_SERVER, endpoint], stdout=subprocess.PIPE)
    assert proc.stdout is not None
    if proc.stdout.readline().strip() != b"bound":
        proc.kill()
        raise RuntimeError("the echo server did not start")
    return proc, endpoint


# The command server on an engine, with a Python thread beside it that never gives the GIL
# up of itself (what the daemon's margin check is while it compiles on a cold cache).
_BESIDE_BUSY_THREAD = """
import sys, threading, zmq
from drivers.sim import SimDriver
from rtctl.config import NO_TIMING_TRIPS, RtctlConfig
from rtctl.engine.engine import Engine
from rtctl.physics.reference import Trajectory
from rtctl.rt.realtime import NO_REALTIME
from rtctl.schema import replace
from rtctl.service.server import CommandServer
cfg = replace(RtctlConfig(), {"loop": dict(NO_TIMING_TRIPS)})
traj = Trajectory(kind="sine", amplitude_um=20.0, freq_rad_s=2500.0)
engine = Engine(cfg, SimDriver.from_config(cfg), traj, NO_REALTIME)
engine.start()
server = CommandServer(zmq.Context(), engine, sys.argv[1], cfg.service)
server.start()
def busy():
    while True:
        sum(range(2000))
threading.Thread(target=busy, daemon=True).start()
print("bound", flush=True)
sys.stdin.read()  # until the bench closes it
server.stop()
engine.stop()
"""


def _beside_busy_thread(tmp: Path, echo: str, n: int, interval_s: float) -> dict[str, Any]:
    endpoint = f"ipc://{tmp}/busy.sock"
    proc = subprocess.Popen(
        [sys.executable, "-c", _BESIDE_BUSY_THREAD, endpoint],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
    )
    assert proc.stdin is not None and proc.stdout is not None
    try:
        if proc.stdout.readline().strip() != b"bound":
            raise RuntimeError("the command server beside a busy thread did not start")
        return _commands(endpoint, echo, n, interval_s)
    finally:
        proc.stdin.close()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(30)


def _pause_until(t: float) -> None:
    """Sleep to the next request's start (a request every interval, as a client would)."""
    dt = t - time.perf_counter()
    if dt > 0:
        time.sleep(dt)


def _commands(endpoint: str, echo: str, n: int, interval_s: float) -> dict[str, Any]:
    ctx: zmq.Context[Any] = zmq.Context.instance()
    body = msgpack.packb({"v": 1, "id": 1, "cmd": "ping", "args": {}})
    rtt, bare, apply = [], [], []
    with Client(endpoint) as c, ctx.socket(zmq.DEALER) as raw:
        raw.linger = 0
        raw.connect(echo)
        c.ping()  # connections made before the clock starts
        raw.send_multipart([b"", body])
        raw.recv_multipart()
        start = time.perf_counter()
        for i in range(n):  # interleaved: the same moments' load on both
            _pause_until(start + 2 * i * interval_s)
            t0 = time.perf_counter()
            raw.send_multipart([b"", body])
            raw.recv_multipart()
            bare.append(time.perf_counter() - t0)
            _pause_until(start + (2 * i + 1) * interval_s)
            t0 = time.perf_counter()
            c.ping()
            rtt.append(time.perf_counter() - t0)
        start = time.perf_counter()
        for i in range(n):
            _pause_until(start + i * interval_s)
            t0 = time.perf_counter()
            c.set_trajectory(
                kind="sine", amplitude_um=20.0 + (i % 2), freq_rad_s=2500.0, ramp_s=0.002
            )
            apply.append(time.perf_counter() - t0)
    return {
        "echo": _percentiles_ms(bare),
        "ping": _percentiles_ms(rtt),
        "apply": _percentiles_ms(apply),
        "n": n,
        "interval_ms": interval_s * 1e3,
    }


def _telemetry(pid: int, endpoint: str, cmd: str, seconds: float) -> dict[str, Any]:
    ctx: zmq.Context[Any] = zmq.Context.instance()
    rows = gaps = 0
    last = None
    with ctx.socket(zmq.SUB) as sub:
        sub.linger = 0
        sub.rcvhwm = 0
        sub.setsockopt(zmq.SUBSCRIBE, b"samples")
        sub.connect(endpoint)
        sub.poll(5000)
        with Client(cmd) as c:
            before = c.status()["stats"]
        cpu0, t0 = _thread_cpu_s(pid, "rtctl-telemetry"), time.monotonic()
        while time.monotonic() - t0 < seconds:
            if not sub.poll(1000):
                continue
            _, body = sub.recv_multipart()
            msg = msgpack.unpackb(body, raw=False)
            seq = np.frombuffer(msg["columns"]["seq"], "<i8")
            if last is not None and seq[0] != last + 1:
                gaps += int(seq[0] - last - 1)
            last = int(seq[-1])
            rows += msg["n"]
        wall = time.monotonic() - t0
        cpu = _thread_cpu_s(pid, "rtctl-telemetry") - cpu0
        with Client(cmd) as c:
            status = c.status()
    return {
        "seconds": wall,
        "rows": rows,
        "rows_per_s": rows / wall,
        "gap_rows": gaps,
        "ring_dropped": status["stats"]["telemetry_dropped"] - before["telemetry_dropped"],
        "cpu_percent_of_core": 100.0 * cpu / wall,
        "loop_with_service": status["stats"],
    }


def _without_service(seconds: float, tmp: Path) -> dict[str, Any]:
    (tmp / "plain.toml").write_text(CONFIG.split("[service]")[0])
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "rtctl.cli",
            "run",
            "--config",
            str(tmp / "plain.toml"),
            "--seconds",
            str(seconds),
            "--json",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    )
    stats: dict[str, Any] = json.loads(out.stdout)["stats"]
    return stats


def _jitter(with_svc: dict[str, Any], without: dict[str, Any]) -> dict[str, Any]:
    def missed(s: dict[str, Any]) -> float:
        total = int(s["ticks"]) + int(s["skipped_slots"])
        return float(s["missed"] + s["skipped_slots"]) / max(1, total)

    return {
        "with_service": {"late_p99_us": with_svc["late_p99_us"], "missed_rate": missed(with_svc)},
        "without": {"late_p99_us": without["late_p99_us"], "missed_rate": missed(without)},
        "ratio_p99": _ratio(with_svc["late_p99_us"], without["late_p99_us"]),
        "ratio_missed": missed(with_svc) / max(missed(without), 1e-9),
    }


def met(ok: bool) -> str:
    return "met" if ok else "MISSED"


def main() -> int:
    args = bench_args(__doc__, seconds=60.0, commands=500, interval_ms=10)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        proc, cmd, tel = _start_daemon(tmp)
        echo_proc, echo = _start_echo(tmp)
        try:
            try:
                # The margin check runs after READY, compiling on a cold cache: beside
                # it, a request waits on its thread for the GIL (measured below).
                margins_s = _wait_quiet(proc.pid, 900.0)
                c = _commands(cmd, echo, args.commands, args.interval_ms / 1e3)
                with Client(cmd) as cl:
                    cl.reset_stats()
                t = _telemetry(proc.pid, tel, cmd, args.seconds)
            finally:
                proc.terminate()
                proc.wait(30)
            busy = _beside_busy_thread(tmp, echo, args.commands, args.interval_ms / 1e3)
        finally:
            echo_proc.kill()
            echo_proc.wait(30)
        without = _without_service(args.seconds, tmp)
    j = _jitter(t.pop("loop_with_service"), without)
    machine = machine_info()
    result: dict[str, Any] = {
        "machine": machine,
        "margin_check_after_ready_s": margins_s,
        "commands": c,
        "commands_beside_a_busy_thread": busy,
        "telemetry": t,
        "jitter": j,
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(format_machine(machine))
    print(f"commands measured once the daemon's margin check ended, {margins_s:.1f} s after READY")
    print(
        f"commands ({c['n']} each, {c['interval_ms']:g} ms apart, client in this process, "
        "daemon and echo server in others):"
    )

    def line(name: str, p: dict[str, float]) -> str:
        return (
            f"  {name:22s} p50 {p['p50_ms']:.3f}  p99 {p['p99_ms']:.3f}  max {p['max_ms']:.3f} ms"
        )

    def report(c: dict[str, Any]) -> None:
        ratio = _ratio(c["ping"]["p99_ms"], c["echo"]["p99_ms"])
        print(line("bare pyzmq echo", c["echo"]))
        print(line("ping round trip", c["ping"]) + f"  (p99 {ratio:.2f}x the echo's,")
        print(
            f"{'':24s}p50 {_ratio(c['ping']['p50_ms'], c['echo']['p50_ms']):.2f}x; "
            f"target p99 <= 3x: {met(ratio <= 3.0)})"
        )
        print(
            line("set_trajectory apply", c["apply"])
            + f"  (target p99 < 1 ms: {met(c['apply']['p99_ms'] < 1.0)})"
        )

    report(c)
    print("the command server beside a Python thread that never waits (the margin check")
    print("compiling on a cold cache), engine on sim, no RT, in a process of its own:")
    report(busy)
    loss = t["gap_rows"] + t["ring_dropped"]
    print(
        f"telemetry over {t['seconds']:.1f} s: {t['rows']} rows ({t['rows_per_s']:.0f}/s), "
        f"{t['gap_rows']} gap rows, {t['ring_dropped']} ring drops (zero loss: {met(loss == 0)})"
    )
    print(
        f"  telemetry thread CPU {t['cpu_percent_of_core']:.2f} % of a core "
        f"(target < 1 %: {met(t['cpu_percent_of_core'] < 1.0)})"
    )
    w, wo = j["with_service"], j["without"]
    print(
        f"loop with the service: p99 {w['late_p99_us']:.1f} us, "
        f"missed {100 * w['missed_rate']:.3f} %"
    )
    print(
        f"loop without (rtctl run): p99 {wo['late_p99_us']:.1f} us, "
        f"missed {100 * wo['missed_rate']:.3f} %"
    )
    print(
        f"  ratio p99 {j['ratio_p99']:.2f}x, missed {j['ratio_missed']:.2f}x "
        f"(target within 1.1x: {met(j['ratio_p99'] <= 1.1 and j['ratio_missed'] <= 1.1)})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
