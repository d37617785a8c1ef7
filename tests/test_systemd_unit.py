"""The shipped systemd files say what the daemon needs: readiness, watchdog, limits, a narrow
privilege set, device access, hardening, and a safe output after every stop.

The unit is read with a small parser that keeps repeated keys (DeviceAllow=, Environment=,
SystemCallFilter= ...), which configparser cannot. Where systemd's own tools are installed
they check the files too: ``systemd-analyze verify`` (on a copy whose ExecStart binary is a
stub, since /opt/rtctl is not installed here) and ``systemd-sysusers --root``.
"""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest

from rtctl.config import load_config

REPO = Path(__file__).resolve().parents[1]
SYSTEMD = REPO / "systemd"
UNIT = SYSTEMD / "rtctl.service"
SYSUSERS = SYSTEMD / "rtctl.sysusers.conf"
UDEV_RULE = SYSTEMD / "99-rtctl-cpu-dma-latency.rules"
INSTALLED_BINARY = "/opt/rtctl/venv/bin/rtctl"
CONFIG_PATH = "/etc/rtctl/rtctl.toml"

# Keys that may legitimately appear more than once (lists, or one command per line).
MULTI_VALUED = {
    "After",
    "Wants",
    "DeviceAllow",
    "Environment",
    "SystemCallFilter",
    "ExecStartPre",
    "ExecStopPost",
    "ReadWritePaths",
}

_TIMESPAN_UNITS_S = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "sec": 1.0, "min": 60.0, "h": 3600.0}


@dataclass(frozen=True)
class Unit:
    """A unit file as systemd reads it: sections of (key, value) in file order."""

    sections: dict[str, list[tuple[str, str]]]

    @classmethod
    def parse(cls, text: str) -> Unit:
        sections: dict[str, list[tuple[str, str]]] = {}
        current: list[tuple[str, str]] | None = None
        for lineno, raw in enumerate(text.splitlines(), 1):
            line = raw.strip()
            if not line or line[0] in "#;":
                continue
            assert not line.endswith("\\"), f"line {lineno}: continuation lines not expected"
            if line.startswith("[") and line.endswith("]"):
                current = sections.setdefault(line[1:-1], [])
                continue
            key, sep, value = line.partition("=")
            assert sep, f"line {lineno}: not KEY=VALUE: {raw!r}"
            assert current is not None, f"line {lineno}: setting before any [section]"
            current.append((key.strip(), value.strip()))
        return cls(sections)

    def all(self, section: str, key: str) -> list[str]:
        """Every value of ``key``, with systemd's rule that an empty assignment resets it."""
        values: list[str] = []
        for k, v in self.sections.get(section, []):
            if k == key:
                values = [] if v == "" else [*values, v]
        return values

    def get(self, section: str, key: str) -> str | None:
        values = self.all(section, key)
        return values[-1] if values else None

    def need(self, section: str, key: str) -> str:
        value = self.get(section, key)
        assert value is not None, f"[{section}] {key}= is missing"
        return value

    def tokens(self, section: str, key: str) -> list[str]:
        return [token for value in self.all(section, key) for token in value.split()]


def timespan_s(text: str) -> float:
    """A systemd time span ("2s", "500ms", "1min 30s", a bare number of seconds)."""
    if re.fullmatch(r"\d+(\.\d+)?", text):
        return float(text)
    parts = re.findall(r"(\d+(?:\.\d+)?)\s*([a-z]+)", text)
    assert parts and "".join(n + u for n, u in parts) == text.replace(" ", ""), text
    return sum(float(n) * _TIMESPAN_UNITS_S[u] for n, u in parts)


def is_true(value: str | None) -> bool:
    return value is not None and value.lower() in {"1", "yes", "true", "on"}


@pytest.fixture(scope="module")
def unit() -> Unit:
    return Unit.parse(UNIT.read_text(encoding="utf-8"))


def test_sections_and_no_accidental_repeats(unit: Unit) -> None:
    assert set(unit.sections) == {"Unit", "Service", "Install"}
    for name, entries in unit.sections.items():
        keys = [k for k, _ in entries if k not in MULTI_VALUED]
        repeated = {k for k in keys if keys.count(k) > 1}
        assert not repeated, f"[{name}] sets {sorted(repeated)} more than once"
    assert unit.get("Install", "WantedBy") == "multi-user.target"


def test_readiness_and_watchdog(unit: Unit) -> None:
    assert unit.get("Service", "Type") == "notify"
    assert unit.get("Service", "NotifyAccess") == "main"
    watchdog_s = timespan_s(unit.need("Service", "WatchdogSec"))
    assert 0 < watchdog_s <= 10
    assert timespan_s(unit.need("Service", "TimeoutStartSec")) >= 10  # a cold compile fits
    assert timespan_s(unit.need("Service", "TimeoutStopSec")) > 0


