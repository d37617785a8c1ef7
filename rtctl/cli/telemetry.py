"""The telemetry commands of ``rtctl``: ``monitor``, ``record`` and ``plot``.

rtctl.cli registers them with :func:`add_parsers`; each parser carries its handler as
``args.handler`` (also in :data:`HANDLERS`). Handlers return the exit code and raise
RtctlError for what the user can fix, which rtctl.cli turns into a message and status 2.

The telemetry endpoint is ``--telemetry``, else $RTCTL_TELEMETRY, else the daemon's
default (``ipc://<runtime dir>/telemetry.sock``), resolved when the command runs.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rtctl.protocol.endpoints import TELEMETRY_ENV

__all__ = ["HANDLERS", "MONITOR_WAIT_S", "add_parsers", "cmd_monitor", "cmd_plot", "cmd_record"]

# The daemon sends stats 4 times a second by default: 5 s of silence is no daemon.
MONITOR_WAIT_S = 5.0


def _positive_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text} s: expected a number of seconds > 0")
    return value


def _endpoint_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--telemetry",
        metavar="ENDPOINT",
        help=f"the daemon's telemetry endpoint (default: ${TELEMETRY_ENV}, else "
        "ipc://<runtime dir>/telemetry.sock)",
    )


def add_parsers(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``monitor``, ``record`` and ``plot`` to rtctl's subcommands."""
    m = subparsers.add_parser("monitor", help="live view of the daemon's loop and tracking")
    _endpoint_option(m)
    m.add_argument(
        "--seconds", type=_positive_seconds, help="stop after this long (default: Ctrl-C)"
    )
    m.add_argument(
        "--wait-s",
        type=_positive_seconds,
        default=MONITOR_WAIT_S,
        help=f"give up (exit 4) when no telemetry came within this long (default "
        f"{MONITOR_WAIT_S:g})",
    )
    m.set_defaults(handler=cmd_monitor)

    r = subparsers.add_parser("record", help="record the daemon's telemetry to .npz or .h5")
    _endpoint_option(r)
    r.add_argument("--seconds", type=_positive_seconds, required=True, help="how long to record")
    r.add_argument(
        "--out", type=Path, required=True, metavar="FILE", help="FILE.npz, FILE.h5 or FILE.hdf5"
    )
    r.add_argument(
        "--topic",
        choices=("samples", "decimated"),
        default="samples",
        help="every tick (samples, default) or every decimation-th (decimated)",
    )
    r.add_argument("--config", type=Path, help="the daemon's TOML config, stored in the record")
    r.set_defaults(handler=cmd_record)

    p = subparsers.add_parser("plot", help="plot a record like the paper's Figures 9-13")
    p.add_argument(
        "input", type=Path, metavar="IN_FILE", help="a record (.npz, .h5) or sim --save file"
    )
    p.add_argument("--out", type=Path, metavar="FIG.png", help="default: IN_FILE with .png")
    p.add_argument(
        "--amplitude-um", type=float, help="amplitude for the %% error (default: the record's)"
    )
    p.set_defaults(handler=cmd_plot)


# --- handlers ---------------------------------------------------------------------------


def cmd_monitor(args: argparse.Namespace) -> int:
    from rtctl.cli.common import require_socket
    from rtctl.cli.monitor import monitor
    from rtctl.protocol.telemetry import telemetry_endpoint

    endpoint = telemetry_endpoint(args.telemetry)
    require_socket(endpoint)
    return monitor(endpoint, args.seconds, wait_s=args.wait_s)


def cmd_record(args: argparse.Namespace) -> int:
    from rtctl.data.record import record
    from rtctl.protocol.telemetry import telemetry_endpoint

    metadata: dict[str, Any] = {"command": "rtctl record"}
    if args.config is not None:
        from rtctl.config import load_config
        from rtctl.schema import to_dict

        metadata["config"] = to_dict(load_config(args.config))
        metadata["config_file"] = str(args.config)
    endpoint = telemetry_endpoint(args.telemetry)
    s = record(endpoint, args.seconds, args.out, topic=args.topic, metadata=metadata)
    print(
        f"rtctl record: {s.rows} {s.topic} rows ({s.span_s:.3f} s of telemetry, {s.batches} "
        f"batches) from {endpoint} -> {s.path}; gaps {s.gaps} ({s.missed_rows} rows missing)"
        + ("; interrupted" if s.interrupted else "")
    )
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from rtctl.data.plot import plot_record

    out = args.out if args.out is not None else args.input.with_suffix(".png")
    path = plot_record(args.input, out, args.amplitude_um)
    print(f"rtctl plot: wrote {path}")
    return 0


HANDLERS: dict[str, Callable[[argparse.Namespace], int]] = {
    "monitor": cmd_monitor,
    "record": cmd_record,
    "plot": cmd_plot,
}
