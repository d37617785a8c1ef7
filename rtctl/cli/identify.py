"""``rtctl identify``: measure the beam's nonlinear coefficients (PAPER.md section 4.2).

Sweeps sine voltages through the paced loop on the configured driver (or refits a points
file with ``--fit-only``), fits wn, xi, k1, k2 and mu1 to amplitude and phase, and writes
model.toml (for ``--model`` of sim, run and serve), points.csv, report.json and the
frequency-response plots into ``--out-dir``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rtctl.cli.common import apply_model_option, realtime_option
from rtctl.errors import ConfigError
from rtctl.schema import build, replace, to_dict

if TYPE_CHECKING:
    from rtctl.config import RtctlConfig

__all__ = ["HANDLERS", "add_parsers"]

# option -> field of [identify]; lists are comma-separated
_LISTS = {"freqs": "freqs_rad_s", "amplitudes": "amplitudes_v"}
_NUMBERS: dict[str, type] = {
    "settle_timeout_s": float,
    "settle_tol": float,
    "measure_periods": int,
    "max_response_um": float,
    "sensor_delay_us": float,
}


def add_parsers(sub: Any) -> None:
    p = sub.add_parser("identify", help="sweep sines, fit wn, xi, k1, k2, mu1 (paper 4.2)")
    p.add_argument("--config", type=Path, help="rtctl TOML config (its [identify], limits)")
    p.add_argument("--model", type=Path, help="prior model TOML (its [actuator] sets b)")
    p.add_argument("--driver", help="driver backend (default: the config's driver.backend)")
    p.add_argument("--plant", type=Path, help="sim driver: the plant to identify (TOML)")
    p.add_argument("--noise-nm", type=float, help="sim driver: sensor noise, nm rms")
    p.add_argument("--seed", type=int, help="sim driver: noise seed")
    p.add_argument("--freqs", help="comma-separated rad/s (default: the paper's five)")
    p.add_argument("--amplitudes", help="comma-separated volts (default: nine levels)")
    for name, typ in _NUMBERS.items():
        p.add_argument("--" + name.replace("_", "-"), dest=name, type=typ)
    p.add_argument("--fit-k2", choices=("auto", "fit", "hold"))
    p.add_argument(
        "--fit-gain",
        action=argparse.BooleanOptionalAction,
        help="fit the input gain b (amplifier gain x mpi), written as a scaled e31 "
        "(default); --no-fit-gain holds the [actuator]'s",
    )
    p.add_argument(
        "--fit-latency",
        action=argparse.BooleanOptionalAction,
        help="fit the total sensor-plus-output latency (default); --no-fit-latency holds "
        "it at the output delay plus --sensor-delay-us",
    )
    p.add_argument(
        "--mode2",
        action=argparse.BooleanOptionalAction,
        help="sweep around the second mode and fit it (default); --no-mode2 skips it",
    )
    p.add_argument("--out-dir", type=Path, default=Path("identification"))
    p.add_argument("--fit-only", type=Path, metavar="POINTS_CSV", help="refit saved points")
    p.add_argument(
        "--connect", action="store_true", help="drive the running daemon (its config applies)"
    )
    p.add_argument(
        "--dry-run", action="store_true", help="print what the grid would do; drive nothing"
    )
    p.add_argument("--endpoint", help="--connect: command endpoint (default: this machine's)")
    p.add_argument("--telemetry-endpoint", help="--connect: telemetry endpoint")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-realtime", action="store_true", help="ask for no RT privileges")
    p.add_argument("--cpu", type=int, action="append", help="pin the loop thread (repeatable)")
    p.add_argument("--json", action="store_true", help="machine-readable summary")


def _identify_overrides(args: argparse.Namespace) -> dict[str, Any]:
    over: dict[str, Any] = {}
    for opt, name in _LISTS.items():
        raw = getattr(args, opt)
        if raw is not None:
            try:
                over[name] = [float(x) for x in raw.split(",") if x.strip()]
            except ValueError:
                raise ConfigError(
                    f"identify.{name} (--{opt})", f"{raw!r}: numbers, comma-separated"
                ) from None
    for name in (*_NUMBERS, "fit_k2", "fit_gain", "fit_latency", "mode2"):
        value = getattr(args, name)
        if value is not None:
            over[name] = value
    return over


def _driver(args: argparse.Namespace, cfg: RtctlConfig) -> Any:
    from rtctl.config import load_model
    from rtctl.driver.registry import create_driver

    backend = args.driver or cfg.driver.backend
    sim_opts = {"noise_nm": args.noise_nm, "seed": args.seed, "plant": args.plant}
    if backend != "sim":
        given = [k for k, v in sim_opts.items() if v is not None]
        if given:
            raise ConfigError(f"--{given[0].replace('_', '-')}", "only the sim driver takes it")
        return create_driver(cfg, backend)
    from drivers.sim import SimDriver, SimDriverConfig

    env = to_dict(cfg.driver.options("sim"))
    if args.noise_nm is not None:
        env["sensor"]["noise_nm_rms"] = args.noise_nm
    if args.seed is not None:
        env["seed"] = args.seed
    plant = load_model(args.plant) if args.plant else None
    return SimDriver.from_config(cfg, build(SimDriverConfig, env, "driver.sim"), plant)


def _cmd_identify(args: argparse.Namespace) -> int:
    from rtctl.config import load_config
    from rtctl.ident.files import read_points
    from rtctl.ident.run import fit_points, identify

    if args.connect and args.config:
        raise ConfigError("--config", "with --connect the daemon's own configuration applies")
    base = _daemon_config(args) if args.connect else load_config(args.config)
    cfg = apply_model_option(base, args.model)
    over = _identify_overrides(args)
    if over:
        cfg = replace(cfg, {"identify": over})
    icfg = cfg.identify
    say = (lambda s: None) if args.json else (lambda s: print(s, file=sys.stderr, flush=True))
    if args.dry_run:
        from rtctl.ident.plan import format_plan, plan_sweep

        planned, least_s = plan_sweep(cfg, icfg)
        print(format_plan(planned, least_s, icfg))
        return 0
    if args.connect:
        ident = _identify_daemon(args, cfg, say)
    elif args.fit_only:
        ident = fit_points(
            cfg, icfg, read_points(args.fit_only), args.out_dir, say, not args.no_plots
        )
    else:
        rt = realtime_option(cfg, args)
        driver = _driver(args, cfg)
        with driver:
            ident = identify(cfg, driver, icfg, args.out_dir, rt, say, not args.no_plots)
    doc = {"files": {k: str(v) for k, v in ident.files.items()}, **ident.report}
    if args.json:
        from rtctl.physics.sim import json_safe

        print(json.dumps(json_safe(doc), indent=2, allow_nan=False))
    else:
        print(_format(doc))
    return 0


def _daemon_config(args: argparse.Namespace) -> RtctlConfig:
    from rtctl.client import Client
    from rtctl.config import RtctlConfig

    with Client(args.endpoint) as client:
        return build(RtctlConfig, client.config(), "daemon config")


def _identify_daemon(args: argparse.Namespace, cfg: RtctlConfig, say: Any) -> Any:
    """The sweep through the daemon's loop: its driver, its limits, its trips."""
    from rtctl.client import Client
    from rtctl.ident.run import identify_remote
    from rtctl.ident.target import DaemonTarget
    from rtctl.protocol.telemetry import Subscriber, telemetry_endpoint

    endpoint = telemetry_endpoint(args.telemetry_endpoint)
    with Client(args.endpoint) as client, Subscriber(endpoint, ("samples",)) as sub:
        say(f"driving the daemon at {client.endpoint}, telemetry {endpoint}")

        def stats() -> dict[str, Any]:
            result: dict[str, Any] = client.status()["stats"]
            return result

        target = DaemonTarget(client, sub)
        return identify_remote(
            cfg, target, cfg.identify, args.out_dir, say, not args.no_plots, stats
        )


