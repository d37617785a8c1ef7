"""The ``rig`` backend: PCI-1710/1716 output to the amplifier, optoNCDT 2300 position.

Composition: the DAQ card through comedilib (:mod:`drivers.comedi`) drives the amplifier
(``[amplifier]``: the driver writes u / gain, plus the bias a unipolar DAC needs); the
laser's distance comes either on a DAQ analog input (its controller box's analog output,
scaled over the measuring range) or on its Ethernet stream (:mod:`drivers.ild_stream`).
The compiled loop runs on it unchanged (:mod:`drivers.rig_kernels`).

``open`` checks everything before driving anything: library, device file, permission,
board name, subdevices, channels, ranges; then it puts the output at the safe value (the
DAC holds 0 V from the card's attach until then: with a bias circuit that is -bias at the
amplifier's input, so power the amplifier after the daemon is up); then it connects the
laser and waits for its first value. Any failure closes what was opened and raises a
DriverError saying what is missing and how to fix it.

Hardware-timed acquisition (``[driver.rig.daq] acquisition``, the analog laser): open
checks that the AI takes the command (SDF_CMD_READ: the card has its IRQ; the pacer can
make the loop's period); arm starts it (the engine compiles for tens of seconds between
open and arm: a command started at open would pile those seconds up in its buffer), maps
its buffer and measures scan 0's time by polling the buffer for a few ms (the pacer's
first edge comes one period after the comedi_command call, but the call's own duration
blurs that); :meth:`RigDriver.sample_phase_ns` then puts each slot's start
``scan_margin_us`` after its scan. The estimate errs late by the scan's delivery and one
poll, a constant that shifts every sample time alike; the spacing of the samples is the
pacer's, exact. close cancels the command and unmaps the buffer.
"""

from __future__ import annotations

import contextlib
import mmap
import socket
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from drivers.comedi import (
    AREF,
    BYTES_PER_SAMPLE,
    SDF_CMD_READ,
    SUBD_AI,
    SUBD_AO,
    ComediDevice,
    InsnList,
    RangeInfo,
    TimedCommand,
    buffer_kernels,
    cr_pack,
    insnlist_kernels,
    load_library,
    timed_ai_command,
)
from drivers.ild_commands import IldCommandClient
from drivers.ild_rs422 import (
    RS_BYTES,
    RS_SIZE,
    RS_VALUES,
    Rs422Port,
    rs422_poll,
    rs422_reset,
    rs422_state,
)
from drivers.ild_stream import (
    PS_FRAMES,
    PS_LAST_COUNTER,
    PS_LOST,
    PS_REPEATED,
    PS_RESYNCS,
    PS_SIZE,
    FrameLayout,
    enable_receive_stamps,
    parse_state,
    stream_poll,
)
from drivers.rig_config import RigDriverConfig, actuator_range_v, check_rig_config
from drivers.rig_kernels import (
    F_AI_MAXDATA,
    F_AI_MIN,
    F_AI_SPAN,
    F_AO_MAXDATA,
    F_AO_OFFSET,
    F_AO_SCALE,
    F_LASER_M_PER_V,
    F_LASER_V0,
    F_RANGE_M,
    F_RANGE_MM,
    F_SIGN,
    F_SIZE,
    F_U_MAX,
    F_U_MIN,
    F_ZERO_M,
    I_AGE_COUNT,
    I_AGE_MAX_NS,
    I_AGE_NS,
    I_AGE_SUM_NS,
    I_AI_DATA,
    I_AI_N,
    I_AI_SUB,
    I_AO_DATA,
    I_BACKLOG,
    I_BUF_ERRNO,
    I_BUF_OFF,
    I_BUF_WORDS,
    I_CALLS,
    I_DEV,
    I_DRY,
    I_ERROR_VALUES,
    I_ETHERNET,
    I_FD,
    I_HEADER,
    I_HELD,
    I_HW,
    I_IO_ERRORS,
    I_IO_NS_MAX,
    I_IO_NS_SUM,
    I_LAST_ERRNO,
    I_LAT_COUNT,
    I_LAT_MAX_NS,
    I_LAT_NS,
    I_LAT_SUM_NS,
    I_LATENCY_NS,
    I_LOG_LEN,
    I_LOG_OFF,
    I_MARGIN_NS,
    I_MAX_AGE_NS,
    I_NEXT_SCAN,
    I_OUT_OF_RANGE,
    I_OVERRUNS,
    I_PENDING,
    I_PERIOD_NS,
    I_PS_LEN,
    I_PS_OFF,
    I_READ_LIST,
    I_READ_N,
    I_REPEATED,
    I_RING_ADDR,
    I_RING_BYTES,
    I_RING_OFF,
    I_RS422,
    I_SAMPLE_NS,
    I_SCAN_BYTES,
    I_SCAN_MID_NS,
    I_SCAN_OFFSET,
    I_SCANS,
    I_SINGLE,
    I_SKIPPED,
    I_STALE,
    I_STARTED,
    I_T0_NS,
    I_UNDERRUNS,
    I_WAIT_NS,
    I_WRITE_LIST,
    dac_code,
    rig_kernels,
    scan_clock_kernel,
)
from rtctl.config import RtctlConfig
from rtctl.driver.base import Driver, DriverInfo
from rtctl.driver.registry import register_backend
from rtctl.errors import DriverError

