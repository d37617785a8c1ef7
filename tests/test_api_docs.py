"""Every example of docs/api.md and README.md, run against a real daemon on the simulated
plant, found through $RTCTL_RUNTIME_DIR alone (no endpoint is passed anywhere), as a
user following the documents would run them.

- docs/api.md's ```python blocks run in this process, in document order, and their printed
  lines are checked against what the daemon must then report.
- README.md has no ```python block (any it gains is run too). Of its ```sh blocks, the
  one that talks to a running daemon ("From another terminal") runs line by line; the
  others cannot run here: ``make serve``/``make test`` are the daemon in the foreground and
  this very suite, the command synopsis is not a command, ``rtctl run --fault`` and the
  benchmarks compile or run for minutes, and ``rtctl monitor --seconds 10`` is an
  interactive view.
"""

from __future__ import annotations

import contextlib
import io
import re
import socket
import subprocess
import textwrap
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from support import LENIENT_TOML, READY_TIMEOUT_S, REPO, serve

CONFIG = LENIENT_TOML + '\n[trajectory]\nkind = "hold"\noffset_um = 0.0\n'
_BLOCK = re.compile(r"^([ \t]*)```(\w*)\n(.*?)^\1```", re.MULTILINE | re.DOTALL)


def code_blocks(path: Path, language: str) -> list[str]:
    """The fenced blocks of ``language`` in a Markdown file, dedented, in order."""
    text = path.read_text()
    return [textwrap.dedent(m[3]) for m in _BLOCK.finditer(text) if m[2] == language]


@dataclass
class Daemon:
    proc: subprocess.Popen[str]
    run_dir: Path


def _wait_ready(notify: socket.socket, proc: subprocess.Popen[str]) -> None:
    notify.settimeout(READY_TIMEOUT_S)
    while True:
        try:
            data = notify.recv(4096).decode()
        except TimeoutError:
            proc.kill()
            pytest.fail(f"no READY=1: {proc.communicate(timeout=10)}")
        if "READY=1" in data.splitlines():
            return


@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory, margin_kernels: None) -> Iterator[Daemon]:
    tmp = tmp_path_factory.mktemp("api-docs")
    proc, notify = serve(tmp, CONFIG)
    try:
        _wait_ready(notify, proc)
        yield Daemon(proc, tmp / "run")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
        notify.close()


@pytest.fixture
def env(daemon: Daemon, monkeypatch: pytest.MonkeyPatch) -> Daemon:
    """The documents' defaults point at the test daemon: only RTCTL_RUNTIME_DIR is set."""
    monkeypatch.setenv("RTCTL_RUNTIME_DIR", str(daemon.run_dir))
    monkeypatch.delenv("RTCTL_TELEMETRY", raising=False)
    return daemon


def _run_python(block: str) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(block, "<docs/api.md example>", "exec"), {"__name__": "__example__"})
    return out.getvalue()


def test_api_md_has_the_four_examples() -> None:
    assert len(code_blocks(REPO / "docs" / "api.md", "python")) == 4


@pytest.mark.slow  # a real daemon
def test_the_api_examples_run_and_print_what_the_daemon_did(env: Daemon) -> None:
    steps, wave, wait, record = (
        _run_python(b) for b in code_blocks(REPO / "docs" / "api.md", "python")
    )
    # Step through amplitudes: each change taken at a later tick, the last one in use.
    lines = steps.splitlines()
    ticks = [int(re.search(r"from tick (\d+)", line)[1]) for line in lines[:3]]  # type: ignore[index]
    assert [line.split(" um")[0] for line in lines[:3]] == ["10", "20", "30"]
    assert ticks == sorted(ticks) and len(set(ticks)) == 3
    assert all(line.endswith("output follows: True") for line in lines[:3])
    assert lines[3] == "now 30 um, running, closed_loop"
    # Upload a waveform: the daemon echoes the 64 samples it took.
    assert wave.strip() == "waveform: 64 samples"
    # Wait for a tick: the batch reaches 400 ticks past the change.
    m = re.fullmatch(r"change at tick (\d+); tick (\d+) reached \(batch to (\d+)\)\n", wait)
    assert m is not None, wait
    assert int(m[2]) == int(m[1]) + 400 <= int(m[3])
    # Record a window: 2000 rows, armed throughout, tracking the 5 um hold closely.
    first, second = record.splitlines()
    assert re.fullmatch(r"2000 rows from tick \d+, armed: True", first), first
    rms_um = float(re.search(r"rms tracking error ([\d.]+) um", second)[1])  # type: ignore[index]
    assert 0.0 <= rms_um < 1.0  # a 5 um hold on the simulated plant: nanometres of error


@pytest.mark.slow  # a real daemon
def test_readme_python_blocks_run(env: Daemon) -> None:
    for block in code_blocks(REPO / "README.md", "python"):  # none today
        _run_python(block)


def _daemon_block() -> list[str]:
    """The README's commands for a running daemon, one per line, without comments."""
    (block,) = [b for b in code_blocks(REPO / "README.md", "sh") if ".venv/bin/rtctl status" in b]
    return [line.split("#")[0].strip() for line in block.splitlines() if line.strip()]


@pytest.mark.slow  # a real daemon
def test_readme_daemon_commands_run(env: Daemon, tmp_path: Path) -> None:
    lines = _daemon_block()
    assert lines[0].startswith(".venv/bin/rtctl status") and lines[-1].endswith("safe-off")
    (tmp_path / "wave.txt").write_text("\n".join(str(v) for v in (0, 10, 0, -10, 0, 5, 0, -5)))
    ran = []
    for line in lines:
        if " monitor " in f"{line} ":  # interactive, 10 s: see the module's docstring
            continue
        cmd = line.replace(".venv/bin/", f"{REPO}/.venv/bin/")
        done = subprocess.run(
            ["bash", "-c", cmd], cwd=tmp_path, capture_output=True, text=True, timeout=120
        )
        assert done.returncode == 0, (line, done.stdout, done.stderr)
        ran.append(done.stdout)
    assert "running" in ran[0]  # status
    assert (tmp_path / "run.h5").stat().st_size > 0 and (tmp_path / "run.png").stat().st_size > 0
