"""``rtctl probe``: what the rig has, what is missing, and how fast its I/O is.

It lists the comedi devices with their subdevices and ranges, opens the configured rig
(the same checks as the daemon's start), measures the per-tick I/O time of the configured
instruction list in a compiled loop paced at the loop rate, and checks the laser: its
position readings, and on Ethernet the stream's rate, lost frames and value age. It drives
nothing but the safe value. Where something is absent it says what, and how to fix it.
"""

from __future__ import annotations

import glob
import re
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.comedi import ComediDevice, load_library
from drivers.ild_commands import IldCommandClient
from drivers.rig import RigDriver
from drivers.rig_kernels import I_AGE_NS
from rtctl.config import RtctlConfig
from rtctl.errors import DriverError, RtctlError
from rtctl.kernels.clock import now_ns, wait_until_ns
from rtctl.kernels.jit import driver_kernel
from rtctl.kernels.layout import DS_HELD, DS_OK

__all__ = ["Finding", "ProbeReport", "format_probe", "probe"]

_DEVICE_FILE = re.compile(r"/dev/comedi\d+$")


@dataclass
class Finding:
    """One check: what was looked at, whether it is there, and what to do if not."""

    what: str
    ok: bool
    detail: str
    hint: str = ""


@dataclass
class ProbeReport:
    findings: list[Finding] = field(default_factory=list)
    devices: dict[str, dict[str, Any]] = field(default_factory=dict)
    io: dict[str, float] = field(default_factory=dict)
    laser: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return all(f.ok for f in self.findings)

    def add(self, what: str, ok: bool, detail: str, hint: str = "") -> None:
        self.findings.append(Finding(what, ok, detail, hint))

    def as_dict(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "findings": [vars(f) for f in self.findings],
            "devices": self.devices,
            "io": self.io,
            "laser": self.laser,
        }


@driver_kernel
def _measure(
    read: Any,
    write: Any,
    fs: np.ndarray,
    is_: np.ndarray,
    period_ns: int,
    phase_ns: int,
    io_ns: np.ndarray,
    y_m: np.ndarray,
    status: np.ndarray,
    age_ns: np.ndarray,
) -> None:
    """The tick's I/O (read, then write of the safe 0 V) at the loop's rate, each tick at
    ``phase_ns`` of the period as the loop would be (-1: anywhere)."""
    t_next = now_ns()
    if phase_ns >= 0:
        t_next += (phase_ns - t_next) % period_ns
    for k in range(io_ns.size):
        t_next += period_ns
        wait_until_ns(t_next, 20000)
        t0 = now_ns()
        y, st, _ = read(fs, is_, k)
        st_w = write(fs, is_, k, 0.0)
        io_ns[k] = now_ns() - t0
        y_m[k] = y
        status[k] = st if st != 0 else 16 * st_w
        age_ns[k] = is_[I_AGE_NS]


def _devices(report: ProbeReport, cfg: RtctlConfig) -> None:
    daq = cfg.driver.options("rig").daq
    try:
        lib = load_library(daq.library)
    except DriverError as exc:
        report.add("comedilib", False, str(exc), exc.hint)
        return
    report.add("comedilib", True, daq.library or "libcomedi.so.0")
    paths = sorted(p for p in glob.glob("/dev/comedi*") if _DEVICE_FILE.match(p))
    if daq.device not in paths:
        paths.append(daq.device)
    for path in paths:
        try:
            with ComediDevice(lib, path) as dev:
                board, driver = dev.board_name, dev.driver_name
                report.devices[path] = {
                    "board": board,
                    "driver": driver,
                    "subdevices": dev.describe(),
                }
            report.add(f"device {path}", True, f"{board} ({driver})")
        except DriverError as exc:
            report.add(f"device {path}", False, str(exc), exc.hint)


def _percentiles(values: np.ndarray, scale: float) -> dict[str, float]:
    if values.size == 0:
        return {}
    p50, p99 = np.percentile(values, [50, 99])
    return {"p50": p50 * scale, "p99": p99 * scale, "max": float(values.max()) * scale}


def _tick_io(report: ProbeReport, cfg: RtctlConfig, ticks: int) -> None:
    try:
        driver = RigDriver(cfg)
        driver.open()
    except RtctlError as exc:
        report.add("rig", False, str(exc), getattr(exc, "hint", ""))
        return
    try:
        report.add("rig", True, driver.describe().description)
        read, write = driver.kernels()
        io_ns = np.zeros(ticks, dtype=np.int64)
        y_m = np.zeros(ticks)
        status = np.zeros(ticks, dtype=np.int64)
        age_ns = np.zeros(ticks, dtype=np.int64)
        period_ns = round(1e9 / cfg.loop.rate_hz)
        # As the engine does: compile on dry copies, then arm (a stream reconnects there,
        # so the seconds of compiling leave no backlog), then measure.
        one = np.zeros(1, dtype=np.int64)
        dry = driver.compile_state()
        _measure(read, write, *dry, period_ns, -1, one, np.zeros(1), one, one)
        driver.arm()  # a hardware-timed card starts its pacer here
        phase = driver.sample_phase_ns(period_ns)
        frames0 = driver.stream_state().copy()
        t0 = time.monotonic()
        fs, is_ = driver.fstate, driver.istate
        _measure(read, write, fs, is_, period_ns, -1 if phase is None else phase, io_ns, y_m,
                 status, age_ns)  # fmt: skip
        elapsed_s = time.monotonic() - t0
        good = (status == DS_OK) | (status == DS_HELD)  # a held value is a usable read
        report.io = {
            "ticks": ticks,
            **{f"io_{k}_us": v for k, v in _percentiles(io_ns, 1e-3).items()},
        }
        report.io.update(driver.io_stats())
        report.laser["source"] = cfg.driver.options("rig").laser.source
        if driver.acquisition:
            report.add("acquisition", True, _acquisition_detail(driver))
        report.laser["good_reads"] = int(good.sum())
        if good.any():
            report.laser["position_mean_um"] = float(y_m[good].mean() * 1e6)
            report.laser["position_std_um"] = float(y_m[good].std() * 1e6)
        report.add(
            "tick I/O",
            bool(good.all()),
            f"{int(good.sum())}/{ticks} reads good, I/O p50 {report.io.get('io_p50_us', 0):.1f}"
            f" us, p99 {report.io.get('io_p99_us', 0):.1f} us",
            "" if good.all() else "see the laser's findings: error values or out of range",
        )
        if cfg.driver.options("rig").laser.source == "ethernet":
            _stream_figures(report, driver, frames0, elapsed_s, age_ns[good])
        driver.safe()
    finally:
        driver.close()


