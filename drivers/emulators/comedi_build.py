"""Build and drive the comedilib-ABI emulator (``comedi_emu.c``) for tests.

The emulator is C compiled at test time against the real ``<comedilib.h>``, so the
compiler checks that its prototypes are comedilib's; it stands in for ``libcomedi.so.0``
wherever a configuration names a library path. Its soname is its own, so the real
libcomedi can be loaded beside it in the same process. Builds
are cached by a hash of the source and the flags, so a test session compiles it once.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Final, Protocol, SupportsFloat

from rtctl.closing import Closeable
from rtctl.errors import DriverError
from rtctl.kernels.layout import M_B, M_K1, M_K2, M_MU, M_MU1, M_WN2

__all__ = [
    "BOARDS",
    "COMMAND_KEYS",
    "DEVICE_KEYS",
    "SOURCE",
    "EmulatedDevice",
    "build_comedi_emulator",
    "plant_settings",
    "write_device_file",
]

SOURCE: Final = Path(__file__).with_name("comedi_emu.c")
LIBRARY_NAME: Final = "libcomedi-emu.so"
CFLAGS: Final = (
    "-O2",
    "-std=gnu11",
    "-Wall",
    "-Wextra",
    "-Werror",
    "-shared",
    "-fPIC",
    "-Wl,-soname,librtctl-comedi-emu.so",
)
LIBS: Final = ("-lm", "-lpthread")
BACKEND: Final = "comedi-emulator"
INSTALL_HINT: Final = "apt-get install gcc libcomedi-dev"

BOARDS: Final = ("pci1710", "pci1710hg", "pci1711", "pci1713", "pci1716")
CLOCKS: Final = ("realtime", "virtual", "slots")
# The device file's keys besides ``board`` (comedi_emu.c's header documents each).
DEVICE_KEYS: Final = frozenset(
    {
        "busy",
        "deny",
        "plant_mu",
        "plant_mu1",
        "plant_wn2",
        "plant_k1",
        "plant_k2",
        "plant_b",
        "substep_s",
        "clock",
        "virtual_dt_s",
        "ao_channel",
        "amp_gain",
        "amp_bias_v",
        "amp_input_min_v",
        "amp_input_max_v",
        "amp_limit_v",
        "ao_ext_ref_v",
        "ai_channel",
        "laser_range_m",
        "laser_zero_m",
        "laser_sign",
        "laser_v_min",
        "laser_v_max",
        "noise_v_rms",
        "seed",
    }
)


# Keys of the command interface, accepted by write_device_file but kept out of DEVICE_KEYS,
# whose set tests/test_comedi_emulator.py pins: irq = 1 gives the AI comedi commands.
COMMAND_KEYS: Final = frozenset({"irq"})


def _cache_root() -> Path:
    base = os.environ.get("XDG_CACHE_HOME")
    return (Path(base) if base else Path.home() / ".cache") / "rtctl-comedi-emu"


def _build_key(source_text: bytes) -> str:
    h = hashlib.sha256(source_text)
    h.update("\0".join(CFLAGS + LIBS).encode())
    return h.hexdigest()[:16]


def _check_toolchain(gcc: str | None) -> str:
    """Fail with the install hint when gcc or comedilib.h is missing (not a compile bug)."""
    if gcc is None:
        raise DriverError(BACKEND, "gcc not found", hint=INSTALL_HINT)
    probe = subprocess.run(
        [gcc, "-E", "-x", "c", "-o", os.devnull, "-"],
        input=b"#include <comedilib.h>\n",
        capture_output=True,
        check=False,
    )
    if probe.returncode != 0:
        raise DriverError(BACKEND, "comedilib.h not found", hint=INSTALL_HINT)
    return gcc


def build_comedi_emulator(out_dir: Path | None = None, *, source: Path = SOURCE) -> Path:
    """The emulator's shared library, compiled unless an identical build is cached.

    It goes to ``<out_dir or $XDG_CACHE_HOME or ~/.cache/rtctl-comedi-emu>/<hash>/``; the
    compiler writes a temporary name that is renamed into place, so concurrent test
    processes never load a half-written library.
    """
    text = source.read_bytes()
    target = (out_dir or _cache_root()) / _build_key(text) / LIBRARY_NAME
    if target.exists():
        return target
    gcc = _check_toolchain(shutil.which("gcc"))
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=target.parent, prefix=".build-", suffix=".so")
    os.close(fd)
    try:
        result = subprocess.run(
            [gcc, *CFLAGS, "-o", tmp_name, str(source), *LIBS],
            capture_output=True,
            text=True,
            check=False,
        )
        if result.returncode != 0:
            raise DriverError(BACKEND, f"compiling {source.name} failed:\n{result.stderr}")
        os.replace(tmp_name, target)
    finally:
        Path(tmp_name).unlink(missing_ok=True)
    return target


def _format_value(key: str, value: float | int | str) -> str:
    if isinstance(value, bool):
        value = int(value)
    if isinstance(value, str):
        if key != "clock" or value not in CLOCKS:
            raise ValueError(f"{key} = {value!r}: only clock takes a word ({', '.join(CLOCKS)})")
        return value
    return repr(float(value)) if isinstance(value, float) else str(value)


def write_device_file(path: Path, board: str, **settings: float | int | str) -> Path:
    """Write an emulated device node (``key = value`` lines) and return its path.

    Keys are checked here so a typo fails in the test that made it, not as a puzzling
    EINVAL from comedi_open.
    """
    if board not in BOARDS:
        raise ValueError(f"unknown board {board!r}; known: {', '.join(BOARDS)}")
    unknown = sorted(set(settings) - DEVICE_KEYS - COMMAND_KEYS)
    if unknown:
        raise ValueError(f"unknown device keys {unknown}; known: {sorted(DEVICE_KEYS)}")
    lines = ["# rtctl comedi emulator device (drivers/emulators/comedi_emu.c)", f"board = {board}"]
    lines += [f"{key} = {_format_value(key, value)}" for key, value in settings.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


class ModelArray(Protocol):
    """What plant_settings reads: a float64 array or a tuple laid out as rtctl's M_*."""

    def __getitem__(self, index: int, /) -> SupportsFloat: ...


