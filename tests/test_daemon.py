"""The daemon as a subprocess on the simulated backend, driven by a separate process.

The test is systemd: it creates the notify socket, starts ``rtctl serve`` with
NOTIFY_SOCKET set, waits for READY=1, drives the daemon with the client, subscribes to its
telemetry (decoded here from the documented wire format, independently of rtctl's own
decoder), throws bad input at it, and stops it with SIGTERM.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq
from support import LENIENT_TOML, READY_TIMEOUT_S, curve_keys, serve

from rtctl.client import Client
from rtctl.errors import CommandError, ServiceUnavailableError

# A daemon here may judge its margins: their kernels are compiled first (conftest.py).
pytestmark = pytest.mark.usefixtures("margin_kernels")

CONFIG = (
    LENIENT_TOML
    + """
[service]
decimation = 20

[trajectory]
kind = "hold"
offset_um = 0.0
"""
)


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
    proc, notify = serve(tmp, CONFIG, WATCHDOG_USEC="400000")
    svc = Service(proc, notify, f"ipc://{tmp}/run/cmd.sock", f"ipc://{tmp}/run/telemetry.sock")
    for msg in svc.notifications(READY_TIMEOUT_S):  # compiling the loop (see support)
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


def test_the_watchdog_is_fed_while_the_loop_ticks(service: Service) -> None:
    pings = 0
    for msg in service.notifications(2.0):
        pings += msg.get("WATCHDOG") == "1"
        if pings >= 2:
            break
    assert pings >= 2  # every 0.2 s (half of WATCHDOG_USEC) while ticks advance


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


def _period_rms_m(t_s: np.ndarray, err_m: np.ndarray, period_s: float) -> np.ndarray:
    """RMS error of each whole reference period (slot time, as tests/test_rig.py's
    _period_rms_um): a VM stall spoils a few periods, not the median."""
    k = np.floor(t_s / period_s).astype(int)
    return np.array(
        [
            np.sqrt(np.mean(err_m[k == p] ** 2))
            for p in range(k.min() + 1, k.max())  # the partial first and last left out
            if np.count_nonzero(k == p) > 10
        ]
    )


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
    # Tracking from telemetry alone over the last 0.25 s, judged as tests/test_rig.py
    # judges the paced rig: the median over periods of each period's rms error, so a VM
    # stall (seen spoiling up to 5 of 98 periods, whole-window rms up to 1.2 %) does not
    # fail it.
    late = on & (tel["t_s"] > tel["t_s"][-1] - 0.25)
    err = tel["y_m"][late] - tel["xd_m"][late]
    period_pct = _period_rms_m(tel["t_s"][late], err, 2 * np.pi / 2500.0) / 20e-6 * 100
    assert period_pct.size > 50  # 98 whole periods of 2.5 ms in 0.25 s
    median_pct = float(np.median(period_pct))
    print(f"daemon: median period rms {median_pct:.4f} % of 20 um")
    # Measured 0.0272-0.0281 % (5.5 nm) in 50 runs, idle or with both cores busy; 0.08 %
    # (16 nm, ~3x) fails open loop or unarmed (70.8 %), K/10 (0.115 %), lambda/100
    # (0.124 %), b_hat 2x (0.56 %) and a 10 % amplifier gain mismatch (0.09-0.12 %).
    assert median_pct < 0.08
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
                {
                    "v": 1,
                    "id": 1,
                    "cmd": "set_trajectory",
                    "args": {"kind": "sine", "amplitude_um": "big"},
                }
            ),
            "bad_field",
            "trajectory.amplitude_um",
        ),
        (
            msgpack.packb(
                {
                    "v": 1,
                    "id": 1,
                    "cmd": "set_trajectory",
                    "args": {"kind": "sine", "amplitude_um": 400.0},
                }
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
        (b"\x00" * (20 << 20), "too_large", None),  # once beyond ZMQ's limit: no reply at all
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


def test_cli_uploads_a_waveform(service: Service, tmp_path: Path) -> None:
    from rtctl.cli import main

    period = 2 * np.pi / 2500.0
    samples = 20.0 * np.sin(2 * np.pi * np.arange(64) / 64)
    path = tmp_path / "wave.txt"
    path.write_text("\n".join(f"{v:.9f}" for v in samples))
    args = [
        "set",
        "--endpoint",
        service.cmd,
        "--samples-file",
        str(path),
        "--period-s",
        f"{period:.12g}",
        "--ramp-s",
        "0.005",
    ]
    assert main(args) == 0
    with Client(service.cmd) as c:
        traj = c.status()["trajectory"]
    assert traj["kind"] == "waveform" and len(traj["samples_um"]) == 64
    assert traj["samples_um"][16] == pytest.approx(20.0)
    bad = ["set", "--endpoint", service.cmd, "--samples-um", "1,2,nan,4", "--period-s", "0.0025"]
    assert main(bad) == 2  # refused by the daemon, naming the field


def test_changes_within_a_millisecond_are_each_an_event_at_its_exact_tick(
    service: Service,
) -> None:
    """Four mode and arm changes sent back to back (applied a few ticks apart, well within
    one 40 ms publisher cycle, and back where they started: polling would see nothing)
    are four events, each at the tick its reply says it took effect."""
    ctx = zmq.Context.instance()
    with Client(service.cmd) as c:
        st = c.status()
    armed, mode = st["armed"], st["mode"]
    other = "open_loop" if mode != "open_loop" else "closed_loop"
    arm = {True: "arm", False: "disarm"}
    changes = [
        (arm[not armed], {}),
        (arm[armed], {}),
        ("set_mode", {"mode": other}),
        ("set_mode", {"mode": mode}),
    ]
    expected = [("armed", {"armed": not armed}), ("armed", {"armed": armed})]
    expected += [("mode", {"mode": other}), ("mode", {"mode": mode})]
    with ctx.socket(zmq.SUB) as sub, ctx.socket(zmq.DEALER) as dealer:
        sub.linger = dealer.linger = 0
        sub.setsockopt(zmq.SUBSCRIBE, b"event")
        sub.setsockopt(zmq.SUBSCRIBE, b"stats")
        sub.connect(service.telemetry)
        assert sub.poll(5000)  # a stats message: the subscription is in place
        sub.recv_multipart()
        sub.setsockopt(zmq.UNSUBSCRIBE, b"stats")
        dealer.connect(service.cmd)
        for i, (cmd, args) in enumerate(changes):  # pipelined: no wait between them
            body = {"v": 1, "id": i, "cmd": cmd, "args": args}
            dealer.send_multipart([b"", msgpack.packb(body)])
        applied = {}
        while len(applied) < len(changes):
            assert dealer.poll(5000), "no reply"
            reply = msgpack.unpackb(dealer.recv_multipart()[-1], raw=False)
            assert reply["ok"], reply
            applied[reply["id"]] = reply["tick"]
        events = []
        while len(events) < len(changes):
            assert sub.poll(5000), f"events so far: {events}"
            topic, body = sub.recv_multipart()
            ev = msgpack.unpackb(body, raw=False)
            if topic == b"event" and ev["kind"] in ("mode", "armed"):
                events.append(ev)
    ticks = [applied[i] for i in range(len(changes))]
    print(f"4 changes applied over {(ticks[-1] - ticks[0]) * 50} us: ticks {ticks}")
    assert len(set(ticks)) == 4 and ticks == sorted(ticks)
    assert [(e["kind"], e["detail"]) for e in events] == expected
    assert [e["tick"] for e in events] == ticks  # the exact tick, not when it was noticed
    assert all(e["v"] == 1 for e in events)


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
        for _ in service.notifications(0.05):  # drain: a full notify socket drops datagrams
            pass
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


POSITION_TRIPS = ("position limit", "predicted position")


def _wait_ready(notify: socket.socket) -> None:
    while b"READY=1" not in notify.recv(4096):
        pass


def test_a_trip_leaves_the_output_safe_and_the_daemon_serving(tmp_path: Path) -> None:
    """An amplifier with 4x the configured gain destabilises the loop: the position limit
    trips it. The daemon keeps answering, says why, and clear_trip re-trips at once."""
    config = (
        LENIENT_TOML
        + """
