"""The ``rtctl`` command line: simulate, run the loop, serve, and talk to the service.

Options override files, files override defaults, and everything passes through the same
validation, so an error names the field (and the option that set it) and its allowed range.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rtctl import cli_identify, cli_margins, cli_service, cli_telemetry
from rtctl.cli_common import apply_model_option, realtime_option
from rtctl.config import ModelConfig, RtctlConfig, load_config, load_model, load_toml
from rtctl.errors import CommandError, ConfigError, RtctlError, ServiceUnavailableError
from rtctl.reference import Trajectory
from rtctl.report import format_model, format_run, format_sim
from rtctl.schema import build, describe, replace, to_dict
from rtctl.sim import SimConfig, json_safe, simulate

__all__ = ["main"]

# CLI option -> dotted path inside {"config", "trajectory", "sim", "plant"}; "plant" options
# change the simulated plant (the controller's model unless --plant or [plant] give one).
_SIM_OPTIONS: dict[str, tuple[str, type]] = {
    "kind": ("trajectory.kind", str),
    "amplitude_um": ("trajectory.amplitude_um", float),
    "freq_rad_s": ("trajectory.freq_rad_s", float),
    "phase_rad": ("trajectory.phase_rad", float),
    "offset_um": ("trajectory.offset_um", float),
    "target_um": ("trajectory.target_um", float),
    "ramp_s": ("trajectory.ramp_s", float),
    "seconds": ("sim.seconds", float),
    "substeps": ("sim.substeps", int),
    "seed": ("sim.seed", int),
    "resolution_nm": ("sim.sensor.resolution_nm", float),
    "noise_nm": ("sim.sensor.noise_nm_rms", float),
    "disturbance_v": ("sim.disturbance.amplitude_v", float),
    "disturbance_freq_rad_s": ("sim.disturbance.freq_rad_s", float),
    "amplifier_gain_ratio": ("sim.amplifier_gain_ratio", float),
    "amplifier_bandwidth_hz": ("sim.amplifier_bandwidth_hz", float),
    "delay_samples": ("config.loop.computation_delay_samples", int),
    # The simulated plant's (not the controller's model's): what a real beam has.
    "modes": ("plant.modes", int),
    "sensor_latency_samples": ("plant.sensor.latency_samples", float),
    "moving_average_values": ("plant.sensor.moving_average_values", int),
}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rtctl", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    m = sub.add_parser("model", help="print the modal model derived from Table 1")
    src = m.add_mutually_exclusive_group()
    src.add_argument("--config", type=Path, help="rtctl TOML config (uses its [model])")
    src.add_argument("--model", type=Path, help="model TOML ([actuator], [dynamics])")
    m.add_argument("--json", action="store_true", help="machine-readable output")

    s = sub.add_parser("sim", help="offline closed-loop simulation on the compiled kernels")
    s.add_argument("--config", type=Path, help="rtctl TOML config (controller and model)")
    s.add_argument("--scenario", type=Path, help="TOML with [trajectory], [sim], [plant]")
    s.add_argument("--plant", type=Path, help="plant TOML in the model schema (mismatch)")
    s.add_argument("--model", type=Path, help="controller model TOML (rtctl identify's)")
    for opt, (path, typ) in _SIM_OPTIONS.items():
        s.add_argument("--" + opt.replace("_", "-"), dest=opt, type=typ, help=path)
    s.add_argument("--json", action="store_true", help="machine-readable output")
    s.add_argument("--save", type=Path, help="write the trace to this .npz file")

    r = sub.add_parser("run", help="the paced 20 kHz loop in the foreground on a driver")
    r.add_argument("--driver", help="driver backend (default: the config's driver.backend)")
    r.add_argument("--config", type=Path, help="rtctl TOML config (controller and model)")
    r.add_argument("--scenario", type=Path, help="TOML with [trajectory], [sim], [plant]")
    r.add_argument("--plant", type=Path, help="sim driver: plant TOML in the model schema")
    r.add_argument("--model", type=Path, help="controller model TOML (rtctl identify's)")
    for opt, (path, typ) in _SIM_OPTIONS.items():
        r.add_argument("--" + opt.replace("_", "-"), dest=opt, type=typ, help=path)
    r.add_argument("--no-realtime", action="store_true", help="ask for no RT privileges")
    r.add_argument("--cpu", type=int, action="append", help="pin the loop thread (repeatable)")
    r.add_argument(
        "--fault",
        action="append",
        metavar="KIND:AT_TICK:LENGTH[:VALUE]",
        help="sim driver: inject a fault for LENGTH reads from read AT_TICK (repeatable); "
        "KIND: dropout, error_value, nan, stuck, write_fail, stall (VALUE: us per read)",
    )
    r.add_argument("--json", action="store_true", help="machine-readable output")

    sub.add_parser("config-schema", help="list every configuration field and its range")
    pr = sub.add_parser("probe", help="the rig: devices, ranges, tick I/O time, laser stream")
    pr.add_argument("--config", type=Path, help="rtctl TOML config (its [driver.rig])")
    pr.add_argument("--ticks", type=int, default=2000, help="ticks of I/O to time (2000)")
    pr.add_argument("--json", action="store_true", help="machine-readable output")
    cli_service.add_parsers(sub)
    cli_telemetry.add_parsers(sub)
    cli_identify.add_parsers(sub)
    cli_margins.add_parsers(sub)
    return p


def _set(tree: dict[str, Any], dotted: str, value: Any) -> None:
    node = tree
    *parents, leaf = dotted.split(".")
    for key in parents:
        node = node.setdefault(key, {})
    node[leaf] = value


_OPTION_OF_FIELD = {
    **{
        path.removeprefix("config."): "--" + opt.replace("_", "-")
        for opt, (path, _) in _SIM_OPTIONS.items()
    },
    **{f: "--fault" for f in ("fault", "fault.kind", "fault.at_tick", "fault.length")},
    "fault.value_us": "--fault",
}


def _option_for(field: str) -> str:
    """' (--option)' when a CLI option sets this dotted field, so the user knows what to fix."""
    opt = _OPTION_OF_FIELD.get(field)
    return f" ({opt})" if opt else ""


def _cmd_model(args: argparse.Namespace) -> int:
    from rtctl.model import modal_model

    cfg: ModelConfig = load_config(args.config).model if args.config else load_model(args.model)
    model = modal_model(cfg)
    if args.json:
        from rtctl.schema import to_dict

        doc = {"input": to_dict(cfg), "derived": model.as_dict()}
        print(json.dumps(json_safe(doc), indent=2, allow_nan=False))
    else:
        print(format_model(cfg, model))
    return 0


def _overrides(args: argparse.Namespace) -> tuple[dict[str, Any], dict[str, Any]]:
    """The scenario file's sections and the CLI options, as given (not yet validated)."""
    scenario = load_toml(args.scenario) if args.scenario else {}
    unknown = sorted(set(scenario) - {"trajectory", "sim", "plant"})
    if unknown:
        raise ConfigError(
            f"{args.scenario}:{unknown[0]}", "unknown section; allowed: trajectory, sim, plant"
        )
    over: dict[str, Any] = {}
    for opt, (path, _) in _SIM_OPTIONS.items():
        value = getattr(args, opt)
        if value is not None:
            _set(over, path, value)
    return scenario, over


