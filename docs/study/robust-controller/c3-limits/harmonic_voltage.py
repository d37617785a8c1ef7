import sys; sys.path.insert(0, "docs/study/robust-controller/c3-limits")
from pyloop import *
from decompose import harm
import numpy as np
cfg = rcfg()
for i in (3,4):
    a, w, _ = TABLE3[i]
    traj = Trajectory(amplitude_um=a, freq_rad_s=w)
    p, tr, lg = run(cfg, PLANT_R, traj)
    t = tr[:,0]; win = t >= 0.3 - 40*2*np.pi/w; tw=t[win]
    u = tr[:,3]; um = lg['umid']
    # umid at tick k is for interval [t_k - dt, t_k); the issued u at k-1 acts over [t_{k-1}, t_k)
    du = np.zeros_like(u); du[1:] = u[:-1] - um[1:]
    for name, sig in (("u", u), ("umid", um), ("u(k-1)-umid(k)", du)):
        cols=[np.ones_like(tw)]
        for k in range(1,6): cols += [np.cos(k*w*tw), np.sin(k*w*tw)]
        A=np.array(cols).T; c,*_=np.linalg.lstsq(A,sig[win],rcond=None)
        print(a, name, " ".join(f"h{k} {np.hypot(c[2*k-1],c[2*k]):.4f}V" for k in (1,3,5)), f"peak {np.max(np.abs(sig[win])):.3f}")