__all__ = ["RigDriver"]

_STREAM_BUFFER_BYTES = 16384
_LOG_ROWS = 0  # the tick keeps no per-frame log
_STREAM_HEALTH = {
    "frames": PS_FRAMES,
    "lost": PS_LOST,
    "resyncs": PS_RESYNCS,
    "repeated": PS_REPEATED,
}


@register_backend
class RigDriver(Driver):
    """The paper's rig: Advantech DAQ + amplifier + optoNCDT 2300."""

    backend = "rig"
    read_position = None  # per comedi library: see kernels()
    write_voltage = None
    config_type = RigDriverConfig

    @classmethod
    def check_config(cls, cfg: Any) -> None:
        check_rig_config(cfg)

    def __init__(self, cfg: RtctlConfig) -> None:
        super().__init__()
        if cfg.driver.backend != "rig":  # checked at load otherwise (rtctl run --driver rig)
            check_rig_config(cfg)
        self._cfg = cfg
        rig: RigDriverConfig = cfg.driver.options("rig")
        self._daq = rig.daq
        self._laser = rig.laser
        self._dev: ComediDevice | None = None
        self._lists: list[InsnList] = []
        self._sock: socket.socket | None = None
        self._ao: tuple[int, int, int] = (0, 0, 0)  # subdevice, channel, range index
        self._ai_desc = ""
        self._kernels: tuple[Any, Any] | None = None
        self._output_only = False
        self._serial: Rs422Port | None = None
        # hardware-timed acquisition: "hardware", "software" (analog laser), "" (none)
        self.acquisition = ""
        self._command: TimedCommand | None = None
        self._ring: mmap.mmap | None = None
        self._ring_view: np.ndarray | None = None

    @classmethod
    def from_config(cls, cfg: RtctlConfig, *_: Any, **__: Any) -> RigDriver:
        return cls(cfg)

    # -- the compiled face -----------------------------------------------------------
    def kernels(self) -> tuple[Any, Any]:
        if self._kernels is None:
            lib = load_library(self._daq.library)
            self._kernels = rig_kernels(*insnlist_kernels(lib), *buffer_kernels(lib))
        return self._kernels

    def compile_state(self) -> tuple[np.ndarray, np.ndarray]:
        fs, is_ = self.fstate.copy(), self.istate.copy()
        is_[I_DRY] = 1
        return fs, is_

    # -- lifecycle ---------------------------------------------------------------------
    def open(self) -> None:
        self._open(with_laser=True)

    def open_output(self) -> None:
        """The card only, output safe at once: what ``rtctl safe-off --direct`` needs."""
        self._open(with_laser=False)

    def _open(self, with_laser: bool) -> None:
        if self._opened:
            return
        lib = load_library(self._daq.library)
        self.kernels()
        self._dev = ComediDevice(lib, self._daq.device)
        try:
            self._check_board(self._dev)
            fs, is_ = self._daq_state(self._dev)
            self.fstate, self.istate = fs, is_
            self._opened = True
            self.safe()
            if with_laser and self._laser.source == "ethernet":
                self._open_stream()
            elif with_laser and self._laser.source == "rs422":
                self._open_serial()
            self._output_only = not with_laser
            if self._output_only:
                self.istate[I_DRY] = 1  # no position source: the tick must never run
        except BaseException:
            self.close()
            raise

    def arm(self) -> None:
        """Allow the loop to drive; on Ethernet, first connect the stream anew (the engine
        compiles between open and arm: seconds of frames would wait in the old socket),
        so the loop starts on fresh values, not on a backlog."""
        if self._output_only:
            raise DriverError(self.backend, "opened with open_output(): the output only")
        if self._opened:
            # The output at its safe value once more, from here: the first call after the
            # compile's gap does that gap's work here, not in the loop's first tick (the
            # emulated card integrates its beam over the gap, ms under its lock, which
            # also held up the laser emulator's snapshots of it: stale frames, a trip).
            self.safe()
        if self.acquisition == "hardware" and self._opened:
            self._start_command()
        if self._laser.source == "ethernet" and self._opened:
            self._connect_stream()
        elif self._laser.source == "rs422" and self._serial is not None:
            self._drain_serial()
        super().arm()

    def _check_board(self, dev: ComediDevice) -> None:
        if dev.board_name != self._daq.board:
            raise DriverError(
                self.backend,
                f"{dev.path} is a {dev.board_name or 'unknown board'} (driver "
                f"{dev.driver_name}), the configuration says {self._daq.board}",
                "set driver.rig.daq.board, or driver.rig.daq.device to the right card",
            )

    def _subdevice(self, dev: ComediDevice, kind: int, chan: int, what: str) -> int:
        sub = dev.find_subdevice(kind)
        if sub is None:
            raise DriverError(self.backend, f"{dev.path} has no {what} subdevice")
        n = dev.n_channels(sub)
        if not 0 <= chan < n:
            raise DriverError(
                self.backend, f"{dev.path} {what} has {n} channels, channel {chan} asked"
            )
        return sub

    def _daq_state(self, dev: ComediDevice) -> tuple[np.ndarray, np.ndarray]:
        daq, laser, cfg = self._daq, self._laser, self._cfg
        ao_sub = self._subdevice(dev, SUBD_AO, daq.ao_channel, "analog output")
        dev.lock(ao_sub)  # one driver of the output at a time
        ao_rng = dev.find_range(ao_sub, daq.ao_channel, tuple(daq.ao_range_v))  # type: ignore[arg-type]
        ao_max = dev.maxdata(ao_sub, daq.ao_channel)
        self._ao = (ao_sub, daq.ao_channel, ao_rng.index)
        fs = np.zeros(F_SIZE)
        codes_per_v = ao_max / (ao_rng.max_v - ao_rng.min_v)
        fs[F_AO_SCALE] = codes_per_v / cfg.amplifier.gain_v_per_v
        fs[F_AO_OFFSET] = (daq.ao_bias_v - ao_rng.min_v) * codes_per_v
        fs[F_AO_MAXDATA] = ao_max
        fs[F_U_MIN] = cfg.limits.voltage_min_v
        fs[F_U_MAX] = cfg.limits.voltage_max_v
        fs[F_LASER_V0] = laser.analog_v_min
        fs[F_RANGE_M] = laser.measuring_range_mm * 1e-3
        fs[F_LASER_M_PER_V] = fs[F_RANGE_M] / (laser.analog_v_max - laser.analog_v_min)
        fs[F_ZERO_M] = laser.zero_mm * 1e-3
        fs[F_SIGN] = laser.sign
        fs[F_RANGE_MM] = laser.measuring_range_mm
        is_ = np.zeros(I_HEADER + self._stream_words(), dtype=np.int64)
        is_[I_DEV] = dev.handle
        is_[I_SINGLE] = 1 if daq.io == "single" else 0
        is_[I_MAX_AGE_NS] = round(laser.max_age_us * 1e3)
        is_[I_LATENCY_NS] = round(laser.latency_us * 1e3)
        is_[I_SAMPLE_NS] = -1
        main = InsnList()
        self._lists = [main]
        ao_spec = cr_pack(daq.ao_channel, ao_rng.index, AREF["ground"])
        if daq.io == "single":
            is_[I_AO_DATA] = main.add_write(ao_sub, ao_spec)
        else:
            write = InsnList()
            self._lists.append(write)
            is_[I_AO_DATA] = write.add_write(ao_sub, ao_spec)
            is_[I_WRITE_LIST] = write.address
        if laser.source == "analog":
            ai = self._analog_input(dev, fs)
            is_[I_AI_N] = daq.ai_samples
            self.acquisition = self._acquisition_mode(dev, ai[0])
            if self.acquisition == "hardware":
                self._command = self._check_command(dev, ai[0], ai[1])
                is_[I_AI_SUB] = ai[0]
                # compiled now, not in arm with the pacer running (idle: returns at once)
                scan_clock_kernel(buffer_kernels(load_library(daq.library))[0])(
                    dev.handle, ai[0], BYTES_PER_SAMPLE, self._command.period_ns, 0
                )
            else:
                is_[I_AI_DATA] = main.add_read(ai[0], ai[1], daq.ai_samples)
        elif laser.source == "ethernet":
            is_[I_ETHERNET] = 1
        else:
            is_[I_RS422] = 1
        if main.n_insns:
            is_[I_READ_LIST] = main.address
            is_[I_READ_N] = main.n_insns
        return fs, is_

    def _analog_input(self, dev: ComediDevice, fs: np.ndarray) -> tuple[int, int]:
        daq = self._daq
        sub = self._subdevice(dev, SUBD_AI, daq.ai_channel, "analog input")
        rng: RangeInfo = dev.find_range(sub, daq.ai_channel, tuple(daq.ai_range_v))  # type: ignore[arg-type]
        fs[F_AI_MIN] = rng.min_v
        fs[F_AI_SPAN] = rng.max_v - rng.min_v
        fs[F_AI_MAXDATA] = dev.maxdata(sub, daq.ai_channel)
        self._ai_desc = f"AI{daq.ai_channel} {rng.min_v:g}..{rng.max_v:g} V {daq.ai_aref}"
        return sub, cr_pack(daq.ai_channel, rng.index, AREF[daq.ai_aref])

    # -- hardware-timed acquisition ----------------------------------------------------
    def _acquisition_mode(self, dev: ComediDevice, ai_sub: int) -> str:
        want = self._daq.acquisition
        has_cmd = bool(dev.subdevice_flags(ai_sub) & SDF_CMD_READ)
        if want == "hardware" and not has_cmd:
            raise DriverError(
                self.backend,
                f'driver.rig.daq.acquisition = "hardware": {dev.path}\'s analog input '
                f"(subdevice {ai_sub}) takes no comedi commands: the card has no IRQ (or its "
                "driver no command support)",
                "give the card its interrupt (BIOS/PCI slot; dmesg | grep comedi shows the "
                'IRQ at attach), or set driver.rig.daq.acquisition = "software" (or '
                '"auto")',
            )
        return "hardware" if want == "hardware" or (want == "auto" and has_cmd) else "software"

    def _check_command(self, dev: ComediDevice, sub: int, spec: int) -> TimedCommand:
        """The command the loop's rate needs, checked (not started) against the card."""
        n = self._daq.ai_samples
        period_ns = round(1e9 / self._cfg.loop.rate_hz)
        command = timed_ai_command(sub, [spec] * n, period_ns)
        stage = dev.command_test(command.cmd)
        if stage != 0:
            stage = dev.command_test(command.cmd)  # corrected once: now as the card takes it
        if stage != 0 or command.period_ns != period_ns:
            raise DriverError(
                self.backend,
                f"the card's pacer cannot convert {n} sample(s) every {period_ns} ns "
                f"(comedi_command_test proposes {int(command.cmd.convert_arg)} ns a "
                f"conversion, stage {stage})",
                "choose loop.rate_hz so that the period / driver.rig.daq.ai_samples is a "
                "multiple of 100 ns and at least the board's conversion time, or set "
                'driver.rig.daq.acquisition = "software"',
            )
        return command

    def _start_command(self) -> None:
        """Start the pacer (again, if a previous arm started it), map its buffer and put
        the scan clock's estimate where the tick finds it."""
        dev, command, is_ = self._dev, self._command, self.istate
        assert dev is not None and command is not None
        sub = int(command.cmd.subdev)
        self._stop_command()
        dev.command(command.cmd)
        self._ring = dev.mmap_buffer(sub)
        self._ring_view = np.frombuffer(self._ring, dtype=np.uint8)
        n = command.n_channels
        is_[I_RING_BYTES] = len(self._ring_view)
        is_[I_RING_OFF] = dev.buffer_offset(sub)
        is_[I_SCAN_BYTES] = BYTES_PER_SAMPLE * n
        is_[I_NEXT_SCAN] = 0
        is_[I_PERIOD_NS] = command.period_ns
        convert_ns = int(command.cmd.convert_arg)
        done_ns = self._scan_clock(dev, sub, command.period_ns, BYTES_PER_SAMPLE * n)
        is_[I_T0_NS] = done_ns - (n - 1) * convert_ns  # its first conversion
        is_[I_SCAN_MID_NS] = (n - 1) * convert_ns // 2
        is_[I_WAIT_NS] = round(self._daq.scan_wait_us * 1e3)
        is_[I_MARGIN_NS] = round(self._daq.scan_margin_us * 1e3)
        is_[I_STARTED] = 0
        is_[I_SCAN_OFFSET] = 0
        is_[I_RING_ADDR] = self._ring_view.ctypes.data
        is_[I_HW] = 1

    def _scan_clock(self, dev: ComediDevice, sub: int, period_ns: int, scan_bytes: int) -> int:
        """Scan 0's arrival in the buffer, measured: a compiled loop polls the buffer for
        a few ms and averages the arrivals it brackets (drivers.rig_kernels.
        scan_clock_kernel; within a fraction of a microsecond on the emulator). It errs
        late by the delivery (the interrupt: ~us on the card, 0 emulated), a constant
        that shifts every sample time alike; the pacer's spacing is exact. (The time of
        the comedi_command call says less: the call's own work, e.g. the emulator
        integrating the compile's gap, lies between its entry and the pacer's start.)"""
        lib = load_library(self._daq.library)
        clock = scan_clock_kernel(buffer_kernels(lib)[0])
        t_ns, n = clock(dev.handle, sub, scan_bytes, period_ns, 3_000_000)
        if n == 0:
            raise DriverError(
                self.backend,
                f"{dev.path}: the AI command converts nothing (no scan in 0.1 s)",
                "check the card's pacer and IRQ (dmesg), or set "
                'driver.rig.daq.acquisition = "software"',
            )
        return int(t_ns)

    def _stop_command(self) -> None:
        is_ = self.istate
        if is_.size > I_HW:
            is_[I_HW] = 0
            is_[I_RING_ADDR] = 0
        if self._dev is not None and self._command is not None and self._ring is not None:
            with contextlib.suppress(DriverError):
                self._dev.cancel(int(self._command.cmd.subdev))
        self._ring_view = None
        if self._ring is not None:
            self._ring.close()
            self._ring = None

    def sample_phase_ns(self, period_ns: int) -> int | None:
        """Hardware-timed: slots start ``scan_margin_us`` after each scan's conversion."""
        if self.acquisition != "hardware" or self.istate[I_HW] == 0:
            return None
        start = int(self.istate[I_T0_NS]) + int(self.istate[I_SCAN_MID_NS])
        return (start + round(self._daq.scan_margin_us * 1e3)) % period_ns

    # -- the Ethernet stream -----------------------------------------------------------
    def _stream_words(self) -> int:
        if self._laser.source == "analog":
            return 0
        return max(PS_SIZE, RS_SIZE) + _STREAM_BUFFER_BYTES // 8 + _LOG_ROWS

    def _place_parser(self, state: np.ndarray, fd: int) -> None:
        """Put a fresh parse state, its buffer and fd where the tick finds them."""
        is_ = self.istate
        n = len(state)
        is_[I_PS_OFF], is_[I_PS_LEN] = I_HEADER, n
        is_[I_BUF_OFF], is_[I_BUF_WORDS] = I_HEADER + n, _STREAM_BUFFER_BYTES // 8
        is_[I_LOG_OFF], is_[I_LOG_LEN] = I_HEADER + n + _STREAM_BUFFER_BYTES // 8, 0
        is_[I_HEADER : I_HEADER + n] = state
        is_[I_FD] = fd

    # -- RS422 -------------------------------------------------------------------------
    def _open_serial(self) -> None:
        laser = self._laser
        self._close_serial()
        self._serial = Rs422Port(laser.serial_device, laser.baud, 1e3 * laser.measrate_khz)
        state = rs422_state(1e3 * laser.measrate_khz, _STREAM_BUFFER_BYTES)
        self._place_parser(state, self._serial.fileno())
        rs, buf, _ = self._stream_views()
        fd = int(self.istate[I_FD])

        def arrived() -> bool:
            rs422_poll(fd, buf, rs, -1)
            return bool(rs[RS_VALUES] > 0)

        self._wait_for(
            arrived,
            f"the laser sends nothing on {laser.serial_device}",
            "check the RS422 wiring, the sensor's output (OUTPUT RS422) and that its baud "
            f"rate is {laser.baud} (driver.rig.laser.baud)",
        )

    def _drain_serial(self, limit_s: float = 2.0) -> None:
        """Read what queued up while the engine compiled, then start counting afresh."""
        rs, buf, _ = self._stream_views()
        fd = int(self.istate[I_FD])
        deadline = time.monotonic() + limit_s
        while time.monotonic() < deadline:
            before = int(rs[RS_BYTES])
            rs422_poll(fd, buf, rs, -1)
            if rs[RS_BYTES] == before:
                break
        rs422_reset(rs)

    def _close_serial(self) -> None:
        if self._serial is not None:
            self._serial.close()
            self._serial = None

    def _layout(self) -> FrameLayout:
        return FrameLayout.parse(self._laser.stream_fields)

    def _open_stream(self) -> None:
        """Configure the sensor, then check that its stream runs (first value within the
        timeout). The connection is made again at arm: a stream left unread while the
        engine compiles would pile up seconds of frames in the socket."""
        laser = self._laser
        if laser.configure:
            with IldCommandClient(laser.host, laser.command_port, laser.connect_timeout_s) as c:
                c.configure_stream(self._layout(), laser.measrate_khz)
        self._connect_stream()

    def _connect_stream(self) -> None:
        laser = self._laser
        where = f"{laser.host}:{laser.data_port}"
        self._close_stream()
        try:
            sock = socket.create_connection(
                (laser.host, laser.data_port), timeout=laser.connect_timeout_s
            )
        except OSError as exc:
            raise DriverError(
                self.backend,
                f"cannot connect to the laser's stream at {where}: {exc}",
                "check the cable, the sensor's IP address (driver.rig.laser.host) and that "
                "its output is set to Ethernet",
            ) from None
        self._sock = sock
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        enable_receive_stamps(sock)  # frames dated at arrival, not at the tick's read
        sock.setblocking(False)
        ps = parse_state(self._layout(), 1e3 * laser.measrate_khz, _STREAM_BUFFER_BYTES)
        self._place_parser(ps, sock.fileno())  # fresh counters for this connection
        self._wait_first_value(where)

    def _close_stream(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
            self._sock = None

    def _stream_views(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        is_ = self.istate
        ps = is_[is_[I_PS_OFF] : is_[I_PS_OFF] + is_[I_PS_LEN]]
        buf = is_[is_[I_BUF_OFF] : is_[I_BUF_OFF] + is_[I_BUF_WORDS]].view(np.uint8)
        return ps, buf, is_[is_[I_LOG_OFF] : is_[I_LOG_OFF] + is_[I_LOG_LEN]]

    def _wait_first_value(self, where: str) -> None:
        ps, buf, log = self._stream_views()
        fd = int(self.istate[I_FD])

        def arrived() -> bool:
            stream_poll(fd, buf, ps, -1, log)
            return bool(ps[PS_LAST_COUNTER] >= 0)

        self._wait_for(
            arrived,
            f"the laser at {where} sends no measurements",
            "check its output (OUTPUT ETHERNET) and the data port (driver.rig.laser.data_port)",
        )

    def _wait_for(self, arrived: Callable[[], bool], message: str, hint: str) -> None:
        """Poll the sensor until its first value came, or fail after connect_timeout_s."""
        deadline = time.monotonic() + self._laser.connect_timeout_s
        while not arrived():
            if time.monotonic() > deadline:
                raise DriverError(self.backend, message, hint)
            time.sleep(0.0005)

    # -- Python face -------------------------------------------------------------------
    def describe(self) -> DriverInfo:
        daq, laser = self._daq, self._laser
        lo, hi = actuator_range_v(self._cfg)
        half = laser.measuring_range_mm * 1e-3 / 2
        if laser.source == "analog":
            where = self._ai_desc or f"AI{daq.ai_channel}"
        elif laser.source == "ethernet":
            where = f"Ethernet {laser.host}:{laser.data_port}"
        else:
            where = f"RS422 {laser.serial_device} at {laser.baud} baud"
        if laser.source == "analog":  # the mode is known once the card is open
            mode = self.acquisition or f"{daq.acquisition} (decided at open)"
            where += f", {mode}-timed acquisition"
        return DriverInfo(
            backend=self.backend,
            description=f"{daq.board} on {daq.device} ({daq.io} I/O), optoNCDT 2300 via {where}",
            position_range_m=(-half, half),
            voltage_range_v=(lo, hi),
            safe_voltage_v=0.0,
            channels={"voltage": f"AO{daq.ao_channel} {daq.device}", "position": where},
        )

    def safe(self) -> None:
        """Write the safe value (0 V at the actuator) now, from Python."""
        if not self._opened or self._dev is None:
            raise DriverError(self.backend, "driver is not open", "call open() first")
        # The kernel's Python body: compiling it on a first call would hold the open
        # card's previous output (a 1710's power-up 0 V: -5 V at the amplifier through
        # its 5 V bias) for the seconds of the compile.
        code = int(dac_code.py_func(self.fstate, 0.0))
        self.istate[I_PENDING] = code
        sub, chan, rng = self._ao
        self._dev.data_write(sub, chan, rng, AREF["ground"], code)

    def close(self) -> None:
        if self.istate.size > I_DRY:
            self.istate[I_DRY] = 1  # a stale call of the kernels touches nothing
        self._close_stream()
        self._close_serial()
        self._stop_command()
        if self._dev is not None:
            self._dev.close()
            self._dev = None
        self._opened = False
        self._armed = False

    def io_stats(self) -> dict[str, float]:
        """The tick's I/O counters (live; each value whole, the set not a snapshot)."""
        is_ = self.istate
        if is_.size < I_HEADER:
            return {}
        calls = int(is_[I_CALLS])
        ages = int(is_[I_AGE_COUNT])
        return {
            "insnlist_calls": calls,
            "io_errors": int(is_[I_IO_ERRORS]),
            "last_errno": int(is_[I_LAST_ERRNO]),
            "io_max_us": is_[I_IO_NS_MAX] / 1e3,
            "io_mean_us": is_[I_IO_NS_SUM] / 1e3 / calls if calls else 0.0,
            "stale_reads": int(is_[I_STALE]),
            "error_values": int(is_[I_ERROR_VALUES]),
            "out_of_range": int(is_[I_OUT_OF_RANGE]),
            "value_age_us": is_[I_AGE_NS] / 1e3,
            "value_age_mean_us": is_[I_AGE_SUM_NS] / 1e3 / ages if ages else 0.0,
            "value_age_max_us": is_[I_AGE_MAX_NS] / 1e3,
            "repeated_reads": int(is_[I_REPEATED]),
            "last_sample_ns": int(is_[I_SAMPLE_NS]),
            **self._timing_stats(),
        }

    def _timing_stats(self) -> dict[str, float]:
        is_ = self.istate
        if self.acquisition == "hardware":
            return {
                "hardware_timed": 1,
                "scans": int(is_[I_SCANS]),
                "scans_skipped": int(is_[I_SKIPPED]),
                "scan_underruns": int(is_[I_UNDERRUNS]),
                "scans_held": int(is_[I_HELD]),
                "buffer_overruns": int(is_[I_OVERRUNS]),
                "buffer_errno": int(is_[I_BUF_ERRNO]),
                "scan_backlog_dropped": int(is_[I_BACKLOG]),
                "scans_converted": int(is_[I_NEXT_SCAN]),
            }
        if self._laser.source == "ethernet":
            n = int(is_[I_LAT_COUNT])
            return {
                "latency_us": is_[I_LAT_NS] / 1e3,
                "latency_mean_us": is_[I_LAT_SUM_NS] / 1e3 / n if n else 0.0,
                "latency_max_us": is_[I_LAT_MAX_NS] / 1e3,
            }
        return {"hardware_timed": 0} if self.acquisition == "software" else {}

    def health(self) -> dict[str, float]:
        out = {k: float(v) for k, v in self.io_stats().items()}
        ps = self.stream_state()
        if ps.size and self._laser.source == "ethernet":
            out.update({f"stream_{k}": float(ps[i]) for k, i in _STREAM_HEALTH.items()})
        return out

    def stream_state(self) -> np.ndarray:
        """The Ethernet parser's state (PS_* of drivers.ild_stream); empty for analog."""
        if self._laser.source == "analog" or self.istate[I_PS_LEN] == 0:
            return np.zeros(0, dtype=np.int64)
        return self._stream_views()[0]
