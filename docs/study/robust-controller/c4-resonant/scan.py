"""Scan the resonant gain (and the integral gain) on R exact and row 3's worst corner."""
import sys, time, itertools
sys.path.insert(0, "docs/study/robust-controller/c4-resonant")
from rloop import *  # noqa
import robustness as R
from rtctl.physics.mismatch import Mismatch

ROWS = PL.TABLE3
def r_exact(opts, rows=range(5)):
    cfg = PL.rcfg()
    out = []
    for i in rows:
        a, w, _ = ROWS[i]
        p, tr, _ = run(cfg, PL.PLANT_R, Trajectory(amplitude_um=a, freq_rad_s=w), opts)
        sp = spectrum(tr, a, w)
        out.append((p, sp))
    return out

def corner(opts, mm=Mismatch(k1=0.3, k2=-0.3, mu1=0.3, wn=-0.03, mpi=-0.1), row=2):
    case = R.Case("x", "mismatch", mismatch=mm, disturbance=True)
    cfg = R.controller_config({"model": {"modes": 3}}, case)
    plant = R.plant_of(cfg, case)
    a, w, _ = ROWS[row]
    p, tr, _ = run(cfg, plant, Trajectory(amplitude_um=a, freq_rad_s=w), opts, dist=True)
    return p, spectrum(tr, a, w)

if __name__ == "__main__":
    specs = [eval(s) for s in sys.argv[1:]]
    for o in specs:
        t0 = time.time()
        ex = r_exact(o)
        cp, cs = corner(o)
        print(o, "R:", " ".join(f"{p:.3f}(h1 {s['w']:.2f} h3 {s['3w']:.2f})" for p, s in ex),
              f"| corner3 {cp:.3f} d {cs['d1000']:.2f} h1 {cs['w']:.2f} h3 {cs['3w']:.2f}", f"{time.time()-t0:.0f}s", flush=True)
