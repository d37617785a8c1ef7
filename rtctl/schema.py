"""Declarative, validated configuration records.

A record is a frozen dataclass whose fields are declared with :func:`num` (a bounded finite
number), :func:`choice` (one of a fixed set of strings) or a nested record. :func:`build`
turns a mapping (a parsed TOML table, CLI overrides) into a record and refuses anything
else with a :class:`~rtctl.errors.ConfigError` that names the dotted field and the allowed
range: unknown keys, wrong types, NaN or infinity, values outside their bounds.

Keeping the bounds next to the field means the documentation (``describe``), the error
messages and the check itself can never disagree.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from rtctl.errors import ConfigError

__all__ = [
    "Record",
    "build",
    "check_field",
    "choice",
    "count",
    "describe",
    "flag",
    "float_list",
    "int_list",
    "num",
    "replace",
    "sections",
    "text",
    "to_dict",
]

Record = Any  # a frozen dataclass instance declared with num()/choice()
T = TypeVar("T")

_META = "rtctl"


@dataclasses.dataclass(frozen=True)
class _NumSpec:
    unit: str
    doc: str
    lo: float | None
    hi: float | None
    lo_open: bool
    hi_open: bool
    integer: bool

    def allowed(self) -> str:
        lo = "-inf" if self.lo is None else f"{self.lo:g}"
        hi = "inf" if self.hi is None else f"{self.hi:g}"
        left = "(" if self.lo_open or self.lo is None else "["
        right = ")" if self.hi_open or self.hi is None else "]"
        kind = "an integer" if self.integer else "a finite number"
        unit = f" {self.unit}" if self.unit else ""
        return f"{kind} in {left}{lo}, {hi}{right}{unit}"

    def check(self, path: str, raw: Any) -> float | int:
        value: float | int = raw
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(path, f"expected {self.allowed()}, got {value!r}")
        if self.integer:
            if isinstance(value, float):
                if not value.is_integer():
                    raise ConfigError(path, f"expected {self.allowed()}, got {value!r}")
                value = int(value)
        else:
            value = float(value)
            if not math.isfinite(value):
                raise ConfigError(path, f"expected {self.allowed()}, got {value!r}")
        too_low = self.lo is not None and (value <= self.lo if self.lo_open else value < self.lo)
        too_high = self.hi is not None and (value >= self.hi if self.hi_open else value > self.hi)
        if too_low or too_high:
            raise ConfigError(path, f"{value!r} is out of range: expected {self.allowed()}")
        return value


@dataclasses.dataclass(frozen=True)
class _ChoiceSpec:
    options: tuple[str, ...]
    doc: str

    def allowed(self) -> str:
        return "one of " + ", ".join(repr(o) for o in self.options)

    def check(self, path: str, value: Any) -> str:
        if value not in self.options or not isinstance(value, str):
            raise ConfigError(path, f"expected {self.allowed()}, got {value!r}")
        return str(value)


@dataclasses.dataclass(frozen=True)
class _FlagSpec:
    doc: str

    def allowed(self) -> str:
        return "true or false"

    def check(self, path: str, value: Any) -> bool:
        if not isinstance(value, bool):
            raise ConfigError(path, f"expected {self.allowed()}, got {value!r}")
        return value


@dataclasses.dataclass(frozen=True)
class _IntListSpec:
    lo: int
    hi: int
    unique: bool
    doc: str

    def allowed(self) -> str:
        kind = "distinct integers" if self.unique else "integers"
        return f"a list of {kind} in [{self.lo}, {self.hi}]"

    def check(self, path: str, value: Any) -> tuple[int, ...]:
        ok = isinstance(value, list | tuple) and all(
            isinstance(v, int) and not isinstance(v, bool) and self.lo <= v <= self.hi
            for v in value
        )
        if not ok or (self.unique and len(set(value)) != len(value)):
            raise ConfigError(path, f"expected {self.allowed()}, got {value!r}")
        return tuple(value)


@dataclasses.dataclass(frozen=True)
class _TextSpec:
    max_len: int
    doc: str

    def allowed(self) -> str:
        return f"a string of at most {self.max_len} characters"

    def check(self, path: str, value: Any) -> str:
        if not isinstance(value, str) or len(value) > self.max_len:
            raise ConfigError(path, f"expected {self.allowed()}, got {value!r}")
        return value


def text(default: str, *, max_len: int = 4096, doc: str = "") -> Any:
    """A free string field (a path, an endpoint), bounded in length."""
    return dataclasses.field(default=default, metadata={_META: _TextSpec(max_len, doc)})


@dataclasses.dataclass(frozen=True)
class _SectionsSpec:
    """Every key of the table that is not another field: a named sub-table each, whose
    record type ``resolve(name, path)`` gives (raising ConfigError for an unknown name)."""

    resolve: Any  # Callable[[str, str], type]: the record type of section name (at path)
    known: Any  # Callable[[], list[tuple[str, type]]]: every section there can be
    what: str
    doc: str
    fields: str = ""  # the record's declared keys, for the error on a misspelt one

    def allowed(self) -> str:
        return f"[{{table}}.<{self.what}>] tables, each in its {self.what}'s own schema"

    def check(self, path: str, value: Mapping[str, Any]) -> tuple[tuple[str, Any], ...]:
        out = []
        for name, table in sorted(value.items()):
            where = f"{path}.{name}" if path else name
            if not isinstance(table, Mapping):  # a misspelt scalar key, not a sub-table
                raise ConfigError(where, f"unknown key; allowed: {self.fields}, or a table")
            out.append((name, build(self.resolve(name, path), table, where)))
        return tuple(out)


def sections(resolve: Any, known: Any, *, what: str, doc: str = "") -> Any:
    """A record's open part: the sub-tables its table has beyond its declared fields (a
    ``[driver.sim]`` beside ``[driver] backend``), each validated by the record type that
    ``resolve(name, path)`` returns (``known()`` lists them all, for :func:`describe`).
    The value is a tuple of (name, record) pairs, sorted by name (hashable and picklable
    like the rest of a record); empty by default."""
    spec = _SectionsSpec(resolve, known, what, doc)
    return dataclasses.field(default=(), metadata={_META: spec})


@dataclasses.dataclass(frozen=True)
class _FloatListSpec:
    lo: float
    hi: float
    min_len: int
    max_len: int
    unit: str
    doc: str
    empty_ok: bool  # the default is empty: an empty list means "none given"

    def allowed(self) -> str:
        unit = f" {self.unit}" if self.unit else ""
        empty = " (or empty: none given)" if self.empty_ok else ""
        return (
            f"a list of {self.min_len} to {self.max_len} finite numbers "
            f"in [{self.lo:g}, {self.hi:g}]{unit}{empty}"
        )

    def check(self, path: str, value: Any) -> tuple[float, ...]:
        # The reasons name the offending length or element rather than repeating a list
        # that may hold a thousand values.
        if not isinstance(value, list | tuple):
            raise ConfigError(path, f"expected {self.allowed()}, got {type(value).__name__}")
        if self.empty_ok and len(value) == 0:
            return ()
        if not self.min_len <= len(value) <= self.max_len:
            raise ConfigError(path, f"{len(value)} values: expected {self.allowed()}")
        out: list[float] = []
        for i, v in enumerate(value):
            ok = isinstance(v, int | float) and not isinstance(v, bool)
            if ok:
                x = float(v)
                ok = math.isfinite(x) and self.lo <= x <= self.hi
            if not ok:
                raise ConfigError(path, f"element [{i}] = {v!r}: expected {self.allowed()}")
            out.append(x)
        return tuple(out)


def flag(default: bool, *, doc: str = "") -> Any:
    """A boolean field (TOML true/false; 1 and 0 are refused)."""
    return dataclasses.field(default=default, metadata={_META: _FlagSpec(doc)})


def int_list(
    default: tuple[int, ...], *, lo: int, hi: int, unique: bool = True, doc: str = ""
) -> Any:
    """A list of bounded integers, stored as a tuple."""
    spec = _IntListSpec(lo, hi, unique, doc)
    spec.check("<default>", default)
    return dataclasses.field(default=default, metadata={_META: spec})


def float_list(
    default: tuple[float, ...],
    *,
    lo: float,
    hi: float,
    min_len: int,
    max_len: int,
    unit: str = "",
    doc: str = "",
) -> Any:
    """A list of ``min_len`` to ``max_len`` finite floats in [lo, hi], stored as a tuple.

    An empty default means "none given": the field then also accepts an empty list (so a
    record round-trips through :func:`to_dict` and :func:`build`), and a record that needs
    the list refuses it in its ``__post_init__``. Any other default must pass the check.
    """
    spec = _FloatListSpec(lo, hi, min_len, max_len, unit, doc, empty_ok=not default)
    spec.check("<default>", default)
    return dataclasses.field(default=default, metadata={_META: spec})


def num(
    default: float,
    *,
    unit: str = "",
    doc: str = "",
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
    integer: bool = False,
) -> Any:
    """A numeric field with a default, a unit and bounds (``gt``/``ge``/``lt``/``le``)."""
    spec = _NumSpec(
        unit=unit,
        doc=doc,
        lo=gt if gt is not None else ge,
        hi=lt if lt is not None else le,
        lo_open=gt is not None,
        hi_open=lt is not None,
        integer=integer,
    )
    spec.check("<default>", default)
    return dataclasses.field(default=default, metadata={_META: spec})


def count(default: int, *, le: int, ge: int = 0, unit: str = "", doc: str = "") -> Any:
    """An integer field in [``ge``, ``le``]: :func:`num` with ``integer=True``, from 0
    unless ``ge`` says otherwise."""
    return num(default, unit=unit, doc=doc, ge=ge, le=le, integer=True)


def choice(default: str, options: tuple[str, ...], *, doc: str = "") -> Any:
    """A string field restricted to ``options``."""
    return dataclasses.field(default=default, metadata={_META: _ChoiceSpec(options, doc)})


def check_field(cls: type, name: str, value: Any, path: str | None = None) -> Any:
    """``value`` validated (and normalised) by the spec of field ``name`` of record type
    ``cls``, as :func:`build` would; for cross-field checks in a ``__post_init__``."""
    for f in dataclasses.fields(cls):
        if f.name == name and _META in f.metadata:
            return f.metadata[_META].check(path or name, value)
    raise KeyError(f"{cls.__name__} has no declared field {name!r}")


def _hints(cls: type) -> dict[str, Any]:
    """A class's resolved annotations, once per class (shared: read only). Resolving them
    is most of what building a small record costs: 0.35-0.5 ms of each set_* command."""
    return _class_hints(cls)


@functools.cache
def _class_hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _record_tuple(hint: Any) -> Any:
    """X for a ``tuple[X, ...]`` hint whose X is a record, else None."""
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis and dataclasses.is_dataclass(args[0]):
            return args[0]
    return None


def build(cls: type[T], data: Mapping[str, Any] | None = None, path: str = "") -> T:
    """Validate ``data`` against record type ``cls`` and return the record.

    Missing keys take their defaults; nested records are built recursively; the record's
    own ``__post_init__`` may add cross-field checks (raising ConfigError).
    """
    data = {} if data is None else data
    if not isinstance(data, Mapping):
        raise ConfigError(path or "<root>", f"expected a table, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    rest = _sections_field(cls)
    unknown = sorted(set(data) - (set(fields) - {rest}))  # "tables" itself is no key
    if unknown and rest is None:
        where = f"{path}.{unknown[0]}" if path else unknown[0]
        raise ConfigError(where, f"unknown key; allowed keys: {', '.join(sorted(fields))}")
    hints = _hints(cls)
    values: dict[str, Any] = {}
    for name, f in fields.items():
        sub = f"{path}.{name}" if path else name
        spec = f.metadata.get(_META)
        if spec is not None and name == rest:
            if unknown:
                declared = ", ".join(sorted(set(fields) - {rest}))
                spec = dataclasses.replace(spec, fields=declared)
                values[name] = spec.check(path, {k: data[k] for k in unknown})
        elif spec is not None:
            if name in data:
                values[name] = spec.check(sub, data[name])
        elif dataclasses.is_dataclass(hints[name]):
            values[name] = build(hints[name], data.get(name), sub)
        elif _record_tuple(hints[name]) is not None and name in data:
            items = data[name]
            if not isinstance(items, list | tuple):
                raise ConfigError(sub, f"expected a list of tables, got {items!r}")
            item_cls = _record_tuple(hints[name])
            values[name] = tuple(build(item_cls, it, f"{sub}[{i}]") for i, it in enumerate(items))
        elif name in data:
            raise ConfigError(sub, "this field cannot be set")
    try:
        return cls(**values)
    except ConfigError as exc:
        if path and not exc.field.startswith(path):
            raise ConfigError(f"{path}.{exc.field}", exc.reason) from None
        raise


def _sections_field(cls: Any) -> str | None:
    for f in dataclasses.fields(cls):
        if isinstance(f.metadata.get(_META), _SectionsSpec):
            return f.name
    return None


def replace(record: T, overrides: Mapping[str, Any], path: str = "") -> T:
    """A copy of ``record`` with ``overrides`` (a possibly nested mapping) validated and applied."""
    merged = _merge(to_dict(record), overrides)
    return build(type(record), merged, path)


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def to_dict(record: Any) -> dict[str, Any]:
    """The record as plain nested dicts (TOML/JSON friendly)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(record):
        value = getattr(record, f.name)
        if isinstance(f.metadata.get(_META), _SectionsSpec):  # flat, as in the TOML
            out.update({name: to_dict(sub) for name, sub in value})
        elif dataclasses.is_dataclass(value):
            out[f.name] = to_dict(value)
        elif isinstance(value, tuple):
            out[f.name] = [to_dict(v) if dataclasses.is_dataclass(v) else v for v in value]
        else:
            out[f.name] = value
    return out


def describe(cls: type, path: str = "") -> list[tuple[str, str, str]]:
    """(dotted field, allowed values, doc) for every field of ``cls``: the schema reference."""
    rows: list[tuple[str, str, str]] = []
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        sub = f"{path}.{f.name}" if path else f.name
        spec = f.metadata.get(_META)
        if isinstance(spec, _SectionsSpec):
            for name, sub_cls in spec.known():  # every section's own schema
                rows.extend(describe(sub_cls, f"{path}.{name}" if path else name))
        elif spec is not None:
            rows.append((sub, spec.allowed(), spec.doc))
        elif dataclasses.is_dataclass(hints[f.name]):
            rows.extend(describe(hints[f.name], sub))
        elif _record_tuple(hints[f.name]) is not None:
            rows.extend(describe(_record_tuple(hints[f.name]), f"{sub}[]"))
    return rows
