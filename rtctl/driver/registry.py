"""Backends by name: the configuration says ``[driver] backend = "sim"``.

Every backend, the built-in ones included, is found through the ``rtctl.drivers``
entry-point group (``name = "pkg.module:Class"`` in its package's metadata; rtctl's own
pyproject.toml lists ``sim`` and ``rig``), so a new backend touches no file of rtctl. A
backend's module is imported only when that backend is asked for. A class may also be
registered in-process with :func:`register_backend` (tests, notebooks).
"""

from __future__ import annotations

from functools import cache
from typing import TYPE_CHECKING, Any, TypeVar

from rtctl.driver.base import Driver
from rtctl.errors import ConfigError

if TYPE_CHECKING:
    from importlib.metadata import EntryPoint

    from rtctl.config import RtctlConfig

__all__ = [
    "ENTRY_POINT_GROUP",
    "backend_class",
    "backend_config_type",
    "backend_names",
    "check_backend_config",
    "create_driver",
    "register_backend",
]

D = TypeVar("D", bound=type[Driver])

ENTRY_POINT_GROUP = "rtctl.drivers"
_BACKENDS: dict[str, type[Driver]] = {}


def register_backend(cls: D) -> D:
    """Class decorator: make ``cls`` available under ``cls.backend`` in this process."""
    name = cls.backend
    if name in _BACKENDS and _BACKENDS[name] is not cls:
        raise ValueError(f"driver backend {name!r} registered twice")
    _BACKENDS[name] = cls
    return cls


@cache
def _entry_points() -> dict[str, EntryPoint]:
    from importlib import metadata

    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def backend_names() -> list[str]:
    """Every backend that can be chosen by name (none of their modules is imported)."""
    return sorted(set(_BACKENDS) | set(_entry_points()))


def backend_class(name: str) -> type[Driver]:
    """The class of backend ``name`` (its module imported on first use); ConfigError
    naming ``driver.backend`` and the allowed names if there is none."""
    if name not in _BACKENDS:
        ep = _entry_points().get(name)
        if ep is None:
            allowed = ", ".join(backend_names()) or "none (is rtctl installed? pip install -e .)"
            raise ConfigError("driver.backend", f"unknown backend {name!r}; allowed: {allowed}")
        cls = ep.load()
        if not (isinstance(cls, type) and issubclass(cls, Driver)) or cls.backend != name:
            raise ConfigError(
                "driver.backend",
                f"entry point {ep.value!r} of {name!r} is not a Driver whose backend is {name!r}",
            )
        register_backend(cls)
    return _BACKENDS[name]


def backend_config_type(name: str, field: str = "driver") -> type:
    """The record type of ``[driver.<name>]``; ConfigError if the backend takes none."""
    try:
        cls = backend_class(name)
    except ConfigError as exc:
        raise ConfigError(f"{field}.{name}", exc.reason) from None
    if cls.config_type is None:
        raise ConfigError(f"{field}.{name}", f"the {name!r} backend takes no options")
    return cls.config_type


def check_backend_config(cfg: RtctlConfig) -> None:
    """The chosen backend's checks that need the whole configuration (ConfigError)."""
    backend_class(cfg.driver.backend).check_config(cfg)


def create_driver(cfg: RtctlConfig, backend: str | None = None, **options: Any) -> Driver:
    """An unopened driver of ``backend`` (default: the configuration's ``driver.backend``),
    built by its ``from_config`` from ``cfg`` (and its ``[driver.<backend>]`` section);
    ``options`` are passed on to ``from_config`` (e.g. the sim backend's ``plant``)."""
    cls = backend_class(backend or cfg.driver.backend)
    return cls.from_config(cfg, **options)
