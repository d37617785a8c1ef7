"""The one-pass trace scan behind simulate()'s metrics (issue 16, item 3): its figures equal
numpy's, bit for bit, on every kind of trace (NaN anywhere, flags, a window that is not the
tail, one window row), other arrays go the numpy way, and a run that diverged is still
refused although its trace is no longer zeroed first. simulate() writes into the trace of
a dead run when it can (no page faults): never into one anything still refers to."""

from __future__ import annotations

import math
import pickle
import weakref
from collections.abc import Callable

import numpy as np
import pytest
from test_sim_overhead import CASES, _reference_metrics

from rtctl.errors import ConfigError, SimulationError
from rtctl.kernels.closedloop import TRACE_COLUMNS
from rtctl.kernels.layout import F_BAD_SAMPLE, F_CLAMPED
from rtctl.physics import metrics as metrics_mod
from rtctl.physics import sim as sim_mod
from rtctl.physics.metrics import Metrics, scan_trace, steady_window, tracking_metrics
from rtctl.physics.reference import Trajectory
from rtctl.physics.sim import SimConfig, SimResult, simulate
from rtctl.schema import replace

COL = TRACE_COLUMNS.index


def _bits(m: Metrics) -> bytes:
    return pickle.dumps(m)


def _default() -> tuple[np.ndarray, Trajectory, float]:
    cfg, traj, sim = CASES["default"]
    assert sim is not None
    return simulate(cfg, traj, sim).trace, traj, sim.seconds


