"""What a benchmark ran on: printed at the top of every bench script's report."""

from __future__ import annotations

import os
import platform
import subprocess
from importlib import metadata

__all__ = ["format_machine", "machine_info"]


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _version(pkg: str) -> str:
    try:
        return metadata.version(pkg)
    except metadata.PackageNotFoundError:
        return "absent"


def _gcc() -> str:
    try:
        out = subprocess.run(["gcc", "--version"], capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return "absent"
    return out.stdout.splitlines()[0]


def machine_info() -> dict[str, str]:
    """CPU, cores, kernel and the versions that decide the numbers."""
    return {
        "cpu": _cpu_model(),
        "cores": str(os.cpu_count()),
        "kernel": platform.release(),
        "python": platform.python_version(),
        "numpy": _version("numpy"),
        "numba": _version("numba"),
        "llvmlite": _version("llvmlite"),
        "gcc": _gcc(),
    }


def format_machine(info: dict[str, str] | None = None) -> str:
    info = info or machine_info()
    return "machine: " + "; ".join(f"{k} {v}" for k, v in info.items())
