"""The paced loop cached per backend (rtctl.engine.loopcache): which kernels qualify, the
generated module's name follows the backend's sources, a cache the user cannot write
falls back to compiling in the process, and a second process loads the loop from numba's
cache instead of compiling it (the warm start of issue 16)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from typing import Any

import numba
import pytest
from support import READY_TIMEOUT_S, run_python

import rtctl.engine.loopcache as loopcache
from drivers.sim import sim_read_position, sim_write_voltage
from rtctl.kernels.paced import paced_loop

KERNELS = """
import numpy as np
from rtctl.kernels.jit import kernel


@kernel
def read(fs: np.ndarray, is_: np.ndarray, slot: int) -> tuple[float, int, int]:
    return 0.0, 0, -1


@kernel
def write(fs: np.ndarray, is_: np.ndarray, slot: int, volts: float) -> int:
    return 0
"""

# One engine on the sim backend: the loop it runs, where that came from, the compile time.
WARM_START = """
import json
from drivers.sim import SimDriver
from rtctl.config import RtctlConfig
from rtctl.engine.engine import Engine
from rtctl.physics.reference import Trajectory
cfg = RtctlConfig()
with SimDriver(cfg) as drv:
    eng = Engine(cfg, drv, Trajectory())
    seconds = eng.compile()
loop = eng._loop
hits = sum(loop.stats.cache_hits.values()) if hasattr(loop, "stats") else -1
print(json.dumps({"module": loop.__module__, "cache_hits": hits, "compile_s": seconds}))
"""


def _module(tmp_path: Path, name: str, text: str) -> Any:
    path = tmp_path / f"{name}.py"
    path.write_text(text, encoding="utf-8")
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def test_only_module_level_cached_kernels_qualify() -> None:
    assert loopcache.is_cached_kernel(sim_read_position)
    assert loopcache.is_cached_kernel(sim_write_voltage)
    assert not loopcache.is_cached_kernel(paced_loop)  # cache=False, as an io_kernel is
    uncached = numba.njit(lambda fs, is_, slot: (0.0, 0, -1))
    assert not loopcache.is_cached_kernel(uncached)


def test_the_generated_module_follows_the_backends_source(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(loopcache, "cache_dir", lambda: tmp_path / "cache")
    mod = _module(tmp_path, "rtctl_test_backend_a", KERNELS)
    first = loopcache.cached_loop(mod.read, mod.write)  # generated and imported, not compiled
    generated = list((tmp_path / "cache" / "loops").glob("paced_*.py"))
    assert len(generated) == 1
    text = generated[0].read_text(encoding="utf-8")
    assert "from rtctl_test_backend_a import read as read_position" in text
    assert loopcache.cached_loop(mod.read, mod.write) is first  # once per process
    # An edit of the backend's source names a new module: the old cache is never used.
    (tmp_path / "rtctl_test_backend_a.py").write_text(KERNELS + "# edited\n", encoding="utf-8")
    second = loopcache.cached_loop(mod.read, mod.write)
    assert second is not first
    assert len(list((tmp_path / "cache" / "loops").glob("paced_*.py"))) == 2


def test_a_cache_it_cannot_write_falls_back_to_compiling_here(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("", encoding="utf-8")
    monkeypatch.setattr(loopcache, "cache_dir", lambda: blocker / "cache")  # not a directory
    loop = loopcache.loop_for(sim_read_position, sim_write_voltage)
    assert loop.__module__ == "rtctl.engine.loopcache"  # the in-process closure
    assert "compiled in this process, not cached" in caplog.text


def test_a_second_process_loads_the_loop_from_the_cache() -> None:
    """The first process may compile (a cold cache); the second must load."""
    runs = []
    for _ in range(2):
        done = run_python(WARM_START, timeout_s=READY_TIMEOUT_S)
        assert done.returncode == 0, done.stderr[-3000:]
        runs.append(json.loads(done.stdout.strip().splitlines()[-1]))
    warm = runs[1]
    assert warm["module"].startswith("rtctl_paced_"), runs
    assert warm["cache_hits"] >= 1, runs
    print(
        f"loop compile: first process {runs[0]['compile_s']:.1f} s, "
        f"second {warm['compile_s']:.2f} s"
    )
