"""``with`` over ``close()``: the one context-manager protocol of rtctl's resources.

Sockets, ports, devices and emulators all follow the same rule: leaving the block closes
the resource, whatever happened inside it, and closing twice is harmless. Writing that
rule once keeps every ``__exit__`` the same.
"""

from __future__ import annotations

from types import TracebackType
from typing import Self

__all__ = ["Closeable"]


class Closeable:
    """Mixin: ``__enter__`` runs :meth:`_enter` (start, connect; nothing by default) and
    returns the object; ``__exit__`` calls :meth:`close`, which subclasses implement."""

    def close(self) -> None:
        raise NotImplementedError

    def _enter(self) -> None:
        """What entering the block does before it returns the object."""

    def __enter__(self) -> Self:
        self._enter()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
