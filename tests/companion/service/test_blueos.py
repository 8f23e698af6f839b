"""The BlueOS extension: the Dockerfile's labels as BlueOS reads them, the permissions they
grant, the config the container starts with, and docs/blueos.md naming the same paths and port.

The image is built only where a Docker daemon answers and ``COMPANION_DOCKER_BUILD=1`` is set
(the build pulls the base image and the dependencies from the network).
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import tomllib
from typing import Any

import pytest

from companion.config import load_config

from support import ROOT

DOCKERFILE = ROOT / "Dockerfile"
DOC = ROOT / "docs" / "blueos.md"
DEFAULT_CONFIG = ROOT / "blueos" / "bridge.toml"
ENTRYPOINT = ROOT / "blueos" / "entrypoint.sh"

#: The labels the BlueOS Extensions Repository reads from an image.
LABELS = ("version", "permissions", "authors", "company", "readme", "links", "type", "tags")
#: Its extension types.
TYPES = ("device-integration", "example", "theme", "other", "tool")
#: Character-device majors a USB sensor appears under: ttyUSB (188), ttyACM (166).
SERIAL_MAJORS = ("188", "166")


def instructions(text: str) -> list[tuple[str, str]]:
    """``(INSTRUCTION, arguments)`` of a Dockerfile: comments dropped, ``\\`` continuations
    joined (Docker removes the backslash and the newline, inside quotes too)."""
    out: list[tuple[str, str]] = []
    pending = ""
    for line in text.splitlines():
        if not pending and (not line.strip() or line.lstrip().startswith("#")):
            continue
        if line.endswith("\\"):
            pending += line[:-1]
            continue
        full = pending + line
        pending = ""
        word, _, rest = full.strip().partition(" ")
        out.append((word.upper(), rest.strip()))
    assert not pending, "the Dockerfile ends inside a continued line"
    return out


def args_of(steps: list[tuple[str, str]]) -> dict[str, str]:
    """Every ``ARG NAME=default``."""
    found: dict[str, str] = {}
    for word, rest in steps:
        if word == "ARG":
            name, _, default = rest.partition("=")
            found[name] = default
    return found


def labels_of(steps: list[tuple[str, str]]) -> dict[str, str]:
    """Every ``LABEL key=value`` (shell quoting; ``${ARG}`` replaced by its default, as
    Docker does outside single quotes; the labels here keep ``${`` out of single quotes)."""
    defaults = args_of(steps)
    found: dict[str, str] = {}
    for word, rest in steps:
        if word != "LABEL":
            continue
        for item in shlex.split(rest):
            key, sep, value = item.partition("=")
            assert sep, f"LABEL {item!r} is not key=value"
            found[key] = re.sub(r"\$\{(\w+)\}", lambda m: defaults[m.group(1)], value)
    return found


@pytest.fixture(scope="module")
def steps() -> list[tuple[str, str]]:
    return instructions(DOCKERFILE.read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def labels(steps: list[tuple[str, str]]) -> dict[str, str]:
    return labels_of(steps)


@pytest.fixture(scope="module")
def permissions(labels: dict[str, str]) -> dict[str, Any]:
    value = json.loads(labels["permissions"])
    assert isinstance(value, dict)
    return value


def test_every_label_blueos_reads_is_there_and_json_where_json(labels: dict[str, str]) -> None:
    assert set(LABELS) <= set(labels)
    project = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    assert labels["version"] == project["version"]
    assert labels["type"] in TYPES
    for key in ("permissions", "authors", "company", "links", "tags"):
        json.loads(labels[key])  # each is JSON, as BlueOS parses it
    authors = json.loads(labels["authors"])
    assert authors and all({"name", "email"} <= set(a) for a in authors)
    assert {"name", "email", "about"} <= set(json.loads(labels["company"]))
    tags = json.loads(labels["tags"])
    assert 0 < len(tags) <= 10 and all(re.fullmatch(r"[a-z0-9-]+", t) for t in tags)
    assert labels["readme"].startswith("https://") and "{tag}" in labels["readme"]
    assert all(v.startswith("https://") for v in json.loads(labels["links"]).values())
    assert not [k for k, v in labels.items() if "${" in v], "an ARG left unexpanded"


def test_permissions_give_host_network_serial_devices_and_the_two_volumes(
    permissions: dict[str, Any], steps: list[tuple[str, str]]
) -> None:
    host = permissions["HostConfig"]
    assert host["NetworkMode"] == "host"  # MAVLink on 127.0.0.1, CAN, the page's port
    binds = {b.split(":")[1]: b.split(":")[0] for b in host["Binds"]}
    assert binds["/app/config"] == "/usr/blueos/extensions/companion-nav/config"
    assert binds["/app/logs"] == "/usr/blueos/extensions/companion-nav/logs"
    # /dev whole, so hot-plugged adapters and /dev/serial/by-id appear; the cgroup rules let
    # the container open USB serial (ttyUSB*) and CDC ACM (ttyACM*) devices.
    assert binds["/dev"] == "/dev"
    majors = {rule.split()[1].split(":")[0] for rule in host["DeviceCgroupRules"]}
    assert set(SERIAL_MAJORS) <= majors
    for rule in host["DeviceCgroupRules"]:
        assert re.fullmatch(r"c \d+:\* rwm|c \d+:\* rmw", rule), rule
    assert not host.get("Privileged"), "device rules, not a privileged container"
    volumes = json.loads(next(rest for word, rest in steps if word == "VOLUME"))
    assert set(volumes) == {"/app/config", "/app/logs"}


def test_image_is_the_service_without_the_extras(steps: list[tuple[str, str]]) -> None:
    base = next(rest for word, rest in steps if word == "FROM")
    assert re.fullmatch(r"python:3\.11-slim(-\w+)?", base)
    runs = " ".join(rest for word, rest in steps if word == "RUN")
    installs = re.findall(r"pip install (\S+)", runs)
    assert installs == ["."], installs
    assert "research" not in runs and "smoother" not in runs and "torch==" not in runs
    for word, rest in steps:
        if word == "COPY":
            for src in shlex.split(rest)[:-1]:
                assert (ROOT / src).exists(), f"COPY {src}: no such path"
    entry = json.loads(next(rest for word, rest in steps if word == "ENTRYPOINT"))
    assert entry == ["companion-entrypoint"]
    assert any(w == "COPY" and "blueos/entrypoint.sh" in r for w, r in steps)


def test_the_default_config_loads_and_writes_into_the_volumes() -> None:
    cfg = load_config(DEFAULT_CONFIG)
    script = ENTRYPOINT.read_text(encoding="utf-8")
    assert "/app/config/bridge.toml" in script and "exec companion run --config" in script
    assert os.access(ENTRYPOINT, os.X_OK)
    assert str(cfg.logging.dir).startswith("/app/logs")
    assert cfg.status_page.enabled and cfg.status_page.bind == "0.0.0.0"
    # The vehicle's MAVLink router on this host, never the topside computer.
    mav = cfg.mavlink
    assert mav is not None
    assert mav.connection.startswith("udpout:127.0.0.1:")
    assert "192.168.2.1" not in mav.connection
    assert mav.system_id != 255
    doc = DOC.read_text(encoding="utf-8")
    port = mav.connection.rsplit(":", 1)[1]
    assert f"127.0.0.1:{port}" in doc and "UDP Server" in doc
    assert f":{cfg.status_page.port}" in doc
    for path in (
        "/usr/blueos/extensions/companion-nav/config",
        "/usr/blueos/extensions/companion-nav/logs",
    ):
        assert path in doc
    for param in ("VISO_TYPE", "EK3_SRC1_POSXY", "GPS1_TYPE", "VISO_DELAY_MS", "GPS1_DELAY_MS"):
        assert param in doc


def test_the_page_loads_everything_by_relative_urls() -> None:
    """BlueOS serves the page under /extensionv2/NAME/: an absolute "/status" would leave it."""
    static = ROOT / "companion" / "service" / "static"
    absolute = re.compile(
        r"""(?:href|src|action)\s*=\s*["']/(?!/)|(?:fetch|EventSource|WebSocket)\(\s*["'`]/"""
        r"""|url\(\s*["']?/(?!/)"""
    )
    found = [
        f"{f.name}:{n}: {line.strip()}"
        for f in sorted(static.iterdir())
        if f.suffix in (".html", ".js", ".css")
        for n, line in enumerate(f.read_text(encoding="utf-8").splitlines(), 1)
        if absolute.search(line)
    ]
    assert not found, "absolute URLs: " + "; ".join(found)


def test_readme_links_the_blueos_page() -> None:
    assert "docs/blueos.md" in (ROOT / "README.md").read_text(encoding="utf-8")


def _docker_answers() -> bool:
    if shutil.which("docker") is None:
        return False
    r = subprocess.run(["docker", "info"], capture_output=True, timeout=20, check=False)
    return r.returncode == 0


@pytest.mark.slow
def test_the_image_builds_and_carries_the_labels(labels: dict[str, str]) -> None:
    if os.environ.get("COMPANION_DOCKER_BUILD") != "1":
        pytest.skip("set COMPANION_DOCKER_BUILD=1 to build the image (needs the network)")
    if not _docker_answers():
        pytest.skip("no Docker daemon answers here")
    tag = "companion-nav:test"
    subprocess.run(["docker", "build", "-t", tag, str(ROOT)], check=True, timeout=1800)
    r = subprocess.run(
        ["docker", "image", "inspect", tag, "--format", "{{json .Config.Labels}}"],
        capture_output=True,
        text=True,
        check=True,
    )
    built = json.loads(r.stdout)
    assert json.loads(built["permissions"]) == json.loads(labels["permissions"])
    assert built["version"] == labels["version"]
