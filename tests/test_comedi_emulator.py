"""The comedilib-ABI emulator through raw ctypes (no binding in between): its build, the
board tables, conversions bit for bit against the real libcomedi, errors, instruction
lists, the simulated rig (amplifier, beam, laser box) and the injectable faults."""

from __future__ import annotations

import ctypes
import errno
import math
import os
import shutil
import struct
import subprocess
import threading
from collections.abc import Callable, Iterator
from ctypes import c_char_p, c_double, c_int, c_uint, c_void_p
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.emulators.comedi_build import (
    DEVICE_KEYS,
    LIBRARY_NAME,
    EmulatedDevice,
    build_comedi_emulator,
    plant_settings,
    write_device_file,
)
from rtctl.errors import DriverError

# comedi.h / comedilib.h / comedi_errno.h
SUBD_AI, SUBD_AO, SUBD_DI, SUBD_DO, SUBD_COUNTER = 1, 2, 3, 4, 6
SDF_READABLE, SDF_WRITABLE = 0x00010000, 0x00020000
SDF_GROUND, SDF_COMMON, SDF_DIFF = 0x00100000, 0x00200000, 0x00400000
INSN_READ, INSN_WRITE = 0x4000000, 0x8000001
INSN_BITS, INSN_GTOD = 0xC000002, 0x6000004
UNIT_VOLT, RF_EXTERNAL = 0, 0x100
OOR_NUMBER, OOR_NAN = 0, 1
EINVAL_SUBD, EINVAL_CHAN = 0x1003, 0x1004


class ComediRange(ctypes.Structure):
    _fields_ = [("min", c_double), ("max", c_double), ("unit", c_uint)]


class ComediInsn(ctypes.Structure):
    _fields_ = [
        ("insn", c_uint),
        ("n", c_uint),
        ("data", ctypes.POINTER(c_uint)),
        ("subdev", c_uint),
        ("chanspec", c_uint),
        ("unused", c_uint * 3),
    ]


class ComediInsnlist(ctypes.Structure):
    _fields_ = [("n_insns", c_uint), ("insns", ctypes.POINTER(ComediInsn))]


RANGE_P = ctypes.POINTER(ComediRange)
CONVERSIONS: dict[str, tuple[Any, list[Any]]] = {
    "comedi_to_phys": (c_double, [c_uint, RANGE_P, c_uint]),
    "comedi_from_phys": (c_uint, [c_double, RANGE_P, c_uint]),
    "comedi_set_global_oor_behavior": (c_int, [c_int]),
    "comedi_strerror": (c_char_p, [c_int]),
}
PROTOTYPES: dict[str, tuple[Any, list[Any]]] = {
    **CONVERSIONS,
    "comedi_open": (c_void_p, [c_char_p]),
    "comedi_close": (c_int, [c_void_p]),
    "comedi_errno": (c_int, []),
    "comedi_perror": (None, [c_char_p]),
    "comedi_get_n_subdevices": (c_int, [c_void_p]),
    "comedi_get_subdevice_type": (c_int, [c_void_p, c_uint]),
    "comedi_find_subdevice_by_type": (c_int, [c_void_p, c_int, c_uint]),
    "comedi_get_subdevice_flags": (c_int, [c_void_p, c_uint]),
    "comedi_get_n_channels": (c_int, [c_void_p, c_uint]),
    "comedi_get_maxdata": (c_uint, [c_void_p, c_uint, c_uint]),
    "comedi_get_n_ranges": (c_int, [c_void_p, c_uint, c_uint]),
    "comedi_get_range": (RANGE_P, [c_void_p, c_uint, c_uint, c_uint]),
    "comedi_find_range": (c_int, [c_void_p, c_uint, c_uint, c_uint, c_double, c_double]),
    "comedi_data_read": (c_int, [c_void_p, c_uint, c_uint, c_uint, c_uint, ctypes.c_void_p]),
    "comedi_data_write": (c_int, [c_void_p, c_uint, c_uint, c_uint, c_uint, c_uint]),
    "comedi_do_insn": (c_int, [c_void_p, ctypes.POINTER(ComediInsn)]),
    "comedi_do_insnlist": (c_int, [c_void_p, ctypes.POINTER(ComediInsnlist)]),
    "comedi_get_board_name": (c_char_p, [c_void_p]),
    "comedi_get_driver_name": (c_char_p, [c_void_p]),
    "rtctl_emu_get": (c_double, [c_void_p, c_char_p]),
    "rtctl_emu_set": (c_int, [c_void_p, c_char_p, c_double]),
}


