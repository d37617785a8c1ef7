"""The controller configuration as the compiled kernels' gain array (layout C_*)."""

from __future__ import annotations

import math

import numpy as np

from rtctl.config import RtctlConfig
from rtctl.errors import ConfigError
from rtctl.kernels import layout
from rtctl.physics.model import HigherModeModel, ModalModel, modal_model
from rtctl.physics.simenv import expm
from rtctl.schema import replace

__all__ = ["gain_array", "notch_taps"]


def gain_array(cfg: RtctlConfig, model: ModalModel) -> np.ndarray:
    """Gains in SI tip units; b_hat = sqrt(b_min b_max) per the paper's section 3. With the
    real_beam design, its own lambda, Phi and h, and its constants after C_DESIGN."""
    g = cfg.controller
    lam, phi_mm_s, h = g.law_gains(cfg.model)
    c = np.zeros(layout.C_SIZE)
    c[layout.C_LAMBDA] = lam
    c[layout.C_K] = g.switching_gain_mm_s2 * 1e-3
    c[layout.C_PHI] = phi_mm_s * 1e-3
    c[layout.C_BHAT] = model.b_tip_m_s2_per_v * math.sqrt(g.b_min_ratio * g.b_max_ratio)
    c[layout.C_H] = h
    c[layout.C_VMIN] = cfg.limits.voltage_min_v
    c[layout.C_VMAX] = cfg.limits.voltage_max_v
    c[layout.C_DV] = cfg.limits.slew_v_per_s * cfg.loop.dt_s
    c[layout.C_DT] = cfg.loop.dt_s
    c[layout.C_DELAY] = cfg.loop.computation_delay_samples
    c[layout.C_LATENCY] = model.total_latency_samples
    c[layout.C_DESIGN] = layout.DESIGN_SINGLE_MODE
    c[layout.C_NFIR] = 1.0
    c[layout.C_FIR] = 1.0
    if g.design_for(cfg.model) == "real_beam":
        _real_beam(c, cfg, model)
    return c


def notch_taps(modes: tuple[HigherModeModel, ...], dt: float) -> np.ndarray:
    """The linear-phase FIR with exact zeros at the given modes' frequencies, DC gain 1
    (3 taps for one mode, 5 for two; [1] for none)."""
    taps = np.array([1.0])
    for mode in modes:
        taps = np.convolve(taps, [1.0, -2.0 * math.cos(mode.freq_rad_s * dt), 1.0])
    out: np.ndarray = taps / taps.sum()
    return out


def _real_beam(c: np.ndarray, cfg: RtctlConfig, model: ModalModel) -> None:
    """Design C3's constants: the higher-mode model's exact per-sample maps (modes 2 and 3
    of the controller's model), the notch at them, the identifier's and integral's gains."""
    rb = cfg.controller.real_beam
    dt = cfg.loop.dt_s
    wn = model.wn_rad_s
    c[layout.C_DESIGN] = layout.DESIGN_REAL_BEAM
    c[layout.C_LI] = rb.integral_gain_per_s2
    c[layout.C_KRES] = rb.resonant_gain_per_s
    tau = rb.stiffness_time_constant_s
    c[layout.C_ID_RATE] = dt / tau if tau > 0.0 else 0.0
    c[layout.C_ID_KMAX] = rb.stiffness_bound
    c[layout.C_ID_EMA] = dt / rb.sensitivity_time_constant_s
    c[layout.C_ID_L1] = 2.0 * (rb.identification_damping - 0.5 * model.mu_per_s / wn) * wn
    c[layout.C_ID_GATE] = round(rb.identification_start_s / dt)
    # Modes 2 and 3 always: a model that lists only mode 2 (as identification writes it)
    # gets mode 3 derived from its beam. Left out, mode 3 (46 krad/s, static ratio 0.019)
    # passes the 3-tap notch and the loop on a real beam is unstable (radius 1.01).
    modes_at_least = max(layout.C_HM_MAX + 1, cfg.model.mode_count)
    full = modal_model(replace(cfg.model, {"modes": modes_at_least}))
    modes = full.higher_modes[: layout.C_HM_MAX]
    c[layout.C_NHM] = len(modes)
    for j, mode in enumerate(modes):
        w, xi, b = mode.freq_rad_s, mode.damping_ratio, mode.b_tip_m_s2_per_v
        a = np.zeros((3, 3))
        a[0, 1] = 1.0
        a[1, 0] = -w * w
        a[1, 1] = -2.0 * xi * w
        a[1, 2] = b
        p = expm(a * dt)
        q = layout.C_HM + layout.C_HM_STRIDE * j
        c[q : q + 4] = p[:2, :2].ravel()
        c[q + 4 : q + 6] = p[:2, 2]
        c[q + 6] = 2.0 * xi * w
        c[q + 7] = w * w
        c[q + 8] = b
    taps = notch_taps(modes, dt)
    c[layout.C_NFIR] = len(taps)
    c[layout.C_GDELAY] = (len(taps) - 1) // 2
    c[layout.C_FIR : layout.C_FIR + len(taps)] = taps
    latency = model.total_latency_samples
    horizon = math.ceil(latency) + c[layout.C_GDELAY] + cfg.loop.computation_delay_samples + 2
    if horizon > min(layout.O_HIST_N, layout.O_RB_RING_N):
        raise ConfigError(
            "model.sensor.latency_samples",
            f"the real_beam design compensates latency + notch delay + output delay up to "
            f"{min(layout.O_HIST_N, layout.O_RB_RING_N) - 2} samples: {latency:g} + "
            f"{c[layout.C_GDELAY]:g} + "
            f"{cfg.loop.computation_delay_samples} is too long",
        )
