"""Table 3 on a real beam: the five trajectories over a grid of higher-mode, latency and
mismatch variations, for rtctl's default gains, the paper's, and the real_beam design.

    python bench/robustness.py [--seconds 0.3] [--quick] [--json] [--no-margins] [--set NAME]

The real_beam rows' controller model declares modes 3 (so ``design = "auto"`` picks
real_beam, docs/controller.md); its stiffness identification needs 20-50 ms, hence runs of
0.3 s. ``--set`` runs only the gain sets whose name contains NAME (e.g. ``real_beam``).

The plant R is what a real bimorph on the paper's rig has: modes 2 and 3 as derived from
the beam (xi 0.01), the laser's 2 samples of latency, no output delay. Around it, one
factor at a time, then together:

* mode 2: damping ratio 0.005-0.05 and static tip ratio 0.5-2x the derived value (the
  controller keeps the derived values its model file would carry);
* timing: sensor latency 0-3 samples and output delay 0-2, the controller configured with
  the true values (identification measures them);
* mismatch: every corner of k1, k2, mu1 +-30 %, input gain +-10 %, with wn -3 % and a
  0.5 V matched disturbance at 1000 rad/s.

Each row prints the steady-state peak error (% of amplitude) next to the paper's Table 3,
and 'lost' where tracking is lost (the beam diverged, or the error passed 20 %). With
margins on, R's rows also show the loop's delay margin and peak sensitivity
(rtctl.physics.margins).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import format_machine, machine_info
from tracking import DISTURBANCE, GAIN_SETS

from rtctl.config import ModelConfig, RtctlConfig, load_config
from rtctl.errors import SimulationError
from rtctl.physics.metrics import TABLE3
from rtctl.physics.mismatch import DECLARED, Mismatch, mismatched_plant
from rtctl.physics.model import modal_model
from rtctl.physics.reference import Trajectory
from rtctl.physics.sim import DisturbanceConfig, SimConfig, simulate
from rtctl.schema import replace

LOST_PCT = 20.0
R_LATENCY = 2.0


@dataclass(frozen=True)
class Case:
    """One plant of the grid, and what the controller is told about it."""

    name: str
    group: str
    latency_samples: float = R_LATENCY
    delay_samples: int = 0
    mode2_damping: float = 0.01
    mode2_ratio_x: float = 1.0  # x the derived static tip ratio
    mismatch: Mismatch = field(default_factory=Mismatch)
    disturbance: bool = False


def cases(quick: bool) -> Iterator[Case]:
    """R, then the grid around it (fewer points with ``quick``)."""
    yield Case("R (exact mode 1)", "R")
    yield Case("R + declared-style mismatch", "R", mismatch=_DECLARED_R, disturbance=True)
    yield Case("R + DECLARED mismatch", "R", mismatch=DECLARED, disturbance=True)
    dampings = (0.005, 0.05) if quick else (0.005, 0.01, 0.02, 0.05)
    ratios = (0.5, 2.0) if quick else (0.5, 1.0, 2.0)
    for xi, ratio in itertools.product(dampings, ratios):
        yield Case(
            f"mode 2 xi {xi:g}, ratio {ratio:g}x", "mode 2", mode2_damping=xi, mode2_ratio_x=ratio
        )
    latencies = (0.0, 3.0) if quick else (0.0, 1.0, 2.0, 3.0)
    delays = (0, 2) if quick else (0, 1, 2)
    for lat, delay in itertools.product(latencies, delays):
        yield Case(
            f"latency {lat:g}, delay {delay}", "timing", latency_samples=lat, delay_samples=delay
        )
    signs = list(itertools.product((-1.0, 1.0), repeat=4))
    if quick:
        signs = [s for s in signs if s[0] == s[1] == s[2]]
    for s in signs:
        mm = Mismatch(k1=0.3 * s[0], k2=0.3 * s[1], mu1=0.3 * s[2], wn=-0.03, mpi=0.1 * s[3])
        yield Case(_corner_label(mm), "mismatch", mismatch=mm, disturbance=True)


# The mismatch at its bounds in the corner bench/tracking.py declares.
_DECLARED_R = Mismatch(k1=-0.3, k2=-0.3, mu1=-0.3, wn=-0.03, mpi=-0.1)


def _corner_label(mm: Mismatch) -> str:
    return (
        f"k1 {mm.k1 * 100:+.0f} k2 {mm.k2 * 100:+.0f} mu1 {mm.mu1 * 100:+.0f} "
        f"wn {mm.wn * 100:+.0f} b {mm.mpi * 100:+.0f} %"
    )


# The sets: each a base configuration (the controller's gains, and for real_beam its model).
SETS: dict[str, dict[str, Any]] = {
    **{name: {"controller": gains} for name, gains in GAIN_SETS.items()},
    "real_beam (design C3: the controller's model declares modes 3)": {"model": {"modes": 3}},
}


def controller_config(base: dict[str, Any], case: Case) -> RtctlConfig:
    """The controller as deployed on this plant: its gains, and the latency and delay
    identification would have measured."""
    data = json.loads(json.dumps(base))
    data.setdefault("loop", {})["computation_delay_samples"] = case.delay_samples
    data.setdefault("model", {}).setdefault("sensor", {})["latency_samples"] = case.latency_samples
    return load_config(data)


def plant_of(cfg: RtctlConfig, case: Case) -> ModelConfig:
    """The true beam: the controller's mode 1 less the mismatch, modes 2 and 3 as derived
    except where the case varies mode 2, the true latency."""
    derived = modal_model(replace(cfg.model, {"modes": 3, "higher_modes": []}))
    mode2 = derived.higher_modes[0]
    mode3 = derived.higher_modes[1]
    base = mismatched_plant(cfg.model, case.mismatch)
    return replace(
        base,
        {
            "modes": 3,
            "higher_modes": [
                {
                    "freq_rad_s": mode2.freq_rad_s,
                    "damping_ratio": case.mode2_damping,
                    "static_tip_ratio": mode2.static_tip_ratio * case.mode2_ratio_x,
                },
                {
                    "freq_rad_s": mode3.freq_rad_s,
                    "damping_ratio": mode3.damping_ratio,
                    "static_tip_ratio": mode3.static_tip_ratio,
                },
            ],
            "sensor": {"latency_samples": case.latency_samples},
        },
    )


def _peak(cfg: RtctlConfig, plant: ModelConfig, traj: Trajectory, case: Case, s: float) -> float:
    sim = SimConfig(seconds=s, disturbance=DISTURBANCE if case.disturbance else DisturbanceConfig())
    try:
        m = simulate(cfg, traj, sim, plant).metrics
    except SimulationError:
        return math.inf
    return m.peak_error_pct if math.isfinite(m.peak_error_pct) else math.inf


def _cell(pct: float, paper: float) -> str:
    if not math.isfinite(pct) or pct >= LOST_PCT:
        return f"{'lost':>7}"
    mark = " " if pct <= paper else "*"
    return f"{pct:6.2f}{mark}"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=0.3)
    p.add_argument("--set", default="", help="only the sets whose name contains this")
    p.add_argument("--quick", action="store_true", help="a coarser grid")
    p.add_argument("--no-margins", action="store_true", help="skip the margins of R's rows")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    info = machine_info()
    out: dict[str, Any] = {"machine": info, "lost_pct": LOST_PCT, "sets": {}}
    if not args.json:
        print(format_machine(info))
        print(
            "steady-state peak error, % of amplitude ('*': above the paper's Table 3; "
            f"'lost': diverged or >= {LOST_PCT:g} %)"
        )
    t0 = time.perf_counter()
    runs = 0
    for set_name, base in SETS.items():
        if args.set not in set_name:
            continue
        rows_out = []
        if not args.json:
            heads = " ".join(f"{a:>4g}@{w:<4g}" for a, w, _ in TABLE3)
            print(f"\n== {set_name}\n{'case':>36} | {heads} | worst")
            print(f"{'paper Table 3':>36} | " + " ".join(f"{p:>9.1f}" for *_, p in TABLE3))
        for case in cases(args.quick):
            cfg = controller_config(base, case)
            plant = plant_of(cfg, case)
            peaks = [
                _peak(cfg, plant, Trajectory(amplitude_um=a, freq_rad_s=w), case, args.seconds)
                for a, w, _ in TABLE3
            ]
            runs += len(peaks)
            row: dict[str, Any] = {"case": case.name, "group": case.group, "peak_pct": peaks}
            if case.group == "R" and not args.no_margins:
                row["margins"] = _margins(cfg, plant)
            rows_out.append(row)
            if not args.json:
                worst = max(peaks)
                cells = " ".join(
                    f"{_cell(x, p):>9}" for x, (*_, p) in zip(peaks, TABLE3, strict=True)
                )
                tail = f"{worst:6.2f}" if math.isfinite(worst) and worst < LOST_PCT else "  lost"
                print(f"{case.name:>36} | {cells} | {tail}")
                if "margins" in row:
                    print(f"{'':>36}   margins: " + ", ".join(row["margins"]))
        out["sets"][set_name] = rows_out
        lost = sum(
            1 for r in rows_out for x in r["peak_pct"] if not math.isfinite(x) or x >= LOST_PCT
        )
        above = sum(
            1
            for r in rows_out
            for x, (*_, paper) in zip(r["peak_pct"], TABLE3, strict=True)
            if math.isfinite(x) and paper < x < LOST_PCT
        )
        out["sets"][set_name + " summary"] = {"lost": lost, "above_paper": above}
        if not args.json:
            print(f"{'':>36}   lost {lost} of {len(rows_out) * len(TABLE3)}; above Table 3 {above}")
    if args.json:
        print(json.dumps(out, indent=2, default=lambda v: None))
    else:
        print(
            f"\n{runs} closed-loop runs of {args.seconds:g} s in {time.perf_counter() - t0:.1f} s"
        )
    return 0


def _margins(cfg: RtctlConfig, plant: ModelConfig) -> list[str]:
    from rtctl.physics.margins import loop_margins

    parts = []
    for a, w, _ in TABLE3:
        try:
            m = loop_margins(cfg, Trajectory(amplitude_um=a, freq_rad_s=w), plant, points=2)
        except SimulationError:
            parts.append(f"{a:g}um: -")
            continue
        if not m.stable:
            parts.append(f"{a:g}um: unstable")
        else:
            parts.append(
                f"{a:g}um: DM {m.delay_margin_samples:.2f} PM {m.phase_margin_deg:.0f} "
                f"Ms {m.peak_sensitivity:.2f}"
            )
    return parts


if __name__ == "__main__":
    sys.exit(main())
