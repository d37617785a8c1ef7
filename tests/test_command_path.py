"""The fast command path and the publisher's encoding (issue 16, items 1 and 4): how
an acknowledgement is waited for, the command thread's GIL switch interval and
scheduling, and the telemetry bodies' bytes. No test times anything: the waits run on a
fake clock, and performance is bench/channels.py's."""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import msgpack
import numpy as np
import pytest
import zmq
from support import LENIENT, NO_RT

import rtctl.engine.engine as engine_module
from drivers.sim import SimDriver
from rtctl.client import Client
from rtctl.config import RtctlConfig
from rtctl.engine.engine import Engine
from rtctl.kernels.layout import CTL_PARAM_SEQ, CTL_TICK, TEL_SEQ, TEL_SIZE
from rtctl.physics.reference import Trajectory
from rtctl.protocol.codes import COLUMN_INDEX, INT_COLUMNS, PROTOCOL_VERSION
from rtctl.protocol.telemetry import decode_batch, encode_batch
from rtctl.rt.realtime import RealtimeConfig
from rtctl.schema import replace, to_dict
from rtctl.service import server
from rtctl.service.commands import status_dict
from rtctl.service.server import CommandServer, TelemetryPublisher

HOLD = Trajectory(kind="hold", offset_um=0.0)
CFG = replace(RtctlConfig(), LENIENT)


def _engine(realtime: RealtimeConfig = NO_RT) -> Engine:
    return Engine(CFG, SimDriver.from_config(CFG), HOLD, realtime)  # never started


# --- waiting for the loop: on a fake clock ------------------------------------------------


class FakeLoop:
    """A clock that advances ``step_s`` at each reading and a loop that ticks at 20 kHz
    on it (the tick count is the clock's), applying parameter set ``seq`` at ``apply_s``;
    the sleeps asked for are recorded, and advance the clock by their length."""

    def __init__(self, apply_s: float = 1.0, seq: int = 1, step_s: float = 1e-5) -> None:
        self.now = 0.0
        self.step_s = step_s
        self.apply_s = apply_s
        self.seq = seq
        self.sleeps: list[float] = []

    def monotonic(self) -> float:
        self.now += self.step_s
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += seconds

    def control_load(self, ctl: np.ndarray, index: int) -> int:
        if index == CTL_TICK:
            return int(self.now * 20000.0)
        assert index == CTL_PARAM_SEQ
        return self.seq if self.now >= self.apply_s else self.seq - 1


@pytest.fixture
def fake_loop(monkeypatch: pytest.MonkeyPatch) -> FakeLoop:
    fake = FakeLoop()
    clock = SimpleNamespace(monotonic=fake.monotonic, sleep=fake.sleep)
    monkeypatch.setattr(engine_module, "time", clock)  # the engine module's clock only
    monkeypatch.setattr(engine_module, "control_load", fake.control_load)
    return fake


def test_an_acknowledgement_within_a_millisecond_is_seen_without_sleeping(
    fake_loop: FakeLoop,
) -> None:
    """Failed before the fix: wait_for spun 0.3 ms, then slept in 0.1 ms steps, so an
    acknowledgement 0.5 ms later came after a sleep (four of them here)."""
    fake_loop.apply_s = 0.0005
    assert _engine().wait_for("param", 1, timeout_s=1.0)
    assert fake_loop.sleeps == []
    assert fake_loop.now < 0.0005 + 2 * fake_loop.step_s  # seen at the next look


def test_a_stalled_loop_is_polled_not_spun_on(fake_loop: FakeLoop) -> None:
    fake_loop.apply_s = 0.0101  # a 10 ms stall
    assert _engine().wait_for("param", 1, timeout_s=1.0)
    assert 0 < len(fake_loop.sleeps) <= 50  # after the spin: 0.2 ms polls
    assert max(fake_loop.sleeps) <= 0.0002
    assert fake_loop.now < 0.0101 + 0.0002 + 2 * fake_loop.step_s


