import sys; sys.path.insert(0, "docs/study/robust-controller/c3-limits"); sys.path.insert(0, "bench")
from pyloop import *
import robustness as R
from rtctl.physics.mismatch import Mismatch
import numpy as np
mm = Mismatch(k1=0.3, k2=-0.3, mu1=0.3, wn=-0.03, mpi=-0.1)
case = R.Case("x", "mismatch", mismatch=mm, disturbance=True)
for li in (8e6, 3e7):
    cfg = R.controller_config({"model": {"modes": 3}, "controller": {"real_beam": {"integral_gain_per_s2": li}}}, case)
    plant = R.plant_of(cfg, case)
    a, w = 40.0, 2700.0
    p, tr, lg = run(cfg, plant, Trajectory(amplitude_um=a, freq_rad_s=w), dist=True, use_jit=False)
    t = tr[:,0]; win = t >= 0.3 - 40*2*np.pi/w; tw = t[win]; e = (tr[:,1]-tr[:,2])[win]
    cols = [np.ones_like(tw)]
    freqs = [("d1000", 1000.0), ("w", w), ("3w", 3*w), ("w-1000", w-1000), ("w+1000", w+1000), ("2000", 2000.0), ("5w", 5*w)]
    for _, f in freqs: cols += [np.cos(f*tw), np.sin(f*tw)]
    A = np.array(cols).T; c, *_ = np.linalg.lstsq(A, e, rcond=None)
    res = e - A@c
    print(f"LI {li:g}: peak {p:.3f}; " + " ".join(f"{n} {np.hypot(c[1+2*i], c[2+2*i])/(a*1e-6)*100:.3f}" for i, (n, _) in enumerate(freqs)), f"resid {np.max(np.abs(res))/(a*1e-6)*100:.3f}", f"khat {lg['khat'][-1]:.4f} ptp {np.ptp(lg['khat'][win]):.4f}")
