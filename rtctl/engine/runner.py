"""A foreground paced run: the engine for N seconds, telemetry drained as it runs, a report.

Shared by ``rtctl run``, ``bench/jitter.py`` and ``bench/faults.py``: the same loop, the
same consumer and the same figures, so what the benchmark measures is what the command does.

The report's peaks: ``sampled_peak_um`` and ``peak_output_v`` from the telemetry rows (max
|y|, max |u|); ``true_peak_um`` and ``true_peak_v`` from a driver that knows the true beam
(the simulated one: ``true_peak_m``, ``true_peak_v``), None for any other.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from rtctl.config import RtctlConfig
from rtctl.driver.base import Driver
from rtctl.engine.engine import Engine, EngineStatus
from rtctl.engine.loopstats import LoopStats
from rtctl.kernels.layout import TEL_SEQ, TEL_SLOT, TEL_T, TEL_U, TEL_XD, TEL_Y
from rtctl.physics.metrics import ErrorFigures, error_figures, reference_earlier
from rtctl.physics.reference import Trajectory
from rtctl.rt.realtime import RealtimeConfig

__all__ = ["RunPeaks", "RunReport", "TelemetryConsumer", "run_paced", "run_peaks"]

_DRAIN_PERIOD_S = 0.02  # the consumer wakes 50 times a second: ring of 65536 rows = 3.3 s


class TelemetryConsumer:
    """Drains the engine's ring in its own thread, keeping every row (``keep=True``) or
    only counting them; checks that sequence numbers arrive without gaps."""

    def __init__(self, engine: Engine, keep: bool = True) -> None:
        self._engine = engine
        self._keep = keep
        self._chunks: list[np.ndarray] = []
        self.rows_received = 0
        self.sequence_gaps = 0
        self._last_seq = -1.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rtctl-telemetry", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _take(self) -> None:
        rows = self._engine.ring.drain()
        if rows.shape[0] == 0:
            return
        seq = rows[:, TEL_SEQ]
        expected = np.arange(rows.shape[0]) + self._last_seq + 1
        self.sequence_gaps += int(np.count_nonzero(seq != expected))
        self._last_seq = float(seq[-1])
        self.rows_received += rows.shape[0]
        if self._keep:
            self._chunks.append(rows)

    def _run(self) -> None:
        while not self._stop.wait(_DRAIN_PERIOD_S):
            self._take()
        self._take()

    def stop(self) -> np.ndarray:
        """Stop, drain what is left, and return every kept row."""
        self._stop.set()
        self._thread.join()
        return np.concatenate(self._chunks) if self._chunks else np.zeros((0, 0))


@dataclass
class RunReport:
    """What a paced run did: timing, RT setup, trips, telemetry, tracking."""

    stats: LoopStats
    status: EngineStatus
    realtime: list[dict[str, Any]]
    realtime_lacks: list[str]
    compile_s: float
    telemetry_rows: int
    telemetry_gaps: int
    tracking: ErrorFigures | None
    first_skip_tick: int  # -1: no slot was skipped
    extra: dict[str, Any] = field(default_factory=dict)
    peaks: RunPeaks | None = None

    def as_dict(self) -> dict[str, Any]:
        """Everything as plain data; the peaks go into ``stats`` beside the timing."""
        d = asdict(self)
        d["stats"] = {**self.stats.as_dict(), **asdict(self.peaks or RunPeaks())}
        del d["peaks"]
        return d


@dataclass(frozen=True)
class RunPeaks:
    """What the beam and the output reached over a run. The true figures come from a
    driver that integrates the beam (None otherwise): between samples the tip can go
    well beyond the largest sample."""

    true_peak_um: float | None = None  # max |x| over every substep of the true beam
    sampled_peak_um: float | None = None  # max |y| of the telemetry rows (finite ones)
    peak_output_v: float | None = None  # max |u| of the telemetry rows
    true_peak_v: float | None = None  # max |commanded volts| the driver's amplifier held


def _finite_peak(values: np.ndarray) -> float | None:
    finite = values[np.isfinite(values)]
    return float(np.max(np.abs(finite))) if finite.size else None


def run_peaks(driver: Driver, rows: np.ndarray) -> RunPeaks:
    """The peaks of a run from its telemetry and, if the driver knows them, the truth."""
    true_m = getattr(driver, "true_peak_m", None)
    true_v = getattr(driver, "true_peak_v", None)
    has_rows = rows.ndim == 2 and rows.shape[0] > 0
    return RunPeaks(
        true_peak_um=float(true_m) * 1e6 if true_m is not None else None,
        sampled_peak_um=_scaled(_finite_peak(rows[:, TEL_Y]), 1e6) if has_rows else None,
        peak_output_v=_finite_peak(rows[:, TEL_U]) if has_rows else None,
        true_peak_v=float(true_v) if true_v is not None else None,
    )


def _scaled(value: float | None, factor: float) -> float | None:
    return None if value is None else value * factor


def _tracking(
    rows: np.ndarray, traj: Trajectory, seconds: float, trip_tick: int, age_s: float = 0.0
) -> ErrorFigures | None:
    """The error over the steady-state window, up to a trip (after it, nothing is tracked).

    A sample ``age_s`` old (the sensor latency the model declares) is compared with the
    reference at the time it was taken, not at the slot's time: otherwise a 2-sample
    latency alone reads as a 25 % error at 2500 rad/s."""
    if trip_tick > 0:
        rows = rows[rows[:, TEL_SEQ] < trip_tick]
        seconds = float(rows[-1, TEL_T]) if rows.shape[0] else 0.0
    # A tick whose sample the loop did not use (a stale or missing one: the sensor fault
    # counters have it) has neither; left in, one such row made every figure NaN.
    rows = rows[np.isfinite(rows[:, TEL_Y]) & np.isfinite(rows[:, TEL_XD])]
    if rows.shape[0] == 0:
        return None
    t, xd = rows[:, TEL_T], rows[:, TEL_XD]
    if age_s > 0.0:
        xd = reference_earlier(t, xd, age_s)
    try:
        return error_figures(t, rows[:, TEL_Y] - xd, traj, seconds)
    except ValueError:  # no steady state before the trip
        return None


def run_paced(
    cfg: RtctlConfig,
    driver: Driver,
    traj: Trajectory,
    seconds: float,
    realtime: RealtimeConfig | None = None,
    keep_telemetry: bool = True,
    on_progress: Callable[[Engine], None] | None = None,
    on_open: Callable[[Driver], None] | None = None,
) -> tuple[RunReport, np.ndarray]:
    """Run the loop for ``seconds`` (as a tick count) and return the report and telemetry.

    The driver is opened here if it is not open yet; ``on_open(driver)`` then runs before
    the engine compiles and starts the loop (e.g. to schedule the simulated driver's
    faults: they count reads from the loop's first tick, and the compile tick runs on
    copies of the driver's state, so it does not count). A driver with
    ``reset_true_peak`` has its true peak reset here, so it covers this run."""
    engine = Engine(cfg, driver, traj, realtime)
    max_ticks = max(1, round(seconds * cfg.loop.rate_hz))
    if not driver.is_open:
        driver.open()
    reset_peak = getattr(driver, "reset_true_peak", None)
    if reset_peak is not None:
        reset_peak()
    if on_open is not None:
        on_open(driver)
    consumer = TelemetryConsumer(engine, keep_telemetry)
    consumer.start()
    try:
        engine.start(max_ticks=max_ticks)
        while not engine.wait(0.25):
            if on_progress is not None:
                on_progress(engine)
    finally:
        if engine.running:
            engine.request_stop()
        engine.wait(2.0)
        rows = consumer.stop()
        if driver.is_open:
            driver.safe()
    if engine.error is not None:
        raise engine.error
    slots = rows[:, TEL_SLOT] if rows.size else np.zeros(0)
    jumps = np.flatnonzero(np.diff(slots) != 1) if slots.size > 1 else np.zeros(0, dtype=int)
    setup = engine.setup
    status = engine.status()
    report = RunReport(
        stats=engine.stats(),
        status=status,
        realtime=[asdict(r) for r in setup.results] if setup else [],
        realtime_lacks=[f"{r.name}: {r.detail}" for r in setup.lacks()] if setup else [],
        compile_s=engine.compile_s,
        telemetry_rows=consumer.rows_received,
        telemetry_gaps=consumer.sequence_gaps,
        tracking=_tracking(
            rows,
            traj,
            seconds,
            status.trip_tick if status.trip_reason != "none" else 0,
            cfg.model.sensor.total_latency_samples * cfg.loop.dt_s,
        )
        if rows.size
        else None,
        first_skip_tick=int(jumps[0] + 1) if jumps.size else -1,
        peaks=run_peaks(driver, rows),
    )
    if not math.isfinite(report.stats.elapsed_s):
        report.extra["note"] = "the loop never started"
    return report, rows
