"""Opening the rig puts its output at the safe value at once, not after a compile.

The card holds its previous output until the driver writes (a PCI-1710's power-up 0 V is
-5 V at the amplifier through its 5 V bias; after a crash, whatever the last tick wrote).
The safe code was computed by a compiled kernel that a fresh process compiles on its first
call: the old output stood for those seconds, and on the emulated 1710 the beam ran off to
-439 um before the loop started (a position-limit trip at tick 0). The check runs in a
fresh process, where nothing is compiled yet."""

from __future__ import annotations

from pathlib import Path

from support import run_python

CHILD = """
import ctypes, sys
from pathlib import Path
from drivers.comedi import load_library
from drivers.emulators.comedi_build import build_comedi_emulator, plant_settings, write_device_file
from drivers.rig import RigDriver
from drivers.rig_kernels import I_DEV
from rtctl.config import RtctlConfig, load_config
from rtctl.physics.model import modal_model

lib = load_library(str(build_comedi_emulator()))
get = lib.lib.rtctl_emu_get
get.argtypes, get.restype = [ctypes.c_void_p, ctypes.c_char_p], ctypes.c_double
plant = plant_settings(modal_model(RtctlConfig().model).kernel_array())
laser = dict(laser_range_m=2e-3, laser_zero_m=1e-3, laser_v_min=0.0, laser_v_max=10.0)
dev = write_device_file(Path(sys.argv[1]) / "comedi0", "pci1710", amp_bias_v=5.0, **plant, **laser)
daq = {"device": str(dev), "library": lib.path}
rig = {"backend": "rig", "rig": {"daq": daq}}
cfg = load_config({"loop": {"computation_delay_samples": 1}, "driver": rig})
with RigDriver(cfg) as drv:
    h = int(drv.istate[I_DEV])
    # time_s: the beam time the emulator integrated before the safe write's own call, all
    # of it under the card's previous output; x_m: where that left the beam
    print(get(h, b"time_s"), get(h, b"x_m"), get(h, b"amp_volts"))
"""


def test_open_writes_the_safe_output_within_milliseconds(tmp_path: Path) -> None:
    proc = run_python(CHILD, str(tmp_path), timeout_s=300)
    assert proc.returncode == 0, proc.stderr
    held_s, x_m, amp_v = (float(v) for v in proc.stdout.split())
    assert abs(amp_v) < 0.05  # the bias code: 0 V at the amplifier (one 12-bit code is 2.4 mV)
    # before the fix: 1.0 s held (the emulator's longest catch-up) and x = -439 um
    assert held_s < 0.05, f"the previous output stood {held_s:.3f} s"
    assert abs(x_m) < 100e-6, f"the beam is at {x_m * 1e6:.0f} um after open"
