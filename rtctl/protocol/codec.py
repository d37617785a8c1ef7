"""The one codec of both channels (docs/protocol.md): the msgpack settings, the version
check, and a builder for every message body, so the daemon and its clients cannot drift
apart.

- request: ``v, id, cmd, args`` (:func:`encode_request`);
- ok reply: ``v, id, ok=true, tick, result`` (:func:`encode_ok`);
- error reply: ``v, id, ok=false, error {code, field, message}`` (:func:`encode_error`);
- ``event``: ``v, kind, tick, detail`` (:func:`encode_event`, :func:`decode_event`);
- ``stats``: ``v``, the status reply's fields, ``telemetry`` (:func:`encode_stats`);
- ``samples``/``decimated``: ``v, seq0, n, columns`` (rtctl.protocol.telemetry).

Keys are in wire order. The batches are columns of numpy arrays, so they are built and
read in rtctl.protocol.telemetry; everything else is here. Pure Python and msgpack:
nothing here imports numpy, so a client that only sends commands stays light.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

import msgpack

from rtctl.errors import CommandError, TelemetryError
from rtctl.protocol.codes import PROTOCOL_VERSION

__all__ = [
    "PROTOCOL_VERSION",
    "REQUEST_KEYS",
    "Channel",
    "check_version",
    "decode_event",
    "decode_map",
    "encode_error",
    "encode_event",
    "encode_ok",
    "encode_request",
    "encode_stats",
    "int_field",
    "pack",
    "unpack",
]

REQUEST_KEYS = ("v", "id", "cmd", "args")
"""The keys a request may hold, in the order the client sends them."""

Channel = Literal["command", "telemetry"]


# --- msgpack settings -------------------------------------------------------------------


def pack(obj: Any) -> bytes:
    """msgpack with binary types: bytes stay msgpack bin (telemetry columns), str stays
    str, so a peer tells them apart."""
    out: bytes = msgpack.packb(obj, use_bin_type=True)
    return out


def unpack(data: bytes | bytearray | memoryview, **bounds: Any) -> Any:
    """The inverse of :func:`pack`: strings as str, map keys strings only. ``bounds``
    are further msgpack.unpackb options (the command decoder's hooks and maxima)."""
    return msgpack.unpackb(data, raw=False, strict_map_key=True, **bounds)


# --- the version ------------------------------------------------------------------------


def check_version(doc: Mapping[str, Any], channel: Channel, what: str = "") -> None:
    """Refuse a body whose ``v`` is not the integer PROTOCOL_VERSION (``True`` and ``1.0``
    compare equal to 1 and are refused too): CommandError ``bad_version`` on the command
    channel, TelemetryError (``what`` names the message) on telemetry."""
    v = doc.get("v")
    if type(v) is int and v == PROTOCOL_VERSION:
        return
    if channel == "command":
        raise CommandError("bad_version", f"v={v!r}: allowed the integer {PROTOCOL_VERSION}", "v")
    raise TelemetryError(
        f"{what}: protocol version v={v!r}, this client speaks v={PROTOCOL_VERSION}"
    )


# --- commands ---------------------------------------------------------------------------


def encode_request(req_id: int | None, cmd: str, args: Mapping[str, Any]) -> bytes:
    """A request (the daemon decodes it with rtctl.service.commands.decode_request)."""
    return pack(dict(zip(REQUEST_KEYS, (PROTOCOL_VERSION, req_id, cmd, dict(args)), strict=True)))


def encode_ok(req_id: Any, tick: int | None, result: Mapping[str, Any]) -> bytes:
    """An ok reply: ``tick`` is the tick the change took effect at (None for a read)."""
    return pack({"v": PROTOCOL_VERSION, "id": req_id, "ok": True, "tick": tick, "result": result})


def encode_error(req_id: Any, code: str, message: str, field: str | None = None) -> bytes:
    """An error reply (codes in docs/protocol.md, "Error codes")."""
    error = {"code": code, "field": field, "message": message}
    return pack({"v": PROTOCOL_VERSION, "id": req_id, "ok": False, "error": error})


# --- telemetry --------------------------------------------------------------------------


def encode_event(kind: str, tick: int, detail: Mapping[str, Any] | None = None) -> bytes:
    """An ``event`` body."""
    return pack(
        {"v": PROTOCOL_VERSION, "kind": kind, "tick": int(tick), "detail": dict(detail or {})}
    )


def encode_stats(status: Mapping[str, Any], telemetry: Mapping[str, Any]) -> bytes:
    """A ``stats`` body: the status reply's fields at the top level (``stats`` among
    them), and the publisher's own counters as ``telemetry``."""
    return pack({"v": PROTOCOL_VERSION, **status, "telemetry": dict(telemetry)})


def decode_map(body: bytes | bytearray | memoryview, what: str) -> dict[str, Any]:
    """A telemetry body as its map, of this protocol version; TelemetryError saying what
    is wrong (``what`` names the message) otherwise."""
    if not isinstance(body, bytes | bytearray | memoryview):
        raise TelemetryError(f"{what}: expected bytes, got {type(body).__name__}")
    try:
        doc = unpack(body)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise TelemetryError(f"{what}: not a msgpack body ({type(exc).__name__}: {exc})") from None
    if not isinstance(doc, dict):
        raise TelemetryError(f"{what}: expected a msgpack map, got {type(doc).__name__}")
    check_version(doc, "telemetry", what)
    return doc


def int_field(doc: Mapping[str, Any], key: str, what: str, minimum: int | None = None) -> int:
    """``doc[key]``, which must be an integer (not a bool) of at least ``minimum``."""
    value = doc.get(key)
    if type(value) is not int:
        raise TelemetryError(f"{what}: {key!r} must be an integer, got {value!r}")
    if minimum is not None and value < minimum:
        raise TelemetryError(f"{what}: {key!r} must be >= {minimum}, got {value}")
    return value


def decode_event(body: bytes, what: str = "telemetry 'event' message") -> dict[str, Any]:
    """An ``event`` body, validated: a string ``kind``, an integer ``tick`` and a map
    ``detail`` (an empty one when left out)."""
    doc = decode_map(body, what)
    if not isinstance(doc.get("kind"), str):
        raise TelemetryError(f"{what}: 'kind' must be a string, got {doc.get('kind')!r}")
    int_field(doc, "tick", what)
    if not isinstance(doc.setdefault("detail", {}), dict):
        raise TelemetryError(f"{what}: 'detail' must be a map")
    return doc
