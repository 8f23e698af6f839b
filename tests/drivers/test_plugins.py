"""Entry-point plugins: a codec and a transport from another package, found by name.

The plugin package (``tests/data/plugin/companion_demo_plugin.py``) is copied to a temporary
folder together with a ``*.dist-info`` whose ``entry_points.txt`` registers it, and that
folder is put on ``sys.path``: exactly what installing such a package does.
"""

from __future__ import annotations

import logging
import shutil
import sys
from pathlib import Path

import pytest

from companion.config import load_config
from drivers.codecs.registry import available_codecs, codec_info, make_codec
from drivers.errors import ConfigError, TransportClosed
from drivers.frames import DepthFrame, Received, Rejection, RejectReason
from drivers.frontend import Frontend
from drivers.transports.registry import available_transports, open_transport

from support import DATA

PLUGIN = DATA / "plugin" / "companion_demo_plugin.py"
ENTRY_POINTS = """\
[companion.codecs]
demo_depth = companion_demo_plugin:DemoDepthCodec
demo_missing = companion_demo_plugin_nowhere:Codec
demo_not_a_codec = companion_demo_plugin:DemoDepthOptions
vectornav = companion_demo_plugin:DemoDepthCodec
demo_buggy = companion_demo_plugin:DemoBuggyCodec
demo_bad_build = companion_demo_plugin:DemoBadBuildCodec
demo_malformed = companion demo plugin

[companion.transports]
demo_file = companion_demo_plugin:DemoFileTransport
demo_not_a_transport = companion_demo_plugin:DemoDepthCodec
"""


