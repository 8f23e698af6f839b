"""The example config shipped for users loads and validates as it is."""

from __future__ import annotations

from companion.config import BUNDLED, load_config, resolve_engine

from support import ROOT

EXAMPLE = ROOT / "companion" / "configs" / "bridge.example.toml"


def test_example_config_is_valid() -> None:
    cfg = load_config(EXAMPLE, env={})
    assert set(cfg.sources) == {"ins", "dvl", "usbl"}
    # No engine chosen: the bundled one, said to be the default.
    assert cfg.engine.model == "bundled" and cfg.engine.fusion == "bundled"
    assert cfg.engine.alpha is None
    setup = resolve_engine(cfg.engine)
    assert setup.default and setup.notes == () and setup.calibration == str(BUNDLED.calibration)
    assert setup.options.adaptive_alpha and setup.options.gating
    assert cfg.engine.correction_tau_s == 1.0
    assert cfg.mavlink is not None and cfg.mavlink.component_id == 197
    assert cfg.service.status_file == "/run/companion/status.json"
    assert cfg.status_page.enabled and cfg.status_page.bind == "127.0.0.1"
    assert cfg.status_page.port == 8090
