"""The parameter slot and the telemetry ring under real concurrency.

The RT side runs as a compiled nogil loop in its own thread, truly in parallel with the
Python side (the GIL is released for its whole run). Every row and every slot copy
carries its own sequence number in every column, so a torn or reordered transfer shows up
as a row whose columns disagree, a sequence number that goes backwards, or a count that
does not add up. Nothing sleeps: threads finish after a bounded number of iterations and
are joined with a timeout.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from rtctl.engine.shm import ParamSlot, TelemetryRing
from rtctl.errors import ConfigError
from rtctl.kernels.atomics import load_acquire, load_relaxed, store_relaxed, store_release
from rtctl.kernels.jit import inline_kernel, kernel
from rtctl.kernels.shm import (
    RING_HEAD,
    RING_TAIL,
    ring_commit,
    ring_reserve,
    slot_try_read,
)

JOIN_S = 20.0  # generous: every thread below ends on its own well within a second or two
DEADLINE_S = 10.0  # a consumer or writer gives up (and stops its peer) after this long
N_COLS = 12


def _in_thread(fn: Callable[..., Any], *args: Any) -> tuple[threading.Event, list[Any]]:
    """Start fn(*args) in a thread; the list receives its result (or exception), the
    event is set when it has returned."""
    result: list[Any] = []
    finished = threading.Event()

    def run() -> None:
        try:
            result.append(fn(*args))
        except BaseException as exc:  # re-raised by _join
            result.append(exc)
        finally:
            finished.set()

    threading.Thread(target=run, daemon=True).start()
    return finished, result


def _join(finished: threading.Event, result: list[Any]) -> Any:
    assert finished.wait(JOIN_S), "thread did not finish"
    if isinstance(result[0], BaseException):
        raise result[0]
    return result[0]


@kernel
def _load(arr: np.ndarray, i: int) -> int:
    return int(load_acquire(arr, i))


@kernel
def _store(arr: np.ndarray, i: int, value: int) -> None:
    store_release(arr, i, value)


# --- ring --------------------------------------------------------------------------------


@kernel
def _produce(
    rows: np.ndarray, ctrl: np.ndarray, capacity: int, n_rows: int, burst: int, pause: int
) -> int:
    """The RT side: offer rows seq = 1..n_rows, column j = seq*(j+1), never waiting (a
    full ring drops the row); after every ``burst`` rows spin ``pause`` iterations, so
    phases faster and slower than the consumer alternate. Returns the rows dropped."""
    dropped = 0
    sink = 0
    for seq in range(1, n_rows + 1):
        idx = ring_reserve(ctrl, capacity)
        if idx < 0:
            dropped += 1
        else:
            for j in range(rows.shape[1]):
                rows[idx, j] = seq * (j + 1.0)
            ring_commit(ctrl)
        if seq % burst == 0:
            for _ in range(pause):
                sink += load_relaxed(ctrl, RING_HEAD)  # an atomic load is never elided
    return dropped + 0 * sink


@kernel
def _produce_lossless(
    rows: np.ndarray, ctrl: np.ndarray, capacity: int, n_rows: int, stop: np.ndarray
) -> int:
    """Like _produce, but spins while the ring is full (test-only: the RT side never
    waits) unless stop[0] is raised. Returns the rows pushed."""
    for seq in range(1, n_rows + 1):
        while load_relaxed(ctrl, RING_HEAD) - load_acquire(ctrl, RING_TAIL) >= capacity:
            if load_acquire(stop, 0):
                return seq - 1
        idx = ring_reserve(ctrl, capacity)
        for j in range(rows.shape[1]):
            rows[idx, j] = seq * (j + 1.0)
        ring_commit(ctrl)
    return n_rows


class _RowChecker:
    """Checks drained batches: columns consistent, seq strictly increasing."""

    def __init__(self, n_cols: int) -> None:
        self.factors = np.arange(1.0, n_cols + 1.0)
        self.last_seq = 0.0
        self.received = 0

    def check(self, batch: np.ndarray) -> None:
        if batch.shape[0] == 0:
            return
        seqs = batch[:, 0]
        torn = np.flatnonzero((batch != seqs[:, None] * self.factors).any(axis=1))
        assert torn.size == 0, f"inconsistent row {batch[torn[0]]}"
        assert np.all(seqs == np.floor(seqs)), "non-integer seq"
        steps = np.diff(np.concatenate(([self.last_seq], seqs)))
        assert np.all(steps > 0), f"seq not increasing after {self.last_seq}: {seqs[:8]}"
        self.last_seq = float(seqs[-1])
        self.received += batch.shape[0]


def _consume(
    ring: TelemetryRing,
    produced: threading.Event,
    seed: int,
    pace_s: float,
    stop: np.ndarray | None = None,
) -> _RowChecker:
    """The Python side: drain random-sized batches until the producer has returned and
    the ring is empty, waiting ``pace_s`` on the producer's end between drains (pacing).
    Past DEADLINE_S, raise ``stop`` for the producer and fail."""
    rng = np.random.default_rng(seed)
    checker = _RowChecker(ring.n_cols)
    deadline = time.monotonic() + DEADLINE_S
    while True:
        finished = produced.is_set()  # read before draining: then an empty ring means the end
        checker.check(ring.drain(int(rng.integers(1, 2 * ring.capacity))))
        if finished and ring.pending == 0:
            return checker
        if time.monotonic() > deadline:
            if stop is not None:
                _store(stop, 0, 1)
            pytest.fail(f"consumer gave up after {checker.received} rows")
        if pace_s:
            produced.wait(pace_s)


@pytest.fixture(scope="module", autouse=True)
def _compiled() -> None:
    """Compile (or load) every kernel before a test starts threads, so no thread spends
    its run compiling while holding the GIL."""
    ring = TelemetryRing(2, N_COLS)
    flag = np.zeros(1, dtype=np.int64)
    _produce(ring.rows, ring.ctrl, 2, 0, 1, 0)
    _produce_lossless(ring.rows, ring.ctrl, 2, 0, flag)
    _store(flag, 0, _load(flag, 0))
    ring.drain()
    slot = ParamSlot(N_VALUES)
    slot.publish(np.zeros(N_VALUES))
    _poll(slot.seq, slot.data, np.zeros(N_VALUES), np.zeros(2, dtype=np.int64), 0, 0)


def test_ring_under_load_counts_every_row_once() -> None:
    """Bursts overrun a small ring: every row either arrives intact and in order or is
    counted as dropped, exactly once."""
    n_rows, capacity = 400_000, 1024
    ring = TelemetryRing(capacity, N_COLS)
    produced, result = _in_thread(_produce, ring.rows, ring.ctrl, capacity, n_rows, 4096, 20_000)
    checker = _consume(ring, produced, seed=1, pace_s=1e-4)
    dropped = _join(produced, result)
    assert ring.overflow == dropped
    assert checker.received + ring.overflow == n_rows
    assert 0 < ring.overflow < n_rows  # both regimes happened
    assert ring.pending == 0


def test_ring_large_enough_loses_nothing() -> None:
    """A ring that can hold the whole run: all rows arrive, in order, while the consumer
    drains concurrently; overflow stays 0."""
    n_rows, capacity = 100_000, 1 << 17
    ring = TelemetryRing(capacity, N_COLS)
    produced, result = _in_thread(_produce, ring.rows, ring.ctrl, capacity, n_rows, 1000, 2000)
    checker = _consume(ring, produced, seed=2, pace_s=0.0)
    assert _join(produced, result) == 0
    assert ring.overflow == 0
    assert checker.received == n_rows
    assert checker.last_seq == n_rows


def test_ring_wraps_many_times_without_loss() -> None:
    """A 256-row ring carrying 60k rows (hundreds of wraps) with a producer that waits for
    space: nothing lost, nothing torn, order kept."""
    n_rows, capacity = 60_000, 256
    ring = TelemetryRing(capacity, N_COLS)
    stop = np.zeros(1, dtype=np.int64)
    produced, result = _in_thread(_produce_lossless, ring.rows, ring.ctrl, capacity, n_rows, stop)
    checker = _consume(ring, produced, seed=3, pace_s=0.0, stop=stop)
    assert _join(produced, result) == n_rows
    assert checker.received == n_rows
    assert ring.overflow == 0


def test_full_ring_refuses_and_counts() -> None:
    ring = TelemetryRing(4, 2)
    for _ in range(4):
        idx = ring_reserve(ring.ctrl, ring.capacity)
        assert idx >= 0
        ring.rows[idx] = idx
        ring_commit(ring.ctrl)
    assert ring_reserve(ring.ctrl, ring.capacity) == -1
    assert ring_reserve(ring.ctrl, ring.capacity) == -1
    assert ring.overflow == 2
    assert ring.pending == 4
    np.testing.assert_array_equal(ring.drain(3), [[0, 0], [1, 1], [2, 2]])
    assert ring_reserve(ring.ctrl, ring.capacity) == 0  # count 4 wraps to row 0
    assert ring.pending == 1


def test_empty_drain_returns_no_rows() -> None:
    ring = TelemetryRing(8, 3)
    assert ring.drain().shape == (0, 3)
    assert ring.drain(5).shape == (0, 3)
    assert ring.pending == 0
    assert ring.overflow == 0


@pytest.mark.parametrize("rows", [0, 3, 100, -8, 2.0])
def test_ring_size_must_be_power_of_two(rows: Any) -> None:
    with pytest.raises(ConfigError) as info:
        TelemetryRing(rows, 4)
    assert info.value.field == "telemetry.ring_rows"


# --- slot --------------------------------------------------------------------------------

N_VALUES = 64


def _slot_values(k: float, n: int) -> np.ndarray:
    """(k, k+0.5, k+0.25, ..., 2k): every value determined by k, all exact in float64."""
    v = k + 0.5 ** np.arange(n)
    v[0], v[-1] = k, 2.0 * k
    return v


CTL_STOP = 0  # writer -> reader: the final k, once the writer is done (0 before)
CTL_SEEN = 1  # reader -> writer: distinct k accepted so far


@inline_kernel
def _holds(out: np.ndarray, k: float) -> bool:
    """out is exactly _slot_values(k)."""
    n = out.shape[0]
    ok = out[0] == k and out[n - 1] == 2.0 * k
    for j in range(1, n - 1):
        ok = ok and out[j] == k + 0.5**j
    return bool(ok)


@kernel
def _poll(
    seq: np.ndarray,
    data: np.ndarray,
    out: np.ndarray,
    ctl: np.ndarray,
    min_polls: int,
    max_polls: int,
) -> tuple[int, int, int, int, int]:
    """The RT side: poll slot_try_read, checking every copy it accepts and that a refused
    poll left ``out`` alone, until it has accepted the writer's final k (after at least
    ``min_polls`` polls) or ``max_polls``. Every other poll asks for any stable copy
    (last_seq 0), so copies keep overlapping the writer's stores.
    Returns (polls, accepted, bad, backwards, distinct k); bad counts torn copies
    accepted and refused polls that changed ``out``."""
    last = 0
    last_k = 0.0
    polls = accepted = bad = backwards = distinct = 0
    while polls < max_polls:
        polls += 1
        s = slot_try_read(seq, data, out, last if polls & 1 else 0)
        if s < 0:
            if accepted and not _holds(out, last_k):
                bad += 1
            continue
        last = s
        accepted += 1
        k = out[0]
        if not _holds(out, k):
            bad += 1
        if k < last_k:
            backwards += 1
        if k != last_k:
            distinct += 1
            store_relaxed(ctl, CTL_SEEN, distinct)
        last_k = k
        if polls >= min_polls and k == load_acquire(ctl, CTL_STOP):
            break
    return polls, accepted, bad, backwards, distinct


def _write(slot: ParamSlot, ctl: np.ndarray, enough_seen: int, max_updates: int) -> int:
    """The Python side: publish k = 1, 2, ... until the reader has accepted
    ``enough_seen`` distinct k (however the threads get scheduled), at most max_updates
    or DEADLINE_S; then hand the reader the final k. Returns it."""
    deadline = time.monotonic() + DEADLINE_S
    k = 0
    try:
        while k < max_updates and time.monotonic() < deadline:
            k += 1
            slot.publish(_slot_values(float(k), slot.n_values))
            if _load(ctl, CTL_SEEN) >= enough_seen:
                break
    finally:
        _store(ctl, CTL_STOP, k)
    return k


def test_slot_reader_never_accepts_a_torn_copy() -> None:
    slot = ParamSlot(N_VALUES)
    out = np.zeros(N_VALUES)
    ctl = np.zeros(2, dtype=np.int64)
    read, result = _in_thread(_poll, slot.seq, slot.data, out, ctl, 2_000_000, 10**10)
    wrote, final_k = _in_thread(_write, slot, ctl, 5_000, 200_000)
    n_updates = _join(wrote, final_k)
    polls, accepted, bad, backwards, distinct = _join(read, result)
    assert bad == 0, f"{bad} torn copies used ({accepted} accepted)"
    assert backwards == 0
    assert polls >= 2_000_000
    # Thousands on two free cores; still a few hundred when both threads share one core
    # (about one per scheduler time slice).
    assert distinct >= 100, f"saw only {distinct} of {n_updates} updates"
    np.testing.assert_array_equal(out, _slot_values(float(n_updates), N_VALUES))
    assert slot.seq[0] == 2 * n_updates


def test_slot_try_read_without_news_leaves_out_alone() -> None:
    slot = ParamSlot(3)
    out = np.array([7.0, 8.0, 9.0])
    assert slot_try_read(slot.seq, slot.data, out, 0) == -1  # never published
    s = slot.publish([1.0, 2.0, 3.0])
    assert s == 2
    assert slot_try_read(slot.seq, slot.data, out, s) == -1  # nothing newer
    np.testing.assert_array_equal(out, [7.0, 8.0, 9.0])
    assert slot_try_read(slot.seq, slot.data, out, 0) == s
    np.testing.assert_array_equal(out, [1.0, 2.0, 3.0])
    assert slot.publish(np.array([4.0, 5.0, 6.0])) == 4


def test_slot_try_read_rejects_a_write_in_progress() -> None:
    slot = ParamSlot(2)
    slot.publish([1.0, 2.0])
    out = np.array([-1.0, -1.0])
    slot.seq[0] += 1  # as the writer leaves it mid-write
    slot.data[0] = [5.0, 6.0]
    assert slot_try_read(slot.seq, slot.data, out, 0) == -1
    np.testing.assert_array_equal(out, [-1.0, -1.0])


@pytest.mark.parametrize(
    "values", [[1.0, np.nan, 3.0], [1.0, np.inf, 3.0], [1.0, 2.0], [[1.0, 2.0, 3.0]], ["a", 1, 2]]
)
def test_publish_refuses_bad_values(values: Any) -> None:
    slot = ParamSlot(3, name="controller.gains")
    with pytest.raises(ConfigError) as info:
        slot.publish(values)
    assert info.value.field == "controller.gains"
    assert slot.seq[0] == 0  # nothing was published


def test_kernels_run_as_plain_python() -> None:
    """Under NUMBA_DISABLE_JIT (as the JIT-equivalence test runs the kernels) the atomics
    fall back to plain Python and the channels still work."""
    script = textwrap.dedent(
        """
        import numpy as np
        from rtctl.kernels.shm import ring_commit, ring_reserve, slot_try_read
        from rtctl.engine.shm import ParamSlot, TelemetryRing
        slot = ParamSlot(2)
        out = np.zeros(2)
        assert slot.publish([1.0, 2.0]) == 2
        assert slot_try_read(slot.seq, slot.data, out, 0) == 2
        assert out.tolist() == [1.0, 2.0]
        ring = TelemetryRing(2, 1)
        for v in (1.0, 2.0, 3.0):
            idx = ring_reserve(ring.ctrl, ring.capacity)
            if idx >= 0:
                ring.rows[idx, 0] = v
                ring_commit(ring.ctrl)
        assert ring.drain().tolist() == [[1.0], [2.0]] and ring.overflow == 1
        print("ok")
        """
    )
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1"}
    proc = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "ok"
