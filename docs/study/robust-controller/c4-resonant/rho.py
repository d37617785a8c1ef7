"""rho = G_h / G_1 at 3 w of each row (the higher modes' tip over mode 1's, linear), for
the derived mode 2 and at 0.5x, 2x its static ratio."""
import sys
sys.path.insert(0, "docs/study/robust-controller/c3-limits")
import numpy as np
from pyloop import PLANT_R, TABLE3
from rtctl.physics.model import modal_model
pm = modal_model(PLANT_R)
wn = pm.wn_rad_s; mu = pm.mu_per_s; b = pm.b_tip_m_s2_per_v
print("wn", wn, "mu", mu, [(h.freq_rad_s, h.damping_ratio, h.b_tip_m_s2_per_v) for h in pm.higher_modes])
for a, w, _ in TABLE3:
    s = 3j * w
    g1 = b / (s * s + mu * s + wn * wn)
    for r in (0.5, 1.0, 2.0):
        gh = 0
        for j, h in enumerate(pm.higher_modes):
            bb = h.b_tip_m_s2_per_v * (r if j == 0 else 1)
            gh += bb / (s * s + 2 * h.damping_ratio * h.freq_rad_s * s + h.freq_rad_s ** 2)
        rho = gh / g1
        print(f"{a:g}um 3w={3*w:g} r={r}: rho {rho:.3f}  1+rho {1+rho:.3f} |1+rho| {abs(1+rho):.3f}")
