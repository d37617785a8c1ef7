"""Real-time setup helpers: per-thread effect, reported (never raised) refusals.

Every per-thread helper runs in a fresh thread, so the test process's main thread keeps
its scheduling; memory locking is process-wide, so it runs in a child process. The
unprivileged path runs in a child that drops root (and its RT/memlock limits) first.
"""

from __future__ import annotations

import ctypes
import json
import os
import textwrap
import threading
from collections.abc import Callable
from typing import Any, TypeVar

import pytest
from support import run_python

from rtctl.errors import ConfigError
from rtctl.kernels.libc import function
from rtctl.rt.realtime import (
    CpuDmaLatency,
    RealtimeConfig,
    RealtimeSetup,
    SetupResult,
    apply_realtime,
    configure_sched_fifo,
    hold_cpu_dma_latency,
    set_thread_affinity,
    set_timer_slack,
)
from rtctl.schema import build

IS_ROOT = os.geteuid() == 0
T = TypeVar("T")

_prctl = function("prctl", ctypes.c_int, ctypes.c_int, *(ctypes.c_ulong,) * 4)
_PR_GET_TIMERSLACK = 30


def in_thread(fn: Callable[[], T]) -> T:
    """Run ``fn`` in a fresh thread (its own scheduling state) and return its result."""
    out: list[T] = []
    err: list[BaseException] = []

    def target() -> None:
        try:
            out.append(fn())
        except BaseException as exc:
            err.append(exc)

    thread = threading.Thread(target=target)
    thread.start()
    thread.join(60)
    assert not thread.is_alive()
    if err:
        raise err[0]
    return out[0]


def _back_to_other() -> None:
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def _assert_reported(result: SetupResult, name: str) -> None:
    assert isinstance(result, SetupResult)
    assert result.name == name
    assert result.detail


@pytest.fixture(autouse=True)
def _main_thread_untouched() -> Any:
    policy, affinity = os.sched_getscheduler(0), os.sched_getaffinity(0)
    slack = _prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
    yield
    assert os.sched_getscheduler(0) == policy
    assert os.sched_getaffinity(0) == affinity
    assert _prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0) == slack


def test_config_defaults_and_validation() -> None:
    cfg = build(RealtimeConfig, {}, "realtime")
    assert cfg == RealtimeConfig()
    assert (cfg.sched_fifo, cfg.priority, cfg.cpus) == (True, 80, ())
    assert (cfg.lock_memory, cfg.timer_slack_ns, cfg.cpu_dma_latency) == (True, 1, True)
    for data, name in (
        ({"priority": 0}, "realtime.priority"),
        ({"priority": 100}, "realtime.priority"),
        ({"priority": 5.5}, "realtime.priority"),
        ({"timer_slack_ns": -1}, "realtime.timer_slack_ns"),
        ({"sched_fifo": 1}, "realtime.sched_fifo"),
        ({"lock_memory": "yes"}, "realtime.lock_memory"),
        ({"cpu_dma_latency": 0}, "realtime.cpu_dma_latency"),
        ({"cpus": [-1]}, "realtime.cpus"),
        ({"cpus": [True]}, "realtime.cpus"),
        ({"cpus": [1, 1]}, "realtime.cpus"),
        ({"cpus": 1}, "realtime.cpus"),
    ):
        with pytest.raises(ConfigError) as info:
            build(RealtimeConfig, data, "realtime")
        assert info.value.field == name
    assert build(RealtimeConfig, {"cpus": [1], "sched_fifo": False}).cpus == (1,)


@pytest.mark.parametrize("priority", [0, 100, -1, True, 1.5, "80"])
def test_invalid_priority_raises_config_error(priority: Any) -> None:
    with pytest.raises(ConfigError) as info:
        in_thread(lambda: configure_sched_fifo(priority))
    assert info.value.field == "realtime.priority"


