"""The optoNCDT 2300 Ethernet path, measured: parser throughput and a loopback run.

    python bench/ild_stream.py [--seconds 3] [--frames 200000] [--repeats 5] [--json]

* parser throughput: a pre-encoded stream (counter + distance frames) fed to
  ``stream_feed`` in random-size chunks (1..2048 bytes, as TCP hands them over) from a
  compiled loop that copies each chunk into the buffer first, as ``recv`` would; frames/s
  and MB/s, median of the repeats, for 1 and 16 frames per packet;
* end to end: the loopback emulator streaming at 20 kHz to ``stream_poll`` called from a
  compiled loop paced at 20 kHz (sleep, then spin to each deadline) for ``--seconds``:
  frames sent vs delivered, lost, the cost of one poll, and the age of the data: its
  transport latency (a tick that received new frames, minus the time the emulator
  measured the newest of them) and its age at every tick (the newest value's age: what
  the controller works with; with several frames per packet it includes the wait for
  the packet to fill), beside the parser's own estimate of that age (PS_VALUE_NS and
  PS_VALUE_LATE_NS: it cannot see the smallest transport delay, only what exceeds it).

The emulator is a Python thread in this process: its own lateness (GIL, scheduling) is
part of the measured age, as a real sensor's Ethernet stack would be. Noisy VM: read
the percentiles, not the maxima.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import format_machine, machine_info

from drivers.emulators.ild2300 import Ild2300Emulator
from drivers.ild_stream import (
    PS_FILL,
    PS_LAST_COUNTER,
    PS_VALUE_LATE_NS,
    PS_VALUE_NS,
    FrameLayout,
    StreamReader,
    encode_packet,
    parse_state,
    stream_feed,
    stream_poll,
)
from rtctl.kernels.clock import now_ns, wait_until_ns
from rtctl.kernels.jit import io_kernel, kernel
from rtctl.rt.realtime import set_timer_slack

LAYOUT = FrameLayout(("counter", "distance"))
RATE_HZ = 20_000.0
PERIOD_NS = 50_000
SPIN_MARGIN_NS = 20_000
CAPACITY = 8192
MAX_CHUNK = 2048


@kernel
def _feed_chunks(
    stream: np.ndarray, sizes: np.ndarray, buf: np.ndarray, ps: np.ndarray, log: np.ndarray
) -> int:
    """Feed ``stream`` in chunks of ``sizes`` (cycled), copying each into the free tail."""
    pos = 0
    frames = 0
    j = 0
    total = stream.shape[0]
    while pos < total:
        fill = ps[PS_FILL]
        n = min(sizes[j % sizes.shape[0]], buf.shape[0] - fill, total - pos)
        for i in range(n):
            buf[fill + i] = stream[pos + i]
        frames += stream_feed(buf, ps, n, pos, log)
        pos += n
        j += 1
    return frames


@io_kernel
def _paced_poll(
    fd: int,
    buf: np.ndarray,
    ps: np.ndarray,
    log: np.ndarray,
    start_ns: int,
    trace: np.ndarray,
) -> None:
    """One stream_poll per 20 kHz deadline; trace rows (time after the poll, newest
    counter, poll ns, the parser's own estimate of the newest value's age)."""
    for k in range(trace.shape[0]):
        wait_until_ns(start_ns + k * PERIOD_NS, SPIN_MARGIN_NS)
        t0 = now_ns()
        stream_poll(fd, buf, ps, -1, log)  # stamped after each recv: never too early
        t1 = now_ns()
        trace[k, 0] = t1
        trace[k, 1] = ps[PS_LAST_COUNTER]
        trace[k, 2] = t1 - t0
        trace[k, 3] = t1 - ps[PS_VALUE_NS] + ps[PS_VALUE_LATE_NS]


def _stream_bytes(n_frames: int, fpp: int) -> np.ndarray:
    packets = [
        encode_packet(LAYOUT, k, [1_000_000 + k + i for i in range(fpp)])
        for k in range(0, n_frames - n_frames % fpp, fpp)
    ]
    return np.frombuffer(b"".join(packets), dtype=np.uint8).copy()


def throughput(n_frames: int, fpp: int, repeats: int, seed: int) -> dict[str, Any]:
    stream = _stream_bytes(n_frames, fpp)
    sizes = np.random.default_rng(seed).integers(1, MAX_CHUNK + 1, size=4096).astype(np.int64)
    log = np.zeros(0, dtype=np.int64)
    rates, frames = [], 0
    for _ in range(repeats + 1):  # the first run compiles or loads the kernels
        ps = parse_state(LAYOUT, RATE_HZ, CAPACITY)
        buf = np.zeros(CAPACITY, dtype=np.uint8)
        t0 = time.perf_counter()
        frames = _feed_chunks(stream, sizes, buf, ps, log)
        rates.append(time.perf_counter() - t0)
        if ps[PS_FILL] != 0 or frames != n_frames - n_frames % fpp:
            raise SystemExit(f"parser lost frames: {frames} of {n_frames}")
    elapsed = statistics.median(rates[1:])
    return {
        "frames_per_packet": fpp,
        "frames": frames,
        "bytes": int(stream.size),
        "frames_per_s": frames / elapsed,
        "mb_per_s": stream.size / elapsed / 1e6,
        "ns_per_frame": elapsed / frames * 1e9,
    }


def _percentiles_us(values: np.ndarray) -> dict[str, float]:
    if values.size == 0:
        return {"p50_us": float("nan"), "p99_us": float("nan"), "max_us": float("nan")}
    a = values / 1e3
    return {
        "p50_us": float(np.percentile(a, 50)),
        "p99_us": float(np.percentile(a, 99)),
        "max_us": float(a.max()),
    }


def end_to_end(seconds: float, fpp: int) -> dict[str, Any]:
    n_ticks = int(seconds * RATE_HZ)
    slack = set_timer_slack(1)
    with Ild2300Emulator(layout=LAYOUT, measrate_hz=RATE_HZ, frames_per_packet=fpp) as emu:
        reader = StreamReader("127.0.0.1", emu.data_port, LAYOUT, RATE_HZ, capacity_bytes=CAPACITY)
        with reader:
            deadline = time.monotonic() + 10.0
            while reader.stats()["frames"] == 0 and time.monotonic() < deadline:
                reader.wait_readable(0.05)
                reader.poll()
            # 1 s paced first: compiles the loop and drains what piled up meanwhile
            warm = np.zeros((int(RATE_HZ), 4), dtype=np.int64)
            _paced_poll(reader.fileno(), reader.buf, reader.state, reader.log, now_ns(), warm)
            frames0, sent0 = reader.stats()["frames"], emu.frames_sent
            trace = np.zeros((n_ticks, 4), dtype=np.int64)
            start = now_ns() + 1_000_000
            _paced_poll(reader.fileno(), reader.buf, reader.state, reader.log, start, trace)
            sent = emu.frames_sent - sent0
            stats = reader.stats()
            due = np.array([emu.frame_due_ns(int(k)) for k in range(int(trace[:, 1].max()) + 1)])
    delivered = stats["frames"] - frames0
    live = trace[trace[:, 1] >= 0]
    tick_age = live[:, 0] - due[live[:, 1]]
    got = np.diff(trace[:, 1]) > 0
    fresh = trace[1:][got]
    latency = fresh[:, 0] - due[fresh[:, 1]]
    return {
        "seconds": seconds,
        "frames_per_packet": fpp,
        "timer_slack": slack.detail,
        "frames_sent": sent,
        "frames_delivered": delivered,
        "sent_minus_delivered": sent - delivered,
        "lost": stats["lost"],
        "resyncs": stats["resyncs"],
        "ticks": n_ticks,
        "ticks_with_new_data": int(np.count_nonzero(got)),
        "poll": _percentiles_us(trace[:, 2].astype(np.float64)),
        "poll_with_data": _percentiles_us(trace[1:, 2][got].astype(np.float64)),
        "transport_latency": _percentiles_us(latency.astype(np.float64)),
        "age_at_tick": _percentiles_us(tick_age.astype(np.float64)),
        "age_estimated": _percentiles_us(live[:, 3].astype(np.float64)),
    }


def _fmt(p: dict[str, float]) -> str:
    return f"p50 {p['p50_us']:.1f} us, p99 {p['p99_us']:.1f} us, max {p['max_us']:.1f} us"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--seconds", type=float, default=3.0, help="end-to-end run length")
    ap.add_argument("--frames", type=int, default=200_000, help="frames per throughput run")
    ap.add_argument("--repeats", type=int, default=5, help="throughput runs (median)")
    ap.add_argument("--e2e-fpp", type=int, default=1, help="frames per packet, end to end")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    result: dict[str, Any] = {"machine": machine_info()}
    result["throughput"] = [throughput(args.frames, f, args.repeats, args.seed) for f in (1, 16)]
    result["end_to_end"] = end_to_end(args.seconds, args.e2e_fpp)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(format_machine(result["machine"]))
    print(f"parser throughput (chunks of 1..{MAX_CHUNK} B, median of {args.repeats}):")
    for t in result["throughput"]:
        print(
            f"  {t['frames_per_packet']:>2} frames/packet: {t['frames_per_s'] / 1e6:6.2f} M "
            f"frames/s, {t['mb_per_s']:6.1f} MB/s, {t['ns_per_frame']:.1f} ns/frame"
        )
    e = result["end_to_end"]
    print(
        f"end to end, emulator at {RATE_HZ / 1e3:g} kHz, {e['frames_per_packet']} frame(s)/packet, "
        f"{e['seconds']:g} s paced at 20 kHz (timer slack: {e['timer_slack']}):"
    )
    print(
        f"  frames sent {e['frames_sent']}, delivered {e['frames_delivered']} "
        f"(difference {e['sent_minus_delivered']}: in flight at the start and the end), "
        f"lost {e['lost']}, resyncs {e['resyncs']}; ticks with new data "
        f"{e['ticks_with_new_data']} of {e['ticks']}"
    )
    print(f"  poll cost:      {_fmt(e['poll'])}")
    print(f"  ... with data:  {_fmt(e['poll_with_data'])}")
    print(f"  latency:        {_fmt(e['transport_latency'])}")
    print(f"  age at tick:    {_fmt(e['age_at_tick'])}")
    print(f"  ... estimated:  {_fmt(e['age_estimated'])} (by the parser, without the")
    print("                  emulator's clock: blind to the least transport delay)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
