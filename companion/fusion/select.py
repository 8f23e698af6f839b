"""Choosing the online estimator: one spec, one factory, for the service, replay and evaluate.

:class:`EstimatorSpec` holds everything an estimator needs (the propagation model, the fusion
weights and options, the EKF's or the smoother's parameters); :func:`make_factory` turns it
into the :data:`~companion.fusion.protocol.EstimatorFactory` the navigation core calls at the
first fix. The EKF and GTSAM modules are imported only for the estimator that needs them, so
a service running the fusion estimator loads neither SciPy nor GTSAM.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import Any

from calib.blend import FusionOptions, FusionParams
from companion.fusion.protocol import ESTIMATORS, EstimatorFactory, OnlineEstimator
from drivers.errors import ConfigError, require_extra
from models.base import PropagationModel

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EstimatorSpec:
    """What one online estimator runs.

    ``name``: one of :data:`~companion.fusion.protocol.ESTIMATORS`. ``model``: the propagation
    model of every estimator: the fusion estimator's and the fixed-lag smoother's increments,
    and the EKF's (a hybrid filter: the model's increment under the filter's own scale and
    heading states; with dead reckoning the EKF propagates the DVL itself, the classical
    filter). ``params`` / ``options``: the
    fusion estimator's weights and options (``options.fix_timeout_s`` is every estimator's
    no-recent-fix limit). ``ekf``: :class:`~companion.fusion.ekf.EkfParams` (for ``ekf``);
    ``smoother``: :class:`~companion.fusion.gtsam_smoother.SmootherParams` (for ``fixed_lag``).
    """

    name: str
    model: PropagationModel
    params: FusionParams
    options: FusionOptions
    ekf: Any = None
    smoother: Any = None

    def __post_init__(self) -> None:
        if self.name not in ESTIMATORS:
            raise ConfigError(
                f"engine.estimator: unknown estimator {self.name!r}; "
                f"choose one of {', '.join(ESTIMATORS)}"
            )
        if self.name == "ekf" and self.ekf is None:
            raise ConfigError("engine.estimator = ekf needs EKF parameters (engine.ekf_params)")
        if self.name == "fixed_lag" and self.smoother is None:
            raise ConfigError(
                "engine.estimator = fixed_lag needs smoother parameters (engine.smoother_params)"
            )


def make_factory(spec: EstimatorSpec) -> EstimatorFactory:
    """The factory of ``spec``'s estimator: (start [north, east], its per-axis variance, start
    time) -> a fresh estimator. The variance: None keeps the estimator's own initial
    variance (a start at the reference); NaN (a first fix without an accuracy) takes the
    default fix variance; a number widens the initial variance to it (the service starts at
    its first fix)."""
    timeout = spec.options.fix_timeout_s
    if spec.name == "fusion" and getattr(spec.model, "kind", None) == "outage_bridge":
        log.warning(
            "the fusion estimator weighs the outage model's variance with its calibrated "
            "process-noise scale, which was fitted for steps with a DVL: through an outage it "
            "follows the fixes and can jump by metres (docs/outages.md); estimator ekf or "
            "fixed_lag takes that variance as it is"
        )
    if spec.name == "fusion":
        from companion.fusion.fusion_estimator import FusionEstimator

        def fusion(p0: tuple[float, float], var0: float | None, t0: float) -> OnlineEstimator:
            opts = spec.options
            if var0 is not None:
                var = var0 if math.isfinite(var0) else opts.default_fix_var_m2
                if opts.initial_var_m2 < var:
                    opts = dataclasses.replace(opts, initial_var_m2=var)
            return FusionEstimator(spec.model.stepper(), spec.params, opts, p0_ne=p0, t0_s=t0)

        return fusion
    if spec.name == "ekf":
        from companion.fusion.ekf_online import EkfEstimator

        ekf_params = spec.ekf

        def ekf(p0: tuple[float, float], var0: float | None, t0: float) -> OnlineEstimator:
            if var0 is None:
                return EkfEstimator(
                    ekf_params,
                    p0,
                    t0,
                    spec.model.feature_names,
                    fix_timeout_s=timeout,
                    model=spec.model,
                )
            var = var0 if math.isfinite(var0) else ekf_params.default_fix_var_m2
            return EkfEstimator.with_start_variance(
                ekf_params,
                p0,
                var,
                t0,
                spec.model.feature_names,
                fix_timeout_s=timeout,
                model=spec.model,
            )

        return ekf
    require_extra("gtsam", 'estimator "fixed_lag"')
    from companion.fusion.fixed_lag import FixedLagEstimator

    sm = spec.smoother

    def fixed_lag(p0: tuple[float, float], var0: float | None, t0: float) -> OnlineEstimator:
        if var0 is None:
            return FixedLagEstimator(
                spec.model.stepper(),
                sm,
                p0,
                t0,
                output_cov_scale=sm.output_cov_scale,
                fix_timeout_s=timeout,
            )
        var = var0 if math.isfinite(var0) else sm.default_fix_var_m2
        return FixedLagEstimator.with_start_variance(
            spec.model.stepper(),
            sm,
            p0,
            var,
            t0,
            output_cov_scale=sm.output_cov_scale,
            fix_timeout_s=timeout,
        )

    return fixed_lag
