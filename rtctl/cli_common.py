"""Options several rtctl commands share: the controller model file and the RT request."""

from __future__ import annotations

import argparse
from pathlib import Path

from rtctl.config import RtctlConfig, load_model
from rtctl.realtime import RealtimeConfig
from rtctl.schema import replace, to_dict

__all__ = ["apply_model_option", "realtime_option"]


def apply_model_option(cfg: RtctlConfig, model_file: Path | None) -> RtctlConfig:
    """``cfg`` with its [model] replaced by a model TOML (``--model``), validated whole."""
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
