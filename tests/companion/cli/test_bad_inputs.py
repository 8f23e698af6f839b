"""Bad sessions and bad configs: one line naming the key or the file, exit 2, no traceback.

Each case is one the issue found giving a traceback, or being accepted when it should not:
manifests (``sources.ins = null``, a NaN anchor, an origin out of range or ``"here"``, deeply
nested JSON, a data file that is a directory, CRLF chunk files, names and kinds that break the
rules) and configs (a 400-digit number, deeply nested TOML, ``logging.dir`` under /proc,
``dvl_hold_s = inf``, ``outputs = []``, a CAN interface that does not exist, a UDP port in use
or out of range, a bad source name or kind, a missing DBC file). The commands run in-process
(:func:`companion.cli.main.main`), as the console script does.
"""

from __future__ import annotations

import json
import socket
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from companion.cli.main import main

GOOD_MANIFEST: dict[str, Any] = {
    "format": "companion-session",
    "version": 1,
    "created_utc": "2026-01-01T00:00:00.000000Z",
    "monotonic_anchor_s": 1.0,
    "software": {"name": "companion-nav", "version": "0"},
    "origin": None,
    "sources": {
        "ins": {
            "kind": "bytes",
            "codec": "vectornav",
            "codec_options": {},
            "transport": {},
            "clock": {},
            "latency_s": 0.0,
            "extra": {},
        }
    },
    "extra": {},
}
LINE = "1.000000 24564e594d52\n"


def _session(tmp_path: Path, edit: Callable[[dict[str, Any]], Any], data: Any = LINE) -> Path:
    d = tmp_path / "s"
    d.mkdir()
    m = json.loads(json.dumps(GOOD_MANIFEST))
    edit(m)
    (d / "manifest.json").write_text(json.dumps(m))
    if data is None:
        (d / "ins.000.chunks").mkdir()
    else:
        (d / "ins.000.chunks").write_bytes(data.encode() if isinstance(data, str) else data)
    return d


def _one_line_exit_2(capsys: pytest.CaptureFixture[str], argv: list[str], match: str) -> str:
    rc = main(argv)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == 2, err
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert match in lines[0], lines[0]
    return lines[0]


SESSION_CASES: list[tuple[str, Callable[[dict[str, Any]], Any], Any, str]] = [
    ("ins_null", lambda m: m["sources"].__setitem__("ins", None), LINE, "source 'ins': must be an object"),
    ("anchor_nan", lambda m: m.__setitem__("monotonic_anchor_s", float("nan")), LINE, "'monotonic_anchor_s' must be a finite number"),
    ("created_bad", lambda m: m.__setitem__("created_utc", "yesterday"), LINE, "'created_utc' 'yesterday' is not an ISO 8601"),
    ("origin_95", lambda m: m.__setitem__("origin", {"latitude_deg": 95.0, "longitude_deg": 0.0}), LINE, "origin.latitude_deg: 95.0 is outside"),
    ("origin_here", lambda m: m.__setitem__("origin", "here"), LINE, "'origin' must be null or an object"),
    ("origin_nan", lambda m: m.__setitem__("origin", {"latitude_deg": 1.0, "longitude_deg": float("nan")}), LINE, "origin.longitude_deg: must be a finite number"),
    ("data_dir", lambda m: None, None, "not a regular file"),
    ("crlf", lambda m: None, "1.000000 2456\r\n2.000000 2456\r\n", "CR LF"),
    ("bad_name", lambda m: m["sources"].__setitem__("../x", m["sources"].pop("ins")), LINE, "source name '../x'"),
    ("bad_kind", lambda m: m["sources"]["ins"].__setitem__("kind", "can"), LINE, "kind 'can' does not match codec 'vectornav'"),
    ("bad_codec", lambda m: m["sources"]["ins"].__setitem__("codec", "nosuch"), LINE, "unknown codec 'nosuch'"),
    ("latency_inf", lambda m: m["sources"]["ins"].__setitem__("latency_s", float("inf")), LINE, "latency_s must be a finite number"),
    ("codec_option", lambda m: m["sources"]["ins"].__setitem__("codec_options", {"zzz": 1}), LINE, "manifest.json: source 'ins': codec 'vectornav': unknown option(s) zzz"),
]  # fmt: skip


@pytest.mark.parametrize("command", ["inspect", "replay"])
@pytest.mark.parametrize(
    ("edit", "data", "match"),
    [c[1:] for c in SESSION_CASES],
    ids=[c[0] for c in SESSION_CASES],
)
def test_bad_session_is_one_line_and_exit_2(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    command: str,
    edit: Callable[[dict[str, Any]], Any],
    data: Any,
    match: str,
) -> None:
    d = _session(tmp_path, edit, data)
    line = _one_line_exit_2(
        capsys, [command, str(d)] + (["--quiet"] * (command == "replay")), match
    )
    assert str(d) in line  # names the file


