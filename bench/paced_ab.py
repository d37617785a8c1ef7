"""The paced loop's compute per tick against an earlier revision's, in one process.

A loop refactoring must not cost tick time, and this machine is shared and noisy, so the
two loops run alternately in the same process on the same simulated plant: the current
``rtctl.kernels.paced.paced_loop`` and the one of ``--against`` (a git revision; its
``rtctl/kernels/paced.py`` is written to a temporary module that imports today's
kernels, so it must still import). Each round runs each loop for ``--seconds`` of
paced ticks (no real-time scheduling, overrun trips off) and reads the compute histogram
(read to write done, 20 ns bins). Printed: each round's p10/p50/mean, the medians over
the rounds, the ratio current/against, and each loop's first-call CPU time (its compile).

Usage: .venv/bin/python bench/paced_ab.py [--against REV] [--seconds S] [--rounds N] [--json]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
from functools import partial
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import LENIENT_LOOP_TOML
from machine import format_machine, machine_info

import rtctl.engine.engine as engine_module
import rtctl.kernels.paced as current
from drivers.sim import SimDriver
from rtctl.config import load_config
from rtctl.engine.engine import Engine
from rtctl.engine.runner import run_paced
from rtctl.kernels.layout import TM_COMPUTE_BIN_NS
from rtctl.trajectory import Trajectory

REPO = Path(__file__).resolve().parents[1]


def revision_module(rev: str, where: Path) -> ModuleType:
    """``rtctl/kernels/paced.py`` as of ``rev``, imported as a module of its own."""
    src = subprocess.run(
        ["git", "-C", str(REPO), "show", f"{rev}:rtctl/kernels/paced.py"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    path = where / "paced_against.py"
    path.write_text(src, encoding="utf-8")
    spec = importlib.util.spec_from_file_location("paced_against", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def quantile_ns(hist: np.ndarray, bin_ns: int, q: float) -> float:
    cum = np.cumsum(hist)
    return float((np.searchsorted(cum, q * cum[-1]) + 0.5) * bin_ns)


def one_run(loop: Any, seconds: float) -> tuple[dict[str, float], float]:
    """Run ``loop`` (a paced_loop) through the engine; its compute figures and CPU time."""
    # The engine takes its loop from loop_for (rtctl.engine.loopcache): this one instead,
    # compiled in this process for the driver's kernels.
    engine_module.loop_for = lambda read, write: partial(loop, read, write)  # type: ignore[attr-defined]
    cfg = load_config(tomllib.loads(LENIENT_LOOP_TOML))
    caught: list[Engine] = []
    cpu0 = time.process_time()
    with SimDriver(cfg) as drv:
        report, _ = run_paced(cfg, drv, Trajectory(), seconds, None, False, caught.append)
    cpu_s = time.process_time() - cpu0
    hist = caught[0].hist_compute.copy()
    bin_ns = int(caught[0].arrays.timing[TM_COMPUTE_BIN_NS])
    figures = {
        "p10_ns": quantile_ns(hist, bin_ns, 0.1),
        "p50_ns": quantile_ns(hist, bin_ns, 0.5),
        "mean_ns": report.stats.compute_mean_us * 1e3,
    }
    return figures, cpu_s


def main() -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    p.add_argument("--against", default="HEAD", help="git revision of the baseline loop")
    p.add_argument("--seconds", type=float, default=1.0)
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        loops = {
            "current": current.paced_loop,
            args.against: revision_module(args.against, Path(tmp)).paced_loop,
        }
        compile_cpu_s = {}
        for name, loop in loops.items():  # the first call compiles: not a timed round
            _, compile_cpu_s[name] = one_run(loop, args.seconds)
        rounds: dict[str, list[dict[str, float]]] = {name: [] for name in loops}
        for _ in range(args.rounds):
            for name, loop in loops.items():
                rounds[name].append(one_run(loop, args.seconds)[0])
    medians = {
        name: {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        for name, runs in rounds.items()
    }
    base = medians[args.against]
    ratio = {k: medians["current"][k] / base[k] for k in base}
    out = {
        "machine": machine_info(),
        "against": args.against,
        "rounds": rounds,
        "median": medians,
        "ratio_current_over_against": ratio,
        "first_call_cpu_s": compile_cpu_s,
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(format_machine(out["machine"]))
    for i in range(args.rounds):
        for name in loops:
            r = rounds[name][i]
            figures = "  ".join(f"{k[:-3]} {r[k]:.0f}" for k in ("p10_ns", "p50_ns", "mean_ns"))
            print(f"round {i + 1} {name:>10}: {figures} ns")
    for name, m in medians.items():
        figures = "  ".join(f"{k[:-3]} {m[k]:.0f}" for k in ("p10_ns", "p50_ns", "mean_ns"))
        print(f"median {name:>10}: {figures} ns; first call {compile_cpu_s[name]:.1f} s CPU")
    figures = "  ".join(f"{k[:-3]} {ratio[k]:.3f}" for k in ("p10_ns", "p50_ns", "mean_ns"))
    print(f"current/{args.against}: {figures}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