def test_apply_refuses_a_malformed_record_before_changing_anything() -> None:
    bad = RealtimeConfig(priority=0, lock_memory=False)  # bounds are build()'s job
    with pytest.raises(ConfigError) as info:
        in_thread(lambda: apply_realtime(bad))
    assert info.value.field == "realtime.priority"


def test_sched_fifo_applies_to_the_calling_thread_only() -> None:
    def body() -> tuple[SetupResult, int, int]:
        result = configure_sched_fifo(10)
        policy, prio = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
        _back_to_other()
        return result, policy, prio

    result, policy, prio = in_thread(body)
    _assert_reported(result, "sched_fifo")
    if IS_ROOT:
        assert result.ok, result.detail
    if result.ok:
        assert (policy, prio) == (os.SCHED_FIFO, 10)
        assert "10" in result.detail
    else:
        assert "EPERM" in result.detail


def test_affinity_pins_the_calling_thread_and_refuses_missing_cpus() -> None:
    cpu = min(os.sched_getaffinity(0))

    def body() -> tuple[SetupResult, set[int], SetupResult, set[int]]:
        missing = set_thread_affinity({(os.cpu_count() or 1) + 7})
        unchanged = os.sched_getaffinity(0)
        pinned = set_thread_affinity({cpu})
        return missing, unchanged, pinned, os.sched_getaffinity(0)

    missing, unchanged, pinned, now = in_thread(body)
    _assert_reported(missing, "affinity")
    assert not missing.ok and "no CPU" in missing.detail
    assert unchanged == os.sched_getaffinity(0)
    _assert_reported(pinned, "affinity")
    assert pinned.ok, pinned.detail
    assert now == {cpu}
    with pytest.raises(ConfigError) as info:
        set_thread_affinity(set())
    assert info.value.field == "realtime.cpus"


def test_timer_slack_is_per_thread_and_read_back() -> None:
    def body() -> tuple[SetupResult, int, SetupResult]:
        result = set_timer_slack(1)
        got = _prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
        return result, got, set_timer_slack(0)

    result, got, reset = in_thread(body)
    _assert_reported(result, "timer_slack")
    assert result.ok and result.detail == "1 ns" and got == 1
    assert reset.ok and "default" in reset.detail
    with pytest.raises(ConfigError) as info:
        set_timer_slack(-1)
    assert info.value.field == "realtime.timer_slack_ns"


def test_cpu_dma_latency_is_held_while_open() -> None:
    result, handle = hold_cpu_dma_latency(0)
    _assert_reported(result, "cpu_dma_latency")
    if IS_ROOT:
        assert result.ok, result.detail
    if result.ok:
        assert isinstance(handle, CpuDmaLatency)
        with handle:
            assert not handle.closed and handle.value_us == 0
        assert handle.closed
        handle.close()  # idempotent
    else:
        assert handle is None
    missing, none = hold_cpu_dma_latency(0, path="/nonexistent/cpu_dma_latency")
    assert not missing.ok and none is None and "no /nonexistent" in missing.detail
    with pytest.raises(ValueError):
        hold_cpu_dma_latency(-1)


def test_apply_realtime_reports_every_step_and_releases() -> None:
    cpu = max(os.sched_getaffinity(0))
    settings = RealtimeConfig(priority=10, cpus=(cpu,), lock_memory=False)

    def body() -> tuple[RealtimeSetup, int, int]:
        setup = apply_realtime(settings)
        policy = os.sched_getscheduler(0)
        setup.release()
        return setup, policy, os.sched_getscheduler(0)

    setup, policy, released = in_thread(body)
    assert [r.name for r in setup.results] == [
        "affinity",
        "timer_slack",
        "sched_fifo",
        "cpu_dma_latency",
    ]
    for r in setup.results:
        _assert_reported(r, r.name)
    assert setup.lacks() == [r for r in setup.results if not r.ok]
    summary = setup.summary()
    assert summary.startswith("realtime: ") and "\n" not in summary
    for r in setup.lacks():
        assert r.name in summary and r.detail in summary
    if IS_ROOT:
        assert setup.lacks() == [], summary
        assert policy == os.SCHED_FIFO
    assert released == os.SCHED_OTHER
    assert setup.dma_latency is None
    setup.release()  # idempotent


