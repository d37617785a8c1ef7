"""The live monitor behind ``rtctl monitor``: subscribes to the daemon's telemetry and
redraws a one-screen summary (loop, tracking error, voltage, trips). rtctl.cli.telemetry
imports it only when the command runs, so the other commands never load numpy for it."""

from __future__ import annotations

import math
import sys
import time
from collections import deque
from typing import Any, TextIO

import numpy as np
import zmq

from rtctl.errors import ServiceUnavailableError
from rtctl.protocol.codes import Mode, Trip, flags_mode, flags_trip
from rtctl.protocol.telemetry import (
    Subscriber,
    TelemetryBatch,
    mode_name,
    status_of,
    trip_name,
    unpack_flags,
)

__all__ = ["ERROR_WINDOW_S", "REFRESH_S", "monitor"]

REFRESH_S = 0.25  # the monitor redraws 4 times a second
ERROR_WINDOW_S = 1.0  # tracking error and voltage peak over the last second
_STALE_S = 1.0  # no message for this long: say so
_CLEAR = "\x1b[H\x1b[2J"


def _amplitude_um(status: dict[str, Any] | None) -> float | None:
    """The trajectory amplitude the daemon reports, for errors in %."""
    data = (status or {}).get("trajectory")
    if not isinstance(data, dict):
        return None
    from rtctl.errors import RtctlError
    from rtctl.physics.reference import Trajectory
    from rtctl.schema import build

    try:
        amp = build(Trajectory, data, "trajectory").amplitude_for_metric_um()
    except (RtctlError, TypeError, ValueError):
        return None
    return amp if amp > 0 else None


def _silent(endpoint: str, waited_s: float) -> ServiceUnavailableError:
    return ServiceUnavailableError(
        f"no telemetry from {endpoint} within {waited_s:g} s: the daemon is not publishing "
        "there (see rtctl status)"
    )


def _table(doc: dict[str, Any], key: str) -> dict[str, Any]:
    value = doc.get(key)
    return value if isinstance(value, dict) else {}