def _format(doc: dict[str, Any]) -> str:
    from rtctl.ident.plot import SHORT_NAMES, parameter_text

    e = doc["errors"]
    d = doc["dynamics"]
    prior = doc["prior_dynamics"]
    rel = doc["rel_std"]
    lines = ["identified (model.toml's [model.dynamics], modal units; +- one standard error):"]
    for key, short in SHORT_NAMES.items():
        held = short == "k2" and doc["k2_held"]
        r = rel.get(short)
        unc = "held" if held else (f"+- {r * 100:.2g} %" if r is not None else "undetermined")
        value = parameter_text(key, d[key])
        lines.append(f"  {short:4s} {value:28s} {unc:12s} (prior {prior[key]:.5g})")
    if doc.get("gain_ratio", 1.0) != 1.0:
        unc = f"+- {rel['gain'] * 100:.2g} %"
        lines.append(
            f"  gain {doc['gain_ratio']:<28.5g} {unc:12s} (b / the "
            "prior's b; the written [actuator] e31 carries it)"
        )
    lines.append(
        f"model error: amplitude mean {e['amplitude_error_mean_pct']:.2f} %, max "
        f"{e['amplitude_error_max_pct']:.2f} % (paper: {doc['paper_errors']['mean_pct']} %, "
        f"{doc['paper_errors']['max_pct']} %); phase mean {e['phase_error_mean_deg']:.2f} deg, "
        f"max {e['phase_error_max_deg']:.2f} deg"
    )
    lines.append(
        f"linear model: amplitude mean {e['linear_amplitude_error_mean_pct']:.1f} %, max "
        f"{e['linear_amplitude_error_max_pct']:.1f} %"
    )
    lat = doc.get("latency")
    if lat:
        how = "held" if lat["held"] else f"+- {lat['std_us']:.2g} us"
        lines.append(
            f"  latency {lat['total_us']:.1f} us total ({lat['total_samples']:.3f} samples, "
            f"{how}); written [sensor] latency_samples = {lat['sensor_latency_samples']:.4g} "
            f"(less the loop's output delay, {lat['output_delay_samples']} samples)"
        )
    m2 = doc.get("mode2")
    if m2 and m2["fitted"]:
        lines.append(
            f"  mode 2  {m2['freq_rad_s']:.1f} rad/s, damping {m2['damping_ratio']:.4g}, "
            f"static tip ratio {m2['static_tip_ratio']:+.4g} (modes = 2, [[higher_modes]])"
        )
    lines += [f"note: {n}" for n in doc["notes"]]
    lines += [f"wrote {k}: {v}" for k, v in doc["files"].items()]
    lines.append(f"use it: rtctl sim --model {doc['files']['model']} (or run, serve)")
    return "\n".join(lines)


HANDLERS = {"identify": _cmd_identify}
