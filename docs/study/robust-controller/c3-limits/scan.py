import sys, json, math
sys.path.insert(0, "bench")
import robustness as R
from rtctl.physics.reference import Trajectory
def grid(rb, which="all"):
    base = {"model": {"modes": 3}, "controller": {"real_beam": rb}}
    res = {}
    for case in R.cases(False):
        if which == "R" and case.group != "R": continue
        if which == "Rm" and not (case.group in ("R", "mismatch")): continue
        cfg = R.controller_config(base, case); plant = R.plant_of(cfg, case)
        res[case.name] = [R._peak(cfg, plant, Trajectory(amplitude_um=a, freq_rad_s=w), case, 0.3) for a, w, _ in R.TABLE3]
    return res
def summary(res):
    paper = [p for *_, p in R.TABLE3]
    lost = sum(1 for v in res.values() for x in v if not math.isfinite(x) or x >= 20)
    above = sum(1 for v in res.values() for x, p in zip(v, paper) if math.isfinite(x) and p < x < 20)
    worst_row = [max(v[i] for k, v in res.items() if k != "R (exact mode 1)") for i in range(5)]
    return lost, above, worst_row
if __name__ == "__main__":
    for li in [float(x) for x in sys.argv[1:]]:
        res = grid({"integral_gain_per_s2": li}, "Rm")
        lost, above, wr = summary(res)
        print(f"LI {li:.3g}: R exact {' '.join(f'{x:.2f}' for x in res['R (exact mode 1)'])} | worst mismatch/row {' '.join(f'{x:.2f}' for x in wr)} | lost {lost} above {above}", flush=True)
