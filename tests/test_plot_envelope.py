"""rtctl.data.plot: the whole-record view as a per-period envelope (issue 15, "Displays").

Drawn sample by sample, seconds of a 20 kHz sine fill the whole-record panels solid;
the view now shows each signal's min and max per reference period, filled, with the
per-period RMS error. The signals are synthetic: a cosine of 50 samples a period
(2.5 ms at 20 kHz), so its samples hit +A and -A exactly.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rtctl.data.plot import ENVELOPE_WINDOW_S, period_envelope, period_rms, plot_record

DT_S = 5e-5  # 20 kHz
SAMPLES_PER_PERIOD = 50
PERIOD_S = SAMPLES_PER_PERIOD * DT_S  # 2.5 ms
W_RAD_S = 2 * math.pi / PERIOD_S  # 2513.27 rad/s


def _stepped_cosine(periods: int, step_at: int, a1: float, a2: float) -> tuple[np.ndarray, ...]:
    """(t_s, values): amplitude a1 for the first ``step_at`` periods, a2 after."""
    t_s = np.arange(periods * SAMPLES_PER_PERIOD) * DT_S
    amp = np.where(np.arange(t_s.size) < step_at * SAMPLES_PER_PERIOD, a1, a2)
    return t_s, amp * np.cos(W_RAD_S * t_s)


def test_envelope_is_the_amplitude_per_period_and_shows_the_step() -> None:
    t_s, x = _stepped_cosine(periods=20, step_at=12, a1=1.0, a2=3.0)
    t_mid_s, lo, hi = period_envelope(t_s, x, PERIOD_S)
    expected_amp = np.r_[np.full(12, 1.0), np.full(8, 3.0)]
    assert t_mid_s.size == lo.size == hi.size == 20
    np.testing.assert_allclose(hi, expected_amp, atol=1e-3)
    np.testing.assert_allclose(lo, -expected_amp, atol=1e-3)
    np.testing.assert_allclose(t_mid_s, (np.arange(20) + 0.5) * PERIOD_S, rtol=1e-12)
    assert hi[11] == pytest.approx(1.0, abs=1e-3) and hi[12] == pytest.approx(3.0, abs=1e-3)


def test_rms_per_period_is_amplitude_over_root_two() -> None:
    t_s, x = _stepped_cosine(periods=20, step_at=12, a1=1.0, a2=3.0)
    t_mid_s, rms = period_rms(t_s, x, PERIOD_S)
    expected = np.r_[np.full(12, 1.0), np.full(8, 3.0)] / math.sqrt(2)
    np.testing.assert_allclose(rms, expected, rtol=1e-9)
    np.testing.assert_allclose(t_mid_s, period_envelope(t_s, x, PERIOD_S)[0])


def test_a_gap_leaves_its_periods_empty() -> None:
    t_s, x = _stepped_cosine(periods=10, step_at=10, a1=2.0, a2=2.0)
    keep = (t_s < 4 * PERIOD_S - DT_S / 2) | (t_s >= 6 * PERIOD_S - DT_S / 2)
    _, lo, hi = period_envelope(t_s[keep], x[keep], PERIOD_S)
    assert np.isnan(lo[4:6]).all() and np.isnan(hi[4:6]).all()
    np.testing.assert_allclose(np.delete(hi, [4, 5]), 2.0, atol=1e-3)
    _, rms = period_rms(t_s[keep], x[keep], PERIOD_S)
    assert np.isnan(rms[4:6]).all()


def test_a_period_of_zero_is_refused() -> None:
    t_s, x = _stepped_cosine(periods=2, step_at=2, a1=1.0, a2=1.0)
    with pytest.raises(ValueError, match=r"period 0\.0 s"):
        period_envelope(t_s, x, 0.0)


# --- the figure --------------------------------------------------------------------------

RECORD_PERIODS = 400  # 1 s at 20 kHz: 20000 samples
AMPLITUDE_UM = 20.0


def _record() -> dict[str, np.ndarray]:
    t_s = np.arange(RECORD_PERIODS * SAMPLES_PER_PERIOD) * DT_S
    xd_m = AMPLITUDE_UM * 1e-6 * np.sin(W_RAD_S * t_s)
    y_m = 1.01 * xd_m
    return {
        "t_s": t_s,
        "xd_m": xd_m,
        "y_m": y_m,
        "u_v": 0.1 * np.cos(W_RAD_S * t_s),
        "v_hat_m_s": np.gradient(y_m, t_s),
    }


def _figure_of(monkeypatch: pytest.MonkeyPatch, **kwargs: Any) -> Any:
    """plot_record's figure, caught as it is saved (the PNG is written too)."""
    figure = pytest.importorskip("matplotlib.figure")
    saved: list[Any] = []
    real = figure.Figure.savefig

    def spy(self: Any, *args: Any, **kw: Any) -> None:
        saved.append(self)
        real(self, *args, **kw)

    monkeypatch.setattr(figure.Figure, "savefig", spy)
    out = plot_record(**kwargs)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(saved) == 1
    return saved[0]


