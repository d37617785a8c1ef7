"""Configuration: paper defaults, TOML files, and refusal of bad values with the field named."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from rtctl.config import RtctlConfig, load_config, load_model
from rtctl.errors import ConfigError, RtctlError
from rtctl.schema import build, describe, replace


def test_defaults_are_the_papers_values() -> None:
    cfg = RtctlConfig()
    a, d = cfg.model.actuator, cfg.model.dynamics
    assert (a.length_mm, a.width_mm, a.piezo_thickness_mm, a.shim_thickness_mm) == (
        24.53,
        6.4,
        0.265,
        0.140,
    )
    assert (a.piezo_modulus_gpa, a.shim_modulus_gpa, a.e31_c_m2) == (51.51, 105.0, 13.11)
    assert d.natural_freq_rad_s == 2637.0
    assert (d.k1_modal, d.k2_modal, d.mu1_modal) == (-6.94e17, 1.443e28, 6.28e13)
    assert cfg.controller.switching_gain_mm_s2 == 75000.0  # Table 2
    assert cfg.loop.rate_hz == 20000.0


@pytest.mark.parametrize(
    ("data", "field", "words"),
    [
        (
            {"model": {"actuator": {"shim_thickness_mm": -0.1}}},
            "model.actuator.shim_thickness_mm",
            "(0, 10] mm",
        ),
        (
            {"model": {"dynamics": {"damping_ratio": math.nan}}},
            "model.dynamics.damping_ratio",
            "nan",
        ),
        ({"controller": {"lambda_rad_s": 0.0}}, "controller.lambda_rad_s", "(0, 100000]"),
        (
            {"controller": {"observer_gain_rad_s": 50000.0}},
            "controller.observer_gain_rad_s",
            "(0, 10000] rad/s",
        ),
        (
            {"controller": {"boundary_layer_mm_s": 1.0}},
            "controller.boundary_layer_mm_s",
            "Phi >= 3.75 mm/s",
        ),
        ({"controller": {"lamda_rad_s": 1.0}}, "controller.lamda_rad_s", "unknown key"),
        ({"limits": {"voltage_max_v": 250.0}}, "limits.voltage_max_v", "[0, 200] V"),
        ({"limits": {"voltage_max_v": "high"}}, "limits.voltage_max_v", "'high'"),
        (
            {"loop": {"computation_delay_samples": True}},
            "loop.computation_delay_samples",
            "an integer in [0, 3]",
        ),
        ({"loop": {"computation_delay_samples": 0.5}}, "loop.computation_delay_samples", "integer"),
        ({"loop": 3}, "loop", "expected a table"),
        ({"amplifier": {"gain_v_per_v": 5.0}}, "limits.voltage_min_v", "[-50, 0] V"),
        (
            {"controller": {"b_min_ratio": 0.25}},
            "controller.boundary_layer_mm_s",
            "allowed Phi >= 7.5 mm/s",
        ),
        ({"loop": {"rate_hz": 2000.0}}, "loop.rate_hz", "allowed rate_hz >= 5274"),
    ],
)
def test_bad_values_are_refused_with_the_field_and_range(
    data: dict[str, object], field: str, words: str
) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(data)
    assert info.value.field == field
    assert words in str(info.value)
    assert isinstance(info.value, RtctlError)


def test_toml_file_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "rtctl.toml"
    path.write_text(
        "[controller]\nlambda_rad_s = 6000.0\n\n[model.dynamics]\nnatural_freq_rad_s = 2600\n"
    )
    cfg = load_config(path)
    assert cfg.controller.lambda_rad_s == 6000.0
    assert cfg.model.dynamics.natural_freq_rad_s == 2600.0
    assert isinstance(cfg.model.dynamics.natural_freq_rad_s, float)  # int in TOML -> float
    assert cfg.controller.switching_gain_mm_s2 == 75000.0  # untouched default


def test_plant_file_uses_the_model_schema(tmp_path: Path) -> None:
    path = tmp_path / "plant.toml"
    path.write_text("[dynamics]\nk1_modal = -8.0e17\n[actuator]\ne31_c_m2 = 12.0\n")
    plant = load_model(path)
    assert plant.dynamics.k1_modal == -8.0e17
    assert plant.actuator.e31_c_m2 == 12.0
    path.write_text("[dynamics]\nk3_modal = 1.0\n")
    with pytest.raises(ConfigError, match=r"dynamics\.k3_modal: unknown key"):
        load_model(path)


def test_toml_errors_name_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[controller\nlambda = 3")
    with pytest.raises(ConfigError, match="not valid TOML") as info:
        load_config(bad)
    assert info.value.field == str(bad)
    with pytest.raises(ConfigError, match="file not found"):
        load_config(tmp_path / "missing.toml")


def test_replace_validates_and_leaves_the_original() -> None:
    cfg = RtctlConfig()
    new = replace(cfg, {"controller": {"lambda_rad_s": 5000.0}})
    assert new.controller.lambda_rad_s == 5000.0
    assert cfg.controller.lambda_rad_s == 8000.0
    with pytest.raises(ConfigError, match=r"controller\.lambda_rad_s"):
        replace(cfg, {"controller": {"lambda_rad_s": -1.0}})


def test_every_field_is_documented_with_a_range() -> None:
    rows = describe(RtctlConfig)
    names = [r[0] for r in rows]
    assert "model.dynamics.k1_modal" in names
    assert "controller.observer_gain_rad_s" in names
    assert all(
        " in " in allowed
        or allowed in ("true or false",)
        or allowed.startswith(("a string", "one of"))
        for _, allowed, _ in rows
    )
    assert len(names) == len(set(names)) >= 30


def test_record_rejects_unknown_keys_at_root() -> None:
    with pytest.raises(ConfigError) as info:
        build(RtctlConfig, {"controler": {}})
    assert info.value.field == "controler"
    assert "allowed keys" in info.value.reason