[limits]
position_limit_um = 30.0
[service]
start_mode = "closed_loop"
start_armed = true
[trajectory]
kind = "hold"
offset_um = 10.0
[driver.sim]
amplifier_gain_ratio = 4.0
start_um = 10.0
"""
    )
    proc, notify = serve(tmp_path, config)
    try:
        _wait_ready(notify)
        with Client(f"ipc://{tmp_path}/run/cmd.sock") as c:
            for _ in range(200):
                st = c.status()
                if st["trip"]["reason"] != "none":
                    break
            # On the sample, or a sample earlier on the predicted excursion.
            assert st["trip"]["reason"] in POSITION_TRIPS
            assert st["state"] == "tripped"
            first = st["trip"]
            assert c.ping()["pong"] is True  # still serving
            tick = c.status()["tick"]
            again = c.status()
            assert again["tick"] > tick  # still ticking, the output held safe
            c.clear_trip()
            for _ in range(200):
                st = c.status()
                if st["trip"]["reason"] != "none":
                    break
            assert st["trip"]["reason"] in POSITION_TRIPS  # the fault persists
            trips_seen = [
                (first["reason"], first["tick"]),
                (st["trip"]["reason"], st["trip"]["tick"]),
            ]
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
    finally:
        if proc.poll() is None:
            proc.kill()
        notify.close()
    # Each trip is in the log once, at ERROR, with its cause, exact tick and values.
    trips = [line for line in err.splitlines() if "TRIP" in line]
    assert len(trips) == 2, err
    for line, (reason, tick) in zip(trips, trips_seen, strict=True):
        head = f"ERROR rtctl.server: TRIP {reason} at tick {tick}: value "
        assert line.startswith(head) and line.endswith(", limit 30 um"), line
        assert abs(float(line[len(head) :].split()[0])) > 30.0  # um, beyond the limit


def test_a_network_endpoint_without_curve_keys_is_refused(tmp_path: Path) -> None:
    config = LENIENT_TOML + '[service]\ncommand_endpoint = "tcp://0.0.0.0:5599"\n'
    proc, notify = serve(tmp_path, config)
    _, err = proc.communicate(timeout=120)
    notify.close()
    assert proc.returncode == 2
    assert "service.command_endpoint" in err and "CURVE" in err


def test_curve_keys_let_an_authorised_client_in(tmp_path: Path) -> None:
    import zmq.auth

    server_pub, server_sec, _, client_sec, clients = curve_keys(tmp_path)
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:  # a free port
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    config = (
        LENIENT_TOML
        + f"""[service]
