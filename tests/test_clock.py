"""The compiled clock: monotonic, never wakes before a deadline, works cached and uncompiled.

This machine is a noisy shared VM: the tests assert only orderings ("not before the
deadline", "between two time.monotonic_ns() reads"), never how late a wake-up was.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from types import FrameType

import numpy as np

from rtctl.kernels.clock import now_ns, sleep_until_ns, spin_until_ns, wait_until_ns
from rtctl.kernels.jit import kernel

REPO = Path(__file__).resolve().parents[1]
PERIOD_NS = 50_000


@kernel
def _stamps(out: np.ndarray) -> None:
    for i in range(out.size):
        out[i] = now_ns()


@kernel
def _paced(deadlines: np.ndarray, woke: np.ndarray, margin_ns: int) -> None:
    for i in range(deadlines.size):
        woke[i] = wait_until_ns(deadlines[i], margin_ns)


@kernel
def _sleep_then_read(deadline_ns: int) -> tuple[int, int]:
    rc = sleep_until_ns(deadline_ns)
    return rc, now_ns()


def test_now_ns_is_clock_monotonic() -> None:
    previous = now_ns()
    for _ in range(1000):
        before = time.monotonic_ns()
        t = now_ns()
        after = time.monotonic_ns()
        assert before <= t <= after
        assert t >= previous
        previous = t


def test_now_ns_in_a_compiled_loop_is_monotonic() -> None:
    out = np.zeros(100_000, dtype=np.int64)
    before = time.monotonic_ns()
    _stamps(out)
    after = time.monotonic_ns()
    assert np.all(np.diff(out) >= 0)
    assert before <= out[0] and out[-1] <= after


def test_sleep_until_never_returns_before_the_deadline() -> None:
    for offset_ns in (0, 1, 20_000, 200_000):
        deadline = now_ns() + offset_ns
        assert sleep_until_ns(deadline) == 0
        assert time.monotonic_ns() >= deadline


def test_sleep_until_a_past_deadline_returns_at_once() -> None:
    assert sleep_until_ns(now_ns() - 1_000_000) == 0
    assert sleep_until_ns(0) == 0
    assert sleep_until_ns(-5) == 0  # not EINVAL for a negative tv_sec


def test_spin_and_wait_return_the_time_at_or_after_the_deadline() -> None:
    for offset_ns in (0, 10_000, 100_000):
        deadline = now_ns() + offset_ns
        woke = spin_until_ns(deadline)
        assert deadline <= woke <= time.monotonic_ns()
    for margin_ns in (0, 20_000, 10**9):  # a margin beyond the deadline only spins
        deadline = now_ns() + 100_000
        woke = wait_until_ns(deadline, margin_ns)
        assert deadline <= woke <= time.monotonic_ns()


def test_compiled_loop_paced_by_absolute_deadlines() -> None:
    for margin_ns in (0, 20_000):
        deadlines = now_ns() + PERIOD_NS * np.arange(1, 201, dtype=np.int64)
        woke = np.zeros_like(deadlines)
        _paced(deadlines, woke, margin_ns)
        assert np.all(woke >= deadlines)
    deadline = now_ns() + 100_000
    rc, after = _sleep_then_read(deadline)
    assert rc == 0 and after >= deadline


def test_a_signal_does_not_cut_the_sleep_short() -> None:
    """clock_nanosleep returns EINTR when a handler runs on the sleeping thread: resumed."""
    handled = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        handled.set()

    started = threading.Event()
    outcome: list[tuple[int, int, int]] = []

    def sleeper() -> None:
        deadline = now_ns() + 100_000_000
        started.set()
        rc = sleep_until_ns(deadline)  # GIL released: the main thread runs meanwhile
        outcome.append((rc, time.monotonic_ns(), deadline))

    previous = signal.signal(signal.SIGUSR1, on_signal)
    try:
        thread = threading.Thread(target=sleeper)
        thread.start()
        assert started.wait(10)
        assert thread.ident is not None
        signal.pthread_kill(thread.ident, signal.SIGUSR1)
        thread.join(10)
        assert handled.wait(10)
    finally:
        signal.signal(signal.SIGUSR1, previous)
    [(rc, woke, deadline)] = outcome
    assert rc == 0
    assert woke >= deadline


_CACHE_SCRIPT = textwrap.dedent(
    """
    import json, sys, time
    from rtctl.kernels.clock import now_ns, sleep_until_ns, spin_until_ns, wait_until_ns
    from rtctl.kernels.jit import kernel

    @kernel
    def loop(n):
        t0 = now_ns()
        sleep_until_ns(t0 + 1000)
        t = t0
        for _ in range(n):
            t = wait_until_ns(t + 1000, 500)
        return t0, t

    before = time.monotonic_ns()
    t0, t = loop(10)
    after = time.monotonic_ns()
    out = {"ordered": before <= t0 <= t <= after, "hits": sum(loop.stats.cache_hits.values())}
    if out["hits"] == 0:
        llvm = "".join(loop.inspect_llvm().values()) + "".join(now_ns.inspect_llvm().values())
        out["calls_libc"] = "rtctl_clock_gettime" in llvm and "rtctl_clock_nanosleep" in llvm
        out["allocates"] = "NRT_MemInfo_alloc" in llvm
    print(json.dumps(out))
    """
)


def _run(script: Path, env: dict[str, str]) -> dict[str, object]:
    proc = subprocess.run(
        [sys.executable, str(script)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    result: dict[str, object] = json.loads(proc.stdout.splitlines()[-1])
    return result


def test_cached_machine_code_resolves_libc_in_a_fresh_process(tmp_path: Path) -> None:
    """Compile in one process, load from numba's cache in the next: the libc symbols must
    resolve there too; and the compiled code calls libc directly, allocating nothing."""
    script = tmp_path / "clock_cache_probe.py"
    script.write_text(_CACHE_SCRIPT)
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    env.pop("NUMBA_DISABLE_JIT", None)
    first = _run(script, env)
    assert first == {"ordered": True, "hits": 0, "calls_libc": True, "allocates": False}
    second = _run(script, env)
    assert second["ordered"] is True
    assert isinstance(second["hits"], int) and second["hits"] > 0


def test_the_same_functions_run_uncompiled(tmp_path: Path) -> None:
    """Under NUMBA_DISABLE_JIT the intrinsics give way to their Python faces."""
    script = tmp_path / "clock_nojit_probe.py"
    script.write_text(
        textwrap.dedent(
            """
            import json, time
            from rtctl.kernels.clock import now_ns, sleep_until_ns, spin_until_ns, wait_until_ns
            before = time.monotonic_ns()
            t = now_ns()
            d = t + 100_000
            rc = sleep_until_ns(d)
            woke = time.monotonic_ns()
            s = spin_until_ns(woke + 10_000)
            w = wait_until_ns(s + 100_000, 20_000)
            ok = before <= t and rc == 0 and woke >= d and s >= woke + 10_000
            print(json.dumps({"ok": ok and w >= s + 100_000, "compiled": hasattr(now_ns, "stats")}))
            """
        )
    )
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    assert _run(script, env) == {"ok": True, "compiled": False}
