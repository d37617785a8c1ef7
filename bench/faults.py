"""What injected faults, stalls and late ticks do to the TRUE beam, through the paced loop.

    python bench/faults.py [--seconds 0.5] [--fault-at-s 0.2] [--amplitude-um 20]
                           [--freq-rad-s 2500] [--all-table3] [--no-realtime] [--cpu N]
                           [--no-overrun-trip] [--json]
    python bench/faults.py --soak SECONDS [--no-realtime] [--cpu N] [--json]

On the sim backend through ``run_paced`` (the path of ``rtctl run``), with the default
configuration, one fresh simulated beam per case, it runs

* every fault kind of drivers.sim at a few lengths (``stall`` at 100 us per read),
* single stalls of 5, 10, 20, 50 and 100 ms (one read that late),
* late-tick patterns: N consecutive reads each L ms late, N in 5..100, L in 0.45, 1, 3,

each injected at ``--fault-at-s`` (after the ramp has settled) into a run of ``--seconds``.
For each it prints the trip and its tick counted from the fault's first tick, the true
peak |x| of the beam over every integration substep (over the whole run, before the fault
and from the fault on, in um and as a multiple of the reference amplitude), the sampled
peak |y| and the peak output |u| from the telemetry, and whether the true peak stayed
within the position limit. For late-tick patterns that did not trip it also says whether
the true peak from the fault on stayed within 1.25x the amplitude (issue 11's target).

``--soak SECONDS`` tracks each Table 3 trajectory for SECONDS with the default
configuration and no fault, and reports its trips (there should be none), late and
missed figures and true peak: the "no false trip in 10 minutes" check (``--soak 600``).

A measurement: nothing is asserted, the exit status is 0 whatever the figures are.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import format_machine, machine_info

from drivers.sim import FAULT_KINDS, FaultSpec, SimDriver
from rtctl.config import RtctlConfig
from rtctl.engine.engine import Engine
from rtctl.engine.runner import run_paced
from rtctl.errors import RtctlError
from rtctl.kernels.layout import TEL_SEQ, TEL_Y
from rtctl.physics.reference import Trajectory
from rtctl.physics.sim import json_safe
from rtctl.rt.realtime import RealtimeConfig
from rtctl.schema import replace

TABLE3 = ((20.0, 2500.0), (30.0, 2630.0), (40.0, 2700.0), (60.0, 2800.0), (95.0, 2500.0))
KIND_LENGTHS = (1, 20, 200, 2000)  # reads: 0.05, 1, 10 and 100 ms at 20 kHz
STALL_KIND_US = 100.0  # the kind sweep's stall: every read 100 us (two periods) late
STALL_KIND_LENGTHS = (1, 20, 200)
SINGLE_STALLS_MS = (5.0, 10.0, 20.0, 50.0, 100.0)
LATE_COUNTS = (5, 10, 20, 50, 100)
LATE_MS = (0.45, 1.0, 3.0)
LATE_TARGET_X = 1.25  # late-tick patterns that do not trip: true peak within this x amplitude


@dataclass(frozen=True)
class Case:
    group: str  # "kind", "stall" or "late"
    name: str
    fault: FaultSpec


@dataclass(frozen=True)
class Outcome:
    """One case's figures; peaks in um (true: every RK4 substep; sampled: telemetry)."""

    trajectory: str
    group: str
    name: str
    spec: str
    trip_reason: str
    trip_after_fault_ticks: int | None  # trip tick - fault's first tick (None: no trip)
    true_peak_um: float  # whole run
    true_peak_x: float  # as a multiple of the reference amplitude
    true_peak_before_um: float  # before the fault's first read
    true_peak_after_um: float  # from the fault's first read on (its period included)
    true_peak_after_x: float
    sampled_peak_um: float  # max |y| of the telemetry, whole run (finite samples)
    sampled_peak_after_um: float  # ... from the fault's tick on
    peak_output_v: float  # max |u| of the telemetry
    true_peak_v: float  # max |commanded volts| that acted on the simulated amplifier
    within_limit: bool  # true peak (whole run) <= the position limit
    late_target_met: bool | None  # late pattern without a trip: after-peak <= 1.25x amplitude
    missed: int
    skipped_slots: int
    max_consecutive_missed: int
    late_max_us: float
    wall_s: float


