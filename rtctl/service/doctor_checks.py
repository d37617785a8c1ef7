"""The checks of ``rtctl doctor``: can this machine run the daemon as configured, and what
to do about each thing that stops it.

Each check inspects (it changes nothing the daemon relies on) and returns a
:class:`Check`: ``fail`` where ``rtctl serve`` would not start or not drive the rig as
configured, ``warn`` where it would run worse than it could (no PREEMPT_RT, refused RT
privileges: the daemon reports and carries on), ``skip`` where the configuration does not
use the thing checked. Every warn and fail carries the fix. Paths, users and timeouts are
parameters so that the tests can point a check at a situation this machine is not in.
"""

from __future__ import annotations

import os
import pwd
import re
import resource
import socket
import stat
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from rtctl.errors import ConfigError, DriverError, RtctlError
from rtctl.protocol.endpoints import check_runtime_dir, runtime_dir

if TYPE_CHECKING:
    from rtctl.config import RtctlConfig

__all__ = [
    "MAINLINE_BOARDS",
    "SERVICE_USER",
    "Check",
    "Status",
    "check_comedi_device",
    "check_comedi_driver",
    "check_comedi_library",
    "check_comedi_module",
    "check_cpu_dma_latency",
    "check_kernel",
    "check_laser",
    "check_rt_limits",
    "check_runtime_directory",
    "check_sched_fifo",
    "check_venv",
    "load_for_doctor",
    "run_checks",
]

Status = Literal["ok", "warn", "fail", "skip"]

SERVICE_USER = "rtctl"  # the unit's User= (systemd/rtctl.sysusers.conf)
# Boards the mainline comedi driver adv_pci1710 serves (of the profiles in
# drivers/advantech.py; it also serves the PCI-1731, which has no analog output).
MAINLINE_DRIVER = "adv_pci1710"
MAINLINE_BOARDS = frozenset({"pci1710", "pci1710hg", "pci1711", "pci1713"})
_HIDDEN_PREFIXES = ("/root", "/home", "/run/user")  # ProtectHome=yes hides them
_VENV_FIX = (
    "build the venv under /opt/rtctl from the system python: "
    "/usr/bin/python3 -m venv /opt/rtctl/venv && /opt/rtctl/venv/bin/pip install . "
    "(docs/install.md, step 2)"
)


@dataclass(frozen=True)
class Check:
    """One line of the report."""

    name: str
    status: Status
    detail: str
    fix: str = ""


def _module_fix(board: str) -> str:
    if board in MAINLINE_BOARDS:
        return f"modprobe {MAINLINE_DRIVER} (and add it to /etc/modules-load.d/rtctl.conf)"
    return (
        f"the {board} is not served by the mainline comedi drivers: build and load the "
        "out-of-tree comedi driver for it (docs/install.md, 'The PCI-1716 driver')"
    )


# --- the machine --------------------------------------------------------------------------


def check_kernel(
    version: str | None = None, realtime_flag: Path = Path("/sys/kernel/realtime")
) -> Check:
    """PREEMPT_RT keeps the 20 kHz loop's wake-up latency bounded; a stock kernel runs it
    with larger outliers, so its absence is a warning."""
    uname = os.uname()
    version = uname.version if version is None else version
    try:
        flag = realtime_flag.read_text(encoding="ascii").strip() == "1"
    except OSError:
        flag = False
    if flag or "PREEMPT_RT" in version:
        return Check("kernel", "ok", f"PREEMPT_RT ({uname.release})")
    return Check(
        "kernel",
        "warn",
        f"{uname.release} is not PREEMPT_RT ({version}): larger wake-up outliers",
        "apt-get install linux-image-rt-amd64 and reboot into it (Debian 12)",
    )


def _capability(bit: int, status_file: Path = Path("/proc/self/status")) -> bool:
    """Whether the effective capability set holds capability number ``bit``."""
    try:
        text = status_file.read_text(encoding="ascii")
    except OSError:
        return False
    match = re.search(r"^CapEff:\s*([0-9a-fA-F]+)", text, re.M)
    return match is not None and bool(int(match.group(1), 16) >> bit & 1)


