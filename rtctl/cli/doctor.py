"""``rtctl doctor``: one screen that says whether this machine can run the daemon as
configured, and the fix for each thing that stops it (rtctl.service.doctor_checks)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rtctl.service.doctor_checks import Check

__all__ = ["HANDLERS", "add_parsers", "default_venv_paths", "exit_code", "format_report"]

_LABEL = {"ok": "ok  ", "warn": "warn", "fail": "FAIL", "skip": "skip"}


def add_parsers(sub: Any) -> None:
    """Register ``doctor`` on the top-level subparsers."""
    p = sub.add_parser(
        "doctor", help="check the kernel, RT limits, devices, laser, backend and permissions"
    )
    p.add_argument(
        "--config", type=Path, help="rtctl TOML config to check (default: the built-in defaults)"
    )
    p.add_argument(
        "--laser-timeout-s",
        type=float,
        default=1.0,
        help="wait this long for the laser's TCP ports, 0.01..30 s (default 1)",
    )
    p.add_argument("--json", action="store_true", help="machine-readable output")


def default_venv_paths() -> list[Path]:
    """What the service user must reach: this interpreter and the installed package."""
    import rtctl

    return [Path(sys.executable), Path(rtctl.__file__).parent]


def exit_code(checks: Sequence[Check]) -> int:
    """1 when a check failed (the configuration cannot run as configured), else 0."""
    return 1 if any(c.status == "fail" for c in checks) else 0


def _summary(checks: Sequence[Check], config: Path | None) -> str:
    counts = {s: sum(c.status == s for c in checks) for s in ("fail", "warn", "ok", "skip")}
    verdict = "cannot run as configured" if counts["fail"] else "can run as configured"
    where = str(config) if config is not None else "the built-in defaults"
    tally = ", ".join(f"{n} {s}" for s, n in counts.items())
    return f"rtctl doctor: {where} {verdict} ({tally})"


def format_report(checks: Sequence[Check], config: Path | None) -> str:
    """The summary line, then one line per check with its fix after ``-> fix:``."""
    width = max(len(c.name) for c in checks)
    lines = [_summary(checks, config)]
    for c in checks:
        line = f"{_LABEL[c.status]} {c.name:<{width}}  {c.detail}"
        if c.fix and c.status in ("warn", "fail"):
            line += f" -> fix: {c.fix}"
        lines.append(line)
    return "\n".join(lines)


def _doctor(args: argparse.Namespace) -> int:
    from rtctl.errors import ConfigError
    from rtctl.service.doctor_checks import run_checks

    if not 0.01 <= args.laser_timeout_s <= 30.0:
        raise ConfigError("--laser-timeout-s", f"expected 0.01..30 s, got {args.laser_timeout_s}")
    checks = run_checks(args.config, default_venv_paths(), args.laser_timeout_s)
    code = exit_code(checks)
    if args.json:
        config = str(args.config) if args.config is not None else None
        report = {"ok": code == 0, "config": config, "checks": [asdict(c) for c in checks]}
        print(json.dumps(report, indent=2))
    else:
        print(format_report(checks, args.config))
    return code


HANDLERS = {"doctor": _doctor}
