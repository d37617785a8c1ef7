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
from rtctl.kernels.layout import (
    MODE_CLOSED_LOOP,
    MODE_OFF,
    MODE_OPEN_LOOP,
    P_ARMED,
    P_BLEND_S,
    P_CLEAR_SEQ,
    P_GAINS,
    P_MODE,
    P_REF,
    P_REF_SEQ,
    P_RESET_SEQ,
    P_SIZE,
    P_VREF,
    P_VREF_SEQ,
    R_SIZE,
    R_T0,
)

__all__ = ["MODES", "LoopParams", "ParamState"]

MODES = {"off": MODE_OFF, "open_loop": MODE_OPEN_LOOP, "closed_loop": MODE_CLOSED_LOOP}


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
        p = np.zeros(P_SIZE)
        p[P_MODE] = self.mode
        p[P_ARMED] = 1.0 if self.armed else 0.0
        p[P_CLEAR_SEQ] = self.clear_seq
        p[P_RESET_SEQ] = self.reset_seq
        p[P_BLEND_S] = self.blend_s
        p[P_REF_SEQ] = self.ref_seq
        p[P_VREF_SEQ] = self.vref_seq
        p[P_REF : P_REF + R_SIZE] = self.ref
        p[P_GAINS : P_GAINS + self.gains.shape[0]] = self.gains
        p[P_VREF : P_VREF + R_SIZE] = self.vref
        return p


class LoopParams:
    """The desired state plus the slot it is published through; thread-safe."""

    def __init__(self, state: ParamState) -> None:
        self.state = state
        self.slot = ParamSlot(P_SIZE, "params")
        self._lock = threading.Lock()

    def publish(self) -> int:
        """Publish the current state; the sequence number the loop will acknowledge."""
        with self._lock:
            return self.slot.publish(self.state.payload())

    def set_reference(self, ref: np.ndarray, blend_s: float) -> int:
        """A new position reference, starting at the tick that applies it."""
        with self._lock:
            ref = ref.copy()
            ref[R_T0] = -1.0
            self.state.ref = ref
            self.state.blend_s = blend_s
            self.state.ref_seq += 1
            return self.slot.publish(self.state.payload())

    def set_voltage_reference(self, vref: np.ndarray, blend_s: float) -> int:
        with self._lock:
            vref = vref.copy()
            vref[R_T0] = -1.0
            self.state.vref = vref
            self.state.blend_s = blend_s
            self.state.vref_seq += 1
            return self.slot.publish(self.state.payload())

    def set_gains(self, gains: np.ndarray) -> int:
        with self._lock:
            self.state.gains = gains.copy()
            return self.slot.publish(self.state.payload())

    def set_mode(self, mode: str) -> int:
        if mode not in MODES:
            raise ConfigError("mode", f"{mode!r}; allowed: {', '.join(MODES)}")
        with self._lock:
            self.state.mode = MODES[mode]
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
