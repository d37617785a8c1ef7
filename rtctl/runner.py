"""A foreground paced run: the engine for N seconds, telemetry drained as it runs, a report.

Shared by ``rtctl run`` and ``bench/jitter.py``: the same loop, the same consumer and the
same figures, so what the benchmark measures is what the command does.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from drivers.base import Driver
from rtctl.config import RtctlConfig
from rtctl.engine import Engine, EngineStatus
from rtctl.kernels.layout import TEL_SEQ, TEL_SLOT, TEL_T, TEL_XD, TEL_Y
from rtctl.loopstats import LoopStats
from rtctl.metrics import ErrorFigures, error_figures
from rtctl.realtime import RealtimeConfig
from rtctl.reference import Trajectory

__all__ = ["RunReport", "TelemetryConsumer", "run_paced"]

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

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["stats"] = self.stats.as_dict()
        return d


def _tracking(
    rows: np.ndarray, traj: Trajectory, seconds: float, trip_tick: int
) -> ErrorFigures | None:
    """The error over the steady-state window, up to a trip (after it, nothing is tracked)."""
    if trip_tick > 0:
        rows = rows[rows[:, TEL_SEQ] < trip_tick]
        seconds = float(rows[-1, TEL_T]) if rows.shape[0] else 0.0
    if rows.shape[0] == 0:
        return None
    try:
        return error_figures(rows[:, TEL_T], rows[:, TEL_Y] - rows[:, TEL_XD], traj, seconds)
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
) -> tuple[RunReport, np.ndarray]:
    """Run the loop for ``seconds`` (as a tick count) and return the report and telemetry."""
    engine = Engine(cfg, driver, traj, realtime)
    max_ticks = max(1, round(seconds * cfg.loop.rate_hz))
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
            rows, traj, seconds, status.trip_tick if status.trip_reason != "none" else 0
        )
        if rows.size
        else None,
        first_skip_tick=int(jumps[0] + 1) if jumps.size else -1,
    )
    if not math.isfinite(report.stats.elapsed_s):
        report.extra["note"] = "the loop never started"
    return report, rows
