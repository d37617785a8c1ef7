"""How fast is the compiled closed loop, and how close to hand-written C?

The 20 kHz loop has a 50 us budget per sample and the offline studies run many simulated
seconds, so both the per-tick cost and the compile/cache-load time matter. This script
measures, on the machine it runs on:

* ns per tick of rtctl.kernels.closedloop.closed_loop (sensor ring push and lookup,
  reference, RK4 observer, SMC, limits, output record and delay queue, 4-substep RK4 beam,
  trace row), with the arrays built exactly as rtctl.physics.sim.simulate builds them (default
  config: the single-mode beam, ideal amplifier, no sensor latency; 20 um at 2500 rad/s, no
  sensor noise);
* the same tick in C (bench/tick_ref.c), built now with the system gcc and called through
  ctypes on the very same numpy arrays, its trace checked against numba's (same arithmetic,
  so the traces must agree to rounding; the script exits non-zero otherwise), plus two
  short untimed runs that exercise the delay predictor and the disturbance/gain-error paths;
* numba/C ratio and the unpaced speed as a multiple of real time;
* whole simulate() calls (memo lookup, trace allocation, kernel, the finiteness check and
  the metrics) timed in the same interleaved rounds, their trace checked bit for bit
  against the bare kernel's, and their real-time multiple as a fraction of the C loop's
  (issue 16: at least 1/1.1);
* cold (empty cache) and warm (cache filled) import + first simulate() time.

The machine is assumed noisy (shared VM): every figure is a median over repeats, and the
implementations run back to back, interleaved within each repeat, in one process.

Usage: .venv/bin/python bench/kernels.py [--seconds S] [--repeats N] [--json]
"""

from __future__ import annotations

import argparse
import ctypes
import importlib
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import format_machine, machine_info

import rtctl.kernels.layout as layout_mod
from rtctl.config import LoopConfig, RtctlConfig
from rtctl.kernels.closedloop import TRACE_COLUMNS, closed_loop
from rtctl.kernels.layout import O_SIZE, S_NOISE
from rtctl.physics.controller import gain_array
from rtctl.physics.model import modal_model
from rtctl.physics.reference import Trajectory, reference_array, reference_pair
from rtctl.physics.sim import SensorConfig, SimConfig, environment_array, simulate
from rtctl.physics.simenv import beam_array, beam_state
from rtctl.schema import replace

C_SOURCE = Path(__file__).resolve().with_name("tick_ref.c")
# The kernels compile for the host CPU with fastmath={"contract"} (a*b+c may become one
# FMA, nothing else). The yardstick is gcc with the same licence: -march=native and
# -ffp-contract=fast. Plain -O2 (baseline x86-64: no FMA) is printed beside it. Contraction
# changes the last bits, so the traces agree to rounding rather than bit for bit.
C_COMMON_FLAGS = ("-std=c11", "-shared", "-fPIC", "-ffp-contract=fast")
C_BUILDS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("C gcc -O3 -march=native", ("-O3", "-march=native")),
    ("C gcc -O2", ("-O2",)),
)
NUMBA = "numba"
SIMULATE = "simulate()"  # the whole call, interleaved with the kernels; not a C build
REFERENCE_C = C_BUILDS[0][0]  # the ratio target is against the FMA-capable build
MATCH_TOLERANCE = 1e-9  # max |numba - C| / max |signal|, per trace column
TARGET_RATIO = 1.2
TARGET_REALTIME = 300.0
TARGET_SIMULATE_OVER_C = 1.1  # simulate() wall time per simulated second vs the C loop's
CHECK_SECONDS = 0.25  # per extra trace-check scenario (5000 ticks)
COMPILE_PROBE_SECONDS = 0.1  # the shortest run simulate() accepts for the default sine


# ---------------------------------------------------------------------------- machine


def bench_machine_info() -> dict[str, str]:
    """bench/machine.py's record plus what decides this benchmark's numbers in particular:
    the CPU LLVM targets (numba compiles for the host; gcc -O2 for baseline x86-64), the
    cores this process may use, and the libc whose libm supplies sin/cos/floor to both."""
    info = machine_info()
    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else "?"
    info["cores"] = f"{info['cores']} (usable: {affinity})"
    llvm = importlib.import_module("llvmlite.binding")  # numba's dependency; untyped
    info["llvm_host_cpu"] = str(llvm.get_host_cpu_name())
    info["libc"] = " ".join(platform.libc_ver())
    return info


