"""The command channel's semantics: one request in, one reply out (docs/protocol.md).

Pure request handling against an Engine, with no socket in sight, so every rule (version,
size, validation, error codes, "reply once the loop took it") is testable on its own.
Validation happens completely before anything is published: a bad command never
disturbs the loop.

The cost of a refusal is bounded before anything is parsed: the byte length first, then a
msgpack decode whose every container, string and count is bounded by the protocol's own
shape (at most R_MAX_COMPONENTS sine components, R_WAVE_MAX waveform samples), so a
hostile request costs the command thread well under a millisecond, not seconds.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

from rtctl import __version__
from rtctl.config import ControllerConfig
from rtctl.engine.engine import MIN_BLEND_S, Engine, EngineStatus
from rtctl.errors import CommandError, ConfigError
from rtctl.kernels.layout import R_MAX_COMPONENTS, R_WAVE_MAX
from rtctl.physics.reference import Trajectory, VoltageWave
from rtctl.protocol.codec import REQUEST_KEYS, check_version, encode_error, encode_ok, unpack
from rtctl.protocol.codes import MODE_NAMES, PROTOCOL_VERSION, Mode
from rtctl.schema import build, describe, to_dict

__all__ = [
    "MAX_BLEND_S",
    "MAX_COMPONENTS",
    "MAX_WAVE_SAMPLES",
    "MIN_BLEND_S",
    "PROTOCOL_VERSION",
    "CommandHandler",
    "error_reply",
]

# MIN_BLEND_S (rtctl.engine.engine): the shortest blend that cannot jump the output
MAX_BLEND_S = 60.0
MAX_COMPONENTS = R_MAX_COMPONENTS  # sine components of a multisine
MAX_WAVE_SAMPLES = R_WAVE_MAX  # samples of an uploaded waveform period
_APPLY_TIMEOUT_S = 1.0
_log = logging.getLogger("rtctl.commands")

# The decoder's bounds, from the protocol's shape: the largest request is a trajectory.
_MAX_LIST_LEN = max(MAX_COMPONENTS, MAX_WAVE_SAMPLES)
_MAX_LISTS = 2  # components and samples_um
_MAX_MAPS = 2 + MAX_COMPONENTS  # the request, its args, one per sine component
_MAX_MAP_LEN = max(
    len(REQUEST_KEYS),
    len(dataclasses.fields(Trajectory)) + 1,  # + blend_s
    len(dataclasses.fields(VoltageWave)),
    len(dataclasses.fields(ControllerConfig)),
)
_MAX_STR_LEN = 256  # bytes: command, field, kind and mode names are far shorter
# What a request's fields are called in errors (as build() names them).
_ARGS_PREFIX = {"set_trajectory": "trajectory", "set_voltage": "voltage", "set_gains": "controller"}
_COUNT_LIMITS = {
    "trajectory.components": (MAX_COMPONENTS, "components"),
    "trajectory.samples_um": (MAX_WAVE_SAMPLES, "samples"),
}

Result = tuple[int | None, dict[str, Any]]


error_reply = encode_error  # the name this module exported before rtctl.protocol.codec
_OFF, _OPEN, _CLOSED = (m.wire for m in (Mode.OFF, Mode.OPEN_LOOP, Mode.CLOSED_LOOP))


class CommandHandler:
    """Turns request bytes into reply bytes for one engine; thread-compatible (one server
    thread calls it)."""

    def __init__(self, engine: Engine, max_message_bytes: int) -> None:
        self.engine = engine
        self.max_message_bytes = max_message_bytes
        self._commands: dict[str, Callable[[dict[str, Any]], Result]] = {
            "ping": self._ping,
            "status": self._status,
            "config": self._config,
            "set_trajectory": self._set_trajectory,
            "set_gains": self._set_gains,
            "set_voltage": self._set_voltage,
            "set_mode": self._set_mode,
            "arm": self._arm,
            "disarm": self._disarm,
            "clear_trip": self._clear_trip,
            "reset_stats": self._reset_stats,
            "safe_off": self._safe_off,
        }

    def handle(self, data: bytes | memoryview) -> bytes:
        """Reply to one request; never raises."""
        req_id: Any = None
        try:
            if len(data) > self.max_message_bytes:  # any size: refused on its length alone
                raise CommandError(
                    "too_large", f"{len(data)} bytes: allowed up to {self.max_message_bytes}"
                )
            req = decode_request(data)
            req_id, cmd, args = _envelope(req)
            if cmd not in self._commands:
                raise CommandError(
                    "unknown_command",
                    f"{cmd!r}; allowed: {', '.join(sorted(self._commands))}",
                    "cmd",
                )
            tick, result = self._commands[cmd](args)
        except CommandError as exc:
            return encode_error(req_id, exc.code, exc.message, exc.field)
        except ConfigError as exc:
            return encode_error(req_id, "bad_field", exc.reason, exc.field)
        except Exception as exc:  # the server must answer, and the loop is not affected
            _log.exception("command failed")
            return encode_error(req_id, "internal", f"{type(exc).__name__}: {exc}")
        return encode_ok(req_id, tick, result)

    # -- commands that read -------------------------------------------------------------
    def _ping(self, args: dict[str, Any]) -> Result:
        _no_args("ping", args)
        return None, {"pong": True, "protocol": PROTOCOL_VERSION, "version": __version__}

    def _status(self, args: dict[str, Any]) -> Result:
        _no_args("status", args)
        return self.engine.status().tick, status_dict(self.engine)

    def _config(self, args: dict[str, Any]) -> Result:
        """The configuration the loop runs with (gains as last set): what a client that
        drives the loop (rtctl identify --connect) must know of its limits and model."""
        _no_args("config", args)
        return self.engine.status().tick, {"config": to_dict(self.engine.cfg)}

    # -- commands that change the loop --------------------------------------------------
    def _apply(self, seq: int) -> int:
        tick = self.engine.applied_tick(seq, _APPLY_TIMEOUT_S)
        if tick is None:
            raise CommandError("not_applied", "the loop did not take the change within 1 s")
        return tick

    def _set_trajectory(self, args: dict[str, Any]) -> Result:
        _check_counts(args)
        fields = dict(args)
        blend = fields.pop("blend_s", None)
        _require_kind(Trajectory, fields, "trajectory")
        if blend is not None:
            blend = _check_blend(blend)
        traj = build(Trajectory, fields, "trajectory")
        if traj == self.engine.trajectory:  # the one in use: republishing would restart it
            result = {"trajectory": to_dict(traj), "unchanged": True}
            return self.engine.status().tick, {**result, **self._loop(_CLOSED, _TRAJ)}
        tick = self._apply(self.engine.publish(traj, blend))  # default max(ramp_s, MIN_BLEND_S)
        return tick, {"trajectory": to_dict(traj), **self._loop(_CLOSED, _TRAJ)}

    def _set_gains(self, args: dict[str, Any]) -> Result:
        current = to_dict(self.engine.cfg.controller)
        gains = build(ControllerConfig, {**current, **args}, "controller")
        tick = self._apply(self.engine.publish_gains(gains))
        return tick, {"gains": to_dict(gains), **self._loop(_CLOSED, "the gains are stored")}

    def _set_voltage(self, args: dict[str, Any]) -> Result:
        _require_kind(VoltageWave, args, "voltage")
        wave = build(VoltageWave, args, "voltage")
        tick = self._apply(
            self.engine.publish_voltage(wave)
        )  # blended over max(ramp_s, MIN_BLEND_S)
        return tick, {"voltage": to_dict(wave), **self._loop(_OPEN, "the voltage is stored")}

    def _set_mode(self, args: dict[str, Any]) -> Result:
        unknown = sorted(set(args) - {"mode"})
        if unknown:
            raise ConfigError(unknown[0], "unknown field: set_mode takes one field, mode")
        if "mode" not in args:
            raise ConfigError("mode", f"required: one of {', '.join(map(repr, MODE_NAMES))}")
        mode = args["mode"]
        if not isinstance(mode, str):
            raise ConfigError("mode", f"expected a string, got {mode!r}")
        tick = self._apply(self.engine.set_mode(mode))
        acts_in = None if mode == _OFF else mode
        return tick, {"mode": mode, **self._loop(acts_in, f"mode {mode} is set")}

    def _arm(self, args: dict[str, Any]) -> Result:
        _no_args("arm", args)
        return self._apply(self.engine.set_armed(True)), self._loop("any", "armed")

    def _disarm(self, args: dict[str, Any]) -> Result:
        _no_args("disarm", args)
        return self._apply(self.engine.set_armed(False)), self._loop(None, "disarmed")

    def _clear_trip(self, args: dict[str, Any]) -> Result:
        _no_args("clear_trip", args)
        return self._apply(self.engine.clear_trip()), self._loop("any", "the trip was cleared")

    def _reset_stats(self, args: dict[str, Any]) -> Result:
        _no_args("reset_stats", args)
        return self._apply(self.engine.reset_stats()), self._loop(None, "")

    def _safe_off(self, args: dict[str, Any]) -> Result:
        _no_args("safe_off", args)
        self.engine.set_mode(_OFF)
        return self._apply(self.engine.set_armed(False)), self._loop(None, "")

    def _loop(self, acts_in: str | None, what: str) -> dict[str, Any]:
        """``loop`` (the loop's state once the change was taken) and, when the change
        cannot move the output, ``warning``. ``acts_in`` is the mode the change acts in
        ("any": any mode but off; None: a change meant to stop the output, never warned)."""
        st = self.engine.status()
        follows = _drives(st) and acts_in in ("any", None, st.mode)
        trip = {"reason": st.trip_reason, "tick": st.trip_tick}
        loop = {**_state(st), "trip": trip, "output_follows": follows}
        out: dict[str, Any] = {"loop": loop}
        if acts_in is not None and not follows:
            out["warning"] = _warning(st, acts_in, what)
        return out


_TRAJ = "the trajectory is stored"


def _drives(st: EngineStatus) -> bool:
    """The loop drives the output from a reference (not held at its safe value)."""
    return st.state == "running" and st.trip_reason == "none" and st.armed and st.mode != _OFF


def _warning(st: EngineStatus, acts_in: str, what: str) -> str:
    """One line: why the change does not reach the output, and what would make it."""
    if st.state == "tripped" or st.trip_reason != "none":
        cause = f"loop tripped ({st.trip_reason} at tick {st.trip_tick})"
        return f"{cause}: {what}, but the output stays at its safe value until clear_trip"
    if st.state != "running":
        return f"loop {st.state}: {what}, but the loop does not drive the output"
    if not st.armed:
        return f"loop disarmed: {what}, but the output stays at its safe value until arm"
    if st.mode == _OFF:
        return f"mode {_OFF}: {what}, but the output stays at its safe value until set_mode"
    return (
        f"mode {st.mode}: {what}, but the output follows it only in {acts_in} (set_mode {acts_in})"
    )


class _LastConverted:
    """``convert(obj)`` of the last object given, while that same object is given again.

    For the frozen records the status reply and the stats message (4 a second, from the
    publisher) carry: the trajectory, the gains and the real-time set-up change only
    when replaced by another object. What it returns is shared: packed, never changed.
    Thread-safe: the (object, value) pair is one attribute, read and replaced whole."""

    def __init__(self, convert: Callable[[Any], Any]) -> None:
        self._convert = convert
        self._last: tuple[Any, Any] = (None, None)

    def __call__(self, obj: Any) -> Any:
        last = self._last
        if last[0] is obj and obj is not None:
            return last[1]
        value = self._convert(obj)
        self._last = (obj, value)
        return value


_trajectory_dict = _LastConverted(to_dict)
_gains_dict = _LastConverted(to_dict)
_realtime_list = _LastConverted(lambda results: [asdict(r) for r in results])


def status_dict(engine: Engine) -> dict[str, Any]:
    """The status reply and the stats message: what the operator needs at a glance."""
    st = engine.status()
    setup = engine.setup
    return {
        **_state(st),
        "tick": st.tick,
        "trip": _trip_dict(st),
        "param": {"seq": st.param_seq, "tick": st.param_tick},
        "stats": engine.stats().as_dict(),
        "trajectory": _trajectory_dict(engine.trajectory),
        "gains": _gains_dict(engine.cfg.controller),
        "realtime": _realtime_list(setup.results) if setup else [],
        "driver": engine.driver.backend,
        "driver_health": engine.driver.health(),
    }


def _state(st: EngineStatus) -> dict[str, Any]:
    """What the loop is doing: the first fields of the status reply and of ``loop``."""
    return {"state": st.state, "mode": st.mode, "armed": st.armed}


def _trip_dict(st: EngineStatus) -> dict[str, Any]:
    """The trip, with the value that caused it and the limit it crossed (None untripped)."""
    tripped = st.trip_reason != "none"
    return {
        "reason": st.trip_reason,
        "tick": st.trip_tick,
        "value": st.trip_value if tripped else None,
        "limit": st.trip_limit if tripped else None,
        "unit": st.trip_unit if tripped else None,
    }


# -- request checks -----------------------------------------------------------------------
def _envelope(req: dict[str, Any]) -> tuple[int | None, str, dict[str, Any]]:
    """(id, cmd, args) of a decoded request, or CommandError."""
    raw_id = req.get("id")
    good_id = raw_id is None or (isinstance(raw_id, int) and not isinstance(raw_id, bool))
    req_id = raw_id if good_id else None
    check_version(req, "command")
    unknown = sorted(set(req) - set(REQUEST_KEYS))
    if unknown:
        raise CommandError(
            "bad_message", f"unknown key; allowed: {', '.join(REQUEST_KEYS)}", unknown[0]
        )
    if not good_id:
        raise CommandError("bad_message", f"id must be an integer or nil, got {raw_id!r}", "id")
    cmd, args = req.get("cmd"), req.get("args", {})
    if not isinstance(cmd, str):
        raise CommandError("bad_message", "cmd must be a string", "cmd")
    if not isinstance(args, dict):
        raise CommandError("bad_message", "args must be a map", "args")
    return req_id, cmd, args


def _no_args(cmd: str, args: dict[str, Any]) -> None:
    if args:
        raise ConfigError(sorted(args)[0], f"unknown field: {cmd} takes no arguments")


def _require_kind(cls: type, args: dict[str, Any], path: str) -> None:
    if "kind" not in args:
        allowed = next(a for name, a, _ in describe(cls) if name == "kind")
        raise ConfigError(f"{path}.kind", f"required: {allowed}")


def _check_counts(args: dict[str, Any]) -> None:
    """Lists over their documented count are refused before any element is looked at."""
    for field, (limit, noun) in _COUNT_LIMITS.items():
        value = args.get(field.split(".", 1)[1])
        if isinstance(value, list) and len(value) > limit:
            raise CommandError("too_large", f"{len(value)} {noun}: allowed at most {limit}", field)


def _check_blend(blend: Any) -> float:
    ok = not isinstance(blend, bool) and isinstance(blend, int | float)
    if not (ok and MIN_BLEND_S <= blend <= MAX_BLEND_S):  # NaN fails the comparison
        raise ConfigError(
            "blend_s",
            f"expected a number in [{MIN_BLEND_S:g}, {MAX_BLEND_S:g}] s, got {blend!r} "
            "(a shorter blend would make the output jump)",
        )
    return float(blend)


# -- bounded decoding ---------------------------------------------------------------------
class _Budget:
    """msgpack hooks that bound what one request may hold: the C decoder stops after the
    first container beyond the protocol's shape, whatever the message's size."""

    def __init__(self) -> None:
        self.maps = 0
        self.lists = 0

    def on_map(self, pairs: list[tuple[Any, Any]]) -> dict[str, Any]:
        self.maps += 1
        if self.maps > _MAX_MAPS:
            raise CommandError("too_large", _too_many("maps"))
        out: dict[str, Any] = {}
        for key, value in pairs:
            if not isinstance(key, str):
                raise CommandError("bad_message", f"map keys must be strings, got {key!r}")
            if key in out:
                raise CommandError("bad_message", f"duplicate map key {key!r}", key)
            out[key] = value
        return out

    def on_list(self, items: list[Any]) -> list[Any]:
        self.lists += 1
        if self.lists > _MAX_LISTS:
            raise CommandError("too_large", _too_many("lists"))
        return items


def _no_ext(code: int, data: bytes) -> Any:
    raise CommandError("bad_message", _BINARY)


_BINARY = "binary or extension data: the protocol carries text and numbers only"


def _too_many(what: str) -> str:
    if what == "maps":
        return (
            f"more than {_MAX_MAPS} maps in one request (the request, its args and up to "
            f"{MAX_COMPONENTS} sine components)"
        )
    return f"more than {_MAX_LISTS} lists in one request (components and samples_um)"


def decode_request(data: bytes | memoryview) -> dict[str, Any]:
    """The request map, decoded within the protocol's bounds; CommandError naming the
    field (when it can be located) for anything beyond them or malformed. ``data`` may be
    any buffer (a view of the socket's frame); it is at most max_message_bytes here."""
    data = bytes(data)
    budget = _Budget()
    try:
        req = unpack(
            data,
            object_pairs_hook=budget.on_map,
            list_hook=budget.on_list,
            ext_hook=_no_ext,
            max_str_len=_MAX_STR_LEN,
            max_bin_len=0,
            max_ext_len=0,
            max_array_len=_MAX_LIST_LEN,
            max_map_len=_MAX_MAP_LEN,
        )
    except Exception as exc:  # msgpack raises several types for garbage
        found = locate(data)
        if found is not None:
            raise found from None
        if isinstance(exc, CommandError):  # from a hook: its field is only the key
            raise
        if "exceeds max_" in str(exc):
            raise CommandError("too_large", str(exc)) from None
        raise CommandError("bad_message", f"not msgpack: {type(exc).__name__}") from None
    if not isinstance(req, dict):
        raise CommandError("bad_message", f"expected a map, got {type(req).__name__}")
    return req


# The walker: re-reads a refused message header by header (never materialising a list) to
# name the field that broke a bound, with the same bounds as the decoder.
_WALK_ITEMS = 4 * (_MAX_LISTS * _MAX_LIST_LEN + 2 * _MAX_MAPS * _MAX_MAP_LEN)
_WALK_DEPTH = 8  # a request nests 5 deep: request, args, components, a component, a value
_FIXED = {0xCA: 4, 0xCB: 8, 0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8, 0xD0: 1, 0xD1: 2, 0xD2: 4, 0xD3: 8}
_STR = {0xD9: 1, 0xDA: 2, 0xDB: 4}  # header byte: size of the length field
_BIN_EXT = {0xC4: 1, 0xC5: 2, 0xC6: 4, 0xC7: 1, 0xC8: 2, 0xC9: 4}
_FIXEXT = range(0xD4, 0xD9)
_LIST = {0xDC: 2, 0xDD: 4}
_MAP = {0xDE: 2, 0xDF: 4}


class _GiveUpError(Exception):
    pass


class _Walker:
    def __init__(self, data: bytes) -> None:
        self.data = data
        self.pos = 0
        self.items = 0
        self.maps = 0
        self.lists = 0
        self.cmd: str | None = None

    def refuse(self, path: list[str | int], code: str, message: str) -> CommandError:
        return CommandError(code, message, _field_name(path, self.cmd))

    def take(self, n: int) -> bytes:
        end = self.pos + n
        if end > len(self.data):
            raise _GiveUpError
        out = self.data[self.pos : end]
        self.pos = end
        return out

    def uint(self, n: int) -> int:
        return int.from_bytes(self.take(n), "big")

    def item(self, path: list[str | int], depth: int) -> str | None:
        """Skip one item; return it if it is a string (a map key), else None."""
        self.items += 1
        if self.items > _WALK_ITEMS or depth > _WALK_DEPTH:
            raise _GiveUpError
        b = self.take(1)[0]
        if b <= 0x7F or b >= 0xE0 or b in (0xC0, 0xC2, 0xC3):
            return None
        if b <= 0x8F or b in _MAP:
            self.read_map(path, b & 0x0F if b <= 0x8F else self.uint(_MAP[b]), depth)
            return None
        if b <= 0x9F or b in _LIST:
            self.read_list(path, b & 0x0F if b <= 0x9F else self.uint(_LIST[b]), depth)
            return None
        if b <= 0xBF or b in _STR:
            return self.read_str(path, b & 0x1F if b <= 0xBF else self.uint(_STR[b]))
        if b in _FIXED:
            self.take(_FIXED[b])
            return None
        if b in _BIN_EXT or b in _FIXEXT:
            raise self.refuse(path, "bad_message", _BINARY)
        raise _GiveUpError  # 0xC1: never used

    def read_str(self, path: list[str | int], n: int) -> str | None:
        if n > _MAX_STR_LEN:
            raise self.refuse(
                path, "too_large", f"a string of {n} bytes: allowed at most {_MAX_STR_LEN}"
            )
        try:
            return self.take(n).decode()
        except UnicodeDecodeError:
            raise _GiveUpError from None

    def read_list(self, path: list[str | int], n: int, depth: int) -> None:
        self.lists += 1
        field = _field_name(path, self.cmd)
        limit, noun = _COUNT_LIMITS.get(field or "", (_MAX_LIST_LEN, "elements"))
        if n > limit:
            raise self.refuse(path, "too_large", f"{n} {noun}: allowed at most {limit}")
        if self.lists > _MAX_LISTS:
            raise self.refuse(path, "too_large", _too_many("lists"))
        for i in range(n):
            self.item([*path, i], depth + 1)

    def read_map(self, path: list[str | int], n: int, depth: int) -> None:
        self.maps += 1
        if n > _MAX_MAP_LEN:
            raise self.refuse(
                path, "too_large", f"a map of {n} entries: allowed at most {_MAX_MAP_LEN}"
            )
        if self.maps > _MAX_MAPS:
            raise self.refuse(path, "too_large", _too_many("maps"))
        seen: set[str] = set()
        for _ in range(n):
            key = self.item(path, depth + 1)
            if key is None:
                raise self.refuse(path, "bad_message", "map keys must be strings")
            if key in seen:
                raise self.refuse([*path, key], "bad_message", f"duplicate map key {key!r}")
            seen.add(key)
            value = self.item([*path, key], depth + 1)
            if depth == 0 and key == "cmd":
                self.cmd = value


def locate(data: bytes) -> CommandError | None:
    """The refusal, naming its field, of the first place ``data`` breaks the decoder's
    bounds or holds a duplicate key; None if none is found within the walk's budget."""
    walker = _Walker(data)
    try:
        walker.item([], 0)
    except CommandError as exc:
        return exc
    except _GiveUpError:
        return None
    return None


def _field_name(path: list[str | int], cmd: str | None) -> str | None:
    """The dotted field a path inside the request names, as the validation errors name it
    (``trajectory.components[3].freq_rad_s``); the top-level keys by themselves."""
    if not path:
        return None
    if path[0] != "args" or len(path) == 1:
        head, rest = path[0], path[1:]
        prefix = None
    else:
        head, rest = path[1], path[2:]
        prefix = None if head == "blend_s" else _ARGS_PREFIX.get(cmd or "")
    name = str(head) + "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in rest)
    return f"{prefix}.{name}" if prefix else name
