"""Two-parameter output-error identification (stiffness and damping) in the replica."""
import sys; sys.path.insert(0, "docs/study/robust-controller/c3-limits")
import numpy as np
import pyloop as PL
from pyloop import *
EXTRA = {}
def identify2(obs, yc, volts, c, m, opts):
    st = EXTRA
    period = c[C_DT]; wn2 = m[M_WN2]; scale = wn2*1e6
    mu0 = m[M_MU]; dscale = mu0*1e3  # damping sensitivity scale
    kh = obs[O_RB_KHAT]; dh = st.get("dh", 0.0)
    mq = (mu0*(1+dh), m[M_MU1], wn2 + kh*wn2, m[M_K1], m[M_K2], m[M_B])
    l1 = c[C_ID_L1]
    xm = obs[O_RB_XM]; vm = obs[O_RB_VM]; sk = obs[O_RB_SK]; skv = obs[O_RB_SKV]
    sd = st.get("sd", 0.0); sdv = st.get("sdv", 0.0)
    x2 = xm*xm
    dfx = -(mq[2] + 3*mq[3]*x2 + 5*mq[4]*x2*x2 + 2*mq[1]*xm*vm)
    dfv = -(mq[0] + mq[1]*x2)
    bu = mq[5]*volts
    d_sk = skv - l1*sk; d_skv = dfx*sk + dfv*skv - xm*scale
    d_sd = sdv - l1*sd; d_sdv = dfx*sd + dfv*sdv - vm*dscale
    xm1 = xm + period*(vm + l1*obs[O_RB_EPS]); vm1 = vm + period*(drift(xm, vm, mq) + bu)
    y0 = obs[O_RB_YPREV]; ymid = 0.5*(y0 + yc)
    k1x = vm + l1*(y0 - xm); k1v = drift(xm, vm, mq) + bu
    x_ = xm + 0.5*period*k1x; v_ = vm + 0.5*period*k1v
    k2x = v_ + l1*(ymid - x_); k2v = drift(x_, v_, mq) + bu
    x_ = xm + 0.5*period*k2x; v_ = vm + 0.5*period*k2v
    k3x = v_ + l1*(ymid - x_); k3v = drift(x_, v_, mq) + bu
    x_ = xm + period*k3x; v_ = vm + period*k3v
    k4x = v_ + l1*(yc - x_); k4v = drift(x_, v_, mq) + bu
    xmn = xm + period/6*(k1x + 2*k2x + 2*k3x + k4x)
    vmn = vm + period/6*(k1v + 2*k2v + 2*k3v + k4v)
    sk1 = sk + period*d_sk; skv1 = skv + period*d_skv
    sk = sk + 0.5*period*(d_sk + skv1 - l1*sk1)
    skv = skv + 0.5*period*(d_skv + dfx*sk1 + dfv*skv1 - xm1*scale)
    sd1 = sd + period*d_sd; sdv1 = sdv + period*d_sdv
    sd = sd + 0.5*period*(d_sd + sdv1 - l1*sd1)
    sdv = sdv + 0.5*period*(d_sdv + dfx*sd1 + dfv*sdv1 - vm1*dscale)
    xm, vm = xmn, vmn
    eps = yc - xm
    psk = obs[O_RB_PSK] + c[C_ID_EMA]*(sk*sk - obs[O_RB_PSK])
    psd = st.get("psd", 0.0) + c[C_ID_EMA]*(sd*sd - st.get("psd", 0.0))
    ticks = min(obs[O_RB_TICKS] + 1, c[C_ID_GATE] + 2)
    if ticks > c[C_ID_GATE] + 1:
        kh += c[C_ID_RATE]*eps*1e6*sk/(psk + 1e-26*scale*scale)
        kh = min(max(kh, -c[C_ID_KMAX]), c[C_ID_KMAX])
        dh += opts.get("drate", 1.0)*c[C_ID_RATE]*eps*1e6*sd/(psd + 1e-26*dscale*dscale)
        dmax = opts.get("dmax", 1.0)
        dh = min(max(dh, -dmax), dmax)
    obs[O_RB_KHAT] = kh; st["dh"] = dh
    obs[O_RB_XM] = xm; obs[O_RB_VM] = vm; obs[O_RB_SK] = sk; obs[O_RB_SKV] = skv
    st["sd"] = sd; st["sdv"] = sdv; st["psd"] = psd
    obs[O_RB_PSK] = psk; obs[O_RB_EPS] = eps; obs[O_RB_YPREV] = yc; obs[O_RB_TICKS] = ticks
    LOG.setdefault("dh", []).append(dh)

src_tick = PL.real_beam_tick
def tick_id2(t, dt, y, u_prev, obs, refs, c, m, opts):
    if t == 0.0: EXTRA.clear()
    o2 = dict(opts); o2["noid"] = True
    # run identifier ourselves before the tick: replicate ordering by monkeypatching ma via M_MU
    dh = EXTRA.get("dh", 0.0)
    return src_tick(t, dt, y, u_prev, obs, refs, c, m, o2)
