"""The driver contract (rtctl/driver/base.py), run over every built-in backend: ``sim`` and
the rig on its emulated PCI-1710 (the comedilib emulator behind the real libcomedi ABI).

A new backend passes this suite before it is called a backend (docs/drivers.md): add a
factory to ``BACKENDS`` or run the same checks in the backend's own package.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
from test_rig import device_file, rig_config

from drivers.comedi import ComediLibrary
from rtctl.config import ModelConfig, RtctlConfig, load_config
from rtctl.driver.base import Driver
from rtctl.driver.registry import backend_class, backend_names, create_driver
from rtctl.errors import ConfigError, DriverError
from rtctl.kernels.layout import DS_OK, DS_WRITE_FAILED


@pytest.fixture(params=["sim", "rig"])
def cfg(request: pytest.FixtureRequest, emu: ComediLibrary, tmp_path: Path) -> RtctlConfig:
    """A configuration that selects the backend (the rig's on an emulated PCI-1710)."""
    if request.param == "sim":
        return load_config({"driver": {"backend": "sim"}})
    return rig_config(emu, device_file(tmp_path, "pci1710"))


@pytest.fixture
def backend(cfg: RtctlConfig) -> str:
    return cfg.driver.backend


@pytest.mark.parametrize("backend", ["sim", "rig"])
def test_the_backend_is_found_by_name_through_its_entry_point(backend: str) -> None:
    from importlib import metadata

    # In the installed metadata, not merely registered by an import of drivers.* here.
    points = {ep.name: ep.value for ep in metadata.entry_points(group="rtctl.drivers")}
    assert points[backend] == f"drivers.{backend}:{backend.capitalize()}Driver"
    assert backend in backend_names()
    cls = backend_class(backend)
    assert issubclass(cls, Driver) and cls.backend == backend
    assert cls.config_type is not None  # both built-ins take a [driver.<name>] table


def test_create_driver_builds_an_unopened_driver_of_the_configured_backend(
    cfg: RtctlConfig, backend: str
) -> None:
    drv = create_driver(cfg)
    assert type(drv) is backend_class(backend)
    assert not drv.is_open and not drv.armed
    with pytest.raises(DriverError, match="before open"):
        drv.arm()
    drv.close()  # closing an unopened driver is allowed, and idempotent
    drv.close()


def test_describe_gives_consistent_ranges_and_a_safe_value_inside_them(cfg: RtctlConfig) -> None:
    with create_driver(cfg) as drv:
        info = drv.describe()
        lo_v, hi_v = info.voltage_range_v
        lo_m, hi_m = info.position_range_m
        assert lo_v < hi_v and lo_m < hi_m
        assert lo_v <= info.safe_voltage_v <= hi_v
        assert info.backend == cfg.driver.backend and info.description
        health = drv.health()
        assert all(isinstance(v, float | int) for v in health.values())


def test_the_compiled_face_reads_a_position_and_writes_a_voltage(cfg: RtctlConfig) -> None:
    """The two kernels the loop is compiled against, called as the loop calls them."""
    with create_driver(cfg) as drv:
        read, write = drv.kernels()
        fs, is_ = drv.compile_state()
        assert fs is not drv.fstate and is_ is not drv.istate  # copies: the compile tick
        info = drv.describe()
        drv.arm()
        assert write(drv.fstate, drv.istate, 0, info.safe_voltage_v) == DS_OK
        for slot in range(1, 40):
            position_m, status, sample_ns = read(drv.fstate, drv.istate, slot)
            if status == DS_OK:
                break
        assert status == DS_OK and math.isfinite(position_m)
        # When it was measured: -1 (the slot's start) or a CLOCK_MONOTONIC time, not ahead.
        assert sample_ns == -1 or 0 < sample_ns <= time.clock_gettime_ns(time.CLOCK_MONOTONIC)
        lo_m, hi_m = info.position_range_m
        assert lo_m <= position_m <= hi_m
        status = write(drv.fstate, drv.istate, 40, info.safe_voltage_v + 1.0)
        assert status in (DS_OK, DS_WRITE_FAILED) and status == DS_OK
        drv.safe()  # from Python, at any time
    assert not drv.is_open


def test_leaving_the_block_on_an_error_makes_it_safe_and_closes_it(cfg: RtctlConfig) -> None:
    with pytest.raises(RuntimeError, match="boom"), create_driver(cfg) as drv:
        assert drv.is_open
        raise RuntimeError("boom")
    assert not drv.is_open


def test_only_the_sim_backend_says_which_plant_it_simulates(cfg: RtctlConfig, backend: str) -> None:
    plant = create_driver(cfg).simulated_plant()
    if backend == "sim":
        assert isinstance(plant, ModelConfig) and plant == cfg.model
    else:
        assert plant is None  # real hardware: the plant is the controller's model, as known


@pytest.mark.parametrize("backend", ["sim", "rig"])
def test_the_backends_table_is_validated_by_its_own_schema(backend: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config({"driver": {"backend": backend, backend: {"no_such_key": 1}}})
    assert info.value.field == f"driver.{backend}.no_such_key"
    assert "allowed keys" in info.value.reason


def test_an_unknown_backend_or_table_names_the_backends_there_are() -> None:
    with pytest.raises(ConfigError) as info:
        load_config({"driver": {"backend": "nosuch"}})
    assert info.value.field == "driver.backend" and "allowed: rig, sim" in info.value.reason
    with pytest.raises(ConfigError) as info:
        load_config({"driver": {"nosuch": {"x": 1}}})
    assert info.value.field == "driver.nosuch" and "allowed: rig, sim" in info.value.reason


def test_a_config_round_trips_its_backend_tables() -> None:
    """to_dict gives the tables back flat, as in the TOML, so a config sent to a client and
    rebuilt (rtctl identify --connect) is the same config."""
    from rtctl.schema import build, to_dict

    cfg = load_config({"driver": {"sim": {"start_um": 3.0}}})
    assert to_dict(cfg)["driver"] == {"backend": "sim", "sim": to_dict(cfg.driver.options())}
    assert build(RtctlConfig, to_dict(cfg)) == cfg
    assert cfg.driver.options("rig") == backend_class("rig").config_type()  # defaults
    assert np.isclose(cfg.driver.options().start_um, 3.0)
