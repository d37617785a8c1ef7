"""``rtctl jitter``: can this machine run the configured loop? The verdict in one line, then
the detail.

The configured loop runs on the sim backend (a rig configuration's [loop] and [realtime]
on the sim backend: the rig is not driven) with the timing trips off, so the run always
completes; the configuration's own overrun rules are then replayed over the recorded
ticks (rtctl.engine.verdict) to say how often it would have tripped. When ``cyclictest``
is on PATH it runs for as long, at the same interval, policy and priority, for
comparison. bench/jitter.py keeps the full comparison (rounds, sleep-only, stalls).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rtctl.errors import ConfigError

if TYPE_CHECKING:
    from rtctl.config import RtctlConfig
    from rtctl.engine.runner import RunReport
    from rtctl.engine.verdict import Replay, TripRules
    from rtctl.rt.realtime import RealtimeConfig

__all__ = ["HANDLERS", "CyclictestFigures", "add_parsers", "parse_cyclictest_p99"]

SECONDS_MIN, SECONDS_MAX = 0.1, 600.0  # the run keeps every telemetry row: 1.6 MB/s at 20 kHz
CT_HIST_MAX_US = 10_000
NOT_INSTALLED = "cyclictest not installed (apt install rt-tests)"


def add_parsers(sub: Any) -> None:
    p = sub.add_parser(
        "jitter",
        help="can this machine run the configured loop? the verdict first, then the detail",
    )
    p.add_argument(
        "--seconds",
        type=float,
        default=10.0,
        help=f"how long to run the loop (and cyclictest), {SECONDS_MIN:g}..{SECONDS_MAX:g} s "
        "(default 10)",
    )
    p.add_argument("--config", type=Path, help="rtctl TOML config whose [loop] is judged")
    p.add_argument("--json", action="store_true", help="machine-readable output, same figures")
    p.add_argument(
        "--no-realtime",
        action="store_true",
        help="run the loop without SCHED_FIFO, memory locking or cpu_dma_latency",
    )
    p.add_argument(
        "--no-cyclictest", action="store_true", help="skip the cyclictest comparison run"
    )


def check_seconds(seconds: float) -> float:
    if not SECONDS_MIN <= seconds <= SECONDS_MAX:
        raise ConfigError("--seconds", f"{seconds:g}: allowed {SECONDS_MIN:g}..{SECONDS_MAX:g} s")
    return seconds


# -- cyclictest ------------------------------------------------------------------------------
@dataclass(frozen=True)
class CyclictestFigures:
    """cyclictest's wake-up lateness (1 us bins; an overflow counts at the range's end)."""

    samples: int
    p50_us: float
    p99_us: float
    max_us: float


def parse_cyclictest_p99(text: str) -> CyclictestFigures:
    """``--histogram`` output: thread 0's ``bin count`` rows, ``# Max Latencies`` and
    ``# Histogram Overflows``; quantiles are bin upper edges (loopstats' convention)."""
    from rtctl.engine.loopstats import histogram_quantile_ns

    bins: dict[int, int] = {}
    summary: dict[str, int] = {}
    for line in text.splitlines():
        if line.startswith("# ") and ":" in line:
            name, _, values = line[2:].partition(":")
            if values.split() and values.split()[0].isdigit():
                summary[name] = int(values.split()[0])
        elif line[:1].isdigit():
            cols = line.split()
            bins[int(cols[0])] = int(cols[1])
    if not bins or "Max Latencies" not in summary:
        raise ValueError("cyclictest output without a histogram or '# Max Latencies'")
    import numpy as np  # here, not at import: the CLI's other commands load no numpy

    counts = np.zeros(max(bins) + 2, dtype=np.int64)
    for b, c in bins.items():
        counts[b] = c
    counts[-1] = summary.get("Histogram Overflows", 0)
    return CyclictestFigures(
        int(counts.sum()),
        histogram_quantile_ns(counts, 1000, 0.5) / 1e3,
        histogram_quantile_ns(counts, 1000, 0.99) / 1e3,
        float(summary["Max Latencies"]),
    )


def cyclictest_command(exe: str, rt: RealtimeConfig, loops: int, period_us: int) -> list[str]:
    """The loop's interval, policy, priority and CPUs, for as many wake-ups as its ticks."""
    policy = ["--policy=fifo", f"--priority={rt.priority}"] if rt.sched_fifo else []
    return (
        [exe, f"--interval={period_us}", f"--loops={loops}", "--threads=1", "--quiet"]
        + (["--mlockall"] if rt.lock_memory else [])
        + policy
        + [f"--histogram={CT_HIST_MAX_US}"]
        + ([f"--affinity={','.join(map(str, rt.cpus))}"] if rt.cpus else [])
    )


