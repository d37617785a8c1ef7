"""The ``[identify]`` section: the sweep grid, the steady-state test, the fit's limits.

The record lives in rtctl.config (the configuration aggregates it, and a layer imports only
the layers below it); it is re-exported here, where identification has always found it.
"""

from __future__ import annotations

from rtctl.config import PAPER_AMPLITUDES_V, PAPER_FREQS_RAD_S, IdentifyConfig

__all__ = ["PAPER_AMPLITUDES_V", "PAPER_FREQS_RAD_S", "IdentifyConfig"]
