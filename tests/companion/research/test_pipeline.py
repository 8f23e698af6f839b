"""The paper pipeline end to end on the small paper preset: train, calibrate, evaluate, replay.

One small data set (``companion simulate --preset paper --small``, 12 trajectories of 15 s) is
built per module; the evaluation runs once, in-process, with tiny training budgets and with the
training, calibration and tuning functions instrumented to record what they received.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import companion.fusion.ekf
import companion.research.pipeline as pipeline
import models.bsmslnn
import models.residual
import models.train_torch
from calib.calibration import load_calibration
from companion.cli import research_cmds
from companion.cli.main import build_parser
from companion.research import evaluate
from companion.research import stages as eval_stages
from companion.research import train as train_cmd
from companion.research.report import render_markdown
from companion.research.table import cached_table
from companion.sim.dataset import build_dataset, paper_specs
from drivers.errors import ConfigError, EstimatorError
from models.base import feature_names
from models.trajectory import Trajectory

#: End to end: training, calibration and evaluation on a small data set (slow lane).
pytestmark = pytest.mark.slow

FAST = pipeline.TrainSettings(folds=2, max_epochs=3, patience=2, bsmslnn_max_iter=10)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("paper_small")
    build_dataset(root, paper_specs(small=True), preset="paper", small=True, workers=2)
    pipeline.warm_tables(pipeline.read_dataset(root)[1], workers=2)
    return root


@pytest.fixture(scope="module")
def entries(data_dir: Path) -> list[pipeline.DatasetEntry]:
    return pipeline.read_dataset(data_dir)[1]


@pytest.fixture(scope="module")
def test_names(entries: list[pipeline.DatasetEntry]) -> set[str]:
    return {e.session for e in entries if e.split == "test"}


def _row_keys(arrays: Any) -> set[bytes]:
    out: set[bytes] = set()
    for a in arrays or []:
        arr = np.ascontiguousarray(np.asarray(a, dtype=np.float64))
        out.update(arr[i].tobytes() for i in range(arr.shape[0]))
    return out


@pytest.fixture(scope="module")
def evaluated(data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Run the evaluation once with every selection step instrumented."""
    seen: dict[str, Any] = {"rows": set(), "names": {}}

    def names(stage: str, trajs: Any) -> None:
        seen["names"].setdefault(stage, set()).update(t.name for t in trajs)

    def wrap_torch(orig: Any) -> Any:
        def f(train_x: Any, train_y: Any, val_x: Any, val_y: Any, *a: Any, **k: Any) -> Any:
            seen["rows"] |= _row_keys(train_x) | _row_keys(val_x)
            return orig(train_x, train_y, val_x, val_y, *a, **k)

        return f

    def wrap_bsm(orig: Any) -> Any:
        def f(train_x: Any, train_y: Any, *a: Any, **k: Any) -> Any:
            seen["rows"] |= _row_keys(train_x) | _row_keys(k.get("unlabelled_x"))
            return orig(train_x, train_y, *a, **k)

        return f

    def wrap_fit(stage: str, orig: Any) -> Any:
        def f(data: Any, *a: Any, **k: Any) -> Any:
            names(stage, [t for t, _ in data])
            per_fold = k.get("increments_for_fold")
            if per_fold is not None:

                def inner(fold: Any, traj: Trajectory) -> Any:
                    names(stage + ":per_fold", [traj])
                    return per_fold(fold, traj)

                k["increments_for_fold"] = inner
            return orig(data, *a, **k)

        return f

    def wrap_prep(orig: Any) -> Any:  # the residual models' training and selection data
        def f(traj: Trajectory, *a: Any, **k: Any) -> Any:
            seen["rows"] |= _row_keys([traj.x])
            names("residual_inputs", [traj])
            return orig(traj, *a, **k)

        return f

    def wrap_ekf(orig: Any) -> Any:
        def f(trajs: Any, *a: Any, **k: Any) -> Any:
            names("tune_ekf", trajs)
            return orig(trajs, *a, **k)

        return f

    report = tmp_path_factory.mktemp("report")
    cfg = evaluate.EvalConfig(
        train=FAST,
        protocol="kfold",
        workers=1,
        ekf_maxiter=2,
        ekf_popsize=2,
        timing_steps=100,
        progress=False,
    )
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(models.train_torch, "train_dnn", wrap_torch(models.train_torch.train_dnn))
        mp.setattr(models.train_torch, "train_lstm", wrap_torch(models.train_torch.train_lstm))
        mp.setattr(models.bsmslnn, "train_bsmslnn", wrap_bsm(models.bsmslnn.train_bsmslnn))
        mp.setattr(pipeline, "fit_alpha_beta", wrap_fit("fit_alpha_beta", pipeline.fit_alpha_beta))
        mp.setattr(pipeline, "fit_adaptive", wrap_fit("fit_adaptive", pipeline.fit_adaptive))
        # the training stage's job calls the EKF tuner it imported
        mp.setattr(eval_stages, "tune_ekf", wrap_ekf(companion.fusion.ekf.tune_ekf))
        mp.setattr(
            models.residual, "prepare_trajectory", wrap_prep(models.residual.prepare_trajectory)
        )
        result = evaluate.run_evaluation(data_dir, report, cfg)
    return {"result": result, "report": report, "seen": seen}


