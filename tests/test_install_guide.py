"""docs/install.md, step by step, as far as this machine can run it: the files it copies
exist, the configurations it installs load, its sysusers commands work from an empty
/etc, its udev rules parse, and its doctor command passes on the sim example.
(tests/test_systemd_unit.py runs ``systemd-analyze verify`` and sysusers on the files.)"""

from __future__ import annotations

import argparse
import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest
from support import REPO

from rtctl.cli import doctor
from rtctl.config import load_config
from rtctl.service import doctor_checks

GUIDE = REPO / "docs" / "install.md"
UNIT = REPO / "systemd" / "rtctl.service"


def _blocks() -> list[str]:
    """The guide's ```sh blocks, in order."""
    return re.findall(r"^```sh\n(.*?)^```", GUIDE.read_text(encoding="utf-8"), re.M | re.S)


def _commands() -> list[list[str]]:
    """Every command line of the sh blocks (continuations joined, comments dropped)."""
    text = "\n".join(_blocks()).replace("\\\n", " ")
    return [shlex.split(line, comments=True) for line in text.splitlines() if line.strip()]


def _installs() -> list[tuple[str, str]]:
    """(repository file, destination) of every ``install [-m MODE] SRC DEST``."""
    pairs = []
    for argv in _commands():
        if argv[:1] == ["install"] and "-d" not in argv:
            src, dest = [a for a in argv[1:] if not a.startswith("-") and not a.isdigit()][-2:]
            pairs.append((src, dest))
    return pairs


def test_every_file_the_guide_copies_is_in_the_repository() -> None:
    sources = {src for src, _ in _installs()}
    assert {
        "systemd/rtctl.sysusers.conf",
        "systemd/99-rtctl-comedi.rules",
        "systemd/99-rtctl-cpu-dma-latency.rules",
        "systemd/rtctl.service",
        "examples/rig-pci1710.toml",
        "examples/rig-pci1716.toml",
        "examples/sim-service.toml",
    } <= sources
    missing = [src for src in sources if not (REPO / src).is_file()]
    assert missing == []
    table = re.findall(r"^\| `((?:systemd|examples)/[^`]+)` \|", GUIDE.read_text("utf-8"), re.M)
    assert table and [f for f in table if not (REPO / f).is_file()] == []


def test_the_configurations_it_installs_load_with_the_backend_it_says() -> None:
    configs = {src for src, dest in _installs() if dest == "/etc/rtctl/rtctl.toml"}
    assert configs == {
        "examples/rig-pci1710.toml",
        "examples/rig-pci1716.toml",
        "examples/sim-service.toml",
    }
    for src in sorted(configs):
        cfg = load_config(REPO / src)
        expected = "sim" if "sim" in src else "rig"
        assert cfg.driver.backend == expected, src
        # the guide's `grep '^backend'` finds the line
        assert f'backend = "{expected}"' in (REPO / src).read_text("utf-8").splitlines()
    boards = {
        load_config(REPO / s).driver.options("rig").daq.board
        for s in configs - {"examples/sim-service.toml"}
    }
    assert boards == {"pci1710", "pci1716"}


def test_the_paths_match_the_unit() -> None:
    unit = UNIT.read_text(encoding="utf-8")
    commands = [" ".join(argv) for argv in _commands()]
    assert "ExecStart=/opt/rtctl/venv/bin/rtctl serve --config /etc/rtctl/rtctl.toml" in unit
    assert "/usr/bin/python3 -m venv /opt/rtctl/venv" in commands
    assert "/opt/rtctl/venv/bin/rtctl doctor --config /etc/rtctl/rtctl.toml" in commands
    assert "/opt/rtctl/venv/bin/rtctl probe --config /etc/rtctl/rtctl.toml" in commands
    assert commands.index("systemctl enable --now rtctl") > commands.index(
        "/opt/rtctl/venv/bin/rtctl doctor --config /etc/rtctl/rtctl.toml"
    )


def _sysusers_block() -> list[list[str]]:
    (block,) = [b for b in _blocks() if "systemd-sysusers" in b]
    return [shlex.split(line, comments=True) for line in block.splitlines() if line.strip()]