def run_cyclictest(
    rt: RealtimeConfig, loops: int, period_us: int
) -> tuple[CyclictestFigures | None, str]:
    """(figures, note): None and why when it is not installed or failed."""
    exe = shutil.which("cyclictest")
    if exe is None:
        return None, NOT_INSTALLED
    cmd = cyclictest_command(exe, rt, loops, period_us)
    timeout_s = 10 + 3 * loops * period_us * 1e-6
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=timeout_s)
        if proc.returncode != 0:
            return None, f"cyclictest exited {proc.returncode}: {proc.stderr.strip()[:200]}"
        return parse_cyclictest_p99(proc.stdout), " ".join(cmd)
    except (OSError, subprocess.SubprocessError, ValueError) as exc:
        return None, f"cyclictest failed: {exc}"


# -- the run ---------------------------------------------------------------------------------
def backend_note(cfg: RtctlConfig) -> str:
    if cfg.driver.backend == "sim":
        return "sim backend (the configuration's)"
    return (
        f"sim backend with the configuration's [loop] and [realtime] (its backend "
        f"{cfg.driver.backend!r} is not driven)"
    )


def run_loop(cfg: RtctlConfig, rt: RealtimeConfig, seconds: float) -> tuple[RunReport, Any]:
    """The configured loop on the sim backend with the timing trips off, every row kept."""
    from rtctl.config import NO_TIMING_TRIPS
    from rtctl.driver.registry import create_driver
    from rtctl.engine.runner import run_paced
    from rtctl.physics.reference import Trajectory
    from rtctl.schema import build, replace, to_dict

    lenient = replace(cfg, {"loop": dict(NO_TIMING_TRIPS)})
    traj = build(Trajectory, to_dict(cfg.trajectory), "trajectory")
    driver = create_driver(lenient, "sim", options=cfg.driver.options("sim"))
    with driver:
        return run_paced(lenient, driver, traj, seconds, rt, True)


def judge(cfg: RtctlConfig, report: RunReport, rows: Any) -> tuple[TripRules, Replay]:
    """The configuration's rules replayed over the recorded ticks."""
    import numpy as np

    from rtctl.engine.verdict import TripRules, reconcile, replay_trips
    from rtctl.kernels.layout import TEL_LATE_NS, TEL_SEQ

    rules = TripRules.from_config(cfg)
    if rows.size == 0:
        return rules, replay_trips(rules, np.zeros(0), np.zeros(0))
    st = report.stats
    replay = replay_trips(rules, rows[:, TEL_SEQ], rows[:, TEL_LATE_NS], st.compute_p50_us * 1e3)
    return rules, reconcile(rules, replay, st.max_consecutive_missed, st.max_late_fraction)


def rules_text(rules: TripRules, cfg: RtctlConfig) -> str:
    loop = cfg.loop
    parts = [
        f"{rules.consecutive_slots} missed slots in a row"
        if rules.consecutive_slots > 0
        else "consecutive off",
        f"> {rules.window_max_slots} missed slots in {loop.miss_window_s:g} s"
        if rules.window_max_slots >= 0
        else "window off",
        f"density ({loop.late_window_s * 1e3:g} ms) > {loop.max_late_fraction:g}"
        if rules.max_density <= 1
        else "density off",
    ]
    return "; ".join(parts)