_CAP_IPC_LOCK = 14
_CAP_SYS_NICE = 23
_LIMITS_FIX = (
    "run it as the unit does (LimitRTPRIO=90, LimitMEMLOCK=infinity, CAP_SYS_NICE), "
    "or by hand: /etc/security/limits.d/rtctl.conf with 'rtctl - rtprio 90' and "
    "'rtctl - memlock unlimited' (docs/install.md, 'Without systemd')"
)


def check_rt_limits(priority: int, sched_fifo: bool = True, lock_memory: bool = True) -> Check:
    """RLIMIT_RTPRIO and RLIMIT_MEMLOCK (or the capabilities that override them) decide
    whether the loop thread gets SCHED_FIFO at ``[realtime] priority`` and mlockall."""
    rtprio, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    memlock, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    nice_cap, lock_cap = _capability(_CAP_SYS_NICE), _capability(_CAP_IPC_LOCK)
    memlock_text = "unlimited" if memlock == resource.RLIM_INFINITY else f"{memlock} B"
    detail = f"RLIMIT_RTPRIO {rtprio}, RLIMIT_MEMLOCK {memlock_text}"
    detail += f", CAP_SYS_NICE {'yes' if nice_cap else 'no'}"
    detail += f", CAP_IPC_LOCK {'yes' if lock_cap else 'no'}"
    lacks = []
    if sched_fifo and not nice_cap and rtprio < priority:
        lacks.append(f"realtime.priority {priority} > RLIMIT_RTPRIO {rtprio}")
    if lock_memory and not lock_cap and memlock != resource.RLIM_INFINITY:
        lacks.append("mlockall needs RLIMIT_MEMLOCK unlimited")
    if lacks:
        return Check("rt-limits", "warn", f"{detail}: {'; '.join(lacks)}", _LIMITS_FIX)
    return Check("rt-limits", "ok", detail)


def check_sched_fifo(priority: int = 1) -> Check:
    """Try SCHED_FIFO on a throwaway thread: limits can allow it and the kernel still
    refuse (CONFIG_RT_GROUP_SCHED gives a cgroup no real-time budget)."""
    from rtctl.rt.realtime import configure_sched_fifo

    outcome: list[Any] = []

    def attempt() -> None:
        result = configure_sched_fifo(priority)
        if result.ok:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        outcome.append(result)

    thread = threading.Thread(target=attempt, name="rtctl-doctor-fifo")
    thread.start()
    thread.join(timeout=5.0)
    if not outcome:
        return Check("sched-fifo", "warn", "the trial thread did not finish in 5 s")
    result = outcome[0]
    if result.ok:
        return Check("sched-fifo", "ok", f"a thread of this process may run SCHED_FIFO {priority}")
    return Check(
        "sched-fifo", "warn", f"SCHED_FIFO {priority} refused: {result.detail}", _LIMITS_FIX
    )


def check_cpu_dma_latency(
    wanted: bool, path: Path = Path("/dev/cpu_dma_latency"), group: str = SERVICE_USER
) -> Check:
    """The loop holds this node at 0 us; the unprivileged service needs the udev rule's
    group write access to it (a refusal is reported by the daemon, not fatal)."""
    if not wanted:
        return Check("cpu-dma-latency", "skip", "realtime.cpu_dma_latency = false")
    fix = (
        "install -m 0644 systemd/99-rtctl-cpu-dma-latency.rules /etc/udev/rules.d/ && "
        "udevadm control --reload && udevadm trigger /sys/class/misc/cpu_dma_latency"
    )
    try:
        st = path.stat()
    except OSError:
        return Check("cpu-dma-latency", "warn", f"no {path}: kernel without PM QoS", "")
    mode = stat.S_IMODE(st.st_mode)
    owner = f"{_group_name(st.st_gid)} {mode:04o}"
    if _group_name(st.st_gid) == group and mode & stat.S_IWGRP:
        return Check("cpu-dma-latency", "ok", f"{path}: group {owner}: the service may hold it")
    here = "this user may write it" if os.access(path, os.W_OK) else "this user may not write it"
    detail = f"{path}: group {owner}, {here}; the service (group {group}) may not"
    return Check("cpu-dma-latency", "warn", detail, fix)


