"""The service's channels, measured on a daemon running the simulated plant.

    python bench/channels.py [--seconds 60] [--commands 500] [--json]

* command round trip (ping) and time-to-apply (set_trajectory: the reply comes once the
  loop took the change), p50 and p99, from a separate client process's point of view;
* full-rate telemetry over N seconds: rows received, sequence gaps, rows the ring or the
  socket dropped, and the CPU the telemetry thread used (its OS thread is named
  rtctl-telemetry; utime + stime from /proc) as a percentage of one core;
* loop jitter with the service running (telemetry subscribed, commands arriving) against
  the same loop without it (``rtctl run``), back to back: p99 lateness and missed slots.

Targets (issue 4): apply p99 < 2 ms, zero telemetry loss, telemetry < 2 % of a core,
jitter with the service within 1.1x of without.
"""

from __future__ import annotations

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


def _start_daemon(tmp: Path) -> tuple[subprocess.Popen[bytes], str, str]:
    (tmp / "rtctl.toml").write_text(CONFIG)
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp / "notify.sock"))
    notify.settimeout(120)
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


def _commands(endpoint: str, n: int) -> dict[str, Any]:
    rtt, apply = [], []
    with Client(endpoint) as c:
        for _ in range(n):
            t0 = time.perf_counter()
            c.ping()
            rtt.append(time.perf_counter() - t0)
        for i in range(n):
            t0 = time.perf_counter()
            c.set_trajectory(
                kind="sine", amplitude_um=20.0 + (i % 2), freq_rad_s=2500.0, ramp_s=0.002
            )
            apply.append(time.perf_counter() - t0)
    return {"ping": _percentiles_ms(rtt), "apply": _percentiles_ms(apply), "n": n}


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
    args = bench_args(__doc__, seconds=60.0, commands=500)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        proc, cmd, tel = _start_daemon(tmp)
        try:
            c = _commands(cmd, args.commands)
            with Client(cmd) as cl:
                cl.reset_stats()
            t = _telemetry(proc.pid, tel, cmd, args.seconds)
        finally:
            proc.terminate()
            proc.wait(30)
        without = _without_service(args.seconds, tmp)
    j = _jitter(t.pop("loop_with_service"), without)
    result = {"machine": machine_info(), "commands": c, "telemetry": t, "jitter": j}
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(format_machine(result["machine"]))
    print(f"commands ({c['n']} each, client in this process, daemon in another):")
    print(f"  ping round trip      p50 {c['ping']['p50_ms']:.3f}  p99 {c['ping']['p99_ms']:.3f} ms")
    print(
        f"  set_trajectory apply p50 {c['apply']['p50_ms']:.3f}  p99 {c['apply']['p99_ms']:.3f}"
        f" ms (target p99 < 2 ms: {met(c['apply']['p99_ms'] < 2.0)})"
    )
    loss = t["gap_rows"] + t["ring_dropped"]
    print(
        f"telemetry over {t['seconds']:.1f} s: {t['rows']} rows ({t['rows_per_s']:.0f}/s), "
        f"{t['gap_rows']} gap rows, {t['ring_dropped']} ring drops (zero loss: {met(loss == 0)})"
    )
    print(
        f"  telemetry thread CPU {t['cpu_percent_of_core']:.2f} % of a core "
        f"(target < 2 %: {met(t['cpu_percent_of_core'] < 2.0)})"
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
