"""Table 3 of the paper, reproduced offline: the five trajectories under the exact model
and under model mismatch, for rtctl's default gains and for the paper's Table 2 gains.

    python bench/tracking.py [--seconds 0.1] [--delay-samples 0] [--json]

Prints the steady-state peak tracking error (% of amplitude, PAPER.md point 9) next to the
paper's, the RMS error, the peak voltage, and the worst of the 32 sign corners of the
mismatch bounds.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import format_machine, machine_info

from rtctl.config import RtctlConfig
from rtctl.physics.metrics import TABLE3
from rtctl.physics.mismatch import DECLARED, Mismatch, corners, mismatched_plant
from rtctl.physics.reference import Trajectory
from rtctl.physics.sim import DisturbanceConfig, SimConfig, simulate
from rtctl.schema import replace

GAIN_SETS: dict[str, dict[str, float]] = {
    "rtctl defaults": {},
    "paper Table 2 (K 75000, h 2800; lambda 4000, Phi 7.5 ours)": {
        "observer_gain_rad_s": 2800.0,
        "lambda_rad_s": 4000.0,
        "boundary_layer_mm_s": 7.5,
    },
}
DISTURBANCE = DisturbanceConfig(amplitude_v=0.5, freq_rad_s=1000.0)


@dataclass
class Row:
    amplitude_um: float
    freq_rad_s: float
    paper_pct: float
    exact_peak_pct: float
    exact_rms_pct: float
    declared_peak_pct: float
    declared_rms_pct: float
    worst_peak_pct: float
    worst_corner: str
    peak_voltage_v: float  # over the exact, declared and all corner runs
    limited_samples: int  # clamped or slew-limited samples, summed over those runs

    def verdict(self, value_pct: float) -> str:
        """'ok' when at or below the paper with the voltage limits never acting."""
        if self.limited_samples:
            return "LIMITED"
        return "ok" if value_pct <= self.paper_pct else "ABOVE"


def _row(cfg: RtctlConfig, a_um: float, w: float, paper: float, seconds: float) -> Row:
    traj = Trajectory(amplitude_um=a_um, freq_rad_s=w)
    exact = simulate(cfg, traj, SimConfig(seconds=seconds)).metrics
    mism = SimConfig(seconds=seconds, disturbance=DISTURBANCE)
    declared = simulate(cfg, traj, mism, mismatched_plant(cfg.model, DECLARED)).metrics
    runs = [exact, declared]
    worst, worst_mm = -1.0, Mismatch()
    for mm in corners():
        m = simulate(cfg, traj, mism, mismatched_plant(cfg.model, mm)).metrics
        runs.append(m)
        if m.peak_error_pct > worst:
            worst, worst_mm = m.peak_error_pct, mm
    return Row(
        a_um,
        w,
        paper,
        exact.peak_error_pct,
        exact.rms_error_pct,
        declared.peak_error_pct,
        declared.rms_error_pct,
        worst,
        worst_mm.label(),
        max(m.peak_voltage_v for m in runs),
        sum(m.clamped_samples + m.slewed_samples for m in runs),
    )


def _print_table(name: str, rows: list[Row], cfg: RtctlConfig) -> None:
    c = cfg.controller
    print(
        f"\n== {name}: lambda {c.lambda_rad_s:g} rad/s, K {c.switching_gain_mm_s2:g} mm/s^2, "
        f"Phi {c.boundary_layer_mm_s:g} mm/s, h {c.observer_gain_rad_s:g} rad/s, "
        f"delay {cfg.loop.computation_delay_samples} sample(s)"
    )
    print(
        f"{'trajectory':>18} {'paper':>6} | {'exact':>13} | {'declared':>13} | "
        f"{'worst of 32':>11} | {'peak V':>6} {'limited':>7} | vs paper: declared, worst"
    )
    print(
        f"{'':>18} {'%':>6} | {'peak':>6} {'rms':>6} | {'peak':>6} {'rms':>6} | "
        f"{'peak':>11} | {'':>6} {'samples':>7} |"
    )
    for r in rows:
        print(
            f"{r.amplitude_um:>5g} sin({r.freq_rad_s:>4g} t) {r.paper_pct:>6.1f} | "
            f"{r.exact_peak_pct:>6.2f} {r.exact_rms_pct:>6.2f} | {r.declared_peak_pct:>6.2f} "
            f"{r.declared_rms_pct:>6.2f} | {r.worst_peak_pct:>11.2f} | {r.peak_voltage_v:>6.2f} "
            f"{r.limited_samples:>7d} | {r.verdict(r.declared_peak_pct)}, "
            f"{r.verdict(r.worst_peak_pct)}"
        )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=0.1)
    p.add_argument("--delay-samples", type=int, default=0, choices=(0, 1))
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    info = machine_info()
    results: dict[str, Any] = {
        "machine": info,
        "declared": DECLARED.label(),
        "disturbance_v": DISTURBANCE.amplitude_v,
        "sets": {},
    }
    if not args.json:
        print(format_machine(info))
        print(
            f"declared mismatch (plant vs model): {DECLARED.label()}; plus a matched "
            f"disturbance {DISTURBANCE.amplitude_v:g} V sin({DISTURBANCE.freq_rad_s:g} t); "
            "worst of 32 = every sign corner of k1/k2/mu1 +-20 %, wn +-3 %, mpi +-10 %"
        )
        print("sensor 10 nm quantum; errors are steady-state peak |e| / amplitude (PAPER.md 9);")
        print("'limited': samples where the voltage clamp or slew limit acted (0 = the law never")
        print(
            f"asked for more than [{RtctlConfig().limits.voltage_min_v:g}, "
            f"{RtctlConfig().limits.voltage_max_v:g}] V at 20 V per sample)"
        )
    t0 = time.perf_counter()
    for name, gains in GAIN_SETS.items():
        cfg = replace(
            RtctlConfig(),
            {"controller": gains, "loop": {"computation_delay_samples": args.delay_samples}},
        )
        rows = [_row(cfg, a, w, paper, args.seconds) for a, w, paper in TABLE3]
        results["sets"][name] = [r.__dict__ for r in rows]
        if not args.json:
            _print_table(name, rows, cfg)
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        print(
            f"\n{34 * len(TABLE3) * len(GAIN_SETS)} closed-loop runs of {args.seconds:g} s "
            f"in {time.perf_counter() - t0:.1f} s"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
