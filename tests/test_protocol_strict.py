"""The strict command protocol (docs/protocol.md, issue 11 item 4) and the loop state in
replies (item 6), tested on CommandHandler directly against one running engine on the
simulated plant, shared by the module (starting an engine compiles its loop)."""

from __future__ import annotations

import statistics
import time
from collections.abc import Iterator
from typing import Any

import msgpack
import pytest
from support import LENIENT, NO_RT

from drivers.sim import SimDriver
from rtctl.config import RtctlConfig
from rtctl.engine.engine import MIN_BLEND_S, Engine
from rtctl.kernels.layout import R_MAX_COMPONENTS, R_WAVE_MAX
from rtctl.physics.reference import Trajectory
from rtctl.schema import replace
from rtctl.service.commands import CommandHandler

MAX_BYTES = 1 << 20
HOLD = Trajectory(kind="hold", offset_um=0.0)


@pytest.fixture(scope="module")
def engine() -> Iterator[Engine]:
    cfg = replace(RtctlConfig(), LENIENT)
    eng = Engine(cfg, SimDriver.from_config(cfg), HOLD, NO_RT)
    eng.start()
    yield eng
    eng.stop()


@pytest.fixture
def handler(engine: Engine) -> CommandHandler:
    """A handler on the shared engine, put back to: running, closed loop, armed, holding 0."""
    h = CommandHandler(engine, MAX_BYTES)
    if engine.tripped:
        _ok(h, "clear_trip")
    _ok(h, "set_mode", {"mode": "closed_loop"})
    _ok(h, "arm")
    if engine.trajectory != HOLD:
        _ok(h, "set_trajectory", {"kind": "hold", "offset_um": 0.0})
    st = engine.status()
    assert st.state == "running", st
    return h


def _request(cmd: str, args: dict[str, Any] | None = None, **top: Any) -> bytes:
    body: dict[str, Any] = {"v": 1, "id": 7, "cmd": cmd, **top}
    if args is not None:
        body["args"] = args
    out: bytes = msgpack.packb(body, use_bin_type=True)
    return out


def _send(h: CommandHandler, data: bytes) -> dict[str, Any]:
    reply: dict[str, Any] = msgpack.unpackb(h.handle(data), raw=False)
    return reply


def _call(h: CommandHandler, cmd: str, args: dict[str, Any] | None = None) -> dict[str, Any]:
    return _send(h, _request(cmd, args))


def _ok(h: CommandHandler, cmd: str, args: dict[str, Any] | None = None) -> dict[str, Any]:
    reply = _call(h, cmd, args)
    assert reply["ok"] is True, reply
    result: dict[str, Any] = reply["result"]
    return result


def _error(reply: dict[str, Any]) -> tuple[str, str | None, str]:
    assert reply["ok"] is False, reply
    err = reply["error"]
    return err["code"], err["field"], err["message"]


def _map(*pairs: tuple[str, bytes]) -> bytes:
    """A msgpack map from (key, packed value) pairs, duplicates allowed (packb cannot)."""
    assert len(pairs) < 16
    head = bytes([0x80 | len(pairs)])
    return head + b"".join(msgpack.packb(k) + v for k, v in pairs)


def _pk(value: Any) -> bytes:
    out: bytes = msgpack.packb(value, use_bin_type=True)
    return out


# -- version ------------------------------------------------------------------------------
@pytest.mark.parametrize("version", [True, 1.0, "1", None])
def test_v_must_be_the_integer_1(handler: CommandHandler, version: Any) -> None:
    code, field, _ = _error(_send(handler, _pk({"v": version, "id": 1, "cmd": "ping"})))
    assert (code, field) == ("bad_version", "v")


def test_true_as_version_does_not_run_safe_off(handler: CommandHandler, engine: Engine) -> None:
    code, _, _ = _error(_send(handler, _pk({"v": True, "id": 1, "cmd": "safe_off"})))
    assert code == "bad_version"
    st = engine.status()
    assert st.armed and st.mode == "closed_loop"


def test_unknown_request_keys_are_refused(handler: CommandHandler) -> None:
    code, field, _ = _error(_send(handler, _request("ping", extra=1)))
    assert (code, field) == ("bad_message", "extra")


