"""The tracking figures of a paced run compare each sample with the reference at the
time it was measured (rtctl.engine.runner): the record's reference, ``age_s`` back.

With a fractional declared latency (2.5 samples on the Ethernet laser) that time falls
between the record's samples; interpolated linearly there, a 20 um sine at 2500 rad/s
misses by 39 nm, which read as tracking error (0.2 % peak of a beam that tracked
exactly). Failed before the cubic interpolation: peak 0.195 %.
"""

from __future__ import annotations

import numpy as np
import pytest

from rtctl.engine.runner import _tracking
from rtctl.kernels import layout
from rtctl.physics.metrics import reference_earlier
from rtctl.physics.reference import Trajectory

DT_S = 50e-6
SINE = Trajectory(amplitude_um=20.0, freq_rad_s=2500.0)


def _exact_rows(age_samples: float, seconds: float = 0.3) -> np.ndarray:
    """Telemetry of a beam that tracks exactly: TEL_T is the sample's time plus the
    declared latency, TEL_XD the reference then, TEL_Y the reference at the sample."""
    n = round(seconds / DT_S)
    rows = np.zeros((n, layout.TEL_SIZE))
    sample_t = np.arange(n) * DT_S - age_samples * DT_S + 0.5 * DT_S
    w = SINE.freq_rad_s
    rows[:, layout.TEL_SEQ] = np.arange(n)
    rows[:, layout.TEL_T] = sample_t + age_samples * DT_S
    rows[:, layout.TEL_XD] = 20e-6 * np.sin(w * rows[:, layout.TEL_T])
    rows[:, layout.TEL_Y] = 20e-6 * np.sin(w * sample_t)
    return rows


@pytest.mark.parametrize("age_samples", [2.5, 0.4, 3.0])
def test_an_exact_beam_reads_as_exact_at_any_declared_age(age_samples: float) -> None:
    rows = _exact_rows(age_samples)
    figures = _tracking(rows, SINE, 0.3, 0, age_samples * DT_S)
    assert figures is not None
    assert figures.peak_nm < 1.0, figures  # linear: 39 nm at 2.5, 33 nm at 0.4


def test_the_reference_earlier_falls_back_where_times_repeat() -> None:
    """A sample served twice gives two rows of one time: those points are linear, not a
    division by zero, and the rest stays cubic."""
    t = np.arange(100) * DT_S
    t[50] = t[49]
    xd = np.sin(2500.0 * t)
    out = reference_earlier(t, xd, 0.5 * DT_S)
    assert np.all(np.isfinite(out))
    exact = np.sin(2500.0 * (t - 0.5 * DT_S))
    assert np.max(np.abs(out - exact)[60:]) < 2e-5  # linear: 2e-3 of the amplitude


def test_ticks_without_a_used_sample_are_left_out() -> None:
    """A stale sample's tick has no reference (NaN) in telemetry: the figures are over the
    samples the loop used. Failed before: one such row in the window made them NaN (as
    tests/test_rig_ethernet_loop.py saw on a clean clone)."""
    rows = _exact_rows(2.5)
    rows[5000:5003, layout.TEL_XD] = np.nan
    figures = _tracking(rows, SINE, 0.3, 0, 2.5 * DT_S)
    assert figures is not None
    assert figures.peak_nm < 1.0, figures
    assert figures.samples >= 1900, figures