class _MonitorView:
    """What the monitor knows: the last stats, the last second of decimated rows, the
    last event. Rendering is separate so a test can read the fields."""

    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.status: dict[str, Any] | None = None
        self.batches: deque[TelemetryBatch] = deque()
        self.last_event: dict[str, Any] | None = None
        self.last_message_at: float | None = None
        self.messages = 0

    def take(self, topic: str, body: TelemetryBatch | dict[str, Any], now: float) -> None:
        self.messages += 1
        self.last_message_at = now
        if isinstance(body, TelemetryBatch):
            if body.n == 0:
                return
            self.batches.append(body)
            newest = float(body["t_s"][-1])
            while self.batches and float(self.batches[0]["t_s"][-1]) < newest - ERROR_WINDOW_S:
                self.batches.popleft()
        elif topic == "stats":
            self.status = status_of(body)
        else:
            self.last_event = body

    def fields(self, sub: Subscriber, now: float) -> dict[str, Any]:
        """Everything one refresh shows, None where it is not known yet."""
        f: dict[str, Any] = dict.fromkeys(
            (
                "tick",
                "state",
                "mode",
                "armed",
                "trip",
                "late_p99_us",
                "late_max_us",
                "missed",
                "skipped",
                "err_peak_nm",
                "err_rms_nm",
                "err_peak_pct",
                "err_rms_pct",
                "err_samples",
                "u_peak_v",
                "dropped_messages",
                "ring_dropped",
                "event",
                "stale_s",
            )
        )
        f["gaps"], f["missed_rows"], f["messages"] = sub.gaps, sub.missed_rows, self.messages
        if self.last_message_at is not None and now - self.last_message_at > _STALE_S:
            f["stale_s"] = now - self.last_message_at
        st = self.status
        if st is not None:
            trip, stats, tel = _table(st, "trip"), _table(st, "stats"), _table(st, "telemetry")
            f.update(
                tick=st.get("tick"),
                state=st.get("state"),
                mode=st.get("mode"),
                armed=st.get("armed"),
                trip=trip.get("reason"),
                late_p99_us=stats.get("late_p99_us"),
                late_max_us=stats.get("late_max_us"),
                missed=stats.get("missed"),
                skipped=stats.get("skipped_slots"),
                dropped_messages=tel.get("dropped_messages", tel.get("dropped")),
                ring_dropped=tel.get("ring_dropped", stats.get("telemetry_dropped")),
            )
        if self.batches:
            cols = {
                k: np.concatenate([b[k] for b in self.batches])
                for k in ("seq", "t_s", "y_m", "xd_m", "u_v", "flags")
            }
            last = unpack_flags(int(cols["flags"][-1]))
            if st is None:  # no stats yet: the flags still tell mode, armed and trip
                f.update(
                    tick=int(cols["seq"][-1]),
                    mode=mode_name(last.mode),
                    armed=last.armed,
                    trip=trip_name(last.trip),
                )
            recent = cols["t_s"] >= cols["t_s"][-1] - ERROR_WINDOW_S
            flags = cols["flags"]
            tracking = (
                recent & (flags_mode(flags) == Mode.CLOSED_LOOP) & (flags_trip(flags) == Trip.NONE)
            )
            f["u_peak_v"] = float(np.max(np.abs(cols["u_v"][recent])))
            if np.any(tracking):
                e = cols["y_m"][tracking] - cols["xd_m"][tracking]
                f["err_peak_nm"] = float(np.max(np.abs(e))) * 1e9
                f["err_rms_nm"] = float(np.sqrt(np.mean(e**2))) * 1e9
                f["err_samples"] = int(e.size)
                amp = _amplitude_um(st)
                if amp is None:
                    half_range = 0.5 * float(np.ptp(cols["xd_m"][tracking])) * 1e6
                    amp = half_range if half_range > 1e-3 else None
                if amp is not None:
                    f["err_peak_pct"] = f["err_peak_nm"] / (amp * 1e3) * 100
                    f["err_rms_pct"] = f["err_rms_nm"] / (amp * 1e3) * 100
        if self.last_event is not None:
            ev = self.last_event
            detail = ", ".join(f"{k}={v}" for k, v in ev.get("detail", {}).items())
            f["event"] = f"{ev.get('kind')} at tick {ev.get('tick')}" + (
                f" ({detail})" if detail else ""
            )
        return f


def _num(value: Any, fmt: str, unit: str = "") -> str:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return "-"
    if isinstance(value, float) and not math.isfinite(value):
        return "-"
    return f"{value:{fmt}}{unit}"


def _yes(value: Any) -> str:
    return "-" if value is None else ("yes" if value else "no")


def _screen(f: dict[str, Any], endpoint: str) -> str:
    """The multi-line view for a terminal."""
    lines = [
        f"rtctl monitor  {endpoint}  {time.strftime('%H:%M:%S')}"
        + (f"  (no telemetry for {f['stale_s']:.1f} s)" if f["stale_s"] else ""),
        f"tick {_num(f['tick'], 'd')}   state {f['state'] or '-'}   mode {f['mode'] or '-'}   "
        f"armed {_yes(f['armed'])}   trip {f['trip'] or '-'}",
        f"lateness p99 {_num(f['late_p99_us'], '.1f', ' us')}   max "
        f"{_num(f['late_max_us'], '.1f', ' us')}   missed {_num(f['missed'], 'd')} ticks   "
        f"skipped {_num(f['skipped'], 'd')} slots",
        f"tracking, last {ERROR_WINDOW_S:g} s ({_num(f['err_samples'], 'd')} samples): peak "
        f"{_num(f['err_peak_nm'], '.1f', ' nm')} ({_num(f['err_peak_pct'], '.3g', ' %')})   rms "
        f"{_num(f['err_rms_nm'], '.1f', ' nm')} ({_num(f['err_rms_pct'], '.3g', ' %')})",
        f"voltage peak {_num(f['u_peak_v'], '.2f', ' V')}",
        f"telemetry {f['messages']} messages, gaps {f['gaps']} ({f['missed_rows']} rows); "
        f"daemon dropped {_num(f['dropped_messages'], 'd')} messages, "
        f"{_num(f['ring_dropped'], 'd')} ring rows",
        f"last event: {f['event'] or '-'}",
    ]
    if not f["messages"]:
        lines.append(f"waiting for telemetry on {endpoint} ...")
    return "\n".join(lines) + "\n"


