"""rtctl jitter: the trip replay on synthetic records (checked against the loop's own
timing kernel), the verdict line, cyclictest's output, and one short real run."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from rtctl.cli import jitter
from rtctl.config import NO_TIMING_TRIPS, RtctlConfig
from rtctl.engine.verdict import Replay, TripRules, reconcile, replay_trips, verdict_line
from rtctl.errors import ConfigError
from rtctl.kernels import layout
from rtctl.schema import replace

PERIOD_NS = 50_000
DECAY = math.exp(-1.0 / 400)  # 20 ms at 20 kHz
DEFAULT = TripRules.from_config(RtctlConfig())


def _record(n_ticks: int, late_at: dict[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Ticks 0..n-1, on time except ``tick -> wake-up lateness (ns)``."""
    late = np.zeros(n_ticks, dtype=np.int64)
    for tick, ns in late_at.items():
        late[tick] = ns
    return np.arange(n_ticks), late


def _stall(slots: int) -> int:
    """A wake-up that skips ``slots`` slots and then runs 10 us into its slot."""
    return slots * PERIOD_NS + 10_000


def _density(slots_missed: int) -> float:
    """One tick's contribution from zero: it covers missed + 1 slots, misses ``missed``."""
    n = slots_missed + 1
    return (1 - DECAY**n) * slots_missed / n


def test_rules_are_the_loops_defaults() -> None:
    assert DEFAULT.period_ns == PERIOD_NS
    assert DEFAULT.consecutive_slots == 200
    assert DEFAULT.window_ticks == 20_000 and DEFAULT.window_max_slots == 1000  # 5 % of 1 s
    assert DEFAULT.density_decay == pytest.approx(DECAY, rel=1e-12)
    assert DEFAULT.max_density == 0.6 and DEFAULT.any_on
    off = TripRules.from_config(replace(RtctlConfig(), {"loop": dict(NO_TIMING_TRIPS)}))
    assert not off.any_on


def test_a_435_slot_miss_against_a_200_limit_is_one_trip() -> None:
    r = replay_trips(DEFAULT, *_record(5000, {1000: _stall(435)}))
    assert [(t.tick, t.rule, t.value, t.limit) for t in r.trips] == [
        (1000, "consecutive", 435.0, 200.0)
    ]  # the density (0.66) is over 0.6 too, but the loop checks the run first
    assert r.longest_miss_slots == 435 and r.skipped_slots == 435 and r.missed_ticks == 1
    assert r.max_density == pytest.approx(_density(435))


def test_a_single_7_5_ms_stall_reaches_0_31_and_does_not_trip() -> None:
    r = replay_trips(DEFAULT, *_record(5000, {1000: _stall(150)}))
    assert r.trips == [] and r.longest_miss_slots == 150
    assert r.max_density == pytest.approx(0.3123, abs=1e-4)  # docs/safety.md's 0.31


def test_three_stalls_10_ticks_apart_trip_on_density_at_the_third() -> None:
    r = replay_trips(
        DEFAULT, *_record(5000, {1000: _stall(150), 1010: _stall(150), 1020: _stall(150)})
    )
    d1 = _density(150)
    keep = DECAY**151  # the stall tick's own keep factor
    d2 = d1 * DECAY**9 * keep + d1  # 9 on-time ticks decay it, then the second stall
    d3 = d2 * DECAY**9 * keep + d1
    assert d2 == pytest.approx(0.5217, abs=1e-4) and d3 == pytest.approx(0.6621, abs=1e-4)
    assert [(t.tick, t.rule) for t in r.trips] == [(1020, "density")]
    assert r.trips[0].value == pytest.approx(d3) and r.trips[0].limit == 0.6


def test_the_same_stalls_a_second_apart_do_not_trip() -> None:
    r = replay_trips(DEFAULT, *_record(50_000, {1000: _stall(150), 21_000: _stall(150)}))
    assert r.trips == [] and r.max_density == pytest.approx(_density(150))


def test_a_run_over_adjacent_ticks_adds_up_to_the_consecutive_limit() -> None:
    # five adjacent ticks each skipping 49 slots: 49, 98, 147, 196, 245 in a row
    r = replay_trips(DEFAULT, *_record(500, {t: _stall(49) for t in range(100, 105)}))
    assert [(t.tick, t.rule, t.value) for t in r.trips] == [(104, "consecutive", 245.0)]
    assert r.longest_miss_slots == 245


def test_the_window_counts_slots_per_window_of_ticks_and_restarts_after_a_trip() -> None:
    rules = TripRules(PERIOD_NS, 0, 100, 10, DECAY, 2.0)  # > 10 slots in 100 ticks
    # window 0: 3 + 3 + 3 + 3 = 12 > 10 trips at tick 70; after the clear 3 at tick 90;
    # window 1 (ticks 100..199): 9, then 18 > 10 trips at tick 150; window 2: 3 + 3, no trip
    late = {10: _stall(3), 30: _stall(3), 50: _stall(3), 70: _stall(3), 90: _stall(3)}
    late |= {110: _stall(9), 150: _stall(9), 260: _stall(3), 290: _stall(3)}
    r = replay_trips(rules, *_record(400, late))
    assert [(t.tick, t.rule, t.value) for t in r.trips] == [
        (70, "window", 12.0),
        (150, "window", 18.0),
    ]
    assert r.trips_by_rule() == {"consecutive": 0, "window": 2, "density": 0}


