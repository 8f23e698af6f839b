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


def test_nothing_said_runs_the_bundled_engine_and_says_it_is_the_default(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    from calib.calibration import load_calibration
    from companion.config import BUNDLED, resolve_engine
    from companion.service.bridge import load_engine

    cfg = load_config(_write(tmp_path, GOOD), env={})
    with caplog.at_level("WARNING"):
        setup = resolve_engine(cfg.engine)
    assert setup.default and setup.notes == () and not caplog.records
    assert setup.model == BUNDLED.model and setup.calibration == str(BUNDLED.calibration)
    assert setup.method == "adaptive" and setup.weight == "adaptive"
    # The reported-variance scale is the calibration's, fitted on its held-out folds (not
    # the option's default of 1).
    assert setup.options.output_var_scale != 1.0
    assert setup.options == load_calibration(BUNDLED.calibration).options
    # Never pure dead reckoning by default: fixes are weighted, gated.
    assert setup.options.adaptive_alpha and setup.options.gating
    engine = load_engine(cfg.engine)
    assert engine.setup is not None and engine.setup.default


@pytest.mark.parametrize(
    ("engine", "env", "said"),
    [
        ('fusion = "none"\n', {}, ["no calibration file", "weight alpha 1 (fixes unused)"]),
        (
            "",
            {"COMPANION_ENGINE_FUSION": "none"},
            ["no calibration file", "alpha 1 (fixes unused)"],
        ),
        (
            'fusion = "none"\nalpha = 0.8\ngating = true\n',
            {},
            ["engine.alpha = 0.8", "engine.gating = True"],
        ),
        (
            "gating = false\n",
            {},
            ["engine.gating overridden", "engine.gating = False overrides True"],
        ),
        (
            "output_var_scale = 1.0\n",
            {},
            ["engine.output_var_scale overridden", "engine.output_var_scale = 1.0 overrides"],
        ),
    ],
)
def test_any_other_engine_is_named_in_the_notes_and_the_log(
    tmp_path: Path,
    caplog: pytest.LogCaptureFixture,
    engine: str,
    env: dict[str, str],
    said: list[str],
) -> None:
    from companion.config import BUNDLED, resolve_engine

    cfg = load_config(_write(tmp_path, GOOD + "\n[engine]\n" + engine), env=env)
    with caplog.at_level("WARNING"):
        setup = resolve_engine(cfg.engine)
    assert not setup.default
    assert setup.notes[0].startswith(f"engine: not the bundled default ({BUNDLED.name}): ")
    text = " | ".join(setup.notes)
    for words in said:
        assert words in text, (words, text)
    assert any("not the bundled default" in r.message for r in caplog.records)


def test_a_model_file_with_the_bundled_calibration_is_named(tmp_path: Path) -> None:
    from companion.config import resolve_engine
    from models.dead_reckoning import DeadReckoning

    DeadReckoning().save(tmp_path / "dr.npz")
    cfg = load_config(_write(tmp_path, GOOD + '\n[engine]\nmodel = "dr.npz"\n'), env={})
    setup = resolve_engine(cfg.engine)
    assert setup.model == str(tmp_path / "dr.npz") and not setup.default
    assert "model dr.npz" in setup.notes[0]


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


def test_every_section_takes_its_scalar_keys_from_the_environment(tmp_path: Path) -> None:
    p = _write(tmp_path, GOOD + '\n[mavlink]\nconnection = "udpout:127.0.0.1:14550"\n')
    env = {
        "COMPANION_MAVLINK_CONNECTION": "udpout:127.0.0.1:14600",
        "COMPANION_MAVLINK_OUTPUTS": "gps_input,vision_position_estimate",
        "COMPANION_ENGINE_ALPHA": "0.9",
        "COMPANION_ENGINE_GATING": "true",
        "COMPANION_LOGGING_ENABLED": "false",
        "COMPANION_SERVICE_STATUS_INTERVAL_S": "0.5",
        "COMPANION_ORIGIN_ALTITUDE_M": "-3",
    }
    cfg = load_config(p, env=env)
    assert cfg.mavlink is not None and cfg.mavlink.connection.endswith(":14600")
    assert [o.value for o in cfg.mavlink.outputs] == ["gps_input", "vision_position_estimate"]
    assert cfg.engine.alpha == 0.9 and cfg.engine.options == {"gating": True}
    assert cfg.logging.enabled is False and cfg.service.status_interval_s == 0.5
    assert cfg.origin is not None and cfg.origin.altitude_m == -3.0
    with pytest.raises(ConfigError, match="COMPANION_ENGINE_ALFA: unknown setting"):
        load_config(p, env={"COMPANION_ENGINE_ALFA": "1"})
    with pytest.raises(ConfigError, match="COMPANION_LOGGING_ENABLED: must be true or false"):
        load_config(p, env={"COMPANION_LOGGING_ENABLED": "maybe"})


def test_engine_keys_override_a_calibration_file_and_say_so(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    from companion.config import BUNDLED_CALIBRATION, resolve_engine
    from companion.service.bridge import load_engine

    base = GOOD + f'\n[engine]\nfusion = "{BUNDLED_CALIBRATION}"\n'
    plain = resolve_engine(load_config(_write(tmp_path, base), env={}).engine)
    assert plain.method == "adaptive" and plain.notes == ()
    assert plain.options.adaptive_alpha and plain.options.gating
    cfg = load_config(
        _write(tmp_path, base + "beta = 0.2\nlatency_compensation = true\ngating = false\n"),
        env={},
    )
    with caplog.at_level("WARNING"):
        engine = load_engine(cfg.engine)
    assert engine.params.beta == 0.2
    assert engine.options.latency_compensation and not engine.options.gating
    assert engine.options.process_noise_scale == plain.options.process_noise_scale  # kept
    assert any("engine.beta = 0.2 overrides" in n for n in engine.notes)
    assert any("engine.gating = False overrides True" in n for n in engine.notes)
    assert any("overrides" in r.message for r in caplog.records)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("[record]\nmax_file_mib = 16", "[record]\nmax_file_mib = inf"), r"record.max_file_mib"),
        (
            ("[record]\nmax_file_mib = 16", "[engine]\ndvl_hold_s = inf"),
            r"engine.dvl_hold_s: must be a finite",
        ),
        (("[record]\nmax_file_mib = 16", "[engine]\nalpha = 1.5"), r"engine.alpha: must be <= 1"),
        (
            ("[record]\nmax_file_mib = 16", "[engine]\ngate_probability = 1.0"),
            r"engine.*gate_probability",
        ),
        (("[record]\nmax_file_mib = 16", "[mavlink]\noutputs = []"), r"mavlink.outputs"),
        (
            ('channel = "nav"', 'channel = "nav", bitrate = -5'),
            r"sources.dvl.transport.bitrate: must be >= 1",
        ),
        (('interface = "virtual"', 'interface = "nosuchbus"'), r"not a python-can interface"),
        (
            ("baudrate = 115200", 'baudrate = "fast"'),
            r"sources.ins.transport.baudrate: must be an integer",
        ),
    ],
)
def test_values_are_checked_at_load(tmp_path: Path, edit: tuple[str, str], message: str) -> None:
    text = GOOD.replace(*edit)
    assert text != GOOD
    with pytest.raises(ConfigError, match=message):
        load_config(_write(tmp_path, text), env={})


def test_relative_paths_are_relative_to_the_config_file(tmp_path: Path) -> None:
    """Every path a config names (logging.dir, service.status_file, DBC, model files) is read
    relative to the config's folder, not to wherever `companion run` was started."""
    cfg_dir = tmp_path / "etc"
    cfg_dir.mkdir()
    path = cfg_dir / "bridge.toml"
    path.write_text(
        'version = 1\n[sources.usbl]\ncodec = "usbl"\n'
        'transport = { type = "udp", host = "127.0.0.1", port = 10110 }\n'
        '[service]\nstatus_file = "run/status.json"\n[logging]\ndir = "logs"\n'
    )
    cfg = load_config(path, env={})
    assert cfg.service.status_file == str((cfg_dir / "run" / "status.json").resolve())
    assert cfg.logging.dir == str((cfg_dir / "logs").resolve())
