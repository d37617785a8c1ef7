"""bench/jitter.py's helpers on canned cyclictest output and synthetic stalls (no timing)."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

_BENCH = Path(__file__).resolve().parent.parent / "bench" / "jitter.py"


def _load() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_jitter", _BENCH)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while decorating
    spec.loader.exec_module(module)
    return module


jitter = _load()

# The shape of `cyclictest --quiet --histogram=200` (one thread), shortened: bins 0..199,
# zero rows mostly left out (cyclictest prints them; the parser does not need them).
CANNED = """# /dev/cpu_dma_latency set to 0us
# Histogram
000000 000000
000017 000090
000018 000004
000049 000001
000050 000002
000120 000001
000199 000000
# Total: 000000100
# Min Latencies: 00017
# Avg Latencies: 00019
# Max Latencies: 00431
# Histogram Overflows: 00002
# Histogram Overflow at cycle number:
# Thread 0: 00012 00077
"""


def test_parse_reads_bins_and_summary() -> None:
    r = jitter.parse_cyclictest(CANNED)
    assert r.total == 100 and r.min_us == 17 and r.avg_us == 19 and r.max_us == 431
    assert r.overflows == 2
    assert r.counts_us.size == 200
    assert r.counts_us[17] == 90 and r.counts_us[50] == 2 and int(r.counts_us.sum()) == 98


def test_parse_takes_thread_zero_of_a_histofall_row() -> None:
    text = CANNED.replace("000017 000090", "000017 000090 000180")
    assert jitter.parse_cyclictest(text).counts_us[17] == 90


def test_parse_refuses_output_without_histogram() -> None:
    with pytest.raises(jitter.BenchError):
        jitter.parse_cyclictest("# /dev/cpu_dma_latency set to 0us\nT: 0 ( 1) P:80 I:50\n")


def test_skipped_slots_follow_the_catch_up_rule() -> None:
    r = jitter.parse_cyclictest(CANNED)
    h = jitter.cyclictest_histogram(r, 50)
    # in range: 2 x floor(50/50) + 1 x floor(120/50); overflows: one at >= 200 us (lower
    # bound 4 slots), the largest at 431 us (8 slots)
    assert h.skipped_slots == 2 * 1 + 1 * 2 + 4 + 8
    assert h.bin_ns == 1000 and int(h.counts.sum()) == r.total


def test_figures_on_the_canned_histogram() -> None:
    h = jitter.cyclictest_histogram(jitter.parse_cyclictest(CANNED), 50)
    f = jitter.figures(h, 50_000)
    assert f.samples == 100
    assert f.p50_us == 18.0  # upper edge of the 17 us bin
    assert f.p99_us == 201.0  # the overflow bin, at the range's end
    assert f.max_us == 431.0
    assert f.late_samples == 5  # two at 50 us, one at 120 us, the two overflows
    assert f.missed_slot_pct == pytest.approx(100 * 16 / 116)


def test_merging_adds_counts_and_keeps_the_max() -> None:
    h = jitter.cyclictest_histogram(jitter.parse_cyclictest(CANNED), 50)
    m = h.merged(h)
    assert int(m.counts.sum()) == 200 and m.skipped_slots == 32 and m.max_ns == h.max_ns


def test_stall_times_merge_a_stall_and_use_the_intended_slot() -> None:
    period_ns = 50_000
    # (slot after skipping, lateness ns): on time, a 120 us stall (ran in slot 12 for slot
    # 10), its tail, on time, a 60 us stall 10 ms later, on time
    ticks = [(1, 0), (12, 120e3), (13, 55e3), (14, 0), (211, 60e3), (300, 0)]
    rows = np.zeros((len(ticks), 10))
    for i, (slot, late) in enumerate(ticks):
        rows[i, jitter.TEL_SLOT], rows[i, jitter.TEL_LATE_NS] = slot, late
    t = jitter.stall_times(rows, period_ns)
    assert t == pytest.approx([10 * 50e-6, 210 * 50e-6])


def test_stall_period_finds_the_fundamental_of_two_interleaved_sources() -> None:
    rng = np.random.default_rng(3)
    a = np.arange(0.0, 3.0, 0.010)
    b = a + 0.00205
    t = np.sort(np.concatenate([a[rng.random(a.size) < 0.8], b[rng.random(b.size) < 0.7]]))
    period_ms, fraction = jitter.stall_period([t])
    assert period_ms == pytest.approx(10.0, abs=0.01)
    assert 0.5 < fraction <= 1.0
    assert {ms for ms, _ in jitter.spacing_modes([t])} >= {2.1, 7.9}


def test_stall_period_needs_a_few_stalls() -> None:
    period_ms, fraction = jitter.stall_period([np.array([0.1, 0.2]), np.zeros(0)])
    assert math.isnan(period_ms) and math.isnan(fraction)
    assert jitter.spacing_modes([np.zeros(0)]) == []
