"""The unpaced closed loop: controller ticks against the simulated plant, as fast as possible.

Sensor (latency, averaging, resolution, noise), amplifier (gain error, saturation, pole),
output delay and a matched disturbance sit between the controller and the beam (its higher
modes included: rtctl.kernels.beam) exactly where the rig has them, so the same
control_tick sees the same kind of signals.
"""

from __future__ import annotations

import numpy as np

from rtctl.kernels.beam import (
    beam_period,
    beam_tip,
    beam_tip_velocity,
    output_delay,
    sensor_push,
    sensor_value,
)
from rtctl.kernels.frozen import freeze_gains, freeze_model
from rtctl.kernels.jit import kernel
from rtctl.kernels.layout import (
    B_X,
    C_DT,
    S_AVERAGE,
    S_DELAY,
    S_DIST_AMP,
    S_DIST_FREQ,
    S_DIST_OFFSET,
    S_GAIN_RATIO,
    S_LATENCY,
    S_NOISE,
    S_OUT_LIMIT,
    S_RESOLUTION,
    S_SUBSTEPS,
)
from rtctl.kernels.simplant import amplifier_target, disturbance, sensor_sample
from rtctl.kernels.tick import control_tick, push_output

__all__ = ["TRACE_COLUMNS", "TRACE_UNITS", "closed_loop"]

# Trace columns and their units (the order is the kernel's row layout).
TRACE_UNITS = {
    "t_s": "s",
    "x_m": "m (true tip: every mode)",
    "v_m_s": "m/s (true tip)",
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
    beam: np.ndarray,
    plant_m: np.ndarray,
    plant_x: np.ndarray,
    model_m: np.ndarray,
    c: np.ndarray,
    refs: np.ndarray,
    env: np.ndarray,
    obs: np.ndarray,
    seed: int,
    trace: np.ndarray,
) -> None:
    """Run ``n_ticks`` samples; row k of ``trace`` holds TRACE_COLUMNS at t = k dt.
    ``beam`` (layout B_*) is the beam's state, ``plant_x`` its higher modes and amplifier
    pole (X_*)."""
    np.random.seed(seed)
    pm = freeze_model(plant_m)
    mm = freeze_model(model_m)
    cc = freeze_gains(c)
    dt = cc[C_DT]
    substeps = int(env[S_SUBSTEPS])
    delay = int(env[S_DELAY])
    latency = env[S_LATENCY]
    n_average = int(env[S_AVERAGE])
    u_prev = 0.0  # last controller output
    applied = 0.0  # plant voltage (as commanded) over the last interval
    for k in range(n_ticks):
        t = k * dt
        x = beam_tip(beam, plant_x)
        sensor_push(beam, x)
        y = sensor_sample(sensor_value(beam, latency, n_average), env[S_NOISE], env[S_RESOLUTION])
        u, s, xd, v_hat, flags = control_tick(t, dt, y, applied, u_prev, obs, refs, cc, mm)
        push_output(obs, u)
        applied = output_delay(beam, u, delay)
        u_prev = u
        row = trace[k]
        row[0] = t
        row[1] = x
        row[2] = beam_tip_velocity(beam, plant_x)
        row[3] = y
        row[4] = xd
        row[5] = v_hat
        row[6] = u
        row[7] = s
        row[8] = applied
        row[9] = flags
        beam_period(
            beam,
            amplifier_target(applied, env[S_GAIN_RATIO], env[S_OUT_LIMIT]),
            disturbance(env[S_DIST_AMP], env[S_DIST_FREQ], env[S_DIST_OFFSET], t + 0.5 * dt),
            dt,
            substeps,
            pm,
            plant_x,
        )
        if beam[B_X] != beam[B_X]:  # NaN: the beam diverged; the rest would be NaN too
            trace[k + 1 :, 1] = np.nan
            break
