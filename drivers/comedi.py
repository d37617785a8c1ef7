"""comedilib through ctypes: open a DAQ card, discover it, and build instruction lists.

The Python side (``ComediDevice``) does everything that may fail slowly or needs a clear
message: open, subdevice discovery, ranges, maxdata, conversions, single reads and writes.
The tick does one thing: ``comedi_do_insnlist`` on a list built here, called from
compiled code through :func:`insnlist_kernels` with the list's address; the data words
of the list are read and written by address (:mod:`rtctl.kernels.rawmem`).

Every comedilib failure becomes a DriverError carrying ``comedi_strerror``'s text and a
hint saying what to check (device file, module, permission, another user of the card).
The library is ``libcomedi.so.0`` unless the configuration names another file (an
emulator of its ABI, or a build in a non-standard place).
"""

from __future__ import annotations

import ctypes
import errno
import mmap
import os
import threading
from dataclasses import dataclass
from typing import Any

from rtctl.closing import Closeable
from rtctl.errors import DriverError
from rtctl.kernels.jit import io_kernel

__all__ = [
    "AREF",
    "CMDF_ROUND_DOWN",
    "CMDF_ROUND_NEAREST",
    "CMDF_ROUND_UP",
    "CMDF_WAKE_EOS",
    "SDF_CMD_READ",
    "SDF_RUNNING",
    "SUBD_AI",
    "SUBD_AO",
    "TRIG_COUNT",
    "TRIG_EXT",
    "TRIG_FOLLOW",
    "TRIG_NONE",
    "TRIG_NOW",
    "TRIG_TIMER",
    "ComediCmd",
    "ComediDevice",
    "ComediLibrary",
    "InsnList",
    "RangeInfo",
    "TimedCommand",
    "buffer_kernels",
    "cr_pack",
    "from_phys",
    "insnlist_kernels",
    "load_library",
    "to_phys",
]

DEFAULT_LIBRARY = "libcomedi.so.0"
SUBD_AI = 1  # enum comedi_subdevice_type
SUBD_AO = 2
SUBD_NAMES = {0: "unused", 1: "AI", 2: "AO", 3: "DI", 4: "DO", 5: "DIO", 6: "counter",
              7: "timer", 8: "memory", 9: "calib", 10: "proc", 11: "serial", 12: "pwm"}  # fmt: skip
AREF = {"ground": 0, "common": 1, "diff": 2}
INSN_READ = 0 | 0x04000000
INSN_WRITE = 1 | 0x08000000
UNIT_VOLT = 0
# comedi.h: trigger sources, command flags, subdevice flags of the command interface
TRIG_NONE, TRIG_NOW, TRIG_FOLLOW, TRIG_TIMER = 0x01, 0x02, 0x04, 0x10
TRIG_COUNT, TRIG_EXT = 0x20, 0x40
CMDF_WAKE_EOS = 0x20  # an interrupt per scan (else the card waits for a half-full FIFO)
CMDF_ROUND_NEAREST, CMDF_ROUND_DOWN, CMDF_ROUND_UP = 0x00000, 0x10000, 0x20000
SDF_BUSY, SDF_BUSY_OWNER, SDF_CMD_READ, SDF_RUNNING = 0x1, 0x2, 0x8000, 0x08000000
BYTES_PER_SAMPLE = 2  # sampl_t: these boards have no SDF_LSAMPL

lsampl_t = ctypes.c_uint


class _Range(ctypes.Structure):
    _fields_ = [("min", ctypes.c_double), ("max", ctypes.c_double), ("unit", ctypes.c_uint)]


class _Insn(ctypes.Structure):
    _fields_ = [
        ("insn", ctypes.c_uint),
        ("n", ctypes.c_uint),
        ("data", ctypes.POINTER(lsampl_t)),
        ("subdev", ctypes.c_uint),
        ("chanspec", ctypes.c_uint),
        ("unused", ctypes.c_uint * 3),
    ]


class _InsnList(ctypes.Structure):
    _fields_ = [("n_insns", ctypes.c_uint), ("insns", ctypes.POINTER(_Insn))]