# -- duplicate keys -----------------------------------------------------------------------
def test_duplicate_top_level_key_is_refused_and_nothing_runs(
    handler: CommandHandler, engine: Engine
) -> None:
    data = _map(("v", _pk(1)), ("id", _pk(3)), ("cmd", _pk("ping")), ("cmd", _pk("safe_off")))
    code, field, message = _error(_send(handler, data))
    assert code == "bad_message" and field == "cmd" and "'cmd'" in message
    st = engine.status()
    assert st.armed and st.mode == "closed_loop"


def test_a_buffer_view_is_decoded_like_bytes(handler: CommandHandler) -> None:
    """The server may hand the handler a view of ZMQ's frame rather than bytes."""
    data = _map(("v", _pk(1)), ("id", _pk(3)), ("cmd", _pk("ping")), ("cmd", _pk("ping")))
    reply = msgpack.unpackb(handler.handle(memoryview(data)), raw=False)
    assert _error(reply)[:2] == ("bad_message", "cmd")
    assert msgpack.unpackb(handler.handle(memoryview(_request("ping"))))["ok"] is True


def test_duplicate_key_in_args_is_refused_naming_it(
    handler: CommandHandler, engine: Engine
) -> None:
    args = _map(("kind", _pk("hold")), ("kind", _pk("sine")))
    data = _map(("v", _pk(1)), ("id", _pk(3)), ("cmd", _pk("set_trajectory")), ("args", args))
    seq = engine.status().param_seq
    code, field, message = _error(_send(handler, data))
    assert code == "bad_message" and field == "trajectory.kind" and "'kind'" in message
    assert engine.trajectory == HOLD and engine.status().param_seq == seq


# -- unknown args -------------------------------------------------------------------------
@pytest.mark.parametrize(
    "cmd", ["arm", "disarm", "clear_trip", "reset_stats", "safe_off", "ping", "status", "config"]
)
def test_every_command_without_args_refuses_unknown_args(
    handler: CommandHandler, engine: Engine, cmd: str
) -> None:
    seq = engine.status().param_seq
    code, field, _ = _error(_call(handler, cmd, {"zeta": 1, "x": 1}))
    assert (code, field) == ("bad_field", "x")  # the first unknown field, sorted
    assert engine.status().param_seq == seq  # nothing published


def test_set_mode_names_its_unknown_field(handler: CommandHandler) -> None:
    code, field, _ = _error(_call(handler, "set_mode", {"mode": "off", "blend_s": 1.0}))
    assert (code, field) == ("bad_field", "blend_s")
    code, field, _ = _error(_call(handler, "set_mode", {}))
    assert (code, field) == ("bad_field", "mode")


def _trip(engine: Engine) -> None:
    drv = engine.driver
    assert isinstance(drv, SimDriver)
    drv.inject("nan", at_tick=engine.status().tick + 10, length=5)
    deadline = time.monotonic() + 5.0
    while not engine.tripped:
        assert time.monotonic() < deadline, "the nan fault did not trip the loop"
        assert engine.wait_for("tick", engine.status().tick + 20, 1.0)


def test_clear_trip_with_args_leaves_the_trip(handler: CommandHandler, engine: Engine) -> None:
    _trip(engine)
    code, field, _ = _error(_call(handler, "clear_trip", {"x": 1}))
    assert (code, field) == ("bad_field", "x")
    assert engine.wait_for("tick", engine.status().tick + 20, 1.0)
    assert engine.tripped and engine.status().trip_reason == "NaN sample"
    result = _ok(handler, "clear_trip")
    assert not engine.tripped
    assert result["loop"]["state"] == "running" and result["loop"]["trip"]["reason"] == "none"


# -- kind is required ---------------------------------------------------------------------
@pytest.mark.parametrize("args", [{}, {"amplitude_um": 10.0}, {"blend_s": 0.01}])
def test_set_trajectory_requires_kind_and_changes_nothing(
    handler: CommandHandler, engine: Engine, args: dict[str, Any]
) -> None:
    seq = engine.status().param_seq
    code, field, _ = _error(_call(handler, "set_trajectory", args))
    assert (code, field) == ("bad_field", "trajectory.kind")
    assert engine.trajectory == HOLD and engine.status().param_seq == seq


def test_set_voltage_requires_kind(handler: CommandHandler, engine: Engine) -> None:
    seq = engine.status().param_seq
    code, field, _ = _error(_call(handler, "set_voltage", {"amplitude_v": 1.0}))
    assert (code, field) == ("bad_field", "voltage.kind")
    assert engine.status().param_seq == seq