def _acquisition_detail(driver: RigDriver) -> str:
    io = driver.io_stats()
    if driver.acquisition != "hardware":
        return "software-timed: one AI instruction per tick, sampled when the tick runs"
    return (
        f"hardware-timed: the card's pacer, a scan a period; {io['scans']:.0f} scans read, "
        f"{io['scans_skipped']:.0f} skipped, {io['scan_underruns']:.0f} underruns, "
        f"{io['buffer_overruns']:.0f} overruns"
    )


def _stream_figures(
    report: ProbeReport, driver: RigDriver, before: np.ndarray, elapsed_s: float, age_ns: np.ndarray
) -> None:
    from drivers.ild_stream import PS_FRAMES, PS_LOST

    ps = driver.stream_state()
    frames = int(ps[PS_FRAMES] - before[PS_FRAMES])
    lost = int(ps[PS_LOST] - before[PS_LOST])
    rate_hz = frames / elapsed_s if elapsed_s > 0 else 0.0
    want_hz = 1e3 * driver._laser.measrate_khz
    report.laser.update(
        {"frames": frames, "lost": lost, "rate_hz": rate_hz, "want_rate_hz": want_hz}
    )
    report.laser.update({f"age_{k}_us": v for k, v in _percentiles(age_ns, 1e-3).items()})
    stats = driver.io_stats()
    report.laser["latency_mean_us"] = stats.get("latency_mean_us", 0.0)
    report.laser["latency_max_us"] = stats.get("latency_max_us", 0.0)
    ok = lost == 0 and abs(rate_hz - want_hz) < 0.1 * want_hz
    report.add(
        "laser stream",
        ok,
        f"{rate_hz:.0f} frames/s (MEASRATE {want_hz:.0f}), {lost} lost, value age p50 "
        f"{report.laser.get('age_p50_us', 0):.0f} us, latency (arrival - measuring instant, "
        f"the configured sensor latency included) mean {report.laser['latency_mean_us']:.0f}"
        f" us, max {report.laser['latency_max_us']:.0f} us",
        "" if ok else "check MEASRATE, the network (a direct cable), and the data port",
    )


def _laser_info(report: ProbeReport, cfg: RtctlConfig) -> None:
    laser = cfg.driver.options("rig").laser
    try:
        with IldCommandClient(laser.host, laser.command_port, laser.connect_timeout_s) as c:
            report.laser["info"] = c.get_info()
        report.add("laser commands", True, f"{laser.host}:{laser.command_port} answers GETINFO")
    except RtctlError as exc:
        report.add("laser commands", False, str(exc), getattr(exc, "hint", ""))


def probe(cfg: RtctlConfig, ticks: int = 2000) -> ProbeReport:
    """Run every check on the rig ``cfg`` describes (its backend need not be "rig")."""
    report = ProbeReport()
    _devices(report, cfg)
    if cfg.driver.options("rig").laser.source == "ethernet":
        _laser_info(report, cfg)
    if report.ok:
        _tick_io(report, cfg, ticks)
    return report


def format_probe(report: ProbeReport) -> str:
    lines = []
    for f in report.findings:
        lines.append(f"{'ok  ' if f.ok else 'FAIL'} {f.what}: {f.detail}")
        if f.hint and not f.ok:
            lines.append(f"     -> {f.hint}")
    for path, dev in report.devices.items():
        lines.append(f"{path}: {dev['board']} ({dev['driver']})")
        for s in dev["subdevices"]:
            ranges = ", ".join(s.get("ranges", []))
            extra = f" maxdata {s['maxdata']}, ranges {ranges}" if "maxdata" in s else ""
            lines.append(f"  subdevice {s['subdevice']}: {s['type']} x{s['channels']}{extra}")
    if report.io:
        lines.append("tick I/O: " + ", ".join(f"{k} {v:.4g}" for k, v in report.io.items()))
    if report.laser:
        laser = {k: v for k, v in report.laser.items() if k != "info"}
        lines.append("laser: " + ", ".join(f"{k} {v}" for k, v in laser.items()))
        for k, v in report.laser.get("info", {}).items():
            lines.append(f"  {k}: {v}")
    return "\n".join(lines)
