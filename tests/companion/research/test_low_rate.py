"""A data set with a 1 Hz DVL and a 1 Hz reference trains and evaluates end to end.

Real AUV data sets often log the DVL and the reference INS at 1 Hz; nothing in the table, the
models or the evaluation may assume the simulator's 20 Hz (issue 10, part 2).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import pytest

from companion.research import evaluate, pipeline
from companion.research.table import build_table
from companion.sim.dataset import build_dataset, paper_specs

pytestmark = pytest.mark.slow

LOW_RATE = {"dvl.rate_hz": 1.0, "rtk.rate_hz": 1.0}


@pytest.fixture(scope="module")
def low_rate_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("low_rate")
    specs = [dataclasses.replace(s, duration_s=70.0) for s in paper_specs(small=True)]
    build_dataset(root, specs, preset="paper", small=True, overrides=LOW_RATE, workers=2)
    return root


def test_tables_have_labels_and_fresh_dvl_at_1hz(low_rate_dir: Path) -> None:
    for entry in pipeline.read_dataset(low_rate_dir)[1]:
        traj, stats = build_table(entry.path)
        assert stats.dvl_hold_s == pytest.approx(2.5, rel=0.05)  # 2.5 DVL intervals
        assert stats.ref_gap_s == pytest.approx(2.5, rel=0.05)
        assert stats.dvl_stale_rows <= 0.02 * stats.rows  # the simulator's own DVL dropouts
        # only the last second (after the last reference sample) may lack a label
        assert stats.rows_without_reference <= 25
        assert stats.rows > 1300
        assert math.isfinite(traj.p0_ne[0]) and math.isfinite(traj.p0_ne[1])


@pytest.fixture(scope="module")
def evaluated(low_rate_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    report = tmp_path_factory.mktemp("low_rate_report")
    cfg = evaluate.EvalConfig(
        train=pipeline.TrainSettings(folds=2, max_epochs=3, patience=2, bsmslnn_max_iter=5),
        protocol="kfold",
        workers=1,
        ekf_maxiter=2,
        ekf_popsize=2,
        timing_steps=50,
        figures=False,
        progress=False,
    )
    evaluate.run_evaluation(low_rate_dir, report, cfg)
    data: dict[str, Any] = json.loads((report / "report.json").read_text())
    return data


def test_every_model_is_scored_on_the_low_rate_set(evaluated: dict[str, Any]) -> None:
    t = evaluated["tables"]
    models = ("dead_reckoning", "dnn", "lstm", "bsmslnn")
    residual = ("dnn_residual", "lstm_residual", "bsmslnn_residual")
    for model in (*models, *residual):
        for sc in ("s1", "s2"):
            for table in ("table3", "table4"):
                assert 0 < t[table][model][sc]["rmse_m"] < 50
            drift = t["drift"][model][sc]["60"]
            assert drift["trajectories"] == 1 and drift["rms_error_m"] > 0
    # dead reckoning on a 1 Hz DVL held between samples stays within metres over 70 s
    assert t["table3"]["dead_reckoning"]["all"]["rmse_m"] < 5.0
    assert {"s1@0.6", "s2@0.9"} <= set(t["table6"]["bsmslnn_residual"])