class ComediCmd(ctypes.Structure):
    """struct comedi_cmd (comedi.h), field for field: what comedi_command_test corrects."""

    _fields_ = [
        ("subdev", ctypes.c_uint),
        ("flags", ctypes.c_uint),
        ("start_src", ctypes.c_uint),
        ("start_arg", ctypes.c_uint),
        ("scan_begin_src", ctypes.c_uint),
        ("scan_begin_arg", ctypes.c_uint),
        ("convert_src", ctypes.c_uint),
        ("convert_arg", ctypes.c_uint),
        ("scan_end_src", ctypes.c_uint),
        ("scan_end_arg", ctypes.c_uint),
        ("stop_src", ctypes.c_uint),
        ("stop_arg", ctypes.c_uint),
        ("chanlist", ctypes.POINTER(ctypes.c_uint)),
        ("chanlist_len", ctypes.c_uint),
        ("data", ctypes.POINTER(ctypes.c_short)),
        ("data_len", ctypes.c_uint),
    ]


@dataclass
class TimedCommand:
    """A paced analog-input command and the channel list it points to (kept alive here:
    the C struct holds only its address)."""

    cmd: ComediCmd
    chanlist: Any  # ctypes array of c_uint
    n_channels: int

    @property
    def period_ns(self) -> int:
        """One scan: the pacer converts the channels one after another (TRIG_FOLLOW)."""
        return int(self.cmd.convert_arg) * self.n_channels


def timed_ai_command(
    subdev: int,
    chanspecs: list[int],
    period_ns: int,
    *,
    flags: int = CMDF_WAKE_EOS,
    stop_scans: int = 0,
) -> TimedCommand:
    """A command for the 1710 family's pacer: start now, one scan every ``period_ns``
    (each channel converted ``period_ns / len(chanspecs)`` after the previous one), until
    cancelled (``stop_scans = 0``) or for ``stop_scans`` scans. CMDF_WAKE_EOS by default:
    without it the card interrupts only at half a FIFO (2048 samples on the 1710), which a
    control loop cannot wait for. Pass it through command_test, which rounds the period
    to the 8254's 100 ns grid."""
    if not chanspecs:
        raise DriverError("comedi", "a command needs at least one channel")
    chanlist = (ctypes.c_uint * len(chanspecs))(*chanspecs)
    cmd = ComediCmd()
    cmd.subdev, cmd.flags = subdev, flags
    cmd.start_src, cmd.start_arg = TRIG_NOW, 0
    cmd.scan_begin_src, cmd.scan_begin_arg = TRIG_FOLLOW, 0
    cmd.convert_src, cmd.convert_arg = TRIG_TIMER, period_ns // len(chanspecs)
    cmd.scan_end_src, cmd.scan_end_arg = TRIG_COUNT, len(chanspecs)
    cmd.stop_src, cmd.stop_arg = (TRIG_COUNT, stop_scans) if stop_scans else (TRIG_NONE, 0)
    cmd.chanlist = ctypes.cast(chanlist, ctypes.POINTER(ctypes.c_uint))
    cmd.chanlist_len = len(chanspecs)
    return TimedCommand(cmd, chanlist, len(chanspecs))


def cr_pack(chan: int, rng: int, aref: int) -> int:
    """comedi's CR_PACK: channel, range index and reference in one chanspec word."""
    return ((aref & 0x3) << 24) | ((rng & 0xFF) << 16) | chan


def to_phys(raw: int, min_v: float, max_v: float, maxdata: int) -> float:
    """comedi_to_phys without its out-of-range NaN: linear over 0..maxdata."""
    return min_v + raw * (max_v - min_v) / maxdata


def from_phys(volts: float, min_v: float, max_v: float, maxdata: int) -> int:
    """comedi_from_phys: linear, rounded, clamped to 0..maxdata."""
    s = (volts - min_v) / (max_v - min_v) * maxdata
    return int(min(max(s, 0.0), float(maxdata)) + 0.5)


@dataclass(frozen=True)
class RangeInfo:
    index: int
    min_v: float
    max_v: float
    unit: int  # 0 volt, 1 mA, 2 none (external reference)

    def matches(self, range_v: tuple[float, float]) -> bool:
        return (
            self.unit == UNIT_VOLT
            and abs(self.min_v - range_v[0]) < 1e-6
            and abs(self.max_v - range_v[1]) < 1e-6
        )


