"""How fast the command line answers: ``rtctl status`` against a running daemon.

    python bench/cli.py [--runs 10] [--json]

A daemon on the simulated plant is started (as bench/channels.py does), then, back to back
and interleaved so that the machine's load hits both alike:

* ``python -c pass``: the interpreter's own start, the floor no command can beat;
* ``rtctl status``: start, parse, connect, one round trip, print, exit;
* ``import rtctl.cli`` alone, to show what the command line's imports cost.

Each is a fresh process; the wall time is the median of ``--runs`` (issue 13's target:
``rtctl status`` under 0.25 s on a quiet machine). Also printed: whether the status path
loaded numba or numpy (it must load neither).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from channels import REPO, _start_daemon
from machine import format_machine, machine_info

_PROBE = (
    "import sys\nfrom rtctl.cli import main\ncode = main(sys.argv[1:])\n"
    "print('heavy:', ','.join(m for m in ('numba', 'numpy') if m in sys.modules) or 'none')\n"
    "sys.exit(code)\n"
)


def _wall_s(argv: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(argv, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
    return time.perf_counter() - t0


def measure(cmd_endpoint: str, runs: int) -> dict[str, Any]:
    py = sys.executable
    cases = {
        "python_start": [py, "-c", "pass"],
        "import_cli": [py, "-c", "import rtctl.cli"],
        "status": [py, "-m", "rtctl.cli", "status", "--endpoint", cmd_endpoint],
    }
    times: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(runs):  # interleaved: a burst of load hits every case alike
        for name, argv in cases.items():
            times[name].append(_wall_s(argv))
    probe = subprocess.run(
        [py, "-c", _PROBE, "status", "--endpoint", cmd_endpoint],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    )
    heavy = probe.stdout.strip().splitlines()[-1].removeprefix("heavy: ")
    return {
        "runs": runs,
        **{f"{name}_median_s": statistics.median(t) for name, t in times.items()},
        **{f"{name}_min_s": min(t) for name, t in times.items()},
        "status_loaded": heavy,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as d:
        proc, cmd, _ = _start_daemon(Path(d))
        try:
            result = measure(cmd, args.runs)
        finally:
            proc.terminate()
            proc.wait(30)
    result["machine"] = machine_info()
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(format_machine(result["machine"]))
    print(f"fresh processes, median (min) of {result['runs']}, interleaved:")
    for name, label in (
        ("python_start", "python -c pass"),
        ("import_cli", "import rtctl.cli"),
        ("status", "rtctl status (running daemon)"),
    ):
        med, low = result[f"{name}_median_s"], result[f"{name}_min_s"]
        print(f"  {label:32s} {med * 1e3:7.1f} ms  ({low * 1e3:.1f} ms)")
    ok = result["status_median_s"] < 0.25
    print(f"  status target < 250 ms: {'met' if ok else 'NOT met'}")
    print(f"  status loaded numba/numpy: {result['status_loaded']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
