"""Driver for k2.cl2: run(design, plant spec) -> peak error % per Table 3 row (inf = lost)."""
import math, sys
import numpy as np
sys.path.insert(0, "docs/study/robust-controller")
from rtctl.config import load_config, ModelConfig, HigherMode
from rtctl.physics.mismatch import DECLARED, Mismatch, mismatched_plant
from rtctl.physics.model import modal_model
from rtctl.physics.reference import Trajectory, reference_array, reference_pair
from rtctl.schema import replace
from rtctl.physics.sim import SimConfig, DisturbanceConfig
from rtctl.physics.simenv import beam_array, beam_state, environment_array, expm
from rtctl.physics.controller import gain_array
from rtctl.physics.metrics import error_figures
from k2 import cl2, E_SIZE, E_LC, E_D, E_NHM, E_SUB, E_FF, E_FB, E_NFIR, E_G, E_BGAIN, E_RF, E_TK, E_TC, E_AOBS, E_KMAX, E_CMAX, E_TP, E_XF, E_OE, E_OEC, E_ZETA, E_OEB, E_LI, E_FREF, HM_STRIDE

TABLE3 = ((20.0, 2500.0, 5.6), (30.0, 2630.0, 4.3), (40.0, 2700.0, 1.8), (60.0, 2800.0, 3.1), (95.0, 2500.0, 4.9))
DT = 5e-5
DER = modal_model(ModelConfig(modes=3)).higher_modes  # derived modes 2, 3


def hm_array(modes, dt=DT):
    """Exact ZOH maps per sample of the controller's higher-mode model."""
    a = np.zeros(HM_STRIDE * 4)
    for j, (w, xi, b) in enumerate(modes):
        M = np.zeros((3, 3))
        M[0, 1] = 1.0; M[1, 0] = -w * w; M[1, 1] = -2 * xi * w; M[1, 2] = b
        P = expm(M * dt)
        q = HM_STRIDE * j
        a[q:q + 4] = P[:2, :2].ravel(); a[q + 4:q + 6] = P[:2, 2]
        a[q + 6] = w; a[q + 7] = xi; a[q + 8] = b
    return a


def derived_modes():
    return [(h.freq_rad_s, h.damping_ratio, h.b_tip_m_s2_per_v) for h in DER]


def plant_cfg(modes=3, lat=2, xi2=0.01, r2=1.0, mism=None, xi3=0.01):
    hms = ()
    if modes >= 2:
        h2, h3 = DER
        hms = (HigherMode(freq_rad_s=h2.freq_rad_s, damping_ratio=xi2, static_tip_ratio=h2.static_tip_ratio * r2),)
        if modes >= 3:
            hms += (HigherMode(freq_rad_s=h3.freq_rad_s, damping_ratio=xi3, static_tip_ratio=h3.static_tip_ratio),)
    base = ModelConfig(modes=modes, higher_modes=hms)
    base = replace(base, {"sensor": {"latency_samples": lat}})
    return mismatched_plant(base, mism) if mism is not None else base


def run(gains, design, plant, delay=0, dist=False, rows=TABLE3, seconds=0.06, lat_c=None, bgain=1.0):
    """gains: controller dict; design: dict(sub, ff, fb, fir(list), hm(bool)); plant: ModelConfig."""
    if lat_c is None:
        lat_c = int(plant.sensor.latency_samples)
    cfg = load_config({"controller": gains, "loop": {"computation_delay_samples": delay}})
    model = modal_model(cfg.model)
    pmod = modal_model(plant)
    sim = SimConfig(seconds=seconds, disturbance=DisturbanceConfig(amplitude_v=0.5, freq_rad_s=1000.0) if dist else DisturbanceConfig())
    c = gain_array(cfg, model)
    fir = np.array(design.get("fir", [1.0]), float)
    nf = len(fir)
    ex = np.zeros(E_SIZE)
    ex[E_LC] = lat_c; ex[E_D] = delay
    use_hm = design.get("hm", False)
    hmm = design.get("hm_modes", derived_modes()) if use_hm else []
    ex[E_NHM] = len(hmm)
    ex[E_SUB] = 1.0 if design.get("sub", use_hm) else 0.0
    ex[E_FF] = float(design.get("ff", 1.0 if use_hm else 0.0))
    ex[E_FB] = 1.0 if design.get("fb", False) else 0.0
    ex[E_NFIR] = nf if nf > 1 else 0
    ex[E_G] = design.get("G", (nf - 1) // 2 if nf > 1 else 0)
    ex[E_BGAIN] = bgain
    ex[E_RF] = float(design.get("rf", 0))
    ex[E_TK] = design.get("tk", 0.0); ex[E_TC] = design.get("tc", 0.0); ex[E_AOBS] = design.get("aobs", 0.0)
    ex[E_KMAX] = design.get("kmax", 0.15 * model.wn_rad_s ** 2); ex[E_CMAX] = design.get("cmax", 200.0); ex[E_XF] = design.get("xf", 5e-6)
    ex[E_TP] = design.get("tp", 1e-3)
    ex[E_OE] = design.get("oe", 0.0); ex[E_OEC] = design.get("oec", 0.0); ex[E_ZETA] = design.get("zeta", 0.3); ex[E_OEB] = design.get("oeb", 0.0)
    if ex[E_OE] > 0: ex[E_AOBS] = 1.0
    ex[E_LI] = design.get("li", 0.0)
    ex[E_FREF] = design.get("fref", 0.0)
    hma = hm_array(hmm)
    res = []
    for amp, w, _ in rows:
        traj = Trajectory(amplitude_um=amp, freq_rad_s=w)
        refs = reference_pair(reference_array(traj, cfg.loop.rate_hz))
        n = round(seconds / DT)
        out = np.zeros((n, 9))
        lost = cl2(n, beam_state(pmod, 0.0), pmod.kernel_array(), beam_array(pmod, DT, sim),
                   model.kernel_array(), c, refs, environment_array(cfg, sim, pmod), ex, hma, fir, 0, out)
        if lost:
            res.append(math.inf); continue
        e = error_figures(out[:, 0], out[:, 1] - out[:, 2], traj, seconds).peak_pct
        res.append(e if e < 100 else math.inf)
        LAST.append(out)
    return res


LAST = []


def fmt(r):
    return " ".join(f"{x:6.2f}" for x in r)


DEFAULT = {}
PAPER = {"observer_gain_rad_s": 2800.0, "lambda_rad_s": 4000.0, "boundary_layer_mm_s": 7.5}

if __name__ == "__main__":
    import time
    t0 = time.time()
    P1 = plant_cfg(modes=1, lat=0)
    print("sanity default single exact", fmt(run(DEFAULT, {}, P1)), time.time() - t0)
    print("sanity default single mism ", fmt(run(DEFAULT, {}, plant_cfg(1, 0, mism=DECLARED), dist=True)))
    print("sanity default L2 mism     ", fmt(run(DEFAULT, {}, plant_cfg(1, 2, mism=DECLARED), dist=True)))
    R = plant_cfg(3, 2)
    print("default R exact none       ", fmt(run(DEFAULT, {}, R)))
    print("default R exact hm         ", fmt(run(DEFAULT, {"hm": True}, R)))
    print("default R mism hm          ", fmt(run(DEFAULT, {"hm": True}, plant_cfg(3, 2, mism=DECLARED), dist=True)))
    print("default R exact hm sub only", fmt(run(DEFAULT, {"hm": True, "ff": False}, R)))
    print("default R exact hm fb      ", fmt(run(DEFAULT, {"hm": True, "ff": False, "fb": True}, R)))
    print(time.time() - t0)