_HINTS = {
    errno.ENOENT: "no such device file: is the comedi module loaded (modprobe adv_pci1710) "
    "and the card attached (dmesg | grep comedi; comedi_config for out-of-tree drivers)?",
    errno.EACCES: "no permission on the device file: run as a member of its group "
    "(iocard: the service's SupplementaryGroups=iocard and the udev rule of docs/install.md)",
    errno.EPERM: "not permitted: run as a member of the device file's group (iocard); under "
    "systemd, load the comedi module before the service starts (DeviceAllow=char-comedi)",
    errno.EBUSY: "the card is in use by another process or a running comedi command: "
    "find it with `fuser -v /dev/comedi0` and stop it",
    errno.ENODEV: "the device file exists but no board is attached to it",
    errno.ENXIO: "the device file exists but no board is attached to it",
    errno.EIO: "an I/O error on the card: check the PCI slot and dmesg",
    errno.EINVAL: "the card refused the instruction: channel, range or subdevice wrong",
}


class ComediLibrary:
    """libcomedi (or a file with its ABI), with the prototypes rtctl uses declared."""

    def __init__(self, path: str) -> None:
        self.path = path
        try:
            self.lib = ctypes.CDLL(path or DEFAULT_LIBRARY)
        except OSError as exc:
            raise DriverError(
                "comedi",
                f"cannot load {path or DEFAULT_LIBRARY}: {exc}",
                "install comedilib (Debian: apt-get install libcomedi0) or set "
                "driver.rig.daq.library to the library's path",
            ) from None
        self._declare()
        # The compiled tick's views: pointers as 64-bit integers (same ABI on x86-64 and
        # AArch64), so numba passes the addresses it keeps in the driver's int64 state.
        self.do_insnlist_addr = self.lib["comedi_do_insnlist"]
        self.do_insnlist_addr.argtypes = [ctypes.c_int64, ctypes.c_int64]
        self.do_insnlist_addr.restype = ctypes.c_int
        self.errno_fn = self.lib["comedi_errno"]
        self.errno_fn.argtypes = []
        self.errno_fn.restype = ctypes.c_int

    def _declare(self) -> None:
        v, u, i, d = ctypes.c_void_p, ctypes.c_uint, ctypes.c_int, ctypes.c_double
        sig: dict[str, tuple[Any, list[Any]]] = {
            "comedi_open": (v, [ctypes.c_char_p]),
            "comedi_close": (i, [v]),
            "comedi_errno": (i, []),
            "comedi_strerror": (ctypes.c_char_p, [i]),
            "comedi_get_n_subdevices": (i, [v]),
            "comedi_get_subdevice_type": (i, [v, u]),
            "comedi_find_subdevice_by_type": (i, [v, i, u]),
            "comedi_get_subdevice_flags": (i, [v, u]),
            "comedi_get_n_channels": (i, [v, u]),
            "comedi_get_maxdata": (lsampl_t, [v, u, u]),
            "comedi_get_n_ranges": (i, [v, u, u]),
            "comedi_get_range": (ctypes.POINTER(_Range), [v, u, u, u]),
            "comedi_to_phys": (d, [lsampl_t, ctypes.POINTER(_Range), lsampl_t]),
            "comedi_from_phys": (lsampl_t, [d, ctypes.POINTER(_Range), lsampl_t]),
            "comedi_data_read": (i, [v, u, u, u, u, ctypes.POINTER(lsampl_t)]),
            "comedi_data_write": (i, [v, u, u, u, u, lsampl_t]),
            "comedi_do_insnlist": (i, [v, ctypes.POINTER(_InsnList)]),
            "comedi_get_board_name": (ctypes.c_char_p, [v]),
            "comedi_lock": (i, [v, u]),
            "comedi_unlock": (i, [v, u]),
            "comedi_get_driver_name": (ctypes.c_char_p, [v]),
            # the command interface (libcomedi.so.0 has all of them, and so does the emulator)
            "comedi_command_test": (i, [v, ctypes.POINTER(ComediCmd)]),
            "comedi_command": (i, [v, ctypes.POINTER(ComediCmd)]),
            "comedi_cancel": (i, [v, u]),
            "comedi_poll": (i, [v, u]),
            "comedi_fileno": (i, [v]),
            "comedi_get_buffer_size": (i, [v, u]),
            "comedi_set_buffer_size": (i, [v, u, u]),
            "comedi_get_max_buffer_size": (i, [v, u]),
            "comedi_get_buffer_contents": (i, [v, u]),
            "comedi_mark_buffer_read": (i, [v, u, u]),
            "comedi_get_buffer_offset": (i, [v, u]),
        }
        for name, (restype, argtypes) in sig.items():
            try:
                fn = getattr(self.lib, name)
            except AttributeError:
                raise DriverError(
                    "comedi", f"{self.path or DEFAULT_LIBRARY} lacks {name}", "not comedilib"
                ) from None
            fn.restype, fn.argtypes = restype, argtypes

    def last_error(self) -> tuple[int, str]:
        """(comedi_errno, comedi_strerror text) of this thread's last failed call."""
        code = int(self.lib.comedi_errno())
        text = self.lib.comedi_strerror(code)
        return code, text.decode(errors="replace") if text else f"error {code}"

    def fail(self, what: str) -> DriverError:
        """A DriverError for the call ``what`` that just failed, with comedi's words."""
        code, text = self.last_error()
        return DriverError("comedi", f"{what}: {text} (errno {code})", _HINTS.get(code, ""))


