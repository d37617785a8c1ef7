import sys; sys.path.insert(0, "docs/study/robust-controller/c3-limits")
from pyloop import *
import numpy as np
def harm(tw, sig, w, a, K=5):
    cols=[np.ones_like(tw)]
    for k in range(1,K+1): cols += [np.cos(k*w*tw), np.sin(k*w*tw)]
    A=np.array(cols).T; c,*_=np.linalg.lstsq(A,sig,rcond=None)
    return [np.hypot(c[2*k-1],c[2*k])/(a*1e-6)*100 for k in (1,3,5)], np.max(np.abs(sig))/(a*1e-6)*100
def analyse(cfg, rows=(3,4), opts=None, label=""):
    for i in rows:
        a, w, _ = TABLE3[i]
        traj = Trajectory(amplitude_um=a, freq_rad_s=w)
        p, tr, lg = run(cfg, PLANT_R, traj, opts=opts)
        t = tr[:,0]; win = t >= 0.3 - 40*2*np.pi/w; tw=t[win]
        parts = {"true": tr[:,1]-tr[:,2], "pred err x1-xpred": tr[:,5]-lg['xpred'], "perceived": lg['xpred']-lg['xdpred'], "higher xh-sx": tr[:,7]-lg['sx']}
        print(f"{label} {a}um@{w}: peak {p:.4f}")
        for k, sig in parts.items():
            h, pk = harm(tw, sig[win], w, a)
            print(f"   {k:>20}: peak {pk:.4f}  h1 {h[0]:.4f} h3 {h[1]:.4f} h5 {h[2]:.4f}")
if __name__ == "__main__":
    analyse(rcfg())
