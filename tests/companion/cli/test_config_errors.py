"""Every config error names the file and the line: ``FILE:LINE: key: message`` (issue 18).

Three kinds of error used to come out without a line (or without the file): TOML that does
not parse (tomllib's own "at line N" stayed inside the message), a key that is missing
(``version``, ``sources``, a transport without ``type``), and what is found only when ``run``
starts (a calibration, model or parameter file that is not one, a MAVLink endpoint that cannot
be opened, a signing key that cannot be read). Each case runs ``companion run`` /
``companion record`` in-process (:func:`companion.cli.main.main`) and checks the exact line.
"""

from __future__ import annotations

import re
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

from companion.cli.main import main
from companion.config import line_of, load_config
from drivers.errors import ConfigError

USBL = (
    '[sources.usbl]\ncodec = "usbl"\n'
    'transport = { type = "udp", host = "127.0.0.1", port = {port} }\n'
)


@pytest.fixture
def busy_udp_port() -> Iterator[int]:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        yield int(s.getsockname()[1])


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _files(tmp: Path) -> None:
    """The broken files the cases point at."""
    (tmp / "bad.json").write_text("{not json")
    (tmp / "other.json").write_text('{"format": "something-else"}')
    (tmp / "bad.npz").write_text("not a zip file")
    (tmp / "empty.key").write_text("")


#: (name, commands, config text after ``version = 1``, the expected line's marker, message).
#: ``{port}``: a free UDP port; ``{busy}``: one that is taken; ``{tmp}``: the test's folder.
CASES: list[tuple[str, tuple[str, ...], str, str, str]] = [
    ("toml_unclosed_header", ("run", "record"), "[sources.usbl\ncodec = 1\n", "[sources.usbl", "not valid TOML: Expected ']'"),
    ("toml_duplicate_key", ("run", "record"), USBL + "[engine]\nalpha = 0.5\nalpha = 0.6\n", "alpha = 0.6", "not valid TOML: Cannot overwrite a value"),
    ("toml_bad_value", ("run", "record"), USBL + "[engine]\nalpha = .5\n", "alpha = .5", "not valid TOML: Invalid value"),
    ("toml_nested_deeply", ("run",), USBL + "[engine]\nx = " + "[" * 5000 + "]" * 5000 + "\n", "x = [[[", "nested too deeply"),
    ("no_version", ("run", "record"), "", "", "version: must be 1"),
    ("no_sources", ("run", "record"), "[engine]\n", "", "sources: at least one [sources.NAME] table"),
    ("codec_option_typo_in_its_own_table", ("run", "record"), USBL + '[sources.usbl.codec_options]\n\nchecksum_requird = true\n', "checksum_requird", "sources.usbl.codec_options.checksum_requird: unknown key; known here:"),
    ("transport_without_type", ("run", "record"), '[sources.usbl]\ncodec = "usbl"\ntransport = { host = "127.0.0.1" }\n', "transport = {", "sources.usbl.transport.type: is required"),
    ("transport_type_in_its_table", ("run", "record"), '[sources.usbl]\ncodec = "usbl"\n[sources.usbl.transport]\nhost = "127.0.0.1"\n', "[sources.usbl.transport]", "sources.usbl.transport.type: is required"),
    ("calibration_not_json", ("run",), USBL + '[engine]\nfusion = "{tmp}/bad.json"\n', "fusion =", "engine.fusion: {tmp}/bad.json: cannot read calibration"),
    ("calibration_other_format", ("run",), USBL + '[engine]\nfusion = "{tmp}/other.json"\n', "fusion =", "engine.fusion: {tmp}/other.json: not a companion-calibration file"),
    ("model_not_a_model", ("run",), USBL + '[engine]\nmodel = "{tmp}/bad.npz"\n', "model =", "engine.model: {tmp}/bad.npz: not a model file"),
    ("ekf_params_not_json", ("run",), USBL + '[engine]\nestimator = "ekf"\nekf_params = "{tmp}/bad.json"\n', "ekf_params =", "engine.ekf_params: {tmp}/bad.json: not JSON"),
    ("mavlink_port_in_use", ("run",), USBL + '[mavlink]\nconnection = "udpin:127.0.0.1:{busy}"\n', "connection =", "mavlink.connection: udpin:127.0.0.1:{busy}: [Errno 98]"),
    ("mavlink_key_missing", ("run",), USBL + '[mavlink]\nconnection = "udpout:127.0.0.1:{port}"\nsigning_key_file = "{tmp}/nosuch.key"\n', "signing_key_file =", "mavlink.signing_key_file: cannot read {tmp}/nosuch.key"),
    ("mavlink_key_empty", ("run",), USBL + '[mavlink]\nconnection = "udpout:127.0.0.1:{port}"\nsigning_key_file = "{tmp}/empty.key"\n', "signing_key_file =", "mavlink.signing_key_file: {tmp}/empty.key is empty"),
    # Errors that had their line before, kept: a sample of each kind.
    ("port_in_use", ("run", "record"), USBL.replace("{port}", "{busy}"), "transport =", "sources.usbl.transport: udp 127.0.0.1:{busy}: cannot bind"),
    ("unknown_key", ("run", "record"), USBL + "[status_page]\nallowed_host = []\n", "allowed_host =", "status_page.allowed_host: unknown key"),
    ("page_host_with_port", ("run", "record"), USBL + '[status_page]\nallowed_hosts = ["rov.local:8090"]\n', "allowed_hosts =", "status_page.allowed_hosts[0]: must be a host name"),
    ("page_header_timeout", ("run", "record"), USBL + "[status_page]\nheader_timeout_s = 0\n", "header_timeout_s =", "status_page.header_timeout_s: must be >= 0.05"),
]  # fmt: skip