_LIBRARIES: dict[str, ComediLibrary] = {}
_LIB_LOCK = threading.Lock()


def load_library(path: str = "") -> ComediLibrary:
    """The library at ``path`` ("" = libcomedi.so.0), loaded once per process (so the
    tick's kernels for it are compiled once)."""
    key = os.path.realpath(path) if path else ""
    with _LIB_LOCK:
        if key not in _LIBRARIES:
            _LIBRARIES[key] = ComediLibrary(path)
        return _LIBRARIES[key]


_KERNELS: dict[int, tuple[Any, Any]] = {}


def insnlist_kernels(lib: ComediLibrary) -> tuple[Any, Any]:
    """(do_insnlist(dev_addr, list_addr) -> int, comedi_errno() -> int) as nopython
    functions bound to ``lib``: numba embeds the C function's address, so each library
    gets its own compiled copy."""
    key = id(lib)
    if key not in _KERNELS:
        call = lib.do_insnlist_addr
        err = lib.errno_fn

        @io_kernel
        def do_insnlist(dev_addr: int, list_addr: int) -> int:
            return call(dev_addr, list_addr)  # type: ignore[no-any-return]

        @io_kernel
        def last_errno() -> int:
            return err()  # type: ignore[no-any-return]

        _KERNELS[key] = (do_insnlist, last_errno)
    return _KERNELS[key]


_BUFFER_KERNELS: dict[int, tuple[Any, Any]] = {}


def buffer_kernels(lib: ComediLibrary) -> tuple[Any, Any]:
    """(buffer_contents(dev_addr, subdev) -> int, mark_buffer_read(dev_addr, subdev,
    n_bytes) -> int) as nopython functions bound to ``lib``, for a tick that follows a
    running command's buffer (comedi_get_buffer_contents, comedi_mark_buffer_read; -1 on
    failure, comedi_errno then says why: EBUF_OVR after an overrun)."""
    key = id(lib)
    if key not in _BUFFER_KERNELS:
        contents_fn = lib.lib["comedi_get_buffer_contents"]
        contents_fn.argtypes = [ctypes.c_int64, ctypes.c_uint32]
        contents_fn.restype = ctypes.c_int
        mark_fn = lib.lib["comedi_mark_buffer_read"]
        mark_fn.argtypes = [ctypes.c_int64, ctypes.c_uint32, ctypes.c_uint32]
        mark_fn.restype = ctypes.c_int

        @io_kernel
        def buffer_contents(dev_addr: int, subdev: int) -> int:
            return contents_fn(dev_addr, subdev)  # type: ignore[no-any-return]

        @io_kernel
        def mark_buffer_read(dev_addr: int, subdev: int, n_bytes: int) -> int:
            return mark_fn(dev_addr, subdev, n_bytes)  # type: ignore[no-any-return]

        _BUFFER_KERNELS[key] = (buffer_contents, mark_buffer_read)
    return _BUFFER_KERNELS[key]


