"""The evaluation's vocabulary: its model labels, fusion variants, study rows and the paper's
numbers.

Data only, at the bottom of :mod:`companion.research`, so that the stages that compute and the
report that writes read one copy (the report used to reach up into the run for these).
"""

from __future__ import annotations

from typing import Any

#: The paper's numbers (docs/method.md), RMSE m / R^2 per scenario, times in ms.
PAPER: dict[str, Any] = {
    "table3": {
        "dnn": {"s1": (8.24, 0.859), "s2": (7.20, 0.983)},
        "lstm": {"s1": (3.80, 0.962), "s2": (4.99, 0.992)},
        "bsmslnn": {"s1": (3.18, 0.990), "s2": (1.94, 0.998)},
    },
    "table4": {
        "ekf": {"s1": (4.73, 0.969), "s2": (7.37, 0.976)},
        "svin2": {"s1": (4.05, 0.970), "s2": (6.23, 0.981)},
        "dnn": {"s1": (3.49, 0.979), "s2": (5.09, 0.986)},
        "lstm": {"s1": (1.90, 0.995), "s2": (1.46, 0.999)},
        "bsmslnn": {"s1": (1.71, 0.996), "s2": (1.16, 0.999)},
    },
    "table5_mean_ms": {"dnn": 1.12, "lstm": 1.89, "bsmslnn": 2.32},
    "table5_budget_ms": 50.0,
    "table6_rmse_m": (14.9, 10.2, 6.08, 8.15),
    "table7_rmse_m": (2.35, 2.45, 3.19, 1.71),
}

#: Model labels of the run: label -> (kind, depth-aware, training set, form).
MODEL_LABELS: dict[str, tuple[str, bool, str, str]] = {
    "dead_reckoning": ("dead_reckoning", False, "comparison", "paper"),
    "dnn": ("dnn", False, "comparison", "paper"),
    "lstm": ("lstm", False, "comparison", "paper"),
    "bsmslnn": ("bsmslnn", False, "comparison", "paper"),
    "dnn_residual": ("dnn", False, "comparison", "residual"),
    "lstm_residual": ("lstm", False, "comparison", "residual"),
    "bsmslnn_residual": ("bsmslnn", False, "comparison", "residual"),
    "bsmslnn_depth": ("bsmslnn", True, "multi_depth", "paper"),
    "bsmslnn_multi": ("bsmslnn", False, "multi_depth", "paper"),
    "bsmslnn_residual_depth": ("bsmslnn", True, "multi_depth", "residual"),
}
COMPARED: tuple[str, ...] = (
    "dead_reckoning",
    "dnn",
    "lstm",
    "bsmslnn",
    "dnn_residual",
    "lstm_residual",
    "bsmslnn_residual",
)
#: The faithful models (the paper's rows) and their physics-informed residual forms.
FAITHFUL: tuple[str, ...] = ("dnn", "lstm", "bsmslnn")
RESIDUAL: tuple[str, ...] = ("dnn_residual", "lstm_residual", "bsmslnn_residual")
#: Seconds of pure propagation (alpha = 1) after which the drift table reads the error.
DRIFT_HORIZONS_S: tuple[float, ...] = (60.0, 120.0, 300.0)
#: Our fusion variants beside the faithful one: (name, calibration method, latency comp.).
VARIANTS: tuple[tuple[str, str, bool], ...] = (
    ("algorithm1", "algorithm1", False),
    ("algorithm1+latency", "algorithm1", True),
    ("adaptive", "adaptive", False),
    ("adaptive+gating", "adaptive_gated", False),
    ("adaptive+gating+latency", "adaptive_gated", True),
)
#: Models whose predictive variance the variance table calibrates (those with one beyond
#: dead reckoning's hold rule, and dead reckoning itself for reference).
VARIANCE_MODELS: tuple[str, ...] = ("dead_reckoning", "bsmslnn", "bsmslnn_residual")

#: The study row each service estimator runs as (same estimator, same parameters): the
#: fusion estimator's is the bundled engine's variant.
SERVICE_TWINS: dict[str, str] = {
    "fusion": "dead_reckoning:adaptive+gating+latency",
    "ekf": "ekf",
    "fixed_lag": "gtsam_fixed_lag",
}

#: Rows of the estimator comparison built on our fusion estimator: (label, variant).
ENGINE_ROWS: tuple[tuple[str, str], ...] = (
    *(("dead_reckoning", name) for name, _, _ in VARIANTS),
    ("bsmslnn_residual", "adaptive+gating+latency"),
)


def service_twin(estimator: str, model: str | None) -> str:
    """The study row whose service path is scored: the estimator's row, with a propagation
    model other than dead reckoning its hybrid row (``ekf+LABEL``,
    ``gtsam_fixed_lag+LABEL``) or the fusion estimator's row over that model."""
    if model is None or model == "dead_reckoning":
        return SERVICE_TWINS[estimator]
    if estimator == "fusion":
        return f"{model}:adaptive+gating+latency"
    return f"{SERVICE_TWINS[estimator]}+{model}"
