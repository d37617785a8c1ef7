"""What an identification leaves behind: the parameter file, the points, the report.

The parameter file is a model TOML ([actuator], [dynamics]): ``rtctl sim --model``,
``rtctl run --model`` and ``rtctl serve --model`` take it as the controller's model, and
``rtctl sim --plant`` as a plant. It keeps the [actuator] the fit used, because the input
gain b comes from it and the fitted damping is only right together with that b. The fit's
figures go in comments at its top, so the file says where it came from.

The points file is CSV, one measured steady state per row, so a fit can be redone
(``rtctl identify --fit-only``) without driving the actuator again.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path
from typing import Any

from rtctl.config import ModelConfig, load_model
from rtctl.errors import ConfigError
from rtctl.ident.fit import FitResult
from rtctl.ident.sweep import MeasuredPoint
from rtctl.physics.model import modal_model
from rtctl.schema import replace, to_dict

__all__ = [
    "fitted_model",
    "read_points",
    "sensor_latency_samples",
    "write_model",
    "write_points",
    "write_report",
]

_POINT_FIELDS = [f.name for f in dataclasses.fields(MeasuredPoint)]
_REQUIRED_COLUMNS = ("freq_rad_s", "voltage_v", "applied_v", "amplitude_um", "lag_rad")
# (low, high, low included) per column; any other column: [0, inf)
_RANGES = {
    "freq_rad_s": (0.0, 1e5, False),
    "voltage_v": (0.0, 1e4, False),
    "applied_v": (0.0, 1e4, False),
    "amplitude_um": (0.0, 5000.0, False),
    "lag_rad": (-math.pi, math.pi, True),
    "mode": (1.0, 2.0, True),
}


def fitted_model(base: ModelConfig, fit: FitResult, delay_samples: int = 0) -> ModelConfig:
    """``base`` with the fitted dynamics, in the modal units of the configuration
    (tip coefficients times phi1(l)^2 or ^4), a fitted input gain as a scaled e31, the
    fitted mode 2 as ``modes`` >= 2 and the first ``[[higher_modes]]`` entry, and the
    sensor's latency: the fitted total minus the loop's own output delay
    (``delay_samples``, loop.computation_delay_samples), which the controller adds itself;
    validated like any model file."""
    phi = modal_model(base).tip_mode_phi_l
    p = fit.params
    dyn = {
        "natural_freq_rad_s": p.wn_rad_s,
        "damping_ratio": p.xi,
        "k1_modal": p.k1_per_s2_m2 * phi**2,
        "k2_modal": p.k2_per_s2_m4 * phi**4,
        "mu1_modal": p.mu1_per_s_m2 * phi**2,
    }
    over: dict[str, Any] = {"dynamics": dyn}
    if fit.gain_ratio != 1.0:
        # b = phi1(l) Mp phi1'(l) with Mp = Y e31 (tp + tb): e31 enters nothing else (eps33
        # is reported only), so scaling it carries the fitted gain exactly.
        over["actuator"] = {"e31_c_m2": base.actuator.e31_c_m2 * fit.gain_ratio}
    over["sensor"] = {"latency_samples": sensor_latency_samples(fit, delay_samples)}
    if fit.mode2_fitted and fit.mode2 is not None:
        m2 = {
            "freq_rad_s": fit.mode2.freq_rad_s,
            "damping_ratio": fit.mode2.damping_ratio,
            "static_tip_ratio": fit.mode2.static_tip_ratio,
        }
        rest = [to_dict(h) for h in base.higher_modes[1:]]
        over["modes"] = max(2, base.mode_count)
        over["higher_modes"] = [m2, *rest]
    return replace(base, over, "identified")


def sensor_latency_samples(fit: FitResult, delay_samples: int) -> float:
    """What the model file's [sensor] latency_samples says: the fitted total latency in
    samples less the loop's output delay, within the schema's [0, 8] (a slightly
    negative figure, noise about 0, is written as 0)."""
    return min(max(fit.latency_s / fit.dt_s - delay_samples, 0.0), 8.0)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, int):
        return str(v)
    return json.dumps(v)  # a TOML basic string is a JSON string


def write_model(path: Path, model: ModelConfig, header: list[str]) -> None:
    """The model as TOML, with ``header`` as comment lines; read back to check it."""
    lines = [f"# {h}" if h else "#" for h in header]
    doc = to_dict(model)
    scalars = {k: v for k, v in doc.items() if not isinstance(v, dict | list | tuple)}
    if scalars:
        lines.append("")
        lines += [f"{k} = {_toml_value(v)}" for k, v in scalars.items()]
    for section, values in doc.items():
        if isinstance(values, dict):
            lines += ["", f"[{section}]"]
            lines += [f"{k} = {_toml_value(v)}" for k, v in values.items()]
        elif isinstance(values, list | tuple):
            for entry in values:
                lines += ["", f"[[{section}]]"]
                lines += [f"{k} = {_toml_value(v)}" for k, v in entry.items()]
    path.write_text("\n".join(lines) + "\n")
    if load_model(path) != model:
        raise ConfigError(str(path), "the written model does not read back identically")


def write_points(path: Path, points: list[MeasuredPoint]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(_POINT_FIELDS)
        for p in points:
            w.writerow([repr(getattr(p, f)) for f in _POINT_FIELDS])


def read_points(path: Path) -> list[MeasuredPoint]:
    """Points written by ``write_points`` (extra columns ignored, optional ones defaulted);
    a malformed file names its line and column."""
    try:
        fh = path.open(newline="", encoding="utf-8-sig")  # a spreadsheet's BOM is no column
    except FileNotFoundError:
        raise ConfigError(str(path), "file not found") from None
    with fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise ConfigError(str(path), "no points (a header and one row per point expected)")
    missing = [c for c in _REQUIRED_COLUMNS if c not in rows[0]]
    if missing:
        raise ConfigError(str(path), f"missing column(s) {', '.join(missing)}")
    types = {f.name: f.type for f in dataclasses.fields(MeasuredPoint)}
    out = []
    for n, row in enumerate(rows, start=2):
        values: dict[str, Any] = {}
        for name in _POINT_FIELDS:
            raw = row.get(name)
            if raw is None or raw == "":
                if name in _REQUIRED_COLUMNS:
                    raise ConfigError(f"{path}:{n}:{name}", "empty: a number is required")
                continue
            try:
                values[name] = int(raw) if types[name] in (int, "int") else float(raw)
            except ValueError:
                raise ConfigError(f"{path}:{n}:{name}", f"{raw!r} is not a number") from None
            lo, hi, closed = _RANGES.get(name, (0.0, math.inf, True))
            x = values[name]
            if not (math.isfinite(x) and (lo <= x if closed else lo < x) and x <= hi):
                bracket = "[" if closed else "("
                raise ConfigError(
                    f"{path}:{n}:{name}", f"{raw!r}: allowed {bracket}{lo:g}, {hi:g}]"
                )
        defaults = {f: 0.0 for f in ("settle_s", "amplitude_spread", "lag_spread_rad")}
        defaults |= {"peak_um": values["amplitude_um"], "residual_um": 0.0}
        out.append(MeasuredPoint(**{**defaults, **values}))
    return out


def write_report(path: Path, doc: dict[str, Any]) -> None:
    """JSON; a non-finite figure (an undetermined standard error) becomes null."""
    from rtctl.physics.sim import json_safe

    path.write_text(json.dumps(json_safe(doc), indent=2, allow_nan=False) + "\n")
