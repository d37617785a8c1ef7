"""Human-readable reports of the model, a simulation and a paced run (the CLI's text output)."""

from __future__ import annotations

import math
from pathlib import Path

from rtctl.config import ModelConfig, RtctlConfig
from rtctl.engine.runner import RunReport
from rtctl.physics.model import ModalModel
from rtctl.physics.reference import Trajectory
from rtctl.physics.sim import SimConfig, SimResult
from rtctl.schema import to_dict

__all__ = ["format_model", "format_run", "format_sim"]


def format_model(cfg: ModelConfig, m: ModalModel) -> str:
    """The Table 1 inputs, the identified coefficients and every derived constant, with units."""
    a, d = cfg.actuator, cfg.dynamics
    gap = 100.0 * (m.omega1_theory_rad_s / m.wn_rad_s - 1.0)
    rows = [
        "actuator (Table 1)",
        f"  length l                 {a.length_mm:g} mm",
        f"  width Y                  {a.width_mm:g} mm",
        f"  PZT / shim thickness     {a.piezo_thickness_mm:g} / {a.shim_thickness_mm:g} mm",
        f"  PZT / shim density       {a.piezo_density_kg_m3:g} / {a.shim_density_kg_m3:g} kg/m^3",
        f"  c11E / cb                {a.piezo_modulus_gpa:g} / {a.shim_modulus_gpa:g} GPa",
        f"  e31                      {a.e31_c_m2:g} C/m^2",
        f"  eps33                    {a.eps33_nf_m:g} nF/m  (not used by the model)",
        "dynamics (eq. 21, modal coordinate q in m kg^0.5)",
        f"  wn (measured, used)      {d.natural_freq_rad_s:g} rad/s",
        f"  omega1 (Table 1 beam)    {m.omega1_theory_rad_s:.1f} rad/s  ({gap:+.1f} % vs measured)",
        f"  damping ratio xi         {d.damping_ratio:g}  (assumed; mu = {m.mu_per_s:.4g} 1/s)",
        f"  k1                       {d.k1_modal:.4g} 1/(s^2 m^2 kg)",
        f"  k2                       {d.k2_modal:.4g} 1/(s^2 m^4 kg^2)",
        f"  mu1                      {d.mu1_modal:.4g} 1/(s m^2 kg)",
        "derived",
        f"  bending stiffness CIe    {m.bending_stiffness_n_m2:.6g} N m^2",
        f"  mass per length rhoAe    {m.mass_per_length_kg_m:.6g} kg/m"
        f"  (beam {m.beam_mass_kg * 1e3:.4g} g)",
        f"  eta1                     {m.mode_norm_eta1:.6g} kg^-0.5",
        f"  phi1(l)                  {m.tip_mode_phi_l:.6g} kg^-0.5  (tip m per unit q)",
        f"  phi1'(l)                 {m.tip_slope_dphi_l:.6g} m^-1 kg^-0.5",
        f"  Mp                       {m.coupling_mp:.6g} N m/V",
        f"  mpi                      {m.modal_input_mpi:.6g} m kg^0.5 s^-2 V^-1",
        f"  b (tip)                  {m.b_tip_m_s2_per_v:.6g} m/s^2 per V",
        f"  static tip deflection    {m.static_tip_um_per_v:.4g} um/V",
        f"  linear resonant gain     {m.resonant_tip_um_per_v:.4g} um/V"
        f"  (Q = {1 / (2 * m.damping_ratio):g})",
        f"  1 um tip                 q = {m.q_from_tip_um(1.0):.6g} m kg^0.5",
        f"  fold of the model        {m.fold_tip_um:.4g} um  (trajectories allowed up to "
        f"{m.valid_excursion_um:.4g} um)",
        "tip-coordinate coefficients (x'' = -(mu + mu1 x^2) x' - wn^2 x - k1 x^3 - k2 x^5 + b V)",
        f"  mu1                      {m.mu1_tip_per_s_m2:.6g} 1/(s m^2)",
        f"  k1                       {m.k1_tip_per_s2_m2:.6g} 1/(s^2 m^2)",
        f"  k2                       {m.k2_tip_per_s2_m4:.6g} 1/(s^2 m^4)",
        *_mode_rows(m),
        *_sensor_rows(m),
    ]
    return "\n".join(rows)