# ---------------------------------------------------------------------------- inputs


def bench_trajectory() -> Trajectory:
    """The paper's Table 3 case: 20 um at 2500 rad/s (the brief's benchmark trajectory)."""
    return Trajectory(kind="sine", amplitude_um=20.0, freq_rad_s=2500.0)


def bench_sim_config(seconds: float) -> SimConfig:
    """Default simulation with sensor noise 0 (no RNG, so C can reproduce the trace)."""
    return SimConfig(seconds=seconds, sensor=SensorConfig(resolution_nm=10.0, noise_nm_rms=0.0))


@dataclass(frozen=True)
class KernelInputs:
    """The closed_loop arguments as simulate() builds them; read-only, copied per run."""

    n_ticks: int
    dt_s: float
    beam: np.ndarray
    plant_m: np.ndarray
    plant_x: np.ndarray
    model_m: np.ndarray
    gains: np.ndarray
    ref: np.ndarray
    env: np.ndarray
    seed: int

    def fixed(self, ref: np.ndarray) -> tuple[np.ndarray, ...]:
        """The arrays both closed loops read and never write, in their argument order
        (plant, beam modes, controller model, gains, the reference given, environment)."""
        return self.plant_m, self.plant_x, self.model_m, self.gains, ref, self.env


def build_inputs(cfg: RtctlConfig, sim: SimConfig) -> KernelInputs:
    """Mirror rtctl.physics.sim.simulate's array construction (plant = the controller's model)."""
    traj = bench_trajectory()
    model = modal_model(cfg.model)
    plant = modal_model(cfg.model)
    env = environment_array(cfg, sim, plant)
    if env[S_NOISE] != 0.0:
        raise SystemExit("bench: sensor noise must be 0 (the C tick has no RNG)")
    return KernelInputs(
        n_ticks=round(sim.seconds * cfg.loop.rate_hz),
        dt_s=cfg.loop.dt_s,
        beam=beam_state(plant, traj.offset_um * 1e-6),
        plant_m=plant.kernel_array(),
        plant_x=beam_array(plant, cfg.loop.dt_s, sim),
        model_m=model.kernel_array(),
        gains=gain_array(cfg, model),
        ref=reference_pair(reference_array(traj, cfg.loop.rate_hz)),
        env=env,
        seed=sim.seed,
    )


def check_scenarios() -> dict[str, KernelInputs]:
    """Untimed extra runs for the trace check only: they take the branches the timed
    default run never does (the one-sample-delay predictor, a live disturbance sine and
    an amplifier gain error), so that the C is shown to mirror those too."""
    seconds = CHECK_SECONDS
    delayed = RtctlConfig(loop=LoopConfig(computation_delay_samples=1))
    disturbed = replace(
        bench_sim_config(seconds),
        {"amplifier_gain_ratio": 1.1, "disturbance": {"amplitude_v": 0.5, "offset_v": 0.2}},
    )
    return {
        "delay 1 sample": build_inputs(delayed, bench_sim_config(seconds)),
        "disturbance + gain error": build_inputs(RtctlConfig(), disturbed),
    }


@dataclass
class RunBuffers:
    """The arrays a run mutates, fresh for every run so each starts from the same state."""

    beam: np.ndarray
    obs: np.ndarray
    trace: np.ndarray


def fresh_buffers(inputs: KernelInputs) -> RunBuffers:
    """New mutable arrays. The trace is filled (NaN) here, not calloc'd, so that first-touch
    page faults land outside the timed call, and a row the kernel failed to write shows."""
    return RunBuffers(
        beam=inputs.beam.copy(),
        obs=np.zeros(O_SIZE),
        trace=np.full((inputs.n_ticks, len(TRACE_COLUMNS)), np.nan),
    )


# ---------------------------------------------------------------------------- runners

Runner = Callable[[KernelInputs], tuple[int, np.ndarray]]


def run_numba(inputs: KernelInputs) -> tuple[int, np.ndarray]:
    """One closed_loop call over the whole run; (elapsed ns, trace)."""
    buf = fresh_buffers(inputs)
    fixed = inputs.fixed(inputs.ref)
    t0 = time.perf_counter_ns()
    closed_loop(inputs.n_ticks, buf.beam, *fixed, buf.obs, inputs.seed, buf.trace)
    return time.perf_counter_ns() - t0, buf.trace


