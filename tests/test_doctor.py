"""rtctl doctor: every check listed, exit 1 only for what stops the configuration, and the
fix named on each failing line."""

from __future__ import annotations

import argparse
import json
import shutil
import socket
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from support import REPO

from rtctl.cli import doctor
from rtctl.errors import ConfigError
from rtctl.service import doctor_checks as dc

SIM = REPO / "examples" / "sim-service.toml"
NAMES = [
    "config",
    "kernel",
    "rt-limits",
    "sched-fifo",
    "cpu-dma-latency",
    "runtime-dir",
    "venv",
    "comedi-module",
    "comedi-device",
    "comedi-driver",
    "libcomedi",
    "laser",
]


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    parser = argparse.ArgumentParser(prog="rtctl")
    doctor.add_parsers(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["doctor", *argv])
    code = doctor.HANDLERS[args.command](args)
    return code, capsys.readouterr().out


def _lines(out: str) -> dict[str, str]:
    """Check name -> its report line."""
    return {line.split()[1]: line for line in out.splitlines()[1:]}


@pytest.fixture(autouse=True)
def _own_runtime_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A runtime directory of the test's own, and no service user (whether user rtctl
    exists on the test machine decides whether a venv in /root is a warning or a fail)."""
    monkeypatch.setenv("RTCTL_RUNTIME_DIR", str(tmp_path / "run"))
    monkeypatch.setattr(dc, "_service_user_exists", lambda user: user == "root")


def test_sim_example_can_run_and_lists_every_check(capsys: pytest.CaptureFixture[str]) -> None:
    code, out = _run(capsys, "--config", str(SIM))
    assert code == 0, out
    assert out.splitlines()[0].startswith(f"rtctl doctor: {SIM} can run as configured (0 fail")
    lines = _lines(out)
    assert list(lines) == NAMES
    assert "backend sim (drivers.sim:SimDriver)" in lines["config"]
    assert lines["laser"].startswith("skip") and "backend sim" in lines["laser"]


def _rig_config(tmp_path: Path, extra: str) -> Path:
    text = (REPO / "examples" / "rig-pci1710.toml").read_text(encoding="utf-8")
    path = tmp_path / "rig.toml"
    path.write_text(text.replace('"/dev/comedi0"', '"/dev/comedi9"') + extra, encoding="utf-8")
    return path


def test_rig_on_a_missing_device_fails_and_names_the_fix(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    code, out = _run(capsys, "--config", str(_rig_config(tmp_path, "")))
    assert code == 1
    assert "cannot run as configured" in out.splitlines()[0]
    device = _lines(out)["comedi-device"]
    assert device.startswith("FAIL comedi-device")
    assert "no /dev/comedi9 -> fix: modprobe adv_pci1710" in device


def test_the_pci1716_fix_is_the_out_of_tree_driver() -> None:
    check = dc.check_comedi_device(Path("/dev/comedi9"), "pci1716")
    assert check.status == "fail"
    assert "out-of-tree comedi driver" in check.fix and "modprobe" not in check.fix


def test_proc_comedi_names_the_driver_and_catches_the_wrong_board(tmp_path: Path) -> None:
    proc = tmp_path / "comedi"
    proc.write_text(
        "comedi version 0.7.76\nformat string: ...\n 0: adv_pci1710          pci1711"
        "              4\n",
        encoding="ascii",
    )
    ok = dc.check_comedi_driver(Path("/dev/comedi0"), "pci1711", proc)
    assert (ok.status, ok.detail) == ("ok", "comedi0: driver adv_pci1710, board pci1711")
    wrong = dc.check_comedi_driver(Path("/dev/comedi0"), "pci1710", proc)
    assert wrong.status == "fail" and "set driver.rig.daq.board = 'pci1711'" in wrong.fix
    absent = dc.check_comedi_driver(Path("/dev/comedi1"), "pci1710", proc)
    assert absent.status == "fail" and "no board on minor 1" in absent.detail


@pytest.fixture
def open_dir() -> Iterator[Path]:
    """A directory every user may traverse (pytest's own base directory is 0700)."""
    path = Path(tempfile.mkdtemp(prefix="rtctl-doctor-"))
    path.chmod(0o755)
    yield path
    shutil.rmtree(path)


def test_venv_under_a_0700_directory_is_reported(open_dir: Path) -> None:
    locked = open_dir / "alice"
    (locked / "bin").mkdir(parents=True)
    python = locked / "bin" / "python3"
    python.write_text("", encoding="ascii")
    python.chmod(0o755)
    locked.chmod(0o700)
    check = dc.check_venv([python], service_user="no-such-user-rtctl")
    assert check.status == "warn"  # a fail once the service user exists
    assert f"{locked} has mode 0700: user no-such-user-rtctl cannot reach {python}" in check.detail
    assert "/usr/bin/python3 -m venv /opt/rtctl/venv" in check.fix
    assert dc.check_venv([python], service_user="root").status == "fail"
    locked.chmod(0o755)
    assert dc.check_venv([python]).status == "ok"


def test_system_python_passes_the_venv_check() -> None:
    python = Path("/usr/bin/python3")
    if not python.exists():
        pytest.skip("no /usr/bin/python3")
    assert dc.check_venv([python]).status == "ok"


def test_unreachable_laser_port_is_reported(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    with socket.socket() as probe:  # a loopback port nobody listens on once closed
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    laser = (
        '[driver.rig.laser]\nsource = "ethernet"\nhost = "127.0.0.1"\n'
        f"command_port = {port}\ndata_port = {port}\n"
    )
    text = (REPO / "examples" / "rig-ethernet.toml").read_text(encoding="utf-8")
    path = tmp_path / "eth.toml"
    path.write_text(text.split("[driver.rig.laser]")[0] + laser, encoding="utf-8")
    code, out = _run(capsys, "--config", str(path), "--laser-timeout-s", "0.5")
    assert code == 1
    line = _lines(out)["laser"]
    assert line.startswith("FAIL laser") and f"127.0.0.1:{port}: Connection refused" in line
    assert "-> fix: check the sensor's power and cable, ping 127.0.0.1" in line


def test_a_bad_value_names_the_field(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[realtime]\npriority = 120\n", encoding="utf-8")
    code, out = _run(capsys, "--config", str(path))
    assert code == 1
    assert "invalid realtime.priority" in _lines(out)["config"]
    assert _lines(out)["comedi-device"].startswith("skip")


def test_runtime_dir_writable_by_others_fails(tmp_path: Path) -> None:
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    check = dc.check_runtime_directory(shared)
    assert check.status == "fail" and "has mode 0777" in check.detail
    assert check.fix.endswith(f"chmod 0750 {shared}")


def test_kernel_without_preempt_rt_is_a_warning(tmp_path: Path) -> None:
    missing = tmp_path / "realtime"
    assert dc.check_kernel("#1 SMP PREEMPT_DYNAMIC", missing).status == "warn"
    assert dc.check_kernel("#1 SMP PREEMPT_RT", missing).status == "ok"
    missing.write_text("1\n", encoding="ascii")
    assert dc.check_kernel("#1 SMP PREEMPT_DYNAMIC", missing).status == "ok"


def test_json_output_parses(capsys: pytest.CaptureFixture[str]) -> None:
    code, out = _run(capsys, "--config", str(SIM), "--json")
    report = json.loads(out)
    assert code == 0 and report["ok"] is True and report["config"] == str(SIM)
    assert [c["name"] for c in report["checks"]] == NAMES
    assert {c["status"] for c in report["checks"]} <= {"ok", "warn", "fail", "skip"}


def test_laser_timeout_out_of_range_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ConfigError, match=r"--laser-timeout-s: expected 0.01..30 s"):
        _run(capsys, "--config", str(SIM), "--laser-timeout-s", "0")