# -- size and count limits ----------------------------------------------------------------
def _multisine(n: int) -> dict[str, Any]:
    # 0.5 um each: a motion the sensor sees (a sub-resolution multisine can false-trip the
    # frozen-sensor guard when the trajectory changes back, seen 1 in 20; reported).
    comps = [{"amplitude_um": 0.5, "freq_rad_s": 2500.0 + i} for i in range(n)]
    return {"kind": "multisine", "components": comps}


def test_a_20000_component_multisine_is_refused_fast_naming_the_limit(
    handler: CommandHandler, engine: Engine
) -> None:
    data = _request("set_trajectory", _multisine(20000))
    assert 500_000 < len(data) < MAX_BYTES
    seq = engine.status().param_seq
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        reply = _send(handler, data)
        times.append(time.perf_counter() - t0)
        code, field, message = _error(reply)
        assert (code, field) == ("too_large", "trajectory.components")
        assert "20000" in message and f"at most {R_MAX_COMPONENTS}" in message
    # A behaviour bound, not a benchmark: today's 0.6-3.5 s was the full parse and build.
    assert statistics.median(times) < 0.05
    assert engine.status().param_seq == seq


@pytest.mark.parametrize("n", [R_MAX_COMPONENTS + 1, 200])
def test_too_many_components_are_too_large(handler: CommandHandler, n: int) -> None:
    code, field, message = _error(_call(handler, "set_trajectory", _multisine(n)))
    assert (code, field) == ("too_large", "trajectory.components")
    assert f"{n} components" in message and f"at most {R_MAX_COMPONENTS}" in message


def test_the_largest_multisine_is_accepted(handler: CommandHandler, engine: Engine) -> None:
    result = _ok(handler, "set_trajectory", _multisine(R_MAX_COMPONENTS))
    assert len(result["trajectory"]["components"]) == R_MAX_COMPONENTS


@pytest.mark.parametrize("n", [R_WAVE_MAX + 1, 20000])
def test_too_many_waveform_samples_are_too_large(handler: CommandHandler, n: int) -> None:
    args = {"kind": "waveform", "samples_um": [0.0] * n, "period_s": 0.0025}
    code, field, message = _error(_call(handler, "set_trajectory", args))
    assert (code, field) == ("too_large", "trajectory.samples_um")
    assert f"{n} samples" in message and f"at most {R_WAVE_MAX}" in message


def test_a_long_string_is_too_large_naming_its_field(handler: CommandHandler) -> None:
    code, field, _ = _error(_call(handler, "set_mode", {"mode": "x" * 100_000}))
    assert (code, field) == ("too_large", "mode")


def test_binary_values_are_refused(handler: CommandHandler) -> None:
    code, field, _ = _error(_call(handler, "set_mode", {"mode": b"closed_loop"}))
    assert (code, field) == ("bad_message", "mode")


def test_many_small_containers_cost_little(handler: CommandHandler) -> None:
    """1 MiB of tiny maps is refused after a bounded number of them, not decoded whole."""
    tiny = b"\x81\xa1a\x01"
    inner = b"\xdc\x04\x00" + tiny * 1024
    junk = b"\xdc\x00\xf0" + inner * 240
    args = b"\x81" + _pk("x") + junk
    data = _map(("v", _pk(1)), ("id", _pk(1)), ("cmd", _pk("ping")), ("args", args))
    assert len(data) < MAX_BYTES
    t0 = time.perf_counter()
    code, _, _ = _error(_send(handler, data))
    assert time.perf_counter() - t0 < 0.05
    assert code == "too_large"


@pytest.mark.parametrize("size", [MAX_BYTES + 1, 20 << 20])
def test_any_size_over_the_limit_gets_too_large_unparsed(
    handler: CommandHandler, engine: Engine, size: int
) -> None:
    # A valid safe_off padded past the limit: refused on its length alone.
    pad = "x" * size
    reply = _send(handler, _pk({"v": 1, "id": 5, "cmd": "safe_off", "pad": pad}))
    code, _, _ = _error(reply)
    assert code == "too_large" and reply["id"] is None
    assert engine.status().armed


# -- blend_s floor ------------------------------------------------------------------------
@pytest.mark.parametrize("blend", [0, 0.0, MIN_BLEND_S / 2, 61.0, True])
def test_blend_s_below_the_floor_is_refused(
    handler: CommandHandler, engine: Engine, blend: Any
) -> None:
    seq = engine.status().param_seq
    args = {"kind": "hold", "offset_um": 20.0, "blend_s": blend}
    code, field, message = _error(_call(handler, "set_trajectory", args))
    assert (code, field) == ("bad_field", "blend_s")
    assert f"[{MIN_BLEND_S:g}, 60] s" in message
    assert engine.trajectory == HOLD and engine.status().param_seq == seq