def declare(lib: ctypes.CDLL, prototypes: dict[str, tuple[Any, list[Any]]]) -> ctypes.CDLL:
    for name, (restype, argtypes) in prototypes.items():
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = restype, argtypes
    return lib


def bits(x: float) -> bytes:
    return struct.pack("<d", x)


# ---- expected tables, from the mainline adv_pci1710 driver (millionths, as it holds them)


def bip(micro: int) -> tuple[float, float, int]:
    return (-micro * 1e-6, micro * 1e-6, UNIT_VOLT)


def uni(micro: int) -> tuple[float, float, int]:
    return (0.0, micro * 1e-6, UNIT_VOLT)


EXT = (0.0, 1.0, UNIT_VOLT | RF_EXTERNAL)
AI_1710 = [bip(u) for u in (5_000_000, 2_500_000, 1_250_000, 625_000, 10_000_000)]
AI_1710 += [uni(u) for u in (10_000_000, 5_000_000, 2_500_000, 1_250_000)]
AI_1710HG = [bip(u) for u in (5_000_000, 500_000, 50_000, 5_000, 10_000_000)]
AI_1710HG += [bip(u) for u in (1_000_000, 100_000, 10_000)]
AI_1710HG += [uni(u) for u in (10_000_000, 1_000_000, 100_000, 10_000)]
AI_1711 = [bip(u) for u in (10_000_000, 5_000_000, 2_500_000, 1_250_000, 625_000)]
AO_171X = [uni(5_000_000), uni(10_000_000), EXT]
AO_1716 = [uni(5_000_000), uni(10_000_000), bip(5_000_000), bip(10_000_000), EXT]
DIGITAL = [uni(1_000_000)]
Subdev = tuple[int, int, int, int, list[tuple[float, float, int]]]
GD = SDF_READABLE | SDF_GROUND | SDF_DIFF
AO = SDF_WRITABLE | SDF_GROUND


def dio_and_counter() -> list[Subdev]:
    return [
        (SUBD_DI, SDF_READABLE, 16, 1, DIGITAL),
        (SUBD_DO, SDF_WRITABLE, 16, 1, DIGITAL),
        (SUBD_COUNTER, SDF_READABLE | SDF_WRITABLE, 3, 0xFFFF, [(0.0, 1e-6, UNIT_VOLT)]),
    ]


EXPECTED: dict[str, tuple[str, list[Subdev]]] = {
    "pci1710": ("adv_pci1710", [(SUBD_AI, GD, 16, 4095, AI_1710), (SUBD_AO, AO, 2, 4095, AO_171X)]),
    "pci1710hg": (
        "adv_pci1710",
        [(SUBD_AI, GD, 16, 4095, AI_1710HG), (SUBD_AO, AO, 2, 4095, AO_171X)],
    ),
    "pci1711": (
        "adv_pci1710",
        [
            (SUBD_AI, SDF_READABLE | SDF_GROUND, 16, 4095, AI_1711),
            (SUBD_AO, AO, 2, 4095, AO_171X),
        ],
    ),
    "pci1713": ("adv_pci1710", [(SUBD_AI, GD, 32, 4095, AI_1710)]),
    "pci1716": (
        "adv_pci1716",
        [(SUBD_AI, GD, 16, 65535, AI_1710), (SUBD_AO, AO, 2, 65535, AO_1716)],
    ),
}
for _name in ("pci1710", "pci1710hg", "pci1711", "pci1716"):
    EXPECTED[_name][1].extend(dio_and_counter())


# ---- fixtures


@pytest.fixture(scope="module")
def lib_path() -> Path:
    try:
        return build_comedi_emulator()
    except DriverError as exc:
        if exc.hint and not os.environ.get("CI"):  # missing toolchain: fail on CI only
            pytest.skip(str(exc))
        raise


@pytest.fixture(scope="module")
def emu(lib_path: Path) -> ctypes.CDLL:
    return declare(ctypes.CDLL(str(lib_path), mode=ctypes.RTLD_LOCAL), PROTOTYPES)


