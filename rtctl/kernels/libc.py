"""The C library, loaded once, and the errno helpers of everything that calls it.

One handle (:data:`LIBC`, loaded with ``use_errno=True``) serves the clock kernels
(``rtctl.kernels.clock`` binds ``clock_gettime``/``clock_nanosleep`` for compiled code),
the real-time setup (``rtctl.rt.realtime``: ``mlockall``, ``prctl``) and the sensor
readers (``drivers.ild_stream``: ``recv``, ``drivers.ild_rs422``: ``read``, both called
from compiled code and reading errno through :data:`errno_location`).

Each user declares its own prototype with :func:`function`: ``LIBC.name`` is one object
per handle (ctypes caches it), so two modules setting different ``argtypes`` on it would
silently overwrite each other, while ``LIBC[name]`` is a new function object on the same
symbol. A failure becomes an :class:`OSError` the way the ``os`` module raises one:
``OSError(errno, os.strerror(errno))``, which Python turns into its subclass
(PermissionError for EPERM...); :func:`errno_name` spells one for a message.

This module sits at the bottom layer (with the kernels, which cannot import rtctl.rt) and
imports neither numba nor anything of rtctl.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
from typing import Any

__all__ = [
    "LIBC",
    "address",
    "check_minus_one",
    "errno_error",
    "errno_location",
    "errno_name",
    "function",
    "last_error",
]

LIBC = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def errno_error(code: int) -> OSError:
    """The OSError for ``code``: errno and strerror set, as the ``os`` module raises it."""
    return OSError(code, os.strerror(code))


def last_error() -> OSError:
    """The OSError of the errno this thread's last ctypes call through :data:`LIBC` left
    (ctypes' private copy, so Python's own calls in between cannot change it)."""
    return errno_error(ctypes.get_errno())


def errno_name(code: int | None) -> str:
    """``"EPERM (Operation not permitted)"``: the symbol and its text, for a message."""
    code = code or 0
    return f"{errno.errorcode.get(code, str(code))} ({os.strerror(code)})"


def check_minus_one(result: Any, func: Any, args: Any) -> Any:
    """A ctypes ``errcheck``: -1 (the C library's failure) raises :func:`last_error`."""
    if result == -1:
        raise last_error()
    return result


def function(name: str, restype: Any, *argtypes: Any, checked: bool = False) -> Any:
    """A prototype of libc's ``name`` of its own (declaring it changes no other user's).

    ``checked``: a return of -1 raises the OSError of the errno it left, so a Python
    caller handles a libc call like an ``os`` one. Compiled code calls the bare symbol
    (numba ignores ``errcheck``) and reads errno through :data:`errno_location`.
    """
    fn = LIBC[name]
    fn.restype = restype
    fn.argtypes = argtypes
    if checked:
        fn.errcheck = check_minus_one
    return fn


def address(fn: Any) -> int:
    """The machine address of a libc function object (to bind a symbol for compiled code)."""
    addr = ctypes.cast(fn, ctypes.c_void_p).value
    if not addr:  # pragma: no cover - a symbol libc exports has an address
        raise ImportError(f"libc has no {getattr(fn, '__name__', fn)}")
    return int(addr)


# int *__errno_location(void): where this thread's errno lives; compiled code reads it
# (``peek_i32(errno_location())``) right after a failed call, with no Python in between.
errno_location = function("__errno_location", ctypes.c_int64)