def _variants() -> dict[str, np.ndarray]:
    trace, traj, seconds = _default()
    start = steady_window(traj, seconds)[0]
    first = int(np.argmax(trace[:, COL("t_s")] >= start))
    out: dict[str, np.ndarray] = {"as run": trace}

    def poke(name: str, row: int, column: str, value: float) -> None:
        t = trace.copy()
        t[row, COL(column)] = value
        out[name] = t

    poke("NaN u before the window", first // 2, "u_v", math.nan)
    poke("NaN u in the window", first + 5, "u_v", math.nan)
    poke("NaN u on the window's last row", -1, "u_v", math.nan)
    poke("NaN xd in the window", first + 3, "xd_m", math.nan)
    poke("NaN v in the window", first + 7, "v_m_s", math.nan)
    poke("NaN v_hat in the window", first + 9, "v_hat_m_s", math.nan)
    poke("inf u in the window", first + 2, "u_v", -math.inf)
    poke("-0 u everywhere", 0, "u_v", -0.0)
    poke("one flag", first + 1, "flags", float(F_CLAMPED | F_BAD_SAMPLE))
    poke("time going back in the window", first + 20, "t_s", start - 1.0)
    poke("a late row before the window", first // 2, "t_s", seconds)
    zeros = trace.copy()
    zeros[:, COL("u_v")] = 0.0
    zeros[first, COL("u_v")] = -0.0
    out["u all zero"] = zeros
    rng = np.random.default_rng(7)
    out["shuffled"] = trace[rng.permutation(trace.shape[0])]
    one = trace.copy()
    one[first + 1 :, COL("t_s")] = 0.0
    out["one window row"] = one
    return out


VARIANTS = _variants()


@pytest.mark.parametrize("name", list(VARIANTS))
def test_scanned_metrics_equal_numpys_bit_for_bit(name: str) -> None:
    trace = VARIANTS[name]
    _, traj, seconds = _default()
    assert metrics_mod._scannable(trace)
    got = tracking_metrics(trace, traj, seconds)
    assert _bits(got) == _bits(_reference_metrics(trace, traj, seconds))
    window = steady_window(traj, seconds)
    assert _bits(got) == _bits(metrics_mod._numpy_metrics(trace, traj, window))


def test_the_scan_reports_the_window_and_the_checks() -> None:
    trace, traj, seconds = _default()
    start = steady_window(traj, seconds)[0]
    t = trace[:, COL("t_s")]
    first, tail, count, finite, flagged, peak_u, *_ = scan_trace(trace, start)
    assert (first, tail, count) == (int(np.argmax(t >= start)), True, int(np.sum(t >= start)))
    assert finite and not flagged
    assert peak_u == float(np.max(np.abs(trace[:, COL("u_v")])))
    late = VARIANTS["time going back in the window"]
    assert scan_trace(late, start)[1:3] == (False, count - 1)
    for value in (math.nan, math.inf, -math.inf):
        bad = trace.copy()
        bad[3, COL("x_m")] = value
        assert scan_trace(bad, start)[3] is False
    assert scan_trace(trace, seconds + 1.0)[:3] == (trace.shape[0], True, 0)
    nan_flag = trace.copy()
    nan_flag[5, COL("flags")] = math.nan  # as ndarray.any(): set
    assert scan_trace(nan_flag, start)[4] is True
    assert math.isnan(scan_trace(VARIANTS["NaN u before the window"], start)[5])


def test_a_trace_the_scan_is_not_compiled_for_goes_the_numpy_way() -> None:
    trace, traj, seconds = _default()
    expected = _bits(_reference_metrics(trace, traj, seconds))
    readonly = trace.copy()
    readonly.flags.writeable = False
    others = {
        "read-only": readonly,
        "Fortran order": np.asfortranarray(trace),
        "strided rows": np.repeat(trace, 2, axis=0)[::2],
    }
    for name, other in others.items():
        assert not metrics_mod._scannable(other), name
        assert _bits(tracking_metrics(other, traj, seconds)) == expected, name
    assert not metrics_mod._scannable(trace.astype(np.float32))
    assert not metrics_mod._scannable(trace[:, :5].copy())
    assert not metrics_mod._scannable(trace[:0].copy())


def test_no_sample_in_the_window_is_refused_either_way() -> None:
    trace, traj, seconds = _default()
    early = trace.copy()
    early[:, COL("t_s")] = 0.0
    with pytest.raises(ConfigError, match="no sample falls in the steady-state window"):
        tracking_metrics(early, traj, seconds)
    with pytest.raises(ConfigError, match="no sample falls in the steady-state window"):
        tracking_metrics(np.asfortranarray(early), traj, seconds)


def test_a_diverged_run_is_refused_whatever_the_unwritten_rows_hold(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """closed_loop stops at the first NaN beam and writes only x (NaN) in the rows after:
    the rest of those rows is whatever np.empty gave, and must not matter."""
    cfg, traj, _ = CASES["default"]
    sim = SimConfig(seconds=0.1)
    written = simulate(cfg, traj, sim).trace.copy()
    stop = 700

    def diverging(n_ticks: int, *args: object) -> None:
        trace = args[-1]
        assert isinstance(trace, np.ndarray) and trace.shape == written.shape
        trace[: stop + 1] = written[: stop + 1]
        trace[stop + 1 :, COL("x_m")] = np.nan
        trace[stop + 1 :, COL("u_v")] = 1e300  # stands for garbage
        trace[stop + 1 :, COL("t_s")] = np.nan

    monkeypatch.setattr(sim_mod, "closed_loop", diverging)
    sim_mod._TRACES.clear()
    with pytest.raises(SimulationError, match="diverged"):
        simulate(cfg, traj, sim)


def test_simulate_metrics_are_numpys_on_its_trace() -> None:
    for name, (cfg, traj, sim) in CASES.items():
        r = simulate(cfg, traj, sim)
        seconds = (sim or SimConfig()).seconds
        assert _bits(r.metrics) == _bits(_reference_metrics(r.trace, traj, seconds)), name


def _two_runs_of_one_shape() -> tuple[Callable[[], SimResult], Callable[[], SimResult]]:
    cfg, traj, sim = CASES["default"]
    other = replace(traj, {"amplitude_um": 10.0})
    return (lambda: simulate(cfg, traj, sim)), (lambda: simulate(cfg, other, sim))


def test_a_trace_anything_still_refers_to_is_never_written_again() -> None:
    first, second = _two_runs_of_one_shape()
    sim_mod._TRACES.clear()
    held = first()
    expected = held.trace.copy()
    view = first().trace[:, COL("x_m")]  # the result is gone, a view of its trace is not
    view_expected = view.copy()
    memory = memoryview(first().trace.data)  # a buffer export of the trace itself
    memory_expected = bytes(memory)
    target = first().trace
    weak = weakref.ref(target)
    weak_expected = target.copy()
    del target
    for _ in range(6):
        r = second()
        assert r.trace is not held.trace and r.trace is not weak()
        assert not np.shares_memory(r.trace, view)
    assert held.trace.tobytes() == expected.tobytes()
    assert view.tobytes() == view_expected.tobytes()
    assert bytes(memory) == memory_expected
    still = weak()
    assert still is not None and still.tobytes() == weak_expected.tobytes()


def test_a_dead_runs_trace_is_reused_and_the_run_is_the_same() -> None:
    first, second = _two_runs_of_one_shape()
    sim_mod._TRACES.clear()
    expected = first().trace.copy()
    other = second().trace.copy()
    r = first()
    address = r.trace.ctypes.data
    del r
    again = second()  # into the dead run's trace: same memory, every row rewritten
    assert again.trace.ctypes.data == address
    assert again.trace.tobytes() == other.tobytes()
    assert first().trace.tobytes() == expected.tobytes()


def test_the_trace_pool_is_bounded() -> None:
    pool = sim_mod._TracePool(size=2, max_bytes=8000)
    held = [pool.take((10, 10)) for _ in range(5)]  # 800 bytes each, all referenced
    assert len({a.ctypes.data for a in held}) == 5
    assert len(pool._arrays) == 2
    big = pool.take((200, 10))  # 16000 bytes: handed out, not kept
    assert all(a is not big for a in pool._arrays)
    del held[3:]
    assert pool.take((10, 10)).shape == (10, 10)
