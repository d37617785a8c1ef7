"""Monotonic time and absolute-deadline waits, callable from compiled (nopython, nogil) code.

The paced loop runs a whole tick with the GIL released, so reading the clock and sleeping
must not touch Python: ``time.monotonic_ns`` cannot be called from nopython code, and
Python 3.11 has no ``clock_nanosleep``. The libc functions are called directly instead:
a numba intrinsic declares them in the LLVM module and passes a ``struct timespec`` that
lives on the stack (an ``alloca`` in the function's entry block, which LLVM keeps out of
any loop the call is inlined into), so a call allocates nothing and creates no object.
``clock_gettime(CLOCK_MONOTONIC)`` goes through the vDSO: about 20 ns, no system call.

The symbols are declared under private names (``rtctl_clock_gettime``...) bound to libc's
addresses (the one handle of :mod:`rtctl.kernels.libc`) with ``llvmlite.binding.add_symbol``
at import, before anything is compiled or loaded from numba's cache. That resolves them in
a fresh process that loads cached machine code without relying on LLVM finding libc
symbols in the process by itself, and cannot collide with another declaration of the libc
names carrying a different signature.

Under ``NUMBA_DISABLE_JIT=1`` (the JIT equivalence test, debugging) the same functions run
as plain Python: the intrinsics sit behind ``numba.extending.overload`` on Python functions
that use ``time.monotonic_ns`` and libc's ``clock_nanosleep`` through ctypes.

Pacing per DESIGN.md: a SCHED_FIFO thread that never sleeps is throttled by the kernel,
and a sleep alone wakes late by the wake-up latency; :func:`wait_until_ns` sleeps until
a margin before the deadline, then spins on the clock to it.

Linux on a 64-bit ABI only (``struct timespec`` is two 64-bit integers there).
"""

from __future__ import annotations

import ctypes
import errno
import importlib
import time
from collections.abc import Callable
from typing import Any

from numba import types

from rtctl.kernels.jit import kernel
from rtctl.kernels.libc import address, function

# Untyped for mypy (llvmlite has no stubs; numba's partial annotations get in the way).
llvm_binding: Any = importlib.import_module("llvmlite.binding")
ir: Any = importlib.import_module("llvmlite.ir")
cgutils: Any = importlib.import_module("numba.core.cgutils")
_extending: Any = importlib.import_module("numba.extending")
intrinsic: Callable[[Any], Any] = _extending.intrinsic
overload: Callable[[Any], Callable[[Any], Any]] = _extending.overload

__all__ = ["now_ns", "sleep_until_ns", "spin_until_ns", "wait_until_ns"]

CLOCK_MONOTONIC = 1  # <linux/time.h>
TIMER_ABSTIME = 1
_NS_PER_S = 1_000_000_000
_EINTR = errno.EINTR

if ctypes.sizeof(ctypes.c_long) != 8:  # pragma: no cover - 32-bit ABIs are not supported
    raise ImportError("rtctl.kernels.clock needs a 64-bit Linux ABI (64-bit struct timespec)")


class _Timespec(ctypes.Structure):
    _fields_ = (("tv_sec", ctypes.c_int64), ("tv_nsec", ctypes.c_int64))


_c_clock_gettime = function("clock_gettime", ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec))
_c_clock_nanosleep = function(
    "clock_nanosleep",
    ctypes.c_int,
    ctypes.c_int,
    ctypes.c_int,
    ctypes.POINTER(_Timespec),
    ctypes.POINTER(_Timespec),
)

_SYM_GETTIME = "rtctl_clock_gettime"
_SYM_NANOSLEEP = "rtctl_clock_nanosleep"
llvm_binding.add_symbol(_SYM_GETTIME, address(_c_clock_gettime))
llvm_binding.add_symbol(_SYM_NANOSLEEP, address(_c_clock_nanosleep))

_I32 = ir.IntType(32)
_I64 = ir.IntType(64)
_TIMESPEC = ir.LiteralStructType([_I64, _I64])


def _timespec_field(builder: Any, ts: Any, index: int) -> Any:
    return builder.gep(ts, [_I32(0), _I32(index)], inbounds=True)