command_endpoint = "tcp://0.0.0.0:{port}"
curve_secret_key_file = "{server_sec}"
curve_clients_dir = "{clients}"
"""
    )
    proc, notify = serve(tmp_path, config)
    outcome: list[str] = []

    def exchange() -> None:
        spub, _ = zmq.auth.load_certificate(server_pub)
        cpub, csec = zmq.auth.load_certificate(client_sec)
        assert csec is not None
        with Client(f"tcp://127.0.0.1:{port}", 5.0, spub, (cpub, csec)) as c:
            outcome.append("pong" if c.ping()["pong"] else "no pong")
        with Client(f"tcp://127.0.0.1:{port}", 1.0) as c:
            try:
                c.ping()  # no keys: the handshake never completes, nothing is answered
                outcome.append("answered without keys")
            except ServiceUnavailableError:
                outcome.append("refused")

    try:
        _wait_ready(notify)
        worker = threading.Thread(target=exchange, daemon=True)
        worker.start()
        worker.join(30.0)  # bounded: a stuck handshake fails the test, never hangs it
        assert outcome == ["pong", "refused"]
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate(timeout=10)
            notify.close()


def test_event_log_trips_once_and_bursts_at_most_once_a_second(
    caplog: pytest.LogCaptureFixture,
) -> None:
    import logging

    from rtctl.engine.engine import LoopEvent
    from rtctl.service.server import EventLog

    log = EventLog(logging.getLogger("rtctl.server"))
    trip = {"reason": "position limit", "value": 131.24, "limit": 130.0, "unit": "um"}
    with caplog.at_level(logging.INFO, "rtctl.server"):
        log.record(LoopEvent("trip", 12345, trip), now=0.0)
        for i in range(5):  # five bursts within 0.4 s: one line, then held back
            burst = {"first_tick": 100 * i, "slots": 3 + i, "max_late_us": 450.0}
            log.record(LoopEvent("overrun_burst", 100 * i + 9, burst), now=0.1 * i)
        log.flush(now=0.9)  # not yet a second
        lines = [(r.levelname, r.getMessage()) for r in caplog.records]
        log.flush(now=1.05)
        log.flush(now=1.5)  # nothing more held back
    assert lines == [
        ("ERROR", "TRIP position limit at tick 12345: value 131.2 um, limit 130 um"),
        ("WARNING", "overrun burst at tick 9: 3 slots skipped from tick 0, max 450 us late"),
    ]
    assert [(r.levelname, r.getMessage()) for r in caplog.records[2:]] == [
        (
            "WARNING",
            "4 overrun bursts since the last line, the last at tick 409: 7 slots skipped "
            "from tick 400, max 450 us late",
        )
    ]


def test_serve_warns_at_load_when_the_loop_cannot_hold_the_plant(tmp_path: Path) -> None:
    """A model that declares the real beam's mode 2, with the single-mode design forced: its
    gains cannot hold that beam (rtctl margins: spectral radius about 1.5). Once the loop
    ticks, the daemon says so in its log (the check runs in a background thread, so a cold
    kernel cache cannot delay READY), and it still stops on SIGTERM like any other."""
    config = LENIENT_TOML + '[model]\nmodes = 2\n[controller]\ndesign = "single_mode"\n'
    proc, notify = serve(tmp_path, config)
    svc = Service(proc, notify, "", "")
    warned = threading.Event()
    lines: list[str] = []

    def read_stderr() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            if "predicted unstable" in line:
                warned.set()

    reader = threading.Thread(target=read_stderr, daemon=True)
    reader.start()
    try:
        assert any(m.get("READY") == "1" for m in svc.notifications(240.0))
        assert warned.wait(300.0), "".join(lines[-20:])
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
        reader.join(timeout=10)
        notify.close()
        for pipe in (proc.stdout, proc.stderr):
            if pipe is not None:
                pipe.close()
    assert proc.returncode == 0, "".join(lines[-20:])
    warning = next(line for line in lines if "predicted unstable" in line)
    assert warning.startswith("WARNING rtctl.margins:") and "spectral radius 1." in warning