@pytest.fixture
def plugin(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    site = tmp_path / "site"
    info = site / "companion_demo_plugin-0.1.dist-info"
    info.mkdir(parents=True)
    shutil.copy(PLUGIN, site / PLUGIN.name)
    (info / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: companion-demo-plugin\nVersion: 0.1\n", encoding="utf-8"
    )
    (info / "entry_points.txt").write_text(ENTRY_POINTS, encoding="utf-8")
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.delitem(sys.modules, "companion_demo_plugin", raising=False)
    return tmp_path


def _config(tmp_path: Path, source: str) -> Path:
    path = tmp_path / "bridge.toml"
    path.write_text(f"version = 1\n{source}", encoding="utf-8")
    return path


def test_config_naming_a_plugin_codec_and_transport_loads_and_decodes(plugin: Path) -> None:
    data = plugin / "depth.txt"
    data.write_bytes(b"D,1.5\nnonsense\nD,2.25\n")
    cfg = load_config(
        _config(
            plugin,
            '[sources.depth]\ncodec = "demo_depth"\ncodec_options = { scale = 2.0 }\n'
            f'transport = {{ type = "demo_file", path = "{data}" }}\n',
        ),
        env={},
    )
    spec = cfg.sources["depth"]
    assert spec.kind == "bytes" and type(spec.options).__name__ == "DemoDepthOptions"
    assert spec.options.scale == 2.0
    transport = open_transport("depth", spec.kind, spec.transport)
    frontend = Frontend(cfg.sources)
    items = []
    with pytest.raises(TransportClosed):
        while True:
            rec = transport.read(1.0)
            if rec is not None:
                items += frontend.push(rec)
    depths = [i.depth_m for i in items if isinstance(i, DepthFrame)]
    assert depths == [3.0, 4.5]
    assert [i.raw for i in items if isinstance(i, Rejection)] == [b"nonsense"]
    assert frontend.pipelines["depth"].stats.decoded["depth"] == 2


def test_a_plugin_codec_option_is_checked_like_a_builtin_one(plugin: Path) -> None:
    body = (
        '[sources.depth]\ncodec = "demo_depth"\n'
        'transport = { type = "demo_file", path = "x" }\n'
        "codec_options = { scale = -1.0 }\n"
    )
    with pytest.raises(
        ConfigError, match=r"bridge.toml:5: sources.depth.codec_options.scale: must be > 0"
    ):
        load_config(_config(plugin, body), env={})
    with pytest.raises(ConfigError, match=r"codec 'demo_depth': unknown option.* scal"):
        make_codec("demo_depth", "s", {"scal": 2.0})


def test_broken_plugins_are_logged_and_leave_the_builtins_alone(
    plugin: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.ERROR):
        codecs = available_codecs()
        transports = available_transports()
    assert "demo_depth" in codecs and "demo_file" in transports
    for name in ("demo_missing", "demo_not_a_codec", "demo_not_a_transport"):
        assert name not in codecs and name not in transports
        assert any(name in r.getMessage() for r in caplog.records if r.levelno == logging.ERROR)
    # A plugin cannot take a built-in's name; the built-ins still work.
    assert codec_info("vectornav").target == "drivers.codecs.vectornav:VectorNavCodec"
    assert any(
        "'vectornav'" in r.getMessage() and "built-in" in r.getMessage() for r in caplog.records
    )
    assert type(make_codec("vectornav", "ins", {})).__name__ == "VectorNavCodec"


@pytest.mark.parametrize(
    ("source", "match"),
    [
        ('codec = "demo_missing"\ntransport = { type = "udp" }\n', r"sources.s.codec: codec 'demo_missing': its plugin .* cannot be used: ModuleNotFoundError"),
        ('codec = "demo_not_a_codec"\ntransport = { type = "udp" }\n', r"codec 'demo_not_a_codec': .*not a codec class"),
        ('codec = "demo_depth"\ntransport = { type = "demo_not_a_transport" }\n', r"sources.s.transport.type: transport type 'demo_not_a_transport': .*not a Transport subclass"),
        ('codec = "demo_depth"\ntransport = { type = "demo_nosuch" }\n', r"unknown transport 'demo_nosuch'; known: .*demo_file"),
    ],
)  # fmt: skip
def test_naming_a_broken_plugin_says_why(plugin: Path, source: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        load_config(_config(plugin, "[sources.s]\n" + source), env={})


def test_without_the_package_its_names_are_unknown(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown codec 'demo_depth'; known: dvl_can, gga"):
        codec_info("demo_depth")


def test_a_codec_that_raises_is_a_counted_rejection_and_the_stream_goes_on(
    plugin: Path, caplog: pytest.LogCaptureFixture
) -> None:
    cfg = load_config(
        _config(
            plugin,
            '[sources.depth]\ncodec = "demo_buggy"\n'
            'transport = { type = "demo_file", path = "x" }\n',
        ),
        env={},
    )
    frontend = Frontend(cfg.sources)
    items = []
    with caplog.at_level(logging.ERROR):
        for i, chunk in enumerate([b"D,1\n", b"boom\n", b"D,2\n", b"boom\n", b"D,3\n"]):
            items += frontend.push(Received("depth", float(i), chunk))
    assert [i.depth_m for i in items if isinstance(i, DepthFrame)] == [1.0, 2.0, 3.0]
    errors = [i for i in items if isinstance(i, Rejection)]
    assert [(r.reason, r.raw) for r in errors] == [(RejectReason.CODEC_ERROR, b"boom\n")] * 2
    assert "ZeroDivisionError" in errors[0].detail
    assert frontend.pipelines["depth"].codec_errors == 2
    logged = [r for r in caplog.records if "raised ZeroDivisionError" in r.getMessage()]
    assert len(logged) == 1  # once per burst, not once per input


def test_a_plugin_that_fails_to_build_is_a_config_error_naming_it(plugin: Path) -> None:
    cfg = load_config(
        _config(
            plugin,
            '[sources.depth]\ncodec = "demo_bad_build"\n'
            'transport = { type = "demo_file", path = "x" }\n',
        ),
        env={},
    )
    with pytest.raises(
        ConfigError,
        match=r"source 'depth': codec 'demo_bad_build' \(plugin "
        r"companion_demo_plugin:DemoBadBuildCodec\) could not be built: KeyError",
    ):
        Frontend(cfg.sources)


def test_a_malformed_entry_point_and_a_broken_plugin_are_one_line_each(
    plugin: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with pytest.raises(ConfigError, match=r"malformed entry point value 'companion demo plugin'"):
        codec_info("demo_malformed")
    with caplog.at_level(logging.ERROR), pytest.raises(ConfigError, match="demo_missing"):
        codec_info("demo_missing")
    assert not caplog.records  # the error says it; no log line repeats it
