"""Hardware-timed analog input on the emulated PCI-1710/1716 (comedi commands): the
command test's stages and the 8254's rounding, samples taken on the pacer's clock (sample
k is the beam at t0 + k * period, whenever the consumer asks), the mmap-able buffer, and
the failures a loop must trip on (buffer overrun, a stalled interrupt, a stalled pacer).

No test sleeps: emulated time passes in bounded busy-waits on time.monotonic."""

from __future__ import annotations

import ctypes
import errno
import itertools
import math
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from drivers.comedi import (
    CMDF_ROUND_DOWN,
    CMDF_ROUND_UP,
    CMDF_WAKE_EOS,
    SDF_CMD_READ,
    SDF_RUNNING,
    TRIG_EXT,
    TRIG_NOW,
    TRIG_TIMER,
    ComediDevice,
    ComediLibrary,
    TimedCommand,
    cr_pack,
    timed_ai_command,
)
from drivers.emulators.comedi_build import write_device_file
from rtctl.errors import DriverError

EBUF_OVR = 0x1005  # comedi_errno.h: libcomedi's "Buffer overflow"
AI_PM10 = 4  # the AI range -10..10 V on every board here
AO_PM10_1716 = 3  # the 1716's AO range -10..10 V
PERIOD_NS = 50_000  # 20 kHz
WN = 2637.0
ZETA = 0.01
GAIN_M_PER_AMP_V = 1.335e-6  # the emulator's default plant: static 1.335 um per amplifier volt


