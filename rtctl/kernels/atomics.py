"""Atomic loads, stores, read-modify-writes and fences on numpy arrays, for nopython code.

Why these exist. Numba has no CPU atomics: an array access in a kernel is a plain LLVM
``load``/``store``, and LLVM may reorder plain accesses to different addresses, keep a
value in a register across a polling loop, merge or split stores; a weakly ordered CPU
(AArch64, POWER) may in addition make plain stores visible to another core in a different
order than they were issued. A flag published after a payload with plain stores may
therefore be seen before the payload, by the optimiser's doing on any CPU, by the CPU's
on a weakly ordered one. (Seen here: a kernel spinning ``while flag[0] == 0`` compiles to
a single load and no loop at all.) The intrinsics below emit LLVM's atomic instructions with an
explicit ordering, and LLVM's memory model binds both the optimiser and the instruction
selection:

- ``load atomic ... acquire`` (:func:`load_acquire`): no memory access after it, atomic or
  not, may be moved before it; on AArch64 it becomes ``ldar``, on x86-64 a plain ``mov``
  (x86 never reorders a load with later accesses) but still an optimisation barrier.
- ``store atomic ... release`` (:func:`store_release`): no access before it may be moved
  after it; ``stlr`` on AArch64, a plain ``mov`` on x86-64 (stores are never reordered
  with earlier accesses there).
  A release store that an acquire load reads from makes everything the storing thread did
  before the store visible to the loading thread after the load: the publish/consume
  pairing the slot and ring of :mod:`rtctl.kernels.shm` are built on.
- ``atomicrmw add ... seq_cst`` (:func:`fetch_add`): one indivisible read-add-write,
  ``lock xadd`` on x86-64; a full barrier for compiler and CPU.
- ``fence`` (:func:`fence_acquire`, :func:`fence_release`, :func:`fence_seq_cst`): orders
  the accesses on either side of it as a whole, which a single acquire load or release
  store cannot (an acquire load does not keep *earlier* loads before it). The seqlock needs
  this. Acquire and release fences cost no instruction on x86-64 (only the optimiser is
  held back); ``fence seq_cst`` is ``mfence`` there, ``dmb ish`` on AArch64.
- ``monotonic`` (:func:`load_relaxed`, :func:`store_relaxed`): indivisible but unordered.
  For data that is read while it may be written (the seqlock payload): a plain racy access
  has no defined value in LLVM's model; a relaxed one returns some value actually stored,
  and the fences around it give the ordering. Same instruction as a plain access.

Atomicity of an 8-byte access needs natural alignment: arrays numba does not know to be
aligned are refused at compile time, as are read-only arrays for stores. Indexing follows
numba's: no negative indices, bounds checked only under NUMBA_BOUNDSCHECK=1. Each
intrinsic takes the array and an integer (1-D) or a tuple of integers (n-D) as index.

Both sides of every protocol are compiled with these: the RT loop, and the Python threads
through nogil helpers (:mod:`rtctl.kernels.shm`), never numpy element access from Python,
which makes no ordering promise. Under NUMBA_DISABLE_JIT=1 the same names are plain Python
stand-ins (the GIL orders them; ``fetch_add`` takes a lock), so the kernels still run.
"""

from __future__ import annotations

import importlib
import threading
from collections.abc import Callable
from typing import Any

import numba
import numpy as np

numba_config: Any = importlib.import_module("numba.core.config")
cgutils: Any = importlib.import_module("numba.core.cgutils")
types: Any = importlib.import_module("numba.core.types")

__all__ = [
    "fence_acquire",
    "fence_release",
    "fence_seq_cst",
    "fetch_add",
    "load_acquire",
    "load_relaxed",
    "store_relaxed",
    "store_release",
]

_ALIGN = 8  # bytes: int64 and float64, naturally aligned


def _intrinsic(defn: Callable[..., Any]) -> Any:
    """numba.extending.intrinsic, typed for mypy."""
    return numba.extending.intrinsic(defn)


def _array_ok(arr: Any, dtypes: tuple[Any, ...], store: bool) -> bool:
    return (
        isinstance(arr, types.Array)
        and arr.dtype in dtypes
        and arr.aligned
        and (arr.mutable or not store)
    )


def _index_ok(arr: Any, index: Any) -> bool:
    if arr.ndim == 1 and isinstance(index, types.Integer):
        return True
    return (
        isinstance(index, types.BaseTuple)
        and len(index) == arr.ndim
        and all(isinstance(t, types.Integer) for t in index)
    )


