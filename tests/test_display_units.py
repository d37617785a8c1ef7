"""`rtctl identify`'s printed parameters and its figures' titles: one set of quantities.

Issue 15 ("Displays"): the summary printed modal k1 and mu1 (as model.toml holds them,
unit unsaid) while the titles gave the tip coefficients (k1 / phi1(l)^2): two numbers a
factor phi1(l)^2 apart for one fit. Both now give model.toml's [model.dynamics], unit
spelled. The fit is of the harmonic balance's own steady states of the default beam
(no paced loop).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest

from rtctl.cli.identify import _format
from rtctl.config import Dynamics, ModelConfig, load_config
from rtctl.ident import plot as ident_plot
from rtctl.ident.config import IdentifyConfig
from rtctl.ident.harmonic import TipParams, response
from rtctl.ident.run import Identification, fit_points
from rtctl.ident.sweep import MeasuredPoint
from rtctl.physics.model import modal_model
from rtctl.schema import describe

FREQS_RAD_S = (2512.0, 2580.0, 2637.0, 2680.0, 2736.0)
VOLTS = (0.5, 1.5, 3.0)
_NUMBER = r"[-+]?\d+(?:\.\d*)?(?:e[-+]?\d+)?"


def _points() -> list[MeasuredPoint]:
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
                    applied_v=v,
                    amplitude_um=amp_m * 1e6,
                    lag_rad=lag_rad,
                    settle_s=0.04,
                    amplitude_spread=5e-4,
                    lag_spread_rad=5e-4,
                    peak_um=amp_m * 1e6,
                    residual_um=0.02,
                )
            )
    return out


@pytest.fixture(scope="module")
def ident(tmp_path_factory: pytest.TempPathFactory) -> Identification:
    out = tmp_path_factory.mktemp("ident")
    return fit_points(load_config(None), IdentifyConfig(), _points(), out, plots=False)


def _printed(ident: Identification, short: str) -> tuple[float, str]:
    """(value, unit) of the summary line for parameter ``short``."""
    text = _format({"files": {k: str(v) for k, v in ident.files.items()}, **ident.report})
    line = next(s for s in text.splitlines() if s.startswith(f"  {short} "))
    m = re.match(rf"  {short}\s+({_NUMBER}) (1/\([^)]*\))", line)
    assert m, line
    return float(m.group(1)), m.group(2)


def _titled(title: str, short: str) -> tuple[float, str]:
    m = re.search(rf"\b{short} = ({_NUMBER}) (1/\([^)]*\))", title)
    assert m, title
    return float(m.group(1)), m.group(2)


@pytest.mark.parametrize(
    ("short", "key", "unit"),
    [("k1", "k1_modal", "1/(s^2 m^2 kg)"), ("mu1", "mu1_modal", "1/(s m^2 kg)")],
)
def test_printed_line_and_title_give_the_same_value_and_unit(
    ident: Identification, short: str, key: str, unit: str
) -> None:
    title = ident_plot._title(ident.fit, "steady-state amplitude", ident.report["dynamics"])
    printed = _printed(ident, short)
    assert printed == _titled(title, short)
    # ... and it is model.toml's modal figure, not the tip one (k1 / phi1(l)^2)
    written = ident.report["dynamics"][key]
    assert printed[1] == unit
    assert printed[0] == pytest.approx(written, rel=1e-4)
    tip = getattr(ident.fit.params, "k1_per_s2_m2" if short == "k1" else "mu1_per_s_m2")
    assert abs(printed[0] - tip) > 0.5 * abs(tip)  # phi1(l)^2 apart: not the tip figure


def test_the_units_are_the_schemas() -> None:
    allowed = {name: text for name, text, _ in describe(Dynamics)}
    for key, unit in ident_plot.MODAL_UNITS.items():
        assert allowed[key].endswith(f" {unit}" if unit else ")"), (key, allowed[key])


def test_plot_identification_titles_with_the_given_dynamics(
    ident: Identification, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("matplotlib")
    titles: list[str] = []
    real = ident_plot._title

    def spy(*args: Any) -> str:
        titles.append(real(*args))
        return titles[-1]

    monkeypatch.setattr(ident_plot, "_title", spy)
    dyn = ident.report["dynamics"]
    ident_plot.plot_identification(ident.points, ident.fit, tmp_path, dyn)
    assert len(titles) == 3
    for title in titles:
        assert _titled(title, "k1") == _printed(ident, "k1")
        assert _titled(title, "mu1") == _printed(ident, "mu1")
