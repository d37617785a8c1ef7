"""Delay margin, phase margin, peak sensitivity and radius of the real_beam tick on plant
R for the five rows (rtctl.physics.margins, 8 points per period)."""
import sys
from rtctl.config import load_config, load_model
from rtctl.physics.margins import loop_margins
from rtctl.physics.reference import Trajectory
TABLE3 = ((20.0, 2500.0), (30.0, 2630.0), (40.0, 2700.0), (60.0, 2800.0), (95.0, 2500.0))
cfg = load_config({"model": {"modes": 3, "sensor": {"latency_samples": 2.0}}})
plant = load_model("examples/plant-real-beam.toml")
for a, w in TABLE3:
    m = loop_margins(cfg, Trajectory(amplitude_um=a, freq_rad_s=w), plant)
    print(f"{a:g} um @ {w:g}: stable {m.stable} DM {m.delay_margin_samples:.2f} PM {m.phase_margin_deg:.1f}"
          f" GM {m.gain_margin_db:.1f} dB Ms {m.peak_sensitivity:.2f} radius {m.spectral_radius:.4f}", flush=True)
