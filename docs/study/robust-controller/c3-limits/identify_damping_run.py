import sys; sys.path.insert(0, "docs/study/robust-controller/c3-limits"); sys.path.insert(0, "bench")
from pyloop import *
import robustness as R
from rtctl.physics.mismatch import Mismatch
import numpy as np
mm = Mismatch(k1=0.3, k2=-0.3, mu1=0.3, wn=-0.03, mpi=-0.1)
case = R.Case("x", "mismatch", mismatch=mm, disturbance=True)
opts = {"id2": True}
for arg in sys.argv[1:]:
    k, v = arg.split("="); opts[k] = float(v)
cfg = R.controller_config({"model": {"modes": 3}}, case); plant = R.plant_of(cfg, case)
for i in (2,):
    a, w, _ = TABLE3[i]
    p, tr, lg = run(cfg, plant, Trajectory(amplitude_um=a, freq_rad_s=w), dist=True, opts=opts)
    print("corner row", i, f"{p:.3f}", "khat", lg['khat'][-1], "dh", lg['dh'][-1] if 'dh' in lg else None)
cfg = rcfg()
print("R exact", " ".join(f"{run(cfg, PLANT_R, Trajectory(amplitude_um=a, freq_rad_s=w), opts=opts)[0]:.3f}" for a, w, _ in TABLE3))