def cases(fault_tick: int) -> list[Case]:
    out = []
    for kind in FAULT_KINDS:
        if kind == "stall":
            for n in STALL_KIND_LENGTHS:
                spec = FaultSpec(kind, fault_tick, n, STALL_KIND_US)
                out.append(Case("kind", f"stall x{n} @{STALL_KIND_US:g}us", spec))
            continue
        for n in KIND_LENGTHS:
            out.append(Case("kind", f"{kind} x{n}", FaultSpec(kind, fault_tick, n)))
    for ms in SINGLE_STALLS_MS:
        out.append(Case("stall", f"stall {ms:g} ms", FaultSpec("stall", fault_tick, 1, ms * 1e3)))
    for n in LATE_COUNTS:
        for ms in LATE_MS:
            spec = FaultSpec("stall", fault_tick, n, ms * 1e3)
            out.append(Case("late", f"late {n} x {ms:g} ms", spec))
    return out


def _sampled_peak(rows: np.ndarray, from_tick: int = 0) -> float:
    if rows.ndim != 2 or rows.shape[0] == 0:
        return math.nan
    y = rows[rows[:, TEL_SEQ] >= from_tick, TEL_Y]
    y = y[np.isfinite(y)]
    return float(np.max(np.abs(y))) * 1e6 if y.size else math.nan


def run_case(
    cfg: RtctlConfig, rt: RealtimeConfig, traj: Trajectory, case: Case, seconds: float
) -> Outcome:
    f = case.fault

    def inject(drv: Any) -> None:
        drv.mark_peak(f.at_tick)
        drv.inject(f.kind, f.at_tick, f.length, f.value_us)

    t0 = time.monotonic()
    drv = SimDriver.from_config(cfg)
    with drv:
        report, rows = run_paced(cfg, drv, traj, seconds, rt, on_open=inject)
        true_um, before_um, after_um = (
            drv.true_peak_m * 1e6,
            drv.peak_before_m * 1e6,
            drv.peak_after_m * 1e6,
        )
        true_v = drv.true_peak_v
    wall = time.monotonic() - t0
    st, status = report.stats, report.status
    amp = traj.amplitude_um
    tripped = status.trip_reason != "none"
    late_met = None
    if case.group == "late" and not tripped:
        late_met = after_um <= LATE_TARGET_X * amp
    peaks = report.peaks
    return Outcome(
        trajectory=f"{amp:g} um @ {traj.freq_rad_s:g} rad/s",
        group=case.group,
        name=case.name,
        spec=str(f),
        trip_reason=status.trip_reason,
        trip_after_fault_ticks=status.trip_tick - f.at_tick if tripped else None,
        true_peak_um=true_um,
        true_peak_x=true_um / amp,
        true_peak_before_um=before_um,
        true_peak_after_um=after_um,
        true_peak_after_x=after_um / amp,
        sampled_peak_um=_sampled_peak(rows),
        sampled_peak_after_um=_sampled_peak(rows, f.at_tick),
        peak_output_v=(
            peaks.peak_output_v if peaks and peaks.peak_output_v is not None else math.nan
        ),
        true_peak_v=true_v,
        within_limit=true_um <= cfg.limits.position_limit_um,
        late_target_met=late_met,
        missed=st.missed,
        skipped_slots=st.skipped_slots,
        max_consecutive_missed=st.max_consecutive_missed,
        late_max_us=st.late_max_us,
        wall_s=wall,
    )


