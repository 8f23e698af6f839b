"""The report's words and number formats, shared by its sections, its orderings and its figures:
display names, the depths of the cells as text, the bound ratio, why a fit stopped.

Pure functions of plain values (a cell map, a table), below every renderer, so the sections
import this and never each other.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from companion.research.labels import FAITHFUL

NAMES = {
    "dead_reckoning": "Dead reckoning",
    "dnn": "DNN",
    "lstm": "LSTM",
    "bsmslnn": "BSsMSLNN",
    "dnn_residual": "DNN (residual)",
    "lstm_residual": "LSTM (residual)",
    "bsmslnn_residual": "BSsMSLNN (residual)",
    "bsmslnn_depth": "BSsMSLNN depth-aware, multi-depth",
    "bsmslnn_multi": "BSsMSLNN plain, multi-depth (control)",
    "bsmslnn_residual_depth": "BSsMSLNN (residual) depth-aware, multi-depth",
    "ekf": "EKF",
    "ekf_on_arrival": "EKF, fixes on arrival",
    "raw_usbl": "raw USBL forwarding",
    "gtsam_fixed_lag": "optimisation (GTSAM fixed-lag), SVIn2's row",
    "smoother": "post-mission smoother (bound, offline)",
    "outage_bridge": "Dead reckoning + learned outage velocity",
}
COLOURS = {
    "dead_reckoning": "tab:gray",
    "dnn": "tab:blue",
    "lstm": "tab:orange",
    "bsmslnn": "tab:green",
    "dnn_residual": "tab:cyan",
    "lstm_residual": "tab:brown",
    "bsmslnn_residual": "tab:olive",
    "ekf": "tab:red",
}
#: The paper's learned models.
LEARNED = FAITHFUL

#: Display names of the estimator rows.
ESTIMATOR_NAMES: dict[str, str] = {
    "raw_usbl": "raw USBL forwarding (what existing bridges do)",
    "ekf_on_arrival": "EKF, fixes applied on arrival",
    "ekf": "EKF, fixes at their time of validity",
    "gtsam_fixed_lag": "optimisation (GTSAM fixed-lag)",
    "smoother": "post-mission smoother (GTSAM batch): the bound",
    "rts_smoother": "post-mission RTS smoother over the tuned EKF (offline)",
    "service": "service path: `companion run`'s estimator object, row by row",
}


# --------------------------------------------------------------------------------------------
# Numbers
# --------------------------------------------------------------------------------------------
def rm(cell: Mapping[str, Any] | None) -> float:
    """A score cell's RMSE (m), NaN for a missing cell."""
    if not cell:
        return math.nan
    return float(cell["rmse_m"])


