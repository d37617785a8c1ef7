"""The compiled kernels compute what their Python source says.

The same closed-loop simulation runs here on the numba-compiled kernels and, in a
subprocess with NUMBA_DISABLE_JIT=1, on the very same functions executed as plain Python.
The traces must agree to round-off. Besides compiler surprises, this catches stale
machine code: numba's cache of a caller (closedloop.py) does not notice an edit to a callee
in another file (observer.py), which shows up here as a trace that differs from its source.
"""

from __future__ import annotations

import os
import textwrap
from pathlib import Path

import numba
import numpy as np
import pytest
from support import run_python

from rtctl.config import load_config
from rtctl.kernels.closedloop import TRACE_COLUMNS, closed_loop
from rtctl.physics.reference import Trajectory
from rtctl.physics.sim import SimConfig, simulate
from rtctl.schema import build

# (config overrides, trajectory, sim settings, expected peak |x| in um): each path of the
# tick once: the plain law, the one-sample predictor with a multisine and the disturbance
# and amplifier-gain paths, a step with seeded sensor noise.
SCENARIOS = {
    "sine": (
        {},
        {"kind": "sine", "amplitude_um": 20.0, "freq_rad_s": 2500.0},
        {"seconds": 0.05, "sensor": {"noise_nm_rms": 0.0}},
        20.0,
    ),
    "delay-multisine-disturbed": (
        {"loop": {"computation_delay_samples": 1}},
        {
            "kind": "multisine",
            "components": [
                {"amplitude_um": 15.0, "freq_rad_s": 2500.0},
                {"amplitude_um": 10.0, "freq_rad_s": 2700.0, "phase_rad": 1.0},
            ],
        },
        {
            "seconds": 0.05,
            "amplifier_gain_ratio": 1.05,
            "disturbance": {"amplitude_v": 0.5, "freq_rad_s": 1000.0, "offset_v": 0.1},
        },
        25.0,
    ),
    "step-noisy": (
        {},
        {"kind": "step", "offset_um": 5.0, "target_um": 40.0, "ramp_s": 0.004},
        {"seconds": 0.02, "seed": 3, "sensor": {"noise_nm_rms": 20.0}},
        40.0,
    ),
}

_CHILD = textwrap.dedent(
    """
    import sys
    import numpy as np
    from rtctl.config import RtctlConfig, load_config
    from rtctl.kernels.closedloop import closed_loop
    from rtctl.physics.reference import Trajectory
    from rtctl.schema import build
    from rtctl.physics.sim import SimConfig, simulate

    # Under NUMBA_DISABLE_JIT the decorator hands back the plain Python function.
    assert not hasattr(closed_loop, "py_func"), "JIT is not disabled in the child"
    cfg = load_config({cfg!r})
    traj = build(Trajectory, {traj!r})
    sim = build(SimConfig, {sim!r})
    np.save(sys.argv[1], simulate(cfg, traj, sim).trace)
    """
)


@pytest.mark.skipif(numba.config.DISABLE_JIT, reason="this process must run compiled kernels")
@pytest.mark.parametrize("name", list(SCENARIOS))
def test_compiled_closed_loop_equals_python(name: str, tmp_path: Path) -> None:
    cfg_data, traj_data, sim_data, peak_um = SCENARIOS[name]
    assert hasattr(closed_loop, "py_func")  # a numba dispatcher in this process
    cfg = load_config(cfg_data)
    traj, sim = build(Trajectory, traj_data), build(SimConfig, sim_data)
    compiled = simulate(cfg, traj, sim).trace

    out = tmp_path / "python_trace.npy"
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    child = _CHILD.format(cfg=cfg_data, traj=traj_data, sim=sim_data)
    proc = run_python(child, str(out), env=env, timeout_s=120)
    assert proc.returncode == 0, proc.stderr
    python = np.load(out)

    assert python.shape == compiled.shape == (round(sim.seconds * 20000), len(TRACE_COLUMNS))
    # The run does something: the tip reaches the trajectory's peak, the voltage is volts.
    x = compiled[:, TRACE_COLUMNS.index("x_m")]
    u = compiled[:, TRACE_COLUMNS.index("u_v")]
    assert 0.95 * peak_um < np.max(np.abs(x)) * 1e6 < 1.05 * peak_um
    assert 0.5 < np.max(np.abs(u)) < 60.0  # holding 40 um takes ~30 V
    for j, col in enumerate(TRACE_COLUMNS):
        scale = np.max(np.abs(compiled[:, j]))
        err = np.max(np.abs(compiled[:, j] - python[:, j]))
        assert err <= 1e-9 * scale, f"{col}: max |jit - python| = {err:g} (scale {scale:g})"
