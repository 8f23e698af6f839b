"""Config loading: typos and bad values name the key and line; precedence CLI > env > file."""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.config import load_config
from drivers.errors import ConfigError

GOOD = """\
version = 1

[origin]
latitude_deg = 30.7
longitude_deg = 114.35

[sources.ins]
codec = "vectornav"
transport = { type = "serial", port = "/dev/ttyUSB0", baudrate = 115200 }

[sources.dvl]
codec = "dvl_can"
transport = { type = "can", interface = "virtual", channel = "nav" }
clock = { jump_threshold_s = 5.0 }

[record]
max_file_mib = 16
"""


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bridge.toml"
    p.write_text(text)
    return p


def test_good_config(tmp_path: Path) -> None:
    cfg = load_config(_write(tmp_path, GOOD), env={})
    assert set(cfg.sources) == {"ins", "dvl"}
    assert cfg.sources["dvl"].kind == "can" and cfg.sources["ins"].kind == "bytes"
    assert cfg.origin is not None and cfg.origin.latitude_deg == 30.7
    assert cfg.record.max_file_mib == 16


def test_precedence_cli_over_env_over_file(tmp_path: Path) -> None:
    p = _write(tmp_path, GOOD)
    assert load_config(p, env={"COMPANION_RECORD_MAX_FILE_MIB": "8"}).record.max_file_mib == 8
    cfg = load_config(
        p, env={"COMPANION_RECORD_MAX_FILE_MIB": "8"}, overrides={"record": {"max_file_mib": 4}}
    )
    assert cfg.record.max_file_mib == 4
    with pytest.raises(ConfigError, match="COMPANION_RECORD_MAX_FILE_MIB: must be a number"):
        load_config(p, env={"COMPANION_RECORD_MAX_FILE_MIB": "big"})


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            ("baudrate = 115200", "baudrat = 115200"),
            r"bridge.toml:9: sources.ins.transport.baudrat: unknown key",
        ),
        (
            ('interface = "virtual"', 'interface = "udp_multicast"'),
            r"sources.dvl.transport: .*not allowed",
        ),
        (
            ("[record]\nmax_file_mib = 16", "[record]\nmax_file_mb = 16"),
            r"bridge.toml:17: record.max_file_mb: unknown key",
        ),
        (
            ('codec = "vectornav"', 'codec = "vectornov"'),
            r"bridge.toml:8: sources.ins.codec: unknown codec 'vectornov'",
        ),
        (("version = 1", "version = 2"), r"bridge.toml:1: version: must be 1"),
        (
            ("latitude_deg = 30.7", "latitude_deg = 'north'"),
            r"origin.latitude_deg: must be a number",
        ),
        (
            ('[sources.ins]\ncodec = "vectornav"', '[sources.ins]\ncodek = "vectornav"'),
            r"bridge.toml:8: sources.ins.codek: unknown key",
        ),
        (("[origin]", "[origine]"), r"origine: unknown key"),
        (("max_file_mib = 16", "max_file_mib = 16\n["), r"not valid TOML"),
    ],
)
def test_bad_config_names_key_and_line(tmp_path: Path, edit: tuple[str, str], message: str) -> None:
    text = GOOD.replace(*edit)
    assert text != GOOD
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError, match=message):
        load_config(p, env={})


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(tmp_path / "nope.toml")