def test_deeply_nested_manifest(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = tmp_path / "s"
    d.mkdir()
    (d / "manifest.json").write_text("[" * 100_000 + "]" * 100_000)
    _one_line_exit_2(capsys, ["inspect", str(d)], "nested too deeply")


@pytest.fixture
def busy_udp_port() -> Iterator[int]:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        yield int(s.getsockname()[1])


USBL = '[sources.usbl]\ncodec = "usbl"\ntransport = { type = "udp", host = "127.0.0.1", port = {port} }\n'
CONFIG_CASES: list[tuple[str, str, str]] = [
    ("alpha_400_digits", USBL + "[engine]\nalpha = 1" + "0" * 400 + "\n", "engine.alpha: must be a finite number, got an integer of 401 digits"),
    ("nested_toml", USBL + "[engine]\nx = " + "[" * 5000 + "]" * 5000 + "\n", "nested too deeply"),
    ("log_dir_proc", USBL + '[logging]\ndir = "/proc/companion-logs"\n', "logging.dir: cannot use /proc/companion-logs"),
    ("log_dir_file", USBL + '[logging]\ndir = "{tmp}/a-file/logs"\n', "logging.dir: cannot use"),
    ("status_file_proc", USBL + '[service]\nstatus_file = "/proc/companion/status.json"\n[logging]\nenabled = false\n', "service.status_file: cannot write"),
    ("dvl_hold_inf", USBL + "[engine]\ndvl_hold_s = inf\n", "engine.dvl_hold_s: must be a finite number"),
    ("latency_inf", USBL + "latency_s = inf\n", "sources.usbl.latency_s: must be a finite number"),
    ("outputs_empty", USBL + '[mavlink]\nconnection = "udpout:127.0.0.1:14550"\noutputs = []\n', "mavlink.outputs: name at least one output"),
    ("no_such_bus", '[sources.dvl]\ncodec = "dvl_can"\ntransport = { type = "can", interface = "nosuchbus", channel = "x" }\n', "interface 'nosuchbus' is not a python-can interface"),
    ("port_x", USBL.replace("{port}", '"x"'), "sources.usbl.transport.port: must be an integer, got 'x'"),
    ("port_negative", USBL.replace("{port}", "-5"), "sources.usbl.transport.port: must be >= 0, got -5"),
    ("port_busy", USBL, "sources.usbl.transport: udp 127.0.0.1:{port}: cannot bind: Address already in use"),
    ("host_unknown", USBL.replace("127.0.0.1", "no-such-host.invalid"), "sources.usbl.transport: udp no-such-host.invalid"),
    ("name_digit", USBL.replace("sources.usbl", "sources.9usbl"), "sources.9usbl: source names use letters"),
    ("kind_mismatch", '[sources.usbl]\ncodec = "usbl"\ntransport = { type = "can", interface = "virtual", channel = "x" }\n', "a bytes source needs type"),
    ("dbc_missing", '[sources.dvl]\ncodec = "dvl_can"\ncodec_options = { dbc = "nosuch.dbc" }\ntransport = { type = "can", interface = "virtual", channel = "x" }\n', "nosuch.dbc: cannot read it"),
    ("usbl_range_inverted", USBL + "codec_options = { limits = { depth_m = [100, 0] } }\n", "limits.depth_m"),
]  # fmt: skip


def _config_params() -> list[Any]:
    """Each case under run and record (record has no field log and no status file)."""
    out = []
    for name, body, match in CONFIG_CASES:
        for command in ("run", "record"):
            if command == "record" and ("[logging]" in body or "status_file" in body):
                continue
            out.append(pytest.param(command, body, match, id=f"{name}-{command}"))
    return out


@pytest.mark.parametrize(("command", "body", "match"), _config_params())
def test_bad_config_is_one_line_and_exit_2(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    busy_udp_port: int,
    command: str,
    body: str,
    match: str,
) -> None:
    (tmp_path / "a-file").write_text("x")
    text = "version = 1\n" + body.replace("{port}", str(busy_udp_port)).replace(
        "{tmp}", str(tmp_path)
    )
    if "[logging]" not in text:
        text += f'[logging]\ndir = "{tmp_path / "logs"}"\n'
    cfg = tmp_path / "bridge.toml"
    cfg.write_text(text)
    argv = ["run", "--config", str(cfg)]
    if command == "record":
        argv = ["record", "--config", str(cfg), "--out", str(tmp_path / "rec"), "--duration", "2"]
    line = _one_line_exit_2(capsys, argv, match.replace("{port}", str(busy_udp_port)))
    assert str(cfg) in line  # names the file (and the line where the key is)