def plant_settings(model_array: ModelArray) -> dict[str, float]:
    """The emulator's plant_* keys from rtctl's kernel model array (layout M_*), so the
    emulated beam is the model the controller was designed for."""
    indices = {
        "plant_mu": M_MU,
        "plant_mu1": M_MU1,
        "plant_wn2": M_WN2,
        "plant_k1": M_K1,
        "plant_k2": M_K2,
        "plant_b": M_B,
    }
    return {key: float(model_array[index]) for key, index in indices.items()}


def load_emulator(library: Path) -> ctypes.CDLL:
    """The emulator loaded privately (RTLD_LOCAL: its comedi_* symbols must not interpose
    on a real libcomedi in the same process), with the helper's prototypes declared."""
    lib = ctypes.CDLL(str(library), mode=ctypes.RTLD_LOCAL)
    lib.comedi_open.argtypes = [ctypes.c_char_p]
    lib.comedi_open.restype = ctypes.c_void_p
    lib.comedi_close.argtypes = [ctypes.c_void_p]
    lib.comedi_close.restype = ctypes.c_int
    lib.comedi_errno.argtypes = []
    lib.comedi_errno.restype = ctypes.c_int
    lib.comedi_strerror.argtypes = [ctypes.c_int]
    lib.comedi_strerror.restype = ctypes.c_char_p
    lib.rtctl_emu_get.argtypes = [ctypes.c_void_p, ctypes.c_char_p]
    lib.rtctl_emu_get.restype = ctypes.c_double
    lib.rtctl_emu_set.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_double]
    lib.rtctl_emu_set.restype = ctypes.c_int
    return lib


class EmulatedDevice(Closeable):
    """One opened emulated card, for tests that need the beam's state or a fault.

    ``handle`` is the ``comedi_t *`` as an int, to pass to a binding under test.
    """

    def __init__(self, device_file: Path, library: Path | None = None) -> None:
        self.library_path = library or build_comedi_emulator()
        self.lib = load_emulator(self.library_path)
        handle = self.lib.comedi_open(os.fsencode(device_file))
        if not handle:
            err = int(self.lib.comedi_errno())
            reason = self.lib.comedi_strerror(err).decode()
            raise DriverError(BACKEND, f"comedi_open({device_file}): {reason}")
        self.handle: int = int(handle)
        self._open = True

    def get(self, key: str) -> float:
        """A state, counter or setting by name (see comedi_emu.c); KeyError if unknown."""
        value = float(self.lib.rtctl_emu_get(self.handle, key.encode()))
        if int(self.lib.comedi_errno()) != 0:  # cleared on success (comedi_emu.c)
            raise KeyError(key)
        return value

    def set(self, key: str, value: float) -> None:
        """Inject a fault or change the beam; ValueError for an unknown key or value."""
        if self.lib.rtctl_emu_set(self.handle, key.encode(), float(value)) != 0:
            raise ValueError(f"emulator refused {key} = {value!r}")

    def close(self) -> None:
        """Close the device (idempotent)."""
        if self._open:
            self._open = False
            self.lib.comedi_close(self.handle)
