"""Read-only parameter arrays frozen into tuples for the inner loop.

Inside a compiled loop, every call that passes an array makes numba count references on it
(atomic increments and decrements, ~14 per tick here) and pass it as a 7-word struct. A
tuple of floats carries no reference count and lives in registers, and ``p[M_WN2]`` with
a constant index compiles the same for both. The loop therefore freezes the parameters it
only reads (model, gains) once, before its first tick; kernels accept either form.
"""

from __future__ import annotations

import numpy as np

from rtctl.kernels.jit import kernel
from rtctl.kernels.layout import C_SIZE, M_SIZE

__all__ = ["freeze_gains", "freeze_model"]

# The literal tuples below must list every index: a new layout entry must be added here.
assert M_SIZE == 6, "freeze_model lists M_SIZE entries"
assert C_SIZE == 45, "freeze_gains lists C_SIZE entries"


@kernel
def freeze_model(m: np.ndarray) -> tuple[float, float, float, float, float, float]:
    """The model array (layout M_*) as a tuple."""
    return (m[0], m[1], m[2], m[3], m[4], m[5])


@kernel
def freeze_gains(c: np.ndarray) -> tuple[float, ...]:
    """The gain array (layout C_*) as a tuple."""
    return (
        c[0],
        c[1],
        c[2],
        c[3],
        c[4],
        c[5],
        c[6],
        c[7],
        c[8],
        c[9],
        c[10],
        c[11],
        c[12],
        c[13],
        c[14],
        c[15],
        c[16],
        c[17],
        c[18],
        c[19],
        c[20],
        c[21],
        c[22],
        c[23],
        c[24],
        c[25],
        c[26],
        c[27],
        c[28],
        c[29],
        c[30],
        c[31],
        c[32],
        c[33],
        c[34],
        c[35],
        c[36],
        c[37],
        c[38],
        c[39],
        c[40],
        c[41],
        c[42],
        c[43],
        c[44],
    )