def _group_name(gid: int) -> str:
    import grp

    try:
        return grp.getgrgid(gid).gr_name
    except KeyError:
        return str(gid)


def check_runtime_directory(path: Path | None = None) -> Check:
    """The directory of the daemon's sockets and lock: the daemon refuses (status 2) one
    that others control, so doctor applies the same rule without creating anything."""
    path = runtime_dir() if path is None else path
    if not os.path.lexists(path):
        parent = next(p for p in path.parents if p.exists())
        if os.access(parent, os.W_OK | os.X_OK):
            return Check("runtime-dir", "ok", f"{path} will be created (mode 0750)")
        return Check(
            "runtime-dir",
            "fail",
            f"{path} is missing and {parent} is not writable",
            "set RTCTL_RUNTIME_DIR to a directory this user owns (the unit uses /run/rtctl)",
        )
    try:
        check_runtime_dir(path)
    except ConfigError as exc:
        reason, _, fix = exc.reason.partition("; fix: ")
        return Check("runtime-dir", "fail", reason, fix)
    if not os.access(path, os.W_OK | os.X_OK):
        return Check("runtime-dir", "fail", f"{path} is not writable", f"chmod u+rwx {path}")
    return Check("runtime-dir", "ok", f"{path}: owned by this user, not writable by others")


def _blocked_by(path: Path) -> str:
    """'' if another user can reach and run ``path``, else the first component that
    stops them and why."""
    for parent in reversed(path.parents):
        mode = stat.S_IMODE(parent.stat().st_mode)
        if not mode & stat.S_IXOTH:
            return f"{parent} has mode {mode:04o}"
    mode = stat.S_IMODE(path.stat().st_mode)
    if path.is_dir():
        return "" if mode & stat.S_IXOTH else f"{path} has mode {mode:04o}"
    return "" if mode & stat.S_IROTH and mode & stat.S_IXOTH else f"{path} has mode {mode:04o}"


def _service_user_exists(user: str) -> bool:
    try:
        pwd.getpwnam(user)
    except KeyError:
        return False
    return True


def check_venv(paths: Sequence[Path], service_user: str = SERVICE_USER) -> Check:
    """The service runs the interpreter and the package as ``rtctl``, with /root and /home
    hidden (ProtectHome=yes): a venv built from a Python under /root or /home gives it
    'Permission denied'. ``paths``: the interpreter's real path and the package's
    directory. A fail once the service user exists (the unit is about to use it), a
    warning before (running by hand as this user works)."""
    problems = []
    for path in paths:
        real = Path(os.path.realpath(path))
        if real.as_posix().startswith(_HIDDEN_PREFIXES):
            problems.append(f"{real} is under /{real.parts[1]}, which the unit hides (ProtectHome)")
        blocked = _blocked_by(real)
        if blocked:
            problems.append(f"{blocked}: user {service_user} cannot reach {real}")
    if not problems:
        return Check("venv", "ok", f"{', '.join(str(p) for p in paths)}: readable by others")
    status: Status = "fail" if _service_user_exists(service_user) else "warn"
    return Check("venv", status, "; ".join(dict.fromkeys(problems)), _VENV_FIX)


# --- the rig ------------------------------------------------------------------------------


def check_comedi_module(board: str, sys_module: Path = Path("/sys/module")) -> Check:
    """comedi's core module: without it there is no /dev/comedi* and no /proc/comedi."""
    loaded = sorted(
        p.name for p in sys_module.glob("*") if p.name == "comedi" or p.name.startswith("adv_")
    )
    if "comedi" in loaded:
        return Check("comedi-module", "ok", f"loaded: {', '.join(loaded)}")
    return Check(
        "comedi-module", "fail", "the comedi kernel module is not loaded", _module_fix(board)
    )


