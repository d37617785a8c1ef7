"""simulate()'s bookkeeping around the kernel (issue 16): memoised inputs, lazy metadata and
the window metrics change no result, bit for bit, and no caller can poison the memo."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from rtctl.config import LoopConfig, RtctlConfig
from rtctl.kernels.closedloop import TRACE_COLUMNS
from rtctl.kernels.layout import F_BAD_SAMPLE, F_BAD_STATE, F_CLAMPED, F_SLEWED
from rtctl.physics import sim as sim_mod
from rtctl.physics.memo import IdentityMemo
from rtctl.physics.metrics import Metrics, error_figures, tracking_metrics
from rtctl.physics.reference import SineComponent, Trajectory
from rtctl.physics.sim import SensorConfig, SimConfig, SimResult, simulate
from rtctl.schema import replace, to_dict

SINE = Trajectory(kind="sine", amplitude_um=20.0, freq_rad_s=2500.0)
MULTISINE = Trajectory(
    kind="multisine",
    components=(
        SineComponent(amplitude_um=10.0, freq_rad_s=2000.0),
        SineComponent(amplitude_um=5.0, freq_rad_s=3100.0, phase_rad=0.3),
    ),
)
STEP = Trajectory(kind="step", target_um=10.0)


def _cases() -> dict[str, tuple[RtctlConfig, Trajectory, SimConfig | None]]:
    base = RtctlConfig()
    return {
        "default": (base, SINE, SimConfig(seconds=0.1, sensor=SensorConfig(noise_nm_rms=0.0))),
        "sim None": (base, SINE, None),
        "noise": (base, SINE, SimConfig(seconds=0.1, sensor=SensorConfig(noise_nm_rms=5.0))),
        "multisine": (base, MULTISINE, SimConfig(seconds=0.15)),
        "step": (base, STEP, SimConfig(seconds=0.05)),
        "latency": (
            replace(base, {"model": {"sensor": {"latency_samples": 1.5}}}),
            SINE,
            SimConfig(seconds=0.1),
        ),
        "delay 1": (RtctlConfig(loop=LoopConfig(computation_delay_samples=1)), SINE, None),
        "real_beam": (replace(base, {"model": {"modes": 3}}), SINE, SimConfig(seconds=0.1)),
    }


CASES = _cases()


def _reference_metrics(trace: np.ndarray, traj: Trajectory, seconds: float) -> Metrics:
    """The metrics as they were computed before the window views (boolean masks, np.mean)."""
    col = TRACE_COLUMNS.index
    t = trace[:, col("t_s")]
    e = error_figures(t, trace[:, col("x_m")] - trace[:, col("xd_m")], traj, seconds)
    win = t >= e.window_start_s
    v = trace[win, col("v_m_s")]
    dv = v - trace[win, col("v_hat_m_s")]
    v_peak = float(np.max(np.abs(v)))
    v_scale = 100.0 / v_peak if v_peak > 1e-4 else math.nan
    u = trace[:, col("u_v")]
    u_win = u[win]
    flags = trace[:, col("flags")]

    def count(bit: int) -> int:
        return int(np.count_nonzero(flags.astype(np.int64) & bit))

    return Metrics(
        peak_error_pct=e.peak_pct,
        rms_error_pct=e.rms_pct,
        peak_error_nm=e.peak_nm,
        rms_error_nm=e.rms_nm,
        peak_velocity_error_pct=float(np.max(np.abs(dv))) * v_scale,
        rms_velocity_error_pct=float(np.sqrt(np.mean(dv**2))) * v_scale,
        peak_voltage_v=float(np.max(np.abs(u))),
        peak_voltage_steady_v=float(np.max(np.abs(u_win))),
        max_step_v=float(np.max(np.abs(np.diff(u_win)))) if u_win.size > 1 else 0.0,
        clamped_samples=count(F_CLAMPED),
        slewed_samples=count(F_SLEWED),
        fault_samples=count(F_BAD_SAMPLE | F_BAD_STATE),
        window_start_s=e.window_start_s,
        window_end_s=e.window_end_s,
        window_periods=e.window_periods,
    )


def _same(a: SimResult, b: SimResult) -> bool:
    return (
        a.trace.tobytes() == b.trace.tobytes()
        and pickle.dumps(a.metrics) == pickle.dumps(b.metrics)
        and repr(a.meta) == repr(b.meta)
    )


@pytest.mark.parametrize("name", list(CASES))
def test_memoised_runs_match_a_cold_one_bit_for_bit(name: str) -> None:
    cfg, traj, sim = CASES[name]
    sim_mod._INPUTS.clear()
    cold = simulate(cfg, traj, sim)
    warm = simulate(cfg, traj, sim)  # from the memo
    # Equal but distinct records: a memo miss, computed afresh.
    copy_cfg = replace(cfg, {})
    copy_traj = replace(traj, {})
    fresh = simulate(copy_cfg, copy_traj, None if sim is None else replace(sim, {}))
    assert copy_cfg is not cfg
    assert _same(cold, warm)
    assert _same(cold, fresh)
    seconds = (sim or SimConfig()).seconds
    assert pickle.dumps(cold.metrics) == pickle.dumps(_reference_metrics(cold.trace, traj, seconds))
    assert cold.meta == {
        "config": to_dict(cfg),
        "trajectory": to_dict(traj),
        "sim": to_dict(sim or SimConfig()),
        "plant": to_dict(cfg.model),
        "units": dict(sim_mod.TRACE_UNITS),
    }


def test_the_kernel_never_writes_the_memoised_inputs() -> None:
    cfg, traj, sim = CASES["real_beam"]
    simulate(cfg, traj, sim)
    inputs = sim_mod._INPUTS.get((cfg, traj, sim, cfg.model), lambda: pytest.fail("memo miss"))
    before = {k: np.copy(v) for k, v in vars(inputs).items() if isinstance(v, np.ndarray)}
    simulate(cfg, traj, sim)
    for k, v in before.items():
        assert getattr(inputs, k).tobytes() == v.tobytes(), k


def test_a_caller_writing_to_a_result_cannot_poison_the_next_run() -> None:
    cfg, traj, sim = CASES["default"]
    first = simulate(cfg, traj, sim)
    expected = first.trace.copy(), pickle.dumps(first.metrics), repr(first.meta)
    first.trace[:] = np.nan
    first.meta["config"]["loop"] = "poisoned"
    first.meta["units"].clear()
    second = simulate(cfg, traj, sim)
    assert second.trace.tobytes() == expected[0].tobytes()
    assert pickle.dumps(second.metrics) == expected[1]
    assert repr(second.meta) == expected[2]
    assert second.trace is not first.trace and second.meta is not first.meta


def test_result_with_lazy_meta_pickles_and_accepts_a_dict() -> None:
    cfg, traj, sim = CASES["default"]
    r = simulate(cfg, traj, sim)
    back = pickle.loads(pickle.dumps(r))
    assert _same(r, back)
    plain = SimResult(trace=r.trace, metrics=r.metrics, meta={"a": 1})
    assert plain.meta == {"a": 1}
    plain.meta = {"b": 2}
    assert plain.meta == {"b": 2}


def test_metrics_of_a_record_whose_window_is_not_its_tail() -> None:
    """The window views assume a closed_loop trace (time ascending); anything else falls
    back to the boolean mask and gives the same figures as before."""
    cfg, traj, sim = CASES["default"]
    trace = simulate(cfg, traj, sim).trace
    rng = np.random.default_rng(1)
    shuffled = trace[rng.permutation(trace.shape[0])]
    seconds = (sim or SimConfig()).seconds
    got = tracking_metrics(shuffled, traj, seconds)
    assert pickle.dumps(got) == pickle.dumps(_reference_metrics(shuffled, traj, seconds))
    flagged = trace.copy()
    flagged[::7, TRACE_COLUMNS.index("flags")] = float(F_CLAMPED | F_SLEWED)
    flagged[::11, TRACE_COLUMNS.index("flags")] = float(F_BAD_STATE)
    got = tracking_metrics(flagged, traj, seconds)
    assert got.clamped_samples > 0 and got.fault_samples > 0
    assert pickle.dumps(got) == pickle.dumps(_reference_metrics(flagged, traj, seconds))


def test_identity_memo_is_bounded_and_keyed_by_identity() -> None:
    memo: IdentityMemo[int] = IdentityMemo(size=2)
    a, b, c = tuple([1.5]), tuple([1.5]), tuple([2.5])  # a == b, distinct objects
    assert a == b and a is not b
    calls: list[int] = []

    def compute(v: int) -> int:
        calls.append(v)
        return v

    assert memo.get((a,), lambda: compute(1)) == 1
    assert memo.get((a,), lambda: compute(9)) == 1
    assert memo.get((b,), lambda: compute(2)) == 2  # equal is not enough
    assert memo.get((c,), lambda: compute(3)) == 3
    assert len(memo) == 2  # the oldest went
    assert memo.get((a,), lambda: compute(4)) == 4
    assert calls == [1, 2, 3, 4]