def _line(f: dict[str, Any]) -> str:
    """One line per refresh, for a pipe or a log."""
    if not f["messages"]:
        return "waiting for telemetry\n"
    parts = [
        f"tick={_num(f['tick'], 'd')}",
        f"state={f['state'] or '-'}",
        f"mode={f['mode'] or '-'}",
        f"armed={_yes(f['armed'])}",
        f"trip={(f['trip'] or '-').replace(' ', '_')}",
        f"late_p99={_num(f['late_p99_us'], '.1f', 'us')}",
        f"late_max={_num(f['late_max_us'], '.1f', 'us')}",
        f"missed={_num(f['missed'], 'd')}",
        f"skipped={_num(f['skipped'], 'd')}",
        f"err_peak={_num(f['err_peak_nm'], '.1f', 'nm')}/{_num(f['err_peak_pct'], '.3g', '%')}",
        f"err_rms={_num(f['err_rms_nm'], '.1f', 'nm')}/{_num(f['err_rms_pct'], '.3g', '%')}",
        f"u_peak={_num(f['u_peak_v'], '.2f', 'V')}",
        f"gaps={f['gaps']}",
    ]
    if f["stale_s"]:
        parts.append(f"stale={f['stale_s']:.1f}s")
    return " ".join(parts) + "\n"


def monitor(
    endpoint: str,
    seconds: float | None = None,
    out: TextIO | None = None,
    *,
    refresh_s: float = REFRESH_S,
    context: zmq.Context[Any] | None = None,
    wait_s: float | None = None,
) -> int:
    """Show the daemon's state every ``refresh_s`` until ``seconds`` pass or Ctrl-C.

    Waits only on the socket (with the time to the next refresh as timeout), so a
    refresh is never late by more than one message's decoding. ServiceUnavailableError
    when no message came within ``wait_s`` (or ``seconds``, if shorter): a daemon that
    does not publish must not look like a quiet one (None: wait as long as it runs).
    """
    out = sys.stdout if out is None else out
    tty = out.isatty()
    view = _MonitorView(endpoint)
    start = time.monotonic()
    end = None if seconds is None else start + seconds
    limits_s = [x for x in (wait_s, seconds) if x is not None]
    give_up = start + min(limits_s) if limits_s else None
    next_draw = start + refresh_s
    with Subscriber(endpoint, ("stats", "decimated", "event"), context=context) as sub:
        try:
            while True:
                now = time.monotonic()
                if give_up is not None and not view.messages and now >= give_up:
                    raise _silent(endpoint, give_up - start)
                if end is not None and now >= end:
                    break
                wake = min(x for x in (next_draw, end, give_up) if x is not None)
                msg = sub.recv(max(0.0, wake - now))
                now = time.monotonic()
                if msg is not None:
                    view.take(msg[0], msg[1], now)
                if now >= next_draw:
                    f = view.fields(sub, now)
                    out.write(_CLEAR + _screen(f, endpoint) if tty else _line(f))
                    out.flush()
                    next_draw += refresh_s
                    if next_draw < now:  # fell behind (a stalled terminal): don't catch up
                        next_draw = now + refresh_s
        except KeyboardInterrupt:
            if tty:
                out.write("\n")
    return 0
