"""The names of the online estimators (no imports: the command line lists them cheaply)."""

from __future__ import annotations

#: The estimators ``[engine] estimator`` / ``--estimator`` may name (:mod:`.protocol`).
ESTIMATORS: tuple[str, ...] = ("fusion", "ekf", "fixed_lag")
