"""Stability margins of the sampled loop: the configured controller on the configured plant.

The loop is linearised about points of its own steady state on a trajectory (frozen in
time: the beam's tangent stiffness and damping, and the controller's Jacobian, at each
point):

* the controller is the compiled tick itself. Its Jacobian, with respect to its state
  (observer, past samples, the record of issued outputs) and to the sample, is taken by
  central differences of ``control_tick``. What is analysed is what runs.
* the plant is mode 1 linearised about the beam's state there, plus the linear higher
  modes, and the amplifier's pole. All are discretised exactly for a held output (matrix
  exponential). The output delay is a shift register. The sensor is an FIR on the tip's
  past: its latency interpolation and moving average, weights taken from the beam kernel.

Breaking the loop at the output, L(z) = -C(z) P(z). Reported, the worst over the points:

* the gain margin (the factor on L at a -180 degree crossing with |L| < 1);
* the phase margin at each gain crossover;
* the delay margin in samples (the phase margin over the crossover frequency): how much
  extra, uncompensated latency the loop tolerates;
* the peak sensitivity max |1 / (1 + L)|;
* the closed loop's spectral radius (below 1: stable at that point).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from rtctl.config import ModelConfig, RtctlConfig
from rtctl.errors import RtctlError, SimulationError
from rtctl.kernels import layout
from rtctl.kernels.beam import sensor_value
from rtctl.kernels.closedloop import TRACE_COLUMNS, closed_loop
from rtctl.kernels.jit import kernel
from rtctl.kernels.tick import control_tick, push_output
from rtctl.physics.controller import gain_array
from rtctl.physics.model import ModalModel, modal_model
from rtctl.physics.reference import Trajectory, reference_array, reference_pair
from rtctl.physics.sim import SimConfig
from rtctl.physics.simenv import beam_array, beam_state, environment_array, expm
from rtctl.schema import replace

__all__ = [
    "MIN_DELAY_MARGIN_SAMPLES",
    "LoopMargins",
    "PointMargins",
    "loop_margins",
    "margin_warning",
]

MIN_DELAY_MARGIN_SAMPLES = 1.0  # under this, one unmodelled sample of latency destabilises

_FREQ_POINTS = 6000
_SETTLE_S = 0.02  # the steady state the loop is linearised on starts after this


@dataclass(frozen=True)
class PointMargins:
    """The margins of the loop frozen at one point of its steady state."""

    t_s: float
    tip_um: float
    gain_margin_db: float  # inf: no -180 degree crossing with |L| < 1
    gain_margin_freq_rad_s: float
    phase_margin_deg: float  # inf: |L| never crosses 1
    crossover_rad_s: float
    delay_margin_samples: float
    peak_sensitivity: float
    peak_sensitivity_freq_rad_s: float
    spectral_radius: float  # of the frozen closed loop; >= 1: unstable there

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0


@dataclass(frozen=True)
class LoopMargins:
    """The worst margins over the points of one trajectory's steady state."""

    trajectory: dict[str, Any]
    gain_margin_db: float
    phase_margin_deg: float
    delay_margin_samples: float
    peak_sensitivity: float
    spectral_radius: float
    points: tuple[PointMargins, ...] = field(default=())

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["stable"] = self.stable
        return d


@kernel
def _controller_step(
    t: float, dt: float, y: float, obs: np.ndarray, refs: np.ndarray, c: Any, m: Any
) -> float:
    """One tick of the controller as the closed loop runs it: returns the output and
    leaves ``obs`` in its next state."""
    delay = int(c[layout.C_DELAY])
    applied = obs[layout.O_HIST + delay]  # what acted on the beam since the last sample
    u, _, _, _, _ = control_tick(t, dt, y, applied, obs[layout.O_HIST], obs, refs, c, m)
    push_output(obs, u)
    return float(u)