def test_a_tick_far_ahead_is_slept_through_then_spun_for(fake_loop: FakeLoop) -> None:
    """Failed before the fix: 0.1 s away (2000 ticks at 20 kHz) took 900-odd 0.1 ms sleeps."""
    assert _engine().wait_for("tick", 2000, timeout_s=1.0)
    assert len(fake_loop.sleeps) == 1
    assert fake_loop.sleeps[0] == pytest.approx(0.1 - 0.001, abs=1e-4)
    assert 0.1 <= fake_loop.now < 0.1 + 2 * fake_loop.step_s


def test_a_wait_ends_at_its_timeout(fake_loop: FakeLoop) -> None:
    fake_loop.apply_s = 10.0
    assert not _engine().wait_for("param", 1, timeout_s=0.05)
    assert 0.05 <= fake_loop.now < 0.05 + 0.0003


# --- the command thread -------------------------------------------------------------------


@pytest.fixture
def restore_switch_interval() -> Iterator[None]:
    before = sys.getswitchinterval()
    yield
    sys.setswitchinterval(before)


def _serve_one_ping(tmp: Path, realtime: RealtimeConfig) -> tuple[CommandServer, dict[str, Any]]:
    ctx: zmq.Context[Any] = zmq.Context.instance()
    endpoint = f"ipc://{tmp}/cmd.sock"
    srv = CommandServer(ctx, _engine(realtime), endpoint, CFG.service)
    srv.start()
    try:
        with Client(endpoint, timeout_s=30.0) as c:
            reply = dict(c.ping())  # answered: the thread's set-up is done
    except BaseException:
        srv.stop()
        raise
    return srv, reply


def test_the_command_server_shortens_the_gil_switch_interval(
    tmp_path: Path, restore_switch_interval: None
) -> None:
    """Failed before the fix: Python's 5 ms stayed, and a thread holding the GIL (the
    margin check compiling after READY) made every request wait 5 ms at each GIL take."""
    sys.setswitchinterval(0.005)
    srv, reply = _serve_one_ping(tmp_path, NO_RT)
    serving = sys.getswitchinterval()
    srv.stop()
    assert reply["pong"] is True
    assert serving == pytest.approx(server._SWITCH_INTERVAL_S)
    assert sys.getswitchinterval() == pytest.approx(0.005)  # given back at stop


def _policy(native_id: int) -> tuple[int, int]:
    return os.sched_getscheduler(native_id), os.sched_getparam(native_id).sched_priority


def _fifo_permitted() -> bool:
    ok: list[bool] = []

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            ok.append(True)
        except OSError:
            ok.append(False)

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return ok[0]


def test_with_realtime_the_command_thread_runs_sched_fifo_below_the_loop(
    tmp_path: Path, restore_switch_interval: None
) -> None:
    rt = RealtimeConfig(sched_fifo=True, priority=80, lock_memory=False, cpu_dma_latency=False)
    srv, reply = _serve_one_ping(tmp_path, rt)
    try:
        native_id = srv._thread.native_id
        assert native_id is not None
        policy = _policy(native_id)
    finally:
        srv.stop()
    assert reply["pong"] is True  # served, permitted or not
    if _fifo_permitted():
        assert policy == (os.SCHED_FIFO, 80 - server._COMMAND_PRIORITY_BELOW_LOOP)
    else:
        assert policy == (os.SCHED_OTHER, 0)


def test_without_realtime_the_command_thread_stays_an_ordinary_thread(
    tmp_path: Path, restore_switch_interval: None
) -> None:
    srv, _ = _serve_one_ping(tmp_path, NO_RT)
    try:
        native_id = srv._thread.native_id
        assert native_id is not None
        policy = _policy(native_id)
    finally:
        srv.stop()
    assert policy == (os.SCHED_OTHER, 0)


# --- the telemetry bodies -----------------------------------------------------------------