def test_a_tick_whose_output_comes_after_its_slot_misses_it() -> None:
    tick, late = _record(10, {5: 49_500})
    assert replay_trips(DEFAULT, tick, late, compute_ns=1000).missed_ticks == 1
    assert replay_trips(DEFAULT, tick, late, compute_ns=400).missed_ticks == 0


def _loop_trips(
    cfg: RtctlConfig, late: np.ndarray, compute_ns: int
) -> tuple[list[tuple[int, float, float]], np.ndarray]:
    """The loop's own timing step (account_timing, run as Python over the compiled rule
    kernel), with a clear_trip's resets after each trip: (tick, value, limit), stats."""
    from rtctl.engine.arrays import limits_array, timing_array
    from rtctl.kernels.guard import G_SIZE, G_TRUST
    from rtctl.kernels.loopsteps import OV_SIZE, OV_WINDOW_END, account_timing

    tm, lim = timing_array(cfg.loop, 0), limits_array(cfg)
    g = np.zeros(G_SIZE)
    g[G_TRUST] = 1.0
    st = np.zeros(layout.ST_SIZE, dtype=np.int64)
    burst = np.zeros(OV_SIZE, dtype=np.int64)
    burst[OV_WINDOW_END] = tm[layout.TM_WINDOW_TICKS]
    hist = np.zeros(16, dtype=np.int64)
    ev_rows, ev_ctrl = np.zeros((4, layout.EV_SIZE)), np.zeros(16, dtype=np.int64)
    trips = []
    for tick, wake_late in enumerate(late.tolist()):
        skip = wake_late // PERIOD_NS
        reason, value, limit, _ = account_timing.py_func(
            g, st, tm, lim, burst, hist, hist, ev_rows, ev_ctrl, tick, skip,
            wake_late - skip * PERIOD_NS, wake_late, compute_ns, -1,
        )  # fmt: skip
        if reason != layout.TRIP_NONE:
            trips.append((tick, value, limit))
            st[layout.ST_CONSECUTIVE] = st[layout.ST_WINDOW_MISSES] = 0  # take_params' clear
            g[:] = 0.0
            g[G_TRUST] = 1.0
    return trips, st


