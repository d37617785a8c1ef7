"""Options several rtctl commands share: the simulation options, the controller model file
and the RT request. Light to import (no numpy, no numba): every command's parser uses it."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from rtctl.errors import ServiceUnavailableError
from rtctl.protocol.endpoints import ipc_path
from rtctl.schema import replace, to_dict

if TYPE_CHECKING:
    from rtctl.config import RtctlConfig
    from rtctl.rt.realtime import RealtimeConfig

__all__ = ["SIM_OPTIONS", "START_HINT", "apply_model_option", "realtime_option", "require_socket"]

START_HINT = (
    "start the service with `systemctl start rtctl`, `rtctl serve --config FILE`, "
    "or `make serve` in a checkout"
)

# CLI option -> dotted path inside {"config", "trajectory", "sim", "plant"}; "plant" options
# change the simulated plant (the controller's model unless --plant or [plant] give one).
SIM_OPTIONS: dict[str, tuple[str, type]] = {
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


def apply_model_option(cfg: RtctlConfig, model_file: Path | None) -> RtctlConfig:
    """``cfg`` with its [model] replaced by a model TOML (``--model``), validated whole."""
    from rtctl.config import load_model

    if model_file is None:
        return cfg
    return replace(cfg, {"model": to_dict(load_model(model_file))})


def realtime_option(cfg: RtctlConfig, args: argparse.Namespace) -> RealtimeConfig:
    """The loop thread's RT request after ``--no-realtime`` and ``--cpu``."""
    rt = cfg.realtime
    if args.no_realtime:
        rt = replace(rt, {"sched_fifo": False, "lock_memory": False, "cpu_dma_latency": False})
    if args.cpu:
        rt = replace(rt, {"cpus": args.cpu}, "realtime")
    return rt


def require_socket(endpoint: str) -> None:
    """ServiceUnavailableError at once when an ``ipc://`` endpoint's socket file does not
    exist: no daemon serves there, and waiting out a timeout would only hide why."""
    path = ipc_path(endpoint)
    if path is not None and not path.exists():
        raise ServiceUnavailableError(
            f"{path} does not exist: no rtctl daemon is serving {endpoint}; {START_HINT}"
        )