def _mode_rows(m: ModalModel) -> list[str]:
    """The plant's bending modes: mode 1 (eq. 21) and each linear higher mode."""
    n = 1 + len(m.higher_modes)
    rows = [
        f"modes ({n}; tip = x1 + sum x_j, x_j'' = -2 xi_j w_j x_j' - w_j^2 x_j + b_j V)",
        f"  mode 1 (eq. 21)          {m.wn_rad_s:.6g} rad/s, xi {m.damping_ratio:g}, "
        f"static {m.static_tip_um_per_v:.4g} um/V, b {m.b_tip_m_s2_per_v:.6g} m/s^2 per V",
    ]
    if not m.higher_modes:
        rows.append("  higher modes             none (modes = 1: the single-mode plant)")
        return rows
    for h in m.higher_modes:
        rows += [
            f"  mode {h.index} ({h.source})".ljust(27)
            + f"{h.freq_rad_s:.6g} rad/s (beam formula {h.freq_theory_rad_s:.6g} rad/s), "
            f"xi {h.damping_ratio:g}",
            f"    static tip ratio       {h.static_tip_ratio:+.4g} of mode 1's; b "
            f"{h.b_tip_m_s2_per_v:.6g} m/s^2 per V ({h.b_tip_m_s2_per_v / m.b_tip_m_s2_per_v:.4g}"
            " x mode 1's)",
        ]
        if h.source == "derived":
            rows.append(
                f"    phi{h.index}(l), phi{h.index}'(l)".ljust(27)
                + f"{h.tip_mode_phi_l:.6g} kg^-0.5, {h.tip_slope_dphi_l:.6g} m^-1 kg^-0.5"
            )
    total = 1.0 + sum(h.static_tip_ratio for h in m.higher_modes)
    rows.append(
        f"  static tip, all modes    {m.static_tip_um_per_v * total:.4g} um/V "
        f"({total:.4f} x mode 1's)"
    )
    return rows


def _sensor_rows(m: ModalModel) -> list[str]:
    """When the sensor's value was taken ([sensor])."""
    n = m.moving_average_values
    return [
        "sensor timing ([sensor]; value at sample k = mean of the tip over N values ending at "
        "k - L)",
        f"  latency L                {m.sensor_latency_samples:g} samples",
        f"  moving average N         {n} value{'s' if n != 1 else ''}  "
        f"(mean age (N - 1)/2 = {0.5 * (n - 1):g} samples)",
        f"  total mean age           {m.total_latency_samples:g} samples",
    ]


def format_sim(
    cfg: RtctlConfig, traj: Trajectory, sim: SimConfig, plant: Path | str | None, r: SimResult
) -> str:
    """One screen: what ran, then the paper's metrics over the steady-state window."""
    m = r.metrics
    amp = traj.amplitude_for_metric_um()
    what = (
        f"{traj.kind} {traj.amplitude_um:g} um at {traj.freq_rad_s:g} rad/s"
        if traj.kind == "sine"
        else f"{traj.kind} (amplitude {amp:g} um)"
    )
    ticks = r.trace.shape[0]
    lim = cfg.limits
    rows = [
        f"rtctl sim: {what}, {sim.seconds:g} s = {ticks} ticks at {cfg.loop.rate_hz:g} Hz, "
        f"computation delay {cfg.loop.computation_delay_samples} sample(s)",
        f"plant: {plant if plant else 'the controller model itself (exact model)'}, "
        f"{_plant_timing(cfg, sim, r)}; "
        f"sensor {sim.sensor.resolution_nm:g} nm, noise {sim.sensor.noise_nm_rms:g} nm rms; "
        f"disturbance {sim.disturbance.amplitude_v:g} V",
        f"steady-state window {m.window_start_s:.4f}-{m.window_end_s:.4f} s"
        + (f" ({m.window_periods:.1f} periods)" if m.window_periods else ""),
        f"tracking error      peak {m.peak_error_pct:.3f} %   rms {m.rms_error_pct:.3f} %"
        f"   (of {amp:g} um; peak {m.peak_error_nm:.1f} nm, rms {m.rms_error_nm:.1f} nm)",
        f"velocity estimate   peak {m.peak_velocity_error_pct:.3f} %   rms "
        f"{m.rms_velocity_error_pct:.3f} %   (of peak velocity)",
        f"voltage             peak {m.peak_voltage_v:.2f} V (run), {m.peak_voltage_steady_v:.2f} V "
        f"(steady); largest step {m.max_step_v:.3f} V/sample; limits "
        f"[{lim.voltage_min_v:g}, {lim.voltage_max_v:g}] V",
        f"limits acted       clamped {m.clamped_samples}, slew-limited {m.slewed_samples}, "
        f"non-finite input or state {m.fault_samples} of {ticks} samples",
    ]
    return "\n".join(rows)