def _layout_defines() -> list[str]:
    """-D flags for every index the C source uses, taken from rtctl itself (one source of
    truth: a layout change in rtctl cannot silently desynchronise the C)."""
    names = {k: v for k, v in vars(layout_mod).items() if k.isupper()}
    names["TRACE_NCOL"] = len(TRACE_COLUMNS)
    return [f"-D{k}={v!r}" for k, v in sorted(names.items()) if isinstance(v, int | float)]


def compile_c(flags: Sequence[str], out_dir: Path, tag: str) -> tuple[Path, list[str]]:
    """Build tick_ref.c into a shared library in ``out_dir``; (library, command line)."""
    gcc = shutil.which("gcc")
    if gcc is None:
        raise SystemExit("bench: gcc not found; the C reference cannot be built")
    lib = out_dir / f"libtick_{tag}.so"
    cmd = [gcc, *C_COMMON_FLAGS, *flags, *_layout_defines(), "-o", str(lib), str(C_SOURCE), "-lm"]
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise SystemExit(f"bench: gcc failed ({' '.join(cmd)}):\n{out.stderr}")
    return lib, cmd


def load_c_runner(lib_path: Path) -> Runner:
    """A runner calling the C closed loop once for the whole run, on the numpy arrays."""
    vec = np.ctypeslib.ndpointer(dtype=np.float64, ndim=1, flags="C_CONTIGUOUS")
    out_vec = np.ctypeslib.ndpointer(dtype=np.float64, ndim=1, flags=["C_CONTIGUOUS", "WRITEABLE"])
    out_mat = np.ctypeslib.ndpointer(dtype=np.float64, ndim=2, flags=["C_CONTIGUOUS", "WRITEABLE"])
    fn = ctypes.CDLL(str(lib_path)).rtctl_closed_loop
    fn.argtypes = [ctypes.c_long, out_vec, vec, vec, vec, vec, vec, vec, out_vec, out_mat]
    fn.restype = ctypes.c_int

    def run(inputs: KernelInputs) -> tuple[int, np.ndarray]:
        buf = fresh_buffers(inputs)
        fixed = inputs.fixed(np.ascontiguousarray(inputs.ref[0]))  # no blend offline
        t0 = time.perf_counter_ns()
        rc = fn(inputs.n_ticks, buf.beam, *fixed, buf.obs, buf.trace)
        elapsed = time.perf_counter_ns() - t0
        if rc != 0:
            why = "sensor noise" if rc == -1 else "higher modes, amplifier pole or latency"
            raise SystemExit(f"bench: C closed loop refused the inputs ({why}; rc={rc})")
        return elapsed, buf.trace

    return run


SIMULATE_FAULTS: list[int] = []  # minor page faults of each timed simulate() call


def simulate_runner(seconds: float) -> Runner:
    """A runner timing one whole simulate() call of the benchmark case (the inputs it is
    given are ignored: simulate() builds, or finds in its memo, its own; the first call,
    untimed, fills the memo as any repeated study's would be). Each call's minor page
    faults go to SIMULATE_FAULTS: a trace in fresh memory faults once per 4 KiB page."""
    cfg, traj, sim = RtctlConfig(), bench_trajectory(), bench_sim_config(seconds)
    simulate(cfg, traj, sim)

    def run(inputs: KernelInputs) -> tuple[int, np.ndarray]:
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        t0 = time.perf_counter_ns()
        result = simulate(cfg, traj, sim)
        elapsed = time.perf_counter_ns() - t0
        SIMULATE_FAULTS.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults)
        return elapsed, result.trace

    return run


# ---------------------------------------------------------------------------- checking


def trace_mismatch(reference: np.ndarray, other: np.ndarray) -> tuple[float, str]:
    """Largest per-column max |a - b| / max |a| and the column it is in.

    Normalising by each column's own scale makes "tiny" mean the same for metres, m/s and
    volts. A NaN anywhere in ``other`` (an unwritten row, a blown-up run) counts as inf.
    """
    worst, worst_col = 0.0, "-"
    for i, name in enumerate(TRACE_COLUMNS):
        a, b = reference[:, i], other[:, i]
        if not np.all(np.isfinite(b)) or not np.all(np.isfinite(a)):
            return float("inf"), name
        scale = float(np.max(np.abs(a)))
        diff = float(np.max(np.abs(a - b)))
        rel = diff / scale if scale > 0 else diff
        if rel > worst:
            worst, worst_col = rel, name
    return worst, worst_col


