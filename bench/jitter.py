"""Wake-up jitter of rtctl's paced loop next to cyclictest's, on this machine, back to back.

    python bench/jitter.py [--seconds 10] [--rounds 2] [--no-cyclictest] [--json] [--cpu N]

Runs, interleaved in ``--rounds`` rounds of ``seconds / rounds`` each (so a noisy minute of
the VM hits every tool alike): rtctl's loop as configured (sleep, then spin the last
``spin_margin_us``), rtctl sleeping to the deadline (spin margin 0: what cyclictest does),
and cyclictest at the same interval, policy and priority. Both measure the wake-up time past
the intended time; both skip the periods a late wake-up overran. Prints per-round and
combined figures, the ratios rtctl/cyclictest against the 1.2x targets, and for rtctl its
compute time, telemetry and tracking. Exit 0 even when a target is missed: a measurement.

The first line is ``rtctl jitter``'s verdict (rtctl.engine.verdict): the default
configuration's overrun rules replayed over the "rtctl" runs, which ran with them off.
The progress lines are printed after it, so they come at the end of the run.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import format_machine, machine_info

from drivers.sim import SimDriver
from rtctl.config import RtctlConfig
from rtctl.engine.engine import COMPUTE_BIN_NS, LATE_BIN_NS, Engine
from rtctl.engine.loopstats import histogram_quantile_ns
from rtctl.engine.runner import RunReport, run_paced
from rtctl.engine.verdict import Replay, TripRules, reconcile, replay_trips, verdict_line
from rtctl.errors import RtctlError
from rtctl.kernels.layout import TEL_LATE_NS, TEL_SEQ, TEL_SLOT, TEL_T, TEL_XD, TEL_Y
from rtctl.physics.metrics import SETTLE_S
from rtctl.physics.reference import Trajectory
from rtctl.physics.sim import SimConfig, json_safe, simulate
from rtctl.rt.realtime import RealtimeConfig
from rtctl.schema import replace

CT_HIST_MAX_US = 10_000  # cyclictest histogram range: 200 periods before it overflows
RATIO_TARGET = 1.2
COMPUTE_TARGET_US = 1.0
STALL_MERGE_S = 1e-3  # late wake-ups closer than this belong to one stall
STALL_TOL_S = 1e-4  # a stall "recurs" at a lag when another one falls within this of it
CONFIGS = {"rtctl": None, "rtctl sleep-only": 0.0}  # name -> spin_margin_us override
TRAJ = Trajectory(amplitude_um=20.0, freq_rad_s=2500.0)
_HEADER = re.compile(r"^# (Total|Min Latencies|Avg Latencies|Max Latencies|Histogram Overflows):")


class BenchError(Exception):
    """The measurement could not be made (a tool failed, output unreadable)."""


@dataclass(frozen=True)
class LateHistogram:
    """Lateness counts in ``bin_ns`` bins, the last bin holding everything beyond: the one
    shape both tools' results take, so both go through the same quantile code."""

    bin_ns: int
    counts: np.ndarray
    max_ns: float
    skipped_slots: int

    def merged(self, other: LateHistogram) -> LateHistogram:
        return LateHistogram(
            self.bin_ns,
            self.counts + other.counts,
            max(self.max_ns, other.max_ns),
            self.skipped_slots + other.skipped_slots,
        )


@dataclass(frozen=True)
class Figures:
    """Wake-up figures of one tool. A slot is missed when no wake-up happened in it (the
    sample woke a whole period late); rate = missed slots / (samples + missed slots)."""

    samples: int
    p50_us: float
    p99_us: float
    p999_us: float
    max_us: float
    late_samples: int  # woke >= one period late
    skipped_slots: int
    missed_slot_pct: float


