"""Shared test constants (tests/conftest.py holds the shared fixtures): a loop that never
trips on this VM's timing unless a test means it to, and no RT privileges."""

from __future__ import annotations

from typing import Any

from rtctl.config import NO_TIMING_TRIPS
from rtctl.rt.realtime import NO_REALTIME

__all__ = ["LENIENT", "LENIENT_LOOP", "LENIENT_TOML", "NO_RT"]

NO_RT = NO_REALTIME
LENIENT_LOOP: dict[str, Any] = dict(NO_TIMING_TRIPS)  # the [loop] table's entries
LENIENT: dict[str, Any] = {"loop": LENIENT_LOOP}  # a config mapping
LENIENT_TOML = "[loop]\n" + "".join(f"{k} = {v}\n" for k, v in LENIENT_LOOP.items())
