import sys; sys.path.insert(0, "docs/study/robust-controller/c3-limits")
from pyloop import *
from decompose import harm
import numpy as np
def h1h3(cfg, opts, idx=(0,3,4), plant=PLANT_R, dist=False, tick=None):
    out=[]
    for i in idx:
        a, w, _ = TABLE3[i]
        p, tr, lg = run(cfg, plant, Trajectory(amplitude_um=a, freq_rad_s=w), opts=opts, dist=dist, tick=tick)
        t = tr[:,0]; win = t >= 0.3 - 40*2*np.pi/w
        h, _ = harm(t[win], (tr[:,1]-tr[:,2])[win], w, a)
        out.append(f"{a:g}um {p:.3f} (h1 {h[0]:.3f} h3 {h[1]:.3f})")
    return "  ".join(out)
if __name__ == "__main__":
    for mid in (-0.5, 0.0, 1.0):
        print("mid", mid, h1h3(rcfg(), {"mid": mid}))
    print("no int", h1h3(rcfg(integral_gain_per_s2=0.0), {}))
    print("no int no id", h1h3(rcfg(integral_gain_per_s2=0.0, stiffness_time_constant_s=0.0), {}))
    print("no id", h1h3(rcfg(stiffness_time_constant_s=0.0), {}))
