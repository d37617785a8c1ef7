"""Recording the daemon's telemetry to a file (``rtctl record``), and reading it back.

A record is every column of one batch topic with its unit, plus what is needed to
interpret it later without the daemon: the trajectory and status the daemon reported
(from the ``stats`` topic), the events seen, the caller's metadata (a config dict...),
when it started, and how many rows went missing. ``.npz`` always works (numpy only);
``.h5``/``.hdf5`` needs h5py. Both hold the same thing: one array per column, and the
metadata as a JSON string (``meta_json``), as ``rtctl sim --save`` writes its traces, so
:func:`load_record` (and ``rtctl plot``) read either.
"""

from __future__ import annotations

import importlib
import json
import math
import os
import time
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import zmq

from rtctl.errors import MissingDependencyError, RecordError
from rtctl.protocol.codes import COLUMNS, PROTOCOL_VERSION
from rtctl.protocol.telemetry import (
    BATCH_TOPICS,
    UNITS,
    Subscriber,
    TelemetryBatch,
    status_of,
)

__all__ = [
    "RECORD_FORMAT",
    "SUFFIXES",
    "MissingDependencyError",
    "RecordError",
    "RecordSummary",
    "load_record",
    "record",
    "record_format",
    "require_optional",
    "write_record",
]

RECORD_FORMAT = "rtctl-telemetry-record"
SUFFIXES = {".npz": "npz", ".h5": "hdf5", ".hdf5": "hdf5"}
_META_KEY = "meta_json"


def require_optional(module: str, extra: str, purpose: str) -> Any:
    """Import an optional dependency only when a feature needs it, so rtctl works
    without it, and say which extra installs it when it is missing."""
    try:
        return importlib.import_module(module)
    except ImportError:
        top = module.split(".")[0]
        raise MissingDependencyError(
            f"{purpose} needs the {top} package: pip install 'rtctl[{extra}]' (or pip install "
            f"{top})"
        ) from None


@dataclass(frozen=True)
class RecordSummary:
    """What a recording got."""

    path: Path
    topic: str
    rows: int
    batches: int
    gaps: int  # seq discontinuities after the first batch
    missed_rows: int  # rows known to be missing (in the topic's stride)
    duration_s: float  # wall-clock time spent receiving
    span_s: float  # telemetry time covered: last t_s - first t_s
    interrupted: bool  # Ctrl-C ended it early (what came so far is written)


def record_format(path: str | os.PathLike[str]) -> str:
    """``"npz"`` or ``"hdf5"`` by the file's suffix; refuses any other, naming the path."""
    p = Path(path)
    fmt = SUFFIXES.get(p.suffix.lower())
    if fmt is None:
        raise RecordError(
            f"{p}: unsupported record format {p.suffix or '(no suffix)'!r}; use .npz, .h5 or .hdf5"
        )
    return fmt


def _jsonable(value: Any) -> Any:
    """``value`` as plain JSON types: numpy scalars unwrapped, NaN/inf as None, paths and
    other objects as strings, so any metadata a caller passes can be stored."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    return str(value)


def _check_writable(path: Path) -> None:
    parent = path.parent
    if not parent.is_dir():
        raise RecordError(f"{path}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise RecordError(f"{path}: directory {parent} is not writable")


def write_record(
    path: str | os.PathLike[str], columns: Mapping[str, np.ndarray], meta: Mapping[str, Any]
) -> Path:
    """Write columns and metadata as .npz or .h5 (by suffix), via a temporary file that
    replaces ``path`` only once complete, so an interrupted write never leaves half a
    record under the real name."""
    p = Path(path)
    fmt = record_format(p)
    h5py = require_optional("h5py", "hdf5", f"writing {p}") if fmt == "hdf5" else None
    _check_writable(p)
    meta_doc = _jsonable(meta)
    meta_text = json.dumps(meta_doc, allow_nan=False)
    units = meta_doc.get("units", {}) if isinstance(meta_doc, dict) else {}
    tmp = p.with_name(f".{p.name}.{os.getpid()}.partial")
    try:
        if h5py is None:
            with open(tmp, "wb") as fh:
                arrays: dict[str, Any] = {name: np.asarray(a) for name, a in columns.items()}
                arrays[_META_KEY] = np.array(meta_text)
                np.savez_compressed(fh, **arrays)
        else:
            with h5py.File(tmp, "w") as f:
                for name, arr in columns.items():
                    data = np.asarray(arr)
                    opts = {"compression": "gzip", "shuffle": True} if data.size else {}
                    ds = f.create_dataset(name, data=data, **opts)
                    ds.attrs["unit"] = str(units.get(name, ""))
                for key, value in meta_doc.items():
                    if isinstance(value, bool | int | float | str):
                        f.attrs[key] = value
                f.attrs[_META_KEY] = meta_text
        os.replace(tmp, p)
    except OSError as exc:
        raise RecordError(f"{p}: cannot write: {exc}") from None
    finally:
        tmp.unlink(missing_ok=True)
    return p


def _ordered(columns: dict[str, np.ndarray], meta: Mapping[str, Any]) -> dict[str, np.ndarray]:
    order = [c for c in meta.get("columns", COLUMNS) if c in columns]
    return {name: columns[name] for name in [*order, *sorted(set(columns) - set(order))]}


def load_record(path: str | os.PathLike[str]) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(columns, metadata) of a record written by :func:`record` or ``rtctl sim --save``."""
    p = Path(path)
    fmt = record_format(p)
    if not p.is_file():
        raise RecordError(f"{p}: no such file")
    columns: dict[str, np.ndarray] = {}
    meta_text: str | None = None
    try:
        if fmt == "npz":
            with np.load(p, allow_pickle=False) as z:
                for key in z.files:
                    if key == _META_KEY:
                        meta_text = str(z[key])
                    else:
                        columns[key] = z[key]
        else:
            h5py = require_optional("h5py", "hdf5", f"reading {p}")
            with h5py.File(p, "r") as f:
                for key in f:
                    if isinstance(f[key], h5py.Dataset):
                        columns[key] = f[key][()]
                raw = f.attrs.get(_META_KEY)
                if raw is not None:
                    meta_text = raw.decode() if isinstance(raw, bytes) else str(raw)
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise RecordError(f"{p}: not a readable {fmt} record: {exc}") from None
    try:
        meta = json.loads(meta_text) if meta_text else {}
    except json.JSONDecodeError as exc:
        raise RecordError(f"{p}: its {_META_KEY} is not JSON: {exc}") from None
    if not isinstance(meta, dict):
        raise RecordError(f"{p}: its {_META_KEY} is not a JSON object")
    return _ordered(columns, meta), meta