def _sim_inputs(args: argparse.Namespace) -> tuple[RtctlConfig, Trajectory, SimConfig, Any]:
    scenario, over = _overrides(args)
    cfg = apply_model_option(load_config(args.config), args.model)
    if "config" in over:
        cfg = replace(cfg, over["config"])
    base = to_dict(cfg.trajectory)
    traj_data = {**base, **scenario.get("trajectory", {}), **over.get("trajectory", {})}
    traj = build(Trajectory, traj_data, "trajectory")
    sim_data = scenario.get("sim", {})
    sim = replace(build(SimConfig, sim_data, "sim"), over.get("sim", {}), "sim")
    plant: ModelConfig | None = None
    if args.plant:
        plant = load_model(args.plant)
    elif "plant" in scenario:
        plant = build(ModelConfig, scenario["plant"], "plant")
    if "plant" in over:
        plant = replace(plant or cfg.model, over["plant"], "plant")
    return cfg, traj, sim, plant


def _cmd_sim(args: argparse.Namespace) -> int:
    cfg, traj, sim, plant = _sim_inputs(args)
    from rtctl.margins import margin_warning

    warning = margin_warning(cfg, traj, plant)
    if warning:
        print(f"rtctl: warning: {warning}", file=sys.stderr)
    result = simulate(cfg, traj, sim, plant)
    if args.save:
        result.save(args.save)
    if args.json:
        doc = {"metrics": result.metrics.as_dict(), **result.meta}
        print(json.dumps(json_safe(doc), indent=2, allow_nan=False))
        return 0
    # The plant's label: --plant's file, the scenario's [plant] or the controller's model,
    # with the plant options (--modes, ...) that changed it.
    label: str | None = str(args.plant) if args.plant else None
    if label is None and plant is not None and args.scenario:
        label = "scenario [plant]" if "plant" in load_toml(args.scenario) else None
    changes = [
        f"--{opt.replace('_', '-')} {getattr(args, opt):g}"
        for opt, (path, _) in _SIM_OPTIONS.items()
        if path.startswith("plant.") and getattr(args, opt, None) is not None
    ]
    if changes:
        label = f"{label or 'the controller model'} with {' '.join(changes)}"
    print(format_sim(cfg, traj, sim, label, result))
    return 0