# ---------------------------------------------------------------------------- timing


@dataclass
class TraceCheck:
    """How far one C build's traces strayed from numba's, worst over all repeats."""

    max_rel_diff: float = 0.0
    column: str = "-"
    bit_identical: bool = True

    def update(self, numba_trace: np.ndarray, c_trace: np.ndarray) -> None:
        rel, col = trace_mismatch(numba_trace, c_trace)
        if rel > self.max_rel_diff:
            self.max_rel_diff, self.column = rel, col
        self.bit_identical &= bool(np.array_equal(numba_trace, c_trace))

    def ok(self) -> bool:
        return self.max_rel_diff < MATCH_TOLERANCE  # False for NaN/inf as well


@dataclass
class KernelTiming:
    """Per-repeat ns/tick of each implementation and each C build's trace check."""

    ns_per_tick: dict[str, list[float]]
    checks: dict[str, TraceCheck]
    simulate_bit_identical: bool = True


def time_kernels(inputs: KernelInputs, runners: dict[str, Runner], repeats: int) -> KernelTiming:
    """Warm each runner up, then ``repeats`` rounds running every one back to back.

    The order rotates from round to round so that no implementation always runs first
    (right after the others have evicted its data) or last. Every C trace is compared with
    the numba trace of the same round, the warm-up round included.
    """
    names = list(runners)
    checks = {name: TraceCheck() for name in names if name not in (NUMBA, SIMULATE)}
    same_as_simulate = True  # simulate()'s trace equals the bare kernel's, bit for bit
    warm = {name: runners[name](inputs)[1] for name in names}  # numba: compile/cache load
    for name, check in checks.items():
        check.update(warm[NUMBA], warm[name])
    if SIMULATE in warm:
        same_as_simulate &= warm[SIMULATE].tobytes() == warm[NUMBA].tobytes()
    ns: dict[str, list[float]] = {name: [] for name in names}
    for r in range(repeats):
        order = names[r % len(names) :] + names[: r % len(names)]
        traces: dict[str, np.ndarray] = {}
        for name in order:
            elapsed, traces[name] = runners[name](inputs)
            ns[name].append(elapsed / inputs.n_ticks)
        for name, check in checks.items():
            check.update(traces[NUMBA], traces[name])
        if SIMULATE in traces:
            same_as_simulate &= traces[SIMULATE].tobytes() == traces[NUMBA].tobytes()
    return KernelTiming(ns_per_tick=ns, checks=checks, simulate_bit_identical=same_as_simulate)


def check_traces(
    scenarios: dict[str, KernelInputs], runners: dict[str, Runner]
) -> dict[str, dict[str, TraceCheck]]:
    """Run every scenario once per implementation and compare each C trace with numba's."""
    out: dict[str, dict[str, TraceCheck]] = {}
    for label, inputs in scenarios.items():
        reference = runners[NUMBA](inputs)[1]
        out[label] = {}
        for name, runner in runners.items():
            if name not in (NUMBA, SIMULATE):
                out[label][name] = TraceCheck()
                out[label][name].update(reference, runner(inputs)[1])
    return out


# ---------------------------------------------------------------------------- compile time

_COMPILE_PROBE = textwrap.dedent(
    f"""
    import json, time
    t0 = time.perf_counter()
    from rtctl.config import LoopConfig, RtctlConfig
    from rtctl.physics.reference import Trajectory
    from rtctl.physics.sim import SimConfig, simulate
    t1 = time.perf_counter()
    simulate(RtctlConfig(), Trajectory(kind="sine", amplitude_um=20.0, freq_rad_s=2500.0),
             SimConfig(seconds={COMPILE_PROBE_SECONDS!r}))
    t2 = time.perf_counter()
    print(json.dumps({{"import_s": t1 - t0, "first_simulate_s": t2 - t1}}))
    """
)