# --------------------------------------------------------------------------------------------
# split and tables
# --------------------------------------------------------------------------------------------
def test_training_entries_are_training_split_only(entries: list[pipeline.DatasetEntry]) -> None:
    plain = pipeline.default_training_entries(entries, depth_aware=False)
    multi = pipeline.default_training_entries(entries, depth_aware=True)
    assert {e.split for e in plain} == {"train"} == {e.split for e in multi}
    assert {e.depth_m for e in plain} == {0.3}
    assert {e.depth_m for e in multi} == {0.3, 0.6, 0.9}
    only = pipeline.default_training_entries(entries, False, depths_m=[0.6])
    assert {e.depth_m for e in only} == {0.6}


def test_plain_table_derived_from_depth_aware_equals_its_own(
    entries: list[pipeline.DatasetEntry],
) -> None:
    e = entries[0]
    derived = pipeline.load_tables([e], depth_aware=False)[0]
    own, _ = cached_table(e.path, depth_aware=False, name=e.session, nominal_depth_m=e.depth_m)
    assert derived.feature_names == own.feature_names
    for field in ("x", "dt_s", "truth_ne", "p0_ne", "usbl_ne", "sonar_ne", "usbl_var_m2"):
        np.testing.assert_array_equal(getattr(derived, field), getattr(own, field))


def _toy(name: str, n: int = 40, gap: tuple[int, int] | None = None) -> Trajectory:
    rng = np.random.default_rng(len(name))
    truth = np.cumsum(rng.normal(0.05, 0.01, (n, 2)), axis=0)
    if gap is not None:
        truth[gap[0] : gap[1]] = np.nan
    none = np.full((n, 2), np.nan)
    return Trajectory(
        x=rng.normal(size=(n, 12)),
        feature_names=feature_names(False),
        dt_s=np.full(n, 0.05),
        truth_ne=truth,
        p0_ne=np.zeros(2),
        usbl_ne=none,
        sonar_ne=none,
        usbl_var_m2=np.full(n, np.nan),
        sonar_var_m2=np.full(n, np.nan),
        name=name,
    )


def test_labelled_runs_split_at_reference_gaps() -> None:
    xs, ys, unl = pipeline.labelled_runs(_toy("a", 40, gap=(10, 13)))
    # rows 10..12 have no truth and row 13's increment needs row 12: 4 unlabelled rows
    assert [len(x) for x in xs] == [10, 26]
    assert len(unl) == 4
    assert all(np.all(np.isfinite(y)) for y in ys)


def test_score_pools_rows_and_centres_each_trajectory() -> None:
    a, b = _toy("a"), _toy("bb")
    est_a = a.truth_ne + 1.0  # 2-D error sqrt(2) everywhere
    est_b = b.truth_ne.copy()
    s = pipeline.score([(a, est_a), (b, est_b)])
    assert s["rmse_m"] == pytest.approx(math.sqrt(2.0 * 40 / 80))
    sst = sum(float(np.sum((t.truth_ne - t.truth_ne.mean(axis=0)) ** 2)) for t in (a, b))
    assert s["r2"] == pytest.approx(1.0 - 2.0 * 40 / sst)
    assert [p["trajectory"] for p in s["per_trajectory"]] == ["a", "bb"]


def test_audit_refuses_a_test_name_in_a_selection_step() -> None:
    audit = pipeline.Audit()
    audit.record("train:dnn", ["t1", "t2"])
    audit.record("test:model_comparison:s1", ["t9"])
    audit.check_disjoint(["t9"])
    audit.record("calibrate:dnn:algorithm1", ["t9"])
    with pytest.raises(EstimatorError, match="t9"):
        audit.check_disjoint(["t9"])