HEADER = (
    f"{'case':24s} {'trip':>20s} {'@tick':>6s} {'true|x|':>8s} {'x amp':>6s} {'before':>7s} "
    f"{'after':>7s} {'x amp':>6s} {'samp|y|':>8s} {'after':>7s} {'|u| V':>6s} "
    f"{'limit':>5s} {'1.25x':>5s} {'skip':>5s} {'run':>4s}"
)


def format_outcome(o: Outcome) -> str:
    trip = o.trip_reason if o.trip_reason != "none" else "-"
    at = "-" if o.trip_after_fault_ticks is None else str(o.trip_after_fault_ticks)
    late = "-" if o.late_target_met is None else ("yes" if o.late_target_met else "NO")
    return (
        f"{o.name:24s} {trip:>20s} {at:>6s} {o.true_peak_um:8.2f} {o.true_peak_x:6.2f} "
        f"{o.true_peak_before_um:7.2f} {o.true_peak_after_um:7.2f} {o.true_peak_after_x:6.2f} "
        f"{o.sampled_peak_um:8.2f} {o.sampled_peak_after_um:7.2f} {o.peak_output_v:6.2f} "
        f"{'ok' if o.within_limit else 'OVER':>5s} {late:>5s} {o.skipped_slots:5d} "
        f"{o.max_consecutive_missed:4d}"
    )


def summary(outcomes: list[Outcome], limit_um: float) -> dict[str, Any]:
    over = [o for o in outcomes if not o.within_limit]
    late_runs = [o for o in outcomes if o.late_target_met is not None]
    late_missed = [o for o in late_runs if not o.late_target_met]
    worst = max(outcomes, key=lambda o: o.true_peak_um) if outcomes else None
    return {
        "cases": len(outcomes),
        "position_limit_um": limit_um,
        "over_limit": [f"{o.trajectory}: {o.name}" for o in over],
        "late_untripped": len(late_runs),
        "late_over_1.25x": [f"{o.trajectory}: {o.name}" for o in late_missed],
        "worst_true_peak": (
            {"case": f"{worst.trajectory}: {worst.name}", "um": worst.true_peak_um}
            if worst
            else None
        ),
        "worst_late_untripped_x": max((o.true_peak_after_x for o in late_runs), default=None),
    }


# -- soak ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class SoakOutcome:
    trajectory: str
    seconds: float
    ticks: int
    trip_reason: str
    trip_tick: int | None
    trip_s: float | None
    missed: int
    skipped_slots: int
    missed_pct: float
    max_consecutive_missed: int
    late_p99_us: float
    late_p999_us: float
    late_max_us: float
    late_over_period: int
    true_peak_um: float
    true_peak_x: float
    true_peak_v: float
    wall_s: float


def soak(cfg: RtctlConfig, rt: RealtimeConfig, traj: Trajectory, seconds: float) -> SoakOutcome:
    def stop_on_trip(engine: Engine) -> None:
        if engine.tripped:
            engine.request_stop()

    t0 = time.monotonic()
    drv = SimDriver.from_config(cfg)
    with drv:
        report, _ = run_paced(cfg, drv, traj, seconds, rt, False, stop_on_trip)
        true_um, true_v = drv.true_peak_m * 1e6, drv.true_peak_v
    st, status = report.stats, report.status
    tripped = status.trip_reason != "none"
    return SoakOutcome(
        trajectory=f"{traj.amplitude_um:g} um @ {traj.freq_rad_s:g} rad/s",
        seconds=seconds,
        ticks=st.ticks,
        trip_reason=status.trip_reason,
        trip_tick=status.trip_tick if tripped else None,
        trip_s=status.trip_tick / cfg.loop.rate_hz if tripped else None,
        missed=st.missed,
        skipped_slots=st.skipped_slots,
        missed_pct=100.0 * st.missed_fraction,
        max_consecutive_missed=st.max_consecutive_missed,
        late_p99_us=st.late_p99_us,
        late_p999_us=st.late_p999_us,
        late_max_us=st.late_max_us,
        late_over_period=st.late_over_period,
        true_peak_um=true_um,
        true_peak_x=true_um / traj.amplitude_um,
        true_peak_v=true_v,
        wall_s=time.monotonic() - t0,
    )


