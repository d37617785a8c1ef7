"""The compiled kernels compute what their Python source says.

The same closed-loop simulation runs here on the numba-compiled kernels and, in a
subprocess with NUMBA_DISABLE_JIT=1, on the very same functions executed as plain Python.
The traces must agree to round-off. Besides compiler surprises, this catches stale
machine code: numba's cache of a caller (closedloop.py) does not notice an edit to a callee
in another file (observer.py), which shows up here as a trace that differs from its source.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numba
import numpy as np
import pytest

from rtctl.config import RtctlConfig
from rtctl.kernels.closedloop import TRACE_COLUMNS, closed_loop
from rtctl.reference import Trajectory
from rtctl.schema import build
from rtctl.sim import SimConfig, simulate

REPO = Path(__file__).resolve().parents[1]

# 20 um sin(2500 t), default ramp 10 ms. The brief's 0.03 s is refused by simulate (needs
# >= 0.0401 s for 10 steady periods after ramp + settling); 0.05 s = 1000 ticks.
TRAJ = {"kind": "sine", "amplitude_um": 20.0, "freq_rad_s": 2500.0}
SIM = {"seconds": 0.05, "sensor": {"noise_nm_rms": 0.0}}

_CHILD = textwrap.dedent(
    """
    import sys
    import numpy as np
    from rtctl.config import RtctlConfig
    from rtctl.kernels.closedloop import closed_loop
    from rtctl.reference import Trajectory
    from rtctl.schema import build
    from rtctl.sim import SimConfig, simulate

    # Under NUMBA_DISABLE_JIT the decorator hands back the plain Python function.
    assert not hasattr(closed_loop, "py_func"), "JIT is not disabled in the child"
    traj = build(Trajectory, {traj!r})
    sim = build(SimConfig, {sim!r})
    np.save(sys.argv[1], simulate(RtctlConfig(), traj, sim).trace)
    """
)


@pytest.mark.skipif(numba.config.DISABLE_JIT, reason="this process must run compiled kernels")
def test_compiled_closed_loop_equals_python(tmp_path: Path) -> None:
    assert hasattr(closed_loop, "py_func")  # a numba dispatcher in this process
    compiled = simulate(RtctlConfig(), build(Trajectory, TRAJ), build(SimConfig, SIM)).trace

    out = tmp_path / "python_trace.npy"
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD.format(traj=TRAJ, sim=SIM), str(out)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    python = np.load(out)

    assert python.shape == compiled.shape == (1000, len(TRACE_COLUMNS))
    # The run does something: the tip follows ~20 um and the voltage is a few volts.
    x = compiled[:, TRACE_COLUMNS.index("x_m")]
    u = compiled[:, TRACE_COLUMNS.index("u_v")]
    assert 19e-6 < np.max(np.abs(x)) < 21e-6
    assert 0.5 < np.max(np.abs(u)) < 10.0
    for j, name in enumerate(TRACE_COLUMNS):
        scale = np.max(np.abs(compiled[:, j]))
        err = np.max(np.abs(compiled[:, j] - python[:, j]))
        assert err <= 1e-9 * scale, f"{name}: max |jit - python| = {err:g} (scale {scale:g})"
