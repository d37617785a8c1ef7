"""Identification accuracy and time: the paced sweep on the sim backend, and the fit alone.

    python bench/identify.py [--plant FILE] [--repeats 3] [--noise-nm 20] [--realtime] [--json]

The default plant is unlike the prior in every coefficient (wn +2.4 %, xi 0.013 instead of
0.01, k1 -30 %, k2 -17 %, mu1 +25 %: examples/plant-identify.toml). ``--plant
examples/plant-hidden.toml`` is issue 12's hidden plant (wn -1.8 %, xi 0.0075, k1 +22 %,
k2 +60 %, mu1 -28 %, input gain +7 %, a mode 2 1 % below the derived one with damping
0.012 and static tip ratio 0.1, a sensor 2 samples late). The sensor has the optoNCDT's
10 nm resolution plus ``--noise-nm`` of white noise. The identification is the default
one: the mode-2 sweep first, then the paper's grid; k2, the input gain and the latency
fitted. Back to back, in one process:

* ``paced``: ``rtctl identify``'s sweep (the paper's 5 frequencies x 9 voltages) through
  the 20 kHz paced loop, then the fit; ``repeats`` runs with different noise seeds;
* ``fit alone``: the same fit on the exact steady states of the same points (an
  independent time-domain integration of eq. (21), no noise, no loop): what the
  harmonic-balance fit itself costs, the baseline the paced figures compare against.

Per parameter: the median over the runs of the recovered value's error (%), and of its
standard error from the fit; the input gain; the total latency (sensor + output delay)
and mode 2's frequency, damping and static tip ratio next to the plant's (a plant
without mode 2: the mode-2 sweep sees no resonance and none is written); then the model
error in the paper's terms (mean and max amplitude error, %, against the paper's 5.5 %
and 7 %), the valid range of the identified model (the paper's fifth trajectory needs
95 um), the sweep's duration and its ratio to the sum of the windows it had to wait for
at the least (ramps, settle windows, measurement), skipped slots, and the fit's time.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import format_machine, machine_info

from drivers.sim import SimDriver, SimDriverConfig
from rtctl.config import ModelConfig, RtctlConfig, load_config, load_model
from rtctl.engine.engine import Engine
from rtctl.errors import IdentificationError
from rtctl.ident.config import IdentifyConfig
from rtctl.ident.exact import integrated_response
from rtctl.ident.files import fitted_model
from rtctl.ident.fit import FitResult, fit_model
from rtctl.ident.harmonic import TipParams
from rtctl.ident.plan import plan_sweep
from rtctl.ident.sweep import predicted_sweep, sweep
from rtctl.physics.model import ModalModel, modal_model
from rtctl.physics.reference import Trajectory
from rtctl.rt.realtime import RealtimeConfig
from rtctl.schema import build

NAMES = ("wn", "xi", "k1", "k2", "mu1")
EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
PLANT_FILE = EXAMPLES / "plant-identify.toml"
PRIOR_CFG = ModelConfig()
PRIOR = modal_model(PRIOR_CFG)


@dataclass(frozen=True)
class Plant:
    cfg: ModelConfig
    model: ModalModel
    tip: TipParams

    @classmethod
    def load(cls, path: Path) -> Plant:
        cfg = load_model(path)
        m = modal_model(cfg)
        return cls(cfg, m, TipParams.of(m))

    def latency_us(self, cfg: RtctlConfig) -> float:
        """The true total: the sensor's latency and mean age of its average, the loop's
        output delay."""
        samples = self.model.total_latency_samples + cfg.loop.computation_delay_samples
        return samples * cfg.loop.dt_s * 1e6


def _truth(p: TipParams) -> dict[str, float]:
    return {
        "wn": p.wn_rad_s,
        "xi": p.xi,
        "k1": p.k1_per_s2_m2,
        "k2": p.k2_per_s2_m4,
        "mu1": p.mu1_per_s_m2,
    }


def _row(
    plant: Plant, cfg: RtctlConfig, fit: FitResult, seconds: float, extra: dict[str, Any]
) -> dict[str, Any]:
    got, want = _truth(fit.params), _truth(plant.tip)
    row: dict[str, Any] = {f"{n}_err_pct": 100 * (got[n] / want[n] - 1) for n in NAMES}
    row |= {f"{n}_std_pct": 100 * fit.rel_std.get(n, math.nan) for n in NAMES}
    row |= fit.summary()
    true_gain = plant.tip.b_m_s2_per_v / PRIOR.b_tip_m_s2_per_v
    row |= {"gain_err_pct": 100 * (fit.gain_ratio / true_gain - 1)}
    row |= {"latency_us": fit.latency_s * 1e6, "latency_std_us": fit.latency_std_s * 1e6}
    row |= {"latency_err_us": fit.latency_s * 1e6 - plant.latency_us(cfg)}
    m2 = fit.mode2 if fit.mode2_fitted else None
    if m2 is not None:
        row |= {"w2": m2.freq_rad_s, "xi2": m2.damping_ratio, "r2": m2.static_tip_ratio}
        if plant.model.higher_modes:
            h = plant.model.higher_modes[0]
            row |= {
                "w2_err_pct": 100 * (m2.freq_rad_s / h.freq_rad_s - 1),
                "xi2_err_pct": 100 * (m2.damping_ratio / h.damping_ratio - 1),
                "r2_err_pct": 100 * (m2.static_tip_ratio / h.static_tip_ratio - 1),
            }
    identified = modal_model(fitted_model(PRIOR_CFG, fit, cfg.loop.computation_delay_samples))
    row |= {"valid_excursion_um": identified.valid_excursion_um}
    row |= {"k2_held": fit.k2_held, "seconds": seconds, **extra}
    return row


def paced_run(
    plant: Plant,
    cfg: RtctlConfig,
    icfg: IdentifyConfig,
    noise_nm: float,
    seed: int,
    rt: RealtimeConfig,
) -> dict[str, Any]:
    opts = build(SimDriverConfig, {"sensor": {"noise_nm_rms": noise_nm}, "seed": seed})
    driver = SimDriver(cfg, opts, plant.cfg)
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
    try:
        fit = fit_model(
            result.points, PRIOR, icfg, cfg.loop.dt_s, cfg.loop.computation_delay_samples
        )
    except IdentificationError as exc:
        return {"stopped": f"refused: {exc}", "skipped_slots": stats.skipped_slots}
    fit_s = time.perf_counter() - t0
    return _row(
        plant,
        cfg,
        fit,
        result.elapsed_s,
        {
            "fit_s": fit_s,
            "sweep_over_minimum": result.elapsed_s / plan_sweep(cfg, icfg)[1],
            "skipped_slots": stats.skipped_slots,
            "amplitude_se_pct": 100 * statistics.median(p.amplitude_spread for p in result.points),
            "guard_hits": result.guard_hits,
            "phase_step_max_rad": result.phase_step_max_rad,
        },
    )


def fit_alone(plant: Plant, cfg: RtctlConfig, icfg: IdentifyConfig) -> dict[str, Any]:
    """The fit on exact steady states of mode 1 (no latency, no mode 2: the mode-2 sweep
    is left out): what harmonic balance itself costs."""
    pts = []
    for q in predicted_sweep(plant.tip, icfg.freqs_rad_s, icfg.amplitudes_v):
        amp, lag = integrated_response(
            plant.tip, q.freq_rad_s, q.voltage_v, q.amplitude_um * 1e-6, q.lag_rad
        )
        pts.append(replace(q, amplitude_um=amp * 1e6, peak_um=amp * 1e6, lag_rad=lag))
    t0 = time.perf_counter()
    fit = fit_model(pts, PRIOR, icfg, cfg.loop.dt_s)
    fit_s = time.perf_counter() - t0
    mode1_only = Plant(
        plant.cfg,
        replace(plant.model, higher_modes=(), sensor_latency_samples=0.0, moving_average_values=1),
        plant.tip,
    )
    return _row(mode1_only, load_config(None), fit, fit_s, {"fit_s": fit_s})


def _median(rows: list[dict[str, Any]], key: str) -> float:
    vals = [r[key] for r in rows if key in r and isinstance(r[key], int | float)]
    vals = [v for v in vals if math.isfinite(v)]
    return statistics.median(vals) if vals else math.nan


def _print(
    plant: Plant,
    cfg: RtctlConfig,
    paced: list[dict[str, Any]],
    alone: dict[str, Any],
    args: argparse.Namespace,
) -> None:
    print(format_machine(machine_info()))
    ok = [r for r in paced if "stopped" not in r]
    print(
        f"identification of {args.plant}: {len(ok)}/{len(paced)} paced runs accepted, noise "
        f"{args.noise_nm:g} nm rms + 10 nm resolution; medians over the accepted runs\n"
    )
    print(f"{'parameter':10s} {'paced err %':>12s} {'paced std %':>12s} {'fit alone err %':>16s}")
    for n in NAMES:
        print(
            f"{n:10s} {_median(ok, n + '_err_pct'):+12.3f} {_median(ok, n + '_std_pct'):12.3f} "
            f"{alone[n + '_err_pct']:+16.3f}"
        )
    print(
        f"{'gain':10s} {_median(ok, 'gain_err_pct'):+12.3f} {'':12s} {alone['gain_err_pct']:+16.3f}"
    )
    print(
        f"\nlatency (sensor + output delay): identified {_median(ok, 'latency_us'):.2f} us "
        f"+- {_median(ok, 'latency_std_us'):.2g}, truth {plant.latency_us(cfg):.2f} us, "
        f"error {_median(ok, 'latency_err_us'):+.2f} us (target: within 10 us)"
    )
    if plant.model.higher_modes:
        h = plant.model.higher_modes[0]
        print(
            f"mode 2: identified {_median(ok, 'w2'):.1f} rad/s, damping "
            f"{_median(ok, 'xi2'):.5f}, static tip ratio {_median(ok, 'r2'):+.5f}; truth "
            f"{h.freq_rad_s:.1f} rad/s, {h.damping_ratio:.5f}, {h.static_tip_ratio:+.5f}; "
            f"errors {_median(ok, 'w2_err_pct'):+.3f} % (target: within 1 %), "
            f"{_median(ok, 'xi2_err_pct'):+.2f} %, {_median(ok, 'r2_err_pct'):+.2f} %"
        )
    else:
        print("mode 2: the plant has none (the mode-2 sweep sees no resonance)")
    print()
    for key, label in (
        ("amplitude_error_mean_pct", "model error mean % (paper 5.5)"),
        ("amplitude_error_max_pct", "model error max % (paper 7.0)"),
        ("phase_error_max_deg", "phase error max deg"),
        ("linear_amplitude_error_max_pct", "linear model error max %"),
    ):
        print(f"{label:34s} paced {_median(ok, key):8.3f}   fit alone {alone[key]:8.3g}")
    worst = max((r["amplitude_error_max_pct"] for r in ok), default=math.nan)
    print(f"{'model error max %, worst run':34s} paced {worst:8.3f}")
    print(
        f"valid range of the identified model: {_median(ok, 'valid_excursion_um'):.1f} um "
        "(the paper's fifth trajectory needs 95 um)"
    )
    print(
        f"\nsweep {_median(ok, 'seconds'):.1f} s (median), "
        f"{_median(ok, 'sweep_over_minimum'):.2f}x the least wait; skipped slots "
        f"{_median(ok, 'skipped_slots'):.0f}, point amplitude s.e. "
        f"{_median(ok, 'amplitude_se_pct'):.2f} %; guard hits "
        f"{_median(ok, 'guard_hits'):.0f}, largest phase step of the drive "
        f"{_median(ok, 'phase_step_max_rad'):.1e} rad; "
        f"fit {_median(ok, 'fit_s') * 1e3:.0f} ms (fit alone {alone['fit_s'] * 1e3:.0f} ms)"
    )
    for r in paced:
        if "stopped" in r:
            print(f"stopped run: {r['stopped']}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plant", type=Path, default=PLANT_FILE, help="the plant to identify")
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
    plant = Plant.load(args.plant)
    alone = fit_alone(plant, cfg, icfg)
    paced = [paced_run(plant, cfg, icfg, args.noise_nm, seed, rt) for seed in range(args.repeats)]
    if args.json:
        doc = {"machine": machine_info(), "paced": paced, "fit_alone": alone}
        print(json.dumps(doc, indent=2, default=str))
    else:
        _print(plant, cfg, paced, alone, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
