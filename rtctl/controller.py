"""The controller configuration as the compiled kernels' gain array (layout C_*)."""

from __future__ import annotations

import math

import numpy as np

from rtctl.config import RtctlConfig
from rtctl.kernels.layout import (
    C_BHAT,
    C_DELAY,
    C_DT,
    C_DV,
    C_H,
    C_K,
    C_LAMBDA,
    C_LATENCY,
    C_PHI,
    C_SIZE,
    C_VMAX,
    C_VMIN,
)
from rtctl.model import ModalModel

__all__ = ["gain_array"]


def gain_array(cfg: RtctlConfig, model: ModalModel) -> np.ndarray:
    """Gains in SI tip units; b_hat = sqrt(b_min b_max) per the paper's section 3."""
    g = cfg.controller
    c = np.zeros(C_SIZE)
    c[C_LAMBDA] = g.lambda_rad_s
    c[C_K] = g.switching_gain_mm_s2 * 1e-3
    c[C_PHI] = g.boundary_layer_mm_s * 1e-3
    c[C_BHAT] = model.b_tip_m_s2_per_v * math.sqrt(g.b_min_ratio * g.b_max_ratio)
    c[C_H] = g.observer_gain_rad_s
    c[C_VMIN] = cfg.limits.voltage_min_v
    c[C_VMAX] = cfg.limits.voltage_max_v
    c[C_DV] = cfg.limits.slew_v_per_s * cfg.loop.dt_s
    c[C_DT] = cfg.loop.dt_s
    c[C_DELAY] = cfg.loop.computation_delay_samples
    c[C_LATENCY] = model.total_latency_samples
    return c
