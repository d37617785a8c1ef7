"""A small memo for values derived from frozen configuration records.

Keyed by the records' identities, not their equality: equal records can still differ in
what a result shows (0.0 and -0.0, or 1 and 1.0, compare equal), and hashing a whole
RtctlConfig costs more than some of the work saved. The memo keeps its keys alive, so no
other object can take a remembered id while its entry exists.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Generic, TypeVar

__all__ = ["IdentityMemo"]

V = TypeVar("V")


class IdentityMemo(Generic[V]):
    """Up to ``size`` values, each computed once from the records it is keyed by
    (the oldest entry goes first). The values are shared: store only immutable ones, or
    arrays the owner never hands out."""

    def __init__(self, size: int) -> None:
        self._size = size
        self._entries: dict[tuple[int, ...], tuple[tuple[object, ...], V]] = {}
        self._lock = threading.Lock()

    def get(self, key: tuple[object, ...], compute: Callable[[], V]) -> V:
        """The value remembered for exactly these objects, or ``compute()``'s (remembered
        unless it raised)."""
        ids = tuple(map(id, key))
        entry = self._entries.get(ids)
        if entry is not None:  # the entry holds its key objects: same ids, same objects
            return entry[1]
        value = compute()
        with self._lock:
            self._entries[ids] = (key, value)
            while len(self._entries) > self._size:
                del self._entries[next(iter(self._entries))]
        return value

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()

    def __len__(self) -> int:
        return len(self._entries)
