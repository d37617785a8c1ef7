"""The one decorator every compiled kernel uses.

nopython + nogil so the paced loop can run a whole tick with the GIL released; cache so a
daemon restart does not recompile; error_model="numpy" so a division by zero gives inf/NaN
(which the safety checks catch) instead of a Python exception that nopython code cannot
raise cheaply, and without the per-division zero test.
"""

from __future__ import annotations

from typing import Any

import numba

__all__ = ["kernel"]


def kernel(fn: Any) -> Any:
    """Compile ``fn`` as an rtctl kernel."""
    return numba.njit(cache=True, nogil=True, error_model="numpy")(fn)
