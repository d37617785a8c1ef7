"""The paced loop's arrays (rtctl.engine.arrays.LoopArrays): what is allocated, the one
argument order, that the engine's compile run and real run both go through it, and that
a short paced run computes, bit for bit, what the loop computed before it was split into
steps (a recorded reference).

The reference (tests/data/paced_reference.npy) is the telemetry of a closed-loop sine on
the simulated plant, 600 ticks without a skipped slot, recorded through the Engine with
the loop of commit 9c181f0 (one 215-line function) on a REFERENCE_CPU host. A paced run
on this shared VM skips slots now and then, and from the first skip on its samples differ
from a run that skipped none; so the comparison covers the ticks before the first skip,
and needs enough of them (it retries, then skips).
"""

from __future__ import annotations

import inspect
from pathlib import Path

import llvmlite.binding as llvm
import numpy as np
import pytest
from support import LENIENT, NO_RT

from drivers.sim import SimDriver, SimDriverConfig
from rtctl.config import RtctlConfig
from rtctl.engine.arrays import (
    COMPUTE_BINS,
    LATE_BINS,
    LOOP_ARGS,
    LoopArrays,
    limits_array,
    timing_array,
)
from rtctl.engine.engine import Engine
from rtctl.kernels import layout
from rtctl.kernels.paced import paced_loop
from rtctl.physics.controller import gain_array
from rtctl.physics.model import modal_model
from rtctl.physics.reference import (
    Trajectory,
    VoltageWave,
    reference_array,
    reference_pair,
    voltage_reference_array,
)
from rtctl.schema import replace

SINE = Trajectory(amplitude_um=20.0, freq_rad_s=2500.0)
REFERENCE = Path(__file__).parent / "data" / "paced_reference.npy"
REFERENCE_CPU = "znver3"  # llvmlite's host CPU name where it was recorded
MIN_COMPARED_TICKS = 100  # 5 ms of the reference's 600 ticks
RETRIES = 6
# Every telemetry column but the wake-up lateness, which is this machine's timing.
COMPARED = [c for c in range(layout.TEL_SIZE) if c != layout.TEL_LATE_NS]


def _cfg() -> RtctlConfig:
    return replace(RtctlConfig(), LENIENT)


def _arrays(cfg: RtctlConfig) -> LoopArrays:
    model = modal_model(cfg.model)
    refs = reference_pair(reference_array(SINE, cfg.loop.rate_hz, "trajectory"))
    vrefs = reference_pair(voltage_reference_array(VoltageWave(kind="hold")))
    return LoopArrays.allocate(cfg, refs, vrefs, gain_array(cfg, model), model.kernel_array())


def _engine(cfg: RtctlConfig) -> Engine:
    drv = SimDriver(cfg, SimDriverConfig(start_um=SINE.offset_um))
    drv.open()
    return Engine(cfg, drv, SINE, NO_RT)


def test_the_arrays_are_allocated_with_the_layouts_shapes_and_dtypes() -> None:
    cfg = _cfg()
    a = _arrays(cfg)
    i64, f64 = np.dtype(np.int64), np.dtype(np.float64)
    expected = {
        "timing": ((layout.TM_SIZE,), i64),
        "limits": ((layout.LP_SIZE,), f64),
        "ctl": ((layout.CTL_SIZE,), i64),
        "stats": ((layout.ST_SIZE,), i64),
        "hist_late": ((LATE_BINS,), i64),
        "hist_compute": ((COMPUTE_BINS,), i64),
        "obs": ((layout.O_SIZE,), f64),
        "refs": ((2, layout.R_SIZE), f64),
        "vrefs": ((2, layout.R_SIZE), f64),
        "gains": ((layout.C_SIZE,), f64),
        "model": ((layout.M_SIZE,), f64),
        "slot_seq": ((1,), i64),
        "slot_data": ((2, layout.P_SIZE), f64),
        "ring_rows": ((cfg.loop.telemetry_ring_rows, layout.TEL_SIZE), f64),
        "ev_rows": ((1024, layout.EV_SIZE), f64),
        "live": ((layout.LV_SIZE,), f64),
    }
    arg = dict(zip(LOOP_ARGS, a.args(), strict=True))
    for name, (shape, dtype) in expected.items():
        arr = arg[name]
        assert (arr.shape, arr.dtype) == (shape, dtype), name
        assert arr.flags.c_contiguous and arr.flags.writeable, name
    assert arg["ring_ctrl"].dtype == i64 and arg["ev_ctrl"].dtype == i64
    for name in ("ctl", "stats", "hist_late", "hist_compute", "obs", "live", "ring_rows"):
        assert not arg[name].any(), f"{name} starts at zero"
    np.testing.assert_array_equal(a.timing, timing_array(cfg.loop, 0))
    np.testing.assert_array_equal(a.limits, limits_array(cfg))
    assert a.timing[layout.TM_PERIOD_NS] == 50_000 and a.timing[layout.TM_MAX_TICKS] == 0


