"""Compute per tick of the real_beam tick alone: 6000 ticks on the recorded samples of a
closed-loop run on plant R (95 um @ 2500 rad/s), frozen gain and model tuples as the
paced loop passes them; the median of 15 runs (docs/controller.md "Compute")."""
import time
import numpy as np
import numba
from rtctl.config import load_config, load_model
from rtctl.physics.controller import gain_array
from rtctl.kernels.frozen import freeze_gains, freeze_model
from rtctl.kernels.layout import O_SIZE
from rtctl.kernels.tick import control_tick, push_output
from rtctl.physics.model import modal_model
from rtctl.physics.reference import Trajectory, reference_array, reference_pair
from rtctl.physics.sim import SimConfig, simulate

cfg = load_config({"model": {"modes": 3, "sensor": {"latency_samples": 2.0}}})
plant = load_model("examples/plant-real-beam.toml")
traj = Trajectory(amplitude_um=95.0, freq_rad_s=2500.0)
tr = simulate(cfg, traj, SimConfig(seconds=0.3), plant).trace
ys = np.ascontiguousarray(tr[-6000:, 3])
model = modal_model(cfg.model)
c = freeze_gains(gain_array(cfg, model))
m = freeze_model(model.kernel_array())
refs = reference_pair(reference_array(traj, cfg.loop.rate_hz, "trajectory"))

@numba.njit(cache=False)
def run(ys, obs, refs, c, m, t0, dt):
    acc = 0.0
    u = 0.0
    for k in range(ys.shape[0]):
        u, s, xd, v, fl = control_tick(t0 + k * dt, dt, ys[k], u, u, obs, refs, c, m)
        push_output(obs, u)
        acc += u
    return acc

dt = cfg.loop.dt_s
obs = np.zeros(O_SIZE)
run(ys, obs, refs, c, m, 0.0, dt)
times = []
for _ in range(15):
    obs = np.zeros(O_SIZE)
    t = time.perf_counter()
    run(ys, obs, refs, c, m, 0.0, dt)
    times.append((time.perf_counter() - t) / len(ys))
print(f"real_beam tick: median {np.median(times) * 1e6:.3f} us per tick (min {min(times) * 1e6:.3f})")
