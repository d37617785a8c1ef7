"""Python halves of the channels to the RT loop: the parameter slot and the telemetry ring.

These classes own the preallocated arrays, validate what Python hands over, and call the
compiled helpers of :mod:`rtctl.kernels.shm` for every shared access, so the Python side
gets the same atomic orderings as the RT side (numpy element access from Python makes no
ordering promise). The RT loop receives the arrays (``ParamSlot.seq``/``data``,
``TelemetryRing.rows``/``ctrl``) and calls ``slot_try_read``, ``ring_reserve`` and
``ring_commit`` in its tick; none of those waits.

Each side of a channel is single-threaded by protocol (one writer, one consumer); a lock
here serialises Python callers so that stays true. The RT side takes no lock.
"""

from __future__ import annotations

import operator
import threading
from typing import Any

import numpy as np

from rtctl.errors import ConfigError
from rtctl.kernels.shm import (
    RING_CTRL_SIZE,
    ring_drain,
    ring_overflow,
    ring_pending,
    slot_publish,
)

__all__ = ["ParamSlot", "TelemetryRing"]

_CACHE_LINE = 64  # bytes


def _line_aligned_zeros(shape: tuple[int, ...], dtype: Any) -> np.ndarray:
    """Zeros starting on a cache-line boundary, so the layouts of rtctl.kernels.shm put
    the producer's and the consumer's counters on different lines."""
    dt = np.dtype(dtype)
    nbytes = int(np.prod(shape)) * dt.itemsize
    raw = np.zeros(nbytes + _CACHE_LINE, dtype=np.uint8)
    start = -raw.ctypes.data % _CACHE_LINE
    out: np.ndarray = raw[start : start + nbytes].view(dt).reshape(shape)
    return out


class ParamSlot:
    """Seqlock slot for ``n_values`` float64 parameters, written from Python threads and
    read by the RT loop with ``slot_try_read(slot.seq, slot.data, out, last_seq)``.

    ``seq`` is int64[1]; ``data`` is float64[2, n_values]: row 0 the published payload,
    row 1 the reader's scratch (see rtctl.kernels.shm). The RT loop keeps its current
    values in its own ``out`` and starts with last_seq = 0 (nothing published yet).
    ``name`` is the configuration path named in validation errors.
    """

    def __init__(self, n_values: int, name: str = "params") -> None:
        if n_values < 1:
            raise ValueError(f"ParamSlot needs at least one value, got {n_values}")
        self.n_values = n_values
        self.name = name
        self.seq = _line_aligned_zeros((1,), np.int64)
        self.data = _line_aligned_zeros((2, n_values), np.float64)
        self._lock = threading.Lock()

    def publish(self, values: Any) -> int:
        """Publish ``values`` (n_values finite numbers) and return their sequence number.

        Never waits for the reader; an update the reader misses is superseded, not queued.
        Raises ConfigError (field ``name``) for a wrong shape or a non-finite value.
        """
        try:
            arr = np.ascontiguousarray(values, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ConfigError(self.name, f"not an array of numbers: {exc}") from None
        if arr.shape != (self.n_values,):
            raise ConfigError(self.name, f"expected {self.n_values} values, got shape {arr.shape}")
        if not np.isfinite(arr).all():
            bad = np.flatnonzero(~np.isfinite(arr)).tolist()
            raise ConfigError(self.name, f"non-finite value at index {bad}")
        with self._lock:
            return int(slot_publish(self.seq, self.data, arr))


class TelemetryRing:
    """Single-producer single-consumer ring of ``capacity`` rows of ``n_cols`` float64.

    The RT loop produces with ``ring_reserve(ring.ctrl, ring.capacity)``, a write of
    ``ring.rows[index, :]`` and ``ring_commit(ring.ctrl)``; one Python thread consumes
    with :meth:`drain`. A full ring drops rows (counted in :attr:`overflow`), never waits.
    """

    def __init__(self, capacity: int, n_cols: int) -> None:
        try:
            rows = operator.index(capacity)
        except TypeError:
            rows = 0
        if rows < 1 or rows & (rows - 1):
            raise ConfigError(
                "telemetry.ring_rows", f"must be a power of two (1, 2, 4, ...), got {capacity!r}"
            )
        if n_cols < 1:
            raise ValueError(f"TelemetryRing needs at least one column, got {n_cols}")
        self.capacity = rows
        self.n_cols = n_cols
        self.rows = _line_aligned_zeros((rows, n_cols), np.float64)
        self.ctrl = _line_aligned_zeros((RING_CTRL_SIZE,), np.int64)
        self._lock = threading.Lock()

    def drain(self, max_rows: int | None = None) -> np.ndarray:
        """Remove and return (a copy of) the oldest committed rows, at most ``max_rows``
        (all pending if None), oldest first; shape (k, n_cols), k may be 0."""
        if max_rows is not None and max_rows < 0:
            raise ValueError(f"max_rows must be >= 0, got {max_rows}")
        with self._lock:
            # Only this consumer advances the tail: pending can only grow until the copy.
            want = self.pending if max_rows is None else min(max_rows, self.pending)
            out = np.empty((want, self.n_cols), dtype=np.float64)
            got = int(ring_drain(self.rows, self.ctrl, out))
        return out[:got]

    @property
    def pending(self) -> int:
        """Rows committed by the producer and not yet drained."""
        return int(ring_pending(self.ctrl))

    @property
    def overflow(self) -> int:
        """Rows the producer dropped so far because the ring was full."""
        return int(ring_overflow(self.ctrl))