def f(v: Any, nd: int = 2) -> str:
    """``v`` with ``nd`` decimals, ``n/a`` for None or a non-finite number."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{float(v):.{nd}f}"


def cell_text(c: Mapping[str, Any] | None) -> str:
    """``RMSE / R^2`` of a score cell."""
    if not c:
        return "n/a"
    return f"{f(c['rmse_m'])} / {f(c['r2'], 3)}"


def paper_text(p: Any) -> str:
    """A paper cell ``(RMSE, R^2)`` as text, empty when the paper has none."""
    if p is None:
        return ""
    return f"{p[0]:.2f} / {p[1]:.3f}"


def bound_ratio(est: Mapping[str, Any] | None, cell: str, rmse_m: float | None) -> float | None:
    """``rmse_m`` over the bound's RMSE in ``cell`` of the estimator table ``est`` (None
    without a bound)."""
    if not est or rmse_m is None:
        return None
    b = est["rows"].get("smoother", {}).get(cell)
    if not b or not b["rmse_m"] > 0:
        return None
    return float(rmse_m) / float(b["rmse_m"])


def ratio_text(est: Mapping[str, Any] | None, cell: str, rmse_m: float | None) -> str:
    """`` (x1.23)``: how far from the bound (empty without one)."""
    r = bound_ratio(est, cell, rmse_m)
    return "" if r is None else f" (x{r:.2f})"


def bound_cell_text(est: Mapping[str, Any] | None, cell: str, c: Mapping[str, Any] | None) -> str:
    """RMSE / R^2 and, where the report has a bound, x its RMSE in that cell."""
    return cell_text(c) + (ratio_text(est, cell, c["rmse_m"]) if c else "")


# --------------------------------------------------------------------------------------------
# Words
# --------------------------------------------------------------------------------------------
def depths_of(cell: str) -> str:
    """``"s1@0.3"`` -> ``"0.3 m"``, ``"s1@11.6-25.0"`` -> ``"11.6-25.0 m"``."""
    return (cell.split("@", 1)[1] if "@" in cell else "?") + " m"


def comparison_depths(cells: Mapping[str, str]) -> str:
    """The model-comparison depth(s) of the scenario -> cell map as text (``"0.3 m"``)."""
    depths = sorted({depths_of(c) for c in cells.values()})
    return " / ".join(depths) or "?"


def training_depths(train_depths_m: Sequence[float], cells: Mapping[str, str]) -> str:
    """The depth(s) the model-comparison models were trained at, as text (``"0.3 m"``; none
    recorded: the comparison cells' depths)."""
    if not train_depths_m:
        return comparison_depths(cells)
    lo, hi = min(train_depths_m), max(train_depths_m)
    return f"{lo:.1f} m" if lo == hi else f"{lo:.1f}-{hi:.1f} m"


def comparison_text(cells: Mapping[str, str]) -> str:
    """``"model-comparison test cells, 0.3 m"``: the cells' depths as the data set has them."""
    return f"model-comparison test cells, {comparison_depths(cells)}"


def pooled_text(cells: Mapping[str, str]) -> str:
    """What the cell ``all`` pools (the scenario -> cell map's scenarios), in words that follow
    the data set."""
    n = len(cells)
    which = "both" if n == 2 else ("the one" if n == 1 else f"all {n}")
    plural = "" if n == 1 else "s"
    return f"{which} model-comparison scenario cell{plural} ({comparison_depths(cells)}) pooled"


def stop_reason(info: Mapping[str, Any], max_iter: int | None) -> str:
    """Why a BSsMSLNN fit stopped, from its training info: ``converged`` (relative ELBO change
    under tol), ``selected on held-out rows at iteration N`` (the residual form keeps its best
    held-out iteration), ``iteration cap`` (it ran ``max_iter``), else ``stopped``."""
    if info.get("converged"):
        return "converged"
    sel = info.get("selected_iteration")
    if sel is not None:
        return f"best held-out score at iteration {sel}"
    its = info.get("iterations")
    if max_iter is not None and its is not None and its >= max_iter:
        return "iteration cap"
    return "stopped before the cap, not converged"


def data_origin_text(simulated: bool) -> str:
    """The report's first line on where its data came from (simulated or recorded)."""
    if simulated:
        return (
            "Simulated data (`companion simulate`), so the numbers below are ours, not the "
            "paper's; compare orderings and ratios, not values."
        )
    return (
        "Recorded data (a data set without a simulator version in its manifest): the "
        "reference is the data set's own, and the paper's numbers stand beside ours for "
        "orderings and ratios, not values."
    )


def estimator_name(row: str, names: Mapping[str, str]) -> str:
    """``label:variant`` rows read "Dead reckoning + adaptive+gating"; the others by table."""
    if row in ESTIMATOR_NAMES:
        return ESTIMATOR_NAMES[row]
    base, _, rest = row.partition("+")
    if base in ESTIMATOR_NAMES and rest:  # a hybrid row: ESTIMATOR+MODEL[+learned_q]
        model, _, extra = rest.partition("+")
        q = ", learned Q" if extra == "learned_q" else ""
        return f"{ESTIMATOR_NAMES[base]} over {names.get(model, model)}{q}"
    label, _, variant = row.partition(":")
    return f"{names.get(label, label)} + {variant}" if variant else names.get(label, label)
