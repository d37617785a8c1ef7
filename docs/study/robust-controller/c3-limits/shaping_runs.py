"""The two consistent-shaping variants (rejected): peak % per Table 3 row on R exact."""
import sys; sys.path.insert(0, "docs/study/robust-controller/c3-limits")
import shaping_consistent
from pyloop import *
from decompose import analyse
from shaping_ahead import tick3
shaping_consistent.use({"shape2": True})
analyse(rcfg(), rows=(0, 1, 2, 3, 4), opts={"shape2": True}, label="consistent shaping")
shaping_consistent.use({})
out = []
for a, w, _ in TABLE3:
    out.append(run(rcfg(), PLANT_R, Trajectory(amplitude_um=a, freq_rad_s=w), tick=tick3)[0])
print("shaping one interval ahead, law = its voltage + feedback:", " ".join(f"{p:.3f}" for p in out))
