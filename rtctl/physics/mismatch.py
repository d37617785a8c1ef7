"""Model-mismatch scenarios: a plant that differs from the controller's model by stated ratios.

Robustness claims are only as good as the mismatch they were tested against, so the
scenario is a record that benchmarks print and tests reuse.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from dataclasses import dataclass

from rtctl.config import ModelConfig
from rtctl.schema import num, replace

__all__ = ["DECLARED", "Mismatch", "corners", "mismatched_plant"]


@dataclass(frozen=True)
class Mismatch:
    """Relative errors of the true plant against the model (+0.2 = 20 % larger)."""

    k1: float = num(0.0, ge=-0.9, le=10)
    k2: float = num(0.0, ge=-0.9, le=10)
    mu1: float = num(0.0, ge=-0.9, le=10)
    wn: float = num(0.0, ge=-0.5, le=0.5)
    mpi: float = num(0.0, ge=-0.9, le=10, doc="applied through e31, which mpi is linear in")

    def label(self) -> str:
        parts = [f"{n} {getattr(self, n) * 100:+.0f}%" for n in ("k1", "k2", "mu1", "wn", "mpi")]
        return ", ".join(parts)


# The scenario bench/tracking.py quotes: the minimum bounds, in the corner that
# was worst for the three lowest in-range trajectories: a stiffer (wn +3 %, less
# softening), less damped, more weakly coupled plant than the model.
DECLARED = Mismatch(k1=-0.2, k2=-0.2, mu1=-0.2, wn=0.03, mpi=-0.1)


def mismatched_plant(model: ModelConfig, mm: Mismatch) -> ModelConfig:
    """The plant that is ``mm`` away from ``model``."""
    d, a = model.dynamics, model.actuator
    return replace(
        model,
        {
            "dynamics": {
                "k1_modal": d.k1_modal * (1 + mm.k1),
                "k2_modal": d.k2_modal * (1 + mm.k2),
                "mu1_modal": d.mu1_modal * (1 + mm.mu1),
                "natural_freq_rad_s": d.natural_freq_rad_s * (1 + mm.wn),
            },
            "actuator": {"e31_c_m2": a.e31_c_m2 * (1 + mm.mpi)},
        },
    )


def corners(k: float = 0.2, wn: float = 0.03, mpi: float = 0.1) -> Iterator[Mismatch]:
    """All 32 sign combinations of the bounds (k for k1, k2, mu1)."""
    for s in itertools.product((-1.0, 1.0), repeat=5):
        yield Mismatch(k1=s[0] * k, k2=s[1] * k, mu1=s[2] * k, wn=s[3] * wn, mpi=s[4] * mpi)
