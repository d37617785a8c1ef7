"""The ILD2300's Ethernet value stream sent by a C thread with a sensor's timing.

:mod:`drivers.emulators.ild2300` sends from a Python thread, whenever the scheduler
lets it: a value is as old as its burst. ``ild_sender.c`` (compiled at test time, like
``comedi_emu.c`` by :mod:`drivers.emulators.comedi_build`, whose cache directory it
shares) runs one pthread per connection that measures value k at
``t_k = t0 + (k - k0) / rate`` and sends it alone in its packet at
``t_k + latency_cycles / rate`` (clock_nanosleep on CLOCK_MONOTONIC, timer slack 1 ns,
an optional spin before each instant). The packet's bytes are
:func:`drivers.ild_stream.encode_packet`'s for that one frame.

What a value reports comes from a source (:class:`Constant`, :class:`Sine`, or
:class:`Snapshot`: a C function ``int snapshot(void *ctx, double out[3])`` giving the
beam's (t_s on CLOCK_MONOTONIC, x_m, v_m_s), extrapolated to t_k), as the distance
``round((zero_m + x) * 1e9)`` nm, the conversion of ``bench/rig.py``.

:class:`IldSender` owns the thread, not the socket: closing it stops and joins the
thread; the caller closes the fd afterwards.
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import os
import shutil
import socket
import subprocess
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from drivers.emulators.comedi_build import _cache_root
from drivers.ild_stream import FrameLayout
from rtctl.closing import Closeable
from rtctl.errors import ConfigError, DriverError

__all__ = [
    "SOURCE",
    "Constant",
    "IldSender",
    "SenderStats",
    "Sine",
    "Snapshot",
    "Source",
    "build_ild_sender",
    "encode_frame",
    "load_sender",
]

SOURCE: Final = Path(__file__).with_name("ild_sender.c")
LIBRARY_NAME: Final = "librtctl-ild-sender.so"
CFLAGS: Final = ("-O2", "-std=gnu11", "-Wall", "-Wextra", "-Werror", "-shared", "-fPIC")
LIBS: Final = ("-lm", "-lpthread")
BACKEND: Final = "ild-sender"
INSTALL_HINT: Final = "apt-get install gcc"
MAX_LATENCY_CYCLES: Final = 4096  # ild_sender.c ILD_MAX_LATENCY

_SRC_CONSTANT, _SRC_SINE, _SRC_SNAPSHOT = 0, 1, 2


# -- sources ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Constant:
    """x = ``x_m`` for every value."""

    x_m: float = 0.0
    zero_m: float = 1e-3  # the distance at x = 0


@dataclass(frozen=True)
class Sine:
    """x = offset_m + amplitude_m * sin(freq_rad_s * (t - t_ref_ns)), t on CLOCK_MONOTONIC."""

    amplitude_m: float
    freq_rad_s: float
    offset_m: float = 0.0
    t_ref_ns: int = 0
    zero_m: float = 1e-3

    def x_at(self, t_ns: int) -> float:
        """The position at ``t_ns``, as the C code computes it (for tests)."""
        phase = self.freq_rad_s * (float(t_ns - self.t_ref_ns) * 1e-9)
        return self.offset_m + self.amplitude_m * math.sin(phase)


@dataclass(frozen=True)
class Snapshot:
    """x = x_m + v_m_s * (t_k - t_s) from ``function(ctx, out)`` (a C function's address,
    e.g. ``ctypes.cast(lib.rtctl_emu_snapshot, ctypes.c_void_p).value``, and its first
    argument, e.g. the comedi emulator's device handle), called at each value's instant.
    A call that fails (non-zero) sends the error value "not calculable" (0x7ffffff8)."""

    function: int
    ctx: int
    zero_m: float = 1e-3


Source = Constant | Sine | Snapshot


# -- the C structs ---------------------------------------------------------------------
class _Config(ctypes.Structure):
    _fields_ = (
        ("fd", ctypes.c_int32),
        ("n_words", ctypes.c_int32),
        ("distance_word", ctypes.c_int32),
        ("counter_word", ctypes.c_int32),
        ("counter_mask", ctypes.c_uint32),
        ("counter_start", ctypes.c_uint32),
        ("order", ctypes.c_uint32),
        ("serial", ctypes.c_uint32),
        ("t0_ns", ctypes.c_int64),
        ("k0", ctypes.c_int64),
        ("rate_hz", ctypes.c_double),
        ("first_k", ctypes.c_int64),
        ("latency_cycles", ctypes.c_int32),
        ("source", ctypes.c_int32),
        ("spin_ns", ctypes.c_int64),
        ("zero_m", ctypes.c_double),
        ("constant_m", ctypes.c_double),
        ("amplitude_m", ctypes.c_double),
        ("freq_rad_s", ctypes.c_double),
        ("offset_m", ctypes.c_double),
        ("t_ref_ns", ctypes.c_int64),
        ("snapshot", ctypes.c_void_p),
        ("snapshot_ctx", ctypes.c_void_p),
        ("error_raw", ctypes.c_uint32),
        ("error_left", ctypes.c_int32),
        ("rt_priority", ctypes.c_int32),
        ("cpu", ctypes.c_int32),
    )


class _Stats(ctypes.Structure):
    _fields_ = (
        ("frames_sent", ctypes.c_int64),
        ("max_late_ns", ctypes.c_int64),
        ("late_sum_ns", ctypes.c_int64),
        ("late_frames", ctypes.c_int64),
        ("send_failures", ctypes.c_int64),
        ("last_errno", ctypes.c_int32),
        ("running", ctypes.c_int32),
        ("first_k", ctypes.c_int64),
        ("first_due_ns", ctypes.c_int64),
        ("first_sent_ns", ctypes.c_int64),
        ("next_k", ctypes.c_int64),
        ("snapshot_failures", ctypes.c_int64),
        ("error_left", ctypes.c_int64),
        ("sched_fifo", ctypes.c_int32),
        ("pinned", ctypes.c_int32),
    )


@dataclass(frozen=True)
class SenderStats:
    """What a sender did. Lateness is when send(2) returned against the send's due time
    (t_k + latency); ``late_frames`` returned more than one period late (they reach the
    peer back to back). ``first_due_ns`` is the measuring instant of the first value sent
    (value ``first_k``; -1 before the first), ``first_sent_ns`` when it was sent."""

    frames_sent: int
    max_late_ns: int
    mean_late_ns: float
    late_frames: int
    send_failures: int
    last_errno: int
    running: bool
    first_k: int
    first_due_ns: int
    first_sent_ns: int
    next_k: int
    snapshot_failures: int
    errors_left: int
    sched_fifo: int  # 1: the thread runs SCHED_FIFO; 0: not asked; -errno: refused
    pinned: int  # 1: the thread runs on the CPU asked for; 0: not asked; -errno: refused


# -- the library -----------------------------------------------------------------------
def _build_key(text: bytes) -> str:
    h = hashlib.sha256(text)
    h.update("\0".join(CFLAGS + LIBS).encode())
    return h.hexdigest()[:16]


def build_ild_sender(out_dir: Path | None = None, *, source: Path = SOURCE) -> Path:
    """The sender's shared library, compiled unless an identical build is cached (in
    comedi_build's cache root, ``<hash>/`` + LIBRARY_NAME; written under a temporary name
    and renamed, so concurrent test processes never load a half-written library). Needs
    gcc only (no comedilib.h: comedi_build's toolchain check would demand it)."""
    text = source.read_bytes()
    target = (out_dir or _cache_root()) / _build_key(text) / LIBRARY_NAME
    if target.exists():
        return target
    gcc = shutil.which("gcc")
    if gcc is None:
        raise DriverError(BACKEND, "gcc not found", hint=INSTALL_HINT)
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


_loaded: dict[Path, ctypes.CDLL] = {}
_load_lock = threading.Lock()


def load_sender(library: Path | None = None) -> ctypes.CDLL:
    """The sender library (built if needed), loaded once per path, prototypes declared
    and the struct layouts checked against the C sizes."""
    path = library or build_ild_sender()
    with _load_lock:
        if path in _loaded:
            return _loaded[path]
        lib = ctypes.CDLL(str(path), mode=ctypes.RTLD_LOCAL, use_errno=True)
        vp, cfg_p, stats_p = ctypes.c_void_p, ctypes.POINTER(_Config), ctypes.POINTER(_Stats)
        protos: dict[str, tuple[type | None, list[type]]] = {
            "ild_sender_start": (vp, [cfg_p]),
            "ild_sender_stats": (ctypes.c_int, [vp, stats_p]),
            "ild_sender_inject_error": (ctypes.c_int, [vp, ctypes.c_uint32, ctypes.c_int32]),
            "ild_sender_retime": (
                ctypes.c_int,
                [vp, ctypes.c_int64, ctypes.c_double, ctypes.POINTER(ctypes.c_int64)],
            ),
            "ild_sender_wait": (ctypes.c_int, [vp, ctypes.c_int64]),
            "ild_sender_set_source": (ctypes.c_int, [vp, cfg_p]),
            "ild_sender_stop": (None, [vp]),
            "ild_sender_free": (None, [vp]),
            "ild_sender_encode": (
                ctypes.c_int,
                [cfg_p, ctypes.c_int64, ctypes.c_uint32, ctypes.c_char_p],
            ),
            "ild_sender_sizeof_config": (ctypes.c_int, []),
            "ild_sender_sizeof_stats": (ctypes.c_int, []),
        }
        for name, (restype, argtypes) in protos.items():
            fn = getattr(lib, name)
            fn.restype = restype
            fn.argtypes = argtypes
        sizes = (lib.ild_sender_sizeof_config(), lib.ild_sender_sizeof_stats())
        if sizes != (ctypes.sizeof(_Config), ctypes.sizeof(_Stats)):
            raise DriverError(BACKEND, f"struct sizes differ from ild_sender.c: {sizes}")
        _loaded[path] = lib
        return lib


def _layout_words(layout: FrameLayout) -> tuple[int, int, int]:
    """(words per frame, distance word, counter word or -1)."""
    counter = layout.offset("counter")
    return len(layout.fields), layout.offset("distance") // 4, counter // 4 if counter >= 0 else -1


def _config(
    layout: FrameLayout,
    *,
    fd: int = -1,
    counter_start: int = 0,
    order: int = 0,
    serial: int = 0,
    anchor: tuple[int, int, float] = (0, 0, 20_000.0),
    first_k: int = 0,
    latency_cycles: int = 2,
    spin_ns: int = 0,
    source: Source | None = None,
    error: tuple[int, int] = (0, 0),
    rt_priority: int = 0,
    cpu: int | None = None,
) -> _Config:
    n_words, distance_word, counter_word = _layout_words(layout)
    t0_ns, k0, rate_hz = anchor
    if not rate_hz > 0.0:
        raise ConfigError("emulator.measrate_hz", f"must be > 0, got {rate_hz!r}")
    if not 0 <= latency_cycles <= MAX_LATENCY_CYCLES:
        raise ConfigError(
            "emulator.latency_cycles", f"0..{MAX_LATENCY_CYCLES}, got {latency_cycles!r}"
        )
    if spin_ns < 0:
        raise ConfigError("emulator.spin_us", f"must be >= 0, got {spin_ns / 1e3!r}")
    if not 0 <= rt_priority <= 99:
        raise ConfigError("emulator.rt_priority", f"0..99, got {rt_priority!r}")
    if cpu is not None and not 0 <= cpu < (os.cpu_count() or 1):
        raise ConfigError("emulator.cpu", f"0..{(os.cpu_count() or 1) - 1}, got {cpu!r}")
    src = source or Constant()
    c = _Config(
        fd=fd,
        n_words=n_words,
        distance_word=distance_word,
        counter_word=counter_word,
        counter_mask=layout.counter_mask,
        counter_start=counter_start & 0xFFFFFFFF,
        order=order & 0xFFFFFFFF,
        serial=serial & 0xFFFFFFFF,
        t0_ns=t0_ns,
        k0=k0,
        rate_hz=rate_hz,
        first_k=first_k,
        latency_cycles=latency_cycles,
        spin_ns=spin_ns,
        zero_m=src.zero_m,
        error_raw=error[0] & 0xFFFFFFFF,
        error_left=max(0, error[1]),
        rt_priority=rt_priority,
        cpu=-1 if cpu is None else cpu,
    )
    if isinstance(src, Constant):
        c.source, c.constant_m = _SRC_CONSTANT, src.x_m
    elif isinstance(src, Sine):
        c.source = _SRC_SINE
        c.amplitude_m, c.freq_rad_s = src.amplitude_m, src.freq_rad_s
        c.offset_m, c.t_ref_ns = src.offset_m, src.t_ref_ns
    else:
        c.source, c.snapshot, c.snapshot_ctx = _SRC_SNAPSHOT, src.function, src.ctx
    return c


def encode_frame(
    layout: FrameLayout,
    k: int,
    raw: int,
    *,
    counter_start: int = 0,
    order: int = 0,
    serial: int = 0,
    library: Path | None = None,
) -> bytes:
    """The packet the C sender sends for value k carrying the distance word ``raw``
    (ild_sender_encode: for comparing its bytes with encode_packet's)."""
    lib = load_sender(library)
    cfg = _config(layout, counter_start=counter_start, order=order, serial=serial)
    out = ctypes.create_string_buffer(256)
    n = int(lib.ild_sender_encode(ctypes.byref(cfg), k, raw & 0xFFFFFFFF, out))
    if n < 0:
        raise ValueError(f"ild_sender_encode refused the layout {layout.fields}")
    return out.raw[:n]


# -- the sender ------------------------------------------------------------------------
class IldSender(Closeable):
    """One running C sender on the connected socket ``fd`` (TCP_NODELAY is set here).

    Value k is measured at ``t0_ns + (k - k0) / rate_hz`` (``anchor``, as
    :meth:`SensorClock.anchor` gives it) and sent ``latency_cycles`` periods later; the
    first is ``first_k``. ``rt_priority`` > 0 asks for SCHED_FIFO (where the process may:
    :attr:`SenderStats.sched_fifo` says whether it took); ``cpu`` pins it to one CPU, as
    a sensor's own hardware would not share the loop's (:attr:`SenderStats.pinned`). The
    thread ends by itself at the
    first failed send (the peer gone, or its buffer full: :attr:`SenderStats.send_failures`);
    :meth:`close` stops and joins it. The fd is not closed here.
    """

    def __init__(
        self,
        fd: int,
        layout: FrameLayout,
        anchor: tuple[int, int, float],
        *,
        first_k: int,
        latency_cycles: int = 2,
        spin_us: float = 0.0,
        source: Source | None = None,
        counter_start: int = 0,
        order: int = 0,
        serial: int = 0,
        error: tuple[int, int] = (0, 0),
        rt_priority: int = 0,
        cpu: int | None = None,
        library: Path | None = None,
    ) -> None:
        self.layout = layout
        self.latency_cycles = latency_cycles
        self._lib = load_sender(library)
        with socket.socket(fileno=os.dup(fd)) as dup:  # setsockopt on the caller's socket
            dup.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._cfg = _config(  # ild_sender_start copies it
            layout,
            fd=fd,
            counter_start=counter_start,
            order=order,
            serial=serial,
            anchor=anchor,
            first_k=first_k,
            latency_cycles=latency_cycles,
            spin_ns=round(spin_us * 1e3),
            source=source,
            error=error,
            rt_priority=rt_priority,
            cpu=cpu,
        )
        self._lock = threading.Lock()
        self._anchor = anchor
        handle = self._lib.ild_sender_start(ctypes.byref(self._cfg))
        if not handle:
            err = ctypes.get_errno() or 22
            raise DriverError(BACKEND, f"ild_sender_start failed: {os.strerror(err)}")
        self._handle: int | None = int(handle)
        self._final: SenderStats | None = None

    def _stats_now(self, handle: int) -> SenderStats:
        raw = _Stats()
        self._lib.ild_sender_stats(handle, ctypes.byref(raw))
        n = int(raw.frames_sent)
        return SenderStats(
            frames_sent=n,
            max_late_ns=int(raw.max_late_ns),
            mean_late_ns=raw.late_sum_ns / n if n else 0.0,
            late_frames=int(raw.late_frames),
            send_failures=int(raw.send_failures),
            last_errno=int(raw.last_errno),
            running=bool(raw.running),
            first_k=int(raw.first_k),
            first_due_ns=int(raw.first_due_ns) if n else -1,
            first_sent_ns=int(raw.first_sent_ns) if n else -1,
            next_k=int(raw.next_k),
            snapshot_failures=int(raw.snapshot_failures),
            errors_left=int(raw.error_left),
            sched_fifo=int(raw.sched_fifo),
            pinned=int(raw.pinned),
        )

    def stats(self) -> SenderStats:
        """The statistics (the final ones once closed)."""
        with self._lock:
            if self._handle is None:
                assert self._final is not None
                return self._final
            return self._stats_now(self._handle)

    @property
    def anchor(self) -> tuple[int, int, float]:
        """(t0_ns, k0, rate_hz): value k is measured at t0_ns + (k - k0) / rate_hz (the
        anchor given, or the last :meth:`retime`'s)."""
        with self._lock:
            return self._anchor

    @property
    def latency_ns(self) -> int:
        """How long after its measuring instant a value is sent, at the current rate."""
        return round(self.latency_cycles * 1e9 / self.anchor[2])

    @property
    def running(self) -> bool:
        return self.stats().running

    def inject_error(self, raw_value: int, n_frames: int) -> None:
        """The next ``n_frames`` values measured carry ``raw_value``."""
        with self._lock:
            if self._handle is not None:
                self._lib.ild_sender_inject_error(self._handle, raw_value & 0xFFFFFFFF, n_frames)

    def set_source(self, source: Source) -> None:
        """Measure from ``source`` from the next value on. Once this returns, the previous
        source's snapshot function is not running and is never called again: its ctx (a
        device handle) may be closed."""
        cfg = _config(self.layout, source=source)
        with self._lock:
            if self._handle is None:
                return
            if self._lib.ild_sender_set_source(self._handle, ctypes.byref(cfg)):
                raise ConfigError("emulator.source", f"refused by ild_sender.c: {source!r}")

    def retime(self, t0_ns: int, rate_hz: float) -> int:
        """Measure the next value not yet measured at ``t0_ns``, then at ``rate_hz``; that
        value's index (the new anchor's k0)."""
        k0 = ctypes.c_int64(0)
        with self._lock:
            if self._handle is None:
                raise DriverError(BACKEND, "the sender is closed")
            if self._lib.ild_sender_retime(self._handle, t0_ns, rate_hz, ctypes.byref(k0)):
                raise ConfigError("emulator.measrate_hz", f"must be > 0, got {rate_hz!r}")
            self._anchor = (t0_ns, int(k0.value), rate_hz)
        return int(k0.value)

    def wait(self, timeout_s: float) -> bool:
        """True once the thread has ended by itself (a failed send), within ``timeout_s``."""
        with self._lock:
            if self._handle is None:
                return True
            return int(self._lib.ild_sender_wait(self._handle, round(timeout_s * 1e9))) == 0

    def close(self) -> None:
        """Stop and join the thread, free it; the final statistics stay. Idempotent."""
        with self._lock:
            if self._handle is None:
                return
            self._lib.ild_sender_stop(self._handle)
            self._final = self._stats_now(self._handle)
            self._lib.ild_sender_free(self._handle)
            self._handle = None
