"""The loop runs without real-time privileges, and says what it could not get.

As root (this machine, CI) the child process builds and compiles the engine, then drops
to nobody with RLIMIT_RTPRIO and RLIMIT_MEMLOCK at 0 before starting the loop: exactly a
service started without its unit's LimitRTPRIO/LimitMEMLOCK and capabilities.
"""

from __future__ import annotations

import json
import os
import textwrap

from support import run_python

_CHILD = textwrap.dedent(
    """
    import json, os, resource
    from drivers.sim import SimDriver
    from rtctl.config import load_config
    from rtctl.engine.engine import Engine
    from rtctl.physics.reference import Trajectory

    lenient = {"trip_consecutive_misses": 0, "max_miss_fraction": 1.0, "max_late_fraction": 1.0}
    cfg = load_config({"loop": lenient})
    drv = SimDriver(cfg)
    drv.open()
    engine = Engine(cfg, drv, Trajectory(kind="hold", offset_um=10.0))
    engine.compile()
    if os.geteuid() == 0:
        for limit in (resource.RLIMIT_RTPRIO, resource.RLIMIT_MEMLOCK):
            resource.setrlimit(limit, (0, 0))
        os.setgroups([])
        os.setgid(65534)
        os.setuid(65534)
    engine.start(max_ticks=400)
    assert engine.wait(10.0)
    engine.stop()
    print(json.dumps({
        "uid": os.getuid(),
        "ticks": engine.stats().ticks,
        "state": engine.status().state,
        "lacks": {r.name: r.detail for r in engine.setup.lacks()},
        "sched": os.sched_getscheduler(0),
    }))
    """
)


def test_the_loop_runs_unprivileged_and_reports_what_it_lacks() -> None:
    proc = run_python(_CHILD, timeout_s=300)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["ticks"] == 400
    assert out["state"] == "stopped"
    if os.geteuid() == 0:
        assert out["uid"] == 65534
    lacks = out["lacks"]
    assert {"sched_fifo", "lock_memory", "cpu_dma_latency"} <= set(lacks)
    assert "LimitRTPRIO" in lacks["sched_fifo"] or "CAP_SYS_NICE" in lacks["sched_fifo"]