def test_holdout_needs_two_held_out_trajectories(data_dir: Path, tmp_path: Path) -> None:
    cfg = evaluate.EvalConfig(train=FAST, workers=1, progress=False)
    with pytest.raises(ConfigError, match="holdout"):
        evaluate.run_evaluation(data_dir, tmp_path / "r", cfg)


def test_holdout_calibrates_on_what_the_model_did_not_fit(
    entries: list[pipeline.DatasetEntry], test_names: set[str]
) -> None:
    chosen = pipeline.default_training_entries(entries, depth_aware=True)
    trajs = pipeline.load_tables(chosen, depth_aware=True)
    s = pipeline.TrainSettings(folds=3, bsmslnn_max_iter=5)
    tm = pipeline.train_final("bsmslnn", trajs, s, protocol="holdout", depth_aware=True)
    cal, k = pipeline.calibration_trajectories("bsmslnn", trajs, tm.fit_names, s, "holdout")
    fold0 = pipeline.selection_fold([t.name for t in trajs], s)
    assert set(tm.fit_names) == set(fold0.fit)
    assert {t.name for t in cal} == set(fold0.validation)
    assert not set(tm.fit_names) & {t.name for t in cal}
    assert not test_names & ({t.name for t in cal} | set(tm.fit_names))
    assert k == 2


def test_calibration_reports_an_honest_covariance_on_its_held_out_folds(
    entries: list[pipeline.DatasetEntry],
) -> None:
    from models.dead_reckoning import DeadReckoning

    trajs = pipeline.load_tables(
        pipeline.default_training_entries(entries, depth_aware=False), depth_aware=False
    )
    dr = DeadReckoning(trajs[0].feature_names)
    cal = pipeline.calibrate(dr, trajs, folds=2, seed=0, method="adaptive_gated")
    assert cal.options.output_var_scale != 1.0
    runs = pipeline.held_out_runs(cal, trajs, [dr.predict(t.x, t.dt_s) for t in trajs])
    mean, rows = pipeline.engine_nees(runs, cal.params, cal.options)
    assert rows > 0 and mean == pytest.approx(2.0, rel=1e-9)


# --------------------------------------------------------------------------------------------
# commands
# --------------------------------------------------------------------------------------------
def _args(command: str, argv: list[str]) -> argparse.Namespace:
    return build_parser().parse_args([command, *argv])


