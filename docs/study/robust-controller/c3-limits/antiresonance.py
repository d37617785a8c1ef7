import numpy as np
from rtctl.config import load_config
from rtctl.physics.model import modal_model
cfg = load_config({"model": {"modes": 3}})
mm = modal_model(cfg.model)
b1 = mm.b_tip_m_s2_per_v; wn = mm.wn_rad_s; mu = mm.mu_per_s
print("wn", wn, "b1", b1, "mu", mu)
def G(w, r2x=1.0, xi2=None):
    s = 1j*w
    g = b1/(s*s + mu*s + wn**2)
    for j, h in enumerate(mm.higher_modes[:2]):
        xi = h.damping_ratio if (xi2 is None or j) else xi2
        bj = h.b_tip_m_s2_per_v*(r2x if j == 0 else 1)
        g += bj/(s*s + 2*xi*h.freq_rad_s*s + h.freq_rad_s**2)
    return g
ws = np.linspace(5000, 12000, 70001)
for r2x in (0.5, 1.0, 2.0):
    mag = np.abs(G(ws, r2x))
    i = np.argmin(mag); print(f"r2x {r2x}: antiresonance {ws[i]:.0f} rad/s, |G| {mag[i]:.3e} vs static {abs(G(0.0)):.3e}")
for w in (2500, 2630, 2700, 2800):
    print(w, "3w", 3*w, "|G(3w)|/G(0) = %.4f" % (abs(G(3*w))/abs(G(0.0))), "mode1 only %.4f" % (abs(b1/(wn**2-9*w*w))/abs(G(0.0))))
# effective wn at amplitude: tangent stiffness average
m = mm.kernel_array(); print("k1", m[3], "k2", m[4], "mu1", m[1])
for A in (20e-6, 60e-6, 95e-6):
    weff2 = wn**2 + 0.75*m[3]*A**2 + 0.625*m[4]*A**4
    print(A, "describing-function wn_eff", np.sqrt(weff2))