def format_soak(o: SoakOutcome) -> str:
    trip = (
        f"TRIP {o.trip_reason} at tick {o.trip_tick} ({o.trip_s:.2f} s)"
        if o.trip_reason != "none"
        else "no trip"
    )
    return (
        f"{o.trajectory:20s} {o.ticks} ticks: {trip}; missed {o.missed} ticks, skipped "
        f"{o.skipped_slots} slots ({o.missed_pct:.3f} %), longest run "
        f"{o.max_consecutive_missed}; late p99 {o.late_p99_us:.1f} p99.9 {o.late_p999_us:.1f} "
        f"max {o.late_max_us:.0f} us, {o.late_over_period} woke >= a period late; true peak "
        f"{o.true_peak_um:.2f} um ({o.true_peak_x:.3f}x), {o.true_peak_v:.2f} V"
    )


# -- main ---------------------------------------------------------------------------------
def _realtime(cfg: RtctlConfig, args: argparse.Namespace) -> RealtimeConfig:
    rt = cfg.realtime
    if args.no_realtime:
        rt = replace(rt, {"sched_fifo": False, "lock_memory": False, "cpu_dma_latency": False})
    if args.cpu is not None:
        rt = replace(rt, {"cpus": [args.cpu]})
    return rt


def _trajectories(args: argparse.Namespace) -> list[Trajectory]:
    pairs = TABLE3 if args.all_table3 or args.soak else ((args.amplitude_um, args.freq_rad_s),)
    return [Trajectory(amplitude_um=a, freq_rad_s=w) for a, w in pairs]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=0.5, help="per case (0.5)")
    p.add_argument("--fault-at-s", type=float, default=0.2, help="fault's first tick (0.2 s)")
    p.add_argument("--amplitude-um", type=float, default=20.0)
    p.add_argument("--freq-rad-s", type=float, default=2500.0)
    p.add_argument("--all-table3", action="store_true", help="the paper's five trajectories")
    p.add_argument("--no-realtime", action="store_true", help="ask for no RT privileges")
    p.add_argument("--cpu", type=int, default=None, help="pin the loop thread")
    p.add_argument(
        "--no-overrun-trip",
        action="store_true",
        help="overrun trip off (what the beam does when nothing trips on timing)",
    )
    p.add_argument("--soak", type=float, default=None, metavar="SECONDS", help="soak mode")
    p.add_argument("--json", action="store_true")
    return p


@dataclass(frozen=True)
class _Run:
    """What main() settled, for the mode that runs: the options, the configuration and
    the real-time request, the machine, and where progress lines go."""

    args: argparse.Namespace
    cfg: RtctlConfig
    rt: RealtimeConfig
    info: dict[str, str]
    say: Callable[[str], None]


def main() -> int:
    args = _parser().parse_args()
    cfg = RtctlConfig()
    if args.no_overrun_trip:
        cfg = replace(cfg, {"loop": {"trip_consecutive_misses": 0, "max_miss_fraction": 1.0}})
    rt = _realtime(cfg, args)
    info = machine_info()
    say: Callable[[str], None] = (lambda _: None) if args.json else (lambda s: print(s, flush=True))
    say(format_machine(info))
    loop = cfg.loop
    say(
        f"config: defaults{' with the overrun trip off' if args.no_overrun_trip else ''}; "
        f"position limit {cfg.limits.position_limit_um:g} um, sensor_fault_ticks "
        f"{loop.sensor_fault_ticks}, trip after {loop.trip_consecutive_misses} consecutive "
        f"missed slots, {100 * loop.max_miss_fraction:g} % in {loop.miss_window_s:g} s or a "
        f"density over {loop.max_late_fraction:g} ({loop.late_window_s * 1e3:g} ms); frozen "
        f"{loop.frozen_min_ticks} ticks / {loop.frozen_motion_um:g} um, innovation "
        f"{loop.innovation_limit_um:g} um; "
        f"realtime requested: sched_fifo {rt.sched_fifo}, lock_memory {rt.lock_memory}"
    )
    run = _Run(args, cfg, rt, info, say)
    try:
        return _main_faults(run) if args.soak is None else _main_soak(run)
    except RtctlError as exc:
        print(f"faults: {exc}", file=sys.stderr)
        return 2


