"""Reference trajectories: analytic derivatives, the C2 ramp, and the validation of
rtctl.physics.reference.Trajectory / reference_array."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from rtctl.errors import ConfigError
from rtctl.kernels.layout import R_HEADER
from rtctl.kernels.reference import reference_eval, smoothstep
from rtctl.physics.reference import Trajectory, reference_array
from rtctl.schema import build

RATE = 20000.0


def _ref(data: dict[str, Any]) -> np.ndarray:
    return reference_array(build(Trajectory, data), RATE)


def _fd_check(r: np.ndarray, times: np.ndarray, x_scale: float, w: float) -> None:
    """xd' and xd'' against central differences of xd and xd' (and xd'' against the
    second difference of xd). ``x_scale`` is the amplitude, ``w`` the fastest frequency."""
    h = 2e-7  # (w h)^2 / 6 ~ 1e-8 truncation at 2.8 krad/s; round-off far below
    tol = 1e-6
    for t in times:
        x, dx, ddx = reference_eval(t, r)
        xp, dxp, _ = reference_eval(t + h, r)
        xm, dxm, _ = reference_eval(t - h, r)
        assert (xp - xm) / (2 * h) == pytest.approx(dx, abs=tol * x_scale * w)
        assert (dxp - dxm) / (2 * h) == pytest.approx(ddx, abs=tol * x_scale * w**2)
        assert (xp - 2 * x + xm) / h**2 == pytest.approx(ddx, abs=1e-4 * x_scale * w**2)


def test_sine_derivatives_during_and_after_ramp() -> None:
    r = _ref(
        {
            "kind": "sine",
            "amplitude_um": 20.0,
            "freq_rad_s": 2500.0,
            "phase_rad": 0.3,
            "offset_um": 5.0,
            "ramp_s": 0.004,
            "start_s": 0.001,
        }
    )
    during = np.linspace(0.0011, 0.0049, 23)
    after = np.linspace(0.0051, 0.02, 17)
    _fd_check(r, np.concatenate([during, after]), 20e-6, 2500.0)


def test_sine_after_ramp_is_the_plain_sine() -> None:
    r = _ref(
        {
            "kind": "sine",
            "amplitude_um": 30.0,
            "freq_rad_s": 2630.0,
            "phase_rad": -0.5,
            "offset_um": 2.0,
            "ramp_s": 0.002,
            "start_s": 0.001,
        }
    )
    a, w, p = 30e-6, 2630.0, -0.5
    for t in (0.0031, 0.01, 0.0537):
        ph = w * (t - 0.001) + p
        x, dx, ddx = reference_eval(t, r)
        assert x == pytest.approx(2e-6 + a * math.sin(ph), abs=1e-18)
        assert dx == pytest.approx(a * w * math.cos(ph), rel=1e-12, abs=1e-15)
        assert ddx == pytest.approx(-a * w * w * math.sin(ph), rel=1e-12, abs=1e-12)


def test_sine_before_start_sits_at_offset() -> None:
    r = _ref(
        {
            "kind": "sine",
            "amplitude_um": 20.0,
            "offset_um": -7.0,
            "phase_rad": 1.0,
            "start_s": 0.003,
        }
    )
    for t in (0.0, 0.001, 0.0029999, 0.003):
        assert reference_eval(t, r) == pytest.approx((-7e-6, 0.0, 0.0), rel=1e-15, abs=0)
    # Just after the start the ramp (10 tau^3) keeps it within a hair of the offset.
    x, dx, ddx = reference_eval(0.003 + 1e-6, r)
    assert abs(x + 7e-6) < 1e-12
    assert abs(dx) < 1e-7
    assert abs(ddx) < 1e-1


def test_multisine_derivatives() -> None:
    comps = [
        {"amplitude_um": 10.0, "freq_rad_s": 1200.0, "phase_rad": 0.0},
        {"amplitude_um": 5.0, "freq_rad_s": 2800.0, "phase_rad": 1.1},
        {"amplitude_um": 2.0, "freq_rad_s": 2500.0, "phase_rad": -2.0},
    ]
    r = _ref({"kind": "multisine", "components": comps, "offset_um": 1.0, "ramp_s": 0.003})
    times = np.concatenate([np.linspace(1e-4, 2.9e-3, 15), np.linspace(3.1e-3, 0.02, 15)])
    _fd_check(r, times, 17e-6, 2800.0)
    # After the ramp: the plain sum of the three sines.
    t = 0.0123
    want = 1e-6 + sum(
        c["amplitude_um"] * 1e-6 * math.sin(c["freq_rad_s"] * t + c["phase_rad"]) for c in comps
    )
    assert reference_eval(t, r)[0] == pytest.approx(want, abs=1e-18)


def test_step_derivatives_and_end_values() -> None:
    r = _ref(
        {"kind": "step", "offset_um": 10.0, "target_um": 60.0, "ramp_s": 0.002, "start_s": 0.001}
    )
    # The transition is a quintic over 2 ms: its "frequency" is ~1/ramp; use 2 pi/ramp.
    w = 2 * math.pi / 0.002
    _fd_check(r, np.linspace(0.0011, 0.0029, 19), 50e-6, w)
    assert reference_eval(0.0, r) == pytest.approx((10e-6, 0.0, 0.0), rel=1e-15, abs=0)
    assert reference_eval(0.0035, r) == pytest.approx((60e-6, 0.0, 0.0), rel=1e-15, abs=0)
    x, dx, ddx = reference_eval(0.002, r)  # midpoint
    assert x == pytest.approx(35e-6, rel=1e-14)
    assert dx == pytest.approx(50e-6 * 1.875 / 0.002, rel=1e-14)  # span * 30/16 / ramp
    assert ddx == pytest.approx(0.0, abs=1e-12)


def test_hold() -> None:
    r = _ref({"kind": "hold", "offset_um": 42.0})
    for t in (0.0, 0.01, 5.0):
        assert reference_eval(t, r) == pytest.approx((42e-6, 0.0, 0.0), rel=1e-15, abs=0)


@pytest.mark.parametrize("d", [1e-3, 0.01, 2.0])
def test_smoothstep_values(d: float) -> None:
    assert smoothstep(-1.0, d) == (0.0, 0.0, 0.0)
    assert smoothstep(0.0, d) == (0.0, 0.0, 0.0)
    assert smoothstep(d, d) == (1.0, 0.0, 0.0)
    assert smoothstep(2 * d, d) == (1.0, 0.0, 0.0)
    r, dr, ddr = smoothstep(0.5 * d, d)
    assert r == pytest.approx(0.5, rel=1e-15)
    assert dr == pytest.approx(1.875 / d, rel=1e-14)  # 30 (1/2)^2 (1/2)^2
    assert ddr == pytest.approx(0.0, abs=1e-12 / d**2)
    r, dr, ddr = smoothstep(0.25 * d, d)
    # 10/64 - 15/256 + 6/1024 ; 30/16 * 9/16 ; 60 * 1/4 * 3/4 * 1/2
    assert r == pytest.approx(0.103515625, rel=1e-14)
    assert dr * d == pytest.approx(1.0546875, rel=1e-14)
    assert ddr * d * d == pytest.approx(5.625, rel=1e-14)


@pytest.mark.parametrize("d", [1e-3, 0.01, 2.0])
def test_smoothstep_is_c2(d: float) -> None:
    eps = 1e-7 * d
    for edge, value in ((0.0, 0.0), (d, 1.0)):
        for t in (edge - eps, edge + eps):
            r, dr, ddr = smoothstep(t, d)
            # Near an edge: |r - value| ~ 10 tau^3, |r'| ~ 30 tau^2 / d, |r''| ~ 60 tau / d^2
            # (plus a few ulp of rounding just below the end: r = 1 + 4.4e-16 there).
            assert abs(r - value) < 1e-15
            assert abs(dr) * d < 1e-12
            assert abs(ddr) * d * d < 1e-5
    # Inside, the derivatives match finite differences of the value.
    h = 1e-6 * d
    for tau in np.linspace(0.01, 0.99, 25):
        t = tau * d
        _, dr, ddr = smoothstep(t, d)
        rp, drp, _ = smoothstep(t + h, d)
        rm, drm, _ = smoothstep(t - h, d)
        assert (rp - rm) / (2 * h) * d == pytest.approx(dr * d, abs=1e-8)
        assert (drp - drm) / (2 * h) * d * d == pytest.approx(ddr * d * d, abs=1e-6)


# --- validation -----------------------------------------------------------------------


def _field_of(data: dict[str, Any], rate: float = RATE) -> str:
    with pytest.raises(ConfigError) as info:
        reference_array(build(Trajectory, data), rate)
    return info.value.field


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"kind": "triangle"}, "kind"),
        ({"amplitude_um": float("nan")}, "amplitude_um"),
        ({"amplitude_um": -1.0}, "amplitude_um"),
        ({"ramp_s": -0.01}, "ramp_s"),
        ({"ramp_s": 0.0}, "ramp_s"),
        ({"start_s": -1.0}, "start_s"),
        ({"kind": "multisine", "components": [{}] * 17}, "components"),
        ({"kind": "multisine", "components": []}, "components"),
        ({"kind": "multisine"}, "components"),
        ({"kind": "sine", "components": [{}]}, "components"),
        ({"kind": "hold", "components": [{}]}, "components"),
        (
            {"kind": "multisine", "components": [{"freq_rad_s": float("nan")}]},
            "components[0].freq_rad_s",
        ),
        (
            {"kind": "multisine", "components": [{}, {"amplitude_um": 600.0}]},
            "components[1].amplitude_um",
        ),
        ({"amplitude_um": 400.0, "offset_um": 200.0}, "amplitude_um"),  # peak 600 > 500 um
        ({"frequency": 2500.0}, "frequency"),  # unknown key
        # 2 pi 20000 / 8 = 15707.96 rad/s is the fastest allowed at 20 kHz.
        ({"freq_rad_s": 15800.0}, "freq_rad_s"),
        (
            {"kind": "multisine", "components": [{}, {"freq_rad_s": 16000.0}]},
            "components[1].freq_rad_s",
        ),
    ],
)
def test_invalid_trajectories_name_the_field(data: dict[str, Any], field: str) -> None:
    assert _field_of(data) == field


def test_samples_per_period_limit_depends_on_rate() -> None:
    r = reference_array(build(Trajectory, {"freq_rad_s": 15707.0}), RATE)
    assert r[R_HEADER + 1] == 15707.0
    # 2 pi 10000 / 8 = 7853.98 rad/s at 10 kHz
    assert _field_of({"freq_rad_s": 7900.0}, rate=10000.0) == "freq_rad_s"
    reference_array(build(Trajectory, {"freq_rad_s": 7850.0}), 10000.0)


def test_accepted_limits() -> None:
    build(Trajectory, {"kind": "multisine", "components": [{}] * 16})
    build(Trajectory, {"amplitude_um": 500.0})
    build(Trajectory, {"amplitude_um": 250.0, "offset_um": -250.0})
