"""Python replica of closed_loop + real_beam_tick for analysis (hooks, logging)."""
import math, sys
import numpy as np
from rtctl.config import load_config, load_model
from rtctl.physics.controller import gain_array
from rtctl.kernels import tick as T, beam as B, simplant as SP, plant as P, observer as OB, smc as SM, reference as RF
from rtctl.kernels.layout import *
from rtctl.physics.model import modal_model
from rtctl.physics.reference import Trajectory, reference_array, reference_pair
from rtctl.physics.sim import SimConfig, DisturbanceConfig
from rtctl.physics.simenv import beam_array, beam_state, environment_array
from rtctl.physics.metrics import error_figures

def pf(f):
    return getattr(f, "py_func", f)

reference_at = RF.reference_at
drift = pf(P.drift)
def rk4_step(x, v, u, h, m):
    a1 = drift(x, v, m) + m[M_B]*u
    x2 = x + 0.5*h*v; v2 = v + 0.5*h*a1
    a2 = drift(x2, v2, m) + m[M_B]*u
    x3 = x + 0.5*h*v2; v3 = v + 0.5*h*a2
    a3 = drift(x3, v3, m) + m[M_B]*u
    x4 = x + h*v3; v4 = v + h*a3
    a4 = drift(x4, v4, m) + m[M_B]*u
    return x + h/6*(v + 2*v2 + 2*v3 + v4), v + h/6*(a1 + 2*a2 + 2*a3 + a4)

observe = T.observe
limit_voltage = SM.limit_voltage

def _issued(obs, age):
    return obs[O_HIST + min(age, O_HIST_N) - 1]

def _ring_push(obs, base, value):
    obs[base+1:base+O_RB_RING_N] = obs[base:base+O_RB_RING_N-1].copy()
    obs[base] = value

def _ring_at(obs, base, n, f):
    a = obs[base+n]
    if f > 0: return (1-f)*a + f*obs[base+n+1]
    return a

def _mode_step(obs, k, q, volts, c):
    z0 = obs[k]; z1 = obs[k+1]
    z0n = c[q]*z0 + c[q+1]*z1 + c[q+4]*volts
    z1n = c[q+2]*z0 + c[q+3]*z1 + c[q+5]*volts
    obs[k] = z0n; obs[k+1] = z1n
    return z0n, z1n

def _higher_modes_step(obs, volts, c):
    tip = 0.0
    for j in range(C_HM_MAX):
        q = C_HM + C_HM_STRIDE*j
        tip += _mode_step(obs, O_RB_ZS + 2*j, q, volts, c)[0]
    _ring_push(obs, O_RB_ZH, tip)

def _shape_step(obs, ts, refs, c, m):
    period = c[C_DT]
    xd, vd, ad = reference_at(ts, refs)
    xm, vm, am = reference_at(ts - 0.5*period, refs)
    b1 = m[M_B]
    u_mid = (-drift(xm, vm, m) + am)/b1
    LOG.setdefault('umid', []).append(u_mid)
    u_ff = (-drift(xd, vd, m) + ad)/b1
    sx = sv = sa = 0.0
    for j in range(C_HM_MAX):
        q = C_HM + C_HM_STRIDE*j
        z0n, z1n = _mode_step(obs, O_RB_ZF + 2*j, q, u_mid, c)
        sx += z0n; sv += z1n
        sa += -c[q+6]*z1n - c[q+7]*z0n + c[q+8]*u_ff
    _ring_push(obs, O_RB_ZFH, sx)
    return xd - sx, vd - sv, ad - sa

identify = T._identify_stiffness