def test_the_argument_order_is_the_loops_own_signature() -> None:
    params = list(inspect.signature(paced_loop.py_func).parameters)
    assert params[:2] == ["read_position", "write_voltage"]
    assert list(LOOP_ARGS) == params[2:]
    assert len(LOOP_ARGS) == len(set(LOOP_ARGS)) == 20
    a = _arrays(_cfg())
    fstate, istate = np.zeros(3), np.zeros(2, dtype=np.int64)
    a.bind_driver(fstate, istate)
    args = a.args()
    assert len(args) == len(LOOP_ARGS)
    channels = a.channels()
    for name, arr in zip(LOOP_ARGS, args, strict=True):
        assert arr is (channels[name] if name in channels else getattr(a, name)), name
    # The channels' arrays are the Python halves' own, not copies.
    assert args[LOOP_ARGS.index("slot_seq")] is a.slot.seq
    assert args[LOOP_ARGS.index("slot_data")] is a.slot.data
    assert args[LOOP_ARGS.index("ring_rows")] is a.ring.rows
    assert args[LOOP_ARGS.index("ev_ctrl")] is a.events.ctrl
    assert args[0] is fstate and args[1] is istate


def test_the_scratch_copy_shares_no_memory_and_ends_after_its_ticks() -> None:
    a = _arrays(_cfg())
    a.stats[layout.ST_TICKS] = 7
    fstate, istate = np.zeros(3), np.zeros(2, dtype=np.int64)
    s = a.scratch(fstate, istate, max_ticks=1)
    for name, mine, theirs in zip(LOOP_ARGS, a.args(), s.args(), strict=True):
        if name in ("fstate", "istate"):
            continue
        assert not np.shares_memory(mine, theirs), name
        if name not in ("ring_rows", "ring_ctrl", "ev_rows", "ev_ctrl"):
            assert mine.shape == theirs.shape and mine.dtype == theirs.dtype, name
    assert s.timing[layout.TM_MAX_TICKS] == 1 and a.timing[layout.TM_MAX_TICKS] == 0
    assert s.stats[layout.ST_TICKS] == 0
    np.testing.assert_array_equal(s.refs, a.refs)
    np.testing.assert_array_equal(s.gains, a.gains)
    assert s.fstate is fstate and s.istate is istate


def test_the_engine_compiles_on_scratch_arrays_and_runs_on_its_own() -> None:
    """Both of the engine's loop calls go through the arrays object: compiling runs a
    tick on a scratch copy (the engine's arrays untouched), the run ticks in its own."""
    engine = _engine(_cfg())
    a = engine.arrays
    assert engine.ctl is a.ctl and engine.ring is a.ring and engine.limits is a.limits
    assert engine.params.slot is a.slot  # one slot: what is published is what the loop reads
    engine.compile()
    assert not a.ctl.any() and not a.stats.any() and not a.hist_compute.any()
    assert a.ring.pending == 0 and a.events.pending == 0 and int(a.slot.seq[0]) == 0
    ticks = 40
    engine.start(max_ticks=ticks)
    assert engine.wait(10.0)
    engine.stop()
    assert a.timing[layout.TM_MAX_TICKS] == ticks and engine.ticks_run == ticks
    assert a.fstate is engine.driver.fstate and a.istate is engine.driver.istate
    assert int(a.ctl[layout.CTL_TICK]) == ticks == int(a.stats[layout.ST_TICKS])
    assert int(a.ctl[layout.CTL_STATE]) == layout.LOOP_STOPPED
    assert int(a.hist_compute.sum()) == ticks == int(a.hist_late.sum())
    rows = a.ring.drain()
    assert rows.shape == (ticks, layout.TEL_SIZE)
    np.testing.assert_array_equal(rows[:, layout.TEL_SEQ], np.arange(ticks))
    kinds = [e.kind for e in engine.drain_events() if e.kind != "overrun_burst"]  # VM stalls
    assert kinds == ["mode", "armed"]  # the first parameter set's
    assert engine.status().mode == "closed_loop" and engine.stats().ticks == ticks


def _run_until_skip(ticks: int) -> np.ndarray:
    """The telemetry of a paced run up to its first skipped slot (all of it if none)."""
    engine = _engine(_cfg())
    engine.start(max_ticks=ticks)
    assert engine.wait(30.0)
    engine.stop()
    rows = engine.ring.drain()
    skipped = np.flatnonzero(rows[:, layout.TEL_SLOT] != rows[:, layout.TEL_SEQ])
    return rows[: int(skipped[0])] if skipped.size else rows


def test_a_paced_run_computes_what_the_unsplit_loop_computed() -> None:
    expected = np.load(REFERENCE)
    same_cpu = llvm.get_host_cpu_name() == REFERENCE_CPU
    best = np.zeros((0, layout.TEL_SIZE))
    for _ in range(RETRIES):
        rows = _run_until_skip(expected.shape[0])
        best = rows if rows.shape[0] > best.shape[0] else best
        if best.shape[0] >= MIN_COMPARED_TICKS:
            break
    n = min(best.shape[0], expected.shape[0])
    if n < MIN_COMPARED_TICKS:
        pytest.skip(f"every run skipped a slot within {n} ticks (this VM's load)")
    got, want = best[:n][:, COMPARED], expected[:n][:, COMPARED]
    if same_cpu:  # the same machine code: the same bits
        np.testing.assert_array_equal(got, want)
    else:  # another CPU may fuse other multiply-adds (fastmath "contract")
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-12)
