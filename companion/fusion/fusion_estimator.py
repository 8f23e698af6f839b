"""The online fusion estimator: one propagation stepper, Algorithm 1 and our options.

Per INS step (of its own duration ``dt_s``: any rate) the model's increment is added to the
last output (the paper's Algorithm 1); each fix that arrived during the step is gated and
blended with :mod:`calib.blend` (the same functions calibration evaluates, so a fitted alpha
means the same thing here). With latency compensation a fix valid at an earlier step is
blended into that step's state (:mod:`companion.fusion.delayed`: the one time-of-validity rule)
and the stored increments since then are re-propagated (a history of ``history_s`` seconds).
It implements :class:`companion.fusion.protocol.OnlineEstimator` (``estimator = "fusion"``).

The variance carried by every estimate is honest for whichever weight is used, assuming the
increment errors and fix errors are independent::

    P_pre = P_prev + q_i                      q_i: model variance (or a default rate x dt)
    P     = alpha_t^2 P_pre + (1 - alpha_t)^2 R_obs        at a fix (alpha_t = alpha if faithful)

and what is reported is ``output_var_scale * P``: the independence assumption makes ``P`` too
small when increment errors are correlated (a learned model's bias, a DVL scale error), so the
scale is fitted on training folds (:func:`companion.research.pipeline.fit_output_scale`).

The 2-D state is kept as plain floats per axis (north, east): it is the per-row hot path.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from calib.blend import (
    FixKind,
    FixReason,
    FixValue,
    FusionOptions,
    FusionParams,
    Gate,
    blend,
    combine_fixes,
    innovation_d2,
)
from companion.fusion.delayed import DelayedFixBuffer
from companion.fusion.drive import fix_arrays, fixes_at
from companion.fusion.protocol import (
    Estimate,
    EstimateSource,
    FixDecision,
    Health,
    health_of,
)
from drivers.errors import EstimatorError
from models.base import FloatArray, Prediction, Stepper, as_prediction
from models.trajectory import Trajectory

__all__ = [
    "Estimate",
    "EstimateSource",
    "FixDecision",
    "FusionEstimator",
    "FusionRun",
    "Health",
    "ReplayStepper",
    "replay_trajectory",
    "run_trajectory",
]


class _Record:
    """Mutable per-step state inside the engine's history (never handed out).

    ``act``: the prediction (previous output + increment), ``pre`` its variance; ``n``/``e``,
    ``var``: the output after the step's fixes; ``alpha``: the weight kept on the prediction.
    """

    __slots__ = (
        "act_e",
        "act_n",
        "alpha_e",
        "alpha_n",
        "de",
        "dn",
        "dt_s",
        "e",
        "fixes",
        "lost",
        "n",
        "pre_e",
        "pre_n",
        "qe",
        "qn",
        "step",
        "t_s",
        "var_e",
        "var_n",
    )

    def __init__(
        self,
        step: int,
        t_s: float,
        dt_s: float,
        dn: float,
        de: float,
        qn: float,
        qe: float,
        lost: bool,
    ) -> None:
        self.step = step
        self.t_s = t_s
        self.dt_s = dt_s
        self.dn, self.de = dn, de
        self.qn, self.qe = qn, qe
        self.lost = lost
        self.fixes: dict[FixKind, FixValue] = {}
        self.act_n = self.act_e = self.pre_n = self.pre_e = 0.0
        self.n = self.e = self.var_n = self.var_e = 0.0
        self.alpha_n = self.alpha_e = 1.0


class FusionEstimator:
    """Call :meth:`step` once per INS row, then :meth:`fix` for each fix that arrived during
    that step; the blend of a step follows Algorithm 1 (both fixes of a step are combined
    with ``beta`` before blending; a second fix of the same kind replaces the first). The
    current output is :attr:`estimate`.
    """

    name = "fusion"

    def __init__(
        self,
        stepper: Stepper,
        params: FusionParams | None = None,
        options: FusionOptions | None = None,
        p0_ne: Sequence[float] | FloatArray = (0.0, 0.0),
        t0_s: float = 0.0,
    ) -> None:
        """Start at ``p0_ne`` (m) at time ``t0_s`` (s). Raises EstimatorError if p0 is not finite."""
        self._stepper = stepper
        self.params = params if params is not None else FusionParams()
        self.options = options if options is not None else FusionOptions()
        p0 = np.asarray(p0_ne, dtype=np.float64)
        if p0.shape != (2,) or not np.all(np.isfinite(p0)):
            raise EstimatorError("FusionEstimator: p0_ne must be a finite (2,) position")
        o = self.options
        self._start = _Record(-1, float(t0_s), 0.0, 0.0, 0.0, 0.0, 0.0, False)
        self._start.n, self._start.e = float(p0[0]), float(p0[1])
        self._start.var_n = self._start.var_e = float(o.initial_var_m2)
        self._history: DelayedFixBuffer[_Record] = DelayedFixBuffer(
            None if o.latency_compensation else 1
        )
        self._history_s = float(o.history_s)
        self._t_last_fix_s = float(t0_s)
        self._counts: Counter[str] = Counter()
        self._gate = Gate(o.gating, o.gate_d2, o.gate_max_rejections)
        self._alpha = None if o.adaptive_alpha else self.params.alpha
        self._out_scale = float(o.output_var_scale)

    # -- public state ------------------------------------------------------------------------
    @property
    def _current(self) -> _Record:
        return self._history.newest if len(self._history) else self._start

    @property
    def estimate(self) -> Estimate:
        """The current output (after the fixes blended at the latest step)."""
        return self._estimate(self._current)

    @property
    def counts(self) -> dict[str, int]:
        """Fix decisions so far, keyed ``"<kind>_<reason>"`` (e.g. ``"usbl_gated"``)."""
        return dict(self._counts)

    # -- stepping ----------------------------------------------------------------------------
    def step(self, x_row: FloatArray, dt_s: float) -> Estimate:
        """Propagate one step of ``dt_s`` seconds with the model's increment for row ``x_row``
        (a NaN increment, as a model gives for a row with a NaN it needs, is a lost step).

        Raises EstimatorError if ``dt_s`` is not finite and > 0 (and whatever the stepper
        raises on a malformed row).
        """
        return self._estimate(self._advance(x_row, dt_s))

    def _advance(self, x_row: FloatArray, dt_s: float) -> _Record:
        dt = float(dt_s)
        if not (math.isfinite(dt) and dt > 0):
            raise EstimatorError(f"FusionEstimator.step: dt_s must be finite and > 0, got {dt_s}")
        inc, var = self._stepper.step(np.asarray(x_row, dtype=np.float64), dt)
        o = self.options
        dp = np.asarray(inc, dtype=np.float64).reshape(2)
        dn, de = float(dp[0]), float(dp[1])
        lost = not (math.isfinite(dn) and math.isfinite(de))
        if lost:
            dn = de = 0.0
            qn = qe = o.lost_process_var_m2ps * dt
        elif var is not None and math.isfinite(var[0]) and math.isfinite(var[1]):
            qn = o.process_noise_scale * float(var[0])
            qe = o.process_noise_scale * float(var[1])
        else:
            qn = qe = o.process_noise_scale * (o.default_process_var_m2ps * dt)
        prev = self._current
        rec = _Record(prev.step + 1, prev.t_s + dt, dt, dn, de, qn, qe, lost)
        self._propagate(prev, rec)
        self._history.push(rec.t_s, dt, rec)
        if o.latency_compensation:
            self._history.drop_through(rec.t_s - self._history_s)
        return rec

    def fix(
        self,
        kind: FixKind | str,
        ne: Sequence[float] | FloatArray,
        var_m2: float,
        *,
        valid_step: int | None = None,
        valid_time_s: float | None = None,
    ) -> FixDecision:
        """Offer one absolute fix ``ne`` = [north_m, east_m] with per-axis variance ``var_m2``.

        Without latency compensation the fix is blended at the latest step whatever its
        validity; with it, at ``valid_step`` (engine step index) or the step
        :mod:`companion.fusion.delayed` finds for ``valid_time_s``, followed by re-propagation
        to the present. Bad fixes never raise: they are rejected and counted. Raises
        ValueError only for an unknown ``kind``.
        """
        kind = FixKind(kind)
        o = self.options
        var_ok = math.isfinite(var_m2) and var_m2 > 0
        r = (float(var_m2) if var_ok else o.default_fix_var_m2) * o.var_scale(kind)
        cur = self._current
        if cur.step < 0:
            return self._decide(kind, FixReason.NO_STEP, cur, math.nan, r, not var_ok)
        z = np.asarray(ne, dtype=np.float64).reshape(-1)
        if z.shape != (2,) or not (math.isfinite(z[0]) and math.isfinite(z[1])):
            return self._decide(kind, FixReason.INVALID, cur, math.nan, r, not var_ok)
        zn, ze = float(z[0]), float(z[1])
        target = cur
        if o.latency_compensation and (valid_step is not None or valid_time_s is not None):
            found = self._find(valid_step, valid_time_s)
            if isinstance(found, FixReason):
                return self._decide(kind, found, cur, math.nan, r, not var_ok)
            target = found
        dn, de = zn - target.act_n, ze - target.act_e
        d2 = innovation_d2(dn, de, target.pre_n, target.pre_e, r)
        reason = self._gate.decide(d2)
        if reason is FixReason.GATED:
            return self._decide(kind, reason, target, d2, r, not var_ok)
        if reason is FixReason.REACQUIRED:
            # Widen the prediction's variance by what it missed (kept in q, so a later
            # re-propagation through this step keeps the widening).
            target.qn += dn**2
            target.qe += de**2
            target.pre_n += dn**2
            target.pre_e += de**2
        target.fixes[kind] = (zn, ze, r)
        self._settle(target)
        self._repropagate_after(target)
        self._t_last_fix_s = max(self._t_last_fix_s, target.t_s)
        return self._decide(kind, reason, target, d2, r, not var_ok)

    # -- internals ---------------------------------------------------------------------------
    def _find(self, valid_step: int | None, valid_time_s: float | None) -> _Record | FixReason:
        """The history record a fix belongs to, or why there is none."""
        hist = self._history
        if valid_step is not None:
            j = hist.position_of(int(valid_step))
            return j if isinstance(j, FixReason) else hist[j]
        assert valid_time_s is not None
        found = hist.find(valid_time_s)
        return found if isinstance(found, FixReason) else found[1]

    def _propagate(self, prev: _Record, rec: _Record) -> None:
        rec.act_n = prev.n + rec.dn
        rec.act_e = prev.e + rec.de
        rec.pre_n = prev.var_n + rec.qn
        rec.pre_e = prev.var_e + rec.qe
        self._settle(rec)

    def _repropagate_after(self, rec: _Record) -> None:
        hist = self._history
        j = rec.step - hist.first_step
        for k in range(j + 1, len(hist)):
            self._propagate(hist[k - 1], hist[k])

    def _settle(self, rec: _Record) -> None:
        """The blend of one step from its prediction and its accepted fixes."""
        fx = rec.fixes
        obs = (
            combine_fixes(
                fx.get(FixKind.USBL),
                fx.get(FixKind.SONAR),
                self.params.beta,
                self.options.beta_from_variance,
            )
            if fx
            else None
        )
        if obs is None:
            rec.n, rec.e, rec.var_n, rec.var_e = rec.act_n, rec.act_e, rec.pre_n, rec.pre_e
            rec.alpha_n = rec.alpha_e = 1.0
            return
        rec.n, rec.e, rec.var_n, rec.var_e, rec.alpha_n, rec.alpha_e = blend(
            rec.act_n, rec.act_e, rec.pre_n, rec.pre_e, obs, self._alpha
        )

    def _health(self, rec: _Record) -> Health:
        return health_of(rec.lost, rec.t_s, self._t_last_fix_s, self.options.fix_timeout_s)

    def _estimate(self, rec: _Record) -> Estimate:
        source = (
            EstimateSource.HELD
            if rec.lost
            else EstimateSource.FIXED
            if rec.fixes
            else EstimateSource.PROPAGATED
        )
        return Estimate(
            step=rec.step,
            t_s=rec.t_s,
            north_m=rec.n,
            east_m=rec.e,
            variance_ne_m2=(rec.var_n * self._out_scale, rec.var_e * self._out_scale),
            alpha_ne=(rec.alpha_n, rec.alpha_e),
            source=source,
            health=self._health(rec),
        )

    def _decide(
        self, kind: FixKind, reason: FixReason, rec: _Record, d2: float, r: float, assumed: bool
    ) -> FixDecision:
        self._counts[f"{kind.value}_{reason.value}"] += 1
        return FixDecision(
            kind=kind,
            accepted=reason in (FixReason.ACCEPTED, FixReason.REACQUIRED),
            reason=reason,
            valid_step=rec.step,
            mahalanobis_d2=d2,
            gate_d2=self.options.gate_d2 if self.options.gating else math.inf,
            var_m2=r,
            var_assumed=assumed,
            estimate=self.estimate,
        )


class ReplayStepper:
    """A :class:`~models.base.Stepper` that hands out precomputed predictions in order."""

    def __init__(self, prediction: Prediction) -> None:
        self._inc = np.asarray(prediction.increment_m, dtype=np.float64)
        self._var = (
            None
            if prediction.variance_m2 is None
            else np.asarray(prediction.variance_m2, dtype=np.float64)
        )
        self._i = 0

    def step(self, x: FloatArray, dt_s: float) -> tuple[FloatArray, FloatArray | None]:
        """Return the next stored increment; raises EstimatorError when they run out."""
        del x, dt_s
        if self._i >= self._inc.shape[0]:
            raise EstimatorError("ReplayStepper: no more stored increments")
        i = self._i
        self._i += 1
        return self._inc[i], None if self._var is None else self._var[i]


@dataclass(frozen=True)
class FusionRun:
    """The engine's real-time outputs over one trajectory (what the bridge would have sent)."""

    positions_ne_m: FloatArray
    variance_ne_m2: FloatArray
    alpha_ne: FloatArray
    counts: dict[str, int]


