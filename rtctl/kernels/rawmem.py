"""Loads and stores at raw addresses, for nopython code that shares memory with C.

A C library called from a kernel (libcomedi's ``comedi_do_insnlist``) reads and writes
buffers that the kernel knows only by address. These intrinsics turn the address into a
pointer and access it with a *volatile* load or store: LLVM may neither drop such an
access, nor merge it, nor move it across another volatile access or an opaque call (the
C function may read or write any memory whose address escaped, and these addresses did).
So a value poked before the call is in memory when the call starts, and a value peeked
after it is read from memory after the call returned.

The caller owns the memory and keeps it alive (the driver's ctypes buffers, held for as
long as its state arrays exist); an address of 0 is never dereferenced by design, but a
wrong address is a crash: these are for drivers, not for general use.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numba
from llvmlite import ir

types: Any = numba.core.types

__all__ = ["borrow", "peek_i32", "peek_u16", "peek_u32", "poke_u32"]


def _intrinsic(defn: Callable[..., Any]) -> Any:
    return numba.extending.intrinsic(defn)


def _ptr(builder: Any, addr: Any, bits: int) -> Any:
    return builder.inttoptr(addr, ir.IntType(bits).as_pointer())


def _peek(result: Any, bits: int = 32) -> Callable[..., Any]:
    def typer(typingctx: Any, addr: Any) -> Any:
        if not isinstance(addr, types.Integer):
            return None
        sig = result(types.int64)

        def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
            load = builder.load(_ptr(builder, args[0], bits))
            load.volatile = True
            return load

        return sig, codegen

    return typer


def _poke(typingctx: Any, addr: Any, value: Any) -> Any:
    if not (isinstance(addr, types.Integer) and isinstance(value, types.Integer)):
        return None
    sig = types.void(types.int64, types.uint32)

    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        store = builder.store(args[1], _ptr(builder, args[0], 32))
        store.volatile = True
        return context.get_dummy_value()

    return sig, codegen


def _named(name: str, typer: Callable[..., Any]) -> Any:
    typer.__name__ = typer.__qualname__ = name
    return _intrinsic(typer)


peek_u32 = _named("peek_u32", _peek(types.uint32))  # the unsigned 32-bit word at addr
peek_i32 = _named("peek_i32", _peek(types.int32))  # the signed 32-bit word at addr (errno)
# the unsigned 16-bit word at addr (a sampl_t in a comedi command's mmap'd buffer, which
# the card's interrupt writes while the loop reads: volatile, as every access here)
peek_u16 = _named("peek_u16", _peek(types.uint16, 16))
poke_u32 = _named("poke_u32", _poke)  # store a 32-bit word at addr


def _borrow(typingctx: Any, arr: Any) -> Any:
    if not isinstance(arr, types.Array):
        return None
    sig = arr(arr)

    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        src = context.make_array(sig.args[0])(context, builder, value=args[0])
        out = context.make_array(sig.return_type)(context, builder)
        context.populate_array(
            out,
            data=src.data,
            shape=src.shape,
            strides=src.strides,
            itemsize=src.itemsize,
            meminfo=None,
        )
        return out._getvalue()

    return sig, codegen


# The same array without its reference count (a NULL meminfo: numba's increments and
# decrements of it become a test and a return). Only for an array its caller keeps alive
# for as long as the view is used, and never returned or stored: the paced loop's
# arguments, which the engine holds for the loop's whole run. Numba otherwise counts
# references (one atomic increment and decrement) on every array each inlined step
# takes, every tick: 16 % of the tick's compute (in-process A/B, 490 against 420 ns).
borrow = _named("borrow", _borrow)