def test_release_from_another_thread_restores_sched_other() -> None:
    """The service thread may release while the RT thread still lives."""
    applied, released = threading.Event(), threading.Event()
    setups: list[RealtimeSetup] = []
    policies: list[int] = []

    def rt_thread() -> None:
        setups.append(apply_realtime(RealtimeConfig(priority=10, lock_memory=False)))
        policies.append(os.sched_getscheduler(0))
        applied.set()
        released.wait(30)
        policies.append(os.sched_getscheduler(0))
        _back_to_other()

    thread = threading.Thread(target=rt_thread)
    thread.start()
    try:
        assert applied.wait(30)
        [setup] = setups
        assert setup.thread_id == thread.native_id
        setup.release()
    finally:
        released.set()
        thread.join(30)
    fifo = next(r for r in setup.results if r.name == "sched_fifo")
    assert policies[0] == (os.SCHED_FIFO if fifo.ok else os.SCHED_OTHER)
    assert policies[1] == os.SCHED_OTHER


_CHILD = textwrap.dedent(
    """
    import ctypes, dataclasses, json, os, resource
    from rtctl.kernels.libc import function
    from rtctl.rt.realtime import (RealtimeConfig, apply_realtime, configure_sched_fifo,
                                hold_cpu_dma_latency, lock_memory, set_timer_slack)

    def row(r):
        return dataclasses.asdict(r)

    out = {"privileged": [row(lock_memory())]}
    function("munlockall", ctypes.c_int)()
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    resource.setrlimit(resource.RLIMIT_MEMLOCK, (0, 65536))
    if os.geteuid() == 0:
        os.setgroups([])
        os.setgid(65534)
        os.setuid(65534)
    out["euid"] = os.geteuid()
    rows = [row(configure_sched_fifo(10)), row(lock_memory())]
    resource.setrlimit(resource.RLIMIT_MEMLOCK, (65536, 65536))
    rows += [row(lock_memory()), row(hold_cpu_dma_latency(0)[0]), row(set_timer_slack(1))]
    setup = apply_realtime(RealtimeConfig())
    out["unprivileged"] = rows
    out["lacks"] = [r.name for r in setup.lacks()]
    out["summary"] = setup.summary()
    setup.release()
    print(json.dumps(out))
    """
)


def test_without_privileges_every_helper_reports_what_is_missing() -> None:
    proc = run_python(_CHILD, timeout_s=300)
    assert proc.returncode == 0, proc.stderr  # nothing raised
    out = json.loads(proc.stdout.splitlines()[-1])
    [locked] = out["privileged"]
    if IS_ROOT:
        assert locked["ok"] and "locked" in locked["detail"]
    assert out["euid"] != 0
    fifo, lock_eperm, lock_enomem, dma, slack = out["unprivileged"]
    assert not fifo["ok"] and "EPERM" in fifo["detail"] and "CAP_SYS_NICE" in fifo["detail"]
    assert "LimitRTPRIO" in fifo["detail"]
    assert not lock_eperm["ok"] and "CAP_IPC_LOCK" in lock_eperm["detail"]
    assert not lock_enomem["ok"] and "ENOMEM" in lock_enomem["detail"]
    assert "LimitMEMLOCK" in lock_enomem["detail"]
    assert not dma["ok"] and dma["detail"]
    assert slack["ok"]  # needs no privilege
    assert set(out["lacks"]) == {"sched_fifo", "lock_memory", "cpu_dma_latency"}
    assert "; lacks " in out["summary"] and "sched_fifo (EPERM" in out["summary"]
