"""systemd/companion.service: verified by systemd-analyze, and the settings the service relies on."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from support import ROOT

UNIT = ROOT / "systemd" / "companion.service"
ANALYZE = shutil.which("systemd-analyze") or (
    "/usr/bin/systemd-analyze" if Path("/usr/bin/systemd-analyze").exists() else None
)
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed")


def _directives(text: str) -> dict[str, dict[str, list[str]]]:
    """section -> key -> values in order (unit files repeat keys, so no configparser)."""
    out: dict[str, dict[str, list[str]]] = {}
    section = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        m = re.fullmatch(r"\[(\w+)\]", line)
        if m:
            section = m[1]
            out.setdefault(section, {})
            continue
        key, _, value = line.partition("=")
        out[section].setdefault(key.strip(), []).append(value.strip())
    return out


def _copy_with_execstart(tmp_path: Path, exec_start: str, extra: str = "") -> Path:
    text = UNIT.read_text(encoding="utf-8")
    text, n = re.subn(r"(?m)^ExecStart=.*$", f"ExecStart={exec_start}", text)
    assert n == 1
    if extra:
        text = text.replace("[Install]", extra + "\n[Install]")
    target = tmp_path / "companion.service"
    target.write_text(text, encoding="utf-8")
    return target


def _verify(unit: Path) -> subprocess.CompletedProcess[str]:
    assert ANALYZE is not None
    return subprocess.run(
        [ANALYZE, "verify", "--man=no", str(unit)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


@needs_analyze
@pytest.mark.parametrize("exec_start", [f"{sys.executable} -c pass", "/bin/true"])
def test_unit_verifies_cleanly(tmp_path: Path, exec_start: str) -> None:
    res = _verify(_copy_with_execstart(tmp_path, exec_start))
    assert res.returncode == 0, res.stderr
    # verify exits 0 on unknown keys and bad values too (it only warns): demand silence.
    assert (res.stdout + res.stderr).strip() == ""


@needs_analyze
def test_verify_would_catch_a_bad_directive(tmp_path: Path) -> None:
    """Control for the test above: an unknown key is reported, so silence means something."""
    res = _verify(_copy_with_execstart(tmp_path, "/bin/true", extra="[Service]\nWatchdogSecs=5\n"))
    assert "Unknown key" in res.stdout + res.stderr


@needs_analyze
def test_hardening_exposure_stays_low(tmp_path: Path) -> None:
    """`systemd-analyze security` rates the unit at most 2.5 of 10 (1.9 when written)."""
    assert ANALYZE is not None
    unit = _copy_with_execstart(tmp_path, "/bin/true")
    res = subprocess.run(
        [ANALYZE, "security", "--offline=yes", "--threshold=25", "--no-pager", str(unit)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    if "Unknown option" in res.stderr or "unrecognized option" in res.stderr:
        pytest.skip(f"this systemd-analyze has no offline security check: {res.stderr.strip()}")
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d)", res.stdout)
    assert m is not None and float(m[1]) <= 2.5


def test_settings_the_service_relies_on() -> None:
    d = _directives(UNIT.read_text(encoding="utf-8"))
    svc = d["Service"]

    def one(key: str) -> str:
        assert len(svc.get(key, [])) == 1, key
        return svc[key][0]

    assert one("Type") == "notify"
    assert one("NotifyAccess") == "main"
    assert one("ExecStart") == (
        "/opt/companion/.venv/bin/companion run --config /etc/companion/bridge.toml"
    )
    # WatchdogSec= must leave the loop room: it pings every WatchdogSec/2 (sdnotify).
    assert one("WatchdogSec") == "5"
    assert one("Restart") == "on-failure"
    assert float(one("RestartSec")) > 0
    assert one("KillSignal") == "SIGTERM"
    assert float(one("TimeoutStopSec")) >= 5
    assert one("User") == one("Group") == "companion"
    assert "dialout" in one("SupplementaryGroups").split()
    assert one("StateDirectory") == one("LogsDirectory") == "companion"
    assert one("CapabilityBoundingSet") == ""
    assert one("ProtectSystem") == "strict"
    for key in ("ProtectHome", "PrivateTmp", "NoNewPrivileges"):
        assert one(key) == "yes", key
    assert set(one("RestrictAddressFamilies").split()) == {
        "AF_UNIX",
        "AF_INET",
        "AF_INET6",
        "AF_CAN",
        "AF_NETLINK",
    }
    assert one("DevicePolicy") == "closed"
    allowed = {v.split()[0] for v in svc["DeviceAllow"]}
    assert {"char-ttyUSB", "char-ttyACM", "char-pts"} <= allowed
    assert "PrivateDevices" not in svc  # would hide the serial ports
    assert "@system-service" in svc["SystemCallFilter"]
    assert one("MemoryMax").endswith(("M", "G"))
    assert d["Install"]["WantedBy"] == ["multi-user.target"]


EXAMPLE = UNIT.parent.parent / "companion" / "configs" / "bridge.example.toml"


def _writable_roots(svc: dict[str, list[str]]) -> list[Path]:
    """What a ``ProtectSystem=strict`` unit may write: its managed directories, its
    ``ReadWritePaths=`` and, with ``PrivateTmp=``, its own /tmp."""
    bases = {
        "StateDirectory": "/var/lib",
        "LogsDirectory": "/var/log",
        "RuntimeDirectory": "/run",
        "CacheDirectory": "/var/cache",
    }
    roots = [Path(bases[k]) / name for k in bases for v in svc.get(k, []) for name in v.split()]
    roots += [Path(p.lstrip("-")) for v in svc.get("ReadWritePaths", []) for p in v.split()]
    if svc.get("PrivateTmp") == ["yes"]:
        roots += [Path("/tmp"), Path("/var/tmp")]
    return roots


def _unwritable(config: Path, unit_text: str) -> dict[str, str]:
    """The paths ``config`` makes the service write that the unit's sandbox does not allow."""
    from companion.config import load_config

    svc = _directives(unit_text)["Service"]
    assert svc.get("ProtectSystem") == ["strict"]  # else the check below would mean nothing
    workdir = Path(svc["WorkingDirectory"][0])
    cfg = load_config(config, env={})
    written = {"logging.dir": cfg.logging.dir}
    if cfg.service.status_file is not None:
        written["service.status_file"] = cfg.service.status_file
    roots = _writable_roots(svc)
    out = {}
    for key, value in written.items():
        path = Path(value) if Path(value).is_absolute() else workdir / value
        if not any(path.is_relative_to(r) for r in roots):
            out[key] = str(path)
    return out


def test_every_path_the_example_config_writes_is_writable_under_the_unit() -> None:
    """The documented install (this unit, the example config) must be able to start: a status
    file in /run/companion without ``RuntimeDirectory=`` made ``companion run`` exit 2."""
    assert _unwritable(EXAMPLE, UNIT.read_text(encoding="utf-8")) == {}


def test_the_path_check_finds_a_path_outside_the_sandbox(tmp_path: Path) -> None:
    """Control for the test above: the unit without ``RuntimeDirectory=`` fails it."""
    text = re.sub(r"(?m)^RuntimeDirectory.*\n", "", UNIT.read_text(encoding="utf-8"))
    assert _unwritable(EXAMPLE, text) == {"service.status_file": "/run/companion/status.json"}


def test_the_operator_group_can_read_what_the_service_writes() -> None:
    """``companion status`` as a member of the companion group: directories 0750, files 0640."""
    svc = _directives(UNIT.read_text(encoding="utf-8"))["Service"]
    assert svc["UMask"] == ["0027"]
    for kind in ("State", "Logs", "Runtime", "Configuration"):
        assert svc[f"{kind}DirectoryMode"] == ["0750"], kind
    assert svc["RuntimeDirectoryPreserve"] == ["restart"]