def _column(fig: Any, view: str) -> list[Any]:
    """The four panels, (a) to (d), of the column whose (a) title names ``view``."""
    grid = [ax for ax in fig.axes if ax.get_subplotspec() is not None]  # not the % axes
    col = next(
        ax.get_subplotspec().colspan.start
        for ax in grid
        if "(a)" in ax.get_title(loc="left") and view in ax.get_title(loc="left")
    )
    panels = [ax for ax in grid if ax.get_subplotspec().colspan.start == col]
    return sorted(panels, key=lambda ax: ax.get_subplotspec().rowspan.start)


def test_whole_record_is_drawn_as_envelope_and_the_zoom_as_samples(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    collections = pytest.importorskip("matplotlib.collections")
    traj = {"kind": "sine", "amplitude_um": AMPLITUDE_UM, "freq_rad_s": W_RAD_S, "ramp_s": 0.0}
    fig = _figure_of(
        monkeypatch,
        path_or_columns=_record(),
        out_png=tmp_path / "fig.png",
        meta={"trajectory": traj},
    )
    whole = _column(fig, "whole record")
    zoom = _column(fig, "last 5 periods")
    assert len(whole) == 4 and len(zoom) == 4
    assert "min to max per period" in whole[0].get_title(loc="left")
    for ax in whole:
        fills = [c for c in ax.collections if isinstance(c, collections.PolyCollection)]
        assert fills, ax.get_title(loc="left")
        sizes = [len(line.get_xdata()) for line in ax.get_lines()]
        # one point a period (the axhline at 0 has 2), not the 20000 samples
        assert max(sizes, default=0) <= RECORD_PERIODS + 1, (ax.get_title(loc="left"), sizes)
    assert any(len(line.get_xdata()) == RECORD_PERIODS for line in whole[1].get_lines())  # RMS
    for ax in zoom:
        assert not any(isinstance(c, collections.PolyCollection) for c in ax.collections)
        sizes = [len(line.get_xdata()) for line in ax.get_lines()]
        assert max(sizes) >= ZOOM_SAMPLES, (ax.get_title(loc="left"), sizes)


ZOOM_SAMPLES = 5 * SAMPLES_PER_PERIOD


def test_without_a_period_the_envelope_window_is_fixed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cols = _record()
    n = cols["t_s"].size
    cols["xd_m"] = np.where(np.arange(n) < n // 3, 0.0, AMPLITUDE_UM * 1e-6)  # a step
    cols["y_m"] = cols["xd_m"].copy()
    fig = _figure_of(monkeypatch, path_or_columns=cols, out_png=tmp_path / "step.png")
    (a, *_) = _column(fig, "whole record")
    assert f"min to max per {ENVELOPE_WINDOW_S * 1e3:g} ms" in a.get_title(loc="left")
    windows = math.ceil(n * DT_S / ENVELOPE_WINDOW_S)
    assert max(len(line.get_xdata()) for line in a.get_lines()) == windows
