"""The EKF as an online estimator (``estimator = "ekf"``): one step per INS row, fixes at their
time of validity, for ``companion run`` and replay.

The equations are :mod:`companion.fusion.ekf`'s (:func:`~companion.fusion.ekf.predict` /
:func:`~companion.fusion.ekf.update`, Joseph form); this class adds what online use needs:

* the propagation input of a row is read by column name (``heading_rad``, ``dvl_vx_mps``,
  ``dvl_vy_mps``); a row where one is NaN (the DVL past its hold, :mod:`models.rows`) is a lost
  step: the position does not move and its variance grows by ``lost_process_var_m2ps * dt``;
* with a propagation ``model`` other than dead reckoning (the hybrid filter), the row goes
  through the model's stepper instead and its increment and variance are the step's input
  (:class:`~companion.fusion.ekf.DvlStep`'s ``increment_ne_m``); a NaN increment is a lost
  step. Dead reckoning is what the filter does itself, so it keeps the classical path;
* with ``latency_compensation`` the posterior of every step of the last ``history_s`` seconds
  is kept (:class:`~companion.fusion.delayed.DelayedFixBuffer`); a fix goes back to the step of
  its time of validity, is applied there and the steps since are re-propagated, re-applying
  the fixes they took with the decisions made then. Fixes are taken one at a time in the
  order they are offered, each with its own walk back: :func:`~companion.fusion.ekf.run_ekf_batch`
  (the vectorised form tuning uses) does the same, and a test checks the two agree;
* the reported covariance is the filter's times ``output_cov_scale``.

:func:`companion.fusion.ekf.run_ekf_reference` runs whole trajectories through this class.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from collections.abc import Sequence

import numpy as np

from calib.blend import FixKind, FixReason
from companion.fusion.delayed import DelayedFixBuffer
from companion.fusion.ekf import (
    DvlStep,
    EkfParams,
    EkfState,
    PositionFix,
    fix_noise,
    initial_state,
    predict,
    update,
)
from companion.fusion.protocol import (
    Estimate,
    EstimateSource,
    FixDecision,
    finite_pair,
    health_of,
)
from drivers.errors import EstimatorError
from models.base import BASE_FEATURES, FloatArray, PropagationModel
from models.rates import check_step_dt

#: The columns the EKF propagates with.
EKF_COLUMNS = ("heading_rad", "dvl_vx_mps", "dvl_vy_mps")


class _Step:
    """One kept step: the posterior after it and its fixes, its input, the fixes it took."""

    __slots__ = ("state", "taken", "u")

    def __init__(self, state: EkfState, u: DvlStep | None) -> None:
        self.state = state
        self.u = u
        self.taken: list[tuple[PositionFix, bool]] = []


class EkfEstimator:
    """The EKF per INS row; implements :class:`companion.fusion.protocol.OnlineEstimator`."""

    name = "ekf"

    def __init__(
        self,
        params: EkfParams | None = None,
        p0_ne: Sequence[float] | FloatArray = (0.0, 0.0),
        t0_s: float = 0.0,
        feature_names: Sequence[str] = BASE_FEATURES,
        *,
        fix_timeout_s: float = 30.0,
        model: PropagationModel | None = None,
    ) -> None:
        """Start at ``p0_ne`` (m) at ``t0_s`` (s) with ``params``' initial covariance;
        ``model``: the hybrid filter's propagation model (module docstring). Raises
        EstimatorError if p0 is not finite or a needed column is missing."""
        self.params = params if params is not None else EkfParams()
        start = finite_pair(p0_ne)
        if start is None:
            raise EstimatorError("EkfEstimator: p0_ne must be a finite (2,) position")
        names = tuple(feature_names)
        missing = [c for c in EKF_COLUMNS if c not in names]
        if missing:
            raise EstimatorError(f"EkfEstimator needs input columns {missing}")
        self._cols = [names.index(c) for c in EKF_COLUMNS]
        hybrid = model is not None and getattr(model, "kind", None) != "dead_reckoning"
        self._stepper = model.stepper() if hybrid and model is not None else None
        #: Whether a propagation model (not the DVL alone) drives the filter.
        self.hybrid = self._stepper is not None
        self._fix_timeout_s = float(fix_timeout_s)
        prm = self.params
        self._hist: DelayedFixBuffer[_Step] = DelayedFixBuffer(
            None if prm.latency_compensation else 1, first_step=-1
        )
        st = initial_state(np.array(start), prm, float(t0_s))
        self._hist.push(float(t0_s), 0.0, _Step(st, None))
        self._counts: Counter[str] = Counter()
        self._in_row = 0
        self._t_last_fix_s = float(t0_s)
        self._lost = False

    @classmethod
    def with_start_variance(
        cls,
        params: EkfParams,
        p0_ne: Sequence[float] | FloatArray,
        var0_m2: float,
        t0_s: float,
        feature_names: Sequence[str] = BASE_FEATURES,
        *,
        fix_timeout_s: float = 30.0,
        model: PropagationModel | None = None,
    ) -> EkfEstimator:
        """Start at a fix of per-axis variance ``var0_m2``: the initial position variance is
        the larger of it and the parameters' (the service starts at its first fix)."""
        if math.isfinite(var0_m2) and var0_m2 > params.init_position_var_m2:
            params = dataclasses.replace(params, init_position_var_m2=float(var0_m2))
        return cls(params, p0_ne, t0_s, feature_names, fix_timeout_s=fix_timeout_s, model=model)

    # -- protocol ----------------------------------------------------------------------------
    @property
    def counts(self) -> dict[str, int]:
        """Fix decisions so far, ``"<kind>_<reason>"``."""
        return dict(self._counts)

    @property
    def state(self) -> EkfState:
        """The full filter state now (mean (5,), covariance (5, 5))."""
        return self._hist.newest.state

    @property
    def estimate(self) -> Estimate:
        """The current position with its covariance (times ``output_cov_scale``)."""
        rec = self._hist.newest
        st = rec.state
        c = st.covariance[:2, :2] * self.params.output_cov_scale
        source = (
            EstimateSource.HELD
            if self._lost
            else EstimateSource.FIXED
            if rec.taken
            else EstimateSource.PROPAGATED
        )
        return Estimate(
            step=st.step,
            t_s=st.t_s,
            north_m=float(st.mean[0]),
            east_m=float(st.mean[1]),
            variance_ne_m2=(float(c[0, 0]), float(c[1, 1])),
            alpha_ne=(1.0, 1.0),
            source=source,
            health=health_of(self._lost, st.t_s, self._t_last_fix_s, self._fix_timeout_s),
            cov_ne_m2=float(0.5 * (c[0, 1] + c[1, 0])),
        )

    def step(self, x_row: FloatArray, dt_s: float) -> Estimate:
        """Propagate one step of ``dt_s`` seconds with the row's heading and DVL velocity (or
        the hybrid model's increment)."""
        dt = check_step_dt(dt_s)
        row = np.asarray(x_row, dtype=np.float64).reshape(-1)
        if self._stepper is not None:
            inc, var = self._stepper.step(row, dt)
            dn, de = float(inc[0]), float(inc[1])
            usable = math.isfinite(dn) and math.isfinite(de)
            vn, ve = (0.0, 0.0) if var is None else (float(var[0]), float(var[1]))
            mv = (vn if math.isfinite(vn) else 0.0, ve if math.isfinite(ve) else 0.0)
            d = (dn, de) if usable else (0.0, 0.0)
            u = DvlStep(0.0, (0.0, 0.0), dt, 0.0, usable, d, mv if usable else (0.0, 0.0))
        else:
            psi, vx, vy = (float(row[i]) for i in self._cols)
            usable = math.isfinite(psi) and math.isfinite(vx) and math.isfinite(vy)
            u = DvlStep(psi if usable else 0.0, (vx, vy) if usable else (0.0, 0.0), dt, 0.0, usable)
        st = predict(self._hist.newest.state, u, self.params)
        self._hist.push(st.t_s, dt, _Step(st, u))
        if self.params.latency_compensation:
            self._hist.drop_through(st.t_s - self.params.history_s)
        self._lost = not usable
        return self.estimate

    def fix(
        self,
        kind: FixKind | str,
        ne: Sequence[float] | FloatArray,
        var_m2: float,
        *,
        valid_time_s: float | None = None,
    ) -> FixDecision:
        """Offer one fix (see :class:`~companion.fusion.protocol.OnlineEstimator`); applied at
        the step of ``valid_time_s`` with latency compensation, else at the newest step."""
        kind = FixKind(kind)
        prm = self.params
        pair = finite_pair(ne)
        fx = PositionFix(kind, pair if pair is not None else (math.nan, math.nan), float(var_m2))
        r = fix_noise(fx, prm)
        assumed = not (math.isfinite(var_m2) and var_m2 > 0)
        hist = self._hist
        if hist.newest.u is None:
            return self._decide(kind, FixReason.NO_STEP, -1, math.nan, r, assumed)
        if pair is None:
            return self._decide(kind, FixReason.INVALID, -1, math.nan, r, assumed)
        j = len(hist) - 1
        if prm.latency_compensation and valid_time_s is not None:
            found = hist.find(valid_time_s)
            if isinstance(found, FixReason):
                return self._decide(kind, found, -1, math.nan, r, assumed)
            j = found[0]
            if hist[j].u is None:  # the start: no step to attach to
                return self._decide(kind, FixReason.TOO_OLD, -1, math.nan, r, assumed)
        rec = hist[j]
        force = bool(prm.gate_max_rejections) and self._in_row >= prm.gate_max_rejections
        res = update(rec.state, fx, prm, force=force)
        if res.reason is FixReason.GATED:
            self._in_row += 1
            return self._decide(kind, res.reason, rec.state.step, res.mahalanobis_d2, r, assumed)
        if res.accepted:
            self._in_row = 0
            rec.taken.append((fx, res.reason is FixReason.REACQUIRED))
            rec.state = res.state
            self._repropagate_after(j)
            self._t_last_fix_s = max(self._t_last_fix_s, rec.state.t_s)
        return self._decide(kind, res.reason, rec.state.step, res.mahalanobis_d2, r, assumed)

    # -- internals ---------------------------------------------------------------------------
    def _repropagate_after(self, j: int) -> None:
        hist, prm = self._hist, self.params
        for k in range(j + 1, len(hist)):
            rec = hist[k]
            assert rec.u is not None
            st = predict(hist[k - 1].state, rec.u, prm)
            for fx, forced in rec.taken:
                st = update(st, fx, prm, force=forced, gate=False).state
            rec.state = st

    def _decide(
        self, kind: FixKind, reason: FixReason, step: int, d2: float, r: float, assumed: bool
    ) -> FixDecision:
        self._counts[f"{kind.value}_{reason.value}"] += 1
        prm = self.params
        return FixDecision(
            kind=kind,
            accepted=reason in (FixReason.ACCEPTED, FixReason.REACQUIRED),
            reason=reason,
            valid_step=step if step >= 0 else self._hist.newest.state.step,
            mahalanobis_d2=d2,
            gate_d2=prm.gate_d2 if prm.gating else math.inf,
            var_m2=r,
            var_assumed=assumed,
            estimate=self.estimate,
        )