def spin(seconds: float) -> None:
    """Let emulated (CLOCK_MONOTONIC) time pass without calling the emulator."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        pass


class Rig:
    """One emulated card through rtctl's binding, plus the emulator's own probes."""

    def __init__(self, emu: ComediLibrary, path: Path) -> None:
        self.emu = emu
        self.dev = ComediDevice(emu, str(path))
        self.maxdata = self.dev.maxdata(0, 0)

    def get(self, key: str) -> float:
        value = float(self.emu.lib.rtctl_emu_get(self.dev.handle, key.encode()))
        assert self.emu.lib.comedi_errno() == 0, key
        return value

    def set(self, key: str, value: float) -> int:
        return int(self.emu.lib.rtctl_emu_set(self.dev.handle, key.encode(), float(value)))

    def snapshot(self) -> tuple[float, float, float]:
        out = (ctypes.c_double * 3)()
        assert self.emu.lib.rtctl_emu_snapshot(self.dev.handle, out) == 0
        return out[0], out[1], out[2]

    def code_of(self, x_m: float) -> int:
        """The AI code the laser box (2 mm over 0..10 V, 1 mm at x = 0) gives at x."""
        volts = (1e-3 + x_m) / 2e-3 * 10.0
        return math.floor((volts + 10.0) / 20.0 * self.maxdata + 0.5)

    def start(self, period_ns: int = PERIOD_NS, **kwargs: int) -> TimedCommand:
        command = timed_ai_command(0, [cr_pack(0, AI_PM10, 0)], period_ns, **kwargs)
        assert self.dev.command_test(command.cmd) == 0
        self.dev.command(command.cmd)
        return command

    def samples(self) -> np.ndarray:
        """Every unread sample, read in place through the mmap, then marked read."""
        n = self.dev.buffer_contents(0)
        off = self.dev.buffer_offset(0)
        size = self.dev.buffer_size(0)
        with self.dev.mmap_buffer(0) as view:
            ring = np.frombuffer(view, dtype=np.uint16)
            idx = (off // 2 + np.arange(n // 2)) % (size // 2)
            out = ring[idx].copy()
            del ring
        assert self.dev.mark_buffer_read(0, n) == n
        return out


Opener = Callable[..., Rig]


@pytest.fixture
def rig(emu: ComediLibrary, tmp_path: Path) -> Iterator[Opener]:
    made: list[Rig] = []

    def _open(board: str = "pci1716", **settings: float | int | str) -> Rig:
        path = write_device_file(tmp_path / f"comedi{len(made)}", board, **settings)
        made.append(Rig(emu, path))
        return made[-1]

    emu.lib.rtctl_emu_snapshot.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_double)]
    emu.lib.rtctl_emu_snapshot.restype = ctypes.c_int
    yield _open
    for r in made:
        r.dev.close()


def test_command_test_stages_and_the_pacers_rounding(rig: Opener) -> None:
    r: Rig = rig(board="pci1710", irq=1)
    flags = r.dev.subdevice_flags(0)
    assert flags & SDF_CMD_READ and not flags & SDF_RUNNING
    good = timed_ai_command(0, [cr_pack(0, AI_PM10, 0)], 50_000)
    assert r.dev.command_test(good.cmd) == 0 and good.cmd.convert_arg == 50_000

    bad = timed_ai_command(0, [cr_pack(0, AI_PM10, 0)], 50_000)
    bad.cmd.start_src = TRIG_TIMER  # stage 1: not a start source of this card
    assert r.dev.command_test(bad.cmd) == 1 and bad.cmd.start_src == 0
    bad = timed_ai_command(0, [cr_pack(0, AI_PM10, 0)], 50_000)
    bad.cmd.start_src = TRIG_NOW | TRIG_EXT  # stage 2: two sources at once
    assert r.dev.command_test(bad.cmd) == 2

    fast = timed_ai_command(0, [cr_pack(0, AI_PM10, 0)], 5_000)  # 200 kHz > 100 kHz
    assert r.dev.command_test(fast.cmd) == 3 and fast.cmd.convert_arg == 10_000
    assert r.dev.command_test(fast.cmd) == 0

    # 12345 ns on the 100 ns grid of two divisors: 123 = 3 x 41 (12300), 124 = 2 x 62 (12400)
    for flag, expected in ((0, 12_300), (CMDF_ROUND_UP, 12_400), (CMDF_ROUND_DOWN, 12_300)):
        odd = timed_ai_command(0, [cr_pack(0, AI_PM10, 0)], 12_345, flags=CMDF_WAKE_EOS | flag)
        assert r.dev.command_test(odd.cmd) == 4 and odd.cmd.convert_arg == expected, flag
    # 1 ms: 10000 ticks = 2 x 5000, exact
    slow = timed_ai_command(0, [cr_pack(0, AI_PM10, 0)], 1_000_000)
    assert r.dev.command_test(slow.cmd) == 0

    gap = timed_ai_command(0, [cr_pack(0, AI_PM10, 0), cr_pack(2, AI_PM10, 0)], 100_000)
    assert r.dev.command_test(gap.cmd) == 5  # the channel list must be consecutive
    pair = timed_ai_command(0, [cr_pack(0, AI_PM10, 0), cr_pack(1, AI_PM10, 0)], 100_000)
    assert r.dev.command_test(pair.cmd) == 0 and pair.cmd.convert_arg == 50_000

    with pytest.raises(DriverError, match="errno 11"):  # comedi_command: EAGAIN, corrected
        r.dev.command(timed_ai_command(0, [cr_pack(0, AI_PM10, 0)], 5_000).cmd)

    r16: Rig = rig(board="pci1716", irq=1)
    fast = timed_ai_command(0, [cr_pack(0, AI_PM10, 0)], 2_000)
    assert r16.dev.command_test(fast.cmd) == 3 and fast.cmd.convert_arg == 4_000


def test_without_irq_or_realtime_clock_there_are_no_commands(rig: Opener) -> None:
    for settings in ({}, {"irq": 0}, {"irq": 1, "clock": "virtual"}, {"irq": 1, "clock": "slots"}):
        r: Rig = rig(board="pci1710", **settings)
        assert not r.dev.subdevice_flags(0) & SDF_CMD_READ
        command = timed_ai_command(0, [cr_pack(0, AI_PM10, 0)], PERIOD_NS)
        with pytest.raises(DriverError, match=r"Input/output error \(errno 5\)"):
            r.dev.command_test(command.cmd)
        with pytest.raises(DriverError, match=r"errno 5\)"):
            r.dev.command(command.cmd)
        assert r.dev.buffer_size(0) == 0


def test_scans_follow_the_pacer_on_a_beam_at_rest(rig: Opener) -> None:
    r: Rig = rig(irq=1)
    r.dev.data_write(1, 0, AO_PM10_1716, 0, 32768 + 3277)  # about +1 V
    amp_v = r.get("amp_volts")
    x_rest = GAIN_M_PER_AMP_V * amp_v
    r.set("x_m", x_rest)  # the static deflection: the beam stays where it is
    r.set("v_m_s", 0.0)
    assert r.dev.buffer_size(0) == 2048 * 1024  # the kernel's default buffer
    before = time.monotonic()
    r.start()
    after = time.monotonic()
    t0 = r.get("cmd_t0_ns")
    spin(0.02)
    asked = time.monotonic()
    scans = int(r.get("scans"))
    answered = time.monotonic()
    last_ns = r.snapshot()[0] * 1e9  # the instant that call integrated to
    assert scans == math.floor((last_ns - t0) / PERIOD_NS) + 1  # exactly the pacer's count
    # ~400 scans in 20 ms, bracketed by the caller's clock (no scheduling luck needed)
    assert (asked - after) * 20_000 - 1 <= scans <= (answered - before) * 20_000 + 1
    assert r.get("cmd_period_ns") == PERIOD_NS and r.get("cmd_running") == 1
    assert r.dev.subdevice_flags(0) & SDF_RUNNING
    samples = r.samples()
    assert len(samples) >= scans
    assert np.all(np.abs(samples.astype(int) - r.code_of(x_rest)) <= 1)
    with pytest.raises(DriverError, match="busy"):  # a command holds the AI
        r.dev.data_read(0, 0, AI_PM10, 0)


def step_response(t_s: np.ndarray, x_static_m: float) -> np.ndarray:
    """x(t) of x'' + 2 zeta wn x' + wn^2 x = wn^2 x_static from rest at 0."""
    wd = WN * math.sqrt(1 - ZETA**2)
    decay = np.exp(-ZETA * WN * t_s)
    ringing = decay * (np.cos(wd * t_s) + ZETA * WN / wd * np.sin(wd * t_s))
    x: np.ndarray = x_static_m * (1 - ringing)
    return x