def _element_ptr(context: Any, builder: Any, sig: Any, args: Any) -> Any:
    """LLVM pointer to arr[index] (args[0], args[1] of ``sig``)."""
    arrty, indty = sig.args[0], sig.args[1]
    ary = context.make_array(arrty)(context, builder, args[0])
    if isinstance(indty, types.Integer):
        items, itemtys = [args[1]], [indty]
    else:
        items, itemtys = cgutils.unpack_tuple(builder, args[1], len(indty)), list(indty)
    inds = [context.cast(builder, v, t, types.intp) for v, t in zip(items, itemtys, strict=True)]
    return cgutils.get_item_pointer(
        context, builder, arrty, ary, inds, boundscheck=context.enable_boundscheck
    )


def _load(ordering: str, dtypes: tuple[Any, ...]) -> Callable[..., Any]:
    def typer(typingctx: Any, arr: Any, index: Any) -> Any:
        if not (_array_ok(arr, dtypes, store=False) and _index_ok(arr, index)):
            return None
        sig = arr.dtype(arr, index)

        def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
            return builder.load_atomic(_element_ptr(context, builder, sig, args), ordering, _ALIGN)

        return sig, codegen

    return typer


def _store(ordering: str, dtypes: tuple[Any, ...]) -> Callable[..., Any]:
    def typer(typingctx: Any, arr: Any, index: Any, value: Any) -> Any:
        if not (_array_ok(arr, dtypes, store=True) and _index_ok(arr, index)):
            return None
        allowed = types.Integer if arr.dtype == types.int64 else (types.Integer, types.Float)
        if not isinstance(value, allowed):
            return None
        sig = types.void(arr, index, value)

        def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
            val = context.cast(builder, args[2], sig.args[2], sig.args[0].dtype)
            builder.store_atomic(val, _element_ptr(context, builder, sig, args), ordering, _ALIGN)
            return context.get_dummy_value()

        return sig, codegen

    return typer


def _fence(ordering: str) -> Callable[..., Any]:
    def typer(typingctx: Any) -> Any:
        def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
            builder.fence(ordering)
            return context.get_dummy_value()

        return types.void(), codegen

    return typer


def _named(name: str, typer: Callable[..., Any]) -> Any:
    # numba names an intrinsic (typing template, error messages) after its definition.
    typer.__name__ = typer.__qualname__ = name
    return _intrinsic(typer)


def _fetch_add_typer(typingctx: Any, arr: Any, index: Any, delta: Any) -> Any:
    ok = _array_ok(arr, (types.int64,), store=True) and _index_ok(arr, index)
    if not (ok and isinstance(delta, types.Integer)):
        return None
    sig = types.int64(arr, index, delta)

    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        val = context.cast(builder, args[2], sig.args[2], types.int64)
        return builder.atomic_rmw("add", _element_ptr(context, builder, sig, args), val, "seq_cst")

    return sig, codegen


_INT = (types.int64,)
_WORD = (types.int64, types.float64)

load_acquire: Any = _named("load_acquire", _load("acquire", _INT))
"""load_acquire(arr, i) -> int64: later accesses stay after it (compiler and CPU)."""
store_release: Any = _named("store_release", _store("release", _INT))
"""store_release(arr, i, value): earlier accesses stay before it (compiler and CPU)."""
fetch_add: Any = _named("fetch_add", _fetch_add_typer)
"""fetch_add(arr, i, delta) -> int64: atomic arr[i] += delta, returns the old value; seq_cst."""
load_relaxed: Any = _named("load_relaxed", _load("monotonic", _WORD))
"""load_relaxed(arr, i): indivisible, unordered load of an int64 or float64 element."""
store_relaxed: Any = _named("store_relaxed", _store("monotonic", _WORD))
"""store_relaxed(arr, i, value): indivisible, unordered store of an int64 or float64 element."""
fence_acquire: Any = _named("fence_acquire", _fence("acquire"))
"""fence_acquire(): loads before it are ordered before every access after it."""
fence_release: Any = _named("fence_release", _fence("release"))
"""fence_release(): every access before it is ordered before stores after it."""
fence_seq_cst: Any = _named("fence_seq_cst", _fence("seq_cst"))
"""fence_seq_cst(): full barrier, also store -> later load (mfence on x86-64)."""


if numba_config.DISABLE_JIT:  # pragma: no cover - exercised in a subprocess by the tests
    _rmw_lock = threading.Lock()

    def _py_load(arr: np.ndarray, index: Any) -> Any:
        return arr[index]

    def _py_store(arr: np.ndarray, index: Any, value: Any) -> None:
        arr[index] = value

    def _py_fetch_add(arr: np.ndarray, index: Any, delta: int) -> int:
        with _rmw_lock:
            old = int(arr[index])
            arr[index] = old + delta
        return old

    def _py_fence() -> None:
        pass

    load_acquire = load_relaxed = _py_load
    store_release = store_relaxed = _py_store
    fetch_add = _py_fetch_add
    fence_acquire = fence_release = fence_seq_cst = _py_fence
