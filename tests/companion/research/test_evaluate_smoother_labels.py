"""``companion evaluate --labels smoother`` on a data set whose training sessions hold no
reference at all (stripped here), at an INS rate other than the simulator's default.

Every training, early-stopping, calibration and tuning step must run on the smoother's labels
(a reference would not be there to read), test sessions are never smoothed for training, and
``report.json`` says which labels each step used.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from companion.research import evaluate, pipeline, smoother_labels
from companion.sim.dataset import build_dataset, paper_specs
from companion.sim.strip import strip_dataset

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def stripped(tmp_path_factory: pytest.TempPathFactory) -> Path:
    raw = tmp_path_factory.mktemp("labels_raw")
    build_dataset(
        raw,
        paper_specs(small=True),
        preset="paper",
        small=True,
        overrides={"ins.rate_hz": 50.0},
        workers=2,
    )
    out = tmp_path_factory.mktemp("labels") / "ds"
    strip_dataset(raw, out)
    return out


@pytest.fixture(scope="module")
def evaluated(stripped: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    smoothed: list[str] = []
    orig = smoother_labels.label_session

    def spy(path: Any, **kw: Any) -> Any:
        smoothed.append(Path(path).name)
        return orig(path, **kw)

    report = tmp_path_factory.mktemp("labels_report")
    cfg = evaluate.EvalConfig(
        train=pipeline.TrainSettings(folds=2, max_epochs=3, patience=2, bsmslnn_max_iter=5),
        protocol="kfold",
        workers=1,
        ekf_maxiter=2,
        ekf_popsize=2,
        timing_steps=50,
        figures=False,
        progress=False,
        labels="smoother",
    )
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(smoother_labels, "label_session", spy)
        evaluate.run_evaluation(stripped, report, cfg)
    data = json.loads((report / "report.json").read_text())
    return {"report": data, "smoothed": smoothed, "md": (report / "report.md").read_text()}


def test_every_training_step_used_the_smoothers_labels(
    evaluated: dict[str, Any], stripped: Path
) -> None:
    r = evaluated["report"]
    entries = pipeline.read_dataset(stripped)[1]
    train = {e.session for e in entries if e.split == "train"}
    test = {e.session for e in entries if e.split == "test"}
    assert r["config"]["labels"] == "smoother" and r["labels"]["source"] == "smoother"
    stages = r["labels"]["stages"]
    assert set(stages) == set(r["audit"])
    training_steps = [s for s in stages if not s.startswith("test:")]
    assert any(s.startswith("train:") for s in training_steps)
    assert any(s.startswith("calibrate:") for s in training_steps)
    assert "tune:ekf" in training_steps
    for stage in training_steps:
        assert stages[stage] == ["smoother"], stage
        assert not set(r["audit"][stage]) & test, stage
    for stage in stages:
        if stage.startswith("test:"):
            assert stages[stage] == ["reference"]
    assert set(r["labels"]["sessions"]) == train
    assert all(v["fixes_used"] > 0 for v in r["labels"]["sessions"].values())


def test_test_sessions_were_never_smoothed_for_training(
    evaluated: dict[str, Any], stripped: Path
) -> None:
    entries = pipeline.read_dataset(stripped)[1]
    test = {e.session for e in entries if e.split == "test"}
    assert evaluated["smoothed"], "the labels were not made in this run"
    assert not set(evaluated["smoothed"]) & test


def test_scores_and_the_bound_row_come_from_the_test_references(
    evaluated: dict[str, Any],
) -> None:
    r = evaluated["report"]
    for model in ("dead_reckoning", "bsmslnn_residual"):
        for cell in r["tables"]["table3"][model].values():
            assert cell["rmse_m"] is not None and cell["rows"] > 0
    assert "smoother" in r["tables"]["estimators"]["rows"]
    assert "smoother labels" in evaluated["md"]