def _run_faults(args: argparse.Namespace, ticks: int) -> list[Any]:
    """The ``--fault`` specs, checked against the driver and the run's length."""
    if not args.fault:
        return []
    if args.driver != "sim":
        raise ConfigError(
            "fault", f"only the sim driver injects faults; the driver is {args.driver!r}"
        )
    from drivers.sim import parse_fault

    faults = [parse_fault(text) for text in args.fault]
    for f in faults:
        if f.at_tick >= ticks:
            raise ConfigError(
                "fault.at_tick",
                f"{f.at_tick} in {str(f)!r}: the run has {ticks} ticks (0..{ticks - 1}); "
                "lengthen --seconds or inject earlier",
            )
    kinds = [f.kind for f in faults]
    for kind in dict.fromkeys(kinds):
        if kinds.count(kind) > 1:
            raise ConfigError(
                "fault.kind", f"{kind!r} given {kinds.count(kind)} times: one fault per kind"
            )
    return faults


def _cmd_run(args: argparse.Namespace) -> int:
    from drivers.registry import create_driver
    from rtctl.runner import run_paced

    cfg, traj, sim, plant = _sim_inputs(args)
    rt = realtime_option(cfg, args)
    args.driver = args.driver or cfg.driver.backend
    faults = _run_faults(args, max(1, round(sim.seconds * cfg.loop.rate_hz)))
    if args.driver == "sim":
        # [driver.sim] of the config, then the scenario's [sim], then the options.
        scenario, over = _overrides(args)
        options = cfg.driver.sim
        for layer in (scenario.get("sim", {}), over.get("sim", {})):
            given = {k: v for k, v in layer.items() if k != "seconds"}
            options = replace(options, given, "sim")
        driver = create_driver("sim", cfg, options, plant)
    else:
        driver = create_driver(args.driver, cfg)

    def inject(drv: Any) -> None:  # after open, before the loop's first read
        drv.inject_all(faults)

    with driver:
        report, _ = run_paced(
            cfg, driver, traj, sim.seconds, rt, on_open=inject if faults else None
        )
    report.extra["faults"] = [
        {"kind": f.kind, "at_tick": f.at_tick, "length": f.length, "value_us": f.value_us}
        for f in faults
    ]
    if args.json:
        print(json.dumps(json_safe(report.as_dict()), indent=2, allow_nan=False))
    else:
        print(format_run(cfg, traj, sim.seconds, args.driver, report))
    return 0 if report.status.trip_reason == "none" else 3


def _cmd_probe(args: argparse.Namespace) -> int:
    from drivers.probe import format_probe, probe

    if not 1 <= args.ticks <= 10**6:
        raise ConfigError("--ticks", f"{args.ticks}: allowed 1..1000000")
    report = probe(load_config(args.config), args.ticks)
    if args.json:
        print(json.dumps(json_safe(report.as_dict()), indent=2, allow_nan=False))
    else:
        print(format_probe(report))
    return 0 if report.ok else 1


def _cmd_schema(_: argparse.Namespace) -> int:
    for title, cls in (("config", RtctlConfig), ("trajectory", Trajectory), ("sim", SimConfig)):
        print(f"[{title}]")
        for field, allowed, doc in describe(cls):
            print(f"  {field:42s} {allowed}" + (f"  -- {doc}" if doc else ""))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the process exit code."""
    args = _parser().parse_args(argv)
    handlers = {
        "model": _cmd_model,
        "sim": _cmd_sim,
        "run": _cmd_run,
        "config-schema": _cmd_schema,
        "probe": _cmd_probe,
        **cli_service.HANDLERS,
        **cli_telemetry.HANDLERS,
        **cli_identify.HANDLERS,
        **cli_margins.HANDLERS,
    }
    try:
        return handlers[args.command](args)
    except ConfigError as exc:
        print(f"rtctl: invalid {exc.field}{_option_for(exc.field)}: {exc.reason}", file=sys.stderr)
        return 2
    except CommandError as exc:
        print(f"rtctl: the daemon refused: {exc}", file=sys.stderr)
        return 2
    except ServiceUnavailableError as exc:
        print(f"rtctl: {exc}", file=sys.stderr)
        return 4
    except RtctlError as exc:
        print(f"rtctl: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