def replay_trajectory(
    traj: Trajectory,
    predictions: Prediction | FloatArray,
    params: FusionParams | None = None,
    options: FusionOptions | None = None,
) -> FusionRun:
    """Drive a :class:`FusionEstimator` over a whole trajectory, fixes at their arrival steps.

    With latency compensation and ``traj.*_latency_s`` given, each fix is offered as valid at
    its arrival time minus its latency. Row i of the outputs is the estimate emitted at step i
    (corrections of the past made later do not rewrite it). Raises EstimatorError on a shape
    mismatch.
    """
    n = traj.n_steps
    pred = as_prediction(predictions, n)
    engine = FusionEstimator(ReplayStepper(pred), params, options, traj.p0_ne)
    t = traj.t_s
    out = np.empty((n, 6))
    sources = fix_arrays(traj)
    for i in range(n):
        engine._advance(traj.x[i], traj.dt_s[i])
        for kind, ne, fvar, valid in fixes_at(sources, i, float(t[i])):
            engine.fix(kind, ne, fvar, valid_time_s=valid)
        rec = engine._current
        out[i] = (rec.n, rec.e, rec.var_n, rec.var_e, rec.alpha_n, rec.alpha_e)
    var = out[:, 2:4] * engine.options.output_var_scale
    return FusionRun(out[:, 0:2].copy(), var, out[:, 4:6].copy(), engine.counts)


def run_trajectory(
    traj: Trajectory,
    predictions: Prediction | FloatArray,
    params: FusionParams | None = None,
    options: FusionOptions | None = None,
) -> FloatArray:
    """Fused positions (N, 2) of the online engine over one trajectory (see :func:`replay_trajectory`)."""
    return replay_trajectory(traj, predictions, params, options).positions_ne_m
