"""CLI commands that run or talk to the service: ``serve``, ``status``, ``set``, ``gains``,
``voltage``, ``mode``, ``arm``, ``disarm``, ``clear-trip``, ``reset-stats``, ``safe-off``."""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rtctl.cli.common import require_socket
from rtctl.client import Client
from rtctl.errors import ConfigError
from rtctl.kernels.layout import R_MAX_COMPONENTS, R_WAVE_MAX
from rtctl.protocol.codes import MODE_NAMES
from rtctl.protocol.endpoints import default_endpoint

if TYPE_CHECKING:
    from rtctl.config import RtctlConfig

__all__ = ["HANDLERS", "add_parsers", "merge_trajectory", "read_samples_file"]

# option -> (type, help). The ranges are rtctl.trajectory's and rtctl.config's, written
# out so that building the parser imports no numpy (tests/test_cli_polish.py compares them).
_TRAJ_KINDS = ("sine", "multisine", "waveform", "hold", "step")
_TRAJ_FIELDS: dict[str, tuple[type, str]] = {
    "amplitude_um": (float, "sine amplitude, [0, 500] um"),
    "freq_rad_s": (float, "sine frequency, (0, 100000] rad/s"),
    "phase_rad": (float, "sine phase, [-6.28319, 6.28319] rad"),
    "offset_um": (float, "hold value, step start, or the centre of the motion; [-500, 500] um"),
    "target_um": (float, "step end, [-500, 500] um"),
    "ramp_s": (float, "ramp-in (sine, multisine, waveform) or the step's time; (0, 3600] s"),
    "period_s": (float, "waveform period, (0, 3600] s"),
    "blend_s": (float, "blend from the trajectory in use over [0.002, 60] s (default: ramp_s)"),
}
_GAIN_FIELDS: dict[str, tuple[type, str]] = {
    "lambda_rad_s": (float, "sliding surface slope, (0, 100000] rad/s"),
    "switching_gain_mm_s2": (float, "K of eq. (31), (0, 1e+09] mm/s^2 (tip)"),
    "boundary_layer_mm_s": (float, "Phi, the saturation's width, (0, 1e+06] mm/s (tip)"),
    "observer_gain_rad_s": (float, "h of eq. (38), (0, 1e+06] rad/s"),
    "b_min_ratio": (float, "lower bound of the input gain b / the model's, (0, 1]"),
    "b_max_ratio": (float, "upper bound of the input gain b / the model's, [1, 100]"),
}
_VOLTAGE_KINDS = ("sine", "hold", "step")
_VOLTAGE_FIELDS: dict[str, tuple[type, str]] = {
    "amplitude_v": (float, "sine amplitude, [0, 10000] V"),
    "freq_rad_s": (float, "sine frequency, (0, 100000] rad/s"),
    "phase_rad": (float, "sine phase, [-6.28319, 6.28319] rad"),
    "offset_v": (float, "hold value / step start, [-10000, 10000] V"),
    "target_v": (float, "step end, [-10000, 10000] V"),
    "ramp_s": (float, "sine ramp-in / step transition, (0, 3600] s"),
}
_LIST_FIELDS = ("components", "samples_um")  # belong to one kind: dropped when it changes
_SET_RULE = """\
Fields left out keep their value in the trajectory in use (read from status first):
`rtctl set --amplitude-um 35` changes the amplitude only. Components and samples are
kept only while the kind stays multisine or waveform. With --defaults, fields left out
take the [trajectory] defaults instead, and a kind must be given (--kind,
--component or --samples-*)."""
_SIMPLE = {
    "arm": "allow the loop to drive the output",
    "disarm": "output the safe value (ramped)",
    "clear-trip": "leave the tripped state",
    "reset-stats": "zero the timing statistics",
}


