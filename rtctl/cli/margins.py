"""``rtctl margins``: the sampled loop's stability margins (rtctl.physics.margins); ``--warn-only``
prints just the load-time warning that ``rtctl sim`` and ``rtctl serve`` give when the
delay margin is thin (rtctl.physics.margins.margin_warning)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rtctl.cli.common import apply_model_option
from rtctl.schema import build, replace, to_dict

if TYPE_CHECKING:
    from rtctl.config import ModelConfig, RtctlConfig
    from rtctl.physics.reference import Trajectory

__all__ = [
    "HANDLERS",
    "add_parsers",
    "format_margins",
]


def add_parsers(sub: Any) -> None:
    p = sub.add_parser("margins", help="gain, phase and delay margins of the loop on a trajectory")
    p.add_argument("--config", type=Path, help="rtctl TOML config (controller, model, loop)")
    p.add_argument("--model", type=Path, help="controller model TOML (rtctl identify's)")
    p.add_argument("--plant", type=Path, help="plant TOML in the model schema (default: the model)")
    p.add_argument("--amplitude-um", type=float, help="trajectory.amplitude_um")
    p.add_argument("--freq-rad-s", type=float, help="trajectory.freq_rad_s")
    p.add_argument("--modes", type=int, help="plant.modes")
    p.add_argument("--sensor-latency-samples", type=float, help="plant.sensor.latency_samples")
    p.add_argument("--delay-samples", type=int, help="config.loop.computation_delay_samples")
    p.add_argument("--points", type=int, default=8, help="points per period (default 8)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument(
        "--warn-only",
        action="store_true",
        help="print only the load-time warning, if any, to stderr",
    )


def _inputs(args: argparse.Namespace) -> tuple[RtctlConfig, Trajectory, ModelConfig]:
    from rtctl.config import load_config, load_model
    from rtctl.physics.reference import Trajectory

    cfg = apply_model_option(load_config(args.config), args.model)
    if args.delay_samples is not None:
        cfg = replace(cfg, {"loop": {"computation_delay_samples": args.delay_samples}})
    traj_data = to_dict(cfg.trajectory)
    for opt, key in (("amplitude_um", "amplitude_um"), ("freq_rad_s", "freq_rad_s")):
        if getattr(args, opt) is not None:
            traj_data[key] = getattr(args, opt)
    traj = build(Trajectory, traj_data, "trajectory")
    plant = load_model(args.plant) if args.plant else cfg.model
    over: dict[str, Any] = {}
    if args.modes is not None:
        over["modes"] = args.modes
    if args.sensor_latency_samples is not None:
        over["sensor"] = {"latency_samples": args.sensor_latency_samples}
    if over:
        plant = replace(plant, over, "plant")
    return cfg, traj, plant


def _fmt(value: float, unit: str, digits: int = 2) -> str:
    return "inf" if math.isinf(value) else f"{value:.{digits}f}{unit}"


def format_margins(m: Any) -> str:
    """One screen: the worst margins, then each point."""
    from rtctl.physics.margins import MIN_DELAY_MARGIN_SAMPLES

    t = m.trajectory
    verdict = "stable" if m.stable else f"UNSTABLE (spectral radius {m.spectral_radius:.4f} >= 1)"
    rows = [
        f"rtctl margins: {t['kind']} {t['amplitude_um']:g} um at {t['freq_rad_s']:g} rad/s; "
        f"the loop frozen at {len(m.points)} points of its steady state",
        f"verdict          {verdict}",
        f"gain margin      {_fmt(m.gain_margin_db, ' dB')}",
        f"phase margin     {_fmt(m.phase_margin_deg, ' deg', 1)}",
        f"delay margin     {_fmt(m.delay_margin_samples, ' samples')}"
        + ("  (under one sample)" if m.delay_margin_samples < MIN_DELAY_MARGIN_SAMPLES else ""),
        f"peak sensitivity {m.peak_sensitivity:.2f}  (|1/(1+L)|, worst point)",
        "  t (ms)   tip (um)   GM (dB)   PM (deg)   wc (rad/s)   DM (samples)   Ms    radius",
    ]
    for p in m.points:
        rows.append(
            f"  {p.t_s * 1e3:6.2f}   {p.tip_um:8.2f}   {_fmt(p.gain_margin_db, ''):>7}   "
            f"{_fmt(p.phase_margin_deg, '', 1):>8}   {p.crossover_rad_s:10.0f}   "
            f"{_fmt(p.delay_margin_samples, ''):>12}   {p.peak_sensitivity:5.2f}  "
            f"{p.spectral_radius:.4f}"
        )
    if not m.stable:
        rows.append("  (an unstable frozen loop's margins are not margins: the loop diverges)")
    return "\n".join(rows)


def _cmd_margins(args: argparse.Namespace) -> int:
    from rtctl.physics.margins import loop_margins, margin_warning

    cfg, traj, plant = _inputs(args)
    if args.warn_only:  # the load-time check alone: one line or nothing
        warning = margin_warning(cfg, traj, plant if args.plant or args.modes else None)
        if warning:
            print(f"WARNING rtctl.margins: {warning}", file=sys.stderr, flush=True)
        return 0
    if not 1 <= args.points <= 64:
        from rtctl.errors import ConfigError

        raise ConfigError("points", f"{args.points}: allowed 1..64")
    m = loop_margins(cfg, traj, plant, points=args.points)
    if args.json:
        from rtctl.physics.sim import json_safe

        print(json.dumps(json_safe(m.as_dict()), indent=2, allow_nan=False))
    else:
        print(format_margins(m))
    return 0 if m.stable else 1


HANDLERS = {"margins": _cmd_margins}
