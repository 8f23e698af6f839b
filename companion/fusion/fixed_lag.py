"""The GTSAM fixed-lag smoother as an online estimator (``estimator = "fixed_lag"``).

:class:`FixedLagEstimator` drives :class:`companion.fusion.gtsam_smoother.FixedLagSmoother`
(iSAM2 over the propagation model's increments, robust fix factors at their time of validity,
DVL scale and heading-offset states) through the
:class:`~companion.fusion.protocol.OnlineEstimator` protocol: a step runs the model's stepper
on the row and adds the increment; a fix is attached to the state of its time of validity;
the estimate is the smoother's newest state with its marginal covariance, times
``output_cov_scale`` (fitted on training trajectories so that the mean NEES there is 2).

GTSAM is imported with this module, so the service imports it only when this estimator is
chosen.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from calib.blend import FixKind
from companion.fusion.ekf import EkfParams
from companion.fusion.gtsam_smoother import FixedLagSmoother, SmootherParams
from companion.fusion.protocol import (
    Estimate,
    EstimateSource,
    FixDecision,
    finite_pair,
    health_of,
)
from drivers.errors import EstimatorError
from models.base import FloatArray, Stepper
from models.rates import check_step_dt


def smoother_params_from_ekf(ekf: EkfParams, base: SmootherParams | None = None) -> SmootherParams:
    """The smoothers' noise from the EKF's tuned noise (the quantities both tune), with the
    same start uncertainty and gate; every other setting from ``base``."""
    b = base if base is not None else SmootherParams()
    floor = 1e-12  # the smoothers need strictly positive random walks
    return dataclasses.replace(
        b,
        q_position_m2ps=max(ekf.q_position_m2ps, floor),
        q_scale_1ps=max(ekf.q_scale_1ps, floor),
        q_bias_rad2ps=max(ekf.q_bias_rad2ps, floor),
        usbl_var_scale=max(ekf.usbl_var_scale, floor),
        sonar_var_scale=max(ekf.sonar_var_scale, floor),
        default_fix_var_m2=ekf.default_fix_var_m2,
        init_position_var_m2=max(ekf.init_position_var_m2, floor),
        init_scale_sigma=max(ekf.init_scale_sigma, floor),
        init_bias_sigma_rad=max(ekf.init_bias_sigma_rad, floor),
        gate_probability=ekf.gate_probability,
    )


class FixedLagEstimator:
    """Fixed-lag smoothing per INS row; implements the online-estimator protocol."""

    name = "fixed_lag"

    def __init__(
        self,
        stepper: Stepper,
        params: SmootherParams | None = None,
        p0_ne: Sequence[float] | FloatArray = (0.0, 0.0),
        t0_s: float = 0.0,
        *,
        output_cov_scale: float = 1.0,
        fix_timeout_s: float = 30.0,
    ) -> None:
        """Start at ``p0_ne`` (m) at ``t0_s`` (s). Raises EstimatorError if p0 is not finite
        or ``output_cov_scale`` is not > 0."""
        if not (math.isfinite(output_cov_scale) and output_cov_scale > 0):
            raise EstimatorError(f"output_cov_scale must be > 0, got {output_cov_scale!r}")
        self._stepper = stepper
        self.smoother = FixedLagSmoother(params, p0_ne, t0_s)
        self.params = self.smoother.params
        self._scale = float(output_cov_scale)
        self._fix_timeout_s = float(fix_timeout_s)
        self._t_s = float(t0_s)
        self._t_last_fix_s = float(t0_s)
        self._lost = False
        self._fixed_now = False
        self._cached: Estimate | None = None

    @classmethod
    def with_start_variance(
        cls,
        stepper: Stepper,
        params: SmootherParams,
        p0_ne: Sequence[float] | FloatArray,
        var0_m2: float,
        t0_s: float,
        *,
        output_cov_scale: float = 1.0,
        fix_timeout_s: float = 30.0,
    ) -> FixedLagEstimator:
        """Start at a fix of per-axis variance ``var0_m2`` (the larger of it and the
        parameters' initial variance)."""
        if math.isfinite(var0_m2) and var0_m2 > params.init_position_var_m2:
            params = dataclasses.replace(params, init_position_var_m2=float(var0_m2))
        return cls(
            stepper,
            params,
            p0_ne,
            t0_s,
            output_cov_scale=output_cov_scale,
            fix_timeout_s=fix_timeout_s,
        )

    @property
    def counts(self) -> dict[str, int]:
        """Fix decisions so far (``accepted``/``downweighted`` once the update judged them)."""
        return self.smoother.counts

    @property
    def estimate(self) -> Estimate:
        """The newest state after an iSAM2 update when one is due."""
        if self._cached is None:
            self._cached = self._estimate()
        return self._cached

    def step(self, x_row: FloatArray, dt_s: float) -> Estimate:
        """Run the model's stepper on the row and add its increment as step ``i``."""
        dt = check_step_dt(dt_s)
        inc, var = self._stepper.step(np.asarray(x_row, dtype=np.float64), dt)
        self._lost = not bool(np.all(np.isfinite(inc)))
        self._t_s += dt
        self.smoother.step(inc, var, self._t_s)
        self._fixed_now = False
        self._cached = None
        return self.estimate

    def fix(
        self,
        kind: FixKind | str,
        ne: Sequence[float] | FloatArray,
        var_m2: float,
        *,
        valid_time_s: float | None = None,
    ) -> FixDecision:
        """Attach one fix to the state of its time of validity (None: the newest)."""
        kind = FixKind(kind)
        pair = finite_pair(ne)
        z = np.array(pair if pair is not None else (math.nan, math.nan))
        res = self.smoother.fix(kind, z, float(var_m2), valid_time_s)
        self._cached = None
        if res.attached:
            self._fixed_now = True
            t_fix = self._t_s if valid_time_s is None else float(valid_time_s)
            self._t_last_fix_s = max(self._t_last_fix_s, min(t_fix, self._t_s))
        est = self.estimate
        return FixDecision(
            kind=kind,
            accepted=res.attached,
            reason=res.reason,
            valid_step=res.valid_step if res.valid_step >= 0 else est.step,
            mahalanobis_d2=math.nan,
            gate_d2=math.inf,
            var_m2=res.var_m2,
            var_assumed=res.var_assumed,
            estimate=est,
        )

    def _estimate(self) -> Estimate:
        e = self.smoother.estimate()
        c = np.asarray(e.covariance_ne_m2) * self._scale
        source = (
            EstimateSource.HELD
            if self._lost
            else EstimateSource.FIXED
            if self._fixed_now
            else EstimateSource.PROPAGATED
        )
        return Estimate(
            step=e.step,
            t_s=e.t_s,
            north_m=e.north_m,
            east_m=e.east_m,
            variance_ne_m2=(float(c[0, 0]), float(c[1, 1])),
            alpha_ne=(1.0, 1.0),
            source=source,
            health=health_of(self._lost, self._t_s, self._t_last_fix_s, self._fix_timeout_s),
            cov_ne_m2=float(0.5 * (c[0, 1] + c[1, 0])),
        )
