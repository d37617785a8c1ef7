import sys
sys.path.insert(0, "bench")
import robustness as R
from rtctl.physics.margins import loop_margins
from rtctl.physics.reference import Trajectory
from rtctl.config import load_config, load_model
plant = load_model("examples/plant-real-beam.toml")
rows = [int(r) for r in sys.argv[1].split(",")]
for spec in sys.argv[2:]:
    rb = dict((k, float(v)) for k, v in (kv.split("=") for kv in spec.split(",")))
    cfg = load_config({"model": {"modes": 3, "sensor": {"latency_samples": 2.0}}, "controller": {"real_beam": rb}})
    out = []
    for i in rows:
        a, w, _ = R.TABLE3[i]
        m = loop_margins(cfg, Trajectory(amplitude_um=a, freq_rad_s=w), plant, points=2)
        out.append(f"{a:g}: r {m.spectral_radius:.4f} DM {m.delay_margin_samples:.2f} PM {m.phase_margin_deg:.1f} GM {m.gain_margin_db:.1f} Ms {m.peak_sensitivity:.2f}")
    print(spec, " | ".join(out), flush=True)
