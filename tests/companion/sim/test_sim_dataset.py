"""Data-set presets, the split manifest, the ``companion simulate`` command and the plot."""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import pytest

from companion.cli import simulate as cli
from companion.cli.main import build_parser
from companion.sim.dataset import (
    MANIFEST,
    TrajectorySpec,
    build_dataset,
    load_dataset,
    paper_specs,
)
from companion.sim.plot import plot_session
from drivers.errors import ConfigError


def test_paper_preset_is_sized_for_the_paper_pipeline() -> None:
    specs = paper_specs()
    rows: defaultdict[float, float] = defaultdict(float)
    for s in specs:
        rows[s.depth_m] += s.duration_s * 20
        assert 120 <= s.duration_s <= 300 and 0.3 <= s.speed_mps <= 2.0
    assert 70_000 <= rows[0.3] <= 100_000
    assert rows[0.6] > 0 and rows[0.9] > 0
    assert len({s.seed for s in specs}) == len(specs)
    groups: dict[tuple[str, float], list[str]] = defaultdict(list)
    for s in specs:
        groups[(s.scenario, s.depth_m)].append(s.split)
    assert set(groups) == {(sc, d) for sc in ("s1", "s2") for d in (0.3, 0.6, 0.9)}
    for (_, depth), splits in groups.items():
        # 4 test dives per scenario at 0.3 m, 2 per cell of the depth study; 8 / 4 to train
        want = (8, 4) if depth == 0.3 else (4, 2)
        assert (splits.count("train"), splits.count("test")) == want
    assert paper_specs() == specs  # deterministic


def test_build_dataset_writes_sessions_and_the_manifest(tmp_path: Path) -> None:
    specs = [
        TrajectorySpec(
            f"{sc}_{k}", sc, 0.3, 100 + i, 4.0, 1.0, "test" if k else "train", "model_comparison"
        )
        for i, (sc, k) in enumerate([("s1", 0), ("s1", 1), ("s2", 0)])
    ]
    done: list[str] = []
    path = build_dataset(tmp_path / "ds", specs, workers=1, on_done=done.append)
    assert path.name == MANIFEST
    data = load_dataset(tmp_path / "ds")
    assert [t["session"] for t in data["trajectories"]] == ["s1_0", "s1_1", "s2_0"]
    for t in data["trajectories"]:
        assert (tmp_path / "ds" / t["session"] / "manifest.json").is_file()
        assert t["truth_rows"] == 81
        assert set(t) >= {"session", "scenario", "depth_m", "seed", "duration_s", "split"}
    assert data["rows_20hz_by_depth"]["0.3"] == {"train": 162, "test": 81}
    assert sorted(done) == ["s1_0", "s1_1", "s2_0"]
    with pytest.raises(ConfigError, match="exists"):
        build_dataset(tmp_path / "ds", specs, workers=1)


def _args(**kw: object) -> argparse.Namespace:
    argv: list[str] = ["simulate"]
    for k, v in kw.items():
        flag = "--" + k.replace("_", "-")
        if v is True:
            argv.append(flag)
        elif isinstance(v, list):
            for item in v:
                argv += [flag, str(item)]
        else:
            argv += [flag, str(v)]
    return build_parser().parse_args(argv)


@pytest.mark.slow
def test_simulate_command_writes_a_session_and_its_plot(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "one"
    args = _args(
        scenario="s2",
        depth=0.6,
        duration=12,
        seed=3,
        speed=1.2,
        out=out,
        plot=True,
        set=["usbl.outlier_prob=0.2"],
    )
    assert cli.run(args) == 0
    sim = json.loads((out / "sim.json").read_text())
    assert sim["config"]["scenario"] == "s2" and sim["config"]["speed_mps"] == 1.2
    assert sim["config"]["usbl"]["outlier_prob"] == 0.2
    png = (out / "trajectory.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert "simulated s2" in capsys.readouterr().out
    # The plot works on any session directory, and to a chosen path.
    assert plot_session(out, tmp_path / "x.png").read_bytes()[:4] == b"\x89PNG"


def test_simulate_command_rejects_mixed_or_bad_options(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="--preset"):
        cli.run(_args(preset="paper", scenario="s1", out=tmp_path / "a"))
    with pytest.raises(ConfigError, match="needs --preset"):
        cli.run(_args(small=True, out=tmp_path / "b"))
    with pytest.raises(ConfigError, match="unknown setting"):
        cli.run(_args(out=tmp_path / "c", duration=2, set=["dvl.nope=1"]))
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        cli.run(_args(out=tmp_path / "d", duration=2, set=["novalue"]))