class InsnList:
    """A comedi instruction list whose data words live in memory owned here.

    ``add_read``/``add_write`` return the address of the instruction's data words, which
    the compiled tick reads (AI samples) and writes (the AO code) around one
    ``comedi_do_insnlist``. The object must outlive every call that uses ``address``.
    """

    def __init__(self, capacity: int = 8) -> None:
        self._insns = (_Insn * capacity)()
        self._list = _InsnList(0, self._insns)
        self._data: list[Any] = []

    def _add(self, insn: int, subdev: int, chanspec: int, n: int) -> int:
        i = self._list.n_insns
        if i >= len(self._insns):
            raise DriverError("comedi", "instruction list full")
        data = (lsampl_t * max(n, 1))()
        self._data.append(data)
        ins = self._insns[i]
        ins.insn, ins.n, ins.subdev, ins.chanspec = insn, n, subdev, chanspec
        ins.data = ctypes.cast(data, ctypes.POINTER(lsampl_t))
        self._list.n_insns = i + 1
        return ctypes.addressof(data)

    def add_read(self, subdev: int, chanspec: int, n: int = 1) -> int:
        return self._add(INSN_READ, subdev, chanspec, n)

    def add_write(self, subdev: int, chanspec: int) -> int:
        return self._add(INSN_WRITE, subdev, chanspec, 1)

    @property
    def n_insns(self) -> int:
        return int(self._list.n_insns)

    @property
    def address(self) -> int:
        return ctypes.addressof(self._list)

    def pointer(self) -> Any:
        return ctypes.byref(self._list)