def _plant_timing(cfg: RtctlConfig, sim: SimConfig, r: SimResult) -> str:
    """The simulated plant's modes, sensor timing, output delay and amplifier, from the
    plant description the run used (``r.meta["plant"]``; the controller's model if absent)."""
    plant = r.meta.get("plant") or to_dict(cfg.model)
    modes = max(int(plant.get("modes", 1)), 1 + len(plant.get("higher_modes") or ()))
    sensor = plant.get("sensor") or {}
    latency = float(sensor.get("latency_samples", 0.0))
    average = int(sensor.get("moving_average_values", 1))
    delay = cfg.loop.computation_delay_samples
    bw = sim.amplifier_bandwidth_hz
    return ", ".join(
        [
            f"{modes} mode{'s' if modes != 1 else ''}",
            f"sensor latency {latency:g} sample{'s' if latency != 1 else ''}",
            "no moving average"
            if average == 1
            else f"moving average {average} values (mean age "
            f"{latency + 0.5 * (average - 1):g} samples)",
            f"output delay {delay} sample{'s' if delay != 1 else ''}",
            f"amplifier bandwidth {bw:g} Hz" if bw > 0 else "ideal amplifier",
        ]
    )


def _opt(value: float | None, unit: str) -> str:
    return "-" if value is None else f"{value:.2f} {unit}"


def format_run(
    cfg: RtctlConfig, traj: Trajectory, seconds: float, driver: str, r: RunReport
) -> str:
    """One screen: the RT setup obtained, the loop's timing, trips and the tracking."""
    st = r.stats
    period_us = 1e6 / cfg.loop.rate_hz
    got = [d["name"] for d in r.realtime if d["ok"]]
    rows = [
        f"rtctl run: {traj.kind} on driver {driver!r}, {seconds:g} s at {cfg.loop.rate_hz:g} Hz "
        f"({st.ticks} ticks in {st.elapsed_s:.3f} s; loop compiled in {r.compile_s:.1f} s)",
        "realtime: got " + (", ".join(got) if got else "nothing"),
        *[f"  lacks {lack}" for lack in r.realtime_lacks],
        f"lateness (wake - slot start)  p50 {st.late_p50_us:.1f}  p99 {st.late_p99_us:.1f}  "
        f"p99.9 {st.late_p999_us:.1f}  max {st.late_max_us:.1f} us",
        f"compute per tick              p50 {st.compute_p50_us:.2f}  p99 {st.compute_p99_us:.2f}"
        f"  max {st.compute_max_us:.1f} us (budget {period_us:g} us)",
        *(
            [
                f"sample to output            mean {st.sample_age_mean_us:.1f}  "
                f"max {st.sample_age_max_us:.1f} us"
            ]
            if math.isfinite(st.sample_age_max_us)
            else []
        ),
        f"deadlines   missed {st.missed} ticks ({100 * st.missed_fraction:.3f} % of slots), "
        f"skipped {st.skipped_slots} slots, longest run {st.max_consecutive_missed}",
        f"telemetry   {r.telemetry_rows} rows, {r.telemetry_gaps} gaps, "
        f"{st.telemetry_dropped} dropped",
        f"state       {r.status.state}; trip: {r.status.trip_reason}"
        + (f" at tick {r.status.trip_tick}" if r.status.trip_reason != "none" else ""),
    ]
    faults = r.extra.get("faults") or []
    if faults:
        rows.append(
            "faults      "
            + ", ".join(
                f"{f['kind']} at tick {f['at_tick']} for {f['length']}"
                + (f" ({f['value_us']:g} us each)" if f["kind"] == "stall" else "")
                for f in faults
            )
        )
    if r.peaks is not None:
        p = r.peaks
        true_x = f"{p.true_peak_um:.2f} um" if p.true_peak_um is not None else "unknown"
        true_v = f", true {p.true_peak_v:.2f} V" if p.true_peak_v is not None else ""
        rows.append(
            f"peaks       true |x| {true_x} (limit {cfg.limits.position_limit_um:g} um), "
            f"sampled |y| {_opt(p.sampled_peak_um, 'um')}; "
            f"output |u| {_opt(p.peak_output_v, 'V')}{true_v}"
        )
    if r.tracking is not None:
        t = r.tracking
        rows.append(
            f"tracking    peak {t.peak_pct:.3f} %  rms {t.rms_pct:.3f} % of "
            f"{traj.amplitude_for_metric_um():g} um (measured position, last "
            f"{t.window_periods:.0f} periods; peak {t.peak_nm:.0f} nm)"
        )
    return "\n".join(rows)
