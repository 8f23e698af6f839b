"""The settings of training, calibration and evaluation, and the names they accept.

Light on purpose (no numpy): the command line reads its defaults and choices from here without
paying for the modules that do the work.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from companion.fusion.names import ESTIMATORS
from drivers.errors import ConfigError
from models.label_sources import LABEL_SOURCES as LABEL_SOURCES  # where labels come from

#: Learned propagation models (``companion train --model``).
LEARNED_KINDS: tuple[str, ...] = ("dnn", "lstm", "bsmslnn")
#: Every propagation model the evaluation compares (dead reckoning needs no training).
PROPAGATION_KINDS: tuple[str, ...] = ("dead_reckoning", *LEARNED_KINDS)
#: Kinds whose file holds fitted weights (a residual model wraps a learned one).
FITTED_KINDS: tuple[str, ...] = (*LEARNED_KINDS, "residual")
#: Model forms (``companion train --form``): the paper's, and the physics-informed residual
#: form (models/residual.py).
FORMS: tuple[str, ...] = ("paper", "residual")
#: Calibration methods: the paper's alpha/beta, and our adaptive weight (with gating).
CALIBRATION_METHODS: tuple[str, ...] = ("algorithm1", "adaptive", "adaptive_gated")
#: Selection protocols (docs/evaluation.md): fusion weights of a learned model fitted on the
#: training trajectories it was not fitted on, or on every training trajectory with one model per
#: fold (strict, K times the training cost).
PROTOCOLS: tuple[str, ...] = ("holdout", "kfold")


@dataclass(frozen=True)
class TrainSettings:
    """Training and selection settings (paper values by default; see docs/evaluation.md).

    ``folds``/``seed``: the K-fold split of the training trajectory names (fold 0 is the
    selection fold, :func:`selection_fold`). DNN/LSTM: Adam ``lr``, ``batch_size``, at most ``max_epochs`` with
    early stopping ``patience`` epochs after the last epoch that lowered the validation RMSE
    by more than the fraction ``min_improvement`` (the best epoch's weights are kept whatever
    its margin; 0 restores "any improvement restarts the patience"). BSsMSLNN: at
    most ``bsmslnn_max_iter`` iterations, relative ELBO tolerance ``bsmslnn_tol``, weight
    ``lambda_u`` of unlabelled rows. Residual form (models/residual.py): DNN/LSTM early-stop
    after ``residual_patience`` epochs without a better held-out drift; the residual BSsMSLNN
    runs at most ``residual_bsmslnn_max_iter`` iterations with Adam step ``residual_bsmslnn_lr``
    and ``residual_bsmslnn_hidden`` sigmoid units per expert (a correction is a small, smooth
    function: fewer units than the paper's 20 for whole increments). Raises ConfigError on a
    bad value.
    """

    folds: int = 5
    seed: int = 0
    max_epochs: int = 300
    patience: int = 20
    batch_size: int = 64
    lr: float = 1e-3
    #: 0.1 %: on the paper preset the LSTM's validation RMSE flattens by epoch ~15 and then
    #: creeps down by < 0.1 % a step for tens of epochs (docs/benchmarks.md, evaluate).
    min_improvement: float = 1e-3
    bsmslnn_max_iter: int = 300
    bsmslnn_tol: float = 1e-6
    lambda_u: float = 0.5
    residual_patience: int = 8
    residual_bsmslnn_max_iter: int = 100
    residual_bsmslnn_lr: float = 3e-4
    residual_bsmslnn_hidden: int = 5

    def __post_init__(self) -> None:
        if self.folds < 2:
            raise ConfigError(f"folds must be >= 2, got {self.folds}")
        for name in (
            "max_epochs",
            "patience",
            "batch_size",
            "bsmslnn_max_iter",
            "residual_patience",
            "residual_bsmslnn_max_iter",
            "residual_bsmslnn_hidden",
        ):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.min_improvement < 1.0:
            raise ConfigError(f"min_improvement must be in [0, 1), got {self.min_improvement}")
        if not (self.lr > 0 and self.residual_bsmslnn_lr > 0):
            raise ConfigError(f"lr must be > 0, got {self.lr}")


@dataclass(frozen=True)
class EvalConfig:
    """Everything that shapes a run (defaults: the committed report's settings)."""

    train: TrainSettings = field(default_factory=TrainSettings)
    protocol: str = "holdout"
    workers: int = 2
    ekf_maxiter: int = 8
    ekf_popsize: int = 4
    timing_steps: int = 2000
    depth_control: bool = True
    figures: bool = True
    progress: bool = True
    #: K (``adapt_folds``) or the protocol (``adapt_protocol``) was not given explicitly (the
    #: command line's defaults): the run may use fewer folds, or the kfold protocol, when the
    #: data set has too few training trajectories for them, and says so in one line
    #: (:func:`companion.research.evaluate.adapt_to_data`).
    adapt_folds: bool = False
    adapt_protocol: bool = False
    #: The bound's (post-mission smoother's) parameter file, fitted for the batch objective on
    #: training trajectories (its ``info.fitted_on`` is audited); None: the EKF's tuned noise.
    smoother_params: str | None = None
    #: The online estimator whose service path (``companion run``'s object, driven row by
    #: row) is scored beside its study row; None: the bundled engine's.
    estimator: str | None = None
    #: The propagation model of that service path, by label (one of the compared models;
    #: None: dead reckoning, or the bundled engine's): ``--model``.
    model: str | None = None
    #: Where the stages' jobs run: None, ``workers`` local processes; else a Ray cluster
    #: (``local[:N]``, ``auto`` or an address: :func:`companion.research.executor.make_executor`).
    ray: str | None = None
    #: Reuse training, tuning and calibration results of an earlier run with the same data,
    #: settings and code (``WORK/cache``, :mod:`companion.research.job_cache`); False
    #: (``--no-cache``) recomputes everything and refreshes the cache.
    cache: bool = True
    #: Where the training sessions' labels come from: ``reference`` (their RTK track) or
    #: ``smoother`` (each one's own post-mission smoother track,
    #: :mod:`companion.research.smoother_labels`; test sessions keep their reference, for
    #: scoring only): ``--labels``.
    labels: str = "reference"

    @property
    def service_estimator(self) -> str:
        """:attr:`estimator`, or the bundled engine's."""
        if self.estimator is not None:
            return self.estimator
        from companion.config import BUNDLED

        return BUNDLED.estimator

    def __post_init__(self) -> None:
        if self.protocol not in PROTOCOLS:
            raise ConfigError(f"protocol must be one of {PROTOCOLS}, got {self.protocol!r}")
        if self.workers < 1 or self.ekf_maxiter < 1 or self.ekf_popsize < 1:
            raise ConfigError("workers, ekf_maxiter and ekf_popsize must be >= 1")
        if self.timing_steps < 40:
            raise ConfigError("timing_steps must be >= 40")
        if self.labels not in LABEL_SOURCES:
            raise ConfigError(
                f"labels must be one of {', '.join(LABEL_SOURCES)}, got {self.labels!r}"
            )
        if self.estimator is not None and self.estimator not in ESTIMATORS:
            raise ConfigError(
                f"estimator must be one of {', '.join(ESTIMATORS)}, got {self.estimator!r}"
            )
        hybrid_models = (
            "dead_reckoning", "dnn_residual", "lstm_residual", "bsmslnn_residual", "outage_bridge",
        )  # fmt: skip
        if self.model is not None and self.model not in hybrid_models:
            raise ConfigError(
                f"model must be one of {', '.join(hybrid_models)}, got {self.model!r}"
            )
        if self.model not in (None, "dead_reckoning", "bsmslnn_residual", "outage_bridge") and (
            self.service_estimator == "fusion"
        ):
            raise ConfigError(
                f"model {self.model!r}: the fusion estimator's study rows run dead_reckoning, "
                "bsmslnn_residual and outage_bridge; give --estimator ekf or fixed_lag for a "
                "hybrid"
            )
