"""The unpaced closed loop: controller ticks against the simulated plant, as fast as possible.

Sensor (resolution, noise), amplifier (gain error, saturation), computation delay and a
matched disturbance sit between the controller and the plant exactly where the rig has
them, so the same control_tick sees the same kind of signals.
"""

from __future__ import annotations

import numpy as np

from rtctl.kernels.frozen import freeze_gains, freeze_model
from rtctl.kernels.jit import kernel
from rtctl.kernels.layout import (
    C_DT,
    S_DELAY,
    S_DIST_AMP,
    S_DIST_FREQ,
    S_DIST_OFFSET,
    S_GAIN_RATIO,
    S_NOISE,
    S_OUT_LIMIT,
    S_RESOLUTION,
    S_SUBSTEPS,
)
from rtctl.kernels.plant import plant_step
from rtctl.kernels.simplant import plant_volts, sensor_sample
from rtctl.kernels.tick import control_tick

__all__ = ["TRACE_COLUMNS", "TRACE_UNITS", "closed_loop"]

# Trace columns and their units (the order is the kernel's row layout).
TRACE_UNITS = {
    "t_s": "s",
    "x_m": "m",
    "v_m_s": "m/s",
    "y_m": "m",
    "xd_m": "m",
    "v_hat_m_s": "m/s",
    "u_v": "V",
    "s_m_s": "m/s",
    "applied_v": "V",
    "flags": "F_* bits of rtctl.kernels.layout",
}
TRACE_COLUMNS = tuple(TRACE_UNITS)


@kernel
def closed_loop(
    n_ticks: int,
    plant_state: np.ndarray,
    plant_m: np.ndarray,
    model_m: np.ndarray,
    c: np.ndarray,
    refs: np.ndarray,
    env: np.ndarray,
    obs: np.ndarray,
    seed: int,
    trace: np.ndarray,
) -> None:
    """Run ``n_ticks`` samples; row k of ``trace`` holds TRACE_COLUMNS at t = k dt."""
    np.random.seed(seed)
    pm = freeze_model(plant_m)
    mm = freeze_model(model_m)
    cc = freeze_gains(c)
    dt = cc[C_DT]
    substeps = int(env[S_SUBSTEPS])
    delay = int(env[S_DELAY])
    u_prev = 0.0  # last controller output
    applied = 0.0  # plant voltage (as commanded) over the last interval
    pending = 0.0  # output waiting for the one-sample delay
    for k in range(n_ticks):
        t = k * dt
        x = plant_state[0]
        y = sensor_sample(x, env[S_NOISE], env[S_RESOLUTION])
        u, s, xd, v_hat, flags = control_tick(t, dt, y, applied, u_prev, obs, refs, cc, mm)
        if delay == 0:
            applied = u
        else:
            applied = pending
            pending = u
        u_prev = u
        volts = plant_volts(
            applied,
            env[S_GAIN_RATIO],
            env[S_OUT_LIMIT],
            env[S_DIST_AMP],
            env[S_DIST_FREQ],
            env[S_DIST_OFFSET],
            t + 0.5 * dt,
        )
        row = trace[k]
        row[0] = t
        row[1] = x
        row[2] = plant_state[1]
        row[3] = y
        row[4] = xd
        row[5] = v_hat
        row[6] = u
        row[7] = s
        row[8] = applied
        row[9] = flags
        plant_step(plant_state, volts, dt, substeps, pm)