def _main_faults(run: _Run) -> int:
    args, cfg, rt, info, say = run.args, run.cfg, run.rt, run.info, run.say
    fault_tick = round(args.fault_at_s * cfg.loop.rate_hz)
    if not 0 < args.fault_at_s < args.seconds:
        print("faults: need 0 < --fault-at-s < --seconds", file=sys.stderr)
        return 2
    say(
        f"each case: {args.seconds:g} s on a fresh simulated beam, fault from tick {fault_tick} "
        f"({args.fault_at_s:g} s); true peaks over every RK4 substep; 'before' = until the "
        "fault's read, 'after' = from the period before it on (ring-down after a trip "
        "included); sampled = telemetry |y|; '@tick' = trip tick - fault tick; 'skip' = "
        "slots skipped, 'run' = longest run of missed slots (natural stalls included)"
    )
    outcomes: list[Outcome] = []
    t0 = time.monotonic()
    for traj in _trajectories(args):
        say(f"\n{traj.amplitude_um:g} um sin({traj.freq_rad_s:g} t):")
        say(HEADER)
        for case in cases(fault_tick):
            o = run_case(cfg, rt, traj, case, args.seconds)
            outcomes.append(o)
            say(format_outcome(o))
    s = summary(outcomes, cfg.limits.position_limit_um)
    if args.json:
        doc = {
            "machine": info,
            "seconds": args.seconds,
            "fault_tick": fault_tick,
            "overrun_trip": not args.no_overrun_trip,
            "realtime": asdict(rt),
            "summary": s,
            "cases": [asdict(o) for o in outcomes],
        }
        print(json.dumps(json_safe(doc), indent=2, allow_nan=False))
        return 0
    worst = s["worst_true_peak"]
    late_x = s["worst_late_untripped_x"]
    say(
        f"\nsummary: {s['cases']} cases in {time.monotonic() - t0:.0f} s; true peak beyond "
        f"the {s['position_limit_um']:g} um limit in {len(s['over_limit'])}"
        + (f" ({'; '.join(s['over_limit'])})" if s["over_limit"] else "")
        + f"; worst true peak {worst['um']:.1f} um ({worst['case']})"
        + f"\n  late-tick patterns without a trip: {s['late_untripped']}, over "
        f"{LATE_TARGET_X}x the amplitude: {len(s['late_over_1.25x'])}"
        + (f" ({'; '.join(s['late_over_1.25x'])})" if s["late_over_1.25x"] else "")
        + (f"; worst {late_x:.2f}x" if late_x is not None else "")
    )
    return 0


def _main_soak(run: _Run) -> int:
    args, cfg, rt, info, say = run.args, run.cfg, run.rt, run.info, run.say
    say(f"soak: each Table 3 trajectory for {args.soak:g} s, no fault (stops at a trip)")
    outcomes = []
    for traj in _trajectories(args):
        o = soak(cfg, rt, traj, args.soak)
        outcomes.append(o)
        say(format_soak(o))
    trips = [o for o in outcomes if o.trip_reason != "none"]
    if args.json:
        doc = {
            "machine": info,
            "soak_s": args.soak,
            "realtime": asdict(rt),
            "trips": len(trips),
            "runs": [asdict(o) for o in outcomes],
        }
        print(json.dumps(json_safe(doc), indent=2, allow_nan=False))
    else:
        say(f"soak: {len(trips)} of {len(outcomes)} trajectories tripped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