def check_comedi_device(device: Path, board: str, group: str = "iocard") -> Check:
    """The configured device node: it must exist, be a character device, and be readable
    and writable by the service's group (iocard: the unit's SupplementaryGroups=)."""
    try:
        st = device.stat()
    except FileNotFoundError:
        return Check("comedi-device", "fail", f"no {device}", _module_fix(board))
    except OSError as exc:
        return Check("comedi-device", "fail", f"{device}: {exc.strerror}", "")
    if not stat.S_ISCHR(st.st_mode):
        return Check("comedi-device", "fail", f"{device} is not a character device", "")
    mode = stat.S_IMODE(st.st_mode)
    owner = f"group {_group_name(st.st_gid)} {mode:04o}"
    rule_fix = (
        "install -m 0644 systemd/99-rtctl-comedi.rules /etc/udev/rules.d/ && "
        "udevadm control --reload && udevadm trigger --subsystem-match=comedi"
    )
    if _group_name(st.st_gid) != group or mode & 0o060 != 0o060:
        return Check(
            "comedi-device",
            "fail",
            f"{device}: {owner}: the service (group {group}) cannot open it",
            rule_fix,
        )
    return Check("comedi-device", "ok", f"{device}: {owner}")


_PROC_LINE = re.compile(r"^\s*(\d+):\s+(\S+)\s+(\S+)\s+(\d+)\s*$")


def check_comedi_driver(device: Path, board: str, proc: Path = Path("/proc/comedi")) -> Check:
    """Which comedi driver and board are attached to the device's minor, from
    /proc/comedi ('minor: driver board subdevices'); the board must be the configured one."""
    match = re.fullmatch(r"comedi(\d+)", device.name)
    if match is None:
        return Check("comedi-driver", "skip", f"{device} is not a /dev/comediN node")
    minor = int(match.group(1))
    try:
        text = proc.read_text(encoding="ascii", errors="replace")
    except OSError:
        return Check(
            "comedi-driver", "fail", f"no {proc}: comedi is not loaded", _module_fix(board)
        )
    attached = {int(m[1]): (m[2], m[3]) for m in map(_PROC_LINE.match, text.splitlines()) if m}
    if minor not in attached:
        return Check(
            "comedi-driver", "fail", f"{proc} lists no board on minor {minor}", _module_fix(board)
        )
    driver, found = attached[minor]
    detail = f"comedi{minor}: driver {driver}, board {found}"
    if found != board:
        return Check(
            "comedi-driver",
            "fail",
            f"{detail}, but the configuration says {board}",
            f"set driver.rig.daq.board = {found!r}, or point driver.rig.daq.device at the {board}",
        )
    return Check("comedi-driver", "ok", detail)


def check_comedi_library(library: str) -> Check:
    """comedilib, which the rig backend calls through ctypes."""
    from drivers.comedi import DEFAULT_LIBRARY, load_library

    try:
        load_library(library)
    except DriverError as exc:
        return Check("libcomedi", "fail", str(exc), "apt-get install libcomedi0")
    return Check("libcomedi", "ok", f"{library or DEFAULT_LIBRARY} loads")