@kernel
def _sensor_weight(lag: int, latency: float, n_average: int) -> float:
    """The weight of the tip ``lag`` samples back in what the sensor reports."""
    b = np.zeros(layout.B_SIZE)
    b[layout.B_COUNT] = layout.B_RING_N
    b[layout.B_RING + (layout.B_RING_N - 1 - lag) % layout.B_RING_N] = 1.0
    return float(sensor_value(b, latency, n_average))


def _state_indices(c: np.ndarray) -> list[int]:
    """The observer slots that are loop states: not the ready flags, counters and the
    coast's records (never read by a tick on time), not the real-beam design's identified
    stiffness (a parameter estimate adapting over 10 ms, frozen like the beam's own
    coefficients), and none of that design's slots when the tick does not use them."""
    skip = {layout.O_READY, layout.O_PEAK, layout.O_COAST_MISS, layout.O_AGE, layout.O_AGE_SET}
    skip |= {layout.O_RB_KHAT, layout.O_RB_READY, layout.O_RB_TICKS}
    if c[layout.C_DESIGN] == 0.0:
        skip.update(range(layout.O_RB, layout.O_HIST))
    return [i for i in range(layout.O_SIZE) if i not in skip]


def _controller_jacobian(
    t: float, dt: float, y: float, obs: np.ndarray, refs: np.ndarray, c: np.ndarray, m: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(Ac, Bc, Cc, Dc) of z' = Ac z + Bc y, u = Cc z + Dc y about (obs, y)."""
    idx = _state_indices(c)
    n = len(idx)
    # Central differences, each slot by a millionth of its value or a floor in its unit
    # (volts for the output record, metres or m/s elsewhere).
    floors = np.array([1e-5 if i >= layout.O_HIST else 1e-10 for i in idx])
    steps = np.maximum(1e-6 * np.abs(obs[idx]), floors)
    ac = np.zeros((n, n))
    cc = np.zeros(n)

    def run(o: np.ndarray, sample: float) -> tuple[np.ndarray, float]:
        work = o.copy()
        u = _controller_step(t, dt, sample, work, refs, c, m)
        return work[idx], u

    for j, i in enumerate(idx):
        hi, lo = obs.copy(), obs.copy()
        hi[i] += steps[j]
        lo[i] -= steps[j]
        z_hi, u_hi = run(hi, y)
        z_lo, u_lo = run(lo, y)
        ac[:, j] = (z_hi - z_lo) / (2 * steps[j])
        cc[j] = (u_hi - u_lo) / (2 * steps[j])
    dy = 1e-10
    z_hi, u_hi = run(obs, y + dy)
    z_lo, u_lo = run(obs, y - dy)
    return ac, (z_hi - z_lo) / (2 * dy), cc, (u_hi - u_lo) / (2 * dy)


def _beam_linear(
    plant: ModalModel, pm: np.ndarray, beam: np.ndarray, cfg: RtctlConfig, sim: SimConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C) of the beam linearised about its state, discretised over one period for
    a held output: x_{k+1} = A x_k + B u_k, tip_k = C x_k."""
    x, v = beam[layout.B_X], beam[layout.B_V]
    mu, mu1, wn2 = pm[layout.M_MU], pm[layout.M_MU1], pm[layout.M_WN2]
    k1, k2 = pm[layout.M_K1], pm[layout.M_K2]
    dfdx = -2.0 * mu1 * x * v - wn2 - 3.0 * k1 * x**2 - 5.0 * k2 * x**4
    dfdv = -(mu + mu1 * x**2)
    modes = plant.higher_modes
    amp = 2.0 * math.pi * sim.amplifier_bandwidth_hz
    n = 2 + 2 * len(modes) + (1 if amp > 0 else 0)
    a = np.zeros((n, n))
    b_in = np.zeros(n)  # where the commanded voltage enters (x gain ratio)
    a[0, 1] = 1.0
    a[1, 0], a[1, 1] = dfdx, dfdv
    drive = [(1, pm[layout.M_B])]
    for j, mode in enumerate(modes):
        w = mode.freq_rad_s
        k = 2 + 2 * j
        a[k, k + 1] = 1.0
        a[k + 1, k] = -(w**2)
        a[k + 1, k + 1] = -2.0 * mode.damping_ratio * w
        drive.append((k + 1, mode.b_tip_m_s2_per_v))
    g = sim.amplifier_gain_ratio
    if amp > 0:
        va = n - 1
        a[va, va] = -amp
        b_in[va] = amp * g
        for row, gain in drive:
            a[row, va] = gain
    else:
        for row, gain in drive:
            b_in[row] = gain * g
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n] = a
    aug[:n, n] = b_in
    phi = expm(aug * cfg.loop.dt_s)
    c_tip = np.zeros(n)
    c_tip[0] = 1.0
    for j in range(len(modes)):
        c_tip[2 + 2 * j] = 1.0
    return phi[:n, :n], phi[:n, n], c_tip


def _sensor_fir(plant: ModalModel) -> np.ndarray:
    """The sensor's weights on the tip's past, newest first."""
    lags = math.ceil(plant.sensor_latency_samples) + plant.moving_average_values + 3
    w = np.array(
        [
            _sensor_weight(k, plant.sensor_latency_samples, plant.moving_average_values)
            for k in range(lags)
        ]
    )
    return np.trim_zeros(w, "b") if np.any(w) else np.array([1.0])


def _plant_state_space(
    a: np.ndarray, b: np.ndarray, c: np.ndarray, fir: np.ndarray, delay: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The plant from the issued output u_k to the sample y_{k+1}, as one state space:
    the delay register, the beam, then the tip's past for the sensor FIR.
    Returns (Ap, Bp, Cp, Dp) with y_k = Cp s_k (Dp = 0: a sample sees no output of its
    own tick)."""
    nb = a.shape[0]
    nh = len(fir) - 1
    n = delay + nb + nh
    ap = np.zeros((n, n))
    bp = np.zeros(n)
    cp = np.zeros(n)
    beam = slice(delay, delay + nb)
    # delay register: q0 is the output that acts now; u_k enters at the end.
    if delay > 0:
        for i in range(delay - 1):
            ap[i, i + 1] = 1.0
        bp[delay - 1] = 1.0
        ap[beam, 0] = b  # the beam is driven by the oldest entry
    else:
        bp[beam] = b
    ap[beam, beam] = a
    # tip history: h0 = tip_k (stored as the beam advances), h_i = tip_{k-i}
    h0 = delay + nb
    if nh > 0:
        ap[h0, beam] = c
        for i in range(1, nh):
            ap[h0 + i, h0 + i - 1] = 1.0
    cp[beam] = fir[0] * c
    for i in range(nh):
        cp[h0 + i] = fir[i + 1]
    return ap, bp, cp, np.zeros(1)


def _freq_response(
    a: np.ndarray, b: np.ndarray, c: np.ndarray, d: float, z: np.ndarray
) -> np.ndarray:
    """c (zI - a)^-1 b + d at each z (batched solves: shift registers make ``a``
    defective, so no eigendecomposition)."""
    n = a.shape[0]
    out = np.empty(len(z), dtype=complex)
    for start in range(0, len(z), 1000):
        zz = z[start : start + 1000]
        m = zz[:, None, None] * np.eye(n)[None] - a[None]
        x = np.linalg.solve(m, np.broadcast_to(b.astype(complex), (len(zz), n))[..., None])
        out[start : start + 1000] = x[..., 0] @ c + d
    return out


def _point(
    t: float,
    cfg: RtctlConfig,
    sim: SimConfig,
    plant: ModalModel,
    obs: np.ndarray,
    beam: np.ndarray,
    y: float,
    refs: np.ndarray,
    c: np.ndarray,
    m: np.ndarray,
) -> PointMargins:
    dt = cfg.loop.dt_s
    ac, bc, cc, dc = _controller_jacobian(t, dt, y, obs, refs, c, m)
    pa, pb, pc = _beam_linear(plant, plant.kernel_array(), beam, cfg, sim)
    ap, bp, cp, _ = _plant_state_space(
        pa, pb, pc, _sensor_fir(plant), cfg.loop.computation_delay_samples
    )
    # The frozen closed loop: y_k = Cp s_k; u_k = Cc z_k + Dc y_k; s' = Ap s + Bp u.
    ns, nc = ap.shape[0], ac.shape[0]
    big = np.zeros((ns + nc, ns + nc))
    big[:ns, :ns] = ap + dc * np.outer(bp, cp)
    big[:ns, ns:] = np.outer(bp, cc)
    big[ns:, :ns] = np.outer(bc, cp)
    big[ns:, ns:] = ac
    radius = float(np.max(np.abs(np.linalg.eigvals(big))))
    theta = np.geomspace(1e-4, math.pi * (1 - 1e-9), _FREQ_POINTS)
    z = np.exp(1j * theta)
    p_resp = _freq_response(ap, bp, cp, 0.0, z)
    c_resp = _freq_response(ac, bc, cc, dc, z)
    loop = -c_resp * p_resp
    return _margins_of(t, float(beam[layout.B_X]), theta, loop, dt, radius)


def _margins_of(
    t: float, tip_m: float, theta: np.ndarray, loop: np.ndarray, dt: float, radius: float
) -> PointMargins:
    mag = np.abs(loop)
    phase = np.unwrap(np.angle(loop))
    # Gain crossovers: |L| crosses 1.
    pm_deg, wc, dm = math.inf, math.nan, math.inf
    above = mag >= 1.0
    for i in np.nonzero(above[:-1] != above[1:])[0]:
        f = (1.0 - mag[i]) / (mag[i + 1] - mag[i])
        th = theta[i] + f * (theta[i + 1] - theta[i])
        ph = phase[i] + f * (phase[i + 1] - phase[i])
        # The angle from -180 degrees, and how far a pure delay (which turns L clockwise
        # by th per sample) must turn this crossover to reach it.
        distance = abs(math.remainder(ph + math.pi, 2 * math.pi))
        if math.degrees(distance) < pm_deg:
            pm_deg, wc = math.degrees(distance), th / dt
        dm = min(
            dm, math.fmod(math.fmod(ph + math.pi, 2 * math.pi) + 2 * math.pi, 2 * math.pi) / th
        )
    # Phase crossovers: the phase crosses -180 degrees (mod 360) with |L| < 1.
    gm_db, wg = math.inf, math.nan
    wrapped = np.angle(-loop)  # 0 where L crosses the negative real axis
    for i in np.nonzero(np.sign(wrapped[:-1]) != np.sign(wrapped[1:]))[0]:
        if abs(wrapped[i] - wrapped[i + 1]) > math.pi:  # a wrap, not a crossing
            continue
        f = wrapped[i] / (wrapped[i] - wrapped[i + 1])
        g = mag[i] + f * (mag[i + 1] - mag[i])
        if 0.0 < g < 1.0 and -20 * math.log10(g) < gm_db:
            gm_db, wg = -20 * math.log10(g), (theta[i] + f * (theta[i + 1] - theta[i])) / dt
    sens = np.abs(1.0 / (1.0 + loop))
    k = int(np.argmax(sens))
    return PointMargins(
        t_s=t,
        tip_um=tip_m * 1e6,
        gain_margin_db=gm_db,
        gain_margin_freq_rad_s=wg,
        phase_margin_deg=pm_deg,
        crossover_rad_s=wc,
        delay_margin_samples=dm,
        peak_sensitivity=float(sens[k]),
        peak_sensitivity_freq_rad_s=float(theta[k] / dt),
        spectral_radius=radius,
    )


def loop_margins(
    cfg: RtctlConfig,
    traj: Trajectory,
    plant_cfg: ModelConfig | None = None,
    sim: SimConfig | None = None,
    points: int = 8,
) -> LoopMargins:
    """The worst margins of the loop over ``points`` instants of one reference period of
    its steady state (the plant defaults to the controller's own model)."""
    sim = sim or SimConfig()
    plant = modal_model(plant_cfg or cfg.model)
    model = modal_model(cfg.model)
    # The operating point comes from the loop on mode 1 of its own model: defined even
    # where the configured plant (or a model with higher modes) would not hold it.
    nominal = modal_model(replace(cfg.model, {"modes": 1, "higher_modes": []}))
    c = gain_array(cfg, model)
    m = model.kernel_array()
    refs = reference_pair(reference_array(traj, cfg.loop.rate_hz, "trajectory"))
    dt = cfg.loop.dt_s
    period_s = 2 * math.pi / traj.freq_rad_s if traj.kind == "sine" else 0.0
    ticks = [round((_SETTLE_S + traj.ramp_s + period_s * i / points) / dt) for i in range(points)]
    results = []
    for k in ticks:
        obs, beam, y = _state_at(k, cfg, traj, nominal, c, refs)
        results.append(_point(k * dt, cfg, sim, plant, obs, beam, y, refs, c, m))
    return LoopMargins(
        trajectory={
            "kind": traj.kind,
            "amplitude_um": traj.amplitude_um,
            "freq_rad_s": traj.freq_rad_s,
        },
        gain_margin_db=min(p.gain_margin_db for p in results),
        phase_margin_deg=min(p.phase_margin_deg for p in results),
        delay_margin_samples=min(p.delay_margin_samples for p in results),
        peak_sensitivity=max(p.peak_sensitivity for p in results),
        spectral_radius=max(p.spectral_radius for p in results),
        points=tuple(results),
    )


def _state_at(
    k: int, cfg: RtctlConfig, traj: Trajectory, model: ModalModel, c: np.ndarray, refs: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """The controller's state before tick k, the beam then, and the sample of tick k, on
    the nominal loop: the controller on its own model (noise-free, ideal amplifier). The
    operating point is then defined even where the configured plant would diverge, and it
    is the trajectory the loop is meant to follow."""
    quiet = SimConfig(seconds=(k + 1) * cfg.loop.dt_s)
    pm, xm = model.kernel_array(), beam_array(model, cfg.loop.dt_s, quiet)
    env = environment_array(cfg, quiet, model)
    start_m = traj.offset_um * 1e-6
    obs = np.zeros(layout.O_SIZE)
    beam = beam_state(model, start_m)
    trace = np.zeros((k, len(TRACE_COLUMNS)))
    closed_loop(k, beam, pm, xm, pm, c, refs, env, obs, 0, trace)
    probe = np.zeros((k + 1, len(TRACE_COLUMNS)))
    spare = np.zeros(layout.O_SIZE)
    closed_loop(k + 1, beam_state(model, start_m), pm, xm, pm, c, refs, env, spare, 0, probe)
    if not np.all(np.isfinite(probe[:, 1])):
        raise SimulationError(
            "the controller does not hold its own model's trajectory: no operating point"
        )
    return obs, beam, float(probe[k, TRACE_COLUMNS.index("y_m")])


def margin_warning(cfg: RtctlConfig, traj: Trajectory, plant: ModelConfig | None) -> str | None:
    """A warning when the loop's delay margin on ``traj`` is under one sample (or it is
    unstable there); None when it is fine or cannot be judged (not a sine)."""
    if traj.kind != "sine":
        return None
    if plant is None and cfg.model.mode_count >= 2:
        # A beam known to have mode 2 has mode 3 too: judge the loop with it (derived).
        plant = replace(cfg.model, {"modes": max(3, cfg.model.mode_count)})
    try:
        m = loop_margins(cfg, traj, plant, points=2)
    except RtctlError:
        return None
    if not m.stable:
        return (
            f"the loop is predicted unstable on this plant (spectral radius "
            f"{m.spectral_radius:.3f}); see rtctl margins"
        )
    if m.delay_margin_samples < MIN_DELAY_MARGIN_SAMPLES:
        return (
            f"the loop's delay margin is {m.delay_margin_samples:.2f} samples, under one: an "
            "unmodelled sample of latency would destabilise it (rtctl margins)"
        )
    return None
