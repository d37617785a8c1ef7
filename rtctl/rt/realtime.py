"""Real-time setup of the loop thread: small named helpers that report, never raise, on refusal.

The RT thread calls these on itself before it enters the compiled loop: scheduling policy,
affinity and timer slack are per thread on Linux (``pid`` 0 means the calling thread to
``sched_setscheduler``, ``sched_setaffinity`` and ``prctl``), so the command, telemetry and
service threads keep ordinary scheduling. Memory locking is per process by nature.

Each helper returns a :class:`SetupResult` whose ``detail`` says what was obtained, or what
is missing and how to grant it: on a rig the privileges come from the service unit
(``LimitRTPRIO=``, ``LimitMEMLOCK=``, ``AmbientCapabilities=``), and without them the
daemon still runs and says what it could not get (DESIGN.md, "What this machine taught us
about timing"). Only a malformed request (priority outside 1..99...) raises
:class:`~rtctl.errors.ConfigError`.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import io
import os
import resource
import struct
import threading
from dataclasses import dataclass, field

from rtctl.closing import Closeable
from rtctl.errors import ConfigError
from rtctl.kernels.libc import errno_name, function, last_error
from rtctl.schema import flag, int_list, num

_PR_SET_NAME = 15

__all__ = [
    "CPU_DMA_LATENCY_PATH",
    "NO_REALTIME",
    "CpuDmaLatency",
    "RealtimeConfig",
    "RealtimeSetup",
    "SetupResult",
    "apply_realtime",
    "configure_sched_fifo",
    "die_with_parent",
    "hold_cpu_dma_latency",
    "lock_memory",
    "name_thread",
    "set_thread_affinity",
    "set_timer_slack",
]

CPU_DMA_LATENCY_PATH = "/dev/cpu_dma_latency"
_MCL_CURRENT = 1  # <sys/mman.h> on x86 and arm (not on powerpc, sparc, alpha)
_MCL_FUTURE = 2
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
_PR_SET_TIMERSLACK = 29
_PR_GET_TIMERSLACK = 30

_mlockall = function("mlockall", ctypes.c_int, ctypes.c_int, checked=True)
# prctl is variadic: declare all five as unsigned long so no register carries garbage.
# Unchecked: naming a thread or asking for a death signal must not raise where a sandbox
# (seccomp) refuses prctl; set_timer_slack reads the errno itself.
_prctl = function("prctl", ctypes.c_int, ctypes.c_int, *(ctypes.c_ulong,) * 4)


@dataclass(frozen=True)
class SetupResult:
    """The outcome of one setup step: what it got, or what is missing and how to fix it."""

    name: str
    ok: bool
    detail: str


@dataclass(frozen=True)
class RealtimeConfig:
    """What the RT thread asks for ([realtime] table). Each refusal is reported, not fatal."""

    sched_fifo: bool = flag(True, doc="run the loop thread under SCHED_FIFO")
    priority: int = num(80, integer=True, ge=1, le=99, doc="SCHED_FIFO priority (99 highest)")
    cpus: tuple[int, ...] = int_list(
        (), lo=0, hi=4095, doc="CPUs to pin the loop thread to; empty leaves the affinity alone"
    )
    lock_memory: bool = flag(True, doc="mlockall: no page fault inside a tick")
    timer_slack_ns: int = num(
        1, unit="ns", integer=True, ge=0, le=1_000_000_000, doc="0 restores the default slack"
    )
    cpu_dma_latency: bool = flag(True, doc="hold /dev/cpu_dma_latency at 0 us while running")


def _is_cpu_index(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _errno_name(exc: OSError) -> str:
    return errno_name(exc.errno)


def _cpu_list(cpus: set[int] | frozenset[int]) -> str:
    return ",".join(str(c) for c in sorted(cpus))


def _require_priority(priority: object) -> None:
    if isinstance(priority, bool) or not isinstance(priority, int) or not 1 <= priority <= 99:
        raise ConfigError("realtime.priority", f"expected an integer in [1, 99], got {priority!r}")


# No RT privileges asked for: what tests, benches and unprivileged runs on a shared VM use.
NO_REALTIME = RealtimeConfig(sched_fifo=False, lock_memory=False, cpu_dma_latency=False)


def _require_slack(ns: object) -> None:
    if isinstance(ns, bool) or not isinstance(ns, int) or ns < 0:
        raise ConfigError("realtime.timer_slack_ns", f"expected an integer >= 0, got {ns!r}")


def configure_sched_fifo(priority: int) -> SetupResult:
    """Make the calling thread SCHED_FIFO at ``priority`` (1..99).

    A SCHED_FIFO thread preempts every ordinary thread the moment its sleep ends, which is
    what keeps wake-up latency low; it must still sleep part of each period (see
    ``rtctl.kernels.clock.wait_until_ns``) or the kernel throttles it.
    """
    _require_priority(priority)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        if exc.errno != errno.EPERM:
            return SetupResult("sched_fifo", False, _errno_name(exc))
        soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
        if os.geteuid() == 0:
            hint = (
                "root but refused: the container lacks CAP_SYS_NICE (--cap-add SYS_NICE) "
                "or the cgroup has no real-time budget (cpu.rt_runtime_us)"
            )
        else:
            hint = (
                f"needs CAP_SYS_NICE or RLIMIT_RTPRIO >= {priority} (now {soft}): "
                f"LimitRTPRIO={priority} in the unit, or rtprio in /etc/security/limits.conf"
            )
        return SetupResult("sched_fifo", False, f"EPERM: {hint}")
    got = os.sched_getparam(0).sched_priority
    return SetupResult("sched_fifo", True, f"SCHED_FIFO priority {got}")


def set_thread_affinity(cpus: set[int]) -> SetupResult:
    """Pin the calling thread to ``cpus`` (a non-empty set of CPU numbers).

    An isolated CPU (``isolcpus=``/``nohz_full=``) keeps other work and most interrupts
    away from the loop; CPUs this machine does not have are refused, not silently dropped.
    """
    if not cpus or not all(_is_cpu_index(c) for c in cpus):
        raise ConfigError("realtime.cpus", f"expected CPU numbers >= 0, got {cpus!r}")
    present = set(range(os.cpu_count() or 1))
    missing = set(cpus) - present
    if missing:
        return SetupResult(
            "affinity",
            False,
            f"no CPU {_cpu_list(missing)} on this machine (it has {_cpu_list(present)}): "
            "fix realtime.cpus",
        )
    try:
        os.sched_setaffinity(0, cpus)
    except OSError as exc:
        hint = " (offline, or outside this process's cpuset: AllowedCPUs= in the unit)"
        extra = hint if exc.errno == errno.EINVAL else ""
        return SetupResult("affinity", False, f"{_errno_name(exc)}{extra}")
    return SetupResult("affinity", True, f"CPUs {_cpu_list(os.sched_getaffinity(0))}")


def lock_memory() -> SetupResult:
    """mlockall(MCL_CURRENT | MCL_FUTURE): no page fault (disk, swap) in the loop, ever.

    Applies to the whole process; MCL_FUTURE also locks what is allocated later.
    """
    try:
        _mlockall(_MCL_CURRENT | _MCL_FUTURE)
    except OSError as exc:
        soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
        if exc.errno == errno.ENOMEM:
            hint = (
                f"ENOMEM: RLIMIT_MEMLOCK ({soft} bytes) is smaller than the process: "
                "LimitMEMLOCK=infinity in the unit, or CAP_IPC_LOCK"
            )
        elif exc.errno == errno.EPERM:
            hint = "EPERM: needs CAP_IPC_LOCK or LimitMEMLOCK=infinity in the unit"
        else:
            hint = _errno_name(exc)
        return SetupResult("lock_memory", False, hint)
    return SetupResult("lock_memory", True, f"current and future pages locked ({_vm_lck()})")


def _vm_lck() -> str:
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmLck:"):
                    return "VmLck " + " ".join(line.split()[1:])
    except OSError:
        pass
    return "VmLck unknown"


def set_timer_slack(ns: int) -> SetupResult:
    """Set the calling thread's timer slack to ``ns`` (0 restores its default).

    An ordinary thread's sleeps may end up to 50 us late by default, so the kernel can
    batch wake-ups: at 20 kHz that misses nearly every deadline. Since Linux 6.7 a
    SCHED_FIFO thread has no slack at all and ignores this call (the read-back says 0).
    """
    _require_slack(ns)
    if _prctl(_PR_SET_TIMERSLACK, ns, 0, 0, 0) != 0:
        return SetupResult("timer_slack", False, _errno_name(last_error()))
    got = _prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
    if ns == 0:
        return SetupResult("timer_slack", True, f"default slack restored: {got} ns")
    if got == 0:
        return SetupResult("timer_slack", True, "0 ns (a real-time thread sleeps without slack)")
    if got > ns:
        return SetupResult("timer_slack", False, f"asked for {ns} ns, the kernel kept {got} ns")
    return SetupResult("timer_slack", True, f"{got} ns")


class CpuDmaLatency(Closeable):
    """An open /dev/cpu_dma_latency request: deep CPU idle states stay off while it is open.

    The kernel drops the request when the file is closed, so this object owns the file:
    close it (or leave the ``with`` block) when the loop stops.
    """

    def __init__(self, file: io.FileIO, value_us: int) -> None:
        self._file = file
        self.value_us = value_us

    @property
    def closed(self) -> bool:
        return self._file.closed

    def close(self) -> None:
        """Withdraw the request (idempotent)."""
        self._file.close()


def hold_cpu_dma_latency(
    us: int = 0, *, path: str = CPU_DMA_LATENCY_PATH
) -> tuple[SetupResult, CpuDmaLatency | None]:
    """Ask that CPUs wake from idle within ``us`` microseconds, for as long as it is held.

    Waking from a deep C-state costs tens of microseconds; holding 0 (as cyclictest does)
    cut the median wake-up latency here by about 10 us. Applies to every CPU.
    """
    if isinstance(us, bool) or not isinstance(us, int) or not 0 <= us <= 2**31 - 1:
        raise ValueError(f"cpu_dma_latency: expected an integer in [0, 2^31-1] us, got {us!r}")
    try:
        file = io.FileIO(path, "r+")
    except FileNotFoundError:
        detail = f"no {path}: kernel without PM QoS, or a container without the device"
        return SetupResult("cpu_dma_latency", False, detail), None
    except PermissionError as exc:
        detail = f"{_errno_name(exc)}: needs root or write access to {path} (udev rule)"
        return SetupResult("cpu_dma_latency", False, detail), None
    except OSError as exc:
        return SetupResult("cpu_dma_latency", False, f"{_errno_name(exc)} opening {path}"), None
    try:
        file.write(struct.pack("=i", us))
        (effective,) = struct.unpack("=i", os.pread(file.fileno(), 4, 0))
    except OSError as exc:
        file.close()
        return SetupResult("cpu_dma_latency", False, f"{_errno_name(exc)} writing {path}"), None
    detail = f"holding {us} us (system-wide limit now {effective} us)"
    return SetupResult("cpu_dma_latency", True, detail), CpuDmaLatency(file, us)


@dataclass(eq=False)
class RealtimeSetup:
    """What :func:`apply_realtime` got for one thread, and how to undo it."""

    results: tuple[SetupResult, ...]
    thread_id: int  # the native id of the thread the settings apply to
    dma_latency: CpuDmaLatency | None = None
    _fifo_applied: bool = field(default=False, repr=False)

    def lacks(self) -> list[SetupResult]:
        """The steps that were asked for and refused."""
        return [r for r in self.results if not r.ok]

    def summary(self) -> str:
        """One line for the log: what was obtained, and what is missing with its fix."""
        got = [r.name for r in self.results if r.ok]
        parts = [f"got {', '.join(got)}"] if got else []
        lacks = [f"{r.name} ({r.detail})" for r in self.lacks()]
        parts += [f"lacks {'; '.join(lacks)}"] if lacks else []
        return "realtime: " + ("; ".join(parts) if parts else "nothing requested")

    def release(self) -> None:
        """Close the DMA latency request and put the thread back on SCHED_OTHER (idempotent).

        Works from any thread while the RT thread lives (it is addressed by its native id);
        once it has exited there is nothing to restore. Memory stays locked (process-wide)
        and the affinity stays as set; the kernel gives the thread its default timer slack
        back when it leaves SCHED_FIFO.
        """
        if self.dma_latency is not None:
            self.dma_latency.close()
            self.dma_latency = None
        if self._fifo_applied:
            self._fifo_applied = False
            with contextlib.suppress(ProcessLookupError):  # the thread has exited
                os.sched_setscheduler(self.thread_id, os.SCHED_OTHER, os.sched_param(0))


def apply_realtime(settings: RealtimeConfig) -> RealtimeSetup:
    """Apply ``settings`` to the calling thread, step by step, reporting each step.

    Order: lock memory first, pin before going real-time (the thread never runs at RT
    priority on a CPU it will leave), set the timer slack before SCHED_FIFO (an RT thread
    ignores it since Linux 6.7, and it still matters if SCHED_FIFO is refused), and the
    DMA latency request last. A malformed record (built without :func:`rtctl.schema.build`)
    raises ConfigError before anything is changed.
    """
    _require_priority(settings.priority)
    _require_slack(settings.timer_slack_ns)
    results: list[SetupResult] = []
    if settings.lock_memory:
        results.append(lock_memory())
    if settings.cpus:
        results.append(set_thread_affinity(set(settings.cpus)))
    results.append(set_timer_slack(settings.timer_slack_ns))
    fifo = configure_sched_fifo(settings.priority) if settings.sched_fifo else None
    if fifo is not None:
        results.append(fifo)
    dma = None
    if settings.cpu_dma_latency:
        dma_result, dma = hold_cpu_dma_latency(0)
        results.append(dma_result)
    return RealtimeSetup(
        tuple(results), threading.get_native_id(), dma, fifo is not None and fifo.ok
    )


def die_with_parent() -> None:
    """Have the kernel end this process (SIGTERM) when the thread that forked it exits:
    a helper process must not outlive the daemon it serves."""
    import signal

    _prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)


def name_thread(name: str) -> None:
    """Give the calling OS thread a name (15 bytes at most), so top, ps -L and
    /proc/PID/task/*/comm show which of the daemon's threads is which."""
    buf = ctypes.create_string_buffer(name.encode()[:15])
    _prctl(_PR_SET_NAME, ctypes.addressof(buf), 0, 0, 0)