def _random_record(n: int, seed: int) -> np.ndarray:
    """Mostly on time; now and then a tick near its slot's end or a stall of 1-240
    slots; and a stretch where every other tick is 9 slots late (density's case)."""
    rng = np.random.default_rng(seed)
    late = rng.integers(0, 5_000, n)
    kinds = rng.random(n)
    late[kinds < 0.02] = rng.integers(45_000, 50_000, int((kinds < 0.02).sum()))
    stalls = kinds > 0.996
    late[stalls] = rng.integers(50_000, 12_000_000, int(stalls.sum()))
    late[n // 2 : n // 2 + 400 : 2] = 9 * PERIOD_NS + 20_000
    return late


@pytest.mark.parametrize(
    ("loop", "rules"),
    [
        ({"miss_window_s": 0.05, "max_miss_fraction": 0.1}, {"consecutive", "window"}),
        ({}, {"consecutive", "density"}),
    ],
)
def test_the_replay_trips_where_the_loops_own_kernel_trips(
    loop: dict[str, float], rules: set[str]
) -> None:
    cfg = replace(RtctlConfig(), {"loop": loop})
    late = _random_record(6000, seed=7)
    expected, _ = _loop_trips(cfg, late, compute_ns=2000)
    r = replay_trips(TripRules.from_config(cfg), np.arange(late.size), late, compute_ns=2000)
    assert len(expected) >= 5  # the record exercises the rules
    assert [t.tick for t in r.trips] == [tick for tick, _, _ in expected]
    assert [t.value for t in r.trips] == pytest.approx([v for _, v, _ in expected], rel=1e-9)
    assert [t.limit for t in r.trips] == [lim for _, _, lim in expected]
    assert {t.rule for t in r.trips} == rules


def test_the_replay_longest_run_and_density_are_the_loops_counters() -> None:
    cfg = replace(RtctlConfig(), {"loop": dict(NO_TIMING_TRIPS)})
    late = _random_record(6000, seed=11)
    loop, st = _loop_trips(cfg, late, compute_ns=2000)
    r = replay_trips(TripRules.from_config(cfg), np.arange(late.size), late, compute_ns=2000)
    assert loop == [] and r.trips == []
    assert r.longest_miss_slots == st[layout.ST_MAX_CONSECUTIVE] > 200
    assert int(r.max_density * 1e6) == st[layout.ST_MAX_LATE_PPM]


def test_the_loops_own_counters_add_a_trip_the_replay_missed() -> None:
    r = reconcile(DEFAULT, Replay(1000, longest_miss_slots=199), 200, 0.3)
    trips = [(t.tick, t.rule, t.value, t.limit) for t in r.trips]
    assert trips == [(-1, "consecutive", 200.0, 200)]
    r = reconcile(DEFAULT, Replay(1000), 150, 0.61)
    assert [(t.rule, t.value) for t in r.trips] == [("density", 0.61)]
    assert reconcile(DEFAULT, Replay(1000), 199, 0.6).trips == []


def test_verdict_lines() -> None:
    ok = Replay(200_000, longest_miss_slots=3)
    assert verdict_line(20_000.0, DEFAULT, ok, 10.0, 28.4, 30.2) == (
        "20 kHz with this configuration: OK, no trip in 10 s (longest miss 3 slots, "
        "limit 200); p99 lateness 28 us vs cyclictest 30 us"
    )
    bad = replay_trips(
        DEFAULT, *_record(5000, {10: _stall(435), 2000: _stall(250), 4000: _stall(300)})
    )
    assert verdict_line(20_000.0, DEFAULT, bad, 60.0, 28.0, None) == (
        "20 kHz with this configuration: would have tripped 3 times in 60 s (longest miss "
        "435 slots, limit 200); p99 lateness 28 us (no cyclictest)"
    )
    off = TripRules.from_config(replace(RtctlConfig(), {"loop": dict(NO_TIMING_TRIPS)}))
    assert "limit off" in verdict_line(12_500.0, off, ok, 1.0, 1.0, None)
    assert verdict_line(12_500.0, off, ok, 1.0, 1.0, None).startswith("12.5 kHz with")


CANNED = """# /dev/cpu_dma_latency set to 0us
# Histogram
000000 000000
000017 000090
000018 000004
000049 000001
000050 000002
000120 000001
# Total: 000000100
# Min Latencies: 00017
# Avg Latencies: 00019
# Max Latencies: 00431
# Histogram Overflows: 00002
# Histogram Overflow at cycle number:
# Thread 0: 00012 00077
"""


def test_cyclictest_figures_from_its_histogram() -> None:
    f = jitter.parse_cyclictest_p99(CANNED)
    assert f.samples == 100 and f.p50_us == 18.0 and f.max_us == 431.0
    # the 99th of 100 is an overflow: counted one bin past the last row (bin 121 here;
    # with cyclictest's full rows, the range's end, as bench/jitter.py counts it)
    assert f.p99_us == 122.0
    with pytest.raises(ValueError, match="Max Latencies"):
        jitter.parse_cyclictest_p99("T: 0 ( 1) P:80 I:50\n")


def test_cyclictest_runs_at_the_loops_interval_and_priority() -> None:
    rt = replace(RtctlConfig().realtime, {"cpus": [1]})
    cmd = jitter.cyclictest_command("ct", rt, 2000, 50)
    assert cmd[:5] == ["ct", "--interval=50", "--loops=2000", "--threads=1", "--quiet"]
    assert {"--policy=fifo", "--priority=80", "--affinity=1", "--mlockall"} <= set(cmd)


def _parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    jitter.add_parsers(p.add_subparsers(dest="command"))
    return p.parse_args(["jitter", *argv])


@pytest.mark.parametrize("seconds", ["0.05", "601"])
def test_seconds_outside_its_range_is_refused(seconds: str) -> None:
    with pytest.raises(ConfigError, match=r"--seconds: .*allowed 0\.1\.\.600 s"):
        jitter.HANDLERS["jitter"](_parse(["--seconds", seconds]))


def test_a_short_run_answers_on_its_first_line(capsys: pytest.CaptureFixture[str]) -> None:
    code = jitter.HANDLERS["jitter"](
        _parse(["--seconds", "0.2", "--no-realtime", "--no-cyclictest"])
    )
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("20 kHz with this configuration: ")
    assert code == (0 if "OK, no trip in 0.2 s" in lines[0] else 1)
    assert "cyclictest not run" in "\n".join(lines[1:])
    assert len(lines) <= 12


def test_json_carries_the_verdict_and_the_figures(capsys: pytest.CaptureFixture[str]) -> None:
    code = jitter.HANDLERS["jitter"](
        _parse(["--seconds", "0.2", "--no-realtime", "--no-cyclictest", "--json"])
    )
    d = json.loads(capsys.readouterr().out)
    assert d["verdict"].startswith("20 kHz with this configuration: ")
    assert d["would_trip"] == bool(code) == bool(d["trips"])
    assert d["ticks"] == 4000 and d["longest_miss_limit_slots"] == 200
    assert d["late_p50_us"] <= d["late_p99_us"] <= d["late_max_us"]