def test_sample_k_is_the_beam_at_t0_plus_k_periods(rig: Opener) -> None:
    """An AO step at a known instant; consumers poking the card at irregular times; each
    sample equals the analytic step response at t0 + k * period within one 16-bit code
    (0.06 um), so no call time leaks into a sample."""
    r: Rig = rig(irq=1)
    ao_zero = 32768  # 0 V on -10..10 V: the beam rests at x = 0
    r.dev.data_write(1, 0, AO_PM10_1716, 0, ao_zero)
    r.set("x_m", 0.0)
    r.set("v_m_s", 0.0)
    r.start()
    t0 = r.get("cmd_t0_ns")
    spin(0.003)
    r.dev.data_write(1, 0, AO_PM10_1716, 0, ao_zero + 3277)  # the step, acting from now
    t_step_s = r.snapshot()[0]  # the instant that call integrated to (no advance here)
    x_static = GAIN_M_PER_AMP_V * r.get("amp_volts")
    rng = np.random.default_rng(7)
    deadline = time.monotonic() + 0.02
    while time.monotonic() < deadline:  # irregular consumers: contents, AO rewrites
        r.dev.buffer_contents(0)
        r.dev.data_write(1, 0, AO_PM10_1716, 0, ao_zero + 3277)
        spin(float(rng.uniform(0, 3e-4)))
    samples = r.samples()
    t_k_s = (t0 + PERIOD_NS * np.arange(len(samples))) * 1e-9
    after = t_k_s - t_step_s
    x = np.where(after > 0, step_response(np.maximum(after, 0.0), x_static), 0.0)
    expected = np.array([r.code_of(v) for v in x])
    assert len(samples) > 300 and np.count_nonzero(after > 0) > 300
    assert np.max(np.abs(samples.astype(int) - expected)) <= 1
    assert np.ptp(samples) > 500  # the step is visible (~27 um, ~440 codes, overshoot)