@pytest.fixture(scope="module")
def real(emu: ctypes.CDLL) -> ctypes.CDLL:
    """The genuine libcomedi, by absolute path: by its soname, the dynamic linker would
    hand back the already loaded emulator (same soname)."""
    for path in (
        "/usr/lib/x86_64-linux-gnu/libcomedi.so.0",
        "/usr/lib/libcomedi.so.0",
        "/lib/x86_64-linux-gnu/libcomedi.so.0",
    ):
        if Path(path).exists():
            lib = declare(ctypes.CDLL(path, mode=ctypes.RTLD_LOCAL), CONVERSIONS)
            assert not hasattr(lib, "rtctl_emu_get"), "loaded the emulator, not libcomedi"
            return lib
    pytest.skip("libcomedi.so.0 not installed (apt-get install libcomedi0)")


Opener = Callable[..., int]


@pytest.fixture
def open_device(emu: ctypes.CDLL, tmp_path: Path) -> Iterator[Opener]:
    handles: list[int] = []

    def _open(board: str = "pci1710", **settings: float | int | str) -> int:
        path = write_device_file(tmp_path / f"comedi{len(handles)}", board, **settings)
        handle = emu.comedi_open(os.fsencode(path))
        assert handle, emu.comedi_strerror(emu.comedi_errno())
        handles.append(handle)
        return int(handle)

    yield _open
    for handle in handles:
        assert emu.comedi_close(handle) == 0


def make_insn(
    kind: int, subdev: int, chan: int, rng: int, data: ctypes.Array[c_uint]
) -> ComediInsn:
    insn = ComediInsn(kind, len(data), data, subdev)
    insn.chanspec = (rng & 0xFF) << 16 | chan
    return insn


def run(emu: ctypes.CDLL, dev: int, *insns: ComediInsn) -> int:
    array = (ComediInsn * len(insns))(*insns)
    return int(emu.comedi_do_insnlist(dev, ctypes.byref(ComediInsnlist(len(insns), array))))


def words(*values: int) -> ctypes.Array[c_uint]:
    return (c_uint * len(values))(*values)


def emu_get(emu: ctypes.CDLL, dev: int, key: str) -> float:
    return float(emu.rtctl_emu_get(dev, key.encode()))


# ---- the build


def test_build_compiles_with_werror_and_is_cached_atomically(tmp_path: Path) -> None:
    path = build_comedi_emulator(tmp_path)
    stamp = path.stat().st_mtime_ns
    assert build_comedi_emulator(tmp_path) == path
    assert path.stat().st_mtime_ns == stamp  # reused, not rebuilt
    assert os.listdir(path.parent) == [LIBRARY_NAME]  # no temporary left behind
    lib = ctypes.CDLL(str(path), mode=ctypes.RTLD_LOCAL)
    for name in PROTOTYPES:
        assert hasattr(lib, name), name
    if shutil.which("readelf"):
        dynamic = subprocess.run(["readelf", "-d", str(path)], capture_output=True, text=True)
        assert "[librtctl-comedi-emu.so]" in dynamic.stdout


def test_build_reports_the_compilers_words(tmp_path: Path) -> None:
    broken = tmp_path / "broken.c"
    broken.write_text(
        "#include <comedilib.h>\nint comedi_close(comedi_t *it, int x) { return x; }\n"
    )
    with pytest.raises(DriverError, match=r"conflicting types for .comedi_close"):
        build_comedi_emulator(tmp_path, source=broken)