def _connect(host: str, port: int, timeout_s: float) -> str:
    """'' if a TCP connection to host:port opens within the timeout, else why not."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return ""
    except TimeoutError:
        return f"{host}:{port}: no answer in {timeout_s:g} s"
    except OSError as exc:
        return f"{host}:{port}: {exc.strerror or exc}"


def check_laser(laser: Any, daq_ai_channel: int, timeout_s: float = 1.0) -> Check:
    """The optoNCDT's path: its command and data ports over Ethernet, its serial device
    over RS422; on an analog input the DAQ checks cover it."""
    if laser.source == "analog":
        return Check("laser", "ok", f"analog, on AI channel {daq_ai_channel} of the DAQ")
    if laser.source == "rs422":
        dev = Path(laser.serial_device)
        if not dev.exists():
            return Check(
                "laser",
                "fail",
                f"rs422: no {dev}",
                "plug in the RS422 adapter or set driver.rig.laser.serial_device",
            )
        if not os.access(dev, os.R_OK | os.W_OK):
            return Check(
                "laser",
                "fail",
                f"rs422: no access to {dev}",
                f"add the user to group {_group_name(dev.stat().st_gid)}",
            )
        return Check("laser", "ok", f"rs422: {dev} at {laser.baud} Bd")
    ports = ([laser.command_port] if laser.configure else []) + [laser.data_port]
    errors = [e for e in (_connect(laser.host, port, timeout_s) for port in ports) if e]
    if errors:
        return Check(
            "laser",
            "fail",
            "ethernet: " + "; ".join(errors),
            f"check the sensor's power and cable, ping {laser.host}, and driver.rig.laser.host "
            "/ command_port / data_port (the sensor's web page shows them)",
        )
    return Check(
        "laser", "ok", f"ethernet: {laser.host} answers on port(s) {', '.join(map(str, ports))}"
    )


# --- putting it together ------------------------------------------------------------------


def load_for_doctor(path: Path | None) -> tuple[RtctlConfig | None, Check]:
    """The configuration as ``rtctl serve`` would load it, and the line about it: the
    backend and where it comes from, or the field a ConfigError names."""
    from rtctl.config import load_config
    from rtctl.driver.registry import backend_class

    where = str(path) if path is not None else "no --config: the built-in defaults"
    try:
        cfg = load_config(path)
        cls = backend_class(cfg.driver.backend)
    except ConfigError as exc:
        return None, Check(
            "config",
            "fail",
            f"{where}: invalid {exc.field}: {exc.reason}",
            f"correct {exc.field} in {where}",
        )
    except (OSError, RtctlError) as exc:
        return None, Check("config", "fail", f"{where}: {exc}", "")
    impl = f"{cls.__module__}:{cls.__qualname__}"
    return cfg, Check("config", "ok", f"{where}: backend {cfg.driver.backend} ({impl})")


def _rig_checks(cfg: RtctlConfig, laser_timeout_s: float) -> list[Check]:
    rig = cfg.driver.options("rig")
    device, board = Path(rig.daq.device), rig.daq.board
    return [
        check_comedi_module(board),
        check_comedi_device(device, board),
        check_comedi_driver(device, board),
        check_comedi_library(rig.daq.library),
        check_laser(rig.laser, rig.daq.ai_channel, laser_timeout_s),
    ]


_RIG_NAMES = ("comedi-module", "comedi-device", "comedi-driver", "libcomedi", "laser")


def run_checks(
    config: Path | None, venv_paths: Sequence[Path], laser_timeout_s: float = 1.0
) -> list[Check]:
    """Every check, in the order of the report: the configuration, the machine, the rig."""
    from rtctl.rt.realtime import RealtimeConfig

    cfg, config_line = load_for_doctor(config)
    rt = cfg.realtime if cfg is not None else RealtimeConfig()
    fifo = (
        check_sched_fifo(rt.priority)
        if rt.sched_fifo
        else Check("sched-fifo", "skip", "realtime.sched_fifo = false")
    )
    checks = [
        config_line,
        check_kernel(),
        check_rt_limits(rt.priority, rt.sched_fifo, rt.lock_memory),
        fifo,
        check_cpu_dma_latency(rt.cpu_dma_latency),
        check_runtime_directory(),
        check_venv(venv_paths),
    ]
    if cfg is None:
        return checks + [Check(n, "skip", "the configuration did not load") for n in _RIG_NAMES]
    if cfg.driver.backend != "rig":
        reason = f"backend {cfg.driver.backend} drives no DAQ or laser"
        return checks + [Check(n, "skip", reason) for n in _RIG_NAMES]
    return checks + _rig_checks(cfg, laser_timeout_s)
