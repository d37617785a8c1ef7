"""Consistent shaping, one interval ahead; the law = shaping voltage + feedback."""
import sys; sys.path.insert(0, "docs/study/robust-controller/c3-limits")
import pyloop as PL
from pyloop import *
from shaping_consistent import dfdx

def shape3(obs, ts, refs, c, m, opts):
    """ZF state is at ts. Returns mode 1's (x, v) reference at ts and the voltage for
    [ts, ts+dt) (consistent full-tip inverse at the midpoint); steps ZF to ts + dt."""
    period = c[C_DT]
    xd, vd, ad = reference_at(ts, refs)
    xm, vm, am = reference_at(ts + 0.5*period, refs)
    b1 = m[M_B]
    sx = sv = 0.0
    X0 = V0 = S0 = Xu = Vu = Su = 0.0
    for j in range(C_HM_MAX):
        q = C_HM + C_HM_STRIDE*j; k = O_RB_ZF + 2*j
        z0 = obs[k]; z1 = obs[k+1]
        sx += z0; sv += z1
        z0e = c[q]*z0 + c[q+1]*z1; z1e = c[q+2]*z0 + c[q+3]*z1
        X0 += 0.5*(z0 + z0e); Xu += 0.5*c[q+4]
        V0 += 0.5*(z1 + z1e); Vu += 0.5*c[q+5]
        S0 += 0.5*(-c[q+6]*(z1 + z1e) - c[q+7]*(z0 + z0e))
        Su += c[q+8] - 0.5*(c[q+6]*c[q+5] + c[q+7]*c[q+4])
    fx, fv = dfdx(xm, vm, m)
    u_mid = (am - S0 - drift(xm, vm, m) + fx*X0 + fv*V0)/(b1 + Su - fx*Xu - fv*Vu)
    if opts.get("old_u"):
        u_mid = (-drift(xm, vm, m) + am)/b1
    LOG.setdefault('umid', []).append(u_mid)
    for j in range(C_HM_MAX):
        q = C_HM + C_HM_STRIDE*j
        PL._mode_step(obs, O_RB_ZF + 2*j, q, u_mid, c)
    PL._ring_push(obs, O_RB_ZFH, sx)
    return xd - sx, vd - sv, u_mid

def tick3(t, dt, y, u_prev, obs, refs, c, m, opts):
    period = c[C_DT]; delay = int(c[C_DELAY]); latency = c[C_LATENCY]
    n = int(latency); f = latency - n; g = int(c[C_GDELAY]); a = n + g
    restart = obs[O_RB_READY] == 0.0
    PL._higher_modes_step(obs, PL._issued(obs, delay+1), c)
    x1r, v1r, u_ff = shape3(obs, t + delay*period, refs, c, m, opts)
    yc = y - PL._ring_at(obs, O_RB_ZH, n, f)
    held = (1-f)*PL._issued(obs, n+1+delay) + f*PL._issued(obs, n+2+delay)
    if restart:
        for i in range(O_RB_RING_N): obs[O_RB_YH+i] = yc
        obs[O_RB_XM] = yc; obs[O_RB_VM] = 0; obs[O_RB_SK] = 0; obs[O_RB_SKV] = 0
        obs[O_RB_PSK] = 0; obs[O_RB_EPS] = 0; obs[O_RB_YPREV] = yc; obs[O_RB_TICKS] = 0
    else:
        PL._ring_push(obs, O_RB_YH, yc)
    obs[O_RB_READY] = 1.0
    if c[C_ID_RATE] > 0 and not opts.get("noid"):
        PL.identify(obs, yc, held, c, m)
    wn2 = m[M_WN2]
    ma = (m[M_MU], m[M_MU1], wn2 + obs[O_RB_KHAT]*wn2, m[M_K1], m[M_K2], m[M_B])
    yf = yc
    if c[C_NFIR] > 1.0:
        yf = 0.0; ref_f = 0.0; ref_g = 0.0
        for i in range(C_FIR_MAX):
            tap = c[C_FIR+i]
            xr = reference_at(t - (latency+i)*period, refs)[0]
            xr -= PL._ring_at(obs, O_RB_ZFH, n+i+delay, f)
            if i == g: ref_g = xr
            yf += tap*obs[O_RB_YH+i]
            ref_f += tap*xr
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
    e = x - x1r; e_dot = v - v1r
    integral = obs[O_RB_INT] + c[C_LI]*period*e
    s = e_dot + lam*e + integral
    sat = max(-1.0, min(1.0, s/c[C_PHI]))
    # feed-forward for the interval (model with khat) + feedback
    dff = drift(x1r, v1r, ma) - drift(x, v, ma)
    if opts.get("khat_ff"):
        pass
    u = u_ff + (dff - lam*e_dot - c[C_LI]*e - c[C_K]*sat)/c[C_BHAT]
    if opts.get("ffkhat"):
        u += -obs[O_RB_KHAT]*wn2*x1r / m[M_B]  # stiffness correction on the ff
    xd0 = reference_at(t, refs)[0]
    volts, flags = limit_voltage(u, u_prev, c)
    if not flags & F_CLAMPED: obs[O_RB_INT] = integral
    LOG.setdefault("xpred", []).append(x); LOG.setdefault("xdpred", []).append(x1r)
    LOG.setdefault("khat", []).append(obs[O_RB_KHAT]); LOG.setdefault("int", []).append(obs[O_RB_INT])
    LOG.setdefault("sx", []).append(obs[O_RB_ZFH])
    return volts, s, xd0, v_sample, flags
