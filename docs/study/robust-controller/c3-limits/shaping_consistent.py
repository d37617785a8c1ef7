"""Consistent reference shaping: ZF driven by the full-tip inverse voltage."""
import sys; sys.path.insert(0, "docs/study/robust-controller/c3-limits")
import pyloop as PL
from pyloop import *

def dfdx(x, v, m):
    x2 = x*x
    return -(m[M_WN2] + 3*m[M_K1]*x2 + 5*m[M_K2]*x2*x2 + 2*m[M_MU1]*x*v), -(m[M_MU] + m[M_MU1]*x2)

def _shape_step2(obs, ts, refs, c, m, opts={}):
    period = c[C_DT]
    xd, vd, ad = reference_at(ts, refs)
    xm, vm, am = reference_at(ts - 0.5*period, refs)
    b1 = m[M_B]
    X0 = V0 = S0 = Xu = Vu = Su = 0.0
    for j in range(C_HM_MAX):
        q = C_HM + C_HM_STRIDE*j; k = O_RB_ZF + 2*j
        z0 = obs[k]; z1 = obs[k+1]
        z0e = c[q]*z0 + c[q+1]*z1; z1e = c[q+2]*z0 + c[q+3]*z1
        X0 += 0.5*(z0 + z0e); Xu += 0.5*c[q+4]
        V0 += 0.5*(z1 + z1e); Vu += 0.5*c[q+5]
        S0 += 0.5*(-c[q+6]*(z1 + z1e) - c[q+7]*(z0 + z0e))
        Su += c[q+8] - 0.5*(c[q+6]*c[q+5] + c[q+7]*c[q+4])
    fx, fv = dfdx(xm, vm, m)
    if opts.get("nolin"): fx = fv = 0.0
    u_mid = (am - S0 - drift(xm, vm, m) + fx*X0 + fv*V0)/(b1 + Su - fx*Xu - fv*Vu)
    LOG.setdefault('umid', []).append(u_mid)
    sx = sv = s0 = bsum = 0.0
    for j in range(C_HM_MAX):
        q = C_HM + C_HM_STRIDE*j
        z0n, z1n = PL._mode_step(obs, O_RB_ZF + 2*j, q, u_mid, c)
        sx += z0n; sv += z1n
        s0 += -c[q+6]*z1n - c[q+7]*z0n; bsum += c[q+8]
    fx, fv = dfdx(xd, vd, m)
    if opts.get("nolin"): fx = fv = 0.0
    u_ts = (ad - s0 - drift(xd, vd, m) + fx*sx + fv*sv)/(b1 + bsum)
    sa = s0 + bsum*u_ts
    PL._ring_push(obs, O_RB_ZFH, sx)
    return xd - sx, vd - sv, ad - sa

orig_shape = PL._shape_step
def use(opts):
    if opts.get("shape2"):
        PL._shape_step = lambda obs, ts, refs, c, m: _shape_step2(obs, ts, refs, c, m, opts)
    else:
        PL._shape_step = orig_shape
