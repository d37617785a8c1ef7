"""The parameter set the paced loop takes at a tick boundary (payload layout P_*).

Python keeps the whole desired state (mode, arming, references, gains) and publishes all of
it on every change: the loop then never depends on having seen an earlier update. One-shot
requests (clear the trip, reset the statistics) and "this reference is new" are counters
the loop compares with the last value it saw, so a request is never lost when two
publishes land between two ticks.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from rtctl.engine.shm import ParamSlot
from rtctl.errors import ConfigError
from rtctl.kernels import layout
from rtctl.protocol.codes import MODE_NAMES, mode_code

__all__ = ["LoopParams", "ParamState"]


@dataclass
class ParamState:
    """What the loop should be doing (Python's side; ``payload`` is the loop's view)."""

    mode: int
    armed: bool
    ref: np.ndarray  # position reference (R_SIZE)
    vref: np.ndarray  # open-loop voltage reference (R_SIZE)
    gains: np.ndarray  # C_SIZE
    blend_s: float = 0.0
    clear_seq: int = 0
    reset_seq: int = 0
    ref_seq: int = 0
    vref_seq: int = 0

    def payload(self) -> np.ndarray:
        p = np.zeros(layout.P_SIZE)
        p[layout.P_MODE] = self.mode
        p[layout.P_ARMED] = 1.0 if self.armed else 0.0
        p[layout.P_CLEAR_SEQ] = self.clear_seq
        p[layout.P_RESET_SEQ] = self.reset_seq
        p[layout.P_BLEND_S] = self.blend_s
        p[layout.P_REF_SEQ] = self.ref_seq
        p[layout.P_VREF_SEQ] = self.vref_seq
        p[layout.P_REF : layout.P_REF + layout.R_SIZE] = self.ref
        p[layout.P_GAINS : layout.P_GAINS + self.gains.shape[0]] = self.gains
        p[layout.P_VREF : layout.P_VREF + layout.R_SIZE] = self.vref
        return p


def _from_applying_tick(ref: np.ndarray) -> np.ndarray:
    """A copy of ``ref`` that starts at the tick that applies it (R_T0 < 0)."""
    out = ref.copy()
    out[layout.R_T0] = -1.0
    return out


class LoopParams:
    """The desired state plus the slot it is published through (a new one unless given:
    rtctl.engine.arrays.LoopArrays allocates the loop's); thread-safe."""

    def __init__(self, state: ParamState, slot: ParamSlot | None = None) -> None:
        self.state = state
        self.slot = slot if slot is not None else ParamSlot(layout.P_SIZE, "params")
        self._lock = threading.Lock()

    def publish(self) -> int:
        """Publish the current state; the sequence number the loop will acknowledge."""
        with self._lock:
            return self.slot.publish(self.state.payload())

    def set_reference(self, ref: np.ndarray, blend_s: float) -> int:
        """A new position reference, starting at the tick that applies it."""
        with self._lock:
            self.state.ref = _from_applying_tick(ref)
            self.state.ref_seq += 1
            return self._publish_blended(blend_s)

    def set_voltage_reference(
        self, vref: np.ndarray, blend_s: float, start_s: float | None = None
    ) -> int:
        """A new open-loop voltage reference, starting at the tick that applies it, or
        counted from the loop time ``start_s`` (a sine rescaled in place keeps its phase)."""
        if start_s is None:
            vref = _from_applying_tick(vref)
        else:
            vref = vref.copy()
            vref[layout.R_T0] = start_s
        with self._lock:
            self.state.vref = vref
            self.state.vref_seq += 1
            return self._publish_blended(blend_s)

    def _publish_blended(self, blend_s: float) -> int:
        """Publish, the loop blending into the reference just counted new over blend_s."""
        self.state.blend_s = blend_s
        return self.slot.publish(self.state.payload())

    def set_gains(self, gains: np.ndarray) -> int:
        with self._lock:
            self.state.gains = gains.copy()
            return self.slot.publish(self.state.payload())

    def set_mode(self, mode: str) -> int:
        try:
            code = mode_code(mode)
        except ValueError:
            raise ConfigError("mode", f"{mode!r}; allowed: {', '.join(MODE_NAMES)}") from None
        with self._lock:
            self.state.mode = code
            return self.slot.publish(self.state.payload())

    def set_armed(self, armed: bool) -> int:
        with self._lock:
            self.state.armed = armed
            return self.slot.publish(self.state.payload())

    def clear_trip(self) -> int:
        with self._lock:
            self.state.clear_seq += 1
            return self.slot.publish(self.state.payload())

    def reset_stats(self) -> int:
        with self._lock:
            self.state.reset_seq += 1
            return self.slot.publish(self.state.payload())