def _params() -> list[object]:
    return [
        pytest.param(command, body, marker, message, id=f"{name}-{command}")
        for name, commands, body, marker, message in CASES
        for command in commands
    ]


@pytest.mark.parametrize(("command", "body", "marker", "message"), _params())
def test_every_config_error_names_file_and_line(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    busy_udp_port: int,
    command: str,
    body: str,
    marker: str,
    message: str,
) -> None:
    _files(tmp_path)

    def fill(s: str) -> str:
        return (
            s.replace("{port}", str(_free_udp_port()))
            .replace("{busy}", str(busy_udp_port))
            .replace("{tmp}", str(tmp_path))
        )

    text = fill(("version = 1\n" if not message.startswith("version") else "") + body)
    text += f'[logging]\ndir = "{tmp_path / "logs"}"\n' if "[logging]" not in text else ""
    cfg = tmp_path / "bridge.toml"
    cfg.write_text(text)
    argv = ["run", "--config", str(cfg)]
    if command == "record":
        argv = ["record", "--config", str(cfg), "--out", str(tmp_path / "rec"), "--duration", "1"]
    rc = main(argv)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    expected = next((i + 1 for i, ln in enumerate(text.splitlines()) if marker in ln), 1)
    m = re.match(rf"companion {command}: error: (.+?):(\d+): (.*)$", lines[0])
    assert m, lines[0]
    assert (m.group(1), int(m.group(2))) == (str(cfg), expected), lines[0]
    assert fill(message) in m.group(3), lines[0]


def test_a_missing_file_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(tmp_path))}/nosuch.toml: cannot read"):
        load_config(tmp_path / "nosuch.toml", env={})


def test_a_file_that_is_not_utf8_names_the_line(tmp_path: Path) -> None:
    p = tmp_path / "bridge.toml"
    p.write_bytes(b"version = 1\n# caf\xe9 (latin-1)\n")
    with pytest.raises(
        ConfigError, match=rf"^{re.escape(str(p))}:2: cannot read config: not UTF-8"
    ):
        load_config(p, env={})


def test_the_environment_names_the_variable_not_a_line(tmp_path: Path) -> None:
    p = tmp_path / "bridge.toml"
    p.write_text("version = 1\n" + USBL.replace("{port}", "1"))
    with pytest.raises(ConfigError, match=r"^environment: COMPANION_STATUS_PAGE_PORT: must be"):
        load_config(p, env={"COMPANION_STATUS_PAGE_PORT": "x"})


@pytest.mark.parametrize(
    ("dotted", "line"),
    [
        ("sources.usbl.transport.port", 4),  # in the inline table
        ("sources.usbl.transport.type", 4),  # missing: the line of its table
        ("sources.usbl.clock", 2),  # missing: the header
        ("sources.dvl.transport.channel", 8),  # under its own header
        ("sources.dvl.transport.bitrate", 7),  # missing there: that header
        ("engine.alpha", 10),
        ("version", 1),
        ("nosuch", None),
    ],
)
def test_line_of(dotted: str, line: int | None) -> None:
    text = (
        "version = 1\n"  # 1
        "[sources.usbl]\n"  # 2
        'codec = "usbl"\n'  # 3
        'transport = { host = "127.0.0.1", port = 1 }\n'  # 4
        "[sources.dvl]\n"  # 5
        'codec = "dvl_can"\n'  # 6
        "[sources.dvl.transport]\n"  # 7
        'channel = "can0"\n'  # 8
        "[engine]\n"  # 9
        "alpha = 0.5\n"  # 10
    )
    assert line_of(text, dotted) == line
