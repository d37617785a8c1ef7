"""The rig's configuration: board profiles and the checks that refuse impossible rigs at load."""

from __future__ import annotations

from typing import Any

import pytest

from drivers.advantech import BOARDS, board_profile
from drivers.rig_config import actuator_range_v
from rtctl.config import load_config
from rtctl.errors import ConfigError


def rig(daq: dict[str, Any] | None = None, laser: dict[str, Any] | None = None, **top: Any) -> Any:
    data: dict[str, Any] = {
        "driver": {"backend": "rig", "rig": {"daq": daq or {}, "laser": laser or {}}},
        "loop": {"computation_delay_samples": 1},
    }
    for key, value in top.items():
        data.setdefault(key, {}).update(value)
    return load_config(data)


def refused(field: str, *words: str, **kw: Any) -> str:
    with pytest.raises(ConfigError) as info:
        rig(**kw)
    assert info.value.field == field, str(info.value)
    for w in words:
        assert w in info.value.reason, info.value.reason
    return info.value.reason


def test_profiles_resolution_channels_ranges() -> None:
    assert {b: (p.ai_bits, p.ai_channels, p.ao_channels) for b, p in BOARDS.items()} == {
        "pci1710": (12, 16, 2),
        "pci1710hg": (12, 16, 2),
        "pci1711": (12, 16, 2),
        "pci1713": (12, 32, 0),
        "pci1716": (16, 16, 2),
    }
    assert board_profile("pci1716").ao_maxdata == 65535
    assert board_profile("pci1710").ai_maxdata == 4095
    assert all(r[0] >= 0 for r in board_profile("pci1710").ao_ranges)  # unipolar DACs
    assert (-10, 10) in board_profile("pci1716").ao_ranges
    assert (-0.005, 0.005) in board_profile("pci1710hg").ai_ranges
    assert not board_profile("pci1711").ai_diff


def test_default_rig_is_the_papers_pci1710_with_a_bias() -> None:
    cfg = rig()
    assert cfg.driver.options("rig").daq.board == "pci1710"
    assert actuator_range_v(cfg) == (-100.0, 100.0)  # 0..10 V - 5 V bias, x20


def test_bipolar_output_on_a_1710_is_refused_with_the_remedy() -> None:
    reason = refused(
        "driver.rig.daq.ao_range_v", "unipolar", "ao_bias_v", daq={"ao_range_v": [-10, 10]}
    )
    assert "0..5 V, 0..10 V" in reason


def test_bipolar_output_on_a_1716_is_accepted() -> None:
    cfg = rig(daq={"board": "pci1716", "ao_range_v": [-10, 10], "ao_bias_v": 0.0})
    assert actuator_range_v(cfg) == (-200.0, 200.0)


def test_analog_output_on_a_1713_is_refused() -> None:
    refused("driver.rig.daq.board", "no analog output", "pci1716", daq={"board": "pci1713"})


def test_channels_the_board_lacks_are_refused() -> None:
    refused("driver.rig.daq.ao_channel", "allowed 0..1", daq={"ao_channel": 2})
    refused("driver.rig.daq.ai_channel", "allowed 0..15", daq={"ai_channel": 16})
    refused("driver.rig.daq.ai_channel", "allowed 0..7", daq={"ai_channel": 8, "ai_aref": "diff"})
    refused(
        "driver.rig.daq.ai_aref", "no differential", daq={"board": "pci1711", "ai_aref": "diff"}
    )


def test_unknown_board_lists_the_known_ones() -> None:
    with pytest.raises(ConfigError) as info:
        rig(daq={"board": "pci9999"})
    assert info.value.field == "driver.rig.daq.board"
    assert "pci1716" in info.value.reason


def test_voltage_limits_beyond_dac_and_amplifier_are_refused() -> None:
    refused("limits.voltage_max_v", "allowed <= 100 V", limits={"voltage_max_v": 120})
    refused(
        "limits.voltage_min_v",
        "allowed >= -50 V",
        daq={"ao_range_v": [0, 5], "ao_bias_v": 2.5},
        limits={"voltage_min_v": -60, "voltage_max_v": 50},
    )
    # the amplifier's own input range caps it too: +-2 V in, gain 20 -> +-40 V
    refused(
        "limits.voltage_max_v",
        "allowed [0, 40] V",
        amplifier={"input_min_v": -2, "input_max_v": 2},
        limits={"voltage_min_v": -40, "voltage_max_v": 90},
    )


def test_safe_output_must_be_reachable() -> None:
    refused(
        "driver.rig.daq.ao_bias_v",
        "inside the DAC range",
        daq={"ao_range_v": [0, 5], "ao_bias_v": 6},
    )


def test_io_mode_must_match_the_delay_compensation() -> None:
    with pytest.raises(ConfigError) as info:
        load_config({"driver": {"backend": "rig"}})
    assert info.value.field == "driver.rig.daq.io"
    assert "computation_delay_samples = 1" in info.value.reason
    cfg = load_config({"driver": {"backend": "rig", "rig": {"daq": {"io": "split"}}}})
    assert cfg.driver.options("rig").daq.io == "split"


def test_laser_scaling_checks() -> None:
    refused("driver.rig.laser.zero_mm", "0..2 mm", laser={"zero_mm": 2.5})
    refused("limits.position_limit_um", "allowed < 100 um", laser={"zero_mm": 0.1})
    refused("driver.rig.laser.sign", "allowed -1 or 1", laser={"sign": 0})
    refused("driver.rig.daq.ai_range_v", "saturate", daq={"ai_range_v": [-5, 5]})
    refused(
        "driver.rig.laser.measrate_khz", "49.14", laser={"source": "ethernet", "measrate_khz": 25}
    )


def test_ethernet_fields_are_checked_at_load() -> None:
    cfg = rig(laser={"source": "ethernet", "stream_fields": "counter,distance"})
    assert cfg.driver.options("rig").laser.stream_fields == "counter,distance"
    with pytest.raises(ConfigError) as info:
        rig(laser={"source": "ethernet", "stream_fields": "counter"})
    assert info.value.field == "driver.rig.laser.stream_fields"


def test_sim_backend_does_not_check_the_rig() -> None:
    cfg = load_config({"driver": {"rig": {"daq": {"board": "pci1713"}}}})
    assert cfg.driver.backend == "sim"


def test_rs422_baud_must_carry_the_measuring_rate() -> None:
    cfg = rig(laser={"source": "rs422", "serial_device": "/dev/ttyUSB1"})
    assert (cfg.driver.options("rig").laser.baud, cfg.driver.options("rig").laser.source) == (
        921600,
        "rs422",
    )
    reason = refused(
        "driver.rig.laser.baud", "more than 660000 baud", laser={"source": "rs422", "baud": 460800}
    )
    assert "691200" in reason  # the rates that would do are listed
    rig(laser={"source": "rs422", "baud": 460800, "measrate_khz": 10.0})  # 330 kBaud suffice
