"""What the bench scripts share: their command line's common part, and a [loop] table
under which timing never trips a run on a shared machine (rtctl.config.NO_TIMING_TRIPS).

The scripts import it as ``common`` (bench/ is on their sys.path, as for machine.py).
"""

from __future__ import annotations

import argparse

from rtctl.config import NO_TIMING_TRIPS

__all__ = ["LENIENT_LOOP_TOML", "bench_args"]

LENIENT_LOOP_TOML = "[loop]\n" + "".join(f"{k} = {v}\n" for k, v in NO_TIMING_TRIPS.items())


def bench_args(doc: str | None, seconds: float, **counts: int) -> argparse.Namespace:
    """The parsed command line of a script described by ``doc`` (its first line is the
    description): ``--seconds`` (default ``seconds``), an integer option for each of
    ``counts`` (``--name``, its default), and ``--json``."""
    p = argparse.ArgumentParser(description=(doc or "").splitlines()[0])
    p.add_argument("--seconds", type=float, default=seconds)
    for name, default in counts.items():
        p.add_argument("--" + name.replace("_", "-"), type=int, default=default)
    p.add_argument("--json", action="store_true")
    return p.parse_args()
