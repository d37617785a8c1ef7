"""The package's structure rules that import-linter does not check: one exception tree,
one context-manager protocol, one spelling of each wire code."""

from __future__ import annotations

import ast
from pathlib import Path

import rtctl.errors
from rtctl.closing import Closeable
from rtctl.protocol import codes
from rtctl.protocol.telemetry import decode_batch, encode_batch

ROOT = Path(__file__).resolve().parents[1]
SOURCES = sorted([*ROOT.joinpath("rtctl").rglob("*.py"), *ROOT.joinpath("drivers").rglob("*.py")])


def _classes(path: Path) -> list[ast.ClassDef]:
    return [n for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.ClassDef)]


def test_every_public_exception_class_is_defined_in_errors_py() -> None:
    tree = set(rtctl.errors.__all__)
    elsewhere = [
        f"{p.relative_to(ROOT)}:{c.lineno} {c.name}"
        for p in SOURCES
        if p.name != "errors.py"
        for c in _classes(p)
        if not c.name.startswith("_") and (c.name.endswith("Error") or c.name in tree)
    ]
    assert elsewhere == []
    assert all(issubclass(getattr(rtctl.errors, n), rtctl.errors.RtctlError) for n in tree)


def test_no_hand_written_exit_outside_the_closeable_mixin() -> None:
    """``__exit__`` is written once (rtctl.closing); a class with its own is a duplicate,
    except the driver contract's, which also stops the output safely."""
    own = [
        f"{p.relative_to(ROOT)} {c.name}"
        for p in SOURCES
        for c in _classes(p)
        if any(isinstance(f, ast.FunctionDef) and f.name == "__exit__" for f in c.body)
    ]
    assert sorted(own) == ["rtctl/closing.py Closeable", "rtctl/driver/base.py Driver"]


def test_closeable_closes_on_error_and_enters_through_the_hook() -> None:
    log: list[str] = []

    class Res(Closeable):
        def _enter(self) -> None:
            log.append("enter")

        def close(self) -> None:
            log.append("close")

    try:
        with Res() as r:
            assert isinstance(r, Res)
            raise KeyError("inside")
    except KeyError:
        pass
    assert log == ["enter", "close"]


def test_flags_word_round_trips_through_the_wire_codec() -> None:
    import numpy as np

    from rtctl.kernels.layout import TEL_FLAGS, TEL_SEQ, TEL_SIZE

    words = [
        codes.pack_flags(int(codes.Flag.CLAMPED), s, t, m, a)
        for s, t, m, a in [(0, 0, 2, True), (4, 9, 1, False), (3, 6, 0, True)]
    ]
    rows = np.zeros((3, TEL_SIZE))
    rows[:, TEL_SEQ] = [7, 8, 9]
    rows[:, TEL_FLAGS] = words
    batch = decode_batch(encode_batch(rows))
    assert list(batch.mode) == [2, 1, 0]
    assert list(batch.trip_reason) == [0, 9, 6]
    assert list(batch.driver_status) == [0, 4, 3]
    assert list(batch.control_flags) == [4, 4, 4]
    assert list(batch.armed) == [True, False, True]
    assert [codes.unpack_flags(w) for w in words][1] == (4, 4, 9, 1, False)
    assert codes.mode_name(2) == "closed_loop" and codes.trip_name(9) == "predicted position"
    assert codes.mode_code("open_loop") is codes.Mode.OPEN_LOOP
