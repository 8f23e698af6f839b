"""One seed, one session: the simulator's output is a pure function of its configuration."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.sim.processes import gauss_markov
from companion.sim.rng import STREAMS, Streams
from companion.sim.session_out import write_session
from companion.sim.simulator import SimConfig, simulate, with_overrides
from drivers.errors import ConfigError


def _files(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


def _write(cfg: SimConfig, d: Path) -> dict[str, bytes]:
    write_session(simulate(cfg), d)
    return _files(d)


def test_same_seed_gives_byte_identical_session_files(tmp_path: Path) -> None:
    cfg = SimConfig(scenario="s2", duration_s=8.0, seed=21)
    a = _write(cfg, tmp_path / "a")
    b = _write(cfg, tmp_path / "b")
    assert set(a) >= {
        "manifest.json",
        "ins.000.chunks",
        "dvl.000.log",
        "dvl.dbc",
        "usbl.000.chunks",
        "sonar.000.chunks",
        "rtk.000.chunks",
        "truth.csv",
        "usbl_pings.csv",
        "sim.json",
    }
    assert a == b


def test_another_seed_gives_another_session(tmp_path: Path) -> None:
    a = _write(SimConfig(duration_s=5.0, seed=1), tmp_path / "a")
    b = _write(SimConfig(duration_s=5.0, seed=2), tmp_path / "b")
    assert a["truth.csv"] != b["truth.csv"]
    assert a["ins.000.chunks"] != b["ins.000.chunks"]


def test_changing_one_sensor_leaves_the_other_streams_alone(tmp_path: Path) -> None:
    base = SimConfig(duration_s=6.0, seed=5)
    changed = with_overrides(base, {"usbl.outlier_prob": 0.5, "usbl.bearing_sigma_deg": 3.0})
    a = _write(base, tmp_path / "a")
    b = _write(changed, tmp_path / "b")
    for name in ("truth.csv", "ins.000.chunks", "dvl.000.log", "rtk.000.chunks"):
        assert a[name] == b[name], name
    assert a["usbl_pings.csv"] != b["usbl_pings.csv"]


def test_streams_are_independent_and_append_only() -> None:
    s = Streams(3)
    first = {name: s[name].random(4) for name in STREAMS}
    again = Streams(3)
    for name in reversed(STREAMS):  # the order of use does not matter
        np.testing.assert_array_equal(again[name].random(4), first[name])
    assert len({tuple(v) for v in first.values()}) == len(STREAMS)
    with pytest.raises(KeyError):
        s["no-such-stream"]


def test_gauss_markov_has_its_configured_std_and_correlation_time() -> None:
    rng = np.random.default_rng(0)
    x = gauss_markov(rng, 200_000, 0.1, 2.0, 1.0, dims=1)[:, 0]
    assert x.std() == pytest.approx(2.0, rel=0.05)
    lag = 10  # one correlation time
    rho = np.corrcoef(x[:-lag], x[lag:])[0, 1]
    assert rho == pytest.approx(np.exp(-1.0), abs=0.03)


def test_overrides_reject_unknown_keys() -> None:
    with pytest.raises(ConfigError, match="no_such"):
        with_overrides(SimConfig(), {"dvl.no_such": 1})
    with pytest.raises(ConfigError, match="group"):
        with_overrides(SimConfig(), {"dvl": 1})
    with pytest.raises(ConfigError, match="scenario"):
        SimConfig(scenario="zigzag")
