"""Fixtures shared by the test modules (constants they share are in tests/support.py).

* ``emu``: libcomedi's ABI served by the comedilib emulator (drivers/emulators), built
  once per session against the real comedilib.h and loaded through rtctl's own binding,
  with the emulator's probe calls (``rtctl_emu_get``/``rtctl_emu_set``) typed.
"""

from __future__ import annotations

import ctypes

import pytest

from drivers.comedi import ComediLibrary, load_library
from drivers.emulators.comedi_build import build_comedi_emulator


@pytest.fixture(scope="session")
def emu() -> ComediLibrary:
    lib = load_library(str(build_comedi_emulator()))
    lib.lib.rtctl_emu_get.argtypes = [ctypes.c_void_p, ctypes.c_char_p]
    lib.lib.rtctl_emu_get.restype = ctypes.c_double
    lib.lib.rtctl_emu_set.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_double]
    lib.lib.rtctl_emu_set.restype = ctypes.c_int
    return lib


@pytest.fixture(scope="session")
def margin_kernels() -> None:
    """Compile the kernels of the daemon's margin check (rtctl.physics.margins) into the
    on-disk cache once, in this process, before a test starts a daemon. A daemon runs the
    check in a background thread after READY; on a cold cache each short-lived test daemon
    would otherwise spend its life compiling them beside its loop, and never store them."""
    from rtctl.config import RtctlConfig
    from rtctl.physics.margins import margin_warning

    cfg = RtctlConfig()
    margin_warning(cfg, cfg.trajectory, None)