@intrinsic
def _clock_gettime_monotonic_ns(typingctx: Any) -> Any:
    """CLOCK_MONOTONIC as int64 ns (it cannot fail for a valid clock and a valid pointer)."""

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        fnty = ir.FunctionType(_I32, [_I32, _TIMESPEC.as_pointer()])
        fn = cgutils.get_or_insert_function(builder.module, fnty, _SYM_GETTIME)
        ts = cgutils.alloca_once(builder, _TIMESPEC)
        builder.call(fn, [_I32(CLOCK_MONOTONIC), ts])
        sec = builder.load(_timespec_field(builder, ts, 0))
        nsec = builder.load(_timespec_field(builder, ts, 1))
        return builder.add(builder.mul(sec, _I64(_NS_PER_S)), nsec)

    return types.int64(), codegen


@intrinsic
def _clock_nanosleep_abs(typingctx: Any, sec: Any, nsec: Any) -> Any:
    """One clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME) call; its return code (0/errno)."""

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        fnty = ir.FunctionType(_I32, [_I32, _I32, _TIMESPEC.as_pointer(), _TIMESPEC.as_pointer()])
        fn = cgutils.get_or_insert_function(builder.module, fnty, _SYM_NANOSLEEP)
        ts = cgutils.alloca_once(builder, _TIMESPEC)
        builder.store(args[0], _timespec_field(builder, ts, 0))
        builder.store(args[1], _timespec_field(builder, ts, 1))
        null = ir.Constant(_TIMESPEC.as_pointer(), None)
        rc = builder.call(fn, [_I32(CLOCK_MONOTONIC), _I32(TIMER_ABSTIME), ts, null])
        return builder.sext(rc, _I64)

    return types.int64(types.int64, types.int64), codegen


def _monotonic_ns() -> int:
    """The Python face of the clock (NUMBA_DISABLE_JIT); compiled code uses the overload."""
    return time.monotonic_ns()


def _nanosleep_abs(sec: int, nsec: int) -> int:
    """The Python face of one absolute sleep (NUMBA_DISABLE_JIT)."""
    return int(_c_clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, _Timespec(sec, nsec), None))


@overload(_monotonic_ns)
def _monotonic_ns_nopython() -> Any:
    def impl() -> int:
        return _clock_gettime_monotonic_ns()

    return impl


@overload(_nanosleep_abs)
def _nanosleep_abs_nopython(sec: Any, nsec: Any) -> Any:
    def impl(sec: Any, nsec: Any) -> Any:  # numba wants the overload's own annotations
        return _clock_nanosleep_abs(sec, nsec)

    return impl


@kernel
def now_ns() -> int:
    """CLOCK_MONOTONIC in integer nanoseconds (the clock of every deadline in rtctl)."""
    return _monotonic_ns()


@kernel
def sleep_until_ns(deadline_ns: int) -> int:
    """Sleep until CLOCK_MONOTONIC reaches ``deadline_ns``; 0, or the errno-style code.

    An absolute deadline does not drift with the time spent computing, and a sleep cut
    short by a signal (EINTR: any thread may take a process signal) is simply resumed
    with the same deadline. A deadline already past returns 0 at once.
    """
    deadline = max(deadline_ns, 0)  # a negative tv_sec is EINVAL; the past is the past
    sec = deadline // _NS_PER_S
    nsec = deadline - sec * _NS_PER_S
    rc = _nanosleep_abs(sec, nsec)
    while rc == _EINTR:
        rc = _nanosleep_abs(sec, nsec)
    return rc


@kernel
def spin_until_ns(deadline_ns: int) -> int:
    """Busy-wait on the clock until ``deadline_ns``; the time observed (>= the deadline).

    Wakes within one clock read (~20 ns) of the deadline, at the price of a whole CPU.
    """
    t = _monotonic_ns()
    while t < deadline_ns:
        t = _monotonic_ns()
    return t


@kernel
def wait_until_ns(deadline_ns: int, spin_margin_ns: int) -> int:
    """Sleep until ``spin_margin_ns`` before the deadline, then spin to it; the wake time.

    The margin should cover the usual wake-up latency so the spin, not the sleep, meets
    the deadline; the sleep keeps a SCHED_FIFO thread from being throttled by the kernel
    (sched_rt_runtime_us) and leaves the CPU to others. A failed sleep only makes the
    spin longer: the return value is still >= the deadline.
    """
    if spin_margin_ns > 0:
        sleep_until_ns(deadline_ns - spin_margin_ns)
    else:
        sleep_until_ns(deadline_ns)
    return spin_until_ns(deadline_ns)