def test_blend_s_at_the_floor_is_accepted(handler: CommandHandler) -> None:
    args = {"kind": "hold", "offset_um": 1.0, "blend_s": MIN_BLEND_S}
    assert _ok(handler, "set_trajectory", args)["trajectory"]["offset_um"] == 1.0


# -- re-sending the trajectory in use -----------------------------------------------------
def test_resending_the_trajectory_in_use_changes_nothing(
    handler: CommandHandler, engine: Engine
) -> None:
    sine = {"kind": "sine", "amplitude_um": 10.0, "freq_rad_s": 2500.0}
    first = _ok(handler, "set_trajectory", sine)
    assert "unchanged" not in first
    seq = engine.status().param_seq
    reply = _call(handler, "set_trajectory", {**sine, "blend_s": 0.01})
    assert reply["ok"] is True
    assert reply["result"]["unchanged"] is True
    assert reply["result"]["trajectory"]["amplitude_um"] == 10.0
    assert reply["tick"] >= engine.status().param_tick
    assert engine.status().param_seq == seq  # nothing published: the phase runs on


# -- the loop's state in replies ----------------------------------------------------------
def test_a_change_on_a_tracking_loop_has_no_warning(handler: CommandHandler) -> None:
    result = _ok(handler, "set_trajectory", {"kind": "hold", "offset_um": 2.0})
    loop = result["loop"]
    assert loop["state"] == "running" and loop["mode"] == "closed_loop" and loop["armed"]
    assert loop["trip"] == {"reason": "none", "tick": loop["trip"]["tick"]}
    assert loop["output_follows"] is True
    assert "warning" not in result


def test_a_set_on_a_tripped_loop_says_so(handler: CommandHandler, engine: Engine) -> None:
    _trip(engine)
    tick = engine.status().trip_tick
    changes: list[tuple[str, dict[str, Any] | None]] = [
        # At 0 um: a move stored while tripped can false-trip 'sensor frozen' after the
        # clear (seen about once in 15 clears; reported), which is not what this tests.
        ("set_trajectory", {"kind": "hold", "offset_um": 0.0, "ramp_s": 0.02}),
        ("set_gains", {"lambda_rad_s": 8000.0}),
        ("set_mode", {"mode": "closed_loop"}),
        ("arm", None),
    ]
    for cmd, args in changes:
        result = _ok(handler, cmd, args)
        loop = result["loop"]
        assert loop["state"] == "tripped" and loop["output_follows"] is False
        assert loop["trip"] == {"reason": "NaN sample", "tick": tick}
        assert f"loop tripped (NaN sample at tick {tick})" in result["warning"]
        assert "clear_trip" in result["warning"]
    trip = _ok(handler, "status")["trip"]  # with what tripped it
    assert trip["reason"] == "NaN sample" and trip["tick"] == tick and "value" in trip


def test_status_trip_values_are_nil_untripped(handler: CommandHandler) -> None:
    trip = _ok(handler, "status")["trip"]
    assert trip["reason"] == "none" and trip["value"] is None and trip["unit"] is None


def test_a_set_on_a_disarmed_loop_says_so(handler: CommandHandler) -> None:
    result = _ok(handler, "disarm")
    assert result["loop"]["armed"] is False and "warning" not in result
    result = _ok(handler, "set_trajectory", {"kind": "hold", "offset_um": 4.0})
    assert result["loop"]["output_follows"] is False
    assert "disarmed" in result["warning"] and "arm" in result["warning"]


def test_a_trajectory_in_open_loop_and_a_voltage_in_closed_loop_say_so(
    handler: CommandHandler,
) -> None:
    result = _ok(handler, "set_voltage", {"kind": "hold", "offset_v": 0.0})
    assert result["loop"]["output_follows"] is False
    assert "closed_loop" in result["warning"] and "open_loop" in result["warning"]
    _ok(handler, "set_mode", {"mode": "open_loop"})
    result = _ok(handler, "set_trajectory", {"kind": "hold", "offset_um": 5.0})
    assert result["loop"]["output_follows"] is False and "open_loop" in result["warning"]
    result = _ok(handler, "set_voltage", {"kind": "hold", "offset_v": 0.0})
    assert result["loop"]["output_follows"] is True and "warning" not in result
