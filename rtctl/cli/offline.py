"""The offline commands of ``rtctl``: ``model``, ``sim``, ``run``, ``config-schema`` and
``probe``. They need the compiled kernels, so rtctl.cli imports this module only when one of
them is chosen (the commands that talk to a daemon never load numba)."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from rtctl.cli.common import SIM_OPTIONS, apply_model_option, realtime_option
from rtctl.cli.report import format_model, format_run, format_sim
from rtctl.config import ModelConfig, RtctlConfig, load_config, load_model, load_toml
from rtctl.errors import ConfigError
from rtctl.physics.margins import margin_warning
from rtctl.physics.reference import Trajectory
from rtctl.physics.sim import SimConfig, json_safe, simulate
from rtctl.schema import build, describe, replace, to_dict

__all__ = ["HANDLERS"]


def _set(tree: dict[str, Any], dotted: str, value: Any) -> None:
    node = tree
    *parents, leaf = dotted.split(".")
    for key in parents:
        node = node.setdefault(key, {})
    node[leaf] = value


def _cmd_model(args: argparse.Namespace) -> int:
    from rtctl.physics.model import modal_model
    from rtctl.physics.sim import json_safe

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
    for opt, (path, _) in SIM_OPTIONS.items():
        value = getattr(args, opt)
        if value is not None:
            _set(over, path, value)
    return scenario, over


def _sim_inputs(args: argparse.Namespace) -> tuple[RtctlConfig, Trajectory, SimConfig, Any]:
    from rtctl.physics.sim import SimConfig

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
    from rtctl.physics.sim import json_safe

    cfg, traj, sim, plant = _sim_inputs(args)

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
        for opt, (path, _) in SIM_OPTIONS.items()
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
    from rtctl.driver.registry import create_driver
    from rtctl.engine.runner import run_paced
    from rtctl.physics.sim import json_safe

    cfg, traj, sim, plant = _sim_inputs(args)
    rt = realtime_option(cfg, args)
    args.driver = args.driver or cfg.driver.backend
    faults = _run_faults(args, max(1, round(sim.seconds * cfg.loop.rate_hz)))
    if args.driver == "sim":
        # [driver.sim] of the config, then the scenario's [sim], then the options.
        scenario, over = _overrides(args)
        options = cfg.driver.options("sim")
        for layer in (scenario.get("sim", {}), over.get("sim", {})):
            given = {k: v for k, v in layer.items() if k != "seconds"}
            options = replace(options, given, "sim")
        driver = create_driver(cfg, "sim", options=options, plant=plant)
    else:
        driver = create_driver(cfg, args.driver)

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
    from rtctl.physics.sim import SimConfig

    for title, cls in (("config", RtctlConfig), ("trajectory", Trajectory), ("sim", SimConfig)):
        print(f"[{title}]")
        for field, allowed, doc in describe(cls):
            print(f"  {field:42s} {allowed}" + (f"  -- {doc}" if doc else ""))
    return 0


HANDLERS = {
    "model": _cmd_model,
    "sim": _cmd_sim,
    "run": _cmd_run,
    "config-schema": _cmd_schema,
    "probe": _cmd_probe,
}