def figures(
    cfg: RtctlConfig,
    seconds: float,
    report: RunReport,
    rules: TripRules,
    replay: Replay,
    ct: CyclictestFigures | None,
    ct_note: str,
) -> dict[str, Any]:
    """Everything the text shows, as plain data (the --json document)."""
    from rtctl.engine.verdict import verdict_line

    st = report.stats
    line = verdict_line(
        cfg.loop.rate_hz, rules, replay, seconds, st.late_p99_us, ct.p99_us if ct else None
    )
    dt_s = 1.0 / cfg.loop.rate_hz
    return {
        "verdict": line,
        "would_trip": bool(replay.trips),
        "rate_hz": cfg.loop.rate_hz,
        "seconds": seconds,
        "backend": backend_note(cfg),
        "rules": asdict(rules),
        "trips": [{**asdict(t), "t_s": t.tick * dt_s} for t in replay.trips],
        "trips_by_rule": replay.trips_by_rule(),
        "ticks": replay.ticks,
        "missed_ticks": replay.missed_ticks,
        "skipped_slots": replay.skipped_slots,
        "longest_miss_slots": replay.longest_miss_slots,
        "longest_miss_limit_slots": rules.consecutive_slots,
        "max_density": replay.max_density,
        "engine_longest_miss_slots": st.max_consecutive_missed,
        "engine_max_density": st.max_late_fraction,
        "late_p50_us": st.late_p50_us,
        "late_p99_us": st.late_p99_us,
        "late_max_us": st.late_max_us,
        "compute_p50_us": st.compute_p50_us,
        "telemetry_rows": report.telemetry_rows,
        "telemetry_gaps": report.telemetry_gaps,
        "telemetry_dropped": st.telemetry_dropped,
        "realtime_lacks": report.realtime_lacks,
        "cyclictest": asdict(ct) if ct else None,
        "cyclictest_note": ct_note,
    }


def format_jitter(d: dict[str, Any], rules_desc: str) -> str:
    """The verdict, then one line per topic."""
    by_rule = ", ".join(f"{k} {v}" for k, v in d["trips_by_rule"].items())
    first = d["trips"][0] if d["trips"] else None
    lines = [
        d["verdict"],
        f"  run: {d['seconds']:g} s at {d['rate_hz']:g} Hz on the {d['backend']}, timing trips "
        "off; the configuration's overrun rules replayed over its ticks",
        f"  rules: {rules_desc}",
        f"  trips: {len(d['trips'])} ({by_rule}), each cleared at once"
        + (
            f"; first at {first['t_s']:.3f} s: {first['rule']} {first['value']:g} "
            f"(limit {first['limit']:g})"
            if first
            else ""
        ),
        f"  missed: {d['missed_ticks']} ticks, {d['skipped_slots']} skipped slots; longest "
        f"{d['longest_miss_slots']} slots, max density {d['max_density']:.3f} (the loop's own "
        f"count: {d['engine_longest_miss_slots']} slots, {d['engine_max_density']:.3f})",
        f"  lateness p50 {d['late_p50_us']:.1f} us, p99 {d['late_p99_us']:.1f} us, max "
        f"{d['late_max_us']:.1f} us; compute p50 {d['compute_p50_us']:.2f} us",
    ]
    ct = d["cyclictest"]
    if ct:
        lines.append(
            f"  cyclictest: p50 {ct['p50_us']:.0f} us, p99 {ct['p99_us']:.0f} us, max "
            f"{ct['max_us']:.0f} us over {ct['samples']} wake-ups ({d['cyclictest_note']})"
        )
    else:
        lines.append(f"  {d['cyclictest_note']}")
    lacks = "; ".join(d["realtime_lacks"]) or "nothing"
    lines.append(f"  realtime {d['realtime']}: lacks {lacks}")
    lines.append(
        f"  telemetry: {d['telemetry_rows']} rows, {d['telemetry_gaps']} gaps, "
        f"{d['telemetry_dropped']} dropped (a tick not recorded counts as on time)"
    )
    lines.append("  full comparison: python bench/jitter.py")
    return "\n".join(lines)


def _cmd_jitter(args: argparse.Namespace) -> int:
    from rtctl.config import load_config
    from rtctl.physics.sim import json_safe
    from rtctl.schema import replace

    seconds = check_seconds(args.seconds)
    cfg = load_config(args.config)
    rt = cfg.realtime
    if args.no_realtime:
        rt = replace(rt, {"sched_fifo": False, "lock_memory": False, "cpu_dma_latency": False})
    report, rows = run_loop(cfg, rt, seconds)
    rules, replay = judge(cfg, report, rows)
    period_us = round(1e6 / cfg.loop.rate_hz)
    ct, note = (None, "cyclictest not run (--no-cyclictest)")
    if not args.no_cyclictest:
        ct, note = run_cyclictest(rt, max(1, round(seconds * cfg.loop.rate_hz)), period_us)
    d = figures(cfg, seconds, report, rules, replay, ct, note)
    d["realtime"] = "off (--no-realtime)" if args.no_realtime else "as configured ([realtime])"
    if args.json:
        print(json.dumps(json_safe(d), indent=2, allow_nan=False))
    else:
        print(format_jitter(d, rules_text(rules, cfg)), flush=True)
    return 1 if replay.trips else 0


HANDLERS = {"jitter": _cmd_jitter}
