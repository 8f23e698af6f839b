"""First run: evaluate adapts K / the protocol to a small data set and says so; data-set
errors say what the data set has and which option fixes it; cells are named by depth."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from companion.cli import research_cmds
from companion.research import evaluate, stages
from companion.research.pipeline import DatasetEntry, default_training_entries, select
from companion.research.report import comparison_depths
from companion.research.settings import EvalConfig, TrainSettings
from companion.sim.dataset import paper_specs
from drivers.errors import ConfigError


def _entries(specs: list) -> list[DatasetEntry]:
    return [
        DatasetEntry(s.session, Path(s.session), s.scenario, s.depth_m, s.split, s.purpose)
        for s in specs
    ]


def _sets(entries: list[DatasetEntry]) -> dict[str, tuple[DatasetEntry, ...]]:
    return {
        "comparison": tuple(default_training_entries(entries, False)),
        "multi_depth": tuple(default_training_entries(entries, True)),
    }


def _cli_config(argv: list[str]) -> EvalConfig:
    parser = argparse.ArgumentParser()
    research_cmds.add_evaluate(parser.add_subparsers())
    args = parser.parse_args(["evaluate", "--data", "D", "--report", "R", *argv])
    return research_cmds.eval_config_from_args(args)


def test_small_preset_with_defaults_adapts_and_says_so_in_one_line() -> None:
    sets = _sets(_entries(paper_specs(small=True)))
    cfg, note = evaluate.adapt_to_data(_cli_config([]), sets)
    assert cfg.train.folds == 2 and cfg.protocol == "kfold"
    assert note is not None and "\n" not in note
    assert "2 trajectories" in note and "K = 2" in note and "kfold" in note


def test_full_preset_keeps_the_defaults_silently() -> None:
    sets = _sets(_entries(paper_specs()))
    cfg, note = evaluate.adapt_to_data(_cli_config([]), sets)
    assert note is None and cfg.train.folds == 5 and cfg.protocol == "holdout"


def test_only_k_is_lowered_when_holdout_still_works() -> None:
    specs = paper_specs()
    entries = _entries(specs)
    keep = {e.session for e in select(entries, split="train", purposes=("model_comparison",))[:4]}
    small = [
        e
        for e in entries
        if e.purpose != "model_comparison" or e.split == "test" or e.session in keep
    ]
    cfg, note = evaluate.adapt_to_data(
        EvalConfig(train=TrainSettings(folds=5), adapt_folds=True, adapt_protocol=True),
        _sets(small),
    )
    # 4 trajectories: fold 0 of K = 3 holds 2 out and leaves 2 to fit.
    assert cfg.protocol == "holdout" and cfg.train.folds == 3
    assert note is not None and "K = 3 folds instead of 5" in note


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--folds", "5", "--protocol", "kfold"], "use --folds 2 or fewer"),
        (["--folds", "2", "--protocol", "holdout"], "use --protocol kfold"),
        (["--protocol", "holdout"], "use --protocol kfold"),
    ],
)
def test_explicit_options_are_kept_and_errors_say_what_the_data_has(
    argv: list[str], needle: str
) -> None:
    sets = _sets(_entries(paper_specs(small=True)))
    with pytest.raises(ConfigError) as err:
        evaluate.adapt_to_data(_cli_config(argv), sets)
    msg = str(err.value)
    assert "training set has 2 trajectories (" in msg and needle in msg


def test_explicit_kfold_with_default_k_adapts_k_only() -> None:
    sets = _sets(_entries(paper_specs(small=True)))
    cfg, note = evaluate.adapt_to_data(_cli_config(["--protocol", "kfold"]), sets)
    assert cfg.protocol == "kfold" and cfg.train.folds == 2 and note is not None


def test_one_training_trajectory_cannot_cross_validate() -> None:
    entries = _entries(paper_specs(small=True))
    one = [e for e in entries if not (e.split == "train" and e.scenario == "s2")]
    with pytest.raises(ConfigError, match=r"has 1 trajectories .*needs at least 2: simulate more"):
        evaluate.adapt_to_data(_cli_config([]), _sets(one))


def test_no_training_trajectories_error_lists_what_there_is() -> None:
    entries = [e for e in _entries(paper_specs(small=True)) if e.purpose == "depth_study"]
    with pytest.raises(ConfigError) as err:
        default_training_entries(entries, False)
    assert "depth_study@0.6" in str(err.value) and "--depths" in str(err.value)


def test_cells_are_named_by_the_manifests_depths() -> None:
    deep = [
        DatasetEntry("a", Path("a"), "akit", 11.6, "test", "model_comparison"),
        DatasetEntry("b", Path("b"), "akit", 25.0, "test", "model_comparison"),
        DatasetEntry("c", Path("c"), "shallow", 12.0, "test", "model_comparison"),
    ]
    cells = stages.comparison_cells(deep)
    assert cells == {"akit": "akit@11.6-25.0", "shallow": "shallow@12.0"}
    assert comparison_depths(cells) == "11.6-25.0 m / 12.0 m"


class _Stop(Exception):
    """Raised by the stand-in job runner: the jobs are known, nothing needs training."""


def test_no_depth_study_trains_no_multi_depth_model(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A data set without depth-study trajectories: the multi-depth jobs (Table 7) are not
    run, since nothing would score them (they used to be trained anyway)."""
    import json
    import subprocess
    import sys

    data = tmp_path / "d"
    subprocess.run(
        [sys.executable, "-m", "companion", "simulate", "--preset", "paper", "--small",
         "--out", str(data)],
        check=True, capture_output=True,
    )  # fmt: skip
    manifest = json.loads((data / "dataset.json").read_text())
    manifest["trajectories"] = [
        t for t in manifest["trajectories"] if t["purpose"] == "model_comparison"
    ]
    (data / "dataset.json").write_text(json.dumps(manifest))
    seen: list[str] = []

    def jobs(js: list, executor: object, done: object) -> dict:
        seen.extend(j.label for j in js)
        raise _Stop

    monkeypatch.setattr(stages, "run_jobs", jobs)
    cfg = EvalConfig(progress=False, workers=1, adapt_folds=True, adapt_protocol=True)
    with pytest.raises(_Stop):
        evaluate.run_evaluation(data, tmp_path / "r", cfg, on_note=lambda _: None)
    assert seen and "dnn" in seen and "ekf" in seen
    multi = {k for k, v in evaluate.MODEL_LABELS.items() if v[2] == "multi_depth"}
    assert not multi & set(seen), seen
