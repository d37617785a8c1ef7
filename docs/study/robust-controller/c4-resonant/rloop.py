"""Python replica of real_beam_tick (c3-limits/pyloop.py) with a resonant (internal-model)
term at the reference's fundamental in the sliding surface, for the gain choice.

opts: kr (1/s, 0: none), li (integral gain override), phase (rad, lead of the resonant's
input: e cos + e_dot/w0 sin)."""
import math, sys
sys.path.insert(0, "docs/study/robust-controller/c3-limits"); sys.path.insert(0, "bench")
import numpy as np
import pyloop as PL
from pyloop import *  # noqa

def tick(t, dt, y, u_prev, obs, refs, c, m, opts):
    period = c[C_DT]; delay = int(c[C_DELAY]); latency = c[C_LATENCY]
    n = int(latency); f = latency - n; g = int(c[C_GDELAY]); a = n + g
    restart = obs[O_RB_READY] == 0.0
    PL._higher_modes_step(obs, PL._issued(obs, delay+1), c)
    xd, vd, ad = PL._shape_step(obs, t + delay*period, refs, c, m)
    al = opts.get("alpha", 1.0)
    if al != 1.0:
        xr, vr, ar = reference_at(t + delay*period, refs)
        xd, vd, ad = xr - al*(xr - xd), vr - al*(vr - vd), ar - al*(ar - ad)
        obs[O_RB_ZFH] *= al
    yc = y - PL._ring_at(obs, O_RB_ZH, n, f)
    held = (1-f)*PL._issued(obs, n+1+delay) + f*PL._issued(obs, n+2+delay)
    if restart:
        for i in range(O_RB_RING_N): obs[O_RB_YH+i] = yc
        obs[O_RB_XM] = yc; obs[O_RB_VM] = 0; obs[O_RB_SK] = 0; obs[O_RB_SKV] = 0
        obs[O_RB_PSK] = 0; obs[O_RB_EPS] = 0; obs[O_RB_YPREV] = yc; obs[O_RB_TICKS] = 0
    else:
        PL._ring_push(obs, O_RB_YH, yc)
    obs[O_RB_READY] = 1.0
    if c[C_ID_RATE] > 0:
        PL.identify(obs, yc, held, c, m)
    wn2 = m[M_WN2]
    ma = (m[M_MU], m[M_MU1], wn2 + obs[O_RB_KHAT]*wn2, m[M_K1], m[M_K2], m[M_B])
    yf = 0.0; ref_f = 0.0; ref_g = 0.0
    for i in range(C_FIR_MAX):
        tap = c[C_FIR+i]
        xr = reference_at(t - (latency+i)*period, refs)[0]
        xr -= PL._ring_at(obs, O_RB_ZFH, n+i+delay, f)
        if i == g: ref_g = xr
        yf += tap*obs[O_RB_YH+i]; ref_f += tap*xr
    yf += ref_g - ref_f
    held_f = (1-f)*PL._issued(obs, a+1+delay) + f*PL._issued(obs, a+2+delay)
    v_hat = observe(obs, yf, held_f, dt, c, ma)
    x = yf; v = v_hat
    if f > 0: x, v = rk4_step(x, v, PL._issued(obs, a+1+delay), f*period, ma)
    v_sample = v
    for age in range(a+delay, 0, -1):
        x, v = rk4_step(x, v, PL._issued(obs, age), period, ma)
        if age == a + delay - g + 1: v_sample = v
    lam = c[C_LAMBDA]
    li = opts.get("li", c[C_LI])
    e = x - xd; e_dot = v - vd
    integral = obs[O_RB_INT] + li*period*e
    # resonant: q1' = kr*(cos ph e + sin ph e_dot/w0) - w0 q2, q2' = w0 q1
    kr = opts.get("kr", 0.0); w0 = opts["w0"]; ph = opts.get("phase", 0.0)
    q1 = obs[O_RES]; q2 = obs[O_RES+1]
    cw = math.cos(w0*period); sw = math.sin(w0*period)
    if opts.get("meas"):
        # the measured tip error at the sample's time, the output advanced by the latency
        ein = y - reference_at(t - latency*period, refs)[0]
        th = opts.get("lead", 1.0)*w0*(latency + delay)*period + ph + math.atan2(w0 - li/w0, lam)
    else:
        ein = math.cos(ph)*e + math.sin(ph)*e_dot/w0
        th = 0.0
    q1n = cw*q1 - sw*q2 + kr*period*ein
    q2n = sw*q1 + cw*q2
    ct = math.cos(th); st = math.sin(th)
    out = ct*q1n - st*q2n
    dout = ct*(kr*ein - w0*q2n) - st*w0*q1n
    s = e_dot + lam*e + integral + out
    sat = max(-1.0, min(1.0, s/c[C_PHI]))
    u = (-drift(x, v, ma) + ad - lam*e_dot - li*e - dout - c[C_K]*sat)/c[C_BHAT]
    xd0 = reference_at(t, refs)[0]
    volts, flags = limit_voltage(u, u_prev, c)
    if not flags & F_CLAMPED:
        obs[O_RB_INT] = integral; obs[O_RES] = q1n; obs[O_RES+1] = q2n
    PL.LOG.setdefault("khat", []).append(obs[O_RB_KHAT])
    return volts, s, xd0, v_sample, flags

# spare slots for the replica's resonant state: the end of the output record is never
# read past O_HIST_N, so use a bigger array
O_RES = O_SIZE

_orig_zeros = np.zeros
def run(cfg, plant, traj, opts, dist=False, seconds=0.3):
    opts = dict(opts); opts["w0"] = traj.freq_rad_s
    PL.np = np  # noqa
    real_O = PL.O_SIZE
    PL.O_SIZE = real_O + 2
    try:
        return PL.run(cfg, plant, traj, seconds=seconds, dist=dist, tick=tick, opts=opts)
    finally:
        PL.O_SIZE = real_O

def spectrum(tr, a, w):
    t = tr[:,0]; win = t >= t[-1] - 40*2*np.pi/w; tw = t[win]; e = (tr[:,1]-tr[:,2])[win]
    cols = [np.ones_like(tw)]
    freqs = [("d1000", 1000.0), ("w", w), ("3w", 3*w)]
    for _, f in freqs: cols += [np.cos(f*tw), np.sin(f*tw)]
    A = np.array(cols).T; cc, *_ = np.linalg.lstsq(A, e, rcond=None)
    return {nm: np.hypot(cc[1+2*i], cc[2+2*i])/(a*1e-6)*100 for i, (nm, _) in enumerate(freqs)}
