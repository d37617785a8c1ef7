"""The command channel's semantics: one request in, one reply out (docs/protocol.md).

Pure request handling against an Engine, with no socket in sight, so every rule (version,
size, validation, error codes, "reply once the loop took it") is testable on its own.
Validation happens completely before anything is published: a bad command never
disturbs the loop.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

import msgpack

from rtctl import __version__
from rtctl.config import ControllerConfig
from rtctl.engine import Engine
from rtctl.errors import CommandError, ConfigError
from rtctl.reference import Trajectory, VoltageWave
from rtctl.schema import build, to_dict

__all__ = ["PROTOCOL_VERSION", "CommandHandler", "error_reply"]

PROTOCOL_VERSION = 1
_APPLY_TIMEOUT_S = 1.0
_log = logging.getLogger("rtctl.commands")


def error_reply(req_id: Any, code: str, message: str, field: str | None = None) -> bytes:
    body = {
        "v": PROTOCOL_VERSION,
        "id": req_id,
        "ok": False,
        "error": {"code": code, "field": field, "message": message},
    }
    return pack(body)


def pack(obj: Any) -> bytes:
    """msgpack with binary types (telemetry columns stay bytes on the wire)."""
    out: bytes = msgpack.packb(obj, use_bin_type=True)
    return out


class CommandHandler:
    """Turns request bytes into reply bytes for one engine; thread-compatible (one server
    thread calls it)."""

    def __init__(self, engine: Engine, max_message_bytes: int) -> None:
        self.engine = engine
        self.max_message_bytes = max_message_bytes
        self._commands: dict[str, Callable[[dict[str, Any]], tuple[int | None, dict[str, Any]]]]
        self._commands = {
            "ping": self._ping,
            "status": self._status,
            "set_trajectory": self._set_trajectory,
            "set_gains": self._set_gains,
            "set_voltage": self._set_voltage,
            "set_mode": self._set_mode,
            "arm": lambda a: self._apply(self.engine.set_armed(True)),
            "disarm": lambda a: self._apply(self.engine.set_armed(False)),
            "clear_trip": lambda a: self._apply(self.engine.clear_trip()),
            "reset_stats": lambda a: self._apply(self.engine.reset_stats()),
            "safe_off": self._safe_off,
            "config": self._config,
        }

    def handle(self, data: bytes) -> bytes:
        """Reply to one request; never raises."""
        req_id: Any = None
        try:
            if len(data) > self.max_message_bytes:
                raise CommandError(
                    "too_large", f"{len(data)} bytes: allowed up to {self.max_message_bytes}"
                )
            req = _decode(data)
            req_id = req.get("id")
            if req.get("v") != PROTOCOL_VERSION:
                raise CommandError("bad_version", f"v={req.get('v')!r}: allowed 1", "v")
            cmd, args = req.get("cmd"), req.get("args", {})
            if not isinstance(cmd, str):
                raise CommandError("bad_message", "cmd must be a string", "cmd")
            if not isinstance(args, dict):
                raise CommandError("bad_message", "args must be a map", "args")
            if cmd not in self._commands:
                raise CommandError(
                    "unknown_command",
                    f"{cmd!r}; allowed: {', '.join(sorted(self._commands))}",
                    "cmd",
                )
            tick, result = self._commands[cmd](args)
        except CommandError as exc:
            return error_reply(req_id, exc.code, exc.message, exc.field)
        except ConfigError as exc:
            return error_reply(req_id, "bad_field", exc.reason, exc.field)
        except Exception as exc:  # the server must answer, and the loop is not affected
            _log.exception("command failed")
            return error_reply(req_id, "internal", f"{type(exc).__name__}: {exc}")
        body = {"v": PROTOCOL_VERSION, "id": req_id, "ok": True, "tick": tick, "result": result}
        return pack(body)

    # -- commands -----------------------------------------------------------------------
    def _apply(self, seq: int, result: dict[str, Any] | None = None) -> tuple[int, dict[str, Any]]:
        tick = self.engine.applied_tick(seq, _APPLY_TIMEOUT_S)
        if tick is None:
            raise CommandError("not_applied", "the loop did not take the change within 1 s")
        return tick, result or {}

    def _ping(self, args: dict[str, Any]) -> tuple[None, dict[str, Any]]:
        _no_args(args)
        return None, {"pong": True, "protocol": PROTOCOL_VERSION, "version": __version__}

    def _status(self, args: dict[str, Any]) -> tuple[int, dict[str, Any]]:
        _no_args(args)
        return self.engine.status().tick, status_dict(self.engine)

    def _config(self, args: dict[str, Any]) -> tuple[int, dict[str, Any]]:
        """The configuration the loop runs with (gains as last set): what a client that
        drives the loop (rtctl identify --connect) must know of its limits and model."""
        _no_args(args)
        return self.engine.status().tick, {"config": to_dict(self.engine.cfg)}

    def _set_trajectory(self, args: dict[str, Any]) -> tuple[int, dict[str, Any]]:
        args = dict(args)
        blend = args.pop("blend_s", None)
        if blend is not None and (
            isinstance(blend, bool) or not isinstance(blend, int | float) or not 0 <= blend <= 60
        ):
            raise ConfigError("blend_s", f"expected a number in [0, 60] s, got {blend!r}")
        traj = build(Trajectory, args, "trajectory")
        seq = self.engine.publish(traj, None if blend is None else float(blend))
        return self._apply(seq, {"trajectory": to_dict(traj)})

    def _set_gains(self, args: dict[str, Any]) -> tuple[int, dict[str, Any]]:
        current = to_dict(self.engine.cfg.controller)
        gains = build(ControllerConfig, {**current, **args}, "controller")
        seq = self.engine.publish_gains(gains)
        return self._apply(seq, {"gains": to_dict(gains)})

    def _set_voltage(self, args: dict[str, Any]) -> tuple[int, dict[str, Any]]:
        wave = build(VoltageWave, args, "voltage")
        return self._apply(self.engine.publish_voltage(wave), {"voltage": to_dict(wave)})

    def _set_mode(self, args: dict[str, Any]) -> tuple[int, dict[str, Any]]:
        if set(args) != {"mode"}:
            raise ConfigError("mode", "set_mode takes exactly one field, mode")
        mode = args["mode"]
        if not isinstance(mode, str):
            raise ConfigError("mode", f"expected a string, got {mode!r}")
        return self._apply(self.engine.set_mode(mode), {"mode": mode})

    def _safe_off(self, args: dict[str, Any]) -> tuple[int, dict[str, Any]]:
        _no_args(args)
        self.engine.set_mode("off")
        return self._apply(self.engine.set_armed(False))


def status_dict(engine: Engine) -> dict[str, Any]:
    """The status reply and the stats message: what the operator needs at a glance."""
    st = engine.status()
    setup = engine.setup
    return {
        "state": st.state,
        "mode": st.mode,
        "armed": st.armed,
        "tick": st.tick,
        "trip": {"reason": st.trip_reason, "tick": st.trip_tick},
        "param": {"seq": st.param_seq, "tick": st.param_tick},
        "stats": engine.stats().as_dict(),
        "trajectory": to_dict(engine.trajectory),
        "gains": to_dict(engine.cfg.controller),
        "realtime": [asdict(r) for r in setup.results] if setup else [],
        "driver": engine.driver.backend,
        "driver_health": engine.driver.health(),
    }


def _decode(data: bytes) -> dict[str, Any]:
    try:
        req = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several types for garbage
        raise CommandError("bad_message", f"not msgpack: {type(exc).__name__}") from None
    if not isinstance(req, dict):
        raise CommandError("bad_message", f"expected a map, got {type(req).__name__}")
    return req


def _no_args(args: dict[str, Any]) -> None:
    if args:
        raise ConfigError(sorted(args)[0], "this command takes no arguments")