def _probe(cache_dir: Path) -> dict[str, float]:
    """Run the compile probe in a fresh interpreter using ``cache_dir`` as numba's cache."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir))
    t0 = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-c", _COMPILE_PROBE],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise SystemExit(f"bench: compile probe failed:\n{out.stderr}")
    result: dict[str, float] = json.loads(out.stdout.strip().splitlines()[-1])
    result["process_wall_s"] = wall
    result["cache_files"] = float(sum(1 for p in cache_dir.rglob("*") if p.is_file()))
    return result


def compile_times() -> dict[str, dict[str, float]]:
    """Cold (empty NUMBA_CACHE_DIR: compile everything, fill the cache) then warm (same
    dir: load from it), each import + first simulate() in its own interpreter. The cold
    figure is a first start after install or a kernel edit; warm is every daemon restart."""
    with tempfile.TemporaryDirectory(prefix="rtctl-numba-cache-") as tmp:
        cache = Path(tmp)
        cold = _probe(cache)
        warm = _probe(cache)
    return {"cold": cold, "warm": warm}


# ---------------------------------------------------------------------------- report


def summarise(timing: KernelTiming, inputs: KernelInputs) -> dict[str, Any]:
    """Medians, ratios and real-time multiples from the per-repeat figures."""
    med = {name: statistics.median(v) for name, v in timing.ns_per_tick.items()}
    ref = timing.ns_per_tick[REFERENCE_C]
    paired = [a / b for a, b in zip(timing.ns_per_tick[NUMBA], ref, strict=True)]
    sim_paired = [a / b for a, b in zip(timing.ns_per_tick[SIMULATE], ref, strict=True)]
    return {
        "median_ns_per_tick": med,
        "min_ns_per_tick": {name: min(v) for name, v in timing.ns_per_tick.items()},
        "realtime_x": {name: inputs.dt_s / (v * 1e-9) for name, v in med.items()},
        "ratio_numba_over_c_ref": med[NUMBA] / med[REFERENCE_C],
        "ratio_numba_over_c_ref_paired_median": statistics.median(paired),
        "ratio_numba_over_c_o2": med[NUMBA] / med[C_BUILDS[1][0]],
        "ratio_simulate_over_c_ref": med[SIMULATE] / med[REFERENCE_C],
        "ratio_simulate_over_c_ref_paired_median": statistics.median(sim_paired),
        "ratio_simulate_over_numba": med[SIMULATE] / med[NUMBA],
    }


def _met(ok: bool) -> str:
    return "met" if ok else "MISSED"


def print_report(results: dict[str, Any]) -> None:
    """The human-readable form of ``results``."""
    print(format_machine(results["machine"]))
    run, s = results["run"], results["summary"]
    print(
        f"\nclosed_loop, {run['simulated_s']:g} simulated s = {run['n_ticks']} ticks per call, "
        f"{run['repeats']} interleaved repeats: median (min) ns/tick"
    )
    for name, ns in s["median_ns_per_tick"].items():
        print(
            f"  {name:24s} {ns:7.1f} ({s['min_ns_per_tick'][name]:6.1f})"
            f"  {s['realtime_x'][name]:6.0f}x real time"
        )
    print(f"trace vs numba (max |diff| / max |signal| per column; tolerance {MATCH_TOLERANCE:g})")
    for label, by_build in results["trace_check"]["scenarios"].items():
        for name, c in by_build.items():
            same = "bit-identical" if c["bit_identical"] else f"worst in {c['column']}"
            print(f"  {label:24s} {name:24s} {c['max_rel_diff']:.3g} ({same})")
    ratio, rt = s["ratio_numba_over_c_ref"], s["realtime_x"][NUMBA]
    print(
        f"\nnumba / C -O3 -march=nat  {ratio:.3f} (paired per-repeat median "
        f"{s['ratio_numba_over_c_ref_paired_median']:.3f}); target <= {TARGET_RATIO}: "
        f"{_met(ratio <= TARGET_RATIO)}"
    )
    print(f"numba / C -O2 (no FMA)    {s['ratio_numba_over_c_o2']:.3f}")
    print(
        f"numba kernel              {rt:.0f}x real time; target >= {TARGET_REALTIME:g}: "
        f"{_met(rt >= TARGET_REALTIME)}"
    )
    sim, sim_ratio = results["simulate"], s["ratio_simulate_over_c_ref"]
    same = "bit-identical to the kernel's" if sim["bit_identical"] else "DIFFERS from the kernel's"
    print(
        f"simulate() end to end     {sim['realtime_x']:.0f}x real time (median "
        f"{sim['median_s'] * 1e3:.2f} ms per call: memo, trace, kernel, checks, metrics; "
        f"trace {same}; page faults per call: median {sim['median_page_faults']:g}, "
        f"max {sim['max_page_faults']})"
    )
    print(
        f"simulate() / C -O3        {sim_ratio:.3f} (paired per-repeat median "
        f"{s['ratio_simulate_over_c_ref_paired_median']:.3f}; over the bare kernel "
        f"{s['ratio_simulate_over_numba']:.3f}); real-time multiple "
        f"{1 / sim_ratio:.3f} of C's, target >= 1/{TARGET_SIMULATE_OVER_C:g}: "
        f"{_met(sim_ratio <= TARGET_SIMULATE_OVER_C)}"
    )
    if "compile" in results:
        print("\nimport rtctl + first simulate(0.1 s), fresh interpreter, fresh NUMBA_CACHE_DIR")
        for kind, c in results["compile"].items():
            print(
                f"  {kind:4s}  import {c['import_s']:.2f} s + first simulate "
                f"{c['first_simulate_s']:.2f} s = {c['import_s'] + c['first_simulate_s']:.2f} s"
                f"  (process {c['process_wall_s']:.2f} s; {int(c['cache_files'])} cache files)"
            )
    print("\nC builds (plus -D layout indices from rtctl.kernels)")
    for name, cmd in results["c_builds"].items():
        flags = " ".join(a for a in cmd[1:] if not a.startswith(("-D", "-o", "/")))
        print(f"  {name}: gcc {flags}")


# ---------------------------------------------------------------------------- main


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per run")
    p.add_argument("--repeats", type=int, default=7, help="interleaved rounds")
    p.add_argument("--json", action="store_true", help="print the results as JSON only")
    p.add_argument("--skip-compile", action="store_true", help="skip the cold/warm probes")
    args = p.parse_args(argv)
    if not 0.0 < args.seconds <= 600.0:
        p.error("--seconds must be in (0, 600]")
    if args.repeats < 1:
        p.error("--repeats must be >= 1")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    inputs = build_inputs(RtctlConfig(), bench_sim_config(args.seconds))
    runners: dict[str, Runner] = {NUMBA: run_numba, SIMULATE: simulate_runner(args.seconds)}
    builds: dict[str, list[str]] = {}
    with tempfile.TemporaryDirectory(prefix="rtctl-bench-c-") as tmp:
        for i, (name, flags) in enumerate(C_BUILDS):
            lib, builds[name] = compile_c(flags, Path(tmp), f"b{i}")
            runners[name] = load_c_runner(lib)
        timing = time_kernels(inputs, runners, args.repeats)
        checks = {"timed runs": timing.checks, **check_traces(check_scenarios(), runners)}
    sim_s = [ns * inputs.n_ticks * 1e-9 for ns in timing.ns_per_tick[SIMULATE]]
    results: dict[str, Any] = {
        "machine": bench_machine_info(),
        "run": {
            "simulated_s": inputs.n_ticks * inputs.dt_s,
            "n_ticks": inputs.n_ticks,
            "repeats": args.repeats,
        },
        "ns_per_tick": timing.ns_per_tick,
        "summary": summarise(timing, inputs),
        "trace_check": {
            "tolerance": MATCH_TOLERANCE,
            "scenarios": {
                label: {name: asdict(check) for name, check in by_build.items()}
                for label, by_build in checks.items()
            },
        },
        "simulate": {
            "median_s": statistics.median(sim_s),
            "realtime_x": inputs.n_ticks * inputs.dt_s / statistics.median(sim_s),
            "bit_identical": timing.simulate_bit_identical,
            "median_page_faults": statistics.median(SIMULATE_FAULTS),
            "max_page_faults": max(SIMULATE_FAULTS),
        },
        "c_builds": builds,
    }
    if not args.skip_compile:
        results["compile"] = compile_times()
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        print_report(results)
    failed = False
    for label, by_build in checks.items():
        for name, check in by_build.items():
            if not check.ok():
                failed = True
                print(
                    f"bench: FAIL ({label}): the {name} trace differs from numba's: max rel "
                    f"diff {check.max_rel_diff:.3g} in {check.column} (tolerance "
                    f"{MATCH_TOLERANCE:g}). Did a kernel change without bench/tick_ref.c?",
                    file=sys.stderr,
                )
    if not timing.simulate_bit_identical:
        failed = True
        print("bench: FAIL: simulate()'s trace differs from the bare kernel's", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
