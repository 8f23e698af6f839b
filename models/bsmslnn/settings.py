"""What one BSsMSLNN fit is told: the priors and the training settings, frozen and checked once.

The defaults are the project's choices (``docs/bsmslnn.md`` says why each value); the data, the
held-out scorer and the progress bar are arguments of the fit, not settings.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any

from drivers.errors import EstimatorError
from models.rates import LEGACY_RATE_HZ


@dataclass(frozen=True, slots=True)
class Priors:
    """Hyper-parameters of the (near non-informative) priors, in standardised units.

    ``nu0`` is the input dimension D and ``W0^-1 = nu0 I`` (prior mean precision I, the scale of
    standardised inputs); ``m0 = 0``.
    """

    a0: float = 1e-3
    beta0: float = 1e-3
    c0: float = 1e-6
    d0: float = 1e-6


@dataclass(frozen=True, slots=True)
class TrainingSettings:
    """How :func:`models.bsmslnn.fit.train_bsmslnn` fits a BSsMSLNN.

    ``n_experts`` experts to start with (pruning may remove some), ``hidden`` sigmoid units each;
    at most ``max_iter`` iterations, stopping when the ELBO changes by less than ``tol`` of
    itself; unlabelled rows weigh ``lambda_u`` in (0, 1]; ``adam_steps`` Adam steps of size
    ``lr`` per iteration on mini-batches of ``batch_size`` labelled rows (``batch_size >= rows``
    is full batch); ``seed`` makes the run deterministic. ``rate_hz`` is the rate of the
    training rows (the increments are per step at that rate).

    Options of the residual form (:mod:`models.residual`): ``zero_start`` starts every expert's
    output layer at zero (the model first predicts ``y_mean``, 0 with
    ``center_targets=False``: no correction); ``select_patience`` is how many iterations past
    the best held-out score the fit goes on when it is given a scorer.

    ``trace_elbo_steps`` records the ELBO after every sub-step (:attr:`BsmslnnModel.elbo_steps`):
    a diagnostic that costs five more ELBO evaluations per iteration and changes nothing else.

    Raises EstimatorError on a value out of range.
    """

    n_experts: int = 3
    hidden: int = 20
    max_iter: int = 300
    tol: float = 1e-6
    lambda_u: float = 0.5
    adam_steps: int = 5
    lr: float = 1e-2
    batch_size: int = 4096
    seed: int = 0
    priors: Priors = field(default_factory=Priors)
    zero_start: bool = False
    center_targets: bool = True
    select_patience: int = 10
    rate_hz: float = LEGACY_RATE_HZ
    trace_elbo_steps: bool = False

    def __post_init__(self) -> None:
        if (
            self.n_experts < 1
            or self.hidden < 1
            or self.max_iter < 1
            or self.adam_steps < 0
            or self.batch_size < 1
        ):
            raise EstimatorError(
                "n_experts, hidden, max_iter, batch_size must be >= 1 and adam_steps >= 0"
            )
        if not 0.0 < self.lambda_u <= 1.0:
            raise EstimatorError(f"lambda_u must be in (0, 1], got {self.lambda_u}")
        if not (self.tol >= 0.0 and self.lr > 0.0):
            raise EstimatorError("tol must be >= 0 and lr > 0")

    def with_overrides(self, overrides: dict[str, Any]) -> TrainingSettings:
        """These settings with some fields replaced by name; EstimatorError names an unknown one."""
        if "priors" in overrides and overrides["priors"] is None:  # the former default
            overrides = {**overrides, "priors": Priors()}
        known = {f.name for f in fields(self)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise EstimatorError(
                f"unknown BSsMSLNN training setting(s): {', '.join(unknown)}; "
                f"known: {', '.join(sorted(known))}"
            )
        return replace(self, **overrides) if overrides else self