class ComediDevice(Closeable):
    """An open comedi device (``/dev/comediN``)."""

    def __init__(self, lib: ComediLibrary, path: str) -> None:
        self.lib = lib
        self.path = path
        handle = lib.lib.comedi_open(path.encode())
        if not handle:
            raise lib.fail(f"cannot open {path}")
        self._handle: int | None = int(handle)

    @property
    def handle(self) -> int:
        if self._handle is None:
            raise DriverError("comedi", f"{self.path} is closed")
        return self._handle

    def close(self) -> None:
        """Release the device. Idempotent."""
        if self._handle is not None:
            self.lib.lib.comedi_close(self._handle)
            self._handle = None

    # -- discovery -------------------------------------------------------------------
    @property
    def board_name(self) -> str:
        name = self.lib.lib.comedi_get_board_name(self.handle)
        return name.decode(errors="replace") if name else ""

    @property
    def driver_name(self) -> str:
        name = self.lib.lib.comedi_get_driver_name(self.handle)
        return name.decode(errors="replace") if name else ""

    def n_subdevices(self) -> int:
        n = self.lib.lib.comedi_get_n_subdevices(self.handle)
        if n < 0:
            raise self.lib.fail(f"{self.path}: comedi_get_n_subdevices")
        return int(n)

    def subdevice_type(self, subdev: int) -> int:
        return int(self.lib.lib.comedi_get_subdevice_type(self.handle, subdev))

    def find_subdevice(self, kind: int) -> int | None:
        """The first subdevice of ``kind`` (SUBD_AI, SUBD_AO), or None."""
        s = int(self.lib.lib.comedi_find_subdevice_by_type(self.handle, kind, 0))
        return None if s < 0 else s

    def n_channels(self, subdev: int) -> int:
        return int(self.lib.lib.comedi_get_n_channels(self.handle, subdev))

    def maxdata(self, subdev: int, chan: int) -> int:
        m = int(self.lib.lib.comedi_get_maxdata(self.handle, subdev, chan))
        if m == 0:
            raise self.lib.fail(f"{self.path}: comedi_get_maxdata({subdev}, {chan})")
        return m

    def ranges(self, subdev: int, chan: int) -> list[RangeInfo]:
        n = int(self.lib.lib.comedi_get_n_ranges(self.handle, subdev, chan))
        out = []
        for k in range(max(n, 0)):
            r = self.lib.lib.comedi_get_range(self.handle, subdev, chan, k)
            if r:
                out.append(RangeInfo(k, float(r[0].min), float(r[0].max), int(r[0].unit)))
        return out

    def find_range(self, subdev: int, chan: int, range_v: tuple[float, float]) -> RangeInfo:
        """The range of ``subdev``/``chan`` with these limits in volts."""
        ranges = self.ranges(subdev, chan)
        for r in ranges:
            if r.matches(range_v):
                return r
        have = ", ".join(f"{r.min_v:g}..{r.max_v:g}" for r in ranges if r.unit == UNIT_VOLT)
        raise DriverError(
            "comedi",
            f"{self.path} subdevice {subdev} has no {range_v[0]:g}..{range_v[1]:g} V range "
            f"(it has {have})",
            "the board does not match the configured profile",
        )

    def lock(self, subdev: int) -> None:
        """Reserve ``subdev`` for this handle: a second daemon (or a test program) cannot
        drive the same output while it is held. Released by close."""
        if self.lib.lib.comedi_lock(self.handle, subdev) < 0:
            code, text = self.lib.last_error()
            hint = _HINTS.get(code, "")
            if code == errno.EBUSY:
                hint = "another process holds this card's output (a second rtctl daemon?): stop it"
            raise DriverError(
                "comedi", f"{self.path}: cannot lock subdevice {subdev}: {text}", hint
            )

    # -- single I/O (probe, safe) -----------------------------------------------------
    def data_read(self, subdev: int, chan: int, rng: int, aref: int) -> int:
        value = lsampl_t(0)
        if self.lib.lib.comedi_data_read(self.handle, subdev, chan, rng, aref, value) < 0:
            raise self.lib.fail(f"{self.path}: comedi_data_read({subdev}, {chan})")
        return int(value.value)

    def data_write(self, subdev: int, chan: int, rng: int, aref: int, raw: int) -> None:
        if self.lib.lib.comedi_data_write(self.handle, subdev, chan, rng, aref, raw) < 0:
            raise self.lib.fail(f"{self.path}: comedi_data_write({subdev}, {chan})")

    # -- hardware-timed acquisition (comedi commands) ---------------------------------
    def subdevice_flags(self, subdev: int) -> int:
        """SDF_* flags, with the live ones (SDF_RUNNING, SDF_BUSY): libcomedi asks the
        kernel each time, so a command that ended on an overrun shows here at once."""
        flags = int(self.lib.lib.comedi_get_subdevice_flags(self.handle, subdev))
        if flags == -1:
            raise self.lib.fail(f"{self.path}: comedi_get_subdevice_flags({subdev})")
        return flags

    def command_test(self, cmd: ComediCmd) -> int:
        """comedi_command_test: 0 if the card takes ``cmd`` as it is, else the stage that
        failed (1 sources, 2 combinations, 3 arguments, 4 fixed-up timing, 5 channel list),
        with ``cmd`` corrected in place (e.g. convert_arg rounded to the pacer)."""
        ret = int(self.lib.lib.comedi_command_test(self.handle, ctypes.byref(cmd)))
        if ret < 0:
            raise self.lib.fail(f"{self.path}: comedi_command_test")
        return ret

    def command(self, cmd: ComediCmd) -> None:
        """Start ``cmd``. EAGAIN means command_test would change it (it is corrected in
        place, as the kernel copies it back); EIO, a subdevice without commands (no IRQ)."""
        if self.lib.lib.comedi_command(self.handle, ctypes.byref(cmd)) < 0:
            raise self.lib.fail(f"{self.path}: comedi_command")

    def cancel(self, subdev: int) -> None:
        """Stop the command on ``subdev`` and drop its unread samples."""
        if self.lib.lib.comedi_cancel(self.handle, subdev) < 0:
            raise self.lib.fail(f"{self.path}: comedi_cancel({subdev})")

    def poll(self, subdev: int) -> int:
        """comedi_poll: ask the driver to move finished samples into the buffer now.
        adv_pci1710 has no poll method (the kernel answers EINVAL while a command runs):
        its samples reach the buffer from the interrupt, so a loop need not call this."""
        ret = int(self.lib.lib.comedi_poll(self.handle, subdev))
        if ret < 0:
            raise self.lib.fail(f"{self.path}: comedi_poll({subdev})")
        return ret

    def buffer_size(self, subdev: int) -> int:
        """The ring's size in bytes (0 for a subdevice without commands)."""
        n = int(self.lib.lib.comedi_get_buffer_size(self.handle, subdev))
        if n < 0:
            raise self.lib.fail(f"{self.path}: comedi_get_buffer_size({subdev})")
        return n

    def set_buffer_size(self, subdev: int, size_bytes: int) -> int:
        """Resize the ring (not while a command runs); the kernel rounds up to pages and
        returns the size it chose. An existing mmap_buffer view must be remapped."""
        n = int(self.lib.lib.comedi_set_buffer_size(self.handle, subdev, size_bytes))
        if n < 0:
            raise self.lib.fail(f"{self.path}: comedi_set_buffer_size({subdev}, {size_bytes})")
        return n

    def buffer_contents(self, subdev: int) -> int:
        """Bytes written and not yet marked read. A command that ended on an overrun
        fails here once its buffer is drained (libcomedi: "Buffer overflow")."""
        n = int(self.lib.lib.comedi_get_buffer_contents(self.handle, subdev))
        if n < 0:
            raise self.lib.fail(f"{self.path}: comedi_get_buffer_contents({subdev})")
        return n

    def buffer_offset(self, subdev: int) -> int:
        """The read position in the ring (bytes from the start of mmap_buffer's view)."""
        n = int(self.lib.lib.comedi_get_buffer_offset(self.handle, subdev))
        if n < 0:
            raise self.lib.fail(f"{self.path}: comedi_get_buffer_offset({subdev})")
        return n

    def mark_buffer_read(self, subdev: int, n_bytes: int) -> int:
        """Free ``n_bytes`` of the ring; returns the bytes freed, which the kernel caps at
        what is there (it is not an error to ask for more)."""
        n = int(self.lib.lib.comedi_mark_buffer_read(self.handle, subdev, n_bytes))
        if n < 0:
            raise self.lib.fail(f"{self.path}: comedi_mark_buffer_read({subdev}, {n_bytes})")
        return n

    def mmap_buffer(self, subdev: int) -> mmap.mmap:
        """The ring mapped read-only: samples are read in place (numpy.frombuffer(view,
        numpy.uint16)) at buffer_offset, wrapping at buffer_size, with no copy through
        read(2). The view must be closed (its numpy arrays dropped) before close()."""
        size = self.buffer_size(subdev)
        fd = int(self.lib.lib.comedi_fileno(self.handle))
        if size <= 0 or fd < 0:
            raise DriverError("comedi", f"{self.path}: subdevice {subdev} has no buffer to map")
        try:
            return mmap.mmap(fd, size, flags=mmap.MAP_SHARED, prot=mmap.PROT_READ)
        except OSError as exc:
            raise DriverError("comedi", f"{self.path}: mmap of the buffer: {exc}") from None

    def do_insnlist(self, insns: InsnList) -> int:
        """Execute ``insns`` from Python (probe); the tick uses the compiled call."""
        n = int(self.lib.lib.comedi_do_insnlist(self.handle, insns.pointer()))
        if n < 0:
            raise self.lib.fail(f"{self.path}: comedi_do_insnlist")
        return n

    def describe(self) -> list[dict[str, Any]]:
        """Every subdevice with its type, channels, maxdata and ranges (``rtctl probe``)."""
        out = []
        for s in range(self.n_subdevices()):
            kind = self.subdevice_type(s)
            n = self.n_channels(s)
            entry: dict[str, Any] = {"subdevice": s, "type": SUBD_NAMES.get(kind, str(kind))}
            entry["channels"] = n
            if kind in (SUBD_AI, SUBD_AO) and n > 0:
                entry["maxdata"] = self.maxdata(s, 0)
                entry["ranges"] = [
                    (f"{r.min_v:g}..{r.max_v:g} V" if r.unit == UNIT_VOLT else "external")
                    for r in self.ranges(s, 0)
                ]
            out.append(entry)
        return out
