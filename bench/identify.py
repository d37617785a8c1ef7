"""Identification accuracy and time: the paced sweep on the sim backend, and the fit alone.

    python bench/identify.py [--repeats 3] [--noise-nm 20] [--realtime] [--json]

The plant is unlike the prior in every coefficient (wn +2.4 %, xi 0.013 instead of 0.01,
k1 -30 %, k2 -17 %, mu1 +25 %: examples/plant-identify.toml); the sensor has the
optoNCDT's 10 nm resolution plus ``--noise-nm`` of white noise. Back to back, in one
process:

* ``paced``: ``rtctl identify``'s sweep (the paper's 5 frequencies x 9 voltages) through
  the 20 kHz paced loop, then the fit; ``repeats`` runs with different noise seeds;
* ``fit alone``: the same fit on the exact steady states of the same points (an
  independent time-domain integration of eq. (21), no noise, no loop): what the
  harmonic-balance fit itself costs, the baseline the paced figures compare against.

Per parameter: the median over the runs of the recovered value's error (%), and of its
standard error from the fit; then the model error in the paper's terms (mean and max
amplitude error, %, against the paper's 5.5 % and 7 %), the sweep's duration and its
ratio to the sum of the windows it had to wait for at the least (blend, settle windows,
measurement), skipped slots, and the fit's time.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import format_machine, machine_info

from drivers.sim import SimDriver, SimDriverConfig
from rtctl.config import ModelConfig, RtctlConfig, load_config, load_model
from rtctl.engine import Engine
from rtctl.ident.config import IdentifyConfig
from rtctl.ident.exact import integrated_response
from rtctl.ident.fit import FitResult, fit_model
from rtctl.ident.harmonic import TipParams
from rtctl.ident.plan import plan_sweep
from rtctl.ident.sweep import predicted_sweep, sweep
from rtctl.model import modal_model
from rtctl.realtime import RealtimeConfig
from rtctl.reference import Trajectory
from rtctl.schema import build

NAMES = ("wn", "xi", "k1", "k2", "mu1")
PLANT_FILE = Path(__file__).resolve().parent.parent / "examples" / "plant-identify.toml"
PLANT_CFG = load_model(PLANT_FILE)
PLANT = TipParams.of(modal_model(PLANT_CFG))
PRIOR = modal_model(ModelConfig())


def _truth(p: TipParams) -> dict[str, float]:
    return {
        "wn": p.wn_rad_s,
        "xi": p.xi,
        "k1": p.k1_per_s2_m2,
        "k2": p.k2_per_s2_m4,
        "mu1": p.mu1_per_s_m2,
    }


def _row(fit: FitResult, seconds: float, extra: dict[str, Any]) -> dict[str, Any]:
    got, want = _truth(fit.params), _truth(PLANT)
    row: dict[str, Any] = {f"{n}_err_pct": 100 * (got[n] / want[n] - 1) for n in NAMES}
    row |= {f"{n}_std_pct": 100 * fit.rel_std.get(n, math.nan) for n in NAMES}
    row |= fit.summary()
    row |= {"k2_held": fit.k2_held, "seconds": seconds, **extra}
    return row


def paced_run(
    cfg: RtctlConfig, icfg: IdentifyConfig, noise_nm: float, seed: int, rt: RealtimeConfig
) -> dict[str, Any]:
    opts = build(SimDriverConfig, {"sensor": {"noise_nm_rms": noise_nm}, "seed": seed})
    driver = SimDriver(cfg, opts, PLANT_CFG)
    with driver:
        engine = Engine(cfg, driver, Trajectory(kind="hold"), rt, mode="off", armed=False)
        engine.start()
        try:
            result = sweep(engine, cfg, icfg)
        finally:
            engine.stop()
        stats = engine.stats()
    if result.stopped:
        return {"stopped": result.stopped, "skipped_slots": stats.skipped_slots}
    t0 = time.perf_counter()
    fit = fit_model(result.points, PRIOR, icfg)
    fit_s = time.perf_counter() - t0
    return _row(
        fit,
        result.elapsed_s,
        {
            "fit_s": fit_s,
            "sweep_over_minimum": result.elapsed_s / plan_sweep(cfg, icfg)[1],
            "skipped_slots": stats.skipped_slots,
            "amplitude_se_pct": 100 * statistics.median(p.amplitude_spread for p in result.points),
        },
    )


def fit_alone(icfg: IdentifyConfig) -> dict[str, Any]:
    """The fit on exact steady states: what harmonic balance itself costs."""
    pts = []
    for q in predicted_sweep(PLANT, icfg.freqs_rad_s, icfg.amplitudes_v):
        amp, lag = integrated_response(
            PLANT, q.freq_rad_s, q.voltage_v, q.amplitude_um * 1e-6, q.lag_rad
        )
        pts.append(replace(q, amplitude_um=amp * 1e6, peak_um=amp * 1e6, lag_rad=lag))
    t0 = time.perf_counter()
    fit = fit_model(pts, PRIOR, icfg)
    return _row(fit, time.perf_counter() - t0, {"fit_s": time.perf_counter() - t0})


def _median(rows: list[dict[str, Any]], key: str) -> float:
    vals = [r[key] for r in rows if key in r and isinstance(r[key], int | float)]
    vals = [v for v in vals if math.isfinite(v)]
    return statistics.median(vals) if vals else math.nan


def _print(paced: list[dict[str, Any]], alone: dict[str, Any], args: argparse.Namespace) -> None:
    print(format_machine(machine_info()))
    ok = [r for r in paced if "stopped" not in r]
    print(
        f"identification: {len(ok)}/{len(paced)} paced runs completed, noise "
        f"{args.noise_nm:g} nm rms + 10 nm resolution; medians over the completed runs\n"
    )
    print(f"{'parameter':10s} {'paced err %':>12s} {'paced std %':>12s} {'fit alone err %':>16s}")
    for n in NAMES:
        print(
            f"{n:10s} {_median(ok, n + '_err_pct'):+12.3f} {_median(ok, n + '_std_pct'):12.3f} "
            f"{alone[n + '_err_pct']:+16.3f}"
        )
    for key, label in (
        ("amplitude_error_mean_pct", "model error mean % (paper 5.5)"),
        ("amplitude_error_max_pct", "model error max % (paper 7.0)"),
        ("phase_error_max_deg", "phase error max deg"),
        ("linear_amplitude_error_max_pct", "linear model error max %"),
    ):
        print(f"{label:34s} paced {_median(ok, key):8.3f}   fit alone {alone[key]:8.3g}")
    print(
        f"\nsweep {_median(ok, 'seconds'):.1f} s (median), "
        f"{_median(ok, 'sweep_over_minimum'):.2f}x the least wait; skipped slots "
        f"{_median(ok, 'skipped_slots'):.0f}, point amplitude s.e. "
        f"{_median(ok, 'amplitude_se_pct'):.2f} %; "
        f"fit {_median(ok, 'fit_s') * 1e3:.0f} ms (fit alone {alone['fit_s'] * 1e3:.0f} ms)"
    )
    for r in paced:
        if "stopped" in r:
            print(f"stopped run: {r['stopped']}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--noise-nm", type=float, default=20.0)
    ap.add_argument("--realtime", action="store_true", help="SCHED_FIFO, mlock (root)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    lenient = {"trip_consecutive_misses": 0, "max_miss_fraction": 1.0, "max_late_fraction": 1.0}
    cfg = load_config({"loop": lenient})
    icfg = cfg.identify
    rt = (
        cfg.realtime
        if args.realtime
        else RealtimeConfig(sched_fifo=False, lock_memory=False, cpu_dma_latency=False)
    )
    alone = fit_alone(icfg)
    paced = [paced_run(cfg, icfg, args.noise_nm, seed, rt) for seed in range(args.repeats)]
    if args.json:
        doc = {"machine": machine_info(), "paced": paced, "fit_alone": alone}
        print(json.dumps(doc, indent=2, default=str))
    else:
        _print(paced, alone, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
