"""Reuse of the estimator stage: the key follows what the rows read, an entry gives the table
back in its order with the figures' runs and the engine files."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from companion.fusion.ekf import EkfParams
from companion.research import job_cache
from companion.research.job_cache import JobCache
from models.base import feature_names
from models.trajectory import Trajectory


def _traj(name: str, shift: float = 0.0, n: int = 40) -> Trajectory:
    rng = np.random.default_rng(len(name))
    none = np.full((n, 2), np.nan)
    return Trajectory(
        x=rng.normal(size=(n, 12)) + shift,
        feature_names=feature_names(False),
        dt_s=np.full(n, 0.05),
        truth_ne=np.cumsum(rng.normal(size=(n, 2)), axis=0),
        p0_ne=np.zeros(2),
        usbl_ne=none,
        sonar_ne=none,
        usbl_var_m2=np.full(n, np.nan),
        sonar_var_m2=np.full(n, np.nan),
        name=name,
    )


def _key(cache: JobCache, test: Trajectory, **settings: Any) -> str:
    return job_cache.stage_key(
        cache,
        model_keys={"dnn": "k1", "dead_reckoning": "k0"},
        ekf_params=EkfParams(),
        calibrations={},
        training={"comparison": [_traj("t0")]},
        cells={"s1": [test], "all": [test]},
        settings={"seed": 0, **settings},
        smoother_params=None,
    )


def test_the_key_follows_the_test_data_and_the_settings(tmp_path: Path) -> None:
    cache = JobCache(tmp_path / "cache", code="c")
    base = _key(cache, _traj("a"))
    assert _key(cache, _traj("a")) == base  # same content, a new object: same key
    assert _key(cache, _traj("a", shift=1e-9)) != base  # one array changed
    assert _key(cache, _traj("a"), seed=1) != base
    assert _key(JobCache(tmp_path / "cache", code="other"), _traj("a")) != base


def test_an_entry_gives_back_the_table_in_order_the_figure_runs_and_the_engine_files(
    tmp_path: Path,
) -> None:
    work = tmp_path / "work"
    work.mkdir()
    (work / "ekf_dnn.ekf.json").write_text('{"q": 1}', encoding="utf-8")
    table: dict[str, Any] = {
        "rows": {"zeta": {"all": {"rmse_m": np.float64(0.5)}}, "alpha": {"all": {"rmse_m": 1.0}}},
        "best_online": "zeta",
        "output_scales": {"zeta": None, "alpha": 2.0},
        "engine_files": {
            "ekf+dnn": {
                "estimator": "ekf",
                "model": str(work / "dnn.npz"),
                "ekf_params": str(work / "ekf_dnn.ekf.json"),
            }
        },
    }
    pos, cov = np.arange(6.0).reshape(3, 2), np.ones((3, 2, 2))
    runs = {
        ("zeta", "a"): (pos, cov),
        ("smoother", "a"): (pos + 1, cov),
        ("alpha", "a"): (pos, cov),
    }
    cache = JobCache(tmp_path / "cache", code="c")
    job_cache.store(cache, "k", work, table, runs, {}, {"tune:x": ["t0"]})
    assert job_cache.load(JobCache(tmp_path / "cache", enabled=False, code="c"), "k", work) is None
    assert job_cache.load(cache, "other", work) is None

    (work / "ekf_dnn.ekf.json").unlink()  # the engine file is written again on reuse
    hit = job_cache.load(cache, "k", work)
    assert hit is not None
    assert list(hit.table["rows"]) == ["zeta", "alpha"]  # the report's row order
    assert hit.table["rows"]["zeta"]["all"]["rmse_m"] == 0.5
    assert json.dumps(hit.table, sort_keys=True) == json.dumps(
        json.loads(json.dumps(table, default=float)), sort_keys=True
    )
    assert set(hit.runs) == {("zeta", "a"), ("smoother", "a")}  # what the figures draw
    np.testing.assert_array_equal(hit.runs[("smoother", "a")][0], pos + 1)
    assert (work / "ekf_dnn.ekf.json").read_text(encoding="utf-8") == '{"q": 1}'
    assert hit.audit == {"tune:x": ["t0"]} and hit.added == {}
