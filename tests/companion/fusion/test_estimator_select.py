"""Choosing the online estimator: the protocol, the config key, the command line, the
environment for replay as for run, and the bundled default."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pytest

from calib.blend import FixKind, FixReason
from companion.config import (
    BUNDLED,
    engine_and_mavlink_without_file,
    load_config,
    resolve_engine,
)
from companion.fusion.protocol import ESTIMATORS, Health, OnlineEstimator
from companion.service.bridge import load_engine
from drivers.errors import ConfigError
from models.base import BASE_FEATURES

GOOD = """
version = 1
[sources.ins]
codec = "vectornav"
transport = { type = "serial", port = "/dev/null", baudrate = 115200 }
"""


def _write(tmp: Path, text: str) -> Path:
    p = tmp / "bridge.toml"
    p.write_text(text)
    return p


def _row(vx: float = 1.0) -> np.ndarray:
    x = np.zeros(len(BASE_FEATURES))
    x[BASE_FEATURES.index("dvl_vx_mps")] = vx
    return x


@pytest.mark.parametrize("name", ESTIMATORS)
def test_every_estimator_implements_the_protocol(name: str) -> None:
    """Built as the service builds it (bundled parameters): one step, a fix at its time of
    validity, the estimate with a covariance and a health; a NaN row is a lost step."""
    engine, _ = engine_and_mavlink_without_file({"engine": {"estimator": name}})
    eng = load_engine(engine)
    assert eng.spec is not None and eng.spec.name == name
    nav = eng.nav()
    make = nav.make_estimator  # the factory the navigation core calls at the first fix
    est = make((0.0, 0.0), 0.5, 100.0)
    assert isinstance(est, OnlineEstimator) and est.name == name
    for _ in range(40):
        e = est.step(_row(), 0.05)
    assert e.north_m == pytest.approx(2.0, abs=0.3)  # 1 m/s north for 2 s
    d = est.fix(FixKind.USBL, (2.1, 0.0), 0.25, valid_time_s=100.0 + 1.9)
    assert d.accepted and d.reason is FixReason.ACCEPTED
    e = est.estimate
    (vn, c), (_, ve) = e.covariance_ne_m2
    assert vn > 0 and ve > 0 and c * c <= vn * ve
    assert e.health is Health.OK
    lost = est.step(np.full(len(BASE_FEATURES), np.nan), 0.05)
    assert lost.health is Health.PROPAGATION_LOST
    assert est.fix("usbl", (math.nan, 0.0), 1.0).reason is FixReason.INVALID
    assert est.fix("usbl", (0.0, 0.0), 1.0, valid_time_s=1e9).reason is FixReason.FUTURE
    assert est.counts  # decisions counted


def test_the_bundled_estimator_is_the_default_and_named() -> None:
    setup = resolve_engine(engine_and_mavlink_without_file(env={})[0])
    assert setup.default and setup.estimator == BUNDLED.estimator
    assert setup.name == BUNDLED.name
    other = next(e for e in ESTIMATORS if e != BUNDLED.estimator)
    setup = resolve_engine(
        engine_and_mavlink_without_file({"engine": {"estimator": other}}, env={})[0]
    )
    assert not setup.default and f"estimator {other}" in setup.notes[0]


def test_config_key_is_checked_and_located(tmp_path: Path) -> None:
    cfg = load_config(_write(tmp_path, GOOD + '[engine]\nestimator = "ekf"\n'), env={})
    assert resolve_engine(cfg.engine).estimator == "ekf"
    with pytest.raises(ConfigError, match=r"bridge.toml:\d+: engine.estimator"):
        load_config(_write(tmp_path, GOOD + '[engine]\nestimator = "kalman"\n'), env={})
    bad = GOOD + '[engine]\nestimator = "ekf"\nekf_params = "missing.json"\n'
    with pytest.raises(ConfigError, match=r"engine\.ekf_params: no parameter file"):
        resolve_engine(load_config(_write(tmp_path, bad), env={}).engine)
    # A file named but not needed by the chosen estimator is not read.
    fine = GOOD + '[engine]\nestimator = "fusion"\nekf_params = "missing.json"\n'
    resolve_engine(load_config(_write(tmp_path, fine), env={}).engine)


def test_environment_reaches_replay_as_it_reaches_run(tmp_path: Path) -> None:
    """COMPANION_ENGINE_* had no effect on replay: it has now, for every option and the
    estimator, with the command line over it."""
    from companion.cli.session_cmds import _replay_settings

    env = {
        "COMPANION_ENGINE_LATENCY_COMPENSATION": "false",
        "COMPANION_ENGINE_ESTIMATOR": "fixed_lag",
    }
    engine, mav = engine_and_mavlink_without_file(env=env)
    assert engine.options == {"latency_compensation": False}
    assert engine.estimator == "fixed_lag" and mav is None
    args = argparse.Namespace(
        model=None, fusion=None, estimator="ekf", mavlink=None, outputs=None, config=None
    )
    with pytest.MonkeyPatch.context() as mp:
        for k, v in env.items():
            mp.setenv(k, v)
        engine, _ = _replay_settings(args)
    assert engine.estimator == "ekf"  # the command line wins
    assert engine.options == {"latency_compensation": False}  # the environment applied
    with pytest.raises(ConfigError, match="COMPANION_ENGINE_BOGUS"):
        engine_and_mavlink_without_file(env={"COMPANION_ENGINE_BOGUS": "1"})


def test_command_lines_take_the_estimator() -> None:
    from companion.cli.main import build_parser

    p = build_parser()
    for argv in (
        ["run", "--config", "x.toml", "--estimator", "ekf"],
        ["replay", "S", "--estimator", "fixed_lag"],
        ["demo", "--estimator", "fusion"],
        ["evaluate", "--data", "D", "--report", "R", "--estimator", "ekf"],
    ):
        assert p.parse_args(argv).estimator == argv[-1]
    with pytest.raises(SystemExit):
        p.parse_args(["replay", "S", "--estimator", "kalman"])