def _no_data_hint(endpoint: str) -> str:
    if endpoint.startswith("ipc://") and not Path(endpoint[len("ipc://") :]).exists():
        return f"there is no socket at {endpoint[len('ipc://') :]}: is the daemon running?"
    return "is the daemon running and publishing on this endpoint?"


def record(
    endpoint: str,
    seconds: float,
    path: str | os.PathLike[str],
    topic: str = "samples",
    metadata: Mapping[str, Any] | None = None,
    *,
    context: zmq.Context[Any] | None = None,
) -> RecordSummary:
    """Subscribe to ``topic`` (samples or decimated) for ``seconds`` and write every row.

    The format, directory and optional package are checked before subscribing, so a bad
    ``path`` fails at once rather than after the recording. Ctrl-C ends the recording
    early; what came so far is still written (``interrupted`` says so). Refuses to write
    an empty record: nothing received means no daemon, or the wrong endpoint.
    """
    p = Path(path)
    if record_format(p) == "hdf5":
        require_optional("h5py", "hdf5", f"writing {p}")
    _check_writable(p)
    if topic not in BATCH_TOPICS:
        raise RecordError(f"cannot record topic {topic!r}: allowed {', '.join(BATCH_TOPICS)}")
    if not (isinstance(seconds, int | float) and math.isfinite(seconds) and seconds > 0):
        raise RecordError(f"recording duration {seconds!r} s: expected a number > 0")
    chunks: dict[str, list[np.ndarray]] = {name: [] for name in COLUMNS}
    events: list[dict[str, Any]] = []
    status: dict[str, Any] | None = None
    batches = 0
    interrupted = False
    start_unix = time.time()
    t0 = time.monotonic()
    with Subscriber(endpoint, (topic, "stats", "event"), context=context) as sub:
        try:
            while (remaining := t0 + seconds - time.monotonic()) > 0:
                msg = sub.recv(remaining)
                if msg is None:
                    continue
                name, body = msg
                if isinstance(body, TelemetryBatch):
                    batches += 1
                    for col in COLUMNS:
                        chunks[col].append(body.columns[col])
                elif name == "stats":
                    status = status_of(body)
                else:
                    events.append(body)
        except KeyboardInterrupt:
            interrupted = True
        duration = time.monotonic() - t0
        gaps, missed = sub.gaps_in(topic), sub.missed_rows_in(topic)
    if batches == 0:
        raise RecordError(
            f"no {topic!r} telemetry from {endpoint} in {duration:.3g} s: {_no_data_hint(endpoint)}"
        )
    columns = {name: np.concatenate(parts) for name, parts in chunks.items()}
    rows = int(columns["seq"].size)
    t = columns["t_s"]
    span = float(t[-1] - t[0]) if rows else 0.0
    user = dict(metadata or {})
    meta: dict[str, Any] = {
        **user,
        "format": RECORD_FORMAT,
        "format_version": 1,
        "protocol": PROTOCOL_VERSION,
        "rtctl_version": _version(),
        "endpoint": endpoint,
        "topic": topic,
        "start_time_utc": datetime.fromtimestamp(start_unix, UTC).isoformat(),
        "start_time_unix": start_unix,
        "duration_s": duration,
        "span_s": span,
        "rows": rows,
        "batches": batches,
        "gaps": gaps,
        "missed_rows": missed,
        "first_seq": int(columns["seq"][0]),
        "last_seq": int(columns["seq"][-1]),
        "interrupted": interrupted,
        "columns": list(COLUMNS),
        "units": dict(UNITS),
        "config": user.get("config"),
        "trajectory": user.get("trajectory") or (status or {}).get("trajectory"),
        "status": status,
        "events": events,
    }
    write_record(p, columns, meta)
    return RecordSummary(p, topic, rows, batches, gaps, missed, duration, span, interrupted)


def _version() -> str:
    from rtctl import __version__

    return __version__
