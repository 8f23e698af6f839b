"""The research report's words follow its data set, and its labels say what the numbers are.

Pure functions on hand-made result dicts (no training): the data's origin, the training depth of
Table 6, why a BSsMSLNN fit stopped, the pooled cell's words, and which estimator is the best.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from companion.research import report, report_estimators, report_text
from companion.research.estimators import SANE_NEES, Estimator, compare, sane_consistency

from support import ROOT


def test_a_recorded_data_set_is_not_called_simulated() -> None:
    assert "Simulated data" in report.data_origin_text(simulated=True)
    text = report.data_origin_text(simulated=False)
    assert "Simulated" not in text and "Recorded data" in text


def test_depth_words_follow_the_data_set() -> None:
    cells = {"s1": "s1@11.6-25.0"}
    # Table 6's "trained at" is the training trajectories' depth, not the test cells'.
    assert report.training_depths([5.0, 8.0], cells) == "5.0-8.0 m"
    assert report.comparison_depths(cells) == "11.6-25.0 m"
    assert report_text.pooled_text(cells) == (
        "the one model-comparison scenario cell (11.6-25.0 m) pooled"
    )
    assert "0.3" not in report_text.comparison_text(cells)
    # No training depths recorded: the comparison cells'.
    two = {"s1": "s1@0.3", "s2": "s2@0.3"}
    assert report.training_depths([], two) == "0.3 m"
    assert report_text.pooled_text(two).startswith("both model-comparison")


def test_a_fit_that_stopped_early_is_not_called_the_iteration_cap() -> None:
    train = 300  # bsmslnn_max_iter
    assert report.stop_reason({"iterations": 101, "converged": True}, train) == "converged"
    assert report.stop_reason({"iterations": 300, "converged": False}, train) == "iteration cap"
    held = report.stop_reason({"iterations": 1, "selected_iteration": 1}, train)
    assert held == "best held-out score at iteration 1"
    assert report.stop_reason({"iterations": 7, "converged": False}, train) != "iteration cap"


def _runner(offset: float, var: float) -> Any:
    def run(traj: Any) -> tuple[np.ndarray, np.ndarray]:
        pos = traj.truth_ne + offset
        cov = np.broadcast_to(np.eye(2) * var, (len(pos), 2, 2)).copy()
        return pos, cov

    return run


class _T:
    """The two fields :func:`compare` and its scoring read, as a trajectory would have them."""

    def __init__(self, name: str, n: int = 200) -> None:
        rng = np.random.default_rng(len(name))
        self.name = name
        self.truth_ne = np.cumsum(rng.normal(size=(n, 2)), axis=0)
        self.p0_ne = self.truth_ne[0]
        self.n_steps = n


def test_the_best_needs_a_sane_nees(monkeypatch: Any) -> None:
    """An estimator with the lowest RMSE but a covariance 10x too small is not "the best"."""
    from companion.research import estimators

    def score(pairs: Any) -> dict[str, Any]:
        err = np.concatenate([np.linalg.norm(p - t.truth_ne, axis=1) for t, p in pairs])
        return {"rmse_m": float(np.sqrt(np.mean(err**2))), "per_trajectory": []}

    monkeypatch.setattr(estimators, "score", score)
    cells = {"all": [_T("a"), _T("bb")]}
    overconfident = Estimator("tight", True, _runner(0.5, 0.0125))  # NEES ~ 20
    honest = Estimator("honest", True, _runner(0.7, 0.245))  # NEES ~ 2
    table, _ = compare([overconfident, honest], cells)  # type: ignore[arg-type]
    nees = {n: table["rows"][n]["all"]["consistency"]["mean_nees"] for n in ("tight", "honest")}
    assert nees["tight"] > SANE_NEES[1] and SANE_NEES[0] < nees["honest"] < SANE_NEES[1]
    assert table["best_by_rmse"] == "tight"
    assert table["best_online"] == "honest" and table["best_rule"] == "rmse_with_sane_nees"
    text = report_estimators.best_text(table)
    assert "`tight` has a lower RMSE but a mean NEES of" in text
    # None sane: the lowest RMSE, said to be that alone.
    table, _ = compare([overconfident], cells)  # type: ignore[arg-type]
    assert table["best_online"] == "tight" and table["best_rule"] == "rmse_only"
    assert "RMSE only" in report_estimators.best_mark(table)
    assert not sane_consistency({"mean_nees": 19.5}) and sane_consistency({"mean_nees": 2.1})
    assert not sane_consistency({"error": "no reference"})


def test_the_docs_cite_nothing_outside_the_repository() -> None:
    """docs/ and the README name the project's own pages (docs/method.md), not the workspace's
    ``shared/`` notes a reader of the repository does not have."""

    root = ROOT
    files = [root / "README.md", *sorted((root / "docs").glob("*.md"))]
    files += sorted((root / "companion" / "research").glob("*.py"))
    files += sorted((root / "companion" / "cli").glob("*.py"))
    cited = [f.name for f in files if "shared/" in f.read_text(encoding="utf-8")]
    assert not cited, cited
    assert (root / "docs" / "method.md").is_file()