def test_restart_policy_can_actually_hit_its_start_limit(unit: Unit) -> None:
    assert unit.get("Service", "Restart") == "on-failure"
    restart_s = timespan_s(unit.need("Service", "RestartSec"))
    burst = int(unit.need("Unit", "StartLimitBurst"))
    interval_s = timespan_s(unit.need("Unit", "StartLimitIntervalSec"))
    assert restart_s > 0 and burst >= 1
    assert burst * restart_s < interval_s, "restarts are too slow for the limit to trigger"
    assert "2" in unit.tokens("Service", "RestartPreventExitStatus")  # config errors


def test_realtime_and_memory_lock_limits(unit: Unit) -> None:
    assert unit.get("Service", "LimitMEMLOCK") == "infinity"
    rtprio = int(unit.need("Service", "LimitRTPRIO"))
    assert 80 <= rtprio <= 99
    priority = load_config(REPO / "examples" / "rtctl.toml").realtime.priority
    assert rtprio >= priority, "the example config asks for more than the unit allows"
    assert unit.get("Service", "CPUSchedulingPolicy") is None, "would make every thread RT"


def test_unprivileged_static_user(unit: Unit) -> None:
    user = unit.need("Service", "User")
    assert user not in {"root", "0"}
    assert unit.get("Service", "Group") == user
    assert not is_true(unit.get("Service", "DynamicUser"))
    assert "iocard" in unit.tokens("Service", "SupplementaryGroups")
    sysusers = SYSUSERS.read_text(encoding="utf-8")
    assert re.search(rf"^u\s+{user}\s", sysusers, re.M), "sysusers does not create the user"
    assert re.search(r"^g\s+iocard\s", sysusers, re.M)


def test_only_the_capabilities_it_needs(unit: Unit) -> None:
    needed = {"CAP_SYS_NICE", "CAP_IPC_LOCK"}
    bounding = unit.tokens("Service", "CapabilityBoundingSet")
    assert set(bounding) == needed and not any(t.startswith("~") for t in bounding)
    assert set(unit.tokens("Service", "AmbientCapabilities")) == needed
    assert is_true(unit.get("Service", "NoNewPrivileges"))


def test_device_access(unit: Unit) -> None:
    assert unit.get("Service", "DevicePolicy") in {"closed", "strict"}
    allowed = {}
    for value in unit.all("Service", "DeviceAllow"):
        spec, _, access = value.partition(" ")
        allowed[spec] = access.strip()
    comedi = [spec for spec in allowed if "comedi" in spec]
    assert comedi, "no DeviceAllow= for /dev/comedi*"
    assert all(set("rw") <= set(allowed[spec]) for spec in comedi)
    assert set("rw") <= set(allowed.get("/dev/cpu_dma_latency", ""))
    assert not is_true(unit.get("Service", "PrivateDevices")), "would hide the devices"


def test_start_and_safe_stop_commands(unit: Unit) -> None:
    start = shlex.split(unit.need("Service", "ExecStart"))
    assert start == [INSTALLED_BINARY, "serve", "--config", CONFIG_PATH]
    (stop_post,) = unit.all("Service", "ExecStopPost")
    assert not stop_post.startswith("-"), "a failed safe-off must not be ignored"
    argv = shlex.split(stop_post)
    assert argv[:2] == [INSTALLED_BINARY, "safe-off"]
    assert argv[argv.index("--config") + 1] == CONFIG_PATH
    assert "--direct" in argv
    assert unit.get("Service", "KillSignal") == "SIGTERM"


def test_hardening(unit: Unit) -> None:
    assert unit.get("Service", "ProtectSystem") == "strict"
    for key in (
        "ProtectHome",
        "PrivateTmp",
        "ProtectKernelTunables",
        "ProtectKernelModules",
        "ProtectControlGroups",
        "RestrictNamespaces",
        "LockPersonality",
    ):
        assert is_true(unit.get("Service", key)), f"{key}= is not yes"
    assert unit.get("Service", "SystemCallArchitectures") == "native"
    families = set(unit.tokens("Service", "RestrictAddressFamilies"))
    assert {"AF_UNIX", "AF_INET", "AF_INET6"} <= families
    assert not any(f.startswith("~") for f in families)
    # What a hardening checklist would switch on and the daemon cannot live with:
    assert unit.get("Service", "MemoryDenyWriteExecute") == "no", "numba's JIT needs W+X"
    assert not is_true(unit.get("Service", "RestrictRealtime")), "refuses SCHED_FIFO"
    assert not is_true(unit.get("Service", "PrivateUsers")), "caps would not reach the host"


