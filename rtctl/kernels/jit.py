"""The decorators every compiled kernel uses.

nopython + nogil so the paced loop can run a whole tick with the GIL released; cache so a
daemon restart does not recompile; error_model="numpy" so a division by zero gives inf/NaN
(which the safety checks catch) instead of a Python exception that nopython code cannot
raise cheaply, and without the per-division zero test; fastmath={"contract"} and nothing
more: a*b+c may become one FMA (the RK4 chains are latency-bound: 16 % faster), while NaN
and infinity keep their meaning, which the tick's safety checks rely on.

Numba's cache checks only the source file of the function it loads, not the files of the
kernels that function calls: after an edit to observer.py, closedloop.py's cached machine
code would silently keep the old observer. So the cache lives in a directory named by a
hash of every kernel source file (and the numba version): any edit starts a fresh cache.
"""

from __future__ import annotations

import hashlib
import importlib
import os
from pathlib import Path
from typing import Any, Literal

import numba

numba_config: Any = importlib.import_module("numba.core.config")

__all__ = ["cache_dir", "driver_kernel", "inline_kernel", "io_kernel", "kernel"]

_KERNEL_DIR = Path(__file__).resolve().parent


def _sources_digest() -> str:
    h = hashlib.sha256(numba.__version__.encode())
    for path in sorted(_KERNEL_DIR.glob("*.py")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    """Where the compiled kernels are cached: $NUMBA_CACHE_DIR or $XDG_CACHE_HOME or
    ~/.cache, then rtctl-<digest of the kernel sources>."""
    base = os.environ.get("NUMBA_CACHE_DIR") or os.environ.get("XDG_CACHE_HOME")
    root = Path(base) if base else Path.home() / ".cache"
    return root / f"rtctl-kernels-{_DIGEST}"


_DIGEST = _sources_digest()


def _compile(fn: Any, inline: Literal["never", "always"], cache: bool = True) -> Any:
    saved = numba_config.CACHE_DIR
    numba_config.CACHE_DIR = str(cache_dir())
    try:
        return numba.njit(
            cache=cache, nogil=True, error_model="numpy", inline=inline, fastmath={"contract"}
        )(fn)
    finally:
        numba_config.CACHE_DIR = saved


def kernel(fn: Any) -> Any:
    """Compile ``fn`` as an rtctl kernel (cached under :func:`cache_dir`)."""
    return _compile(fn, "never")


def driver_kernel(fn: Any) -> Any:
    """A kernel that takes a driver's compiled functions as arguments (the paced loop).

    Not cached: numba types a function argument by the identity of its dispatcher, which
    is new in every process, so a cached entry could never be loaded again, and stale
    entries make numba fail when it saves the cache index. Called from Python, it is
    compiled once per process (Engine.compile). Called from a kernel that names the
    driver's functions as globals (rtctl.engine.loopcache), it is inlined there at numba
    IR level: passed to a real call, a dispatcher would be a Python object's address in
    the machine code, which numba refuses to cache.
    """
    return _compile(fn, "always", cache=False)


def inline_kernel(fn: Any) -> Any:
    """A small kernel on the hot path, inlined into its callers at numba IR level: numba
    does not inline across its function boundaries otherwise, and each call then costs
    argument marshalling and status checks comparable to the function's own work."""
    return _compile(fn, "always")


def io_kernel(fn: Any) -> Any:
    """A kernel that calls a C function through ctypes (libc ``recv``, libcomedi).

    Not cached: numba embeds the C function's address, which differs between processes
    (and, for libcomedi, between the library files a configuration may name), so such a
    kernel is compiled once per process, like the paced loop it runs in.
    """
    return _compile(fn, "never", cache=False)