def _documented_body(rows: np.ndarray) -> bytes:
    """docs/protocol.md's samples body, built the plain way: one msgpack map."""
    cols = {
        name: np.ascontiguousarray(rows[:, idx])
        .astype("<i8" if name in INT_COLUMNS else "<f8")
        .tobytes()
        for name, idx in COLUMN_INDEX.items()
    }
    body = {"v": PROTOCOL_VERSION, "seq0": int(rows[0, TEL_SEQ]), "n": len(rows), "columns": cols}
    out: bytes = msgpack.packb(body, use_bin_type=True)
    return out


def _rows(seq: np.ndarray, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rows = rng.normal(size=(seq.size, TEL_SIZE))
    for name in INT_COLUMNS:
        rows[:, COLUMN_INDEX[name]] = rng.integers(-(2**40), 2**52, seq.size)
    rows[:, TEL_SEQ] = seq
    return rows


@pytest.mark.parametrize("n", [1, 3, 31, 32, 800, 8191, 8192, 70000])
def test_encode_batch_writes_the_documented_map_byte_for_byte(n: int) -> None:
    """Sizes either side of msgpack's bin 8/16/32 headers (8 n bytes per column)."""
    rows = _rows(np.arange(n) + 2**33)
    assert encode_batch(rows) == _documented_body(rows)
    strided = rows[::3]  # a view, as the decimated batch is
    assert encode_batch(strided) == _documented_body(strided)


class _Ring:
    def __init__(self, rows: np.ndarray) -> None:
        self.rows = rows

    def drain(self) -> np.ndarray:
        out, self.rows = self.rows, self.rows[:0]
        return out


class _RingOnly:
    def __init__(self, rows: np.ndarray) -> None:
        self.ring = _Ring(rows)


@pytest.mark.parametrize(
    "seq",
    [
        np.arange(7, 807),  # consecutive: the strided view
        np.r_[np.arange(7, 400), np.arange(455, 807)],  # the ring dropped rows
        np.arange(21, 39),  # no decimated row in the batch
    ],
    ids=["consecutive", "gap", "none-kept"],
)
def test_decimated_batches_hold_every_decimation_th_tick(tmp_path: Path, seq: np.ndarray) -> None:
    ctx: zmq.Context[Any] = zmq.Context.instance()
    engine: Any = _RingOnly(_rows(seq))
    pub = TelemetryPublisher(ctx, engine, f"ipc://{tmp_path}/tel.sock", CFG.service)
    sent: dict[bytes, bytes] = {}
    pub._send = lambda topic, body: sent.__setitem__(topic, body)  # type: ignore[method-assign]
    try:
        pub._publish_rows()
    finally:
        pub.sock.close(linger=0)
    np.testing.assert_array_equal(decode_batch(sent[b"samples"]).seq, seq)
    kept = seq[seq % CFG.service.decimation == 0]
    if kept.size:
        np.testing.assert_array_equal(decode_batch(sent[b"decimated"], "decimated").seq, kept)
    else:
        assert b"decimated" not in sent
    assert pub.published_rows == seq.size
    assert pub.last_seq == seq[-1]


# --- the status map -----------------------------------------------------------------------


def test_the_status_map_follows_a_replaced_trajectory_and_gains() -> None:
    """status_dict keeps the records' dicts while the same objects are in use."""
    engine = _engine()
    first = status_dict(engine)
    assert first["trajectory"] == to_dict(HOLD)
    assert status_dict(engine)["trajectory"] == first["trajectory"]
    step = Trajectory(kind="step", offset_um=0.0, target_um=5.0, ramp_s=0.01)
    engine.trajectory = step  # what Engine.publish does once the loop has it
    engine.cfg = replace(engine.cfg, {"controller": {"lambda_rad_s": 7000.0}})
    later = status_dict(engine)
    assert later["trajectory"] == to_dict(step)
    assert later["gains"] == to_dict(engine.cfg.controller)
    assert later["gains"] != first["gains"]
