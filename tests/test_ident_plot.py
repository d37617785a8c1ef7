"""rtctl.ident.plot: the identification figures, from synthetic steady states and a real fit.

The points are the harmonic balance's own steady states of the default beam, swept
upwards in voltage at each frequency as the rig's sweep does (so 2512 and 2580 rad/s
jump to the upper branch at 3 V and 1.5 V): no paced loop, no sleeping.
"""

from __future__ import annotations

import importlib
import math
import sys
from pathlib import Path

import numpy as np
import pytest

import rtctl.ident
from rtctl.config import ModelConfig
from rtctl.data.plot import PlotError
from rtctl.data.record import MissingDependencyError
from rtctl.ident.config import IdentifyConfig
from rtctl.ident.fit import FitResult, fit_model
from rtctl.ident.harmonic import TipParams, response
from rtctl.ident.sweep import MeasuredPoint
from rtctl.physics.model import modal_model

FREQS_RAD_S = (2512.0, 2580.0, 2637.0, 2680.0, 2736.0)
VOLTS = (0.5, 1.5, 3.0)
NAMES = ["amplitude.png", "phase.png", "amplitude_vs_voltage.png"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def points() -> list[MeasuredPoint]:
    p = TipParams.of(modal_model(ModelConfig()))
    out = []
    for w in FREQS_RAD_S:
        near: float | None = None
        for v in VOLTS:
            amp_m, lag_rad = response(p, w, v, near_m=near)
            near = amp_m
            out.append(
                MeasuredPoint(
                    freq_rad_s=w,
                    voltage_v=v,
                    applied_v=0.998 * v,  # the hold's gain, as the sweep reports it
                    amplitude_um=amp_m * 1e6,
                    lag_rad=lag_rad,
                    settle_s=0.04,
                    amplitude_spread=5e-4,
                    lag_spread_rad=5e-4,
                    peak_um=amp_m * 1e6 * 1.005,
                    residual_um=0.02,
                )
            )
    return out


@pytest.fixture(scope="module")
def fit(points: list[MeasuredPoint]) -> FitResult:
    return fit_model(points, modal_model(ModelConfig()), IdentifyConfig())


def test_writes_the_three_figures(
    points: list[MeasuredPoint], fit: FitResult, tmp_path: Path
) -> None:
    pytest.importorskip("matplotlib")
    image = pytest.importorskip("matplotlib.image")
    from rtctl.ident.plot import plot_identification

    written = plot_identification(points, fit, tmp_path)

    assert written == [tmp_path / n for n in NAMES]
    for path in written:
        assert path.read_bytes()[:8] == PNG_MAGIC, path
        height_px, width_px = image.imread(path).shape[:2]
        assert width_px > 300 and height_px > 300, (path, width_px, height_px)


def test_curves_hold_every_branch_of_the_jump_and_no_spurious_one(fit: FitResult) -> None:
    from rtctl.ident.plot import _curves

    w = np.linspace(2490.0, 2570.0, 400)
    cap_m = 2.0 * 92e-6  # twice the largest point (3 V at 2512 rad/s)
    curves = _curves(fit.params, w, np.full(w.size, 1.5), cap_m)
    lower, upper, unstable = curves[:, 0] * 1e6
    three = np.isfinite(unstable)
    assert three.sum() > 10  # the 1.5 V jump lies in 2513-2544 rad/s
    with np.errstate(invalid="ignore"):
        assert np.all(lower[three] < unstable[three]) and np.all(unstable[three] < upper[three])
    # Each stable line is cut where its branch ends, rather than drawn across the jump.
    assert np.isnan(lower).any() and np.isnan(upper).any()
    # A branch beyond the cap (a root of the quintic far outside the data) is left out.
    low_cap_m = 60e-6
    capped = _curves(fit.params, np.linspace(2386.0, 2873.0, 400), np.full(400, 3.0), low_cap_m)
    assert np.nanmax(capped[:, 0]) <= low_cap_m and np.isfinite(capped[0, 0]).sum() > 100
    linear = _curves(fit.linear, w, np.full(w.size, 1.5), math.inf)
    assert np.isnan(linear[2, 0]).all() and np.isfinite(linear[0, 0]).all()


def test_refuses_a_missing_directory_and_no_points(
    points: list[MeasuredPoint], fit: FitResult, tmp_path: Path
) -> None:
    from rtctl.ident.plot import plot_identification

    with pytest.raises(PlotError, match="not a directory"):
        plot_identification(points, fit, tmp_path / "absent")
    with pytest.raises(PlotError, match="no measured points"):
        plot_identification([], fit, tmp_path)


def test_without_matplotlib_it_imports_and_says_what_to_install(
    points: list[MeasuredPoint], fit: FitResult, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # None in sys.modules makes every import of the name fail, already imported or not.
    for name in [m for m in sys.modules if m == "matplotlib" or m.startswith("matplotlib.")]:
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    monkeypatch.delitem(sys.modules, "rtctl.ident.plot", raising=False)
    monkeypatch.setattr(rtctl.ident, "plot", None, raising=False)

    fresh = importlib.import_module("rtctl.ident.plot")  # no ImportError at import time
    with pytest.raises(MissingDependencyError, match=r"rtctl\[plot\]"):
        fresh.plot_identification(points, fit, tmp_path)
    assert list(tmp_path.iterdir()) == []