@pytest.mark.skipif(shutil.which("systemd-sysusers") is None, reason="no systemd-sysusers")
def test_the_sysusers_step_works_on_an_image_without_sysusers_d(tmp_path: Path) -> None:
    """The guide's own commands, under a root directory with an empty /etc (a minimal
    image has no /etc/sysusers.d: install alone would fail there)."""
    root = tmp_path / "root"
    (root / "etc").mkdir(parents=True)
    ran = []
    for argv in _sysusers_block():
        if argv[0] == "id":
            continue
        argv = [str(root) + a if a.startswith("/etc/") else a for a in argv]
        if argv[0] == "systemd-sysusers":
            argv.insert(1, f"--root={root}")
        subprocess.run(argv, cwd=REPO, check=True, capture_output=True, text=True, timeout=60)
        ran.append(argv[0])
    assert ran == ["mkdir", "install", "systemd-sysusers"]
    passwd = (root / "etc" / "passwd").read_text(encoding="utf-8")
    assert re.search(r"^rtctl:x:\d+:\d+:.*:/var/lib/rtctl:/usr/sbin/nologin$", passwd, re.M)
    group = (root / "etc" / "group").read_text(encoding="utf-8")
    assert re.search(r"^iocard:x:\d+:rtctl$", group, re.M)


_UDEV_KEYS = {"KERNEL", "SUBSYSTEM", "GROUP", "MODE", "TAG", "OWNER", "ATTR{dev}"}
_UDEV_PAIR = re.compile(r'^(?P<key>[A-Z]+(?:\{[^}]+\})?)(?P<op>==|!=|\+=|=)"(?P<value>[^"]*)"$')


def _udev_rules(text: str, name: str) -> list[list[tuple[str, str, str]]]:
    """Each rule line as (key, operator, value) triples; AssertionError naming a bad one."""
    rules = []
    for line in text.splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        pairs = []
        for part in line.split(", "):
            match = _UDEV_PAIR.match(part.strip())
            assert match is not None, f'{name}: not KEY=="value": {part!r}'
            assert match["key"] in _UDEV_KEYS, f"{name}: unknown key {match['key']}"
            pairs.append((match["key"], match["op"], match["value"]))
        rules.append(pairs)
    return rules


def _rules_file(name: str) -> list[list[tuple[str, str, str]]]:
    return _udev_rules((REPO / "systemd" / name).read_text(encoding="utf-8"), name)


def test_udev_rules_parse_and_give_the_groups() -> None:
    (comedi,) = _rules_file("99-rtctl-comedi.rules")
    assert comedi == [
        ("KERNEL", "==", "comedi[0-9]*"),
        ("GROUP", "=", "iocard"),
        ("MODE", "=", "0660"),
        ("TAG", "+=", "systemd"),
    ]
    (dma,) = _rules_file("99-rtctl-cpu-dma-latency.rules")
    assert ("GROUP", "=", "rtctl") in dma and ("KERNEL", "==", "cpu_dma_latency") in dma
    # the parser rejects what udev would not read: an unquoted value
    with pytest.raises(AssertionError, match="not KEY"):
        _udev_rules('KERNEL=="comedi[0-9]*", GROUP=iocard', "bad.rules")


def test_the_guides_doctor_command_passes_on_the_sim_example(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("RTCTL_RUNTIME_DIR", str(tmp_path / "run"))
    # a developer's run: no service user yet, so a venv in /root is a warning (step 4)
    monkeypatch.setattr(doctor_checks, "_service_user_exists", lambda user: False)
    (argv,) = [
        a
        for a in _commands()
        if a[:2] == ["/opt/rtctl/venv/bin/rtctl", "doctor"] and "--config" in a
    ]
    argv = [
        str(REPO / "examples/sim-service.toml") if a == "/etc/rtctl/rtctl.toml" else a for a in argv
    ]
    parser = argparse.ArgumentParser(prog="rtctl")
    doctor.add_parsers(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv[1:])
    assert doctor.HANDLERS["doctor"](args) == 0
    out = capsys.readouterr().out
    assert "can run as configured (0 fail" in out.splitlines()[0]
    assert not any(line.startswith("FAIL") for line in out.splitlines())