def test_build_without_gcc_says_what_to_install(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(shutil, "which", lambda _name: None)
    with pytest.raises(DriverError, match="gcc not found") as info:
        build_comedi_emulator(tmp_path)
    assert info.value.hint == "apt-get install gcc libcomedi-dev"


# ---- board tables


@pytest.mark.parametrize("board", sorted(EXPECTED))
def test_board_tables(emu: ctypes.CDLL, open_device: Opener, board: str) -> None:
    driver, subdevices = EXPECTED[board]
    dev = open_device(board)
    assert emu.comedi_get_board_name(dev) == board.encode()
    assert emu.comedi_get_driver_name(dev) == driver.encode()
    assert emu.comedi_get_n_subdevices(dev) == len(subdevices)
    for index, (kind, flags, n_chan, maxdata, ranges) in enumerate(subdevices):
        assert emu.comedi_get_subdevice_type(dev, index) == kind
        assert emu.comedi_get_subdevice_flags(dev, index) == flags
        assert emu.comedi_get_n_channels(dev, index) == n_chan
        assert emu.comedi_get_maxdata(dev, index, n_chan - 1) == maxdata
        assert emu.comedi_get_n_ranges(dev, index, 0) == len(ranges)
        got = [emu.comedi_get_range(dev, index, 0, r).contents for r in range(len(ranges))]
        assert [(r.min, r.max, r.unit) for r in got] == ranges
        assert not emu.comedi_get_range(dev, index, 0, len(ranges))
    assert emu.comedi_get_subdevice_flags(dev, 0) & SDF_COMMON == 0


def test_pci1713_has_no_analog_output(emu: ctypes.CDLL, open_device: Opener) -> None:
    dev = open_device("pci1713", ao_channel=1)
    assert emu.comedi_find_subdevice_by_type(dev, SUBD_AO, 0) == -1
    assert emu.comedi_find_subdevice_by_type(dev, SUBD_AI, 0) == 0
    assert emu_get(emu, dev, "amp_volts") == 0.0


def test_find_range_picks_the_narrowest_of_the_unit(emu: ctypes.CDLL, open_device: Opener) -> None:
    dev = open_device("pci1710")
    assert emu.comedi_find_range(dev, 0, 0, UNIT_VOLT, -1.0, 1.0) == 2  # +-1.25 V
    assert emu.comedi_find_range(dev, 0, 0, UNIT_VOLT, 0.0, 7.0) == 5  # 0-10 V
    assert emu.comedi_find_range(dev, 0, 0, UNIT_VOLT, -11.0, 0.0) == -1
    assert emu.comedi_find_range(dev, 1, 0, UNIT_VOLT, 0.0, 1.0) == 0  # not the external
    assert emu.comedi_find_range(dev, 1, 0, UNIT_VOLT | RF_EXTERNAL, 0.0, 1.0) == 2


# ---- conversions, bit for bit against the real libcomedi


def distinct_ranges(emu: ctypes.CDLL, open_device: Opener) -> list[tuple[ComediRange, int]]:
    seen: dict[tuple[float, float, int, int], ComediRange] = {}
    for board, (_driver, subdevices) in EXPECTED.items():
        dev = open_device(board)
        for index, (_kind, _flags, _n, maxdata, ranges) in enumerate(subdevices):
            for r in range(len(ranges)):
                rng = emu.comedi_get_range(dev, index, 0, r).contents
                seen.setdefault((rng.min, rng.max, rng.unit, maxdata), rng)
    return [(rng, key[3]) for key, rng in seen.items()]


def codes_for(maxdata: int) -> list[int]:
    step = 1 if maxdata < 5000 else 37
    return [*range(0, maxdata + 1, step), maxdata - 1, maxdata, maxdata + 1, 2**32 - 1]


def volts_for(rng: ComediRange, maxdata: int) -> list[float]:
    lo, span = rng.min, rng.max - rng.min
    sweep = [float(v) for v in np.linspace(lo - 0.3 * span, lo + 1.3 * span, 401)]
    halves = [lo + (k + 0.5) / maxdata * span for k in range(0, maxdata, max(1, maxdata // 97))]
    nudged = [math.nextafter(v, d) for v in halves for d in (-math.inf, math.inf)]
    special = [math.inf, -math.inf, math.nan, 0.0, -0.0, 1e300, -1e300, rng.min, rng.max]
    return sweep + halves + nudged + special


def test_conversions_match_libcomedi_bit_for_bit(
    emu: ctypes.CDLL, real: ctypes.CDLL, open_device: Opener
) -> None:
    checked = 0
    try:
        for mode in (OOR_NAN, OOR_NUMBER):
            assert emu.comedi_set_global_oor_behavior(mode) == real.comedi_set_global_oor_behavior(
                mode
            )
            for rng, maxdata in distinct_ranges(emu, open_device):
                p = ctypes.byref(rng)
                for code in codes_for(maxdata):
                    assert bits(emu.comedi_to_phys(code, p, maxdata)) == bits(
                        real.comedi_to_phys(code, p, maxdata)
                    ), (rng.min, rng.max, maxdata, code, mode)
                for volts in volts_for(rng, maxdata):
                    assert emu.comedi_from_phys(volts, p, maxdata) == real.comedi_from_phys(
                        volts, p, maxdata
                    ), (rng.min, rng.max, maxdata, volts)
                    checked += 1
    finally:
        emu.comedi_set_global_oor_behavior(OOR_NAN)
        real.comedi_set_global_oor_behavior(OOR_NAN)
    assert checked > 10_000
    rng = ComediRange(-10.0, 10.0, UNIT_VOLT)
    assert math.isnan(emu.comedi_to_phys(5, None, 4095)) and math.isnan(
        real.comedi_to_phys(5, None, 4095)
    )
    assert (
        emu.comedi_from_phys(1.0, ctypes.byref(rng), 0)
        == real.comedi_from_phys(1.0, ctypes.byref(rng), 0)
        == 0
    )


def test_error_texts_match_libcomedi(emu: ctypes.CDLL, real: ctypes.CDLL) -> None:
    for code in [*range(0x1000, 0x100A), errno.ENOENT, errno.EBUSY, errno.EINVAL, errno.EIO]:
        assert emu.comedi_strerror(code) == real.comedi_strerror(code), hex(code)


# ---- opening and errors


def open_errno(emu: ctypes.CDLL, path: Path) -> int:
    assert not emu.comedi_open(os.fsencode(path))
    return int(emu.comedi_errno())


@pytest.mark.parametrize(
    ("settings", "expected"),
    [({"busy": 1}, errno.EBUSY), ({"deny": 1}, errno.EACCES)],
)
def test_open_refusals(
    emu: ctypes.CDLL, tmp_path: Path, settings: dict[str, int], expected: int
) -> None:
    err = open_errno(emu, write_device_file(tmp_path / "comedi0", "pci1710", **settings))
    assert err == expected
    assert emu.comedi_strerror(err).decode() == os.strerror(expected)


def test_open_missing_or_malformed(
    emu: ctypes.CDLL, tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    assert open_errno(emu, tmp_path / "comedi9") == errno.ENOENT
    assert emu.comedi_strerror(errno.ENOENT).decode() == os.strerror(errno.ENOENT)
    assert open_errno(emu, tmp_path) == errno.EISDIR  # open(2)'s own answer
    typo = tmp_path / "typo"
    typo.write_text("board = pci1710\n\nplant_wn = 5  # typo\n")
    assert open_errno(emu, typo) == errno.EINVAL
    assert f"{typo}:3: unknown key 'plant_wn'" in capfd.readouterr().err
    nobody = tmp_path / "nobody"
    nobody.write_text("board = pci9999\n")
    assert open_errno(emu, nobody) == errno.ENODEV


def test_library_errors_and_errno_per_thread(
    emu: ctypes.CDLL, open_device: Opener, tmp_path: Path
) -> None:
    dev = open_device("pci1710")
    assert emu.comedi_get_n_channels(dev, 9) == -1
    assert emu.comedi_errno() == EINVAL_SUBD
    assert emu.comedi_strerror(EINVAL_SUBD) == b"Invalid subdevice"
    assert emu.comedi_data_write(dev, 1, 2, 0, 0, 0) == -1
    assert emu.comedi_errno() == EINVAL_CHAN
    seen: list[int] = []
    busy = write_device_file(tmp_path / "busy", "pci1710", busy=1)
    thread = threading.Thread(target=lambda: seen.append(open_errno(emu, busy)))
    thread.start()
    thread.join()
    assert seen == [errno.EBUSY]
    assert emu.comedi_errno() == EINVAL_CHAN  # this thread's errno is its own


# ---- instructions


def test_insnlist_read_and_write(emu: ctypes.CDLL, open_device: Opener) -> None:
    dev = open_device("pci1710", clock="virtual")
    ai, ao = words(0), words(2048)
    assert run(emu, dev, make_insn(INSN_READ, 0, 0, 4, ai), make_insn(INSN_WRITE, 1, 0, 1, ao)) == 2
    pm10 = emu.comedi_get_range(dev, 0, 0, 4)
    assert ai[0] == emu.comedi_from_phys(5.0, pm10, 4095)  # tip at 0: mid-range laser, 5 V
    back = words(0, 0)
    assert run(emu, dev, make_insn(INSN_READ, 1, 0, 1, back)) == 1
    assert list(back) == [2048, 2048]  # readback of the last value written
    assert emu_get(emu, dev, "ao_volts") == 2048 / 4095 * 10.0
    assert emu.comedi_data_write(dev, 1, 0, 1, 0, 4095) == 1
    value = c_uint()
    assert emu.comedi_data_read(dev, 0, 0, 4, 0, ctypes.byref(value)) == 1
    assert emu.comedi_do_insn(dev, ctypes.byref(make_insn(INSN_READ, 0, 3, 0, words(0, 0, 0)))) == 3
    gtod = words(0, 0)
    assert emu.comedi_do_insn(dev, ctypes.byref(make_insn(INSN_GTOD, 0, 0, 0, gtod))) == 2
    assert emu_get(emu, dev, "insnlist_calls") == 6
    assert gtod[0] * 1_000_000 + gtod[1] == pytest.approx(6 * 50.0, abs=1)  # virtual time


def test_insnlist_stops_at_the_first_bad_instruction(emu: ctypes.CDLL, open_device: Opener) -> None:
    dev = open_device("pci1710", clock="virtual")
    first, bad, third = (make_insn(INSN_WRITE, 1, 0, 0, words(v)) for v in (100, 0, 200))
    for kind, subdev, chan, rng, data in [
        (INSN_READ, 0, 16, 0, words(0)),  # channel
        (INSN_READ, 0, 0, 9, words(0)),  # range
        (INSN_READ, 5, 0, 0, words(0)),  # subdevice
        (INSN_WRITE, 1, 0, 0, words(4096)),  # above maxdata
        (INSN_WRITE, 0, 0, 0, words(1)),  # AI cannot be written
        (INSN_GTOD, 0, 0, 0, words(0)),  # GTOD takes two words
    ]:
        bad = make_insn(kind, subdev, chan, rng, data)
        assert run(emu, dev, first, bad, third) == -1
        assert emu.comedi_errno() == errno.EINVAL
        back = words(0)
        assert run(emu, dev, make_insn(INSN_READ, 1, 0, 0, back)) == 1
        assert back[0] == 100  # the first ran, the third did not
    calls = emu_get(emu, dev, "insnlist_calls")
    assert run(emu, dev, make_insn(INSN_READ, 0, 0, 0, (c_uint * 65537)())) == -1
    assert emu_get(emu, dev, "insnlist_calls") == calls  # refused before anything ran


def test_digital_lines_and_busy_counters(emu: ctypes.CDLL, open_device: Opener) -> None:
    dev = open_device("pci1710")
    assert emu.comedi_data_write(dev, 3, 5, 0, 0, 1) == 1
    masks = words(0x0F, 0x05)
    assert run(emu, dev, make_insn(INSN_BITS, 3, 0, 0, masks)) == 1
    assert masks[1] == 0x25  # bit 5 written alone, bits 0..3 set to 0101
    line = c_uint()
    assert emu.comedi_data_read(dev, 3, 1, 0, 0, ctypes.byref(line)) == 1 and line.value == 0
    assert emu.comedi_data_read(dev, 4, 1, 0, 0, ctypes.byref(line)) == -1
    assert emu.comedi_errno() == errno.EBUSY  # counters 1 and 2 pace the AI


# ---- the rig


def laser_position_m(volts: float) -> float:
    return volts / 10.0 * 2e-3 - 1e-3  # default laser box: 0-10 V over 2 mm, zero at 1 mm


def test_static_deflection_on_the_virtual_clock(emu: ctypes.CDLL, open_device: Opener) -> None:
    dev = open_device("pci1710", clock="virtual")
    ao_range, ai_range = emu.comedi_get_range(dev, 1, 0, 1), emu.comedi_get_range(dev, 0, 0, 4)
    ao_code = emu.comedi_from_phys(7.5, ao_range, 4095)
    amp_v = 20.0 * emu.comedi_to_phys(ao_code, ao_range, 4095)
    static_m = emu_get(emu, dev, "plant_b") * amp_v / emu_get(emu, dev, "plant_wn2")
    ai = words(0)
    write, read = make_insn(INSN_WRITE, 1, 0, 1, words(ao_code)), make_insn(INSN_READ, 0, 0, 4, ai)
    for _ in range(8000):  # 0.4 s: 10 decay times of the 1 %-damped beam
        assert run(emu, dev, write, read) == 2
    quantum_m = laser_position_m(20.0 / 4095) - laser_position_m(0.0)
    assert abs(laser_position_m(emu.comedi_to_phys(ai[0], ai_range, 4095)) - static_m) <= quantum_m
    assert emu_get(emu, dev, "x_m") == pytest.approx(static_m, rel=1e-4)
    assert emu_get(emu, dev, "time_s") == pytest.approx(0.4)
    assert static_m == pytest.approx(1.335e-6 * amp_v)


@pytest.mark.parametrize(
    ("settings", "ao_code", "amp_volts"),
    [
        ({"amp_bias_v": 5.0}, 0, -100.0),  # 0-10 V DAC, bias 5 V: amp input -5..+5 V
        ({"amp_bias_v": 5.0}, 4095, 100.0),
        ({"amp_input_max_v": 2.0}, 4095, 40.0),  # input clipped
        ({"amp_bias_v": 5.0, "amp_input_min_v": -1.0}, 0, -20.0),
        ({"amp_limit_v": 150.0}, 4095, 150.0),  # output clipped
    ],
)
def test_amplifier_bias_and_clipping(
    emu: ctypes.CDLL,
    open_device: Opener,
    settings: dict[str, float],
    ao_code: int,
    amp_volts: float,
) -> None:
    dev = open_device("pci1710", clock="virtual", **settings)
    assert emu.comedi_data_write(dev, 1, 0, 1, 0, ao_code) == 1
    assert emu_get(emu, dev, "amp_volts") == pytest.approx(amp_volts)


def test_beam_is_rtctls_plant(emu: ctypes.CDLL, open_device: Opener) -> None:
    from rtctl.config import RtctlConfig
    from rtctl.kernels.plant import plant_step
    from rtctl.physics.model import modal_model

    model = modal_model(RtctlConfig().model).kernel_array()
    dev = open_device("pci1716", clock="virtual", **plant_settings(model))
    ao_range = emu.comedi_get_range(dev, 1, 0, 3)  # +-10 V
    ao_code = emu.comedi_from_phys(1.0, ao_range, 65535)
    amp_v = 20.0 * emu.comedi_to_phys(ao_code, ao_range, 65535)
    for _ in range(300):  # the first call's interval passes before its write: 299 with volts
        assert emu.comedi_data_write(dev, 1, 0, 3, 0, ao_code) == 1
    state = np.zeros(2)
    for _ in range(299):
        plant_step(state, amp_v, 5e-5, 10, model)
    assert emu_get(emu, dev, "x_m") == pytest.approx(state[0], rel=1e-9)
    assert emu_get(emu, dev, "v_m_s") == pytest.approx(state[1], rel=1e-9, abs=1e-12)


# ---- faults


def read_ai(emu: ctypes.CDLL, dev: int, n: int = 1) -> list[int]:
    data = (c_uint * n)()
    assert run(emu, dev, make_insn(INSN_READ, 0, 0, 4, data)) == 1
    return list(data)


def test_stuck_and_overrange_adc(emu: ctypes.CDLL, open_device: Opener) -> None:
    dev = open_device("pci1710", clock="virtual")
    emu.rtctl_emu_set(dev, b"x_m", 1e-4)
    stuck = read_ai(emu, dev)[0]
    assert emu.rtctl_emu_set(dev, b"ai_stuck", 1.0) == 0
    emu.rtctl_emu_set(dev, b"x_m", -3e-4)
    assert read_ai(emu, dev, 3) == [stuck] * 3
    assert emu.rtctl_emu_set(dev, b"ai_stuck", 0.0) == 0
    assert read_ai(emu, dev)[0] < stuck
    assert emu.rtctl_emu_set(dev, b"ai_overrange", 1.0) == 0
    assert read_ai(emu, dev, 2) == [4095, 4095]


def test_failing_insnlists_and_a_slow_bus(emu: ctypes.CDLL, open_device: Opener) -> None:
    dev = open_device("pci1710", clock="realtime")
    assert emu.rtctl_emu_set(dev, b"fail_insnlists", 2.0) == 0
    for _ in range(2):
        assert run(emu, dev, make_insn(INSN_READ, 0, 0, 4, words(0))) == -1
        assert emu.comedi_errno() == errno.EIO
    read_ai(emu, dev)
    assert emu_get(emu, dev, "insnlist_calls") == 3
    assert emu.rtctl_emu_set(dev, b"delay_us", 300.0) == 0
    start = emu_get(emu, dev, "time_s")
    for _ in range(5):
        read_ai(emu, dev)
    assert emu_get(emu, dev, "time_s") - start >= 5 * 300e-6  # each call waited first


def test_noise_is_gaussian_and_seeded(emu: ctypes.CDLL, open_device: Opener) -> None:
    runs = [
        read_ai(emu, open_device("pci1710", clock="virtual", noise_v_rms=0.02, seed=seed), 4000)
        for seed in (7, 7, 8)
    ]
    assert runs[0] == runs[1] != runs[2]
    volts = np.array(runs[0]) * (20.0 / 4095) - 10.0
    assert volts.mean() == pytest.approx(5.0, abs=0.002)
    assert volts.std() == pytest.approx(0.02, rel=0.05)


def test_two_threads_share_a_device(emu: ctypes.CDLL, open_device: Opener) -> None:
    dev = open_device("pci1710", clock="virtual")
    results: list[int] = []

    def loop() -> None:
        ai, ao = words(0), words(1000)
        insns = (make_insn(INSN_WRITE, 1, 0, 1, ao), make_insn(INSN_READ, 0, 0, 4, ai))
        results.extend(run(emu, dev, *insns) for _ in range(2000))

    threads = [threading.Thread(target=loop) for _ in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert results == [2] * 4000
    for key in ("insnlist_calls", "ao_writes", "ai_reads"):
        assert emu_get(emu, dev, key) == 4000
    assert emu_get(emu, dev, "time_s") == pytest.approx(4000 * 5e-5)


def test_introspection_keys(emu: ctypes.CDLL, open_device: Opener) -> None:
    dev = open_device("pci1710", plant_wn2=4e6)
    assert emu_get(emu, dev, "plant_wn2") == 4e6
    assert emu.rtctl_emu_set(dev, b"plant_k1", -1e14) == 0
    assert emu_get(emu, dev, "plant_k1") == -1e14
    assert math.isnan(emu_get(emu, dev, "no_such_key")) and emu.comedi_errno() == errno.EINVAL
    for key, value in [
        ("no_such_key", 1.0),
        ("substep_s", 1e-6),  # file only
        ("ai_stuck", 2.0),
        ("delay_us", -1.0),
        ("noise_v_rms", math.nan),
        ("fail_insnlists", 1.5),
    ]:
        assert emu.rtctl_emu_set(dev, key.encode(), value) == -1, key


# ---- the Python helpers


def test_plant_settings_carry_rtctls_model(open_device: Opener, emu: ctypes.CDLL) -> None:
    from rtctl.config import RtctlConfig
    from rtctl.physics.model import modal_model

    model = modal_model(RtctlConfig().model).kernel_array()
    settings = plant_settings(model)
    assert set(settings) == {k for k in DEVICE_KEYS if k.startswith("plant_")}
    dev = open_device("pci1710", **settings)
    for key, value in settings.items():
        assert emu_get(emu, dev, key) == value  # repr round-trips exactly


def test_every_device_key_reaches_the_emulator(open_device: Opener, emu: ctypes.CDLL) -> None:
    settings: dict[str, float | int | str] = {
        **{k: float(i + 1) for i, k in enumerate(sorted(DEVICE_KEYS)) if k.startswith("plant_")},
        **{"busy": 0, "deny": 0, "substep_s": 4e-6, "clock": "virtual", "virtual_dt_s": 1e-4},
        **{"ao_channel": 1, "amp_gain": 10.0, "amp_bias_v": 1.0, "amp_input_min_v": -5.0},
        **{"amp_input_max_v": 5.0, "amp_limit_v": 100.0, "ao_ext_ref_v": 5.0, "ai_channel": 3},
        **{"laser_range_m": 1e-3, "laser_zero_m": 5e-4, "laser_sign": -1, "laser_v_min": 1.0},
        **{"laser_v_max": 9.0, "noise_v_rms": 1e-3, "seed": 42},
    }
    assert set(settings) == DEVICE_KEYS
    dev = open_device("pci1716", **settings)
    for key, value in settings.items():
        if key != "clock":
            assert emu_get(emu, dev, key) == value, key


def test_write_device_file_checks_keys(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="plant_wn"):
        write_device_file(tmp_path / "d", "pci1710", plant_wn=1.0)
    with pytest.raises(ValueError, match="unknown board"):
        write_device_file(tmp_path / "d", "pci1720")
    with pytest.raises(ValueError, match="clock"):
        write_device_file(tmp_path / "d", "pci1710", clock="fast")


def test_emulated_device_helper(lib_path: Path, tmp_path: Path) -> None:
    path = write_device_file(tmp_path / "comedi0", "pci1711", clock="virtual")
    with EmulatedDevice(path, lib_path) as dev:
        assert dev.handle
        dev.set("x_m", 2e-5)
        assert dev.get("x_m") == 2e-5
        with pytest.raises(KeyError):
            dev.get("nothing")
        with pytest.raises(ValueError, match="ai_stuck"):
            dev.set("ai_stuck", 3)
    dev.close()  # idempotent
    with pytest.raises(DriverError, match="Device or resource busy"):
        EmulatedDevice(write_device_file(tmp_path / "busy", "pci1711", busy=1), lib_path)