def test_mmap_view_offsets_and_marking(rig: Opener) -> None:
    r: Rig = rig(irq=1)
    r.start()
    spin(0.005)
    n = r.dev.buffer_contents(0)
    assert n > 0 and n % 2 == 0 and r.dev.buffer_offset(0) == 0
    with r.dev.mmap_buffer(0) as view:
        ring = np.frombuffer(view, dtype=np.uint16)
        first = ring[: n // 2].copy()
        del ring
    assert np.all(np.abs(first.astype(int) - r.code_of(0.0)) <= 1)
    assert r.dev.mark_buffer_read(0, 6) == 6
    assert r.dev.buffer_offset(0) == 6
    left = r.dev.buffer_contents(0)
    assert left >= n - 6
    # more than is there: the kernel marks what there is (comedi_buf_read_alloc caps it)
    marked = r.dev.mark_buffer_read(0, 10**7)
    assert left <= marked < left + 400 and r.dev.buffer_offset(0) == 6 + marked
    r.dev.cancel(0)
    with pytest.raises(DriverError, match="errno 22"):  # no command: bufinfo refuses
        r.dev.buffer_contents(0)


def test_buffer_overrun_ends_the_command(rig: Opener) -> None:
    r: Rig = rig(irq=1)
    assert r.dev.set_buffer_size(0, 3000) == 4096  # whole pages: 2048 samples, 102.4 ms
    r.start()
    spin(0.15)  # nobody reads: the ring fills at 102.4 ms
    assert not r.dev.subdevice_flags(0) & SDF_RUNNING
    assert r.get("cmd_error") == 1 and r.get("scans_delivered") == 2048
    assert r.dev.buffer_contents(0) == 4096  # what came before the overrun is readable
    assert r.dev.mark_buffer_read(0, 4096) == 4096
    with pytest.raises(DriverError, match=r"Buffer overflow \(errno 4101\)"):  # EPIPE
        r.dev.buffer_contents(0)
    assert r.emu.lib.comedi_errno() == EBUF_OVR
    with pytest.raises(DriverError, match="errno 22"):  # and the subdevice is free again
        r.dev.buffer_contents(0)
    r.start()  # a new command starts
    assert r.get("cmd_running") == 1


def test_irq_stall_shorter_than_the_fifo_delivers_late(rig: Opener) -> None:
    r: Rig = rig(board="pci1710", irq=1)  # FIFO 4096
    r.start()
    spin(0.002)
    r.samples()
    before = time.monotonic()
    assert r.set("irq_stall_s", 0.05) == 0  # 1000 conversions stay in the FIFO
    after = time.monotonic()
    r.samples()  # what was delivered before the stall
    spin(0.03)
    assert r.dev.buffer_contents(0) == 0
    assert r.get("fifo_samples") >= 590 and r.get("cmd_running") == 1
    spin(0.03)
    asked = time.monotonic()
    late = r.samples()  # the whole stall arrives as one batch, none lost
    answered = time.monotonic()
    assert r.get("fifo_samples") == 0
    assert (asked - after) * 20_000 - 2 <= len(late) <= (answered - before) * 20_000 + 2
    delivered = r.get("scans_delivered")
    assert 0 <= r.get("scans") - delivered <= 1 and r.get("cmd_error") == 0
    assert np.all(np.abs(late.astype(int) - r.code_of(0.0)) <= 1)


def test_irq_stall_past_the_fifo_is_an_overrun(rig: Opener) -> None:
    r: Rig = rig(board="pci1710", irq=1)
    r.start()
    spin(0.002)
    before = len(r.samples())
    assert before > 0
    assert r.set("irq_stall_s", 0.25) == 0  # 5000 conversions > 4096
    r.samples()  # what was delivered before the stall
    spin(0.27)
    assert r.get("cmd_running") == 0 and r.get("cmd_error") == 1
    assert r.get("fifo_samples") == 4096  # the FIFO filled, later conversions were lost
    with pytest.raises(DriverError, match="Buffer overflow"):
        r.dev.buffer_contents(0)


def test_pacer_stall_stops_the_scan_count(rig: Opener) -> None:
    r: Rig = rig(irq=1)
    r.start()
    spin(0.005)
    before = time.monotonic()
    assert r.set("pacer_stall_s", 0.03) == 0
    after = time.monotonic()
    s0 = r.get("scans")
    spin(0.025)
    assert r.get("scans") == s0  # the consumer's underrun: no scan for 30 ms
    spin(0.025)
    asked = time.monotonic()
    s1 = r.get("scans")
    answered = time.monotonic()
    # ~400 scans in the 20 ms after the stall, bracketed by the caller's clock
    assert (asked - after - 0.03) * 20_000 - 2 <= s1 - s0 <= (answered - before - 0.03) * 20_000 + 2
    assert r.get("cmd_base_ns") - r.get("cmd_t0_ns") == 30_000_000  # the edges moved on
    assert r.set("pacer_stall_s", -1) == -1


def test_cancel_and_a_counted_command(rig: Opener) -> None:
    r: Rig = rig(irq=1)
    r.start()
    spin(0.003)
    r.dev.cancel(0)
    assert r.get("cmd_busy") == 0 and r.get("scans") == 0
    assert not r.dev.subdevice_flags(0) & SDF_RUNNING
    r.dev.data_read(0, 0, AI_PM10, 0)  # the AI is free for instructions again
    r.dev.cancel(0)  # nothing to cancel: fine, as in the kernel
    assert r.dev.poll(0) == 0
    r.start(stop_scans=100)
    with pytest.raises(DriverError, match="errno 22"):  # adv_pci1710 has no poll
        r.dev.poll(0)
    spin(0.01)
    assert r.get("cmd_running") == 0 and r.get("cmd_error") == 0
    assert r.get("scans_delivered") == 100
    assert len(r.samples()) == 100  # drained after a normal end: the command is over
    with pytest.raises(DriverError, match="errno 22"):
        r.dev.buffer_contents(0)


def test_snapshot_is_consistent_across_threads(rig: Opener) -> None:
    r: Rig = rig(irq=1)
    r.dev.data_write(1, 0, AO_PM10_1716, 0, 32768 + 6554)  # +2 V: the beam rings
    seen: list[tuple[float, float, float]] = []
    stop = threading.Event()

    def laser() -> None:
        while not stop.is_set():
            seen.append(r.snapshot())

    thread = threading.Thread(target=laser)
    thread.start()
    try:
        deadline = time.monotonic() + 0.05
        while time.monotonic() < deadline or len(seen) < 20:
            r.dev.data_read(0, 0, AI_PM10, 0)
    finally:
        stop.set()
        thread.join()
    times = [t for t, _, _ in seen]
    assert len(seen) >= 20 and all(b >= a for a, b in itertools.pairwise(times))
    r.dev.data_read(0, 0, AI_PM10, 0)
    t, x, v = r.snapshot()
    assert x == r.get("x_m") and v == r.get("v_m_s")  # no command: get does not advance
    assert t * 1e9 == pytest.approx(r.get("last_ns"), abs=1e3)
    out = (ctypes.c_double * 3)()
    assert r.emu.lib.rtctl_emu_snapshot(None, out) == -1  # a bad handle
    assert r.emu.lib.comedi_errno() == errno.EINVAL
