"""The command line's polish (issue 15, item 3): help for every command, no option
prefixes, shell completion, no traceback on a closed pipe, multisine from ``set``,
``set`` keeping the fields of the trajectory in use, ``status`` showing that trajectory,
and a fast, explained failure when no daemon is there."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, ClassVar

import pytest
import zmq
from support import LENIENT_TOML, REPO, serve

from rtctl.cli import main
from rtctl.cli import service as cli_service
from rtctl.cli.main import _parser


def _all_parsers(p: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    """The parser and every subparser below it."""
    out = [p]
    for action in p._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                out.extend(_all_parsers(child))
    return out


def test_plot_help_prints_instead_of_crashing(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["plot", "--help"])
    assert exc.value.code == 0
    assert "amplitude for the % error" in capsys.readouterr().out


def test_every_subcommand_help_prints(capsys: pytest.CaptureFixture[str]) -> None:
    names = [n for n in _parser()._subparsers._group_actions[0].choices]  # type: ignore[union-attr]
    assert {"set", "gains", "voltage", "monitor", "plot", "completion"} <= set(names)
    for name in names:
        with pytest.raises(SystemExit) as exc:
            main([name, "--help"])
        assert exc.value.code == 0, name
        assert f"usage: rtctl {name}" in capsys.readouterr().out


def test_no_parser_accepts_option_prefixes(capsys: pytest.CaptureFixture[str]) -> None:
    parsers = _all_parsers(_parser())
    assert len(parsers) > 20
    assert [p.prog for p in parsers if p.allow_abbrev] == []
    with pytest.raises(SystemExit) as exc:  # --timeout-s, abbreviated
        main(["status", "--timeout", "1"])
    assert exc.value.code == 2
    assert "unrecognized arguments: --timeout" in capsys.readouterr().err


def test_set_gains_and_voltage_options_say_what_they_take() -> None:
    from rtctl.config import ControllerConfig
    from rtctl.physics.reference import Trajectory, VoltageWave
    from rtctl.schema import describe

    sub = _parser()._subparsers._group_actions[0].choices  # type: ignore[union-attr]
    for command, cls in (
        ("set", Trajectory),
        ("gains", ControllerConfig),
        ("voltage", VoltageWave),
    ):
        prefix = "a finite number in "
        allowed = {n: a.removeprefix(prefix) for n, a, _ in describe(cls) if a.startswith(prefix)}
        for action in sub[command]._actions:
            assert action.help, f"{command} {action.option_strings}"
            name = action.dest
            if name in allowed and name != "kind":  # the range as the schema states it
                assert allowed[name] in action.help, (command, name, action.help)
    kinds = {c: next(a for a in sub[c]._actions if a.dest == "kind") for c in ("set", "voltage")}
    assert tuple(kinds["set"].choices) == ("sine", "multisine", "waveform", "hold", "step")
    assert tuple(kinds["voltage"].choices) == ("sine", "hold", "step")


@pytest.mark.parametrize("shell", ["bash", "zsh"])
def test_completion_prints_a_script_that_knows_the_commands(
    shell: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["completion", shell]) == 0
    script = capsys.readouterr().out
    assert "rtctl" in script
    for word in ("status", "monitor", "multisine", "--amplitude-um"):
        assert word in script, word


def test_a_reader_closing_the_pipe_early_gets_no_traceback() -> None:
    with subprocess.Popen(
        [sys.executable, "-m", "rtctl.cli", "config-schema"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    ) as proc:
        assert proc.stdout is not None and proc.stderr is not None
        assert proc.stdout.readline().strip() == "[config]"
        proc.stdout.close()  # `| head -1`
        err = proc.stderr.read()
        assert proc.wait(timeout=60) == 141
    assert "Traceback" not in err and "BrokenPipe" not in err, err


# -- no daemon ----------------------------------------------------------------------------
def _rtctl(run_dir: Path, *args: str, timeout_s: float = 60) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, RTCTL_RUNTIME_DIR=str(run_dir))
    env.pop("RTCTL_TELEMETRY", None)
    return subprocess.run(
        [sys.executable, "-m", "rtctl.cli", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )


@pytest.mark.parametrize("command", ["status", "monitor", "set"])
def test_no_socket_fails_at_once_saying_how_to_start_the_service(
    tmp_path: Path, command: str
) -> None:
    start = time.monotonic()
    done = _rtctl(tmp_path, command)
    elapsed_s = time.monotonic() - start
    assert done.returncode == 4, done.stderr
    sock = "telemetry.sock" if command == "monitor" else "cmd.sock"
    assert f"{tmp_path / sock} does not exist" in done.stderr
    for how in ("systemctl start rtctl", "rtctl serve --config", "make serve"):
        assert how in done.stderr, how
    assert "within 3 s" not in done.stderr
    assert elapsed_s < 20  # a fresh interpreter's start, not a timeout (monitor's is 5 s)


def test_monitor_gives_up_on_a_silent_socket(tmp_path: Path) -> None:
    """A socket nobody publishes on (a hung daemon): exit 4 after --wait-s, not forever."""
    with zmq.Context() as ctx, ctx.socket(zmq.PUB) as pub:
        pub.bind(f"ipc://{tmp_path / 'telemetry.sock'}")
        start = time.monotonic()
        done = _rtctl(tmp_path, "monitor", "--wait-s", "0.5", timeout_s=30)
        elapsed_s = time.monotonic() - start
    assert done.returncode == 4, done.stderr
    assert f"no telemetry from ipc://{tmp_path / 'telemetry.sock'} within 0.5 s" in done.stderr
    assert elapsed_s > 0.5


# -- set and status against a fake daemon ------------------------------------------------
_IN_USE = {
    "kind": "sine",
    "amplitude_um": 20.0,
    "freq_rad_s": 1000.0,
    "phase_rad": 0.5,
    "offset_um": 3.0,
    "target_um": 0.0,
    "ramp_s": 0.02,
    "start_s": 0.0,
    "components": [],
    "samples_um": [],
    "period_s": 0.0025132741228718345,
}


class _FakeClient:
    """Stands in for rtctl.client.Client: answers status with ``in_use``, records calls."""

    calls: ClassVar[list[tuple[str, dict[str, Any]]]] = []
    in_use: ClassVar[dict[str, Any]] = _IN_USE

    def __init__(self, *_: Any, **__: Any) -> None:
        self.last_tick = 7

    def __enter__(self) -> _FakeClient:
        return self

    def __exit__(self, *_: Any) -> None:
        pass

    def call(self, cmd: str, **fields: Any) -> dict[str, Any]:
        self.calls.append((cmd, fields))
        if cmd == "status":
            return {"trajectory": dict(self.in_use)}
        return {"trajectory": fields}


@pytest.fixture
def fake(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> type[_FakeClient]:
    monkeypatch.setattr(cli_service, "Client", _FakeClient)
    monkeypatch.setattr(_FakeClient, "calls", [])
    monkeypatch.setattr(_FakeClient, "in_use", dict(_IN_USE))
    (tmp_path / "cmd.sock").touch()
    monkeypatch.setenv("RTCTL_RUNTIME_DIR", str(tmp_path))
    return _FakeClient


def _sent(fake: type[_FakeClient]) -> dict[str, Any]:
    (_, fields), *_ = [c for c in fake.calls if c[0] == "set_trajectory"]
    return fields


def test_set_keeps_the_unset_fields_of_the_trajectory_in_use(fake: type[_FakeClient]) -> None:
    assert main(["set", "--amplitude-um", "35"]) == 0
    sent = _sent(fake)
    assert sent["amplitude_um"] == 35.0
    assert (sent["kind"], sent["freq_rad_s"], sent["phase_rad"]) == ("sine", 1000.0, 0.5)
    assert (sent["offset_um"], sent["ramp_s"]) == (3.0, 0.02)
    assert "components" not in sent and "samples_um" not in sent  # empty lists are not sent


def test_set_defaults_starts_from_the_trajectory_defaults(fake: type[_FakeClient]) -> None:
    assert main(["set", "--defaults", "--kind", "sine", "--amplitude-um", "35"]) == 0
    assert _sent(fake) == {"kind": "sine", "amplitude_um": 35.0}
    assert [c for c, _ in fake.calls] == ["set_trajectory"]  # status not even asked


def test_set_multisine_from_components(fake: type[_FakeClient]) -> None:
    assert main(["set", "--component", "10:2000", "--component", "5:4000:-0.5"]) == 0
    sent = _sent(fake)
    assert sent["kind"] == "multisine"
    assert sent["components"] == [
        {"amplitude_um": 10.0, "freq_rad_s": 2000.0, "phase_rad": 0.0},
        {"amplitude_um": 5.0, "freq_rad_s": 4000.0, "phase_rad": -0.5},
    ]


def test_leaving_a_multisine_drops_its_components(fake: type[_FakeClient]) -> None:
    fake.in_use = {**_IN_USE, "kind": "multisine", "components": [{"amplitude_um": 1.0}]}
    assert main(["set", "--kind", "hold", "--offset-um", "4"]) == 0
    sent = _sent(fake)
    assert (sent["kind"], sent["offset_um"]) == ("hold", 4.0)
    assert "components" not in sent
    fake.calls.clear()
    assert main(["set", "--amplitude-um", "2"]) == 0  # still a multisine: components kept
    assert _sent(fake)["components"] == [{"amplitude_um": 1.0}]


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("10", "expected AMPLITUDE_UM:FREQ_RAD_S[:PHASE_RAD]"),
        ("10:x", "'x' is not a number"),
        ("10:2000:0:1", "expected AMPLITUDE_UM:FREQ_RAD_S[:PHASE_RAD]"),
    ],
)
def test_a_bad_component_is_refused_naming_the_option(
    fake: type[_FakeClient], capsys: pytest.CaptureFixture[str], text: str, reason: str
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["set", "--component", text])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--component" in err and reason in err, err
    assert fake.calls == []


def test_too_many_components_are_refused_before_sending(
    fake: type[_FakeClient], capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["set"] + ["--component", "1:100"] * 17
    assert main(argv) == 2
    assert "invalid --component: 17 components: allowed 1 to 16" in capsys.readouterr().err
    assert fake.calls == []


_STATUS = {
    "state": "running",
    "mode": "closed_loop",
    "armed": True,
    "driver": "sim",
    "tick": 100,
    "trip": {"reason": "none", "tick": 0},
    "stats": dict.fromkeys(
        ("late_p50_us", "late_p99_us", "late_max_us", "compute_p50_us", "missed"), 0
    )
    | {"skipped_slots": 0, "telemetry_dropped": 0},
    "realtime": [],
}


@pytest.mark.parametrize(
    ("trajectory", "shown"),
    [
        ({"kind": "sine"}, "trajectory sine 20 um at 1000 rad/s, phase 0.5 rad, offset 3 um"),
        (
            {
                "kind": "multisine",
                "components": [
                    {"amplitude_um": 10.0, "freq_rad_s": 2000.0, "phase_rad": 0.0},
                    {"amplitude_um": 5.0, "freq_rad_s": 4000.0, "phase_rad": 1.0},
                ],
            },
            "trajectory multisine 10 um at 2000 rad/s + 5 um at 4000 rad/s (phase 1 rad), "
            "offset 3 um",
        ),
        (
            {"kind": "waveform", "samples_um": [0.0, 1.0, -2.0, 0.5], "period_s": 0.002},
            "trajectory waveform of 4 samples (-2 to 1 um), period 2 ms, offset 3 um",
        ),
        ({"kind": "hold"}, "trajectory hold at 3 um"),
        ({"kind": "step", "target_um": 9.0}, "trajectory step 3 -> 9 um over 0.02 s"),
    ],
)
def test_status_shows_the_trajectory_in_use(trajectory: dict[str, Any], shown: str) -> None:
    text = cli_service._format_status({**_STATUS, "trajectory": {**_IN_USE, **trajectory}})
    lines = [line for line in text.splitlines() if line.startswith("trajectory")]
    assert lines == [shown]


# -- against a real daemon ----------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.usefixtures("margin_kernels")  # a daemon may judge its margins (conftest.py)
def test_set_and_status_against_the_daemon(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The status reply's trajectory is what ``set`` merges: the daemon takes the merged
    request (every field it reports, start_s and period_s included), and status shows it."""
    from rtctl.client import Client

    proc, notify = serve(tmp_path, LENIENT_TOML + '[trajectory]\nkind = "hold"\n')
    endpoint = f"ipc://{tmp_path}/run/cmd.sock"
    try:
        while "READY=1" not in notify.recv(4096).decode().splitlines():
            pass  # recv times out after READY_TIMEOUT_S (support.serve): no READY fails
        base = ["--endpoint", endpoint]
        assert (
            main(["set", *base, "--kind", "sine", "--amplitude-um", "10", "--freq-rad-s", "900"])
            == 0
        )
        assert main(["set", *base, "--amplitude-um", "15"]) == 0
        with Client(endpoint) as c:
            traj = c.status()["trajectory"]
        assert (traj["kind"], traj["amplitude_um"], traj["freq_rad_s"]) == ("sine", 15.0, 900.0)
        assert main(["set", *base, "--component", "5:900", "--component", "3:2700:1"]) == 0
        capsys.readouterr()
        assert main(["status", *base]) == 0
        assert "trajectory multisine 5 um at 900 rad/s + 3 um at 2700 rad/s (phase 1 rad)" in (
            capsys.readouterr().out
        )
        assert main(["set", *base, "--ramp-s", "0.02"]) == 0  # the components are kept
        assert main(["set", *base, "--kind", "hold", "--offset-um", "2"]) == 0  # and dropped
        capsys.readouterr()
        assert main(["status", *base]) == 0
        assert "trajectory hold at 2 um" in capsys.readouterr().out
    finally:
        proc.kill()
        proc.communicate(timeout=10)
        notify.close()