LOG = {}
def real_beam_tick(t, dt, y, u_prev, obs, refs, c, m, opts):
    period = c[C_DT]; delay = int(c[C_DELAY]); latency = c[C_LATENCY]
    n = int(latency); f = latency - n; g = int(c[C_GDELAY]); a = n + g
    steps = 1
    if t == 0.0 and opts.get('id2'):
        import identify_damping as id2; id2.EXTRA.clear()
    restart = obs[O_RB_READY] == 0.0
    _higher_modes_step(obs, _issued(obs, delay+1), c)
    xd, vd, ad = _shape_step(obs, t + delay*period, refs, c, m)
    yc = y - _ring_at(obs, O_RB_ZH, n, f)
    held = (1-f)*_issued(obs, n+1+delay) + f*_issued(obs, n+2+delay)
    if restart:
        for i in range(O_RB_RING_N): obs[O_RB_YH+i] = yc
        obs[O_RB_XM] = yc; obs[O_RB_VM] = 0; obs[O_RB_SK] = 0; obs[O_RB_SKV] = 0
        obs[O_RB_PSK] = 0; obs[O_RB_EPS] = 0; obs[O_RB_YPREV] = yc; obs[O_RB_TICKS] = 0
    else:
        _ring_push(obs, O_RB_YH, yc)
    obs[O_RB_READY] = 1.0
 
    mu_a = m[M_MU]
    if opts.get("id2"):
        import identify_damping as id2
        id2.identify2(obs, yc, held, c, m, opts)
        mu_a = m[M_MU]*(1 + id2.EXTRA["dh"])
    elif c[C_ID_RATE] > 0 and not opts.get("noid"):
        identify(obs, yc, held, c, m)
    wn2 = m[M_WN2]
    ma = (mu_a, m[M_MU1], wn2 + obs[O_RB_KHAT]*wn2, m[M_K1], m[M_K2], m[M_B])
    yf = yc
    if c[C_NFIR] > 1.0 and not opts.get("nofir"):
        yf = 0.0; ref_f = 0.0; ref_g = 0.0
        for i in range(C_FIR_MAX):
            tap = c[C_FIR+i]
            xr = reference_at(t - (latency+i)*period, refs)[0]
            xr -= _ring_at(obs, O_RB_ZFH, n+i+delay, f)
            if i == g: ref_g = xr
            yf += tap*obs[O_RB_YH+i]
            ref_f += tap*xr
        yf += ref_g - ref_f
    held_f = (1-f)*_issued(obs, a+1+delay) + f*_issued(obs, a+2+delay)
    v_hat = observe(obs, yf, held_f, dt, c, ma)
    x = yf; v = v_hat
    if f > 0: x, v = rk4_step(x, v, _issued(obs, a+1+delay), f*period, ma)
    v_sample = v
    for age in range(a+delay, 0, -1):
        x, v = rk4_step(x, v, _issued(obs, age), period, ma)
        if age == a + delay - g + 1: v_sample = v
    lam = c[C_LAMBDA]
    e = x - xd; e_dot = v - vd
    integral = obs[O_RB_INT] + c[C_LI]*period*e
    s = e_dot + lam*e + integral
    sat = max(-1.0, min(1.0, s/c[C_PHI]))
    u = (-drift(x, v, ma) + ad - lam*e_dot - c[C_LI]*e - c[C_K]*sat)/c[C_BHAT]
    if opts.get("mid"):
        ts = t + delay*period
        xa, va, aa = reference_at(ts, refs)
        xb, vb, ab = reference_at(ts + opts["mid"]*period, refs)
        u += ((-drift(xb, vb, ma) + ab) - (-drift(xa, va, ma) + aa))/c[C_BHAT]
    xd0 = reference_at(t, refs)[0]
    volts, flags = limit_voltage(u, u_prev, c)
    if not flags & F_CLAMPED: obs[O_RB_INT] = integral
    LOG.setdefault("xpred", []).append(x); LOG.setdefault("xdpred", []).append(xd)
    LOG.setdefault("yf", []).append(yf); LOG.setdefault("vhat", []).append(v_hat)
    LOG.setdefault("khat", []).append(obs[O_RB_KHAT]); LOG.setdefault("int", []).append(obs[O_RB_INT])
    LOG.setdefault("yc", []).append(yc); LOG.setdefault("vpred", []).append(v); LOG.setdefault("sx", []).append(obs[O_RB_ZFH])
    return volts, s, xd0, v_sample, flags

TABLE3 = ((20.0, 2500.0, 5.6), (30.0, 2630.0, 4.3), (40.0, 2700.0, 1.8), (60.0, 2800.0, 3.1), (95.0, 2500.0, 4.9))

def run(cfg, plant, traj, seconds=0.3, dist=False, tick=None, opts=None, use_jit=False):
    opts = opts or {}
    LOG.clear()
    sim = SimConfig(seconds=seconds, disturbance=DisturbanceConfig(amplitude_v=0.5, freq_rad_s=1000.0) if dist else DisturbanceConfig())
    model = modal_model(cfg.model); pm = modal_model(plant)
    refs = reference_pair(reference_array(traj, cfg.loop.rate_hz, "trajectory"))
    beam = beam_state(pm, traj.offset_um*1e-6)
    pmm = tuple(pm.kernel_array()); px = beam_array(pm, cfg.loop.dt_s, sim)
    mm = tuple(model.kernel_array()); c = tuple(gain_array(cfg, model))
    env = environment_array(cfg, sim, pm)
    obs = np.zeros(O_SIZE)
    dt = c[C_DT]; substeps = int(env[S_SUBSTEPS]); delay = int(env[S_DELAY]); latency = env[S_LATENCY]
    nav = int(env[S_AVERAGE])
    u_prev = 0.0; applied = 0.0
    N = round(seconds/dt)
    tr = np.zeros((N, 8))
    tick = tick or real_beam_tick
    for k in range(N):
        t = k*dt
        x = B.beam_tip(beam, px)
        B.sensor_push(beam, x)
        y = SP.sensor_sample(B.sensor_value(beam, latency, nav), env[S_NOISE], env[S_RESOLUTION])
        if use_jit:
            u, s, xd, vh, fl = T.control_tick(t, dt, y, applied, u_prev, obs, refs, c, mm)
        else:
            u, s, xd, vh, fl = tick(t, dt, y, u_prev, obs, refs, c, mm, opts)
        T.push_output(obs, u)
        applied = B.output_delay(beam, u, delay)
        u_prev = u
        tr[k] = (t, x, xd, u, y, beam[B_X], beam[B_V], x - beam[B_X])
        B.beam_period(beam, SP.amplifier_target(applied, env[S_GAIN_RATIO], env[S_OUT_LIMIT]),
                      SP.disturbance(env[S_DIST_AMP], env[S_DIST_FREQ], env[S_DIST_OFFSET], t + 0.5*dt),
                      dt, substeps, pmm, px)
    e = error_figures(tr[:,0], tr[:,1]-tr[:,2], traj, seconds)
    return e.peak_pct, tr, {k: np.array(v) for k, v in LOG.items()}

def rcfg(**rb):
    return load_config({"model": {"modes": 3, "sensor": {"latency_samples": 2.0}}, "controller": {"real_beam": rb}})
PLANT_R = load_model("examples/plant-real-beam.toml")