@pytest.fixture(scope="module")
def trained_files(data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("cli")
    model = out / "bsm.npz"
    fusion = out / "fusion.json"
    argv = ["--data", str(data_dir), "--model", "bsmslnn", "--depth-aware", "--out", str(model)]
    argv += ["--folds", "3", "--bsmslnn-max-iter", "5", "--quiet"]
    assert research_cmds.run_train(_args("train", argv)) == 0
    argv = ["--data", str(data_dir), "--model", str(model), "--folds", "3", "--out", str(fusion)]
    assert research_cmds.run_calibrate(_args("calibrate", argv)) == 0
    return {"model": model, "fusion": fusion, "record": train_cmd.sidecar_path(model)}


def test_train_and_calibrate_commands_write_their_files(
    trained_files: dict[str, Path], test_names: set[str]
) -> None:
    from models.registry import load_model

    model = load_model(trained_files["model"])
    assert model.kind == "bsmslnn" and "depth_m" in model.feature_names
    rec = json.loads(trained_files["record"].read_text())
    assert len(rec["fit"]) == 4 and len(rec["held_out"]) == 2
    assert not test_names & set(rec["training"])
    cal = load_calibration(trained_files["fusion"])
    assert cal.method == "algorithm1" and 0.0 <= cal.alpha <= 1.0 and 0.0 <= cal.beta <= 1.0
    assert len(cal.fold_scores) == 2  # two held-out trajectories -> two folds
    validated = {n for f in cal.folds for n in f.validation}
    assert validated == set(rec["held_out"])


def test_dnn_train_command_early_stops_on_the_held_out_fold(
    data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "dnn.npz"
    argv = ["--data", str(data_dir), "--model", "dnn", "--depth-aware", "--out", str(out)]
    argv += ["--folds", "3", "--max-epochs", "2", "--quiet"]
    assert research_cmds.run_train(_args("train", argv)) == 0
    rec = json.loads(train_cmd.sidecar_path(out).read_text())
    assert set(rec["early_stopping"]) == set(rec["held_out"]) and rec["early_stopping"]
    assert "trained dnn" in capsys.readouterr().out


def test_train_command_wraps_a_model_with_the_outage_velocity_model(
    data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from models.registry import load_model

    out = tmp_path / "bridge.npz"
    argv = ["--data", str(data_dir), "--model", "dead_reckoning", "--outage", "--out", str(out)]
    assert research_cmds.run_train(_args("train", argv + ["--folds", "2", "--quiet"])) == 0
    model = load_model(out)
    assert model.kind == "outage_bridge" and model.inner.kind == "dead_reckoning"  # type: ignore[attr-defined]
    assert "with the outage velocity model" in capsys.readouterr().out


def test_calibrate_refuses_a_record_naming_unknown_trajectories(
    data_dir: Path, trained_files: dict[str, Path], tmp_path: Path
) -> None:
    model = tmp_path / "m.npz"
    model.write_bytes(trained_files["model"].read_bytes())
    rec = json.loads(trained_files["record"].read_text())
    rec["training"].append("no_such_session")
    train_cmd.sidecar_path(model).write_text(json.dumps(rec))
    argv = ["--data", str(data_dir), "--model", str(model), "--out", str(tmp_path / "f.json")]
    with pytest.raises(ConfigError, match="no_such_session"):
        research_cmds.run_calibrate(_args("calibrate", argv))


def test_replay_with_model_scores_a_session_with_reference(
    entries: list[pipeline.DatasetEntry], trained_files: dict[str, Path]
) -> None:
    session = next(e for e in entries if e.split == "test").path
    out = pipeline.replay_with_model(session, trained_files["model"], trained_files["fusion"])
    assert out["has_reference"] is True
    assert out["rmse_m"] > 0 and math.isfinite(out["rmse_m"])
    assert out["r2"] <= 1.0 and out["rmse_alpha1_m"] > 0
    assert out["steps"] > 200 and out["usbl_fixes"] > 0
    json.dumps(out)
    line = pipeline.format_replay(out)
    assert f"RMSE {out['rmse_m']:.3f} m" in line and "alpha = 1" in line
    assert "nothing to score" in pipeline.format_replay(out | {"has_reference": False})


# --------------------------------------------------------------------------------------------
# evaluate
# --------------------------------------------------------------------------------------------
def test_no_test_trajectory_reaches_training_calibration_or_tuning(
    evaluated: dict[str, Any], entries: list[pipeline.DatasetEntry], test_names: set[str]
) -> None:
    seen = evaluated["seen"]
    test_entries = [e for e in entries if e.split == "test"]
    test_rows = set()
    for aware in (False, True):
        test_rows |= _row_keys(t.x for t in pipeline.load_tables(test_entries, depth_aware=aware))
    assert seen["rows"], "the instrumented training functions were not called"
    assert not seen["rows"] & test_rows
    stages = seen["names"]
    for stage in ("fit_alpha_beta", "fit_adaptive", "tune_ekf", "fit_alpha_beta:per_fold"):
        assert stages.get(stage), f"{stage} was not called"
    for stage, got in stages.items():
        assert not got & test_names, f"{stage} received test trajectories {got & test_names}"
    audit = evaluated["result"].audit
    tested = {n for k, v in audit.items() if k.startswith("test:") for n in v}
    assert tested == test_names
    for k, v in audit.items():
        if not k.startswith("test:"):
            assert not set(v) & test_names, k


def test_the_report_files_are_the_typed_result(evaluated: dict[str, Any]) -> None:
    """report.json is the typed result serialised once, and report.md its sections rendered."""
    result, folder = evaluated["result"], evaluated["report"]
    assert isinstance(result, evaluate.EvaluationResult)
    data = json.loads((folder / "report.json").read_text())
    assert data == json.loads(json.dumps(result.to_json()))
    assert (folder / "report.md").read_text() == render_markdown(result)


def test_report_has_every_table_and_row(evaluated: dict[str, Any]) -> None:
    report = evaluated["report"]
    data = json.loads((report / "report.json").read_text())
    t = data["tables"]
    faithful, residual = (
        ("dnn", "lstm", "bsmslnn"),
        ("dnn_residual", "lstm_residual", "bsmslnn_residual"),
    )
    for model in ("dead_reckoning", *faithful, *residual):
        for sc in ("s1", "s2", "all"):
            for table in ("table3", "table4"):
                cell = t[table][model][sc]
                assert cell["rmse_m"] > 0 and cell["r2"] <= 1.0 and cell["per_trajectory"]
            for variant in ("algorithm1", "algorithm1+latency", "adaptive", "adaptive+gating"):
                assert t["improvements"][model][variant][sc]["rmse_m"] > 0
    assert set(t["table4"]["ekf"]) == {"s1", "s2", "all"}
    for row in ("raw_usbl", "ekf_on_arrival", "gtsam_fixed_lag", "smoother"):
        assert t["table4"][row]["all"]["rmse_m"] > 0
    est = t["estimators"]
    cells = {"s1", "s2", "all", "s1@0.3", "s2@0.3", "s1@0.6", "s2@0.6", "s1@0.9", "s2@0.9"}
    assert set(est["rows"]["smoother"]) == cells
    for name, per in est["rows"].items():
        for c in cells:
            assert per[c]["rmse_m"] > 0 and per[c]["bound_ratio"] > 0
            if name == "smoother":
                assert per[c]["bound_ratio"] == 1.0
        if name in est["online"] and name != "raw_usbl":
            k = per["all"]["consistency"]
            assert k["rows"] == per["all"]["rows"] and 0 <= k["beyond_3_sigma"] <= 1
            lo, hi = k["nees_band_95"]
            assert lo < 2.0 < hi
            assert est["output_scales"][name] > 0
    assert est["best_online"] in est["online"] and "smoother" not in est["online"]
    assert {"dead_reckoning:adaptive+gating+latency", "ekf", "gtsam_fixed_lag"} <= set(
        est["online"]
    )
    # Every residual model inside the EKF and the fixed-lag smoother (the hybrid rows), the
    # learned Q for the one with a predictive variance, each with its parameter file.
    for label in residual:
        assert {f"ekf+{label}", f"gtsam_fixed_lag+{label}"} <= set(est["online"])
    assert "ekf+bsmslnn_residual+learned_q" in est["online"]
    assert set(est["engine_files"]) >= {"ekf+bsmslnn_residual", "gtsam_fixed_lag+dnn_residual"}
    for f in est["engine_files"].values():
        assert Path(f["model"]).exists()
        assert Path(f.get("ekf_params") or f["smoother_params"]).exists()
    # No test dive of the small set loses the DVL for 10 s: the outage study says so.
    assert t["outages"].get("outages") == 0 or "error" in t["outages"]
    for model in ("dead_reckoning", "dnn", "lstm", "bsmslnn", "bsmslnn_depth"):
        assert (
            0 < t["table5"][model]["stepper"]["mean_ms"] <= t["table5"][model]["stepper"]["p99_ms"]
        )
        assert t["table5"][model]["engine"]["p99_ms"] > 0
    assert t["table5"]["ekf"]["whole_run_mean_ms"] > 0
    cells = {"s1@0.6", "s2@0.6", "s1@0.9", "s2@0.9"}
    assert cells <= set(t["table6"]["bsmslnn"]) and cells <= set(t["table7"]["bsmslnn_depth"])
    for row in (t["table6"]["bsmslnn"], t["table7"]["bsmslnn_depth"], t["table7"]["bsmslnn_multi"]):
        for c in cells:
            assert row[c]["corrected"]["rmse_m"] > 0 and row[c]["alpha1"]["rmse_m"] > 0
    assert {"bsmslnn_residual", "dead_reckoning"} <= set(t["table6"])
    assert "bsmslnn_residual_depth" in t["table7"]
    # The small set's dives are shorter than 60 s: the one horizon is the shortest dive's
    # length (the table used to come out empty), and the note says why.
    (h,) = t["drift"]["horizons_s"]
    assert 1.0 <= h < 60.0 and "shortest" in t["drift"]["horizons_note"]
    for model in ("dead_reckoning", *faithful, *residual):
        for sc in ("s1", "s2"):
            cell = t["drift"][model][sc][f"{h:g}"]
            assert cell["trajectories"] >= 1 and cell["rms_error_m"] > 0
    assert data["orderings"] and all(o["ours"] in (True, False) for o in data["orderings"])
    assert {"usbl", "sonar"} <= set(data["fix_quality"]["s1@0.6"])
    assert data["wall_time_s"] > 0 and data["machine"]["cpu_count"]
    md = (report / "report.md").read_text()
    for title in (
        "Table 3", "Table 4", "Table 5", "Table 6", "Table 7", "improvements", "beside the bound",
        "Consistency", "acceptance, measured", "Through DVL outages",
    ):  # fmt: skip
        assert title in md
    # The summary comes first; the report stands alone (no issue, no file outside it).
    assert md.index("## Summary") < md.index("## Protocol") and "**Engine to run**" in md
    assert "issue" not in md and "shared/" not in md
    best = est["best_online"]
    nees = est["rows"][best][est["best_cell"]]["consistency"]["mean_nees"]
    lo, hi = est["sane_nees"]
    assert (lo <= nees <= hi) == (est["best_rule"] == "rmse_with_sane_nees")
    for f in data["figures"]:
        assert (report / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data["figures"]) == 9  # 7 of the paper's kind and two 3-sigma bands
    assert "fig_s1_sigma_band.png" in data["figures"]


def test_correction_improves_the_learned_models_on_the_test_set(
    evaluated: dict[str, Any],
) -> None:
    # Three epochs / ten iterations leave the learned models drifting by metres over 15 s, while
    # USBL fixes are good to ~0.2 m: a fitted alpha must cut the test error clearly.
    t = evaluated["result"].tables
    for model in ("dnn", "lstm", "bsmslnn"):
        for sc in ("s1", "s2"):
            assert t.corrected[model][sc]["rmse_m"] < 0.8 * t.propagation[model][sc]["rmse_m"]
        cal = evaluated["result"].calibration[model]["algorithm1"]
        assert cal.alpha < 0.9
        assert cal.mean_val_rmse < cal.propagation_only_val_rmse


def test_evaluate_command_prints_the_headline(
    evaluated: dict[str, Any], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(evaluate, "run_evaluation", lambda *a, **k: evaluated["result"])
    args = _args("evaluate", ["--data", "x", "--report", str(evaluated["report"]), "--quiet"])
    assert research_cmds.run_evaluate(args) == 0
    out = capsys.readouterr().out
    assert "s1: RMSE" in out and "report ->" in out


def test_smoother_parameter_file_must_name_its_training_trajectories(tmp_path: Path) -> None:
    from companion.fusion.gtsam_smoother import SmootherParams, save_params

    ok = tmp_path / "ok.json"
    save_params(ok, SmootherParams(), info={"fitted_on": ["a", "b"]})
    assert evaluate.fitted_on(str(ok)) == ["a", "b"]
    bare = tmp_path / "bare.json"
    save_params(bare, SmootherParams(), info={"note": "class defaults"})
    with pytest.raises(ConfigError, match="fitted_on"):
        evaluate.fitted_on(str(bare))
    with pytest.raises(ConfigError, match="cannot read"):
        evaluate.fitted_on(str(tmp_path / "missing.json"))


def test_a_second_run_reuses_the_estimator_rows_with_the_same_numbers(
    data_dir: Path, evaluated: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Same data, settings and code (the first run's work folder): nothing is trained, tuned,
    calibrated or run again, and the estimator table is the first run's."""
    first = evaluated["result"].to_json()

    def refuse(*_a: Any, **_k: Any) -> Any:
        raise AssertionError("the estimator rows ran again")

    monkeypatch.setattr(eval_stages, "compare", refuse)
    monkeypatch.setattr(eval_stages, "fuse", refuse)  # the test scoring's replays
    monkeypatch.setattr(eval_stages, "increment_rmse", refuse)  # the generalisation gaps
    notes: list[str] = []
    again = evaluate.run_evaluation(
        data_dir,
        tmp_path / "r2",
        evaluate.EvalConfig(
            train=FAST,
            protocol="kfold",
            workers=1,
            ekf_maxiter=2,
            ekf_popsize=2,
            timing_steps=100,
            progress=False,
        ),
        work_dir=evaluated["report"] / "models",
        on_note=notes.append,
    ).to_json()
    assert again["reuse"]["estimators_reused"] and again["reuse"]["scoring_reused"]
    assert any("test scoring and estimator rows" in n for n in notes)
    assert len(again["reuse"]["jobs_reused"]) == again["reuse"]["jobs"]

    def text(d: Any) -> str:
        return json.dumps(d, sort_keys=True, allow_nan=True)

    for table in ("estimators", "table3", "table4", "table6", "table7", "improvements", "drift"):
        assert text(again["tables"][table]) == text(first["tables"][table]), table
    assert text(again["generalisation"]) == text(first["generalisation"])
