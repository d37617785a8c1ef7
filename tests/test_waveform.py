"""The ``waveform`` trajectory: an uploaded period played as its periodic cubic spline.

Error bounds used below, for samples of A sin(w t), N per period, theta = w h = 2 pi / N:

* value and first derivative: the classic cubic-spline bounds (Hall and Meyer 1976),
  |e| <= 5/384 h^4 |f''''| and |e'| <= 1/24 h^3 |f''''|, i.e. 5 theta^4 / 384 and
  theta^3 / 24 relative to A and A w (1.2e-6 and 3.9e-5 at N = 64);
* second derivative: for a sampled sinusoid the circulant system is solved by the
  sinusoid itself, so the knot values are M_i = -w^2 y_i g exactly with
  g = 6 (1 - cos theta) / (theta^2 (2 + cos theta)) = 1 + theta^2/12 + O(theta^4); S'' is
  linear between knots, so the relative error is at most about g - 1 (8.0e-4 at N = 64).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from rtctl.config import RtctlConfig
from rtctl.errors import ConfigError
from rtctl.kernels.layout import R_KIND, R_WAVE, R_WAVE_MAX, R_WAVE_N, R_WAVE_PERIOD, REF_WAVE
from rtctl.kernels.reference import reference_eval
from rtctl.physics.reference import Trajectory, periodic_spline_m, reference_array
from rtctl.physics.sim import SimConfig, simulate
from rtctl.schema import build, describe, replace

RATE = 20000.0
W = 2500.0
PERIOD = 2 * math.pi / W
AMP_UM = 20.0


def _sine_samples(n: int, amp_um: float = AMP_UM) -> tuple[float, ...]:
    return tuple(amp_um * math.sin(2 * math.pi * i / n) for i in range(n))


def _wave(samples: tuple[float, ...], **extra: Any) -> Trajectory:
    data = {"kind": "waveform", "samples_um": list(samples), "period_s": PERIOD, "ramp_s": 1e-3}
    return build(Trajectory, {**data, **extra})


def _eval(r: np.ndarray, times: np.ndarray) -> np.ndarray:
    return np.array([reference_eval(float(t), r) for t in times])


def test_the_array_holds_the_samples_and_their_spline() -> None:
    traj = _wave(_sine_samples(64))
    r = reference_array(traj, RATE)
    assert r[R_KIND] == REF_WAVE
    assert r[R_WAVE_N] == 64
    assert r[R_WAVE_PERIOD] == PERIOD
    y = np.array(_sine_samples(64)) * 1e-6
    np.testing.assert_array_equal(r[R_WAVE : R_WAVE + 64], y)
    m = r[R_WAVE + R_WAVE_MAX : R_WAVE + R_WAVE_MAX + 64]
    theta = 2 * math.pi / 64
    g = 6 * (1 - math.cos(theta)) / (theta**2 * (2 + math.cos(theta)))
    np.testing.assert_allclose(m, -(W**2) * g * y, rtol=0, atol=1e-12 * W**2 * 20e-6)
    # The cyclic tridiagonal system itself, for an arbitrary waveform.
    rng = np.random.default_rng(1)
    y = rng.normal(size=37)
    h = 1e-3 / 37
    m = periodic_spline_m(y, 1e-3)
    lhs = h / 6 * np.roll(m, 1) + 2 * h / 3 * m + h / 6 * np.roll(m, -1)
    rhs = (np.roll(y, -1) - 2 * y + np.roll(y, 1)) / h
    np.testing.assert_allclose(lhs, rhs, rtol=1e-12, atol=1e-12 * np.max(np.abs(rhs)))


@pytest.mark.parametrize("n", [32, 64, 256])
def test_a_sampled_sine_is_reproduced_with_its_derivatives(n: int) -> None:
    r = reference_array(_wave(_sine_samples(n)), RATE)
    a = AMP_UM * 1e-6
    t = 2e-3 + np.linspace(0.0, PERIOD, 1999)  # after the 1 ms ramp, off the knots too
    got = _eval(r, t)
    theta = 2 * math.pi / n
    g = 6 * (1 - math.cos(theta)) / (theta**2 * (2 + math.cos(theta)))
    e0 = np.max(np.abs(got[:, 0] - a * np.sin(W * t))) / a
    e1 = np.max(np.abs(got[:, 1] - a * W * np.cos(W * t))) / (a * W)
    e2 = np.max(np.abs(got[:, 2] + a * W**2 * np.sin(W * t))) / (a * W**2)
    assert e0 < 5 * theta**4 / 384  # measured theta^4 / 384: 2.4e-7 at n = 64
    assert e1 < theta**3 / 24  # measured theta^3 / 125: 7.6e-6 at n = 64
    assert e2 < 1.001 * (g - 1)  # 8.0e-4 at n = 64: the knots' M_i are the worst points
    if n == 64:
        assert e0 < 1e-6 and e1 < 1e-4


def test_the_waveform_is_periodic() -> None:
    r = reference_array(_wave(_sine_samples(50, 30.0), offset_um=5.0), RATE)
    for t in np.linspace(2e-3, 2e-3 + PERIOD, 37):
        here = reference_eval(float(t), r)
        for k in (1, 7, 400):
            there = reference_eval(float(t + k * PERIOD), r)
            assert there[0] == pytest.approx(here[0], abs=1e-9 * 30e-6)
            assert there[1] == pytest.approx(here[1], abs=1e-7 * 30e-6 * W)
            assert there[2] == pytest.approx(here[2], abs=1e-5 * 30e-6 * W**2)


def _square(n: int = 64, amp_um: float = AMP_UM) -> tuple[float, ...]:
    return tuple(amp_um if i < n // 2 else -amp_um for i in range(n))


@pytest.mark.parametrize("samples", [_sine_samples(16), _square()])
def test_the_spline_is_c2_across_every_knot(samples: tuple[float, ...]) -> None:
    n = len(samples)
    r = reference_array(_wave(samples), RATE)
    h = PERIOD / n
    start = 2e-3 - (2e-3 % h) + h  # a knot after the ramp (knots are at k h from t = 0)
    m_max = float(np.max(np.abs(r[R_WAVE + R_WAVE_MAX : R_WAVE + R_WAVE_MAX + n])))
    d3 = 2 * m_max / h  # bounds |S'''|: S'' is linear between knots
    eps = 1e-9 * h
    fd = 1e-3 * h
    for i in range(n + 1):
        knot = start + i * h
        left = reference_eval(knot - eps, r)
        right = reference_eval(knot + eps, r)
        # One-sided limits agree: value, slope and curvature (S''' may jump).
        assert right[0] == pytest.approx(left[0], abs=1e-12 * 20e-6 + 2 * eps * 10.0)
        assert right[1] == pytest.approx(left[1], abs=2 * eps * m_max + 1e-9 * m_max * h)
        assert right[2] == pytest.approx(left[2], abs=2 * eps * d3 + 1e-9 * m_max)
        # And the derivatives are those of the value, straddling the knot.
        xp, dxp, _ = reference_eval(knot + fd, r)
        xm, dxm, _ = reference_eval(knot - fd, r)
        x0, dx0, ddx0 = reference_eval(knot, r)
        assert (xp - xm) / (2 * fd) == pytest.approx(dx0, abs=1e-5 * m_max * h)
        assert (dxp - dxm) / (2 * fd) == pytest.approx(ddx0, abs=2e-3 * m_max)
        assert (xp - 2 * x0 + xm) / fd**2 == pytest.approx(ddx0, abs=1e-2 * m_max)


def test_a_square_waveform_stays_within_its_declared_peak() -> None:
    traj = _wave(_square())
    peak = traj.peak_um()
    lo, hi = traj.wave_extent_um()
    assert peak > AMP_UM  # the spline through a square overshoots its samples
    assert hi == pytest.approx(-lo, rel=1e-9)  # this square is odd-symmetric
    r = reference_array(traj, RATE)
    dense = _eval(r, 2e-3 + np.linspace(0.0, PERIOD, 64 * 500 + 1))[:, 0] * 1e6
    true_max = float(np.max(np.abs(dense)))
    assert true_max <= peak  # never beyond what peak_um declared
    assert peak - true_max < 1e-3 * AMP_UM  # and the allowance is small
    assert true_max > AMP_UM * 1.05  # a real overshoot, which max |sample| alone misses
    assert traj.amplitude_for_metric_um() == AMP_UM  # (max - min) / 2 of the samples
    assert traj.fundamental_rad_s() == pytest.approx(W, rel=1e-15)
    assert _wave(_square(amp_um=10.0), offset_um=30.0).peak_field() == "offset_um"


def _field_of(data: dict[str, Any], rate: float = RATE, path: str = "") -> str:
    with pytest.raises(ConfigError) as info:
        reference_array(build(Trajectory, data, path), rate, path)
    return info.value.field


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"kind": "waveform"}, "samples_um"),  # no samples
        ({"kind": "waveform", "samples_um": [1.0, 2.0, 3.0]}, "samples_um"),
        ({"kind": "waveform", "samples_um": [1.0] * 1025}, "samples_um"),
        ({"kind": "waveform", "samples_um": [1.0, float("nan"), 2.0, 3.0]}, "samples_um"),
        ({"kind": "waveform", "samples_um": [1.0, float("inf"), 2.0, 3.0]}, "samples_um"),
        ({"kind": "waveform", "samples_um": [0.0, 600.0, 0.0, 0.0]}, "samples_um"),
        ({"kind": "waveform", "samples_um": [0.0, True, 0.0, 0.0]}, "samples_um"),
        ({"kind": "waveform", "samples_um": "1 2 3 4"}, "samples_um"),
        ({"kind": "waveform", "samples_um": [400.0, -400.0] * 4, "offset_um": 200.0}, "samples_um"),
        ({"kind": "sine", "samples_um": [1.0, 2.0, 3.0, 4.0]}, "samples_um"),
        ({"kind": "hold", "samples_um": [1.0, 2.0, 3.0, 4.0]}, "samples_um"),
        ({"kind": "waveform", "samples_um": [1.0] * 8, "components": [{}]}, "components"),
        ({"kind": "waveform", "samples_um": [1.0] * 8, "period_s": 0.0}, "period_s"),
        # 8 samples per period at 20 kHz: 0.4 ms is the shortest period allowed.
        ({"kind": "waveform", "samples_um": [1.0] * 8, "period_s": 3.9e-4}, "period_s"),
    ],
)
def test_invalid_waveforms_name_the_field(data: dict[str, Any], field: str) -> None:
    assert _field_of(data) == field
    assert _field_of(data, path="trajectory") == f"trajectory.{field}"


def test_the_period_limit_depends_on_the_rate() -> None:
    data = {"kind": "waveform", "samples_um": [1.0, -1.0] * 2, "period_s": 4e-4}
    reference_array(build(Trajectory, data), RATE)  # exactly 8 samples per period
    assert _field_of(data, rate=10000.0) == "period_s"
    with pytest.raises(ConfigError, match=r"allowed \[0\.0008, 3600\] s"):
        reference_array(build(Trajectory, data), 10000.0)


def test_the_sample_list_error_names_the_allowed_range_and_length() -> None:
    with pytest.raises(ConfigError) as info:
        build(Trajectory, {"kind": "waveform", "samples_um": [1.0, 2.0]})
    assert "2 values" in info.value.reason
    assert "4 to 1024 finite numbers in [-500, 500] um" in info.value.reason
    with pytest.raises(ConfigError) as info:
        build(Trajectory, {"kind": "waveform", "samples_um": [1.0, 2.0, float("nan"), 4.0]})
    assert "element [2] = nan" in info.value.reason
    rows = {name: allowed for name, allowed, _ in describe(Trajectory)}
    assert rows["samples_um"].startswith("a list of 4 to 1024 finite numbers in [-500, 500] um")


def test_records_round_trip_with_and_without_samples() -> None:
    sine = build(Trajectory, {"samples_um": []})  # empty: none given, as in to_dict()
    assert sine.samples_um == () and replace(sine, {}) == sine
    wave = _wave(_square())
    assert replace(wave, {}) == wave
    assert replace(wave, {"offset_um": 1.0}).samples_um == wave.samples_um


def test_a_directly_constructed_waveform_is_validated_too() -> None:
    with pytest.raises(ConfigError) as info:
        Trajectory(kind="waveform", samples_um=(1.0, math.nan, 0.0, 0.0))
    assert info.value.field == "samples_um"
    traj = Trajectory(kind="waveform", samples_um=(1, 2, 3, 4))  # ints are numbers too
    assert traj.samples_um == (1.0, 2.0, 3.0, 4.0)
    assert all(type(v) is float for v in traj.samples_um)
    assert build(Trajectory, {"kind": "waveform", "samples_um": [0] * 1024}).peak_um() == 0.0


def test_the_offline_closed_loop_tracks_a_sampled_sine() -> None:
    """20 um from 64 samples of sin(2500 t): the loop tracks the spline as it tracks the
    analytic sine (0.06 % peak with the exact model)."""
    traj = _wave(_sine_samples(64), ramp_s=0.01)
    result = simulate(RtctlConfig(), traj, SimConfig(seconds=0.1))
    m = result.metrics
    assert m.window_periods >= 10
    assert m.peak_error_pct < 0.5
    sine = simulate(RtctlConfig(), Trajectory(amplitude_um=20.0, freq_rad_s=W), SimConfig())
    assert m.peak_error_pct < 3 * sine.metrics.peak_error_pct + 0.05