def _client_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--endpoint", help="command endpoint (default: this machine's daemon)")
    p.add_argument("--timeout-s", type=float, default=3.0, help="wait per attempt (default 3)")
    p.add_argument(
        "--retries",
        type=int,
        default=1,
        help="re-send status after a timeout this often (changes are sent once; default 1)",
    )
    p.add_argument("--json", action="store_true", help="machine-readable output")


def _fields(p: argparse.ArgumentParser, fields: dict[str, tuple[type, str]]) -> None:
    for name, (typ, text) in fields.items():
        p.add_argument("--" + name.replace("_", "-"), dest=name, type=typ, help=text)


def _component(text: str) -> dict[str, float]:
    """One multisine term from ``AMPLITUDE_UM:FREQ_RAD_S[:PHASE_RAD]``."""
    parts = text.split(":")
    if len(parts) not in (2, 3):
        raise argparse.ArgumentTypeError(f"{text!r}: expected AMPLITUDE_UM:FREQ_RAD_S[:PHASE_RAD]")
    values: list[float] = []
    for part in parts:
        try:
            values.append(float(part))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: {part!r} is not a number") from None
    values += [0.0] * (3 - len(values))
    return dict(zip(("amplitude_um", "freq_rad_s", "phase_rad"), values, strict=True))


def add_parsers(sub: Any) -> None:
    """Register the service commands on the top-level subparsers."""
    s = sub.add_parser("serve", help="run the daemon (systemd's ExecStart)")
    s.add_argument("--config", type=Path, help="rtctl TOML config")
    s.add_argument("--driver", help="override [driver] backend")
    s.add_argument("--model", type=Path, help="controller model TOML (rtctl identify's)")
    s.add_argument(
        "--log-level",
        default="INFO",
        choices=("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"),
        help="logging threshold (default INFO)",
    )
    st = sub.add_parser("status", help="the daemon's state, trip and timing")
    _client_args(st)
    t = sub.add_parser(
        "set",
        help="set the position trajectory (blended in, no jump)",
        description="Set the position trajectory, blended in from the one in use.",
        epilog=_SET_RULE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _client_args(t)
    t.add_argument(
        "--kind",
        choices=_TRAJ_KINDS,
        help="default: the kind in use; multisine with --component, waveform with --samples-*",
    )
    _fields(t, _TRAJ_FIELDS)
    t.add_argument(
        "--component",
        dest="components",
        type=_component,
        action="append",
        metavar="AMPLITUDE_UM:FREQ_RAD_S[:PHASE_RAD]",
        help=f"multisine: one sine term (repeatable, 1 to {R_MAX_COMPONENTS}); amplitude "
        "[0, 500] um, frequency (0, 100000] rad/s, phase [-6.28319, 6.28319] rad (default 0)",
    )
    t.add_argument(
        "--defaults",
        action="store_true",
        help="fields left out take the [trajectory] defaults, not the trajectory in use",
    )
    t.add_argument(
        "--samples-um",
        type=_floats,
        help=f"waveform: one period, comma-separated, 4 to {R_WAVE_MAX} values in [-500, 500] um",
    )
    t.add_argument(
        "--samples-file", type=Path, help="waveform: one period, one value (um) per line"
    )
    g = sub.add_parser("gains", help="set controller gains (unset ones stay)")
    _client_args(g)
    _fields(g, _GAIN_FIELDS)
    v = sub.add_parser("voltage", help="set the open-loop voltage reference (mode open_loop)")
    _client_args(v)
    v.add_argument("--kind", choices=_VOLTAGE_KINDS, required=True, help="the wave to play")
    _fields(v, _VOLTAGE_FIELDS)
    m = sub.add_parser("mode", help=f"{', '.join(MODE_NAMES[:-1])} or {MODE_NAMES[-1]}")
    _client_args(m)
    m.add_argument("mode", choices=MODE_NAMES)
    for name, text in _SIMPLE.items():
        _client_args(sub.add_parser(name, help=text))
    so = sub.add_parser("safe-off", help="mode off and disarm (--direct: without the daemon)")
    _client_args(so)
    so.add_argument(
        "--direct",
        action="store_true",
        help="open the driver from --config and write its safe value",
    )
    so.add_argument("--config", type=Path, help="rtctl TOML config (with --direct)")


def _print(args: argparse.Namespace, result: dict[str, Any], tick: int | None) -> None:
    if args.json:
        print(json.dumps({"tick": tick, "result": result}, indent=2, default=str))
    elif result.get("unchanged"):
        print(f"ok: unchanged, already in use (tick {tick})")
    else:
        applied = f" (applied at tick {tick})" if tick is not None else ""
        print(f"ok{applied}")
    if result.get("warning"):  # the change was stored but cannot move the output now
        print(f"rtctl: warning: {result['warning']}", file=sys.stderr)


def _connect(args: argparse.Namespace) -> Client:
    """A client of ``--endpoint`` (default: this machine's daemon); ServiceUnavailableError
    at once, saying how to start the service, when its socket file does not exist."""
    endpoint = args.endpoint or default_endpoint("cmd")
    require_socket(endpoint)
    return Client(endpoint, args.timeout_s, retries=max(0, args.retries))


def _call(args: argparse.Namespace, cmd: str, **fields: Any) -> int:
    with _connect(args) as client:
        result = client.call(cmd, **fields)
        if cmd == "status" and not args.json:
            print(_format_status(result))
        else:
            _print(args, result, client.last_tick)
    return 0


def merge_trajectory(in_use: dict[str, Any], given: dict[str, Any]) -> dict[str, Any]:
    """The set_trajectory request: ``given`` over the trajectory in use, so that a field
    left out keeps its value (not the [trajectory] default). ``components`` and
    ``samples_um`` are kept only while the kind stays; empty lists are not sent."""
    kind = given.get("kind", in_use.get("kind"))
    same_kind = kind == in_use.get("kind")
    merged = {k: v for k, v in in_use.items() if k not in _LIST_FIELDS or same_kind}
    merged.update(given)
    return {k: v for k, v in merged.items() if not (k in _LIST_FIELDS and not v)}


def _cmd_set(args: argparse.Namespace) -> int:
    fields = _trajectory_args(args)  # checked before any connection
    with _connect(args) as client:
        if not args.defaults:
            in_use = client.call("status").get("trajectory")
            if isinstance(in_use, dict):  # every daemon reports it; merge only if it did
                fields = merge_trajectory(in_use, fields)
        _print(args, client.call("set_trajectory", **fields), client.last_tick)
    return 0


def _given(args: argparse.Namespace, fields: dict[str, Any]) -> dict[str, Any]:
    return {k: getattr(args, k) for k in fields if getattr(args, k) is not None}


def _floats(text: str) -> list[float]:
    try:
        return [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a list of numbers: {text!r}") from None


def read_samples_file(path: Path) -> list[float]:
    """One waveform period from a text file: numbers separated by newlines, commas or
    spaces, ``#`` comments. ConfigError naming the bad line, or the count when there are
    more than R_WAVE_MAX samples (counted without parsing: a huge file fails at once)."""
    try:
        size = path.stat().st_size
        if size > _MAX_SAMPLES_FILE_BYTES:
            raise ConfigError(
                "--samples-file",
                f"{path}: {size} bytes: a waveform of at most {R_WAVE_MAX} samples is far smaller",
            )
        text = path.read_text()
    except OSError as exc:
        raise ConfigError("--samples-file", f"{path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ConfigError("--samples-file", f"{path}: not a text file") from None
    samples: list[float] = []
    count = 0
    for number, line in enumerate(text.splitlines(), 1):
        tokens = line.split("#", 1)[0].replace(",", " ").split()
        count += len(tokens)
        if count > R_WAVE_MAX:
            continue  # only counted from here on
        for token in tokens:
            samples.append(_sample(path, number, token))
    if count > R_WAVE_MAX:
        raise ConfigError(
            "--samples-file", f"{path}: {count} samples: allowed at most {R_WAVE_MAX}"
        )
    return samples


_MAX_SAMPLES_FILE_BYTES = 16 << 20


def _sample(path: Path, line: int, token: str) -> float:
    try:
        value = float(token)
    except ValueError:
        raise ConfigError(
            "--samples-file", f"{path} line {line}: {token!r} is not a number"
        ) from None
    if not math.isfinite(value):
        raise ConfigError("--samples-file", f"{path} line {line}: {token!r} is not a finite number")
    return value


def _trajectory_args(args: argparse.Namespace) -> dict[str, Any]:
    """The set command's fields; an uploaded waveform from --samples-um or --samples-file,
    a multisine from --component."""
    fields = _given(args, {"kind": str, **_TRAJ_FIELDS})
    if args.components is not None:
        if len(args.components) > R_MAX_COMPONENTS:
            raise ConfigError(
                "--component",
                f"{len(args.components)} components: allowed 1 to {R_MAX_COMPONENTS}",
            )
        fields["components"] = args.components
        fields.setdefault("kind", "multisine")
    samples = args.samples_um
    if args.samples_file is not None:
        samples = read_samples_file(args.samples_file)
    if samples is not None:
        fields["samples_um"] = samples
        fields.setdefault("kind", "waveform")
    return fields


def _format_trip(trip: dict[str, Any]) -> str:
    """'position limit at tick 1234 (131.2 um, limit 130 um)', or 'none'."""
    if trip["reason"] == "none":
        return "none"
    text = f"{trip['reason']} at tick {trip['tick']}"
    if trip.get("value") is not None:
        unit = f" {trip['unit']}" if trip.get("unit") else ""
        text += f" ({trip['value']:.4g}{unit}, limit {trip['limit']:.4g}{unit})"
    return text


def _offset(t: dict[str, Any]) -> str:
    return f", offset {t['offset_um']:g} um" if t.get("offset_um") else ""


def _format_trajectory(t: dict[str, Any]) -> str:
    """The trajectory in use in the fields its kind plays (a waveform has no sine):
    'sine 20 um at 2500 rad/s', 'step 0 -> 10 um over 0.01 s', ..."""
    kind = t.get("kind")
    if kind == "sine":
        phase = f", phase {t['phase_rad']:g} rad" if t.get("phase_rad") else ""
        return f"sine {t['amplitude_um']:g} um at {t['freq_rad_s']:g} rad/s{phase}{_offset(t)}"
    if kind == "multisine":
        terms = [
            f"{c['amplitude_um']:g} um at {c['freq_rad_s']:g} rad/s"
            + (f" (phase {c['phase_rad']:g} rad)" if c.get("phase_rad") else "")
            for c in t.get("components", [])
        ]
        return "multisine " + " + ".join(terms) + _offset(t)
    if kind == "waveform":
        samples = t.get("samples_um", [])
        extent = f" ({min(samples):g} to {max(samples):g} um)" if samples else ""
        return (
            f"waveform of {len(samples)} samples{extent}, period "
            f"{t['period_s'] * 1e3:g} ms{_offset(t)}"
        )
    if kind == "hold":
        return f"hold at {t['offset_um']:g} um"
    if kind == "step":
        return f"step {t['offset_um']:g} -> {t['target_um']:g} um over {t['ramp_s']:g} s"
    return str(kind)


def _format_status(r: dict[str, Any]) -> str:
    s = r["stats"]
    trip = r["trip"]
    lines = [
        f"state {r['state']}, mode {r['mode']}, {'armed' if r['armed'] else 'disarmed'}, "
        f"driver {r['driver']}, tick {r['tick']}",
        "trip: " + _format_trip(trip),
        f"lateness p50 {s['late_p50_us']:.1f}  p99 {s['late_p99_us']:.1f}  max "
        f"{s['late_max_us']:.1f} us; compute p50 {s['compute_p50_us']:.2f} us",
        f"missed {s['missed']} ticks, skipped {s['skipped_slots']} slots, telemetry dropped "
        f"{s['telemetry_dropped']}",
        "trajectory " + _format_trajectory(r["trajectory"]),
        "realtime: "
        + ", ".join(f"{x['name']} {'ok' if x['ok'] else 'LACKING'}" for x in r["realtime"]),
    ]
    age_max = s.get("sample_age_max_us", math.nan)
    if isinstance(age_max, float) and math.isfinite(age_max):
        lines.append(
            f"sample to output: mean {s['sample_age_mean_us']:.1f} us, max {age_max:.1f} us"
        )
    health = r.get("driver_health") or {}
    if health:
        lines.append("driver: " + ", ".join(f"{k} {v:.4g}" for k, v in health.items()))
    return "\n".join(lines)


def _cmd_serve(args: argparse.Namespace) -> int:
    from rtctl.cli.common import apply_model_option
    from rtctl.config import load_config
    from rtctl.driver.registry import create_driver
    from rtctl.schema import replace
    from rtctl.service.daemon import Daemon

    logging.basicConfig(
        level=args.log_level, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s"
    )
    cfg = apply_model_option(load_config(args.config), args.model)
    if args.driver:
        cfg = replace(cfg, {"driver": {"backend": args.driver}})
    driver = create_driver(cfg)
    daemon = Daemon(cfg, driver)
    code = daemon.run()
    if daemon.abandon_margin_check():
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def _cmd_safe_off(args: argparse.Namespace) -> int:
    if not args.direct:
        return _call(args, "safe_off")
    from rtctl.config import load_config
    from rtctl.driver.registry import create_driver

    cfg: RtctlConfig = load_config(args.config)
    driver = create_driver(cfg)
    try:
        driver.open_output()  # the output only: a dead sensor must not stop this
        driver.safe()
        info = driver.describe()
    finally:
        driver.close()
    print(f"{info.backend}: output at its safe value {info.safe_voltage_v:g} V")
    return 0


HANDLERS = {
    "serve": _cmd_serve,
    "status": lambda a: _call(a, "status"),
    "set": _cmd_set,
    "gains": lambda a: _call(a, "set_gains", **_given(a, _GAIN_FIELDS)),
    "voltage": lambda a: _call(a, "set_voltage", **_given(a, {"kind": str, **_VOLTAGE_FIELDS})),
    "mode": lambda a: _call(a, "set_mode", mode=a.mode),
    "arm": lambda a: _call(a, "arm"),
    "disarm": lambda a: _call(a, "disarm"),
    "clear-trip": lambda a: _call(a, "clear_trip"),
    "reset-stats": lambda a: _call(a, "reset_stats"),
    "safe-off": _cmd_safe_off,
}
