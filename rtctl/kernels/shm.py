"""Compiled halves of the two channels between the RT loop and the Python threads.

Both sides of each channel run compiled code built on :mod:`rtctl.kernels.atomics`: the RT
loop calls the ``inline_kernel`` functions inside its tick; the Python threads call the
others (nogil) through :mod:`rtctl.engine.shm`. Every cross-thread ordering below is an LLVM
atomic ordering, so it binds the optimiser (which would otherwise reorder or cache plain
array accesses) as well as the CPU. Nothing here waits, locks or allocates.

Parameter slot (seqlock; one writer thread, the RT loop the one reader)
    ``seq`` int64[>=1]: seq[0] is even when the payload is stable, odd while it is being
    written; it only grows (+2 per publish, 0 = never published).
    ``data`` float64[2, n]: row 0 the payload (writer-owned), row 1 the reader's scratch
    (reader-owned), so a read can be checked before anything reaches the reader's values.

Telemetry ring (single producer: the RT loop; single consumer: a Python thread)
    ``rows`` float64[capacity, n_cols], capacity a power of two, row of count c at
    c & (capacity - 1).
    ``ctrl`` int64[RING_CTRL_SIZE]: running counts, never reset. RING_HEAD rows committed
    and RING_OVERFLOW rows dropped (both producer-written), RING_TAIL rows consumed
    (consumer-written), on another cache line (when ``ctrl`` starts on one) so the two
    sides do not invalidate each other's line on every row.
"""

from __future__ import annotations

import numpy as np

from rtctl.kernels.atomics import (
    fence_acquire,
    fence_release,
    load_acquire,
    load_relaxed,
    store_relaxed,
    store_release,
)
from rtctl.kernels.jit import inline_kernel, kernel

__all__ = [
    "RING_CTRL_SIZE",
    "RING_HEAD",
    "RING_OVERFLOW",
    "RING_TAIL",
    "SLOT_SEQ",
    "ring_commit",
    "ring_drain",
    "ring_overflow",
    "ring_pending",
    "ring_reserve",
    "slot_publish",
    "slot_try_read",
]

SLOT_SEQ = 0
RING_HEAD = 0
RING_OVERFLOW = 1
RING_TAIL = 8  # 64 bytes after RING_HEAD
RING_CTRL_SIZE = 16


@kernel
def slot_publish(seq: np.ndarray, data: np.ndarray, values: np.ndarray) -> int:
    """Writer: publish ``values`` (float64[n]) and return the new, even sequence number.

    One writer at a time (the caller serialises them); never waits for the reader.
    """
    n = data.shape[1]
    if values.shape[0] != n:
        raise ValueError("slot_publish: values and payload differ in length")
    # Only this writer stores seq[0], so reading it back needs no ordering.
    s = load_relaxed(seq, SLOT_SEQ)
    store_relaxed(seq, SLOT_SEQ, s + 1)
    # A release *store* of the odd number would not do: it keeps earlier accesses before
    # it, but the payload stores come later and could be moved (by LLVM, or an AArch64
    # core) ahead of it; a reader could then see new payload between two readings of the
    # old even number. The release fence keeps the odd store before every store below.
    fence_release()
    for j in range(n):
        store_relaxed(data, (0, j), values[j])
    # Release: every payload store above is visible before the even number is.
    store_release(seq, SLOT_SEQ, s + 2)
    return s + 2


@inline_kernel
def slot_try_read(seq: np.ndarray, data: np.ndarray, out: np.ndarray, last_seq: int) -> int:
    """Reader (RT loop, never waits): copy a published payload newer than ``last_seq``
    into ``out`` (float64[n]) and return its sequence number; or return -1 and leave
    ``out`` untouched when nothing is newer, a write is in progress, or a write overlapped
    the copy. Start with ``last_seq`` = 0 (0 = never published); retry on the next tick.
    """
    n = data.shape[1]
    if out.shape[0] != n:
        raise ValueError("slot_try_read: out and payload differ in length")
    # Acquire: the payload loads below cannot be moved before this load, and they see at
    # least every store the writer made before publishing s1.
    s1 = load_acquire(seq, SLOT_SEQ)
    if s1 & 1 or s1 <= last_seq:
        return -1
    for j in range(n):
        # Relaxed: the writer may be storing these right now; each load still yields a
        # whole value some writer stored, and the check below rejects a mixture.
        data[1, j] = load_relaxed(data, (0, j))
    # The payload loads must complete before seq is read again. An acquire load of seq
    # would only order what comes after it; the acquire fence orders the loads before
    # it: if any of them saw a store of a later publish, this reading sees that
    # publish's odd (or a later) number (fence-to-fence synchronisation with the
    # writer's release fence).
    fence_acquire()
    if load_relaxed(seq, SLOT_SEQ) != s1:
        return -1
    # Scratch row 1 is the reader's own: plain accesses (here and above).
    for j in range(n):
        out[j] = data[1, j]
    return s1


@inline_kernel
def ring_reserve(ctrl: np.ndarray, capacity: int) -> int:
    """Producer (RT loop, never waits): the row index to fill next, or -1 when the ring
    is full (the row is dropped and counted in RING_OVERFLOW). Fill ``rows[index, :]``
    with plain stores, then call :func:`ring_commit`."""
    head = load_relaxed(ctrl, RING_HEAD)  # the producer's own count
    # Acquire pairs with the consumer's release of the tail: its copies out of the rows
    # it consumed are done before the row stores that follow overwrite them.
    tail = load_acquire(ctrl, RING_TAIL)
    if head - tail >= capacity:
        # Release (free on x86) so a reader of the counter never sees it run ahead of
        # what it counts; only the producer writes it, so read-then-store is not a race.
        store_release(ctrl, RING_OVERFLOW, load_relaxed(ctrl, RING_OVERFLOW) + 1)
        return -1
    return head & (capacity - 1)


@inline_kernel
def ring_commit(ctrl: np.ndarray) -> None:
    """Producer: publish the row filled after a successful :func:`ring_reserve`."""
    # Release: the plain row stores before this call become visible before the new head
    # (the optimiser may not sink them below it, nor the CPU reorder them past it).
    store_release(ctrl, RING_HEAD, load_relaxed(ctrl, RING_HEAD) + 1)


@kernel
def ring_drain(rows: np.ndarray, ctrl: np.ndarray, out: np.ndarray) -> int:
    """Consumer: copy up to len(out) oldest committed rows into ``out`` (oldest first),
    free them for the producer and return how many were copied."""
    if out.shape[1] != rows.shape[1]:
        raise ValueError("ring_drain: out and rows differ in columns")
    mask = rows.shape[0] - 1
    tail = load_relaxed(ctrl, RING_TAIL)  # the consumer's own count
    # Acquire pairs with ring_commit's release: the rows up to head are complete.
    head = load_acquire(ctrl, RING_HEAD)
    count = min(head - tail, out.shape[0])
    for k in range(count):
        r = (tail + k) & mask
        for j in range(rows.shape[1]):
            out[k, j] = rows[r, j]
    # Release: the row loads above finish before the producer may see them free (neither
    # the optimiser nor the CPU may move them after this store).
    store_release(ctrl, RING_TAIL, tail + count)
    return count


@inline_kernel
def ring_pending(ctrl: np.ndarray) -> int:
    """Committed rows not yet consumed (exact from the consumer's side)."""
    return load_acquire(ctrl, RING_HEAD) - load_acquire(ctrl, RING_TAIL)


@inline_kernel
def ring_overflow(ctrl: np.ndarray) -> int:
    """Rows dropped so far because the ring was full."""
    return load_acquire(ctrl, RING_OVERFLOW)