def test_directories_and_cache(unit: Unit) -> None:
    for key in ("RuntimeDirectory", "StateDirectory", "CacheDirectory", "ConfigurationDirectory"):
        assert unit.get("Service", key) == "rtctl", key
    assert CONFIG_PATH.startswith("/etc/rtctl/")  # inside ConfigurationDirectory=
    env = dict(
        item.split("=", 1)
        for value in unit.all("Service", "Environment")
        for item in shlex.split(value)
    )
    cache = env.get("NUMBA_CACHE_DIR", "")
    assert cache.startswith(("%C/rtctl", "/var/cache/rtctl")), "the cache must be writable"


def test_udev_rule_gives_group_rtctl_the_dma_latency_device() -> None:
    rules = [
        line
        for line in UDEV_RULE.read_text(encoding="utf-8").splitlines()
        if line.strip() and not line.lstrip().startswith("#")
    ]
    assert len(rules) == 1
    (rule,) = rules
    assert 'KERNEL=="cpu_dma_latency"' in rule
    assert 'GROUP="rtctl"' in rule
    assert 'MODE="0660"' in rule


def _verify(unit_text: str, tmp_path: Path) -> subprocess.CompletedProcess[str]:
    """systemd-analyze verify on a copy whose binary exists (a stub that exits 0)."""
    stub = tmp_path / "rtctl-stub"
    stub.write_text("#!/bin/sh\nexit 0\n", encoding="ascii")
    stub.chmod(0o755)
    copy = tmp_path / "rtctl.service"  # verify derives the unit name from the file name
    copy.write_text(unit_text.replace(INSTALLED_BINARY, str(stub)), encoding="utf-8")
    analyze = shutil.which("systemd-analyze")
    assert analyze is not None
    return subprocess.run(
        [analyze, "verify", "--man=no", str(copy)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


def _complaints(result: subprocess.CompletedProcess[str]) -> list[str]:
    """Lines that point at the unit file: unknown keys, unparsable values (verify says
    "ignoring" and still exits 0, so the return code alone proves nothing)."""
    text = result.stdout + result.stderr
    return [line for line in text.splitlines() if re.search(r"rtctl\.service:\d+:", line)]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
def test_systemd_analyze_verify_accepts_every_setting(tmp_path: Path) -> None:
    text = UNIT.read_text(encoding="utf-8")
    result = _verify(text, tmp_path)
    assert _complaints(result) == []
    assert result.returncode == 0, result.stdout + result.stderr

    # The check can fail: an unknown key and a bad value in the same unit are reported.
    broken = text.replace("Type=notify\n", "Type=notify\nBogusKey=1\nLimitRTPRIO=lots\n")
    complaints = _complaints(_verify(broken, tmp_path))
    assert any("BogusKey" in line for line in complaints)
    assert len(complaints) == 2


@pytest.mark.skipif(shutil.which("systemd-sysusers") is None, reason="no systemd-sysusers")
def test_sysusers_creates_user_group_and_membership(tmp_path: Path) -> None:
    (tmp_path / "etc").mkdir()
    sysusers = shutil.which("systemd-sysusers")
    assert sysusers is not None
    subprocess.run(
        [sysusers, f"--root={tmp_path}", str(SYSUSERS)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    passwd = (tmp_path / "etc" / "passwd").read_text(encoding="utf-8").splitlines()
    groups = (tmp_path / "etc" / "group").read_text(encoding="utf-8").splitlines()
    (user,) = [line.split(":") for line in passwd if line.startswith("rtctl:")]
    assert user[2] != "0" and user[5] == "/var/lib/rtctl" and user[6].endswith("nologin")
    (iocard,) = [line.split(":") for line in groups if line.startswith("iocard:")]
    assert "rtctl" in iocard[3].split(",")
    assert any(line.startswith("rtctl:") for line in groups)


def test_the_runtime_directory_passes_the_daemons_own_check(unit: Unit) -> None:
    """rtctl.protocol.endpoints.check_runtime_dir refuses a directory the daemon's user does not own
    or that its group or others may write; the one systemd creates must pass it."""
    mode = int(unit.get("Service", "RuntimeDirectoryMode") or "0755", 8)
    assert mode & 0o022 == 0, f"RuntimeDirectoryMode={mode:04o}: the daemon would refuse it"
    assert mode & 0o750 == 0o750, "the daemon and its group (the operators) need it"
    assert unit.get("Service", "User") == "rtctl"  # systemd chowns it to User=
    assert not is_true(unit.get("Service", "DynamicUser") or "no")
    umask = int(unit.get("Service", "UMask") or "0022", 8)
    assert umask & 0o002, "the sockets and rtctl.lock must not be writable by others"