def figures(h: LateHistogram, period_ns: int) -> Figures:
    """Quantiles are the upper edge of their bin (rtctl.engine.loopstats' convention)."""
    p50, p99, p999 = (
        histogram_quantile_ns(h.counts, h.bin_ns, q) / 1e3 for q in (0.5, 0.99, 0.999)
    )
    samples = int(h.counts.sum())
    slots = samples + h.skipped_slots
    return Figures(
        samples,
        p50,
        p99,
        p999,
        h.max_ns / 1e3,
        int(h.counts[period_ns // h.bin_ns :].sum()),
        h.skipped_slots,
        100.0 * h.skipped_slots / slots if slots else math.nan,
    )


# -- cyclictest ------------------------------------------------------------------------------
@dataclass(frozen=True)
class CyclictestResult:
    """One thread's histogram (1 us bins, latency truncated to whole us) and summary."""

    counts_us: np.ndarray
    total: int
    min_us: int
    avg_us: int
    max_us: int
    overflows: int


def parse_cyclictest(text: str) -> CyclictestResult:
    """Read ``--histogram`` output: ``bin count [count...]`` rows and ``# Name: v [v...]``
    summary lines; thread 0's column (a ``--histofall`` summary column is ignored)."""
    bins: dict[int, int] = {}
    summary: dict[str, int] = {}
    for line in text.splitlines():
        if (m := _HEADER.match(line)) and (values := line[m.end() :].split()):
            summary[m.group(1)] = int(values[0])
        elif line[:1].isdigit():
            cols = line.split()
            bins[int(cols[0])] = int(cols[1])
    missing = {"Total", "Max Latencies", "Histogram Overflows"} - summary.keys()
    if not bins or missing:
        raise BenchError(f"cyclictest output without histogram or {', '.join(sorted(missing))}")
    counts = np.zeros(max(bins) + 1, dtype=np.int64)
    for b, c in bins.items():
        counts[b] = c
    return CyclictestResult(
        counts,
        summary["Total"],
        summary.get("Min Latencies", -1),
        summary.get("Avg Latencies", -1),
        summary["Max Latencies"],
        summary["Histogram Overflows"],
    )


def cyclictest_histogram(r: CyclictestResult, period_us: int) -> LateHistogram:
    """cyclictest moves its next deadline past 'now' after a late wake-up, skipping
    floor(latency / interval) periods, as rtctl does: count them from the bins. An
    overflow's latency is unknown beyond >= the range, so those count as a lower bound."""
    bins = np.arange(r.counts_us.size)
    skipped = int((r.counts_us * (bins // period_us)).sum())
    if r.overflows:
        skipped += (r.overflows - 1) * (r.counts_us.size // period_us) + r.max_us // period_us
    counts = np.append(r.counts_us, r.overflows)
    return LateHistogram(1000, counts, float(r.max_us) * 1e3, skipped)


def run_cyclictest(exe: str, loops: int, period_us: int, priority: int, cpu: int | None) -> str:
    """cyclictest for as many wake-ups as rtctl's ticks (rtctl also ends on a tick count)."""
    cmd = [
        exe,
        "--mlockall",
        f"--priority={priority}",
        "--policy=fifo",
        f"--interval={period_us}",
        f"--loops={loops}",
        "--threads=1",
        "--quiet",
        f"--histogram={CT_HIST_MAX_US}",
    ] + ([f"--affinity={cpu}"] if cpu is not None else [])
    timeout_s = 10 + 3 * loops * period_us * 1e-6
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=timeout_s)
    if proc.returncode != 0:
        raise BenchError(f"{' '.join(cmd)} exited {proc.returncode}: {proc.stderr.strip()}")
    return proc.stdout


# -- rtctl -----------------------------------------------------------------------------------
@dataclass
class RtctlRun:
    """One paced run, reduced to what the report needs (the telemetry is let go)."""

    hist: LateHistogram
    compute_counts: np.ndarray
    report: RunReport
    error_m: np.ndarray  # y - xd after the ramp and settling, every tick
    stall_s: np.ndarray  # intended deadline of each stall's first late wake-up
    replay: Replay  # the default configuration's overrun rules over this run's ticks


def bench_config(spin_margin_us: float | None) -> RtctlConfig:
    """The defaults, with the overrun trip off: a VM hiccup must not end the measurement."""
    loop: dict[str, Any] = {
        "trip_consecutive_misses": 0,
        "max_miss_fraction": 1.0,
        "max_late_fraction": 1.0,
    }
    if spin_margin_us is not None:
        loop["spin_margin_us"] = spin_margin_us
    return replace(RtctlConfig(), {"loop": loop})


def stall_times(rows: np.ndarray, period_ns: int) -> np.ndarray:
    """When each stall began: ticks that woke a period or more late, merged within 1 ms."""
    late = rows[:, TEL_LATE_NS]
    hit = late >= period_ns
    slot = rows[hit, TEL_SLOT] - late[hit] // period_ns  # the slot it should have run in
    t: np.ndarray = slot * (period_ns * 1e-9)
    first = np.concatenate(([True], np.diff(t) > STALL_MERGE_S)) if t.size else t.astype(bool)
    return t[first]


def run_rtctl(cfg: RtctlConfig, rt: RealtimeConfig, seconds: float) -> RtctlRun:
    """run_paced on a fresh simulated plant; the engine is caught through the progress
    callback, whose histograms (not in the report) let rounds be combined exactly."""
    caught: list[Engine] = []
    with SimDriver(cfg) as driver:
        report, rows = run_paced(cfg, driver, TRAJ, seconds, rt, True, caught.append)
    if not caught or rows.size == 0:
        raise BenchError("the run ended before its first progress report: use more --seconds")
    eng, st = caught[0], report.stats
    hist = LateHistogram(LATE_BIN_NS, eng.hist_late.copy(), st.late_max_us * 1e3, st.skipped_slots)
    steady = rows[:, TEL_T] >= TRAJ.start_s + TRAJ.ramp_s + SETTLE_S
    keep = steady & np.isfinite(rows[:, TEL_XD])
    error = rows[keep, TEL_Y] - rows[keep, TEL_XD]
    stalls = stall_times(rows, round(1e9 / cfg.loop.rate_hz))
    rules = TripRules.from_config(RtctlConfig())
    late_ns, compute_ns = rows[:, TEL_LATE_NS], st.compute_p50_us * 1e3
    replay = replay_trips(rules, rows[:, TEL_SEQ], late_ns, compute_ns)
    replay = reconcile(rules, replay, st.max_consecutive_missed, st.max_late_fraction)
    return RtctlRun(hist, eng.hist_compute.copy(), report, error, stalls, replay)


def combined_replay(runs: list[RtctlRun]) -> Replay:
    """The rounds' replays as one: each round is a fresh loop, so trips add up."""
    return Replay(
        sum(r.replay.ticks for r in runs),
        [t for r in runs for t in r.replay.trips],
        max(r.replay.longest_miss_slots for r in runs),
        max(r.replay.max_density for r in runs),
        sum(r.replay.missed_ticks for r in runs),
        sum(r.replay.skipped_slots for r in runs),
    )


def bench_verdict(b: Bench, c: dict[str, Any]) -> str:
    """rtctl jitter's first line, for the default configuration's "rtctl" runs."""
    base = RtctlConfig()
    figs = c["figures"]
    ct = figs["cyclictest"]["p99_us"] if "cyclictest" in figs else None
    replay = combined_replay(b.rtctl_runs["rtctl"])
    rules = TripRules.from_config(base)
    return verdict_line(base.loop.rate_hz, rules, replay, b.seconds, figs["rtctl"]["p99_us"], ct)


def _recurring(t: np.ndarray, lag_s: float) -> tuple[np.ndarray, int]:
    """The delays to the next stall found lag_s +- STALL_TOL_S after each stall, and how
    many stalls had that window inside the run."""
    base = t[t + lag_s + STALL_TOL_S <= t[-1]]
    lo = np.searchsorted(t, base + lag_s - STALL_TOL_S)
    hi = np.searchsorted(t, base + lag_s + STALL_TOL_S, side="right")
    hit = hi > lo
    return t[lo[hit]] - base[hit], base.size


def stall_period(stalls: list[np.ndarray]) -> tuple[float, float]:
    """(period ms, fraction of stalls followed by another one period later): the shortest
    lag in 0.5..50 ms recurring nearly (80 %) as often as the best, so the fundamental wins
    over its multiples. Spacings alone would mislead: two 10 ms sources 2 ms apart space
    their stalls 2 and 8 ms apart; recurrence finds the 10 ms."""
    runs = [s for s in stalls if s.size >= 5]
    if not runs:
        return math.nan, math.nan
    lags = np.arange(0.5e-3, 50e-3, 0.05e-3)
    found = [[_recurring(t, lag) for t in runs] for lag in lags]
    score = np.array([sum(d.size for d, _ in f) / max(1, sum(n for _, n in f)) for f in found])
    i = int(np.flatnonzero(score >= 0.8 * score.max())[0])
    while i + 1 < score.size and score[i + 1] > score[i]:
        i += 1
    delays = np.concatenate([d for d, _ in found[i]])
    return float(np.median(delays)) * 1e3, float(score[i])


def spacing_modes(stalls: list[np.ndarray], k: int = 3) -> list[tuple[float, int]]:
    """The k most frequent gaps between consecutive stalls (ms, rounded to 0.1 ms)."""
    gaps = np.concatenate([np.zeros(0)] + [np.round(np.diff(s) * 1e3, 1) for s in stalls])
    values, counts = np.unique(gaps, return_counts=True)
    top = np.argsort(counts)[::-1][:k]
    return [(float(values[i]), int(counts[i])) for i in top]


@dataclass
class RtctlSummary:
    """rtctl's own figures over all rounds of one configuration."""

    compute_p50_us: float
    compute_max_us: float
    engine_missed_pct: float  # the engine's stricter count: also outputs after the slot
    longest_missed_run: int
    telemetry_rows: int
    telemetry_gaps: int
    telemetry_dropped: int
    tracking_peak_pct: float
    tracking_rms_pct: float
    last40_peak_pct: list[float]  # per round: the rtctl run figure (last 40 periods)
    trips: list[str]
    stalls: int
    stalls_per_s: float
    stall_period_ms: float
    stall_recurrence: float  # fraction of stalls followed by another one period later
    stall_spacings_ms: list[tuple[float, int]]  # the commonest gaps, with their counts


def summarize(runs: list[RtctlRun]) -> RtctlSummary:
    """Combine the rounds: histograms and counters add, tracking errors pool."""
    comp = sum((r.compute_counts for r in runs), np.zeros_like(runs[0].compute_counts))
    st = [r.report.stats for r in runs]
    err = np.concatenate([r.error_m for r in runs])
    scale = 100.0 / (TRAJ.amplitude_um * 1e-6)
    slots = sum(s.ticks + s.skipped_slots for s in st)
    stalls = [r.stall_s for r in runs]
    period_ms, recurrence = stall_period(stalls)
    return RtctlSummary(
        histogram_quantile_ns(comp, COMPUTE_BIN_NS, 0.5) / 1e3,
        max(s.compute_max_us for s in st),
        100.0 * sum(s.missed + s.skipped_slots for s in st) / slots if slots else math.nan,
        max(s.max_consecutive_missed for s in st),
        sum(r.report.telemetry_rows for r in runs),
        sum(r.report.telemetry_gaps for r in runs),
        sum(s.telemetry_dropped for s in st),
        float(np.max(np.abs(err))) * scale if err.size else math.nan,
        float(np.sqrt(np.mean(err**2))) * scale if err.size else math.nan,
        [r.report.tracking.peak_pct if r.report.tracking else math.nan for r in runs],
        [r.report.status.trip_reason for r in runs],
        sum(s.size for s in stalls),
        sum(s.size for s in stalls) / sum(s.elapsed_s for s in st),
        period_ms,
        recurrence,
        spacing_modes(stalls),
    )


# -- the measurement -------------------------------------------------------------------------
@dataclass
class Bench:
    """The whole measurement: per-round figures as they came, histograms merged per tool."""

    seconds: float
    rounds: int
    cpu: int | None
    cyclictest: str | None
    per_round: list[dict[str, Any]] = field(default_factory=list)
    hists: dict[str, LateHistogram] = field(default_factory=dict)
    rtctl_runs: dict[str, list[RtctlRun]] = field(default_factory=dict)


def measure(b: Bench, rt: RealtimeConfig, period_us: int, say: Callable[[str], None]) -> None:
    """Every tool once per round, in the same order, so slow drifts hit all of them."""
    each_s = b.seconds / b.rounds
    ticks = max(1, round(each_s * 1e6 / period_us))
    for k in range(1, b.rounds + 1):
        for name, margin in CONFIGS.items():
            run = run_rtctl(bench_config(margin), rt, each_s)
            b.rtctl_runs.setdefault(name, []).append(run)
            _add(b, k, name, run.hist, period_us, say)
            if k == 1 and name == "rtctl":
                say(realtime_lines(run.report))
        if b.cyclictest:
            ct = parse_cyclictest(
                run_cyclictest(b.cyclictest, ticks, period_us, rt.priority, b.cpu)
            )
            _add(b, k, "cyclictest", cyclictest_histogram(ct, period_us), period_us, say)


def _add(
    b: Bench, k: int, name: str, h: LateHistogram, period_us: int, say: Callable[[str], None]
) -> None:
    f = figures(h, period_us * 1000)
    b.per_round.append({"round": k, "tool": name, **asdict(f)})
    b.hists[name] = b.hists[name].merged(h) if name in b.hists else h
    say(
        f"  round {k} {name:<17} p50 {f.p50_us:6.1f}  p99 {f.p99_us:6.1f}  p99.9 "
        f"{f.p999_us:7.1f}  max {f.max_us:7.1f} us | >= {period_us} us {f.late_samples:5d} | "
        f"skipped {f.skipped_slots:5d} ({f.missed_slot_pct:.3f} %)"
    )


def realtime_lines(r: RunReport) -> str:
    got = [f"{d['name']} ({d['detail']})" for d in r.realtime if d["ok"]]
    lacks = "; ".join(r.realtime_lacks) or "nothing"
    return f"realtime (loop thread): got {'; '.join(got) or 'nothing'}\n  lacks: {lacks}"


def _ratio(a: float, b: float) -> float:
    if b == 0.0:
        return 1.0 if a == 0.0 else math.inf
    return a / b


def comparison(b: Bench, period_us: int) -> dict[str, Any]:
    figs = {name: figures(h, period_us * 1000) for name, h in b.hists.items()}
    out: dict[str, Any] = {"figures": {n: asdict(f) for n, f in figs.items()}, "ratios": {}}
    if "cyclictest" in figs:
        ct = figs["cyclictest"]
        for name in CONFIGS:
            p99 = _ratio(figs[name].p99_us, ct.p99_us)
            miss = _ratio(figs[name].missed_slot_pct, ct.missed_slot_pct)
            out["ratios"][name] = {
                "p99": p99,
                "p99_met": p99 <= RATIO_TARGET,
                "missed_slot_rate": miss,
                "missed_slot_rate_met": miss <= RATIO_TARGET,
            }
    out["rtctl"] = {}
    for name, runs in b.rtctl_runs.items():
        summary = asdict(summarize(runs))
        summary["compute_target_met"] = summary["compute_p50_us"] < COMPUTE_TARGET_US
        out["rtctl"][name] = summary
    out["targets"] = {"ratio_max": RATIO_TARGET, "compute_p50_below_us": COMPUTE_TARGET_US}
    return out


def _verdict(met: bool) -> str:
    return "met" if met else "MISSED"


def print_comparison(c: dict[str, Any], period_us: int, offline_peak_pct: float) -> None:
    names = list(c["figures"])
    rows = (
        ("lateness p50 (us)", "p50_us", ".1f"),
        ("lateness p99 (us)", "p99_us", ".1f"),
        ("lateness p99.9 (us)", "p999_us", ".1f"),
        ("lateness max (us)", "max_us", ".1f"),
        ("samples (ticks)", "samples", "d"),
        (f"samples >= {period_us} us late", "late_samples", "d"),
        ("skipped slots", "skipped_slots", "d"),
        ("missed-slot rate (%)", "missed_slot_pct", ".4f"),
    )
    print(f"\n{'combined':<26}" + "".join(f"{n:>18}" for n in names))
    for label, key, fmt in rows:
        print(f"{label:<26}" + "".join(f"{c['figures'][n][key]:>18{fmt}}" for n in names))
    for name, r in c["ratios"].items():
        print(
            f"{name}/cyclictest: p99 {r['p99']:.2f}x ({_verdict(r['p99_met'])}), missed-slot "
            f"rate {r['missed_slot_rate']:.2f}x ({_verdict(r['missed_slot_rate_met'])}); "
            f"target <= {RATIO_TARGET:g}x"
        )
    if not c["ratios"]:
        print("cyclictest not run: no ratios")
    for name, s in c["rtctl"].items():
        print_rtctl(name, s, period_us, offline_peak_pct)


def print_rtctl(name: str, s: dict[str, Any], period_us: int, offline_peak_pct: float) -> None:
    """What only rtctl has: compute time, the stricter miss count, telemetry, tracking."""
    met = _verdict(s["compute_target_met"])
    last40 = ", ".join(f"{p:.3f}" for p in s["last40_peak_pct"])
    gaps = ", ".join(f"{ms:g} ms x{n}" for ms, n in s["stall_spacings_ms"])
    print(
        f"\n{name}: compute per tick p50 {s['compute_p50_us']:.2f} us ({met}: target "
        f"< {COMPUTE_TARGET_US:g} us), max {s['compute_max_us']:.1f} us\n"
        f"  engine's missed fraction {s['engine_missed_pct']:.4f} % (missed ticks + skipped "
        f"slots: also late outputs), longest run {s['longest_missed_run']} slots\n"
        f"  telemetry {s['telemetry_rows']} rows, {s['telemetry_gaps']} gaps, "
        f"{s['telemetry_dropped']} dropped; trips: {', '.join(s['trips'])}\n"
        f"  tracking (measured position, whole run after the ramp) peak "
        f"{s['tracking_peak_pct']:.3f} %, rms {s['tracking_rms_pct']:.3f} % of "
        f"{TRAJ.amplitude_um:g} um\n"
        f"    per round, last 40 periods (rtctl run's figure): peak {last40} %; offline "
        f"(unpaced, true position) {offline_peak_pct:.3f} %: skipped slots make the peak larger\n"
        f"  stalls (wake-ups >= {period_us} us late, merged within 1 ms): {s['stalls']} "
        f"({s['stalls_per_s']:.1f}/s); {100 * s['stall_recurrence']:.0f} % recur after "
        f"{s['stall_period_ms']:.2f} ms; commonest gaps {gaps}"
    )


NOTES = (
    "rtctl: default config, overrun trip disabled for the measurement (trip_consecutive_misses 0,"
    " max_miss_fraction 1.0), sim driver, 20 um sin(2500 t), telemetry drained and kept; the"
    " first line replays the default overrun rules over those ticks (rtctl.engine.verdict)",
    "lateness = wake-up time minus the intended time, for both; rtctl (hybrid) sleeps until "
    "spin_margin_us before the deadline, then spins, so its p50 is ~0; cyclictest and "
    "'rtctl sleep-only' (spin_margin_us 0) only sleep: compare those like for like, and the "
    "fraction of periods that woke a whole period late for all",
    "skipped slots: both tools move the next deadline past 'now' after a late wake-up; rtctl "
    "counts them, cyclictest's are floor(latency / interval) per sample (it reports no overrun"
    " count in clock_nanosleep mode); rtctl bins 0.1 us, cyclictest 1 us (truncated)",
)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0, help="per tool, over all rounds")
    p.add_argument("--rounds", type=int, default=2, help="interleaved rounds")
    p.add_argument("--no-cyclictest", action="store_true")
    p.add_argument("--json", action="store_true")
    p.add_argument("--cpu", type=int, default=None, help="pin the measuring threads")
    args = p.parse_args()
    if args.rounds < 1 or args.seconds / max(args.rounds, 1) < 0.5:
        p.error("need --rounds >= 1 and at least 0.5 s per round")
    info = machine_info()
    base = RtctlConfig()
    rt = base.realtime if args.cpu is None else replace(base.realtime, {"cpus": [args.cpu]})
    period_us = round(1e6 / base.loop.rate_hz)
    exe = None if args.no_cyclictest else shutil.which("cyclictest")
    b = Bench(args.seconds, args.rounds, args.cpu, exe)
    progress: list[str] = []  # printed after the verdict, which needs the whole run

    def say(text: str) -> None:
        progress.append(text)

    say(format_machine(info))
    say(f"cyclictest: {exe or 'not run' + ('' if args.no_cyclictest else ' (not installed)')}")
    say("\n".join(f"note: {n}" for n in NOTES))
    say(f"{args.rounds} rounds of {args.seconds / args.rounds:g} s per tool, period {period_us} us")
    try:
        measure(b, rt, period_us, say)
        offline = simulate(bench_config(None), TRAJ, SimConfig(seconds=0.1)).metrics
    except (BenchError, RtctlError, OSError, subprocess.SubprocessError) as exc:
        if not args.json:
            print("\n".join(progress))
        print(f"jitter: {exc}", file=sys.stderr)
        return 2
    c = comparison(b, period_us)
    first = b.rtctl_runs["rtctl"][0].report
    verdict = bench_verdict(b, c)
    replay = combined_replay(b.rtctl_runs["rtctl"])
    if args.json:
        doc = {
            "verdict": verdict,
            "would_trip": bool(replay.trips),
            "trips_by_rule": replay.trips_by_rule(),
            "longest_miss_slots": replay.longest_miss_slots,
            "machine": info,
            "notes": NOTES,
            "seconds": args.seconds,
            "rounds": args.rounds,
            "cpu": args.cpu,
            "cyclictest": exe,
            "realtime": first.realtime,
            "realtime_lacks": first.realtime_lacks,
            "compile_s": first.compile_s,
            "offline_peak_pct": offline.peak_error_pct,
            "per_round": b.per_round,
            **c,
        }
        print(json.dumps(json_safe(doc), indent=2, allow_nan=False))
    else:
        print(verdict)
        print("\n".join(progress))
        print_comparison(c, period_us, offline.peak_error_pct)
        print(f"\n(loop compiled in {first.compile_s:.1f} s before the first round)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
