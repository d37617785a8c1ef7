"""rtctl.kernels.libc: one libc handle, errno carried out of failing calls the same way
from Python (an OSError like the os module's) and from compiled code (errno_location)."""

from __future__ import annotations

import ctypes
import errno
import importlib
import os
import re
from pathlib import Path

import numpy as np
import pytest

from rtctl.kernels import libc

REPO = Path(__file__).resolve().parents[1]
# The modules that call libc, and the prototypes each declares through the shared handle.
USERS = {
    "rtctl.kernels.clock": ("_c_clock_gettime", "_c_clock_nanosleep"),
    "rtctl.rt.realtime": ("_mlockall", "_prctl"),
    "drivers.ild_stream": ("_recvmsg", "_clock_gettime"),
    "drivers.ild_rs422": ("_read",),
}


def test_a_checked_call_that_fails_raises_errno_and_strerror() -> None:
    gettime = libc.function(
        "clock_gettime", ctypes.c_int, ctypes.c_int, ctypes.c_void_p, checked=True
    )
    ts = (ctypes.c_int64 * 2)()
    with pytest.raises(OSError) as info:
        gettime(-1, ctypes.addressof(ts))  # no clock -1
    assert info.value.errno == errno.EINVAL
    assert info.value.strerror == os.strerror(errno.EINVAL)
    assert gettime(1, ctypes.addressof(ts)) == 0  # CLOCK_MONOTONIC works


def test_os_subclasses_and_the_unchecked_path() -> None:
    close = libc.function("close", ctypes.c_int, ctypes.c_int)
    assert close(-1) == -1
    exc = libc.last_error()  # ctypes' copy of errno, unchanged by Python in between
    assert (exc.errno, exc.strerror) == (errno.EBADF, os.strerror(errno.EBADF))
    with pytest.raises(PermissionError):  # as os.* raises it: the subclass of its errno
        raise libc.errno_error(errno.EPERM)
    assert libc.errno_name(errno.ENOMEM) == f"ENOMEM ({os.strerror(errno.ENOMEM)})"
    assert libc.errno_name(None) == f"0 ({os.strerror(0)})"


def test_prototypes_are_independent() -> None:
    a = libc.function("getpid", ctypes.c_int)
    b = libc.function("getpid", ctypes.c_long)
    assert a is not b and a.restype is ctypes.c_int and b.restype is ctypes.c_long
    assert a() == b() == os.getpid()
    assert libc.address(a) == libc.address(b)


def test_every_user_shares_the_one_handle() -> None:
    for name, protos in USERS.items():
        module = importlib.import_module(name)
        assert not hasattr(module, "_libc"), name
        for proto in protos:
            fn = getattr(module, proto)
            assert libc.address(fn) == libc.address(libc.LIBC[fn.__name__]), (name, proto)
    loads = re.compile(r"CDLL\(\s*(None|ctypes\.util\.find_library\(\"c\"\))")
    found = [
        str(path.relative_to(REPO))
        for top in ("rtctl", "drivers", "bench")
        for path in sorted((REPO / top).rglob("*.py"))
        if loads.search(path.read_text(encoding="utf-8"))
    ]
    assert found == ["rtctl/kernels/libc.py"]


def test_compiled_readers_carry_errno_out() -> None:
    """The sensor readers call libc from compiled code and read errno there: a bad fd
    ends the connection with EBADF recorded."""
    from drivers import ild_rs422, ild_stream

    assert vars(ild_stream)["errno_location"] is libc.errno_location
    rs = ild_rs422.rs422_state(20_000.0, 64)
    assert ild_rs422.rs422_poll(-1, np.zeros(64, dtype=np.uint8), rs, 0) == 0
    assert (rs[ild_rs422.RS_CONN], rs[ild_rs422.RS_ERRNO]) == (ild_stream.CONN_ERROR, errno.EBADF)
    layout = ild_stream.FrameLayout(("distance",))
    ps = ild_stream.parse_state(layout, 20_000.0, 64)
    empty = np.zeros(0, dtype=np.int64)
    assert ild_stream.stream_poll(-1, np.zeros(64, dtype=np.uint8), ps, 0, empty) == 0
    assert (ps[ild_stream.PS_CONN], ps[ild_stream.PS_ERRNO]) == (ild_stream.CONN_ERROR, errno.EBADF)
