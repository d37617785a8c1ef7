"""The law's feed-forward shifted by a fraction of a sample (hold-lag hypothesis, rejected)."""
import sys; sys.path.insert(0, "docs/study/robust-controller/c3-limits")
from pyloop import *
from ablation import h1h3
for mid in (-0.5, 0.0, 0.5, 1.0):
    print("shift", mid, h1h3(rcfg(), {"mid": mid}))
