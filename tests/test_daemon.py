"""The daemon as a subprocess on the simulated backend, driven by a separate process.

The test is systemd: it creates the notify socket, starts ``rtctl serve`` with
NOTIFY_SOCKET set, waits for READY=1, drives the daemon with the client, subscribes to its
telemetry (decoded here from the documented wire format, independently of rtctl's own
decoder), throws bad input at it, and stops it with SIGTERM.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq

from rtctl.client import Client
from rtctl.errors import CommandError

REPO = Path(__file__).resolve().parents[1]
CONFIG = """
[loop]
trip_consecutive_misses = 0
max_miss_fraction = 1.0

[service]
decimation = 20

[trajectory]
kind = "hold"
offset_um = 0.0
"""


@dataclass
class Service:
    proc: subprocess.Popen[str]
    notify: socket.socket
    cmd: str
    telemetry: str

    def notifications(self, timeout_s: float) -> Iterator[dict[str, str]]:
        self.notify.settimeout(timeout_s)
        while True:
            try:
                data = self.notify.recv(4096).decode()
            except TimeoutError:
                return
            yield dict(line.split("=", 1) for line in data.splitlines() if "=" in line)


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    tmp = tmp_path_factory.mktemp("daemon")
    (tmp / "rtctl.toml").write_text(CONFIG)
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp / "notify.sock"))
    env = dict(
        os.environ, RTCTL_RUNTIME_DIR=str(tmp / "run"), NOTIFY_SOCKET=str(tmp / "notify.sock")
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "rtctl.cli", "serve", "--config", str(tmp / "rtctl.toml")],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    svc = Service(proc, notify, f"ipc://{tmp}/run/cmd.sock", f"ipc://{tmp}/run/telemetry.sock")
    for msg in svc.notifications(120.0):  # compiling the loop takes a few seconds
        if msg.get("READY") == "1":
            assert "tick" in msg.get("STATUS", "")
            break
    else:
        proc.kill()
        pytest.fail(f"no READY=1: {proc.communicate(timeout=10)}")
    yield svc
    if proc.poll() is None:
        proc.kill()
        proc.communicate(timeout=10)
    notify.close()


def _tick(svc: Service) -> int:
    with Client(svc.cmd) as c:
        return int(c.status()["tick"])


def test_ping_and_status(service: Service) -> None:
    with Client(service.cmd) as c:
        assert c.ping()["pong"] is True
        st = c.status()
    assert st["state"] == "running" and st["mode"] == "off" and st["armed"] is False
    assert st["driver"] == "sim"
    assert {r["name"] for r in st["realtime"]} >= {"sched_fifo", "timer_slack"}


def _collect(svc: Service, topic: bytes, seconds_of_ticks: float) -> dict[str, np.ndarray]:
    """Subscribe and decode batches until they span ``seconds_of_ticks`` of loop time."""
    ctx = zmq.Context.instance()
    with ctx.socket(zmq.SUB) as sub:
        sub.linger = 0
        sub.rcvhwm = 0
        sub.setsockopt(zmq.SUBSCRIBE, topic)
        sub.connect(svc.telemetry)
        cols: dict[str, list[np.ndarray]] = {}
        first = None
        while True:
            assert sub.poll(5000), "no telemetry"
            t, body = sub.recv_multipart()
            msg = msgpack.unpackb(body, raw=False)
            assert t == topic and msg["v"] == 1
            for name, raw in msg["columns"].items():
                dtype = "<i8" if name in ("seq", "slot", "flags") else "<f8"
                arr = np.frombuffer(raw, dtype)
                assert arr.shape == (msg["n"],)
                cols.setdefault(name, []).append(arr)
            seq = cols["seq"][-1]
            first = seq[0] if first is None else first
            if seq[-1] - first >= seconds_of_ticks * 20000:
                return {k: np.concatenate(v) for k, v in cols.items()}


def test_closed_loop_tracking_seen_in_full_rate_telemetry_without_gaps(service: Service) -> None:
    with Client(service.cmd) as c:
        c.set_trajectory(kind="sine", amplitude_um=20.0, freq_rad_s=2500.0, ramp_s=0.01)
        applied = c.last_tick
        c.set_mode("closed_loop")
        c.arm()
        armed_at = c.last_tick
    assert applied is not None and armed_at is not None and armed_at >= applied
    tel = _collect(service, b"samples", 1.0)
    seq = tel["seq"]
    assert np.all(np.diff(seq) == 1)  # every tick, no gap, in order
    mode = (tel["flags"] >> 24) & 3
    armed = (tel["flags"] >> 26) & 1
    on = (mode == 2) & (armed == 1)
    assert np.count_nonzero(on) > 15000
    # Tracking from telemetry alone over the last 0.25 s (VM stalls allowed for: RMS).
    late = on & (tel["t_s"] > tel["t_s"][-1] - 0.25)
    err = tel["y_m"][late] - tel["xd_m"][late]
    assert np.sqrt(np.mean(err**2)) / 20e-6 < 0.02
    assert np.max(np.abs(tel["xd_m"][late])) == pytest.approx(20e-6, rel=0.01)


def test_decimated_stream_and_stats(service: Service) -> None:
    tel = _collect(service, b"decimated", 0.2)
    assert np.all(tel["seq"] % 20 == 0)
    ctx = zmq.Context.instance()
    with ctx.socket(zmq.SUB) as sub:
        sub.linger = 0
        sub.setsockopt(zmq.SUBSCRIBE, b"stats")
        sub.connect(service.telemetry)
        assert sub.poll(5000)
        _, body = sub.recv_multipart()
    stats = msgpack.unpackb(body, raw=False)
    assert stats["state"] == "running" and "late_p99_us" in stats["stats"]
    assert stats["telemetry"]["dropped_messages"] >= 0


@pytest.mark.parametrize(
    ("body", "code", "field"),
    [
        (b"\xc1\xc1 garbage", "bad_message", None),
        (msgpack.packb([1, 2, 3]), "bad_message", None),
        (msgpack.packb({"v": 2, "id": 1, "cmd": "ping"}), "bad_version", "v"),
        (msgpack.packb({"v": 1, "id": 1, "cmd": "launch"}), "unknown_command", "cmd"),
        (msgpack.packb({"v": 1, "id": 1, "cmd": 7}), "bad_message", "cmd"),
        (
            msgpack.packb(
                {"v": 1, "id": 1, "cmd": "set_trajectory", "args": {"amplitude_um": "big"}}
            ),
            "bad_field",
            "trajectory.amplitude_um",
        ),
        (
            msgpack.packb(
                {"v": 1, "id": 1, "cmd": "set_trajectory", "args": {"amplitude_um": 400.0}}
            ),
            "bad_field",
            "trajectory.amplitude_um",
        ),
        (
            msgpack.packb(
                {"v": 1, "id": 1, "cmd": "set_gains", "args": {"observer_gain_rad_s": 1e6}}
            ),
            "bad_field",
            "controller.observer_gain_rad_s",
        ),
        (
            msgpack.packb({"v": 1, "id": 1, "cmd": "set_mode", "args": {"mode": "warp"}}),
            "bad_field",
            "mode",
        ),
        (
            msgpack.packb(
                {
                    "v": 1,
                    "id": 1,
                    "cmd": "set_voltage",
                    "args": {"kind": "sine", "amplitude_v": 500.0},
                }
            ),
            "bad_field",
            "voltage.amplitude_v",
        ),
        (b"\x00" * (2 << 20), "too_large", None),
    ],
)
def test_bad_input_gets_a_structured_error_and_the_loop_keeps_ticking(
    service: Service, body: bytes, code: str, field: str | None
) -> None:
    before = _tick(service)
    with Client(service.cmd) as c:
        reply = c.send_raw(body)
    assert reply["ok"] is False
    assert reply["error"]["code"] == code
    assert reply["error"]["field"] == field
    assert reply["error"]["message"]
    assert _tick(service) > before


def test_client_raises_command_error(service: Service) -> None:
    with Client(service.cmd) as c, pytest.raises(CommandError) as info:
        c.set_trajectory(kind="sine", freq_rad_s=-1.0)
    assert info.value.code == "bad_field" and info.value.field == "trajectory.freq_rad_s"


def test_sigterm_ramps_to_safe_and_exits_zero(service: Service) -> None:
    with Client(service.cmd) as c:
        st = c.status()
    assert st["mode"] == "closed_loop"
    ctx = zmq.Context.instance()
    with ctx.socket(zmq.SUB) as sub:
        sub.linger = 0
        sub.rcvhwm = 0
        sub.setsockopt(zmq.SUBSCRIBE, b"samples")
        sub.connect(service.telemetry)
        assert sub.poll(5000)
        service.proc.send_signal(signal.SIGTERM)
        last_u = None
        while sub.poll(3000):
            _, body = sub.recv_multipart()
            msg = msgpack.unpackb(body, raw=False)
            last_u = float(np.frombuffer(msg["columns"]["u_v"], "<f8")[-1])
    _, err = service.proc.communicate(timeout=30)
    assert service.proc.returncode == 0, err
    assert last_u == 0.0  # the last voltage published was the safe value
    stopping = [m for m in service.notifications(1.0) if m.get("STOPPING") == "1"]
    assert stopping
